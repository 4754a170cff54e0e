"""Training GraphFit as a library function, and the dataset preparation it trains on.

:func:`train` runs the paper's recipe (Adam, lr 1e-3, lr x0.1 at 1/3 and 5/6 of the run,
:func:`graphfit.losses.graphfit_loss`, random patches drawn equally from every training shape) from
a :class:`TrainConfig`, usually read from a TOML file by :func:`load_train_config`. Everything it
writes goes into ``config.out_dir``:

- ``last.pt`` / ``best.pt``: model checkpoints (:func:`graphfit.nn.save_checkpoint`), the latest
  and the one with the lowest validation RMSE; ``GraphFit.from_checkpoint`` loads either.
- ``last_state.pt``: what ``train(config, resume=...)`` needs to continue exactly (weights,
  optimizer, scheduler, sampler generator, counters), readable with ``weights_only=True``.
- ``train_log.csv``: one row per step (loss terms, lr, seconds).
- ``config.json``: the :class:`TrainConfig` of the run.

:func:`prepare_dataset` turns a folder of meshes into a PCPNet-format dataset with the shape lists
``train.txt`` and ``validation.txt`` that a :class:`TrainConfig` names.

Example:
    >>> info = prepare_dataset("meshes/", "data/pcpnet", ["bull", "hand"])  # doctest: +SKIP
    >>> config = load_train_config("configs/small.toml", {"max_hours": 0.1})  # doctest: +SKIP
    >>> checkpoint = train(config)  # doctest: +SKIP
"""

import csv
import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import threading
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Self

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from graphfit._version import __version__ as graphfit_version
from graphfit.data.meshes import SETTINGS
from graphfit.data.patches import make_patches, to_patch_frame
from graphfit.data.pcpnet import (
    generate_dataset,
    read_shape,
    read_shape_list,
    shape_name,
    write_shape_list,
)
from graphfit.losses import graphfit_loss
from graphfit.metrics import PGP_THRESHOLDS_DEG, angle_errors_deg
from graphfit.nn.config import (
    GraphFitConfig,
    LossConfig,
    SerializableConfig,
    _check_float,
    _check_int,
)
from graphfit.nn.model import GraphFit, save_checkpoint
from graphfit.nn.precision import autocast_for, resolve_precision
from graphfit.ops import KDTree

__all__ = [
    "BEST_CHECKPOINT",
    "LAST_CHECKPOINT",
    "LOG_FILE",
    "MESH_EXTENSIONS",
    "MODEL_PRESETS",
    "LR_SCHEDULES",
    "RUN_CONTROL_FIELDS",
    "STATE_FILE",
    "TRAINING_SETTINGS",
    "Interval",
    "PatchBatch",
    "PatchSampler",
    "RunLength",
    "TrainConfig",
    "apply_overrides",
    "load_train_config",
    "parse_overrides",
    "prepare_dataset",
    "run_length",
    "train",
    "training_step",
    "validate",
    "write_split_lists",
]

#: Files that :func:`train` writes inside ``out_dir``.
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
STATE_FILE = "last_state.pt"
LOG_FILE = "train_log.csv"
CONFIG_FILE = "config.json"

#: Model presets that a config may name (``model = "small"`` or ``[model] preset = "small"``).
MODEL_PRESETS = {
    "paper": GraphFitConfig.paper,
    "small": GraphFitConfig.small,
    "tiny": GraphFitConfig.tiny,
}
_PRESET_KEY = "preset"

#: Model fields that a fine-tuning run (``init_checkpoint``) may change: they pick the points of
#: a patch, or the operators the model runs on, but not the network's parameters.
_FINE_TUNABLE_MODEL_FIELDS = ("points_per_patch", "patch_neighbors", "use_reference_ops")

#: TrainConfig fields that only steer how a run is executed, not what it computes: a run may be
#: resumed with other values for these (every other field must match the saved config).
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
)

#: The settings of the training shapes: all six benchmark settings. PCPNet trains on clean and
#: noisy shapes only; the density variants (gradient, striped) are where a model trained so lost
#: to the classical estimators, so they are trained on too.
TRAINING_SETTINGS = SETTINGS

#: Learning-rate schedules: "step" (x lr_gamma at each of lr_milestones) or "cosine" (cosine
#: annealing to lr_min with warm restarts, SGDR).
LR_SCHEDULES = ("step", "cosine")

#: Mesh file types that :func:`prepare_dataset` picks up from a folder.
MESH_EXTENSIONS = (".off", ".ply", ".obj", ".stl")
_TRAIN_LIST = "train.txt"
_VALIDATION_LIST = "validation.txt"
_MANIFEST = "dataset.json"

