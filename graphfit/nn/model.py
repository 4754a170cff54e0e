"""The GraphFit network (Li et al., "GraphFit: Learning Multi-scale Graph-Convolutional
Representation for Point Cloud Normal Estimation", ECCV 2022) and its checkpoints."""

import contextlib
import copy
import dataclasses
import os
from typing import Any, NamedTuple, Self

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graphfit.nn.config import GraphFitConfig
from graphfit.nn.fused import for_inference
from graphfit.nn.layers import (
    AdaptiveFusion,
    MultiScaleGraphLayer,
    PointConv,
    PointwiseConv1d,
    SpatialTransformer,
    after_first_conv,
    shared_mlp,
)
from graphfit.ops import jet_fit
from graphfit.ops.reference import jet_fit_ref

__all__ = ["CHECKPOINT_FORMAT_VERSION", "GraphFit", "GraphFitOutput", "save_checkpoint"]

# Version of the checkpoint dict layout written by save_checkpoint; bumped on any change to it.
CHECKPOINT_FORMAT_VERSION = 1
_CHECKPOINT_KEYS = {"format_version", "config", "state_dict", "metadata"}
# Values that torch.load(..., weights_only=True) can restore, besides dicts and lists.
_PLAIN_TYPES = (Tensor, str, int, float, bool, type(None))


class GraphFitOutput(NamedTuple):
    """What :class:`GraphFit` predicts for B patches of P points.

    Everything is in the input patch frame except ``beta``, which is in the jet's frame (the patch
    frame rotated by A1: ``points @ input_transform``).

    Attributes:
        normal: (B, 3) unit normal at the query point (unoriented: the sign carries no meaning).
        weights: (B, P) point weights of the jet fit, in (weight_floor, weight_floor + 1).
        offsets: (B, P, 3) predicted point offsets (zero for the query point, and everywhere when
            ``use_offsets`` is False): the jet is fitted to ``(points + offsets) @ A1``.
        neighbor_normals: (B, P, 3) unit normals of the fitted jet at every patch point.
        beta: (B, (n+1)(n+2)/2) jet coefficients, order 1, x, y, x^2, xy, y^2, ...
        fitted_order: (B,) int64 order actually fitted (lower for degenerate patches).
        input_transform: (B, 3, 3) rotation A1, or None without the input transform.
        feature_transform: (B, C1, C1) feature transform A2, or None without it.
    """

    normal: Tensor
    weights: Tensor
    offsets: Tensor
    neighbor_normals: Tensor
    beta: Tensor
    fitted_order: Tensor
    input_transform: Tensor | None
    feature_transform: Tensor | None


