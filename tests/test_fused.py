"""graphfit.nn.fused, the inference engine: the folded, eval-only copy of a network computes the
function of the network in eval mode (as written, or on the C++ operators), its chunked pooling
is the pooled layer, and the copy refuses training."""

import copy

import pytest
import torch

from graphfit.inference import estimate_normals
from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.nn import fused as fused_module
from graphfit.nn.fused import FoldedPointConv, FusedGraphLayer, folded_affine, for_inference
from graphfit.nn.layers import MultiScaleGraphLayer, PointConv
from graphfit.synthetic import height_field_patches

TINY = GraphFitConfig.tiny()
TINY_POINTS = 32  # points per patch of configs/tiny.toml
BATCH_NORMS = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)


def as_written(model: GraphFit) -> GraphFit:
    """The same weights on the reference operators, the layers as written, in eval mode."""
    reference = GraphFit(model.config, reference_ops=True)
    reference.load_state_dict(model.state_dict())
    return reference.to(next(model.parameters()).dtype).eval()


def trained_statistics(model: GraphFit, points: torch.Tensor) -> GraphFit:
    """``model`` after a few training-mode passes (non-trivial BatchNorm statistics), in eval."""
    with torch.no_grad():
        for _ in range(3):
            model.train()(points)
    return model.eval()


def patches(batch, generator, dtype=torch.float64):
    coefficients = 0.5 * torch.randn(batch, 6, generator=generator, dtype=torch.float64)
    return height_field_patches(coefficients, TINY_POINTS, generator, 0.02).to(dtype)


def test_inference_copy_is_the_model_in_eval_mode(generator):
    """float64, non-trivial statistics: the copy (gradients off and on), the model in eval mode
    and the model as written agree; the copy has no BatchNorm, fused graph layers, and the model
    it was made from is unchanged."""
    torch.manual_seed(0)
    points = patches(5, generator)
    model = trained_statistics(GraphFit(TINY).double(), points)
    before = copy.deepcopy(model.state_dict())
    network = model.for_inference()
    assert network.inference_only and not network.training
    assert not any(isinstance(m, BATCH_NORMS) for m in network.modules())
    assert all(isinstance(layer, FusedGraphLayer) for layer in (network.graph1, network.graph2))
    assert not any(p.requires_grad for p in network.parameters())
    with torch.no_grad():
        expected = as_written(model)(points)
        results = [network(points), model(points)]
    results.append(network(points))  # gradient mode on: nothing requires grad, no graph
    assert not results[-1].normal.requires_grad
    # The copy is the model (the same C++ jet fit): to rounding. As written (the reference
    # operators, the jet solved by torch.linalg), within 1e-6 (measured: 2e-7 on beta).
    in_eval_mode = results[1]
    for actual in results:
        for name in ("normal", "weights", "offsets", "beta"):
            if actual is not in_eval_mode:
                tight = (getattr(actual, name), getattr(in_eval_mode, name))
                torch.testing.assert_close(*tight, rtol=1e-10, atol=1e-10, msg=name)
            torch.testing.assert_close(
                getattr(actual, name), getattr(expected, name), rtol=1e-6, atol=1e-6, msg=name
            )
    for name, value in model.state_dict().items():
        assert torch.equal(value, before[name]), name
    assert not model.inference_only


