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

from graphfit import __version__
from graphfit.distributed.orientation import tile_signs
from graphfit.distributed.sources import Source
from graphfit.distributed.tiles import (
    TileJob,
    TileStats,
    choose_sampling,
    read_tile_result,
    tile_normals,
)
from graphfit.distributed.tiling import cell_counts, make_grid, plan_tiles, running_sum
from graphfit.inference import ALL_SUPPORT_PASSES, DEFAULT_BATCH_SIZE
from graphfit.nn.precision import resolve_precision
from graphfit.orient import check_orientation, flip_curvatures
from graphfit.validation import as_int, check_at_least

__all__ = [
    "DEFAULT_TILE_POINTS",
    "CloudJob",
    "CloudRun",
    "RunSummary",
    "TileResults",
    "check_options",
    "connected",
    "default_options",
    "remove_work",
    "run_cloud",
    "temporary_folder",
    "wait_for_tiles",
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
) -> tuple[int, int]:
    """The errors of the options that only the tiles would otherwise meet, with the messages
    of :func:`graphfit.estimate_normals` (:func:`graphfit.orient.check_orientation`).

    Returns:
        ``tile_points`` and ``batch_size`` as Python ints (numpy integers and 0-d tensors
        converted, so that a run's tile keys do not depend on the type a caller passed).

    Raises:
        TypeError, ValueError: naming the argument and the value received.
    """
    tile_points = as_int(tile_points, "tile_points", owner)
    batch_size = as_int(batch_size, "batch_size", owner)
    check_at_least(owner, "tile_points", tile_points, 1)
    check_at_least(owner, "batch_size", batch_size, 1)
    if orient == "viewpoint" and viewpoint is None:
        raise ValueError(f"{owner}: orient='viewpoint' needs viewpoint=(x, y, z), got None")
    if viewpoint is not None and np.shape(viewpoint) != (3,):
        raise ValueError(
            f"{owner}: expected one viewpoint of shape (3,) (per-point viewpoints: "
            f"graphfit.distributed.estimate_normals), got shape {np.shape(viewpoint)}"
        )
    check_orientation(orient, viewpoint, direction, 1, name="orient", owner=owner)
    resolve_precision(owner, precision)
    return tile_points, batch_size


