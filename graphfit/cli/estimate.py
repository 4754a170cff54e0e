"""``graphfit estimate``: point cloud files in, the same files with normals out.

:func:`estimate_file` does one input and one output; a run checks every argument and output
(:func:`output_paths`) before it reads anything, then calls it once per input.
"""

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from graphfit.cli.common import (
    FORMATTER,
    add_frame_flips,
    add_patch_neighbors,
    add_quiet,
    add_support_passes,
    count_argument,
    load_model,
)
from graphfit.data.patches import PatchSampling
from graphfit.inference import DEFAULT_BATCH_SIZE, estimate_normals, patch_sampling
from graphfit.io import (
    COLUMN_NAMED_EXTENSIONS,
    SUPPORTED_EXTENSIONS,
    WRITABLE_EXTENSIONS,
    PointCloud,
    check_output_path,
    read_point_cloud,
    write_point_cloud,
)
from graphfit.network_passes import ALL_SUPPORT_PASSES, DEFAULT_FRAME_FLIPS, passes_per_centre
from graphfit.nn import GraphFit
from graphfit.nn.precision import PRECISIONS
from graphfit.orient import ORIENTATIONS

__all__ = [
    "ESTIMATE_HELP",
    "OUTPUT_SUFFIX",
    "FileSummary",
    "add_estimate_command",
    "estimate_file",
    "output_paths",
    "run_estimate",
    "viewpoints_from_columns",
]

#: Added to an input's stem to name its output in an output folder.
OUTPUT_SUFFIX = "_normals"
# Inputs whose own format cannot be written (meshes, E57, PCD) are written as PLY.
_FALLBACK_EXTENSION = ".ply"
# numpy dtype kinds of a column that holds numbers (signed, unsigned, float).
_NUMERIC_KINDS = "iuf"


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
    model: GraphFit,
    options: dict[str, Any],
    *,
    columns: Sequence[str] | None = None,
    viewpoint_columns: Sequence[str] | None = None,
    curvatures: bool = False,
    overwrite: bool = False,
) -> FileSummary:
    """Reads one point cloud file, estimates its normals and writes them with everything the
    file held (atomically: an interrupted run leaves ``target`` as it was).

    Args:
        source: the input file (see :func:`graphfit.io.read_point_cloud`).
        target: the output file; its format follows its extension.
        model: the GraphFit model.
        options: keyword arguments of :func:`graphfit.inference.estimate_normals`
            (``patch_neighbors`` included; not ``model`` or ``return_curvatures``).
        columns: names of the input's columns (text and .npy), or None.
        viewpoint_columns: three names of the input's columns that hold each point's sensor
            position, the (N, 3) per-point viewpoints of ``orient="viewpoint"``
            (:func:`viewpoints_from_columns`), or None.
        curvatures: also write the principal curvatures.
        overwrite: allow ``target`` to be ``source``.

    Returns:
        :class:`FileSummary`.

    Raises:
        the errors of :func:`graphfit.io.read_point_cloud` and
        :func:`graphfit.io.write_point_cloud`, those of :func:`viewpoints_from_columns`, and
        those of :func:`graphfit.inference.estimate_normals` with ``source`` in front (a cloud
        with non-finite coordinates, or too few points).
    """
    source, target = Path(source), Path(target)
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
        names: the three column names (``--viewpoint-columns``), x then y then z.

    Returns:
        (N, 3) float64 viewpoints, row i that of point i.

    Raises:
        ValueError: a name that is not a column of the cloud (naming its columns), a column
            that does not hold one number per point, or a non-finite viewpoint (naming its
            row), each message naming the file and ``--viewpoint-columns``.
    """
    flag = f"{cloud.path}: --viewpoint-columns {','.join(names)}"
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
    """The (input, output) pairs of one ``graphfit estimate`` run, every output checked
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
            f"expected -o to be a folder for {len(sources)} inputs, got the file name {output}"
        )
    seen: dict[Path, Path] = {}
    for source, target in pairs:
        check_output_path(target, sources, overwrite=overwrite)
        key = target.resolve()
        if key in seen:
            raise ValueError(f"inputs {seen[key]} and {source} would both be written to {target}")
        seen[key] = source
    return pairs


