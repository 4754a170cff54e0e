"""Classical normal estimators: PCA and unweighted n-jet fitting on k-nearest-neighbour patches.

These are the baselines of the PCPNet benchmark (PCA: Hoppe et al., "Surface reconstruction from
unorganized points", SIGGRAPH 1992; jets: Cazals and Pouget, "Estimating differential quantities
using polynomial fitting of osculating jets", CAGD 2005). Both work on the same patches as the
learned model (:func:`graphfit.ops.extract_patches`): the k nearest neighbours of each query, the
query itself included, centred on the query, scaled into the unit ball and rotated into their PCA
frame.

- PCA: the direction of least variance of the k neighbours (third column of the patch rotation).
- jet of order n: the least-squares height function z = f(x, y) of order n over the k neighbours
  in the PCA frame, all weights one; its normal at the query, mapped back to the cloud's frame
  (``n_world = rotation @ n_local``).

All functions accept the cloud as a numpy array or a torch tensor and return normals of the same
kind. float32 and float64 inputs keep their dtype; any other real dtype is computed and returned
in float64. Normals are unit length and unoriented (their sign carries no meaning).

Queries run in chunks of ``chunk_size`` centres over one kd-tree per cloud. Pass the tree from
:func:`build_tree` to reuse it across calls, or call :func:`classical_normals`, which extracts the
patches of every k once per chunk and shares them between all methods.

Example:
    >>> import numpy as np
    >>> points = np.random.default_rng(0).normal(size=(2000, 3))
    >>> points /= np.linalg.norm(points, axis=1, keepdims=True)
    >>> normals = jet_normals(points, np.arange(10), k=32, order=2)
    >>> normals.shape, normals.dtype
    ((10, 3), dtype('float64'))
"""

from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from graphfit.ops import KDTree, Patches, jet_coefficient_count, jet_fit
from graphfit.validation import check_sweep

__all__ = [
    "CLASSICAL_KS",
    "CLASSICAL_METHODS",
    "DEFAULT_CHUNK_SIZE",
    "build_tree",
    "classical_normals",
    "jet_normals",
    "min_neighbors",
    "pca_normals",
]

#: Neighbourhood sizes of the classical baselines (the PCPNet protocol sweeps k and keeps the best).
CLASSICAL_KS: tuple[int, ...] = (16, 32, 64, 128, 256)
#: The classical methods: PCA and unweighted jets of order 2 and 3.
CLASSICAL_METHODS: tuple[str, ...] = ("pca", "jet2", "jet3")
#: Query centres per patch extraction: bounds the patch buffer at chunk * k * 3 values (12 MiB in
#: float32 at k = 256) while keeping each C++ call large enough to amortise its overhead.
DEFAULT_CHUNK_SIZE = 4096

# The jet order of each method; None is PCA.
_METHOD_ORDERS: dict[str, int | None] = {"pca": None, "jet2": 2, "jet3": 3}
# A plane through k points is determined only when k >= 3.
_PCA_MIN_NEIGHBORS = 3
_POINT_DIM = 3
_FLOAT_DTYPES = (torch.float32, torch.float64)

ArrayT = TypeVar("ArrayT", np.ndarray, Tensor)


def min_neighbors(method: str) -> int:
    """The smallest k a method accepts: 3 for PCA, the (n+1)(n+2)/2 coefficients of an order-n
    jet (6 for jet2, 10 for jet3), so that no fit is under-determined.

    Raises:
        ValueError: unknown method.
    """
    return _order_and_min_k(method)[1]


def _order_and_min_k(method: str) -> tuple[int | None, int]:
    if method not in _METHOD_ORDERS:
        raise ValueError(f"unknown method {method!r}; expected one of {CLASSICAL_METHODS}")
    order = _METHOD_ORDERS[method]
    return order, _PCA_MIN_NEIGHBORS if order is None else jet_coefficient_count(order)


