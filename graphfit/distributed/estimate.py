"""The calls that return arrays: normals of an array, and of files taken as one cloud."""

import hashlib
import os
import sys
from pathlib import Path

import numpy as np
import torch

from graphfit.distributed.runner import (
    DEFAULT_TILE_POINTS,
    CloudJob,
    check_options,
    connected,
    default_options,
    remove_work,
    run_cloud,
    temporary_folder,
)
from graphfit.distributed.sources import CHUNK_POINTS, open_source
from graphfit.inference import DEFAULT_BATCH_SIZE
from graphfit.io.atomic import atomic_path
from graphfit.nn import GraphFit
from graphfit.orient import check_orientation, flip_curvatures, orient_normals

__all__ = ["checkpoint_path", "estimate_cloud", "estimate_normals", "input_paths"]

# Characters of the content hash that names the copy of an in-memory array.
_DIGEST_LENGTH = 16


def checkpoint_path(model, owner: str) -> str | None:
    """The checkpoint path workers load (each once), from ``model``."""
    if model is None:
        return None
    if isinstance(model, GraphFit):
        raise TypeError(
            f"{owner}: expected model as a checkpoint path (each worker loads it once; "
            "graphfit.nn.save_checkpoint writes one) or None, got a GraphFit instance"
        )
    if not isinstance(model, str | os.PathLike):
        raise TypeError(f"{owner}: expected model as a checkpoint path or None, got {model!r}")
    path = Path(model).absolute()
    if not path.is_file():
        raise FileNotFoundError(f"{owner}: no such checkpoint file: {path}")
    return str(path)


