"""Building blocks of GraphFit: shared point MLPs, the spatial transformer, the multi-scale graph
layer and the adaptive gate.

Features are channels-last throughout: (B, P, C) per point and (B, P, k, C) per edge, the layout
of the patches themselves. A shared 1x1 layer is then one matrix product over all B * P (* k)
rows with its bias (``addmm``), with no layout copies; BatchNorm runs on the (rows, C) view. The
parameters are those of 1x1 ``Conv1d``/``Conv2d`` layers (GraphFit's reference code), so
checkpoints keep their shapes. Fully connected layers on (B, C) vectors are ``Linear``.
"""

from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graphfit.ops import edge_mlp_max_train, feature_knn
from graphfit.ops.reference import edge_features_ref

__all__ = [
    "AdaptiveFusion",
    "MultiScaleGraphLayer",
    "PointConv",
    "PointwiseConv1d",
    "PointwiseConv2d",
    "RowBatchNorm",
    "SpatialTransformer",
    "after_first_conv",
    "quaternion_to_rotation",
    "shared_mlp",
]

# LeakyReLU slope of the graph blocks (DGCNN's EdgeConv value, kept by GraphFit).
GRAPH_NEGATIVE_SLOPE = 0.2
# The identity quaternion (w, x, y, z), added to the input transformer's raw output.
_IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)


class _RowwisePointwise:
    """Mixin for 1x1 convolutions applied to channels-last rows: ``x (..., C_in) @ W^T + b``,
    one ``addmm`` over all rows, with the parameters (shapes, initialisation) of the convolution."""

    @property
    def matrix(self) -> Tensor:
        """The weight as a (C_out, C_in) matrix (a view)."""
        return self.weight.view(self.out_channels, self.in_channels)

    def forward(self, features: Tensor) -> Tensor:
        return F.linear(features, self.matrix, self.bias)  # (..., C_out)


class PointwiseConv1d(_RowwisePointwise, nn.Conv1d):
    """A 1x1 Conv1d on per-point features (B, P, C), computed row by row."""


class PointwiseConv2d(_RowwisePointwise, nn.Conv2d):
    """A 1x1 Conv2d on per-edge features (B, P, k, C), computed row by row."""


class RowBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the channels of channels-last features (..., C): statistics over all rows."""

    def forward(self, features: Tensor) -> Tensor:
        return super().forward(features.reshape(-1, features.shape[-1])).view(features.shape)


class PointConv(nn.Sequential):
    """A shared (1x1) convolution, BatchNorm and an optional activation.

    Args:
        in_channels: input channels C_in.
        out_channels: output channels C_out.
        edges: False for per-point features (B, P, C) (Conv1d parameters); True for per-edge
            features (B, P, k, C) (Conv2d parameters).
        bias: whether the convolution has a bias. Default True; the graph blocks use False,
            as BatchNorm's shift makes it redundant there.
        negative_slope: None for no activation, 0 for ReLU, > 0 for LeakyReLU. Default 0.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        *,
        edges: bool = False,
        bias: bool = True,
        negative_slope: float | None = 0.0,
    ) -> None:
        conv = PointwiseConv2d if edges else PointwiseConv1d
        layers: list[nn.Module] = [
            conv(in_channels, out_channels, kernel_size=1, bias=bias),
            RowBatchNorm(out_channels),
        ]
        # In place: the activation follows BatchNorm (or, folded, the product), whose output
        # nothing else reads.
        if negative_slope == 0:
            layers.append(nn.ReLU(inplace=True))
        elif negative_slope is not None:
            layers.append(nn.LeakyReLU(negative_slope, inplace=True))
        super().__init__(*layers)

    def max_over_points(self, features: Tensor) -> Tensor:
        """The layer's output max-pooled over the points: (B, P, C_in) -> (B, C_out).

        ``self(features).max(1).values`` (whose backward stays finite in compiled bfloat16);
        the inference copy (:class:`graphfit.nn.fused.FoldedPointConv`) pools in chunks.
        """
        return self(features).max(1).values


