"""Running a cloud's tiles on Dask: the plan, the tasks, the progress, the assembled result.

The client process plans (a histogram pass over the inputs, run as tasks), picks the patches
once from a sample, submits one task per tile and gathers only small results: paths, counts
and the tiles' result files, which it reads back from the work folder. Points never pass
through the scheduler: every task reads its own.
"""

import contextlib
import functools
import hashlib
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graphfit._version import __version__
from graphfit.distributed.orientation import tile_signs
from graphfit.distributed.sources import Source
from graphfit.distributed.tiles import (
    TileJob,
    TileStats,
    choose_sampling,
    flip_curvatures,
    read_tile_result,
    tile_normals,
)
from graphfit.distributed.tiling import cell_counts, make_grid, plan_tiles, running_sum
from graphfit.inference import DEFAULT_BATCH_SIZE, PRECISIONS
from graphfit.orient import check_orientation

__all__ = [
    "DEFAULT_TILE_POINTS",
    "CloudJob",
    "RunSummary",
    "TileResults",
    "check_options",
    "connected",
    "default_options",
    "remove_work",
    "run_cloud",
    "temporary_folder",
]

#: Points per tile by default. The network runs on a tile's own points only; the halo costs
#: reading and a kd-tree, about 4 sqrt(K / tile_points) of the tile for a surface scan.
DEFAULT_TILE_POINTS = 200_000
# Characters of the job hash that names a work folder.
_KEY_LENGTH = 16
# Tile results kept in memory while a run's are read back (MST looks up neighbouring tiles).
_CACHED_RESULTS = 64


def _require_dask():
    try:
        import dask.distributed
    except ImportError:  # the optional extra
        raise ImportError(
            "graphfit.distributed needs dask.distributed: pip install 'graphfit[distributed]'"
        ) from None
    return dask.distributed


@contextlib.contextmanager
def connected(client, owner: str) -> Iterator:
    """A ``dask.distributed.Client`` for the block: ``client`` itself, a new client of the
    scheduler at ``client`` (an address such as "tcp://host:8786"), for an int a
    ``LocalCluster`` of that many single-threaded worker processes, for None one per core.
    What it started, it closes.

    Raises:
        TypeError, ValueError: ``client`` is none of those, or an int < 1.
    """
    distributed = _require_dask()
    if isinstance(client, distributed.Client):
        yield client
        return
    if isinstance(client, str):
        with distributed.Client(client) as own:
            yield own
        return
    if client is not None and (isinstance(client, bool) or not isinstance(client, int)):
        raise TypeError(
            f"{owner}: expected client as None, a number of local workers, a "
            f"dask.distributed.Client or a scheduler address such as 'tcp://host:8786', got "
            f"{type(client).__name__}"
        )
    if client is not None and client < 1:
        raise ValueError(f"{owner}: expected at least 1 local worker, got client={client}")
    cluster = distributed.LocalCluster(
        n_workers=client or os.cpu_count() or 1,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        silence_logs=logging.ERROR,
    )
    with cluster, distributed.Client(cluster) as own:
        yield own


@dataclass
class RunSummary:
    """What a run did.

    Attributes:
        points: normals computed (or reused).
        tiles: tiles of the run; ``tiles_reused`` of them were done by an earlier run.
        tile_points: the tiles' own points (the cloud's).
        region_points: points read and searched by the tiles, halos and retries included.
        recomputed: points whose first halo was too narrow.
        seconds: wall time.
        outputs: the files written (:func:`graphfit.distributed.estimate_files`).
    """

    points: int = 0
    tiles: int = 0
    tiles_reused: int = 0
    tile_points: int = 0
    region_points: int = 0
    recomputed: int = 0
    seconds: float = 0.0
    outputs: list[Path] = field(default_factory=list)

    @property
    def halo_overhead(self) -> float:
        """Extra points read and searched per point of a tile (halos, and wider halos for the
        points that needed one): region_points / tile_points - 1."""
        return self.region_points / self.tile_points - 1 if self.tile_points else 0.0

    def add(self, other: "RunSummary") -> None:
        """Adds ``other``'s counts (and outputs) to these."""
        self.points += other.points
        self.tiles += other.tiles
        self.tiles_reused += other.tiles_reused
        self.tile_points += other.tile_points
        self.region_points += other.region_points
        self.recomputed += other.recomputed
        self.seconds += other.seconds
        self.outputs += other.outputs

    def line(self) -> str:
        """The one-line summary: points, tiles, seconds, normals/s, halo overhead."""
        rate = self.points / self.seconds if self.seconds else 0.0
        return (
            f"graphfit.distributed: {self.points:,} points, {self.tiles} tiles "
            f"({self.tiles_reused} reused), {self.seconds:.1f} s, {rate:,.0f} normals/s, "
            f"halo overhead {self.halo_overhead:.2f}, {self.recomputed:,} points recomputed"
        )


