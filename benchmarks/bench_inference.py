"""End-to-end CPU inference: points per second and peak memory of graphfit.estimate_normals
with the shipped model, against the same model and weights on the pure-PyTorch reference
operators, and the network's achieved GFLOP/s next to this machine's matmul rate at the
precision estimate_normals uses here (``precision="auto"``: bfloat16 where the CPU has AMX or
AVX-512 BF16, float32 elsewhere; the reference runs in float32, the model as written).

    python benchmarks/bench_inference.py [--quick]

A full 1M-point scan is the neighbourhood; normals are timed on the same fixed random subset
of its points for both paths (the whole cloud would take hours on the reference path), on the
model's own patches (``patch_neighbors="model"``), kd-tree build included. Both paths are first
checked to agree within 0.1 degree. What a call for all the scan's normals would reach is
projected from the same runs: the kd-tree, timed on its own, is built once per call, and the
rest of each call's time counts as per-point work.

Then the network alone, one speed-up step at a time, on the same batch of patches (the default
batch size): the model as written on the reference operators; BatchNorm folded; the model
itself in eval mode (BatchNorm unfolded, graph layers as written, the C++ jet fit and the head's
per-patch decomposition); its inference copy (``model.for_inference()``: BatchNorm folded, the
fused edge kernel, the max-pooled layers run chunk by chunk and their bias added after the max:
what estimate_normals runs). The timed estimate_normals calls are given the inference copies,
made once, as a program that estimates many times keeps them. Then both paths at other batch
sizes, and bfloat16 against float32 matrix products (the evidence for the precision default).

Last, the speed/accuracy trade-off of ``points_per_pass`` (one network pass serving several
nearby points through the centre's jet) on the demo cloud (the pinion mesh, sharp gear teeth,
0.125% noise): angle RMSE against the triangles' normals at each number of points per pass.
Then that of ``support_passes`` on the same cloud with 0.6% noise added (PCPNet's medium
noise, where "auto" draws P points from 3P neighbours): one network pass per point against the
default's K // P interleaved passes, their normals averaged, and those passes with 2 and 4
``frame_flips`` (each patch also run in sign flips of its frame; ``--quick``: one pass and
the default's passes with 2 flips). These and the peak memory of
a 10M-point cloud run estimate_normals as users do, with the default ``patch_neighbors="auto"``.

For context, Open3D's PCA normals at k = 30 and k = 256 on the whole cloud, when Open3D is
installed (``pip install open3d==0.20.0``; on Debian it also needs ``apt-get install
libusb-1.0-0``), checked first against graphfit's own PCA normals. Open3D uses all cores.
"""

import functools
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from graphfit.baselines import pca_normals
from graphfit.data.meshes import NOISE_LEVELS, add_gaussian_noise
from graphfit.data.patches import make_patches
from graphfit.demo import load_demo_cloud
from graphfit.inference import (
    DEFAULT_BATCH_SIZE,
    estimate_normals,
    load_pretrained,
    patch_sampling,
)
from graphfit.metrics import angle_errors_deg, rmse_deg
from graphfit.nn import GraphFit, GraphFitOutput
from graphfit.nn.precision import resolve_precision
from graphfit.ops import KDTree

from common import matmul_gflops, parse_args, print_environment, scan_like_cloud, thread_counts

