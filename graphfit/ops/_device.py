"""Where the C++ operators run, and the checks their inputs get wherever they run.

They have CPU kernels only. Tensors on any other device (CUDA, or ``meta``) take the operator's
pure-PyTorch twin in :mod:`graphfit.ops.reference` instead, which runs where its inputs are and
is differentiable by autograd, so a model moved to a GPU trains and infers unchanged. The twins
get the kernels' input checks first (:func:`check_jet_fit_inputs`, :func:`check_feature_inputs`),
with the same messages as csrc/checks.h, so a bad input fails the same way on every device.
"""

import torch
from torch import Tensor

from graphfit.ops._jet_orders import MAX_JET_ORDER, MIN_JET_ORDER
from graphfit.validation import as_int

_FLOATING = (torch.float32, torch.float64)
# How the kernels' messages name dtypes (c10::ScalarType's names), for the twins to say the same.
_SCALAR_TYPE_NAMES = {
    torch.float32: "Float",
    torch.float64: "Double",
    torch.float16: "Half",
    torch.bfloat16: "BFloat16",
    torch.int64: "Long",
    torch.int32: "Int",
    torch.int16: "Short",
    torch.int8: "Char",
    torch.uint8: "Byte",
    torch.bool: "Bool",
    torch.complex64: "ComplexFloat",
    torch.complex128: "ComplexDouble",
}


def on_cpu(*tensors: Tensor) -> bool:
    """Whether the C++ kernel serves these inputs: all of them on the CPU."""
    return all(tensor.device.type == "cpu" for tensor in tensors)


def tensor_arguments(op: str, **arguments: object) -> None:
    """Raises TypeError naming the first argument that is not a torch.Tensor (a numpy array,
    say), before anything asks it for its device."""
    for name, value in arguments.items():
        if not isinstance(value, Tensor):
            raise TypeError(
                f"graphfit.ops.{op}: expected {name} to be a torch.Tensor, got "
                f"{type(value).__name__} (torch.from_numpy converts an array)"
            )


def int_argument(op: str, name: str, value: object) -> int:
    """``value`` as an int (ints, numpy integers), or TypeError naming the argument: 2.7 is no
    jet order and 16.9 no neighbour count."""
    return as_int(value, name, f"graphfit.ops.{op}")


def _fail(op: str, message: str) -> None:
    raise RuntimeError(f"graphfit::{op}: {message}")


def _dtype_name(dtype: torch.dtype) -> str:
    """A dtype as the kernels' messages name it."""
    return _SCALAR_TYPE_NAMES.get(dtype, str(dtype))


def _check_floating(op: str, name: str, tensor: Tensor) -> None:
    if tensor.dtype not in _FLOATING:
        _fail(op, f"expected {name} of dtype float32 or float64, got {_dtype_name(tensor.dtype)}")


def _has_values(tensor: Tensor) -> bool:
    """Whether the tensor has values to check (meta tensors have shapes only)."""
    return tensor.numel() > 0 and tensor.device.type != "meta"


def _check_finite(op: str, name: str, tensor: Tensor) -> None:
    if _has_values(tensor) and not bool(torch.isfinite(tensor).all()):
        position = tuple(torch.nonzero(~torch.isfinite(tensor))[0].tolist())
        value = tensor[position].item()
        # Numbers as the kernels print them (C++ streams: 6 significant digits, as ":g").
        _fail(op, f"expected finite {name}, got {value:g} at {list(position)}")


def check_jet_fit_inputs(points: Tensor, weights: Tensor, order: int) -> None:
    """The checks of graphfit::jet_fit's kernel, for its twin off the CPU."""
    op = "jet_fit"
    if points.dim() != 3 or points.shape[2] != 3:
        _fail(op, f"expected points of shape (B, P, 3), got {list(points.shape)}")
    _check_floating(op, "points", points)
    if tuple(weights.shape) != tuple(points.shape[:2]):
        _fail(op, f"expected weights of shape (B, P), got {list(weights.shape)}")
    if weights.dtype != points.dtype:
        _fail(
            op,
            f"expected weights of the same dtype as points ({_dtype_name(points.dtype)}), got "
            f"{_dtype_name(weights.dtype)}",
        )
    if not MIN_JET_ORDER <= order <= MAX_JET_ORDER:
        _fail(op, f"expected order in [{MIN_JET_ORDER}, {MAX_JET_ORDER}], got {order}")
    _check_finite(op, "points", points)
    _check_finite(op, "weights", weights)
    if _has_values(weights) and (smallest := float(weights.detach().min())) < 0:
        _fail(op, f"expected non-negative weights, got {smallest:g}")


def check_feature_inputs(op: str, features: Tensor, k: int) -> None:
    """The checks of graphfit::feature_knn's kernel, for its twin off the CPU."""
    if features.dim() != 3:
        _fail(op, f"expected features of shape (B, C, P), got {list(features.shape)}")
    _check_floating(op, "features", features)
    points = features.shape[2]
    if not 1 <= k <= points:
        _fail(op, f"expected k in [1, {points}] (the number of points P), got k={k}")
    _check_finite(op, "features", features)
