"""The package version (its own module, so that submodules can read it without cycles)."""

__version__ = "0.1.0"
