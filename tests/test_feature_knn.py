"""graphfit::feature_knn: the reference, exact distances, ties, invariances, errors; and the
EdgeConv input of graphfit.ops.reference.edge_features_ref (the model's reference route) against
its definition."""

import math

import pytest
import torch
import torch.nn.functional as F

from graphfit.ops import feature_knn
from graphfit.ops.reference import edge_features_ref, edge_mlp_max_ref, feature_knn_ref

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
    "batch,channels,points,k",
    # k = 70 ranks its 199 candidates by insertion (k > 65: the bound bounds nothing, more than
    # 128 candidates); the others by counting, the last at the paper preset's k = 40 of 500.
    [(1, 3, 10, 10), (3, 16, 64, 20), (2, 64, 128, 40), (4, 24, 70, 15), (2, 8, 200, 70),
     (1, 4, 500, 40)],
)  # fmt: skip
def test_matches_reference(dtype, batch, channels, points, k, generator):
    features = torch.randn(batch, channels, points, generator=generator, dtype=dtype)
    assert torch.equal(feature_knn(features, k), feature_knn_ref(features, k))


@pytest.mark.parametrize("k", [1, 5, 32])
def test_neighbors_are_the_nearest(k, generator):
    """Independent check by exact pairwise distances (torch.cdist): sorted distances agree."""
    features = torch.randn(4, 8, 32, generator=generator, dtype=torch.float64)
    idx = feature_knn(features, k)
    assert torch.equal(idx[..., 0], torch.arange(32).expand(4, 32))
    expected = torch.cdist(features.transpose(1, 2), features.transpose(1, 2)).sort(-1).values
    torch.testing.assert_close(sorted_distances(features, idx), expected[..., :k])


def test_ties_by_index_and_duplicates_after_self():
    # Integer features: exact arithmetic, so ties are real ties.
    features = torch.tensor([[[0.0, 1.0, -1.0, 0.0, 2.0, 1.0]]])  # points 0 and 3 coincide
    idx = feature_knn(features, 6)[0]
    assert idx[0].tolist() == [0, 3, 1, 2, 5, 4]  # 1 and 2 tie at distance 1: lower index first
    assert idx[3].tolist() == [3, 0, 1, 2, 5, 4]
    assert idx[1].tolist() == [1, 5, 0, 3, 4, 2]


@pytest.mark.parametrize("k", [5, 20, 40, 65, 66])
def test_ties_across_the_candidate_bound(k):
    """Many exactly equal distances (integer features in a few clusters): the candidates the
    search ranks (those under its per-lane bound, for k <= 65) keep every tie, and ties go to
    the lower index, as in the reference."""
    features = (torch.arange(96) % 3).double().view(1, 1, 96).expand(2, 4, 96).contiguous()
    features[1, 0] += torch.arange(96) % 5
    assert torch.equal(feature_knn(features, k), feature_knn_ref(features, k))


@pytest.mark.parametrize("k", [5, 20])
def test_ties_beyond_the_counted_candidates(k):
    """Two clusters of 150 equal points: each point's 149 ties fall under the bound, more than
    the search ranks by counting (128), so insertion ranks them, ties by index as well."""
    features = (torch.arange(300) % 2).double().view(1, 1, 300).expand(2, 3, 300).contiguous()
    assert torch.equal(feature_knn(features, k), feature_knn_ref(features, k))


def test_overflowing_distances_rank_last():
    """Finite float32 features whose distances overflow must not break the selection: points 3
    and 4 (at 1e30 and 2e30) have squared norms and a cross product of inf, so each one's key
    for the other is inf - inf = NaN, which ranks after every other point."""
    features = torch.tensor([[[0.0, 1.0, 3.0, 1e30, 2e30]]])
    idx = feature_knn(features, 5)[0].tolist()
    assert idx[:3] == [[0, 1, 2, 3, 4], [1, 0, 2, 3, 4], [2, 1, 0, 3, 4]]
    assert idx[3:] == [[3, 2, 1, 0, 4], [4, 2, 1, 0, 3]]


def test_thread_count_invariance(generator, thread_counts):
    features = torch.randn(5, 32, 96, generator=generator)
    results = []
    for threads in thread_counts:
        torch.set_num_threads(threads)
        results.append(feature_knn(features, 16))
    assert torch.equal(*results)


def test_non_contiguous_and_batched(generator):
    by_point = torch.randn(3, 40, 8, generator=generator)
    features = by_point.transpose(1, 2)  # (B, C, P) view, not contiguous
    assert not features.is_contiguous()
    batched = feature_knn(features, 7)
    assert torch.equal(batched, feature_knn(features.contiguous(), 7))
    for b in range(3):
        assert torch.equal(feature_knn(features[b : b + 1], 7), batched[b : b + 1])