def default_options(
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    precision: str = "auto",
    return_curvatures: bool = False,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
) -> dict:
    """The keyword arguments of :func:`graphfit.estimate_normals` that every tile gets (the
    orientation ones are applied by the tile itself, see :mod:`graphfit.distributed.tiles`);
    ``support_passes`` is always the default, named so that the tiles' results key holds it;
    ``frame_flips`` is the default too, left unnamed (one flip, as before it existed)."""
    options = {
        "batch_size": batch_size,
        "num_threads": num_threads,
        "precision": precision,
        "return_curvatures": return_curvatures,
        "support_passes": ALL_SUPPORT_PASSES,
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


class CloudRun:
    """One cloud's run in stages, so that the tasks of several clouds (files) share the cluster:
    :meth:`submit_plan` (the histogram and mean passes), :meth:`submit_sampling` (the tiles and
    the patch choice), :meth:`submit_tiles`, then :func:`wait_for_tiles` over all runs and
    :meth:`finish`. Each stage waits only for what the one before submitted.

    Attributes:
        job: the :class:`CloudJob`.
        error: the OSError or ValueError a task of the run raised, None if none did.
    """

    def __init__(self, client, job: CloudJob) -> None:
        self.client, self.job = client, job
        self.started = time.perf_counter()
        self.total_points = sum(source.count for source in job.sources)
        self.futures: list = []
        self.summary = RunSummary()
        self.error: BaseException | None = None
        self._paths: list[str] = []

    def submit_plan(self) -> None:
        """Submits the histogram of every source and the chain of sums that gives the mean."""
        if not self.total_points:
            return
        sources = list(self.job.sources)
        self.grid = make_grid(sources, self.job.tile_points)
        self._histograms = self.client.map(cell_counts, sources, grid=self.grid, pure=False)
        self._total = None  # the sum, source after source in order: the single call's mean
        for source in sources:
            self._total = self.client.submit(running_sum, source, self._total, pure=False)

    def submit_sampling(self) -> None:
        """Plans the tiles (waits for the histograms) and submits the patch choice."""
        if not self.total_points:
            return
        self.counts = np.sum(self.client.gather(self._histograms), axis=0)
        self.centre = self._total.result() / self.total_points
        self.tiles = plan_tiles(self.counts, self.grid, self.job.tile_points)
        self.folder = self.job.work_dir / self.job.key()
        self.folder.mkdir(parents=True, exist_ok=True)
        curvatures = bool(self.job.options.get("return_curvatures", False))
        self._sampling = self.client.submit(
            choose_sampling, self.job.sources, self.grid, self.tiles, self.job.checkpoint,
            self.job.patch_neighbors, curvatures, self.job.options["precision"], pure=False,
        )  # fmt: skip

    def submit_tiles(self) -> None:
        """Submits one task per tile (waits for the patch choice)."""
        if not self.total_points:
            return
        sampling, halo, precision = self._sampling.result()
        job = self.job
        # "auto" as one worker resolved it, for every tile: the same arithmetic everywhere.
        options = {**job.options, "precision": precision}
        jobs = [
            TileJob(
                job.sources,
                self.grid,
                tile,
                halo,
                sampling,
                job.checkpoint,
                options,
                mst=job.orient == "mst",
                result=str(self.folder / f"tile-{tile.number:06d}.npz"),
                wanted=job.wanted,
                centre=tuple(map(float, self.centre)),
            )  # fmt: skip
            for tile in self.tiles
        ]
        self._paths = [tile_job.result for tile_job in jobs]
        self.summary.tiles = len(jobs)
        self.futures = self.client.map(_run_tile, jobs, pure=False)

    def finish(self) -> tuple["TileResults", RunSummary, int]:
        """``(results, summary, total)`` once every tile is done: the tiles'
        :class:`TileResults` (with their MST signs), the :class:`RunSummary`, the points.

        Raises:
            ValueError: if the tiles did not compute every requested point (a LAS header
                whose bounds do not hold all its points hides them from the tiles' reads):
                never a result with normals missing.
        """
        wanted = self.job.wanted
        expected = self.total_points if wanted is None else len(np.load(wanted, mmap_mode="r"))
        if self.summary.points != expected:
            names = ", ".join(source.path for source in self.job.sources)
            raise ValueError(
                f"graphfit.distributed: the tiles computed {self.summary.points:,} of the "
                f"{expected:,} points of {names}: do the files' header bounds hold all their "
                "points?"
            )
        results = TileResults(self._paths)
        if self.job.orient == "mst" and self._paths:
            cell_tiles = np.full(self.counts.shape[0], -1, dtype=np.int64)
            cells = cell_tiles.reshape(self.grid.shape)
            for tile in self.tiles:
                box = tuple(slice(lo, hi) for lo, hi in zip(tile.lower, tile.upper, strict=True))
                cells[box] = tile.number
            results.signs = tile_signs(results, cell_tiles, self.job.options.get("direction"))
        self.summary.seconds = time.perf_counter() - self.started
        return results, self.summary, self.total_points


def wait_for_tiles(client, runs: list[CloudRun], progress: bool, owner: str) -> None:
    """Waits for the tiles of all ``runs``, with one progress bar over them, adding each tile's
    stats to its run's summary. A tile that raises an OSError or ValueError (an input that
    cannot be read) stops its own run (``run.error``); any other error stops them all."""
    distributed = _require_dask()
    owners = {future.key: run for run in runs for future in run.futures}
    futures = [future for run in runs for future in run.futures]
    done = distributed.as_completed(futures)
    if progress:
        from tqdm import tqdm

        done = tqdm(done, total=len(futures), desc=owner, unit="tile")
    try:
        for future in done:
            run = owners[future.key]
            if future.status == "error":
                error = future.exception()
                if not isinstance(error, OSError | ValueError):
                    raise error
                run.error = run.error or error
                client.cancel(run.futures)
            elif future.status == "finished":
                stats = future.result()
                run.summary.points += stats.points
                run.summary.tile_points += stats.tile_points
                run.summary.region_points += stats.region_points
                run.summary.recomputed += stats.recomputed
                run.summary.tiles_reused += stats.reused
    except BaseException:
        client.cancel(futures)
        raise


def run_cloud(client, job: CloudJob, progress: bool, owner: str):
    """Runs every tile of ``job`` on ``client`` (skipping those a previous run finished).

    Returns:
        ``(results, summary, total)``: see :meth:`CloudRun.finish`.

    Raises:
        the first error of a task.
    """
    run = CloudRun(client, job)
    run.submit_plan()
    run.submit_sampling()
    run.submit_tiles()
    wait_for_tiles(client, [run], progress, owner)
    if run.error is not None:
        raise run.error
    return run.finish()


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


def remove_work(folder: Path) -> None:
    """Removes a finished run's work folder (its tiles are assembled)."""
    shutil.rmtree(folder, ignore_errors=True)


def temporary_folder(parent: str | os.PathLike[str] | None) -> Path:
    """A new folder for a run's files, in ``parent`` (default: the system's temporary one)."""
    return Path(tempfile.mkdtemp(prefix="graphfit-distributed-", dir=parent))
