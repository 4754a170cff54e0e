"""graphfit::edge_mlp_max_train and its backward against the pure-PyTorch twin: values, batch
statistics and every gradient (float64 and float32, any depth, shifts or none, negative
BatchNorm scales), gradcheck, thread-count independence, opcheck, the layer's running averages
against nn.BatchNorm, and every error message."""

import re

import pytest
import torch

import graphfit.nn.layers as layers_module
from graphfit.nn.layers import MultiScaleGraphLayer
from graphfit.ops import edge_mlp_max_train, feature_knn
from graphfit.ops.reference import edge_mlp_max_train_ref

SLOPE = 0.2
EPS = 1e-5
# Gradients of the two training routes of a layer, relative to their norm.
GRADIENT_RTOL = {torch.float32: 1e-4, torch.float64: 1e-10}


def make_inputs(
    generator, dtype=torch.float64, batch=3, points=40, widths=(12, 16, 8), k=7, shifted=(0, 1)
):
    """Inputs of a len(widths) - 1 layer MLP over a feature kNN graph; the layers in ``shifted``
    have a per-point shift, the others None; the last layer's first BatchNorm scale is negative
    (its maximum is then the minimum of the pre-activations)."""

    def randn(*shape):
        return torch.randn(*shape, generator=generator, dtype=dtype)

    features = randn(batch, points, widths[0])
    idx = feature_knn(features.transpose(1, 2), k)
    weights = [
        randn(c_out, c_in) / c_in**0.5 for c_in, c_out in zip(widths, widths[1:], strict=False)
    ]
    shifts = [randn(batch, points, c) if i in shifted else None for i, c in enumerate(widths[1:])]
    gammas = [1 + 0.3 * randn(c) for c in widths]
    gammas[-1][0] = -0.7
    betas = [0.2 * randn(c) for c in widths]
    return [randn(batch, points, widths[0]), features, idx, weights, shifts, gammas, betas]


def leaves(args) -> list[torch.Tensor]:
    """The differentiable inputs of ``args``, made leaves that require grad."""
    per_neighbor, per_center, _, weights, shifts, gammas, betas = args
    tensors = [per_neighbor, per_center, *weights, *(s for s in shifts if s is not None)]
    tensors += [*gammas, *betas]
    for tensor in tensors:
        tensor.requires_grad_(True)
    return tensors


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    ("widths", "shifted"), [((12,), ()), ((12, 16), ()), ((12, 16), (0,)), ((12, 16, 8), (1,))]
)
def test_values_statistics_and_gradients_match_reference(dtype, widths, shifted, generator):
    args = make_inputs(generator, dtype, widths=widths, shifted=shifted)
    inputs = leaves(args)
    actual = edge_mlp_max_train(*args, EPS, SLOPE)
    expected = edge_mlp_max_train_ref(*args, EPS, SLOPE)
    tolerance = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {}
    torch.testing.assert_close(actual.out, expected.out, **tolerance)
    for name in ("means", "variances"):
        for mine, theirs in zip(getattr(actual, name), getattr(expected, name), strict=True):
            torch.testing.assert_close(mine, theirs, **tolerance)
            assert not mine.requires_grad
    grad_out = torch.randn(actual.out.shape, generator=generator, dtype=dtype)
    mine = torch.autograd.grad(actual.out, inputs, grad_out)
    theirs = torch.autograd.grad(expected.out, inputs, grad_out)
    for index, (a, b) in enumerate(zip(mine, theirs, strict=True)):
        scale = b.abs().max().clamp_min(1e-12)
        rtol = 1e-4 if dtype == torch.float32 else 1e-10
        assert (a - b).abs().max() <= rtol * scale, f"gradient of input {index}"


def test_gradcheck(generator):
    args = make_inputs(generator, batch=2, points=10, widths=(3, 4, 2), k=4, shifted=(1,))
    inputs = leaves(args)
    _, _, idx, weights, shifts, gammas, _ = args
    layers = len(weights)

    def function(*tensors):
        per_neighbor, per_center, *rest = tensors
        weights, rest = rest[:layers], rest[layers:]
        shift, rest = rest[0], rest[1:]
        gammas, betas = rest[: layers + 1], rest[layers + 1 :]
        out = edge_mlp_max_train(
            per_neighbor, per_center, idx, weights, [None, shift], gammas, betas, EPS, SLOPE
        )
        return out.out

    assert torch.autograd.gradcheck(function, tuple(inputs), atol=1e-7)


def test_independent_of_thread_count(generator, thread_counts):
    args = make_inputs(generator, torch.float32, batch=9, points=64, widths=(32, 32, 32), k=10)
    results = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        inputs = leaves(args)
        out = edge_mlp_max_train(*args, EPS, SLOPE).out
        results.append([out, *torch.autograd.grad(out.sum(), inputs)])
    for a, b in zip(*results, strict=True):
        assert torch.equal(a, b)


