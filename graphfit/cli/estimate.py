"""``graphfit estimate``: point cloud files in, the same files with normals out.

A run checks every argument and output (:func:`graphfit.files.output_paths`) before it reads
anything, then calls :func:`graphfit.files.estimate_file` once per input, or hands the files to
:func:`graphfit.distributed.estimate_file_pairs` for tiles on Dask.
"""

import argparse
from collections.abc import Sequence
from pathlib import Path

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
from graphfit.files import OUTPUT_SUFFIX, estimate_file, output_paths, viewpoints_from_columns
from graphfit.inference import DEFAULT_BATCH_SIZE
from graphfit.io import COLUMN_NAMED_EXTENSIONS, read_point_cloud
from graphfit.network_passes import ALL_SUPPORT_PASSES, DEFAULT_FRAME_FLIPS
from graphfit.nn.precision import PRECISIONS
from graphfit.orient import ORIENTATIONS

__all__ = ["ESTIMATE_HELP", "add_estimate_command", "run_estimate"]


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
            **options,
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
