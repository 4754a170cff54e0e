"""graphfit::edge_mlp_max against its pure-PyTorch twin: values (float32, float64, any depth,
expanded and strided inputs), thread-count independence, opcheck, the refusal of gradients and
every error message."""

import re

import pytest
import torch

from graphfit.ops import edge_mlp_max, feature_knn
from graphfit.ops.reference import edge_mlp_max_ref

SLOPE = 0.2


def make_inputs(generator, dtype=torch.float64, batch=3, points=40, widths=(12, 16, 8), k=7):
    """Inputs of an MLP with len(widths) - 1 layers over a feature kNN graph."""
    features = torch.randn(batch, points, widths[0], generator=generator, dtype=dtype)
    idx = feature_knn(features.transpose(1, 2), k)
    per_neighbor = torch.randn(batch, points, widths[0], generator=generator, dtype=dtype)
    weights = [
        torch.randn(c_out, c_in, generator=generator, dtype=dtype) / c_in**0.5
        for c_in, c_out in zip(widths[:-1], widths[1:], strict=True)
    ]
    shifts = [torch.randn(batch, points, c, generator=generator, dtype=dtype) for c in widths[1:]]
    return per_neighbor, features, idx, weights, shifts


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("widths", [(12,), (12, 16), (12, 16, 8), (5, 33, 3, 9)])
# Slopes >= 0 pool the last product before its shift and activation (exact for a
# non-decreasing activation); a negative slope takes the general path.
@pytest.mark.parametrize("slope", [SLOPE, -0.5])
def test_matches_reference(dtype, widths, slope, generator):
    args = make_inputs(generator, dtype, widths=widths)
    actual = edge_mlp_max(*args, slope)
    expected = edge_mlp_max_ref(*args, slope)
    assert actual.shape == (3, 40, widths[-1])
    tolerance = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {}
    torch.testing.assert_close(actual, expected, **tolerance)


def test_relu_slope_and_strided_inputs(generator):
    """Slope 0 (ReLU); per_neighbor as a transposed view, shifts as expanded biases, idx as a
    k2 slice of a k1 graph: read through their strides, no difference in the result."""
    per_neighbor, per_center, idx, weights, _ = make_inputs(generator, k=9)
    strided = per_neighbor.transpose(1, 2).contiguous().transpose(1, 2)
    biases = [torch.randn(w.shape[0], generator=generator, dtype=w.dtype) for w in weights]
    shifts = [b.expand(3, 40, -1) for b in biases]
    actual = edge_mlp_max(strided, per_center, idx[..., :4], weights, shifts, 0.0)
    expected = edge_mlp_max_ref(
        per_neighbor,
        per_center,
        idx[..., :4].contiguous(),
        weights,
        [s.contiguous() for s in shifts],
        0.0,
    )
    torch.testing.assert_close(actual, expected)


def test_one_neighbor_is_the_point_itself(generator):
    """k = 1 with idx[i] = i and no layers: the activation of per_neighbor + per_center."""
    per_neighbor, per_center, _, _, _ = make_inputs(generator)
    idx = torch.arange(40).expand(3, 40)[..., None]
    expected = torch.nn.functional.leaky_relu(per_neighbor + per_center, SLOPE)
    torch.testing.assert_close(edge_mlp_max(per_neighbor, per_center, idx, [], [], SLOPE), expected)


def at_one_and_two_threads(args) -> list[torch.Tensor]:
    """edge_mlp_max on ``args`` at 1 and at 2 threads (the caller's setting restored)."""
    previous = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(edge_mlp_max(*args, SLOPE))
    finally:
        torch.set_num_threads(previous)
    return results


def test_independent_of_thread_count(generator):
    args = make_inputs(generator, torch.float32, batch=9, points=64, widths=(32, 32, 32), k=10)
    single, double = at_one_and_two_threads(args)
    assert torch.equal(single, double)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