def shared_mlp(
    in_channels: int,
    widths: tuple[int, ...],
    *,
    edges: bool = False,
    bias: bool = True,
    negative_slope: float = 0.0,
) -> nn.Sequential:
    """A PointNet-style shared MLP: one :class:`PointConv` per width, each with its activation.

    Args:
        in_channels: input channels.
        widths: output channels of each layer, in order (non-empty).
        edges, bias, negative_slope: as in :class:`PointConv`.

    Returns:
        ``nn.Sequential`` mapping (B, P[, k], in_channels) to (B, P[, k], widths[-1]).
    """
    channels = (in_channels, *widths)
    return nn.Sequential(
        *(
            PointConv(c_in, c_out, edges=edges, bias=bias, negative_slope=negative_slope)
            for c_in, c_out in zip(channels[:-1], channels[1:], strict=True)
        )
    )


def quaternion_to_rotation(quaternion: Tensor) -> Tensor:
    """Rotation matrices of quaternions (w, x, y, z), normalised first.

    Args:
        quaternion: (B, 4), any non-zero norm.

    Returns:
        (B, 3, 3) orthonormal matrices with determinant +1; R @ v rotates a column vector v.
    """
    w, x, y, z = F.normalize(quaternion, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, -1).view(-1, 3, 3)


class SpatialTransformer(nn.Module):
    """PointNet's spatial transformer network (STN): a per-patch transform from the whole patch.

    Shared MLP over the points, max over points, fully connected layers (BN + ReLU), then either
    a quaternion (identity added, turned into a rotation) or a full matrix (identity added).

    Args:
        in_channels: C, channels of the input features; 3 for ``output="quaternion"``.
        conv_widths: widths of the shared MLP (non-empty).
        fc_widths: widths of the fully connected layers (may be empty).
        output: "quaternion" for the input transform A1 (3 x 3, orthonormal by construction) or
            "matrix" for the feature transform A2 (C x C, unconstrained).
        use_reference_ops: pool the shared MLP's output as written (``amax``), instead of
            its last layer's ``max_over_points`` (chunked in the inference copy).

    Shapes:
        forward(features (B, P, C)) -> A (B, d, d), d = 3 ("quaternion") or C ("matrix"). A acts
        on row vectors: a patch or feature set (B, P, d) is transformed as ``patch @ A``.

    Raises:
        ValueError: at construction, for a quaternion output on C != 3 channels; in training mode,
            for a batch of one patch when there are fully connected layers (BatchNorm over (B, W)
            features needs at least two patches; use ``eval()`` for single patches).
    """

    def __init__(
        self,
        in_channels: int,
        conv_widths: tuple[int, ...],
        fc_widths: tuple[int, ...],
        output: Literal["quaternion", "matrix"],
        *,
        use_reference_ops: bool = False,
    ) -> None:
        super().__init__()
        self.use_reference_ops = use_reference_ops
        if output not in ("quaternion", "matrix"):
            raise ValueError(
                f"SpatialTransformer: expected output 'quaternion' or 'matrix', got {output!r}"
            )
        if output == "quaternion" and in_channels != 3:
            raise ValueError(
                "SpatialTransformer: expected in_channels=3 for a quaternion output, "
                f"got in_channels={in_channels}"
            )
        self.output = output
        self.size = 3 if output == "quaternion" else in_channels
        self.features = shared_mlp(in_channels, conv_widths)
        widths = (conv_widths[-1], *fc_widths)
        self.fc = nn.Sequential(
            *(
                nn.Sequential(nn.Linear(w_in, w_out), nn.BatchNorm1d(w_out), nn.ReLU())
                for w_in, w_out in zip(widths[:-1], widths[1:], strict=True)
            )
        )
        raw_size = len(_IDENTITY_QUATERNION) if output == "quaternion" else self.size**2
        self.raw = nn.Linear(widths[-1], raw_size)

    def forward(self, features: Tensor) -> Tensor:
        batch = features.shape[0]
        if self.training and batch == 1 and len(self.fc) > 0:
            raise ValueError(
                "SpatialTransformer: expected a batch of at least 2 patches in training mode "
                "(BatchNorm of the fully connected layers needs them), got 1; "
                "call .eval() to run single patches"
            )
        if self.use_reference_ops:
            pooled = self.features(features).amax(1)  # (B, conv_widths[-1])
        else:
            *first, last = self.features
            for layer in first:
                features = layer(features)
            pooled = last.max_over_points(features)
        # In the input's dtype even under autocast, so that A1 is a rotation to float precision.
        raw = self.raw(self.fc(pooled)).to(features.dtype)
        if self.output == "quaternion":
            return quaternion_to_rotation(raw + raw.new_tensor(_IDENTITY_QUATERNION))
        identity = torch.eye(self.size, dtype=raw.dtype, device=raw.device)
        return raw.view(batch, self.size, self.size) + identity


