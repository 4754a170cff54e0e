"""The GraphFit model configuration: a frozen, validated, serialisable dataclass with presets,
and :class:`PatchSampling`, how patches are drawn.

Every size of the network is a field of :class:`GraphFitConfig`, so a checkpoint's
``config.to_dict()`` is enough to rebuild the model that produced its ``state_dict``; the config
holds the architecture only. The loss weights are :class:`graphfit.losses.LossConfig`, beside
the loss, and the patch sampling a model is trained with (P points from K neighbours) is the
training run's (``TrainConfig``) and the checkpoint's metadata: neither changes the parameters,
so neither identifies a checkpoint's architecture. The network runs on patches of any P of at
least :attr:`GraphFitConfig.fewest_patch_points`.
"""

import dataclasses
from dataclasses import dataclass
from typing import Any, Self

from graphfit.data.patches import PatchSampling
from graphfit.ops import MAX_JET_ORDER, MIN_JET_ORDER, jet_coefficient_count
from graphfit.validation import check_bool, check_float, check_int

__all__ = ["LEGACY_MODEL_FIELDS", "GraphFitConfig", "SerializableConfig"]

#: Fields that model config dicts written before the config held the architecture only carry
#: (every checkpoint and training state until then): the patch sampling (P and K, None for
#: K = P) and the switch to the reference operators (now ``GraphFit(config,
#: reference_ops=True)``). :func:`GraphFitConfig.split_legacy` reads them.
LEGACY_MODEL_FIELDS = ("points_per_patch", "patch_neighbors", "use_reference_ops")