_STATE_FORMAT_VERSION = 1
_OWNER = "TrainConfig"
# Independent random streams derived from TrainConfig.seed, one per use.
_MODEL_SEED_TAG = 0
_SAMPLER_SEED_TAG = 1
_SECONDS_PER_MINUTE = 60.0
_SECONDS_PER_HOUR = 3600.0
# Smoothing of the patches/s figure shown in the progress bar (exponential moving average).
_RATE_SMOOTHING = 0.9
_GIT_TIMEOUT_S = 5.0
_LOG_COLUMNS = (
    "step",
    "epoch",
    "lr",
    "loss",
    "normal",
    "consistency",
    "input_transform",
    "feature_transform",
    "seconds",
)


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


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
        init_checkpoint: a checkpoint of :func:`graphfit.nn.save_checkpoint` (e.g. the shipped
            ``graphfit/pretrained/graphfit_small.pt``) whose weights, BatchNorm statistics
            included, replace the random initialisation: the run fine-tunes that model with
            this config's schedule. Its model config must equal ``model`` except in the patch
            sampling fields (``points_per_patch``, ``patch_neighbors``) and
            ``use_reference_ops``, which do not change the parameters. None: start from
            the seeded random initialisation.

    Raises:
        TypeError, ValueError: at construction, naming the field and the value.
    """

    data_root: str
    out_dir: str
    model: GraphFitConfig = field(default_factory=GraphFitConfig.paper)
    loss: LossConfig = field(default_factory=LossConfig)
    train_list: str = _TRAIN_LIST
    validation_list: str = _VALIDATION_LIST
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
    init_checkpoint: str | None = None

    def __post_init__(self) -> None:
        set_field = object.__setattr__  # frozen: normalise values in place
        for name in ("data_root", "out_dir", "train_list", "validation_list"):
            set_field(self, name, _check_text(name, getattr(self, name)))
        if self.init_checkpoint is not None:
            set_field(self, "init_checkpoint", _check_text("init_checkpoint", self.init_checkpoint))
        set_field(self, "model", _model_config(self.model))
        set_field(self, "loss", _loss_config(self.loss))
        _check_int(_OWNER, "batch_size", self.batch_size, 2)
        for name in ("patches_per_shape", "epochs", "validation_patches"):
            _check_int(_OWNER, name, getattr(self, name), 1)
        for name in ("seed", "validation_seed"):
            _check_int(_OWNER, name, getattr(self, name), 0)
        _check_float(_OWNER, "learning_rate", self.learning_rate, positive=True)
        _check_float(_OWNER, "lr_gamma", self.lr_gamma, positive=True)
        if self.lr_gamma > 1:
            raise ValueError(f"{_OWNER}: expected lr_gamma <= 1, got lr_gamma={self.lr_gamma}")
        set_field(self, "lr_milestones", self._checked_milestones())
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"{_OWNER}: expected lr_schedule in {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        _check_optional(
            "lr_cycle_epochs", self.lr_cycle_epochs, lambda o, n, v: _check_int(o, n, v, 1)
        )
        _check_int(_OWNER, "lr_cycle_mult", self.lr_cycle_mult, 1)
        _check_float(_OWNER, "lr_min", self.lr_min, positive=False)
        resolve_precision(_OWNER, self.precision)
        if not isinstance(self.compile, bool):
            raise TypeError(f"{_OWNER}: expected compile to be a bool, got {self.compile!r}")
        _check_optional("num_threads", self.num_threads, lambda o, n, v: _check_int(o, n, v, 1))
        _check_optional("max_steps", self.max_steps, lambda o, n, v: _check_int(o, n, v, 1))
        _check_optional(
            "max_hours", self.max_hours, lambda o, n, v: _check_float(o, n, v, positive=True)
        )
        set_field(self, "device", self._checked_device())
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

        Raises:
            ValueError: for a missing ``data_root`` or ``out_dir``, or an unknown key (the
                message lists the valid ones); the constructor's errors for invalid values.
        """
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        required = [name for name in required if name not in ("model", "loss")]
        missing = [name for name in required if name not in data]
        if missing:
            raise ValueError(f"{cls.__name__}.from_dict: missing required keys {missing}")
        return super().from_dict(data)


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


# ---------------------------------------------------------------------------------------------
# Patches
# ---------------------------------------------------------------------------------------------


class PatchBatch(NamedTuple):
    """Model inputs and ground truth for B patches, all in each patch's frame.

    Attributes:
        points: (B, P, 3) float32 patch points (see :func:`graphfit.data.make_patches`).
        gt_normal: (B, 3) float32 ground-truth normal of the query point, in the patch frame.
        gt_neighbor_normals: (B, P, 3) float32 ground-truth normals of the patch points.
        rotation: (B, 3, 3) float32 patch frames: world vector = rotation @ patch vector.
        shape_index: (B,) int64 index of the patch's shape in the sampler's list.
        point_index: (B,) int64 index of the query point in its shape.
    """

    points: Tensor
    gt_normal: Tensor
    gt_neighbor_normals: Tensor
    rotation: Tensor
    shape_index: Tensor
    point_index: Tensor

    def to(self, device: torch.device | str) -> "PatchBatch":
        """The batch with every tensor on ``device``."""
        return PatchBatch(*(tensor.to(device) for tensor in self))


