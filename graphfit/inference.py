"""Normal estimation for whole point clouds with a trained GraphFit model."""

import contextlib
import functools
import operator
import weakref
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from graphfit.data.patches import make_patches, to_patch_frame, to_world_frame
from graphfit.nn import GraphFit, GraphFitConfig
from graphfit.nn.layers import fold_batch_norm
from graphfit.ops import KDTree, jet_curvatures, jet_normals_at
from graphfit.orient import ORIENTATIONS, orient_normals
from graphfit.support import PatchSampling, auto_patch_sampling

__all__ = [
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
# Seed of the fixed random order in which those centres are chosen (results are reproducible).
_COVER_SEED = 0
# Arithmetic of the network's matrix products (see estimate_normals).
PRECISIONS = ("float32", "bfloat16")
# The checkpoint shipped inside the package (see graphfit/pretrained/README.md).
PRETRAINED_CHECKPOINT = "graphfit_small.pt"
# The named choices of estimate_normals's patch_neighbors: patches chosen from the cloud's noise
# level, or the model's own (an int is the third way).
PATCH_NEIGHBOR_CHOICES = ("auto", "model")
# The name that starts estimate_normals' error messages.
_OWNER = "graphfit.estimate_normals"

ArrayLike = np.ndarray | Tensor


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
    The same model object is returned on every call (do not train it in place).
    """
    return _cached_pretrained()


def _as_points(points: ArrayLike) -> Tensor:
    """Validates the cloud and returns it as a float64 CPU tensor."""
    if isinstance(points, np.ndarray):
        if points.dtype not in (np.float32, np.float64):
            raise TypeError(
                "graphfit.estimate_normals: expected points of a float dtype "
                f"(float32 or float64), got {points.dtype}"
            )
        tensor = torch.from_numpy(np.ascontiguousarray(points))
    elif isinstance(points, Tensor):
        if points.dtype not in (torch.float32, torch.float64):
            raise TypeError(
                "graphfit.estimate_normals: expected points of a float dtype "
                f"(float32 or float64), got {points.dtype}"
            )
        tensor = points.detach().cpu()
    else:
        raise TypeError(
            "graphfit.estimate_normals: expected points as a numpy array or a torch "
            f"tensor, got {type(points).__name__}"
        )
    if tensor.dim() != 2 or tensor.shape[1] != 3:
        raise ValueError(
            f"graphfit.estimate_normals: expected points of shape (N, 3), got {tuple(tensor.shape)}"
        )
    tensor = tensor.double()
    finite = torch.isfinite(tensor).all(1)
    if not bool(finite.all()):
        first = int((~finite).nonzero()[0, 0])
        raise ValueError(
            "graphfit.estimate_normals: expected finite points, got "
            f"{tensor[first].tolist()} at row {first}"
        )
    return tensor


def _as_indices(indices: ArrayLike | None, count: int) -> Tensor:
    if indices is None:
        return torch.arange(count)
    tensor = torch.as_tensor(np.asarray(indices) if not isinstance(indices, Tensor) else indices)
    if tensor.dim() != 1 or tensor.is_floating_point() or tensor.dtype == torch.bool:
        raise ValueError(
            "graphfit.estimate_normals: expected indices as a 1-D integer array, got "
            f"shape {tuple(tensor.shape)} and dtype {tensor.dtype}"
        )
    tensor = tensor.long().cpu()
    if tensor.numel() and (int(tensor.min()) < 0 or int(tensor.max()) >= count):
        bad = int(tensor.min()) if int(tensor.min()) < 0 else int(tensor.max())
        raise ValueError(f"graphfit.estimate_normals: expected indices in [0, {count}), got {bad}")
    return tensor


@contextlib.contextmanager
def _threads(num_threads: int | None) -> Iterator[None]:
    """Runs the block with ``num_threads`` torch threads (unchanged if None), then restores."""
    if num_threads is None:
        yield
        return
    if num_threads < 1:
        raise ValueError(f"graphfit.estimate_normals: expected num_threads >= 1, got {num_threads}")
    previous = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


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
    progress: bool = True,
    return_curvatures: bool = False,
    precision: str = "float32",
    points_per_pass: int = 1,
    patch_neighbors: int | str = "auto",
) -> ArrayLike | tuple[ArrayLike, ArrayLike]:
    """Estimates unit normals of a point cloud with a GraphFit model.

    Args:
        points: (N, 3) numpy array or torch tensor, float32 or float64, in any units and at any
            position (the cloud is re-centred in float64 before the float32 kd-tree is built,
            and every patch is normalised to the unit ball).
        indices: optional (M,) integer indices of the points whose normals are wanted; the whole
            cloud is still their neighbourhood. Default: every point.
        model: a GraphFit model; default :func:`load_pretrained`.
        batch_size: patches per network pass.
        num_threads: torch threads for the call (restored afterwards); default: unchanged.
        orient: None (the method's normals are unoriented: arbitrary signs), "mst" (consistent
            signs by propagation over a neighbour graph, outward on closed shapes) or
            "viewpoint" (facing ``viewpoint``); see :func:`graphfit.orient.orient_normals`.
            "mst" orients over the estimated points only, so use it with ``indices=None`` or
            indices that sample the surface densely.
        viewpoint: (3,) position for ``orient="viewpoint"``, in the units of ``points``.
        progress: show a progress bar.
        return_curvatures: also return the principal curvatures of each point's fitted jet
            (:func:`graphfit.ops.jet_curvatures`), in 1 / the units of ``points``.
        precision: "float32" (default) or "bfloat16": the network's matrix products under CPU
            autocast in bfloat16 (the kNN, the fused edge kernel and the jet stay in float32).
            It pays only on CPUs with native bfloat16 (AVX-512 BF16, AMX); on AVX2 it is several
            times slower. Measured cost: normals within 0.02-0.03 degrees of float32 on average
            (0.13 at worst) on a scan-like cloud (benchmarks/bench_inference.py).
        points_per_pass: how many of the requested points one network pass serves. 1 (the
            method as published): every point is the centre of its own patch. m > 1: centres
            are chosen greedily (in a fixed random order) so that each requested point is
            among the m nearest neighbours of one centre, and takes the normal (and
            curvatures) of that centre's fitted jet at its own position: up to m times fewer
            passes, for some accuracy (measured in benchmarks/bench_inference.py).
            1 <= m <= the model's K (``neighbors_per_patch``); m is capped at the K of the
            call's patches (see ``patch_neighbors``), so that every point a pass serves is
            among its centre's K nearest neighbours.
        patch_neighbors: how many nearest neighbours K each patch's points are drawn from
            (``GraphFitConfig.patch_neighbors``; the network's parameters depend neither on it
            nor on the number of points P). "auto" (default): the patches chosen for the cloud
            from its noise level by :func:`graphfit.support.auto_patch_sampling`: P/2 points
            from P/2 neighbours on clean clouds (P from P with ``return_curvatures``), P from P
            under mild noise, P from 3P under stronger noise (calibrated on training meshes,
            measured on held-out ones in graphfit/pretrained/README.md); :func:`patch_sampling`
            tells the choice. "model": the model's own P and K. An int (or numpy integer):
            the model's P from that K, P <= K <= N. A :class:`graphfit.support.PatchSampling`
            (what :func:`patch_sampling` returns): those P points from K neighbours, k1 <= P <=
            K (to give every part of a cloud the choice made once for the whole).

    Returns:
        (N, 3) or (M, 3) unit normals of the same type (numpy or torch) and dtype as
        ``points``. An empty cloud gives an empty result. With ``return_curvatures``, the tuple
        ``(normals, curvatures)``: curvatures (N, 2) or (M, 2), k1 >= k2, signed relative to
        the returned normal (positive where the surface bends towards it: a sphere with
        outward normals has -1/r), of the same type and dtype; zero where the jet fell back to
        order 1.

    Raises:
        TypeError, ValueError: naming the argument and the value, for points that are not a
            float (N, 3) array, non-finite coordinates, fewer points than the patch (P points,
            or K for an int or "model" ``patch_neighbors``), bad indices, a bad batch size or
            a bad ``patch_neighbors``.

    Degenerate clouds are not errors, and never give NaN: duplicate points are neighbours like
    any other; a planar cloud gets the plane's normal; where a neighbourhood is a line (or a
    single point repeated) no normal is defined, and the result is a finite unit vector that
    carries no meaning.

    Example:
        >>> normals = estimate_normals(np.random.rand(5000, 3), progress=False)
    """
    cloud = _as_points(points)
    if orient == "viewpoint" and (viewpoint is None or np.shape(viewpoint) != (3,)):
        raise ValueError(
            "graphfit.estimate_normals: orient='viewpoint' needs viewpoint=(x, y, z), got "
            f"{viewpoint!r}"
        )
    if orient != "viewpoint" and viewpoint is not None:
        raise ValueError(
            "graphfit.estimate_normals: viewpoint is only used with orient='viewpoint', got "
            f"orient={orient!r}"
        )
    if orient is not None and orient not in ORIENTATIONS:
        raise ValueError(
            f"graphfit.estimate_normals: expected orient None or one of "
            f"{ORIENTATIONS}, got {orient!r}"
        )
    if precision not in PRECISIONS:
        raise ValueError(
            f"graphfit.estimate_normals: expected precision in {PRECISIONS}, got {precision!r}"
        )
    if batch_size < 1:
        raise ValueError(f"graphfit.estimate_normals: expected batch_size >= 1, got {batch_size}")
    model = load_pretrained() if model is None else model
    config = model.config
    if not 1 <= points_per_pass <= config.neighbors_per_patch:
        raise ValueError(
            "graphfit.estimate_normals: expected points_per_pass in "
            f"[1, {config.neighbors_per_patch}] (the model's patch), got {points_per_pass}"
        )
    fixed = _fixed_sampling(patch_neighbors, config, _OWNER)
    queries = _as_indices(indices, cloud.shape[0])
    result = torch.empty(queries.shape[0], 3, dtype=torch.float64)
    curvatures = torch.zeros(queries.shape[0] if return_curvatures else 0, 2, dtype=torch.float64)
    with _threads(num_threads):
        if queries.numel():
            centred, tree, sampling = _prepare_patches(
                cloud, config, patch_neighbors, fixed, return_curvatures, _OWNER
            )
            per_pass = min(points_per_pass, sampling.patch_neighbors)
            served = _cover(tree, cloud.shape[0], queries, per_pass)
            network = _inference_network(model).resampled(*sampling)
            with torch.inference_mode():
                for batch in _batches(served.shape[0], batch_size, progress):
                    normals, batch_curvatures = _jet_estimates(
                        network, tree, centred, queries, served[batch], precision,
                        return_curvatures,
                    )  # fmt: skip
                    valid = served[batch] >= 0
                    result[served[batch][valid]] = normals[valid]
                    if return_curvatures:
                        curvatures[served[batch][valid]] = batch_curvatures[valid]
    if orient is not None and queries.numel():
        oriented = torch.from_numpy(
            orient_normals(
                cloud[queries].numpy(),
                result.numpy(),
                orient,
                viewpoint=None if viewpoint is None else np.asarray(viewpoint),
            )
        )
        if return_curvatures:  # a flipped normal flips the curvatures' signs, and their order
            flipped = (oriented * result).sum(-1) < 0
            curvatures[flipped] = -curvatures[flipped].flip(-1)
        result = oriented
    if not return_curvatures:
        return _like(result, points)
    return _like(result, points), _like(curvatures, points)


def _fixed_sampling(
    patch_neighbors: int | str, config: GraphFitConfig, owner: str
) -> PatchSampling | None:
    """The patches that ``patch_neighbors`` fixes for a model of ``config``, or None for
    "auto" (chosen per cloud); ``owner`` starts the error messages."""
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
            return None
        return PatchSampling(config.points_per_patch, config.neighbors_per_patch)
    try:
        neighbors = operator.index(patch_neighbors)  # ints and numpy integers, not floats
    except TypeError:
        raise TypeError(
            f"{owner}: expected patch_neighbors in {PATCH_NEIGHBOR_CHOICES} or an int, "
            f"got {patch_neighbors!r}"
        ) from None
    if isinstance(patch_neighbors, bool) or neighbors < config.points_per_patch:
        raise ValueError(
            f"{owner}: expected patch_neighbors >= the model's points_per_patch = "
            f"{config.points_per_patch}, got {patch_neighbors!r}"
        )
    return PatchSampling(config.points_per_patch, neighbors)


def required_points(
    config: GraphFitConfig, patch_neighbors: int | str = "auto", *, owner: str = _OWNER
) -> int:
    """The fewest points a cloud needs for :func:`estimate_normals` with a model of ``config``.

    Args:
        config: the model's configuration.
        patch_neighbors: as in :func:`estimate_normals`.
        owner: the name that starts the error messages.

    Returns:
        The model's P for "auto" (which never asks for more neighbours than the cloud has), the
        K of the patches otherwise.

    Raises:
        TypeError, ValueError: for a bad ``patch_neighbors``, as :func:`estimate_normals` does.
    """
    return _needed_points(_fixed_sampling(patch_neighbors, config, owner), config)


def _needed_points(fixed: PatchSampling | None, config: GraphFitConfig) -> int:
    """The fewest points for the patches ``fixed`` (None: "auto", the model's P)."""
    return config.points_per_patch if fixed is None else fixed.patch_neighbors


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
        :class:`graphfit.support.PatchSampling`: points per patch and the nearest neighbours
        they are drawn from.

    Raises:
        TypeError, ValueError: those of :func:`estimate_normals` for the same arguments.
    """
    owner = "graphfit.patch_sampling"
    cloud = _as_points(points)
    config = (load_pretrained() if model is None else model).config
    fixed = _fixed_sampling(patch_neighbors, config, owner)
    return _prepare_patches(cloud, config, patch_neighbors, fixed, return_curvatures, owner)[2]


def _prepare_patches(
    cloud: Tensor,
    config: GraphFitConfig,
    patch_neighbors: int | str,
    fixed: PatchSampling | None,
    return_curvatures: bool,
    owner: str,
) -> tuple[Tensor, KDTree, PatchSampling]:
    """What every call with patches needs: the float64 cloud re-centred on its mean, the
    float32 kd-tree of that, and the call's patches (``fixed``, from
    :func:`_fixed_sampling` of ``patch_neighbors``, or chosen from the noise level if None).
    Raises unless the cloud holds a whole patch (:func:`required_points`)."""
    needed = _needed_points(fixed, config)
    if cloud.shape[0] < needed:
        source = (
            "the patch size of the model"
            if isinstance(patch_neighbors, str)
            else f"patch_neighbors = {patch_neighbors}"
        )
        raise ValueError(
            f"{owner}: expected at least {needed} points ({source}), got {cloud.shape[0]}"
        )
    centred = cloud - cloud.mean(0)
    tree = KDTree(centred.float())
    if fixed is None:
        fixed = auto_patch_sampling(tree, config, small_patches=not return_curvatures)
    return centred, tree, fixed


# The folded inference copy of each model estimate_normals has seen, with the state it was made
# from (see _inference_network). Weak keys: a copy lives no longer than its model.
_INFERENCE_NETWORKS: "weakref.WeakKeyDictionary[GraphFit, tuple[tuple, GraphFit]]" = (
    weakref.WeakKeyDictionary()
)


def _inference_network(model: GraphFit) -> GraphFit:
    """An eval-mode copy of ``model`` with BatchNorm folded (the caller's model is untouched),
    made once and reused while the model's state is unchanged: the copy costs about 70 ms, as
    much as a few hundred normals. The state is told by every parameter's and buffer's storage,
    version counter (bumped by any in-place change, e.g. an optimizer step or
    ``load_state_dict``) and device, and the model's dtype and device follow from them."""
    tensors = (*model.parameters(), *model.buffers())
    if any(tensor.is_inference() for tensor in tensors):  # no version counter: never reused
        return fold_batch_norm(model)
    state = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)
    cached = _INFERENCE_NETWORKS.get(model)
    if cached is not None and cached[0] == state:
        return cached[1]
    network = fold_batch_norm(model)
    _INFERENCE_NETWORKS[model] = (state, network)
    return network