class SerializableConfig:
    """Mixin for frozen config dataclasses: conversion to and from plain dicts.

    The dict holds only str, int, float, bool and lists, so it can be written to JSON/TOML or
    saved in a checkpoint that ``torch.load(..., weights_only=True)`` reads back.
    """

    def to_dict(self) -> dict[str, Any]:
        """Returns the fields as a plain dict, tuples written as lists."""
        return {
            field.name: _to_plain(getattr(self, field.name)) for field in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Builds a config from a dict such as the one :meth:`to_dict` returns.

        Args:
            data: field name -> value. Missing fields take their defaults; lists become tuples.

        Raises:
            ValueError: if ``data`` has a key that is not a field (the message lists the valid
                ones); the constructor's TypeError or ValueError for an invalid value.
        """
        names = [field.name for field in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(
                f"{cls.__name__}.from_dict: unknown keys {unknown}; valid keys are {names}"
            )
        return cls(**{key: tuple(v) if isinstance(v, list) else v for key, v in data.items()})


def _to_plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _check_widths(owner: str, name: str, value: Any, *, allow_empty: bool) -> tuple[int, ...]:
    """Returns ``value`` as a tuple of positive ints, or raises naming the field and value."""
    if not isinstance(value, tuple | list):
        raise TypeError(f"{owner}: expected {name} to be a tuple of ints, got {value!r}")
    widths = tuple(value)
    if not widths and not allow_empty:
        raise ValueError(f"{owner}: expected a non-empty {name}, got {name}={widths}")
    if any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in widths):
        raise ValueError(f"{owner}: expected {name} of positive ints, got {name}={widths}")
    return widths


@dataclass(frozen=True)
class GraphFitConfig(SerializableConfig):
    """Every size and switch of the GraphFit network (Li et al., ECCV 2022).

    The defaults are the released configuration (:meth:`paper`). Layer by layer, with
    ``C1 = point_widths[-1]`` and ``C2 = block2_width``::

        A1 input transform   points 3 -> stn_conv_widths -> max -> stn_fc_widths -> quaternion
        point convs          3 -> point_widths                       (BN + ReLU)
        graph block 1        C1 channels, EdgeConv at k1 and k2, adaptive gate
        A2 feature transform C1 -> stn_conv_widths -> max -> stn_fc_widths -> C1 x C1 matrix
        conv                 C1 -> C2; graph block 2 at C2; conv C2 -> last_point_width
        global feature       (C1 + C2 + last_point_width) -> global_width (BN), max over points
        head                 (global_width + C1 + C2 + last_point_width) -> head_widths
                             -> weight (1) and offset (3) per point
        jet fit              order jet_order on the A1-rotated points plus offsets

    The patches are not part of it: the network runs on any P >= :attr:`fewest_patch_points`
    points per patch (every layer is shared over the points, the graphs are kNN graphs and the
    poolings are maxima and means over the points), and the sampling a model was trained with
    is the training run's (:class:`PatchSampling`, in the checkpoint's metadata).

    Attributes:
        jet_order: order n of the fitted jet, in [1, 4]. Default 3.
        k1: neighbours (the point itself included) of the large-scale EdgeConv branch.
        k2: neighbours of the small-scale branch, k2 <= k1: the first k2 of the k1 graph.
        point_widths: output widths of the point convs applied to the (rotated) points.
        block2_width: width of the conv before the second graph block, and of that block.
        last_point_width: width of the conv after the second graph block.
        global_width: width of the per-patch global feature (max over points).
        head_widths: widths of the per-point head convs before the weight and offset outputs.
        stn_conv_widths: point conv widths of both spatial transformers (A1 and A2).
        stn_fc_widths: fully connected widths of both spatial transformers.
        gate_reduction: the adaptive gate's bottleneck is C // gate_reduction channels.
        use_input_transform: predict A1 (a rotation, from a quaternion) and fit in its frame.
        use_feature_transform: predict A2 (C1 x C1) and apply it to the block-1 features.
        use_offsets: predict per-point offsets (AdaFit); off, the offsets are zero.
        weight_floor: smallest point weight: weights = weight_floor + sigmoid(logit).

    Raises:
        TypeError, ValueError: at construction, naming the field and the value, for a wrong
            type, a non-positive width, a jet order outside [1, 4], k2 > k1, a block width
            smaller than gate_reduction, or a weight_floor that is not finite and > 0.
    """

    jet_order: int = 3
    k1: int = 40
    k2: int = 20
    point_widths: tuple[int, ...] = (64, 64)
    block2_width: int = 128
    last_point_width: int = 256
    global_width: int = 1024
    head_widths: tuple[int, ...] = (512, 256, 128)
    stn_conv_widths: tuple[int, ...] = (64, 128, 1024)
    stn_fc_widths: tuple[int, ...] = (512, 256)
    gate_reduction: int = 8
    use_input_transform: bool = True
    use_feature_transform: bool = True
    use_offsets: bool = True
    weight_floor: float = 0.01

    def __post_init__(self) -> None:
        owner = type(self).__name__
        for name in ("point_widths", "head_widths", "stn_conv_widths", "stn_fc_widths"):
            widths = _check_widths(
                owner, name, getattr(self, name), allow_empty=name == "stn_fc_widths"
            )
            object.__setattr__(self, name, widths)  # frozen: normalise lists to tuples
        for name in ("block2_width", "last_point_width", "global_width", "gate_reduction"):
            check_int(owner, name, getattr(self, name), 1)
        for name in ("use_input_transform", "use_feature_transform", "use_offsets"):
            check_bool(owner, name, getattr(self, name))
        check_float(owner, "weight_floor", self.weight_floor, positive=True)

        check_int(owner, "jet_order", self.jet_order, MIN_JET_ORDER)
        if self.jet_order > MAX_JET_ORDER:
            raise ValueError(
                f"{owner}: expected jet_order in [{MIN_JET_ORDER}, {MAX_JET_ORDER}], "
                f"got jet_order={self.jet_order}"
            )
        check_int(owner, "k2", self.k2, 1)
        check_int(owner, "k1", self.k1, 1)
        if self.k2 > self.k1:
            raise ValueError(f"{owner}: expected k2 <= k1 = {self.k1}, got k2={self.k2}")
        for name, width in (
            ("point_widths[-1]", self.point_widths[-1]),
            ("block2_width", self.block2_width),
        ):
            if width < self.gate_reduction:
                raise ValueError(
                    f"{owner}: expected graph block widths >= gate_reduction = "
                    f"{self.gate_reduction}, got {name}={width}"
                )

    @property
    def fewest_patch_points(self) -> int:
        """The fewest points P a patch may have: the k1 feature graph and the jet's
        coefficients need that many (20 for the small preset, 40 for the paper's)."""
        return max(self.k1, jet_coefficient_count(self.jet_order))

    def check_patch_points(self, points: int, owner: str) -> None:
        """Raises ValueError (starting with ``owner``) unless ``points`` >= fewest_patch_points,
        naming the value and what needs it."""
        if points < self.fewest_patch_points:
            raise ValueError(
                f"{owner}: expected patches of at least {self.fewest_patch_points} points (k1 = "
                f"{self.k1} and the {jet_coefficient_count(self.jet_order)} coefficients of an "
                f"order-{self.jet_order} jet), got points_per_patch={points}"
            )

    @classmethod
    def split_legacy(
        cls, data: dict[str, Any], owner: str
    ) -> tuple[dict[str, Any], "PatchSampling | None"]:
        """A model config dict with the fields of :data:`LEGACY_MODEL_FIELDS` taken out.

        Args:
            data: a config dict, as written now or before (with ``points_per_patch``, and
                possibly ``patch_neighbors`` and ``use_reference_ops``).
            owner: the name that starts the error messages.

        Returns:
            The dict of the architecture's fields, and the :class:`PatchSampling` of the old
            fields (``points_per_patch``, ``patch_neighbors``; None if there were none). An old
            ``use_reference_ops`` is dropped: the operators are chosen when the model is built.

        Raises:
            TypeError, ValueError: for an invalid old sampling, naming it; ValueError for a
                ``patch_neighbors`` without ``points_per_patch`` (its P would be a guess).
        """
        data = dict(data)
        legacy = {name: data.pop(name) for name in LEGACY_MODEL_FIELDS if name in data}
        legacy.pop("use_reference_ops", None)
        if not legacy:
            return data, None
        if "points_per_patch" not in legacy:
            raise ValueError(
                f"{owner}: expected the patch sampling apart from the model's architecture, got "
                f"patch_neighbors={legacy['patch_neighbors']!r} in the model config "
                "(points_per_patch and patch_neighbors are fields of the training run)"
            )
        sampling = PatchSampling.checked(
            legacy["points_per_patch"], legacy.get("patch_neighbors"), owner
        )
        return data, sampling

    @classmethod
    def paper(cls) -> Self:
        """The released GraphFit configuration: k1 = 40, k2 = 20, order-3 jet (trained on
        500-point patches, ``configs/paper.toml``).

        4,259,336 parameters (the reference code's count; A2 alone is 44% of it) and 2.93 GFLOP
        per 500-point patch forward (5.79 with the EdgeConv written out; see the FLOP note in
        :meth:`small`).
        """
        return cls()

    @classmethod
    def small(cls) -> Self:
        """Half the released widths and neighbourhoods, for training on CPU cores at 128 points.

        k1 = 20, k2 = 10 (the graph blocks scale with k). 939,528 parameters and 0.136 GFLOP per
        128-point patch forward (0.224 with the EdgeConv written out). ``configs/small.toml``
        draws its 128 points from the 256 nearest neighbours, so that the patch spans the
        support of the paper's 256-point model at half its cost. The shipped model was trained
        from this preset, then fine-tuned to 160 neighbours, which measured better on clean and
        unevenly sampled data (graphfit/pretrained/README.md).

        FLOPs (all presets) are those of torch.utils.flop_counter.FlopCounterMode on one patch,
        2 per multiply-add of the matrix products, for the model as it runs for inference
        (``GraphFit.for_inference()``, on the C++ operators): the first conv of each EdgeConv
        and of the head split into per-point (per-patch for the head's global feature) maps
        (see MultiScaleGraphLayer and GraphFit._head), the per-edge products of
        ``edge_mlp_max`` counted like ``torch.mm``. They leave out the kNN and jet operators
        (the feature kNN adds 2 P^2 (C1 + C2), 0.09 GFLOP for :meth:`paper`; the jet fit much
        less) and elementwise work (BatchNorm, activations, gathers).
        """
        return cls(
            k1=20,
            k2=10,
            point_widths=(32, 32),
            block2_width=64,
            last_point_width=128,
            global_width=512,
            head_widths=(256, 128, 64),
            stn_conv_widths=(32, 64, 512),
            stn_fc_widths=(256, 128),
        )

    @classmethod
    def tiny(cls) -> Self:
        """Narrow layers, for tests (on 32-point patches): 22,120 parameters, 1.7 MFLOP per
        32-point patch."""
        return cls(
            k1=12,
            k2=6,
            point_widths=(16, 16),
            block2_width=16,
            last_point_width=32,
            global_width=64,
            head_widths=(32, 16),
            stn_conv_widths=(16, 32),
            stn_fc_widths=(16,),
        )
