"""kNN queries and patch extraction on a point cloud: ``graphfit::knn``,
``graphfit::extract_patches`` and the reusable :class:`KDTree`."""

import torch
from torch import Tensor

from graphfit.ops._device import int_argument, tensor_arguments
from graphfit.ops._results import Knn, Patches

__all__ = ["KDTree", "extract_patches", "knn"]


_KNN_DOC = """
    Args:
        center_idx: (Q,) int64 indices of the query points, each in [0, N).
        k: neighbours per query, 1 <= k <= N; the query point is one of them.

    Returns:
        :class:`Knn`, the selection and order of :func:`extract_patches`' ``idx``: by increasing
        squared distance, ties by increasing index, the query point first (also when duplicates
        of it exist); of points tied at the k-th distance the lowest indices are kept, whatever
        the tree's traversal. ``sqdist`` is computed by the tree in the dtype of the points.
        Results do not depend on the thread count. Outputs are not differentiable (gather
        ``points[idx]`` for differentiable offsets).
"""


_PATCH_DOC = """
    Args:
        center_idx: (Q,) int64 indices of the patch centres, each in [0, N).
        k: neighbours per patch, 1 <= k <= N; the centre is one of them.

    Returns:
        :class:`Patches`. The frame is undone by
        ``points[idx[q]] = points[center_idx[q]] + scale[q] * patches[q] @ rotation[q].T``; a
        normal ``n`` of the patch frame is ``rotation[q] @ n`` in the cloud's frame. Sign
        convention of the axes: the largest-magnitude component of the first and third columns is
        positive, and the second column is third x first. If the k neighbours all coincide with
        the centre, scale is 1, rotation the identity and the patch zero. Outputs are not
        differentiable.
"""


class KDTree:
    """A kd-tree (nanoflann) over one cloud, built once and queried for neighbours or patches
    many times.

    Args:
        points: (N, 3) float32 or float64 CPU tensor, finite. Not copied when contiguous.

    Example:
        >>> tree = KDTree(torch.rand(1000, 3))
        >>> tree.knn(torch.arange(10), k=16).idx.shape
        torch.Size([10, 16])
        >>> tree.extract_patches(torch.arange(10), k=16).patches.shape
        torch.Size([10, 16, 3])
    """

    def __init__(self, points: Tensor) -> None:
        self._tree = torch.classes.graphfit.KDTree(points)

    def __len__(self) -> int:
        return self._tree.size()

    @property
    def points(self) -> Tensor:
        """(N, 3) the indexed points."""
        return self._tree.points()

    def knn(self, center_idx: Tensor, k: int) -> Knn:
        tensor_arguments("KDTree.knn", center_idx=center_idx)
        k = int_argument("KDTree.knn", "k", k)
        return Knn(*self._tree.knn(center_idx, k))

    knn.__doc__ = "The k nearest neighbours of every query point, without patches.\n" + _KNN_DOC

    def extract_patches(self, center_idx: Tensor, k: int) -> Patches:
        tensor_arguments("KDTree.extract_patches", center_idx=center_idx)
        k = int_argument("KDTree.extract_patches", "k", k)
        return Patches(*self._tree.extract_patches(center_idx, k))

    extract_patches.__doc__ = "Extracts the kNN patch of every centre.\n" + _PATCH_DOC


def knn(points: Tensor, center_idx: Tensor, k: int) -> Knn:
    tensor_arguments("knn", points=points, center_idx=center_idx)
    k = int_argument("knn", "k", k)
    return Knn(*torch.ops.graphfit.knn(points, center_idx, k))


knn.__doc__ = (
    "The k nearest neighbours in ``points`` (N, 3) of the points ``center_idx``, building a "
    "kd-tree for this call (use :class:`KDTree` to query one cloud many times).\n" + _KNN_DOC
)


def extract_patches(points: Tensor, center_idx: Tensor, k: int) -> Patches:
    tensor_arguments("extract_patches", points=points, center_idx=center_idx)
    k = int_argument("extract_patches", "k", k)
    return Patches(*torch.ops.graphfit.extract_patches(points, center_idx, k))


extract_patches.__doc__ = (
    "Extracts the kNN patches of ``points`` (N, 3) around ``center_idx``, building a kd-tree for "
    "this call (use :class:`KDTree` to query one cloud many times).\n" + _PATCH_DOC
)


@torch.library.register_fake("graphfit::extract_patches")
def _(points: Tensor, center_idx: Tensor, k: int):
    queries = center_idx.shape[0]
    return (
        center_idx.new_empty((queries, k)),
        points.new_empty((queries, k, 3)),
        points.new_empty((queries, 3, 3)),
        points.new_empty((queries,)),
    )


@torch.library.register_fake("graphfit::knn")
def _(points: Tensor, center_idx: Tensor, k: int):
    queries = center_idx.shape[0]
    return center_idx.new_empty((queries, k)), points.new_empty((queries, k))