class PatchSampler:
    """Random training patches from a list of PCPNet shapes, driven by an explicit generator.

    The shapes are read once and a float32 :class:`graphfit.ops.KDTree` is built per shape once.
    Each patch is a uniformly random (shape, point) pair, so every shape gets the same number of
    patches on average (as in the paper); the patch is made by
    :func:`graphfit.data.make_patches` exactly as at inference.

    Args:
        root: the dataset folder.
        names: shape names in ``root`` (at least one); each shape needs normals and at least
            ``model_config.neighbors_per_patch`` points.
        model_config: gives ``points_per_patch`` (P) and ``neighbors_per_patch`` (K).
        generator: a CPU ``torch.Generator``, the only source of randomness; its state is the
            sampler's state.

    Raises:
        TypeError: ``generator`` is not a CPU torch.Generator.
        ValueError: no names, a shape without normals, or with fewer than K points; the reader's
            errors for missing or malformed files.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        names: Sequence[str],
        model_config: GraphFitConfig,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
            raise TypeError(f"PatchSampler: expected a CPU torch.Generator, got {generator!r}")
        if not names:
            raise ValueError("PatchSampler: expected at least one shape name, got none")
        self.names = list(names)
        self.generator = generator
        self.points_per_patch = model_config.points_per_patch
        self.neighbors = model_config.neighbors_per_patch
        self._trees: list[KDTree] = []
        normals: list[Tensor] = []
        self._eval_indices: list[Tensor | None] = []
        for name in self.names:
            shape = read_shape(root, name)
            if shape.normals is None:
                raise ValueError(
                    f"PatchSampler: shape {name!r} in {root} has no normals ({name}.normals), "
                    "which training needs as ground truth"
                )
            if len(shape.points) < self.neighbors:
                raise ValueError(
                    f"PatchSampler: expected shapes of at least neighbors_per_patch = "
                    f"{self.neighbors} points, got {len(shape.points)} in shape {name!r}"
                )
            self._trees.append(KDTree(torch.from_numpy(shape.points)))
            normals.append(torch.from_numpy(shape.normals))
            indices = shape.eval_indices
            self._eval_indices.append(None if indices is None else torch.from_numpy(indices))
        # All normals in one tensor, so that the ground truth of a batch is one gather.
        self._normals = torch.cat(normals)  # (sum N, 3)
        self._counts = torch.tensor([len(n) for n in normals])  # (S,) points per shape
        self._offsets = self._counts.cumsum(0) - self._counts  # (S,) first row of each shape

    def __len__(self) -> int:
        """Number of shapes."""
        return len(self.names)

    def sample(self, batch_size: int) -> PatchBatch:
        """Draws ``batch_size`` uniformly random (shape, point) pairs and makes their patches."""
        shape_index = torch.randint(len(self.names), (batch_size,), generator=self.generator)
        uniform = torch.rand(batch_size, generator=self.generator, dtype=torch.float64)
        sizes = self._counts[shape_index].double()
        # u < 1, but u * N can round up to N in float64: clamp to the last point.
        point_index = torch.minimum(uniform * sizes, sizes - 1).long()
        return self.patches(shape_index, point_index)

    def fixed_patches(self, count: int) -> PatchBatch:
        """A fixed set of ``count`` patches (e.g. for validation), spread equally over shapes.

        Patch i belongs to shape ``i % len(self)``; its query is drawn from the shape's
        evaluation points (``.pidx``) if it has them, else from all points, without repetition
        while the shape has enough candidates.
        """
        shape_index = torch.arange(count) % len(self.names)
        point_index = torch.empty(count, dtype=torch.int64)
        for shape in range(min(count, len(self.names))):
            rows = (shape_index == shape).nonzero()[:, 0]
            candidates = self._eval_indices[shape]
            available = int(self._counts[shape]) if candidates is None else len(candidates)
            if len(rows) <= available:
                picks = torch.randperm(available, generator=self.generator)[: len(rows)]
            else:
                picks = torch.randint(available, (len(rows),), generator=self.generator)
            point_index[rows] = picks if candidates is None else candidates[picks]
        return self.patches(shape_index, point_index)

    def patches(self, shape_index: Tensor, point_index: Tensor) -> PatchBatch:
        """Patches and ground truth of given (shape, point) pairs, in the order given.

        Args:
            shape_index: (B,) int64 indices into the sampler's shapes.
            point_index: (B,) int64 point indices of the respective shapes.
        """
        if len(shape_index) == 0:
            raise ValueError("PatchSampler: expected at least one (shape, point) pair, got none")
        # One make_patches call per shape present, in shape order; then back to the given order.
        order = torch.argsort(shape_index, stable=True)
        shapes, counts = torch.unique_consecutive(shape_index[order], return_counts=True)
        pieces = [
            make_patches(
                self._trees[shape], point_index[rows], self.points_per_patch, self.neighbors
            )
            for shape, rows in zip(shapes.tolist(), order.split(counts.tolist()), strict=True)
        ]
        inverse = torch.empty_like(order)
        inverse[order] = torch.arange(len(order))
        points = torch.cat([piece.points for piece in pieces])[inverse]  # (B, P, 3)
        rotation = torch.cat([piece.rotation for piece in pieces])[inverse]  # (B, 3, 3)
        idx = torch.cat([piece.idx for piece in pieces])[inverse]  # (B, P) shape-local
        offsets = self._offsets[shape_index]  # (B,) rows of the shapes in self._normals
        gt_normal = to_patch_frame(self._normals[point_index + offsets], rotation)
        gt_neighbor_normals = to_patch_frame(self._normals[idx + offsets[:, None]], rotation)
        return PatchBatch(
            points, gt_normal, gt_neighbor_normals, rotation, shape_index, point_index
        )


# ---------------------------------------------------------------------------------------------
# Steps and validation
# ---------------------------------------------------------------------------------------------


def training_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: PatchBatch,
    loss: LossConfig,
    precision: str = "float32",
) -> dict[str, float]:
    """One optimisation step on a batch: forward, :func:`graphfit_loss`, backward, update.

    Args:
        model: the network (put in training mode), or its ``torch.compile`` wrapper.
        optimizer: over the model's parameters.
        batch: on the model's device.
        loss: the loss weights.
        precision: "float32", or "bfloat16" for the forward pass's network products under
            autocast (the loss, the jet fit and the float32 weights untouched).

    Returns:
        ``{"loss": total, "normal": ..., "consistency": ..., "input_transform": ...,
        "feature_transform": ...}`` as floats, the values before the update.

    Raises:
        FloatingPointError: if the loss is not finite; the parameters are then left unchanged.
    """
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with autocast_for(precision, batch.points.device):
        output = model(batch.points)
    total, terms = graphfit_loss(output, batch.gt_normal, batch.gt_neighbor_normals, loss)
    values = {"loss": total.item(), **{name: term.item() for name, term in terms.items()}}
    if not math.isfinite(values["loss"]):
        raise FloatingPointError(f"training_step: the loss is not finite: {values}")
    total.backward()
    optimizer.step()
    return values


@torch.no_grad()
def validate(model: GraphFit, batch: PatchBatch, batch_size: int) -> dict[str, float]:
    """Angle errors of the model's normals on fixed patches, in eval mode, without gradients.

    Args:
        model: the network; its training/eval mode is restored afterwards.
        batch: the validation patches, on the model's device.
        batch_size: patches per forward pass.

    Returns:
        ``{"rmse_deg": ..., "pgp5": ..., "pgp10": ...}``: the mean over shapes of each shape's
        RMSE of the unoriented angle (the PCPNet protocol), and the shares of patches with an
        error below 5 and 10 degrees (over all patches).
    """
    was_training = model.training
    model.eval()
    try:
        normals = torch.cat([model(chunk).normal for chunk in batch.points.split(batch_size)])
    finally:
        model.train(was_training)
    errors = angle_errors_deg(normals, batch.gt_normal).cpu()  # (V,) float64
    shapes = batch.shape_index.cpu()
    counts = torch.bincount(shapes)
    sums = torch.zeros(len(counts), dtype=torch.float64).index_add_(0, shapes, errors.square())
    present = counts > 0
    result = {"rmse_deg": (sums[present] / counts[present]).sqrt().mean().item()}
    for threshold in PGP_THRESHOLDS_DEG:
        result[f"pgp{threshold:g}"] = (errors < threshold).double().mean().item()
    return result


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


class RunLength(NamedTuple):
    """The length of a run in steps (see :func:`run_length`)."""

    steps_per_epoch: int
    total_steps: int
    milestone_steps: tuple[int, ...]


def run_length(config: TrainConfig, train_shapes: int) -> RunLength:
    """Steps per epoch, total steps and the steps at which the learning rate drops.

    An epoch is ``ceil(train_shapes * patches_per_shape / batch_size)`` steps; a milestone
    fraction f is the step ``round(f * total_steps)``. For ``configs/paper.toml`` and PCPNet's
    32 training shapes: 125 steps per epoch, 75,000 steps, milestones 25,000 and 62,500 (epochs
    200 and 500).

    Args:
        config: the run.
        train_shapes: number of shapes in the training list, >= 1.
    """
    _check_int("run_length", "train_shapes", train_shapes, 1)
    steps_per_epoch = math.ceil(train_shapes * config.patches_per_shape / config.batch_size)
    total = config.epochs * steps_per_epoch
    return RunLength(steps_per_epoch, total, tuple(round(f * total) for f in config.lr_milestones))


def train(
    config: TrainConfig,
    *,
    resume: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> Path:
    """Trains a GraphFit model as ``config`` says; returns the path of the final checkpoint.

    Adam at ``learning_rate`` on ``lr_schedule`` (stepped per step: the milestones' drops, or
    cosine cycles with warm restarts), :func:`graphfit.losses.graphfit_loss` with the forward
    pass in ``precision``, batches from a
    :class:`PatchSampler` over the training list. The model is validated on a fixed set of
    patches from the validation list (:func:`validate`) every ``validate_every`` and at the end;
    checkpoints are written every ``checkpoint_every`` and at the end (see the module docstring
    for the files). Each checkpoint's metadata holds the config dict, step, epoch, patches seen,
    elapsed hours, device, torch and graphfit versions, the git hash (None outside a git
    checkout, "-dirty" appended with local changes), the validation history and the best
    validation RMSE.

    The run stops early, after the current step, with a validation and a checkpoint, when
    ``max_steps`` or ``max_hours`` is reached or on Ctrl-C (SIGINT; a second Ctrl-C interrupts at
    once, raising KeyboardInterrupt). On CPU with one thread, a run is deterministic given the
    config, and a resumed run repeats the uninterrupted one exactly.

    Args:
        config: the run.
        resume: ``last_state.pt`` of an earlier run of the same config (or the folder holding
            it): training continues from its step with the same weights, optimizer and
            scheduler state, sampler generator, validation history and counters. Only the fields
            in :data:`RUN_CONTROL_FIELDS` may differ from the saved config.
        progress: show a tqdm progress bar (loss, patches/s, lr).

    Returns:
        ``out_dir / "last.pt"``, the checkpoint of the final weights; ``best.pt`` next to it is
        the best validated one.

    Raises:
        TypeError: ``config`` is not a TrainConfig.
        FileExistsError: ``out_dir`` already holds a run (``last_state.pt``) and ``resume`` is
            None: runs are never overwritten.
        FileNotFoundError: a missing resume state, list file or shape file.
        ValueError: an unavailable device, a resume state of another config or format, data
            errors (see :class:`PatchSampler`).
        FloatingPointError: a non-finite loss (the last checkpoint stays as it was).
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"train: expected a TrainConfig, got {type(config).__name__}")
    device = _resolve_device(config.device)
    if resume is None and (Path(config.out_dir) / STATE_FILE).exists():
        raise FileExistsError(
            f"train: {Path(config.out_dir) / STATE_FILE} exists: pass resume= to continue that "
            "run, or choose another out_dir"
        )
    state = None if resume is None else _load_state(Path(resume), config)
    previous_threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    try:
        with _InterruptFlag() as interrupt:
            return _Run(config, device, state, interrupt).run(progress)
    finally:
        torch.set_num_threads(previous_threads)


