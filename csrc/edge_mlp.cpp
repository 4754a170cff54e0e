// CPU kernel of graphfit::edge_mlp_max. See edge_mlp.h for the contract.
#include "edge_mlp.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <Eigen/Core>
#include <algorithm>
#include <bit>
#include <cstdint>
#include <cmath>
#include <string>
#include <type_traits>

#include "checks.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "edge_mlp_max";
// Points per matrix product: their edges are the rows of one (points * k, C) product, enough rows
// for Eigen's blocked kernel to run near its peak while the activations of the block (160 KB at
// k = 20, C = 64) stay in L2. Measured on the small preset's layers (2 threads): 16 points ran
// 5-30% faster than 8 and 30% faster than 32.
constexpr int64_t kPointsPerBlock = 16;
// Blocks per parallel task: a few, so tasks are tens of microseconds of work.
constexpr int64_t kBlocksPerTask = 4;

template <typename scalar_t>
using RowMatrix = Eigen::Matrix<scalar_t, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

template <typename scalar_t>
using RowVector = Eigen::Matrix<scalar_t, 1, Eigen::Dynamic>;

// The leaky ReLU, written without a branch so that it vectorises.
template <typename Expression, typename scalar_t>
auto activate(const Expression& value, scalar_t negative_slope) {
  return value.cwiseMax(scalar_t(0)) + negative_slope * value.cwiseMin(scalar_t(0));
}

// A (B, P, C) tensor read through its first two strides, the channels contiguous: shifts may be
// expanded biases (strides 0) and are never copied.
template <typename scalar_t>
struct PointRows {
  const scalar_t* data;
  int64_t batch_stride;
  int64_t point_stride;

  const scalar_t* row(int64_t b, int64_t i) const {
    return data + b * batch_stride + i * point_stride;
  }
};

template <typename scalar_t>
PointRows<scalar_t> point_rows(const at::Tensor& tensor) {
  return {tensor.data_ptr<scalar_t>(), tensor.stride(0), tensor.stride(1)};
}

// Channels contiguous (stride 1), leaving the other strides as they are.
at::Tensor with_contiguous_channels(const at::Tensor& tensor) {
  return tensor.stride(2) == 1 || tensor.size(2) == 1 ? tensor : tensor.contiguous();
}

