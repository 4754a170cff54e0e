"""The training form of the fused edge MLP: ``graphfit::edge_mlp_max_train`` and its backward."""

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.utils.flop_counter import register_flop_formula

from graphfit.ops import reference
from graphfit.ops._device import on_cpu
from graphfit.ops._edge_mlp import edge_product_flops
from graphfit.ops._results import EdgeMlpStatistics

__all__ = ["edge_mlp_max_train"]


def edge_mlp_max_train(
    per_neighbor: Tensor,
    per_center: Tensor,
    idx: Tensor,
    weights: Sequence[Tensor],
    shifts: Sequence[Tensor | None],
    gammas: Sequence[Tensor],
    betas: Sequence[Tensor],
    eps: float,
    negative_slope: float,
) -> EdgeMlpStatistics:
    """A shared MLP over the edges of a kNN graph with training-mode BatchNorm after every layer,
    max-pooled over each point's edges; differentiable, without (B, P, k, C) tensors for every
    intermediate step.

    For point i of patch b and its neighbours j = idx[b, i, n] (E = B P k edges)::

        z_0       = per_neighbor[b, j] + per_center[b, i]
        x_l       = act(gammas[l] * (z_l - mean_l) / sqrt(var_l + eps) + betas[l])
        z_{l+1}   = weights[l] @ x_l + shifts[l][b, i]        (no shift where it is None)
        out[b, i] = max over n of x_L

    with ``act`` the leaky ReLU of ``negative_slope`` and mean_l, var_l the statistics of z_l over
    all E edges: the decomposed EdgeConv of :class:`graphfit.nn.MultiScaleGraphLayer` in training
    mode. The caller updates BatchNorm's running averages from the returned statistics. Off the
    CPU it runs as :func:`graphfit.ops.reference.edge_mlp_max_train_ref`.

    Args:
        per_neighbor: (B, P, C_0) float32 or float64 (CPU autocast runs it in float32, with the
            products in bfloat16 under bfloat16 autocast).
        per_center: (B, P, C_0).
        idx: (B, P, k) int64 neighbour indices in [0, P).
        weights: L >= 0 matrices (C_{l+1}, C_l), of per_neighbor's dtype or bfloat16 (with float32
            per_neighbor: the products in bfloat16, the rest in float32).
        shifts: L tensors (B, P, C_{l+1}) or None.
        gammas, betas: L + 1 vectors (C_l), BatchNorm's weight and bias.
        eps: BatchNorm's epsilon, > 0.
        negative_slope: >= 0, the activation's slope below zero.

    Returns:
        :class:`EdgeMlpStatistics`: ``out`` differentiable with respect to every tensor input
        but ``idx``; the statistics are not differentiable.
    """
    if per_neighbor.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        # The kernel runs in float32 under CPU autocast, with its products in bfloat16 (on the
        # CPU's bfloat16 units) when that is autocast's dtype.
        product_dtype = torch.get_autocast_dtype("cpu")
        if product_dtype != torch.bfloat16:
            product_dtype = torch.float32
        per_neighbor, per_center = per_neighbor.float(), per_center.float()
        weights = [w.to(product_dtype) for w in weights]
        shifts = [None if s is None else s.float() for s in shifts]
        gammas, betas = [g.float() for g in gammas], [b.float() for b in betas]
    args = (
        per_neighbor,
        per_center,
        idx,
        list(weights),
        [per_neighbor.new_empty(0) if s is None else s for s in shifts],
        list(gammas),
        list(betas),
        float(eps),
        float(negative_slope),
    )
    present = [s for s in shifts if s is not None]
    if not on_cpu(per_neighbor, per_center, idx, *weights, *present, *gammas, *betas):
        return reference.edge_mlp_max_train_ref(*args)
    out, _, _, means, variances = torch.ops.graphfit.edge_mlp_max_train(*args)
    return EdgeMlpStatistics(out, list(means), list(variances))


