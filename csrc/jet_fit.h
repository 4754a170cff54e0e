// graphfit::jet_fit and graphfit::_jet_fit_backward: batched weighted least-squares n-jet fitting
// (GraphFit, ECCV 2022, eqs. 1-6; the n-jet of Cazals and Pouget, CAGD 2005).
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace graphfit {

// Fits, for each patch b, the height function z = f(x, y) of the given order to the points of the
// patch by weighted least squares: beta = argmin sum_i w_i (f(x_i, y_i) - z_i)^2, i.e. the weighted
// normal equations (M^T W M) beta = M^T W z of eq. (5).
//
// Args:
//   points:  (B, P, 3) float32/float64, patch points in the patch frame (query at the origin, the
//            surface roughly a graph over the xy plane).
//   weights: (B, P), same dtype, finite and >= 0. Only ratios matter: scaling all weights of a
//            patch by a positive factor does not change the fit.
//   order:   jet order n in [1, 4].
//
// Returns:
//   beta:             (B, (n + 1)(n + 2) / 2) coefficients in the order 1, x, y, x^2, xy, y^2, ...
//   normal:           (B, 3) unit normal of the jet at the origin, normalize(-beta_10, -beta_01, 1).
//   neighbor_normals: (B, P, 3) unit normals of the jet at (x_i, y_i) of every patch point,
//                     normalize(-df/dx, -df/dy, 1), in the same (unscaled) units as `points`.
//   fitted_order:     (B,) int64, the order actually fitted (see below).
//
// Numerics. Internally the fit runs in float64 whatever the input dtype. As in CGAL's Monge jet
// fitting, x and y are divided by h = (mean|x| + mean|y|) / 2 before the basis is built (h = 1 if
// it is zero) and the coefficients are rescaled afterwards; the normal equations are divided by
// sum_i w_i, so their constant entry is 1. They are solved by Cholesky factorisation.
//
// Degenerate systems have a deterministic rule, never random jitter: the jet of order m is accepted
// when the Cholesky factorisation succeeds and every squared pivot is at least kMinJetPivot;
// otherwise the order is lowered by one and the fit repeated. Order 0 means no tilt can be
// estimated (all weights zero, all points coincident or collinear in xy): beta holds only the
// weighted mean height, the normals are (0, 0, 1) -- the z axis of the patch frame, which for PCA
// patches is the PCA normal -- and fitted_order is 0. Coefficients above the fitted order are zero.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> jet_fit_cpu(const at::Tensor& points,
                                                                       const at::Tensor& weights,
                                                                       int64_t order);

// Gradient of a scalar loss with respect to `points` and `weights` of jet_fit, given the gradients
// with respect to beta, normal and neighbor_normals, and fitted_order as returned by the forward
// pass. Points whose patch fitted order 0 with zero total weight get zero gradients. The derivation
// is written out in jet_fit_backward.cpp.
//
// Returns: grad_points (B, P, 3), grad_weights (B, P), both of the dtype of points.
std::tuple<at::Tensor, at::Tensor> jet_fit_backward_cpu(
    const at::Tensor& grad_beta, const at::Tensor& grad_normal,
    const at::Tensor& grad_neighbor_normals, const at::Tensor& points, const at::Tensor& weights,
    const at::Tensor& fitted_order, int64_t order);

}  // namespace graphfit
