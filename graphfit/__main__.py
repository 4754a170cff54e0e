"""``python -m graphfit``: the command-line interface (see graphfit.cli and graphfit._entry)."""

import os
import sys

from graphfit._entry import run
from graphfit.exit_codes import INTERRUPTED_EXIT_CODE

exit_code = run()
if exit_code == INTERRUPTED_EXIT_CODE:
    # CPython remembers a KeyboardInterrupt that escaped any eval() of a string (collections.
    # namedtuple runs one per class, so imports do) even after it is caught, and at the end of
    # ``-m`` (not of a script) kills the process by SIGINT instead of returning this code. The
    # command has closed its files and workers by now: end here, before that check.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(exit_code)
raise SystemExit(exit_code)
