"""Training-step throughput: the model as written on the reference operators against graphfit's
training path, eager and compiled, in float32 and (where the CPU multiplies it natively)
bfloat16; the step's FLOP against this machine's matmul rate at the same precision; the patch
sampler's share of a step.

A step is what ``graphfit train`` runs: forward, ``graphfit_loss``, backward and an Adam update
of a batch of 64 patches (the small() and paper() presets). Before timing, each of graphfit's
paths is checked against the model as written twice. In float64 (its float32 form: compiled or
not, on the C++ kernel or not), where rounding cannot change a neighbourhood: the loss within
1e-9 relative and every gradient within 1e-6 of its norm. Then in the precision it is timed in,
on the same batch: float32, the loss within 5e-4 relative and the gradient (all parameters as
one vector) at a cosine of at least 0.95 with the model as written's; bfloat16, a loss within 25%
and finite gradients, their cosine with float32's printed (0.99 on the shipped weights since
the model keeps its front end on the raw points in float32, -0.2 to 0.75 before). Float32 is not
compared gradient by gradient: the graph layers' feature-space kNN is discontinuous, and the
rounding of a reordered sum (compilation, another vector width) swaps near-tied neighbours of a
few points. On the shipped weights, 2 cores of an AMD EPYC (AVX2), 1 thread: the model as
written moves its gradient by 2.9% from float64's, the compiled step by 18% (the input
transformer's gradients, 88% of the norm, by 20-27%; the predicted point weights by up to
0.14, the normals by up to 0.5 degrees: values that only a swapped neighbour moves so far) at a
cosine of 0.985, while the compiled step in float64 equals the model as written to 1e-12; on
the AVX-512 Xeon the first layers moved by at most 1.7%.

The small preset starts from the shipped weights (its trained operating point), paper from a
random initialisation.

What each step of the training engine bought (small preset, 2 threads, Intel Xeon with AVX-512
and AMX, 2026-12-15; rates from one run of this script, see the README):

- the decomposed layers (W [f_j - f_i, f_i] = W1 f_j + (W2 - W1) f_i: the first linear map of
  every EdgeConv runs per point; the head's global part per patch): the "eager" rows against
  "as written";
- ``torch.compile`` (TorchInductor): the BatchNorms, activations, gathers and poolings around the
  matrix products fused into generated loops, forward and backward: "compiled" against "eager";
- bfloat16 autocast where the CPU has AMX/AVX-512 BF16 (``precision="auto"``): the matrix
  products on the bfloat16 units, the per-edge tensors at half the bytes;
- the C++ ``graphfit::edge_mlp_max_train`` (the default on the CPU): each EdgeConv branch's
  gather, BatchNorms, activations, second products and max-pool, forward and hand-written
  backward, 32 points at a time in cache, the first layer's BatchNorm backward folded into
  per-point sums (no pass of its own, no saved tensor), compiled with ``-fno-trapping-math`` so
  that its selects vectorise, its products in bfloat16 under bfloat16 autocast: "compiled"
  against "compiled, tensor form";
- OpenMP linked again (at::parallel_for's OpenMP loop is inline in ATen's headers: built with
  ``-fopenmp-simd`` only, every graphfit operator ran on one thread).

Measured in one run, every other process stopped (2026-12-15, 2 cores of an Intel Xeon with
AVX-512 and AMX, x86-64-v3 build; ``--presets small``), patches/s at 1 / 2 threads: as written
28.6 / 49.9; eager float32 106.5 / 189.3; compiled float32 125.0 / 206.1 (4.37x / 4.13x, 31.5% /
27.2% of the float32 matmul rate); compiled float32, tensor form 88.8 / 130.8; eager bfloat16
74.5 / 133.0; compiled bfloat16 119.8 / 213.4 (1.04x float32 at 2 threads); compiled bfloat16,
tensor form 115.1 / 181.2. Gradient cosine with float32's on the shipped weights: 0.25 for the
compiled bfloat16 step, 0.49 for its tensor form (the BatchNorm backwards cancel in bfloat16
products); the training campaign runs in float32, as fast in its loop (179-184 against 182).
Where its time goes now (torch.profiler, compiled float32, 2 threads): matrix products 41%
(aten::mm 30%, mostly the kernel's 640-row blocks of C = 32 or 64, addmm 6%, the weight
gradients' addmm_ 5%), the kernel's own loops 27% (backward 19%, forward 8%), Inductor's loops
21%, feature kNN 3%: the thin products themselves now bound the share of the matmul rate.

Before that kernel, where the compiled float32 step's time went (torch.profiler with Inductor's
kernel profile, small preset, batch 64, 1 thread, tensor form, 0.84 s a step): matrix products 33%
(aten::mm and addmm, at about 58% of the 2048-square matmul rate: the edge layers' products are
thin, C = 32 or 64), Inductor's generated loops 55% (each a pass over the (B, P, k, C) edge tensors:
BatchNorm statistics and normalisation, LeakyReLU, the gathers' scatter-add backward, the max-pools'
zero-and-scatter backward; the largest, a max-pool's backward fused with BatchNorm's, 8%), feature
kNN 2%, Adam 1%. The edge tensors are recomputed from per-point terms where Inductor can, so what is
left is memory traffic that only fusing whole branches in cache would remove.

The kernel's first version (git branch ``fused-edge-train``, Eigen expressions, a dense
per-edge gradient buffer, a pass for the first layer) ran the step at 65-69 patches/s (2 threads,
SSE2 build) and 84 (1 thread, x86-64-v3): its selects did not vectorise (gcc keeps the branches
of a comparison whose sides may trap) and its max-pool allocated per edge; rewritten as above,
its backward on the small preset's second graph layer went from 151 to 82 ms. Also tried: max-pools
whose backward is an elementwise mask (``where(position == argmax, grad, 0)``) instead of
``max``'s zero tensor and scatter, for TorchInductor to fuse into the BatchNorm backward: the
compiled step fell from 75.7 to 60.1 patches/s in float32 and from 114.7 to 77.2 in bfloat16
(1 thread, same run), so the layers keep ``max(dim).values``. Inductor's ``aggressive_fusion``
(with ``max_fusion_size`` 256 or not) moved the step by -4% to +5%, within noise.

On 2 cores of an AMD EPYC (AVX2, no native bfloat16), one run, the campaign paused (2026-12-25,
``--presets small``), patches/s at 1 / 2 threads: as written 16.5 / 25.5; eager float32 48.2 /
82.3; compiled float32 49.6 / 90.6 (3.00x / 3.56x, 56.7% / 52.8% of the float32 matmul rate,
35.7 / 70.1 GFLOP/s); compiled float32, tensor form 40.5 / 55.3. The products run near the
matmul rate here, but the model as written, mostly large products on the edge tensors, keeps
more of its speed on AVX2 than on the Xeon. Where the compiled step's time went (torch.profiler,
2 threads, same day): aten::mm 43% (the kernel's blocks), the kernel's backward 11% and forward
6% of their own, Inductor's loops 17%, addmm 8%, the weight gradients' addmm_ 7%, feature kNN
1.4%, Adam 0.9%.

    python benchmarks/bench_training.py            # small and paper presets, 1 and all threads
    python benchmarks/bench_training.py --quick    # tiny preset, all threads, eager paths only
                                                   # (a compilation outlasts the run): the tests
"""

