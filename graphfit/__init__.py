"""graphfit: learned normal estimation for 3D point clouds (GraphFit, ECCV 2022).

    >>> import graphfit
    >>> normals = graphfit.estimate_normals(points)          # the shipped pretrained model

Importing the package loads the C++ operator library (``graphfit._C``) and the Python modules
that estimating normals needs; it does no file I/O, thread setup or device probing.
``graphfit.train``, ``graphfit.TrainConfig`` and ``graphfit.load_train_config`` (from
:mod:`graphfit.training`) and ``graphfit.evaluate`` (from :mod:`graphfit.evaluation`) are
imported on first use, so that ``import graphfit`` stays cheap.
"""

import importlib
from typing import Any

import torch  # noqa: F401  (libtorch must be loaded before the operator library)

from graphfit import (
    _C,  # noqa: F401  (registers the graphfit:: operators)
    losses,
    nn,
    ops,
)
from graphfit._version import __version__
from graphfit.inference import estimate_normals, load_pretrained, patch_sampling
from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.orient import orient_normals

# Names imported on first access (PEP 562): name -> the module that defines it.
_LAZY_NAMES = {
    "TrainConfig": "graphfit.training",
    "evaluate": "graphfit.evaluation",
    "load_train_config": "graphfit.training",
    "train": "graphfit.training",
}

__all__ = [
    "GraphFit",
    "GraphFitConfig",
    "TrainConfig",
    "__version__",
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


def __getattr__(name: str) -> Any:
    """Imports the training and evaluation entry points when they are first used."""
    if name not in _LAZY_NAMES:
        raise AttributeError(f"module 'graphfit' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY_NAMES})
