"""Building blocks of GraphFit: shared point MLPs, the spatial transformer, the multi-scale graph
layer and the adaptive gate.

Features are channels-first throughout: (B, C, P) per point and (B, C, P, k) per edge, the layout
``graphfit.ops.edge_features`` returns. Shared MLPs are 1x1 ``Conv1d``/``Conv2d``: on CPU they are
as fast as or faster than ``Linear`` on a permuted channels-last copy (conv 1x1 + BN + LeakyReLU
on (8, 64, 128, 40) edges, forward + backward, one thread: Conv2d 167 ms, Linear 184 ms,
channels-last Conv2d 221 ms), and they need no permute between the operators and BatchNorm.
Fully connected layers on (B, C) vectors are ``Linear``.
"""

import copy
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graphfit.ops import feature_knn
from graphfit.ops.reference import edge_features_ref

__all__ = [
    "AdaptiveFusion",
    "MultiScaleGraphLayer",
    "PointConv",
    "PointwiseConv1d",
    "PointwiseConv2d",
    "SpatialTransformer",
    "fold_batch_norm",
    "quaternion_to_rotation",
    "shared_mlp",
]

# LeakyReLU slope of the graph blocks (DGCNN's EdgeConv value, kept by GraphFit).
GRAPH_NEGATIVE_SLOPE = 0.2
# The identity quaternion (w, x, y, z), added to the input transformer's raw output.
_IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)


class _MatmulPointwise:
    """Mixin for 1x1 convolutions that runs them as one batched matrix product,
    ``W (C_out, C_in) @ x (B, C_in, P[*k])``: on CPU about twice as fast as the oneDNN
    convolution for these shapes (measured on (256, 64, 128, 20) edges, 2 threads), with the
    same parameters (so checkpoints are those of plain Conv1d/Conv2d)."""

    def forward(self, features: Tensor) -> Tensor:
        weight = self.weight.view(self.out_channels, self.in_channels)
        out = torch.matmul(weight, features.flatten(2))  # (B, C_out, P[*k])
        if self.bias is not None:
            out = out + self.bias[:, None]
        return out.view(features.shape[0], self.out_channels, *features.shape[2:])


class PointwiseConv1d(_MatmulPointwise, nn.Conv1d):
    """A 1x1 Conv1d on (B, C, P), computed as a matrix product."""


class PointwiseConv2d(_MatmulPointwise, nn.Conv2d):
    """A 1x1 Conv2d on (B, C, P, k), computed as a matrix product."""


