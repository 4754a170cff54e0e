"""graphfit::knn and KDTree.knn: scipy's cKDTree, the brute-force reference, the patches' indices,
ties at the k-th distance, duplicates, invariances and errors."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from graphfit.ops import KDTree, extract_patches, knn
from graphfit.ops.reference import knn_ref

DTYPES = [torch.float32, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("k", [1, 8, 64])
def test_matches_ckdtree(dtype, k, generator):
    """Neighbour sets and sorted distances against an independent kd-tree (in float64)."""
    points = torch.randn(3000, 3, generator=generator, dtype=dtype)
    centers = torch.randperm(3000, generator=generator)[:500]
    result = knn(points, centers, k)
    cloud = points.double().numpy()
    distances, neighbors = cKDTree(cloud).query(cloud[centers.numpy()], k)
    neighbors = neighbors.reshape(len(centers), k)
    ours = result.idx.numpy()
    assert all(set(a) == set(b) for a, b in zip(ours, neighbors, strict=True))
    assert (ours[:, 0] == centers.numpy()).all()
    assert result.sqdist.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(
        result.sqdist.double().numpy(), distances.reshape(len(centers), k) ** 2, rtol=tol, atol=tol
    )
    assert (result.sqdist.diff(dim=1) >= 0).all()  # non-decreasing along each row


@pytest.mark.parametrize("dtype", DTYPES)
def test_matches_reference_and_the_patch_indices(dtype, generator):
    points = torch.rand(4000, 3, generator=generator, dtype=dtype)
    centers = torch.randint(0, 4000, (301,), generator=generator)
    ours = knn(points, centers, 32)
    reference = knn_ref(points, centers, 32)
    assert torch.equal(ours.idx, reference.idx)
    tol = 1e-6 if dtype == torch.float32 else 1e-15
    torch.testing.assert_close(ours.sqdist, reference.sqdist, rtol=tol, atol=tol)
    assert torch.equal(ours.idx, extract_patches(points, centers, 32).idx)


def test_kdtree_reuse_matches_the_free_function(generator):
    points = torch.randn(2000, 3, generator=generator)
    tree = KDTree(points)
    for start in (0, 100, 1500):
        centers = torch.arange(start, start + 64)
        for ours, expected in zip(tree.knn(centers, 12), knn(points, centers, 12), strict=True):
            assert torch.equal(ours, expected)


@pytest.mark.parametrize("k", [5, 9, 13, 21])
def test_ties_at_the_kth_distance_keep_the_lowest_indices(k):
    """On an integer grid (exact distances) many neighbours tie at the k-th distance: the kept
    ones are those of lowest index and ties are ordered by index, as a stable sort by
    (distance, index) orders them, whatever the order the tree visits the points in."""
    axis = torch.arange(12, dtype=torch.float32)
    grid = torch.stack(torch.meshgrid(axis, axis, torch.zeros(1), indexing="ij"), -1).reshape(-1, 3)
    shuffled = grid[torch.randperm(len(grid), generator=torch.Generator().manual_seed(1))]
    for cloud in (grid, shuffled):
        centers = torch.arange(0, len(cloud), 7)
        distances = (cloud[centers, None] - cloud[None]).square().sum(-1)
        expected = torch.sort(distances, dim=1, stable=True)
        result = KDTree(cloud).knn(centers, k)
        assert torch.equal(result.idx, expected.indices[:, :k])
        assert torch.equal(result.sqdist, expected.values[:, :k])


def test_duplicates_keep_the_centre_first():
    """Five copies of one point: each copy queried is first, then the other copies by index,
    also when k is smaller than the number of copies."""
    points = torch.tensor([[1.0, 0, 0]] * 5 + [[0.0, 0, 0], [2.0, 0, 0]])
    result = knn(points, torch.tensor([3, 0, 5]), 3)
    assert result.idx.tolist() == [[3, 0, 1], [0, 1, 2], [5, 0, 1]]
    assert result.sqdist.tolist() == [[0, 0, 0], [0, 0, 0], [0, 1, 1]]
    assert knn(points, torch.tensor([4]), 7).idx.tolist() == [[4, 0, 1, 2, 3, 5, 6]]


def test_edge_cases():
    one = torch.tensor([[0.5, 0.5, 0.5]])
    assert knn(one, torch.tensor([0]), 1).idx.tolist() == [[0]]
    points = torch.rand(10, 3)
    result = knn(points, torch.arange(10), 10)  # k = N: every point, the centre first
    assert (result.idx.sort(1).values == torch.arange(10)).all()
    assert torch.equal(result.idx[:, 0], torch.arange(10))
    empty = knn(points, torch.arange(0), 4)
    assert empty.idx.shape == (0, 4) and empty.sqdist.shape == (0, 4)


# The two queries of a cloud share their parallel C++ code: each is checked on its own.
QUERIES = pytest.mark.parametrize("query", [knn, extract_patches], ids=["knn", "extract_patches"])


@QUERIES
def test_thread_count_invariance(query, generator, thread_counts):
    points = torch.randn(20000, 3, generator=generator)
    centers = torch.randint(0, 20000, (3001,), generator=generator)
    results = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        results.append(query(points, centers, 40))
    for single, multi in zip(*results, strict=True):
        assert torch.equal(single, multi)


@QUERIES
def test_non_contiguous_inputs(query, generator):
    wide = torch.randn(1000, 4, generator=generator)
    points = wide[:, 1:]
    centers = torch.arange(0, 400)[::2]
    assert not points.is_contiguous() and not centers.is_contiguous()
    ours = query(points, centers, 10)
    expected = query(points.contiguous(), centers.contiguous(), 10)
    for mine, theirs in zip(ours, expected, strict=True):
        assert torch.equal(mine, theirs)


@pytest.mark.parametrize(
    "points,centers,k,message",
    [
        (torch.rand(10, 3), torch.arange(3), 11, r"expected k in \[1, 10\] \(the number of points\), got k=11"),
        (torch.rand(10, 3), torch.arange(3), 0, r"expected k in \[1, 10\] \(the number of points\), got k=0"),
        (torch.rand(10, 3), torch.arange(3, dtype=torch.int32), 2, "expected center_idx of dtype Long, got Int"),
        (torch.rand(10, 3), torch.zeros(2, 2, dtype=torch.long), 2, r"expected center_idx of shape \(Q,\), got \[2, 2\]"),
        (torch.rand(10, 3), torch.tensor([0, 10]), 2, r"expected center_idx in \[0, 10\), got values in \[0, 10\]"),
        (torch.rand(10, 3), torch.tensor([-1, 3]), 2, r"expected center_idx in \[0, 10\), got values in \[-1, 3\]"),
    ],
)  # fmt: skip
def test_errors(points, centers, k, message):
    with pytest.raises(RuntimeError, match="graphfit::knn: " + message):
        knn(points, centers, k)
    with pytest.raises(RuntimeError, match="graphfit::knn: " + message):
        KDTree(points).knn(centers, k)


def test_centres_must_be_on_the_cpu():
    """The tree's method is called directly (the free function's dispatcher sends a meta input
    to the fake kernel)."""
    with pytest.raises(
        RuntimeError, match="graphfit::knn: expected center_idx on the CPU, got device meta"
    ):
        KDTree(torch.rand(10, 3)).knn(torch.arange(3, device="meta"), 2)


def test_points_are_checked_by_the_tree():
    with pytest.raises(RuntimeError, match=r"graphfit::KDTree: expected finite points, got inf"):
        knn(torch.tensor([[0.0, math.inf, 0.0]]), torch.tensor([0]), 1)


def test_overflowing_distances_are_an_error():
    points = torch.tensor([[0.0, 0.0, 0.0], [3e19, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(
        RuntimeError,
        match="graphfit::knn: expected point coordinates whose squared distances are finite in "
        "float32",
    ):
        knn(points, torch.tensor([0]), 3)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: knn(torch.rand(10, 3).numpy(), torch.arange(3), 2),
         "graphfit.ops.knn: expected points to be a torch.Tensor, got ndarray"),
        (lambda: knn(torch.rand(10, 3), torch.arange(3), 2.5),
         "graphfit.ops.knn: expected k as an int, got 2.5"),
        (lambda: KDTree(torch.rand(10, 3)).knn(np.arange(3), 2),
         "graphfit.ops.KDTree.knn: expected center_idx to be a torch.Tensor, got ndarray"),
        (lambda: KDTree(torch.rand(10, 3)).knn(torch.arange(3), 2.5),
         "graphfit.ops.KDTree.knn: expected k as an int, got 2.5"),
    ],
)  # fmt: skip
def test_loose_argument_types(call, message):
    with pytest.raises(TypeError, match=message):
        call()
