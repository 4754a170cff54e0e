"""The ``graphfit`` console script and ``python -m graphfit``: Ctrl-C at any moment is one line.

The command line's modules import torch and the operator library, which takes a second or two;
this module imports nothing heavy itself, so that a Ctrl-C during those imports (or while the
arguments are parsed) is caught here rather than shown as a traceback. Once a command runs,
:func:`graphfit.cli.main` reports it with the command's name.
"""

import sys

from graphfit.exit_codes import INTERRUPTED_EXIT_CODE

__all__ = ["run"]


def run() -> int:
    """Runs the command line on ``sys.argv``; returns its exit code (130 after Ctrl-C)."""
    try:
        from graphfit.cli import main

        return main()
    except KeyboardInterrupt:
        print("graphfit: interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT_CODE