def test_empty_batch():
    assert feature_knn(torch.zeros(0, 4, 10), 3).shape == (0, 10, 3)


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
        (torch.zeros(2, 4, 10), 0, r"expected k in \[1, 10\] \(the number of points P\), got k=0"),
        (
            torch.zeros(2, 4, 10).index_fill_(1, torch.tensor([1]), math.inf),
            3,
            r"expected finite features, got inf at \[0, 1, 0\]",
        ),
    ],
)
def test_errors(features, k, message):
    with pytest.raises(RuntimeError, match="graphfit::feature_knn: " + message):
        feature_knn(features, k)


def test_edge_features_ref_values():
    """The EdgeConv input by hand: [f_j - f_i, f_i] on the nearest-first graph."""
    features = torch.tensor([[[0.0, 1.0, 3.0], [1.0, 1.0, 1.0]]])  # (1, 2, 3)
    out = edge_features_ref(features, 2)
    assert out.idx[0].tolist() == [[0, 1], [1, 0], [2, 1]]
    assert out.edges[0, 0].tolist() == [[0.0, 1.0], [0.0, -1.0], [0.0, -2.0]]  # f_j - f_i
    assert out.edges[0, 1].tolist() == [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    assert out.edges[0, 2].tolist() == [[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]  # f_i
    assert out.edges[0, 3].tolist() == [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]


def test_edge_features_ref_matches_its_definition(generator):
    """Every entry against the definition, looped over (b, i, n), on the C++ graph."""
    features = torch.randn(2, 5, 12, generator=generator, dtype=torch.float64)
    out = edge_features_ref(features, 4)
    assert torch.equal(out.idx, feature_knn(features, 4))
    for b in range(2):
        for i in range(12):
            for n in range(4):
                j = int(out.idx[b, i, n])
                expected = torch.cat([features[b, :, j] - features[b, :, i], features[b, :, i]])
                assert torch.equal(out.edges[b, :, i, n], expected)


def test_edge_features_ref_gradient_is_the_scatter_of_its_definition(generator):
    """The autograd gradient of the gathers equals the closed form
    grad[b, c, m] = sum_{(i, n): idx[b, i, n] = m} g[b, c, i, n] + sum_n (g[b, C + c, m, n] -
    g[b, c, m, n])."""
    features = torch.randn(3, 4, 20, generator=generator, dtype=torch.float64, requires_grad=True)
    out = edge_features_ref(features, 6)
    seed = torch.randn_like(out.edges)
    (grad,) = torch.autograd.grad((out.edges * seed).sum(), features)
    difference, center = seed[:, :4], seed[:, 4:]  # (B, C, P, k) each
    expected = torch.zeros_like(features).scatter_add_(
        2, out.idx.flatten(1)[:, None].expand(-1, 4, -1), difference.flatten(2)
    ) + (center - difference).sum(-1)
    torch.testing.assert_close(grad, expected, rtol=1e-12, atol=1e-12)


def test_edge_mlp_max_ref_is_the_edge_conv_on_edge_features_ref(generator):
    """The fused reference, W1 f_j + (W2 - W1) f_i, equals a shared MLP on the written-out
    EdgeConv input, W [f_j - f_i, f_i], max-pooled over the neighbours."""
    features = torch.randn(2, 6, 30, generator=generator, dtype=torch.float64)
    first = torch.randn(8, 12, generator=generator, dtype=torch.float64)  # W = [W1 | W2]
    second = torch.randn(5, 8, generator=generator, dtype=torch.float64)
    bias = torch.randn(5, generator=generator, dtype=torch.float64)
    edges = edge_features_ref(features, 7)
    hidden = F.leaky_relu(edges.edges.permute(0, 2, 3, 1) @ first.T, 0.2)  # (B, P, k, 8)
    expected = F.leaky_relu(hidden @ second.T + bias, 0.2).amax(2)  # (B, P, 5)
    by_point = features.transpose(1, 2)  # (B, P, C)
    neighbor_part, center_part = first[:, :6], first[:, 6:] - first[:, :6]
    shift = bias.expand(2, 30, 5)
    fused = edge_mlp_max_ref(
        by_point @ neighbor_part.T, by_point @ center_part.T, edges.idx, [second], [shift], 0.2
    )
    torch.testing.assert_close(fused, expected, rtol=1e-12, atol=1e-12)
