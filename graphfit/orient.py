"""Consistent orientation of unoriented normals.

Normal estimators (GraphFit, PCA, jets) return normals with an arbitrary sign; surface
reconstruction (Poisson) and shading need them oriented. Three rules, as in Open3D and PDAL:

* ``"viewpoint"``: each normal faces a viewpoint: one position for the whole cloud (a scanner),
  or one per point (the sensor positions of a trajectory). A normal whose point is at its
  viewpoint keeps its sign.
* ``"direction"``: each normal has a non-negative component along a direction (default +z, up:
  PDAL's ``always_up``, Open3D's ``orient_normals_to_align_with_direction``).
* ``"mst"``: Hoppe et al., "Surface reconstruction from unorganized points", SIGGRAPH 1992. Signs
  are propagated over the minimum spanning tree of the k-nearest-neighbour graph whose edge
  weights are 1 - |a_ij| (so propagation runs along smooth regions first); a child's normal is
  flipped when a_ij < 0. Hoppe's agreement is a_ij = n_i . n_j; here it is
  n_i . n_j - (n_i . u)(n_j . u) with u the unit offset between the points, the same on smooth
  surfaces (u is tangent there) and, across sharp edges (a building's walls and roof), where
  the normals are perpendicular and n_i . n_j says nothing, the test of whether both normals
  face the same side of the edge. That fixes each connected part's signs up to one overall
  sign, chosen per part as follows.

  - Closed parts (shapes) come out outward. Outward is decided by a vote of the part's six
    extreme points (lowest and highest in x, y and z), each weighted by how much its normal
    points away from the part along its axis, so that one noisy normal does not turn a shape
    inside out. A part counts as closed when, so signed, at most one of the six normals points
    less than 60 degrees away from the part along its axis: a closed smooth surface's normal at
    its extreme point along an axis is that axis, outward; an open surface ends at its extreme
    points, where its normals run across the axis (a plane, a wall, the border of a terrain),
    and a height field's highest and lowest points both face up, so one of them faces into the
    part.
  - Open parts are oriented towards ``direction`` (default +z): their normals' sum has a
    non-negative component along it, so a height field or a ground plane comes out upward.
  - An open part with no side facing the direction (mean |component| below 0.05: vertical
    walls under +z) falls back to the outward vote: the four walls of a building come out
    facing outside. A single flat wall has neither an up side nor an outside; its signs are
    consistent but their side is arbitrary: give a ``direction`` that faces it, or use
    ``"viewpoint"`` with the scanner's position.
"""

from typing import Any

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from graphfit.inputs import normalise_cloud
from graphfit.ops import KDTree

__all__ = [
    "CLOSED_AXIS_ALIGNMENT",
    "DEFAULT_DIRECTION",
    "DEFAULT_ORIENTATION_NEIGHBORS",
    "ORIENTATIONS",
    "check_orientation",
    "flip_curvatures",
    "orient_normals",
    "sign_agreement",
]

ORIENTATIONS = ("viewpoint", "direction", "mst")
# Neighbours of the Riemannian graph of the "mst" rule (Hoppe et al. use about this many).
DEFAULT_ORIENTATION_NEIGHBORS = 12
#: The default direction of "direction" and of open parts under "mst": up.
DEFAULT_DIRECTION = (0.0, 0.0, 1.0)
#: Component of an extreme point's normal along its axis, away from the part, from which the
#: point looks like the extreme of a closed surface (within 60 degrees of the axis).
CLOSED_AXIS_ALIGNMENT = 0.5
# Extreme points of a closed part that may fail that test (a noisy normal, a sharp corner).
_MISALIGNED_EXTREMES_ALLOWED = 1
# Mean |component| of an open part's normals along the direction below which it has no side
# facing it (vertical walls under +z) and the outward vote decides.
_FACING_FLOOR = 0.05
# Added to the (clamped, non-negative) edge weights so that edges between parallel normals stay
# in the sparse graph: scipy reads a weight of 0 as "no edge".
_WEIGHT_FLOOR = 1e-9


def flip_curvatures(curvatures: np.ndarray, flipped: np.ndarray) -> np.ndarray:
    """Curvatures (n, 2) for normals negated where ``flipped`` (n,): a flipped normal flips
    their signs and their order (k1 >= k2 stays true)."""
    curvatures = curvatures.copy()
    curvatures[flipped] = -curvatures[flipped][:, ::-1]
    return curvatures