def _lr_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainConfig, length: RunLength
) -> torch.optim.lr_scheduler.LRScheduler:
    """The run's learning-rate schedule, stepped once per training step."""
    if config.lr_schedule == "step":
        return torch.optim.lr_scheduler.MultiStepLR(
            optimizer, list(length.milestone_steps), gamma=config.lr_gamma
        )
    cycle_epochs = config.lr_cycle_epochs or config.epochs
    return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
        optimizer,
        T_0=cycle_epochs * length.steps_per_epoch,
        T_mult=config.lr_cycle_mult,
        eta_min=config.lr_min,
    )


def _resolve_device(name: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train: device {name!r} requested but CUDA is not available")
    return device


def _derived_seed(seed: int, tag: int) -> int:
    """A 63-bit seed for the stream ``tag`` of ``seed``: streams are independent."""
    return int(np.random.SeedSequence([seed, tag]).generate_state(1, np.uint64)[0] >> 1)


def _load_state(path: Path, config: TrainConfig) -> dict[str, Any]:
    if path.is_dir():
        path = path / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"train: resume state not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    version = state.get("format_version") if isinstance(state, dict) else None
    if version != _STATE_FORMAT_VERSION:
        raise ValueError(
            f"train: expected a {STATE_FILE} of format_version {_STATE_FORMAT_VERSION}, "
            f"got {version!r} in {path}"
        )
    saved = TrainConfig.from_dict(state["train_config"])
    differing = [
        f.name
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RUN_CONTROL_FIELDS and getattr(saved, f.name) != getattr(config, f.name)
    ]
    if differing:
        details = ", ".join(
            f"{name}: saved {getattr(saved, name)!r}, given {getattr(config, name)!r}"
            for name in differing
        )
        raise ValueError(
            f"train: cannot resume {path} with a different config ({details}); only "
            f"{list(RUN_CONTROL_FIELDS)} may change"
        )
    return state


def _initial_weights(config: TrainConfig) -> dict[str, Tensor]:
    """The state dict of ``config.init_checkpoint``, checked to be a model of ``config.model``."""
    path = Path(config.init_checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"train: init_checkpoint not found: {path}")
    initial = GraphFit.from_checkpoint(path)
    same_fields = {name: getattr(config.model, name) for name in _FINE_TUNABLE_MODEL_FIELDS}
    if dataclasses.replace(initial.config, **same_fields) != config.model:
        raise ValueError(
            f"train: init_checkpoint {path} holds a model of another config "
            f"({initial.config}), expected {config.model} (up to the fields "
            f"{list(_FINE_TUNABLE_MODEL_FIELDS)})"
        )
    return initial.state_dict()


def _git_hash() -> str | None:
    """The commit of the source tree graphfit runs from, "-dirty" if modified, else None."""
    root = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=_GIT_TIMEOUT_S
        )
        if done.returncode != 0:
            raise subprocess.SubprocessError(done.stderr)
        return done.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}-dirty" if dirty else commit


