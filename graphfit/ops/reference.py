"""Pure-PyTorch twins of every graphfit operator: same arguments, same semantics, same outputs.

They are the ground truth of the tests, the baseline of the benchmarks and a readable statement of
the math. They favour clarity over speed (``extract_patches_ref`` is brute force) and are
differentiable by autograd where the C++ operator is. :func:`edge_features_ref` has no C++
operator: it writes out the EdgeConv input, for the model's reference route, and is what
:func:`edge_mlp_max_ref` computes without forming it.
"""

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from graphfit.ops._jet_orders import jet_coefficient_count, jet_monomials
from graphfit.ops._results import EdgeMlpStatistics, JetFit, Knn, Patches

__all__ = [
    "MIN_JET_PIVOT",
    "EdgeFeatures",
    "edge_features_ref",
    "edge_mlp_max_ref",
    "extract_patches_ref",
    "feature_knn_ref",
    "jet_fit_ref",
    "knn_ref",
]

# Smallest squared Cholesky pivot of the normalised normal equations at which a jet order is
# accepted (kMinJetPivot in csrc/jet_solver.h).
MIN_JET_PIVOT = 1e-12
# Centres per chunk of the brute-force distance matrix of knn_ref and extract_patches_ref (bounds
# its memory).
_CENTERS_PER_CHUNK = 1024


class EdgeFeatures(NamedTuple):
    """Attributes:
    idx: (B, P, k) int64 feature-space neighbours, the point itself first.
    edges: (B, 2C, P, k) the EdgeConv input ``[f_j - f_i, f_i]``.
    """

    idx: Tensor
    edges: Tensor


def _canonical_sign(axes: Tensor) -> Tensor:
    """Flips each (..., 3) axis so that its largest-magnitude component (first on ties) is > 0."""
    largest = axes.abs().argmax(-1, keepdim=True)
    sign = torch.where(axes.gather(-1, largest) < 0, -1.0, 1.0).to(axes.dtype)
    return axes * sign


def knn_ref(points: Tensor, center_idx: Tensor, k: int) -> Knn:
    """Brute-force twin of :func:`graphfit.ops.knn` (see it for the contract): all distances
    and a stable sort, so ties go to the lower index."""
    idx = _nearest_chunked(points, center_idx, k)
    sqdist = (points[idx] - points[center_idx][:, None, :]).square().sum(-1)  # (Q, k)
    return Knn(idx, sqdist)


def extract_patches_ref(points: Tensor, center_idx: Tensor, k: int) -> Patches:
    """Brute-force twin of :func:`graphfit.ops.extract_patches` (see it for the contract)."""
    idx = _nearest_chunked(points, center_idx, k)

    cloud = points.double()
    offsets = cloud[idx] - cloud[idx[:, :1]]  # (Q, k, 3), the centre first
    radius = offsets.norm(dim=-1).amax(-1) if k else cloud.new_zeros(idx.shape[0])
    coincident = radius == 0
    centered = offsets - offsets.mean(1, keepdim=True)
    _, vectors = torch.linalg.eigh(centered.transpose(1, 2) @ centered)  # ascending eigenvalues
    first_axis = _canonical_sign(vectors[..., 2])
    normal_axis = _canonical_sign(vectors[..., 0])
    frame = torch.stack([first_axis, torch.linalg.cross(normal_axis, first_axis), normal_axis], -1)
    identity = torch.eye(3, dtype=cloud.dtype).expand_as(frame)
    frame = torch.where(coincident[:, None, None], identity, frame)
    scale = torch.where(coincident, 1.0, radius)
    patches = offsets @ frame / scale[:, None, None]
    dtype = points.dtype
    return Patches(idx, patches.to(dtype), frame.to(dtype), scale.to(dtype))


def _nearest_chunked(points: Tensor, center_idx: Tensor, k: int) -> Tensor:
    """:func:`_nearest` in chunks of :data:`_CENTERS_PER_CHUNK` centres."""
    chunks = [
        _nearest(points, center_idx[start : start + _CENTERS_PER_CHUNK], k)
        for start in range(0, center_idx.shape[0], _CENTERS_PER_CHUNK)
    ]
    return torch.cat(chunks) if chunks else center_idx.new_empty((0, k))


def _nearest(points: Tensor, centers: Tensor, k: int) -> Tensor:
    """(Q, k) indices of the k nearest points, by (squared distance, index), the centre first."""
    squared = ((points[centers][:, None, :] - points[None, :, :]) ** 2).sum(-1)  # (Q, N)
    squared[torch.arange(centers.shape[0]), centers] = -1.0  # the centre goes first
    order = torch.sort(squared, dim=1, stable=True).indices
    return order[:, :k]


