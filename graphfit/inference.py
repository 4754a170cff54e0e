"""Normal estimation for whole point clouds with a trained GraphFit model."""

import contextlib
import copy
import functools
import operator
import sys
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from graphfit.inputs import as_indices, as_points, like_input, normalise_cloud
from graphfit.network_passes import (
    ALL_SUPPORT_PASSES,
    DEFAULT_FRAME_FLIPS,
    check_frame_flips,
    check_support_passes,
    cover_queries,
    jet_estimates,
    passes_per_centre,
)
from graphfit.nn import GraphFit, PatchSampling
from graphfit.nn.precision import PRECISIONS, resolve_precision
from graphfit.ops import KDTree
from graphfit.orient import (
    DEFAULT_ORIENTATION_NEIGHBORS,
    check_orientation,
    flip_curvatures,
    orient_normals,
)
from graphfit.support import auto_patch_sampling
from graphfit.validation import as_bool, as_int, check_at_least

__all__ = [
    "ALL_SUPPORT_PASSES",
    "DEFAULT_BATCH_SIZE",
    "PRECISIONS",
    "PRETRAINED_CHECKPOINT",
    "PATCH_NEIGHBOR_CHOICES",
    "estimate_normals",
    "load_pretrained",
    "patch_sampling",
    "required_points",
]

# Patches per network pass. The small preset's network ran at the same rate, within 8%, from 64
# to 1024 patches per pass (benchmarks/bench_inference.py); 256 keeps the largest activation
# (B x P x 256 floats, the head's first layer; the 512-wide pooled layers run in chunks) at 32 MB.
DEFAULT_BATCH_SIZE = 256
# The checkpoint shipped inside the package (see graphfit/pretrained/README.md).
PRETRAINED_CHECKPOINT = "graphfit_small.pt"
# The named choices of estimate_normals's patch_neighbors: patches chosen from the cloud's noise
# level, or the model's own (an int is the third way).
PATCH_NEIGHBOR_CHOICES = ("auto", "model")
# A cloud with fewer points than the model's patch gets patches of 1 / this of its points (no
# fewer than the model runs on): a whole small cloud is rarely one smooth patch (the README has
# the measurements).
_SMALL_CLOUD_DIVISOR = 2
# The name that starts estimate_normals' error messages.
_OWNER = "graphfit.estimate_normals"

# What estimate_normals reads as points (see graphfit.inputs) and as indices.
ArrayLike = np.ndarray | Tensor | object


def pretrained_path() -> Path:
    """Path of the checkpoint shipped in the package."""
    return Path(str(resources.files("graphfit") / "pretrained" / PRETRAINED_CHECKPOINT))


@functools.cache
def _cached_pretrained() -> GraphFit:
    path = pretrained_path()
    if not path.is_file():
        raise FileNotFoundError(
            f"graphfit.load_pretrained: the shipped checkpoint {path} is "
            "missing from this installation"
        )
    return GraphFit.from_checkpoint(path)


def load_pretrained() -> GraphFit:
    """The pretrained GraphFit model shipped with the package, in eval mode, on the CPU.

    Reads ``graphfit/pretrained/graphfit_small.pt`` from the installed package: no network access.
    The same model object is returned on every call (do not train it in place:
    ``estimate_normals(model=None)`` keeps its inference copy, made on first use).
    """
    return _cached_pretrained()


@contextlib.contextmanager
def _threads(num_threads: int | None) -> Iterator[None]:
    """Runs the block with ``num_threads`` torch threads (unchanged if None), then restores."""
    if num_threads is None:
        yield
        return
    num_threads = as_int(num_threads, "num_threads", _OWNER)
    check_at_least(_OWNER, "num_threads", num_threads, 1)
    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _show_progress(progress: bool | None) -> bool:
    """``progress`` as given, or (None) whether stderr is a terminal: no bar inside programs."""
    if progress is None:
        return sys.stderr is not None and sys.stderr.isatty()
    return as_bool(progress, "progress", _OWNER)


def _batches(count: int, batch_size: int, progress: bool) -> Iterator[slice]:
    starts = range(0, count, batch_size)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="normals", unit="batch", total=len(starts))
    for start in starts:
        yield slice(start, min(start + batch_size, count))


