"""The training engine: the compiled training step, precision chosen from the CPU, and the
learning-rate schedules."""

import copy

import pytest
import torch

from graphfit.data.patches import make_patches, to_patch_frame
from graphfit.inference import load_pretrained
from graphfit.losses import LossConfig, graphfit_loss
from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.nn import precision as precision_module
from graphfit.nn.layers import MultiScaleGraphLayer, PointConv
from graphfit.nn.precision import autocast_for, native_bfloat16, resolve_precision
from graphfit.ops import KDTree
from graphfit.synthetic import sphere_cloud
from graphfit.training import PatchBatch, TrainConfig, training_step

TINY = GraphFitConfig.tiny()
TINY_POINTS = 32  # points per patch of configs/tiny.toml
BASE = {"data_root": "data", "out_dir": "out"}


def _patches(batch: int, dtype: torch.dtype = torch.float32) -> PatchBatch:
    """Noisy height-field-like patches with random ground truth, in the patch frame."""
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(batch, TINY_POINTS, 3, generator=generator, dtype=dtype) * 2 - 1
    points[..., 2] = 0.3 * points[..., 0] ** 2 - 0.2 * points[..., 1] + 0.02 * points[..., 2]
    points[:, 0] = 0
    points = points / points.norm(dim=-1).amax(1)[:, None, None]
    normal = torch.nn.functional.normalize(torch.randn(batch, 3, generator=generator), dim=-1)
    neighbors = torch.nn.functional.normalize(
        torch.randn(batch, TINY_POINTS, 3, generator=generator), dim=-1
    )
    rotation = torch.eye(3).expand(batch, 3, 3)
    index = torch.zeros(batch, dtype=torch.int64)
    return PatchBatch(points, normal.to(dtype), neighbors.to(dtype), rotation, index, index)


def _gradients(model: torch.nn.Module, batch: PatchBatch, precision: str = "float32"):
    """Loss and parameter gradients of one forward/backward pass."""
    model.train()
    for parameter in model.parameters():
        parameter.grad = None
    with autocast_for(precision, batch.points.device):
        output = model(batch.points)
    total, _ = graphfit_loss(output, batch.gt_normal, batch.gt_neighbor_normals, LossConfig())
    total.backward()
    named = model.named_parameters()
    return total.detach(), {n.removeprefix("_orig_mod."): p.grad.clone() for n, p in named}


def test_compiled_step_equals_the_model_as_written_in_float64():
    """The compiled training path (decomposed layers fused by TorchInductor) has the loss and
    gradients of the model as written on the reference operators."""
    torch.manual_seed(0)
    model = GraphFit(TINY).double()
    reference = GraphFit(TINY, reference_ops=True).double()
    reference.load_state_dict(model.state_dict())
    batch = _patches(4, torch.float64)
    loss, gradients = _gradients(torch.compile(model), batch)
    expected_loss, expected = _gradients(reference, batch)
    torch.testing.assert_close(loss, expected_loss, rtol=1e-9, atol=1e-12)
    for name, gradient in gradients.items():
        torch.testing.assert_close(gradient, expected[name], rtol=1e-6, atol=1e-9, msg=name)


def test_compiled_bfloat16_pooling_has_finite_gradients():
    """Under bfloat16 autocast the compiled training step once gave NaN gradients: amax's
    backward splits the gradient over the entries equal to the maximum, and Inductor compared a
    float32 maximum with the bfloat16 entries, found none and divided by zero. The layers' training
    paths pool with ``max(dim).values``, whose backward routes through the argmax (with amax in
    their place this test fails)."""
    torch.manual_seed(0)
    pooled = PointConv(16, 32, negative_slope=None).train()
    graph = MultiScaleGraphLayer(16, 8, 4).train()
    features = torch.randn(4, 32, 16, requires_grad=True)

    def loss(features: torch.Tensor) -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return pooled.max_over_points(features).float().sum() + graph(features).float().sum()

    torch.compile(loss)(features).backward()
    assert features.grad.isfinite().all()
    assert all(p.grad.isfinite().all() for p in [*pooled.parameters(), *graph.parameters()])


def test_training_step_in_bfloat16_updates_float32_weights():
    torch.manual_seed(0)
    model = GraphFit(TINY)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    terms = training_step(model, optimizer, _patches(8), LossConfig(), "bfloat16")
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert any(not torch.equal(p, q) for p, q in zip(model.parameters(), before, strict=True))
    assert 0 < terms["loss"] < 10


