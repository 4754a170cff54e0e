// graphfit::edge_mlp_max: a shared MLP over the edges of a kNN graph, max-pooled over each point's
// neighbours, fused so that no (B, C, P, k) edge tensor is ever written to memory. It is the
// inference kernel of GraphFit's multi-scale graph layer in its decomposed form (see
// graphfit/nn/layers.py): the first linear map of an EdgeConv, W [f_j - f_i, f_i], runs once per
// point as W1 f_j and (W2 - W1) f_i, so what is left per edge is a gather, an add, and the MLP.
#pragma once

#include <ATen/ATen.h>

#include <vector>

namespace graphfit {

// For every point i of every patch b, with k neighbours j = idx[b, i, n]:
//   h_0[n]     = act(per_neighbor[b, j] + per_center[b, i])                     (C_0)
//   h_{l+1}[n] = act(weights[l] h_l[n] + shifts[l][b, i]),  l = 0 .. L-1       (C_{l+1})
//   out[b, i]  = max over n of h_L[n]
// with act the leaky ReLU of slope negative_slope (0 for ReLU).
//
// Args:
//   per_neighbor: (B, P, C_0) float32/float64/bfloat16, the per-point part gathered along each
//                 edge. bfloat16 runs the products in at::mm (oneDNN's bfloat16 kernels), the
//                 rest in float32 arithmetic, each layer's activations rounded to bfloat16;
//                 float32 does the same in float32 on AVX-512 CPUs under a build without AVX-512
//                 (the BLAS's kernels are chosen at run time, Eigen's at compile time; its
//                 products follow torch.set_float32_matmul_precision, "highest" by default) and
//                 multiplies with Eigen elsewhere, as float64 does.
//   per_center:   (B, P, C_0), same dtype, the per-point part added to each of i's edges.
//   idx:          (B, P, k) int64 in [0, P), k >= 1, e.g. from feature_knn (sliced to k2 <= k1
//                 for a smaller graph).
//   weights:      L >= 0 matrices, weights[l] of shape (C_{l+1}, C_l), same dtype.
//   shifts:       L tensors, shifts[l] of shape (B, P, C_{l+1}), same dtype: what each layer adds
//                 after its matrix, the same for all of a point's edges (a bias, expanded without
//                 a copy, or a bias plus a per-point term).
//   negative_slope: finite, the slope of the activation below zero.
//
// Returns out (B, P, C_L), contiguous. Every output row is computed by one thread in a fixed
// order, so results do not depend on the thread count. Not differentiable (inference only).
at::Tensor edge_mlp_max_cpu(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                            const at::Tensor& idx, at::TensorList weights, at::TensorList shifts,
                            double negative_slope);

}  // namespace graphfit
