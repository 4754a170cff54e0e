"""The results of the PCPNet benchmark protocol (:func:`graphfit.evaluation.evaluate`): scores
per shape, and everything derived from them (per-setting means, the best k and best classical
choices, the model's improvement), as a text table and as JSON."""

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np
import torch

from graphfit.data.meshes import SETTINGS
from graphfit.metrics import PGP_THRESHOLDS_DEG, pgp, rmse_deg

__all__ = [
    "AVERAGE",
    "BestChoice",
    "EvaluationReport",
    "MODEL_KEY",
    "PATCH_JET_KEY",
    "Scores",
    "ShapeResult",
    "classical_key",
]

#: Key of the learned model's scores in :attr:`ShapeResult.scores`.
MODEL_KEY = "model"
#: Score key of the unweighted jet (the model's order, no offsets) on the model's own patches
#: (every point its passes weight): the model's row minus this one is what the learned weights
#: and offsets add.
PATCH_JET_KEY = "jet_on_model_patches"
#: Column / key of the mean over settings (the headline number).
AVERAGE = "average"

# Identifies the JSON written by EvaluationReport.to_json; bumped on any change to its layout.
_JSON_FORMAT = "graphfit-evaluation"
_JSON_VERSION = 1
_PGP_LOW, _PGP_HIGH = PGP_THRESHOLDS_DEG
_PERCENT = 100.0


def classical_key(method: str, k: int) -> str:
    """Key of a classical (method, k) in :attr:`ShapeResult.scores`, e.g. ``"jet3@64"``."""
    return f"{method}@{k}"


@dataclass(frozen=True)
class Scores:
    """Normal-estimation scores of one method on one shape, or their mean over shapes/settings.

    Attributes:
        rmse: RMSE of the unoriented angle error, degrees, in [0, 90].
        pgp5: share of points with an error below 5 degrees, in [0, 1].
        pgp10: share of points with an error below 10 degrees, in [0, 1].
    """

    rmse: float
    pgp5: float
    pgp10: float

    @classmethod
    def of(cls, pred: np.ndarray | torch.Tensor, gt: np.ndarray | torch.Tensor) -> Self:
        """Scores of predicted normals (E, 3) against ground-truth normals (E, 3)."""
        return cls(rmse_deg(pred, gt), pgp(pred, gt, _PGP_LOW), pgp(pred, gt, _PGP_HIGH))

    @classmethod
    def mean(cls, items: Sequence["Scores"]) -> Self:
        """Field-wise mean of at least one :class:`Scores`.

        Raises:
            ValueError: ``items`` is empty.
        """
        if not items:
            raise ValueError(f"Scores.mean: expected at least one Scores in items, got {items!r}")
        return cls(*(float(np.mean([getattr(s, name) for s in items])) for name in _SCORE_FIELDS))

    def to_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in _SCORE_FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, float]) -> Self:
        return cls(*(float(data[name]) for name in _SCORE_FIELDS))


_SCORE_FIELDS = ("rmse", "pgp5", "pgp10")


@dataclass(frozen=True)
class ShapeResult:
    """The scores of every evaluated method on one shape.

    Attributes:
        name: the shape's name.
        setting: its benchmark setting.
        eval_points: number of evaluation points scored.
        scores: ``{MODEL_KEY or classical_key(method, k): Scores}``.
        seconds: wall-clock time of the ``"model"`` and ``"classical"`` estimations on this
            shape (kd-tree and patches included; file reading excluded).
    """

    name: str
    setting: str
    eval_points: int
    scores: dict[str, Scores]
    seconds: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "setting": self.setting,
            "eval_points": self.eval_points,
            "scores": {key: value.to_dict() for key, value in self.scores.items()},
            "seconds": dict(self.seconds),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        return cls(
            name=data["name"],
            setting=data["setting"],
            eval_points=int(data["eval_points"]),
            scores={key: Scores.from_dict(value) for key, value in data["scores"].items()},
            seconds={key: float(value) for key, value in data.get("seconds", {}).items()},
        )


@dataclass(frozen=True)
class BestChoice:
    """A (method, k) selected as the least RMSE in one setting, with its scores there."""

    method: str
    k: int
    scores: Scores

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "k": self.k, **self.scores.to_dict()}