import argparse
import dataclasses
import time
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from graphfit.data.patches import make_patches, to_patch_frame
from graphfit.inference import load_pretrained
from graphfit.losses import LossConfig, graphfit_loss
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling
from graphfit.nn.layers import MultiScaleGraphLayer
from graphfit.nn.precision import autocast_for, native_bfloat16
from graphfit.ops import KDTree

from common import cpu_description, matmul_gflops, scan_like_cloud, thread_counts

BATCH_SIZE = 64
QUICK_BATCH_SIZE = 8
CLOUD_POINTS = 100_000
QUICK_CLOUD_POINTS = 5_000
TIMED_STEPS = 3
QUICK_TIMED_STEPS = 1
MATMUL_SIZE = 2048
QUICK_MATMUL_SIZE = 256
# Compiled float32 at 2 threads moves the small preset's loss by 1.4e-4 (reordered reductions,
# either route of the graph layers).
LOSS_RTOL = 5e-4
# The float32 gradient's cosine with the model as written's in float32: 0.986-0.987 for the
# compiled small preset on AVX2, 1 and 2 threads (0.985 with float64's, 1 thread; near-tied
# feature neighbours swapped, see above).
GRADIENT_MIN_COSINE = 0.95
EXACT_LOSS_RTOL = 1e-9  # float64
EXACT_GRADIENT_TOLERANCE = 1e-6  # float64, of the gradient's norm (or of the floor below)
GRADIENT_FLOOR = 1e-2  # of the largest gradient's norm: below it, a gradient is rounding noise
BFLOAT16_LOSS_RTOL = 0.25
# Each preset's architecture and the patches it trains on: small, the shipped model's (the small
# preset, 128 points from 160 neighbours), paper, configs/paper.toml's; tiny, configs/tiny.toml's.
PRESETS = {
    "small": lambda: (load_pretrained().config, load_pretrained().patch_sampling),
    "paper": lambda: (GraphFitConfig.paper(), PatchSampling(500, 500)),
}
QUICK_PRESETS = {"tiny": lambda: (GraphFitConfig.tiny(), PatchSampling(32, 32))}


