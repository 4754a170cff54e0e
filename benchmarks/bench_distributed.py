"""Tiled estimation on Dask against one process: a synthetic scan written as LAZ tiles.

The scan (a wavy terrain with noise, 10M points; 200k with --quick) is written as a grid of
LAZ files. The same fixed subset of points (one in ``--every``) gets normals twice, in the same
run: by one ``graphfit.estimate_normals`` call with 2 threads on the whole cloud (read from the
tiles into memory), and by ``graphfit.distributed.estimate_cloud`` on a LocalCluster of 2
single-threaded worker processes that read the LAZ files themselves. Printed: both rates and
their ratio, the angle between the two results, each worker's peak RSS against the single
process's, the halo overhead (extra points read and searched per point of a tile), and the
projection of the per-worker rate to a 10^10-point survey.

    python benchmarks/bench_distributed.py           # 10M points (run on a quiet machine)
    python benchmarks/bench_distributed.py --quick   # 200k points, under a minute
"""

import argparse
import resource
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np
import torch

import graphfit
import graphfit.distributed
from graphfit.metrics import angle_errors_deg
from graphfit.nn.precision import PRECISIONS, resolve_precision

from common import print_environment

# Points and tiles per side of the full and the quick scan.
FULL_POINTS, FULL_FILES_PER_SIDE = 10_000_000, 4
QUICK_POINTS, QUICK_FILES_PER_SIDE = 200_000, 2
# Scan extent (metres) and spacing-scale noise, like an aerial survey's ground.
EXTENT_M = 1000.0
NOISE_M = 0.02
# LAS coordinate resolution.
LAS_SCALE_M = 1e-3
# Points per tile of the distributed run (the quick scan uses smaller tiles to have several).
FULL_TILE_POINTS, QUICK_TILE_POINTS = 200_000, 25_000
# One requested normal every this many points by default (the same subset both ways).
DEFAULT_EVERY = 50
QUICK_EVERY = 200
# The survey the README projects to.
SURVEY_POINTS = 10**10
WORKERS = 2
# A first small call loads the shipped model in this process (the workers load theirs in the
# timed run: once each, which the tiled rate includes).
WARM_UP_POINTS = 1000
SEED = 0


def terrain(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points of a wavy terrain over EXTENT_M x EXTENT_M with a little noise."""
    xy = rng.uniform(0.0, EXTENT_M, (count, 2))
    height = 5.0 * np.sin(xy[:, 0] / 37.0) * np.cos(xy[:, 1] / 53.0) + 0.01 * xy[:, 0]
    return np.column_stack([xy, height + rng.normal(0.0, NOISE_M, count)])


def write_tiles(points: np.ndarray, per_side: int, folder: Path) -> list[Path]:
    """The scan as per_side^2 LAZ files, split on a regular grid (points in file order)."""
    cell = np.minimum((points[:, :2] / (EXTENT_M / per_side)).astype(int), per_side - 1)
    number = cell[:, 0] * per_side + cell[:, 1]
    paths = []
    for tile in range(per_side * per_side):
        part = points[number == tile]
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.offsets = part.min(0)
        header.scales = np.full(3, LAS_SCALE_M)
        las = laspy.LasData(header)
        las.x, las.y, las.z = part.T
        path = folder / f"tile_{tile:03d}.laz"
        las.write(str(path), do_compress=True)
        paths.append(path)
    return paths


def read_tiles(paths: list[Path]) -> np.ndarray:
    """The files' points, concatenated in order (what the distributed run numbers)."""
    parts = []
    for path in paths:
        las = laspy.read(str(path))
        parts.append(np.column_stack([las.x, las.y, las.z]))
    return np.concatenate(parts)


def peak_rss_mb() -> float:
    """This process's peak resident memory (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200k points, for a smoke test")
    parser.add_argument("--every", type=int, help="one normal every this many points")
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="the network's arithmetic, both ways (bfloat16 results depend on how patches are "
        "batched, so tiles match one call to the bit in float32 only); default auto",
    )
    args = parser.parse_args()
    count = QUICK_POINTS if args.quick else FULL_POINTS
    per_side = QUICK_FILES_PER_SIDE if args.quick else FULL_FILES_PER_SIDE
    tile_points = QUICK_TILE_POINTS if args.quick else FULL_TILE_POINTS
    every = args.every or (QUICK_EVERY if args.quick else DEFAULT_EVERY)
    print_environment(torch.float32)
    from dask.distributed import Client, LocalCluster

    # The workers start first, from a small process, so that their peak RSS is their own.
    with (
        LocalCluster(n_workers=WORKERS, threads_per_worker=1, dashboard_address=":0") as cluster,
        Client(cluster) as client,
        tempfile.TemporaryDirectory(prefix="bench-distributed-") as folder,
    ):
        rng = np.random.default_rng(SEED)
        paths = write_tiles(terrain(count, rng), per_side, Path(folder))
        subset = np.sort(rng.choice(count, count // every, replace=False))
        print(
            f"scan: {count:,} points in {len(paths)} LAZ files; {len(subset):,} normals "
            f"(one in {every}); tiles of {tile_points:,} points; precision {args.precision} "
            f"({resolve_precision('bench', args.precision)} here)"
        )
        started = time.perf_counter()
        # progress=True prints the run's summary line (its halo overhead included)
        tiled = graphfit.distributed.estimate_cloud(
            paths, indices=subset, client=client, tile_points=tile_points, progress=True,
            work_dir=Path(folder) / "work", precision=args.precision,
        )  # fmt: skip
        tiled_s = time.perf_counter() - started
        worker_rss = client.run(peak_rss_mb)
        points = read_tiles(paths)
        graphfit.estimate_normals(points[:WARM_UP_POINTS], indices=[0], progress=False)  # loads
        started = time.perf_counter()
        single = graphfit.estimate_normals(points, indices=subset, num_threads=WORKERS,
                                           progress=False, precision=args.precision)  # fmt: skip
        single_s = time.perf_counter() - started
        single_rss = peak_rss_mb()
    single_rate, tiled_rate = len(subset) / single_s, len(subset) / tiled_s
    errors = angle_errors_deg(tiled, single)
    print(f"single process, {WORKERS} threads: {single_s:.1f} s, {single_rate:,.0f} normals/s, "
          f"peak RSS {single_rss:,.0f} MB (the whole cloud in memory)")  # fmt: skip
    print(f"LocalCluster, {WORKERS} workers x 1 thread: {tiled_s:.1f} s, {tiled_rate:,.0f} "
          f"normals/s; peak RSS per worker: "
          + ", ".join(f"{rss:,.0f} MB" for rss in worker_rss.values()))  # fmt: skip
    print(f"throughput ratio (tiled / single): {tiled_rate / single_rate:.2f}")
    print(f"angle between the two: mean {errors.mean():.2e}, max {errors.max():.2e} deg, "
          f"{(errors > 1e-4).mean():.2%} above 1e-4")  # fmt: skip
    per_worker = tiled_rate / WORKERS
    print(
        f"projection: {SURVEY_POINTS:.0e} points at {per_worker:,.0f} normals/s per worker "
        f"core: {SURVEY_POINTS / per_worker / 3600:,.0f} core-hours, i.e. "
        f"{SURVEY_POINTS / per_worker / 3600 / 64:,.0f} h on one 64-core machine, "
        f"{SURVEY_POINTS / per_worker / 3600 / 64 / 100:,.1f} h on 100 of them"
    )


if __name__ == "__main__":
    main()
