"""Normals of point cloud files: one file in, the same file with normals out, nothing lost.

:func:`estimate_file` reads one file (:func:`graphfit.io.read_point_cloud`), estimates its
normals (:func:`graphfit.estimate_normals`) and writes them with everything the file held,
atomically (:func:`graphfit.io.write_point_cloud`). :func:`output_paths` pairs inputs (files
and folders) with their outputs and checks every output before anything is read, so that a run
over many files stops before its first estimate if any output is wrong. ``graphfit estimate``
is these two; its tiled route is :func:`graphfit.distributed.estimate_file_pairs`.
"""

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from graphfit.data.patches import PatchSampling
from graphfit.inference import estimate_normals, patch_sampling
from graphfit.io import (
    SUPPORTED_EXTENSIONS,
    WRITABLE_EXTENSIONS,
    PointCloud,
    check_output_path,
    read_point_cloud,
    write_point_cloud,
)
from graphfit.network_passes import ALL_SUPPORT_PASSES, DEFAULT_FRAME_FLIPS, passes_per_centre
from graphfit.nn import GraphFit

__all__ = [
    "OUTPUT_SUFFIX",
    "FileSummary",
    "estimate_file",
    "output_paths",
    "viewpoints_from_columns",
]

#: Added to an input's stem to name its output in an output folder.
OUTPUT_SUFFIX = "_normals"
# Inputs whose own format cannot be written (meshes, E57, PCD) are written as PLY.
_FALLBACK_EXTENSION = ".ply"
# numpy dtype kinds of a column that holds numbers (signed, unsigned, float).
_NUMERIC_KINDS = "iuf"
# Arguments of estimate_normals that estimate_file sets itself, and why.
_SET_HERE = {
    "points": "the file's points are the cloud",
    "indices": "every point's normal is written",
    "return_curvatures": "pass curvatures=True",
}


class FileSummary(NamedTuple):
    """What :func:`estimate_file` did with one file (times in seconds)."""

    source: Path
    target: Path
    points: int
    sampling: PatchSampling
    automatic: bool
    passes: int
    flips: int
    read_seconds: float
    estimate_seconds: float
    write_seconds: float

    def line(self) -> str:
        """One line for the terminal."""
        rate = self.points / max(self.estimate_seconds, sys.float_info.min)
        chosen = " (auto)" if self.automatic else ""
        repeats = [f"{self.passes} interleaved passes"] if self.passes > 1 else []
        repeats += [f"{self.flips} frame flips"] if self.flips > 1 else []
        passes = f" in {' x '.join(repeats)}" if repeats else ""
        return (
            f"{self.source} -> {self.target}: {self.points:,} points, patches of "
            f"{self.sampling.points_per_patch} points from {self.sampling.patch_neighbors} "
            f"neighbours{chosen}{passes}, {self.estimate_seconds:.1f} s ({rate:,.0f} normals/s; "
            f"read {self.read_seconds:.1f} s, write {self.write_seconds:.1f} s)"
        )


def estimate_file(
    source: str | os.PathLike[str],
    target: str | os.PathLike[str],
    model: GraphFit | None = None,
    *,
    columns: Sequence[str] | None = None,
    viewpoint_columns: Sequence[str] | None = None,
    curvatures: bool = False,
    overwrite: bool = False,
    **options: Any,
) -> FileSummary:
    """Reads one point cloud file, estimates its normals and writes them with everything the
    file held (atomically: an interrupted run leaves ``target`` as it was).

        >>> summary = graphfit.estimate_file("scan.laz", "out.laz", orient="mst")  # doctest: +SKIP

    Args:
        source: the input file (see :func:`graphfit.io.read_point_cloud`).
        target: the output file; its format follows its extension.
        model: the GraphFit model (its inference copy, :meth:`GraphFit.for_inference`, made
            once, saves that work per file); None: the shipped one.
        columns: names of the input's columns (text and .npy), or None.
        viewpoint_columns: three names of the input's columns that hold each point's sensor
            position, the (N, 3) per-point viewpoints of ``orient="viewpoint"``
            (:func:`viewpoints_from_columns`), or None.
        curvatures: also write the principal curvatures.
        overwrite: allow ``target`` to be ``source``.
        options: keyword arguments of :func:`graphfit.estimate_normals` (``patch_neighbors``,
            ``orient``, ``viewpoint``, ``batch_size``...), not ``points``, ``indices`` or
            ``return_curvatures``, which it sets itself.

    Returns:
        :class:`FileSummary`.

    Raises:
        TypeError: a ``model`` that is not a GraphFit, or an option it sets itself.
        ValueError: ``viewpoint`` with ``viewpoint_columns``.
        the errors of :func:`graphfit.io.check_output_path` (before the file is read),
        :func:`graphfit.io.read_point_cloud` and :func:`graphfit.io.write_point_cloud`, those of
        :func:`viewpoints_from_columns`, and those of :func:`graphfit.estimate_normals` with
        ``source`` in front (a cloud with non-finite coordinates, or too few points, or a bad
        option).
    """
    if model is not None and not isinstance(model, GraphFit):
        raise TypeError(
            f"estimate_file: expected model as a graphfit.nn.GraphFit or None (the shipped "
            f"one), got {type(model).__name__}"
        )
    for name, reason in _SET_HERE.items():
        if name in options:
            raise TypeError(
                f"estimate_file: expected no {name} option ({reason}), got {name}={options[name]!r}"
            )
    if viewpoint_columns is not None and options.get("viewpoint") is not None:
        raise ValueError(
            "estimate_file: expected a viewpoint or viewpoint_columns, got both "
            f"(viewpoint_columns={list(viewpoint_columns)})"
        )
    source, target = Path(source), Path(target)
    check_output_path(target, [source], overwrite=overwrite)
    start = time.perf_counter()
    cloud = read_point_cloud(source, columns=columns)
    if viewpoint_columns is not None:
        options = {**options, "viewpoint": viewpoints_from_columns(cloud, viewpoint_columns)}
    read_done = time.perf_counter()
    requested = options.get("patch_neighbors", "auto")
    try:
        sampling = patch_sampling(
            cloud.points, model=model, patch_neighbors=requested, return_curvatures=curvatures
        )
        result = estimate_normals(
            cloud.points,
            model=model,
            return_curvatures=curvatures,
            **{**options, "patch_neighbors": sampling},
        )
    except (TypeError, ValueError) as error:  # say which file of a run could not be done
        raise type(error)(f"{source}: {error}") from None
    normals, curvature_values = result if curvatures else (result, None)
    estimated = time.perf_counter()
    write_point_cloud(target, cloud, normals, curvatures=curvature_values, overwrite=overwrite)
    return FileSummary(
        source,
        target,
        len(cloud),
        sampling,
        requested == "auto",
        passes_per_centre(sampling, options.get("support_passes", ALL_SUPPORT_PASSES)),
        options.get("frame_flips", DEFAULT_FRAME_FLIPS),
        read_done - start,
        estimated - read_done,
        time.perf_counter() - estimated,
    )