@dataclasses.dataclass(frozen=True)
class TrainingPath:
    """One way to run a training step."""

    name: str
    reference_ops: bool
    compiled: bool
    precision: str
    # MultiScaleGraphLayer.training_kernel: None for the default route, True for the C++ kernel,
    # False for the layers' tensor form.
    training_kernel: bool | None = None


def paths(compiled: bool) -> list[TrainingPath]:
    """The model as written, then graphfit's path eager and (``compiled``) compiled, in float32
    and, where the CPU has it natively, bfloat16; compiled, each precision also with the graph
    layers as tensor operations instead of the C++ kernel."""
    precisions = ["float32", "bfloat16"] if native_bfloat16() else ["float32"]
    rows = [TrainingPath("as written (reference ops), float32", True, False, "float32")]
    for precision in precisions:
        rows.append(TrainingPath(f"graphfit eager, {precision}", False, False, precision))
        if compiled:
            rows.append(TrainingPath(f"graphfit compiled, {precision}", False, True, precision))
            name = f"  compiled, {precision}, tensor form"
            rows.append(TrainingPath(name, False, True, precision, training_kernel=False))
    return rows


def make_batch(sampling: PatchSampling, batch: int, cloud_points: int):
    """Training patches of a scan-like cloud with its radial normals as ground truth, and the
    seconds that drawing them took (what the patch sampler does per step)."""
    generator = torch.Generator().manual_seed(0)
    cloud = scan_like_cloud(cloud_points, generator)
    tree = KDTree(cloud)
    queries = torch.randperm(cloud_points, generator=generator)[:batch]
    start = time.perf_counter()
    patches = make_patches(tree, queries, *sampling)
    truth = torch.nn.functional.normalize(cloud, dim=-1)
    normal = to_patch_frame(truth[queries], patches.rotation)
    neighbors = to_patch_frame(truth[patches.idx], patches.rotation)
    sampling = time.perf_counter() - start
    return (patches.points, normal, neighbors), sampling


def build(
    config: GraphFitConfig, path: TrainingPath, state: dict, dtype: torch.dtype = torch.float32
) -> tuple[GraphFit, Callable]:
    """The model of ``path`` with the weights ``state`` in ``dtype``, and one training step on a
    batch (of that dtype)."""
    model = GraphFit(config, reference_ops=path.reference_ops)
    model.load_state_dict(state)
    model.to(dtype)
    model.train()
    for layer in model.modules():
        if isinstance(layer, MultiScaleGraphLayer):
            layer.training_kernel = path.training_kernel
    forward = torch.compile(model) if path.compiled else model
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step(batch) -> tuple[float, dict[str, torch.Tensor]]:
        points, normal, neighbors = batch
        optimizer.zero_grad(set_to_none=True)
        with autocast_for(path.precision, points.device):
            output = forward(points)
        total, _ = graphfit_loss(output, normal, neighbors, LossConfig())
        total.backward()
        gradients = {name: p.grad for name, p in model.named_parameters()}
        optimizer.step()
        return total.item(), gradients

    return model, step


def flat(gradients: dict[str, torch.Tensor]) -> torch.Tensor:
    """All parameters' gradients as one float64 vector."""
    return torch.cat([g.flatten().double() for g in gradients.values()])


def check_exact(path: TrainingPath, result, expected) -> None:
    """Raises unless ``result`` (loss, gradients, float64) equals the model as written's to
    float64 rounding, gradient by gradient."""
    (loss, gradients), (expected_loss, expected_gradients) = result, expected
    assert abs(loss - expected_loss) <= EXACT_LOSS_RTOL * abs(expected_loss), (path, loss)
    # Gradients that vanish in exact arithmetic (a bias before BatchNorm) are compared on the
    # scale of the largest gradient.
    floor = GRADIENT_FLOOR * max(g.norm() for g in expected_gradients.values())
    for name, gradient in gradients.items():
        reference = expected_gradients[name]
        error = (gradient - reference).norm() / torch.clamp(reference.norm(), min=floor)
        message = f"{path.name}: float64 gradient of {name} off by {error:.2g}"
        assert error <= EXACT_GRADIENT_TOLERANCE, message
    print(f"check: {path.name}: in float64, loss and every gradient equal the model as written's")


def check(path: TrainingPath, result, expected) -> None:
    """Raises unless ``result`` (loss, gradients) agrees with the model as written's in float32
    (``expected``): the loss to rounding, the gradient in direction (float32) or finite
    (bfloat16)."""
    (loss, gradients), (expected_loss, expected_gradients) = result, expected
    cosine = torch.nn.functional.cosine_similarity(flat(gradients), flat(expected_gradients), dim=0)
    if path.precision == "bfloat16":  # rounding moves a random network's loss by percents
        assert abs(loss - expected_loss) <= BFLOAT16_LOSS_RTOL * abs(expected_loss), (path, loss)
        assert all(g.isfinite().all() for g in gradients.values()), path
        print(
            f"check: {path.name}: loss {loss:.4f} against {expected_loss:.4f}, finite gradients, "
            f"cosine {cosine:.2f} with float32's"
        )
        return
    assert abs(loss - expected_loss) <= LOSS_RTOL * abs(expected_loss), (path, loss)
    assert cosine >= GRADIENT_MIN_COSINE, f"{path.name}: gradient cosine {cosine:.3f}"
    print(
        f"check: {path.name}: loss within {LOSS_RTOL:.0e} of the model as written's, "
        f"gradient cosine {cosine:.3f}"
    )


