"""Consistent orientation of unoriented normals.

Normal estimators (GraphFit, PCA, jets) return normals with an arbitrary sign; surface
reconstruction (Poisson) needs them oriented. Two rules:

* ``"viewpoint"``: each normal points towards a viewpoint (for a scan, the scanner position).
* ``"mst"``: Hoppe et al., "Surface reconstruction from unorganized points", SIGGRAPH 1992. Signs
  are propagated over the minimum spanning tree of the k-nearest-neighbour graph whose edge
  weights are 1 - |n_i . n_j| (so propagation runs along smooth regions first); a child's normal
  is flipped when it disagrees with its parent's. Each connected part of the graph starts from
  its highest point (largest z). The part's overall sign is then chosen by a vote of its six
  extreme points (lowest and highest in x, y and z), each weighted by how much its normal points
  away from the part along that axis: on a closed surface that is outward, so a closed shape
  comes out with outward normals, and one noisy normal at an extreme point does not turn the
  whole part inside out.
"""

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from graphfit.ops import KDTree

__all__ = ["DEFAULT_ORIENTATION_NEIGHBORS", "ORIENTATIONS", "orient_normals"]

ORIENTATIONS = ("viewpoint", "mst")
# Neighbours of the Riemannian graph of the "mst" rule (Hoppe et al. use about this many).
DEFAULT_ORIENTATION_NEIGHBORS = 12
# Added to the (clamped, non-negative) edge weights so that edges between parallel normals stay
# in the sparse graph: scipy reads a weight of 0 as "no edge".
_WEIGHT_FLOOR = 1e-9


def orient_normals(
    points: np.ndarray,
    normals: np.ndarray,
    method: str = "mst",
    *,
    viewpoint: np.ndarray | None = None,
    neighbors: int = DEFAULT_ORIENTATION_NEIGHBORS,
) -> np.ndarray:
    """Flips normals so that their signs agree (see the module docstring).

    Args:
        points: (N, 3) float array.
        normals: (N, 3) unit normals, any signs.
        method: "mst" (consistent propagation) or "viewpoint".
        viewpoint: (3,) position the normals should face; required by "viewpoint".
        neighbors: k of the neighbour graph of "mst", 2 <= k <= N.

    Returns:
        (N, 3) float64: the normals, some negated.

    Raises:
        ValueError: naming the argument and value, for mismatched shapes, an unknown method, a
            missing or malformed viewpoint, or a bad number of neighbours.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ValueError(
            f"orient_normals: expected points and normals of the same shape (N, 3), "
            f"got {points.shape} and {normals.shape}"
        )
    if method not in ORIENTATIONS:
        raise ValueError(f"orient_normals: expected method in {ORIENTATIONS}, got {method!r}")
    if method == "viewpoint":
        if viewpoint is None or np.shape(viewpoint) != (3,):
            raise ValueError(
                "orient_normals: the 'viewpoint' method needs viewpoint=(x, y, z), "
                f"got {viewpoint!r}"
            )
        facing = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, np.float64) - points)
        return np.where(facing[:, None] < 0, -normals, normals)
    if len(points) < 2:
        return normals.copy()
    if not 2 <= neighbors <= len(points):
        raise ValueError(
            f"orient_normals: expected neighbors in [2, {len(points)}], got {neighbors}"
        )
    return normals * _propagated_signs(points, normals, neighbors)[:, None]


def _neighbor_graph(points: np.ndarray, neighbors: int) -> np.ndarray:
    """(N, neighbors - 1) int64 indices of each point's nearest neighbours, itself left out."""
    tree = KDTree(torch.from_numpy(points - points.mean(0)).float())
    return tree.nearest(torch.arange(len(points)), neighbors)[:, 1:].numpy()


def _propagated_signs(points: np.ndarray, normals: np.ndarray, neighbors: int) -> np.ndarray:
    """(N,) +-1 per point: the signs that make the normals agree along the minimum spanning tree
    of the neighbour graph, each part's overall sign set by its extreme points' vote."""
    count = len(points)
    rows = np.repeat(np.arange(count), neighbors - 1)
    columns = _neighbor_graph(points, neighbors).reshape(-1)
    alignment = np.einsum("ij,ij->i", normals[rows], normals[columns])
    weight = np.maximum(1.0 - np.abs(alignment), 0.0) + _WEIGHT_FLOOR
    graph = coo_matrix((weight, (rows, columns)), shape=(count, count)).tocsr()
    # Symmetric without summing: an edge found from both ends keeps its weight.
    tree = minimum_spanning_tree(graph.maximum(graph.T))
    tree = tree + tree.T
    parts, labels = connected_components(tree, directed=False)
    roots = _extreme_points(points[:, 2], labels, parts, highest=True)
    # One breadth-first search from a virtual node joined to every part's root gives every
    # point's parent at once (a search per part would cost O(N) each).
    virtual = count
    joined = coo_matrix(
        (np.ones(parts), (np.full(parts, virtual), roots)), shape=(count + 1, count + 1)
    )
    tree.resize((count + 1, count + 1))
    _, predecessors = breadth_first_order(
        tree + joined, virtual, directed=False, return_predecessors=True
    )
    parent = predecessors[:count].copy()
    parent[roots] = roots
    # Relative sign of each point to its parent, then to its root by pointer jumping: after
    # round r, flip[i] holds the parity of the flips along the 2^r edges above i.
    flip = np.einsum("ij,ij->i", normals, normals[parent]) < 0
    pointer = parent.copy()
    # Invariant: flip[i] is the parity from i up to pointer[i]; only roots point to themselves.
    while not np.array_equal(pointer, pointer[pointer]):
        flip = flip ^ flip[pointer]
        pointer = pointer[pointer]
    signs = np.where(flip, -1.0, 1.0)
    vote = _outward_vote(points, normals * signs[:, None], labels, parts)
    return signs * np.where(vote < 0, -1.0, 1.0)[labels]


def _extreme_points(values: np.ndarray, labels: np.ndarray, parts: int, highest: bool):
    """(parts,) index of the point of each part with the largest (or smallest) value."""
    order = np.lexsort((values if highest else -values, labels))  # by part, then by value
    last_of_part = np.searchsorted(labels[order], np.arange(parts), side="right") - 1
    return order[last_of_part]


def _outward_vote(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, parts: int):
    """(parts,) sum over each part's six extreme points of their normal's component away from
    the part along that axis: > 0 when the part's normals point outward."""
    vote = np.zeros(parts)
    for axis in range(3):
        for highest, outward in ((True, 1.0), (False, -1.0)):
            extreme = _extreme_points(points[:, axis], labels, parts, highest)
            vote += outward * normals[extreme, axis]
    return vote
