// graphfit::edge_mlp_max_train: the training form of edge_mlp_max (edge_mlp.h). A shared MLP over
// the edges of a kNN graph with BatchNorm in training mode (statistics of the batch) after every
// layer, max-pooled over each point's neighbours, with a hand-written backward
// (_edge_mlp_max_train_backward).
//
// Why a kernel: written with tensor ops (graphfit/nn/layers.py, decomposed form) every layer
// writes and rereads several (B, P, k, C) edge tensors (the product, its BatchNorm statistics and
// output, the activation, the max and their gradients); these kernels run a few points at a time
// in cache and write one tensor per layer and direction, at the FLOP count of the decomposed form.
#pragma once

#include <ATen/ATen.h>

#include <tuple>
#include <vector>

namespace graphfit {

// For every point i of every patch b, with k neighbours j = idx[b, i, n] (E = B P k edges):
//   z_0[n]     = per_neighbor[b, j] + per_center[b, i]                          (C_0)
//   x_l[n]     = act(gammas[l] * (z_l[n] - mean_l) * inv_std_l + betas[l])       l = 0 .. L
//   z_{l+1}[n] = weights[l] x_l[n] + shifts[l][b, i]   (no shift if None)      (C_{l+1})
//   out[b, i]  = max over n of x_L[n]
// with act the leaky ReLU of slope negative_slope >= 0, and mean_l, inv_std_l = 1/sqrt(var_l +
// eps) the statistics of z_l over all E edges (the biased variance, as BatchNorm normalises in
// training). The activation and the normalisation are monotone per channel, so the maximum of
// x_L is taken on z_L (its minimum where gammas[L] < 0) and normalised once per point.
//
// Args:
//   per_neighbor, per_center, idx, negative_slope: as for edge_mlp_max (edge_mlp.h); float32 or
//     float64, negative_slope >= 0.
//   weights: L >= 0 matrices, weights[l] of shape (C_{l+1}, C_l), of per_neighbor's dtype, or
//     bfloat16 with float32 per_neighbor: the products then take their inputs rounded to
//     bfloat16 and give bfloat16 (the CPU's bfloat16 units, through at::mm), everything else
//     stays in float32.
//   shifts: L tensors (B, P, C_{l+1}) added after each product, or a 1-D tensor of
//     0 elements for none
//     (an optional-tensor list could not carry gradients through torch.library's autograd).
//   gammas, betas: L + 1 vectors (C_l): the BatchNorm scales and shifts.
//   eps: BatchNorm's epsilon, > 0.
//
// Returns (out (B, P, C_L); argmax (B, P, C_L) int64, the neighbour n that each output came from;
// pre_activations, L tensors z_1 .. z_L of shape (B, P, k, C_l) saved for the backward (z_0 is
// recomputed from per_neighbor and per_center); means and variances, L + 1 vectors each, the
// batch statistics of z_0 .. z_L (biased variances), for the backward and the running averages).
// Partial sums are taken per patch and added in patch order, so results do not depend on the
// thread count.
std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>,
           std::vector<at::Tensor>>
edge_mlp_max_train_cpu(const at::Tensor& per_neighbor, const at::Tensor& per_center,
                       const at::Tensor& idx, at::TensorList weights,
                       at::TensorList shifts, at::TensorList gammas,
                       at::TensorList betas, double eps, double negative_slope);

// The gradients of edge_mlp_max_train's out with respect to per_neighbor, per_center, the weights,
// the shifts (each (B, P, C_{l+1}), also for shifts that were none), the gammas and the betas,
// given grad_out (B, P, C_L) and the forward's inputs and outputs. Layer by layer from the last:
//   du_L      = grad_out * act'(u_L) at the argmax edges, 0 elsewhere (u_l = the BN output)
//   dgamma_l  = sum_e du_l * zhat_l,  dbeta_l = sum_e du_l   (zhat_l = (z_l - mean_l) inv_std_l)
//   dz_l      = gammas[l] inv_std_l (du_l - dbeta_l / E - zhat_l dgamma_l / E)
//   dW_{l-1}  = sum_e dz_l x_{l-1}^T,  dshift_{l-1}[b, i] = sum_n dz_l,
//   du_{l-1}  = (W_{l-1}^T dz_l) * act'(u_{l-1}),
// and dz_0 is added to per_neighbor's gradient at every edge's neighbour j and to per_center's at
// its point i. One pass over the edges per product, a few points at a time in cache: dz_0 is
// linear in du_0 and z_0, so the pass that makes du_0 sums du_0 and z_0 - mean_0 per neighbour
// and per point, and the BatchNorm coefficients, known after it, finish the first layer's
// gradients without a pass of their own. The weights' gradients take the weights' dtype.
std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>,
           std::vector<at::Tensor>, std::vector<at::Tensor>>
edge_mlp_max_train_backward_cpu(const at::Tensor& grad_out, const at::Tensor& per_neighbor,
                                const at::Tensor& per_center, const at::Tensor& idx,
                                at::TensorList weights, at::TensorList gammas,
                                at::TensorList betas, const at::Tensor& argmax,
                                at::TensorList pre_activations, at::TensorList means,
                                at::TensorList variances, double eps, double negative_slope);

}  // namespace graphfit