def _save_atomic(path: Path, write) -> None:
    """Writes ``path`` through ``write(temporary_path)`` and a rename, so that an interruption
    never leaves a truncated file behind."""
    temporary = path.with_name(path.name + ".tmp")
    write(temporary)
    os.replace(temporary, path)


class _InterruptFlag:
    """Turns the first SIGINT (Ctrl-C) into a stop request; a second one interrupts at once.

    Installed only in the main thread (Python delivers signals there); elsewhere it never fires.
    """

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous: Any = None

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)


class _StepLog:
    """``train_log.csv``: one row per step; on resume, rows after the resumed step are dropped
    (they came from a run that went on past its last saved state)."""

    def __init__(self, path: Path, resumed_step: int) -> None:
        rows: list[list[str]] = []
        if resumed_step > 0 and path.is_file():
            with path.open(newline="") as file:
                reader = csv.reader(file)
                next(reader, None)
                rows = [row for row in reader if row and int(row[0]) <= resumed_step]
        self._file = path.open("w", newline="", buffering=1)
        self._writer = csv.writer(self._file)
        self._writer.writerow(_LOG_COLUMNS)
        self._writer.writerows(rows)

    def write(self, step: int, epoch: int, lr: float, terms: dict[str, float], seconds: float):
        row = [step, epoch, lr, *(terms[name] for name in _LOG_COLUMNS[3:-1]), seconds]
        self._writer.writerow(row)

    def close(self) -> None:
        self._file.close()