def test_opcheck(generator):
    args = make_inputs(generator, batch=2, points=12, widths=(4, 5, 3), k=3, shifted=(1,))
    leaves(args)
    args[4] = [torch.empty(0, dtype=torch.float64), args[4][1]]  # the op's "no shift"
    torch.library.opcheck(torch.ops.graphfit.edge_mlp_max_train.default, (*args, EPS, SLOPE))


def test_bfloat16_weights_multiply_in_bfloat16(generator):
    """bfloat16 weights with float32 inputs: the products rounded to bfloat16, everything else in
    float32; values and gradients (the weights' in bfloat16) as close to float32's as the twin's
    with the same rounding of its products (autograd's bfloat16 products)."""
    args = make_inputs(generator, torch.float32)
    reduced = [*args[:3], [w.bfloat16() for w in args[3]], *args[4:]]
    results = {}
    for name, op, inputs in (
        ("float32", edge_mlp_max_train, args),
        ("kernel", edge_mlp_max_train, reduced),
        ("twin", edge_mlp_max_train_ref, reduced),
    ):
        inputs = [
            [t.clone() for t in a] if isinstance(a, list) and a and a[0] is not None else a
            for a in inputs
        ]
        tensors = leaves(inputs)
        out = op(*inputs, EPS, SLOPE).out
        results[name] = [out, *torch.autograd.grad(out.sum(), tensors)]
    assert results["kernel"][0].dtype == torch.float32
    for exact, kernel, twin in zip(*results.values(), strict=True):
        assert kernel.dtype == twin.dtype
        kernel_error = (kernel.float() - exact).norm() / exact.norm()
        twin_error = (twin.float() - exact).norm() / exact.norm()
        assert kernel_error <= max(2 * twin_error, 1e-2), (kernel_error, twin_error)


def test_bfloat16_autocast_runs_it_in_float32_with_bfloat16_products(generator):
    args = make_inputs(generator, torch.float32)
    bfloat16 = [a.bfloat16() if torch.is_tensor(a) and a.is_floating_point() else a for a in args]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = edge_mlp_max_train(*bfloat16[:3], *args[3:], EPS, SLOPE).out
    assert out.dtype == torch.float32
    reduced = [*args[:3], [w.bfloat16() for w in args[3]], *args[4:]]
    inputs = [a.bfloat16().float() if torch.is_tensor(a) else a for a in reduced[:2]]
    expected = edge_mlp_max_train(*inputs, *reduced[2:], EPS, SLOPE).out
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