def feature_knn_ref(features: Tensor, k: int) -> Tensor:
    """Twin of :func:`graphfit.ops.feature_knn`: distances by a matrix product and a stable
    sort, so ties go to the lower index."""
    with torch.no_grad():
        gram = torch.bmm(features.transpose(1, 2), features)  # (B, P, P)
        key = features.square().sum(1)[:, None, :] - 2 * gram  # |f_j|^2 - 2 f_i . f_j
        key.diagonal(dim1=1, dim2=2).fill_(-torch.inf)  # the point itself first
        return torch.sort(key, dim=-1, stable=True).indices[..., :k]  # (B, P, k)


def edge_features_ref(features: Tensor, k: int) -> EdgeFeatures:
    """The EdgeConv input of DGCNN (Wang et al. 2019) on the :func:`feature_knn_ref` graph, by
    gathers (differentiable by autograd with respect to ``features``).

    Args:
        features: (B, C, P) float, the features of the P points of B patches.
        k: neighbours per point, 1 <= k <= P, the point itself included.

    Returns:
        :class:`EdgeFeatures`: ``idx`` (B, P, k) as :func:`graphfit.ops.feature_knn` returns
        it, and ``edges`` (B, 2C, P, k) with ``edges[b, :C, i, n] = f[b, :, idx[b, i, n]] -
        f[b, :, i]`` and ``edges[b, C:, i, n] = f[b, :, i]``.
    """
    batch, channels, points = features.shape
    idx = feature_knn_ref(features, k)
    by_point = features.transpose(1, 2)  # (B, P, C)
    neighbors = torch.gather(
        by_point[:, None, :, :].expand(batch, points, points, channels),
        2,
        idx[..., None].expand(batch, points, k, channels),
    )  # (B, P, k, C)
    center = by_point[:, :, None, :].expand(batch, points, k, channels)
    edges = torch.cat([neighbors - center, center], dim=-1).permute(0, 3, 1, 2)  # (B, 2C, P, k)
    return EdgeFeatures(idx, edges.contiguous())


def edge_mlp_max_ref(
    per_neighbor: Tensor,
    per_center: Tensor,
    idx: Tensor,
    weights: list[Tensor],
    shifts: list[Tensor],
    negative_slope: float,
) -> Tensor:
    """Twin of :func:`graphfit.ops.edge_mlp_max`, with the (B, P, k, C) edge activations written
    out (differentiable by autograd)."""
    batch, points, k = idx.shape
    flat = idx.reshape(batch, points * k, 1).expand(-1, -1, per_neighbor.shape[2])
    gathered = per_neighbor.gather(1, flat).view(batch, points, k, -1)  # (B, P, k, C_0)
    hidden = F.leaky_relu(gathered + per_center[:, :, None], negative_slope)
    for weight, shift in zip(weights, shifts, strict=True):
        hidden = F.leaky_relu(hidden @ weight.T + shift[:, :, None], negative_slope)
    return hidden.amax(2)


def edge_mlp_max_train_ref(
    per_neighbor: Tensor,
    per_center: Tensor,
    idx: Tensor,
    weights: list[Tensor],
    shifts: list[Tensor | None],
    gammas: list[Tensor],
    betas: list[Tensor],
    eps: float,
    negative_slope: float,
) -> EdgeMlpStatistics:
    """Twin of :func:`graphfit.ops.edge_mlp_max_train`: the (B, P, k, C) pre-activations written
    out, BatchNorm from their batch statistics, differentiable by autograd."""
    batch, points, k = idx.shape
    flat = idx.reshape(batch, points * k, 1).expand(-1, -1, per_neighbor.shape[2])
    gathered = per_neighbor.gather(1, flat).view(batch, points, k, -1)  # (B, P, k, C_0)
    pre_activation = gathered + per_center[:, :, None]
    means, variances = [], []
    for layer, (gamma, beta) in enumerate(zip(gammas, betas, strict=True)):
        rows = pre_activation.reshape(-1, pre_activation.shape[-1])
        mean, variance = rows.mean(0), rows.var(0, correction=0)
        means.append(mean.detach())
        variances.append(variance.detach())
        normalised = (pre_activation - mean) * torch.rsqrt(variance + eps)
        hidden = F.leaky_relu(gamma * normalised + beta, negative_slope)
        if layer == len(weights):
            break
        # In the weight's dtype, as the kernel multiplies (bfloat16 weights round the inputs).
        weight = weights[layer]
        pre_activation = (hidden.to(weight.dtype) @ weight.T).to(hidden.dtype)
        if shifts[layer] is not None:
            pre_activation = pre_activation + shifts[layer][:, :, None]
    return EdgeMlpStatistics(hidden.amax(2), means, variances)


