// CPU kernel of graphfit::edge_mlp_max_train. See edge_mlp_train.h.
#include "edge_mlp_train.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <memory>
#include <vector>

#include "edge_mlp_train_blocks.h"

namespace graphfit {
namespace {

using namespace edge_mlp_train_detail;

constexpr const char* kOp = "edge_mlp_max_train";

// out = x w^T for a block x (rows, C_in) and a weight (C_out, C_in), in the weight's dtype.
void multiply_transposed(at::Tensor& out, const at::Tensor& x, const at::Tensor& weight) {
  if (x.scalar_type() == weight.scalar_type()) {
    at::mm_out(out, x, weight.t());
  } else {
    out.copy_(at::mm(in_product_dtype(x, weight), weight.t()));
  }
}

template <typename T>
void forward(const EdgeMlp<T>& mlp, const std::vector<at::Tensor>& gammas,
             const std::vector<at::Tensor>& betas, double eps, at::Tensor& out,
             at::Tensor& argmax, std::vector<at::Tensor>& means,
             std::vector<at::Tensor>& variances) {
  const int64_t layers = mlp.layers();
  const int64_t batch = mlp.batch, points = mlp.points, k = mlp.k;
  const int64_t out_width = mlp.widths.back();
  const double edges = static_cast<double>(batch * points * k);
  std::vector<Normalisation<T>> norms;
  // The last layer's extreme pre-activation per point and channel (max, or min where gamma < 0):
  // the activation and the normalisation are monotone per channel.
  const std::unique_ptr<T[]> extremes = uninitialised<T>(batch * points * out_width);
  std::vector<T> last_sign(out_width);
  const T* last_gamma = gammas.back().data_ptr<T>();
  for (int64_t c = 0; c < out_width; ++c) last_sign[c] = last_gamma[c] >= T(0) ? T(1) : T(-1);
  int64_t* argmax_data = argmax.data_ptr<int64_t>();

  // Layer by layer: z_l of every edge (saved for l >= 1) and its batch statistics, which the
  // next layer's normalisation needs before any of its edges.
  for (int64_t l = 0; l <= layers; ++l) {
    const int64_t width = mlp.widths[l];
    std::vector<double> sums(batch * width, 0.0), squares(batch * width, 0.0);
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      // The products below run on worker threads, whose dispatch state is the default one: they
      // skip autograd as the calling thread does.
      const at::AutoDispatchBelowADInplaceOrView below_autograd;
      std::vector<T> gathered(kPointsPerBlock * k * mlp.widths[0]);
      std::vector<T> x(kPointsPerBlock * k * mlp.widest());
      std::vector<T> scratch;
      for (int64_t b = begin; b < end; ++b) {
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          const int64_t rows = count * k;
          const T* z;
          if (l == 0) {
            mlp.gather(b, first, count, gathered.data());
            z = gathered.data();
          } else {
            const T* below = mlp.pre_activation(l - 1, b, first, count, gathered.data());
            mlp.activate(l - 1, below, rows, norms[l - 1], x.data());
            T* product = mlp.pre_activations[l - 1] + mlp.edge_row(b, first) * width;
            at::Tensor product_view = as_tensor<T>(product, rows, width);
            multiply_transposed(product_view, as_tensor<T>(x.data(), rows, mlp.widths[l - 1]),
                                mlp.weights[l - 1]);
            if (const T* shift = mlp.shifts[l - 1]) {
              for (int64_t r = 0; r < rows; ++r) {
                const T* s = shift + (b * points + first + r / k) * width;
                T* row = product + r * width;
#pragma omp simd
                for (int64_t c = 0; c < width; ++c) row[c] += s[c];
              }
            }
            z = product;
          }
          add_column_sums(z, rows, width, scratch, sums.data() + b * width,
                          squares.data() + b * width);
          if (l < layers) continue;
          // The extreme of each channel over each point's edges, channels side by side.
          for (int64_t p = 0; p < count; ++p) {
            const int64_t point = b * points + first + p;
            T* best = extremes.get() + point * width;
            int64_t* arg = argmax_data + point * width;
            const T* edge = z + p * k * width;
#pragma omp simd
            for (int64_t c = 0; c < width; ++c) {
              best[c] = last_sign[c] * edge[c];
              arg[c] = 0;
            }
            for (int64_t n = 1; n < k; ++n) {
              const T* row = edge + n * width;
#pragma omp simd
              for (int64_t c = 0; c < width; ++c) {
                const T candidate = last_sign[c] * row[c];
                const bool larger = candidate > best[c];
                best[c] = larger ? candidate : best[c];
                arg[c] = larger ? n : arg[c];
              }
            }
#pragma omp simd
            for (int64_t c = 0; c < width; ++c) best[c] *= last_sign[c];
          }
        }
      }
    });
    const std::vector<double> sum = ordered_sum(sums, batch, width);
    const std::vector<double> square = ordered_sum(squares, batch, width);
    T* mean = means[l].data_ptr<T>();
    T* variance = variances[l].data_ptr<T>();
    for (int64_t c = 0; c < width; ++c) {
      const double m = sum[c] / edges;
      mean[c] = static_cast<T>(m);
      variance[c] = static_cast<T>(std::max(square[c] / edges - m * m, 0.0));
    }
    norms.emplace_back(means[l], variances[l], gammas[l], betas[l], eps);
  }
  mlp.activate(layers, extremes.get(), batch * points, norms.back(), out.data_ptr<T>());
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>,
           std::vector<at::Tensor>>
