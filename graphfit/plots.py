"""Charts of an evaluation: per-setting bar charts of the angle RMSE of the model against the
classical estimators (:class:`graphfit.evaluation.EvaluationReport`), drawn with matplotlib's
Agg canvas and written atomically."""

import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from graphfit.evaluation_report import AVERAGE, EvaluationReport
from graphfit.render import save_figure

__all__ = ["plot_evaluation"]

# One panel per setting, this many in a row, each this large (inches).
_PANELS_PER_ROW = 4
_PANEL_SIZE = (3.6, 3.0)
# The model's bar, then one colour per classical method (matplotlib's default cycle).
_MODEL_COLOR = "#d62728"
_METHOD_COLORS = ("#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
# Headroom above the tallest bar of a panel, for its value label.
_HEADROOM = 1.18
# Height (inches) added to the panels for the picture's title.
_TITLE_INCHES = 0.6
# Font sizes (points) of the picture's title, of each panel's title and of the bars' labels.
_TITLE_FONT_SIZE, _PANEL_TITLE_FONT_SIZE, _LABEL_FONT_SIZE = 11, 10, 8


def _bars(report: EvaluationReport) -> dict[str, list[tuple[str, float, str]]]:
    """{setting or "average": [(label, RMSE, colour), ...]}: the model, then each classical
    method at its best k in that setting (chosen with the ground truth, as the table does)."""
    bars: dict[str, list[tuple[str, float, str]]] = {}
    columns = (*report.settings, AVERAGE)
    if report.has_model:
        per_setting = {s: score.rmse for s, score in report.setting_scores("model").items()}
        per_setting[AVERAGE] = report.average("model").rmse
        for column in columns:
            bars.setdefault(column, []).append(("model", per_setting[column], _MODEL_COLOR))
    for index, method in enumerate(report.methods):
        color = _METHOD_COLORS[index % len(_METHOD_COLORS)]
        choices = report.best_k(method)
        for setting, choice in choices.items():
            bars.setdefault(setting, []).append(
                (f"{method}\nk={choice.k}", choice.scores.rmse, color)
            )
        mean = EvaluationReport.mean_of_choices(choices).rmse
        bars.setdefault(AVERAGE, []).append((f"{method}\nbest k", mean, color))
    return {column: bars[column] for column in columns}


def plot_evaluation(
    report: EvaluationReport, path: str | os.PathLike[str], *, title: str | None = None
) -> Path:
    """Writes bar charts of an evaluation: one panel per setting and one for the average over
    settings, each with the angle RMSE (degrees) of the model and of every classical method at
    its best k for that setting, the value on each bar.

    Args:
        report: what :func:`graphfit.evaluate` returned (or read back from its JSON).
        path: the picture file (:data:`graphfit.render.PICTURE_EXTENSIONS`).
        title: the picture's title; default: what was evaluated.

    Returns:
        The path written.

    Raises:
        TypeError: ``report`` is not an EvaluationReport.
        ValueError, FileNotFoundError: the errors of :func:`graphfit.render.save_figure`.
    """
    if not isinstance(report, EvaluationReport):
        raise TypeError(
            f"plot_evaluation: expected an EvaluationReport, got {type(report).__name__}"
        )
    bars = _bars(report)
    rows = -(-len(bars) // _PANELS_PER_ROW)
    columns = min(len(bars), _PANELS_PER_ROW)
    figure = Figure(
        figsize=(_PANEL_SIZE[0] * columns, _PANEL_SIZE[1] * rows + _TITLE_INCHES),
        layout="constrained",
    )
    for index, (setting, entries) in enumerate(bars.items()):
        axes = figure.add_subplot(rows, columns, index + 1)
        labels, values, colors = zip(*entries, strict=True)
        positions = np.arange(len(entries))
        drawn = axes.bar(positions, values, color=colors)
        axes.bar_label(drawn, fmt="%.2f", fontsize=_LABEL_FONT_SIZE)
        axes.set_xticks(positions, labels, fontsize=_LABEL_FONT_SIZE)
        axes.set_ylim(0, max(values) * _HEADROOM)
        shapes = sum(report.shape_count(s) for s in report.settings)
        count = shapes if setting == AVERAGE else report.shape_count(setting)
        name = "average over settings" if setting == AVERAGE else setting
        axes.set_title(
            f"{name} ({count} shape{'s' * (count != 1)})", fontsize=_PANEL_TITLE_FONT_SIZE
        )
        if index % columns == 0:
            axes.set_ylabel("angle RMSE (degrees)")
    shown = title or (
        "Normal angle RMSE per setting, lower is better (classical k: the best per setting, "
        "chosen with the ground truth)"
    )
    figure.suptitle(shown, fontsize=_TITLE_FONT_SIZE)
    return save_figure(figure, path, "plot_evaluation")