class MultiScaleGraphLayer(nn.Module):
    """GraphFit's multi-scale layer: EdgeConv at two neighbourhood sizes k2 <= k1 in feature space.

    One kNN graph at k1 per call (the point itself first, neighbours sorted by feature distance),
    EdgeConv input ``[f_j - f_i, f_i]`` (2C channels). The k1 branch is two bias-free 1x1 convs
    2C-C-C (BN, LeakyReLU 0.2) max-pooled over the k1 neighbours; the k2 branch is the same two
    layers with their own weights on the first k2 neighbours, not pooled. The pooled k1 feature
    is repeated over the k2 neighbours and concatenated to them (2C), then a conv 2C-C (BN,
    LeakyReLU) and a max over the k2 neighbours give the output.

    Two forms here, with the same parameters and results (up to rounding), and a third for
    inference in :class:`graphfit.nn.fused.FusedGraphLayer`:

    - as written (``use_reference_ops``, and eval mode): convolutions over the (B, P, k1, 2C)
      EdgeConv input of ``graphfit.ops.reference.edge_features_ref``, BatchNorm on its running
      statistics.
    - training (``train()``): each branch's first conv is linear in ``[f_j - f_i, f_i]``,
      ``W [f_j - f_i, f_i] = W1 f_j + (W2 - W1) f_i``, so both maps run once per point (the C++
      ``feature_knn`` finds the graph); likewise the fuse conv of ``[small, large repeated]``
      splits into a per-edge and a per-point part. What is left per edge (gather, BatchNorm on
      the batch's statistics, activations, second convs, fuse conv, max-pools) runs, on the
      CPU, in the C++ ``edge_mlp_max_train`` and its backward, one call per branch, a few
      points at a time in cache (its products in bfloat16 under bfloat16 autocast); elsewhere
      as tensor operations on the gathered maps' results (which ``torch.compile`` fuses).
    - fused inference (``graphfit.nn.fused.for_inference``): the decomposed form with BatchNorm
      folded into the convs and every per-edge step in the C++ ``edge_mlp_max``: no per-edge
      tensor is written to memory.

    Args:
        channels: C, channels in and out.
        k1: neighbours of the large-scale branch, k1 <= P.
        k2: neighbours of the small-scale branch, k2 <= k1.
        use_reference_ops: run the layer as written on the reference operators.

    Attributes:
        training_kernel: how the training form runs its edges: None (the default) as above,
            True always on ``edge_mlp_max_train`` (CPU only), False always as tensor operations.
            The same results up to rounding; for the benchmarks and tests.

    Shapes:
        forward(features (B, P, C)) -> (B, P, C).
    """

    def __init__(self, channels: int, k1: int, k2: int, *, use_reference_ops: bool = False):
        super().__init__()
        if not 1 <= k2 <= k1:
            raise ValueError(f"MultiScaleGraphLayer: expected 1 <= k2 <= k1, got k1={k1}, k2={k2}")
        self.k1 = k1
        self.k2 = k2
        self.use_reference_ops = use_reference_ops
        self.training_kernel: bool | None = None
        edge_mlp: dict[str, Any] = {
            "edges": True,
            "bias": False,
            "negative_slope": GRAPH_NEGATIVE_SLOPE,
        }
        self.large = shared_mlp(2 * channels, (channels, channels), **edge_mlp)
        self.small = shared_mlp(2 * channels, (channels, channels), **edge_mlp)
        self.fuse = PointConv(2 * channels, channels, **edge_mlp)

    def forward(self, features: Tensor) -> Tensor:
        if self.use_reference_ops or not self.training:
            return self._forward_on_edges(features)
        idx = feature_knn(features.transpose(1, 2), self.k1)  # (B, P, k1)
        return self._forward_training(features, idx)

    def _forward_on_edges(self, features: Tensor) -> Tensor:
        """The layer as written: convolutions over the (B, P, k1, 2C) EdgeConv input."""
        edges = edge_features_ref(features.transpose(1, 2), self.k1).edges.permute(0, 2, 3, 1)
        large = self.large(edges).amax(2, keepdim=True)  # (B, P, 1, C)
        small = self.small(edges[:, :, : self.k2])  # (B, P, k2, C)
        both = torch.cat([small, large.expand_as(small)], dim=-1)  # (B, P, k2, 2C)
        return self.fuse(both).amax(2)  # (B, P, C)

    def _forward_training(self, features: Tensor, idx: Tensor) -> Tensor:
        """Linear maps before the gathers; BatchNorm and activations on the edges, in the
        kernel or as tensor operations."""
        kernel = self.training_kernel
        if kernel is None:
            kernel = features.device.type == "cpu"
        if kernel:
            large = _train_branch(self.large, [], features, idx)  # (B, P, C)
        else:
            large = after_first_conv(self.large, _first_edge_conv(self.large, features, idx))
            large = large.max(2).values  # (B, P, C)
        fuse_weight = self.fuse[0].matrix  # (C, 2C): [small part | large part]
        half = large.shape[-1]
        per_point = F.linear(large, fuse_weight[:, half:], self.fuse[0].bias)  # (B, P, C)
        small_idx = idx[..., : self.k2]
        if kernel:
            fuse = (self.fuse, fuse_weight[:, :half], per_point)
            return _train_branch(self.small, [fuse], features, small_idx.contiguous())
        small = after_first_conv(self.small, _first_edge_conv(self.small, features, small_idx))
        fused = F.linear(small, fuse_weight[:, :half]) + per_point[:, :, None]  # (B, P, k2, C)
        return after_first_conv(nn.Sequential(self.fuse), fused).max(2).values  # (B, P, C)