class _Run:
    """The state of one call to :func:`train`."""

    def __init__(
        self,
        config: TrainConfig,
        device: torch.device,
        state: dict[str, Any] | None,
        interrupt: _InterruptFlag,
    ) -> None:
        self.started = time.monotonic()  # max_hours counts from here, data loading included
        self.config = config
        self.device = device
        self.interrupt = interrupt
        self.out_dir = Path(config.out_dir)
        root = Path(config.data_root)
        train_names = read_shape_list(root / config.train_list)
        validation_names = read_shape_list(root / config.validation_list)

        with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG alone
            torch.manual_seed(_derived_seed(config.seed, _MODEL_SEED_TAG))
            self.model = GraphFit(config.model)
        if config.init_checkpoint is not None:
            self.model.load_state_dict(_initial_weights(config))
        self.model.to(device).train()
        self.generator = torch.Generator().manual_seed(
            _derived_seed(config.seed, _SAMPLER_SEED_TAG)
        )
        self.sampler = PatchSampler(root, train_names, config.model, self.generator)
        validation_generator = torch.Generator().manual_seed(config.validation_seed)
        self.validation = (
            PatchSampler(root, validation_names, config.model, validation_generator)
            .fixed_patches(config.validation_patches)
            .to(device)
        )

        length = run_length(config, len(train_names))
        self.steps_per_epoch, self.total_steps = length.steps_per_epoch, length.total_steps
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)
        self.scheduler = _lr_scheduler(self.optimizer, config, length)
        self.precision = resolve_precision(_OWNER, config.precision)
        # The compiled wrapper shares the model's parameters; validation uses the model itself.
        self.trained = torch.compile(self.model) if config.compile else self.model
        self.step = 0
        self.patches_seen = 0
        self.hours_before = 0.0  # training time of earlier calls (resume)
        self.history: list[dict[str, float]] = []
        self.best_rmse: float | None = None
        self.best_step: int | None = None
        if state is not None:
            self._restore(state)
        self.git_hash = _git_hash()
        self.first_step = self.step  # of this call
        # A run resumed at its end is not validated twice at the same step.
        self.validated_step = self.history[-1]["step"] if self.history else -1
        self.saved_step = -1

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generator"])
        self.step = state["step"]
        self.patches_seen = state["patches_seen"]
        self.hours_before = state["elapsed_hours"]
        self.history = list(state["validation_history"])
        self.best_rmse = state["best_validation_rmse_deg"]
        self.best_step = state["best_step"]

    # -- the loop --------------------------------------------------------------------------------

    def run(self, progress: bool) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=2))
        log = _StepLog(self.out_dir / LOG_FILE, self.step)
        bar = tqdm(
            total=self.total_steps,
            initial=self.step,
            disable=not progress,
            unit="step",
            dynamic_ncols=True,
        )
        last_checkpoint = last_validation = self.started
        rate = None
        try:
            while not self._should_stop():
                began = time.perf_counter()
                lr = self.optimizer.param_groups[0]["lr"]
                batch = self.sampler.sample(self.config.batch_size).to(self.device)
                terms = training_step(
                    self.trained, self.optimizer, batch, self.config.loss, self.precision
                )
                self.scheduler.step()
                self.step += 1
                self.patches_seen += self.config.batch_size
                seconds = time.perf_counter() - began
                log.write(self.step, self.epoch, lr, terms, seconds)
                current = self.config.batch_size / seconds
                rate = (
                    current
                    if rate is None
                    else _RATE_SMOOTHING * rate + (1 - _RATE_SMOOTHING) * current
                )
                bar.set_postfix(
                    loss=f"{terms['loss']:.4f}",
                    patches_s=f"{rate:.0f}",
                    lr=f"{lr:.1e}",
                    refresh=False,
                )
                bar.update(1)
                now = time.monotonic()
                if self._due(self.config.validation_interval, last_validation, now):
                    self._validate()
                    last_validation = now
                if self._due(self.config.checkpoint_interval, last_checkpoint, now):
                    self._save()
                    last_checkpoint = now
        finally:
            bar.close()
            log.close()
        if self.validated_step != self.step:
            self._validate()
        if self.saved_step != self.step:
            self._save()
        return self.out_dir / LAST_CHECKPOINT

    @property
    def epoch(self) -> int:
        """Completed epochs."""
        return self.step // self.steps_per_epoch

    def _elapsed_hours(self) -> float:
        return (time.monotonic() - self.started) / _SECONDS_PER_HOUR

    def _should_stop(self) -> bool:
        c = self.config
        return (
            self.step >= self.total_steps
            or (c.max_steps is not None and self.step >= c.max_steps)
            or (
                c.max_hours is not None
                and self.step > self.first_step  # at least one step per call
                and self._elapsed_hours() >= c.max_hours
            )
            or self.interrupt.requested
        )

    def _due(self, interval: Interval, last_time: float, now: float) -> bool:
        if interval.unit == "minutes":
            return now - last_time >= interval.amount * _SECONDS_PER_MINUTE
        period = interval.amount * (self.steps_per_epoch if interval.unit == "epochs" else 1)
        return self.step % period == 0

    # -- validation and checkpoints --------------------------------------------------------------

    def _validate(self) -> None:
        result = validate(self.model, self.validation, self.config.batch_size)
        entry = {
            "step": self.step,
            "epoch": self.epoch,
            "elapsed_hours": self.hours_before + self._elapsed_hours(),
            **result,
        }
        self.history.append(entry)
        self.validated_step = self.step
        if self.best_rmse is None or result["rmse_deg"] < self.best_rmse:
            self.best_rmse, self.best_step = result["rmse_deg"], self.step
            path = self.out_dir / BEST_CHECKPOINT
            _save_atomic(path, lambda p: save_checkpoint(p, self.model, self._metadata()))

    def _metadata(self) -> dict[str, Any]:
        return {
            "train_config": self.config.to_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "total_steps": self.total_steps,
            "patches_seen": self.patches_seen,
            "elapsed_hours": self.hours_before + self._elapsed_hours(),
            "device": str(self.device),
            "torch_version": str(torch.__version__),  # a str subclass weights_only rejects
            "graphfit_version": graphfit_version,
            "git_hash": self.git_hash,
            "validation_history": [dict(entry) for entry in self.history],
            "best_validation_rmse_deg": self.best_rmse,
            "best_step": self.best_step,
        }

    def _save(self) -> None:
        metadata = self._metadata()
        state = {
            "format_version": _STATE_FORMAT_VERSION,
            "train_config": metadata["train_config"],
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "patches_seen": self.patches_seen,
            "elapsed_hours": metadata["elapsed_hours"],
            "validation_history": metadata["validation_history"],
            "best_validation_rmse_deg": self.best_rmse,
            "best_step": self.best_step,
        }
        _save_atomic(
            self.out_dir / LAST_CHECKPOINT, lambda p: save_checkpoint(p, self.model, metadata)
        )
        _save_atomic(self.out_dir / STATE_FILE, lambda p: torch.save(state, p))
        self.saved_step = self.step


