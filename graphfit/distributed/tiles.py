"""One tile's normals, on a worker: its points plus a halo, checked point by point.

A tile reads its points and those of a halo around it (:func:`graphfit.distributed.sources.
read_box`), in the cloud's order, so that ties between equal distances break as in one call on
the whole cloud. A point's normal depends only on its K nearest neighbours (the patch support):
they are all inside the read region when the K-th of them found there is closer than the
region's outer boundary; the points where that fails are computed again from a wider halo,
until none does. Results go to one file per tile, written atomically, so a tile is either done
or not, and a rerun skips the done ones.
"""

import functools
import os
from dataclasses import dataclass, field

import numpy as np
import torch

from graphfit.data.patches import PatchSampling
from graphfit.distributed.sources import Source, read_box
from graphfit.distributed.tiling import Grid, Tile
from graphfit.inference import estimate_normals, load_pretrained, patch_sampling
from graphfit.io.atomic import atomic_path
from graphfit.nn import GraphFit
from graphfit.nn.precision import resolve_precision
from graphfit.ops import KDTree
from graphfit.orient import DEFAULT_ORIENTATION_NEIGHBORS, flip_curvatures, orient_normals

__all__ = [
    "ANCHOR_REACH",
    "HALO_GROWTH",
    "HALO_SLACK",
    "ORIENTATION_SAMPLE",
    "SAMPLE_POINTS",
    "TileJob",
    "TileStats",
    "choose_sampling",
    "read_tile_result",
    "tile_normals",
    "worker_model",
]

#: A point's K-th neighbour distance must be below its distance to the region's boundary by
#: this relative margin: the whole-cloud call ranks distances in float32 from another centre.
HALO_SLACK = 1e-4
#: A failed point's halo is regrown to at least this many times the previous one (and at least
#: one grid cell wider).
HALO_GROWTH = 2.0
#: Points the automatic patch choice is made from (whole tiles, at the cloud's density).
SAMPLE_POINTS = 50_000
#: Distance, in units of the tile's largest centred coordinate, beyond which its two anchor
#: points lie (see _estimate): 4 puts them at least 3 tile diameters from every tile point.
ANCHOR_REACH = 4.0
#: Points per tile (with its extremes) that decide the overall sign of MST-oriented tiles.
ORIENTATION_SAMPLE = 256
# The quantile of the sample's K-th neighbour distances that sizes the first halo.
_HALO_QUANTILE = 0.9
# Sample points whose K-th neighbour distance is measured for that.
_HALO_PROBES = 1000
# Seed of the fixed choice of the sample's tiles.
_SAMPLE_SEED = 0


@functools.cache
def worker_model(checkpoint: str | None) -> GraphFit:
    """The inference copy (:meth:`GraphFit.for_inference`) of the model of ``checkpoint``
    (None: the shipped one), made once per process: tasks name the checkpoint, and each worker
    keeps the model it loaded."""
    model = load_pretrained() if checkpoint is None else GraphFit.from_checkpoint(checkpoint)
    return model.for_inference()


@dataclass(frozen=True)
class TileJob:
    """Everything a worker needs for one tile (small: paths and numbers, no points).

    Attributes:
        sources: the cloud's files.
        grid, tile: the tile's cells.
        halo: the first halo's width, in the cloud's units.
        sampling: the patches of every tile (the choice made once for the whole cloud).
        checkpoint: the model's checkpoint path, None for the shipped one.
        options: keyword arguments of :func:`graphfit.estimate_normals` for the tile
            (batch_size, num_threads, precision, return_curvatures, orient="viewpoint" and
            viewpoint).
        mst: orient the tile's normals by MST and record the neighbour pairs it shares with
            other tiles (see :mod:`graphfit.distributed.orientation`).
        result: the tile's result file (``.npz``).
        wanted: a sorted .npy file of the cloud indices whose normals are wanted; None: all.
        centre: the whole cloud's mean (see :func:`tile_normals`).
    """

    sources: tuple[Source, ...]
    grid: Grid
    tile: Tile
    halo: float
    sampling: PatchSampling
    checkpoint: str | None
    options: dict = field(default_factory=dict)
    mst: bool = False
    result: str = ""
    wanted: str | None = None
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TileStats:
    """What a tile cost: ``points`` normals, ``tile_points`` points of its own, ``region_points``
    points read and searched over all rounds (its own, halos included), ``recomputed`` points
    that needed a wider halo, ``reused`` whether the result was already there."""

    points: int
    tile_points: int
    region_points: int
    recomputed: int
    reused: bool