def _parse_columns(text: str) -> list[str]:
    """--columns: comma-separated names, at least three."""
    names = [name.strip() for name in text.split(",")]
    if len(names) < len("xyz") or not all(names):
        raise argparse.ArgumentTypeError(
            f"expected comma-separated column names such as x,y,z,intensity, got {text!r}"
        )
    return names


def _parse_viewpoint_columns(text: str) -> list[str]:
    """--viewpoint-columns: three distinct comma-separated names."""
    names = [name.strip() for name in text.split(",")]
    if len(names) != len("xyz") or not all(names) or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"expected three distinct comma-separated column names such as "
            f"sensor_x,sensor_y,sensor_z, got {text!r}"
        )
    return names


def _check_estimate_arguments(args: argparse.Namespace) -> None:
    """The checks argparse cannot make alone, before anything is read."""
    per_point = args.viewpoint_columns is not None
    if args.orient == "viewpoint" and args.viewpoint is None and not per_point:
        raise ValueError(
            "--orient viewpoint needs --viewpoint X Y Z or --viewpoint-columns NAMES, got neither"
        )
    if per_point and args.orient != "viewpoint":
        raise ValueError(
            f"--viewpoint-columns is only used with --orient viewpoint, got --orient {args.orient}"
        )
    if args.viewpoint is not None:
        if args.orient != "viewpoint":
            raise ValueError(
                f"--viewpoint is only used with --orient viewpoint, got --orient {args.orient}"
            )
        if not np.isfinite(args.viewpoint).all():
            raise ValueError(
                f"expected a finite --viewpoint, got {' '.join(map(str, args.viewpoint))}"
            )
    if args.direction is not None:
        if args.orient not in ("direction", "mst"):
            raise ValueError(
                "--direction is only used with --orient direction or mst, got --orient "
                f"{args.orient}"
            )
        if not np.isfinite(args.direction).all() or not np.any(args.direction):
            shown = " ".join(map(str, args.direction))
            raise ValueError(f"expected a finite non-zero --direction, got {shown}")


def _check_columns(columns: list[str] | None, sources: Sequence[Path]) -> None:
    """--columns only for inputs whose columns may have no names (folders expanded first)."""
    others = [source for source in sources if source.suffix.lower() not in COLUMN_NAMED_EXTENSIONS]
    if columns is not None and others:
        raise ValueError(
            f"--columns names the columns of text and .npy files only, got {others[0]}"
        )


def _check_viewpoint_columns(args: argparse.Namespace, sources: Sequence[Path]) -> None:
    """--viewpoint-columns of several inputs: every input read and its viewpoints checked
    (:func:`viewpoints_from_columns`) before the first estimate, so that a bad file stops the run
    before any output is written. Reading is a small cost next to estimating (a LAS file reads
    millions of points a second, the model estimates hundreds); a single input is checked in
    :func:`estimate_file` as it is read, before its estimate."""
    for source in sources:
        viewpoints_from_columns(
            read_point_cloud(source, columns=args.columns), args.viewpoint_columns
        )


def _run_tiled(args: argparse.Namespace, pairs: list[tuple[Path, Path]]) -> int:
    """--workers, --scheduler, --tile-points or --one-cloud: the files in tiles on a Dask cluster
    (:func:`graphfit.distributed.estimate_file_pairs`), with a progress bar over tiles and a
    one-line summary."""
    unsupported = [
        flag
        for flag, given in (
            ("--columns", args.columns is not None),
            # Tiles read only coordinates from the inputs; per-point viewpoints in tiles:
            # graphfit.distributed.estimate_normals.
            ("--viewpoint-columns", args.viewpoint_columns is not None),
            (f"--points-per-pass {args.points_per_pass}", args.points_per_pass != 1),
            # Tiles run estimate_normals' default passes.
            (
                f"--support-passes {args.support_passes}",
                args.support_passes != ALL_SUPPORT_PASSES,
            ),
            (f"--frame-flips {args.frame_flips}", args.frame_flips != DEFAULT_FRAME_FLIPS),
        )
        if given
    ]
    if unsupported:
        raise ValueError(
            f"--workers, --scheduler, --tile-points and --one-cloud take no "
            f"{', '.join(unsupported)}"
        )
    from graphfit.distributed import DEFAULT_TILE_POINTS, estimate_file_pairs

    estimate_file_pairs(
        pairs,
        client=args.scheduler or args.workers,
        tile_points=args.tile_points or DEFAULT_TILE_POINTS,
        model=args.checkpoint,
        batch_size=args.batch_size,
        num_threads=args.threads or 1,
        orient=args.orient,
        viewpoint=args.viewpoint,
        direction=args.direction,
        progress=not args.quiet,
        precision=args.precision,
        patch_neighbors=args.patch_neighbors,
        one_cloud=args.one_cloud,
        curvatures=args.curvatures,
    )
    return 0


