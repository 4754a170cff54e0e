"""graphfit::edge_features and its backward: reference, ties, gradients, invariances, errors."""

import math

import pytest
import torch

from graphfit.ops import edge_features, feature_knn
from graphfit.ops.reference import edge_features_ref, feature_knn_ref

DTYPES = [torch.float32, torch.float64]


def sorted_distances(features, idx):
    """(B, P, k) Euclidean feature distances of each point to its listed neighbours."""
    by_point = features.transpose(1, 2)
    gathered = torch.gather(
        by_point[:, None].expand(-1, idx.shape[1], -1, -1),
        2,
        idx[..., None].expand(-1, -1, -1, by_point.shape[-1]),
    )
    return (gathered - by_point[:, :, None]).norm(dim=-1)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "batch,channels,points,k", [(1, 3, 10, 10), (3, 16, 64, 20), (2, 64, 128, 40)]
)
def test_matches_reference(dtype, batch, channels, points, k, generator):
    features = torch.randn(batch, channels, points, generator=generator, dtype=dtype)
    ours = edge_features(features, k)
    reference = edge_features_ref(features, k)
    assert torch.equal(ours.idx, reference.idx)
    assert torch.equal(ours.edges, reference.edges)


@pytest.mark.parametrize("k", [1, 5, 32])
def test_neighbors_are_the_nearest(k, generator):
    """Independent check by exact pairwise distances (torch.cdist): sorted distances agree."""
    features = torch.randn(4, 8, 32, generator=generator, dtype=torch.float64)
    idx = edge_features(features, k).idx
    assert torch.equal(idx[..., 0], torch.arange(32).expand(4, 32))
    expected = torch.cdist(features.transpose(1, 2), features.transpose(1, 2)).sort(-1).values
    torch.testing.assert_close(sorted_distances(features, idx), expected[..., :k])


def test_ties_by_index_and_duplicates_after_self():
    # Integer features: exact arithmetic, so ties are real ties.
    features = torch.tensor([[[0.0, 1.0, -1.0, 0.0, 2.0, 1.0]]])  # points 0 and 3 coincide
    idx = edge_features(features, 6).idx[0]
    assert idx[0].tolist() == [0, 3, 1, 2, 5, 4]  # 1 and 2 tie at distance 1: lower index first
    assert idx[3].tolist() == [3, 0, 1, 2, 5, 4]
    assert idx[1].tolist() == [1, 5, 0, 3, 4, 2]


