// nanoflann kd-tree over a point cloud and its parallel queries, KDTree::knn and
// KDTree::extract_patches.
#include "kdtree.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <nanoflann.hpp>
#include <numeric>
#include <variant>
#include <vector>

#include "checks.h"
#include "patch_frame.h"

namespace graphfit {
namespace {

constexpr const char* kKnnOp = "knn";
constexpr const char* kPatchesOp = "extract_patches";
// Points per kd-tree leaf. Patches are large (k in the hundreds), so bigger leaves than nanoflann's
// default of 10 cut the traversal overhead; 32 measured fastest for k = 256 on 1M points.
constexpr size_t kLeafMaxSize = 32;
// Queries per task of at::parallel_for; one query with k = 256 takes tens of microseconds.
constexpr int64_t kQueriesPerTask = 64;
// Bits per axis of the Morton code used to order the queries (3 x 21 = 63 bits).
constexpr int kMortonBitsPerAxis = 21;
// The tree stores 32-bit point indices.
constexpr int64_t kMaxPoints = std::numeric_limits<uint32_t>::max();

using PointIndex = uint32_t;

// nanoflann dataset adaptor over a contiguous (N, 3) buffer; no copy.
template <typename scalar_t>
struct CloudAdaptor {
  const scalar_t* xyz;
  size_t count;
  size_t kdtree_get_point_count() const { return count; }
  scalar_t kdtree_get_pt(size_t i, size_t dim) const { return xyz[3 * i + dim]; }
  template <class BoundingBox>
  bool kdtree_get_bbox(BoundingBox&) const {
    return false;
  }
};

template <typename scalar_t>
using TreeOf = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<scalar_t, CloudAdaptor<scalar_t>, scalar_t, PointIndex>,
    CloudAdaptor<scalar_t>, 3, PointIndex>;

// k-nearest result set for nanoflann that keeps the candidates in a binary max-heap keyed by
// (squared distance, index): an insertion costs O(log k) instead of the O(k) shift of
// nanoflann::KNNResultSet, which dominates for patches of hundreds of points. Ties in distance are
// ordered by index, so results are deterministic.
template <typename scalar_t>
class NearestNeighbors {
 public:
  using Entry = std::pair<scalar_t, PointIndex>;
  NearestNeighbors(Entry* storage, size_t capacity) : heap_(storage), capacity_(capacity) {}

  bool full() const { return count_ == capacity_; }
  // nanoflann offers a point only if its distance is below this bound, so a full set answers just
  // above its worst distance: points tied with the worst are offered too, and addPoint keeps the
  // lowest indices among equal distances. The kept set then depends on (distance, index) alone,
  // not on the order the tree visits the points.
  scalar_t worstDist() const {
    return full() ? std::nextafter(heap_[0].first, std::numeric_limits<scalar_t>::infinity())
                  : std::numeric_limits<scalar_t>::max();
  }
  bool addPoint(scalar_t squared_distance, PointIndex index) {
    const Entry entry{squared_distance, index};
    if (count_ < capacity_) {
      heap_[count_++] = entry;
      std::push_heap(heap_, heap_ + count_);
    } else if (entry < heap_[0]) {
      std::pop_heap(heap_, heap_ + count_);
      heap_[count_ - 1] = entry;
      std::push_heap(heap_, heap_ + count_);
    }
    return true;  // never stop the search early
  }
  // Sorts the kept neighbours by increasing (distance, index).
  void sort() { std::sort_heap(heap_, heap_ + count_); }

