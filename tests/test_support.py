"""graphfit.support: the noise level of a cloud and the patch sampling chosen from it."""

import dataclasses
import re

import numpy as np
import pytest
import torch

from graphfit.nn import GraphFitConfig
from graphfit.ops import KDTree
from graphfit.support import (
    CLEAN_LEVEL,
    NOISE_PROBE_NEIGHBORS,
    NOISY_LEVEL,
    PatchSampling,
    auto_patch_sampling,
    noise_level,
)
from graphfit.synthetic import evaluate_height_field, height_field_normals, sphere_cloud

# The shipped model's architecture; its patches have P = 128 points (from K = 160 neighbours).
SHIPPED = GraphFitConfig.small()
SHIPPED_POINTS = 128
PROBE = NOISE_PROBE_NEIGHBORS
PLANE_POINTS = 20_000


def plane_cloud(rng: np.random.Generator, count: int, sigma: float) -> np.ndarray:
    """``count`` points uniform on the unit square of z = 0, heights N(0, sigma^2)."""
    xy = rng.uniform(0, 1, (count, 2))
    return np.column_stack([xy, rng.normal(0, sigma, count)])


def ball_cloud(rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` points uniform in the unit ball: no surface at all."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * rng.uniform(0, 1, (count, 1)) ** (1 / 3)


def tree_of(points) -> KDTree:
    points = torch.as_tensor(points, dtype=torch.float64)
    return KDTree((points - points.mean(0)).float())


def probe_radius() -> float:
    """The median radius of the clean plane's PROBE-point patches (interior points)."""
    points = plane_cloud(np.random.default_rng(1), PLANE_POINTS, 0.0)
    inner = np.flatnonzero(np.all(np.abs(points[:, :2] - 0.5) < 0.3, axis=1))[:500]
    return float(tree_of(points).extract_patches(torch.from_numpy(inner), PROBE).scale.median())


def noisy_plane(rng: np.random.Generator, relative_sigma: float) -> np.ndarray:
    """The plane with noise of ``relative_sigma`` times its clean probe radius."""
    return plane_cloud(rng, PLANE_POINTS, relative_sigma * probe_radius())


def test_noise_level_of_a_noisy_plane_is_its_sigma_over_the_patch_radius(rng):
    """On a plane the quadric's residual is the noise itself: sigma / r, less the fit's six
    degrees of freedom of the 32 (sqrt(26 / 32) = 0.90)."""
    relative_sigma = 0.05
    level = noise_level(tree_of(noisy_plane(rng, relative_sigma)), PROBE)
    assert level == pytest.approx(relative_sigma * np.sqrt(1 - 6 / PROBE), rel=0.1)


def test_noise_level_of_a_clean_curved_surface_is_near_zero(generator):
    """A quadric takes up a sphere's curvature: no noise is read into it."""
    points, _ = sphere_cloud(20_000, generator)
    assert noise_level(tree_of(points), PROBE) < 0.01


def test_a_ball_of_points_reads_as_the_noisiest(rng):
    assert noise_level(tree_of(ball_cloud(rng, 5000)), PROBE) == pytest.approx(0.33, abs=0.03)


def test_noise_level_is_scale_and_position_free(rng):
    points = plane_cloud(rng, 5000, 0.01)
    moved = points * 350.0 + np.array([2e4, -3e3, 10.0])
    assert noise_level(tree_of(moved), PROBE) == pytest.approx(
        noise_level(tree_of(points), PROBE), rel=1e-3
    )


def test_noise_level_with_fewer_points_than_samples_uses_them_all(rng):
    """A 300-point cloud: asking for 1000 samples measures the 300 points."""
    tree = tree_of(plane_cloud(rng, 300, 0.01))
    level = noise_level(tree, PROBE, samples=1000)
    assert level > 0 and level == noise_level(tree, PROBE, samples=300)


@pytest.mark.parametrize(
    ("neighbors", "samples", "message"),
    [
        (0, 10, r"expected neighbors in \[1, 300\] \(the cloud's points\), got 0"),
        (301, 10, r"expected neighbors in \[1, 300\] \(the cloud's points\), got 301"),
        (32, 0, "expected samples >= 1, got 0"),
    ],
)
def test_noise_level_errors(rng, neighbors, samples, message):
    with pytest.raises(ValueError, match="noise_level: " + message):
        noise_level(tree_of(plane_cloud(rng, 300, 0.01)), neighbors, samples)


@pytest.mark.parametrize("function", [evaluate_height_field, height_field_normals])
@pytest.mark.parametrize("shape", [(2, 4), (6,), (2, 1, 6)])
def test_height_fields_reject_coefficients_of_no_jet(function, shape):
    """The height fields evaluated by noise_level name the function and the coefficients."""
    x = torch.zeros(2, 5, dtype=torch.float64)
    message = (
        rf"{function.__name__}: expected coefficients of shape \(B, n_coef\) with n_coef in "
        rf"\(1, 3, 6, 10, 15, 21, 28, 36\) \(a jet of order 0 to 7\), got shape "
        + re.escape(str(shape))
    )
    with pytest.raises(ValueError, match=message):
        function(torch.zeros(shape, dtype=torch.float64), x, x)


@pytest.mark.parametrize(
    ("relative_sigma", "expected"),
    [
        (0.0, PatchSampling(96, 96)),
        (0.5 * CLEAN_LEVEL, PatchSampling(96, 96)),
        (2 * CLEAN_LEVEL, PatchSampling(128, 128)),
        (0.8 * NOISY_LEVEL, PatchSampling(128, 128)),
        (1.0, PatchSampling(128, 384)),  # reads about 0.33
    ],
)
def test_auto_sampling_follows_the_noise_bands(rng, relative_sigma, expected):
    """Never the model's own K (160 here): 3P/4 from 3P/4, P from P or P from 3P."""
    cloud = noisy_plane(rng, relative_sigma)
    assert auto_patch_sampling(tree_of(cloud), SHIPPED, SHIPPED_POINTS) == expected


def test_auto_sampling_never_exceeds_the_cloud(rng):
    """300 points in a ball: the noisiest band, its 3P = 384 neighbours capped at N."""
    ball = ball_cloud(rng, 300)
    assert noise_level(tree_of(ball), PROBE) >= NOISY_LEVEL
    assert auto_patch_sampling(tree_of(ball), SHIPPED, SHIPPED_POINTS) == PatchSampling(128, 300)


def test_small_patches_keep_the_graph_and_the_jet():
    """3P/4 is raised to k1 (the feature-space graph needs k1 points) and to the jet's
    coefficients: P = 24 with k1 = 20 gives 20, P = 32 with k1 = 4 and an order-4 jet 24 (of 15
    coefficients: 3P/4 wins), P = 16 with k1 = 4 and order 4, 15."""
    clean = tree_of(plane_cloud(np.random.default_rng(2), 2000, 0.0))
    base = GraphFitConfig.tiny()
    cases = [
        (dataclasses.replace(base, k1=20, k2=6), 24, 20),
        (dataclasses.replace(base, k1=4, k2=2, jet_order=4), 32, 24),
        (dataclasses.replace(base, k1=4, k2=2, jet_order=4), 16, 15),
    ]
    for config, points, small in cases:
        assert auto_patch_sampling(clean, config, points) == PatchSampling(small, small)


def test_curvatures_keep_clean_clouds_at_p_from_p(rng):
    clean = tree_of(plane_cloud(rng, 5000, 0.0))
    assert auto_patch_sampling(clean, SHIPPED, SHIPPED_POINTS) == PatchSampling(96, 96)
    assert auto_patch_sampling(
        clean, SHIPPED, SHIPPED_POINTS, small_patches=False
    ) == PatchSampling(128, 128)
