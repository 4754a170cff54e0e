// What the two kernels of graphfit::edge_mlp_max_train (edge_mlp_train.cpp) and its backward
// (edge_mlp_train_backward.cpp) share: blocks of points, a call's tensors as raw rows, BatchNorm
// as an affine map, ordered sums and the checks of their inputs. Internal to those two files.
#pragma once

#include <ATen/ATen.h>

#include <algorithm>
#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "checks.h"

namespace graphfit::edge_mlp_train_detail {

// Points per block: their edges (640 at k = 20) are the rows of one product, enough for at::mm to
// run near its peak, few enough that a block's buffers (five (32 k, C), 0.8 MB at C = 64) stay in
// L2 between the passes over them.
constexpr int64_t kPointsPerBlock = 32;

// A row-major (rows, cols) block as a tensor on the same memory, for at::mm: the products run in
// the BLAS that torch dispatches at run time (AVX-512 or AMX where the CPU has them), whatever this
// file was compiled for; inside at::parallel_for they run on the calling worker thread.
template <typename T>
at::Tensor as_tensor(const T* data, int64_t rows, int64_t cols) {
  return at::from_blob(const_cast<T*>(data), {rows, cols},
                       at::TensorOptions(c10::CppTypeToScalarType<T>()));
}

// A block in the dtype of the products: itself, or rounded to bfloat16 when the weights are (the
// products then run on the CPU's bfloat16 units; everything else stays in float32).
inline at::Tensor in_product_dtype(const at::Tensor& block, const at::Tensor& weight) {
  return block.scalar_type() == weight.scalar_type() ? block : block.to(weight.scalar_type());
}

// n values, not initialised: for arrays that are written in full, or zeroed patch by patch, inside
// a parallel loop (their pages are then first touched by the threads that use them).
template <typename T>
std::unique_ptr<T[]> uninitialised(int64_t n) {
  return std::unique_ptr<T[]>(new T[n]);
}

// A layer's BatchNorm in training mode as the per-channel affine map u = scale z + shift, from
// the batch statistics of its input z.
template <typename T>
struct Normalisation {
  std::vector<T> mean, inv_std;
  std::vector<T> scale;  // gamma * inv_std
  std::vector<T> shift;  // beta - mean * scale

  Normalisation(const at::Tensor& mean_, const at::Tensor& variance, const at::Tensor& gamma,
                const at::Tensor& beta, double eps) {
    const int64_t width = mean_.numel();
    const T* m = mean_.data_ptr<T>();
    const T* v = variance.data_ptr<T>();
    const T* g = gamma.data_ptr<T>();
    const T* s = beta.data_ptr<T>();
    for (int64_t c = 0; c < width; ++c) {
      mean.push_back(m[c]);
      inv_std.push_back(T(1) / std::sqrt(v[c] + T(eps)));
      scale.push_back(g[c] * inv_std[c]);
      shift.push_back(s[c] - m[c] * scale[c]);
    }
  }
};

// One call's tensors as raw rows: the per-point maps (B P, C_0), the neighbour indices (B P, k),
// the weights and shifts, and the saved pre-activations z_1 .. z_L (E, C_l).
template <typename T>
struct EdgeMlp {
  int64_t batch, points, k;
  std::vector<int64_t> widths;  // C_0 .. C_L
  const T* neighbor;
  const T* center;
  const int64_t* idx;
  std::vector<at::Tensor> weights;  // (C_{l+1}, C_l), contiguous
  std::vector<const T*> shifts;     // nullptr where None
  std::vector<T*> pre_activations;
  T negative_slope;

  int64_t layers() const { return static_cast<int64_t>(widths.size()) - 1; }
  int64_t widest() const { return *std::max_element(widths.begin(), widths.end()); }
  // The first edge row of point `first` of patch b.
  int64_t edge_row(int64_t b, int64_t first) const { return (b * points + first) * k; }

