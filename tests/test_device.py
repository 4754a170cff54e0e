"""Off the CPU, the operators run as their pure-PyTorch twins (graphfit/ops/_device.py): the same
results as the C++ kernels (checked on the CPU by routing CPU tensors the same way), a model that
runs on another device end to end, and, where a GPU exists, CUDA against CPU."""

import pytest
import torch

from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.ops import (
    _edge_mlp,
    _feature_knn,
    _jet,
    edge_mlp_max,
    extract_patches,
    feature_knn,
    jet_fit,
    reference,
)
from graphfit.synthetic import height_field_patches

TINY = GraphFitConfig.tiny()
TINY_POINTS = 32  # points per patch of configs/tiny.toml
OP_MODULES = (_edge_mlp, _feature_knn, _jet)
REFERENCES = ("feature_knn_ref", "jet_fit_ref", "edge_mlp_max_ref")


@pytest.fixture
def routed_off_the_cpu(monkeypatch):
    """The operators' device test answers "not on the CPU", so CPU tensors take the route that
    CUDA tensors take. Yields the number of calls each reference twin has had."""
    for module in OP_MODULES:
        monkeypatch.setattr(module, "on_cpu", lambda *tensors: False)
    calls = dict.fromkeys(REFERENCES, 0)

    def counted(name, twin):
        def call(*args, **kwargs):
            calls[name] += 1
            return twin(*args, **kwargs)

        return call

    for name in REFERENCES:
        monkeypatch.setattr(reference, name, counted(name, getattr(reference, name)))
    yield calls


def test_the_reference_route_matches_the_kernels(generator, request):
    features = torch.randn(3, 8, 40, generator=generator)
    coefficients = 0.5 * torch.randn(3, 6, generator=generator, dtype=torch.float64)
    points = height_field_patches(coefficients, 64, generator, 0.01).float()
    weights = torch.rand(3, 64, generator=generator)
    idx = feature_knn(features, 6)
    layer = [torch.randn(5, 8, generator=generator)], [torch.randn(3, 40, 5, generator=generator)]
    by_point = features.transpose(1, 2)
    kernels = (
        feature_knn(features, 6),
        jet_fit(points, weights, 3),
        edge_mlp_max(by_point, by_point, idx, *layer, 0.2),
    )
    calls = request.getfixturevalue("routed_off_the_cpu")
    routed = (
        feature_knn(features, 6),
        jet_fit(points, weights, 3),
        edge_mlp_max(by_point, by_point, idx, *layer, 0.2),
    )
    assert torch.equal(routed[0], kernels[0])
    for name in ("beta", "normal", "neighbor_normals"):
        actual, expected = getattr(routed[1], name), getattr(kernels[1], name)
        assert actual.dtype == torch.float32, name  # solved in float64, returned as the input
        torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-5, msg=name)
    assert torch.equal(routed[1].fitted_order, kernels[1].fitted_order)
    torch.testing.assert_close(routed[2], kernels[2], rtol=1e-5, atol=1e-5)
    assert all(count >= 1 for count in calls.values()), calls


