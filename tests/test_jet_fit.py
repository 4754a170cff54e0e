"""graphfit::jet_fit and its backward: reference, analytic truth, gradients, degenerate patches,
invariances and errors."""

import math

import pytest
import torch

from graphfit.ops import JetFit, jet_coefficient_count, jet_curvatures, jet_fit, jet_normals_at
from graphfit.ops.reference import jet_fit_ref
from graphfit.synthetic import height_field_normals, height_field_patches

ORDERS = [1, 2, 3, 4]
DTYPES = [torch.float32, torch.float64]
# The C++ op solves in float64 for both dtypes, so float32 results are compared with the reference
# run in float64 on the same (float32-representable) inputs, up to float32 rounding of the outputs.
TOLERANCE = {torch.float32: 1e-5, torch.float64: 1e-10}


def noisy_patches(batch, points, order, generator, dtype=torch.float64, noise=0.02):
    coefficients = 0.5 * torch.randn(batch, jet_coefficient_count(order), generator=generator)
    patches = height_field_patches(coefficients.to(dtype), points, generator, noise)
    weights = 0.01 + torch.rand(batch, points, generator=generator, dtype=dtype)
    return patches, weights


def assert_fits_close(actual, expected, tol):
    torch.testing.assert_close(actual.beta, expected.beta, rtol=tol, atol=tol)
    torch.testing.assert_close(actual.normal, expected.normal, rtol=tol, atol=tol)
    torch.testing.assert_close(
        actual.neighbor_normals, expected.neighbor_normals, rtol=tol, atol=tol
    )
    assert torch.equal(actual.fitted_order, expected.fitted_order)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("batch,points", [(1, 16), (37, 100), (5, 256)])
def test_matches_reference(dtype, order, batch, points, generator):
    patches, weights = noisy_patches(batch, points, order, generator, dtype)
    expected = jet_fit_ref(patches.double(), weights.double(), order)
    actual = jet_fit(patches, weights, order)
    assert actual.beta.dtype == dtype
    assert_fits_close(
        actual,
        JetFit(*[t.to(a.dtype) for t, a in zip(expected, actual, strict=True)]),
        TOLERANCE[dtype],
    )


@pytest.mark.parametrize("order", [3, 4])
def test_recovers_exact_cubic(order, generator):
    """An order-3 (or 4) fit of an exact cubic height field returns its coefficients (float64)."""
    cubic = torch.randn(6, jet_coefficient_count(3), generator=generator, dtype=torch.float64)
    patches = height_field_patches(cubic, 64, generator)
    fit = jet_fit(patches, torch.rand(6, 64, generator=generator, dtype=torch.float64), order)
    expected = torch.cat([cubic, cubic.new_zeros(6, jet_coefficient_count(order) - 10)], -1)
    torch.testing.assert_close(fit.beta, expected, rtol=0, atol=1e-8)
    x, y = patches[..., 0], patches[..., 1]
    torch.testing.assert_close(
        fit.neighbor_normals, height_field_normals(cubic, x, y), rtol=0, atol=1e-8
    )
    torch.testing.assert_close(fit.normal, fit.neighbor_normals[:, 0], rtol=0, atol=1e-12)


def sphere_cap(batch, points, max_polar_angle, radius, generator):
    """Patches on a sphere's cap about its top, the query (polar angle 0) first and at the
    origin: (points (B, P, 3), outward normals (B, P, 3)), float64."""
    theta = max_polar_angle * torch.rand(batch, points, generator=generator, dtype=torch.float64)
    phi = 2 * math.pi * torch.rand(batch, points, generator=generator, dtype=torch.float64)
    theta[:, 0] = 0
    outward = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], -1)
    top = torch.tensor([0.0, 0.0, radius], dtype=torch.float64)
    return radius * outward - top, outward


