"""The graphfit command line: a thin shell over the library functions.

Commands:
  graphfit demo                           normals of the shipped demo cloud, with their errors
  graphfit estimate INPUT... -o OUTPUT    normals of point cloud files (LAS/LAZ, PLY, text, NPY,
                                          meshes), written with everything the inputs held
  graphfit prepare-data MESHES OUT --validation NAME ...
                                          a PCPNet-format dataset from meshes, with splits
  graphfit train --config FILE [--set KEY=VALUE ...] [--resume STATE|CHECKPOINT]
  graphfit evaluate --data ROOT --list FILE [--checkpoint PATH] [--json OUT] [--plot OUT.png]
  graphfit render CLOUD -o VIEW.png [--style shade|glyphs]
                                          a picture of the normals stored in a file

Errors are one line on stderr with exit code 1 (usage errors too); Ctrl-C stops with one line
and exit code 130 at any moment (while torch loads too), leaving no partial output file.
"graphfit COMMAND --help" shows a command's options, defaults and examples.
"""

import argparse
import sys
from collections.abc import Sequence
from typing import NoReturn

from graphfit import __version__
from graphfit.cli.common import FORMATTER, add_quiet
from graphfit.cli.estimate import add_estimate_command
from graphfit.cli.evaluate import add_evaluate_command
from graphfit.cli.render import add_render_command
from graphfit.data.pcpnet import DEFAULT_EVAL_POINTS, DEFAULT_SHAPE_POINTS
from graphfit.exit_codes import ERROR_EXIT_CODE, INTERRUPTED_EXIT_CODE

__all__ = ["ERROR_EXIT_CODE", "INTERRUPTED_EXIT_CODE", "ArgumentParser", "build_parser", "main"]


class ArgumentParser(argparse.ArgumentParser):
    """argparse with the command line's error contract: one line on stderr, exit code 1."""

    def error(self, message: str) -> NoReturn:
        self.exit(ERROR_EXIT_CODE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _demo(args: argparse.Namespace) -> int:
    from graphfit.demo import run_demo

    run_demo(output_dir=args.output, progress=not args.quiet)
    return 0


def _prepare_data(args: argparse.Namespace) -> int:
    from graphfit.data.prepare import prepare_dataset

    summary = prepare_dataset(
        args.meshes,
        args.out,
        args.validation,
        count=args.count,
        eval_count=args.eval_count,
        seed=args.seed,
    )
    if not args.quiet:
        print(
            f"wrote {len(summary['train_shapes'])} training and "
            f"{len(summary['validation_shapes'])} validation shapes to {args.out}"
        )
    return 0


def _train(args: argparse.Namespace) -> int:
    from graphfit.training import load_train_config, parse_overrides, train

    config = load_train_config(args.config, parse_overrides(args.set))
    print(f"final checkpoint: {train(config, resume=args.resume, progress=not args.quiet)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``graphfit`` parser with every subcommand; each sets ``run``, its handler."""
    parser = ArgumentParser(prog="graphfit", description=__doc__, formatter_class=FORMATTER)
    parser.add_argument("--version", action="version", version=f"graphfit {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = commands.add_parser(
        "demo", help="estimate normals of the shipped demo cloud", formatter_class=FORMATTER
    )
    demo.add_argument(
        "-o",
        "--output",
        default="graphfit-demo",
        help="folder for the demo's files (default: ./graphfit-demo)",
    )
    add_quiet(demo)
    demo.set_defaults(run=_demo)

    add_estimate_command(commands)

    prepare = commands.add_parser(
        "prepare-data", help="sample a PCPNet-format dataset", formatter_class=FORMATTER
    )
    prepare.add_argument("meshes", help="folder of triangle meshes")
    prepare.add_argument("out", help="output dataset folder")
    prepare.add_argument(
        "--validation", nargs="+", required=True, help="mesh names held out for validation"
    )
    prepare.add_argument(
        "--count",
        type=int,
        default=DEFAULT_SHAPE_POINTS,
        help="points per shape (default: %(default)s)",
    )
    prepare.add_argument(
        "--eval-count",
        type=int,
        default=DEFAULT_EVAL_POINTS,
        help="evaluation points (default: %(default)s)",
    )
    prepare.add_argument("--seed", type=int, default=0, help="(default: %(default)s)")
    add_quiet(prepare)
    prepare.set_defaults(run=_prepare_data)

    train = commands.add_parser(
        "train", help="train a model from a TOML config", formatter_class=FORMATTER
    )
    train.add_argument("--config", required=True, help="TOML file (see configs/)")
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (repeatable), e.g. --set batch_size=32",
    )
    train.add_argument(
        "--resume",
        help="last_state.pt of an interrupted run, or its folder (exact); or a checkpoint the run "
        "wrote, e.g. its last.pt carried to another machine (its weights and point of the "
        "schedule, a fresh optimizer)",
    )
    add_quiet(train)
    train.set_defaults(run=_train)

    add_evaluate_command(commands)
    add_render_command(commands)
    return parser


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text or repr(error)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code: 0, 1 for any error (one line on stderr),
    130 after Ctrl-C."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help, --version (0) and usage errors (1)
        return done.code if isinstance(done.code, int) else ERROR_EXIT_CODE
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print(f"graphfit {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
    except Exception as error:  # noqa: BLE001  (any failure: one line and exit code 1)
        print(f"graphfit {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return ERROR_EXIT_CODE