# ---------------------------------------------------------------------------------------------
# Dataset preparation
# ---------------------------------------------------------------------------------------------


def prepare_dataset(
    mesh_dir: str | os.PathLike[str],
    out_root: str | os.PathLike[str],
    validation_meshes: Sequence[str],
    count: int = 100_000,
    eval_count: int = 5000,
    seed: int = 0,
) -> dict[str, Any]:
    """Writes a PCPNet-format training dataset from a folder of meshes, with its shape lists.

    Every mesh (files ending in :data:`MESH_EXTENSIONS`) gets its six benchmark settings from
    :func:`graphfit.data.generate_dataset` (which also writes ``<setting>.txt`` and ``all.txt``
    over all meshes). Then:

    - ``train.txt``: the training meshes (all but ``validation_meshes``) in the four settings
      PCPNet trains on (:data:`TRAINING_SETTINGS`: clean and three noise levels, no density
      variants), mesh by mesh;
    - ``validation.txt``: the validation meshes in all six settings;
    - ``validation_<setting>.txt``: the validation meshes in one setting each;
    - ``dataset.json``: what this function returns.

    Args:
        mesh_dir: folder of mesh files with distinct stems.
        out_root: output folder, created if needed; nothing is written elsewhere.
        validation_meshes: stems of the meshes held out for validation, at least one, not all.
        count: points sampled per clean shape.
        eval_count: evaluation points (``.pidx``) per shape.
        seed: base seed (each mesh's data depends only on it and the mesh's stem).

    Returns:
        ``{"out_root", "train_list", "validation_list", "validation_setting_lists"
        (setting -> file name), "train_meshes", "validation_meshes", "train_shapes",
        "validation_shapes", "count", "eval_count", "seed"}``: list files as names inside
        ``out_root``, ready for :class:`TrainConfig`.

    Raises:
        FileNotFoundError: ``mesh_dir`` is not a folder.
        TypeError: ``validation_meshes`` is a single string.
        ValueError: no meshes, an unknown or repeated validation mesh, no training mesh left;
            :func:`graphfit.data.generate_dataset`'s errors.
    """
    mesh_dir, out_root = Path(mesh_dir), Path(out_root)
    if not mesh_dir.is_dir():
        raise FileNotFoundError(f"prepare_dataset: mesh folder not found: {mesh_dir}")
    if isinstance(validation_meshes, str):
        raise TypeError(
            "prepare_dataset: expected validation_meshes to be a list of mesh stems, "
            f"got the string {validation_meshes!r}"
        )
    meshes = sorted(
        path
        for path in mesh_dir.iterdir()
        if path.is_file() and path.suffix.lower() in MESH_EXTENSIONS
    )
    if not meshes:
        raise ValueError(f"prepare_dataset: no mesh files {MESH_EXTENSIONS} in {mesh_dir}")
    by_stem = {path.stem: path for path in meshes}
    validation = list(validation_meshes)
    unknown = [stem for stem in validation if stem not in by_stem]
    if unknown:
        raise ValueError(
            f"prepare_dataset: validation meshes {unknown} are not in {mesh_dir}; "
            f"available: {sorted(by_stem)}"
        )
    if len(set(validation)) != len(validation):
        raise ValueError(f"prepare_dataset: validation_meshes lists a mesh twice: {validation}")
    training = [path for path in meshes if path.stem not in set(validation)]
    if not validation or not training:
        raise ValueError(
            "prepare_dataset: expected at least one validation and one training mesh, got "
            f"{len(validation)} validation meshes of {len(meshes)}"
        )

    generate_dataset(
        [*training, *(by_stem[stem] for stem in validation)], out_root, count, eval_count, seed
    )
    info = {
        "out_root": str(out_root),
        **write_split_lists(out_root, [path.stem for path in training], validation),
        "count": count,
        "eval_count": eval_count,
        "seed": seed,
    }
    (out_root / _MANIFEST).write_text(json.dumps(info, indent=2))
    return info