def viewpoints_from_columns(cloud: PointCloud, names: Sequence[str]) -> np.ndarray:
    """The per-point viewpoints (sensor positions) that three columns of a cloud hold.

    Args:
        cloud: a cloud read from a file; its ``attributes`` hold the columns.
        names: the three column names, x then y then z.

    Returns:
        (N, 3) float64 viewpoints, row i that of point i.

    Raises:
        ValueError: a name that is not a column of the cloud (naming its columns), a column
            that does not hold one number per point, or a non-finite viewpoint (naming its
            row), each message naming the file and the columns.
    """
    flag = f"{cloud.path}: viewpoint columns {','.join(names)}"
    missing = [name for name in names if name not in cloud.attributes]
    if missing:
        found = ", ".join(cloud.attributes) or "none"
        raise ValueError(
            f"{flag}: no column {missing[0]!r} (its columns besides x, y, z and normals: {found})"
        )
    for name in names:
        values = cloud.attributes[name]
        if values.ndim != 1 or values.dtype.kind not in _NUMERIC_KINDS:
            raise ValueError(
                f"{flag}: expected one number per point in column {name!r}, got dtype "
                f"{values.dtype} of shape {values.shape}"
            )
    viewpoints = np.stack([cloud.attributes[name] for name in names], 1).astype(np.float64)
    finite = np.isfinite(viewpoints).all(1)  # (N,)
    if not finite.all():
        row = int(np.argmin(finite))
        raise ValueError(
            f"{flag}: expected finite viewpoints, got {viewpoints[row].tolist()} at row {row}"
        )
    return viewpoints


def _expand_inputs(inputs: Sequence[str]) -> list[Path]:
    """The input files: files as given, folders as the point cloud files they hold (sorted)."""
    files = []
    for name in inputs:
        path = Path(name)
        if path.is_dir():
            found = sorted(
                p
                for p in path.iterdir()
                if p.is_file() and p.suffix.lower() in SUPPORTED_EXTENSIONS
            )
            if not found:
                raise FileNotFoundError(
                    f"no point cloud files ({', '.join(SUPPORTED_EXTENSIONS)}) in the folder {path}"
                )
            files += found
        elif not path.is_file():
            raise FileNotFoundError(f"no such point cloud file: {path}")
        elif path.suffix.lower() not in SUPPORTED_EXTENSIONS:
            raise ValueError(
                f"cannot read point cloud format {path.suffix or '(no extension)'!r} of {path}; "
                f"expected one of {', '.join(SUPPORTED_EXTENSIONS)}"
            )
        else:
            files.append(path)
    return files


def _output_name(source: Path) -> str:
    extension = source.suffix.lower()
    extension = extension if extension in WRITABLE_EXTENSIONS else _FALLBACK_EXTENSION
    return f"{source.stem}{OUTPUT_SUFFIX}{extension}"


def output_paths(
    inputs: Sequence[str], output: str, *, overwrite: bool = False
) -> list[tuple[Path, Path]]:
    """The (input, output) pairs of a run over files, every output checked
    (:func:`graphfit.io.check_output_path`) before anything is read.

    Args:
        inputs: files and folders (a folder stands for its point cloud files).
        output: an output file for a single input, or a folder (existing, or ending in a path
            separator) that receives ``<stem>_normals<extension>`` per input (PLY for inputs
            whose format cannot be written).
        overwrite: allow an output to be an input.

    Raises:
        FileNotFoundError: a missing input or output folder.
        ValueError: an unknown extension, an output file for several inputs, two inputs with
            the same output, or an output that is an input (without ``overwrite``).
        PermissionError: an output folder that is not writable.
    """
    sources = _expand_inputs(inputs)
    folder = Path(output)
    if output.endswith((os.sep, "/")) or folder.is_dir():
        if not folder.is_dir():
            raise FileNotFoundError(f"output folder does not exist: {folder}")
        pairs = [(source, folder / _output_name(source)) for source in sources]
    elif len(sources) == 1:
        pairs = [(sources[0], folder)]
    else:
        raise ValueError(
            f"expected an output folder for {len(sources)} inputs, got the file name {output}"
        )
    seen: dict[Path, Path] = {}
    for source, target in pairs:
        check_output_path(target, sources, overwrite=overwrite)
        key = target.resolve()
        if key in seen:
            raise ValueError(f"inputs {seen[key]} and {source} would both be written to {target}")
        seen[key] = source
    return pairs
