"""Feature-space kNN graphs and EdgeConv inputs: ``graphfit::edge_features``."""

from typing import NamedTuple

import torch
from torch import Tensor

from graphfit.ops._autograd import refuse_double_backward
from graphfit.ops._device import check_feature_inputs, int_argument, on_cpu, tensor_arguments

__all__ = ["EdgeFeatures", "edge_features", "feature_knn"]


class EdgeFeatures(NamedTuple):
    """Attributes:
    idx: (B, P, k) int64 feature-space neighbours, the point itself first.
    edges: (B, 2C, P, k) the EdgeConv input ``[f_j - f_i, f_i]``.
    """

    idx: Tensor
    edges: Tensor


def edge_features(features: Tensor, k: int) -> EdgeFeatures:
    """Finds the k nearest neighbours of every point in feature space and builds EdgeConv inputs.

    Args:
        features: (B, C, P) float32 or float64, the features of the P points of B patches.
        k: neighbours per point, 1 <= k <= P, the point itself included.

    Returns:
        :class:`EdgeFeatures`. ``idx[b, i, 0] == i``; the others follow by increasing Euclidean
        distance in feature space, ties by increasing index (so duplicates of ``f_i`` come right
        after ``i``). ``edges[b, :C, i, n] = f[b, :, idx[b, i, n]] - f[b, :, i]`` and
        ``edges[b, C:, i, n] = f[b, :, i]``. Because neighbours are sorted, the graph of a smaller
        k2 < k is ``edges[..., :k2]``. ``edges`` is differentiable with respect to ``features``
        (C++ backward); ``idx`` is not. Off the CPU (e.g. CUDA) it runs as
        :func:`graphfit.ops.reference.edge_features_ref`.

    Example:
        >>> out = edge_features(torch.randn(2, 8, 32), k=4)
        >>> out.edges.shape
        torch.Size([2, 16, 32, 4])
    """
    tensor_arguments("edge_features", features=features)
    k = int_argument("edge_features", "k", k)
    if not on_cpu(features):
        from graphfit.ops.reference import edge_features_ref  # it imports this module's types

        check_feature_inputs("edge_features", features, k)
        return edge_features_ref(features, k)
    edges, idx = torch.ops.graphfit.edge_features(features, k)
    return EdgeFeatures(idx, edges)


def feature_knn(features: Tensor, k: int) -> Tensor:
    """The neighbour indices of :func:`edge_features` alone: (B, P, k) int64, the point itself
    first, then by increasing feature distance, ties by index. Not differentiable. Off the CPU
    it runs as :func:`graphfit.ops.reference.feature_knn_ref`.

    For layers that apply a linear map before gathering: ``W [f_j - f_i, f_i]`` equals
    ``W1 f_j + (W2 - W1) f_i``, so the map runs once per point instead of once per edge.
    """
    tensor_arguments("feature_knn", features=features)
    k = int_argument("feature_knn", "k", k)
    if not on_cpu(features):
        from graphfit.ops.reference import feature_knn_ref  # it imports this module's types

        check_feature_inputs("feature_knn", features, k)
        return feature_knn_ref(features, k)
    return torch.ops.graphfit.feature_knn(features, k)


@torch.library.register_fake("graphfit::feature_knn")
def _(features: Tensor, k: int):
    batch, _, points = features.shape
    return features.new_empty((batch, points, k), dtype=torch.long)


# Under CPU autocast the feature kNN ranks float32 distances (bfloat16 ones would tie often).
torch.library.register_autocast("graphfit::feature_knn", "cpu", torch.float32)


@torch.library.register_fake("graphfit::edge_features")
def _(features: Tensor, k: int):
    batch, channels, points = features.shape
    return (
        features.new_empty((batch, 2 * channels, points, k)),
        features.new_empty((batch, points, k), dtype=torch.long),
    )


@torch.library.register_fake("graphfit::_edge_features_backward")
def _(grad_edges: Tensor, idx: Tensor):
    batch, points, _ = idx.shape
    return grad_edges.new_empty((batch, grad_edges.shape[1] // 2, points))


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(output[1])
    ctx.mark_non_differentiable(output[1])


def _backward(ctx, grad_edges, grad_idx):
    (idx,) = ctx.saved_tensors
    return torch.ops.graphfit._edge_features_backward(grad_edges, idx), None


torch.library.register_autograd("graphfit::edge_features", _backward, setup_context=_setup_context)


refuse_double_backward("graphfit::_edge_features_backward")
