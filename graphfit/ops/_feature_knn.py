"""Feature-space kNN graphs: ``graphfit::feature_knn``."""

import torch
from torch import Tensor

from graphfit.ops import reference
from graphfit.ops._device import check_feature_inputs, int_argument, on_cpu, tensor_arguments

__all__ = ["feature_knn"]


def feature_knn(features: Tensor, k: int) -> Tensor:
    """Finds the k nearest neighbours of every point in feature space (the graph of DGCNN's
    EdgeConv, Wang et al. 2019).

    Args:
        features: (B, C, P) float32 or float64, the features of the P points of B patches,
            finite; any strides (a channels-last (B, P, C) tensor seen as (B, C, P) is not
            copied).
        k: neighbours per point, 1 <= k <= P, the point itself included.

    Returns:
        (B, P, k) int64 indices: ``idx[b, i, 0] == i``, then the other points by increasing
        Euclidean distance in feature space, ties by increasing index (so duplicates of ``f_i``
        come right after ``i``). Because neighbours are sorted, the graph of a smaller k2 < k is
        ``idx[..., :k2]``. Not differentiable. Off the CPU (e.g. CUDA) it runs as
        :func:`graphfit.ops.reference.feature_knn_ref`.

    For layers that apply a linear map before gathering: ``W [f_j - f_i, f_i]`` equals
    ``W1 f_j + (W2 - W1) f_i``, so the map runs once per point instead of once per edge
    (:func:`graphfit.ops.edge_mlp_max`).

    Example:
        >>> feature_knn(torch.randn(2, 8, 32), k=4).shape
        torch.Size([2, 32, 4])
    """
    tensor_arguments("feature_knn", features=features)
    k = int_argument("feature_knn", "k", k)
    if not on_cpu(features):
        check_feature_inputs("feature_knn", features, k)
        return reference.feature_knn_ref(features, k)
    return torch.ops.graphfit.feature_knn(features, k)


@torch.library.register_fake("graphfit::feature_knn")
def _(features: Tensor, k: int):
    batch, _, points = features.shape
    return features.new_empty((batch, points, k), dtype=torch.long)


# Under CPU autocast the feature kNN ranks float32 distances (bfloat16 ones would tie often).
torch.library.register_autocast("graphfit::feature_knn", "cpu", torch.float32)