FULL_SIZE = (1_000_000, 2048)  # cloud points, timed queries (both paths)
QUICK_SIZE = (50_000, 128)
# The memory check: normals of a subset of a cloud this large (peak memory does not grow with the
# number of normals asked for, beyond the (M, 3) result, as patches are made batch by batch).
LARGE_CLOUD = (10_000_000, 2048)
QUICK_LARGE_CLOUD = (1_000_000, 256)
CHECK_QUERIES = 128
# The speed table runs both paths on the model's own patches (128 points from 160 neighbours),
# the patches of the network-alone rows and of their GFLOP count; the sampling that the default
# "auto" would choose for the cloud is printed next to it.
SAMPLING = "model"
AGREEMENT_DEG = 0.1
MATMUL_SIZE = 2048
# Emulated bfloat16 products run at a few GFLOP/s: a smaller size keeps that comparison short.
PRECISION_MATMUL_SIZE = 512
# One product of edge_mlp_max's bfloat16 route on the small preset's second graph layer: a
# block of 256 points x 20 edges, C = 64 in and out (the ceiling of those layers' rate).
GRAPH_PRODUCT = (256 * 20, 64, 64)
BATCH_SIZE = DEFAULT_BATCH_SIZE  # patches of the network-alone rows, as estimate_normals runs
BATCH_SWEEP = (64, 128, 256, 512, 1024)
QUICK_BATCH_SWEEP = (64, 256)
QUICK_STEP_PATCHES = 128
OPEN3D_KS = (30, 256)
SHARING = (1, 4, 8, 16)  # points_per_pass values of the trade-off
QUICK_SHARING = (1, 8)
SHARING_CLOUD = 8000  # normals asked for in the demo cloud
QUICK_SHARING_CLOUD = 800
# (support_passes, frame_flips) of the passes table: one pass, the default, then its flips
NETWORK_PASSES = ((1, 1), ("all", 1), ("all", 2), ("all", 4))
QUICK_NETWORK_PASSES = ((1, 1), ("all", 2))
# The noise of the support_passes and frame_flips rows: PCPNet's medium noise (a share of the
# bounding-box diagonal), and the seed of its draw.
NOISE_MED = NOISE_LEVELS["med"]
NOISE_SEED = 3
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


def network_gflop_per_patch(model: GraphFit) -> float:
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(torch.randn(1, model.patch_sampling.points_per_patch, 3))
    return counter.get_total_flops() / 1e9


def timed_forward(
    model: GraphFit, patches: torch.Tensor, *, bfloat16: bool = False
) -> tuple[float, GraphFitOutput]:
    """Seconds and output of one forward pass without gradients, after a warm-up pass;
    ``bfloat16=True`` under CPU autocast, as estimate_normals' ``precision="bfloat16"``."""
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=bfloat16):
        model(patches)
        start = time.perf_counter()
        output = model(patches)
        return time.perf_counter() - start, output


def print_steps(model: GraphFit, reference: GraphFit, patches: torch.Tensor, peak: float):
    """The network's patches/s and GFLOP/s after each speed-up step, at the current threads."""
    steps = [
        ("as written, reference ops", reference),
        ("+ BatchNorm folded", reference.for_inference()),
        ("+ C++ jet, decomposed head, unfolded", model.eval()),
        ("+ fused edge kernel, pooling (ours)", model.for_inference()),
    ]
    print(
        f"\nnetwork alone, {patches.shape[0]} patches per pass, {torch.get_num_threads()} threads"
    )
    print(f"{'step':<35} {'GFLOP/patch':>11} {'patches/s':>10} {'GFLOP/s':>8} {'vs first':>9}")
    first_rate = None
    for name, network in steps:
        gflop = network_gflop_per_patch(network)
        rate = patches.shape[0] / timed_forward(network, patches)[0]
        first_rate = first_rate or rate
        speed_up = rate / first_rate
        print(f"{name:<35} {gflop:>11.3f} {rate:>10,.0f} {gflop * rate:>8.1f} {speed_up:>9.2f}")
    print(f"float32 matmul {MATMUL_SIZE}x{MATMUL_SIZE}: {peak:.1f} GFLOP/s")


