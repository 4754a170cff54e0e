"""graphfit.data.patches: the ranks a patch keeps, and the interleaved patches of one support."""

import pytest
import torch

from graphfit.data import interleaved_patches, make_patches, subsample_ranks
from graphfit.ops import KDTree
from graphfit.synthetic import sphere_cloud


def test_subsample_ranks_spread_evenly_with_the_query_first():
    assert subsample_ranks(4, 4).tolist() == [0, 1, 2, 3]
    assert subsample_ranks(4, 10).tolist() == [0, 2, 5, 7]
    assert subsample_ranks(4, 12, shift=2).tolist() == [0, 1, 4, 7]


def test_interleaved_ranks_of_k_3p_share_only_the_query_and_take_the_nearest():
    """P = 16 from K = 48: the three subsamplings are disjoint apart from the query, and
    together hold the 46 nearest ranks (each pass has 15 neighbours besides the query)."""
    passes = [set(subsample_ranks(16, 48, shift).tolist()) for shift in range(3)]
    assert all(len(ranks) == 16 for ranks in passes)
    for first in range(3):
        for second in range(first + 1, 3):
            assert passes[first] & passes[second] == {0}
    assert set.union(*passes) == set(range(46))


@pytest.mark.parametrize(("points", "neighbors", "shift"), [(4, 12, 3), (4, 12, -1), (4, 7, 1)])
def test_subsample_ranks_refuse_a_shift_beyond_the_subsamplings(points, neighbors, shift):
    with pytest.raises(
        ValueError,
        match=rf"subsample_ranks: expected shift in \[0, {max(neighbors // points, 1)}\) \(K // P "
        rf"for {points} points from {neighbors}\), got {shift}",
    ):
        subsample_ranks(points, neighbors, shift)


@pytest.fixture
def tree(generator):
    return KDTree(sphere_cloud(500, generator)[0].float())


def test_interleaved_patches_slice_one_support(tree):
    centres = torch.tensor([0, 17, 499])
    every = interleaved_patches(tree, centres, 16, 48, 3)
    whole = tree.extract_patches(centres, 48)
    first = make_patches(tree, centres, 16, 48)
    assert torch.equal(every[0].points, first.points) and torch.equal(every[0].idx, first.idx)
    for shift, patches in enumerate(every):
        ranks = subsample_ranks(16, 48, shift)
        assert torch.equal(patches.idx, whole.idx[:, ranks])
        assert torch.equal(patches.points, whole.patches[:, ranks])
        assert torch.equal(patches.rotation, whole.rotation)  # the frame of all K neighbours
        assert torch.equal(patches.scale, whole.scale)
    assert len(interleaved_patches(tree, centres, 16, 16, 1)) == 1


@pytest.mark.parametrize(("points", "neighbors", "passes"), [(16, 48, 4), (16, 31, 2), (16, 48, 0)])
def test_interleaved_patches_refuse_more_passes_than_the_support_holds(
    tree, points, neighbors, passes
):
    with pytest.raises(
        ValueError,
        match=rf"interleaved_patches: expected passes in \[1, {neighbors // points}\] \(K // P "
        rf"for {points} points from {neighbors}\), got {passes}",
    ):
        interleaved_patches(tree, torch.tensor([0]), points, neighbors, passes)


def test_interleaved_patches_need_k_of_at_least_p(tree):
    with pytest.raises(
        ValueError,
        match=r"interleaved_patches: expected neighbors K >= points_per_patch P = 16, got 12",
    ):
        make_patches(tree, torch.tensor([0]), 16, 12)
