"""The run loop of :func:`train`: the run's length and schedule, its state, checkpoints and log.

Everything a run writes goes into ``config.out_dir`` (see :mod:`graphfit.training`); a run
resumed from ``last_state.pt`` repeats the uninterrupted one exactly, one resumed from a
checkpoint it wrote (``last.pt``, small enough to commit and carry to another machine) goes on
from the same weights and point of the schedule with a fresh optimizer.
"""

import dataclasses
import json
import math
import os
import signal
import threading
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple, Self

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from graphfit import __version__ as graphfit_version
from graphfit.data.patches import PatchSampling
from graphfit.data.pcpnet import read_shape_list
from graphfit.data.sampler import PatchSampler, SamplingChoice
from graphfit.io.atomic import atomic_path
from graphfit.nn.model import GraphFit, save_checkpoint
from graphfit.nn.precision import resolve_precision
from graphfit.ops import KDTree
from graphfit.support import auto_patch_sampling
from graphfit.training.averaging import WeightAverage
from graphfit.training.config import RUN_CONTROL_FIELDS, Interval, TrainConfig
from graphfit.training.records import StepLog, git_hash
from graphfit.training.step import training_step, validate
from graphfit.validation import check_int

__all__ = [
    "AVERAGE_CHECKPOINT",
    "BEST_CHECKPOINT",
    "CONFIG_FILE",
    "LAST_CHECKPOINT",
    "LOG_FILE",
    "STATE_FILE",
    "RunLength",
    "run_length",
    "train",
]

#: Files that :func:`train` writes inside ``out_dir``.
LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
AVERAGE_CHECKPOINT = "average.pt"  # with weight_average_decay only
STATE_FILE = "last_state.pt"
LOG_FILE = "train_log.csv"
CONFIG_FILE = "config.json"

_STATE_FORMAT_VERSION = 1
# The metadata entry of an average.pt: the decay and the steps averaged.
_AVERAGE_KEY = "weight_average"
# What a checkpoint's metadata holds of its run: enough to resume it without last_state.pt.
_CHECKPOINT_RUN_KEYS = (
    "train_config",
    "step",
    "patches_seen",
    "elapsed_hours",
    "validation_history",
    "best_validation_rmse_deg",
    "best_step",
)
# Independent random streams derived from TrainConfig.seed, one per use.
_MODEL_SEED_TAG = 0
_SAMPLER_SEED_TAG = 1
_SECONDS_PER_MINUTE = 60.0
_SECONDS_PER_HOUR = 3600.0
# Smoothing of the patches/s figure shown in the progress bar (exponential moving average).
_RATE_SMOOTHING = 0.9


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
    check_int("run_length", "train_shapes", train_shapes, 1)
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
            scheduler state, sampler generator, validation history and counters. Or a
            checkpoint that such a run wrote (``last.pt`` or ``best.pt``: a quarter to a third
            of the size, what a session commits to carry a run to another machine): its
            weights, counters, validation history and the schedule's position at its step, with
            fresh Adam moments, a sampler stream seeded from the config's seed and that step
            and a new weight average (``weight_average_decay``), so the run goes on where it
            was, though not bit for bit. Not ``average.pt``: its weights were never trained
            as they are. Only the fields in :data:`RUN_CONTROL_FIELDS` may differ from the
            saved config.
        progress: show a tqdm progress bar (loss, patches/s, lr).

    Returns:
        ``out_dir / "last.pt"``, the checkpoint of the final weights; ``best.pt`` next to it is
        the best validated one, ``average.pt`` (with ``weight_average_decay``) the weights'
        running average.

    Raises:
        TypeError: ``config`` is not a TrainConfig.
        FileExistsError: ``out_dir`` already holds a run (``last_state.pt``) and ``resume`` is
            None: runs are never overwritten.
        FileNotFoundError: a missing resume state, list file or shape file.
        ValueError: an unavailable device, a resume state of another config or format, a
            checkpoint without a run's record (one not written by :func:`train`) or of a weight
            average, data errors (see :class:`PatchSampler`).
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


def _derived_seed(seed: int, tag: int, *more: int) -> int:
    """A 63-bit seed for the stream ``tag`` of ``seed`` (and ``more``, e.g. a step): streams
    are independent."""
    entropy = [seed, tag, *more]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> 1)


def _load_state(path: Path, config: TrainConfig) -> dict[str, Any]:
    if path.is_dir():
        path = path / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"train: resume state not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:  # a checkpoint of the run
        state = _state_of_checkpoint(state, path)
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


def _state_of_checkpoint(checkpoint: dict[str, Any], path: Path) -> dict[str, Any]:
    """The resume state that a run's checkpoint holds: weights and the run's record, without
    the optimizer, scheduler and sampler states (:meth:`_Run._restore` makes those)."""
    metadata = checkpoint.get("metadata") or {}
    missing = [key for key in _CHECKPOINT_RUN_KEYS if key not in metadata]
    if missing:
        raise ValueError(
            f"train: cannot resume from {path}: its metadata has no {missing[0]!r}, so no "
            "run wrote it; pass it as init_checkpoint to start a run from its weights"
        )
    if _AVERAGE_KEY in metadata:
        raise ValueError(
            f"train: cannot resume from {path}: it holds a weight average "
            f"({_AVERAGE_KEY}={metadata[_AVERAGE_KEY]}), not the weights the run trained; "
            f"resume from {LAST_CHECKPOINT} or {STATE_FILE}, or pass it as init_checkpoint"
        )
    return {
        "format_version": _STATE_FORMAT_VERSION,
        "model": checkpoint["state_dict"],
        **{key: metadata[key] for key in _CHECKPOINT_RUN_KEYS},
    }