def run_estimate(args: argparse.Namespace) -> int:
    """Runs ``graphfit estimate``; returns the exit code (0)."""
    _check_estimate_arguments(args)
    pairs = output_paths(args.inputs, args.output, overwrite=args.overwrite)
    _check_columns(args.columns, [source for source, _ in pairs])
    if args.workers or args.scheduler or args.tile_points or args.one_cloud:
        return _run_tiled(args, pairs)
    if args.viewpoint_columns is not None and len(pairs) > 1:
        _check_viewpoint_columns(args, [source for source, _ in pairs])
    model = load_model(args.checkpoint).for_inference()  # made once for every input
    options = {
        "batch_size": args.batch_size,
        "num_threads": args.threads,
        "orient": args.orient,
        "viewpoint": args.viewpoint,
        "direction": args.direction,
        "progress": not args.quiet,
        "precision": args.precision,
        "points_per_pass": args.points_per_pass,
        "patch_neighbors": args.patch_neighbors,
        "support_passes": args.support_passes,
        "frame_flips": args.frame_flips,
    }
    for source, target in pairs:
        summary = estimate_file(
            source,
            target,
            model,
            options,
            columns=args.columns,
            viewpoint_columns=args.viewpoint_columns,
            curvatures=args.curvatures,
            overwrite=args.overwrite,
        )
        if not args.quiet:
            print(summary.line(), flush=True)
    return 0


ESTIMATE_HELP = """\
Estimates the normals of point cloud files and writes each with everything it held.

Formats (by extension; see the README's Formats section):
  .las .laz             normals as extra dimensions NormalX NormalY NormalZ of the input's own
                        file (version, point format, scales, offsets, CRS, every dimension kept)
  .ply                  every element and property kept (faces too), normals nx ny nz in the
                        coordinates' dtype
  .xyz .txt .pts .csv   every line kept as written, normals added as the last three columns;
                        headers understood (//X Y Z R G B, a PTS count, a CSV header)
  .npy                  every column kept, normals as the last three columns
  .off .obj .stl        meshes (read only; written as PLY with their faces)
  .e57 .pcd             read only, with pip install "graphfit[e57]" / "graphfit[pcd]"
With --curvatures the principal curvatures follow as k1 k2 (LAS: Curvature = (k1 + k2) / 2,
K1, K2). Outputs are written to a temporary file and renamed: an interrupted run leaves no
partial file. An output that is an input is refused unless --overwrite.

Examples:
  graphfit estimate scan.laz -o scan_normals.laz
  graphfit estimate scans/*.laz -o out/          # out/<name>_normals.laz per input
  graphfit estimate scans/ -o out/ --orient mst  # every point cloud file of a folder
  graphfit estimate cloud.xyz -o cloud.ply --columns x,y,z,intensity --curvatures
  graphfit estimate room.ply -o room.ply --overwrite --orient viewpoint --viewpoint 0 0 1.5
  graphfit estimate drive.ply -o out/ --orient viewpoint \\
      --viewpoint-columns x_origin,y_origin,z_origin  # a viewpoint per point, from the input
  graphfit estimate drive.txt -o out/ --columns x,y,z,sx,sy,sz --orient viewpoint \\
      --viewpoint-columns sx,sy,sz                    # the same from named text columns
  graphfit estimate survey/ -o out/ --workers 16  # in tiles on Dask, out of core
  graphfit estimate survey/ -o out/ --scheduler tcp://host:8786 --tile-points 500000
"""