 private:
  Entry* heap_;
  size_t capacity_;
  size_t count_ = 0;
};

uint64_t spread_bits(uint64_t value) {
  // Inserts two zero bits between consecutive bits of a 21-bit value.
  value &= 0x1fffff;
  value = (value | value << 32) & 0x1f00000000ffffULL;
  value = (value | value << 16) & 0x1f0000ff0000ffULL;
  value = (value | value << 8) & 0x100f00f00f00f00fULL;
  value = (value | value << 4) & 0x10c30c30c30c30c3ULL;
  value = (value | value << 2) & 0x1249249249249249ULL;
  return value;
}

// Order in which to answer the queries: along a Morton (Z-order) curve of the centres, so that
// consecutive queries visit the same tree nodes and cache lines.
template <typename scalar_t>
std::vector<int64_t> morton_order(const scalar_t* cloud, const int64_t* centers, int64_t count) {
  double low[3] = {std::numeric_limits<double>::max(), std::numeric_limits<double>::max(),
                   std::numeric_limits<double>::max()};
  double high[3] = {std::numeric_limits<double>::lowest(), std::numeric_limits<double>::lowest(),
                    std::numeric_limits<double>::lowest()};
  for (int64_t q = 0; q < count; ++q) {
    for (int d = 0; d < 3; ++d) {
      low[d] = std::min<double>(low[d], cloud[3 * centers[q] + d]);
      high[d] = std::max<double>(high[d], cloud[3 * centers[q] + d]);
    }
  }
  const double cells = static_cast<double>((1 << kMortonBitsPerAxis) - 1);
  std::vector<uint64_t> codes(count);
  for (int64_t q = 0; q < count; ++q) {
    uint64_t code = 0;
    for (int d = 0; d < 3; ++d) {
      const double extent = high[d] - low[d];
      const double unit = extent > 0.0 ? (cloud[3 * centers[q] + d] - low[d]) / extent : 0.0;
      code |= spread_bits(static_cast<uint64_t>(unit * cells)) << d;
    }
    codes[q] = code;
  }
  std::vector<int64_t> order(count);
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(), [&](int64_t a, int64_t b) {
    return codes[a] != codes[b] ? codes[a] < codes[b] : a < b;
  });
  return order;
}

// Moves the centre to the front of the sorted neighbours; if it was not among them (more than k
// points coincide with it), it replaces the farthest.
void put_center_first(std::vector<PointIndex>& neighbors, PointIndex center) {
  auto found = std::find(neighbors.begin(), neighbors.end(), center);
  if (found == neighbors.end()) found = neighbors.end() - 1;
  *found = center;
  std::rotate(neighbors.begin(), found, found + 1);
}

template <typename scalar_t>
struct TypedIndex {
  CloudAdaptor<scalar_t> cloud;
  TreeOf<scalar_t> tree;
  TypedIndex(const scalar_t* xyz, size_t count)
      : cloud{xyz, count},
        tree(3, cloud, nanoflann::KDTreeSingleIndexAdaptorParams(kLeafMaxSize)) {}

  // Runs the kNN query of every centre in parallel and hands each one's neighbours (the centre
  // first) and squared distances to write(q, neighbors, squared_distances), from the thread that
  // answered it. Queries go in Morton order; each writes only its own output rows, so results do
  // not depend on the thread count.
  template <typename Write>
  void query(const char* op, const int64_t* centers, int64_t query_count, int64_t k,
             const Write& write) const {
    const std::vector<int64_t> order = morton_order(cloud.xyz, centers, query_count);
    at::parallel_for(0, query_count, kQueriesPerTask, [&](int64_t begin, int64_t end) {
      std::vector<typename NearestNeighbors<scalar_t>::Entry> heap(k);
      std::vector<PointIndex> neighbors(k);
      std::vector<scalar_t> squared_distances(k);
      const nanoflann::SearchParams exact_search;
      for (int64_t position = begin; position < end; ++position) {
        const int64_t q = order[position];
        const PointIndex center = static_cast<PointIndex>(centers[q]);
        NearestNeighbors<scalar_t> result(heap.data(), k);
        tree.findNeighbors(result, cloud.xyz + 3 * static_cast<int64_t>(center), exact_search);
        // Fewer than k candidates are kept only when squared distances overflow the dtype.
        TORCH_CHECK(result.full(), "graphfit::", op, ": expected point coordinates whose squared ",
                    "distances are finite in ", sizeof(scalar_t) == 4 ? "float32" : "float64",
                    ", got a cloud whose distances overflow (centre index ", center, ")");
        result.sort();
        for (int64_t j = 0; j < k; ++j) {
          neighbors[j] = heap[j].second;
          squared_distances[j] = heap[j].first;
        }
        // The centre moves among points at distance 0 only, so the distances stay as sorted.
        put_center_first(neighbors, center);
        write(q, neighbors.data(), squared_distances.data());
      }
    });
  }

  void knn(const int64_t* centers, int64_t query_count, int64_t k, int64_t* idx_out,
           scalar_t* sqdist_out) const {
    query(kKnnOp, centers, query_count, k,
          [&](int64_t q, const PointIndex* neighbors, const scalar_t* squared_distances) {
            std::copy(neighbors, neighbors + k, idx_out + k * q);
            std::copy(squared_distances, squared_distances + k, sqdist_out + k * q);
          });
  }