def estimate_normals(
    points: ArrayLike,
    indices: ArrayLike | None = None,
    model: GraphFit | None = None,
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int | None = None,
    orient: str | None = None,
    viewpoint: ArrayLike | None = None,
    direction: ArrayLike | None = None,
    progress: bool | None = None,
    return_curvatures: bool = False,
    precision: str = "auto",
    points_per_pass: int = 1,
    patch_neighbors: int | str = "auto",
    support_passes: int | str = ALL_SUPPORT_PASSES,
    frame_flips: int = DEFAULT_FRAME_FLIPS,
) -> ArrayLike | tuple[ArrayLike, ArrayLike]:
    """Estimates unit normals of a point cloud with a GraphFit model.

    Args:
        points: (N, 3) coordinates in any units and at any position, finite: a numpy array or
            torch tensor (float or integer), any array-like (a list of triples), or a point
            container read by duck typing (no import of its package): an Open3D ``PointCloud``
            (``.points``), a trimesh mesh or ``PointCloud`` (``.vertices``), a laspy
            ``LasData`` (``.xyz``, the scaled coordinates), a DataFrame with x, y, z (or X, Y,
            Z) columns. The cloud is centred and scaled by powers of two into [-1, 1) in
            float64 (exactly, see :func:`graphfit.inputs.normalise_cloud`) before the float32
            kd-tree is built, so any finite float64 cloud gives the normals of its shape,
            from 1e-300 to 1e300 units.
        indices: the points whose normals are wanted, the whole cloud still their
            neighbourhood: (M,) integers in [0, N) (repeats give repeated rows) or a boolean
            mask of length N. Default: every point.
        model: a GraphFit model; default :func:`load_pretrained`. The call runs the model's
            inference copy (:meth:`GraphFit.for_inference`, made for the call), or the model
            itself if it is one already: make it once (``model.for_inference()``) for many
            calls. A model in another float dtype (``model.double()``) runs as a float32 copy
            (the patches are float32).
        batch_size: patches per network pass, an int >= 1.
        num_threads: torch threads for the call (an int >= 1, restored afterwards); default:
            unchanged.
        orient: None (the method's normals are unoriented: arbitrary signs), "mst" (consistent
            signs by propagation over a neighbour graph: closed shapes outward, open surfaces
            towards ``direction``, up by default), "viewpoint" (facing ``viewpoint``) or
            "direction" (a non-negative component along ``direction``); see
            :mod:`graphfit.orient`. "mst" orients over the estimated points only, so use it
            with ``indices=None`` or indices that sample the surface densely.
        viewpoint: for ``orient="viewpoint"``: (3,) position in the units of ``points``, or
            (M, 3), one per requested point (sensor positions of a trajectory).
        direction: for ``orient="direction"`` or "mst": (3,) direction; default +z (up).
        progress: show a progress bar; default None: only when stderr is a terminal.
        return_curvatures: also return the principal curvatures of each point's fitted jet
            (:func:`graphfit.ops.jet_curvatures`), in 1 / the units of ``points``.
        precision: "auto" (default), "float32" or "bfloat16": the arithmetic of the network's
            matrix products. "auto" is bfloat16 where the CPU multiplies it natively (AMX or
            AVX-512 BF16), float32 elsewhere (:func:`graphfit.nn.precision.native_bfloat16`).
            bfloat16 runs the network under CPU autocast, the fused edge kernel included; the
            feature kNN, the jet fit and the normals stay in float32/float64. On CPUs without
            native bfloat16 it is several times slower than float32. Accuracy: see
            benchmarks/bench_inference.py (the README has its numbers).
        points_per_pass: how many of the requested points one network pass serves. 1 (the
            method as published): every point is the centre of its own patch. m > 1: centres
            are chosen greedily (in a fixed random order) so that each requested point is
            among the m nearest neighbours of one centre, and takes the normal (and
            curvatures) of that centre's fitted jets at its own position (averaged over the
            centre's ``support_passes`` and ``frame_flips``, signs aligned): up to m times fewer
            passes, for some accuracy (measured in benchmarks/bench_inference.py).
            1 <= m <= the model's K (``model.patch_sampling``; the call's K for a model without
            one and an explicit PatchSampling); m is capped at the K of the
            call's patches (see ``patch_neighbors``), so that every point a pass serves is
            among its centre's K nearest neighbours.
        patch_neighbors: how many nearest neighbours K each patch's points are drawn from
            (the network's parameters depend neither on it nor on the number of points P; the
            model's own P and K are ``model.patch_sampling``, those it was trained with, which
            its checkpoint holds). "auto" (default): the patches chosen for the cloud
            from its noise level by :func:`graphfit.support.auto_patch_sampling`: 3P/4 points
            from 3P/4 neighbours on clean clouds (P from P with ``return_curvatures``), P from P
            under mild noise, P from 3P under stronger noise (calibrated on training meshes,
            measured on held-out ones in graphfit/pretrained/README.md), never more than the
            cloud's N points: a cloud smaller than the model's P gets patches of half its
            points (no fewer than the model runs on). "model": the model's own P and K. An int
            K (or numpy integer): the model's P from K neighbours, or all K if K < P. A
            :class:`graphfit.nn.PatchSampling`
            (what :func:`patch_sampling` returns): those P points from K neighbours, k1 <= P <=
            K (to give every part of a cloud the choice made once for the whole). The network
            runs on any patch of at least ``model.config.fewest_patch_points`` points (20 for
            the shipped model: its k1 graph and the jet's 10 coefficients);
            :func:`patch_sampling` tells the choice. Every choice but a PatchSampling needs the
            model's own sampling.
        support_passes: how many network passes each patch centre gets when its P points are
            drawn from K >= 2P neighbours: "all" (default) K // P passes, over the interleaved
            subsamplings of the same K neighbours (:func:`graphfit.data.interleaved_patches`,
            disjoint but for the centre: for K a multiple of P every neighbour but the farthest
            K // P - 1 is weighted once), whose normals (and curvatures) are averaged, signs
            aligned (an explicit ``patch_neighbors`` of K >= 2P gets them too); an
            int n >= 1: min(n, K // P) passes; 1 is the method as published. The default
            patches have K >= 2P only on noisy clouds (P from 3P: three passes), where the
            average is measured more accurate (graphfit/pretrained/README.md); K < 2P always
            has one pass.
        frame_flips: in how many proper sign flips of its PCA frame each patch runs: 1
            (default) the frame itself; 2 also with its normal axis turned over; 4 in all four
            frames with determinant +1 (:data:`graphfit.network_passes.FRAME_FLIPS`), in which
            turning the cloud presents the same patch. The normals are turned back and averaged
            with the support passes'. The network is not invariant to these flips, so their
            average is more accurate, at that many times the network's work (measured in
            graphfit/pretrained/README.md); with 4 the normals no longer depend on the frame's
            sign convention.

    Returns:
        (N, 3) or (M, 3) unit normals. The type follows ``points``: a float32 or float64 numpy
        array or torch tensor gets its own type, dtype and device back, a torch tensor of
        another dtype a float64 tensor, every other input (lists, float16 or integer arrays,
        point containers) a float64 numpy array. An empty cloud or empty indices give an empty
        result. With ``return_curvatures``, the tuple ``(normals, curvatures)``: curvatures
        (N, 2) or (M, 2), k1 >= k2, signed relative to the returned normal (positive where the
        surface bends towards it: a sphere with outward normals has -1/r), of the same type;
        zero where the jet fell back to order 1.

    Raises:
        TypeError, ValueError: naming the argument and the value, for points that are not
            (N, 3) real coordinates, non-finite coordinates, fewer points than the patches need
            (``model.config.fewest_patch_points``, or K for an int or "model"
            ``patch_neighbors``), a model without ``patch_sampling`` where one is needed, bad
            indices (out of range, beyond int64, a mask of another length), ints given as
            floats, strings or bools (``batch_size``, ``num_threads``, ``points_per_pass``,
            ``support_passes`` other than "all", ``frame_flips``), ``frame_flips`` other than
            1, 2 or 4,
            non-bool flags (``return_curvatures``, ``progress``), a model that is not a
            GraphFit, and the orientation errors of :func:`graphfit.orient.check_orientation`
            (a viewpoint with NaN included).

    Degenerate clouds are not errors, and never give NaN: duplicate points are neighbours like
    any other; a planar cloud gets the plane's normal; where a neighbourhood is a line (or a
    single point repeated) no normal is defined, and the result is a finite unit vector that
    carries no meaning.

    Example:
        >>> normals = estimate_normals(np.random.rand(5000, 3))
        >>> normals = estimate_normals(np.asarray(pcd.points))  # or simply pcd (Open3D)
    """
    cloud = as_points(points, _OWNER)
    queries = as_indices(indices, cloud.shape[0], _OWNER)
    batch_size = as_int(batch_size, "batch_size", _OWNER)
    points_per_pass = as_int(points_per_pass, "points_per_pass", _OWNER)
    return_curvatures = as_bool(return_curvatures, "return_curvatures", _OWNER)
    support_passes = check_support_passes(support_passes, _OWNER)
    frame_flips = check_frame_flips(frame_flips, _OWNER)
    progress = _show_progress(progress)
    viewpoint, direction = check_orientation(
        orient, viewpoint, direction, queries.shape[0], name="orient", owner=_OWNER
    )
    precision = resolve_precision(_OWNER, precision)
    check_at_least(_OWNER, "batch_size", batch_size, 1)
    given = model
    model = _checked_model(model, _OWNER)
    fixed = _fixed_sampling(patch_neighbors, model, _OWNER)
    # The model's K bounds points_per_pass; a model without a sampling, the call's K.
    most = (model.patch_sampling or fixed).patch_neighbors
    if not 1 <= points_per_pass <= most:
        raise ValueError(
            "graphfit.estimate_normals: expected points_per_pass in "
            f"[1, {most}] (the model's patch), got {points_per_pass}"
        )
    # Repeated indices are estimated once, in the order of their first occurrence (the order
    # that points_per_pass > 1 depends on), then copied to every row that asks for them.
    unique, rows = _first_occurrences(queries, indices is None)
    normals = torch.empty(unique.shape[0], 3, dtype=torch.float64)
    curvatures = torch.zeros(unique.shape[0] if return_curvatures else 0, 2, dtype=torch.float64)
    with _threads(num_threads):
        if unique.numel():
            normalised, tree, sampling, exponent = _prepare_patches(
                cloud, model, patch_neighbors, fixed, return_curvatures, _OWNER
            )
            per_pass = min(points_per_pass, sampling.patch_neighbors)
            served = cover_queries(tree, cloud.shape[0], unique, per_pass)
            passes = passes_per_centre(sampling, support_passes)
            network = _inference_network(given)
            with torch.inference_mode():
                for batch in _batches(served.shape[0], batch_size, progress):
                    batch_normals, batch_curvatures = jet_estimates(
                        network, sampling, passes, tree, normalised, unique, served[batch],
                        precision, return_curvatures, frame_flips,
                    )  # fmt: skip
                    valid = served[batch] >= 0
                    normals[served[batch][valid]] = batch_normals[valid]
                    if return_curvatures:
                        curvatures[served[batch][valid]] = batch_curvatures[valid]
            # normalised lengths are world lengths times 2**-exponent, curvatures the inverse
            curvatures = torch.from_numpy(np.ldexp(curvatures.numpy(), -exponent))
    if orient == "mst" and unique.numel():
        normals = _oriented(normals, curvatures, cloud[unique], "mst", None, direction)
    normals = normals[rows]
    if return_curvatures:
        curvatures = curvatures[rows]
    if orient in ("viewpoint", "direction") and rows.numel():
        normals = _oriented(normals, curvatures, cloud[queries], orient, viewpoint, direction)
    if not return_curvatures:
        return like_input(normals, points)
    return like_input(normals, points), like_input(curvatures, points)