@dataclass(frozen=True)
class CloudJob:
    """One cloud to run: its files, the options of every tile, where the tiles go.

    Attributes:
        sources: the cloud's files, in the order that numbers its points.
        tile_points: the target points per tile.
        checkpoint: the model's checkpoint path, None for the shipped one.
        patch_neighbors: as in :func:`graphfit.estimate_normals`.
        options: the other keyword arguments of :func:`graphfit.estimate_normals` for a tile.
        orient: None, "viewpoint" (in ``options``, exact per point) or "mst" (across tiles).
        wanted: a sorted .npy file of the cloud indices whose normals are wanted, None for all.
        work_dir: the folder of the per-tile results (the run's key is appended).
    """

    sources: tuple[Source, ...]
    tile_points: int
    checkpoint: str | None
    patch_neighbors: int | str
    options: dict
    orient: str | None
    wanted: str | None
    work_dir: Path

    def key(self) -> str:
        """A hash of everything the tiles' results depend on, so that a rerun reuses only
        results of the same inputs, model and options."""
        checkpoint = self.checkpoint
        signature = None if checkpoint is None else os.stat(checkpoint).st_mtime_ns
        described = repr(
            (
                __version__,
                [(s.path, s.signature) for s in self.sources],
                self.tile_points,
                (checkpoint, signature),
                self.patch_neighbors,
                sorted(self.options.items()),
                self.orient,
                None if self.wanted is None else _file_digest(self.wanted),
            )
        )
        return hashlib.sha256(described.encode()).hexdigest()[:_KEY_LENGTH]