template <typename scalar_t>
void run_on_eigen(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                  const at::Tensor& idx, const std::vector<at::Tensor>& weights,
                  const std::vector<at::Tensor>& shifts, scalar_t negative_slope,
                  at::Tensor& out) {
  const int64_t batch = idx.size(0);
  const int64_t points = idx.size(1);
  const int64_t k = idx.size(2);
  const int64_t layers = static_cast<int64_t>(weights.size());
  std::vector<int64_t> widths = {per_neighbor.size(2)};
  int64_t widest = widths[0];
  for (const at::Tensor& weight : weights) {
    widths.push_back(weight.size(0));
    widest = std::max(widest, weight.size(0));
  }
  const PointRows<scalar_t> neighbor = point_rows<scalar_t>(per_neighbor);
  const PointRows<scalar_t> center = point_rows<scalar_t>(per_center);
  std::vector<PointRows<scalar_t>> shift_rows;
  for (const at::Tensor& shift : shifts) shift_rows.push_back(point_rows<scalar_t>(shift));
  const int64_t* idx_data = idx.data_ptr<int64_t>();
  scalar_t* out_data = out.data_ptr<scalar_t>();
  const int64_t out_width = widths.back();

  // A block never spans two patches and starts at a multiple of kPointsPerBlock in its patch, so
  // that a point's rows sit at the same place of a product of the same shape however the patches
  // are batched: Eigen rounds a row by its place (its kernel's remainder rows differ).
  const int64_t blocks_per_patch = (points + kPointsPerBlock - 1) / kPointsPerBlock;
  at::parallel_for(0, batch * blocks_per_patch, kBlocksPerTask, [&](int64_t begin, int64_t end) {
    // Two (block points * k, widest) activation buffers, swapped layer by layer.
    RowMatrix<scalar_t> current(kPointsPerBlock * k, widest);
    RowMatrix<scalar_t> next(kPointsPerBlock * k, widest);
    for (int64_t block = begin; block < end; ++block) {
      const int64_t in_patch = block % blocks_per_patch * kPointsPerBlock;
      const int64_t first = block / blocks_per_patch * points + in_patch;
      const int64_t count = std::min(kPointsPerBlock, points - in_patch);
      const int64_t rows = count * k;
      const auto activations = [&](RowMatrix<scalar_t>& buffer, int64_t width) {
        return Eigen::Map<RowMatrix<scalar_t>, 0, Eigen::OuterStride<>>(
            buffer.data(), rows, width, Eigen::OuterStride<>(widest));
      };
      const auto point_row = [&](const PointRows<scalar_t>& tensor, int64_t point,
                                 int64_t width) {
        return Eigen::Map<const RowVector<scalar_t>>(
            tensor.row((first + point) / points, (first + point) % points), width);
      };
      auto input = activations(current, widths[0]);
      for (int64_t p = 0; p < count; ++p) {
        const auto c = point_row(center, p, widths[0]);
        const int64_t b = (first + p) / points;
        const int64_t* neighbors = idx_data + (first + p) * k;
        for (int64_t n = 0; n < k; ++n) {
          const Eigen::Map<const RowVector<scalar_t>> f(neighbor.row(b, neighbors[n]), widths[0]);
          input.row(p * k + n) = activate(f + c, negative_slope);
        }
      }
      // The activation does not decrease when its slope is >= 0, and the last shift is the same
      // for all of a point's edges, so max_n act(o_n + s) = act(max_n o_n + s): the last layer
      // is pooled straight after its product and shifted and activated once per point.
      const bool pool_last_product = layers > 0 && negative_slope >= 0;
      for (int64_t l = 0; l < layers; ++l) {
        const Eigen::Map<const RowMatrix<scalar_t>> weight(weights[l].data_ptr<scalar_t>(),
                                                           widths[l + 1], widths[l]);
        auto output = activations(next, widths[l + 1]);
        output.noalias() = activations(current, widths[l]) * weight.transpose();
        if (pool_last_product && l == layers - 1) {
          for (int64_t p = 0; p < count; ++p) {
            Eigen::Map<RowVector<scalar_t>> pooled(out_data + (first + p) * out_width, out_width);
            pooled = output.middleRows(p * k, k).colwise().maxCoeff() +
                     point_row(shift_rows[l], p, out_width);
            pooled = activate(pooled, negative_slope);
          }
          break;
        }
        for (int64_t p = 0; p < count; ++p) {
          auto edges = output.middleRows(p * k, k);
          edges.rowwise() += point_row(shift_rows[l], p, widths[l + 1]);
          edges = activate(edges, negative_slope);
        }
        current.swap(next);
      }
      if (pool_last_product) continue;
      const auto last = activations(current, out_width);
      for (int64_t p = 0; p < count; ++p) {
        Eigen::Map<RowVector<scalar_t>>(out_data + (first + p) * out_width, out_width) =
            last.middleRows(p * k, k).colwise().maxCoeff();
      }
    }
  });
}

// bfloat16 <-> float32 on the raw bits, written so that gcc vectorises the loops around them
// (c10::BFloat16's conversions branch per value). Rounding is to nearest even; NaN stays NaN.
inline float widen(uint16_t value) { return std::bit_cast<float>(static_cast<uint32_t>(value) << 16); }
inline float widen(float value) { return value; }

inline uint16_t narrow(float value) {
  const uint32_t bits = std::bit_cast<uint32_t>(value);
  const uint32_t rounded = bits + 0x7FFFu + ((bits >> 16) & 1u);
  return value != value ? uint16_t{0x7FC0} : static_cast<uint16_t>(rounded >> 16);
}

