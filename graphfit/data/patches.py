"""Model inputs from a point cloud: the patches of a GraphFit model, and frame conversions.

Training, evaluation and inference all make their patches here, so that a model sees at inference
exactly the kind of patch it was trained on.
"""

from typing import NamedTuple

import torch
from torch import Tensor

from graphfit.ops import KDTree

__all__ = ["ModelPatches", "make_patches", "subsample_ranks", "to_patch_frame", "to_world_frame"]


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


def subsample_ranks(points_per_patch: int, neighbors: int) -> Tensor:
    """The distance ranks (j * K) // P, j = 0..P-1, kept from K sorted neighbours: rank 0 (the
    query) first, then an even spread over the K neighbours. (P,) int64."""
    return torch.arange(points_per_patch) * neighbors // points_per_patch


def make_patches(
    tree: KDTree, center_idx: Tensor, points_per_patch: int, neighbors: int
) -> ModelPatches:
    """Patches of ``points_per_patch`` points drawn from the ``neighbors`` nearest neighbours of
    each centre (see graphfit.nn.PatchSampling), in the PCA frame of those K neighbours.

    Args:
        tree: kd-tree over the cloud (float32 for the model).
        center_idx: (Q,) int64 query point indices.
        points_per_patch: P.
        neighbors: K >= P, at most the number of points in the cloud.
    """
    patches = tree.extract_patches(center_idx, neighbors)
    if neighbors == points_per_patch:
        return ModelPatches(patches.patches, patches.idx, patches.rotation, patches.scale)
    ranks = subsample_ranks(points_per_patch, neighbors)
    return ModelPatches(
        patches.patches[:, ranks], patches.idx[:, ranks], patches.rotation, patches.scale
    )


def to_patch_frame(vectors: Tensor, rotation: Tensor) -> Tensor:
    """World vectors (Q, ..., 3) in the frames ``rotation`` (Q, 3, 3): ``v @ rotation``."""
    flat = vectors.reshape(vectors.shape[0], -1, 3)
    return (flat @ rotation).reshape(vectors.shape)


def to_world_frame(vectors: Tensor, rotation: Tensor) -> Tensor:
    """Patch-frame vectors (Q, ..., 3) back to world coordinates: ``v @ rotation^T``."""
    flat = vectors.reshape(vectors.shape[0], -1, 3)
    return (flat @ rotation.transpose(1, 2)).reshape(vectors.shape)