def test_inference_copy_of_the_model_as_written_keeps_its_form(generator):
    """A network as written keeps its graph layers on the edge tensor, with BatchNorm folded."""
    torch.manual_seed(0)
    points = patches(4, generator, torch.float32)
    reference = as_written(trained_statistics(GraphFit(TINY), points))
    network = reference.for_inference()
    assert isinstance(network.graph1, MultiScaleGraphLayer)
    assert not any(isinstance(m, BATCH_NORMS) for m in network.modules())
    with torch.no_grad():
        expected, actual = reference(points), network(points)
    torch.testing.assert_close(actual.normal, expected.normal, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(actual.weights, expected.weights, rtol=1e-4, atol=1e-4)


def test_inference_copy_refuses_training():
    network = GraphFit(TINY).for_inference()
    with pytest.raises(
        RuntimeError, match=r"GraphFit: expected a trainable model, got train\(True\) on the "
    ):
        network.train()
    assert not network.training
    with pytest.raises(RuntimeError, match=r"FusedGraphLayer: expected eval mode .* got train"):
        network.graph1.train()
    again = network.for_inference()  # a copy of the copy
    assert again is not network and again.inference_only


@pytest.mark.parametrize("negative_slope", [None, 0.0, 0.2, -0.5])
def test_max_over_points_is_the_pooled_layer(negative_slope, generator, monkeypatch):
    """FoldedPointConv.max_over_points (bias after the max, chunked products) equals pooling
    the layer's output, with BatchNorm scales of both signs, over several chunks and a partial
    last one (7 patches of 10 points, 30 rows per chunk); a decreasing activation (negative
    slope) pools the output as written, and so do features that require grad."""
    monkeypatch.setattr(fused_module, "POOLING_ROWS", 30)
    layer = PointConv(5, 6, negative_slope=negative_slope).double().eval()
    with torch.no_grad():
        norm = layer[1]
        norm.weight.copy_(torch.randn(6, generator=generator, dtype=torch.float64))
        norm.bias.copy_(torch.randn(6, generator=generator, dtype=torch.float64))
        norm.running_mean.copy_(torch.randn(6, generator=generator, dtype=torch.float64))
        norm.running_var.uniform_(0.5, 2.0, generator=generator)
    assert (norm.weight < 0).any() and (norm.weight > 0).any()
    features = torch.randn(7, 10, 5, generator=generator, dtype=torch.float64)
    expected = layer(features).amax(1)
    folded = FoldedPointConv(layer)
    with torch.no_grad():
        torch.testing.assert_close(layer.max_over_points(features), expected)
        pooled = folded.max_over_points(features)
    torch.testing.assert_close(pooled, expected, rtol=1e-12, atol=1e-12)
    wanting = features.clone().requires_grad_()
    torch.testing.assert_close(folded.max_over_points(wanting), expected)


def test_max_over_points_under_autocast_pools_in_its_dtype(generator, monkeypatch):
    """Under bfloat16 autocast the chunked pooling runs in bfloat16 (no (B, P, C_out) output, no
    fallback): it gives bfloat16, close to the pooled layer's own autocast output (its folded
    weights and the bias added after the max round differently: an empirical bound of two
    bfloat16 roundings of the largest output)."""
    monkeypatch.setattr(fused_module, "POOLING_ROWS", 30)
    layer = PointConv(16, 24).eval()
    with torch.no_grad():
        layer[1].running_mean.copy_(torch.randn(24, generator=generator))
    folded = FoldedPointConv(layer)
    features = torch.randn(7, 10, 16, generator=generator)
    calls = []
    monkeypatch.setattr(FoldedPointConv, "forward", lambda self, x: calls.append(x) or x)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        pooled = folded.max_over_points(features)
        expected = layer(features).amax(1)
    assert not calls  # the chunked route, not self(features)
    assert pooled.dtype == expected.dtype == torch.bfloat16
    two_roundings = 2 * 2.0**-8 * expected.float().abs().amax()
    assert (pooled.float() - expected.float()).abs().max() <= two_roundings


def test_folded_affine_is_the_conv_then_batch_norm(generator):
    norm = torch.nn.BatchNorm1d(4).double().eval()
    with torch.no_grad():
        norm.weight.uniform_(-2, 2, generator=generator)
        norm.running_mean.normal_(generator=generator)
        norm.running_var.uniform_(0.5, 2.0, generator=generator)
    weight = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    bias = torch.randn(4, generator=generator, dtype=torch.float64)
    x = torch.randn(8, 3, generator=generator, dtype=torch.float64)
    for b in (bias, None):
        folded_weight, folded_bias = folded_affine(weight, b, norm)
        expected = norm(torch.nn.functional.linear(x, weight, b))
        torch.testing.assert_close(x @ folded_weight.T + folded_bias, expected)


def test_for_inference_works_on_any_module_with_the_layers(generator):
    """The function form on a bare graph layer: the same as the layer in eval mode."""
    layer = MultiScaleGraphLayer(8, k1=6, k2=3).double().eval()
    features = torch.randn(2, 12, 8, generator=generator, dtype=torch.float64)
    copy_of_layer = for_inference(layer)
    assert isinstance(copy_of_layer, FusedGraphLayer)
    with torch.no_grad():
        torch.testing.assert_close(copy_of_layer(features), layer(features))


def test_estimate_normals_runs_an_inference_copy_as_given(tiny_model, cloud, monkeypatch):
    """A copy passed in is used as it is (no second copy); the normals are the model's."""
    network = tiny_model.for_inference()
    expected = estimate_normals(cloud, model=tiny_model, progress=False)
    monkeypatch.setattr(
        GraphFit, "for_inference", lambda self: pytest.fail("copied the inference copy")
    )
    actual = estimate_normals(cloud, model=network, progress=False)
    assert (actual == expected).all()
