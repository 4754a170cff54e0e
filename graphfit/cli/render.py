"""``graphfit render``: a picture of the normals stored in a point cloud file."""

import argparse

from graphfit.cli.common import FORMATTER, add_quiet
from graphfit.io import read_point_cloud
from graphfit.render import (
    DEFAULT_AZIMUTH_DEG,
    DEFAULT_ELEVATION_DEG,
    NORMAL_STYLES,
    PICTURE_EXTENSIONS,
    check_picture_path,
    render_normals,
)

__all__ = ["add_render_command", "run_render"]


def run_render(args: argparse.Namespace) -> int:
    """Runs ``graphfit render``; returns the exit code (0)."""
    check_picture_path(args.output, "--output")
    cloud = read_point_cloud(args.input)
    if cloud.normals is None:
        raise ValueError(
            f"{args.input} holds no normals (nx ny nz, or NormalX/Y/Z): add them with "
            "graphfit estimate first"
        )
    written = render_normals(
        args.output,
        cloud.points,
        cloud.normals,
        style=args.style,
        azimuth_deg=args.azimuth,
        elevation_deg=args.elevation,
    )
    if not args.quiet:
        print(f"wrote {written} ({len(cloud.points):,} points, {args.style})")
    return 0


def add_render_command(commands) -> None:
    """Adds ``render`` to the subcommands ``commands``."""
    render = commands.add_parser(
        "render",
        help="draw the normals of a point cloud file",
        description="Draws the normals stored in a point cloud file (any format graphfit "
        "reads, e.g. the output of graphfit estimate) from a view: as shading (smooth "
        "surfaces look smooth, wrong normals show as speckle) or as glyphs (a segment along "
        "the normals of a sample of the visible points: blue facing the viewer, red facing "
        "away, i.e. flipped on a visible surface).\n\n"
        "Examples:\n  graphfit render scan_normals.ply -o view.png\n"
        "  graphfit render scan_normals.laz -o glyphs.png --style glyphs --azimuth 120 "
        "--elevation 40",
        formatter_class=FORMATTER,
    )
    render.add_argument("input", help="point cloud file with normals")
    render.add_argument(
        "-o", "--output", required=True, help=f"picture file ({', '.join(PICTURE_EXTENSIONS)})"
    )
    render.add_argument(
        "--style", choices=NORMAL_STYLES, default="shade", help="(default: %(default)s)"
    )
    render.add_argument(
        "--azimuth",
        type=float,
        default=DEFAULT_AZIMUTH_DEG,
        help="view rotation about z, degrees (default: %(default)s)",
    )
    render.add_argument(
        "--elevation",
        type=float,
        default=DEFAULT_ELEVATION_DEG,
        help="view tilt above the horizon, degrees (default: %(default)s)",
    )
    add_quiet(render)
    render.set_defaults(run=run_render)
