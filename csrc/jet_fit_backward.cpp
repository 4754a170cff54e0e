// CPU kernel of graphfit::_jet_fit_backward, the hand-written gradient of graphfit::jet_fit.
//
// Derivation. Per patch, with (u, v) = (x, y) / h, m_i the monomials of (u_i, v_i) and S = sum w_i,
// the forward pass solves A gamma = b with A = sum_i w_i m_i m_i^T / S and b = sum_i w_i z_i m_i / S,
// then beta_ab = gamma_ab / h^(a+b). Two invariances keep the gradient short and exact:
//  * the least-squares solution in (x, y) does not depend on h (a change of basis), so h is held
//    constant;
//  * it does not depend on a common scale of the weights, so the division by S only rescales the
//    adjoint below.
// Given g_gamma = dL/dgamma, let lambda = A^{-1} g_gamma / S (A is symmetric), and for each point
// s_i = lambda . m_i (the "adjoint polynomial" at the point) and r_i = z_i - gamma . m_i (residual).
// Differentiating A gamma = b:  dL = lambda^T (db - dA gamma) S, which gives
//     dL/dw_i = s_i r_i,          dL/dz_i = w_i s_i,
//     dL/dm_i = w_i (r_i lambda - s_i gamma)  =>  dL/du_i = w_i (r_i dLambda/du - s_i df/du)(u_i, v_i)
// and the same for v, where Lambda is the polynomial with coefficients lambda; dL/dx_i = dL/du_i / h.
//
// g_gamma collects three sources:
//  * beta:   g_gamma_ab += g_beta_ab / h^(a+b);
//  * normal: n = t / |t| with t = (-gamma_10 / h, -gamma_01 / h, 1), so g_t = (g_n - n (n . g_n)) / |t|
//            and g_gamma_10 += -g_t.x / h, g_gamma_01 += -g_t.y / h;
//  * neighbour normals: the same with t_i = (-f_u(u_i, v_i) / h, -f_v(u_i, v_i) / h, 1). With
//            q_i = -g_t_i.x / h and p_i = -g_t_i.y / h, g_gamma_ab += a sum_i q_i u_i^(a-1) v_i^b +
//            b sum_i p_i u_i^a v_i^(b-1), and the slopes depend on the point itself:
//            dL/du_i += q_i f_uu + p_i f_uv, dL/dv_i += q_i f_uv + p_i f_vv.
// Coefficients above the fitted order are constants (zero) and receive no gradient.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "checks.h"
#include "jet_fit.h"
#include "jet_solver.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "_jet_fit_backward";
constexpr int64_t kPatchesPerTask = 16;

// g_t of n = t / |t| for the unnormalised t = (-slope_x, -slope_y, 1); returns its x and y parts.
inline Eigen::Vector2d normal_backward(double slope_x, double slope_y, const Eigen::Vector3d& grad) {
  const Eigen::Vector3d t(-slope_x, -slope_y, 1.0);
  const double length = t.stableNorm();  // slopes beyond 1e154 would overflow t.norm()
  const Eigen::Vector3d n = t / length;
  const Eigen::Vector3d grad_t = (grad - n * n.dot(grad)) / length;
  return {grad_t.x(), grad_t.y()};
}

// The per-point buffers of the backward pass (detail::PatchWorkspace).
enum Buffers : int {
  kSlopeX, kSlopeY, kGradSlopeU, kGradSlopeV, kCurvatureUU, kCurvatureUV, kCurvatureVV,
  kAdjoint, kAdjointU, kAdjointV, kResidual, kGradU, kGradV, kCount
};

