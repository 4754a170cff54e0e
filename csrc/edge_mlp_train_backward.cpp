// CPU kernel of graphfit::_edge_mlp_max_train_backward. See edge_mlp_train.h.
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

constexpr const char* kBackwardOp = "_edge_mlp_max_train_backward";

// BatchNorm's backward for one layer as dz = scale du + (z - mean) z_slope + offset, per channel,
// from the sums over all E edges of du (dbeta) and of du zhat (dgamma):
//   dz = gamma inv_std (du - dbeta / E - zhat dgamma / E),  zhat = (z - mean) inv_std.
template <typename T>
struct NormalisationGradient {
  std::vector<T> z_slope, offset;

  NormalisationGradient(const Normalisation<T>& norm, const std::vector<double>& dbeta,
                        const std::vector<double>& dgamma, double edges) {
    for (size_t c = 0; c < norm.scale.size(); ++c) {
      z_slope.push_back(T(-norm.scale[c] * norm.inv_std[c] * dgamma[c] / edges));
      offset.push_back(T(-norm.scale[c] * dbeta[c] / edges));
    }
  }
};

// The first layer's gradient, folded: dz_0 = scale du_0 + (z_0 - mean) z_slope + offset is linear
// in du_0 and z_0, so its sums over the edges into each neighbour j and out of each point i are
// those of du_0 and z_0 - mean, accumulated (without dz_0) in the pass that makes du_0.
template <typename T>
struct FirstLayerSums {
  std::unique_ptr<T[]> du_into, z_into;  // (B P, C_0): sums over the edges whose neighbour is j
  std::unique_ptr<T[]> du_out, z_out;    // (B P, C_0): sums over the k edges of point i
  std::unique_ptr<int64_t[]> in_degree;  // (B P): edges whose neighbour is j

  explicit FirstLayerSums(const EdgeMlp<T>& mlp)
      : du_into(uninitialised<T>(mlp.batch * mlp.points * mlp.widths[0])),
        z_into(uninitialised<T>(mlp.batch * mlp.points * mlp.widths[0])),
        du_out(uninitialised<T>(mlp.batch * mlp.points * mlp.widths[0])),
        z_out(uninitialised<T>(mlp.batch * mlp.points * mlp.widths[0])),
        in_degree(uninitialised<int64_t>(mlp.batch * mlp.points)) {}

  // Zeroes patch b's sums and counts its points' in-degrees: by the thread that adds to them.
  void start_patch(const EdgeMlp<T>& mlp, int64_t b) {
    const int64_t first = b * mlp.points, end = (b + 1) * mlp.points, width = mlp.widths[0];
    for (T* sums : {du_into.get(), z_into.get(), du_out.get(), z_out.get()}) {
      std::fill(sums + first * width, sums + end * width, T(0));
    }
    std::fill(in_degree.get() + first, in_degree.get() + end, 0);
    for (int64_t e = first * mlp.k; e < end * mlp.k; ++e) ++in_degree[first + mlp.idx[e]];
  }

  // Adds a block's du_0 (or nothing, for du = nullptr) and z_0 (count k, C_0) rows.
  void add(const EdgeMlp<T>& mlp, int64_t b, int64_t first, int64_t count, const T* du,
           const T* z0, const T* mean) {
    const int64_t width = mlp.widths[0], k = mlp.k;
    for (int64_t p = 0; p < count; ++p) {
      const int64_t i = b * mlp.points + first + p;
      T* du_i = du_out.get() + i * width;
      T* z_i = z_out.get() + i * width;
      for (int64_t n = 0; n < k; ++n) {
        const int64_t j = b * mlp.points + mlp.idx[i * k + n];
        const T* z = z0 + (p * k + n) * width;
        T* z_j = z_into.get() + j * width;
#pragma omp simd
        for (int64_t c = 0; c < width; ++c) {
          const T centred = z[c] - mean[c];
          z_j[c] += centred;
          z_i[c] += centred;
        }
        if (du == nullptr) continue;
        const T* d = du + (p * k + n) * width;
        T* du_j = du_into.get() + j * width;
#pragma omp simd
        for (int64_t c = 0; c < width; ++c) {
          du_j[c] += d[c];
          du_i[c] += d[c];
        }
      }
    }
  }
};

