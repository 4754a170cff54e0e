"""The inference engine: an eval-only copy of a network with BatchNorm folded into its products,
its graph layers on the fused C++ ``edge_mlp_max`` and its max-pooled layers chunked.

:func:`for_inference` (``GraphFit.for_inference()``) makes the copy; the network it is made from
is untouched and keeps its two forms (training, decomposed, and as written on the
reference operators, see :class:`graphfit.nn.layers.MultiScaleGraphLayer`). In eval mode
BatchNorm is the affine map ``y = (x - mean) * g / sqrt(var + eps) + b``, so ``BN(W x + c) =
(s W) x + (s (c - mean) + b)`` with ``s = g / sqrt(var + eps)`` (:func:`folded_affine`, the one
place where BatchNorm is folded): one pass over the activations less per layer, the same function
up to rounding. The copy's statistics are gone, so it cannot be trained.
"""

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graphfit.nn.layers import GRAPH_NEGATIVE_SLOPE, MultiScaleGraphLayer, PointConv
from graphfit.ops import edge_mlp_max, feature_knn

__all__ = [
    "POOLING_ROWS",
    "FoldedPointConv",
    "FusedGraphLayer",
    "folded_affine",
    "for_inference",
]

# Rows (points) per matrix product of FoldedPointConv.max_over_points: the product's output
# (2048 x 512 floats, 4 MB) is reused chunk after chunk while it is still in cache, instead of a
# fresh (B * P, C_out) tensor (64 MB at B = 256) written once and read once.
POOLING_ROWS = 2048


def folded_affine(
    weight: Tensor, bias: Tensor | None, norm: nn.modules.batchnorm._BatchNorm
) -> tuple[Tensor, Tensor]:
    """``W x + c`` followed by an eval-mode BatchNorm, as one affine map.

    Args:
        weight: (C_out, C_in) W.
        bias: (C_out,) c, or None for none.
        norm: the BatchNorm over the C_out channels (its running statistics are used).

    Returns:
        The (C_out, C_in) weight ``s W`` and (C_out,) bias ``s (c - mean) + b``, with
        ``s = g / sqrt(var + eps)``, detached.
    """
    with torch.no_grad():
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        shift = norm.bias - norm.running_mean * scale
        return weight * scale[:, None], shift if bias is None else bias * scale + shift


def _autocast_enabled(device: torch.device) -> bool:
    """Whether autocast is on for ``device`` (never where it does not exist, e.g. meta)."""
    kind = device.type
    return torch.amp.is_autocast_available(kind) and torch.is_autocast_enabled(kind)