edge_mlp_max_train_cpu(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                       const at::Tensor& idx, at::TensorList weights,
                       at::TensorList shifts, at::TensorList gammas,
                       at::TensorList betas, double eps, double negative_slope) {
  const std::vector<int64_t> widths = check_inputs(kOp, per_neighbor, per_center, idx, weights,
                                                   gammas, betas, eps, negative_slope);
  const int64_t batch = idx.size(0), points = idx.size(1), k = idx.size(2);
  TORCH_CHECK(shifts.size() == weights.size(), "graphfit::", kOp,
              ": expected as many shifts as weights (", weights.size(), "), got ", shifts.size());
  std::vector<at::Tensor> shift_list;
  for (size_t l = 0; l < shifts.size(); ++l) {
    const at::Tensor& shift = shifts[l];
    if (shift.dim() == 1 && shift.numel() == 0) {  // none
      shift_list.emplace_back();
      continue;
    }
    const std::string name = "shifts[" + std::to_string(l) + "]";
    const std::string shape = "(" + std::to_string(batch) + ", " + std::to_string(points) + ", " +
                              std::to_string(widths[l + 1]) + ")";
    detail::check_same_dtype(shift, per_neighbor, kOp, name.c_str(), "per_neighbor");
    detail::check_shape(shift, kOp, name.c_str(), {batch, points, widths[l + 1]}, shape.c_str());
    shift_list.push_back(shift.contiguous());
  }
  const at::TensorOptions options = per_neighbor.options();
  at::Tensor out = at::empty({batch, points, widths.back()}, options);
  at::Tensor argmax = at::empty({batch, points, widths.back()}, options.dtype(at::kLong));
  std::vector<at::Tensor> saved, means, variances;
  for (size_t l = 1; l < widths.size(); ++l) {
    saved.push_back(at::empty({batch, points, k, widths[l]}, options));
  }
  for (const int64_t width : widths) {
    means.push_back(at::empty({width}, options));
    variances.push_back(at::empty({width}, options));
  }
  if (out.numel() == 0) return {out, argmax, saved, means, variances};
  const at::Tensor neighbor = per_neighbor.contiguous(), center = per_center.contiguous();
  const at::Tensor neighbors = idx.contiguous();
  const std::vector<at::Tensor> weight_list = contiguous(weights);
  const std::vector<at::Tensor> gamma_list = contiguous(gammas), beta_list = contiguous(betas);
  AT_DISPATCH_FLOATING_TYPES(per_neighbor.scalar_type(), kOp, [&] {
    std::vector<const scalar_t*> shift_data;
    for (const at::Tensor& shift : shift_list) {
      shift_data.push_back(shift.defined() ? shift.data_ptr<scalar_t>() : nullptr);
    }
    const EdgeMlp<scalar_t> mlp = describe<scalar_t>(neighbor, center, neighbors, weight_list,
                                                     shift_data, saved, negative_slope);
    forward<scalar_t>(mlp, gamma_list, beta_list, eps, out, argmax, means, variances);
  });
  return {out, argmax, saved, means, variances};
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("edge_mlp_max_train", &edge_mlp_max_train_cpu); }

}  // namespace graphfit
