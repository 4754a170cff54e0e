"""``python -m graphfit``: the command-line interface (see graphfit.cli)."""

from graphfit.cli import main

raise SystemExit(main())
