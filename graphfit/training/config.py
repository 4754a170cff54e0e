"""The configuration of a training run: :class:`TrainConfig`, its TOML files and overrides.

A :class:`TrainConfig` is usually read from a TOML file by :func:`load_train_config`, with
command-line overrides ``key=value`` parsed by :func:`parse_overrides`.

Example:
    >>> config = load_train_config("configs/small.toml", {"max_hours": 0.1})  # doctest: +SKIP
"""

import dataclasses
import math
import os
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Self

import torch

from graphfit.data.patches import PatchSampling
from graphfit.data.prepare import TRAIN_LIST, VALIDATION_LIST
from graphfit.losses import LossConfig
from graphfit.nn.config import GraphFitConfig, SerializableConfig
from graphfit.nn.precision import resolve_precision
from graphfit.training.averaging import check_decay
from graphfit.validation import check_bool, check_float, check_int

__all__ = [
    "LR_SCHEDULES",
    "MODEL_PRESETS",
    "PATCH_SUPPORTS",
    "RUN_CONTROL_FIELDS",
    "Interval",
    "TrainConfig",
    "apply_overrides",
    "load_train_config",
    "parse_overrides",
]

#: How a run chooses each shape's patches (``TrainConfig.patch_support``).
PATCH_SUPPORTS = ("fixed", "auto", "wide_when_noisy")

#: Model presets that a config may name (``model = "small"`` or ``[model] preset = "small"``).
MODEL_PRESETS = {
    "paper": GraphFitConfig.paper,
    "small": GraphFitConfig.small,
    "tiny": GraphFitConfig.tiny,
}
_PRESET_KEY = "preset"

#: TrainConfig fields that only steer how a run is executed, not the training it computes: a run
#: may be resumed with other values for these (every other field must match the saved config).
RUN_CONTROL_FIELDS = (
    "data_root",
    "out_dir",
    "num_threads",
    "device",
    "checkpoint_every",
    "validate_every",
    "max_hours",
    "max_steps",
    "precision",
    "compile",
    "weight_average_decay",
)

#: Learning-rate schedules: "step" (x lr_gamma at each of lr_milestones) or "cosine" (cosine
#: annealing to lr_min with warm restarts, SGDR).
LR_SCHEDULES = ("step", "cosine")

_OWNER = "TrainConfig"
# The paper's patches: 500 points from their 500 neighbours.
_PAPER_POINTS_PER_PATCH = 500


class Interval(NamedTuple):
    """How often something happens during training: every ``amount`` steps, epochs or minutes.

    Written in a config as an int (steps) or a string ``"<amount> <unit>"``, e.g. ``"500 steps"``,
    ``"2 epochs"``, ``"10 minutes"`` (also ``step``, ``epoch``, ``min``, ``minute``).
    """

    amount: int | float
    unit: str

    def __str__(self) -> str:
        amount = self.amount
        text = str(int(amount)) if float(amount).is_integer() else repr(float(amount))
        return f"{text} {self.unit}"


_INTERVAL_UNITS = {
    "step": "steps",
    "steps": "steps",
    "epoch": "epochs",
    "epochs": "epochs",
    "min": "minutes",
    "minute": "minutes",
    "minutes": "minutes",
}
_INTERVAL_PATTERN = re.compile(r"\s*([0-9.eE+-]+)\s*([A-Za-z]+)\s*")


def _parse_interval(name: str, value: Any) -> Interval:
    """Parses an interval field; raises naming the field and the value."""
    expected = (
        f"{_OWNER}: expected {name} as an int of steps or a string '<amount> steps|epochs|minutes'"
    )
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise TypeError(f"{expected}, got {value!r}")
    if isinstance(value, int):
        amount_text, unit = str(value), "steps"
    else:
        match = _INTERVAL_PATTERN.fullmatch(value)
        if match is None or match.group(2).lower() not in _INTERVAL_UNITS:
            raise ValueError(f"{expected}, got {name}={value!r}")
        amount_text, unit = match.group(1), _INTERVAL_UNITS[match.group(2).lower()]
    try:
        amount = float(amount_text)
    except ValueError:
        raise ValueError(f"{expected}, got {name}={value!r}") from None
    if unit == "minutes":
        if not (math.isfinite(amount) and amount > 0):
            raise ValueError(f"{_OWNER}: expected {name} of a finite > 0 minutes, got {value!r}")
        return Interval(amount, unit)
    if not amount.is_integer() or amount < 1:
        raise ValueError(
            f"{_OWNER}: expected {name} of a whole number >= 1 of {unit}, got {value!r}"
        )
    return Interval(int(amount), unit)


