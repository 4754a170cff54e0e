// CPU forward kernel of graphfit::jet_fit. See jet_fit.h for the contract.
#include "jet_fit.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include "checks.h"
#include "jet_solver.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "jet_fit";
// Patches per task of at::parallel_for; a patch of 256 points takes a few microseconds.
constexpr int64_t kPatchesPerTask = 16;

// The per-point buffers of the forward pass (detail::PatchWorkspace).
enum Buffers : int { kSlopeX, kSlopeY, kInverseLength, kCount };

template <typename scalar_t>
void fit_patches(const at::Tensor& points, const at::Tensor& weights, int order, at::Tensor& beta,
                 at::Tensor& normal, at::Tensor& neighbor_normals, at::Tensor& fitted_order) {
  const int64_t batch = points.size(0);
  const int64_t point_count = points.size(1);
  const int coefficients = detail::coefficient_count(order);
  const scalar_t* points_data = points.data_ptr<scalar_t>();
  const scalar_t* weights_data = weights.data_ptr<scalar_t>();
  scalar_t* beta_data = beta.data_ptr<scalar_t>();
  scalar_t* normal_data = normal.data_ptr<scalar_t>();
  scalar_t* neighbor_data = neighbor_normals.data_ptr<scalar_t>();
  int64_t* order_data = fitted_order.data_ptr<int64_t>();

  // Each patch is solved independently and written to its own rows: the result does not depend on
  // the number of threads or on how patches are split between them.
  at::parallel_for(0, batch, kPatchesPerTask, [&](int64_t begin, int64_t end) {
    detail::PatchWorkspace<Buffers> ws;
    ws.reserve(point_count, order);
    double* slope_x = ws.buffer(kSlopeX);
    double* slope_y = ws.buffer(kSlopeY);
    double* inverse_length = ws.buffer(kInverseLength);
    for (int64_t b = begin; b < end; ++b) {
      const detail::PatchJet jet = detail::solve_patch(
          points_data + 3 * point_count * b, weights_data + point_count * b, order, -1, ws);
      order_data[b] = jet.fitted_order;
      const double h = jet.scale_h;
      for (const detail::Monomial m : detail::monomials(order)) {
        beta_data[coefficients * b + m.index] =
            static_cast<scalar_t>(jet.gamma(m.x_power, m.y_power) / std::pow(h, m.degree()));
      }
      const double query_slope[2] = {jet.gamma(1, 0) / h, jet.gamma(0, 1) / h};
      double query_inverse_length;
      detail::write_graph_normals(query_slope, query_slope + 1, 1, &query_inverse_length,
                                  normal_data + 3 * b);

      // Slopes df/dx = (df/du) / h at every point, from the derivative grids.
      const int slope_degree = std::max(jet.fitted_order - 1, 0);
      detail::evaluate_grid(detail::derivative_grid(jet.gamma, true) / h, slope_degree, ws,
                            slope_x);
      detail::evaluate_grid(detail::derivative_grid(jet.gamma, false) / h, slope_degree, ws,
                            slope_y);
      detail::write_graph_normals(slope_x, slope_y, point_count, inverse_length,
                                  neighbor_data + 3 * point_count * b);
    }
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> jet_fit_cpu(const at::Tensor& points,
                                                                       const at::Tensor& weights,
                                                                       int64_t order) {
  TORCH_INTERNAL_ASSERT(points.device().is_cpu());
  detail::check_shape(points, kOp, "points", {detail::kAnySize, detail::kAnySize, 3}, "(B, P, 3)");
  detail::check_floating(points, kOp, "points");
  detail::check_shape(weights, kOp, "weights", {points.size(0), points.size(1)}, "(B, P)");
  detail::check_same_dtype(weights, points, kOp, "weights", "points");
  TORCH_CHECK(order >= detail::kMinJetOrder && order <= detail::kMaxJetOrder, "graphfit::", kOp,
              ": expected order in [", detail::kMinJetOrder, ", ", detail::kMaxJetOrder, "], got ",
              order);
  detail::check_finite(points, kOp, "points");
  detail::check_finite(weights, kOp, "weights");
  const double smallest_weight = weights.numel() ? weights.min().item<double>() : 0.0;
  TORCH_CHECK(smallest_weight >= 0.0, "graphfit::", kOp, ": expected non-negative weights, got ",
              smallest_weight);

  const at::Tensor points_c = points.contiguous();
  const at::Tensor weights_c = weights.contiguous();
  const int64_t batch = points.size(0);
  at::Tensor beta = at::empty({batch, detail::coefficient_count(static_cast<int>(order))},
                              points.options());
  at::Tensor normal = at::empty({batch, 3}, points.options());
  at::Tensor neighbor_normals = at::empty_like(points_c);
  at::Tensor fitted_order = at::empty({batch}, points.options().dtype(at::kLong));
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "jet_fit_cpu", [&] {
    fit_patches<scalar_t>(points_c, weights_c, static_cast<int>(order), beta, normal,
                          neighbor_normals, fitted_order);
  });
  return {beta, normal, neighbor_normals, fitted_order};
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("jet_fit", &jet_fit_cpu); }

}  // namespace graphfit
