"""The command line's exit codes, shared by :mod:`graphfit.cli` and the console script
(``graphfit._entry``, above it): imports nothing, so that the script has them before torch."""

__all__ = ["ERROR_EXIT_CODE", "INTERRUPTED_EXIT_CODE"]

#: Exit code of every error, usage errors included.
ERROR_EXIT_CODE = 1
#: Exit code of a run stopped by Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED_EXIT_CODE = 130