def print_batch_sizes(
    model: GraphFit,
    reference: GraphFit,
    tree: KDTree,
    order: torch.Tensor,
    sizes: tuple[int, ...],
):
    """Patches/s of the fused network and of the reference at each batch size (patches per
    pass): the ratio at the size each path runs best, not only at the default."""
    network = model.for_inference()
    gflop = network_gflop_per_patch(network)
    print(
        f"\n{'batch':>6} {'patches/s':>10} {'GFLOP/s':>8} {'reference patches/s':>20} {'ratio':>6}"
    )
    for batch in sizes:
        patches = make_patches(tree, order[:batch], *model.patch_sampling).points
        repeats = max(1, BATCH_SIZE // batch)
        rates = [
            batch * repeats / sum(timed_forward(net, patches)[0] for _ in range(repeats))
            for net in (network, reference)
        ]
        print(
            f"{batch:>6} {rates[0]:>10,.0f} {gflop * rates[0]:>8.1f} {rates[1]:>20,.0f} "
            f"{rates[0] / rates[1]:>6.2f}"
        )


def both_rates(rates: dict[torch.dtype, float]) -> str:
    """float32 and bfloat16 matmul rates (GFLOP/s) as one line, with their ratio."""
    listed = ", ".join(f"{str(d).removeprefix('torch.')} {r:.1f} GFLOP/s" for d, r in rates.items())
    return f"{listed} (bfloat16 / float32 = {rates[torch.bfloat16] / rates[torch.float32]:.2f})"


def print_precisions(threads: int, model: GraphFit, patches: torch.Tensor):
    """float32 against bfloat16: the matrix products alone (square, and of the graph layers'
    thin shape, which bounds what bfloat16 can buy them), then the network under CPU autocast
    (estimate_normals' ``precision="bfloat16"``) on the same patches, with the angle between its
    normals and the float32 ones. Reduced precision only pays where the CPU has native bfloat16
    arithmetic (AVX-512 BF16 / AMX); elsewhere it is emulated."""
    rates = {
        dtype: matmul_gflops(threads, dtype, PRECISION_MATMUL_SIZE)
        for dtype in (torch.float32, torch.bfloat16)
    }
    capability = torch.backends.cpu.get_cpu_capability()
    print(
        f"\nmatmul {PRECISION_MATMUL_SIZE}x{PRECISION_MATMUL_SIZE}, CPU capability {capability}: "
        + both_rates(rates)
    )
    thin = {dtype: matmul_gflops(threads, dtype, *GRAPH_PRODUCT) for dtype in rates}
    print(
        f"the graph layers' products, ({GRAPH_PRODUCT[0]}, {GRAPH_PRODUCT[1]}) @ "
        f"({GRAPH_PRODUCT[1]}, {GRAPH_PRODUCT[2]}): " + both_rates(thin)
    )
    network = model.for_inference()
    exact_seconds, exact = timed_forward(network, patches)
    reduced_seconds, reduced = timed_forward(network, patches, bfloat16=True)
    angles = angle_errors_deg(reduced.normal, exact.normal)
    print(
        f"network, {patches.shape[0]} patches: float32 {patches.shape[0] / exact_seconds:,.0f} "
        f"patches/s, bfloat16 autocast {patches.shape[0] / reduced_seconds:,.0f} patches/s "
        f"({exact_seconds / reduced_seconds:.2f}x); bfloat16 normals differ by "
        f"{angles.mean():.3f} deg on average, {angles.max():.3f} at most"
    )


def print_open3d(cloud: torch.Tensor, check: torch.Tensor):
    """Open3D's PCA normals at each k of OPEN3D_KS: points/s on the whole cloud (its kd-tree
    included), after checking them against graphfit.baselines.pca_normals on ``check``."""
    try:
        import open3d
    except ImportError as error:
        print(f"\nOpen3D: not measured ({error})")
        return
    vectors = open3d.utility.Vector3dVector(cloud.double().numpy())
    print(f"\nOpen3D {open3d.__version__} PCA normals, whole cloud of {cloud.shape[0]:,} points")
    for k in OPEN3D_KS:
        cloud_o3d = open3d.geometry.PointCloud(vectors)
        start = time.perf_counter()
        cloud_o3d.estimate_normals(open3d.geometry.KDTreeSearchParamKNN(k))
        seconds = time.perf_counter() - start
        theirs = torch.from_numpy(np.asarray(cloud_o3d.normals))[check]
        worst = float(angle_errors_deg(theirs, pca_normals(cloud.double(), check, k)).max())
        assert worst < AGREEMENT_DEG, f"Open3D and graphfit PCA at k={k} differ by {worst:.3g} deg"
        print(f"k={k:<4} {cloud.shape[0] / seconds:>12,.0f} pts/s (agrees with graphfit PCA)")


def print_sharing(model: GraphFit, threads: int, size: int, sharing: tuple[int, ...]):
    """Points/s and angle RMSE of estimate_normals on the demo cloud at each points_per_pass:
    normals of the ``size`` points of largest x (one side of the gear, its teeth included;
    requested points must be dense for a pass to serve several), the whole cloud as their
    neighbourhood."""
    demo = load_demo_cloud()
    region = torch.from_numpy(np.argsort(demo.points[:, 0])[-size:].copy())
    truth = torch.from_numpy(demo.normals)[region]
    print(
        f"\npoints_per_pass: demo cloud ({len(demo.points):,} points on the pinion mesh, 0.125% "
        f"noise), normals of its {size:,} points of largest x"
    )
    print(f"{'per pass':>8} {'pts/s':>8} {'speed-up':>9} {'RMSE deg':>9}")
    first_rate = None
    for count in sharing:
        start = time.perf_counter()
        normals = estimate_normals(
            demo.points, region, model, num_threads=threads, progress=False, points_per_pass=count
        )
        rate = size / (time.perf_counter() - start)
        first_rate = first_rate or rate
        error = rmse_deg(torch.from_numpy(normals), truth)
        print(f"{count:>8} {rate:>8,.0f} {rate / first_rate:>9.2f} {error:>9.2f}")


def print_network_passes(model: GraphFit, threads: int, size: int, passes: tuple):
    """Points/s and angle RMSE of estimate_normals at each (support_passes, frame_flips) of
    ``passes`` on the demo cloud with medium noise added, on the same ``size`` points as
    :func:`print_sharing`."""
    demo = load_demo_cloud()
    noisy = add_gaussian_noise(demo.points, NOISE_MED, np.random.default_rng(NOISE_SEED))
    region = torch.from_numpy(np.argsort(demo.points[:, 0])[-size:].copy())
    truth = torch.from_numpy(demo.normals)[region]
    sampling = patch_sampling(noisy, model=model)
    print(
        f"\nsupport_passes and frame_flips: the demo cloud with {NOISE_MED:.1%} noise, the same "
        f"{size:,} points; 'auto' takes {sampling.points_per_patch} points from "
        f"{sampling.patch_neighbors} neighbours"
    )
    print(f"{'passes':>8} {'flips':>6} {'pts/s':>8} {'speed-up':>9} {'RMSE deg':>9}")
    first_rate = None
    for support, flips in passes:
        start = time.perf_counter()
        normals = estimate_normals(
            noisy, region, model, num_threads=threads, progress=False, support_passes=support,
            frame_flips=flips,
        )  # fmt: skip
        rate = size / (time.perf_counter() - start)
        first_rate = first_rate or rate
        error = rmse_deg(torch.from_numpy(normals), truth)
        print(f"{support:>8} {flips:>6} {rate:>8,.0f} {rate / first_rate:>9.2f} {error:>9.2f}")


def print_large_cloud(size: int, queries: int, model: GraphFit, threads: int):
    """Peak memory of estimate_normals on a cloud of ``size`` points (``queries`` normals)."""
    cloud = scan_like_cloud(size, torch.Generator().manual_seed(1))
    indices = torch.randperm(size, generator=torch.Generator().manual_seed(2))[:queries]
    seconds, peak_gb = peak_rss_during(
        functools.partial(
            estimate_normals, cloud, indices, model, num_threads=threads, progress=False
        )
    )
    # What a whole-cloud call holds in addition: the float64 (N, 3) result and the int64 indices.
    whole_cloud_gb = size * (3 * 8 + 8) / 1e9
    print(
        f"\ncloud {size:,} points ({cloud.nbytes / 1e9:.2f} GB float32): {queries} normals in "
        f"{seconds:.1f} s (kd-tree included), peak {peak_gb:.2f} GB resident; normals for the "
        f"whole cloud add {whole_cloud_gb:.2f} GB (their result and indices)"
    )


def main():
    args = parse_args(__doc__)
    cloud_size, queries = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    generator = torch.Generator().manual_seed(0)
    cloud = scan_like_cloud(cloud_size, generator)
    order = torch.randperm(cloud_size, generator=generator)
    model = load_pretrained()
    reference = GraphFit(model.config, reference_ops=True, patch_sampling=model.patch_sampling)
    reference.eval()
    reference.load_state_dict(model.state_dict())
    # The inference copies, made once as a program that estimates many times keeps them.
    fast, slow = model.for_inference(), reference.for_inference()

    check = order[:CHECK_QUERIES]
    exact = {"progress": False, "patch_neighbors": SAMPLING, "precision": "float32"}
    ours = estimate_normals(cloud, check, model, **exact)
    theirs = estimate_normals(cloud, check, reference, **exact)
    worst = float(angle_errors_deg(ours, theirs).max())
    assert worst < AGREEMENT_DEG, f"paths disagree by up to {worst:.3g} degrees"
    print(f"check: both paths agree within {worst:.2g} degrees on {CHECK_QUERIES} points (float32)")
    precision = resolve_precision("bench_inference", "auto")
    print(f"precision 'auto' runs {precision} on this CPU; the reference runs float32")

    gflop = network_gflop_per_patch(fast)
    automatic = patch_sampling(cloud, model=model)
    tree = KDTree(cloud)
    patches = make_patches(tree, order[:BATCH_SIZE], *model.patch_sampling).points
    print(
        f"\ncloud {cloud_size:,} points; {queries:,} normals per call; model "
        f"{model.patch_sampling.points_per_patch} points per patch from "
        f"{model.patch_sampling.patch_neighbors} "
        f"neighbours, {gflop:.3f} GFLOP per patch (network); the default patch_neighbors="
        f"'auto' would take {automatic.points_per_patch} points from "
        f"{automatic.patch_neighbors} neighbours here"
    )
    header = (
        f"{'threads':>7} {'graphfit pts/s':>15} {'reference pts/s':>16} {'speed-up':>9} "
        f"{'peak GB (ours)':>15} {'peak GB (ref)':>14} {'net GFLOP/s':>12} "
        f"{'matmul GFLOP/s':>15} {'net/matmul':>11}"
    )
    print(header)
    projections = []
    for threads in thread_counts():
        seconds, peaks = [], []
        for network, network_precision in ((fast, precision), (slow, "float32")):
            call = functools.partial(
                estimate_normals, cloud, order[:queries], network, num_threads=threads,
                progress=False, patch_neighbors=SAMPLING, precision=network_precision,
            )  # fmt: skip
            call_seconds, peak_gb = peak_rss_during(call)
            seconds.append(call_seconds)
            peaks.append(peak_gb)
        torch.set_num_threads(threads)
        build_start = time.perf_counter()
        KDTree(cloud)
        build = time.perf_counter() - build_start
        whole = [cloud_size / (build + cloud_size * (s - build) / queries) for s in seconds]
        projections.append((threads, build, *whole))
        reduced = precision == "bfloat16"
        forward_seconds = timed_forward(fast, patches, bfloat16=reduced)[0]
        achieved = gflop * BATCH_SIZE / forward_seconds
        peak = matmul_gflops(threads, torch.bfloat16 if reduced else torch.float32, MATMUL_SIZE)
        ours_rate, ref_rate = queries / seconds[0], queries / seconds[1]
        print(
            f"{threads:>7} {ours_rate:>15,.0f} {ref_rate:>16,.0f} {ours_rate / ref_rate:>9.2f} "
            f"{peaks[0]:>15.2f} {peaks[1]:>14.2f} {achieved:>12.1f} {peak:>15.1f} "
            f"{achieved / peak:>11.1%}"
        )
    print("peak GB: the process's peak resident memory during the call (cloud and model included)")
    print(f"net GFLOP/s: graphfit's network in {precision}; matmul GFLOP/s: {precision} products")
    print(f"\nprojected for one call on all {cloud_size:,} normals (kd-tree built once)")
    print(f"{'threads':>7} {'kd-tree s':>10} {'graphfit pts/s':>15} {'reference pts/s':>16} "
          f"{'speed-up':>9}")  # fmt: skip
    for threads, build, ours_whole, ref_whole in projections:
        print(
            f"{threads:>7} {build:>10.2f} {ours_whole:>15,.0f} {ref_whole:>16,.0f} "
            f"{ours_whole / ref_whole:>9.2f}"
        )
    threads = max(thread_counts())
    torch.set_num_threads(threads)
    step_patches = patches[:QUICK_STEP_PATCHES] if args.quick else patches
    print_steps(model, reference, step_patches, matmul_gflops(threads, torch.float32, MATMUL_SIZE))
    sweep = QUICK_BATCH_SWEEP if args.quick else BATCH_SWEEP
    print_batch_sizes(model, reference, tree, order, sweep)
    print_precisions(threads, model, step_patches)
    print_open3d(cloud, check)
    print_large_cloud(*(QUICK_LARGE_CLOUD if args.quick else LARGE_CLOUD), fast, threads)
    sharing_cloud = QUICK_SHARING_CLOUD if args.quick else SHARING_CLOUD
    print_sharing(fast, threads, sharing_cloud, QUICK_SHARING if args.quick else SHARING)
    passes = QUICK_NETWORK_PASSES if args.quick else NETWORK_PASSES
    print_network_passes(fast, threads, sharing_cloud, passes)


if __name__ == "__main__":
    main()
