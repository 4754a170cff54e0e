"""Random training patches with their ground truth, from a list of PCPNet-format shapes.

:class:`PatchSampler` reads the shapes once and makes patches exactly as inference does
(:func:`graphfit.data.make_patches`); :class:`PatchBatch` is what a training step consumes.
"""

import os
from collections.abc import Callable, Sequence
from typing import NamedTuple, TypeAlias

import torch
from torch import Tensor

from graphfit.data.patches import PatchSampling, make_patches, to_patch_frame
from graphfit.data.pcpnet import read_shape
from graphfit.ops import KDTree

__all__ = ["PatchBatch", "PatchSampler", "SamplingChoice"]

#: The patches of a sampler's shapes: one PatchSampling for all, or a function choosing each
#: shape's from its kd-tree (e.g. by its noise level, as inference does).
SamplingChoice: TypeAlias = PatchSampling | Callable[[KDTree], PatchSampling]


class PatchBatch(NamedTuple):
    """Model inputs and ground truth for B patches, all in each patch's frame.

    Attributes:
        points: (B, P, 3) float32 patch points (see :func:`graphfit.data.make_patches`).
        gt_normal: (B, 3) float32 ground-truth normal of the query point, in the patch frame.
        gt_neighbor_normals: (B, P, 3) float32 ground-truth normals of the patch points.
        rotation: (B, 3, 3) float32 patch frames: world vector = rotation @ patch vector.
        shape_index: (B,) int64 index of the patch's shape in the sampler's list.
        point_index: (B,) int64 index of the query point in its shape.
    """

    points: Tensor
    gt_normal: Tensor
    gt_neighbor_normals: Tensor
    rotation: Tensor
    shape_index: Tensor
    point_index: Tensor

    def to(self, device: torch.device | str) -> "PatchBatch":
        """The batch with every tensor on ``device``."""
        return PatchBatch(*(tensor.to(device) for tensor in self))


