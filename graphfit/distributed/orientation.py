"""MST orientation across tiles: each tile is oriented on its own, then the tiles agree.

Every tile orients its own points by MST (:func:`graphfit.orient.orient_normals`) and records
the pairs (one of its points, a graph neighbour of it owned by another tile). Two tiles agree
when the normals of their shared pairs do: the sum of the pairs' agreements (that of
:func:`graphfit.orient.orient_normals`, ``n_p . n_q`` on smooth surfaces) says whether one of
them must flip, and its magnitude how sure that is. The flips are
propagated from a root over the maximum spanning tree of that tile graph (surest edges first,
Hoppe et al.'s rule applied to tiles), and each connected group of tiles then gets the overall
sign of the whole-cloud rule (closed shapes outward, open surfaces towards a direction), applied
to a sample of its points that includes their extremes. Agreement with one MST over the whole
cloud is measured in tests/test_distributed.py and reported in the README.
"""

from collections.abc import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from graphfit.orient import orient_normals, sign_agreement

__all__ = ["tile_signs"]

# Added to the confidence of every tile edge so that scipy keeps edges whose votes cancel.
_CONFIDENCE_FLOOR = 1e-9
# Points of a group's samples that its overall sign is decided from (one MST over them).
_GROUP_SAMPLE_POINTS = 100_000
# The lowest and highest point of a tile along each axis.
_EXTREMES = 6


def tile_signs(results: Sequence[dict], cell_tiles: np.ndarray, direction=None) -> np.ndarray:
    """(T,) +-1: the sign each tile's MST-oriented normals are multiplied by.

    Args:
        results: per tile (by index), the arrays its task wrote (indices, normals, pair_indices,
            pair_other_indices, pair_other_cells, pair_offsets, sample_positions,
            sample_points).
        cell_tiles: (cells,) the tile that owns each grid cell.
        direction: the ``direction`` of :func:`graphfit.orient.orient_normals` (open parts face
            it), None for up.
    """
    count = len(results)
    rows, columns, votes = [], [], []
    for tile, result in enumerate(results):
        if not len(result["pair_indices"]):
            continue
        own = result["normals"][np.searchsorted(result["indices"], result["pair_indices"])]
        owners = cell_tiles[result["pair_other_cells"]]
        for other in np.unique(owners):
            chosen = owners == other
            theirs = results[other]
            positions = np.searchsorted(theirs["indices"], result["pair_other_indices"][chosen])
            rows.append(tile)
            columns.append(int(other))
            agreement = sign_agreement(
                own[chosen], theirs["normals"][positions], result["pair_offsets"][chosen]
            )
            votes.append(float(agreement.sum()))
    vote = coo_matrix((votes, (rows, columns)), shape=(count, count)).tocsr()
    vote = vote + vote.T  # both directions of a boundary count
    confidence = vote.copy()
    confidence.data = 1.0 / (np.abs(confidence.data) + _CONFIDENCE_FLOOR)  # surest = lightest
    tree = minimum_spanning_tree(confidence)
    tree = tree + tree.T
    groups, labels = connected_components(tree, directed=False)
    signs = np.ones(count)
    for group in range(groups):
        members = np.flatnonzero(labels == group)
        order, parents = breadth_first_order(tree, members[0], directed=False)
        for tile in order[1:]:
            parent = parents[tile]
            signs[tile] = signs[parent] * (1.0 if vote[tile, parent] >= 0 else -1.0)
        if _overall_vote(results, members, signs, direction) < 0:
            signs[members] *= -1
    return signs


def _overall_vote(results: list[dict], members: np.ndarray, signs: np.ndarray, direction):
    """> 0 when a group of tiles, so signed, has the overall sign of the whole-cloud rule
    (closed shapes outward, open surfaces towards ``direction``): that rule applied by
    :func:`graphfit.orient.orient_normals` to the tiles' samples (their extremes included),
    compared with the signs they have."""
    # Each tile's extremes come first in its sample: a share of at least those per tile.
    share = max(_EXTREMES, _GROUP_SAMPLE_POINTS // len(members))
    points = np.concatenate([results[tile]["sample_points"][:share] for tile in members])
    normals = np.concatenate(
        [
            signs[tile] * results[tile]["normals"][results[tile]["sample_positions"][:share]]
            for tile in members
        ]
    )
    if len(points) < 2:
        return 1.0
    oriented = orient_normals(points, normals, "mst", direction=direction)
    return float(np.einsum("ij,ij->", oriented, normals))