def tile_normals(job: TileJob) -> TileStats:
    """Computes one tile's normals (and curvatures, orientation pairs) into ``job.result``,
    unless that file exists.

    Returns:
        :class:`TileStats`.
    """
    if os.path.exists(job.result):
        with np.load(job.result) as done:
            stats = done["stats"]
        return TileStats(*(int(value) for value in stats), reused=True)
    previous = torch.get_num_threads()
    torch.set_num_threads(job.options.get("num_threads", 1))  # the kd-trees' threads too
    try:
        return _compute(job)
    finally:
        torch.set_num_threads(previous)


def _compute(job: TileJob) -> TileStats:
    """:func:`tile_normals` once it is known that the tile is to be computed."""
    neighbors = job.sampling.patch_neighbors
    halo = job.halo
    pending = None  # cloud indices still to compute; None: those of the tile not read yet
    indices_parts = [np.zeros(0, dtype=np.int64)]
    normal_parts, curvature_parts = [np.zeros((0, 3))], [np.zeros((0, 2))]
    region_points = recomputed = 0
    last_region = None
    while pending is None or pending.size:
        box = job.tile.box(job.grid, halo)
        points, indices = read_box(list(job.sources), box)
        core = np.flatnonzero(job.tile.holds(job.grid.cells(points)))
        if pending is None:
            pending = indices[core][_requested(job, indices[core])]
        else:
            recomputed += pending.size
        region_points += len(points)
        last_region = (points, indices)
        # The least a halo grows by: a cell, so that a halo of 0 (duplicates) grows too.
        growth = max(halo * HALO_GROWTH, job.grid.step)
        if len(points) < neighbors:  # not even one patch: widen and read again
            halo = growth
            continue
        wanted = np.searchsorted(indices, pending)  # region rows of the pending points
        distances = _kth_neighbor_distances(points, wanted, neighbors)
        safe = distances * (1 + HALO_SLACK) < _distance_to_boundary(points[wanted], box)
        if safe.any():
            normals, curvatures = _estimate(points, wanted[safe], job)
            indices_parts.append(pending[safe])
            normal_parts.append(normals)
            curvature_parts.append(curvatures)
        if not safe.all():
            # The K-th neighbour found is no nearer than the true one: a halo that wide holds
            # the whole neighbourhood of every failed point of the tile.
            halo = max(growth, float(distances[~safe].max()) * (1 + HALO_SLACK) * 2)
        pending = pending[~safe]
    order = np.argsort(np.concatenate(indices_parts))
    indices = np.concatenate(indices_parts)[order]
    normals = np.concatenate(normal_parts)[order]
    curvatures = np.concatenate(curvature_parts)[order]
    arrays = {"indices": indices, "normals": normals, "curvatures": curvatures}
    if job.mst and len(indices):
        arrays.update(_mst_within(last_region, indices, normals, curvatures, job))
    arrays["stats"] = np.array([len(indices), job.tile.count, region_points, recomputed])
    with atomic_path(job.result) as temporary:
        np.savez(temporary, **arrays)
    return TileStats(len(indices), job.tile.count, region_points, recomputed, reused=False)