// A float32 value as stored in a buffer of storage_t: float32 itself, or bfloat16's bits.
template <typename storage_t>
storage_t stored(float value) {
  if constexpr (std::is_same_v<storage_t, float>) {
    return value;
  } else {
    return narrow(value);
  }
}

inline float leaky(float value, float negative_slope) {
  return std::max(value, 0.0f) + negative_slope * std::min(value, 0.0f);
}

// Points per block of the at::mm route: each product has thousands of rows, enough for oneDNN
// or the BLAS to run near its peak, while a block's two buffers stay in L2 (1.3 MB at k = 20,
// C = 64 in bfloat16, 0.65 MB in float32). Measured on the small preset's layers (2 threads, AVX-512 with AMX): 256
// points ran fastest in bfloat16; in float32 64 and 128 did, 5-15% faster than 16, 32 or 256.
template <typename storage_t>
constexpr int64_t kPointsPerProductBlock = std::is_same_v<storage_t, float> ? 64 : 256;

// The elementwise loops of the at::mm route are compiled twice, for the build's instruction set
// and for AVX-512 (x86-64-v4), and the loader picks one per CPU (gcc's function multi-versioning):
// a wheel for AVX2 CPUs gets 16 lanes and AVX-512's 32-to-16-bit packing where the CPU has them.
// gcc >= 12 only (clang takes no target_clones on templates; "arch=x86-64-v4" is gcc 12's).
#if defined(__x86_64__) && !defined(__clang__) && defined(__GNUC__) && __GNUC__ >= 12 && \
    !defined(__AVX512F__)
#define GRAPHFIT_AVX512_CLONES __attribute__((target_clones("default", "arch=x86-64-v4")))
#else
#define GRAPHFIT_AVX512_CLONES
#endif

// The points of a block: `count` consecutive points of the flattened (B * P) range from `first`,
// with k edges each, point p's edge n in row p * k + n of the block's buffers.
struct BlockSpan {
  int64_t first;
  int64_t count;
  int64_t points;
  int64_t k;

  int64_t batch_of(int64_t p) const { return (first + p) / points; }
  int64_t point_of(int64_t p) const { return (first + p) % points; }
};

// The first layer of a block: row p * k + n = act(per_neighbor[b, j] + per_center[b, i]) for
// point i = point_of(p) and its neighbour j = idx[b, i, n], in `width` channels.
template <typename storage_t>
GRAPHFIT_AVX512_CLONES void activate_first_layer(const PointRows<storage_t>& neighbor,
                                                 const PointRows<storage_t>& center,
                                                 const int64_t* idx, const BlockSpan& span,
                                                 int64_t width, float negative_slope,
                                                 storage_t* rows) {
  for (int64_t p = 0; p < span.count; ++p) {
    const int64_t b = span.batch_of(p);
    const storage_t* c = center.row(b, span.point_of(p));
    const int64_t* neighbors = idx + (span.first + p) * span.k;
    for (int64_t n = 0; n < span.k; ++n) {
      const storage_t* f = neighbor.row(b, neighbors[n]);
      storage_t* row = rows + (p * span.k + n) * width;
      for (int64_t ch = 0; ch < width; ++ch) {
        row[ch] = stored<storage_t>(leaky(widen(f[ch]) + widen(c[ch]), negative_slope));
      }
    }
  }
}

// A later layer of a block: rows = act(products + the shift of the row's point), `width`
// channels.
template <typename storage_t>
GRAPHFIT_AVX512_CLONES void shift_and_activate(const storage_t* products,
                                               const PointRows<storage_t>& shift,
                                               const BlockSpan& span, int64_t width,
                                               float negative_slope, storage_t* rows) {
  for (int64_t p = 0; p < span.count; ++p) {
    const storage_t* s = shift.row(span.batch_of(p), span.point_of(p));
    for (int64_t n = 0; n < span.k; ++n) {
      const int64_t offset = (p * span.k + n) * width;
      for (int64_t ch = 0; ch < width; ++ch) {
        rows[offset + ch] =
            stored<storage_t>(leaky(widen(products[offset + ch]) + widen(s[ch]), negative_slope));
      }
    }
  }
}