@torch.library.register_fake("graphfit::edge_mlp_max_train")
def _(per_neighbor, per_center, idx, weights, shifts, gammas, betas, eps, negative_slope):
    batch, points, k = idx.shape
    widths = [per_neighbor.shape[2], *(w.shape[0] for w in weights)]
    out = per_neighbor.new_empty((batch, points, widths[-1]))
    argmax = idx.new_empty((batch, points, widths[-1]))
    saved = [per_neighbor.new_empty((batch, points, k, c)) for c in widths[1:]]
    means = [per_neighbor.new_empty((c,)) for c in widths]
    variances = [per_neighbor.new_empty((c,)) for c in widths]
    return out, argmax, saved, means, variances


@torch.library.register_fake("graphfit::_edge_mlp_max_train_backward")
def _(grad_out, per_neighbor, per_center, idx, weights, gammas, betas, *saved_and_scalars):
    batch, points, _ = idx.shape
    widths = [per_neighbor.shape[2], *(w.shape[0] for w in weights)]
    return (
        torch.empty_like(per_neighbor, memory_format=torch.contiguous_format),
        torch.empty_like(per_center, memory_format=torch.contiguous_format),
        [w.new_empty(w.shape) for w in weights],
        [per_neighbor.new_empty((batch, points, c)) for c in widths[1:]],
        [per_neighbor.new_empty((c,)) for c in widths],
        [per_neighbor.new_empty((c,)) for c in widths],
    )


def _setup_context(ctx, inputs, output) -> None:
    per_neighbor, per_center, idx, weights, shifts, gammas, betas, eps, negative_slope = inputs
    _, argmax, saved, means, variances = output
    ctx.layers = len(weights)
    ctx.has_shift = [s.dim() == 3 for s in shifts]  # (0,) stands for None
    ctx.eps, ctx.negative_slope = eps, negative_slope
    ctx.save_for_backward(
        per_neighbor, per_center, idx, argmax, *weights, *gammas, *betas, *saved, *means,
        *variances,
    )  # fmt: skip
    ctx.mark_non_differentiable(argmax, *saved, *means, *variances)


def _split(tensors: list[Tensor], sizes: list[int]) -> list[list[Tensor]]:
    """``tensors`` cut into consecutive lists of the given sizes."""
    parts, start = [], 0
    for size in sizes:
        parts.append(tensors[start : start + size])
        start += size
    return parts


def _backward(ctx, grad_out, *unused):
    per_neighbor, per_center, idx, argmax, *rest = ctx.saved_tensors
    layers = ctx.layers
    weights, gammas, betas, saved, means, variances = _split(
        rest, [layers, layers + 1, layers + 1, layers, layers + 1, layers + 1]
    )
    if grad_out is None:
        grad_out = per_neighbor.new_zeros(idx.shape[:2] + (gammas[-1].shape[0],))
    grads = torch.ops.graphfit._edge_mlp_max_train_backward(
        grad_out, per_neighbor, per_center, idx, weights, gammas, betas, argmax, saved, means,
        variances, ctx.eps, ctx.negative_slope,
    )  # fmt: skip
    grad_neighbor, grad_center, grad_weights, grad_shifts, grad_gammas, grad_betas = grads
    grad_shifts = [
        g if present else g.new_empty(0)
        for g, present in zip(grad_shifts, ctx.has_shift, strict=True)
    ]
    return (
        grad_neighbor, grad_center, None, list(grad_weights), grad_shifts, list(grad_gammas),
        list(grad_betas), None, None,
    )  # fmt: skip


torch.library.register_autograd(
    "graphfit::edge_mlp_max_train", _backward, setup_context=_setup_context
)


@register_flop_formula(torch.ops.graphfit.edge_mlp_max_train)
def _flops(per_neighbor_shape, per_center_shape, idx_shape, weight_shapes, *args, **kwargs) -> int:
    """The per-edge products of the forward."""
    return edge_product_flops(idx_shape, weight_shapes)


@register_flop_formula(torch.ops.graphfit._edge_mlp_max_train_backward)
def _backward_flops(grad_shape, per_neighbor_shape, per_center_shape, idx_shape, weight_shapes,
                    *args, **kwargs) -> int:  # fmt: skip
    """The backward's two products per layer (weight and input gradients)."""
    return edge_product_flops(idx_shape, weight_shapes, products=2)