# The small preset's two branches: k2 = 10 with two layers, k1 = 20 with one.
@pytest.mark.parametrize("widths,k", [((32, 32, 32), 10), ((64, 64), 20)])
def test_independent_of_the_batch_around_a_patch(dtype, widths, k, generator):
    """A patch's output is bitwise the same alone, in part of the batch or in all of it (blocks of
    the product route and of Eigen's then hold other points): estimate_normals' float32 results
    do not depend on how patches are batched."""
    args = make_inputs(generator, dtype, batch=37, points=50, widths=widths, k=k)
    full = edge_mlp_max(*args, SLOPE)
    per_neighbor, per_center, idx, weights, shifts = args
    for start, stop in ((3, 4), (5, 20), (1, 37)):
        part = edge_mlp_max(
            per_neighbor[start:stop], per_center[start:stop], idx[start:stop], weights,
            [s[start:stop] for s in shifts], SLOPE,
        )  # fmt: skip
        assert torch.equal(part, full[start:stop]), (start, stop)


@pytest.mark.parametrize("widths", [(12,), (12, 16), (64, 64, 64), (5, 33, 3, 9)])
@pytest.mark.parametrize("slope", [SLOPE, -0.5])
def test_bfloat16_matches_reference_within_its_rounding(widths, slope, generator):
    """bfloat16 inputs: products in oneDNN's bfloat16 kernels, each layer's activations rounded
    to bfloat16 (8 significant bits): within 3% of the largest output of the float32 reference on
    the same inputs (measured: under 1%), over more points than one block holds."""
    args = make_inputs(generator, torch.float32, batch=4, points=100, widths=widths)
    per_neighbor, per_center, idx, weights, shifts = (
        [t.bfloat16() for t in a]
        if isinstance(a, list)
        else a.bfloat16()
        if a.is_floating_point()
        else a
        for a in args
    )
    actual = edge_mlp_max(per_neighbor, per_center, idx, weights, shifts, slope)
    assert actual.dtype == torch.bfloat16 and actual.shape == (4, 100, widths[-1])
    expected = edge_mlp_max_ref(
        per_neighbor.float(), per_center.float(), idx, [w.float() for w in weights],
        [s.float() for s in shifts], slope,
    )  # fmt: skip
    error = (actual.float() - expected).abs().max()
    assert error <= 0.03 * expected.abs().max()


def test_bfloat16_expanded_shifts_and_thread_count(generator):
    """bfloat16 shifts given as expanded biases (stride 0, never copied) give what their
    contiguous copies give, at any thread count."""
    per_neighbor, per_center, idx, weights, _ = make_inputs(
        generator, torch.float32, batch=9, points=64, widths=(32, 32, 32), k=10
    )
    biases = [torch.randn(w.shape[0], generator=generator).bfloat16() for w in weights]
    shifts = [b.expand(9, 64, -1) for b in biases]
    weights = [w.bfloat16() for w in weights]
    args = [per_neighbor.bfloat16(), per_center.bfloat16(), idx, weights, shifts]
    single, double = at_one_and_two_threads(args)
    assert torch.equal(single, double)
    contiguous = [s.contiguous() for s in shifts]
    assert torch.equal(single, edge_mlp_max(*args[:4], contiguous, SLOPE))