def _checked_model(model: GraphFit | None, owner: str) -> GraphFit:
    """``model``, or the shipped one for None; a TypeError for anything but a GraphFit."""
    if model is None:
        return load_pretrained()
    if not isinstance(model, GraphFit):
        raise TypeError(
            f"{owner}: expected model as a graphfit.nn.GraphFit, got {type(model).__name__}"
        )
    return model


def _first_occurrences(queries: Tensor, distinct: bool) -> tuple[Tensor, Tensor]:
    """The distinct values of ``queries`` in the order they first occur, and for each query
    the position of its value among them (``unique[rows] == queries``). ``distinct``: the
    queries are known to be distinct (no work)."""
    if distinct:
        return queries, torch.arange(queries.shape[0])
    values, first, inverse = np.unique(queries.numpy(), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return torch.from_numpy(values[order]), torch.from_numpy(rank[inverse])


def _oriented(
    normals: Tensor,
    curvatures: Tensor,
    points: Tensor,
    method: str,
    viewpoint: np.ndarray | None,
    direction: np.ndarray,
) -> Tensor:
    """``normals`` oriented by ``method`` (see :func:`graphfit.orient.orient_normals`);
    ``curvatures`` (empty if not asked for) follow in place: a flipped normal flips the
    curvatures' signs, and their order."""
    oriented = torch.from_numpy(
        orient_normals(
            points.numpy(),
            normals.numpy(),
            method,
            viewpoint=viewpoint,
            direction=None if method == "viewpoint" else direction,
            neighbors=min(DEFAULT_ORIENTATION_NEIGHBORS, max(len(points), 2)),
        )
    )
    if curvatures.numel():
        flipped = (oriented * normals).sum(-1) < 0
        curvatures[:] = torch.from_numpy(flip_curvatures(curvatures.numpy(), flipped.numpy()))
    return oriented


def _model_sampling(model: GraphFit, owner: str) -> PatchSampling:
    """The patch sampling ``model`` was trained with (``model.patch_sampling``, from its
    checkpoint), or a ValueError naming the missing value."""
    if model.patch_sampling is None:
        raise ValueError(
            f"{owner}: expected a model with the patch sampling it was trained with "
            "(model.patch_sampling = PatchSampling(P, K), read from a checkpoint by "
            "GraphFit.from_checkpoint), got model.patch_sampling=None; set it, or pass "
            "patch_neighbors=PatchSampling(P, K)"
        )
    return model.patch_sampling


def _fixed_sampling(
    patch_neighbors: int | str, model: GraphFit, owner: str
) -> PatchSampling | None:
    """The patches that ``patch_neighbors`` fixes for ``model``, or None for "auto" (chosen
    per cloud); ``owner`` starts the error messages."""
    config = model.config
    if isinstance(patch_neighbors, PatchSampling):
        points_per_patch, neighbors = (operator.index(value) for value in patch_neighbors)
        if not config.k1 <= points_per_patch <= neighbors:
            raise ValueError(
                f"{owner}: expected patch_neighbors as PatchSampling(P, K) with the model's k1 = "
                f"{config.k1} <= P <= K, got {patch_neighbors!r}"
            )
        return PatchSampling(points_per_patch, neighbors)
    if isinstance(patch_neighbors, str):
        if patch_neighbors not in PATCH_NEIGHBOR_CHOICES:
            raise ValueError(
                f"{owner}: expected patch_neighbors in {PATCH_NEIGHBOR_CHOICES} or an int, "
                f"got {patch_neighbors!r}"
            )
        if patch_neighbors == "auto":
            _model_sampling(model, owner)  # "auto" sizes the patches from the model's P
            return None
        return _model_sampling(model, owner)
    neighbors = None
    if not isinstance(patch_neighbors, bool | np.bool_):
        with contextlib.suppress(TypeError):  # ints and numpy integers, not floats
            neighbors = operator.index(patch_neighbors)
    if neighbors is None:
        raise TypeError(
            f"{owner}: expected patch_neighbors in {PATCH_NEIGHBOR_CHOICES} or an int, "
            f"got {patch_neighbors!r}"
        )
    fewest = config.fewest_patch_points
    if neighbors < fewest:
        raise ValueError(
            f"{owner}: expected patch_neighbors >= {fewest} (the fewest points the model runs "
            f"on: its k1 and its jet's coefficients), got {patch_neighbors!r}"
        )
    return PatchSampling(min(_model_sampling(model, owner).points_per_patch, neighbors), neighbors)


def required_points(
    model: GraphFit, patch_neighbors: int | str = "auto", *, owner: str = _OWNER
) -> int:
    """The fewest points a cloud needs for :func:`estimate_normals` with ``model``.

    Args:
        model: the model.
        patch_neighbors: as in :func:`estimate_normals`.
        owner: the name that starts the error messages.

    Returns:
        ``model.config.fewest_patch_points`` for "auto" (which never asks for more points than
        the cloud has), the K of the patches otherwise.

    Raises:
        TypeError, ValueError: for a bad ``patch_neighbors``, as :func:`estimate_normals` does.
    """
    return _needed_points(_fixed_sampling(patch_neighbors, model, owner), model)


def _needed_points(fixed: PatchSampling | None, model: GraphFit) -> int:
    """The fewest points for the patches ``fixed`` (None: "auto")."""
    return model.config.fewest_patch_points if fixed is None else fixed.patch_neighbors


def patch_sampling(
    points: ArrayLike,
    *,
    model: GraphFit | None = None,
    patch_neighbors: int | str = "auto",
    return_curvatures: bool = False,
) -> PatchSampling:
    """The patches that :func:`estimate_normals` makes for ``points`` with these ``model``,
    ``patch_neighbors`` and ``return_curvatures`` arguments.

    Args:
        points, model, patch_neighbors, return_curvatures: as in :func:`estimate_normals`.

    Returns:
        :class:`graphfit.nn.PatchSampling`: points per patch and the nearest neighbours they
        are drawn from (for a cloud smaller than the model's P, half its points).

    Raises:
        TypeError, ValueError: those of :func:`estimate_normals` for the same arguments.
    """
    owner = "graphfit.patch_sampling"
    cloud = as_points(points, owner)
    return_curvatures = as_bool(return_curvatures, "return_curvatures", owner)
    model = _checked_model(model, owner)
    fixed = _fixed_sampling(patch_neighbors, model, owner)
    return _prepare_patches(cloud, model, patch_neighbors, fixed, return_curvatures, owner)[2]


def _prepare_patches(
    cloud: Tensor,
    model: GraphFit,
    patch_neighbors: int | str,
    fixed: PatchSampling | None,
    return_curvatures: bool,
    owner: str,
) -> tuple[Tensor, KDTree, PatchSampling, int]:
    """What every call with patches needs: the float64 cloud normalised into [-1, 1)
    (:func:`graphfit.inputs.normalise_cloud`), the float32 kd-tree of that, the call's patches
    (``fixed``, from :func:`_fixed_sampling` of ``patch_neighbors``, or chosen from the noise
    level if None, within the cloud's points) and the power of two by which normalised lengths
    are smaller than world ones. Raises unless the cloud holds a whole patch
    (:func:`required_points`)."""
    needed = _needed_points(fixed, model)
    count = cloud.shape[0]
    if count < needed:
        if not isinstance(patch_neighbors, str):
            source = f"patch_neighbors = {patch_neighbors}"
        elif patch_neighbors == "model":
            source = "the patch size of the model"
        else:
            source = "the fewest points the model runs on"
        raise ValueError(f"{owner}: expected at least {needed} points ({source}), got {count}")
    normalised, normalisation = normalise_cloud(cloud.numpy())
    normalised = torch.from_numpy(normalised)
    tree = KDTree(normalised.float())
    if fixed is None:
        config, trained = model.config, _model_sampling(model, owner).points_per_patch
        chosen = auto_patch_sampling(tree, config, trained, small_patches=not return_curvatures)
        fixed = PatchSampling(*(min(size, count) for size in chosen))
        if count < trained:  # a small cloud: patches of half of it
            half = max(config.fewest_patch_points, count // _SMALL_CLOUD_DIVISOR)
            size = min(half, fixed.points_per_patch)
            fixed = PatchSampling(size, size)
    return normalised, tree, fixed, normalisation.exponent


def _inference_network(model: GraphFit | None) -> GraphFit:
    """The inference copy of ``model`` (:meth:`GraphFit.for_inference`), in float32: made for
    the call (about 30 ms for the shipped model, as much as some tens of normals), or ``model``
    itself if it is one already; for None, the shipped model's, made once per process."""
    if model is None:
        return _pretrained_network()
    if not model.inference_only:
        return _float32(model.for_inference())
    return _float32(model) if _is_float32(model) else _float32(copy.deepcopy(model))


@functools.cache
def _pretrained_network() -> GraphFit:
    return _float32(load_pretrained().for_inference())


def _is_float32(network: GraphFit) -> bool:
    return all(p.dtype == torch.float32 for p in (*network.parameters(), *network.buffers()))


def _float32(network: GraphFit) -> GraphFit:
    """``network`` (a copy of the caller's model) with float32 parameters: the patches are
    float32, so a model converted with ``.double()`` or ``.half()`` runs in float32."""
    return network if _is_float32(network) else network.float()
