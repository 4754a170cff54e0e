"""Model inputs from a point cloud: the patches of a GraphFit model, and frame conversions.

Training, evaluation and inference all make their patches here, so that a model sees at inference
exactly the kind of patch it was trained on.
"""

import operator
from typing import Any, NamedTuple, Self

import torch
from torch import Tensor

from graphfit.ops import KDTree
from graphfit.validation import check_int

__all__ = [
    "ModelPatches",
    "PatchSampling",
    "interleaved_patches",
    "make_patches",
    "subsample_ranks",
    "to_patch_frame",
    "to_world_frame",
]


class PatchSampling(NamedTuple):
    """How patches are drawn: ``points_per_patch`` points P spread over the ``patch_neighbors``
    nearest neighbours K >= P of each query (distance ranks ``(j * K) // P``, j = 0..P-1, the
    query first; see :func:`graphfit.data.make_patches`)."""

    points_per_patch: int
    patch_neighbors: int

    def to_dict(self) -> dict[str, int]:
        """``{"points": P, "neighbors": K}``, as a checkpoint's ``metadata["patch_sampling"]``."""
        return {"points": int(self.points_per_patch), "neighbors": int(self.patch_neighbors)}

    @classmethod
    def from_dict(cls, data: Any, owner: str = "PatchSampling") -> Self:
        """The sampling of a dict :meth:`to_dict` wrote.

        Raises:
            TypeError, ValueError: naming ``owner`` and the value, for anything but a dict of
                the two ints with 1 <= P <= K.
        """
        if not isinstance(data, dict) or sorted(data) != ["neighbors", "points"]:
            raise ValueError(
                f"{owner}: expected a patch sampling {{'points': P, 'neighbors': K}}, got {data!r}"
            )
        return cls.checked(data["points"], data["neighbors"], owner)

    @classmethod
    def checked(cls, points: Any, neighbors: Any, owner: str) -> Self:
        """``PatchSampling(points, neighbors)``, checked: ints with 1 <= P <= K (None for K = P).

        Raises:
            TypeError, ValueError: naming ``owner``, the argument and the value.
        """
        check_int(owner, "points_per_patch", points, 1)
        if neighbors is None:
            neighbors = points
        check_int(owner, "patch_neighbors", neighbors, points)
        return cls(operator.index(points), operator.index(neighbors))


class ModelPatches(NamedTuple):
    """Patches ready for a model, with what is needed to map its outputs back.

    Attributes:
        points: (Q, P, 3) float32 patch points in the patch frame (query first at the origin,
            inside the unit ball, z the direction of least variance of the K neighbours).
        idx: (Q, P) int64 cloud indices of the patch points.
        rotation: (Q, 3, 3) patch frame: world = rotation @ local (see graphfit.ops.Patches).
        scale: (Q,) the largest distance from the query to its K neighbours.
    """

    points: Tensor
    idx: Tensor
    rotation: Tensor
    scale: Tensor


def subsample_ranks(points_per_patch: int, neighbors: int, shift: int = 0) -> Tensor:
    """The distance ranks kept from K sorted neighbours: rank 0 (the query) first, then
    ``(j * K) // P - shift`` for j = 1..P-1, an even spread over the K neighbours. (P,) int64.

    ``shift`` s in [0, K // P) picks the s-th of the K // P interleaved subsamplings of the same
    neighbours (see :func:`interleaved_patches`); they share only the query, and when K is a
    multiple of P they hold together every neighbour but the farthest K // P - 1.

    Raises:
        ValueError: a shift outside [0, K // P) (or other than 0 for K < 2P).
    """
    subsamplings = max(neighbors // points_per_patch, 1)
    if not 0 <= shift < subsamplings:
        raise ValueError(
            f"subsample_ranks: expected shift in [0, {subsamplings}) (K // P for "
            f"{points_per_patch} points from {neighbors}), got {shift}"
        )
    ranks = torch.arange(points_per_patch) * neighbors // points_per_patch
    ranks[1:] -= shift
    return ranks


def interleaved_patches(
    tree: KDTree, center_idx: Tensor, points_per_patch: int, neighbors: int, passes: int
) -> list[ModelPatches]:
    """``passes`` patches of ``points_per_patch`` points per centre, drawn from the same
    ``neighbors`` nearest neighbours by the interleaved subsamplings of :func:`subsample_ranks`
    (shifts 0, 1, ...), in the PCA frame of those K neighbours (one kNN query for all).

    Args:
        tree: kd-tree over the cloud (float32 for the model).
        center_idx: (Q,) int64 query point indices.
        points_per_patch: P.
        neighbors: K >= P, at most the number of points in the cloud.
        passes: 1 <= passes <= K // P; the first patch is that of :func:`make_patches`.
    """
    if neighbors < points_per_patch:
        raise ValueError(
            f"interleaved_patches: expected neighbors K >= points_per_patch P = "
            f"{points_per_patch}, got {neighbors}"
        )
    if not 1 <= passes <= neighbors // points_per_patch:
        raise ValueError(
            f"interleaved_patches: expected passes in [1, {neighbors // points_per_patch}] "
            f"(K // P for {points_per_patch} points from {neighbors}), got {passes}"
        )
    patches = tree.extract_patches(center_idx, neighbors)
    if neighbors == points_per_patch:
        return [ModelPatches(patches.patches, patches.idx, patches.rotation, patches.scale)]
    chosen = []
    for shift in range(passes):
        ranks = subsample_ranks(points_per_patch, neighbors, shift)
        chosen.append(
            ModelPatches(
                patches.patches[:, ranks], patches.idx[:, ranks], patches.rotation, patches.scale
            )
        )
    return chosen


def make_patches(
    tree: KDTree, center_idx: Tensor, points_per_patch: int, neighbors: int
) -> ModelPatches:
    """Patches of ``points_per_patch`` points drawn from the ``neighbors`` nearest neighbours of
    each centre (see :class:`PatchSampling`), in the PCA frame of those K neighbours.

    Args:
        tree: kd-tree over the cloud (float32 for the model).
        center_idx: (Q,) int64 query point indices.
        points_per_patch: P.
        neighbors: K >= P, at most the number of points in the cloud.
    """
    return interleaved_patches(tree, center_idx, points_per_patch, neighbors, 1)[0]


def to_patch_frame(vectors: Tensor, rotation: Tensor) -> Tensor:
    """World vectors (Q, ..., 3) in the frames ``rotation`` (Q, 3, 3): ``v @ rotation``."""
    flat = vectors.reshape(vectors.shape[0], -1, 3)
    return (flat @ rotation).reshape(vectors.shape)


def to_world_frame(vectors: Tensor, rotation: Tensor) -> Tensor:
    """Patch-frame vectors (Q, ..., 3) back to world coordinates: ``v @ rotation^T``."""
    flat = vectors.reshape(vectors.shape[0], -1, 3)
    return (flat @ rotation.transpose(1, 2)).reshape(vectors.shape)