def _requested(job: TileJob, indices: np.ndarray) -> np.ndarray:
    """(n,) bool: which of the sorted cloud ``indices`` are wanted (all if no list)."""
    if job.wanted is None or not len(indices):
        return np.ones(len(indices), dtype=bool)
    wanted = np.load(job.wanted, mmap_mode="r")
    start, stop = np.searchsorted(wanted, [indices[0], indices[-1] + 1])
    return np.isin(indices, np.asarray(wanted[start:stop]), assume_unique=True)


def _kth_neighbor_distances(points: np.ndarray, rows: np.ndarray, neighbors: int) -> np.ndarray:
    """(len(rows),) float64 distance from each point of ``rows`` to its ``neighbors``-th nearest
    neighbour among ``points`` (itself the first)."""
    tree = KDTree(torch.from_numpy(points - points.mean(0)).float())
    nearest = tree.knn(torch.from_numpy(rows), neighbors).idx[:, -1].numpy()
    return np.linalg.norm(points[nearest] - points[rows], axis=1)


def _distance_to_boundary(points: np.ndarray, box) -> np.ndarray:
    """(n,) distance from each point (inside ``box``) to the box's nearest finite side."""
    below = points - np.asarray(box.lower)
    above = np.asarray(box.upper) - points
    return np.minimum(below, above).min(axis=1)


def _estimate(points: np.ndarray, rows: np.ndarray, job: TileJob):
    """Normals (n, 3) and curvatures (n, 2) (zeros unless asked) of ``rows`` of ``points``.

    :func:`graphfit.estimate_normals` centres a cloud on its mean (then scales it by powers of
    two) before rounding it to float32 for its kd-tree and patches. A tile centred on its own
    mean would round differently from the single call, and rounding alone can swap near-equal
    distances (ties of gridded coordinates, the network's feature-space graphs): up to 0.2
    degrees on 0.1% of the points was measured that way. So the tile is given its points
    minus the whole cloud's mean (``job.centre``, the single call's to the last bit), plus two
    anchor points far outside it whose sum cancels theirs: its mean is then that of the whole
    cloud (to 1e-16 of it), its float32 coordinates are the single call's (times a power of
    two), and so are its patches and normals. The anchors are never among a tile point's
    neighbours, nor asked for. Viewpoint and direction orientation use the float64 points.
    """
    options = dict(job.options)
    curvatures_wanted = options.pop("return_curvatures", False)
    viewpoint = options.pop("viewpoint", None)
    options_direction = options.pop("direction", None)
    orient = options.pop("orient", None)
    centred = points - np.asarray(job.centre)
    total = np.add.reduce(centred, axis=0)
    reach = float(np.abs(centred).max()) or 1.0  # 1: every point at the centre, any unit does
    # The anchors are >= ANCHOR_REACH reaches from the origin, so farther from every tile point
    # than any two tile points are from each other.
    distance = 2 * (float(np.abs(total).max()) + ANCHOR_REACH * reach)
    first = np.array([distance, 0.0, 0.0])
    anchored = np.vstack([centred, first, -total - first])
    result = estimate_normals(
        anchored,
        indices=rows,
        model=worker_model(job.checkpoint),
        patch_neighbors=job.sampling,
        progress=False,
        return_curvatures=curvatures_wanted,
        **options,
    )
    normals, curvatures = result if curvatures_wanted else (result, np.zeros((len(rows), 2)))
    if orient in ("viewpoint", "direction"):  # per point: as estimate_normals orients
        oriented = orient_normals(
            points[rows], normals, orient, viewpoint=viewpoint, direction=options_direction
        )
        curvatures = flip_curvatures(curvatures, (oriented * normals).sum(1) < 0)
        normals = oriented
    return normals, curvatures