template <typename T>
void backward(const EdgeMlp<T>& mlp, const at::Tensor& grad_out, const at::Tensor& argmax,
              const std::vector<Normalisation<T>>& norms, at::Tensor& grad_neighbor,
              at::Tensor& grad_center, std::vector<at::Tensor>& grad_weights,
              std::vector<at::Tensor>& grad_shifts, std::vector<at::Tensor>& grad_gammas,
              std::vector<at::Tensor>& grad_betas) {
  const int64_t layers = mlp.layers();
  const int64_t batch = mlp.batch, points = mlp.points, k = mlp.k;
  const int64_t out_width = mlp.widths.back();
  const int64_t block_rows = kPointsPerBlock * k;
  const double edges = static_cast<double>(batch * points * k);
  const T slope = mlp.negative_slope;
  const int64_t* argmax_data = argmax.data_ptr<int64_t>();
  const T* grad_out_data = grad_out.data_ptr<T>();

  // The last layer's du lives on the argmax edges only: du there, and its BatchNorm sums.
  const std::unique_ptr<T[]> sparse = uninitialised<T>(batch * points * out_width);
  std::vector<double> beta_sums(batch * out_width, 0.0), gamma_sums(batch * out_width, 0.0);
  {
    const Normalisation<T>& norm = norms[layers];
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        double* beta_sum = beta_sums.data() + b * out_width;
        double* gamma_sum = gamma_sums.data() + b * out_width;
        for (int64_t point = b * points; point < (b + 1) * points; ++point) {
          for (int64_t c = 0; c < out_width; ++c) {
            const int64_t n = argmax_data[point * out_width + c];
            const T value =
                layers > 0
                    ? mlp.pre_activations[layers - 1][(point * k + n) * out_width + c]
                    : mlp.neighbor[(b * points + mlp.idx[point * k + n]) * out_width + c] +
                          mlp.center[point * out_width + c];
            const T u = norm.scale[c] * value + norm.shift[c];
            const T du = grad_out_data[point * out_width + c] * (u > T(0) ? T(1) : slope);
            sparse[point * out_width + c] = du;
            beta_sum[c] += du;
            gamma_sum[c] += du * (value - norm.mean[c]) * norm.inv_std[c];
          }
        }
      }
    });
  }
  std::vector<double> beta_total = ordered_sum(beta_sums, batch, out_width);
  std::vector<double> gamma_total = ordered_sum(gamma_sums, batch, out_width);
  FirstLayerSums<T> first_layer(mlp);

  // du of the layer below the one being differentiated, on every edge, where that is not the
  // first layer (whose sums are folded): (E, C_{l-1}) for l >= 2.
  at::Tensor dense;
  if (layers >= 2) {
    dense = at::empty({batch * points * k, mlp.widest()}, grad_out.options());
  }
  for (int64_t l = layers; l >= 1; --l) {
    const int64_t width = mlp.widths[l], below = mlp.widths[l - 1];
    const Normalisation<T>& norm = norms[l];
    const Normalisation<T>& norm_below = norms[l - 1];
    write_vector<T>(beta_total, grad_betas[l]);
    write_vector<T>(gamma_total, grad_gammas[l]);
    const NormalisationGradient<T> gradient(norm, beta_total, gamma_total, edges);
    const T* scale = norm.scale.data();
    const T* mean = norm.mean.data();
    const T* z_slope = gradient.z_slope.data();
    const T* offset = gradient.offset.data();
    const T* mean_below = norm_below.mean.data();
    const T* inv_std_below = norm_below.inv_std.data();
    T* dense_data = dense.defined() ? dense.data_ptr<T>() : nullptr;
    const int64_t dense_width = dense.defined() ? dense.size(1) : 0;
    const std::unique_ptr<T[]> weight_partials = uninitialised<T>(batch * width * below);
    std::vector<double> next_beta(batch * below, 0.0), next_gamma(batch * below, 0.0);
    T* shift_grad = grad_shifts[l - 1].data_ptr<T>();
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      // The products below run on worker threads, whose dispatch state is the default one: they
      // skip autograd as the calling thread does.
      const at::AutoDispatchBelowADInplaceOrView below_autograd;
      std::vector<T> gathered(block_rows * mlp.widths[0]), x(block_rows * below);
      std::vector<T> dz(block_rows * width), dx(block_rows * below), scratch;
      std::vector<T> normalised(block_rows * below);
      for (int64_t b = begin; b < end; ++b) {
        at::Tensor weight_partial = as_tensor<T>(weight_partials.get() + b * width * below,
                                                 width, below);
        weight_partial.zero_();
        if (l == 1) first_layer.start_patch(mlp, b);
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          const int64_t rows = count * k;
          const int64_t row0 = mlp.edge_row(b, first);
          // dz_l = scale du_l + (z_l - mean) z_slope + offset, du_l sparse on the last layer.
          const T* z = mlp.pre_activations[l - 1] + row0 * width;
          for (int64_t r = 0; r < rows; ++r) {
            const T* zr = z + r * width;
            T* d = dz.data() + r * width;
            if (l == layers) {
#pragma omp simd
              for (int64_t c = 0; c < width; ++c) d[c] = (zr[c] - mean[c]) * z_slope[c] + offset[c];
            } else {
              const T* du = dense_data + (row0 + r) * dense_width;
#pragma omp simd
              for (int64_t c = 0; c < width; ++c) {
                d[c] = scale[c] * du[c] + (zr[c] - mean[c]) * z_slope[c] + offset[c];
              }
            }
          }
          if (l == layers) {
            for (int64_t p = 0; p < count; ++p) {
              const int64_t point = b * points + first + p;
              for (int64_t c = 0; c < width; ++c) {
                const int64_t n = argmax_data[point * width + c];
                dz[(p * k + n) * width + c] += scale[c] * sparse[point * width + c];
              }
            }
          }
          // The shifts' gradients: the sums of dz_l over each point's edges.
          for (int64_t p = 0; p < count; ++p) {
            T* s = shift_grad + (b * points + first + p) * width;
            std::fill(s, s + width, T(0));
            for (int64_t n = 0; n < k; ++n) {
              const T* d = dz.data() + (p * k + n) * width;
#pragma omp simd
              for (int64_t c = 0; c < width; ++c) s[c] += d[c];
            }
          }
          const T* z_below = mlp.pre_activation(l - 1, b, first, count, gathered.data());
          mlp.activate(l - 1, z_below, rows, norm_below, x.data());
          const at::Tensor& weight = mlp.weights[l - 1];
          const at::Tensor dz_view =
              in_product_dtype(as_tensor<T>(dz.data(), rows, width), weight);
          const at::Tensor x_view =
              in_product_dtype(as_tensor<T>(x.data(), rows, below), weight);
          at::Tensor dx_view = as_tensor<T>(dx.data(), rows, below);
          if (weight.scalar_type() == dx_view.scalar_type()) {
            weight_partial.addmm_(dz_view.t(), x_view);
            at::mm_out(dx_view, dz_view, weight);
          } else {
            weight_partial.add_(at::mm(dz_view.t(), x_view));
            dx_view.copy_(at::mm(dz_view, weight));
          }
          // du_{l-1} = dx act'(u_{l-1}): 1 where x = act(u) > 0, the slope elsewhere (as torch's
          // leaky ReLU); its BatchNorm sums.
          // (Local copies of the captured values: gcc vectorises the loop on them.)
          const T leak = slope;
          const T* centre = mean_below;
          const T* inv_std = inv_std_below;
          for (int64_t r = 0; r < rows; ++r) {
            const T* xr = x.data() + r * below;
            const T* zr = z_below + r * below;
            T* d = dx.data() + r * below;
            T* zhat_du = normalised.data() + r * below;
#pragma omp simd
            for (int64_t c = 0; c < below; ++c) {
              d[c] *= xr[c] > T(0) ? T(1) : leak;
              zhat_du[c] = d[c] * (zr[c] - centre[c]) * inv_std[c];
            }
          }
          add_column_sums(dx.data(), rows, below, scratch, next_beta.data() + b * below, nullptr);
          add_column_sums(normalised.data(), rows, below, scratch, next_gamma.data() + b * below,
                          nullptr);
          if (l >= 2) {
            for (int64_t r = 0; r < rows; ++r) {
              std::copy(dx.data() + r * below, dx.data() + (r + 1) * below,
                        dense_data + (row0 + r) * dense_width);
            }
          } else {
            first_layer.add(mlp, b, first, count, dx.data(), z_below, mean_below);
          }
        }
      }
    });
    std::vector<double> weight_total(width * below, 0.0);
    for (int64_t b = 0; b < batch; ++b) {
      for (int64_t e = 0; e < width * below; ++e) {
        weight_total[e] += weight_partials[b * width * below + e];
      }
    }
    grad_weights[l - 1].copy_(at::from_blob(weight_total.data(), {width, below}, at::kDouble));
    beta_total = ordered_sum(next_beta, batch, below);
    gamma_total = ordered_sum(next_gamma, batch, below);
  }

  // The first layer: with no product after it, its du is the sparse one, added here.
  const int64_t width = mlp.widths[0];
  if (layers == 0) {
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      std::vector<T> gathered(block_rows * width);
      for (int64_t b = begin; b < end; ++b) {
        first_layer.start_patch(mlp, b);
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          mlp.gather(b, first, count, gathered.data());
          first_layer.add(mlp, b, first, count, nullptr, gathered.data(), norms[0].mean.data());
        }
        for (int64_t point = b * points; point < (b + 1) * points; ++point) {
          for (int64_t c = 0; c < width; ++c) {
            const int64_t j = b * points + mlp.idx[point * k + argmax_data[point * width + c]];
            first_layer.du_into[j * width + c] += sparse[point * width + c];
            first_layer.du_out[point * width + c] += sparse[point * width + c];
          }
        }
      }
    });
  }
  write_vector<T>(beta_total, grad_betas[0]);
  write_vector<T>(gamma_total, grad_gammas[0]);
  const NormalisationGradient<T> gradient(norms[0], beta_total, gamma_total, edges);
  T* gn = grad_neighbor.data_ptr<T>();
  T* gc = grad_center.data_ptr<T>();
  const T* scale = norms[0].scale.data();
  const T* z_slope = gradient.z_slope.data();
  const T* offset = gradient.offset.data();
  at::parallel_for(0, batch * points, points, [&](int64_t begin, int64_t end) {
    for (int64_t point = begin; point < end; ++point) {
      const T degree = static_cast<T>(first_layer.in_degree[point]);
      const T* du_into = first_layer.du_into.get() + point * width;
      const T* z_into = first_layer.z_into.get() + point * width;
      const T* du_out = first_layer.du_out.get() + point * width;
      const T* z_out = first_layer.z_out.get() + point * width;
#pragma omp simd
      for (int64_t c = 0; c < width; ++c) {
        gn[point * width + c] = scale[c] * du_into[c] + z_slope[c] * z_into[c] + degree * offset[c];
        gc[point * width + c] =
            scale[c] * du_out[c] + z_slope[c] * z_out[c] + static_cast<T>(k) * offset[c];
      }
    }
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>,
           std::vector<at::Tensor>, std::vector<at::Tensor>>
edge_mlp_max_train_backward_cpu(const at::Tensor& grad_out, const at::Tensor& per_neighbor,
                                const at::Tensor& per_center, const at::Tensor& idx,
                                at::TensorList weights, at::TensorList gammas,
                                at::TensorList betas, const at::Tensor& argmax,
                                at::TensorList pre_activations, at::TensorList means,
                                at::TensorList variances, double eps, double negative_slope) {
  const std::vector<int64_t> widths = check_inputs(kBackwardOp, per_neighbor, per_center, idx,
                                                   weights, gammas, betas, eps, negative_slope);
  const int64_t batch = idx.size(0), points = idx.size(1);
  detail::check_same_dtype(grad_out, per_neighbor, kBackwardOp, "grad_out", "per_neighbor");
  detail::check_shape(grad_out, kBackwardOp, "grad_out", {batch, points, widths.back()},
                      "(B, P, C_L)");
  const at::TensorOptions options = per_neighbor.options();
  // Written in full by the first layer's folded sums (no scatter into them any more).
  at::Tensor grad_neighbor = at::empty_like(per_neighbor, at::MemoryFormat::Contiguous);
  at::Tensor grad_center = at::empty_like(per_center, at::MemoryFormat::Contiguous);
  std::vector<at::Tensor> grad_weights, grad_shifts, grad_gammas, grad_betas;
  for (size_t l = 0; l < widths.size(); ++l) {
    grad_gammas.push_back(at::empty({widths[l]}, options));
    grad_betas.push_back(at::empty({widths[l]}, options));
    if (l == 0) continue;
    grad_weights.push_back(at::empty({widths[l], widths[l - 1]}, weights[l - 1].options()));
    grad_shifts.push_back(at::empty({batch, points, widths[l]}, options));
  }
  if (grad_out.numel() == 0) {
    for (auto* list : {&grad_weights, &grad_shifts, &grad_gammas, &grad_betas}) {
      for (at::Tensor& tensor : *list) tensor.zero_();
    }
    grad_neighbor.zero_();
    grad_center.zero_();
    return {grad_neighbor, grad_center, grad_weights, grad_shifts, grad_gammas, grad_betas};
  }
  const at::Tensor neighbor = per_neighbor.contiguous(), center = per_center.contiguous();
  const at::Tensor neighbors = idx.contiguous();
  const std::vector<at::Tensor> weight_list = contiguous(weights);
  const std::vector<at::Tensor> saved = contiguous(pre_activations);
  const std::vector<at::Tensor> gamma_list = contiguous(gammas), beta_list = contiguous(betas);
  const std::vector<at::Tensor> mean_list = contiguous(means);
  const std::vector<at::Tensor> variance_list = contiguous(variances);
  const at::Tensor grad = grad_out.contiguous();
  const at::Tensor extreme_index = argmax.contiguous();
  AT_DISPATCH_FLOATING_TYPES(per_neighbor.scalar_type(), kBackwardOp, [&] {
    const std::vector<const scalar_t*> no_shifts(weights.size(), nullptr);
    const EdgeMlp<scalar_t> mlp = describe<scalar_t>(neighbor, center, neighbors, weight_list,
                                                     no_shifts, saved, negative_slope);
    std::vector<Normalisation<scalar_t>> norms;
    for (size_t l = 0; l < widths.size(); ++l) {
      norms.emplace_back(mean_list[l], variance_list[l], gamma_list[l], beta_list[l], eps);
    }
    backward<scalar_t>(mlp, grad, extreme_index, norms, grad_neighbor, grad_center, grad_weights,
                       grad_shifts, grad_gammas, grad_betas);
  });
  return {grad_neighbor, grad_center, grad_weights, grad_shifts, grad_gammas, grad_betas};
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) {
  m.impl("_edge_mlp_max_train_backward", &edge_mlp_max_train_backward_cpu);
}

}  // namespace graphfit