def _cover(tree: KDTree, cloud_size: int, queries: Tensor, points_per_pass: int) -> Tensor:
    """Which requested points each network pass serves: (C, points_per_pass) int64 positions
    into ``queries``, a row per pass, its centre first, -1 where a row has fewer points.

    Greedy, in a fixed random order of the queries: an unserved query becomes a centre and
    serves the unserved queries among its ``points_per_pass`` nearest neighbours (itself
    included). With 1, every query is its own centre.
    """
    count = queries.shape[0]
    if points_per_pass == 1:
        return torch.arange(count)[:, None]
    position = np.full(cloud_size, -1)
    position[queries.numpy()] = np.arange(count)
    # (M, points_per_pass) query positions, -1 for points that were not requested
    nearest = position[tree.nearest(queries, points_per_pass).numpy()]
    served = np.zeros(count, dtype=bool)
    rows = np.full((count, points_per_pass), -1)
    passes = 0
    for query in np.random.default_rng(_COVER_SEED).permutation(count):
        if served[query]:
            continue
        members = nearest[query]
        members = members[members >= 0]
        members = members[~served[members]]  # the query itself is its own nearest neighbour
        served[members] = True
        rows[passes, : len(members)] = members
        passes += 1
    return torch.from_numpy(rows[:passes])


