// CPU kernels of graphfit::edge_mlp_max_train and its backward. See edge_mlp_train.h.
#include "edge_mlp_train.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <string>

#include "checks.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "edge_mlp_max_train";
constexpr const char* kBackwardOp = "_edge_mlp_max_train_backward";
// Points per block: their edges are the rows of one product (1,280 at k = 20), enough for
// at::mm to run near its peak, few enough that the block's activations, products and gradients
// (five (64 k, C) buffers, 1.6 MB at C = 64) stay in L2.
constexpr int64_t kPointsPerBlock = 64;

template <typename T>
using RowMatrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <typename T>
using RowVector = Eigen::Matrix<T, 1, Eigen::Dynamic>;
template <typename T>
using Block = Eigen::Map<RowMatrix<T>, 0, Eigen::OuterStride<>>;
template <typename T>
using ConstBlock = Eigen::Map<const RowMatrix<T>, 0, Eigen::OuterStride<>>;

// A block as a (rows, cols) tensor on the same memory, for at::mm: the products run in the BLAS
// that torch dispatches at run time (AVX-512 or AMX where the CPU has them), whatever this file
// was compiled for; inside at::parallel_for they run on the calling thread.
template <typename T, typename Matrix>
at::Tensor as_tensor(const Matrix& block) {
  return at::from_blob(const_cast<T*>(block.data()), {block.rows(), block.cols()},
                       {block.outerStride(), 1}, at::TensorOptions(c10::CppTypeToScalarType<T>()));
}

// A layer's BatchNorm in training mode as the per-channel affine map u = scale z + shift, from
// the batch statistics of its input z.
template <typename T>
struct Normalisation {
  RowVector<T> mean;
  RowVector<T> inv_std;
  RowVector<T> scale;  // gamma * inv_std
  RowVector<T> shift;  // beta - mean * scale

  Normalisation(const at::Tensor& mean_, const at::Tensor& variance, const at::Tensor& gamma,
                const at::Tensor& beta, double eps) {
    const int64_t width = mean_.numel();
    const auto vector = [width](const at::Tensor& tensor) {
      return Eigen::Map<const RowVector<T>>(tensor.data_ptr<T>(), width);
    };
    mean = vector(mean_);
    inv_std = (vector(variance).array() + T(eps)).rsqrt();
    scale = vector(gamma).cwiseProduct(inv_std);
    shift = vector(beta) - mean.cwiseProduct(scale);
  }
};

// One call's tensors, read as rows: the per-point maps (B P, C_0), the neighbour indices, the
// weights and shifts, and the saved pre-activations z_1 .. z_L (E, C_l).
template <typename T>
struct EdgeMlp {
  int64_t batch, points, k;
  std::vector<int64_t> widths;  // C_0 .. C_L
  const T* neighbor;
  const T* center;
  const int64_t* idx;
  std::vector<at::Tensor> weights;  // (C_{l+1}, C_l), contiguous
  std::vector<const T*> shifts;  // nullptr where None
  std::vector<T*> pre_activations;
  T negative_slope;

  int64_t layers() const { return static_cast<int64_t>(widths.size()) - 1; }
  int64_t widest() const { return *std::max_element(widths.begin(), widths.end()); }
  // The first edge row of point `first` of patch b.
  int64_t edge_row(int64_t b, int64_t first) const { return (b * points + first) * k; }

  // z_0 of the edges of points first .. first + count of patch b, into `buffer`.
  ConstBlock<T> gather(int64_t b, int64_t first, int64_t count, RowMatrix<T>& buffer) const {
    const int64_t width = widths[0];
    Block<T> z(buffer.data(), count * k, width, Eigen::OuterStride<>(buffer.cols()));
    for (int64_t p = 0; p < count; ++p) {
      const int64_t i = b * points + first + p;
      const Eigen::Map<const RowVector<T>> c(center + i * width, width);
      const int64_t* neighbors = idx + i * k;
      for (int64_t n = 0; n < k; ++n) {
        z.row(p * k + n) =
            Eigen::Map<const RowVector<T>>(neighbor + (b * points + neighbors[n]) * width, width) +
            c;
      }
    }
    return ConstBlock<T>(buffer.data(), count * k, width, Eigen::OuterStride<>(buffer.cols()));
  }

