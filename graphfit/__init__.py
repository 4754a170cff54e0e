"""graphfit: learned normal estimation for 3D point clouds (GraphFit, ECCV 2022).

Importing the package loads the C++ operator library (``graphfit._C``) and nothing else.
"""

import torch  # noqa: F401  (libtorch must be loaded before the operator library)

from graphfit import (
    _C,  # noqa: F401  (registers the graphfit:: operators)
    losses,
    nn,
    ops,
)
from graphfit.nn import GraphFit, GraphFitConfig

__version__ = "0.1.0"

__all__ = ["GraphFit", "GraphFitConfig", "losses", "nn", "ops", "__version__"]
