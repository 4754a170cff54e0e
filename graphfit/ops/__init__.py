"""The graphfit operators: patch extraction, feature-space edge features (and the fused edge MLP
of inference) and jet fitting.

Each is a C++ torch operator (namespace ``graphfit``) with a pure-PyTorch twin in
:mod:`graphfit.ops.reference`. Importing this package loads the operator library
(``graphfit._C``, which registers the ``graphfit::`` operators) before its wrappers, which
register fake kernels and autograd formulas on those operators: ``import graphfit`` alone
loads neither.
"""

import torch  # noqa: F401  (libtorch must be loaded before the operator library)

from graphfit import _C  # noqa: F401  (registers the graphfit:: operators)
from graphfit.ops._edge_mlp import edge_mlp_max
from graphfit.ops._edges import EdgeFeatures, edge_features, feature_knn
from graphfit.ops._jet import (
    JetFit,
    jet_coefficient_count,
    jet_curvatures,
    jet_fit,
    jet_monomials,
    jet_normals_at,
    jet_order_of,
)
from graphfit.ops._patches import KDTree, Patches, extract_patches

__all__ = [
    "EdgeFeatures",
    "JetFit",
    "KDTree",
    "Patches",
    "edge_features",
    "edge_mlp_max",
    "extract_patches",
    "feature_knn",
    "jet_coefficient_count",
    "jet_curvatures",
    "jet_fit",
    "jet_monomials",
    "jet_normals_at",
    "jet_order_of",
]