def _jet_estimates(
    network: GraphFit,
    tree: KDTree,
    centred: Tensor,
    queries: Tensor,
    served: Tensor,
    precision: str,
    return_curvatures: bool,
) -> tuple[Tensor, Tensor | None]:
    """Normals (C, m, 3) and, if asked, curvatures (C, m, 2) (float64, world frame) of the
    points ``served`` (C, m) (positions into ``queries``, the centre first, -1 for none) from
    one network pass over the C centres' patches (drawn as ``network.config`` says): each point
    gets its centre's jet at its own position (the centre at the origin). ``precision`` applies
    to the network alone."""
    config = network.config
    members = queries[served.clamp(min=0)]  # (C, m) cloud indices; empty slots: the centre's
    members = torch.where(served >= 0, members, members[:, :1])
    patches = make_patches(tree, members[:, 0], config.points_per_patch, config.neighbors_per_patch)
    with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bfloat16"):
        output = network(patches.points.to(next(network.parameters()).device))
    rotation, scale = patches.rotation.double(), patches.scale.double()[:, None, None]
    offsets = centred[members] - centred[members[:, :1]]  # (C, m, 3), world units
    local = to_patch_frame(offsets, rotation) / scale  # the patch frame
    jet_frame = output.input_transform
    jet_frame = torch.eye(3).expand(len(members), 3, 3) if jet_frame is None else jet_frame
    jet_frame = jet_frame.cpu().double()
    beta = output.beta.cpu().double()
    xy = (local @ jet_frame)[..., :2]
    normals = jet_normals_at(beta, xy) @ jet_frame.transpose(1, 2)  # jet frame -> patch frame
    world = torch.nn.functional.normalize(to_world_frame(normals, rotation), dim=-1)
    if not return_curvatures:
        return world, None
    return world, jet_curvatures(beta, xy) / scale  # patch units are world units / scale


def _like(values: Tensor, points: ArrayLike) -> ArrayLike:
    """``values`` (float64, CPU) as the type (numpy or torch), dtype and device of ``points``."""
    if isinstance(points, np.ndarray):
        return values.numpy().astype(points.dtype, copy=False)
    return values.to(dtype=points.dtype, device=points.device)