  // z_0 of the edges of points first .. first + count of patch b, into `z` (count k, C_0).
  void gather(int64_t b, int64_t first, int64_t count, T* z) const {
    const int64_t width = widths[0];
    for (int64_t p = 0; p < count; ++p) {
      const int64_t i = b * points + first + p;
      const T* c = center + i * width;
      const int64_t* neighbors = idx + i * k;
      for (int64_t n = 0; n < k; ++n) {
        const T* a = neighbor + (b * points + neighbors[n]) * width;
        T* row = z + (p * k + n) * width;
#pragma omp simd
        for (int64_t ch = 0; ch < width; ++ch) row[ch] = a[ch] + c[ch];
      }
    }
  }

  // z_l of a block: gathered into `buffer` for l = 0, the saved tensor's rows otherwise.
  const T* pre_activation(int64_t l, int64_t b, int64_t first, int64_t count, T* buffer) const {
    if (l > 0) return pre_activations[l - 1] + edge_row(b, first) * widths[l];
    gather(b, first, count, buffer);
    return buffer;
  }

  // x = act(scale z + shift) of `rows` rows of width C_l, into `x`.
  void activate(int64_t l, const T* z, int64_t rows, const Normalisation<T>& norm, T* x) const {
    const int64_t width = widths[l];
    const T* scale = norm.scale.data();
    const T* shift = norm.shift.data();
    const T slope = negative_slope;
    for (int64_t r = 0; r < rows; ++r) {
      const T* in = z + r * width;
      T* out = x + r * width;
#pragma omp simd
      for (int64_t c = 0; c < width; ++c) {
        const T u = scale[c] * in[c] + shift[c];
        out[c] = u * (u > T(0) ? T(1) : slope);  // a select of factors: vectorised
      }
    }
  }
};

template <typename T>
EdgeMlp<T> describe(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                    const at::Tensor& idx, const std::vector<at::Tensor>& weights,
                    const std::vector<const T*>& shifts, const std::vector<at::Tensor>& saved,
                    double negative_slope) {
  EdgeMlp<T> mlp{idx.size(0), idx.size(1), idx.size(2), {per_neighbor.size(2)},
                 per_neighbor.data_ptr<T>(), per_center.data_ptr<T>(), idx.data_ptr<int64_t>(),
                 weights, shifts, {}, static_cast<T>(negative_slope)};
  for (const at::Tensor& weight : weights) mlp.widths.push_back(weight.size(0));
  for (const at::Tensor& tensor : saved) mlp.pre_activations.push_back(tensor.data_ptr<T>());
  return mlp;
}

// Per-channel sums over the rows of a block (and of their squares), added to `sum` (and
// `square`) in double: a block's rows are summed in T first, along the contiguous channels.
template <typename T>
void add_column_sums(const T* rows, int64_t count, int64_t width, std::vector<T>& scratch,
                     double* sum, double* square) {
  scratch.assign(2 * width, T(0));
  T* s = scratch.data();
  T* q = s + width;
  for (int64_t r = 0; r < count; ++r) {
    const T* row = rows + r * width;
#pragma omp simd
    for (int64_t c = 0; c < width; ++c) {
      s[c] += row[c];
      q[c] += row[c] * row[c];
    }
  }
  for (int64_t c = 0; c < width; ++c) {
    sum[c] += s[c];
    if (square != nullptr) square[c] += q[c];
  }
}

// Sums over patches in patch order: (B, C) partial sums -> (C), so that the result does not
// depend on how the patches were split among threads.
inline std::vector<double> ordered_sum(const std::vector<double>& partial, int64_t batch,
                                int64_t width) {
  std::vector<double> total(width, 0.0);
  for (int64_t b = 0; b < batch; ++b) {
    for (int64_t c = 0; c < width; ++c) total[c] += partial[b * width + c];
  }
  return total;
}

template <typename T>
void write_vector(const std::vector<double>& values, at::Tensor& tensor) {
  T* out = tensor.data_ptr<T>();
  for (size_t c = 0; c < values.size(); ++c) out[c] = static_cast<T>(values[c]);
}

inline std::vector<at::Tensor> contiguous(at::TensorList tensors) {
  std::vector<at::Tensor> result;
  for (const at::Tensor& tensor : tensors) result.push_back(tensor.contiguous());
  return result;
}

inline void check_vectors(at::TensorList tensors, const at::Tensor& reference,
                   const std::vector<int64_t>& widths, const char* op, const char* name) {
  TORCH_CHECK(tensors.size() == widths.size(), "graphfit::", op, ": expected ", widths.size(),
              " ", name, " (one per layer, weights + 1), got ", tensors.size());
  for (size_t l = 0; l < widths.size(); ++l) {
    const std::string entry = std::string(name) + "[" + std::to_string(l) + "]";
    const std::string shape = "(" + std::to_string(widths[l]) + ")";
    detail::check_same_dtype(tensors[l], reference, op, entry.c_str(), "per_neighbor");
    detail::check_shape(tensors[l], op, entry.c_str(), {widths[l]}, shape.c_str());
  }
}

// Checks the inputs shared by the forward and the backward; returns the widths C_0 .. C_L.
inline std::vector<int64_t> check_inputs(const char* op, const at::Tensor& per_neighbor,
                                  const at::Tensor& per_center, const at::Tensor& idx,
                                  at::TensorList weights, at::TensorList gammas,
                                  at::TensorList betas, double eps, double negative_slope) {
  detail::check_floating(per_neighbor, op, "per_neighbor");
  detail::check_shape(per_neighbor, op, "per_neighbor", {detail::kAnySize, detail::kAnySize,
                      detail::kAnySize}, "(B, P, C)");
  const int64_t batch = per_neighbor.size(0);
  const int64_t points = per_neighbor.size(1);
  TORCH_CHECK(per_neighbor.size(2) >= 1, "graphfit::", op,
              ": expected per_neighbor with C >= 1 channels, got ", per_neighbor.sizes());
  detail::check_same_dtype(per_center, per_neighbor, op, "per_center", "per_neighbor");
  detail::check_shape(per_center, op, "per_center", {batch, points, per_neighbor.size(2)},
                      "(B, P, C) of per_neighbor");
  detail::check_dtype(idx, at::kLong, op, "idx");
  detail::check_shape(idx, op, "idx", {batch, points, detail::kAnySize}, "(B, P, k)");
  TORCH_CHECK(idx.size(2) >= 1, "graphfit::", op, ": expected idx with k >= 1 neighbours, got ",
              idx.sizes());
  detail::check_index_range(idx, points, op, "idx");
  std::vector<int64_t> widths = {per_neighbor.size(2)};
  for (size_t l = 0; l < weights.size(); ++l) {
    const std::string name = "weights[" + std::to_string(l) + "]";
    const std::string shape = "(C_out, " + std::to_string(widths.back()) + ")";
    const bool reduced = weights[l].scalar_type() == at::kBFloat16 &&
                         per_neighbor.scalar_type() == at::kFloat;
    TORCH_CHECK(reduced || weights[l].scalar_type() == per_neighbor.scalar_type(), "graphfit::",
                op, ": expected ", name, " of the same dtype as per_neighbor (",
                per_neighbor.scalar_type(), "), or bfloat16 with float32 per_neighbor, got ",
                weights[l].scalar_type());
    detail::check_shape(weights[l], op, name.c_str(), {detail::kAnySize, widths.back()},
                        shape.c_str());
    TORCH_CHECK(weights[l].size(0) >= 1, "graphfit::", op, ": expected ", name,
                " with C_out >= 1, got ", weights[l].sizes());
    widths.push_back(weights[l].size(0));
  }
  check_vectors(gammas, per_neighbor, widths, op, "gammas");
  check_vectors(betas, per_neighbor, widths, op, "betas");
  TORCH_CHECK(std::isfinite(eps) && eps > 0, "graphfit::", op,
              ": expected a finite eps > 0, got ", eps);
  TORCH_CHECK(std::isfinite(negative_slope) && negative_slope >= 0, "graphfit::", op,
              ": expected a finite negative_slope >= 0 (a non-decreasing activation), got ",
              negative_slope);
  return widths;
}

}  // namespace graphfit::edge_mlp_train_detail
