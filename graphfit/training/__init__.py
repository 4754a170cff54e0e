"""Training GraphFit as a library function.

:func:`train` runs the paper's recipe (Adam, lr 1e-3, lr x0.1 at 1/3 and 5/6 of the run,
:func:`graphfit.losses.graphfit_loss`, random patches drawn equally from every training shape) from
a :class:`TrainConfig`, usually read from a TOML file by :func:`load_train_config`. Everything it
writes goes into ``config.out_dir``:

- ``last.pt`` / ``best.pt``: model checkpoints (:func:`graphfit.nn.save_checkpoint`), the latest
  and the one with the lowest validation RMSE; ``GraphFit.from_checkpoint`` loads either.
- ``average.pt``: with ``weight_average_decay``, the running average of the weights
  (:class:`~graphfit.training.averaging.WeightAverage`), written with every checkpoint.
- ``last_state.pt``: what ``train(config, resume=...)`` needs to continue exactly (weights,
  optimizer, scheduler, sampler generator, counters, the weight average), readable with
  ``weights_only=True``.
- ``train_log.csv``: one row per step (loss terms, lr, seconds).
- ``config.json``: the :class:`TrainConfig` of the run.

The modules: :mod:`~graphfit.training.config` (the config, TOML files, overrides),
:mod:`~graphfit.training.step` (one step, validation), :mod:`~graphfit.training.averaging` (the
weights' running average), :mod:`~graphfit.training.records` (the step log, the source's commit) and
:mod:`~graphfit.training.loop` (the run). The patch sampler and the dataset preparation a run
trains on belong to the data layer (:mod:`graphfit.data.sampler`, :mod:`graphfit.data.prepare`)
and are re-exported here.

Example:
    >>> info = prepare_dataset("meshes/", "data/pcpnet", ["bull", "hand"])  # doctest: +SKIP
    >>> config = load_train_config("configs/small.toml", {"max_hours": 0.1})  # doctest: +SKIP
    >>> checkpoint = train(config)  # doctest: +SKIP
"""

from graphfit.data.prepare import (
    MESH_EXTENSIONS,
    TRAINING_SETTINGS,
    prepare_dataset,
    write_split_lists,
)
from graphfit.data.sampler import PatchBatch, PatchSampler
from graphfit.training.averaging import WeightAverage
from graphfit.training.config import (
    LR_SCHEDULES,
    MODEL_PRESETS,
    RUN_CONTROL_FIELDS,
    Interval,
    TrainConfig,
    apply_overrides,
    load_train_config,
    parse_overrides,
)
from graphfit.training.loop import (
    AVERAGE_CHECKPOINT,
    BEST_CHECKPOINT,
    CONFIG_FILE,
    LAST_CHECKPOINT,
    LOG_FILE,
    STATE_FILE,
    RunLength,
    run_length,
    train,
)
from graphfit.training.step import training_step, validate

__all__ = [
    "AVERAGE_CHECKPOINT",
    "BEST_CHECKPOINT",
    "CONFIG_FILE",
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
    "WeightAverage",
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