// Each point's maximum over its k rows into out's row p (`width` channels); with a shift (the
// last product pooled before it, see run_on_eigen) act(maximum + shift) instead.
template <typename storage_t>
GRAPHFIT_AVX512_CLONES void pool_block(const storage_t* rows, const PointRows<storage_t>* shift,
                                       const BlockSpan& span, int64_t width,
                                       float negative_slope, float* pooled, storage_t* out) {
  for (int64_t p = 0; p < span.count; ++p) {
    std::fill(pooled, pooled + width, -INFINITY);
    for (int64_t n = 0; n < span.k; ++n) {
      const storage_t* row = rows + (p * span.k + n) * width;
      for (int64_t ch = 0; ch < width; ++ch) pooled[ch] = std::max(pooled[ch], widen(row[ch]));
    }
    storage_t* target = out + p * width;
    if (shift == nullptr) {
      for (int64_t ch = 0; ch < width; ++ch) target[ch] = stored<storage_t>(pooled[ch]);
      continue;
    }
    const storage_t* s = shift->row(span.batch_of(p), span.point_of(p));
    for (int64_t ch = 0; ch < width; ++ch) {
      target[ch] = stored<storage_t>(leaky(pooled[ch] + widen(s[ch]), negative_slope));
    }
  }
}

// The at::mm route, for bfloat16 (storage_t = uint16_t, its bits) and float32 on AVX-512 CPUs
// under a build without AVX-512 (see use_product_route_for_float32): the products run in at::mm
// (oneDNN's AMX or AVX-512 BF16 kernels, the BLAS's AVX-512 ones, chosen at run time) on
// (block points * k, C) buffers of storage_t; the gathers, sums, activations and maxima run in
// float32 in the vectorised loops above, each layer's activations stored as storage_t.
template <typename storage_t>
void run_on_products(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                     const at::Tensor& idx, const std::vector<at::Tensor>& weights,
                     const std::vector<at::Tensor>& shifts, float negative_slope, at::Tensor& out) {
  constexpr int64_t kBlock = kPointsPerProductBlock<storage_t>;
  const int64_t batch = idx.size(0);
  const int64_t points = idx.size(1);
  const int64_t k = idx.size(2);
  const int64_t layers = static_cast<int64_t>(weights.size());
  std::vector<int64_t> widths = {per_neighbor.size(2)};
  std::vector<at::Tensor> transposed;  // (C_l, C_{l+1}) views: the right factors of the products
  for (const at::Tensor& weight : weights) {
    widths.push_back(weight.size(0));
    transposed.push_back(weight.t());
  }
  const int64_t widest = *std::max_element(widths.begin(), widths.end());
  const auto rows_of = [](const at::Tensor& tensor) {
    return PointRows<storage_t>{reinterpret_cast<const storage_t*>(tensor.data_ptr()),
                                tensor.stride(0), tensor.stride(1)};
  };
  const PointRows<storage_t> neighbor = rows_of(per_neighbor);
  const PointRows<storage_t> center = rows_of(per_center);
  std::vector<PointRows<storage_t>> shift_rows;
  for (const at::Tensor& shift : shifts) shift_rows.push_back(rows_of(shift));
  const int64_t* idx_data = idx.data_ptr<int64_t>();
  storage_t* out_data = reinterpret_cast<storage_t*>(out.data_ptr());
  const int64_t out_width = widths.back();
  const bool pool_last_product = layers > 0 && negative_slope >= 0;

  // Over whole blocks, so that each product's rows, and so its rounding, do not depend on the
  // thread count.
  const int64_t total = batch * points;
  const int64_t blocks = (total + kBlock - 1) / kBlock;
  at::parallel_for(0, blocks, 1, [&](int64_t begin_block, int64_t end_block) {
    const at::Tensor input_buffer = at::empty({kBlock * k * widest}, per_neighbor.options());
    const at::Tensor product_buffer = at::empty_like(input_buffer);
    std::vector<float> pooled(widest);
    for (int64_t first = begin_block * kBlock; first < std::min(end_block * kBlock, total);
         first += kBlock) {
      const BlockSpan span{first, std::min(kBlock, total - first), points, k};
      const int64_t rows = span.count * k;
      // A (rows, width) contiguous view of a buffer, and its elements.
      const auto block = [rows](const at::Tensor& buffer, int64_t width) {
        return buffer.narrow(0, 0, rows * width).view({rows, width});
      };
      const auto data = [](const at::Tensor& tensor) {
        return reinterpret_cast<storage_t*>(tensor.data_ptr());
      };
      storage_t* target = out_data + first * out_width;
      at::Tensor input = block(input_buffer, widths[0]);
      activate_first_layer(neighbor, center, idx_data, span, widths[0], negative_slope,
                           data(input));
      for (int64_t l = 0; l < layers; ++l) {
        at::Tensor product = block(product_buffer, widths[l + 1]);
        at::mm_out(product, input, transposed[l]);
        if (pool_last_product && l == layers - 1) {
          pool_block(data(product), &shift_rows[l], span, out_width, negative_slope,
                     pooled.data(), target);
          break;
        }
        input = block(input_buffer, widths[l + 1]);
        shift_and_activate(data(product), shift_rows[l], span, widths[l + 1], negative_slope,
                           data(input));
      }
      if (!pool_last_product) {
        pool_block<storage_t>(data(input), nullptr, span, out_width, negative_slope,
                              pooled.data(), target);
      }
    }
  });
}