def step_gflop(config: GraphFitConfig, batch) -> float:
    """FLOP of one forward and backward pass of graphfit's path (matrix products, 2 per
    multiply-add, torch.utils.flop_counter), in GFLOP."""
    model = GraphFit(config).train()
    counter = FlopCounterMode(display=False)
    with counter:
        output = model(batch[0])
        graphfit_loss(output, batch[1], batch[2], LossConfig())[0].backward()
    return counter.get_total_flops() / 1e9


def check_in_float64(config: GraphFitConfig, state: dict, batch, compiled: bool) -> None:
    """Each of graphfit's float32 paths (``compiled`` ones too) in float64 against the model as
    written in float64."""
    batch = tuple(x.double() for x in batch)
    expected = None
    for path in paths(compiled):
        if path.precision != "float32":
            continue
        torch._dynamo.reset()
        _, step = build(config, path, state, torch.float64)
        result = step(batch)
        if expected is None:
            expected = result
        else:
            check_exact(path, result, expected)


def run_preset(name: str, config: GraphFitConfig, patches: PatchSampling, quick: bool) -> None:
    batch_size = QUICK_BATCH_SIZE if quick else BATCH_SIZE
    steps = QUICK_TIMED_STEPS if quick else TIMED_STEPS
    batch, sampling = make_batch(patches, batch_size, QUICK_CLOUD_POINTS if quick else CLOUD_POINTS)
    gflop = step_gflop(config, batch)
    state = load_pretrained().state_dict() if name == "small" else GraphFit(config).state_dict()
    print(
        f"\n{name} preset: {patches.points_per_patch} points per patch from "
        f"{patches.patch_neighbors} neighbours, batch {batch_size}, "
        f"{gflop:.3g} GFLOP per step (matrix products, forward and backward)"
    )
    check_in_float64(config, state, batch, compiled=not quick)
    print(
        f"{'threads':>7} {'path':<38} {'patches/s':>10} {'speed-up':>9} "
        f"{'GFLOP/s':>8} {'matmul GFLOP/s':>15} {'share':>6} {'sampler':>8}"
    )
    for threads in thread_counts()[-1:] if quick else thread_counts():
        torch.set_num_threads(threads)
        peaks = {
            precision: matmul_gflops(threads, dtype, QUICK_MATMUL_SIZE if quick else MATMUL_SIZE)
            for precision, dtype in (("float32", torch.float32), ("bfloat16", torch.bfloat16))
        }
        expected, baseline = None, None
        for path in paths(compiled=not quick):
            torch._dynamo.reset()  # compile afresh for this thread count
            _, step = build(config, path, state)
            first = step(batch)  # the compiled paths compile here
            if expected is None:
                expected = first
            else:
                check(path, first, expected)
            start = time.perf_counter()
            for _ in range(steps):
                step(batch)
            seconds = (time.perf_counter() - start) / steps
            baseline = baseline or seconds
            rate = gflop / seconds
            print(
                f"{threads:>7} {path.name:<38} {batch_size / seconds:>10.1f} "
                f"{baseline / seconds:>9.2f} {rate:>8.1f} {peaks[path.precision]:>15.1f} "
                f"{rate / peaks[path.precision]:>6.1%} {sampling / seconds:>8.1%}"
            )
    print(
        "speed-up: against the model as written; share: the step's GFLOP/s over the matmul "
        "rate at the path's precision "
        f"({MATMUL_SIZE}x{MATMUL_SIZE} products, same run); sampler: drawing the batch's patches "
        "(kNN, frames, ground truth) over the step's time"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny preset, for a smoke test")
    parser.add_argument("--presets", nargs="+", choices=sorted(PRESETS), default=list(PRESETS))
    args = parser.parse_args()
    print(
        f"torch {torch.__version__} | CPU {cpu_description()} | native bfloat16: "
        f"{native_bfloat16()} | CPU capability {torch.backends.cpu.get_cpu_capability()}"
    )
    torch.manual_seed(0)
    presets = QUICK_PRESETS if args.quick else {n: PRESETS[n] for n in args.presets}
    for name, preset in presets.items():
        run_preset(name, *preset(), args.quick)


if __name__ == "__main__":
    main()
