"""The GraphFit network (Li et al., "GraphFit: Learning Multi-scale Graph-Convolutional
Representation for Point Cloud Normal Estimation", ECCV 2022) and its checkpoints."""

import contextlib
import copy
import os
from pathlib import Path
from typing import Any, NamedTuple, Self

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from graphfit.data.patches import PatchSampling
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
from graphfit.validation import check_bool

__all__ = [
    "CHECKPOINT_FORMAT_VERSION",
    "SAMPLING_KEY",
    "GraphFit",
    "GraphFitOutput",
    "save_checkpoint",
]

# Version of the checkpoint dict layout written by save_checkpoint; bumped on any change to it.
# 2: the config holds the architecture only, the patch sampling is metadata["patch_sampling"];
# 1: the config also held points_per_patch, patch_neighbors and use_reference_ops (still read).
CHECKPOINT_FORMAT_VERSION = 2
_READABLE_FORMAT_VERSIONS = (1, 2)
# The metadata key of the patch sampling a model was trained with.
SAMPLING_KEY = "patch_sampling"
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
        reference_ops: run the model as written, on the pure-PyTorch twins in
            graphfit.ops.reference instead of the C++ operators: EdgeConv on the (B, P, k, 2C)
            edge tensor and the head on the concatenated features, without the per-point
            decompositions and the fused inference kernel (same parameters and state dict, same
            results up to rounding). The baseline of the speed benchmarks and a check of the
            fast path. Default False.
        patch_sampling: the :class:`PatchSampling` the model was (or is to be) trained with,
            its default patches at inference; None (the default) for none. Read from a
            checkpoint's metadata by :meth:`from_checkpoint`, written there by
            :func:`save_checkpoint`; it does not change the forward pass.

    Attributes:
        reference_ops, patch_sampling: as given (``patch_sampling`` may be set later).

    Raises:
        TypeError: if ``config`` is not a :class:`GraphFitConfig`, ``reference_ops`` not a
            bool or ``patch_sampling`` not a PatchSampling or None.

    Shapes:
        forward(points (B, P, 3)) -> :class:`GraphFitOutput`, for any P >=
        ``config.fewest_patch_points`` (k1 and the jet's coefficient count). The points are a
        patch as ``graphfit.ops.extract_patches`` makes it: the query point first and at the
        origin, scaled into the unit ball, the least-variance direction along z. The model
        follows the device and dtype of its parameters; inputs must match them.

    Notes:
        The input and feature transformers use BatchNorm over their fully connected features, so
        training needs batches of at least two patches; ``eval()`` runs any batch size and is
        deterministic.

    Example:
        >>> model = GraphFit(GraphFitConfig.tiny()).eval()
        >>> model(torch.randn(2, 32, 3)).normal.shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        config: GraphFitConfig,
        *,
        reference_ops: bool = False,
        patch_sampling: PatchSampling | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(config, GraphFitConfig):
            raise TypeError(
                "GraphFit: expected a GraphFitConfig (GraphFitConfig.from_dict builds one from a "
                f"dict), got {type(config).__name__}"
            )
        check_bool("GraphFit", "reference_ops", reference_ops)
        if patch_sampling is not None and not isinstance(patch_sampling, PatchSampling):
            raise TypeError(
                "GraphFit: expected patch_sampling as a PatchSampling(P, K) or None, "
                f"got {patch_sampling!r}"
            )
        self.config = config
        self.reference_ops = reference_ops
        self.patch_sampling = patch_sampling
        c = config
        block1_width = c.point_widths[-1]
        skip_width = block1_width + c.block2_width + c.last_point_width
        reference = {"use_reference_ops": reference_ops}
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
        self._jet_fit = jet_fit_ref if reference_ops else jet_fit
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
        (``reference_ops``) keeps its form with BatchNorm folded. Making the copy costs as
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
        # the point convs, 7% of the FLOPs): in bfloat16 its gradients turned away from
        # float32's (the README's training section has the numbers).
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
        if self.reference_ops:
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
        (with ``reference_ops``, the head runs on the concatenation, as written).

        Shapes: global_feature (B, G), skip (B, P, S) -> (B, P, head_widths[-1]).
        """
        if self.reference_ops:
            repeated = global_feature[:, None].expand(-1, skip.shape[1], -1)
            return self.head(torch.cat([repeated, skip], dim=-1))
        conv = self.head[0][0]
        weight = conv.matrix  # (head_widths[0], G + S)
        width = global_feature.shape[-1]
        per_patch = F.linear(global_feature, weight[:, :width], conv.bias)  # (B, head_widths[0])
        first = F.linear(skip, weight[:, width:])
        first += per_patch[:, None]  # in place: the product's output is not saved for backward
        return after_first_conv(self.head, first)

    def _check_points(self, points: Tensor) -> None:
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(
                f"GraphFit: expected points of shape (B, P, 3), got {tuple(points.shape)}"
            )
        self.config.check_patch_points(points.shape[1], "GraphFit")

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
            The model, its config rebuilt from ``checkpoint["config"]``, its ``patch_sampling``
            from ``checkpoint["metadata"]["patch_sampling"]`` (None if absent), the state dict
            loaded strictly, in ``eval()`` mode. A checkpoint of format version 1 (its config
            held the sampling, ``points_per_patch`` and ``patch_neighbors``, and
            ``use_reference_ops``) gives the sampling of those fields and drops the switch.

        Raises:
            FileNotFoundError: ``checkpoint`` is a path to no file.
            ValueError: for a file that is not a graphfit checkpoint (truncated, random, another
                program's) and for a dict that is not one, has another format version, an
                invalid config or sampling, or weights that do not fit its config's model
                (naming the keys); the messages of a file name it.
        """
        owner = "GraphFit.from_checkpoint"
        if isinstance(checkpoint, dict):
            return cls._from_contents(checkpoint, owner)
        path = Path(checkpoint)
        contents = _read_checkpoint(path, map_location, owner)
        try:
            return cls._from_contents(contents, owner)
        except (KeyError, TypeError, ValueError) as error:
            detail = " ".join(str(error).removeprefix(f"{owner}: ").split())
            message = f"{owner}: not a usable graphfit checkpoint: {path} ({detail})"
            raise ValueError(message) from None

    @classmethod
    def _from_contents(cls, checkpoint: dict[str, Any], owner: str) -> Self:
        """The model of a loaded checkpoint dict (see :meth:`from_checkpoint`)."""
        if not _CHECKPOINT_KEYS <= set(checkpoint):
            raise ValueError(
                f"{owner}: expected the keys {sorted(_CHECKPOINT_KEYS)}, got {sorted(checkpoint)}"
            )
        version = checkpoint["format_version"]
        if version not in _READABLE_FORMAT_VERSIONS:
            raise ValueError(
                f"{owner}: expected format_version in {_READABLE_FORMAT_VERSIONS}, got {version!r}"
            )
        architecture, sampling = GraphFitConfig.split_legacy(checkpoint["config"], owner)
        metadata = checkpoint["metadata"]
        if isinstance(metadata, dict) and SAMPLING_KEY in metadata:
            sampling = PatchSampling.from_dict(metadata[SAMPLING_KEY], owner)
        model = cls(GraphFitConfig.from_dict(architecture), patch_sampling=sampling)
        try:
            model.load_state_dict(checkpoint["state_dict"])
        except RuntimeError as error:  # load_state_dict lists the keys on later lines
            detail = " ".join(str(error).split())
            message = f"{owner}: weights that do not fit its config's model: {detail}"
            raise ValueError(message) from None
        return model.eval()


def _read_checkpoint(
    path: Path, map_location: str | torch.device | None, owner: str
) -> dict[str, Any]:
    """The dict a checkpoint file holds, or an error that names the file and what it holds."""
    if not path.is_file():
        raise FileNotFoundError(f"{owner}: no such checkpoint: {path}")
    try:
        contents = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # noqa: BLE001  (torch.load raises many kinds on a bad file)
        # torch's own message advises weights_only=False, which would run the file's code.
        raise ValueError(
            f"{owner}: not a graphfit checkpoint: {path} (torch.load cannot read it: "
            f"{type(error).__name__}; a truncated file, or not one that graphfit saved)"
        ) from None
    if not isinstance(contents, dict):
        raise ValueError(
            f"{owner}: not a graphfit checkpoint: {path} (it holds a {type(contents).__name__}, "
            "not the dict that graphfit saves)"
        )
    return contents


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
        The saved dict: ``{"format_version": 2, "config": model.config.to_dict(),
        "state_dict": model.state_dict(), "metadata": extra}``, with
        ``metadata["patch_sampling"] = {"points": P, "neighbors": K}`` added from
        ``model.patch_sampling`` when it is not None.

    Raises:
        TypeError: if ``extra`` holds anything else, naming where (so that the failure happens
            now, not when the checkpoint is loaded).
        ValueError: if ``extra`` has a "patch_sampling" (the model's is written).
    """
    metadata = dict(extra or {})
    _check_plain(metadata, "extra")
    if SAMPLING_KEY in metadata:
        raise ValueError(
            f"save_checkpoint: expected no {SAMPLING_KEY!r} in extra (model.patch_sampling is "
            f"written there), got {metadata[SAMPLING_KEY]!r}"
        )
    if model.patch_sampling is not None:
        metadata[SAMPLING_KEY] = model.patch_sampling.to_dict()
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