class GraphFit(nn.Module):
    """GraphFit: point weights and offsets from multi-scale graph convolutions, then a weighted
    least-squares n-jet whose normal at the query is the prediction.

    Args:
        config: every size and switch of the network (:class:`GraphFitConfig`).

    Raises:
        TypeError: if ``config`` is not a :class:`GraphFitConfig`.

    Shapes:
        forward(points (B, P, 3)) -> :class:`GraphFitOutput`, with P = config.points_per_patch.
        The points are a patch as ``graphfit.ops.extract_patches`` makes it: the query point
        first and at the origin, scaled into the unit ball, the least-variance direction along z.
        The model follows the device and dtype of its parameters; inputs must match them.

    Notes:
        The input and feature transformers use BatchNorm over their fully connected features, so
        training needs batches of at least two patches; ``eval()`` runs any batch size and is
        deterministic.

    Example:
        >>> model = GraphFit(GraphFitConfig.tiny()).eval()
        >>> model(torch.randn(2, 32, 3)).normal.shape
        torch.Size([2, 3])
    """

    def __init__(self, config: GraphFitConfig) -> None:
        super().__init__()
        if not isinstance(config, GraphFitConfig):
            raise TypeError(
                "GraphFit: expected a GraphFitConfig (GraphFitConfig.from_dict builds one from a "
                f"dict), got {type(config).__name__}"
            )
        self.config = config
        c = config
        block1_width = c.point_widths[-1]
        skip_width = block1_width + c.block2_width + c.last_point_width
        reference = {"use_reference_ops": c.use_reference_ops}
        graph = {"k1": c.k1, "k2": c.k2, **reference}

        self.input_transform = (
            SpatialTransformer(3, c.stn_conv_widths, c.stn_fc_widths, "quaternion", **reference)
            if c.use_input_transform
            else None
        )
        self.point_mlp = shared_mlp(3, c.point_widths)
        self.graph1 = MultiScaleGraphLayer(block1_width, **graph)
        self.fusion1 = AdaptiveFusion(block1_width, c.gate_reduction)
        self.feature_transform = (
            SpatialTransformer(
                block1_width, c.stn_conv_widths, c.stn_fc_widths, "matrix", **reference
            )
            if c.use_feature_transform
            else None
        )
        self.lift = PointConv(block1_width, c.block2_width)
        self.graph2 = MultiScaleGraphLayer(c.block2_width, **graph)
        self.fusion2 = AdaptiveFusion(c.block2_width, c.gate_reduction)
        self.expand = PointConv(c.block2_width, c.last_point_width)
        # The global feature is max-pooled right after BN, without an activation.
        self.global_feature = PointConv(skip_width, c.global_width, negative_slope=None)
        self.head = shared_mlp(c.global_width + skip_width, c.head_widths)
        self.weight_logit = PointwiseConv1d(c.head_widths[-1], 1, kernel_size=1)
        self.offset = (
            PointwiseConv1d(c.head_widths[-1], 3, kernel_size=1) if c.use_offsets else None
        )
        self._jet_fit = jet_fit_ref if c.use_reference_ops else jet_fit
        # True for the copy of for_inference(), which has no BatchNorm left to train.
        self.inference_only = False

    def train(self, mode: bool = True) -> Self:
        """Sets training mode (``mode=True``) or eval mode, as ``nn.Module.train`` does.

        Raises:
            RuntimeError: ``train(True)`` on an inference copy (:meth:`for_inference`).
        """
        if mode and self.inference_only:
            raise RuntimeError(
                "GraphFit: expected a trainable model, got train(True) on the inference copy "
                "of for_inference() (its BatchNorms are folded): train the model it was made from"
            )
        return super().train(mode)

    def for_inference(self) -> Self:
        """An eval-only copy of this network for fast inference (this one is untouched).

        BatchNorm folded into the products, the graph layers on the fused C++ ``edge_mlp_max``
        (no per-edge tensor in memory), the max-pooled layers chunked
        (:func:`graphfit.nn.fused.for_inference`); a network built as written
        (``use_reference_ops``) keeps its form with BatchNorm folded. Making the copy costs as
        much as some tens of normals (30 ms for the shipped model): make it once and keep it
        (``estimate_normals`` uses a copy as given, without copying it again).

        Returns:
            A GraphFit in eval mode whose ``inference_only`` is True (``train()`` raises), no
            parameter requiring grad, on this network's device and dtype.

        Shapes:
            as :meth:`forward`.
        """
        if self.inference_only:
            return copy.deepcopy(self)
        network = for_inference(self)
        network.inference_only = True
        return network

    def forward(self, points: Tensor) -> GraphFitOutput:
        """Predicts the normal of each patch; see the class docstring for shapes and frames."""
        self._check_points(points)
        c = self.config
        # Under autocast (reduced precision) only the network's products after the point convs
        # run in bfloat16. The geometry (the frame A1, the jet, the normals' way back) stays in
        # the patches' dtype, and so does the front end on the raw points (A1's transformer and
        # the point convs, 7% of the FLOPs): in bfloat16 its gradients turned by up to 70
        # degrees from float32's on the shipped weights (cosine 0.34; 0.96 kept in float32).
        rotation = None
        rotated = points  # (B, P, 3), in the jet's frame below
        with _without_autocast(points.device):
            if self.input_transform is not None:
                rotation = self.input_transform(points)  # (B, 3, 3)
                rotated = points @ rotation
            features = self.point_mlp(rotated)  # (B, P, C1)
        features = self.fusion1(features, self.graph1(features))
        transform = None
        if self.feature_transform is not None:
            transform = self.feature_transform(features)  # (B, C1, C1)
            features = features @ transform  # row vectors: f_i @ A2
        block1 = features
        block2 = self.lift(block1)  # (B, P, C2)
        block2 = self.fusion2(block2, self.graph2(block2))
        block3 = self.expand(block2)  # (B, P, last_point_width)
        skip = torch.cat([block1, block2, block3], dim=-1)  # (B, P, C1 + C2 + last)
        if c.use_reference_ops:
            global_feature = self.global_feature(skip).amax(1)  # (B, global)
        else:
            global_feature = self.global_feature.max_over_points(skip)
        head = self._head(global_feature, skip)  # (B, P, head_widths[-1])

        weights = c.weight_floor + torch.sigmoid(self.weight_logit(head)[..., 0])  # (B, P)
        if self.offset is None:
            offsets = torch.zeros_like(rotated)
        else:
            raw = self.offset(head)  # (B, P, 3)
            # The query point defines the origin of the jet: it does not move.
            offsets = torch.cat([torch.zeros_like(raw[:, :1]), raw[:, 1:]], dim=1)
        weights, offsets = weights.to(points.dtype), offsets.to(points.dtype)
        with _without_autocast(points.device):
            fit = self._jet_fit(rotated + offsets, weights, c.jet_order)
            normal, neighbor_normals = fit.normal, fit.neighbor_normals
            if rotation is not None:  # back to the patch frame: v_patch = v_jet @ A1^T
                back = rotation.transpose(1, 2)
                normal = (normal[:, None, :] @ back)[:, 0]
                neighbor_normals = neighbor_normals @ back
                offsets = offsets @ back
        return GraphFitOutput(
            normal=normal,
            weights=weights,
            offsets=offsets,
            neighbor_normals=neighbor_normals,
            beta=fit.beta,
            fitted_order=fit.fitted_order,
            input_transform=rotation,
            feature_transform=transform,
        )

    def _head(self, global_feature: Tensor, skip: Tensor) -> Tensor:
        """The head MLP on ``[global feature, skip features]`` of every point.

        Its first conv is linear in the two parts, and the global part is the same for all points
        of a patch, so it runs once per patch: ``W [g, s_i] + c = (W_g g) + (W_s s_i + c)``
        (with ``use_reference_ops``, the head runs on the concatenation, as written).

        Shapes: global_feature (B, G), skip (B, P, S) -> (B, P, head_widths[-1]).
        """
        if self.config.use_reference_ops:
            repeated = global_feature[:, None].expand(-1, skip.shape[1], -1)
            return self.head(torch.cat([repeated, skip], dim=-1))
        conv = self.head[0][0]
        weight = conv.matrix  # (head_widths[0], G + S)
        width = global_feature.shape[-1]
        per_patch = F.linear(global_feature, weight[:, :width], conv.bias)  # (B, head_widths[0])
        first = F.linear(skip, weight[:, width:])
        first += per_patch[:, None]  # in place: the product's output is not saved for backward
        return after_first_conv(self.head, first)

    def resampled(self, points_per_patch: int, patch_neighbors: int | None) -> Self:
        """This network for patches of ``points_per_patch`` points drawn from
        ``patch_neighbors`` neighbours (the config fields of those names).

        The parameters do not depend on the patch sampling (every layer is shared over the
        points, the graphs are kNN graphs and the poolings are maxima and means over the
        points), so the same weights run on any P >= k1. The result is a new GraphFit with its
        own config, hooks and train/eval flag whose submodules are ``self``'s: it shares every
        parameter and buffer, and a change to a submodule (training mode, device, dtype, an
        optimizer step) reaches both.

        Args:
            points_per_patch: P of the new config.
            patch_neighbors: K of the new config (None for K = P).

        Returns:
            The resampled network, in ``self``'s train/eval mode.

        Raises:
            TypeError, ValueError: the config's errors for invalid values.
        """
        config = dataclasses.replace(
            self.config, points_per_patch=points_per_patch, patch_neighbors=patch_neighbors
        )
        twin = type(self).__new__(type(self))
        nn.Module.__init__(twin)  # its own parameter, module and hook registries
        registries = set(vars(twin))
        for name, value in vars(self).items():  # the plain attributes (absent parts are None)
            if name not in registries:
                object.__setattr__(twin, name, value)
        twin._modules.update(self._modules)
        twin.config = config
        twin.training = self.training
        return twin

    def _check_points(self, points: Tensor) -> None:
        expected = self.config.points_per_patch
        if points.dim() != 3 or points.shape[1:] != (expected, 3):
            raise ValueError(
                f"GraphFit: expected points of shape (B, {expected}, 3) "
                f"(config.points_per_patch={expected}), got {tuple(points.shape)}"
            )

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: str | os.PathLike[str] | dict[str, Any],
        *,
        map_location: str | torch.device | None = "cpu",
    ) -> Self:
        """Rebuilds a model from a checkpoint written by :func:`save_checkpoint`.

        Args:
            checkpoint: a path, read with ``torch.load(..., weights_only=True)``, or the dict
                itself (e.g. already loaded to read its ``metadata``).
            map_location: where tensors are loaded when ``checkpoint`` is a path. Default "cpu".

        Returns:
            The model, its config rebuilt from ``checkpoint["config"]``, the state dict loaded
            strictly, in ``eval()`` mode.

        Raises:
            ValueError: for a dict that is not a graphfit checkpoint or has another format
                version; the config's own errors for an invalid config.
        """
        if not isinstance(checkpoint, dict):
            checkpoint = torch.load(checkpoint, map_location=map_location, weights_only=True)
        if not _CHECKPOINT_KEYS <= set(checkpoint):
            raise ValueError(
                f"GraphFit.from_checkpoint: expected the keys {sorted(_CHECKPOINT_KEYS)}, "
                f"got {sorted(checkpoint)}"
            )
        version = checkpoint["format_version"]
        if version != CHECKPOINT_FORMAT_VERSION:
            raise ValueError(
                f"GraphFit.from_checkpoint: expected format_version "
                f"{CHECKPOINT_FORMAT_VERSION}, got {version!r}"
            )
        model = cls(GraphFitConfig.from_dict(checkpoint["config"]))
        model.load_state_dict(checkpoint["state_dict"])
        return model.eval()