  // z_l of a block: gathered for l = 0 (into `buffer`), read from the saved tensor otherwise.
  ConstBlock<T> pre_activation(int64_t l, int64_t b, int64_t first, int64_t count,
                               RowMatrix<T>& buffer) const {
    if (l == 0) return gather(b, first, count, buffer);
    return ConstBlock<T>(pre_activations[l - 1] + edge_row(b, first) * widths[l], count * k,
                         widths[l], Eigen::OuterStride<>(widths[l]));
  }

  // x = act(scale z + shift) of a block, into `out`.
  template <typename Z>
  // (Each step is one full expression: an Eigen expression kept in an `auto` would refer to
  // the temporaries of `z.array()`.)
  void activate(const Z& z, const Normalisation<T>& norm, Block<T> out) const {
    out = ((z.array().rowwise() * norm.scale.array()).rowwise() + norm.shift.array()).matrix();
    out = out.cwiseMax(T(0)) + negative_slope * out.cwiseMin(T(0));
  }
};

// The sum of the rows of a block (or of an expression of it): row after row, so that the adds run
// along the contiguous channels (Eigen's colwise() walks a row-major block column by column).
template <typename T, typename Rows>
RowVector<T> sum_rows(const Rows& rows) {
  RowVector<T> total = RowVector<T>::Zero(rows.cols());
  for (Eigen::Index r = 0; r < rows.rows(); ++r) total += rows.row(r);
  return total;
}

// (rows, width) view of the top-left corner of a buffer.
template <typename T>
Block<T> corner(RowMatrix<T>& buffer, int64_t rows, int64_t width) {
  return Block<T>(buffer.data(), rows, width, Eigen::OuterStride<>(buffer.cols()));
}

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

