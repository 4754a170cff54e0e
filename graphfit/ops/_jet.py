"""Weighted least-squares n-jet fitting: ``graphfit::jet_fit`` and its hand-written backward."""

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from graphfit.ops import reference
from graphfit.ops._autograd import refuse_double_backward
from graphfit.ops._device import check_jet_fit_inputs, int_argument, on_cpu, tensor_arguments
from graphfit.ops._jet_orders import (
    MAX_JET_ORDER,
    jet_coefficient_count,
    jet_monomials,
    jet_order_of,
)
from graphfit.ops._results import JetFit

__all__ = ["jet_curvatures", "jet_fit", "jet_normals_at"]


def jet_fit(points: Tensor, weights: Tensor, order: int = 3) -> JetFit:
    """Fits a weighted least-squares n-jet z = f(x, y) to each patch (GraphFit eqs. 1-6).

    Solves ``beta = argmin sum_i w_i (f(x_i, y_i) - z_i)^2``, the weighted normal equations
    ``(M^T W M) beta = M^T W z`` (Cazals and Pouget, "Estimating differential quantities using
    polynomial fitting of osculating jets", CAGD 2005; Li et al., "GraphFit", ECCV 2022).

    Args:
        points: (B, P, 3) float32 or float64, points in the patch frame (query at the origin).
            Differentiable.
        weights: (B, P) same dtype, finite and non-negative; only their ratios matter.
            Differentiable.
        order: jet order n in [1, 4]. Default 3, as in the paper.

    Returns:
        :class:`JetFit`. The fit runs in float64 internally, with x, y divided by
        ``h = (mean|x| + mean|y|) / 2`` for conditioning. Degenerate patches follow a fixed rule:
        the order is lowered until the Cholesky factorisation of the normalised normal equations
        has all squared pivots >= 1e-12; order 0 (no usable weight, or all points coincident or
        collinear in xy) gives the weighted mean height and the normal (0, 0, 1). Never NaN, never
        random. Gradients with respect to ``points`` and ``weights`` come from a C++ backward
        pass (no double backward). Off the CPU (e.g. CUDA) it runs as
        :func:`graphfit.ops.reference.jet_fit_ref` in float64, differentiable by autograd.

    Example:
        >>> xy = torch.rand(4, 64, 2, dtype=torch.float64) - 0.5
        >>> z = 0.3 * xy[..., :1] - 0.2 * xy[..., 1:]
        >>> fit = jet_fit(torch.cat([xy, z], -1), torch.ones(4, 64, dtype=torch.float64), 1)
        >>> fit.beta[0, 1:].tolist()  # doctest: +ELLIPSIS
        [0.3..., -0.2...]
    """
    tensor_arguments("jet_fit", points=points, weights=weights)
    order = int_argument("jet_fit", "order", order)
    if not on_cpu(points, weights):
        check_jet_fit_inputs(points, weights, order)

        # In float64, as the C++ kernel solves, so the order rule decides the same way.
        fit = reference.jet_fit_ref(points.double(), weights.double(), order)
        return fit._replace(
            beta=fit.beta.to(points.dtype),
            normal=fit.normal.to(points.dtype),
            neighbor_normals=fit.neighbor_normals.to(points.dtype),
        )
    return JetFit(*torch.ops.graphfit.jet_fit(points, weights, order))


def _jet_order(beta: Tensor) -> int:
    order = jet_order_of(beta.shape[-1])
    if order is None:
        raise ValueError(
            f"jet coefficients: expected beta with (n+1)(n+2)/2 columns for an order n in "
            f"[0, {MAX_JET_ORDER}], got shape {tuple(beta.shape)}"
        )
    return order


def _jet_derivatives(beta: Tensor, x: Tensor, y: Tensor) -> tuple[Tensor, ...]:
    """(f_x, f_y, f_xx, f_xy, f_yy) of the jets ``beta`` (B, n_coef) at points (B, Q)."""
    zero = torch.zeros_like(x)
    derivatives = [zero, zero, zero, zero, zero]
    for k, (a, b) in enumerate(jet_monomials(_jet_order(beta))):
        coefficient = beta[:, k, None]
        # d/dx^i dy^j of x^a y^b, for (i, j) = (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)
        for slot, (i, j) in enumerate(((1, 0), (0, 1), (2, 0), (1, 1), (0, 2))):
            if a < i or b < j:
                continue
            factor = math.perm(a, i) * math.perm(b, j)
            term = factor * x ** (a - i) * y ** (b - j)
            derivatives[slot] = derivatives[slot] + coefficient * term
    return tuple(derivatives)


