"""Weighted least-squares n-jet fitting: ``graphfit::jet_fit`` and its hand-written backward."""

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["JetFit", "jet_coefficient_count", "jet_curvatures", "jet_fit"]


class JetFit(NamedTuple):
    """Attributes:
    beta: (B, (n+1)(n+2)/2) coefficients in the order 1, x, y, x^2, xy, y^2, x^3, ...
    normal: (B, 3) unit normal of the jet at the origin.
    neighbor_normals: (B, P, 3) unit normals of the jet at the (x, y) of every patch point.
    fitted_order: (B,) int64 order actually fitted (lower than requested for degenerate patches).
    """

    beta: Tensor
    normal: Tensor
    neighbor_normals: Tensor
    fitted_order: Tensor


def jet_coefficient_count(order: int) -> int:
    """Number of coefficients (n + 1)(n + 2) / 2 of a jet of order n."""
    return (order + 1) * (order + 2) // 2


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
        pass (no double backward).

    Example:
        >>> xy = torch.rand(4, 64, 2, dtype=torch.float64) - 0.5
        >>> z = 0.3 * xy[..., :1] - 0.2 * xy[..., 1:]
        >>> fit = jet_fit(torch.cat([xy, z], -1), torch.ones(4, 64, dtype=torch.float64), 1)
        >>> fit.beta[0, 1:].tolist()  # doctest: +ELLIPSIS
        [0.3..., -0.2...]
    """
    return JetFit(*torch.ops.graphfit.jet_fit(points, weights, int(order)))


def jet_curvatures(beta: Tensor) -> Tensor:
    """Principal curvatures at the origin of jets ``z = f(x, y)`` (the query point of a patch).

    The eigenvalues of the shape operator ``I^-1 II`` of the graph at (0, 0), from the first and
    second derivatives ``f_x = beta_1``, ``f_y = beta_2``, ``f_xx = 2 beta_3``, ``f_xy = beta_4``,
    ``f_yy = 2 beta_5`` (Cazals and Pouget 2005). Signed relative to the jet's normal
    ``(-f_x, -f_y, 1) / |.|`` (:attr:`JetFit.normal`): positive where the surface bends towards
    it, so a sphere with outward normals has -1/r. In the units of the patch (1 / length).

    Args:
        beta: (B, (n+1)(n+2)/2) jet coefficients as :func:`jet_fit` returns them, any order n;
            an order-1 jet (or one fitted at order 1) has zero curvatures.

    Returns:
        (B, 2) curvatures k1 >= k2, in the dtype of ``beta``.
    """
    if beta.shape[-1] < jet_coefficient_count(2):
        return beta.new_zeros(beta.shape[0], 2)
    fx, fy, fxx, fxy, fyy = beta[:, 1], beta[:, 2], 2 * beta[:, 3], beta[:, 4], 2 * beta[:, 5]
    length = torch.sqrt(1 + fx**2 + fy**2)
    first = torch.stack([1 + fx**2, fx * fy, fx * fy, 1 + fy**2], -1).view(-1, 2, 2)
    second = (torch.stack([fxx, fxy, fxy, fyy], -1) / length[:, None]).view(-1, 2, 2)
    # I^-1 II has the eigenvalues of the symmetric L^-1 II L^-T, with I = L L^T.
    lower = torch.linalg.cholesky(first)
    half = torch.linalg.solve_triangular(lower, second, upper=False)
    symmetric = torch.linalg.solve_triangular(lower, half.transpose(1, 2), upper=False)
    return torch.linalg.eigvalsh(symmetric).flip(-1)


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


def _refuse_double_backward(ctx, *grads):
    raise RuntimeError("graphfit::_jet_fit_backward: double backward is not supported")


torch.library.register_autograd(
    "graphfit::_jet_fit_backward",
    _refuse_double_backward,
    setup_context=lambda ctx, inputs, output: None,
)
