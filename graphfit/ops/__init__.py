"""The graphfit operators: kNN queries and patch extraction on a cloud, feature-space kNN graphs
(and the fused edge MLPs of inference and training) and jet fitting.

Each is a C++ torch operator (namespace ``graphfit``) with a pure-PyTorch twin in
:mod:`graphfit.ops.reference`. Importing this package loads the operator library
(``graphfit._C``, which registers the ``graphfit::`` operators) before its wrappers, which
register fake kernels and autograd formulas on those operators: ``import graphfit`` alone
loads neither.
"""

import torch  # noqa: F401  (libtorch must be loaded before the operator library)

from graphfit import _C  # noqa: F401  (registers the graphfit:: operators)
from graphfit.ops._edge_mlp import edge_mlp_max
from graphfit.ops._edge_mlp_train import edge_mlp_max_train
from graphfit.ops._feature_knn import feature_knn
from graphfit.ops._jet import jet_curvatures, jet_fit, jet_normals_at
from graphfit.ops._jet_orders import (
    MAX_JET_ORDER,
    MIN_JET_ORDER,
    jet_coefficient_count,
    jet_monomials,
    jet_order_of,
)
from graphfit.ops._patches import KDTree, extract_patches, knn
from graphfit.ops._results import EdgeMlpStatistics, JetFit, Knn, Patches

__all__ = [
    "MAX_JET_ORDER",
    "MIN_JET_ORDER",
    "JetFit",
    "KDTree",
    "Knn",
    "Patches",
    "EdgeMlpStatistics",
    "edge_mlp_max",
    "edge_mlp_max_train",
    "extract_patches",
    "feature_knn",
    "jet_coefficient_count",
    "jet_curvatures",
    "jet_fit",
    "jet_monomials",
    "jet_normals_at",
    "jet_order_of",
    "knn",
]