def test_a_training_layer_updates_running_averages_as_batch_norm_does(generator):
    """MultiScaleGraphLayer in train(): the same output and running statistics as the layer as
    written (nn.BatchNorm on the edge tensors), in float64."""
    torch.manual_seed(3)
    fused = MultiScaleGraphLayer(8, k1=6, k2=3).double().train()
    written = MultiScaleGraphLayer(8, k1=6, k2=3, use_reference_ops=True).double().train()
    written.load_state_dict(fused.state_dict())
    features = torch.randn(4, 20, 8, generator=generator, dtype=torch.float64)
    for _ in range(2):
        torch.testing.assert_close(fused(features), written(features))
    for (name, mine), theirs in zip(
        fused.state_dict().items(), written.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(mine, theirs, msg=name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_training_layer_on_the_kernel_equals_its_tensor_form(dtype, generator):
    """MultiScaleGraphLayer.training_kernel True against False: output, every parameter's
    gradient and the running averages."""
    layers = [MultiScaleGraphLayer(16, k1=8, k2=4).to(dtype).train() for _ in range(2)]
    layers[1].load_state_dict(layers[0].state_dict())
    layers[0].training_kernel, layers[1].training_kernel = True, False
    features = torch.randn(4, 30, 16, generator=generator, dtype=dtype)
    outputs = [layer(features) for layer in layers]
    tolerance = {"rtol": 1e-4, "atol": 1e-4} if dtype == torch.float32 else {}
    torch.testing.assert_close(outputs[0], outputs[1], **tolerance)
    grads = [
        torch.autograd.grad(out.square().sum(), list(layer.parameters()))
        for out, layer in zip(outputs, layers, strict=True)
    ]
    # float32: BatchNorm's backward cancels, so each gradient is compared on its norm.
    for mine, theirs in zip(*grads, strict=True):
        assert (mine - theirs).norm() <= GRADIENT_RTOL[dtype] * theirs.norm()
    for (name, mine), theirs in zip(
        layers[0].state_dict().items(), layers[1].state_dict().values(), strict=True
    ):
        torch.testing.assert_close(mine, theirs, msg=name, **tolerance)


def test_a_training_layer_trains_on_the_kernel_on_the_cpu(monkeypatch):
    calls = []
    original = layers_module.edge_mlp_max_train
    monkeypatch.setattr(
        layers_module, "edge_mlp_max_train", lambda *a: calls.append(1) or original(*a)
    )
    layer = MultiScaleGraphLayer(8, k1=6, k2=3).train()
    features = torch.randn(2, 12, 8)
    layer(features)
    assert len(calls) == 2  # one per branch
    with torch.autocast("cpu", dtype=torch.bfloat16):
        layer(features)
    assert len(calls) == 4
    layer.training_kernel = False
    layer(features)
    assert len(calls) == 4


def test_empty_batch(generator):
    args = make_inputs(generator, batch=0)
    inputs = leaves(args)
    out = edge_mlp_max_train(*args, EPS, SLOPE).out
    assert out.shape == (0, 40, 8)
    assert all(g.abs().sum() == 0 for g in torch.autograd.grad(out.sum(), inputs))


def error_cases():
    """(change to the inputs, message) for every check of the op."""
    return [
        (lambda a: a.__setitem__(0, a[0].int()), "expected per_neighbor of dtype float32 or float64, got Int"),
        (lambda a: a.__setitem__(0, a[0][0]), "expected per_neighbor of shape (B, P, C), got [40, 12]"),
        (lambda a: a.__setitem__(0, a[0][..., :0]), "expected per_neighbor with C >= 1 channels, got [3, 40, 0]"),
        (lambda a: a.__setitem__(1, a[1].float()), "expected per_center of the same dtype as per_neighbor (Double), got Float"),
        (lambda a: a.__setitem__(1, a[1][:, :5]), "expected per_center of shape (B, P, C) of per_neighbor, got [3, 5, 12]"),
        (lambda a: a.__setitem__(2, a[2].int()), "expected idx of dtype Long, got Int"),
        (lambda a: a.__setitem__(2, a[2] + 40), "expected idx in [0, 40), got values in [40, 79]"),
        (lambda a: a.__setitem__(2, a[2][..., :0]), "expected idx with k >= 1 neighbours, got [3, 40, 0]"),
        (lambda a: a[3].__setitem__(1, a[3][1].T), "expected weights[1] of shape (C_out, 16), got [16, 8]"),
        (lambda a: a[3].__setitem__(0, a[3][0][:0]), "expected weights[0] with C_out >= 1, got [0, 12]"),
        (lambda a: a[3].__setitem__(0, a[3][0].bfloat16()), "expected weights[0] of the same dtype as per_neighbor (Double), or bfloat16 with float32 per_neighbor, got BFloat16"),
        (lambda a: a[4].__setitem__(1, a[4][1][:, :, :3]), "expected shifts[1] of shape (3, 40, 8), got [3, 40, 3]"),
        (lambda a: a[4].pop(), "expected as many shifts as weights (2), got 1"),
        (lambda a: a[5].pop(), "expected 3 gammas (one per layer, weights + 1), got 2"),
        (lambda a: a[6].__setitem__(2, a[6][2][:2]), "expected betas[2] of shape (8), got [2]"),
    ]  # fmt: skip


@pytest.mark.parametrize(("change", "message"), error_cases())
def test_error_messages(change, message, generator):
    args = make_inputs(generator)
    change(args)
    with pytest.raises(RuntimeError, match=re.escape(f"graphfit::edge_mlp_max_train: {message}")):
        edge_mlp_max_train(*args, EPS, SLOPE)


@pytest.mark.parametrize(
    ("eps", "slope", "message"),
    [
        (0.0, SLOPE, "expected a finite eps > 0, got 0"),
        (EPS, -0.1, "expected a finite negative_slope >= 0 (a non-decreasing activation), got -0.1"),
        (EPS, float("nan"), "expected a finite negative_slope >= 0"),
    ],
)  # fmt: skip
def test_scalar_error_messages(eps, slope, message, generator):
    args = make_inputs(generator)
    with pytest.raises(RuntimeError, match=re.escape(f"graphfit::edge_mlp_max_train: {message}")):
        edge_mlp_max_train(*args, eps, slope)


def test_flop_counter_counts_the_per_edge_products_forward_and_backward(generator):
    """Two FLOPs per multiply-add of each layer's product on every edge forward, twice that
    backward (the weight and the input gradients), as torch.mm would be counted."""
    from torch.utils.flop_counter import FlopCounterMode

    args = make_inputs(generator, torch.float32, batch=3, points=40, widths=(12, 16, 8), k=7)
    inputs = leaves(args)
    edges = 3 * 40 * 7
    multiply_adds = edges * (16 * 12 + 8 * 16)
    with FlopCounterMode(display=False) as forward:
        result = edge_mlp_max_train(*args, EPS, SLOPE)
    assert forward.get_total_flops() == 2 * multiply_adds
    with FlopCounterMode(display=False) as backward:
        torch.autograd.grad(result.out.sum(), inputs)
    assert backward.get_total_flops() == 4 * multiply_adds
