"""The operators' result types, shared by their wrappers and their pure-PyTorch twins
(:mod:`graphfit.ops.reference`)."""

from typing import NamedTuple

from torch import Tensor

__all__ = ["EdgeMlpStatistics", "JetFit", "Knn", "Patches"]


class Knn(NamedTuple):
    """The k nearest neighbours of each centre.

    Attributes:
        idx: (Q, k) int64 neighbour indices, sorted by increasing distance (ties by index), the
            centre first: the ``idx`` of :class:`Patches`.
        sqdist: (Q, k) squared Euclidean distances from the centre to ``idx``, in the dtype of
            the points, non-decreasing along each row.
    """

    idx: Tensor
    sqdist: Tensor


class Patches(NamedTuple):
    """k-nearest-neighbour patches in their local frames.

    Attributes:
        idx: (Q, k) int64 neighbour indices, sorted by increasing distance (ties by index), the
            centre first.
        patches: (Q, k, 3) ``rotation^T (points[idx] - center) / scale``: centre at the origin,
            inside the unit ball, z the direction of least variance.
        rotation: (Q, 3, 3) orthonormal, det +1, columns = principal axes by decreasing variance.
        scale: (Q,) largest distance from the centre to its k neighbours (1 if all coincide).
    """

    idx: Tensor
    patches: Tensor
    rotation: Tensor
    scale: Tensor


class JetFit(NamedTuple):
    """Attributes:
    beta: (B, (n+1)(n+2)/2) coefficients in the order 1, x, y, x^2, xy, y^2, x^3, ...
    normal: (B, 3) unit normal of the jet at the origin.
    neighbor_normals: (B, P, 3) unit normals of the jet at the (x, y) of every patch point.
    fitted_order: (B,) int64 order actually fitted (lower than requested for degenerate patches).
    """

    beta: Tensor
    normal: Tensor
    neighbor_normals: Tensor
    fitted_order: Tensor


class EdgeMlpStatistics(NamedTuple):
    """What :func:`edge_mlp_max_train` returns.

    Attributes:
        out: (B, P, C_L) the max-pooled output.
        means: L + 1 vectors (C_l), the batch means of the layers' pre-activations z_l.
        variances: L + 1 vectors (C_l), their biased batch variances (what BatchNorm normalises
            with in training; its running variance takes the unbiased E / (E - 1) times this).
    """

    out: Tensor
    means: list[Tensor]
    variances: list[Tensor]