def jet_normals_at(beta: Tensor, xy: Tensor) -> Tensor:
    """Unit normals ``normalize(-f_x, -f_y, 1)`` of jets at given (x, y), as :attr:`JetFit.normal`
    is at the origin and :attr:`JetFit.neighbor_normals` at the patch points.

    Args:
        beta: (B, (n+1)(n+2)/2) jet coefficients as :func:`jet_fit` returns them.
        xy: (B, Q, 2) positions in the jet's frame.

    Returns:
        (B, Q, 3) unit normals, in the dtype of ``beta``.
    """
    fx, fy, *_ = _jet_derivatives(beta, xy[..., 0], xy[..., 1])
    vector = torch.stack([-fx, -fy, torch.ones_like(fx)], -1)
    # Divided by its largest component first, so that near-vertical slopes do not overflow.
    return F.normalize(vector / vector.abs().amax(-1, keepdim=True), dim=-1)


def jet_curvatures(beta: Tensor, xy: Tensor | None = None) -> Tensor:
    """Principal curvatures of jets ``z = f(x, y)``, at the origin (the query point of a patch)
    or at given (x, y).

    The eigenvalues of the shape operator ``I^-1 II`` of the graph, from its first and second
    derivatives (Cazals and Pouget 2005; at the origin ``f_x = beta_1``, ``f_y = beta_2``,
    ``f_xx = 2 beta_3``, ``f_xy = beta_4``, ``f_yy = 2 beta_5``). Signed relative to the jet's
    normal ``(-f_x, -f_y, 1) / |.|`` (:attr:`JetFit.normal`): positive where the surface bends
    towards it, so a sphere with outward normals has -1/r. In the units of the patch
    (1 / length).

    Args:
        beta: (B, (n+1)(n+2)/2) jet coefficients as :func:`jet_fit` returns them, any order n;
            an order-1 jet (or one fitted at order 1) has zero curvatures.
        xy: optional (B, Q, 2) positions in the jet's frame; default the origin.

    Returns:
        (B, 2) curvatures k1 >= k2 at the origin, or (B, Q, 2) at ``xy``; dtype of ``beta``.
    """
    at_origin = xy is None
    if at_origin:
        xy = beta.new_zeros(beta.shape[0], 1, 2)
    fx, fy, fxx, fxy, fyy = _jet_derivatives(beta, xy[..., 0], xy[..., 1])
    length = torch.sqrt(1 + fx**2 + fy**2)
    first = torch.stack([1 + fx**2, fx * fy, fx * fy, 1 + fy**2], -1).unflatten(-1, (2, 2))
    second = (torch.stack([fxx, fxy, fxy, fyy], -1) / length[..., None]).unflatten(-1, (2, 2))
    # I^-1 II has the eigenvalues of the symmetric L^-1 II L^-T, with I = L L^T.
    lower = torch.linalg.cholesky(first)
    half = torch.linalg.solve_triangular(lower, second, upper=False)
    symmetric = torch.linalg.solve_triangular(lower, half.transpose(-1, -2), upper=False)
    curvatures = torch.linalg.eigvalsh(symmetric).flip(-1)
    return curvatures[:, 0] if at_origin else curvatures


@torch.library.register_fake("graphfit::jet_fit")
def _(points: Tensor, weights: Tensor, order: int):
    batch = points.shape[0]
    return (
        points.new_empty((batch, jet_coefficient_count(order))),
        points.new_empty((batch, 3)),
        torch.empty_like(points),
        points.new_empty((batch,), dtype=torch.long),
    )


@torch.library.register_fake("graphfit::_jet_fit_backward")
def _(grad_beta, grad_normal, grad_neighbor_normals, points, weights, fitted_order, order):
    return torch.empty_like(points), torch.empty_like(weights)


def _setup_context(ctx, inputs, output):
    points, weights, order = inputs
    ctx.order = order
    ctx.mark_non_differentiable(output[3])
    ctx.save_for_backward(points, weights, output[3])


def _backward(ctx, grad_beta, grad_normal, grad_neighbor_normals, grad_fitted_order):
    points, weights, fitted_order = ctx.saved_tensors
    grad_points, grad_weights = torch.ops.graphfit._jet_fit_backward(
        grad_beta, grad_normal, grad_neighbor_normals, points, weights, fitted_order, ctx.order
    )
    needs_points, needs_weights, _ = ctx.needs_input_grad
    return (grad_points if needs_points else None, grad_weights if needs_weights else None, None)


torch.library.register_autograd("graphfit::jet_fit", _backward, setup_context=_setup_context)


refuse_double_backward("graphfit::_jet_fit_backward")