def _without_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast switched off on ``device`` (a no-op where autocast does not exist, e.g. meta)."""
    if torch.amp.is_autocast_available(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


def save_checkpoint(
    path: str | os.PathLike[str], model: GraphFit, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Saves a model as a plain dict that ``torch.load(..., weights_only=True)`` can read.

    Args:
        path: file to write (``torch.save``); its directory must exist.
        model: the model to save (any device; tensors are saved where they are).
        extra: metadata to store, e.g. the epoch, the git hash, the training config as a dict.
            Only dicts with str keys, lists, tuples, str, int, float, bool, None and tensors.

    Returns:
        The saved dict: ``{"format_version": 1, "config": model.config.to_dict(),
        "state_dict": model.state_dict(), "metadata": extra}``.

    Raises:
        TypeError: if ``extra`` holds anything else, naming where (so that the failure happens
            now, not when the checkpoint is loaded).
    """
    metadata = dict(extra or {})
    _check_plain(metadata, "extra")
    checkpoint = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": model.config.to_dict(),
        "state_dict": model.state_dict(),
        "metadata": metadata,
    }
    torch.save(checkpoint, path)
    return checkpoint


def _check_plain(value: Any, where: str) -> None:
    """Raises TypeError if ``value`` holds something weights_only loading cannot restore."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"save_checkpoint: expected str keys in {where}, got {key!r}")
            _check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, list | tuple):
        for index, item in enumerate(value):
            _check_plain(item, f"{where}[{index}]")
    elif not (isinstance(value, Tensor) or type(value) in _PLAIN_TYPES):
        # Exact types: subclasses such as torch's TorchVersion (a str) do not load back.
        raise TypeError(
            f"save_checkpoint: expected only dicts, lists, tuples, str, int, float, bool, None "
            f"and tensors in {where}, got {type(value).__name__}"
        )