  void extract(const int64_t* centers, int64_t query_count, int64_t k, int64_t* idx_out,
               scalar_t* patch_out, scalar_t* rotation_out, scalar_t* scale_out) const {
    query(kPatchesOp, centers, query_count, k,
          [&](int64_t q, const PointIndex* neighbors, const scalar_t*) {
            std::copy(neighbors, neighbors + k, idx_out + k * q);
            detail::write_patch_frame(cloud.xyz, neighbors, k, patch_out + 3 * k * q,
                                      rotation_out + 9 * q, scale_out + q);
          });
  }
};

using AnyIndex = std::variant<TypedIndex<float>, TypedIndex<double>>;

// Calls visit(index, scalar_t{}) with the tree of the points' dtype.
template <typename Visit>
void visit_typed(const AnyIndex& typed, const Visit& visit) {
  std::visit(
      [&](const auto& index) {
        using scalar_t = std::remove_cv_t<std::remove_reference_t<decltype(*index.cloud.xyz)>>;
        visit(index, scalar_t{});
      },
      typed);
}

}  // namespace

struct KDTree::Index {
  AnyIndex typed;
  template <typename scalar_t>
  Index(const scalar_t* xyz, size_t count)
      : typed(std::in_place_type<TypedIndex<scalar_t>>, xyz, count) {}
};

KDTree::KDTree(const at::Tensor& points) {
  TORCH_CHECK(points.device().is_cpu(), "graphfit::KDTree: expected points on the CPU, got device ",
              points.device());
  detail::check_shape(points, "KDTree", "points", {detail::kAnySize, 3}, "(N, 3)");
  detail::check_floating(points, "KDTree", "points");
  TORCH_CHECK(points.size(0) <= kMaxPoints, "graphfit::KDTree: expected at most ", kMaxPoints,
              " points, got ", points.size(0));
  detail::check_finite(points, "KDTree", "points");
  points_ = points.contiguous();
  AT_DISPATCH_FLOATING_TYPES(points_.scalar_type(), "KDTree", [&] {
    index_ = std::make_shared<const Index>(points_.data_ptr<scalar_t>(),
                                           static_cast<size_t>(points_.size(0)));
  });
}

KDTree::~KDTree() = default;

at::Tensor KDTree::checked_centers(const at::Tensor& center_idx, int64_t k, const char* op) const {
  TORCH_CHECK(center_idx.device().is_cpu(), "graphfit::", op,
              ": expected center_idx on the CPU, got device ", center_idx.device());
  detail::check_shape(center_idx, op, "center_idx", {detail::kAnySize}, "(Q,)");
  detail::check_dtype(center_idx, at::kLong, op, "center_idx");
  const int64_t point_count = size();
  TORCH_CHECK(k >= 1 && k <= point_count, "graphfit::", op, ": expected k in [1, ", point_count,
              "] (the number of points), got k=", k);
  detail::check_index_range(center_idx, point_count, op, "center_idx");
  return center_idx.contiguous();
}

KnnTensors KDTree::knn(const at::Tensor& center_idx, int64_t k) const {
  const at::Tensor centers = checked_centers(center_idx, k, kKnnOp);
  const int64_t query_count = centers.size(0);
  at::Tensor idx = at::empty({query_count, k}, centers.options());
  at::Tensor sqdist = at::empty({query_count, k}, points_.options());
  visit_typed(index_->typed, [&](const auto& typed, auto zero) {
    using scalar_t = decltype(zero);
    typed.knn(centers.data_ptr<int64_t>(), query_count, k, idx.data_ptr<int64_t>(),
              sqdist.data_ptr<scalar_t>());
  });
  return {idx, sqdist};
}

PatchTensors KDTree::extract_patches(const at::Tensor& center_idx, int64_t k) const {
  const at::Tensor centers = checked_centers(center_idx, k, kPatchesOp);
  const int64_t query_count = centers.size(0);
  at::Tensor idx = at::empty({query_count, k}, centers.options());
  at::Tensor patches = at::empty({query_count, k, 3}, points_.options());
  at::Tensor rotation = at::empty({query_count, 3, 3}, points_.options());
  at::Tensor scale = at::empty({query_count}, points_.options());
  visit_typed(index_->typed, [&](const auto& typed, auto zero) {
    using scalar_t = decltype(zero);
    typed.extract(centers.data_ptr<int64_t>(), query_count, k, idx.data_ptr<int64_t>(),
                  patches.data_ptr<scalar_t>(), rotation.data_ptr<scalar_t>(),
                  scale.data_ptr<scalar_t>());
  });
  return {idx, patches, rotation, scale};
}

}  // namespace graphfit
