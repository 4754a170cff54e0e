// The per-patch solve shared by jet_fit.cpp (forward) and jet_fit_backward.cpp (backward), so that
// the backward pass differentiates exactly the system the forward pass solved. Internal header.
//
// Layout for speed: a patch's coordinates are stored as rows of powers (row p holds u_i^p for all
// points i), so every moment is a dot product of two rows and every polynomial evaluation a sum of
// row products: long unit-stride loops that the compiler vectorises, with no allocation per patch.
#pragma once

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <vector>

#include "jet_basis.h"

namespace graphfit::detail {

// Smallest squared Cholesky pivot of the normalised normal equations for which a jet of a given
// order is accepted. The equations are divided by sum(w), so the constant entry is 1 and pivots are
// relative: a patch whose spread along some direction is a fraction t of h yields pivots of order
// t^(2n) for the degree-n monomials of that direction. 1e-12 lowers the order of patches flatter
// than about t = 1e-3 (order 2) to 1e-2 (order 3) in one direction, where the fit is ill-posed;
// well-spread patches of 16 or more points have pivots above 1e-6 (order 4) and 1e-3 (order 3).
constexpr double kMinJetPivot = 1e-12;

using SystemMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0,
                                   coefficient_count(kMaxJetOrder), coefficient_count(kMaxJetOrder)>;
using SystemVector =
    Eigen::Matrix<double, Eigen::Dynamic, 1, 0, coefficient_count(kMaxJetOrder), 1>;
using MomentGrid = Eigen::Matrix<double, 2 * kMaxJetOrder + 1, 2 * kMaxJetOrder + 1>;

// Independent partial sums of the dot products below: enough to hide the latency of the
// vector FMAs, which would otherwise serialise on a single accumulator.
constexpr int kDotLanes = 16;

// sum_i a_i b_i (c_i): fixed summation order, so results are reproducible.
template <typename... Rows>
inline double dot(int64_t count, const double* a, const Rows*... rows) {
  double partial[kDotLanes] = {};
  int64_t i = 0;
  for (; i + kDotLanes <= count; i += kDotLanes) {
    for (int j = 0; j < kDotLanes; ++j) partial[j] += (a[i + j] * ... * rows[i + j]);
  }
  double sum = 0.0;
  for (; i < count; ++i) sum += (a[i] * ... * rows[i]);
  for (int j = 0; j < kDotLanes; ++j) sum += partial[j];
  return sum;
}

// Scratch buffers of one thread, reused across the patches it handles. Besides the powers, heights
// and weights of solve_patch, a kernel gets `Buffers::kCount` per-point buffers named by its enum
// `Buffers` (kSlopeX, ...), so that each intermediate has one buffer and one name.
template <typename Buffers>
class PatchWorkspace {
 public:
  // Sizes the buffers for patches of `point_count` points and jets up to `max_order`.
  void reserve(int64_t point_count, int max_order) {
    count_ = point_count;
    const size_t rows = 2 * max_order + 1;
    u_powers_.resize(rows * point_count);
    v_powers_.resize(rows * point_count);
    weighted_u_powers_.resize(rows * point_count);
    z_.resize(point_count);
    w_.resize(point_count);
    for (auto& buffer : scratch_) buffer.resize(point_count);
  }
  int64_t count() const { return count_; }
  double* u_power(int p) { return u_powers_.data() + p * count_; }
  double* v_power(int p) { return v_powers_.data() + p * count_; }
  const double* u_power(int p) const { return u_powers_.data() + p * count_; }
  const double* v_power(int p) const { return v_powers_.data() + p * count_; }
  double* weighted_u_power(int p) { return weighted_u_powers_.data() + p * count_; }
  double* z() { return z_.data(); }
  double* w() { return w_.data(); }
  const double* z() const { return z_.data(); }
  const double* w() const { return w_.data(); }
  // The caller's per-point buffer `which`.
  double* buffer(Buffers which) { return scratch_[which].data(); }

 private:
  int64_t count_ = 0;
  std::vector<double> u_powers_, v_powers_, weighted_u_powers_, z_, w_;
  std::vector<double> scratch_[Buffers::kCount];
};

// Writes to `out` the values at every point of the polynomial held in `grid` (degree <= order).
template <typename Buffers>
void evaluate_grid(const CoefficientGrid& grid, int order, const PatchWorkspace<Buffers>& ws,
                   double* out) {
  const int64_t n = ws.count();
  std::fill(out, out + n, 0.0);
  for (const Monomial m : monomials(order)) {
    const double c = grid(m.x_power, m.y_power);
    if (c == 0.0) continue;
    const double* u = ws.u_power(m.x_power);
    const double* v = ws.v_power(m.y_power);
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) out[i] += c * u[i] * v[i];
  }
}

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
inline SystemMatrix normal_matrix(const MomentGrid& moments, int order) {
  const int count = coefficient_count(order);
  SystemMatrix matrix(count, count);
  for (const Monomial row : monomials(order)) {
    for (const Monomial column : monomials(order)) {
      matrix(row.index, column.index) =
          moments(row.x_power + column.x_power, row.y_power + column.y_power);
    }
  }
  return matrix;
}

inline SystemVector grid_to_vector(const CoefficientGrid& grid, int order) {
  SystemVector vector(coefficient_count(order));
  for (const Monomial m : monomials(order)) vector(m.index) = grid(m.x_power, m.y_power);
  return vector;
}

inline CoefficientGrid vector_to_grid(const SystemVector& vector, int order) {
  CoefficientGrid grid = CoefficientGrid::Zero();
  for (const Monomial m : monomials(order)) grid(m.x_power, m.y_power) = vector(m.index);
  return grid;
}