template <typename scalar_t>
void backward_patches(const at::Tensor& grad_beta, const at::Tensor& grad_normal,
                      const at::Tensor& grad_neighbor_normals, const at::Tensor& points,
                      const at::Tensor& weights, const at::Tensor& fitted_order, int order,
                      at::Tensor& grad_points, at::Tensor& grad_weights) {
  const int64_t batch = points.size(0);
  const int64_t point_count = points.size(1);
  const int coefficients = detail::coefficient_count(order);
  const scalar_t* points_data = points.data_ptr<scalar_t>();
  const scalar_t* weights_data = weights.data_ptr<scalar_t>();
  const scalar_t* grad_beta_data = grad_beta.data_ptr<scalar_t>();
  const scalar_t* grad_normal_data = grad_normal.data_ptr<scalar_t>();
  const scalar_t* grad_neighbor_data = grad_neighbor_normals.data_ptr<scalar_t>();
  const int64_t* order_data = fitted_order.data_ptr<int64_t>();
  scalar_t* grad_points_data = grad_points.data_ptr<scalar_t>();
  scalar_t* grad_weights_data = grad_weights.data_ptr<scalar_t>();

  at::parallel_for(0, batch, kPatchesPerTask, [&](int64_t begin, int64_t end) {
    detail::PatchWorkspace<Buffers> ws;
    ws.reserve(point_count, order);
    for (int64_t b = begin; b < end; ++b) {
      const int fitted = static_cast<int>(order_data[b]);
      const detail::PatchJet jet = detail::solve_patch(
          points_data + 3 * point_count * b, weights_data + point_count * b, order, fitted, ws);
      scalar_t* grad_points_row = grad_points_data + 3 * point_count * b;
      scalar_t* grad_weights_row = grad_weights_data + point_count * b;
      if (!(jet.weight_sum > 0.0)) {
        std::fill(grad_points_row, grad_points_row + 3 * point_count, scalar_t(0));
        std::fill(grad_weights_row, grad_weights_row + point_count, scalar_t(0));
        continue;
      }
      const double h = jet.scale_h;
      const detail::CoefficientGrid f_u = detail::derivative_grid(jet.gamma, true);
      const detail::CoefficientGrid f_v = detail::derivative_grid(jet.gamma, false);

      // g_gamma from beta and from the normal at the origin.
      detail::CoefficientGrid grad_gamma = detail::CoefficientGrid::Zero();
      for (const detail::Monomial m : detail::monomials(order)) {
        grad_gamma(m.x_power, m.y_power) =
            grad_beta_data[coefficients * b + m.index] / std::pow(h, m.degree());
      }
      const Eigen::Vector3d grad_n(grad_normal_data[3 * b], grad_normal_data[3 * b + 1],
                                   grad_normal_data[3 * b + 2]);
      const Eigen::Vector2d grad_t = normal_backward(jet.gamma(1, 0) / h, jet.gamma(0, 1) / h, grad_n);
      grad_gamma(1, 0) -= grad_t.x() / h;
      grad_gamma(0, 1) -= grad_t.y() / h;

      // Neighbour normals: their slopes depend on gamma and on the point itself.
      double* slope_x = ws.buffer(kSlopeX);
      double* slope_y = ws.buffer(kSlopeY);
      double* grad_slope_u = ws.buffer(kGradSlopeU);
      double* grad_slope_v = ws.buffer(kGradSlopeV);
      detail::evaluate_grid(f_u / h, fitted, ws, slope_x);
      detail::evaluate_grid(f_v / h, fitted, ws, slope_y);
      const scalar_t* grad_neighbor_row = grad_neighbor_data + 3 * point_count * b;
      for (int64_t i = 0; i < point_count; ++i) {
        const Eigen::Vector3d g(grad_neighbor_row[3 * i], grad_neighbor_row[3 * i + 1],
                                grad_neighbor_row[3 * i + 2]);
        const Eigen::Vector2d gt = normal_backward(slope_x[i], slope_y[i], g);
        grad_slope_u[i] = -gt.x() / h;
        grad_slope_v[i] = -gt.y() / h;
      }
      for (const detail::Monomial m : detail::monomials(fitted)) {
        const int a = m.x_power;
        const int c = m.y_power;
        if (a > 0) {
          grad_gamma(a, c) +=
              a * detail::dot(point_count, grad_slope_u, ws.u_power(a - 1), ws.v_power(c));
        }
        if (c > 0) {
          grad_gamma(a, c) +=
              c * detail::dot(point_count, grad_slope_v, ws.u_power(a), ws.v_power(c - 1));
        }
      }
      detail::truncate_grid(grad_gamma, fitted);
      double* curvature_uu = ws.buffer(kCurvatureUU);
      double* curvature_uv = ws.buffer(kCurvatureUV);
      double* curvature_vv = ws.buffer(kCurvatureVV);
      detail::evaluate_grid(detail::derivative_grid(f_u, true), fitted, ws, curvature_uu);
      detail::evaluate_grid(detail::derivative_grid(f_u, false), fitted, ws, curvature_uv);
      detail::evaluate_grid(detail::derivative_grid(f_v, false), fitted, ws, curvature_vv);

      // The adjoint of the normal equations.
      const detail::SystemVector lambda_vector =
          jet.factor.solve(detail::grid_to_vector(grad_gamma, fitted)) / jet.weight_sum;
      const detail::CoefficientGrid lambda = detail::vector_to_grid(lambda_vector, fitted);
      double* adjoint = ws.buffer(kAdjoint);
      double* adjoint_u = ws.buffer(kAdjointU);
      double* adjoint_v = ws.buffer(kAdjointV);
      double* residual = ws.buffer(kResidual);
      detail::evaluate_grid(lambda, fitted, ws, adjoint);
      detail::evaluate_grid(detail::derivative_grid(lambda, true), fitted, ws, adjoint_u);
      detail::evaluate_grid(detail::derivative_grid(lambda, false), fitted, ws, adjoint_v);
      detail::evaluate_grid(jet.gamma, fitted, ws, residual);
      const double* z = ws.z();
      const double* w = ws.w();
      double* grad_u = ws.buffer(kGradU);
      double* grad_v = ws.buffer(kGradV);
#pragma omp simd
      for (int64_t i = 0; i < point_count; ++i) {
        residual[i] = z[i] - residual[i];
        // slope_x * h = df/du: the slopes were stored in x units.
        grad_u[i] = grad_slope_u[i] * curvature_uu[i] + grad_slope_v[i] * curvature_uv[i] +
                    w[i] * (residual[i] * adjoint_u[i] - adjoint[i] * slope_x[i] * h);
        grad_v[i] = grad_slope_u[i] * curvature_uv[i] + grad_slope_v[i] * curvature_vv[i] +
                    w[i] * (residual[i] * adjoint_v[i] - adjoint[i] * slope_y[i] * h);
      }
      for (int64_t i = 0; i < point_count; ++i) {
        grad_points_row[3 * i] = static_cast<scalar_t>(grad_u[i] / h);
        grad_points_row[3 * i + 1] = static_cast<scalar_t>(grad_v[i] / h);
        grad_points_row[3 * i + 2] = static_cast<scalar_t>(w[i] * adjoint[i]);
        grad_weights_row[i] = static_cast<scalar_t>(adjoint[i] * residual[i]);
      }
    }
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> jet_fit_backward_cpu(
    const at::Tensor& grad_beta, const at::Tensor& grad_normal,
    const at::Tensor& grad_neighbor_normals, const at::Tensor& points, const at::Tensor& weights,
    const at::Tensor& fitted_order, int64_t order) {
  TORCH_INTERNAL_ASSERT(points.device().is_cpu());
  TORCH_CHECK(order >= detail::kMinJetOrder && order <= detail::kMaxJetOrder, "graphfit::", kOp,
              ": expected order in [", detail::kMinJetOrder, ", ", detail::kMaxJetOrder, "], got ",
              order);
  detail::check_shape(points, kOp, "points", {detail::kAnySize, detail::kAnySize, 3}, "(B, P, 3)");
  detail::check_floating(points, kOp, "points");
  const int64_t batch = points.size(0);
  const int64_t point_count = points.size(1);
  detail::check_shape(weights, kOp, "weights", {batch, point_count}, "(B, P)");
  detail::check_shape(grad_beta, kOp, "grad_beta", {batch, detail::coefficient_count(order)},
                      "(B, (order + 1)(order + 2) / 2)");
  detail::check_shape(grad_normal, kOp, "grad_normal", {batch, 3}, "(B, 3)");
  detail::check_shape(grad_neighbor_normals, kOp, "grad_neighbor_normals", {batch, point_count, 3},
                      "(B, P, 3)");
  detail::check_shape(fitted_order, kOp, "fitted_order", {batch}, "(B,)");
  detail::check_dtype(fitted_order, at::kLong, kOp, "fitted_order");
  for (const auto& [tensor, name] : {std::pair{&weights, "weights"}, {&grad_beta, "grad_beta"},
                                      {&grad_normal, "grad_normal"},
                                      {&grad_neighbor_normals, "grad_neighbor_normals"}}) {
    detail::check_same_dtype(*tensor, points, kOp, name, "points");
  }
  detail::check_index_range(fitted_order, order + 1, kOp, "fitted_order");

  at::Tensor grad_points = at::empty({batch, point_count, 3}, points.options());
  at::Tensor grad_weights = at::empty({batch, point_count}, points.options());
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "jet_fit_backward_cpu", [&] {
    backward_patches<scalar_t>(grad_beta.contiguous(), grad_normal.contiguous(),
                               grad_neighbor_normals.contiguous(), points.contiguous(),
                               weights.contiguous(), fitted_order.contiguous(),
                               static_cast<int>(order), grad_points, grad_weights);
  });
  return {grad_points, grad_weights};
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("_jet_fit_backward", &jet_fit_backward_cpu); }

}  // namespace graphfit