def test_bfloat16_gradients_follow_float32_on_the_shipped_weights():
    """bfloat16 autocast keeps the descent direction of float32 at the trained operating point:
    the whole gradient on a sphere's patches within a cosine of 0.85 (measured 0.889 on the
    weights of campaign step 73,710, 0.995 on those of step 31,590: the gradients of better
    converged weights are smaller, so bfloat16's rounding weighs more; 0.80 on step 31,590's
    with the front end on the raw points in bfloat16 too, whose own gradients then had cosines
    down to 0.34 on the benchmark's scan)."""
    model = copy.deepcopy(load_pretrained())  # trained here: not the shared cached copy
    cloud = sphere_cloud(20_000, torch.Generator().manual_seed(0))[0].float()
    tree = KDTree(cloud)
    patches = make_patches(tree, torch.arange(0, 20_000, 625), *model.patch_sampling)
    normal = torch.nn.functional.normalize(cloud, dim=-1)
    batch = PatchBatch(
        patches.points, to_patch_frame(normal[torch.arange(0, 20_000, 625)], patches.rotation),
        to_patch_frame(normal[patches.idx], patches.rotation), patches.rotation,
        torch.zeros(32, dtype=torch.int64), torch.zeros(32, dtype=torch.int64),
    )  # fmt: skip
    flat = {}
    for precision in ("float32", "bfloat16"):
        _, gradients = _gradients(model, batch, precision)
        flat[precision] = torch.cat([g.flatten() for g in gradients.values()])
    cosine = torch.nn.functional.cosine_similarity(flat["float32"], flat["bfloat16"], dim=0)
    assert cosine > 0.85


# --- precision ------------------------------------------------------------------------------


def test_auto_precision_follows_the_cpu_flags(monkeypatch, tmp_path):
    for flags, expected in (
        ("fpu avx2 amx_bf16 amx_tile", "bfloat16"),
        ("fpu avx2 fma", "float32"),
    ):
        cpuinfo = tmp_path / "cpuinfo"
        cpuinfo.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        monkeypatch.setattr(precision_module, "_CPUINFO", cpuinfo)
        native_bfloat16.cache_clear()
        assert resolve_precision("test", "auto") == expected
    monkeypatch.setattr(precision_module, "_CPUINFO", tmp_path / "missing")
    native_bfloat16.cache_clear()
    assert resolve_precision("test", "auto") == "float32"
    native_bfloat16.cache_clear()


def test_auto_precision_on_other_devices():
    """On a CUDA device "auto" asks the GPU (here: none, so float32); a device without autocast
    (meta) gets float32; explicit choices stay as they are on every device."""
    expected_cuda = (
        "bfloat16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "float32"
    )
    assert resolve_precision("test", "auto", "cuda") == expected_cuda
    assert resolve_precision("test", "auto", torch.device("meta")) == "float32"
    assert resolve_precision("test", "bfloat16", "meta") == "bfloat16"


def test_explicit_precisions_and_errors():
    assert resolve_precision("owner", "float32") == "float32"
    assert resolve_precision("owner", "bfloat16") == "bfloat16"
    with pytest.raises(ValueError, match=r"owner: expected precision in \('auto', 'float32', "):
        resolve_precision("owner", "float16")


def test_autocast_for_float32_is_a_no_op():
    with autocast_for("float32", torch.device("cpu")):
        assert not torch.is_autocast_enabled("cpu")
    with autocast_for("bfloat16", torch.device("cpu")):
        assert torch.get_autocast_dtype("cpu") == torch.bfloat16
        assert torch.is_autocast_enabled("cpu")


# --- TrainConfig fields of the engine -------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "error", "match"),
    [
        ({"precision": "half"}, ValueError, r"TrainConfig: expected precision in \('auto'"),
        ({"compile": 1}, TypeError, "TrainConfig: expected compile to be a bool, got 1"),
        ({"lr_schedule": "linear"}, ValueError, r"expected lr_schedule in \('step', 'cosine'\)"),
        ({"lr_cycle_epochs": 0}, ValueError, "expected lr_cycle_epochs >= 1"),
        ({"lr_cycle_mult": 1.5}, TypeError, "expected lr_cycle_mult to be an int"),
        ({"lr_min": -1.0}, ValueError, "expected a finite lr_min >= 0"),
    ],
)
def test_engine_config_errors(overrides, error, match):
    with pytest.raises(error, match=match):
        TrainConfig(**BASE, **overrides)


def test_engine_defaults():
    config = TrainConfig(**BASE)
    assert (config.precision, config.compile, config.lr_schedule) == ("auto", True, "step")