def _check_optional(name: str, value: Any, check) -> None:
    if value is not None:
        check(_OWNER, name, value)


def _check_text(name: str, value: Any) -> str:
    """Returns ``value`` (a str or path) as a non-empty str, or raises naming the field."""
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str):
        raise TypeError(f"{_OWNER}: expected {name} to be a str, got {value!r}")
    if not value.strip():
        raise ValueError(f"{_OWNER}: expected a non-empty {name}, got {name}={value!r}")
    return value


def _model_config(value: Any) -> GraphFitConfig:
    """A GraphFitConfig from a config, a preset name, or a dict (an optional ``preset`` key plus
    field overrides; without ``preset`` the defaults are those of the paper)."""
    if isinstance(value, GraphFitConfig):
        return value
    if isinstance(value, str):
        value = {_PRESET_KEY: value}
    if not isinstance(value, Mapping):
        raise TypeError(
            f"{_OWNER}: expected model to be a GraphFitConfig, a preset name or a dict, "
            f"got {value!r}"
        )
    fields = dict(value)
    preset = fields.pop(_PRESET_KEY, None)
    base: dict[str, Any] = {}
    if preset is not None:
        if preset not in MODEL_PRESETS:
            raise ValueError(
                f"{_OWNER}: expected model.preset in {sorted(MODEL_PRESETS)}, "
                f"got model.preset={preset!r}"
            )
        base = MODEL_PRESETS[preset]().to_dict()
    try:
        return GraphFitConfig.from_dict({**base, **fields})
    except (TypeError, ValueError) as err:
        raise type(err)(f"{_OWNER}: invalid model: {err}") from err


def _loss_config(value: Any) -> LossConfig:
    if isinstance(value, LossConfig):
        return value
    if not isinstance(value, Mapping):
        raise TypeError(f"{_OWNER}: expected loss to be a LossConfig or a dict, got {value!r}")
    try:
        return LossConfig.from_dict(dict(value))
    except (TypeError, ValueError) as err:
        raise type(err)(f"{_OWNER}: invalid loss: {err}") from err