def add_estimate_command(commands) -> None:
    """Adds ``estimate`` to the subcommands ``commands``."""
    estimate = commands.add_parser(
        "estimate",
        help="estimate the normals of point cloud files",
        description=ESTIMATE_HELP,
        formatter_class=FORMATTER,
    )
    estimate.add_argument("inputs", nargs="+", metavar="INPUT", help="point cloud files or folders")
    estimate.add_argument(
        "-o",
        "--output",
        required=True,
        help=f"output file (one input), or folder: <stem>{OUTPUT_SUFFIX}<extension> per input",
    )
    estimate.add_argument(
        "--columns",
        type=_parse_columns,
        metavar="NAMES",
        help="names of the columns of text/.npy inputs, e.g. x,y,z,r,g,b or x,y,z,nx,ny,nz "
        "(default: the file's header, else x,y,z,column4,...)",
    )
    estimate.add_argument(
        "--curvatures", action="store_true", help="also write the principal curvatures k1 k2"
    )
    estimate.add_argument(
        "--overwrite", action="store_true", help="allow an output to be one of the inputs"
    )
    estimate.add_argument("--checkpoint", help="a GraphFit checkpoint (default: the shipped model)")
    estimate.add_argument(
        "--threads", type=count_argument, help="torch threads (default: torch's setting, all cores)"
    )
    estimate.add_argument(
        "--batch-size",
        type=count_argument,
        default=DEFAULT_BATCH_SIZE,
        help="patches per network pass (default: %(default)s)",
    )
    estimate.add_argument(
        "--points-per-pass",
        type=count_argument,
        default=1,
        help="points one network pass serves through its fitted jet (faster, a little less "
        "accurate; default: %(default)s)",
    )
    estimate.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="arithmetic of the network's products: auto is bfloat16 where the CPU has it "
        "natively (AMX, AVX-512 BF16), float32 elsewhere (default: %(default)s)",
    )
    estimate.add_argument(
        "--orient",
        choices=ORIENTATIONS,
        help="orient the normals: mst (consistent: closed shapes outward, open surfaces such as "
        "terrain towards --direction), viewpoint (facing --viewpoint or --viewpoint-columns) or "
        "direction (along --direction) (default: unoriented)",
    )
    viewpoint = estimate.add_mutually_exclusive_group()
    viewpoint.add_argument(
        "--viewpoint",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="the position the normals face, for --orient viewpoint",
    )
    viewpoint.add_argument(
        "--viewpoint-columns",
        type=_parse_viewpoint_columns,
        metavar="NAMES",
        help="for --orient viewpoint, one viewpoint per point: three columns of each input "
        "that hold the point's sensor position, e.g. x_origin,y_origin,z_origin (LAS "
        "dimensions, PLY properties, text/.npy columns; see --columns)",
    )
    estimate.add_argument(
        "--direction",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="the side the normals face, for --orient direction and for open surfaces under "
        "--orient mst (default: 0 0 1, up)",
    )
    tiled = estimate.add_mutually_exclusive_group()
    tiled.add_argument(
        "--workers",
        type=count_argument,
        metavar="N",
        help="compute in tiles on a local Dask cluster of N single-threaded worker processes "
        '(graphfit.distributed; pip install "graphfit[distributed]")',
    )
    tiled.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="compute in tiles on the Dask cluster of this scheduler",
    )
    estimate.add_argument(
        "--tile-points",
        type=count_argument,
        metavar="M",
        help="points per tile (default 200,000); alone: tiles on a local cluster of one worker "
        "per core",
    )
    estimate.add_argument(
        "--one-cloud",
        action="store_true",
        help="in tiles, the inputs as one cloud (the tiles of one survey: neighbourhoods cross "
        "their borders), each written from its part",
    )
    add_patch_neighbors(estimate)
    add_support_passes(estimate)
    add_frame_flips(estimate)
    add_quiet(estimate)
    estimate.set_defaults(run=run_estimate)