def _edge_maps(affine: tuple[Tensor, Tensor | None], features: Tensor) -> tuple[Tensor, Tensor]:
    """The per-point terms of an EdgeConv layer ``W [f_j - f_i, f_i] + c`` on (B, P, C) features:
    ``W1 f_j`` (to gather along edges) and ``(W2 - W1) f_i + c``, both (B, P, C_out)."""
    weight, bias = affine
    channels = features.shape[-1]
    neighbor_map = weight[:, :channels]
    per_neighbor = F.linear(features, neighbor_map)
    per_center = F.linear(features, weight[:, channels:] - neighbor_map, bias)
    return per_neighbor, per_center


def _train_branch(
    mlp: nn.Sequential,
    extra: list[tuple["PointConv", Tensor, Tensor]],
    features: Tensor,
    idx: Tensor,
) -> Tensor:
    """One EdgeConv branch in training mode on ``edge_mlp_max_train``: the PointConvs of ``mlp``
    (the first on ``[f_j - f_i, f_i]``, split into its per-point terms), then each ``(layer,
    weight, shift)`` of ``extra``: a PointConv whose product is ``weight`` (a part of its matrix)
    plus the per-point ``shift`` (the rest of its input's contribution, and its bias); max over
    the k edges of ``idx``.

    Shapes: features (B, P, C), idx (B, P, k), shifts (B, P, C_out) -> (B, P, C_out).
    """
    first, *rest = mlp
    batch, points, _ = features.shape
    per_neighbor, per_center = _edge_maps((first[0].matrix, first[0].bias), features)
    weights = [layer[0].matrix for layer in rest] + [weight for _, weight, _ in extra]
    shifts = [
        None if layer[0].bias is None else layer[0].bias.expand(batch, points, -1) for layer in rest
    ] + [shift for _, _, shift in extra]
    norms = [layer[1] for layer in (first, *rest, *(layer for layer, _, _ in extra))]
    result = edge_mlp_max_train(
        per_neighbor,
        per_center,
        idx,
        weights,
        shifts,
        [norm.weight for norm in norms],
        [norm.bias for norm in norms],
        norms[0].eps,
        first[2].negative_slope,
    )
    edges = idx.numel()
    with torch.no_grad():
        for norm, mean, variance in zip(norms, result.means, result.variances, strict=True):
            _update_running_statistics(norm, mean, variance, edges)
    return result.out


