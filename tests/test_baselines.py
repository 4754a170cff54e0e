"""graphfit.baselines: PCA and jet normals against analytic surfaces, the patch operators, input
kinds and dtypes, chunking and tree reuse, and every error message."""

import re

import numpy as np
import pytest
import torch

from graphfit.baselines import (
    CLASSICAL_KS,
    CLASSICAL_METHODS,
    build_tree,
    classical_normals,
    jet_normals,
    min_neighbors,
    pca_normals,
)
from graphfit.metrics import rmse_deg
from graphfit.ops import extract_patches, jet_fit

SPHERE_POINTS = 5000
QUERIES = 400
# On a clean 5000-point unit sphere (mean spacing ~0.05): PCA tilts by a fraction of a degree
# where the kNN set is lopsided (measured 0.92 deg at k = 16, 0.80 at k = 32); a jet models the
# curvature and is exact up to its truncation error (measured < 0.006 deg).
PCA_CLEAN_BOUND_DEG = 1.25
JET_CLEAN_BOUND_DEG = 0.05
NOISE_SIGMAS = (0.0, 0.005, 0.02)


def unit_sphere(rng, count=SPHERE_POINTS):
    points = rng.normal(size=(count, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    return points, points.copy()  # positions and exact normals


@pytest.fixture
def sphere(rng):
    points, normals = unit_sphere(rng)
    queries = rng.choice(len(points), size=QUERIES, replace=False)
    return points, normals, queries


@pytest.mark.parametrize("k", [16, 32])
def test_clean_sphere_normals_are_within_a_fraction_of_a_degree(sphere, k):
    points, normals, queries = sphere
    assert rmse_deg(pca_normals(points, queries, k), normals[queries]) < PCA_CLEAN_BOUND_DEG
    for order in (2, 3):
        error = rmse_deg(jet_normals(points, queries, k, order), normals[queries])
        assert error < JET_CLEAN_BOUND_DEG


def test_normals_are_unit_length(sphere):
    points, _, queries = sphere
    for normals in classical_normals(points, queries, (16, 64)).values():
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)


def test_errors_grow_with_noise(sphere, rng):
    points, normals, queries = sphere
    noisy = [points + sigma * rng.normal(size=points.shape) for sigma in NOISE_SIGMAS]
    for method in CLASSICAL_METHODS:
        errors = [
            rmse_deg(
                classical_normals(cloud, queries, (64,), (method,))[method, 64], normals[queries]
            )
            for cloud in noisy
        ]
        assert errors[0] < errors[1] < errors[2], (method, errors)


def test_jet3_beats_pca_on_a_curved_clean_surface_at_large_k(rng):
    # A saddle with a cubic term: PCA's plane cannot follow it over 256 neighbours, a 3-jet can
    # (measured RMSE: PCA 2.61, jet2 1.35, jet3 0.12 degrees).
    xy = rng.uniform(-1, 1, size=(SPHERE_POINTS, 2))
    x, y = xy[:, 0], xy[:, 1]
    z = 1.5 * x**2 - y**2 + 0.8 * x**3
    points = np.column_stack([x, y, z])
    normals = np.column_stack([-(3.0 * x + 2.4 * x**2), 2.0 * y, np.ones_like(x)])
    inner = np.flatnonzero(np.abs(xy).max(axis=1) < 0.6)[:QUERIES]  # no border patches
    results = classical_normals(points, inner, (256,))
    errors = {method: rmse_deg(results[method, 256], normals[inner]) for method, _ in results}
    assert errors["pca"] > 2.0
    assert errors["jet3"] < errors["jet2"] < errors["pca"]
    assert errors["jet3"] < 0.1 * errors["pca"]


def test_pca_is_the_third_axis_of_the_patch_frame(sphere):
    points, _, queries = sphere
    tensor = torch.from_numpy(points)
    expected = extract_patches(tensor, torch.from_numpy(queries), 32).rotation[:, :, 2]
    assert np.array_equal(pca_normals(points, queries, 32), expected.numpy())


def test_jet_normal_is_the_patch_frame_normal_rotated_to_the_world(sphere):
    points, _, queries = sphere
    patches = extract_patches(torch.from_numpy(points), torch.from_numpy(queries), 32)
    local = jet_fit(patches.patches, torch.ones(len(queries), 32, dtype=torch.float64), 3).normal
    expected = torch.einsum("qij,qj->qi", patches.rotation, local)
    np.testing.assert_allclose(jet_normals(points, queries, 32, 3), expected.numpy(), atol=1e-12)


def test_sweep_matches_single_calls_and_is_chunk_invariant(sphere):
    points, _, queries = sphere
    tree = build_tree(points)
    sweep = classical_normals(points, queries, (64, 16), tree=tree)
    assert list(sweep) == [(m, k) for m in CLASSICAL_METHODS for k in (16, 64)]
    chunked = classical_normals(points, queries, (16, 64), tree=tree, chunk_size=37)
    for key, normals in sweep.items():
        np.testing.assert_allclose(chunked[key], normals, atol=1e-12)
    assert np.array_equal(sweep["pca", 16], pca_normals(points, queries, 16, tree))
    assert np.array_equal(sweep["jet2", 64], jet_normals(points, queries, 64, 2, tree))


@pytest.mark.parametrize(
    "kind",
    ["numpy-float32", "numpy-float64", "numpy-int", "torch-float32", "torch-float64"],
)
def test_output_kind_and_dtype_follow_the_input(sphere, kind):
    points, normals, queries = sphere
    library, dtype = kind.split("-")
    if dtype == "int":
        cloud = np.round(points * 1000).astype(np.int64)  # a 1000x scaled, rounded sphere
    else:
        cloud = points.astype(dtype)
    if library == "torch":
        cloud, queries = torch.from_numpy(cloud), torch.from_numpy(queries)
    result = jet_normals(cloud, queries, 32, 2)
    expected_dtype = "float64" if dtype == "int" else dtype
    if library == "torch":
        assert isinstance(result, torch.Tensor) and result.dtype == getattr(torch, expected_dtype)
        result = result.numpy()
    assert isinstance(result, np.ndarray) and result.dtype == np.dtype(expected_dtype)
    assert rmse_deg(result.astype(np.float64), normals[np.asarray(queries)]) < 0.5


def test_indices_none_means_every_point(rng):
    points, _ = unit_sphere(rng, 300)
    everything = pca_normals(points, None, 16)
    assert everything.shape == (300, 3)
    assert np.array_equal(everything[[5, 7]], pca_normals(points, [5, 7], 16))


def test_no_queries_give_an_empty_result(sphere):
    points, _, _ = sphere
    assert jet_normals(points, np.zeros(0, dtype=np.int64), 16, 3).shape == (0, 3)


def test_coincident_points_give_the_z_axis():
    points = np.ones((20, 3))
    np.testing.assert_array_equal(pca_normals(points, [0, 3], 8), [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(jet_normals(points, [0], 10, 3), [[0, 0, 1]])


def test_defaults_and_minimum_neighbours():
    assert CLASSICAL_KS == (16, 32, 64, 128, 256)
    assert CLASSICAL_METHODS == ("pca", "jet2", "jet3")
    assert [min_neighbors(m) for m in CLASSICAL_METHODS] == [3, 6, 10]


def test_tree_over_other_points_is_rejected(sphere, rng):
    points, _, queries = sphere
    other = build_tree(points + 1.0)
    first, moved = points[0].tolist(), (points[0] + 1.0).tolist()
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"tree was built over other points: expected a tree over the points, got one with "
            f"{moved} at row 0 where points has {first}"
        ),
    ):
        pca_normals(points, queries, 16, other)
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"tree was built over other points: expected a tree over the points, "
            f"({len(points)}, 3) torch.float32, got one over ({len(points)}, 3) torch.float64"
        ),
    ):
        pca_normals(points.astype(np.float32), queries, 16, build_tree(points))
    with pytest.raises(ValueError, match=re.escape("got one over (10, 3) torch.float64")):
        pca_normals(points, queries, 16, build_tree(points[:10]))
    with pytest.raises(TypeError, match="expected tree to be a graphfit.ops.KDTree"):
        pca_normals(points, queries, 16, tree="tree")


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (lambda p: jet_normals(p, [0], 9, 3), ValueError, r"'jet3' needs k >= 10, got k=9"),
        (lambda p: jet_normals(p, [0], 5, 2), ValueError, r"'jet2' needs k >= 6, got k=5"),
        (lambda p: pca_normals(p, [0], 2), ValueError, r"'pca' needs k >= 3, got k=2"),
        (lambda p: pca_normals(p, [0], 16.0), TypeError, r"expected ks to be ints"),
        (lambda p: pca_normals(p, [0], 101), RuntimeError, r"expected k in \[1, 100\]"),
        (lambda p: pca_normals(p, [100], 8), RuntimeError, r"expected center_idx in \[0, 100\)"),
        (lambda p: jet_normals(p, [0], 16, 4), ValueError, r"expected order in \[2, 3\]"),
        (lambda p: jet_normals(p, [0], 16, True), ValueError, r"expected order in"),
        (lambda p: classical_normals(p, [0], (16,), ("svd",)), ValueError, "unknown method 'svd'"),
        (lambda p: classical_normals(p, [0], (), ("pca",)), ValueError, "at least one k"),
        (lambda p: classical_normals(p, [0], (8, 8)), ValueError, "expected distinct ks"),
        (lambda p: classical_normals(p, [0], 16), TypeError, "sequence of ints, got the int"),
        (lambda p: classical_normals(p, [0], (16,), ()), ValueError, "at least one method"),
        (lambda p: classical_normals(p, [0], (16,), "pca"), TypeError, "got the string 'pca'"),
        (lambda p: classical_normals(p, [0], (16,), ("pca", "pca")), ValueError, "distinct"),
        (lambda p: classical_normals(p, [0], (16,), chunk_size=0), ValueError, "chunk_size"),
        (lambda p: pca_normals(p, [0.5], 8), ValueError, "integer dtype"),
        (lambda p: pca_normals(p, [[0]], 8), ValueError, r"expected indices of shape \(Q,\)"),
        (lambda p: pca_normals(p[:, :2], [0], 8), ValueError, r"expected points of shape"),
        (lambda p: pca_normals(p[:0], [0], 8), ValueError, r"with N >= 1, got \(0, 3\)"),
        (lambda p: pca_normals(p > 0, [0], 8), TypeError, "expected real-valued points"),
    ],
)
def test_error_messages(rng, call, error, message):
    points, _ = unit_sphere(rng, 100)
    with pytest.raises(error, match=message):
        call(points)
