"""The ``graphfit`` command line: a thin shell over the library functions.

    graphfit demo                      normals of the shipped demo cloud, with their errors
"""

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    from graphfit.demo import run_demo

    run_demo(output_dir=args.output, progress=not args.quiet)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="graphfit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="estimate normals of the shipped demo cloud")
    demo.add_argument("-o", "--output", default="graphfit-demo",
                      help="folder for the demo's files (default: ./graphfit-demo)")
    demo.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(run=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit code. Errors are one line on stderr, exit 1."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, TypeError, FileNotFoundError, RuntimeError) as error:
        print(f"graphfit {args.command}: error: {error}", file=sys.stderr)
        return 1