def _mst_within(region, indices, normals, curvatures, job: TileJob) -> dict:
    """MST orientation of the tile's own points, and the pairs (a tile point, a neighbour of it
    in another tile, the unit offset between them) through which the tiles are made to agree,
    with a sample of the tile's points and its extremes along each axis (for the overall sign
    of the whole cloud's rule)."""
    points, region_indices = region
    requested = _requested(job, region_indices)
    points, region_indices = points[requested], region_indices[requested]
    own = np.isin(region_indices, indices, assume_unique=True)
    rows = np.searchsorted(region_indices, indices)
    direction = job.options.get("direction")
    oriented = orient_normals(points[rows], normals, "mst", direction=direction)
    flipped = (oriented * normals).sum(1) < 0
    normals[:] = oriented
    curvatures[:] = flip_curvatures(curvatures, flipped)
    count = min(DEFAULT_ORIENTATION_NEIGHBORS, len(points))
    tree = KDTree(torch.from_numpy(points - points.mean(0)).float())
    nearest = tree.knn(torch.from_numpy(rows), count).idx[:, 1:].numpy()  # (n, count - 1)
    foreign = ~own[nearest]
    own_position, _ = np.nonzero(foreign)
    others = nearest[foreign]
    offsets = points[others] - points[rows][own_position]
    offsets /= np.maximum(np.linalg.norm(offsets, axis=1, keepdims=True), np.finfo(float).tiny)
    # The points that decide a group of tiles' overall sign: the extremes first (every group
    # keeps them), then a fixed random sample.
    extremes = np.unique(np.concatenate([np.argmin(points[rows], 0), np.argmax(points[rows], 0)]))
    sample = np.random.default_rng(_SAMPLE_SEED).choice(
        len(rows), min(ORIENTATION_SAMPLE, len(rows)), replace=False
    )
    sample = np.concatenate([extremes, sample[~np.isin(sample, extremes)]])
    return {
        "pair_indices": indices[own_position],
        "pair_other_indices": region_indices[others],
        "pair_other_cells": job.grid.flat_cells(points[others]),
        "pair_offsets": offsets,
        "sample_positions": sample,
        "sample_points": points[rows][sample],
    }


def read_tile_result(path: str) -> dict:
    """The arrays a tile wrote (see :func:`tile_normals`)."""
    with np.load(path) as result:
        return {name: result[name] for name in result.files}


def choose_sampling(
    sources: tuple[Source, ...],
    grid: Grid,
    tiles: list[Tile],
    checkpoint: str | None,
    patch_neighbors: int | str,
    return_curvatures: bool,
    precision: str,
) -> tuple[PatchSampling, float, str]:
    """The patches of every tile and the first halo's width, from a sample of the cloud: whole
    tiles chosen at random (a fixed choice) up to :data:`SAMPLE_POINTS` points, at the cloud's
    own density, so the noise level reads as on the whole cloud (all of it when it is small).

    Returns:
        ``(sampling, halo, precision)``: what :func:`graphfit.patch_sampling` chooses on the
        sample for ``patch_neighbors``, the 90th percentile of the sample's K-th neighbour
        distances, and ``precision`` resolved on this worker ("auto": bfloat16 where its CPU
        has it natively, see :func:`graphfit.nn.precision.resolve_precision`).
    """
    order = np.random.default_rng(_SAMPLE_SEED).permutation(len(tiles))
    chosen, total = [], 0
    for position in order:
        chosen.append(tiles[position])
        total += tiles[position].count
        if total >= SAMPLE_POINTS:
            break
    if len(chosen) == len(tiles):
        points, _ = read_box(list(sources), tiles[0].box(grid, np.inf))
    else:
        parts = []
        for tile in chosen:
            region, _ = read_box(list(sources), tile.box(grid, 0.0))
            parts.append(region[tile.holds(grid.cells(region))])
        points = np.concatenate(parts)
    model = worker_model(checkpoint)
    sampling = patch_sampling(
        points, model=model, patch_neighbors=patch_neighbors, return_curvatures=return_curvatures
    )
    probes = np.random.default_rng(_SAMPLE_SEED).choice(
        len(points), min(_HALO_PROBES, len(points)), replace=False
    )
    distances = _kth_neighbor_distances(points, probes, sampling.patch_neighbors)
    resolved = resolve_precision("graphfit.distributed", precision)
    return sampling, float(np.quantile(distances, _HALO_QUANTILE)), resolved