// Sums over patches in patch order: (B, C) partial sums -> (C), so that the result does not
// depend on how the patches were split among threads.
RowVector<double> ordered_sum(const std::vector<double>& partial, int64_t batch, int64_t width) {
  RowVector<double> total = RowVector<double>::Zero(width);
  for (int64_t b = 0; b < batch; ++b) {
    total += Eigen::Map<const RowVector<double>>(partial.data() + b * width, width);
  }
  return total;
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
  // The last layer's extreme pre-activation per point and channel (max, or min where gamma < 0).
  RowMatrix<T> extremes(batch * points, out_width);
  // +1 where the last BatchNorm's scale is >= 0 (its output's maximum is z's), -1 elsewhere.
  const RowVector<T> last_sign =
      Eigen::Map<const RowVector<T>>(gammas.back().data_ptr<T>(), out_width)
          .unaryExpr([](T gamma) { return gamma >= T(0) ? T(1) : T(-1); });
  int64_t* argmax_data = argmax.data_ptr<int64_t>();

  // Layer by layer: z_l of every edge (saved for l >= 1) and its batch statistics, which the
  // next layer's normalisation needs before any of its edges.
  for (int64_t l = 0; l <= layers; ++l) {
    const int64_t width = mlp.widths[l];
    std::vector<double> sums(batch * width), squares(batch * width);
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      RowMatrix<T> gathered(kPointsPerBlock * k, mlp.widths[0]);
      RowMatrix<T> inputs(kPointsPerBlock * k, mlp.widest());
      for (int64_t b = begin; b < end; ++b) {
        Eigen::Map<RowVector<double>> sum(sums.data() + b * width, width);
        Eigen::Map<RowVector<double>> square(squares.data() + b * width, width);
        sum.setZero();
        square.setZero();
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          const int64_t rows = count * k;
          if (l > 0) {
            Block<T> x = corner(inputs, rows, mlp.widths[l - 1]);
            mlp.activate(mlp.pre_activation(l - 1, b, first, count, gathered), norms[l - 1], x);
            Block<T> product(mlp.pre_activations[l - 1] + mlp.edge_row(b, first) * width, rows,
                             width, Eigen::OuterStride<>(width));
            at::Tensor product_view = as_tensor<T>(product);
            at::mm_out(product_view, as_tensor<T>(x), mlp.weights[l - 1].t());
            if (const T* shift = mlp.shifts[l - 1]) {
              for (int64_t p = 0; p < count; ++p) {
                product.middleRows(p * k, k).rowwise() += Eigen::Map<const RowVector<T>>(
                    shift + (b * points + first + p) * width, width);
              }
            }
          }
          // z_0 is gathered; z_l (l >= 1) is the product just saved.
          const ConstBlock<T> z = mlp.pre_activation(l, b, first, count, gathered);
          sum += sum_rows<T>(z).template cast<double>();
          square += sum_rows<T>(z.cwiseAbs2()).template cast<double>();
          if (l < layers) continue;
          // The maximum of sign * z over each point's edges, channels side by side.
          for (int64_t p = 0; p < count; ++p) {
            const int64_t point = b * points + first + p;
            RowVector<T> best = z.row(p * k).cwiseProduct(last_sign);
            Eigen::Array<int64_t, 1, Eigen::Dynamic> arg = Eigen::Array<int64_t, 1, Eigen::Dynamic>::Zero(width);
            for (int64_t n = 1; n < k; ++n) {
              const RowVector<T> candidate = z.row(p * k + n).cwiseProduct(last_sign);
              const auto larger = candidate.array() > best.array();
              arg = larger.select(n, arg);
              best = larger.select(candidate.array(), best.array()).matrix();
            }
            extremes.row(point) = best.cwiseProduct(last_sign);
            Eigen::Map<Eigen::Array<int64_t, 1, Eigen::Dynamic>>(argmax_data + point * width, width) = arg;
          }
        }
      }
    });
    const RowVector<double> mean = ordered_sum(sums, batch, width) / edges;
    const RowVector<double> variance =
        (ordered_sum(squares, batch, width) / edges - mean.cwiseAbs2()).cwiseMax(0.0);
    Eigen::Map<RowVector<T>>(means[l].data_ptr<T>(), width) = mean.template cast<T>();
    Eigen::Map<RowVector<T>>(variances[l].data_ptr<T>(), width) = variance.template cast<T>();
    norms.emplace_back(means[l], variances[l], gammas[l], betas[l], eps);
  }
  const Normalisation<T>& last = norms.back();
  Block<T> pooled(out.data_ptr<T>(), batch * points, out_width, Eigen::OuterStride<>(out_width));
  mlp.activate(extremes, last, pooled);
}