inline bool factor_is_acceptable(const Eigen::LLT<SystemMatrix>& factor) {
  if (factor.info() != Eigen::Success) return false;
  return factor.matrixLLT().diagonal().array().square().minCoeff() >= kMinJetPivot;
}

// Fits one patch. points: P x 3 row-major, weights: P; `ws` must be reserved for P and max_order.
// With fixed_order < 0 the order is chosen by the rule documented in jet_fit.h, starting from
// max_order; otherwise exactly fixed_order is used (the backward pass replays the forward decision).
template <typename scalar_t, typename Buffers>
PatchJet solve_patch(const scalar_t* points, const scalar_t* weights, int max_order,
                     int fixed_order, PatchWorkspace<Buffers>& ws) {
  const int64_t n = ws.count();
  double* u = ws.u_power(1);
  double* v = ws.v_power(1);
  double* z = ws.z();
  double* w = ws.w();
  double sum_abs = 0.0;
  double weight_sum = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    u[i] = points[3 * i];
    v[i] = points[3 * i + 1];
    z[i] = points[3 * i + 2];
    w[i] = weights[i];
    sum_abs += std::abs(u[i]) + std::abs(v[i]);
    weight_sum += w[i];
  }
  PatchJet jet;
  jet.weight_sum = weight_sum;
  const double mean_abs = n > 0 ? sum_abs / (2.0 * static_cast<double>(n)) : 0.0;
  jet.scale_h = mean_abs > 0.0 && std::isfinite(1.0 / mean_abs) ? mean_abs : 1.0;
  const double inverse_h = 1.0 / jet.scale_h;
  std::fill(ws.u_power(0), ws.u_power(0) + n, 1.0);
  std::fill(ws.v_power(0), ws.v_power(0) + n, 1.0);
  for (int64_t i = 0; i < n; ++i) {
    u[i] *= inverse_h;
    v[i] *= inverse_h;
  }
  const int power_rows = 2 * max_order + 1;
  for (int p = 2; p < power_rows; ++p) {
    const double* u_previous = ws.u_power(p - 1);
    const double* v_previous = ws.v_power(p - 1);
    double* u_next = ws.u_power(p);
    double* v_next = ws.v_power(p);
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) {
      u_next[i] = u_previous[i] * u[i];
      v_next[i] = v_previous[i] * v[i];
    }
  }
  if (!(weight_sum > 0.0)) return jet;  // no data: order 0 with beta = 0

  const double inverse_weight_sum = 1.0 / weight_sum;
  for (int p = 0; p < power_rows; ++p) {
    const double* source = ws.u_power(p);
    double* target = ws.weighted_u_power(p);
#pragma omp simd
    for (int64_t i = 0; i < n; ++i) target[i] = w[i] * inverse_weight_sum * source[i];
  }
  const int highest = fixed_order >= 0 ? fixed_order : max_order;
  // The moments of the normal equations are those of the monomials up to twice the order.
  MomentGrid moments = MomentGrid::Zero();
  for (const Monomial m : monomials(2 * highest)) {
    moments(m.x_power, m.y_power) = dot(n, ws.weighted_u_power(m.x_power), ws.v_power(m.y_power));
  }
  CoefficientGrid height_moments = CoefficientGrid::Zero();
  for (const Monomial m : monomials(highest)) {
    height_moments(m.x_power, m.y_power) =
        dot(n, ws.weighted_u_power(m.x_power), ws.v_power(m.y_power), z);
  }

  const int lowest = fixed_order >= 0 ? fixed_order : kMinJetOrder;
  for (int order = highest; order >= lowest && order >= kMinJetOrder; --order) {
    jet.factor.compute(normal_matrix(moments, order));
    if (fixed_order < 0 && !factor_is_acceptable(jet.factor)) continue;
    jet.gamma = vector_to_grid(jet.factor.solve(grid_to_vector(height_moments, order)), order);
    jet.fitted_order = order;
    return jet;
  }
  // Order 0: the weighted mean height, with the 1 x 1 system [1] (the equations are normalised).
  jet.factor.compute(SystemMatrix::Identity(1, 1));
  jet.gamma(0, 0) = height_moments(0, 0);
  jet.fitted_order = 0;
  return jet;
}

// Writes the unit normals normalize(-slope_x, -slope_y, 1) of `count` points, interleaved (x, y, z).
// The length is computed on the vector divided by its largest component, so that slopes beyond
// 1e154 (near-vertical jets) do not overflow to a zero-length normal.
template <typename scalar_t>
void write_graph_normals(const double* slope_x, const double* slope_y, int64_t count,
                         double* inverse_length, scalar_t* out) {
#pragma omp simd
  for (int64_t i = 0; i < count; ++i) {
    const double largest = std::max({1.0, std::abs(slope_x[i]), std::abs(slope_y[i])});
    const double x = slope_x[i] / largest;
    const double y = slope_y[i] / largest;
    const double unit = 1.0 / largest;
    inverse_length[i] = 1.0 / (largest * std::sqrt(unit * unit + x * x + y * y));
  }
  for (int64_t i = 0; i < count; ++i) {
    out[3 * i] = static_cast<scalar_t>(-slope_x[i] * inverse_length[i]);
    out[3 * i + 1] = static_cast<scalar_t>(-slope_y[i] * inverse_length[i]);
    out[3 * i + 2] = static_cast<scalar_t>(inverse_length[i]);
  }
}

}  // namespace graphfit::detail
