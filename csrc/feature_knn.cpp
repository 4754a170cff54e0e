// CPU kernel of graphfit::feature_knn. See feature_knn.h for the contract.
#include "feature_knn.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "checks.h"

namespace graphfit {
namespace {

constexpr const char* kOp = "feature_knn";
// Rows (points) per task of the neighbour search: a few microseconds of work.
constexpr int64_t kRowsPerTask = 64;

template <typename scalar_t>
constexpr scalar_t kInfinity = std::numeric_limits<scalar_t>::infinity();

// The `capacity` nearest candidates of one point, in order of (key, index): a strict total order,
// so the kept set and its order are unique. key = |f_j|^2 - 2 <f_i, f_j> ranks j like
// |f_j - f_i|^2. Candidates must be offered in increasing index order, which settles ties.
//
// An insertion into sorted arrays, behind one comparison with the last kept key: offered in an
// order unrelated to their keys, most candidates are rejected by it (about
// capacity * ln(count / capacity) are kept among count).
template <typename scalar_t>
class NearestCandidates {
 public:
  // capacity >= 1.
  explicit NearestCandidates(int64_t capacity) : keys_(capacity), indices_(capacity) {}

  void clear() { size_ = 0; }

  // `key` must not be NaN.
  void offer(scalar_t key, int64_t index) {
    const int64_t capacity = static_cast<int64_t>(keys_.size());
    if (size_ == capacity && !(key < keys_[capacity - 1])) return;
    int64_t position = size_ < capacity ? size_++ : capacity - 1;
    // Strictly below: a kept equal key has a smaller index and stays first.
    for (; position > 0 && key < keys_[position - 1]; --position) {
      keys_[position] = keys_[position - 1];
      indices_[position] = indices_[position - 1];
    }
    keys_[position] = key;
    indices_[position] = index;
  }

  // The kept indices, nearest first; complete after at least `capacity` offers.
  const std::vector<int64_t>& indices() const { return indices_; }

