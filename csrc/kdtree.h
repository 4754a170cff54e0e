// graphfit::KDTree: a nanoflann kd-tree over one point cloud, built once and queried for neighbours
// or patches many times. Registered as the TorchScript class torch.classes.graphfit.KDTree; the ops
// graphfit::knn and graphfit::extract_patches build one per call.
#pragma once

#include <ATen/ATen.h>
#include <torch/custom_class.h>

#include <memory>
#include <tuple>

namespace graphfit {

using KnnTensors = std::tuple<at::Tensor, at::Tensor>;
using PatchTensors = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

class KDTree : public torch::CustomClassHolder {
 public:
  // points: (N, 3) float32/float64, finite. The tree indexes the tensor's buffer without copying
  // (a non-contiguous tensor is made contiguous once) and keeps it alive.
  explicit KDTree(const at::Tensor& points);
  ~KDTree() override;

  // The k nearest neighbours of every centre, without patches or frames.
  //
  // Args:
  //   center_idx: (Q,) int64, indices into the points, each in [0, N).
  //   k:          neighbours per centre, 1 <= k <= N; the centre counts as one of them.
  //
  // Returns (idx, sqdist):
  //   idx:    (Q, k) int64, the idx of extract_patches (the same selection and order: by
  //           increasing squared distance, ties by increasing index, the centre first; among
  //           points tied at the k-th distance the lowest indices are kept).
  //   sqdist: (Q, k) dtype of points, the squared Euclidean distances from the centre to idx, as
  //           the tree computes them (in the dtype of points), non-decreasing along each row.
  // Queries run in parallel in space-filling-curve order; results do not depend on the thread count.
  KnnTensors knn(const at::Tensor& center_idx, int64_t k) const;

  // Extracts the k-nearest-neighbour patch of every centre.
  //
  // Args:
  //   center_idx: (Q,) int64, indices into the points, each in [0, N).
  //   k:          neighbours per patch, 1 <= k <= N; the centre counts as one of them.
  //
  // Returns (idx, patches, rotation, scale):
  //   idx:      (Q, k) int64 neighbour indices sorted by increasing distance, ties by increasing
  //             index, with the centre itself first (also when duplicates of it exist). Of
  //             several points tied at the k-th distance, the lowest indices are kept.
  //   patches:  (Q, k, 3) dtype of points: the neighbours in the patch frame,
  //                 patches[q, j] = rotation[q]^T (points[idx[q, j]] - points[center_idx[q]]) / scale[q]
  //             so the centre is at the origin and the patch lies in the unit ball.
  //   rotation: (Q, 3, 3) orthonormal with det +1; its columns are the principal axes of the
  //             neighbours (covariance about their mean) by decreasing variance, so z (the third
  //             column) is the direction of least variance. Sign convention: the component of
  //             largest magnitude of the first and third columns is positive (the first such on
  //             ties), and the second column is third x first.
  //   scale:    (Q,) the largest distance from the centre to its k neighbours.
  //   Undo: points[idx[q, j]] = points[center_idx[q]] + scale[q] * rotation[q] @ patches[q, j];
  //   a normal n in the patch frame is rotation[q] @ n in world coordinates.
  //   Degenerate patches: if all k neighbours coincide with the centre, scale is 1, rotation the
  //   identity and the patch all zeros. The principal axes of a patch with repeated eigenvalues
  //   (points on a line or isotropic) are any orthonormal basis of the eigenspaces, deterministic.
  // Queries run in parallel in space-filling-curve order; results do not depend on the thread count.
  PatchTensors extract_patches(const at::Tensor& center_idx, int64_t k) const;

  // The (contiguous) points the tree was built on, (N, 3).
  at::Tensor points() const { return points_; }
  int64_t size() const { return points_.size(0); }

 private:
  struct Index;
  // Checks the arguments of a query of `op` (knn or extract_patches); returns center_idx
  // contiguous.
  at::Tensor checked_centers(const at::Tensor& center_idx, int64_t k, const char* op) const;
  at::Tensor points_;
  std::shared_ptr<const Index> index_;
};

}  // namespace graphfit