def _file_digest(path: str) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def check_options(
    owner: str, *, tile_points, batch_size, orient, viewpoint, direction, precision
) -> None:
    """The errors of the options that only the tiles would otherwise meet, with the messages
    of :func:`graphfit.estimate_normals` (:func:`graphfit.orient.check_orientation`).

    Raises:
        TypeError, ValueError: naming the argument and the value received.
    """
    if isinstance(tile_points, bool) or not isinstance(tile_points, int) or tile_points < 1:
        raise ValueError(f"{owner}: expected tile_points as an int >= 1, got {tile_points!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"{owner}: expected batch_size >= 1, got {batch_size!r}")
    if orient == "viewpoint" and viewpoint is None:
        raise ValueError(f"{owner}: orient='viewpoint' needs viewpoint=(x, y, z), got None")
    if viewpoint is not None and np.shape(viewpoint) != (3,):
        raise ValueError(
            f"{owner}: expected one viewpoint of shape (3,) (tiles take no per-point "
            f"viewpoints), got shape {np.shape(viewpoint)}"
        )
    check_orientation(orient, viewpoint, direction, 1, name="orient", owner=owner)
    if precision not in PRECISIONS:
        raise ValueError(f"{owner}: expected precision in {PRECISIONS}, got {precision!r}")


def default_options(
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    precision: str = "float32",
    return_curvatures: bool = False,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
) -> dict:
    """The keyword arguments of :func:`graphfit.estimate_normals` that every tile gets (the
    orientation ones are applied by the tile itself, see :mod:`graphfit.distributed.tiles`)."""
    options = {
        "batch_size": batch_size,
        "num_threads": num_threads,
        "precision": precision,
        "return_curvatures": return_curvatures,
    }
    if orient is not None:
        options["orient"] = orient
    if viewpoint is not None:
        options["viewpoint"] = tuple(float(v) for v in viewpoint)
    if direction is not None:
        options["direction"] = tuple(float(v) for v in direction)
    return options


def _run_tile(job: TileJob) -> TileStats:
    """The task of one tile (``tile_normals`` looked up at run time, so a test can wrap it in
    a worker)."""
    return tile_normals(job)


def run_cloud(client, job: CloudJob, progress: bool, owner: str):
    """Runs every tile of ``job`` on ``client`` (skipping those a previous run finished).

    Returns:
        ``(results, summary, total)``: the tiles' :class:`TileResults`, the
        :class:`RunSummary` and the cloud's number of points.
    """
    started = time.perf_counter()
    sources = list(job.sources)
    total_points = sum(source.count for source in sources)
    if total_points == 0:
        return TileResults([]), RunSummary(seconds=time.perf_counter() - started), 0
    grid = make_grid(sources, job.tile_points)
    histograms = client.map(cell_counts, sources, grid=grid, pure=False)
    total = None  # the sum, source after source in order: the single call's mean exactly
    for source in sources:
        total = client.submit(running_sum, source, total, pure=False)
    counts = np.sum(client.gather(histograms), axis=0)
    centre = total.result() / total_points
    tiles = plan_tiles(counts, grid, job.tile_points)
    folder = job.work_dir / job.key()
    folder.mkdir(parents=True, exist_ok=True)
    sampling, halo = client.submit(
        choose_sampling,
        job.sources,
        grid,
        tiles,
        job.checkpoint,
        job.patch_neighbors,
        bool(job.options.get("return_curvatures", False)),
        pure=False,
    ).result()
    jobs = [
        TileJob(
            job.sources,
            grid,
            tile,
            halo,
            sampling,
            job.checkpoint,
            job.options,
            mst=job.orient == "mst",
            result=str(folder / f"tile-{tile.number:06d}.npz"),
            wanted=job.wanted,
            centre=tuple(map(float, centre)),
        )
        for tile in tiles
    ]
    futures = client.map(_run_tile, jobs, pure=False)
    summary = RunSummary(tiles=len(tiles))
    try:
        for stats in _progress(client, futures, progress, owner):
            summary.points += stats.points
            summary.tile_points += stats.tile_points
            summary.region_points += stats.region_points
            summary.recomputed += stats.recomputed
            summary.tiles_reused += stats.reused
    except BaseException:
        client.cancel(futures)
        raise
    results = TileResults([tile_job.result for tile_job in jobs])
    if job.orient == "mst":
        cell_tiles = np.full(counts.shape[0], -1, dtype=np.int64)
        cells = cell_tiles.reshape(grid.shape)
        for tile in tiles:
            cells[tuple(slice(lo, hi) for lo, hi in zip(tile.lower, tile.upper, strict=True))] = (
                tile.number
            )
        results.signs = tile_signs(results, cell_tiles, job.options.get("direction"))
    summary.seconds = time.perf_counter() - started
    return results, summary, total_points


class TileResults:
    """The result files of a run's tiles (:func:`graphfit.distributed.tiles.tile_normals`), read
    back one at a time with the last few kept, so that gathering a cloud's normals holds a few
    tiles, not the cloud.

    Attributes:
        paths: the files, in tile order.
        signs: (T,) +-1 per tile, from MST orientation across tiles (all 1 otherwise).
    """

    def __init__(self, paths: list[str]) -> None:
        self.paths = paths
        self.signs = np.ones(len(paths))
        self._read = functools.lru_cache(maxsize=_CACHED_RESULTS)(read_tile_result)

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, tile: int) -> dict:
        """Tile ``tile``'s arrays as it wrote them (not to be changed in place)."""
        return self._read(self.paths[tile])

    def __iter__(self) -> Iterator[dict]:
        """Every tile's arrays, in order, with its sign applied to normals and curvatures."""
        for tile, sign in enumerate(self.signs):
            result = dict(self[tile])
            if sign < 0:
                result["normals"] = -result["normals"]
                flipped = np.ones(len(result["normals"]), dtype=bool)
                result["curvatures"] = flip_curvatures(result["curvatures"], flipped)
            yield result


def _progress(client, futures, progress: bool, owner: str) -> Iterator[TileStats]:
    """Each tile's stats as it completes, with a progress bar over tiles if asked."""
    distributed = _require_dask()
    done = distributed.as_completed(futures, with_results=True)
    if progress:
        from tqdm import tqdm

        done = tqdm(done, total=len(futures), desc=owner, unit="tile")
    for _, stats in done:
        yield stats


def remove_work(folder: Path) -> None:
    """Removes a finished run's work folder (its tiles are assembled)."""
    shutil.rmtree(folder, ignore_errors=True)


def temporary_folder(parent: str | os.PathLike[str] | None) -> Path:
    """A new folder for a run's files, in ``parent`` (default: the system's temporary one)."""
    return Path(tempfile.mkdtemp(prefix="graphfit-distributed-", dir=parent))