def test_autocast_runs_the_bfloat16_kernel(generator):
    args = make_inputs(generator, torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = edge_mlp_max(*args, SLOPE)
    assert out.dtype == torch.bfloat16
    expected = edge_mlp_max_ref(*args, SLOPE)
    assert (out.float() - expected).abs().max() <= 0.03 * expected.abs().max()


def test_empty_batch(generator):
    per_neighbor, per_center, idx, weights, shifts = make_inputs(generator, batch=0)
    out = edge_mlp_max(per_neighbor, per_center, idx, weights, shifts, SLOPE)
    assert out.shape == (0, 40, 8)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck(dtype, generator):
    per_neighbor, per_center, idx, weights, shifts = make_inputs(generator, dtype)
    torch.library.opcheck(
        torch.ops.graphfit.edge_mlp_max.default,
        (per_neighbor, per_center, idx, weights, shifts, SLOPE),
    )


def test_refuses_inputs_that_require_grad(generator):
    per_neighbor, per_center, idx, weights, shifts = make_inputs(generator)
    weights[1].requires_grad_(True)
    message = "graphfit::edge_mlp_max: expected inputs that do not require grad"
    with pytest.raises(RuntimeError, match=re.escape(message) + r".*\['weights\[1\]'\]"):
        edge_mlp_max(per_neighbor, per_center, idx, weights, shifts, SLOPE)
    with torch.no_grad():  # without autograd there is nothing to refuse
        edge_mlp_max(per_neighbor, per_center, idx, weights, shifts, SLOPE)


def _replace(args, position, value):
    args = list(args)
    args[position] = value
    return args


ERRORS = [
    (
        lambda a: _replace(a, 0, a[0].int()),
        "expected per_neighbor of dtype float32, float64 or bfloat16, got Int",
    ),
    (
        lambda a: _replace(a, 0, a[0][0]),
        r"expected per_neighbor of shape \(B, P, C\), got \[40, 12\]",
    ),
    (
        lambda a: _replace(a, 0, a[0][..., :0]),
        r"expected per_neighbor with C >= 1 channels, got \[3, 40, 0\]",
    ),
    (
        lambda a: _replace(a, 1, a[1].float()),
        r"expected per_center of the same dtype as per_neighbor \(Double\), got Float",
    ),
    (
        lambda a: _replace(a, 1, a[1][:, :5]),
        r"expected per_center of shape \(B, P, C\) of per_neighbor, got \[3, 5, 12\]",
    ),
    (lambda a: _replace(a, 2, a[2].int()), "expected idx of dtype Long, got Int"),
    (lambda a: _replace(a, 2, a[2][:2]), r"expected idx of shape \(B, P, k\), got \[2, 40, 7\]"),
    (
        lambda a: _replace(a, 2, a[2][..., :0]),
        r"expected idx with k >= 1 neighbours, got \[3, 40, 0\]",
    ),
    (lambda a: _replace(a, 2, a[2] + 5), r"expected idx in \[0, 40\), got values in \[5, 44\]"),
    (lambda a: _replace(a, 2, a[2] - 1), r"expected idx in \[0, 40\), got values in \[-1, 38\]"),
    (lambda a: _replace(a, 4, a[4][:1]), r"expected as many shifts as weights \(2\), got 1"),
    (
        lambda a: _replace(a, 3, [a[3][0].float(), a[3][1]]),
        r"expected weights\[0\] of the same dtype as per_neighbor \(Double\), got Float",
    ),
    (
        lambda a: _replace(a, 3, [a[3][0][:, :5], a[3][1]]),
        r"expected weights\[0\] of shape \(C_out, 12\), got \[16, 5\]",
    ),
    (
        lambda a: _replace(a, 3, [a[3][0], a[3][1][:0, :]]),
        r"expected weights\[1\] with C_out >= 1, got \[0, 16\]",
    ),
    (
        lambda a: _replace(a, 4, [a[4][0].float(), a[4][1]]),
        r"expected shifts\[0\] of the same dtype as per_neighbor \(Double\), got Float",
    ),
    (
        lambda a: _replace(a, 4, [a[4][0], a[4][1][..., :3]]),
        r"expected shifts\[1\] of shape \(3, 40, 8\), got \[3, 40, 3\]",
    ),
    (lambda a: _replace(a, 5, float("nan")), "expected a finite negative_slope, got nan"),
]


@pytest.mark.parametrize("corrupt, message", ERRORS)
def test_errors(corrupt, message, generator):
    args = corrupt([*make_inputs(generator), SLOPE])
    with pytest.raises(RuntimeError, match=r"graphfit::edge_mlp_max: " + message):
        torch.ops.graphfit.edge_mlp_max(*args)