def _as_cloud(points: ArrayT) -> tuple[Tensor, Callable[[Tensor], ArrayT]]:
    """The cloud as a contiguous CPU float tensor, and the map of results back to its kind."""
    if isinstance(points, Tensor):
        device = points.device
        cloud = points.detach().to("cpu")

        def back(values: Tensor) -> Tensor:
            return values.to(device)

    else:
        cloud = torch.from_numpy(np.asarray(points))

        def back(values: Tensor) -> np.ndarray:
            return values.numpy()

    if cloud.dtype not in _FLOAT_DTYPES:
        if cloud.is_complex() or cloud.dtype == torch.bool:
            raise TypeError(f"expected real-valued points, got dtype {cloud.dtype}")
        cloud = cloud.to(torch.float64)
    if cloud.dim() != 2 or cloud.shape[1] != _POINT_DIM or cloud.shape[0] == 0:
        raise ValueError(f"expected points of shape (N, 3) with N >= 1, got {tuple(cloud.shape)}")
    return cloud.contiguous(), back


def _as_centers(indices: np.ndarray | Tensor | Sequence[int] | None, count: int) -> Tensor:
    if indices is None:
        return torch.arange(count)
    centers = torch.as_tensor(np.asarray(indices) if not isinstance(indices, Tensor) else indices)
    if centers.dim() != 1 or (centers.numel() and centers.is_floating_point()):
        raise ValueError(
            f"expected indices of shape (Q,) and integer dtype, got {centers.dtype} "
            f"{tuple(centers.shape)}"
        )
    return centers.detach().to("cpu", torch.int64).contiguous()


def build_tree(points: np.ndarray | Tensor) -> KDTree:
    """The kd-tree that the functions of this module query for ``points``.

    Build it once per cloud and pass it as ``tree=`` to every call on that cloud.

    Args:
        points: (N, 3) numpy array or tensor, as for :func:`pca_normals`.
    """
    return KDTree(_as_cloud(points)[0])


def _checked_tree(tree: KDTree | None, cloud: Tensor) -> KDTree:
    if tree is None:
        return KDTree(cloud)
    if not isinstance(tree, KDTree):
        raise TypeError(f"expected tree to be a graphfit.ops.KDTree, got {type(tree).__name__}")
    # O(N), negligible next to the queries, and it rules out patches from another cloud.
    built = tree.points
    if built.dtype != cloud.dtype or built.shape != cloud.shape:
        raise ValueError(
            f"tree was built over other points: expected a tree over the points, "
            f"{tuple(cloud.shape)} {cloud.dtype}, got one over {tuple(built.shape)} "
            f"{built.dtype}; build it with build_tree(points) for the same points"
        )
    if not torch.equal(built, cloud):
        row = int((built != cloud).any(1).nonzero()[0, 0])
        raise ValueError(
            f"tree was built over other points: expected a tree over the points, got one with "
            f"{built[row].tolist()} at row {row} where points has {cloud[row].tolist()}; build "
            "it with build_tree(points) for the same points"
        )
    return tree


def _normals_of(patches: Patches, order: int | None) -> Tensor:
    """(Q, 3) world-frame normals of one method on extracted patches."""
    if order is None:
        return patches.rotation[:, :, 2]
    weights = patches.patches.new_ones(patches.patches.shape[:2])  # (Q, k): unweighted fit
    local = jet_fit(patches.patches, weights, order).normal  # (Q, 3) in the patch frame
    return (patches.rotation @ local[:, :, None])[:, :, 0]


def _sweep(
    cloud: Tensor,
    centers: Tensor,
    ks: tuple[int, ...],
    methods: tuple[str, ...],
    tree: KDTree,
    chunk_size: int,
) -> dict[tuple[str, int], Tensor]:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"expected chunk_size to be an int >= 1, got {chunk_size!r}")
    orders = {method: _METHOD_ORDERS[method] for method in methods}
    out = {(m, k): cloud.new_empty((len(centers), _POINT_DIM)) for m in methods for k in ks}
    for start in range(0, len(centers), chunk_size):
        chunk = centers[start : start + chunk_size]
        for k in ks:
            patches = tree.extract_patches(chunk, k)
            for method, order in orders.items():
                out[method, k][start : start + len(chunk)] = _normals_of(patches, order)
    return out