def test_edge_values():
    features = torch.tensor([[[0.0, 1.0, 3.0], [1.0, 1.0, 1.0]]])  # (1, 2, 3)
    out = edge_features(features, 2)
    assert out.idx[0].tolist() == [[0, 1], [1, 0], [2, 1]]
    assert out.edges[0, 0].tolist() == [[0.0, 1.0], [0.0, -1.0], [0.0, -2.0]]  # f_j - f_i
    assert out.edges[0, 2].tolist() == [[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]  # f_i


def test_gradcheck(generator):
    features = torch.randn(2, 3, 9, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: edge_features(f, 4).edges, (features,))


def test_gradients_match_reference_autograd(generator):
    features = torch.randn(3, 16, 50, generator=generator, dtype=torch.float64, requires_grad=True)
    seed = torch.randn(3, 32, 50, 12, generator=generator, dtype=torch.float64)
    ours = torch.autograd.grad((edge_features(features, 12).edges * seed).sum(), features)[0]
    expected = torch.autograd.grad((edge_features_ref(features, 12).edges * seed).sum(), features)[
        0
    ]
    torch.testing.assert_close(ours, expected, rtol=1e-12, atol=1e-12)


def test_thread_count_invariance(generator, thread_counts):
    features = torch.randn(5, 32, 96, generator=generator, requires_grad=True)
    seed = torch.randn(5, 64, 96, 16, generator=generator)
    results = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        out = edge_features(features, 16)
        grad = torch.autograd.grad((out.edges * seed).sum(), features)[0]
        results.append((out.idx, out.edges.detach(), grad))
    for single, multi in zip(*results, strict=True):
        assert torch.equal(single, multi)


def test_non_contiguous_and_batched(generator):
    by_point = torch.randn(3, 40, 8, generator=generator)
    features = by_point.transpose(1, 2)  # (B, C, P) view, not contiguous
    assert not features.is_contiguous()
    batched = edge_features(features, 7)
    contiguous = edge_features(features.contiguous(), 7)
    assert torch.equal(batched.idx, contiguous.idx) and torch.equal(batched.edges, contiguous.edges)
    for b in range(3):
        single = edge_features(features[b : b + 1], 7)
        assert torch.equal(single.edges, batched.edges[b : b + 1])


def test_empty_batch():
    out = edge_features(torch.zeros(0, 4, 10), 3)
    assert out.idx.shape == (0, 10, 3) and out.edges.shape == (0, 8, 10, 3)


@pytest.mark.parametrize("k", [5, 20, 40, 65, 66])
def test_feature_knn_ties_across_the_candidate_bound(k):
    """Many exactly equal distances (integer features in a few clusters): the candidates the
    search ranks (those under its per-lane bound, for k <= 65) keep every tie, and ties go to
    the lower index, as in the reference."""
    features = (torch.arange(96) % 3).double().view(1, 1, 96).expand(2, 4, 96).contiguous()
    features[1, 0] += torch.arange(96) % 5
    assert torch.equal(feature_knn(features, k), feature_knn_ref(features, k))


def test_feature_knn_overflowing_distances_rank_last():
    """Finite float32 features whose distances overflow must not break the selection: points 3
    and 4 (at 1e30 and 2e30) have squared norms and a cross product of inf, so each one's key
    for the other is inf - inf = NaN, which ranks after every other point."""
    features = torch.tensor([[[0.0, 1.0, 3.0, 1e30, 2e30]]])
    idx = feature_knn(features, 5)[0].tolist()
    assert idx[:3] == [[0, 1, 2, 3, 4], [1, 0, 2, 3, 4], [2, 1, 0, 3, 4]]
    assert idx[3:] == [[3, 2, 1, 0, 4], [4, 2, 1, 0, 3]]


@pytest.mark.parametrize(
    "features,k,message",
    [
        (torch.zeros(4, 10), 3, r"expected features of shape \(B, C, P\), got \[4, 10\]"),
        (
            torch.zeros(2, 4, 10, dtype=torch.int64),
            3,
            "expected features of dtype float32 or float64, got Long",
        ),
        (
            torch.zeros(2, 4, 10),
            11,
            r"expected k in \[1, 10\] \(the number of points P\), got k=11",
        ),
        (torch.zeros(2, 4, 10), 0, r"expected k in \[1, 10\] \(the number of points P\), got k=0"),
        (
            torch.zeros(2, 4, 10).index_fill_(2, torch.tensor([5]), math.nan),
            3,
            r"expected finite features, got nan at \[0, 0, 5\]",
        ),
    ],
)
def test_errors(features, k, message):
    with pytest.raises(RuntimeError, match="graphfit::edge_features: " + message):
        edge_features(features, k)


@pytest.mark.parametrize(
    "grad_edges,idx,message",
    [
        (
            torch.zeros(2, 8, 10, 3),
            torch.zeros(2, 10, dtype=torch.long),
            r"expected idx of shape \(B, P, k\), got \[2, 10\]",
        ),
        (
            torch.zeros(2, 8, 10, 3),
            torch.zeros(2, 10, 3, dtype=torch.int32),
            "expected idx of dtype Long, got Int",
        ),
        (
            torch.zeros(2, 7, 10, 3),
            torch.zeros(2, 10, 3, dtype=torch.long),
            r"expected grad_edges of shape \(B, 2C, P, k\), got \[2, 7, 10, 3\]",
        ),
        (
            torch.zeros(2, 8, 10, 4),
            torch.zeros(2, 10, 3, dtype=torch.long),
            r"expected grad_edges of shape \(B, 2C, P, k\) matching idx, got \[2, 8, 10, 4\]",
        ),
        (
            torch.zeros(2, 8, 10, 3, dtype=torch.int32),
            torch.zeros(2, 10, 3, dtype=torch.long),
            "expected grad_edges of dtype float32 or float64, got Int",
        ),
        (
            torch.zeros(2, 8, 10, 3),
            torch.full((2, 10, 3), 10),
            r"expected idx in \[0, 10\), got 10",
        ),
    ],
)
def test_backward_errors(grad_edges, idx, message):
    with pytest.raises(RuntimeError, match="graphfit::_edge_features_backward: " + message):
        torch.ops.graphfit._edge_features_backward(grad_edges, idx)


@pytest.mark.parametrize("dtype", DTYPES)
def test_feature_knn_matches_edge_features_and_reference(dtype, generator):
    features = torch.randn(4, 24, 70, generator=generator, dtype=dtype)
    idx = feature_knn(features, 15)
    assert torch.equal(idx, edge_features(features, 15).idx)
    assert torch.equal(idx, feature_knn_ref(features, 15))


@pytest.mark.parametrize(
    "features,k,message",
    [
        (torch.zeros(4, 10), 3, r"expected features of shape \(B, C, P\), got \[4, 10\]"),
        (
            torch.zeros(2, 4, 10, dtype=torch.int32),
            3,
            "expected features of dtype float32 or float64, got Int",
        ),
        (
            torch.zeros(2, 4, 10),
            12,
            r"expected k in \[1, 10\] \(the number of points P\), got k=12",
        ),
        (
            torch.zeros(2, 4, 10).index_fill_(1, torch.tensor([1]), math.inf),
            3,
            r"expected finite features, got inf at \[0, 1, 0\]",
        ),
    ],
)
def test_feature_knn_errors(features, k, message):
    with pytest.raises(RuntimeError, match="graphfit::feature_knn: " + message):
        feature_knn(features, k)


def test_double_backward_is_refused(generator):
    features = torch.randn(2, 4, 12, generator=generator, requires_grad=True)
    (grad,) = torch.autograd.grad(
        edge_features(features, 3).edges.square().sum(), features, create_graph=True
    )
    with pytest.raises(RuntimeError, match="_edge_features_backward: double backward is not"):
        grad.sum().backward()