class PatchSampler:
    """Random training patches from a list of PCPNet shapes, driven by an explicit generator.

    The shapes are read once and a float32 :class:`graphfit.ops.KDTree` is built per shape once.
    Each patch is a uniformly random (shape, point) pair, so every shape gets the same number of
    patches on average (as in the paper); the patch is made by
    :func:`graphfit.data.make_patches` exactly as at inference, with its shape's sampling.

    Shapes may have patches of different sizes P (a sampling chosen per shape); a batch then
    holds one size: :meth:`sample` draws its first shape uniformly and the others uniformly among
    the shapes of that P, so that each patch's shape is still uniform over all shapes.

    Args:
        root: the dataset folder.
        names: shape names in ``root`` (at least one); each shape needs normals and at least
            its sampling's ``patch_neighbors`` points.
        sampling: the patches, ``points_per_patch`` (P) points from ``patch_neighbors`` (K)
            neighbours: a :class:`PatchSampling` for every shape (e.g.
            ``TrainConfig.sampling``), or a function of a shape's kd-tree returning its own
            (:data:`SamplingChoice`).
        generator: a CPU ``torch.Generator``, the only source of randomness; its state is the
            sampler's state.

    Attributes:
        names: the shape names, as given.
        samplings: each shape's PatchSampling, in the order of ``names``.

    Raises:
        TypeError: ``sampling`` (or what it returns) is not a PatchSampling, ``generator`` not
            a CPU torch.Generator.
        ValueError: no names, a shape without normals, or with fewer than K points; the reader's
            errors for missing or malformed files.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        names: Sequence[str],
        sampling: SamplingChoice,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
            raise TypeError(f"PatchSampler: expected a CPU torch.Generator, got {generator!r}")
        if not names:
            raise ValueError("PatchSampler: expected at least one shape name, got none")
        self.names = list(names)
        self.generator = generator
        choose = sampling if callable(sampling) else None
        if choose is None and not isinstance(sampling, PatchSampling):
            raise TypeError(
                "PatchSampler: expected sampling as a PatchSampling(P, K) or a function of a "
                f"KDTree returning one, got {type(sampling).__name__}"
            )
        self._trees: list[KDTree] = []
        self.samplings: list[PatchSampling] = []
        normals: list[Tensor] = []
        self._eval_indices: list[Tensor | None] = []
        for name in self.names:
            shape = read_shape(root, name)
            if shape.normals is None:
                raise ValueError(
                    f"PatchSampler: shape {name!r} in {root} has no normals ({name}.normals), "
                    "which training needs as ground truth"
                )
            tree = KDTree(torch.from_numpy(shape.points))
            chosen = sampling if choose is None else choose(tree)
            if not isinstance(chosen, PatchSampling):
                raise TypeError(
                    "PatchSampler: expected the sampling function to return a "
                    f"PatchSampling(P, K), got {type(chosen).__name__} for shape {name!r}"
                )
            if len(shape.points) < chosen.patch_neighbors:
                raise ValueError(
                    f"PatchSampler: expected shapes of at least patch_neighbors = "
                    f"{chosen.patch_neighbors} points, got {len(shape.points)} in shape {name!r}"
                )
            self._trees.append(tree)
            self.samplings.append(chosen)
            normals.append(torch.from_numpy(shape.normals))
            indices = shape.eval_indices
            self._eval_indices.append(None if indices is None else torch.from_numpy(indices))
        # All normals in one tensor, so that the ground truth of a batch is one gather.
        self._normals = torch.cat(normals)  # (sum N, 3)
        self._counts = torch.tensor([len(n) for n in normals])  # (S,) points per shape
        self._offsets = self._counts.cumsum(0) - self._counts  # (S,) first row of each shape
        sizes = torch.tensor([chosen.points_per_patch for chosen in self.samplings])
        # The shapes of each patch size P, in shape order.
        self._shapes_of_size = {
            int(size): (sizes == size).nonzero()[:, 0] for size in sizes.unique()
        }

    def __len__(self) -> int:
        """Number of shapes."""
        return len(self.names)

    def sample(self, batch_size: int) -> PatchBatch:
        """Draws ``batch_size`` uniformly random (shape, point) pairs and makes their patches
        (of one size P: see the class docstring)."""
        shape_index = torch.randint(len(self.names), (batch_size,), generator=self.generator)
        if len(self._shapes_of_size) > 1:
            same_size = self._shapes_of_size[self.samplings[shape_index[0]].points_per_patch]
            others = torch.randint(len(same_size), (batch_size - 1,), generator=self.generator)
            shape_index[1:] = same_size[others]
        uniform = torch.rand(batch_size, generator=self.generator, dtype=torch.float64)
        sizes = self._counts[shape_index].double()
        # u < 1, but u * N can round up to N in float64: clamp to the last point.
        point_index = torch.minimum(uniform * sizes, sizes - 1).long()
        return self.patches(shape_index, point_index)

    def fixed_patches(self, count: int) -> list[PatchBatch]:
        """A fixed set of ``count`` patches (e.g. for validation), spread equally over shapes:
        one batch per patch size P, in increasing P (one batch when all shapes share P).

        Patch i belongs to shape ``i % len(self)``; its query is drawn from the shape's
        evaluation points (``.pidx``) if it has them, else from all points, without repetition
        while the shape has enough candidates.
        """
        shape_index = torch.arange(count) % len(self.names)
        point_index = torch.empty(count, dtype=torch.int64)
        for shape in range(min(count, len(self.names))):
            rows = (shape_index == shape).nonzero()[:, 0]
            candidates = self._eval_indices[shape]
            available = int(self._counts[shape]) if candidates is None else len(candidates)
            if len(rows) <= available:
                picks = torch.randperm(available, generator=self.generator)[: len(rows)]
            else:
                picks = torch.randint(available, (len(rows),), generator=self.generator)
            point_index[rows] = picks if candidates is None else candidates[picks]
        batches = []
        for shapes in self._shapes_of_size.values():
            rows = torch.isin(shape_index, shapes).nonzero()[:, 0]
            if len(rows) > 0:
                batches.append(self.patches(shape_index[rows], point_index[rows]))
        return batches

    def patches(self, shape_index: Tensor, point_index: Tensor) -> PatchBatch:
        """Patches and ground truth of given (shape, point) pairs, in the order given.

        Args:
            shape_index: (B,) int64 indices into the sampler's shapes, all of one patch size P.
            point_index: (B,) int64 point indices of the respective shapes.
        """
        if len(shape_index) == 0:
            raise ValueError("PatchSampler: expected at least one (shape, point) pair, got none")
        # One make_patches call per shape present, in shape order; then back to the given order.
        order = torch.argsort(shape_index, stable=True)
        shapes, counts = torch.unique_consecutive(shape_index[order], return_counts=True)
        shapes = shapes.tolist()
        sizes = {self.samplings[shape].points_per_patch for shape in shapes}
        if len(sizes) > 1:
            raise ValueError(
                "PatchSampler: expected shapes of one patch size in a batch, got sizes "
                f"{sorted(sizes)}"
            )
        pieces = [
            make_patches(self._trees[shape], point_index[rows], *self.samplings[shape])
            for shape, rows in zip(shapes, order.split(counts.tolist()), strict=True)
        ]
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(len(order))
        points = torch.cat([piece.points for piece in pieces])[inverse]  # (B, P, 3)
        rotation = torch.cat([piece.rotation for piece in pieces])[inverse]  # (B, 3, 3)
        idx = torch.cat([piece.idx for piece in pieces])[inverse]  # (B, P) shape-local
        offsets = self._offsets[shape_index]  # (B,) rows of the shapes in self._normals
        gt_normal = to_patch_frame(self._normals[point_index + offsets], rotation)
        gt_neighbor_normals = to_patch_frame(self._normals[idx + offsets[:, None]], rotation)
        return PatchBatch(
            points, gt_normal, gt_neighbor_normals, rotation, shape_index, point_index
        )
