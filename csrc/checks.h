// Input validation shared by every operator. Each helper raises a c10::Error whose message has the
// form "graphfit::<op>: expected <what>, got <value received>", so a user sees which argument of
// which op was wrong and what it actually was.
#pragma once

#include <ATen/ATen.h>

#include <cmath>
#include <initializer_list>
#include <string>

namespace graphfit::detail {

// Marks a dimension of `check_shape` that may have any size.
constexpr int64_t kAnySize = -1;

// Checks that `tensor` has exactly the given sizes (kAnySize matches any size). `shape_text` is the
// human-readable form used in the message, for example "(B, N, 3)".
inline void check_shape(const at::Tensor& tensor, const char* op, const char* name,
                        std::initializer_list<int64_t> sizes, const char* shape_text) {
  bool matches = tensor.dim() == static_cast<int64_t>(sizes.size());
  int64_t dim = 0;
  for (int64_t expected : sizes) {
    if (!matches) break;
    matches = expected == kAnySize || tensor.size(dim) == expected;
    ++dim;
  }
  TORCH_CHECK(matches, "graphfit::", op, ": expected ", name, " of shape ", shape_text, ", got ",
              tensor.sizes());
}

inline void check_floating(const at::Tensor& tensor, const char* op, const char* name) {
  TORCH_CHECK(tensor.scalar_type() == at::kFloat || tensor.scalar_type() == at::kDouble,
              "graphfit::", op, ": expected ", name, " of dtype float32 or float64, got ",
              tensor.scalar_type());
}

inline void check_dtype(const at::Tensor& tensor, at::ScalarType dtype, const char* op,
                        const char* name) {
  TORCH_CHECK(tensor.scalar_type() == dtype, "graphfit::", op, ": expected ", name, " of dtype ",
              dtype, ", got ", tensor.scalar_type());
}

inline void check_same_dtype(const at::Tensor& tensor, const at::Tensor& reference, const char* op,
                             const char* name, const char* reference_name) {
  TORCH_CHECK(tensor.scalar_type() == reference.scalar_type(), "graphfit::", op, ": expected ",
              name, " of the same dtype as ", reference_name, " (", reference.scalar_type(),
              "), got ", tensor.scalar_type());
}

// Checks that every value of the integer `tensor` lies in [0, size): indices into `size` points,
// or orders 0..n with size n + 1. The message names the range of the values received.
inline void check_index_range(const at::Tensor& tensor, int64_t size, const char* op,
                              const char* name) {
  if (tensor.numel() == 0) return;
  const auto [lowest, highest] = at::aminmax(tensor);
  const int64_t low = lowest.item<int64_t>();
  const int64_t high = highest.item<int64_t>();
  TORCH_CHECK(low >= 0 && high < size, "graphfit::", op, ": expected ", name, " in [0, ", size,
              "), got values in [", low, ", ", high, "]");
}

// Raises if `tensor` holds a NaN or an infinity, naming the first offending entry. The common case
// costs one reduction pass (min and max propagate NaN and expose infinities); only a failing check
// searches for the entry.
inline void check_finite(const at::Tensor& tensor, const char* op, const char* name) {
  if (tensor.numel() == 0) return;
  const auto [lowest, highest] = at::aminmax(tensor);
  if (std::isfinite(lowest.item<double>()) && std::isfinite(highest.item<double>())) return;
  const at::Tensor bad = at::logical_not(at::isfinite(tensor)).reshape(-1);
  int64_t remainder = at::nonzero(bad)[0][0].item<int64_t>();
  const double value = tensor.reshape(-1)[remainder].item<double>();
  std::string position;
  for (int64_t d = tensor.dim() - 1; d >= 0; --d) {
    position = std::to_string(remainder % tensor.size(d)) + (position.empty() ? "" : ", ") + position;
    remainder /= tensor.size(d);
  }
  TORCH_CHECK(false, "graphfit::", op, ": expected finite ", name, ", got ", value, " at [",
              position, "]");
}

}  // namespace graphfit::detail