 private:
  std::vector<scalar_t> keys_;
  std::vector<int64_t> indices_;
  int64_t size_ = 0;
};

// Lanes of key_bound. Fewer lanes keep deeper rankings and so give a tighter bound, more lanes
// vectorise better: for k = 20 of 128, 4 lanes ran fastest of 1, 2, 4, 8 and 16 (and made the
// search 1.6x faster than offering every candidate).
constexpr int64_t kLanes = 4;
// The deepest per-lane ranking key_bound keeps; beyond it (k > 65) it bounds nothing. At the
// paper preset's k = 40 of 500 the bound made the search 1.2x faster.
constexpr int64_t kMaxDepth = 16;

// An upper bound on the `rank`-th smallest of keys[0, count), count a multiple of kLanes (padded
// with +inf), keys free of NaN. Each lane (the keys j = l mod kLanes) keeps its `depth` smallest by
// branch-free min/max steps, depth = ceil(rank / kLanes); at least depth * kLanes >= rank keys are
// <= the largest of the lanes' depth-th smallest. Only the candidates under this bound need
// ranking: about twice the rank, instead of all of them. +inf when depth > kMaxDepth.
template <typename scalar_t>
scalar_t key_bound(const scalar_t* keys, int64_t count, int64_t rank) {
  const int64_t depth = (rank + kLanes - 1) / kLanes;
  if (rank == 0 || depth > kMaxDepth) return kInfinity<scalar_t>;
  scalar_t smallest[kMaxDepth][kLanes];
  std::fill(&smallest[0][0], &smallest[0][0] + kMaxDepth * kLanes, kInfinity<scalar_t>);
  for (int64_t start = 0; start < count; start += kLanes) {
    scalar_t carried[kLanes];  // what each lane still has to place
    std::copy(keys + start, keys + start + kLanes, carried);
    for (int64_t level = 0; level < depth; ++level) {
      for (int64_t lane = 0; lane < kLanes; ++lane) {
        const scalar_t low = std::min(smallest[level][lane], carried[lane]);
        carried[lane] = std::max(smallest[level][lane], carried[lane]);
        smallest[level][lane] = low;
      }
    }
  }
  return *std::max_element(smallest[depth - 1], smallest[depth - 1] + kLanes);
}

// Up to this many candidates (those under key_bound, about twice the rank), a row's nearest are
// ranked by counting: a candidate's place in the order (key, index) is the number of candidates
// with a smaller key plus those with an equal key and a lower index, branch-free comparisons that
// vectorise, where NearestCandidates' insertions mispredict a branch per shifted key. Beyond it
// (k > 65, where the bound bounds nothing, or heavy ties) the quadratic count would lose.
// Measured at 1 thread (AVX-512 CPU, AVX2 build): k = 20 of 128 points, B = 256, C = 32, 42-43 ->
// 31-35 ms a call; the paper preset's k = 40 of 500, B = 32, C = 64, 85-88 -> 74-75 ms.
constexpr int64_t kMaxRankedCandidates = 128;

// Writes the `count` nearest of `candidates` (keys and point indices, in increasing index order,
// at least `count` of them) into out, nearest first, ties by index.
template <typename scalar_t>
void rank_candidates(const scalar_t* keys, const int64_t* indices, int64_t candidates,
                     int64_t count, NearestCandidates<scalar_t>& nearest, int64_t* out) {
  if (candidates > kMaxRankedCandidates) {
    nearest.clear();
    for (int64_t c = 0; c < candidates; ++c) nearest.offer(keys[c], indices[c]);
    std::copy(nearest.indices().begin(), nearest.indices().end(), out);
    return;
  }
  for (int64_t c = 0; c < candidates; ++c) {
    const scalar_t key = keys[c];
    int32_t rank = 0;
    for (int64_t m = 0; m < candidates; ++m) {
      rank += static_cast<int32_t>((keys[m] < key) | ((keys[m] == key) & (m < c)));
    }
    if (rank < count) out[rank] = indices[c];
  }
}

template <typename scalar_t>
void find_neighbors(const at::Tensor& features, int64_t k, at::Tensor& idx) {
  const int64_t batch = features.size(0);
  const int64_t points = features.size(2);
  // (B, P, P) inner products and (B, P) squared norms: the matrix product runs on the BLAS at full
  // speed, outside the parallel region below.
  const at::Tensor gram = at::bmm(features.transpose(1, 2), features).contiguous();
  const at::Tensor squared_norms = features.square().sum(1).contiguous();
  const scalar_t* gram_data = gram.data_ptr<scalar_t>();
  const scalar_t* norm_data = squared_norms.data_ptr<scalar_t>();
  int64_t* idx_data = idx.data_ptr<int64_t>();

  at::parallel_for(0, batch * points, kRowsPerTask, [&](int64_t begin, int64_t end) {
    NearestCandidates<scalar_t> nearest(k - 1);  // the point itself comes first, not kept here
    std::vector<scalar_t> keys((points + kLanes - 1) / kLanes * kLanes, kInfinity<scalar_t>);
    std::vector<scalar_t> candidate_keys(points);
    std::vector<int64_t> candidate_indices(points);
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / points;
      const int64_t i = row % points;
      int64_t* out = idx_data + row * k;
      out[0] = i;
      const scalar_t* g = gram_data + row * points;
      const scalar_t* norms = norm_data + b * points;
      for (int64_t j = 0; j < points; ++j) {
        // Finite features can still overflow the key; a NaN would break the order: it ranks
        // last.
        const scalar_t key = norms[j] - 2 * g[j];
        keys[j] = std::isnan(key) ? kInfinity<scalar_t> : key;
      }
      keys[i] = kInfinity<scalar_t>;  // i is not its own candidate (it goes first)
      const scalar_t bound = key_bound(keys.data(), static_cast<int64_t>(keys.size()), k - 1);
      int64_t candidates = 0;  // the keys under the bound, compacted without a branch
      for (int64_t j = 0; j < points; ++j) {
        candidate_keys[candidates] = keys[j];
        candidate_indices[candidates] = j;
        candidates += (keys[j] <= bound) & (j != i);
      }
      rank_candidates(candidate_keys.data(), candidate_indices.data(), candidates, k - 1, nearest,
                      out + 1);
    }
  });
}

}  // namespace

at::Tensor feature_knn_cpu(const at::Tensor& features, int64_t k) {
  TORCH_INTERNAL_ASSERT(features.device().is_cpu());
  detail::check_shape(features, kOp, "features",
                      {detail::kAnySize, detail::kAnySize, detail::kAnySize}, "(B, C, P)");
  detail::check_floating(features, kOp, "features");
  const int64_t points = features.size(2);
  TORCH_CHECK(k >= 1 && k <= points, "graphfit::", kOp, ": expected k in [1, ", points,
              "] (the number of points P), got k=", k);
  detail::check_finite(features, kOp, "features");
  // Any strides: the search reads the features only through a matrix product and a reduction,
  // so channels-last callers ((B, P, C) memory seen as (B, C, P)) pay no copy.
  at::Tensor idx = at::empty({features.size(0), points, k}, features.options().dtype(at::kLong));
  if (idx.numel() == 0) return idx;
  if (k == 1) {  // each point alone
    return idx.copy_(at::arange(points, idx.options()).view({1, points, 1}).expand_as(idx));
  }
  AT_DISPATCH_FLOATING_TYPES(features.scalar_type(), "feature_knn_cpu",
                             [&] { find_neighbors<scalar_t>(features, k, idx); });
  return idx;
}

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("feature_knn", &feature_knn_cpu); }

}  // namespace graphfit