def _evaluate(gamma: Tensor, u: Tensor, v: Tensor, order: int, derivative: str = "") -> Tensor:
    """Values (B, P) at (u, v) of the polynomials with coefficients gamma (B, n_coef), or of their
    derivative d/du ("u") or d/dv ("v")."""
    total = torch.zeros_like(u)
    for k, (a, b) in enumerate(jet_monomials(order)):
        if derivative == "u":
            term = a * u ** max(a - 1, 0) * v**b if a else None
        elif derivative == "v":
            term = b * u**a * v ** max(b - 1, 0) if b else None
        else:
            term = u**a * v**b
        if term is not None:
            total = total + gamma[:, k, None] * term
    return total


def jet_fit_ref(points: Tensor, weights: Tensor, order: int = 3) -> JetFit:
    """Twin of :func:`graphfit.ops.jet_fit` with torch.linalg (see it for the contract).

    Runs in the input dtype (the C++ operator runs in float64), builds the Vandermonde matrix
    explicitly and picks the fitted order per patch with the same pivot rule.
    """
    x, y, z = points.unbind(-1)
    batch = points.shape[0]
    # The conditioning scale h; the least-squares solution does not depend on it, so it is
    # treated as a constant (as the C++ backward does).
    mean_abs = ((x.abs().mean(-1) + y.abs().mean(-1)) / 2).detach()
    h = torch.where(mean_abs > 0, mean_abs, torch.ones_like(mean_abs))
    u, v = x / h[:, None], y / h[:, None]
    weight_sum = weights.sum(-1)
    has_weight = weight_sum > 0
    w = weights / torch.where(has_weight, weight_sum, torch.ones_like(weight_sum))[:, None]

    count = jet_coefficient_count(order)
    fitted = torch.zeros(batch, dtype=torch.long, device=points.device)
    gamma = torch.zeros(batch, count, dtype=points.dtype, device=points.device)
    order_zero = torch.cat([(w * z).sum(-1, keepdim=True), z.new_zeros(batch, count - 1)], -1)
    for trial in range(order, 0, -1):
        basis = torch.stack([u**a * v**b for a, b in jet_monomials(trial)], -1)  # (B, P, n)
        normal_matrix = basis.transpose(1, 2) @ (w[..., None] * basis)
        rhs = basis.transpose(1, 2) @ (w * z)[..., None]
        with torch.no_grad():
            # The order is chosen in float64, as the C++ operator does, whatever the input dtype.
            factor, info = torch.linalg.cholesky_ex(normal_matrix.double())
            pivots = factor.diagonal(dim1=1, dim2=2).square().amin(-1)
            accept = (info == 0) & (pivots >= MIN_JET_PIVOT) & (fitted == 0) & has_weight
        identity = torch.eye(basis.shape[-1], dtype=points.dtype, device=points.device)
        safe_matrix = torch.where(accept[:, None, None], normal_matrix, identity)
        solution = torch.cholesky_solve(
            torch.where(accept[:, None, None], rhs, 0.0), torch.linalg.cholesky(safe_matrix)
        )[..., 0]
        padded = torch.cat([solution, solution.new_zeros(batch, count - solution.shape[1])], -1)
        gamma = torch.where(accept[:, None], padded, gamma)
        fitted = torch.where(accept, trial, fitted)
    gamma = torch.where((fitted == 0)[:, None], order_zero, gamma)

    degrees = torch.tensor([a + b for a, b in jet_monomials(order)], device=points.device)
    beta = gamma / h[:, None] ** degrees
    normal = _graph_normals(beta[:, 1], beta[:, 2])
    slope_x = _evaluate(gamma, u, v, order, "u") / h[:, None]
    slope_y = _evaluate(gamma, u, v, order, "v") / h[:, None]
    return JetFit(beta, normal, _graph_normals(slope_x, slope_y), fitted)


def _graph_normals(slope_x: Tensor, slope_y: Tensor) -> Tensor:
    """Unit normals ``normalize(-slope_x, -slope_y, 1)`` (..., 3), computed on the vector divided
    by its largest component so that near-vertical slopes (beyond 1e154) do not overflow."""
    vector = torch.stack([-slope_x, -slope_y, torch.ones_like(slope_x)], -1)
    return F.normalize(vector / vector.abs().amax(-1, keepdim=True), dim=-1)