def test_sphere_cap_normals(generator):
    """A cubic jet of a noiseless sphere cap (polar angle < 0.2 rad) has normals within a fraction
    of a degree of the sphere's, at the query and at every neighbour."""
    points, outward = sphere_cap(8, 128, 0.2, 2.0, generator)
    fit = jet_fit(points, torch.ones(8, 128, dtype=torch.float64), 3)
    neighbor_error = torch.rad2deg(
        torch.arccos((fit.neighbor_normals * outward).sum(-1).clamp(max=1))
    )
    query_error = torch.rad2deg(torch.arccos((fit.normal * outward[:, 0]).sum(-1).clamp(max=1)))
    assert neighbor_error.max() < 0.3 and neighbor_error.mean() < 0.06
    assert query_error.max() < 0.03


@pytest.mark.parametrize("fit", [jet_fit, jet_fit_ref])
def test_near_vertical_plane_has_a_unit_normal(fit, generator):
    """Slopes of 1e160 (their squares overflow float64): the normals are still unit vectors,
    (-1, 0, 0) up to rounding, at the query and at every neighbour."""
    xy = torch.rand(2, 50, 2, generator=generator, dtype=torch.float64) - 0.5
    points = torch.cat([xy, 1e160 * xy[..., :1]], -1)
    result = fit(points, torch.ones(2, 50, dtype=torch.float64), 1)
    expected = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(result.normal, expected.expand(2, 3))
    torch.testing.assert_close(result.neighbor_normals, expected.expand(2, 50, 3))


def test_curvatures_of_a_tilted_sphere_cap(generator):
    """A sphere cap of radius 2 seen in a tilted frame (the jet has non-zero slopes): both
    principal curvatures are -1/2 relative to the outward normal, within the quartic jet's
    truncation error."""
    radius = 2.0
    points, _ = sphere_cap(6, 200, 0.15, radius, generator)
    tilt = 0.3
    rotation = torch.tensor(
        [[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]],
        dtype=torch.float64,
    )
    fit = jet_fit(points @ rotation.T, torch.ones(6, 200, dtype=torch.float64), 4)
    assert fit.beta[:, 2].abs().min() > 0.2  # the slope the tilt gives
    torch.testing.assert_close(
        jet_curvatures(fit.beta),
        torch.full((6, 2), -1 / radius, dtype=torch.float64),
        atol=1e-3,
        rtol=0,
    )


def test_curvatures_of_a_saddle_and_of_planes(generator):
    """z = (x^2 - 0.3 y^2) / 2 has curvatures 1 and -0.3 at the origin, exactly; an order-1
    jet has none."""
    xy = torch.rand(3, 64, 2, generator=generator, dtype=torch.float64) - 0.5
    z = 0.5 * (xy[..., :1] ** 2 - 0.3 * xy[..., 1:] ** 2)
    fit = jet_fit(torch.cat([xy, z], -1), torch.ones(3, 64, dtype=torch.float64), 3)
    expected = torch.tensor([[1.0, -0.3]], dtype=torch.float64).expand(3, 2)
    torch.testing.assert_close(jet_curvatures(fit.beta), expected, atol=1e-10, rtol=0)
    plane = jet_fit(torch.cat([xy, z], -1), torch.ones(3, 64, dtype=torch.float64), 1)
    assert torch.equal(jet_curvatures(plane.beta), torch.zeros(3, 2, dtype=torch.float64))


def test_jet_normals_at_match_the_neighbor_normals(generator):
    """Evaluated at the patch points, jet_normals_at gives the op's neighbour normals; at the
    origin, its normal."""
    points = height_field_patches(
        torch.randn(4, 10, generator=generator, dtype=torch.float64), 40, generator, noise=0.01
    )
    fit = jet_fit(points, torch.ones(4, 40, dtype=torch.float64), 3)
    torch.testing.assert_close(jet_normals_at(fit.beta, points[..., :2]), fit.neighbor_normals)
    origin = torch.zeros(4, 1, 2, dtype=torch.float64)
    torch.testing.assert_close(jet_normals_at(fit.beta, origin)[:, 0], fit.normal)


