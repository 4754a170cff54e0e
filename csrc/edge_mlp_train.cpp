// CPU kernels of graphfit::edge_mlp_max_train and its backward. See edge_mlp_train.h.
#include "edge_mlp_train.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "checks.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "edge_mlp_max_train";
constexpr const char* kBackwardOp = "_edge_mlp_max_train_backward";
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
at::Tensor in_product_dtype(const at::Tensor& block, const at::Tensor& weight) {
  return block.scalar_type() == weight.scalar_type() ? block : block.to(weight.scalar_type());
}

// out = x w^T for a block x (rows, C_in) and a weight (C_out, C_in), in the weight's dtype.
void multiply_transposed(at::Tensor& out, const at::Tensor& x, const at::Tensor& weight) {
  if (x.scalar_type() == weight.scalar_type()) {
    at::mm_out(out, x, weight.t());
  } else {
    out.copy_(at::mm(in_product_dtype(x, weight), weight.t()));
  }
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
std::vector<double> ordered_sum(const std::vector<double>& partial, int64_t batch,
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

std::vector<at::Tensor> contiguous(at::TensorList tensors) {
  std::vector<at::Tensor> result;
  for (const at::Tensor& tensor : tensors) result.push_back(tensor.contiguous());
  return result;
}

void check_vectors(at::TensorList tensors, const at::Tensor& reference,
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
std::vector<int64_t> check_inputs(const char* op, const at::Tensor& per_neighbor,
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
  at::Tensor grad_neighbor = at::zeros_like(per_neighbor, at::MemoryFormat::Contiguous);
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
  m.impl("edge_mlp_max_train", &edge_mlp_max_train_cpu);
  m.impl("_edge_mlp_max_train_backward", &edge_mlp_max_train_backward_cpu);
}

}  // namespace graphfit