@dataclass(frozen=True)
class EvaluationReport:
    """Per-shape scores, and everything the benchmark derives from them.

    Only the per-shape results are stored; the per-setting means, the best-k and best-classical
    selections and the model's improvement are computed from them, so a report built by hand
    (or read by :meth:`from_json`) gives the same derived numbers as one made by
    :func:`evaluate`.

    Selections: a method's best k in a setting is the k of least mean RMSE over its shapes; the
    best classical (method, k) of a setting is the least RMSE over every method at every k. Ties
    go to the first in ``methods`` order, then to the smaller k.

    Attributes:
        shapes: one :class:`ShapeResult` per shape, in evaluation order.
        ks: the classical neighbourhood sizes (ascending; empty without classical methods).
        methods: the classical methods (empty if none were run).
        has_model: whether a learned model was evaluated (scores under :data:`MODEL_KEY`).
        has_patch_jet: whether the unweighted jet on the model's patches was evaluated too
            (scores under :data:`PATCH_JET_KEY`; :func:`evaluate` does with every model).

    Raises:
        ValueError: no shapes, a shape missing a score for the model or one (method, k),
            a setting named ``"average"``, or the same shape name twice.
    """

    shapes: tuple[ShapeResult, ...]
    ks: tuple[int, ...]
    methods: tuple[str, ...]
    has_model: bool
    has_patch_jet: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "shapes", tuple(self.shapes))
        object.__setattr__(self, "ks", tuple(sorted(int(k) for k in self.ks)))
        object.__setattr__(self, "methods", tuple(self.methods))
        if not self.shapes:
            raise ValueError("EvaluationReport: expected at least one shape, got none")
        if bool(self.ks) != bool(self.methods):
            raise ValueError(
                f"EvaluationReport: expected ks and methods both empty or both given, got "
                f"ks={self.ks}, methods={self.methods}"
            )
        if not (self.has_model or self.methods):
            raise ValueError("EvaluationReport: expected a model or classical methods, got none")
        expected = set(self.keys)
        names: set[str] = set()
        for shape in self.shapes:
            if shape.name in names:
                raise ValueError(f"EvaluationReport: shape {shape.name!r} appears twice")
            names.add(shape.name)
            if shape.setting == AVERAGE:
                raise ValueError(
                    f"EvaluationReport: expected settings other than {AVERAGE!r} (the column of "
                    f"the mean over settings), got setting {AVERAGE!r} for shape {shape.name!r}"
                )
            missing = sorted(expected - set(shape.scores))
            if missing:
                raise ValueError(
                    f"EvaluationReport: shape {shape.name!r} has no scores for {missing}"
                )

    # ----------------------------------------------------------------- what was evaluated
    @property
    def keys(self) -> tuple[str, ...]:
        """Score keys: :data:`MODEL_KEY` (if a model was evaluated), then every classical key."""
        model = (MODEL_KEY,) if self.has_model else ()
        model += (PATCH_JET_KEY,) if self.has_patch_jet else ()
        return model + tuple(classical_key(m, k) for m in self.methods for k in self.ks)

    @property
    def settings(self) -> tuple[str, ...]:
        """The settings present: those of :data:`SETTINGS` in its order, then any others in
        order of first appearance."""
        present = list(dict.fromkeys(shape.setting for shape in self.shapes))
        known = [s for s in SETTINGS if s in present]
        return tuple(known + [s for s in present if s not in SETTINGS])

    def shape_count(self, setting: str) -> int:
        return sum(shape.setting == setting for shape in self.shapes)

    # ----------------------------------------------------------------- aggregates
    def setting_scores(self, key: str) -> dict[str, Scores]:
        """``{setting: mean Scores over its shapes}`` for one score key."""
        if key not in self.keys:
            raise KeyError(f"no scores for {key!r}; the report has {list(self.keys)}")
        return {
            setting: Scores.mean([s.scores[key] for s in self.shapes if s.setting == setting])
            for setting in self.settings
        }

    def average(self, key: str) -> Scores:
        """The headline: mean over settings of :meth:`setting_scores`."""
        return Scores.mean(list(self.setting_scores(key).values()))

    def best_k(self, method: str) -> dict[str, BestChoice]:
        """``{setting: the k of least RMSE for method}``."""
        if method not in self.methods:
            raise KeyError(f"no classical method {method!r}; the report has {self.methods}")
        return self._best_per_setting([(method, k) for k in self.ks])

    def best_classical(self) -> dict[str, BestChoice]:
        """``{setting: the (method, k) of least RMSE over every classical method and k}``.

        Raises:
            ValueError: the report has no classical methods.
        """
        if not self.methods:
            raise ValueError(
                "EvaluationReport.best_classical: expected a report with classical methods, got "
                f"methods={self.methods}"
            )
        return self._best_per_setting([(m, k) for m in self.methods for k in self.ks])

    def _best_per_setting(self, candidates: list[tuple[str, int]]) -> dict[str, BestChoice]:
        tables = {c: self.setting_scores(classical_key(*c)) for c in candidates}
        best = {}
        for setting in self.settings:
            # min() keeps the first of equal values: candidates are in methods order, k ascending.
            choice = min(candidates, key=lambda c: tables[c][setting].rmse)
            best[setting] = BestChoice(*choice, tables[choice][setting])
        return best

    @staticmethod
    def mean_of_choices(choices: Mapping[str, BestChoice]) -> Scores:
        """Mean over settings of the scores of per-setting choices (their average column)."""
        return Scores.mean([choice.scores for choice in choices.values()])

    def model_improvement(self) -> dict[str, float | None]:
        """``1 - rmse_model / rmse_best_classical`` per setting, and under :data:`AVERAGE` the
        same ratio of the two headline (mean over settings) RMSEs. 0.3 means 30% lower RMSE;
        None where the best classical RMSE is exactly 0 (no relative improvement exists)."""
        if not self.has_model or not self.methods:
            raise ValueError(
                "model_improvement needs both a model and classical methods, got "
                f"has_model={self.has_model} and methods={self.methods}"
            )
        model = self.setting_scores(MODEL_KEY)
        best = self.best_classical()
        ratios = {s: _improvement(model[s].rmse, best[s].scores.rmse) for s in self.settings}
        ratios[AVERAGE] = _improvement(
            self.average(MODEL_KEY).rmse, self.mean_of_choices(best).rmse
        )
        return ratios

    # ----------------------------------------------------------------- output
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict: the per-shape results (what :meth:`from_dict` reads) and,
        for reading by other tools, the per-setting and average aggregates."""
        per_setting: dict[str, dict[str, Any]] = {
            s: {"shapes": self.shape_count(s), "scores": {}} for s in self.settings
        }
        averages: dict[str, Any] = {"scores": {}}
        for key in self.keys:
            for setting, scores in self.setting_scores(key).items():
                per_setting[setting]["scores"][key] = scores.to_dict()
            averages["scores"][key] = self.average(key).to_dict()
        if self.methods:
            for method in self.methods:
                choices = self.best_k(method)
                for setting, choice in choices.items():
                    per_setting[setting].setdefault("best_k", {})[method] = choice.to_dict()
                averages.setdefault("best_k", {})[method] = self.mean_of_choices(choices).to_dict()
            best = self.best_classical()
            for setting, choice in best.items():
                per_setting[setting]["best_classical"] = choice.to_dict()
            averages["best_classical"] = self.mean_of_choices(best).to_dict()
        if self.has_model and self.methods:
            for setting, ratio in self.model_improvement().items():
                target = averages if setting == AVERAGE else per_setting[setting]
                target["model_improvement"] = ratio
        return {
            "format": _JSON_FORMAT,
            "version": _JSON_VERSION,
            "has_model": self.has_model,
            "has_patch_jet": self.has_patch_jet,
            "methods": list(self.methods),
            "ks": list(self.ks),
            "settings": list(self.settings),
            "shapes": [shape.to_dict() for shape in self.shapes],
            "per_setting": per_setting,
            AVERAGE: averages,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Rebuilds a report from :meth:`to_dict` (aggregates are recomputed, not read).

        Raises:
            ValueError: not a graphfit evaluation dict, or another format version.
        """
        if data.get("format") != _JSON_FORMAT or data.get("version") != _JSON_VERSION:
            raise ValueError(
                f"expected a {_JSON_FORMAT!r} version {_JSON_VERSION} dict, got format "
                f"{data.get('format')!r} version {data.get('version')!r}"
            )
        return cls(
            shapes=tuple(ShapeResult.from_dict(shape) for shape in data["shapes"]),
            ks=tuple(data["ks"]),
            methods=tuple(data["methods"]),
            has_model=bool(data["has_model"]),
            has_patch_jet=bool(data.get("has_patch_jet", False)),
        )

    def to_json(self, path: str | os.PathLike[str]) -> None:
        """Writes :meth:`to_dict` as JSON (plain JSON: non-finite numbers are an error)."""
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False)
        Path(path).write_text(text + "\n")

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> Self:
        """Reads a report written by :meth:`to_json`."""
        return cls.from_dict(json.loads(Path(path).read_text()))

    def format_table(self) -> str:
        """A fixed-width text table: RMSE, PGP5 and PGP10 blocks (rows = model, best classical,
        each classical method at its best k; columns = settings present + average), the model's
        improvement over the best classical, and the (method, k) chosen in each setting."""
        return _format_table(self)