def _update_running_statistics(
    norm: nn.modules.batchnorm._BatchNorm, mean: Tensor, variance: Tensor, count: int
) -> None:
    """What a BatchNorm's training forward does to its running averages, from the batch mean
    and biased variance of ``count`` rows (the running variance takes the unbiased one)."""
    momentum = norm.momentum
    unbiased = variance * (count / max(count - 1, 1))
    norm.running_mean.lerp_(mean.to(norm.running_mean.dtype), momentum)
    norm.running_var.lerp_(unbiased.to(norm.running_var.dtype), momentum)
    norm.num_batches_tracked.add_(1)


def _first_edge_conv(mlp: nn.Sequential, features: Tensor, idx: Tensor) -> Tensor:
    """The output of an EdgeConv MLP's first conv on every edge of ``idx`` (B, P, k), computed
    from its per-point terms: (B, P, k, C_out)."""
    conv = mlp[0][0]
    per_neighbor, per_center = _edge_maps((conv.matrix, conv.bias), features)
    batch, points, k = idx.shape
    rows = idx.reshape(batch, points * k, 1).expand(-1, -1, per_neighbor.shape[-1])
    gathered = per_neighbor.gather(1, rows).view(batch, points, k, -1)
    return gathered + per_center[:, :, None]


def after_first_conv(mlp: nn.Sequential, pre_activation: Tensor) -> Tensor:
    """Runs a shared MLP of PointConvs on the output of its first convolution (computed by the
    caller, e.g. from per-point terms): the first layer's BatchNorm and activation, then the
    remaining layers."""
    first, *rest = mlp
    for module in [*list(first)[1:], *rest]:
        pre_activation = module(pre_activation)
    return pre_activation


class AdaptiveFusion(nn.Module):
    """GraphFit's adaptive module: a squeeze-and-excitation gate between two feature sets.

    ``s = mean over points of (x + g)``; ``a = sigmoid(FC(ReLU(FC(s))))`` with bias-free FCs
    C -> C // reduction -> C; output ``a * x + (1 - a) * g``: one gate per channel per patch.

    Args:
        channels: C.
        reduction: bottleneck ratio, 1 <= reduction <= C.

    Shapes:
        forward(point_features (B, P, C), graph_features (B, P, C)) -> (B, P, C).
    """

    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        if not 1 <= reduction <= channels:
            raise ValueError(
                f"AdaptiveFusion: expected 1 <= reduction <= channels = {channels}, "
                f"got reduction={reduction}"
            )
        hidden = channels // reduction
        self.gate = nn.Sequential(
            nn.Linear(channels, hidden, bias=False),
            nn.ReLU(),
            nn.Linear(hidden, channels, bias=False),
            nn.Sigmoid(),
        )

    def forward(self, point_features: Tensor, graph_features: Tensor) -> Tensor:
        gate = self.gate((point_features + graph_features).mean(1))[:, None]  # (B, 1, C)
        return gate * point_features + (1 - gate) * graph_features
