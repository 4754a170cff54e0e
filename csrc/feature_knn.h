// graphfit::feature_knn: feature-space kNN graphs (DGCNN, Wang et al. 2019) for batches of
// patches.
#pragma once

#include <ATen/ATen.h>

namespace graphfit {

// For every point i of every patch b, finds its k nearest neighbours in feature space
// (Euclidean), for layers that gather their own per-neighbour quantities (EdgeConv inputs
// [f_j - f_i, f_i], or the fused edge MLP of edge_mlp.h).
//
// Args:
//   features: (B, C, P) float32/float64, finite, any strides (a channels-last (B, P, C) buffer
//             seen as (B, C, P) is read without a copy).
//   k:        neighbours per point, 1 <= k <= P; the point itself is one of them.
//
// Returns idx (B, P, k) int64: idx[b, i, 0] = i, then the other points by increasing squared
// distance |f_j|^2 - 2 f_i . f_j (the distance up to the constant |f_i|^2, computed from one
// batched matrix product), ties by increasing index. Duplicates of f_i come right after i.
// Not differentiable. Each row is written by one thread: results do not depend on the thread
// count.
at::Tensor feature_knn_cpu(const at::Tensor& features, int64_t k);

}  // namespace graphfit
