"""``graphfit evaluate``: the PCPNet protocol on a list of shapes, from the command line."""

import argparse
from pathlib import Path

from graphfit.cli.common import (
    FORMATTER,
    add_frame_flips,
    add_patch_neighbors,
    add_quiet,
    add_support_passes,
    count_argument,
    load_model,
)
from graphfit.evaluation import evaluate
from graphfit.io import atomic_path, check_output_path
from graphfit.plots import plot_evaluation
from graphfit.render import check_picture_path

__all__ = ["add_evaluate_command", "run_evaluate", "shape_list_path"]

_REPORT_EXTENSIONS = (".json",)


def shape_list_path(path: str, data: str) -> Path:
    """The shape list as given, or inside --data when it is not found as given."""
    given = Path(path)
    if given.is_file() or given.is_absolute():
        return given
    inside = Path(data) / given
    if inside.is_file():
        return inside
    raise FileNotFoundError(f"shape list not found: {given} (nor {inside})")


def run_evaluate(args: argparse.Namespace) -> int:
    """Runs ``graphfit evaluate``; returns the exit code (0)."""
    shape_list = shape_list_path(args.list, args.data)
    if args.json is not None:
        check_output_path(args.json, [shape_list], extensions=_REPORT_EXTENSIONS, kind="report")
    if args.plot is not None:
        check_picture_path(args.plot, "--plot")
    model = load_model(args.checkpoint).for_inference() if args.checkpoint else None
    report = evaluate(
        args.data,
        shape_list,
        model=model,
        max_eval_points=args.max_eval_points,
        progress=not args.quiet,
        patch_neighbors=args.patch_neighbors,
        support_passes=args.support_passes,
        frame_flips=args.frame_flips,
    )
    print(report.format_table())
    if args.json:
        with atomic_path(args.json) as temporary:
            report.to_json(temporary)
    if args.plot:
        plot_evaluation(report, args.plot)
    return 0


def add_evaluate_command(commands) -> None:
    """Adds ``evaluate`` to the subcommands ``commands``."""
    evaluation = commands.add_parser(
        "evaluate",
        help="PCPNet-protocol evaluation",
        description="Scores a model and the classical estimators on a list of PCPNet-format "
        "shapes (see graphfit.evaluation).\n\nShape names tell the setting: <stem>_clean, "
        "_noise_low, ... as prepare-data writes them, or the PCPNet dataset's own names\n"
        "(fandisk100k, _noise_white_1.00e-02, _ddist_minmax, _ddist_minmax_layers).\n\n"
        "Example:\n  graphfit evaluate --data pcpnet --list testset_all.txt --checkpoint "
        "runs/small/best.pt --json eval.json --plot eval.png",
        formatter_class=FORMATTER,
    )
    evaluation.add_argument("--data", required=True, help="PCPNet-format dataset folder")
    evaluation.add_argument(
        "--list", required=True, help="shape list file (as given, else inside --data)"
    )
    evaluation.add_argument("--checkpoint", help="model to evaluate (default: classical only)")
    evaluation.add_argument("--json", help="write the full report as JSON here")
    evaluation.add_argument(
        "--plot",
        metavar="OUT.png",
        help="draw per-setting bar charts of the RMSE (the model against each classical method "
        "at its best k) here (.png, .pdf or .svg)",
    )
    evaluation.add_argument(
        "--max-eval-points",
        type=count_argument,
        help="evaluate the first N evaluation points of each shape (default: all)",
    )
    add_patch_neighbors(evaluation)
    add_support_passes(evaluation)
    add_frame_flips(evaluation)
    add_quiet(evaluation)
    evaluation.set_defaults(run=run_evaluate)
