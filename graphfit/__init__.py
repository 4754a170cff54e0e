"""graphfit: learned normal estimation for 3D point clouds (GraphFit, ECCV 2022).

    >>> import graphfit
    >>> normals = graphfit.estimate_normals(points)          # the shipped pretrained model
    >>> graphfit.estimate_file("scan.laz", "scan_normals.laz")  # a file, with all it holds

Importing the package sets ``__version__`` and nothing else: no torch, no file I/O, thread
setup or device probing, so that the ``graphfit`` command can catch Ctrl-C before its first
heavy import. Every public name (``estimate_normals``, ``estimate_file``, ``GraphFit``,
``train``, the submodules ``losses``, ``nn`` and ``ops``...) is imported on first access (PEP
562). The C++ operator library (``graphfit._C``, after torch) is loaded by :mod:`graphfit.ops`,
which every module that runs an operator imports.
"""

import importlib

from graphfit._version import __version__

# Names imported on first access (PEP 562): name -> the module that defines it.
_LAZY_NAMES = {
    "GraphFit": "graphfit.nn",
    "GraphFitConfig": "graphfit.nn",
    "TrainConfig": "graphfit.training",
    "estimate_file": "graphfit.files",
    "estimate_normals": "graphfit.inference",
    "evaluate": "graphfit.evaluation",
    "load_pretrained": "graphfit.inference",
    "load_train_config": "graphfit.training",
    "orient_normals": "graphfit.orient",
    "patch_sampling": "graphfit.inference",
    "train": "graphfit.training",
}
# Submodules that are public names of the package, imported on first access.
_LAZY_SUBMODULES = ("losses", "nn", "ops")

__all__ = [
    "GraphFit",
    "GraphFitConfig",
    "TrainConfig",
    "__version__",
    "estimate_file",
    "estimate_normals",
    "evaluate",
    "load_pretrained",
    "load_train_config",
    "losses",
    "nn",
    "ops",
    "orient_normals",
    "patch_sampling",
    "train",
]


def __getattr__(name: str) -> object:
    """Imports a public name (or submodule) of the package when it is first used."""
    if name in _LAZY_SUBMODULES:
        value = importlib.import_module(f"graphfit.{name}")
    elif name in _LAZY_NAMES:
        value = getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    else:
        raise AttributeError(f"module 'graphfit' has no attribute {name!r}")
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY_NAMES, *_LAZY_SUBMODULES})