def write_split_lists(
    root: str | os.PathLike[str], train_meshes: Sequence[str], validation_meshes: Sequence[str]
) -> dict[str, Any]:
    """Writes the shape lists of a train/validation split of meshes into a dataset folder.

    :func:`prepare_dataset` calls this after generating the data; call it alone to split a
    folder that :func:`graphfit.data.generate_dataset` already wrote (the shapes are not
    checked). Writes ``train.txt`` (training meshes x :data:`TRAINING_SETTINGS`),
    ``validation.txt`` (validation meshes x all six settings) and ``validation_<setting>.txt``.

    Args:
        root: the dataset folder.
        train_meshes: mesh stems for training, at least one.
        validation_meshes: mesh stems for validation, at least one, none of them for training.

    Returns:
        ``{"train_list", "validation_list", "validation_setting_lists", "train_meshes",
        "validation_meshes", "train_shapes", "validation_shapes"}`` (list file names inside
        ``root``, shape names).

    Raises:
        ValueError: an empty split, a mesh in both, or an invalid name.
    """
    root = Path(root)
    train_meshes, validation_meshes = list(train_meshes), list(validation_meshes)
    overlap = sorted(set(train_meshes) & set(validation_meshes))
    if overlap or not train_meshes or not validation_meshes:
        raise ValueError(
            "write_split_lists: expected non-empty, disjoint training and validation meshes, "
            f"got {len(train_meshes)} training, {len(validation_meshes)} validation, "
            f"both: {overlap}"
        )
    train_shapes = [shape_name(stem, s) for stem in train_meshes for s in TRAINING_SETTINGS]
    validation_shapes = [shape_name(stem, s) for stem in validation_meshes for s in SETTINGS]
    setting_lists = {setting: f"validation_{setting}.txt" for setting in SETTINGS}
    write_shape_list(root / _TRAIN_LIST, train_shapes)
    write_shape_list(root / _VALIDATION_LIST, validation_shapes)
    for setting, name in setting_lists.items():
        write_shape_list(root / name, [shape_name(stem, setting) for stem in validation_meshes])
    return {
        "train_list": _TRAIN_LIST,
        "validation_list": _VALIDATION_LIST,
        "validation_setting_lists": setting_lists,
        "train_meshes": train_meshes,
        "validation_meshes": validation_meshes,
        "train_shapes": train_shapes,
        "validation_shapes": validation_shapes,
    }
