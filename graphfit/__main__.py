"""``python -m graphfit``: the command-line interface (see graphfit.cli and graphfit._entry)."""

from graphfit._entry import run

raise SystemExit(run())