template <typename T>
void backward(const EdgeMlp<T>& mlp, const at::Tensor& grad_out, const at::Tensor& argmax,
              const std::vector<Normalisation<T>>& norms, at::Tensor& grad_neighbor,
              at::Tensor& grad_center, std::vector<at::Tensor>& grad_weights,
              std::vector<at::Tensor>& grad_shifts, std::vector<at::Tensor>& grad_gammas,
              std::vector<at::Tensor>& grad_betas) {
  const int64_t layers = mlp.layers();
  const int64_t batch = mlp.batch, points = mlp.points, k = mlp.k;
  const int64_t out_width = mlp.widths.back();
  const int64_t widest = mlp.widest();
  const T edges = static_cast<T>(batch * points * k);
  const T slope = mlp.negative_slope;
  const int64_t* argmax_data = argmax.data_ptr<int64_t>();
  const T* grad_out_data = grad_out.data_ptr<T>();

  // The last layer's gradient lives on the argmax edges only: du at those edges, and its
  // BatchNorm sums, from the saved (or regathered) pre-activations there.
  RowMatrix<T> sparse(batch * points, out_width);
  std::vector<double> beta_sums(batch * out_width), gamma_sums(batch * out_width);
  {
    const Normalisation<T>& norm = norms[layers];
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      RowMatrix<T> gathered(kPointsPerBlock * k, mlp.widths[0]);
      for (int64_t b = begin; b < end; ++b) {
        Eigen::Map<RowVector<double>> beta_sum(beta_sums.data() + b * out_width, out_width);
        Eigen::Map<RowVector<double>> gamma_sum(gamma_sums.data() + b * out_width, out_width);
        beta_sum.setZero();
        gamma_sum.setZero();
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          const ConstBlock<T> z = mlp.pre_activation(layers, b, first, count, gathered);
          for (int64_t p = 0; p < count; ++p) {
            const int64_t point = b * points + first + p;
            for (int64_t c = 0; c < out_width; ++c) {
              const T value = z(p * k + argmax_data[point * out_width + c], c);
              const T normalised = (value - norm.mean[c]) * norm.inv_std[c];
              const T u = norm.scale[c] * value + norm.shift[c];
              const T du = grad_out_data[point * out_width + c] * (u > T(0) ? T(1) : slope);
              sparse(point, c) = du;
              beta_sum[c] += du;
              gamma_sum[c] += du * normalised;
            }
          }
        }
      }
    });
  }
  RowVector<double> beta_total = ordered_sum(beta_sums, batch, out_width);
  RowVector<double> gamma_total = ordered_sum(gamma_sums, batch, out_width);

  // du of the layer being differentiated, for every edge (E, widest), once it is not sparse.
  std::vector<T> dense(layers > 0 ? batch * points * k * widest : 0);
  for (int64_t l = layers; l >= 0; --l) {
    const int64_t width = mlp.widths[l];
    const int64_t below = l > 0 ? mlp.widths[l - 1] : 0;
    const Normalisation<T>& norm = norms[l];
    Eigen::Map<RowVector<T>>(grad_betas[l].data_ptr<T>(), width) = beta_total.template cast<T>();
    Eigen::Map<RowVector<T>>(grad_gammas[l].data_ptr<T>(), width) = gamma_total.template cast<T>();
    // dz = scale du + offset + slope_z z: BatchNorm's backward, per channel.
    const RowVector<T> offset =
        (-beta_total.template cast<T>().array() / edges * norm.scale.array() +
         norm.mean.array() * norm.inv_std.array() * norm.scale.array() *
             gamma_total.template cast<T>().array() / edges)
            .matrix();
    const RowVector<T> z_slope = (-norm.inv_std.array() * norm.scale.array() *
                                  gamma_total.template cast<T>().array() / edges)
                                     .matrix();
    std::vector<T> weight_partials(l > 0 ? batch * width * below : 0);
    std::vector<double> next_beta(batch * below), next_gamma(batch * below);
    at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
      RowMatrix<T> gathered(kPointsPerBlock * k, mlp.widths[0]);
      RowMatrix<T> du(kPointsPerBlock * k, width);
      RowMatrix<T> dz(kPointsPerBlock * k, width);
      RowMatrix<T> x(kPointsPerBlock * k, std::max<int64_t>(below, 1));
      RowMatrix<T> dx(kPointsPerBlock * k, std::max<int64_t>(below, 1));
      for (int64_t b = begin; b < end; ++b) {
        Eigen::Map<RowMatrix<T>> weight_partial(weight_partials.data() + b * width * below, width,
                                                below);
        weight_partial.setZero();
        Eigen::Map<RowVector<double>> beta_sum(next_beta.data() + b * below, below);
        Eigen::Map<RowVector<double>> gamma_sum(next_gamma.data() + b * below, below);
        beta_sum.setZero();
        gamma_sum.setZero();
        for (int64_t first = 0; first < points; first += kPointsPerBlock) {
          const int64_t count = std::min(kPointsPerBlock, points - first);
          const int64_t rows = count * k;
          const int64_t row0 = mlp.edge_row(b, first);
          Block<T> du_block = corner(du, rows, width);
          if (l == layers) {
            du_block.setZero();
            for (int64_t p = 0; p < count; ++p) {
              const int64_t point = b * points + first + p;
              for (int64_t c = 0; c < width; ++c) {
                du_block(p * k + argmax_data[point * width + c], c) = sparse(point, c);
              }
            }
          } else {
            du_block = ConstBlock<T>(dense.data() + row0 * widest, rows, width,
                                     Eigen::OuterStride<>(widest));
          }
          Block<T> dz_block = corner(dz, rows, width);
          {
            const ConstBlock<T> z = mlp.pre_activation(l, b, first, count, gathered);
            dz_block = ((du_block.array().rowwise() * norm.scale.array()) +
                        (z.array().rowwise() * z_slope.array()))
                           .rowwise() +
                       offset.array();
          }
          if (l == 0) {
            T* gn = grad_neighbor.data_ptr<T>();
            T* gc = grad_center.data_ptr<T>();
            for (int64_t p = 0; p < count; ++p) {
              const int64_t i = b * points + first + p;
              const int64_t* neighbors = mlp.idx + i * k;
              Eigen::Map<RowVector<T>> center_grad(gc + i * width, width);
              for (int64_t n = 0; n < k; ++n) {
                Eigen::Map<RowVector<T>>(gn + (b * points + neighbors[n]) * width, width) +=
                    dz_block.row(p * k + n);
              }
              center_grad = sum_rows<T>(dz_block.middleRows(p * k, k));
            }
            continue;
          }
          const ConstBlock<T> z_below = mlp.pre_activation(l - 1, b, first, count, gathered);
          Block<T> x_block = corner(x, rows, below);
          mlp.activate(z_below, norms[l - 1], x_block);
          as_tensor<T>(weight_partial).addmm_(as_tensor<T>(dz_block).t(), as_tensor<T>(x_block));
          T* gs = grad_shifts[l - 1].data_ptr<T>();
          for (int64_t p = 0; p < count; ++p) {
            Eigen::Map<RowVector<T>>(gs + (b * points + first + p) * width, width) =
                sum_rows<T>(dz_block.middleRows(p * k, k));
          }
          Block<T> dx_block = corner(dx, rows, below);
          at::Tensor dx_view = as_tensor<T>(dx_block);
          at::mm_out(dx_view, as_tensor<T>(dz_block), mlp.weights[l - 1]);
          const Normalisation<T>& norm_below = norms[l - 1];
          // act'(u) is 1 where x = act(u) > 0 and the slope elsewhere (as torch's leaky ReLU).
          dx_block = (x_block.array() > T(0)).select(dx_block.array(), slope * dx_block.array())
                         .matrix();
          beta_sum += sum_rows<T>(dx_block).template cast<double>();
          gamma_sum += sum_rows<T>((dx_block.array() *
                                    ((z_below.array().rowwise() - norm_below.mean.array())
                                         .rowwise() *
                                     norm_below.inv_std.array()))
                                       .matrix())
                           .template cast<double>();
          Block<T>(dense.data() + row0 * widest, rows, below, Eigen::OuterStride<>(widest)) =
              dx_block;
        }
      }
    });
    if (l == 0) break;
    Eigen::Map<RowMatrix<T>> grad_weight(grad_weights[l - 1].data_ptr<T>(), width, below);
    RowMatrix<double> weight_total = RowMatrix<double>::Zero(width, below);
    for (int64_t b = 0; b < batch; ++b) {
      weight_total += Eigen::Map<const RowMatrix<T>>(weight_partials.data() + b * width * below,
                                                     width, below)
                          .template cast<double>();
    }
    grad_weight = weight_total.template cast<T>();
    beta_total = ordered_sum(next_beta, batch, below);
    gamma_total = ordered_sum(next_gamma, batch, below);
  }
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
    detail::check_same_dtype(weights[l], per_neighbor, op, name.c_str(), "per_neighbor");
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
    grad_weights.push_back(at::empty({widths[l], widths[l - 1]}, options));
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
