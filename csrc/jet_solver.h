// The per-patch solve shared by jet_fit.cpp (forward) and jet_fit_backward.cpp (backward), so that
// the backward pass differentiates exactly the system the forward pass solved. Internal header.
#pragma once

#include <Eigen/Dense>

#include <cmath>

#include "jet_basis.h"

namespace graphfit::detail {

// Smallest squared Cholesky pivot of the normalised normal equations for which a jet of a given
// order is accepted. The equations are divided by sum(w), so the constant entry is 1 and pivots are
// relative: a patch whose spread along some direction is a fraction t of h yields pivots of order
// t^(2n) for the degree-n monomials of that direction. 1e-12 lowers the order of patches flatter
// than about t = 1e-3 (order 2) to 1e-2 (order 3) in one direction, where the fit is ill-posed.
constexpr double kMinJetPivot = 1e-12;

using SystemMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0,
                                   coefficient_count(kMaxJetOrder), coefficient_count(kMaxJetOrder)>;
using SystemVector =
    Eigen::Matrix<double, Eigen::Dynamic, 1, 0, coefficient_count(kMaxJetOrder), 1>;

// Scratch buffers of one thread, reused across the patches it handles so that the hot loop does not
// allocate.
struct PatchWorkspace {
  PointValues u, v, z, w;
  PowerMatrix u_powers, v_powers;  // (P, 2 * order + 1): column p holds u^p (v^p)
  PowerMatrix weighted_u_powers;   // (P, 2 * order + 1): w * u^p
};

// The fitted jet of one patch in scaled coordinates (u, v) = (x, y) / h.
struct PatchJet {
  int fitted_order = 0;
  double scale_h = 1.0;
  double weight_sum = 0.0;
  CoefficientGrid gamma = CoefficientGrid::Zero();  // coefficients in (u, v)
  Eigen::LLT<SystemMatrix> factor;                  // of the normalised normal equations
};

// Builds the normal equations of the jet of order `order` from the moment grid
// moments(p, q) = sum_i w_i u^p v^q / sum_i w_i.
inline SystemMatrix normal_matrix(const PowerMatrix& moments, int order) {
  const int count = coefficient_count(order);
  SystemMatrix matrix(count, count);
  for (int degree_k = 0, k = 0; degree_k <= order; ++degree_k) {
    for (int bk = 0; bk <= degree_k; ++bk, ++k) {
      for (int degree_l = 0, l = 0; degree_l <= order; ++degree_l) {
        for (int bl = 0; bl <= degree_l; ++bl, ++l) {
          matrix(k, l) = moments(degree_k - bk + degree_l - bl, bk + bl);
        }
      }
    }
  }
  return matrix;
}

inline SystemVector grid_to_vector(const CoefficientGrid& grid, int order) {
  SystemVector vector(coefficient_count(order));
  for (int degree = 0; degree <= order; ++degree) {
    for (int b = 0; b <= degree; ++b) vector(monomial_index(degree - b, b)) = grid(degree - b, b);
  }
  return vector;
}

inline CoefficientGrid vector_to_grid(const SystemVector& vector, int order) {
  CoefficientGrid grid = CoefficientGrid::Zero();
  for (int degree = 0; degree <= order; ++degree) {
    for (int b = 0; b <= degree; ++b) grid(degree - b, b) = vector(monomial_index(degree - b, b));
  }
  return grid;
}

inline bool factor_is_acceptable(const Eigen::LLT<SystemMatrix>& factor) {
  if (factor.info() != Eigen::Success) return false;
  return factor.matrixLLT().diagonal().array().square().minCoeff() >= kMinJetPivot;
}

// Fits one patch. points: P x 3 row-major, weights: P. With fixed_order < 0 the order is chosen by
// the rule documented in jet_fit.h, starting from max_order; otherwise exactly fixed_order is used
// (the backward pass replays the forward decision).
template <typename scalar_t>
PatchJet solve_patch(const scalar_t* points, const scalar_t* weights, int64_t point_count,
                     int max_order, int fixed_order, PatchWorkspace& ws) {
  const Eigen::Index n = point_count;
  const int power_count = 2 * max_order + 1;
  ws.u.resize(n);
  ws.v.resize(n);
  ws.z.resize(n);
  ws.w.resize(n);
  double sum_abs = 0.0;
  for (Eigen::Index i = 0; i < n; ++i) {
    ws.u(i) = points[3 * i];
    ws.v(i) = points[3 * i + 1];
    ws.z(i) = points[3 * i + 2];
    ws.w(i) = weights[i];
    sum_abs += std::abs(ws.u(i)) + std::abs(ws.v(i));
  }
  PatchJet jet;
  jet.weight_sum = ws.w.sum();
  const double mean_abs = n > 0 ? sum_abs / (2.0 * static_cast<double>(n)) : 0.0;
  jet.scale_h = mean_abs > 0.0 && std::isfinite(1.0 / mean_abs) ? mean_abs : 1.0;
  ws.u /= jet.scale_h;
  ws.v /= jet.scale_h;

  ws.u_powers.resize(n, power_count);
  ws.v_powers.resize(n, power_count);
  ws.u_powers.col(0).setOnes();
  ws.v_powers.col(0).setOnes();
  for (int p = 1; p < power_count; ++p) {
    ws.u_powers.col(p) = ws.u_powers.col(p - 1).cwiseProduct(ws.u);
    ws.v_powers.col(p) = ws.v_powers.col(p - 1).cwiseProduct(ws.v);
  }
  if (!(jet.weight_sum > 0.0)) return jet;  // no data: order 0 with beta = 0

  ws.weighted_u_powers = ws.u_powers.array().colwise() * (ws.w.array() / jet.weight_sum);
  const PowerMatrix moments = ws.weighted_u_powers.transpose() * ws.v_powers;
  const int rhs_size = max_order + 1;
  const PowerMatrix height_moments =
      (ws.weighted_u_powers.leftCols(rhs_size).array().colwise() * ws.z.array()).matrix().transpose() *
      ws.v_powers.leftCols(rhs_size);

  const int highest = fixed_order >= 0 ? fixed_order : max_order;
  const int lowest = fixed_order >= 0 ? fixed_order : kMinJetOrder;
  for (int order = highest; order >= lowest && order >= kMinJetOrder; --order) {
    jet.factor.compute(normal_matrix(moments, order));
    if (fixed_order < 0 && !factor_is_acceptable(jet.factor)) continue;
    CoefficientGrid rhs = CoefficientGrid::Zero();
    rhs.topLeftCorner(order + 1, order + 1) = height_moments.topLeftCorner(order + 1, order + 1);
    jet.gamma = vector_to_grid(jet.factor.solve(grid_to_vector(rhs, order)), order);
    jet.fitted_order = order;
    return jet;
  }
  // Order 0: the weighted mean height, with the 1 x 1 system [1] (the equations are normalised).
  jet.factor.compute(SystemMatrix::Identity(1, 1));
  jet.gamma(0, 0) = height_moments(0, 0);
  jet.fitted_order = 0;
  return jet;
}

// Unit normal normalize(-fx, -fy, 1) of the graph of f with slopes (fx, fy).
inline Eigen::Vector3d graph_normal(double slope_x, double slope_y) {
  return Eigen::Vector3d(-slope_x, -slope_y, 1.0).normalized();
}

}  // namespace graphfit::detail