@dataclass(frozen=True)
class TrainConfig(SerializableConfig):
    """Everything a training run needs; the defaults are the paper's schedule.

    Attributes:
        data_root: folder of a PCPNet-format dataset (see :mod:`graphfit.data.pcpnet`); shapes
            need ``.normals`` (the ground truth). Relative paths are relative to the current
            directory.
        out_dir: folder for checkpoints and logs, created if needed; nothing is written
            elsewhere.
        model: the network, a :class:`GraphFitConfig`; also accepted: a preset name of
            :data:`MODEL_PRESETS` or a dict ``{"preset": name, field: value, ...}`` (without
            ``preset``, unspecified fields take the paper's values).
        points_per_patch: P, points in every training and validation patch (the query first),
            at least the model's ``fewest_patch_points`` (k1 and the jet's coefficients).
            Paper: 500.
        patch_neighbors: K >= P, the nearest neighbours a patch is drawn from: the P points are
            those of distance ranks (j * K) // P, j = 0..P-1 (the query first), spread evenly
            over the K neighbours. None (the paper) means K = P. A larger K widens the patch's
            support at the same network cost, which helps under noise. K = P is kept as None.
            The run's checkpoints
            carry P and K (``metadata["patch_sampling"]``): the model's patches at inference
            for ``patch_neighbors="model"``.
        patch_support: "fixed" (the default): every training and validation shape has the
            patches above. "auto": each shape has the patches that inference chooses for it by
            default (:func:`graphfit.support.auto_patch_sampling` from the shape's noise level
            and P: 3P/4 points from 3P/4 neighbours on clean and unevenly sampled shapes, P from
            P under mild noise, P from 3P under more), so that the model trains on what it
            runs on; ``patch_neighbors`` is then only the checkpoint's record. A batch holds
            one patch size (see :class:`graphfit.data.sampler.PatchSampler`). Measured worse for the
            shipped model (``configs/campaign_auto.toml``, graphfit/pretrained/README.md).
            "wide_when_noisy": inference's choice only where it widens the support, P from 3P
            on the noisy shapes, and the patches above on all others: the noisy shapes train
            on what they run on while every patch keeps P points.
        loss: the loss weights (:class:`LossConfig`, or a dict of its fields).
        train_list: file name, inside ``data_root``, of the list of training shapes (an
            absolute path is used as it is).
        validation_list: the same for the list of validation shapes.
        batch_size: patches per step, >= 2 (BatchNorm needs more than one). Paper: 256.
        patches_per_shape: patches drawn per training shape per epoch; an epoch is
            ``ceil(shapes * patches_per_shape / batch_size)`` steps. Paper: 1000.
        epochs: length of the run. Paper: 600.
        learning_rate: Adam's initial learning rate. Paper: 1e-3.
        lr_milestones: fractions of the run, strictly increasing in (0, 1), at which the learning
            rate is multiplied by ``lr_gamma``; rounded to steps, so the schedule scales with
            the run's length. Paper: (1/3, 5/6) (epochs 200 and 500 of 600).
        lr_gamma: factor applied at each milestone, in (0, 1]. Paper: 0.1.
        lr_schedule: "step" (the milestones above, the paper's) or "cosine": cosine annealing
            from ``learning_rate`` to ``lr_min`` over cycles of ``lr_cycle_epochs`` epochs, each
            ``lr_cycle_mult`` times longer than the one before, restarting at
            ``learning_rate`` (SGDR; every cycle ends at a low rate, with weights worth
            shipping). The milestones are then unused.
        lr_cycle_epochs: epochs of the first cosine cycle; None: one cycle over the whole run.
        lr_cycle_mult: growth of each cosine cycle over the previous one, an int >= 1.
        lr_min: the rate at the end of each cosine cycle, >= 0.
        precision: arithmetic of the network's products in the forward pass: "auto" (the
            default: bfloat16 autocast where the CPU multiplies bfloat16 natively, float32
            elsewhere), "float32" or "bfloat16". The weights, the loss, the jet fit and the
            optimizer stay in float32. A run may be resumed with another precision.
        compile: train through ``torch.compile(model)`` (default True): TorchInductor fuses
            the BatchNorms, activations, gathers and poolings around the matrix products into
            generated loops, forward and backward, about twice the eager speed on CPUs; the
            first step pays the compilation (a minute or two, cached on disk afterwards).
            Validation runs the model uncompiled (eval mode, the fused inference kernels).
        seed: seeds the model's initialisation and the training patch sampler (independent
            streams).
        num_threads: torch intra-op threads during the run (restored afterwards); None leaves
            the current setting.
        device: torch device of the model, e.g. "cpu", "cuda", "cuda:1".
        checkpoint_every: how often ``last.pt`` and ``last_state.pt`` are written, an
            :class:`Interval` (int steps or "N steps|epochs|minutes"). A checkpoint is also
            written at the end.
        validate_every: how often the model is validated (and ``best.pt`` updated), an
            :class:`Interval`. Also done at the end.
        validation_patches: size of the fixed validation set, spread equally over the
            validation shapes, centred on their evaluation points (``.pidx``) where given.
        validation_seed: seeds the choice of the validation patches (independent of ``seed``,
            so runs with different seeds are validated on the same patches).
        max_hours: wall-clock budget of one call to :func:`train`; when it is spent, the run
            stops after the current step, validates and checkpoints. None: no limit.
        max_steps: stop (validate, checkpoint) once this many steps are done in total, without
            changing the schedule, which still spans ``epochs``. None: run to the end.
        weight_average_decay: None (the default) or a decay in [0, 1): the run also keeps a
            running average of the weights and BatchNorm statistics it trains
            (:class:`graphfit.training.averaging.WeightAverage`; 0.999 averages about the last
            1,000 steps), validates it next to them (``average_rmse_deg``, ``average_pgp5``,
            ``average_pgp10`` in the validation history), writes it as ``average.pt`` with every
            checkpoint and keeps it in ``last_state.pt``. Training itself is unchanged, so a run
            may be resumed with averaging turned on, off or to another decay. A run resumed from
            a checkpoint (``last.pt``) or from a state without an average starts a new one with
            its first step; one resumed with averaging off leaves an earlier ``average.pt`` as
            it was (its metadata's ``step`` says when it was written).
        init_checkpoint: a checkpoint of :func:`graphfit.nn.save_checkpoint` (e.g. the shipped
            ``graphfit/pretrained/graphfit_small.pt``) whose weights, BatchNorm statistics
            included, replace the random initialisation: the run fine-tunes that model with
            this config's schedule. Its model config must equal ``model`` (the architecture;
            its patch sampling may differ from this run's). None: start from the seeded random
            initialisation. A resumed run does not read it (its weights are the resumed ones).

    Raises:
        TypeError, ValueError: at construction, naming the field and the value.
    """

    data_root: str
    out_dir: str
    model: GraphFitConfig = field(default_factory=GraphFitConfig.paper)
    points_per_patch: int = _PAPER_POINTS_PER_PATCH
    patch_neighbors: int | None = None
    patch_support: str = "fixed"
    loss: LossConfig = field(default_factory=LossConfig)
    train_list: str = TRAIN_LIST
    validation_list: str = VALIDATION_LIST
    batch_size: int = 256
    patches_per_shape: int = 1000
    epochs: int = 600
    learning_rate: float = 1e-3
    lr_milestones: tuple[float, ...] = (1 / 3, 5 / 6)
    lr_gamma: float = 0.1
    lr_schedule: str = "step"
    lr_cycle_epochs: int | None = None
    lr_cycle_mult: int = 2
    lr_min: float = 0.0
    precision: str = "auto"
    compile: bool = True
    seed: int = 0
    num_threads: int | None = None
    device: str = "cpu"
    checkpoint_every: str = "10 minutes"
    validate_every: str = "1 epochs"
    validation_patches: int = 1000
    validation_seed: int = 0
    max_hours: float | None = None
    max_steps: int | None = None
    weight_average_decay: float | None = None
    init_checkpoint: str | None = None

    def __post_init__(self) -> None:
        set_field = object.__setattr__  # frozen: normalise values in place
        for name in ("data_root", "out_dir", "train_list", "validation_list"):
            set_field(self, name, _check_text(name, getattr(self, name)))
        if self.init_checkpoint is not None:
            set_field(self, "init_checkpoint", _check_text("init_checkpoint", self.init_checkpoint))
        set_field(self, "model", _model_config(self.model))
        PatchSampling.checked(self.points_per_patch, self.patch_neighbors, _OWNER)
        if self.patch_neighbors == self.points_per_patch:  # K = P, written None
            set_field(self, "patch_neighbors", None)
        self.model.check_patch_points(self.points_per_patch, _OWNER)
        if self.patch_support not in PATCH_SUPPORTS:
            raise ValueError(
                f"{_OWNER}: expected patch_support in {PATCH_SUPPORTS}, got {self.patch_support!r}"
            )
        set_field(self, "loss", _loss_config(self.loss))
        check_int(_OWNER, "batch_size", self.batch_size, 2)
        for name in ("patches_per_shape", "epochs", "validation_patches"):
            check_int(_OWNER, name, getattr(self, name), 1)
        for name in ("seed", "validation_seed"):
            check_int(_OWNER, name, getattr(self, name), 0)
        check_float(_OWNER, "learning_rate", self.learning_rate, positive=True)
        check_float(_OWNER, "lr_gamma", self.lr_gamma, positive=True, at_most=1)
        set_field(self, "lr_milestones", self._checked_milestones())
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"{_OWNER}: expected lr_schedule in {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        _check_optional(
            "lr_cycle_epochs", self.lr_cycle_epochs, lambda o, n, v: check_int(o, n, v, 1)
        )
        check_int(_OWNER, "lr_cycle_mult", self.lr_cycle_mult, 1)
        check_float(_OWNER, "lr_min", self.lr_min, positive=False)
        resolve_precision(_OWNER, self.precision)
        check_bool(_OWNER, "compile", self.compile)
        _check_optional("num_threads", self.num_threads, lambda o, n, v: check_int(o, n, v, 1))
        _check_optional("max_steps", self.max_steps, lambda o, n, v: check_int(o, n, v, 1))
        _check_optional(
            "max_hours", self.max_hours, lambda o, n, v: check_float(o, n, v, positive=True)
        )
        set_field(self, "device", self._checked_device())
        _check_optional("weight_average_decay", self.weight_average_decay, check_decay)
        for name in ("checkpoint_every", "validate_every"):
            set_field(self, name, str(_parse_interval(name, getattr(self, name))))

    def _checked_milestones(self) -> tuple[float, ...]:
        value = self.lr_milestones
        if not isinstance(value, tuple | list) or any(
            isinstance(m, bool) or not isinstance(m, int | float) for m in value
        ):
            raise TypeError(
                f"{_OWNER}: expected lr_milestones to be a list of numbers, got {value!r}"
            )
        milestones = tuple(float(m) for m in value)
        if any(not 0 < m < 1 for m in milestones):
            raise ValueError(
                f"{_OWNER}: expected lr_milestones as fractions of the run in (0, 1), "
                f"got lr_milestones={milestones}"
            )
        if any(b <= a for a, b in zip(milestones, milestones[1:], strict=False)):
            raise ValueError(
                f"{_OWNER}: expected strictly increasing lr_milestones, "
                f"got lr_milestones={milestones}"
            )
        return milestones

    def _checked_device(self) -> str:
        if not isinstance(self.device, str | torch.device):
            raise TypeError(f"{_OWNER}: expected device to be a str, got {self.device!r}")
        try:
            return str(torch.device(self.device))
        except (RuntimeError, ValueError):
            raise ValueError(
                f"{_OWNER}: expected a torch device such as 'cpu' or 'cuda', "
                f"got device={self.device!r}"
            ) from None

    @property
    def sampling(self) -> PatchSampling:
        """The run's patches: ``points_per_patch`` points from ``patch_neighbors`` (K = P for
        None)."""
        return PatchSampling.checked(self.points_per_patch, self.patch_neighbors, _OWNER)

    @property
    def checkpoint_interval(self) -> Interval:
        """``checkpoint_every`` parsed."""
        return _parse_interval("checkpoint_every", self.checkpoint_every)

    @property
    def validation_interval(self) -> Interval:
        """``validate_every`` parsed."""
        return _parse_interval("validate_every", self.validate_every)

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain data (``model`` and ``loss`` as dicts of all their fields)."""
        data = super().to_dict()
        data["model"] = self.model.to_dict()
        data["loss"] = self.loss.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Builds a config from a dict such as :meth:`to_dict` returns or a TOML file holds.

        A model dict written before the model config held the architecture only (every saved
        run until then: ``model.points_per_patch``, ``model.patch_neighbors``,
        ``model.use_reference_ops``) gives its patch sampling to ``points_per_patch`` and
        ``patch_neighbors``; its ``use_reference_ops`` is dropped (the operators are not part
        of a run).

        Raises:
            ValueError: for a missing ``data_root`` or ``out_dir``, or an unknown key (the
                message lists the valid ones), a model dict with a sampling that disagrees with
                the top-level one or a ``patch_neighbors`` without ``points_per_patch``; the
                constructor's errors for invalid values.
        """
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        required = [name for name in required if name not in ("model", "loss")]
        missing = [name for name in required if name not in data]
        if missing:
            raise ValueError(f"{cls.__name__}.from_dict: missing required keys {missing}")
        return super().from_dict(_sampling_out_of_the_model(data))


