"""graphfit::extract_patches and graphfit.ops.KDTree: scipy's cKDTree, the reference, the frame
convention, degenerate clouds, invariances and errors (thread count and strided inputs are in
tests/test_knn.py, for both queries)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from graphfit.ops import KDTree, extract_patches
from graphfit.ops.reference import extract_patches_ref

DTYPES = [torch.float32, torch.float64]


def wavy_surface(count, generator, dtype=torch.float64):
    """Points near a wavy surface: anisotropic patches with well-separated PCA eigenvalues."""
    xy = torch.rand(count, 2, generator=generator, dtype=dtype) * 4 - 2
    z = 0.3 * torch.sin(2 * xy[:, 0]) * torch.cos(xy[:, 1])
    z = z + 0.01 * torch.randn(count, generator=generator, dtype=dtype)
    return torch.cat([xy, z[:, None]], -1)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("k", [1, 8, 64])
def test_neighbors_match_ckdtree(dtype, k, generator):
    points = torch.randn(3000, 3, generator=generator, dtype=dtype)
    centers = torch.randperm(3000, generator=generator)[:500]
    result = extract_patches(points, centers, k)
    distances, neighbors = cKDTree(points.double().numpy()).query(
        points[centers].double().numpy(), k
    )
    neighbors = neighbors.reshape(len(centers), k)
    ours = result.idx.numpy()
    assert all(set(a) == set(b) for a, b in zip(ours, neighbors, strict=True))
    assert (ours[:, 0] == centers.numpy()).all()
    our_distances = np.linalg.norm(
        points.double().numpy()[ours] - points.double().numpy()[centers.numpy()][:, None], axis=-1
    )
    np.testing.assert_allclose(
        np.sort(our_distances, 1), distances.reshape(len(centers), k), rtol=1e-6, atol=1e-6
    )
    assert (np.diff(our_distances, axis=1) >= -1e-6).all()  # sorted by distance


@pytest.mark.parametrize("dtype", DTYPES)
def test_matches_reference(dtype, generator):
    points = wavy_surface(4000, generator, dtype)
    centers = torch.randint(0, 4000, (301,), generator=generator)
    ours = extract_patches(points, centers, 32)
    reference = extract_patches_ref(points, centers, 32)
    assert torch.equal(ours.idx, reference.idx)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for name in ("patches", "rotation", "scale"):
        torch.testing.assert_close(
            getattr(ours, name), getattr(reference, name), rtol=tol, atol=tol
        )


def test_frame_convention(generator):
    points = wavy_surface(5000, generator)
    centers = torch.arange(0, 5000, 7)
    result = extract_patches(points, centers, 50)
    rotation, patches, scale = result.rotation, result.patches, result.scale
    identity = torch.eye(3, dtype=torch.float64).expand_as(rotation)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), identity)
    torch.testing.assert_close(
        torch.linalg.det(rotation), torch.ones(len(centers), dtype=torch.float64)
    )
    assert patches[:, 0].abs().max() == 0  # the centre sits at the origin
    torch.testing.assert_close(
        patches.norm(dim=-1).amax(-1), torch.ones(len(centers), dtype=torch.float64)
    )
    # Undoing the frame recovers the points.
    world = points[centers][:, None] + scale[:, None, None] * patches @ rotation.transpose(1, 2)
    torch.testing.assert_close(world, points[result.idx])
    # Variance decreases along x, y, z.
    variance = patches.var(dim=1)
    assert (variance[:, 0] >= variance[:, 1]).all() and (variance[:, 1] >= variance[:, 2]).all()
    # Sign convention of the first and third axes.
    for column in (0, 2):
        axis = rotation[..., column]
        assert (axis.gather(1, axis.abs().argmax(1, keepdim=True)) > 0).all()
    # The PCA normal of a near-planar patch is close to the surface normal (here: roughly z).
    assert (rotation[..., 2, 2].abs() > 0.5).float().mean() > 0.95


def test_kdtree_reuse_matches_free_function(generator):
    points = torch.randn(2000, 3, generator=generator)
    tree = KDTree(points)
    assert len(tree) == 2000 and tree.points.data_ptr() == points.data_ptr()
    for start in (0, 100, 1500):
        centers = torch.arange(start, start + 64)
        for ours, expected in zip(
            tree.extract_patches(centers, 12), extract_patches(points, centers, 12), strict=False
        ):
            assert torch.equal(ours, expected)


def test_all_points_identical():
    points = torch.full((20, 3), 0.5)
    result = extract_patches(points, torch.tensor([3, 0]), 20)
    assert result.idx[:, 0].tolist() == [3, 0]
    assert sorted(result.idx[0].tolist()) == list(range(20))
    assert result.scale.tolist() == [1.0, 1.0]
    assert torch.equal(result.rotation, torch.eye(3).expand(2, 3, 3))
    assert result.patches.abs().max() == 0


def test_centre_first_among_many_duplicates(generator):
    """With more duplicates of the centre than k, the centre is still first."""
    points = torch.cat([torch.zeros(30, 3), torch.randn(100, 3, generator=generator)])
    result = extract_patches(points, torch.tensor([17, 29]), 5)
    assert result.idx[:, 0].tolist() == [17, 29]
    assert (result.idx < 30).all()  # all neighbours are duplicates at distance 0
    assert torch.isfinite(result.patches).all()


def test_duplicates_are_legal(generator):
    base = torch.randn(200, 3, generator=generator, dtype=torch.float64)
    points = torch.cat([base, base])  # every point twice
    result = extract_patches(points, torch.arange(200), 16)
    assert torch.equal(result.idx[:, 1], torch.arange(200) + 200)  # its twin, distance 0
    assert torch.isfinite(result.patches).all() and torch.isfinite(result.rotation).all()


def test_one_point_cloud():
    result = extract_patches(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([0]), 1)
    assert result.idx.tolist() == [[0]] and result.scale.tolist() == [1.0]


def test_k_equals_n_and_empty_queries(generator):
    points = torch.randn(50, 3, generator=generator)
    assert sorted(extract_patches(points, torch.tensor([4]), 50).idx[0].tolist()) == list(range(50))
    empty = extract_patches(points, torch.zeros(0, dtype=torch.long), 8)
    assert empty.idx.shape == (0, 8) and empty.patches.shape == (0, 8, 3)


@pytest.mark.parametrize(
    "points,centers,k,message",
    [
        (
            torch.rand(10, 3),
            torch.arange(3),
            11,
            r"expected k in \[1, 10\] \(the number of points\), got k=11",
        ),
        (
            torch.rand(10, 3),
            torch.arange(3),
            0,
            r"expected k in \[1, 10\] \(the number of points\), got k=0",
        ),
        (
            torch.rand(10, 2),
            torch.arange(3),
            2,
            r"graphfit::KDTree: expected points of shape \(N, 3\), got \[10, 2\]",
        ),
        (
            torch.rand(10, 3, 1),
            torch.arange(3),
            2,
            r"graphfit::KDTree: expected points of shape \(N, 3\), got \[10, 3, 1\]",
        ),
        (
            torch.ones(10, 3, dtype=torch.int64),
            torch.arange(3),
            2,
            "graphfit::KDTree: expected points of dtype float32 or float64, got Long",
        ),
        (
            torch.rand(10, 3).index_fill_(0, torch.tensor([4]), math.inf),
            torch.arange(3),
            2,
            r"graphfit::KDTree: expected finite points, got inf at \[4, 0\]",
        ),
        (
            torch.rand(10, 3),
            torch.arange(3, dtype=torch.int32),
            2,
            "expected center_idx of dtype Long, got Int",
        ),
        (
            torch.rand(10, 3),
            torch.zeros(2, 2, dtype=torch.long),
            2,
            r"expected center_idx of shape \(Q,\), got \[2, 2\]",
        ),
        (
            torch.rand(10, 3),
            torch.tensor([0, 10]),
            2,
            r"expected center_idx in \[0, 10\), got values in \[0, 10\]",
        ),
        (
            torch.rand(10, 3),
            torch.tensor([-1, 3]),
            2,
            r"expected center_idx in \[0, 10\), got values in \[-1, 3\]",
        ),
    ],
)
def test_errors(points, centers, k, message):
    with pytest.raises(RuntimeError, match=message):
        extract_patches(points, centers, k)


def test_kdtree_errors():
    with pytest.raises(RuntimeError, match=r"graphfit::KDTree: expected finite points, got nan"):
        KDTree(torch.tensor([[0.0, math.nan, 0.0]]))
    with pytest.raises(RuntimeError, match=r"graphfit::extract_patches: expected k in \[1, 3\]"):
        KDTree(torch.rand(3, 3)).extract_patches(torch.tensor([0]), 4)


def test_overflowing_distances_are_an_error():
    points = torch.tensor([[0.0, 0.0, 0.0], [3e19, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(
        RuntimeError,
        match="expected point coordinates whose squared distances are finite in float32",
    ):
        extract_patches(points, torch.tensor([0]), 3)


def test_points_must_be_on_the_cpu():
    with pytest.raises(
        RuntimeError, match="graphfit::KDTree: expected points on the CPU, got device meta"
    ):
        KDTree(torch.zeros(4, 3, device="meta"))


def test_ties_at_the_kth_distance_keep_the_lowest_indices():
    """On an integer grid many neighbours tie at the K-th distance: the kept ones are those of
    lowest index, as a stable sort by distance keeps them, whatever the order of the points in
    the tree (the tiled estimation relies on it)."""
    axis = torch.arange(12, dtype=torch.float32)
    grid = torch.stack(torch.meshgrid(axis, axis, torch.zeros(1), indexing="ij"), -1).reshape(-1, 3)
    centers = torch.arange(0, len(grid), 7)
    for k in (5, 9, 13, 21):
        idx = KDTree(grid).extract_patches(centers, k).idx
        distances = (grid[centers, None] - grid[None]).square().sum(-1)
        expected = torch.sort(distances, dim=1, stable=True).indices[:, :k]
        assert torch.equal(idx.sort(1).values, expected.sort(1).values), k
