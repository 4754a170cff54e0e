"""Choosing a GraphFit model's patch support for a cloud from its estimated noise level.

A model draws its P patch points from the K nearest neighbours of each query
(:class:`PatchSampling`; a checkpoint tells the sampling it was trained with), and neither is
fixed by the network: its parameters do not depend on them (it runs on any P of at least
``GraphFitConfig.fewest_patch_points``). A small patch
resolves detail on clean and unevenly sampled clouds, a wide one averages out noise; the same
holds for the classical estimators, whose best k falls from 256 to 16 between the noisiest and the
cleanest settings of the benchmark. :func:`auto_patch_sampling` makes that choice per cloud from
its noise level: 3P/4 points from 3P/4 neighbours on clean clouds, P from P under mild noise, P
from 3P under stronger noise (where :func:`graphfit.estimate_normals` by default runs the network
on the three interleaved subsamplings of those 3P neighbours and averages: ``support_passes``).

The noise level is scale-free: the median, over a fixed sample of points, of the RMS residual of
an unweighted order-2 jet fitted to their nearest neighbours, in units of the patch radius (the
patches of :meth:`graphfit.ops.KDTree.extract_patches` lie in the unit ball). A quadric absorbs
the surface's curvature, so what is left is mostly noise; the median ignores the minority of
patches that straddle a sharp edge, and the small probe (:data:`NOISE_PROBE_NEIGHBORS`) keeps
thin parts and sparse regions from reading as noise.
"""

import numpy as np
import torch

from graphfit.data.patches import PatchSampling
from graphfit.nn import GraphFitConfig
from graphfit.ops import KDTree, jet_fit
from graphfit.synthetic import evaluate_height_field
from graphfit.validation import check_at_least

__all__ = [
    "CLEAN_LEVEL",
    "NOISE_PROBE_NEIGHBORS",
    "NOISE_SAMPLES",
    "NOISY_LEVEL",
    "auto_patch_sampling",
    "noise_level",
]

#: Points whose neighbourhoods estimate a cloud's noise level (all of them if the cloud is smaller).
NOISE_SAMPLES = 1000
#: Neighbours of each noise probe: small enough that the curvature of thin parts and the spacing
#: of sparse regions stay out of the residual.
NOISE_PROBE_NEIGHBORS = 32
# Seed of the fixed sample, so that a cloud always gets the same patches.
_NOISE_SEED = 0
# Order of the jet whose residual measures the noise: a quadric takes up the curvature.
_NOISE_JET_ORDER = 2
# The clean band's patches: this many quarters of P points, from as many neighbours.
_CLEAN_PATCH_QUARTERS = 3
# The support of the noisiest band, in units of P.
_WIDE_SUPPORT = 3
#: The noise levels (:func:`noise_level` at :data:`NOISE_PROBE_NEIGHBORS`) where
#: :func:`auto_patch_sampling` leaves the small patch (3P/4 points from 3P/4 neighbours) for P from
#: P, and that for P from 3P: in the gaps between the levels of clean and unevenly sampled
#: clouds, of mild noise and of stronger noise, on clouds of the training meshes
#: (graphfit/pretrained/README.md, "Recalibrated for this file" and "Calibration", has the
#: measurements; the clean band's 3P/4 is from the first).
CLEAN_LEVEL = 0.045
NOISY_LEVEL = 0.22


def noise_level(tree: KDTree, neighbors: int, samples: int = NOISE_SAMPLES) -> float:
    """The noise level of the cloud in ``tree``, relative to the radius of ``neighbors``-point
    patches: the median over up to ``samples`` points (a fixed random choice) of the RMS height
    residual of an unweighted order-2 jet fitted to each point's ``neighbors`` nearest neighbours,
    in their PCA frame, scaled into the unit ball. Patches too small or too degenerate for a
    quadric are fitted at a lower order (the rule of :func:`graphfit.ops.jet_fit`).

    Args:
        tree: kd-tree over the cloud.
        neighbors: patch size, 1 <= neighbors <= N.
        samples: how many points to measure, >= 1.

    Returns:
        A float in [0, 1): 0 for a cloud whose every sampled patch is a quadric, about 0.33 for a
        ball of points with no surface.

    Raises:
        ValueError: naming the argument and its value, for ``neighbors`` outside [1, N] or
            ``samples`` < 1.
    """
    count = len(tree)
    if not 1 <= neighbors <= count:
        raise ValueError(
            f"noise_level: expected neighbors in [1, {count}] (the cloud's points), got {neighbors}"
        )
    check_at_least("noise_level", "samples", samples, 1)
    chosen = np.random.default_rng(_NOISE_SEED).choice(count, min(samples, count), replace=False)
    patches = tree.extract_patches(torch.from_numpy(np.sort(chosen)), neighbors).patches.double()
    weights = torch.ones(patches.shape[:2], dtype=torch.float64)
    beta = jet_fit(patches, weights, _NOISE_JET_ORDER).beta  # (S, 6)
    x, y, z = patches.unbind(-1)
    residual = z - evaluate_height_field(beta, x, y)  # (S, neighbors)
    return float(residual.square().mean(1).sqrt().median())


def auto_patch_sampling(
    tree: KDTree, config: GraphFitConfig, points_per_patch: int, *, small_patches: bool = True
) -> PatchSampling:
    """The patch sampling for a model of ``config`` trained on ``points_per_patch`` (P) points
    per patch, on the cloud in ``tree``, from its noise level
    at :data:`NOISE_PROBE_NEIGHBORS` neighbours (:func:`noise_level`): below
    :data:`CLEAN_LEVEL`, 3P/4 points from 3P/4 neighbours (no fewer than k1, the model's largest
    feature-space graph, nor than the jet's coefficients); below :data:`NOISY_LEVEL`, P from P;
    from there, P from 3P. Never more neighbours than the cloud's N points.

    Args:
        tree: kd-tree over the cloud, N >= P points (the caller checks).
        config: the model's configuration (k1 and the jet order).
        points_per_patch: P, of the patch sampling the model was trained with.
        small_patches: False keeps clean clouds at P from P. For curvatures: the jets of the
            small patches come out much flatter than the surface (measured in
            graphfit/pretrained/README.md).

    Returns:
        :class:`PatchSampling`.
    """
    patch_points = points_per_patch
    count = len(tree)
    level = noise_level(tree, min(NOISE_PROBE_NEIGHBORS, count))
    if small_patches and level < CLEAN_LEVEL:
        small = max(patch_points * _CLEAN_PATCH_QUARTERS // 4, config.fewest_patch_points)
        return PatchSampling(small, small)
    if level < NOISY_LEVEL:
        return PatchSampling(patch_points, patch_points)
    return PatchSampling(patch_points, min(_WIDE_SUPPORT * patch_points, count))