class FoldedPointConv(nn.Sequential):
    """A :class:`graphfit.nn.layers.PointConv` with its BatchNorm folded: ``[conv, activation]``
    (the conv with a bias), the same function in eval mode.

    Args:
        layer: the PointConv (its parameters are copied, not shared).

    Shapes:
        forward(features (..., C_in)) -> (..., C_out); max_over_points(features (B, P, C_in))
        -> (B, C_out).
    """

    def __init__(self, layer: PointConv) -> None:
        conv, norm, *activations = copy.deepcopy(list(layer))
        weight, bias = folded_affine(conv.matrix, conv.bias, norm)
        conv.weight = nn.Parameter(weight.view_as(conv.weight), requires_grad=False)
        conv.bias = nn.Parameter(bias, requires_grad=False)
        super().__init__(conv, *activations)

    def max_over_points(self, features: Tensor) -> Tensor:
        """The layer's output max-pooled over the points: (B, P, C_in) -> (B, C_out).

        It never holds the (B, P, C_out) output: the bias is added after the max (``max_p (W
        x_p) + c``), the activation (non-decreasing) commutes with the max, and the product runs
        a few patches at a time (:data:`POOLING_ROWS`) into one reused buffer. Under autocast
        the products, the max and the bias run in autocast's dtype, as the layer's ``linear``
        would (the bias is rounded once more, after the max). For features that require grad,
        or after a decreasing activation, it is ``self(features).max(1).values``.
        """
        decreasing = any(isinstance(m, nn.LeakyReLU) and m.negative_slope < 0 for m in self)
        if (
            torch.is_grad_enabled() and features.requires_grad
        ) or decreasing:  # the activation would not commute with the max
            return self(features).max(1).values
        conv = self[0]
        weight, bias = conv.matrix, conv.bias
        if _autocast_enabled(features.device):
            dtype = torch.get_autocast_dtype(features.device.type)
            # Autocast's casts: float32 (and its own dtype) to its dtype, float64 left alone.
            if features.dtype in (torch.float32, dtype):
                features, weight, bias = features.to(dtype), weight.to(dtype), bias.to(dtype)
        batch, points, channels = features.shape
        per_chunk = max(1, POOLING_ROWS // points)
        products = features.new_empty(min(batch, per_chunk) * points, weight.shape[0])
        pooled = features.new_empty(batch, weight.shape[0])
        for start in range(0, batch, per_chunk):
            chunk = features[start : start + per_chunk]
            rows = products[: chunk.shape[0] * points]
            torch.mm(chunk.reshape(-1, channels), weight.t(), out=rows)
            torch.amax(
                rows.view(chunk.shape[0], points, -1), 1, out=pooled[start : start + len(chunk)]
            )
        pooled += bias
        for activation in list(self)[1:]:
            pooled = activation(pooled)
        return pooled


class FusedGraphLayer(nn.Module):
    """A :class:`graphfit.nn.layers.MultiScaleGraphLayer` for inference: its decomposed form
    with BatchNorm folded and every per-edge step (gather, activations, second convs, fuse conv,
    max-pools) in the C++ ``edge_mlp_max``, so no per-edge tensor reaches memory.

    The folded maps are buffers: ``{large,small}_first`` (C, 2C), ``{large,small}_center``
    (C, C) = ``W2 - W1`` of ``W [f_j - f_i, f_i]``, their biases, the second convs, and the fuse
    conv (C, 2C) ``[small part | large part]``.

    Args:
        layer: the trained layer (its values are copied; it is not changed).

    Shapes:
        forward(features (B, P, C)) -> (B, P, C), P >= k1.

    Raises:
        RuntimeError: from ``train(True)``: the copy has no BatchNorm statistics left to train.
    """

    def __init__(self, layer: MultiScaleGraphLayer) -> None:
        super().__init__()
        self.k1, self.k2 = layer.k1, layer.k2
        for name, mlp in (("large", layer.large), ("small", layer.small)):
            first, second = mlp
            weight, bias = folded_affine(first[0].matrix, first[0].bias, first[1])
            channels = weight.shape[1] // 2
            self.register_buffer(f"{name}_first", weight)
            self.register_buffer(f"{name}_center", weight[:, channels:] - weight[:, :channels])
            self.register_buffer(f"{name}_center_bias", bias)
            weight, bias = folded_affine(second[0].matrix, second[0].bias, second[1])
            self.register_buffer(f"{name}_second", weight)
            self.register_buffer(f"{name}_second_bias", bias)
        weight, bias = folded_affine(layer.fuse[0].matrix, layer.fuse[0].bias, layer.fuse[1])
        self.register_buffer("fuse", weight)
        self.register_buffer("fuse_bias", bias)
        self.eval()

    def train(self, mode: bool = True) -> "FusedGraphLayer":
        if mode:
            raise RuntimeError(
                "FusedGraphLayer: expected eval mode (an inference copy has no BatchNorm "
                "statistics to train), got train(True)"
            )
        return super().train(False)

    def _edge_maps(self, branch: str, features: Tensor) -> tuple[Tensor, Tensor]:
        """``W1 f_j`` (to gather along edges) and ``(W2 - W1) f_i + c`` of a branch's first
        conv on (B, P, C) features, both (B, P, C)."""
        channels = features.shape[-1]
        per_neighbor = F.linear(features, getattr(self, f"{branch}_first")[:, :channels])
        center = getattr(self, f"{branch}_center")
        return per_neighbor, F.linear(features, center, getattr(self, f"{branch}_center_bias"))

    def forward(self, features: Tensor) -> Tensor:
        batch, points, channels = features.shape
        idx = feature_knn(features.transpose(1, 2), self.k1)  # (B, P, k1)
        large = edge_mlp_max(  # (B, P, C)
            *self._edge_maps("large", features),
            idx,
            [self.large_second],
            [self.large_second_bias.expand(batch, points, -1)],
            GRAPH_NEGATIVE_SLOPE,
        )
        return edge_mlp_max(
            *self._edge_maps("small", features),
            idx[..., : self.k2],
            [self.small_second, self.fuse[:, :channels]],
            [
                self.small_second_bias.expand(batch, points, -1),
                F.linear(large, self.fuse[:, channels:], self.fuse_bias),
            ],
            GRAPH_NEGATIVE_SLOPE,
        )


def _folded_linear(sequence: nn.Sequential) -> nn.Sequential:
    """A copy of ``sequence`` with every BatchNorm1d that follows a Linear folded into it."""
    layers = list(copy.deepcopy(sequence))
    kept: list[nn.Module] = []
    for layer in layers:
        if isinstance(layer, nn.BatchNorm1d) and kept and isinstance(kept[-1], nn.Linear):
            weight, bias = folded_affine(kept[-1].weight, kept[-1].bias, layer)
            kept[-1].weight = nn.Parameter(weight, requires_grad=False)
            kept[-1].bias = nn.Parameter(bias, requires_grad=False)
        else:
            kept.append(layer)
    return nn.Sequential(*kept)


def _converted(module: nn.Module) -> nn.Module | None:
    """The inference form of ``module`` (a graph layer not as written: FusedGraphLayer; a
    PointConv: FoldedPointConv; a Sequential holding Linear + BatchNorm1d: folded), or None
    for a module whose children are converted instead."""
    if isinstance(module, MultiScaleGraphLayer) and not module.use_reference_ops:
        return FusedGraphLayer(module)
    if isinstance(module, PointConv):
        return FoldedPointConv(module)
    if isinstance(module, nn.Sequential) and any(
        isinstance(m, nn.BatchNorm1d) for m in module.children()
    ):
        return _folded_linear(module)
    return None


def _replace(parent: nn.Module) -> None:
    """Replaces every module below ``parent`` by its inference form (:func:`_converted`)."""
    for name, child in parent.named_children():
        converted = _converted(child)
        if converted is None:
            _replace(child)
        else:
            setattr(parent, name, converted)


def for_inference(model: nn.Module) -> nn.Module:
    """An eval-only copy of ``model`` for fast inference (``model`` is untouched).

    Every :class:`graphfit.nn.layers.PointConv` becomes a :class:`FoldedPointConv` (BatchNorm
    folded, chunked ``max_over_points``), every BatchNorm after a Linear is folded into it, and
    every :class:`graphfit.nn.layers.MultiScaleGraphLayer` becomes a :class:`FusedGraphLayer`,
    except layers built as written (``use_reference_ops``), which keep their form with folded
    BatchNorms (the benchmarks' "as written, BatchNorm folded" step).

    Args:
        model: a network in any mode, e.g. a :class:`graphfit.nn.GraphFit`.

    Returns:
        The copy, in eval mode, no parameter requiring grad, on ``model``'s device and dtype.
        It computes ``model.eval()``'s function up to rounding, with or without gradient mode
        (nothing in it records a graph unless its input requires grad).
    """
    folded = copy.deepcopy(model).eval()
    converted = _converted(folded)
    if converted is None:
        _replace(folded)
    else:
        folded = converted
    folded.requires_grad_(False)
    return folded.eval()