def test_jet_coefficient_count_errors():
    with pytest.raises(
        ValueError,
        match=r"expected beta with \(n\+1\)\(n\+2\)/2 columns for an "
        r"order n in \[0, 4\], got shape \(2, 7\)",
    ):
        jet_curvatures(torch.zeros(2, 7))


@pytest.mark.parametrize("scale", [1e-8, 1e-3, 1e3, 1e8])
def test_scale_invariant_normals(scale, generator):
    """Conditioning by h makes tiny and huge patches give the normals of the unit-size patch."""
    patches, weights = noisy_patches(16, 64, 3, generator)
    unit = jet_fit(patches, weights, 3)
    scaled = jet_fit(patches * scale, weights, 3)
    torch.testing.assert_close(scaled.normal, unit.normal, rtol=0, atol=1e-9)
    torch.testing.assert_close(scaled.neighbor_normals, unit.neighbor_normals, rtol=0, atol=1e-9)


def test_weight_scale_invariance(generator):
    patches, weights = noisy_patches(8, 50, 3, generator)
    torch.testing.assert_close(
        jet_fit(patches, 1e6 * weights, 3).beta,
        jet_fit(patches, weights, 3).beta,
        rtol=1e-10,
        atol=1e-12,
    )


def gradcheck_inputs(kind, generator):
    batch, points = 3, 14
    patches, weights = noisy_patches(batch, points, 2, generator, noise=0.05)
    if kind == "planar":
        patches[..., 2] = 0
    elif kind == "nearly_planar":
        patches[..., 2] = 1e-4 * torch.randn(
            batch, points, generator=generator, dtype=torch.float64
        )
    return patches.requires_grad_(), weights.requires_grad_()


@pytest.mark.parametrize("kind", ["random", "planar", "nearly_planar"])
@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck(kind, order, generator):
    patches, weights = gradcheck_inputs(kind, generator)
    assert torch.autograd.gradcheck(lambda p, w: jet_fit(p, w, order)[:3], (patches, weights))


@pytest.mark.parametrize("order", ORDERS)
def test_gradients_match_reference_autograd(order, generator):
    patches, weights = noisy_patches(9, 40, order, generator)
    patches.requires_grad_()
    weights.requires_grad_()
    seeds = [
        torch.randn(s, generator=generator, dtype=torch.float64)
        for s in [(9, jet_coefficient_count(order)), (9, 3), (9, 40, 3)]
    ]

    def gradients(fit_fn):
        fit = fit_fn(patches, weights, order)
        loss = sum((out * seed).sum() for out, seed in zip(fit[:3], seeds, strict=True))
        return torch.autograd.grad(loss, (patches, weights))

    for ours, theirs in zip(gradients(jet_fit), gradients(jet_fit_ref), strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-8, atol=1e-9)


def test_gradient_of_points_only(generator):
    """Weights that need no gradient (a constant) are fine."""
    patches, weights = noisy_patches(2, 20, 3, generator)
    patches.requires_grad_()
    jet_fit(patches, weights, 3).normal.sum().backward()
    assert patches.grad.abs().sum() > 0


