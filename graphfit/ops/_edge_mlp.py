"""A shared MLP over kNN edges, max-pooled per point: ``graphfit::edge_mlp_max``."""

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from graphfit.ops import reference
from graphfit.ops._device import on_cpu

__all__ = ["edge_mlp_max", "edge_product_flops"]

# FLOPs per multiply-add, as torch.utils.flop_counter counts matrix products.
_FLOPS_PER_MULTIPLY_ADD = 2


def edge_mlp_max(
    per_neighbor: Tensor,
    per_center: Tensor,
    idx: Tensor,
    weights: Sequence[Tensor],
    shifts: Sequence[Tensor],
    negative_slope: float,
) -> Tensor:
    """Runs a shared MLP on every edge of a kNN graph and max-pools it over each point's edges,
    without writing the (B, C, P, k) edge activations to memory.

    For point i of patch b and its neighbours j = idx[b, i, n]::

        h_0     = act(per_neighbor[b, j] + per_center[b, i])
        h_{l+1} = act(weights[l] @ h_l + shifts[l][b, i])
        out[b, i] = max over n of h_L

    with ``act`` the leaky ReLU of ``negative_slope``. This is EdgeConv with its first linear map
    moved before the gather (``W [f_j - f_i, f_i] = W1 f_j + (W2 - W1) f_i``): the caller computes
    the two per-point terms once per point. Inference only: it has no backward, and it raises if
    an input requires grad. Off the CPU (e.g. CUDA) it runs as
    :func:`graphfit.ops.reference.edge_mlp_max_ref`, which writes the edge activations out.

    Args:
        per_neighbor: (B, P, C_0) float32, float64 or bfloat16, gathered along each edge (any
            strides). In bfloat16 (what CPU autocast gives it) the products run in oneDNN's
            bfloat16 kernels, on AMX or AVX-512 BF16 where the CPU has them, and the activations
            are rounded to bfloat16 between the layers.
        per_center: (B, P, C_0), added to all of a point's edges.
        idx: (B, P, k) int64 neighbour indices in [0, P), e.g. from
            :func:`graphfit.ops.feature_knn` (or its first k2 columns).
        weights: L >= 0 matrices (C_{l+1}, C_l).
        shifts: L tensors (B, P, C_{l+1}) added after each matrix: a bias ``b.expand(B, P, -1)``
            (not copied) or a bias plus a per-point term.
        negative_slope: slope below zero (0 for ReLU).

    Returns:
        (B, P, C_L), contiguous, the dtype of the inputs.

    Example:
        >>> f = torch.randn(2, 16, 4)
        >>> idx = torch.randint(0, 16, (2, 16, 5))
        >>> edge_mlp_max(f, f, idx, [torch.randn(8, 4)], [torch.zeros(2, 16, 8)], 0.2).shape
        torch.Size([2, 16, 8])
    """
    args = (per_neighbor, per_center, idx, list(weights), list(shifts), float(negative_slope))
    if not on_cpu(per_neighbor, per_center, idx, *weights, *shifts):
        return reference.edge_mlp_max_ref(*args).contiguous()
    return torch.ops.graphfit.edge_mlp_max(*args)


@torch.library.register_fake("graphfit::edge_mlp_max")
def _(per_neighbor, per_center, idx, weights, shifts, negative_slope):
    width = weights[-1].shape[0] if weights else per_neighbor.shape[2]
    return per_neighbor.new_empty((idx.shape[0], idx.shape[1], width))


# Under CPU autocast the kernel runs on bfloat16 inputs: its products in oneDNN's bfloat16
# kernels (AMX or AVX-512 BF16 where the CPU has them), the rest in float32 arithmetic.
torch.library.register_autocast("graphfit::edge_mlp_max", "cpu", torch.bfloat16)


def _refuse_gradients(ctx, inputs, output):
    per_neighbor, per_center, _, weights, shifts, _ = inputs
    named = {"per_neighbor": per_neighbor, "per_center": per_center}
    named |= {f"weights[{i}]": w for i, w in enumerate(weights)}
    named |= {f"shifts[{i}]": s for i, s in enumerate(shifts)}
    tracked = [name for name, tensor in named.items() if tensor.requires_grad]
    raise RuntimeError(
        "graphfit::edge_mlp_max: expected inputs that do not require grad (it is an inference "
        f"kernel without a backward; train with the unfused layers), got requires_grad on {tracked}"
    )


def _no_backward(ctx, grad):  # never reached: _refuse_gradients raises first
    raise AssertionError("graphfit::edge_mlp_max has no backward")


torch.library.register_autograd(
    "graphfit::edge_mlp_max", _no_backward, setup_context=_refuse_gradients
)


def edge_product_flops(
    idx_shape: Sequence[int], weight_shapes: Sequence[Sequence[int]], products: int = 1
) -> int:
    """FLOPs of ``products`` matrix products per layer on every edge of a (B, P, k) graph, two
    per multiply-add as ``torch.mm`` counts them, so that ``FlopCounterMode`` counts the fused
    layers like their unfused form."""
    batch, points, k = idx_shape
    per_edge = sum(rows * cols for rows, cols in weight_shapes)
    return _FLOPS_PER_MULTIPLY_ADD * products * batch * points * k * per_edge


@register_flop_formula(torch.ops.graphfit.edge_mlp_max)
def _flops(per_neighbor_shape, per_center_shape, idx_shape, weight_shapes, *args, **kwargs) -> int:
    """The per-edge products of the forward."""
    return edge_product_flops(idx_shape, weight_shapes)
