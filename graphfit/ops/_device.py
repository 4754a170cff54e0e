"""Where the C++ operators run.

They have CPU kernels only. Tensors on any other device (CUDA, or ``meta``) take the operator's
pure-PyTorch twin in :mod:`graphfit.ops.reference` instead, which runs where its inputs are and
is differentiable by autograd, so a model moved to a GPU trains and infers unchanged.
"""

from torch import Tensor


def on_cpu(*tensors: Tensor) -> bool:
    """Whether the C++ kernel serves these inputs: all of them on the CPU."""
    return all(tensor.device.type == "cpu" for tensor in tensors)