def classical_normals(
    points: ArrayT,
    indices: np.ndarray | Tensor | Sequence[int] | None = None,
    ks: Sequence[int] = CLASSICAL_KS,
    methods: Sequence[str] = CLASSICAL_METHODS,
    *,
    tree: KDTree | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> dict[tuple[str, int], ArrayT]:
    """Normals of several classical methods at several k, sharing the patches between methods.

    Per chunk of centres, the patches of each k are extracted once and every method is fitted on
    them, so the cost is that of ``len(ks)`` patch extractions plus the fits.

    Args:
        points: (N, 3) numpy array or tensor (any device), finite.
        indices: (Q,) integer indices of the query points, each in [0, N); None (default) for
            every point.
        ks: neighbourhood sizes, distinct, each in [min_neighbors(method), N] for every method.
            Default :data:`CLASSICAL_KS`.
        methods: names from :data:`CLASSICAL_METHODS` ("pca", "jet2", "jet3"). Default all.
        tree: a kd-tree over ``points`` from :func:`build_tree`; None builds one.
        chunk_size: query centres per patch extraction. Default :data:`DEFAULT_CHUNK_SIZE`.

    Returns:
        ``{(method, k): (Q, 3) unit normals}``, methods in the given order, ks ascending, of the
        kind, dtype and device of ``points`` (see the module docstring for dtypes).

    Raises:
        TypeError: non-real points, a tree that is not a KDTree, ks or methods given as a scalar.
        ValueError: bad shapes, no or duplicate ks or methods, an unknown method, a k below the
            method's minimum, or a tree over other points. k > N and out-of-range indices raise
            the RuntimeError of graphfit::extract_patches.
    """
    ks, methods = check_sweep(ks, methods, min_neighbors)
    cloud, back = _as_cloud(points)
    centers = _as_centers(indices, len(cloud))
    results = _sweep(cloud, centers, ks, methods, _checked_tree(tree, cloud), chunk_size)
    return {key: back(value) for key, value in results.items()}


def pca_normals(
    points: ArrayT,
    indices: np.ndarray | Tensor | Sequence[int] | None,
    k: int,
    tree: KDTree | None = None,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> ArrayT:
    """PCA normals: the direction of least variance of the k nearest neighbours of each query.

    Args:
        points: (N, 3) numpy array or tensor (any device), finite.
        indices: (Q,) integer query indices in [0, N), or None for every point.
        k: neighbours per query, the query included, 3 <= k <= N.
        tree: a kd-tree over ``points`` from :func:`build_tree`; None builds one.
        chunk_size: query centres per patch extraction.

    Returns:
        (Q, 3) unit normals in the cloud's frame (the third column of the patch rotation of
        :func:`graphfit.ops.extract_patches`), of the kind, dtype and device of ``points``. If
        the k neighbours all coincide, the normal is (0, 0, 1).

    Raises:
        As :func:`classical_normals`.
    """
    return classical_normals(points, indices, (k,), ("pca",), tree=tree, chunk_size=chunk_size)[
        "pca", k
    ]


def jet_normals(
    points: ArrayT,
    indices: np.ndarray | Tensor | Sequence[int] | None,
    k: int,
    order: int,
    tree: KDTree | None = None,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> ArrayT:
    """Jet normals: an unweighted least-squares n-jet on the PCA-frame patch of each query.

    Args:
        points: (N, 3) numpy array or tensor (any device), finite.
        indices: (Q,) integer query indices in [0, N), or None for every point.
        k: neighbours per query, the query included, (n+1)(n+2)/2 <= k <= N.
        order: jet order n, 2 or 3 (the benchmark's jet2 and jet3).
        tree: a kd-tree over ``points`` from :func:`build_tree`; None builds one.
        chunk_size: query centres per patch extraction.

    Returns:
        (Q, 3) unit normals of the jets at their queries, ``rotation @ n_local`` in the cloud's
        frame, of the kind, dtype and device of ``points``. Degenerate patches get the lower
        order fit of :func:`graphfit.ops.jet_fit` (at worst the PCA normal).

    Raises:
        ValueError: an order other than 2 or 3; otherwise as :func:`classical_normals`.
    """
    method = f"jet{order}"
    if isinstance(order, bool) or not isinstance(order, int) or method not in _METHOD_ORDERS:
        orders = [o for o in _METHOD_ORDERS.values() if o is not None]
        raise ValueError(f"expected order in {orders}, got order={order!r}")
    return classical_normals(points, indices, (k,), (method,), tree=tree, chunk_size=chunk_size)[
        method, k
    ]