def _sampling_out_of_the_model(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with an old model dict's patch sampling moved to the top-level fields."""
    data = dict(data)
    model = data.get("model")
    if not isinstance(model, Mapping):
        return data
    architecture, sampling = GraphFitConfig.split_legacy(dict(model), f"{_OWNER}: model")
    data["model"] = architecture
    if sampling is None:
        return data
    if "points_per_patch" in data or "patch_neighbors" in data:
        given = PatchSampling.checked(
            data.get("points_per_patch", _PAPER_POINTS_PER_PATCH),
            data.get("patch_neighbors"),
            _OWNER,
        )
        if given != sampling:
            raise ValueError(
                f"{_OWNER}: expected the model's old patch sampling {tuple(sampling)} to agree "
                f"with points_per_patch and patch_neighbors, got {tuple(given)}"
            )
    data["points_per_patch"], data["patch_neighbors"] = sampling
    return data


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Parses command-line overrides ``key=value`` into a dict for :func:`load_train_config`.

    A value is read as a TOML value (``64``, ``0.5``, ``true``, ``[0.5, 0.9]``, ``"text"``) and,
    where it is not valid TOML, kept as the text itself (``device=cuda``,
    ``checkpoint_every=5 minutes``).

    Args:
        items: strings ``dotted.key=value``, e.g. ``["batch_size=32", "model.jet_order=2"]``.

    Returns:
        dotted key -> value, later items winning.

    Raises:
        ValueError: an item without ``=`` or with an empty key.
    """
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"expected an override 'key=value', got {item!r}")
        try:
            value = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        overrides[key.strip()] = value
    return overrides


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Returns a copy of the config dict ``data`` with dotted-key overrides applied.

    ``"batch_size"`` sets a field; ``"model.k1"`` or ``"loss.lambda_consistency"`` sets a field
    of the nested table (``"model.preset"`` picks a preset; a model given as a preset name
    becomes ``{"preset": name}`` first).

    Raises:
        ValueError: for a key that names no TrainConfig field, or that is nested other than
            one level below ``model`` or ``loss`` (the message lists the valid keys).
    """
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    result = {
        key: dict(value) if isinstance(value, Mapping) else value for key, value in data.items()
    }
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head not in names or (rest and (head not in ("model", "loss") or "." in rest)):
            raise ValueError(
                f"unknown override key {key!r}; valid keys are {names}, 'model.<field>' "
                "(or 'model.preset') and 'loss.<field>'"
            )
        if not rest:
            result[head] = value
            continue
        table = result.get(head, {})
        if isinstance(table, str):
            table = {_PRESET_KEY: table}
        if not isinstance(table, Mapping):
            table = table.to_dict()  # a GraphFitConfig / LossConfig object
        result[head] = {**table, rest: value}
    return result


def load_train_config(
    path: str | os.PathLike[str], overrides: Mapping[str, Any] | None = None
) -> TrainConfig:
    """Reads a :class:`TrainConfig` from a TOML file, with optional overrides.

    The file's top-level keys are the TrainConfig fields; ``[model]`` and ``[loss]`` are tables
    (``model`` may also be a preset name). See ``configs/*.toml``.

    Args:
        path: the TOML file.
        overrides: dotted key -> value (see :func:`apply_overrides`; :func:`parse_overrides`
            makes them from ``key=value`` strings), applied over the file's values.

    Returns:
        the validated config.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: invalid TOML, an unknown key in the file or in ``overrides``, a missing
            required key; TypeError or ValueError for invalid values. Messages start with the
            file's path.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: invalid TOML: {err}") from err
    try:
        if overrides:
            data = apply_overrides(data, overrides)
        return TrainConfig.from_dict(data)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{path}: {err}") from err