// float32 runs on at::mm where the CPU has AVX-512F and the build does not: Eigen's products are
// compiled for the build's instruction set (x86-64-v3, AVX2, by default), the BLAS picks AVX-512
// at run time. (An x86-64 build on an AVX2 CPU stays on Eigen: not measured.) Measured on the small
// preset's layers (B = 256, C = 64, 2 threads, AVX-512 with AMX): 29-30 ms a call against 41-43
// on Eigen (an Intel Xeon; AMD's AVX-512 CPUs not measured). On AVX2 CPUs Eigen's blocks of 16
// points stay (tuned there).
bool use_product_route_for_float32() {
#if defined(__x86_64__) && !defined(__AVX512F__)
  static const bool wider = __builtin_cpu_supports("avx512f");
  return wider;
#else
  return false;
#endif
}

void check_inputs(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                  const at::Tensor& idx, at::TensorList weights, at::TensorList shifts,
                  double negative_slope) {
  using detail::kAnySize;
  TORCH_CHECK(per_neighbor.scalar_type() == at::kFloat || per_neighbor.scalar_type() == at::kDouble ||
                  per_neighbor.scalar_type() == at::kBFloat16,
              "graphfit::", kOp, ": expected per_neighbor of dtype float32, float64 or bfloat16, got ",
              per_neighbor.scalar_type());
  detail::check_shape(per_neighbor, kOp, "per_neighbor", {kAnySize, kAnySize, kAnySize},
                      "(B, P, C)");
  const int64_t batch = per_neighbor.size(0);
  const int64_t points = per_neighbor.size(1);
  const int64_t channels = per_neighbor.size(2);
  TORCH_CHECK(channels >= 1, "graphfit::", kOp, ": expected per_neighbor with C >= 1 channels, got ",
              per_neighbor.sizes());
  detail::check_same_dtype(per_center, per_neighbor, kOp, "per_center", "per_neighbor");
  detail::check_shape(per_center, kOp, "per_center", {batch, points, channels},
                      "(B, P, C) of per_neighbor");
  detail::check_dtype(idx, at::kLong, kOp, "idx");
  detail::check_shape(idx, kOp, "idx", {batch, points, kAnySize}, "(B, P, k)");
  TORCH_CHECK(idx.size(2) >= 1, "graphfit::", kOp, ": expected idx with k >= 1 neighbours, got ",
              idx.sizes());
  detail::check_index_range(idx, points, kOp, "idx");
  TORCH_CHECK(weights.size() == shifts.size(), "graphfit::", kOp,
              ": expected as many shifts as weights (", weights.size(), "), got ", shifts.size());
  int64_t width = channels;
  for (size_t l = 0; l < weights.size(); ++l) {
    const std::string weight_name = "weights[" + std::to_string(l) + "]";
    const std::string shift_name = "shifts[" + std::to_string(l) + "]";
    detail::check_same_dtype(weights[l], per_neighbor, kOp, weight_name.c_str(), "per_neighbor");
    const std::string weight_shape = "(C_out, " + std::to_string(width) + ")";
    detail::check_shape(weights[l], kOp, weight_name.c_str(), {kAnySize, width},
                        weight_shape.c_str());
    TORCH_CHECK(weights[l].size(0) >= 1, "graphfit::", kOp, ": expected ", weight_name,
                " with C_out >= 1, got ", weights[l].sizes());
    width = weights[l].size(0);
    detail::check_same_dtype(shifts[l], per_neighbor, kOp, shift_name.c_str(), "per_neighbor");
    const std::string shift_shape = "(" + std::to_string(batch) + ", " + std::to_string(points) +
                                    ", " + std::to_string(width) + ")";
    detail::check_shape(shifts[l], kOp, shift_name.c_str(), {batch, points, width},
                        shift_shape.c_str());
  }
  TORCH_CHECK(std::isfinite(negative_slope), "graphfit::", kOp,
              ": expected a finite negative_slope, got ", negative_slope);
}

}  // namespace

