"""graphfit: learned normal estimation for 3D point clouds (GraphFit, ECCV 2022).

    >>> import graphfit
    >>> normals = graphfit.estimate_normals(points)          # the shipped pretrained model

Importing the package loads the C++ operator library (``graphfit._C``) and the Python modules;
it does no file I/O, thread setup or device probing. ``graphfit.train`` and
``graphfit.evaluate`` are the library functions of :mod:`graphfit.training` and
:mod:`graphfit.evaluation`.
"""

import torch  # noqa: F401  (libtorch must be loaded before the operator library)

from graphfit import (
    _C,  # noqa: F401  (registers the graphfit:: operators)
    losses,
    nn,
    ops,
)
from graphfit._version import __version__
from graphfit.evaluation import evaluate
from graphfit.inference import estimate_normals, load_pretrained, patch_sampling
from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.orient import orient_normals
from graphfit.training import train

__all__ = [
    "GraphFit",
    "GraphFitConfig",
    "__version__",
    "estimate_normals",
    "evaluate",
    "load_pretrained",
    "losses",
    "nn",
    "ops",
    "orient_normals",
    "patch_sampling",
    "train",
]