def test_zero_weights_fall_back_to_order_zero(generator):
    patches, weights = noisy_patches(4, 30, 3, generator)
    weights[1] = 0
    patches.requires_grad_()
    fit = jet_fit(patches, weights, 3)
    assert fit.fitted_order.tolist() == [3, 0, 3, 3]
    assert fit.normal[1].tolist() == [0.0, 0.0, 1.0]
    assert torch.all(fit.neighbor_normals[1] == torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    assert fit.beta[1].abs().max() == 0
    (fit.normal.sum() + fit.neighbor_normals.sum()).backward()
    assert torch.isfinite(patches.grad).all() and patches.grad[1].abs().max() == 0


@pytest.mark.parametrize("degenerate", ["coincident", "collinear"])
def test_degenerate_geometry_gives_z_normal(degenerate, generator):
    patches, weights = noisy_patches(2, 30, 3, generator)
    if degenerate == "coincident":
        patches[0] = torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)
    else:
        patches[0, :, 1] = 0.5 * patches[0, :, 0]
    fit = jet_fit(patches, weights, 3)
    assert fit.fitted_order.tolist() == [0, 3]
    torch.testing.assert_close(fit.normal[0], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(
        fit.beta[0, 0], (weights[0] * patches[0, :, 2]).sum() / weights[0].sum()
    )
    assert_fits_close(fit, jet_fit_ref(patches, weights, 3), 1e-10)


def test_too_few_points_lower_the_order(generator):
    """Five points cannot determine the 10 (or 6) coefficients: order 1 is fitted, exactly."""
    plane = torch.tensor([[0.1, 0.4, -0.3]], dtype=torch.float64)
    patches = height_field_patches(plane, 5, generator)
    fit = jet_fit(patches, torch.ones(1, 5, dtype=torch.float64), 3)
    assert fit.fitted_order.tolist() == [1]
    torch.testing.assert_close(fit.beta[0, :3], plane[0], rtol=0, atol=1e-12)
    assert fit.beta[0, 3:].abs().max() == 0


def test_partially_zero_weights_ignore_those_points(generator):
    patches, weights = noisy_patches(3, 40, 3, generator)
    weights[:, 20:] = 0
    expected = jet_fit(patches[:, :20], weights[:, :20], 3)
    torch.testing.assert_close(
        jet_fit(patches, weights, 3).beta, expected.beta, rtol=1e-9, atol=1e-10
    )


def test_thread_count_invariance(generator, thread_counts):
    patches, weights = noisy_patches(203, 64, 3, generator, torch.float32)
    patches.requires_grad_()
    weights.requires_grad_()
    results = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        fit = jet_fit(patches, weights, 3)
        grads = torch.autograd.grad(
            fit.normal.sum() + fit.neighbor_normals.sum(), (patches, weights)
        )
        results.append([t.detach() for t in (*fit, *grads)])
    for single, multi in zip(*results, strict=True):
        assert torch.equal(single, multi)


def test_non_contiguous_inputs(generator):
    patches, weights = noisy_patches(6, 30, 3, generator)
    strided_points = patches.transpose(1, 2).contiguous().transpose(1, 2)
    strided_weights = torch.stack([weights, weights], -1)[..., 0]
    assert not strided_points.is_contiguous() and not strided_weights.is_contiguous()
    assert_fits_close(jet_fit(strided_points, strided_weights, 3), jet_fit(patches, weights, 3), 0)


def test_batched_equals_one_at_a_time(generator):
    patches, weights = noisy_patches(7, 33, 4, generator)
    batched = jet_fit(patches, weights, 4)
    for b in range(7):
        single = jet_fit(patches[b : b + 1], weights[b : b + 1], 4)
        assert torch.equal(single.beta, batched.beta[b : b + 1])
        assert torch.equal(single.neighbor_normals, batched.neighbor_normals[b : b + 1])


def test_empty_batch():
    fit = jet_fit(torch.zeros(0, 10, 3), torch.zeros(0, 10), 3)
    assert fit.beta.shape == (0, 10) and fit.neighbor_normals.shape == (0, 10, 3)


@pytest.mark.parametrize(
    "points,weights,order,message",
    [
        (
            torch.zeros(4, 7, 2),
            torch.ones(4, 7),
            3,
            r"expected points of shape \(B, P, 3\), got \[4, 7, 2\]",
        ),
        (
            torch.zeros(4, 7, 3, dtype=torch.int32),
            torch.ones(4, 7),
            3,
            "expected points of dtype float32 or float64, got Int",
        ),
        (
            torch.zeros(4, 7, 3),
            torch.ones(4, 7, 1),
            3,
            r"expected weights of shape \(B, P\), got \[4, 7, 1\]",
        ),
        (
            torch.zeros(4, 7, 3),
            torch.ones(4, 7, dtype=torch.float64),
            3,
            r"expected weights of the same dtype as points \(Float\), got Double",
        ),
        (torch.zeros(4, 7, 3), torch.ones(4, 7), 0, r"expected order in \[1, 4\], got 0"),
        (torch.zeros(4, 7, 3), torch.ones(4, 7), 5, r"expected order in \[1, 4\], got 5"),
        (
            torch.zeros(4, 7, 3).index_fill_(1, torch.tensor([2]), math.nan),
            torch.ones(4, 7),
            3,
            r"expected finite points, got nan at \[0, 2, 0\]",
        ),
        (
            torch.zeros(4, 7, 3),
            torch.ones(4, 7).index_fill_(1, torch.tensor([6]), math.inf),
            3,
            r"expected finite weights, got inf at \[0, 6\]",
        ),
        (torch.zeros(4, 7, 3), -torch.ones(4, 7), 3, "expected non-negative weights, got -1"),
    ],
)
def test_errors(points, weights, order, message):
    with pytest.raises(RuntimeError, match="graphfit::jet_fit: " + message):
        jet_fit(points, weights, order)


def backward_args(**overrides):
    batch, points, order = 2, 5, 2
    args = {
        "grad_beta": torch.zeros(batch, 6),
        "grad_normal": torch.zeros(batch, 3),
        "grad_neighbor_normals": torch.zeros(batch, points, 3),
        "points": torch.rand(batch, points, 3),
        "weights": torch.ones(batch, points),
        "fitted_order": torch.full((batch,), order),
        "order": order,
    }
    args.update(overrides)
    return args


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"order": 7}, r"expected order in \[1, 4\], got 7"),
        ({"points": torch.rand(2, 5)}, r"expected points of shape \(B, P, 3\), got \[2, 5\]"),
        (
            {"points": torch.zeros(2, 5, 3, dtype=torch.long)},
            "expected points of dtype float32 or float64, got Long",
        ),
        ({"weights": torch.ones(2, 4)}, r"expected weights of shape \(B, P\), got \[2, 4\]"),
        (
            {"grad_beta": torch.zeros(2, 10)},
            r"expected grad_beta of shape \(B, \(order \+ 1\)\(order \+ 2\) / 2\), got \[2, 10\]",
        ),
        (
            {"grad_normal": torch.zeros(2, 2)},
            r"expected grad_normal of shape \(B, 3\), got \[2, 2\]",
        ),
        (
            {"grad_neighbor_normals": torch.zeros(2, 3)},
            r"expected grad_neighbor_normals of shape \(B, P, 3\), got \[2, 3\]",
        ),
        (
            {"fitted_order": torch.full((3,), 2)},
            r"expected fitted_order of shape \(B,\), got \[3\]",
        ),
        ({"fitted_order": torch.full((2,), 2.0)}, "expected fitted_order of dtype Long, got Float"),
        (
            {"fitted_order": torch.tensor([2, 3])},
            r"expected fitted_order in \[0, 3\), got values in \[2, 3\]",
        ),
        (
            {"weights": torch.ones(2, 5, dtype=torch.float64)},
            r"expected weights of the same dtype as points \(Float\), got Double",
        ),
        (
            {"grad_beta": torch.zeros(2, 6, dtype=torch.float64)},
            r"expected grad_beta of the same dtype as points \(Float\), got Double",
        ),
        (
            {"grad_normal": torch.zeros(2, 3, dtype=torch.float64)},
            r"expected grad_normal of the same dtype",
        ),
        (
            {"grad_neighbor_normals": torch.zeros(2, 5, 3, dtype=torch.float64)},
            r"expected grad_neighbor_normals of the same dtype",
        ),
    ],
)
def test_backward_errors(overrides, message):
    with pytest.raises(RuntimeError, match="graphfit::_jet_fit_backward: " + message):
        torch.ops.graphfit._jet_fit_backward(**backward_args(**overrides))


def test_double_backward_is_refused(generator):
    patches, weights = noisy_patches(2, 20, 3, generator)
    patches.requires_grad_()
    (grad,) = torch.autograd.grad(
        jet_fit(patches, weights, 3).normal.sum(), patches, create_graph=True
    )
    with pytest.raises(RuntimeError, match="graphfit::_jet_fit_backward: double backward is not"):
        grad.sum().backward()