at::Tensor edge_mlp_max_cpu(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                            const at::Tensor& idx, at::TensorList weights, at::TensorList shifts,
                            double negative_slope) {
  check_inputs(per_neighbor, per_center, idx, weights, shifts, negative_slope);
  const int64_t out_width = weights.empty() ? per_neighbor.size(2) : weights.back().size(0);
  at::Tensor out = per_neighbor.new_empty({idx.size(0), idx.size(1), out_width});
  if (out.numel() == 0) return out;
  const at::Tensor neighbor = with_contiguous_channels(per_neighbor);
  const at::Tensor center = with_contiguous_channels(per_center);
  const at::Tensor neighbors = idx.contiguous();
  std::vector<at::Tensor> weight_list;
  std::vector<at::Tensor> shift_list;
  for (size_t l = 0; l < weights.size(); ++l) {
    weight_list.push_back(weights[l].contiguous());
    shift_list.push_back(with_contiguous_channels(shifts[l]));
  }
  if (per_neighbor.scalar_type() == at::kBFloat16) {
    run_on_products<uint16_t>(neighbor, center, neighbors, weight_list, shift_list,
                              static_cast<float>(negative_slope), out);
    return out;
  }
  if (per_neighbor.scalar_type() == at::kFloat && use_product_route_for_float32()) {
    run_on_products<float>(neighbor, center, neighbors, weight_list, shift_list,
                           static_cast<float>(negative_slope), out);
    return out;
  }
  AT_DISPATCH_FLOATING_TYPES(per_neighbor.scalar_type(), kOp, [&] {
    run_on_eigen<scalar_t>(neighbor, center, neighbors, weight_list, shift_list,
                           static_cast<scalar_t>(negative_slope), out);
  });
  return out;
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("edge_mlp_max", &edge_mlp_max_cpu); }

}  // namespace graphfit