def test_the_reference_route_is_differentiable(generator, routed_off_the_cpu):
    """Training off the CPU: gradients through the routed jet fit."""
    points = torch.randn(2, 32, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(2, 32, generator=generator, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda p, w: jet_fit(p, w, 2).normal, (points, weights))
    assert routed_off_the_cpu["jet_fit_ref"] >= 1  # the twin ran, not the C++ backward


def test_model_runs_on_another_device():
    """Nothing in the model is tied to the CPU: on the meta device (tensors without data) it
    trains (gradients reach the parameters) and infers, fused path and batch of one included,
    every output where its inputs are."""
    model = GraphFit(TINY).to("meta")
    points = torch.empty(3, TINY_POINTS, 3, device="meta")
    output = model(points)
    output.normal.sum().backward()
    assert all(p.grad is not None and p.grad.device.type == "meta" for p in model.parameters())
    model.eval()
    with torch.inference_mode():
        for batch in (points, points[:1]):
            output = model(batch)
            assert output.normal.shape == (len(batch), 3)
            assert all(t.device.type == "meta" for t in output if t is not None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(generator):
    torch.manual_seed(0)
    model = GraphFit(TINY).eval()
    coefficients = 0.5 * torch.randn(4, 6, generator=generator, dtype=torch.float64)
    points = height_field_patches(coefficients, TINY_POINTS, generator, 0.02).float()
    with torch.no_grad():
        expected = model(points)
        actual = model.cuda()(points.cuda())
    for name in ("normal", "weights", "beta"):
        torch.testing.assert_close(
            getattr(actual, name).cpu(), getattr(expected, name), rtol=1e-4, atol=1e-4
        )


def _bad_jet_inputs():
    points = torch.rand(2, 16, 3)
    weights = torch.rand(2, 16)
    nan_weights = weights.clone()
    nan_weights[1, 3] = float("nan")
    return {
        "NaN weights": (lambda: jet_fit(points, nan_weights, 2), "expected finite weights"),
        "negative weights": (lambda: jet_fit(points, -weights, 2), "expected non-negative"),
        "order 5": (lambda: jet_fit(points, weights, 5), r"expected order in \[1, 4\], got 5"),
        "order 0": (lambda: jet_fit(points, weights, 0), r"expected order in \[1, 4\], got 0"),
        "points not (B, P, 3)": (
            lambda: jet_fit(points[..., :2], weights, 2),
            r"expected points of shape \(B, P, 3\), got \[2, 16, 2\]",
        ),
        "integer points": (
            lambda: jet_fit(points.long(), weights.long(), 2),
            "expected points of dtype float32 or float64, got Long",
        ),
        "weights not (B, P)": (
            lambda: jet_fit(points, weights[:, :8], 2),
            r"expected weights of shape \(B, P\), got \[2, 8\]",
        ),
        "float64 weights": (
            lambda: jet_fit(points, weights.double(), 2),
            r"expected weights of the same dtype as points \(Float\), got Double",
        ),
    }


def _bad_feature_inputs():
    features = torch.randn(2, 4, 10)
    nan_features = features.clone()
    nan_features[0, 1, 2] = float("nan")
    return {
        "k > P": (lambda: feature_knn(features, 11), r"expected k in \[1, 10\]"),
        "NaN features": (lambda: feature_knn(nan_features, 3), "expected finite features"),
        "not (B, C, P)": (lambda: feature_knn(features[0], 3), "expected features of shape"),
        "integer features": (
            lambda: feature_knn(features.long(), 3),
            "expected features of dtype float32 or float64, got Long",
        ),
    }


@pytest.mark.parametrize("case", [*_bad_jet_inputs(), *_bad_feature_inputs()])
def test_bad_inputs_fail_alike_on_every_device(case, request):
    """The twins that serve other devices get the kernels' checks first: the same error, not a
    NaN, an IndexError or a broadcasting error from deep inside the twin."""
    call, message = {**_bad_jet_inputs(), **_bad_feature_inputs()}[case]
    with pytest.raises(RuntimeError, match=message) as on_cpu:
        call()
    request.getfixturevalue("routed_off_the_cpu")
    with pytest.raises(RuntimeError, match=message) as routed:
        call()
    # The same message: the kernel's first line (TORCH_CHECK adds its C++ frames below it).
    assert str(routed.value) == str(on_cpu.value).splitlines()[0]


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda: jet_fit(torch.rand(1, 16, 3), torch.rand(1, 16), 2.7), TypeError,
         r"graphfit.ops.jet_fit: expected order as an int, got 2.7"),
        (lambda: feature_knn(torch.randn(1, 4, 10), 3.0), TypeError,
         r"graphfit.ops.feature_knn: expected k as an int, got 3.0"),
        (lambda: extract_patches(torch.rand(50, 3), torch.arange(3), 16.9), TypeError,
         r"graphfit.ops.extract_patches: expected k as an int, got 16.9"),
        (lambda: feature_knn(torch.randn(1, 4, 10).numpy(), 4), TypeError,
         r"graphfit.ops.feature_knn: expected features to be a torch.Tensor, got ndarray"),
        (lambda: jet_fit(torch.rand(1, 16, 3).numpy(), torch.rand(1, 16), 2), TypeError,
         r"graphfit.ops.jet_fit: expected points to be a torch.Tensor, got ndarray"),
    ],
)  # fmt: skip
def test_loose_argument_types(call, error, message):
    with pytest.raises(error, match=message):
        call()
