"""Splitting a cloud into spatial tiles of about a target number of points.

One pass over the points counts them on a regular grid of cells (:func:`cell_counts`, one
histogram per source, added up; :func:`running_sum` gives the cloud's mean); the grid is then
split like a kd-tree, each box along its longest side at the median of its points, until every
box holds at most the target (:func:`plan_tiles`). A point belongs to the tile whose box of
cells holds its cell, so every point is in exactly one tile whatever rounding its coordinates
had. The outermost sides of the outer tiles are open, so points on the cloud's hull never look
close to a tile's border.
"""

import math
from dataclasses import dataclass

import numpy as np

from graphfit.distributed.sources import Box, Source, iterate_chunks

__all__ = [
    "CELLS_PER_TILE",
    "MAX_CELLS",
    "Grid",
    "Tile",
    "cell_counts",
    "make_grid",
    "plan_tiles",
    "running_sum",
]

#: Histogram cells per expected tile: the median splits land within about 1/this of a tile.
CELLS_PER_TILE = 64
#: At most this many histogram cells (int64 counts: 32 MB), whatever the scan's size.
MAX_CELLS = 1 << 22
# Relative to the longest side: thinner sides are flat (one cell); cells are this much longer
# than the extent over their number, so that the upper bound falls inside the grid.
_FLAT = 1e-9


@dataclass(frozen=True)
class Grid:
    """A regular grid of ``shape`` cells of ``size`` from ``origin`` (all (3,) tuples)."""

    origin: tuple[float, float, float]
    size: tuple[float, float, float]
    shape: tuple[int, int, int]

    def cells(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) int64 cell coordinates of ``points`` (n, 3), clipped into the grid."""
        position = (points - np.asarray(self.origin)) / np.asarray(self.size)
        return np.clip(np.floor(position), 0, np.asarray(self.shape) - 1).astype(np.int64)

    @property
    def step(self) -> float:
        """The smallest side of a cell, over the axes split into several (1 if none is)."""
        sides = [size for size, count in zip(self.size, self.shape, strict=True) if count > 1]
        return min(sides, default=1.0)

    def flat_cells(self, points: np.ndarray) -> np.ndarray:
        """(n,) int64 flat (C-order) cell numbers of ``points``."""
        return np.ravel_multi_index(tuple(self.cells(points).T), self.shape)


@dataclass(frozen=True)
class Tile:
    """The points whose cells lie in ``lower <= cell < upper`` (per axis), ``count`` of them."""

    number: int
    lower: tuple[int, int, int]
    upper: tuple[int, int, int]
    count: int

    def holds(self, cells: np.ndarray) -> np.ndarray:
        """(n,) bool: which cells (n, 3) are the tile's."""
        return np.all((cells >= self.lower) & (cells < self.upper), axis=1)

    def box(self, grid: Grid, halo: float) -> Box:
        """The tile's region widened by ``halo`` on every side; open (infinite) on the sides
        where the tile reaches the grid's edge."""
        origin, size = np.asarray(grid.origin), np.asarray(grid.size)
        lower = origin + np.asarray(self.lower) * size - halo
        upper = origin + np.asarray(self.upper) * size + halo
        lower[np.asarray(self.lower) == 0] = -np.inf
        upper[np.asarray(self.upper) == np.asarray(grid.shape)] = np.inf
        return Box(tuple(map(float, lower)), tuple(map(float, upper)))


def make_grid(sources: list[Source], tile_points: int) -> Grid:
    """The histogram grid over the bounds of ``sources``: about :data:`CELLS_PER_TILE` cells per
    expected tile (at most :data:`MAX_CELLS`), as close to cubic cells as the extent allows."""
    counted = [source for source in sources if source.count]
    lower = np.min([source.lower for source in counted], axis=0)
    upper = np.max([source.upper for source in counted], axis=0)
    extent = np.maximum(upper - lower, 0.0)
    count = sum(source.count for source in counted)
    cells = min(MAX_CELLS, max(1, math.ceil(count / tile_points)) * CELLS_PER_TILE)
    longest = float(extent.max())
    if longest == 0.0:  # every point the same: one cell
        return Grid(tuple(map(float, lower)), (1.0, 1.0, 1.0), (1, 1, 1))
    # Cubic cells of side s: prod(extent / s) = cells; flat axes get one cell.
    thick = extent > longest * _FLAT
    side = (np.prod(extent[thick]) / cells) ** (1.0 / thick.sum())
    shape = np.where(thick, np.maximum(1, np.round(extent / side)), 1).astype(np.int64)
    size = np.where(thick, extent / shape * (1 + _FLAT), 1.0)
    return Grid(tuple(map(float, lower)), tuple(map(float, size)), tuple(map(int, shape)))


def cell_counts(source: Source, grid: Grid) -> np.ndarray:
    """(prod(grid.shape),) int64: how many points of ``source`` fall in each cell."""
    counts = np.zeros(int(np.prod(grid.shape)), dtype=np.int64)
    for _, points in iterate_chunks(source):
        counts += np.bincount(grid.flat_cells(points), minlength=counts.shape[0])
    return counts


def running_sum(source: Source, previous: np.ndarray | None = None) -> np.ndarray:
    """(3,) float64: ``previous`` (the sum of the sources before, None for none) plus the
    points of ``source``, added row after row as numpy's ``points.mean(0)`` adds them, so that
    a chain of these over a cloud's sources gives the single call's mean to the last bit."""
    total = np.zeros(3) if previous is None else previous
    for _, points in iterate_chunks(source):
        total = np.add.reduce(np.vstack([total[None], points]), axis=0)
    return total


def plan_tiles(counts: np.ndarray, grid: Grid, tile_points: int) -> list[Tile]:
    """Tiles of at most ``tile_points`` points (more only where one cell holds more), from the
    cell ``counts`` of the whole cloud: boxes split along their longest side at the median.

    Args:
        counts: (prod(grid.shape),) points per cell.
        grid: the grid of ``counts``.
        tile_points: the target, >= 1.

    Returns:
        The tiles that hold points, numbered 0, 1, ... in the order of the splits.
    """
    volume = counts.reshape(grid.shape)
    size = np.asarray(grid.size)
    boxes = [(np.zeros(3, dtype=np.int64), np.asarray(grid.shape, dtype=np.int64))]
    leaves = []
    while boxes:
        lower, upper = boxes.pop()
        part = volume[lower[0] : upper[0], lower[1] : upper[1], lower[2] : upper[2]]
        total = int(part.sum())
        if total == 0:
            continue
        widths = (upper - lower) * size * (upper - lower > 1)
        if total <= tile_points or not widths.any():
            leaves.append((lower, upper, total))
            continue
        axis = int(np.argmax(widths))
        others = tuple(d for d in range(3) if d != axis)
        cumulative = np.cumsum(part.sum(axis=others))[:-1]  # points below each inner boundary
        cut = int(np.argmin(np.abs(cumulative - total / 2))) + 1
        below, above = upper.copy(), lower.copy()
        below[axis] = above[axis] = lower[axis] + cut
        boxes.extend([(above, upper), (lower, below)])
    return [
        Tile(number, tuple(map(int, lower)), tuple(map(int, upper)), total)
        for number, (lower, upper, total) in enumerate(leaves)
    ]
