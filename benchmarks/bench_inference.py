"""End-to-end CPU inference: points per second and peak memory of graphfit.estimate_normals
with the shipped model, against the same model and weights on the pure-PyTorch reference
operators, and the network's achieved GFLOP/s next to this machine's float32 matmul rate.

    python benchmarks/bench_inference.py [--quick]

A full 1M-point scan is the neighbourhood; normals are timed on a fixed random subset of its
points (the rate in points/s carries over to the whole cloud, which would take long on the
reference path). Both paths are first checked to agree within 0.1 degree.
"""

import functools
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from graphfit.data.patches import make_patches
from graphfit.inference import estimate_normals, load_pretrained
from graphfit.metrics import angle_errors_deg
from graphfit.nn import GraphFit
from graphfit.ops import KDTree

from common import parse_args, print_environment, scan_like_cloud, thread_counts

FULL_SIZE = (1_000_000, 2048, 256)  # cloud points, timed queries (ours), timed (reference)
QUICK_SIZE = (50_000, 256, 64)
CHECK_QUERIES = 128
AGREEMENT_DEG = 0.1
MATMUL_SIZE = 2048
BATCH_SIZE = 512
_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def peak_rss_during(fn) -> tuple[float, float]:
    """(seconds, peak resident memory in GB) of one call; Linux resets the peak via clear_refs."""
    _CLEAR_REFS.write_text("5")
    start = time.perf_counter()
    fn()
    seconds = time.perf_counter() - start
    line = next(x for x in _STATUS.read_text().splitlines() if x.startswith("VmHWM"))
    return seconds, int(line.split()[1]) / 1e6


def matmul_gflops(threads: int) -> float:
    torch.set_num_threads(threads)
    a = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    a @ a
    repeats = 5
    start = time.perf_counter()
    for _ in range(repeats):
        a @ a
    return 2 * MATMUL_SIZE**3 * repeats / (time.perf_counter() - start) / 1e9


def network_gflop_per_patch(model: GraphFit) -> float:
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(torch.randn(1, model.config.points_per_patch, 3))
    return counter.get_total_flops() / 1e9


def network_seconds(model: GraphFit, patches: torch.Tensor) -> float:
    with torch.inference_mode():
        model(patches)
        start = time.perf_counter()
        model(patches)
        return time.perf_counter() - start


def main():
    args = parse_args(__doc__)
    cloud_size, ours_queries, reference_queries = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    generator = torch.Generator().manual_seed(0)
    cloud = scan_like_cloud(cloud_size, generator)
    order = torch.randperm(cloud_size, generator=generator)
    model = load_pretrained()
    reference = GraphFit(replace(model.config, use_reference_ops=True)).eval()
    reference.load_state_dict(model.state_dict())

    check = order[:CHECK_QUERIES]
    ours = estimate_normals(cloud, check, model, progress=False)
    theirs = estimate_normals(cloud, check, reference, progress=False)
    worst = float(angle_errors_deg(ours, theirs).max())
    assert worst < AGREEMENT_DEG, f"paths disagree by up to {worst:.3g} degrees"
    print(f"check: both paths agree within {worst:.2g} degrees on {CHECK_QUERIES} points")

    gflop = network_gflop_per_patch(model)
    config = model.config
    tree = KDTree(cloud)
    patches = make_patches(
        tree, order[:BATCH_SIZE], config.points_per_patch, config.neighbors_per_patch
    ).points
    print(
        f"\ncloud {cloud_size:,} points; model {config.points_per_patch} points per patch from "
        f"{config.neighbors_per_patch} neighbours, {gflop:.3f} GFLOP per patch (network)"
    )
    header = (
        f"{'threads':>7} {'graphfit pts/s':>15} {'reference pts/s':>16} {'speed-up':>9} "
        f"{'peak GB (ours)':>15} {'peak GB (ref)':>14} {'net GFLOP/s':>12} "
        f"{'matmul GFLOP/s':>15} {'net/matmul':>11}"
    )
    print(header)
    for threads in thread_counts():
        ours_s, ours_gb = peak_rss_during(
            functools.partial(
                estimate_normals,
                cloud,
                order[:ours_queries],
                model,
                num_threads=threads,
                progress=False,
            )
        )
        ref_s, ref_gb = peak_rss_during(
            functools.partial(
                estimate_normals,
                cloud,
                order[:reference_queries],
                reference,
                num_threads=threads,
                progress=False,
            )
        )
        torch.set_num_threads(threads)
        achieved = gflop * BATCH_SIZE / network_seconds(model, patches)
        peak = matmul_gflops(threads)
        ours_rate, ref_rate = ours_queries / ours_s, reference_queries / ref_s
        print(
            f"{threads:>7} {ours_rate:>15,.0f} {ref_rate:>16,.0f} {ours_rate / ref_rate:>9.2f} "
            f"{ours_gb:>15.2f} {ref_gb:>14.2f} {achieved:>12.1f} {peak:>15.1f} "
            f"{achieved / peak:>11.1%}"
        )
    print("peak GB: the process's peak resident memory during the call (cloud and model included)")


if __name__ == "__main__":
    main()