class PointConv(nn.Sequential):
    """A shared (1x1) convolution, BatchNorm and an optional activation.

    Args:
        in_channels: input channels C_in.
        out_channels: output channels C_out.
        edges: False for per-point features (B, C, P) (Conv1d, BatchNorm1d); True for per-edge
            features (B, C, P, k) (Conv2d, BatchNorm2d).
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
        norm = nn.BatchNorm2d if edges else nn.BatchNorm1d
        layers: list[nn.Module] = [
            conv(in_channels, out_channels, kernel_size=1, bias=bias),
            norm(out_channels),
        ]
        if negative_slope == 0:
            layers.append(nn.ReLU())
        elif negative_slope is not None:
            layers.append(nn.LeakyReLU(negative_slope))
        super().__init__(*layers)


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
        ``nn.Sequential`` mapping (B, in_channels, P[, k]) to (B, widths[-1], P[, k]).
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

    Shapes:
        forward(features (B, C, P)) -> A (B, d, d), d = 3 ("quaternion") or C ("matrix"). A acts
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
    ) -> None:
        super().__init__()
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
        pooled = self.features(features).amax(-1)  # (B, conv_widths[-1])
        raw = self.raw(self.fc(pooled))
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

    Args:
        channels: C, channels in and out.
        k1: neighbours of the large-scale branch, k1 <= P.
        k2: neighbours of the small-scale branch, k2 <= k1.
        use_reference_ops: run the layer as written, with convolutions over the EdgeConv input
            of ``graphfit.ops.reference.edge_features_ref``; otherwise the decomposed form on
            the C++ ``feature_knn`` (same parameters, same results up to rounding).

    Shapes:
        forward(features (B, C, P)) -> (B, C, P).
    """

    def __init__(self, channels: int, k1: int, k2: int, *, use_reference_ops: bool = False):
        super().__init__()
        if not 1 <= k2 <= k1:
            raise ValueError(f"MultiScaleGraphLayer: expected 1 <= k2 <= k1, got k1={k1}, k2={k2}")
        self.k1 = k1
        self.k2 = k2
        self.use_reference_ops = use_reference_ops
        edge_mlp: dict[str, Any] = {
            "edges": True,
            "bias": False,
            "negative_slope": GRAPH_NEGATIVE_SLOPE,
        }
        self.large = shared_mlp(2 * channels, (channels, channels), **edge_mlp)
        self.small = shared_mlp(2 * channels, (channels, channels), **edge_mlp)
        self.fuse = PointConv(2 * channels, channels, **edge_mlp)

    def forward(self, features: Tensor) -> Tensor:
        if self.use_reference_ops:
            return self._forward_on_edges(features)
        return self._forward_decomposed(features)

    def _forward_on_edges(self, features: Tensor) -> Tensor:
        """The layer as written: convolutions over the (B, 2C, P, k1) EdgeConv input."""
        edges = edge_features_ref(features, self.k1).edges  # (B, 2C, P, k1)
        large = self.large(edges).amax(-1, keepdim=True)  # (B, C, P, 1)
        small = self.small(edges[..., : self.k2])  # (B, C, P, k2)
        both = torch.cat([small, large.expand_as(small)], dim=1)  # (B, 2C, P, k2)
        return self.fuse(both).amax(-1)  # (B, C, P)

    def _forward_decomposed(self, features: Tensor) -> Tensor:
        """The same function with the linear maps moved before the gathers.

        The first conv of each branch is linear in ``[f_j - f_i, f_i]``:
        ``W [f_j - f_i, f_i] = W1 f_j + (W2 - W1) f_i``, so both branches' maps run once per
        point (one matrix product for the two) and only their results are gathered per edge.
        Likewise the fuse conv of ``[small, large repeated]`` splits into a per-edge part and a
        per-point part. Same parameters, same results up to rounding, a fraction of the FLOPs
        and no (B, 2C, P, k1) edge tensor.
        """
        batch, channels, points = features.shape
        idx = feature_knn(features, self.k1)  # (B, P, k1)
        first = torch.cat([self.large[0][0].weight, self.small[0][0].weight])[..., 0, 0]
        neighbor_map = first[:, :channels]  # (2C', C): W1 of both branches
        center_map = first[:, channels:] - neighbor_map  # W2 - W1
        per_neighbor = torch.matmul(neighbor_map, features)  # (B, 2C', P)
        per_center = torch.matmul(center_map, features)
        width = per_neighbor.shape[1]
        gathered = torch.gather(
            per_neighbor, 2, idx.reshape(batch, 1, points * self.k1).expand(-1, width, -1)
        ).view(batch, width, points, self.k1)
        pre_activation = gathered + per_center[..., None]  # (B, 2C', P, k1)
        if self.large[0][0].bias is not None:  # BatchNorm folded into the convs
            bias = torch.cat([self.large[0][0].bias, self.small[0][0].bias])
            pre_activation = pre_activation + bias[:, None, None]
        half = width // 2
        large = _after_first_conv(self.large, pre_activation[:, :half]).amax(-1)  # (B, C, P)
        small = _after_first_conv(self.small, pre_activation[:, half:, :, : self.k2])
        fuse_weight = self.fuse[0].weight[..., 0, 0]  # (C, 2C): [small part | large part]
        fused = torch.matmul(fuse_weight[:, :half], small.flatten(2)).view(
            batch, -1, points, self.k2
        )  # (B, C, P, k2)
        fused = fused + torch.matmul(fuse_weight[:, half:], large)[..., None]
        if self.fuse[0].bias is not None:
            fused = fused + self.fuse[0].bias[:, None, None]
        return _after_first_conv(nn.Sequential(self.fuse), fused).amax(-1)  # (B, C, P)


def fold_batch_norm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` for inference, with every BatchNorm that directly follows a Linear or a
    1x1 convolution in an ``nn.Sequential`` folded into that layer's weight and bias.

    In eval mode BatchNorm is the affine map ``y = (x - mean) * g / sqrt(var + eps) + b``, so
    ``BN(W x + c) = (s W) x + (s (c - mean) + b)`` with ``s = g / sqrt(var + eps)``: one pass over
    the activations less per layer, the same function up to rounding. The copy is in eval mode
    and must not be trained (its statistics are gone).
    """
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if not isinstance(module, nn.Sequential):
            continue
        for index in range(len(module) - 1):
            layer, norm = module[index], module[index + 1]
            if isinstance(norm, nn.BatchNorm1d | nn.BatchNorm2d) and isinstance(
                layer, nn.Linear | nn.Conv1d | nn.Conv2d
            ):
                _fold_into(layer, norm)
                module[index + 1] = nn.Identity()
    return folded


@torch.no_grad()
def _fold_into(layer: nn.Module, norm: nn.modules.batchnorm._BatchNorm) -> None:
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    bias = layer.bias if layer.bias is not None else torch.zeros_like(norm.running_mean)
    layer.weight.mul_(scale.view(-1, *([1] * (layer.weight.dim() - 1))))
    layer.bias = nn.Parameter((bias - norm.running_mean) * scale + norm.bias)


def _after_first_conv(mlp: nn.Sequential, pre_activation: Tensor) -> Tensor:
    """Runs a shared MLP of PointConvs on the output of its first convolution (computed by the
    caller): the first layer's BatchNorm and activation, then the remaining layers."""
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
        forward(point_features (B, C, P), graph_features (B, C, P)) -> (B, C, P).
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
        gate = self.gate((point_features + graph_features).mean(-1))[..., None]  # (B, C, 1)
        return gate * point_features + (1 - gate) * graph_features