def _shape_sampling(config: TrainConfig) -> SamplingChoice:
    """The patches of the run's shapes: the config's for all ("fixed"), each shape's choice at
    inference ("auto"), or that choice on the shapes where it widens the support (the noisy
    ones) and the config's elsewhere ("wide_when_noisy")."""
    if config.patch_support == "fixed":
        return config.sampling
    if config.patch_support == "auto":
        return lambda tree: auto_patch_sampling(tree, config.model, config.points_per_patch)

    def wide_when_noisy(tree: KDTree) -> PatchSampling:
        chosen = auto_patch_sampling(tree, config.model, config.points_per_patch)
        return chosen if chosen.patch_neighbors > config.points_per_patch else config.sampling

    return wide_when_noisy


def _initial_weights(config: TrainConfig) -> dict[str, Tensor]:
    """The state dict of ``config.init_checkpoint``, checked to be a model of ``config.model``."""
    path = Path(config.init_checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"train: init_checkpoint not found: {path}")
    initial = GraphFit.from_checkpoint(path)
    if initial.config != config.model:
        raise ValueError(
            f"train: init_checkpoint {path} holds a model of another architecture "
            f"({initial.config}), expected {config.model}"
        )
    return initial.state_dict()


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
            self.model = GraphFit(config.model, patch_sampling=config.sampling)
        if config.init_checkpoint is not None and state is None:  # a resumed run has its own
            self.model.load_state_dict(_initial_weights(config))
        self.model.to(device).train()
        self.generator = torch.Generator().manual_seed(
            _derived_seed(config.seed, _SAMPLER_SEED_TAG)
        )
        sampling = _shape_sampling(config)
        self.sampler = PatchSampler(root, train_names, sampling, self.generator)
        validation_generator = torch.Generator().manual_seed(config.validation_seed)
        self.validation = [
            batch.to(device)
            for batch in PatchSampler(
                root, validation_names, sampling, validation_generator
            ).fixed_patches(config.validation_patches)
        ]

        length = run_length(config, len(train_names))
        self.steps_per_epoch, self.total_steps = length.steps_per_epoch, length.total_steps
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.learning_rate)
        self.scheduler = _lr_scheduler(self.optimizer, config, length)
        self.precision = resolve_precision(TrainConfig.__name__, config.precision)
        # The compiled wrapper shares the model's parameters; validation uses the model itself.
        # Static shapes: one graph per patch size (patch_support="auto" has two or three).
        self.trained = torch.compile(self.model, dynamic=False) if config.compile else self.model
        self.step = 0
        self.patches_seen = 0
        self.hours_before = 0.0  # training time of earlier calls (resume)
        self.history: list[dict[str, float]] = []
        self.best_rmse: float | None = None
        self.best_step: int | None = None
        if state is not None:
            self._restore(state)
        # Made after _restore: the average starts as a copy of the resumed weights (or takes
        # the resumed average), whose first update then replaces it.
        self.average: WeightAverage | None = None
        if config.weight_average_decay is not None:
            self.average = WeightAverage(self.model, config.weight_average_decay)
            if state is not None and "average" in state:
                self.average.load_state_dict(state["average"])
        self.git_hash = git_hash()
        self.first_step = self.step  # of this call
        # A run resumed at its end is not validated twice at the same step.
        self.validated_step = self.history[-1]["step"] if self.history else -1
        self.saved_step = -1

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        if "optimizer" in state:  # last_state.pt: exactly where the run was
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.generator.set_state(state["generator"])
        else:  # a checkpoint: the schedule at its step, fresh moments, a new sampler stream
            with warnings.catch_warnings():  # the schedule stepped before any optimizer step
                warnings.simplefilter("ignore", UserWarning)
                for _ in range(state["step"]):
                    self.scheduler.step()
            seed = _derived_seed(self.config.seed, _SAMPLER_SEED_TAG, state["step"])
            self.generator.manual_seed(seed)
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
        log = StepLog(self.out_dir / LOG_FILE, self.step)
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
                if self.average is not None:
                    self.average.update(self.model)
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
        # The last step is validated and saved, the checkpoint holding that validation even where
        # the loop had saved it already.
        final_validation = self.validated_step != self.step
        if final_validation:
            self._validate()
        if final_validation or self.saved_step != self.step:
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
        if self.average is not None:
            average_result = validate(self.average.model, self.validation, self.config.batch_size)
            entry.update({f"average_{name}": value for name, value in average_result.items()})
        self.history.append(entry)
        self.validated_step = self.step
        if self.best_rmse is None or result["rmse_deg"] < self.best_rmse:
            self.best_rmse, self.best_step = result["rmse_deg"], self.step
            _write_checkpoint(self.out_dir / BEST_CHECKPOINT, self.model, self._metadata())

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
        _write_checkpoint(self.out_dir / LAST_CHECKPOINT, self.model, metadata)
        if self.average is not None:
            state["average"] = self.average.state_dict()
            # The run's record, the trained weights' scores in it (rmse_deg, best_step) included,
            # and what the average is.
            average_metadata = {
                **metadata,
                _AVERAGE_KEY: {"decay": self.average.decay, "updates": self.average.updates},
            }
            _write_checkpoint(
                self.out_dir / AVERAGE_CHECKPOINT, self.average.model, average_metadata
            )
        with atomic_path(self.out_dir / STATE_FILE) as temporary:
            torch.save(state, temporary)
        self.saved_step = self.step


def _write_checkpoint(path: Path, model: GraphFit, metadata: dict[str, Any]) -> None:
    """:func:`save_checkpoint`, replacing ``path`` atomically (never a truncated file)."""
    with atomic_path(path) as temporary:
        save_checkpoint(temporary, model, metadata)