def _improvement(model_rmse: float, best_rmse: float) -> float | None:
    return None if best_rmse == 0.0 else 1.0 - model_rmse / best_rmse


# ----------------------------------------------------------------------- the table
_LABEL_WIDTH = 22
_MIN_COLUMN_WIDTH = 9


def _format_table(report: EvaluationReport) -> str:
    columns = [*report.settings, AVERAGE]
    width = max(_MIN_COLUMN_WIDTH, *(len(c) for c in columns)) + 1

    def row(label: str, cells: Sequence[str]) -> str:
        return f"{label:<{_LABEL_WIDTH}}" + "".join(f"{c:>{width}}" for c in cells)

    # label -> {column: Scores}: the rows shown in each block.
    rows: dict[str, dict[str, Scores]] = {}
    if report.has_model:
        rows["model"] = {**report.setting_scores(MODEL_KEY), AVERAGE: report.average(MODEL_KEY)}
    if report.has_patch_jet:
        rows["jet, model's patches"] = {
            **report.setting_scores(PATCH_JET_KEY),
            AVERAGE: report.average(PATCH_JET_KEY),
        }
    choices: dict[str, dict[str, BestChoice]] = {}
    if report.methods:
        choices["best classical"] = report.best_classical()
        for method in report.methods:
            choices[f"{method} (best k)"] = report.best_k(method)
        for label, chosen in choices.items():
            rows[label] = {s: c.scores for s, c in chosen.items()}
            rows[label][AVERAGE] = report.mean_of_choices(chosen)

    counts = [str(report.shape_count(s)) for s in report.settings] + [str(len(report.shapes))]
    lines = [row("", columns), row("shapes", counts)]
    blocks = (
        ("RMSE (degrees)", "rmse", 1.0, "{:.2f}"),
        (f"PGP{_PGP_LOW:g} (%)", "pgp5", _PERCENT, "{:.1f}"),
        (f"PGP{_PGP_HIGH:g} (%)", "pgp10", _PERCENT, "{:.1f}"),
    )
    for title, name, factor, fmt in blocks:
        lines += ["", title]
        for label, values in rows.items():
            lines.append(
                row(label, [fmt.format(getattr(values[c], name) * factor) for c in columns])
            )
        if name == "rmse" and report.has_model and report.methods:
            ratios = report.model_improvement()
            cells = [
                "n/a" if ratios[c] is None else f"{ratios[c] * _PERCENT:+.1f}" for c in columns
            ]
            lines.append(row("model vs best (%)", cells))
    if choices:
        lines += ["", "chosen (method@k)"]
        for label, chosen in choices.items():
            cells = [classical_key(chosen[s].method, chosen[s].k) for s in report.settings]
            lines.append(row(label, [*cells, ""]))
    lines += [
        "",
        f"RMSE: unoriented angle, mean over the shapes of a setting; {AVERAGE}: mean over the "
        f"{len(report.settings)} settings shown.",
    ]
    if choices:
        lines.append("Best k and best classical: chosen per setting on these shapes (an oracle).")
    if report.has_model and choices:
        lines.append("model vs best: 1 - RMSE(model) / RMSE(best classical); > 0: model better.")
    if report.has_patch_jet:
        lines.append(
            "jet, model's patches: the model's jet order fitted with uniform weights and no "
            "offsets to the points of the model's own patches, every pass's (what the network adds "
            "is the difference)."
        )
    return "\n".join(lines)
