// graphfit::edge_features and graphfit::_edge_features_backward: feature-space kNN graphs and
// EdgeConv inputs (DGCNN, Wang et al. 2019) for batches of patches.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace graphfit {

// For every point i of every patch b, finds its k nearest neighbours in feature space (Euclidean)
// and builds the EdgeConv input [f_j - f_i, f_i] for each neighbour j.
//
// Args:
//   features: (B, C, P) float32/float64.
//   k:        neighbours per point, 1 <= k <= P; the point itself is one of them.
//
// Returns (edges, idx):
//   edges: (B, 2C, P, k), edges[b, c, i, n] = f[b, c, idx[b, i, n]] - f[b, c, i] for c < C and
//          edges[b, C + c, i, n] = f[b, c, i].
//   idx:   (B, P, k) int64: idx[b, i, 0] = i, then the other points by increasing squared distance
//          |f_j|^2 - 2 f_i . f_j (the distance up to the constant |f_i|^2, computed from one batched
//          matrix product), ties by increasing index. Duplicates of f_i come right after i.
// edges is differentiable with respect to features (through _edge_features_backward); idx is not.
std::tuple<at::Tensor, at::Tensor> edge_features_cpu(const at::Tensor& features, int64_t k);

// The neighbour indices of edge_features alone (same contract), for callers that gather their own
// per-neighbour quantities: (B, P, k) int64.
at::Tensor feature_knn_cpu(const at::Tensor& features, int64_t k);

// Gradient of edge_features with respect to features.
//   grad_edges: (B, 2C, P, k), idx: (B, P, k) int64 as returned by the forward pass.
//   Returns grad_features (B, C, P):
//     grad[b, c, m] = sum_{i, n : idx[b, i, n] = m} g[b, c, i, n]
//                     + sum_n (g[b, C + c, m, n] - g[b, c, m, n]).
//   Each (b, c) is summed by one thread in a fixed order: bitwise reproducible.
at::Tensor edge_features_backward_cpu(const at::Tensor& grad_edges, const at::Tensor& idx);

}  // namespace graphfit