def _wanted(indices, count: int, owner: str) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique indices, the position of each requested index among them)."""
    array = np.asarray(indices.cpu() if isinstance(indices, torch.Tensor) else indices)
    if array.ndim != 1 or array.dtype.kind not in "iu":
        raise ValueError(
            f"{owner}: expected indices as a 1-D integer array, got shape {array.shape} and "
            f"dtype {array.dtype}"
        )
    if array.size and (array.min() < 0 or array.max() >= count):
        bad = int(array.min()) if array.min() < 0 else int(array.max())
        raise ValueError(f"{owner}: expected indices in [0, {count}), got {bad}")
    unique, positions = np.unique(array.astype(np.int64), return_inverse=True)
    return unique, positions


def _run_to_array(
    client, sources, indices, *, owner: str, work_dir, tile_points, model, patch_neighbors,
    orient, progress, return_curvatures, options,
):  # fmt: skip
    """Runs one cloud and gathers its normals (and curvatures) as float64 arrays, (N, 3) or for
    the requested ``indices`` (M, 3)."""
    total = sum(source.count for source in sources)
    kept = work_dir is not None
    folder = Path(work_dir).absolute() if kept else temporary_folder(None)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        wanted_path = rows = positions = None  # rows: the sorted requested indices, if any
        if indices is not None:
            rows, positions = _wanted(indices, total, owner)
            wanted_path = folder / "wanted.npy"
            np.save(wanted_path, rows)
        job = CloudJob(
            tuple(sources), tile_points, checkpoint_path(model, owner), patch_neighbors,
            options, orient, None if wanted_path is None else str(wanted_path), folder,
        )  # fmt: skip
        count = total if rows is None else len(rows)
        normals = np.zeros((count, 3))
        curvatures = np.zeros((count, 2))
        if count:
            with connected(client, owner) as own:
                results, summary, _ = run_cloud(own, job, progress, owner)
            for result in results:
                where = (
                    result["indices"] if rows is None else np.searchsorted(rows, result["indices"])
                )
                normals[where] = result["normals"]
                curvatures[where] = result["curvatures"]
            if progress:
                print(summary.line())
            remove_work(folder / job.key())
        if wanted_path is not None:
            wanted_path.unlink()
            normals, curvatures = normals[positions], curvatures[positions]
        return (normals, curvatures) if return_curvatures else normals
    finally:
        if not kept:
            remove_work(folder)


def estimate_normals(
    points,
    *,
    client=None,
    tile_points: int = DEFAULT_TILE_POINTS,
    indices=None,
    model=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
    progress: bool | None = None,
    return_curvatures: bool = False,
    precision: str = "auto",
    patch_neighbors: int | str = "auto",
    points_per_pass: int = 1,
    work_dir: str | os.PathLike[str] | None = None,
):
    """:func:`graphfit.estimate_normals` in tiles on a Dask cluster: the same normals.

    The cloud is split into spatial tiles of about ``tile_points`` points; each tile is
    computed by a worker on its points plus a halo wide enough for every point's patch (checked
    point by point, see :mod:`graphfit.distributed.tiles`), on the single call's float32
    coordinates, with the patches chosen once for the whole cloud (``"auto"``: from whole tiles
    of up to :data:`graphfit.distributed.tiles.SAMPLE_POINTS` points, all of a smaller cloud).
    Every normal equals that of one :func:`graphfit.estimate_normals` call to float rounding
    (measured within 1e-5 degrees; the tests bound 1e-4), except where a tie at a patch's K-th
    distance is decided by the kd-tree's traversal (gridded coordinates; README) and with
    ``orient="mst"``, which orients the tiles and makes them agree
    (:mod:`graphfit.distributed.orientation`).

    Args:
        points: (N, 3) float32 or float64 numpy array, memory-mapped ``.npy`` (read by the
            workers from its file) or torch tensor; an in-memory array is written once to the
            work folder for the workers to map.
        client: a ``dask.distributed.Client``, a scheduler address ("tcp://host:8786"), a
            number of local workers, or None: a ``LocalCluster`` of one single-threaded worker
            process per core for the call.
        tile_points: the target points per tile (the halo comes on top).
        indices: optional (M,) integer indices of the points whose normals are wanted.
        model: None (the shipped model) or the path of a checkpoint
            (:func:`graphfit.nn.save_checkpoint`): every worker loads it once.
        batch_size, orient, viewpoint, direction, return_curvatures, precision,
            patch_neighbors: as in :func:`graphfit.estimate_normals` (a viewpoint per point
            too: those normals are oriented in this process, once gathered).
        num_threads: torch threads per task (default 1: one task per worker thread).
        progress: a progress bar over tiles and a one-line summary (points, tiles, seconds,
            normals/s); default None: only when stderr is a terminal.
        points_per_pass: only 1 (its greedy cover spans the whole cloud). The tiles run
            :func:`graphfit.estimate_normals`' default ``support_passes`` ("all") and one
            frame flip (``frame_flips``).
        work_dir: a folder the workers share, for the tiles' results; a rerun with the same
            folder and arguments skips the tiles already done. Default: a temporary folder,
            removed afterwards.

    Returns:
        What :func:`graphfit.estimate_normals` returns: (N, 3) or (M, 3) unit normals, with
        curvatures if asked, of the type and dtype of ``points``.

    Raises:
        TypeError, ValueError: naming the argument and the value received, for the errors of
            :func:`graphfit.estimate_normals` and a bad ``client``, ``tile_points``, ``model``
            or ``points_per_pass``; ImportError without dask.distributed.
    """
    owner = "graphfit.distributed.estimate_normals"
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    array = _as_array(points, owner)
    if points_per_pass != 1:
        raise ValueError(
            f"{owner}: expected points_per_pass = 1 (its greedy cover of the points spans the "
            f"whole cloud), got {points_per_pass!r}"
        )
    # One viewpoint per requested point: the tiles leave the normals unoriented and this
    # process orients them, on the float64 points, as one call does.
    per_point = orient == "viewpoint" and viewpoint is not None and np.ndim(viewpoint) == 2
    if per_point:
        requested = len(array) if indices is None else len(np.asarray(indices))
        viewpoints, _ = check_orientation(
            orient, viewpoint, direction, requested, name="orient", owner=owner
        )
    tiled_orient, tiled_viewpoint = (None, None) if per_point else (orient, viewpoint)
    tile_points, batch_size = check_options(
        owner, tile_points=tile_points, batch_size=batch_size, orient=tiled_orient,
        viewpoint=tiled_viewpoint, direction=direction, precision=precision,
    )  # fmt: skip
    options = default_options(
        batch_size, num_threads, precision, return_curvatures, tiled_orient, tiled_viewpoint,
        direction,
    )  # fmt: skip
    kept = work_dir is not None
    folder = Path(work_dir).absolute() if kept else temporary_folder(None)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        points_file = _points_file(array, folder)
        source = open_source(points_file)
        result = _run_to_array(
            client, [source], indices, owner=owner, work_dir=folder, tile_points=tile_points,
            model=model, patch_neighbors=patch_neighbors, orient=tiled_orient,
            progress=progress, return_curvatures=return_curvatures, options=options,
        )  # fmt: skip
        if points_file.parent == folder:  # the copy is not needed once the run is done
            points_file.unlink()
    finally:
        if not kept:
            remove_work(folder)
    normals, curvatures = result if return_curvatures else (result, None)
    if per_point:
        rows = slice(None) if indices is None else np.asarray(indices)
        oriented = orient_normals(
            np.asarray(array[rows], dtype=np.float64), normals, "viewpoint", viewpoint=viewpoints
        )
        if return_curvatures:
            curvatures = flip_curvatures(curvatures, (oriented * normals).sum(1) < 0)
        normals = oriented
    if return_curvatures:
        return _like(normals, points), _like(curvatures, points)
    return _like(normals, points)


def _as_array(points, owner: str) -> np.ndarray:
    """``points`` as a numpy (N, 3) float array (a view where possible), checked."""
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    if not isinstance(points, np.ndarray):
        raise TypeError(
            f"{owner}: expected points as a numpy array or a torch tensor, got "
            f"{type(points).__name__}"
        )
    if points.dtype not in (np.float32, np.float64):
        raise TypeError(
            f"{owner}: expected points of a float dtype (float32 or float64), got {points.dtype}"
        )
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{owner}: expected points of shape (N, 3), got {points.shape}")
    for start in range(0, len(points), CHUNK_POINTS):
        finite = np.isfinite(points[start : start + CHUNK_POINTS]).all(1)
        if not finite.all():
            row = start + int(np.flatnonzero(~finite)[0])
            raise ValueError(
                f"{owner}: expected finite points, got {points[row].tolist()} at row {row}"
            )
    return points


def _points_file(points: np.ndarray, folder: Path) -> Path:
    """An .npy file holding ``points``: the file a memory-mapped array came from, or a copy."""
    filename = getattr(points, "filename", None)
    if isinstance(points, np.memmap) and filename and str(filename).endswith(".npy"):
        mapped = np.load(filename, mmap_mode="r")
        if (
            mapped.shape == points.shape
            and mapped.dtype == points.dtype
            and mapped.offset == points.offset
            and mapped.strides == points.strides
        ):
            return Path(filename)
    # Named by content, so that a rerun in the same work folder finds the same file.
    digest = hashlib.sha256(np.ascontiguousarray(points).data).hexdigest()[:_DIGEST_LENGTH]
    path = folder / f"points-{digest}.npy"
    if not path.is_file():
        with atomic_path(path) as temporary:
            np.save(temporary, points)
    return path


def _like(values: np.ndarray, points):
    """``values`` (float64) as the type and dtype of ``points``."""
    if isinstance(points, torch.Tensor):
        return torch.from_numpy(values).to(dtype=points.dtype, device=points.device)
    return values.astype(points.dtype, copy=False)


def estimate_cloud(
    inputs,
    *,
    client=None,
    tile_points: int = DEFAULT_TILE_POINTS,
    indices=None,
    model=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
    progress: bool | None = None,
    return_curvatures: bool = False,
    precision: str = "auto",
    patch_neighbors: int | str = "auto",
    work_dir: str | os.PathLike[str] | None = None,
):
    """The normals of several files taken as one cloud (the tiles of one survey), as arrays.

    The points are numbered file after file, in the order of ``inputs``; neighbourhoods cross
    the files' borders, as in one :func:`graphfit.estimate_normals` call on their concatenation,
    whose normals these equal (to float rounding). The files are read by the workers, chunk by
    chunk; only the result (N or M normals) is held in this process.

    Args:
        inputs: paths of LAS/LAZ, NPY, PLY or XYZ/TXT/PTS/CSV files.
        client, tile_points, indices, model, batch_size, num_threads, orient, viewpoint,
            direction, progress, return_curvatures, precision, patch_neighbors, work_dir: as in
            :func:`estimate_normals`.

    Returns:
        (N, 3) float64 normals of the whole cloud, or (M, 3) for ``indices``; with
        ``return_curvatures``, also (N, 2) or (M, 2) curvatures.

    Raises:
        FileNotFoundError, ValueError: naming the file, for a missing or unreadable input; the
            errors of :func:`estimate_normals` (TypeError and ValueError).
    """
    owner = "graphfit.distributed.estimate_cloud"
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    tile_points, batch_size = check_options(
        owner, tile_points=tile_points, batch_size=batch_size, orient=orient,
        viewpoint=viewpoint, direction=direction, precision=precision,
    )  # fmt: skip
    sources = [open_source(path) for path in input_paths(inputs, owner)]
    options = default_options(
        batch_size, num_threads, precision, return_curvatures, orient, viewpoint, direction
    )
    return _run_to_array(
        client, sources, indices, owner=owner, work_dir=work_dir, tile_points=tile_points,
        model=model, patch_neighbors=patch_neighbors, orient=orient, progress=progress,
        return_curvatures=return_curvatures, options=options,
    )  # fmt: skip


def input_paths(inputs, owner: str) -> list[Path]:
    """``inputs`` as a non-empty list of paths."""
    if isinstance(inputs, str | os.PathLike):
        inputs = [inputs]
    paths = [Path(path) for path in inputs]
    if not paths:
        raise ValueError(f"{owner}: expected at least one input file, got none")
    return paths