def _vector(value: Any, name: str, owner: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{owner}: expected {name} as numbers, got {value!r}") from None


def check_orientation(
    method: str | None,
    viewpoint: Any,
    direction: Any,
    count: int,
    *,
    name: str = "method",
    owner: str = "orient_normals",
) -> tuple[np.ndarray | None, np.ndarray]:
    """Checks an orientation request for ``count`` normals before any work is done.

    Args:
        method: one of :data:`ORIENTATIONS` (None allowed when ``name`` is "orient": no
            orientation).
        viewpoint: (3,) or (count, 3) positions, only with "viewpoint".
        direction: (3,) direction, only with "direction" and "mst"; None for +z.
        count: how many normals are to be oriented.
        name: the argument that holds ``method`` in the caller's signature.
        owner: the name that starts the error messages.

    Returns:
        The viewpoint as a float64 array (None unless "viewpoint") and the unit direction.

    Raises:
        TypeError, ValueError: naming the argument and the value, for an unknown method, a
            missing, malformed or non-finite viewpoint, a viewpoint or direction the method
            does not use, or a zero or non-finite direction.
    """
    optional = name == "orient"  # estimate_normals' orient=None: no orientation
    if method not in ORIENTATIONS and not (optional and method is None):
        allowed = f"None or one of {ORIENTATIONS}" if optional else f"in {ORIENTATIONS}"
        raise ValueError(f"{owner}: expected {name} {allowed}, got {method!r}")
    if method == "viewpoint":
        if viewpoint is None:
            raise ValueError(
                f"{owner}: {name}='viewpoint' needs viewpoint=(x, y, z) or one per point "
                f"({count}, 3), got None"
            )
        viewpoint = _vector(viewpoint, "viewpoint", owner)
        if viewpoint.shape not in ((3,), (count, 3)):
            raise ValueError(
                f"{owner}: expected viewpoint of shape (3,) or ({count}, 3) (one per point), "
                f"got shape {viewpoint.shape}"
            )
        finite = np.isfinite(viewpoint.reshape(-1, 3)).all(1)
        if not finite.all():
            row = int(np.flatnonzero(~finite)[0])
            bad = viewpoint.reshape(-1, 3)[row].tolist()
            raise ValueError(f"{owner}: expected a finite viewpoint, got {bad} at row {row}")
    elif viewpoint is not None:
        raise ValueError(
            f"{owner}: viewpoint is only used with {name}='viewpoint', got {name}={method!r}"
        )
    if direction is not None and method not in ("direction", "mst"):
        raise ValueError(
            f"{owner}: direction is only used with {name}='direction' or 'mst', got "
            f"{name}={method!r}"
        )
    unit = _vector(DEFAULT_DIRECTION if direction is None else direction, "direction", owner)
    if unit.shape != (3,):
        raise ValueError(f"{owner}: expected direction of shape (3,), got shape {unit.shape}")
    length = float(np.linalg.norm(unit))
    if not np.isfinite(length) or length == 0:
        raise ValueError(f"{owner}: expected a finite non-zero direction, got {unit.tolist()}")
    return viewpoint, unit / length


def orient_normals(
    points: Any,
    normals: Any,
    method: str = "mst",
    *,
    viewpoint: Any = None,
    direction: Any = None,
    neighbors: int = DEFAULT_ORIENTATION_NEIGHBORS,
) -> np.ndarray:
    """Flips normals so that their signs agree (the rules of the module docstring).

    Args:
        points: (N, 3) float array, any finite coordinates.
        normals: (N, 3) unit normals, any signs.
        method: "mst" (consistent propagation), "viewpoint" or "direction".
        viewpoint: "viewpoint" only: (3,) position the normals face, or (N, 3), one per point.
        direction: "direction" and "mst": (3,) direction, default +z (up); "mst" orients open
            surfaces towards it.
        neighbors: k of the neighbour graph of "mst", 2 <= k <= N.

    Returns:
        (N, 3) float64: the normals, some negated.

    Raises:
        TypeError, ValueError: naming the argument and value, for mismatched shapes and the
            errors of :func:`check_orientation`, or a bad number of neighbours.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ValueError(
            f"orient_normals: expected points and normals of the same shape (N, 3), "
            f"got {points.shape} and {normals.shape}"
        )
    viewpoint, direction = check_orientation(method, viewpoint, direction, len(points))
    if method == "viewpoint":
        facing = np.einsum("ij,ij->i", normals, viewpoint - points)
        return np.where(facing[:, None] < 0, -normals, normals)
    if method == "direction":
        return np.where((normals @ direction)[:, None] < 0, -normals, normals)
    if len(points) < 2:
        return normals.copy()
    if not 2 <= neighbors <= len(points):
        raise ValueError(
            f"orient_normals: expected neighbors in [2, {len(points)}], got {neighbors}"
        )
    normalised, _ = normalise_cloud(points)  # the float32 kd-tree of any finite cloud
    return normals * _propagated_signs(normalised, normals, neighbors, direction)[:, None]


def _neighbor_graph(points: np.ndarray, neighbors: int) -> np.ndarray:
    """(N, neighbors - 1) int64 indices of each point's nearest neighbours, itself left out."""
    tree = KDTree(torch.from_numpy(points).float())
    return tree.knn(torch.arange(len(points)), neighbors).idx[:, 1:].numpy()


def _propagated_signs(
    points: np.ndarray, normals: np.ndarray, neighbors: int, direction: np.ndarray
) -> np.ndarray:
    """(N,) +-1 per point: the signs that make the normals agree along the minimum spanning tree
    of the neighbour graph, each part's overall sign set by :func:`_part_signs`."""
    count = len(points)
    rows = np.repeat(np.arange(count), neighbors - 1)
    columns = _neighbor_graph(points, neighbors).reshape(-1)
    alignment = _agreement(points, normals, rows, columns)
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
    flip = _agreement(points, normals, np.arange(count), parent) < 0
    pointer = parent.copy()
    # Invariant: flip[i] is the parity from i up to pointer[i]; only roots point to themselves.
    while not np.array_equal(pointer, pointer[pointer]):
        flip = flip ^ flip[pointer]
        pointer = pointer[pointer]
    signs = np.where(flip, -1.0, 1.0)
    return signs * _part_signs(points, normals * signs[:, None], labels, parts, direction)[labels]


def _agreement(
    points: np.ndarray, normals: np.ndarray, first: np.ndarray, second: np.ndarray
) -> np.ndarray:
    """:func:`sign_agreement` of the normals of the point pairs (``first``, ``second``)."""
    offset = points[second] - points[first]
    length = np.linalg.norm(offset, axis=1, keepdims=True)
    unit = np.divide(offset, length, out=np.zeros_like(offset), where=length > 0)
    return sign_agreement(normals[first], normals[second], unit)


def sign_agreement(
    first_normals: np.ndarray, second_normals: np.ndarray, unit_offsets: np.ndarray
) -> np.ndarray:
    """How much pairs of unit normals (n, 3) agree in sign, (n,) in [-1, 1]:
    n_i . n_j - (n_i . u)(n_j . u), u (n, 3) the unit offset between the pair's points (0 for
    coincident points). On a smooth surface u is tangent and this is n_i . n_j; across a sharp
    edge, where the normals are perpendicular and n_i . n_j says nothing, the second term tells
    whether both face the same side of the edge (convex or concave)."""
    along_first = np.einsum("ij,ij->i", first_normals, unit_offsets)
    along_second = np.einsum("ij,ij->i", second_normals, unit_offsets)
    return np.einsum("ij,ij->i", first_normals, second_normals) - along_first * along_second


def _part_signs(
    points: np.ndarray, normals: np.ndarray, labels: np.ndarray, parts: int, direction: np.ndarray
) -> np.ndarray:
    """(parts,) +-1: the overall sign of each part's consistently signed normals: outward for
    closed parts, towards ``direction`` for open ones (see the module docstring)."""
    votes = []  # (parts,) per extreme point: its normal's component away from the part
    for axis in range(3):
        for highest, outward in ((True, 1.0), (False, -1.0)):
            extreme = _extreme_points(points[:, axis], labels, parts, highest)
            votes.append(outward * normals[extreme, axis])
    votes = np.stack(votes)  # (6, parts)
    outward_sign = np.where(votes.sum(0) < 0, -1.0, 1.0)
    not_outward = (votes * outward_sign < CLOSED_AXIS_ALIGNMENT).sum(0)
    sizes = np.bincount(labels, minlength=parts)
    facing = np.bincount(labels, weights=normals @ direction, minlength=parts) / sizes
    closed = not_outward <= _MISALIGNED_EXTREMES_ALLOWED
    decided_by_vote = closed | (np.abs(facing) < _FACING_FLOOR)
    return np.where(decided_by_vote, outward_sign, np.where(facing < 0, -1.0, 1.0))


def _extreme_points(values: np.ndarray, labels: np.ndarray, parts: int, highest: bool):
    """(parts,) index of the point of each part with the largest (or smallest) value."""
    order = np.lexsort((values if highest else -values, labels))  # by part, then by value
    last_of_part = np.searchsorted(labels[order], np.arange(parts), side="right") - 1
    return order[last_of_part]
