"""Pictures of point clouds, drawn with matplotlib's Agg canvas (no display, no pyplot state).

Points are projected orthographically from a view (azimuth about z, then elevation). Only the
points on the surfaces nearest the viewer are drawn (a coarse depth buffer: a point is hidden
when a point in its cell of a grid over the picture lies well in front of it), far to near, so
that a closed shape's back does not show through its front. Clouds of more than 400,000 points
are drawn from a fixed sample. Two pictures:

* :func:`render_error_panels`: side-by-side panels of per-point values (the demo's angle errors)
  on one colour scale, with a title, a label per panel, a colour bar in degrees with ticks, and
  values above the scale drawn in a colour of their own, counted in the panel label.
* :func:`render_normals`: the normals themselves, as shading (brightness from the angle between
  each normal and the view direction: smooth surfaces look smooth, wrong normals show as
  speckle) or as hedgehog glyphs (a short segment along each normal, for a sample of points).

Every picture is written atomically (:func:`save_figure`).
"""

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from graphfit.io.atomic import atomic_path
from graphfit.validation import check_finite_rows, checked_points

__all__ = [
    "DEFAULT_AZIMUTH_DEG",
    "DEFAULT_ELEVATION_DEG",
    "NORMAL_STYLES",
    "PICTURE_EXTENSIONS",
    "render_error_panels",
    "check_picture_path",
    "render_normals",
    "save_figure",
    "view_rotation",
]

#: The default view: rotated by this about z, then tilted by the elevation about x.
DEFAULT_AZIMUTH_DEG = 35.0
DEFAULT_ELEVATION_DEG = 25.0
#: How :func:`render_normals` draws normals.
NORMAL_STYLES = ("shade", "glyphs")
#: File types the pictures can be written as (matplotlib's writers for them).
PICTURE_EXTENSIONS = (".png", ".pdf", ".svg")
# Resolution of the written pictures, and the size of one panel in inches (4.5 in at 90 dpi: a
# 405-pixel panel).
_DPI = 90
_PANEL_INCHES = 4.5
# Marker area (points^2) when N points are visible: this / N, about the part of a 4.5-inch panel
# (105,000 pt^2) a cloud's picture fills, so that the visible points cover it; within the bounds
# below.
_COVERED_AREA_PT2 = 80_000.0
_MARKER_AREA_BOUNDS = (0.5, 30.0)
# Colour of values above the colour scale (clipped), outside the viridis ramp.
_CLIPPED_COLOR = "#e8175d"
# Ticks of the error colour bar, and its length as a fraction of the picture's width.
_COLORBAR_TICKS = 7
_COLORBAR_SHRINK = 0.7
# The colour bar's length over its thickness: a thin strip under the panels.
_COLORBAR_ASPECT = 40
# Font sizes (points) of the picture's title, of each panel's title and of the glyphs' legend.
_TITLE_FONT_SIZE, _PANEL_TITLE_FONT_SIZE, _LEGEND_FONT_SIZE = 12, 10, 8
# Line width (points) of a normal's glyph.
_GLYPH_LINE_WIDTH = 0.8
# Glyphs: at most this many (a fixed sample), each this fraction of the cloud's extent long.
_MAX_GLYPHS = 700
_FACING_COLOR, _AWAY_COLOR = "#1f77b4", "#d62728"
_GLYPH_LENGTH = 0.045
_SAMPLE_SEED = 0
# Larger clouds are drawn from a fixed sample of this many points (matplotlib draws about a
# million markers in a few seconds, and a picture holds far fewer distinct ones).
_MAX_DRAWN_POINTS = 400_000
# Shading: brightness = floor + (1 - floor) * |cos| of the angle to the light, drawn on a ramp
# whose top is this far above 1 (so that the brightest points stay visible on white).
_SHADE_FLOOR = 0.15
_SHADE_HEADROOM = 1.2
# The light of the shading, in view coordinates (right, depth, up): from the upper left, behind
# the viewer.
_LIGHT = np.array([-0.4, -1.0, 0.5]) / np.linalg.norm([-0.4, -1.0, 0.5])
# Visibility: the picture is cut into square cells holding about this many points each (so that
# every cell of a surface holds some of its points), between the bounds below cells wide; a point
# is hidden when a point of its cell lies nearer than it by more than this many cell widths.
_POINTS_PER_CELL = 12
_CELLS_BOUNDS = (8, 400)
_VISIBILITY_DEPTH_CELLS = 1.5


def view_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3, 3) rotation whose rows are the view's right, depth (away from the viewer) and up
    axes: about z by the azimuth, then about x by the elevation."""
    azimuth, elevation = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    about_z = np.array(
        [[np.cos(azimuth), -np.sin(azimuth), 0], [np.sin(azimuth), np.cos(azimuth), 0], [0, 0, 1]]
    )
    about_x = np.array(
        [
            [1, 0, 0],
            [0, np.cos(elevation), -np.sin(elevation)],
            [0, np.sin(elevation), np.cos(elevation)],
        ]
    )
    return about_x @ about_z


def _view(points: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) screen coordinates (right, up) of every point, and the far-to-near drawing order
    of the visible ones among those drawn (all, or a fixed sample of
    :data:`_MAX_DRAWN_POINTS`)."""
    view = (points - points.mean(0)) @ rotation.T
    screen, depth = view[:, [0, 2]], view[:, 1]
    drawn = _sample(len(points))
    drawn = drawn[_visible(screen[drawn], depth[drawn])]
    return screen, drawn[np.argsort(depth[drawn])[::-1]]


def _visible(screen: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(N,) bool: the points not hidden behind a nearer surface (a coarse depth buffer)."""
    extent = float(np.ptp(screen, axis=0).max()) or 1.0
    # a surface seen face-on holds about half of a closed shape's points
    width = int(np.clip(np.sqrt(len(screen) / 2 / _POINTS_PER_CELL), *_CELLS_BOUNDS))
    cells = np.floor((screen - screen.min(0)) / extent * (width - 1)).astype(int)
    cell = cells[:, 0] * width + cells[:, 1]
    nearest = np.full(width**2, np.inf)
    np.minimum.at(nearest, cell, depth)
    return depth <= nearest[cell] + _VISIBILITY_DEPTH_CELLS * extent / width


def _marker_area(count: int) -> float:
    return float(np.clip(_COVERED_AREA_PT2 / max(count, 1), *_MARKER_AREA_BOUNDS))


def _check_view(azimuth_deg: float, elevation_deg: float, owner: str) -> np.ndarray:
    """The view's rotation; a ValueError for angles that are not finite numbers."""
    for name, value in (("azimuth_deg", azimuth_deg), ("elevation_deg", elevation_deg)):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise TypeError(f"{owner}: expected {name} as a number, got {value!r}")
        if not np.isfinite(value):
            raise ValueError(f"{owner}: expected a finite {name}, got {value!r}")
    return view_rotation(azimuth_deg, elevation_deg)


def _sample(count: int) -> np.ndarray:
    """The points drawn: all, or a fixed sample of :data:`_MAX_DRAWN_POINTS` of them."""
    if count <= _MAX_DRAWN_POINTS:
        return np.arange(count)
    return np.sort(np.random.default_rng(_SAMPLE_SEED).permutation(count)[:_MAX_DRAWN_POINTS])


def _blank_axes(axes) -> None:
    axes.set_aspect("equal")
    axes.set_xticks([])
    axes.set_yticks([])
    for spine in axes.spines.values():
        spine.set_visible(False)


def check_picture_path(path: str | os.PathLike[str], owner: str) -> Path:
    """``path`` as a Path, checked before any work: a file name ending in one of
    :data:`PICTURE_EXTENSIONS`, in a folder that exists.

    Raises:
        ValueError: another extension, or a folder. FileNotFoundError: the folder is missing.
    """
    target = Path(path)
    if target.suffix.lower() not in PICTURE_EXTENSIONS or target.is_dir():
        raise ValueError(
            f"{owner}: expected a picture file ending in one of {PICTURE_EXTENSIONS}, got "
            f"{str(target)!r}"
        )
    if not target.parent.is_dir():
        raise FileNotFoundError(f"{owner}: the folder of {str(target)!r} does not exist")
    return target


def save_figure(figure: Figure, path: str | os.PathLike[str], owner: str) -> Path:
    """Writes ``figure`` to ``path`` (checked by :func:`check_picture_path`) atomically: a
    temporary file beside it, renamed over it when complete, as the type its extension names.

    Raises:
        ValueError, FileNotFoundError: those of :func:`check_picture_path`.
    """
    target = check_picture_path(path, owner)
    extension = target.suffix.lower()
    with atomic_path(target) as temporary:
        # optimize: a smaller PNG (Pillow's stronger compression), the same pixels
        options = {"pil_kwargs": {"optimize": True}} if extension == ".png" else {}
        figure.savefig(temporary, format=extension[1:], dpi=_DPI, **options)
    return target


def render_error_panels(
    path: str | os.PathLike[str],
    points: np.ndarray,
    panels: Sequence[tuple[str, np.ndarray]],
    maximum: float,
    *,
    title: str,
    unit: str = "degrees",
    azimuth_deg: float = DEFAULT_AZIMUTH_DEG,
    elevation_deg: float = DEFAULT_ELEVATION_DEG,
) -> Path:
    """Writes side-by-side pictures of the same cloud coloured by per-point values.

    Args:
        path: the picture file (:data:`PICTURE_EXTENSIONS`).
        points: (N, 3) coordinates.
        panels: (label, (N,) values) per panel, left to right; each label gets the count of
            values above ``maximum`` appended.
        maximum: the top of the colour scale (from 0); larger values are drawn in a colour of
            their own, shown by the colour bar's arrow.
        title: the picture's title.
        unit: the values' unit, on the colour bar.
        azimuth_deg, elevation_deg: the view (:func:`view_rotation`).

    Returns:
        The path written.

    Raises:
        ValueError: naming the argument, for points that are not (N, 3) and finite, no panels,
            values of another length, or a maximum that is not positive.
    """
    owner = "render_error_panels"
    points = checked_points(owner, points)
    if not panels:
        raise ValueError(f"{owner}: expected at least one (label, values) panel, got none")
    if not maximum > 0:
        raise ValueError(f"{owner}: expected maximum > 0, got {maximum!r}")
    screen, order = _view(points, _check_view(azimuth_deg, elevation_deg, owner))
    colormap = colormaps["viridis"].with_extremes(over=_CLIPPED_COLOR)
    scale = Normalize(0.0, maximum)
    figure = Figure(figsize=(_PANEL_INCHES * len(panels), _PANEL_INCHES + 1), layout="constrained")
    all_axes = []
    area = _marker_area(len(order))
    for column, (label, values) in enumerate(panels):
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (len(points),):
            raise ValueError(
                f"{owner}: expected values of shape ({len(points)},) for panel {label!r}, got "
                f"{values.shape}"
            )
        axes = figure.add_subplot(1, len(panels), column + 1)
        all_axes.append(axes)
        drawn = axes.scatter(
            *screen[order].T, c=values[order], s=area, cmap=colormap, norm=scale, linewidths=0
        )
        clipped = float(np.mean(values > maximum) * 100)
        axes.set_title(
            f"{label}\n{clipped:.1f}% of points above {maximum:g} {unit}",
            fontsize=_PANEL_TITLE_FONT_SIZE,
        )
        _blank_axes(axes)
    bar = figure.colorbar(
        drawn,
        ax=all_axes,
        location="bottom",
        shrink=_COLORBAR_SHRINK,
        aspect=_COLORBAR_ASPECT,
        extend="max",
    )
    bar.set_ticks(np.linspace(0.0, maximum, _COLORBAR_TICKS))
    bar.set_label(f"{unit} (arrow: above {maximum:g}, drawn in pink)")
    figure.suptitle(title, fontsize=_TITLE_FONT_SIZE)
    return save_figure(figure, path, owner)


def render_normals(
    path: str | os.PathLike[str],
    points: np.ndarray,
    normals: np.ndarray,
    *,
    style: str = "shade",
    azimuth_deg: float = DEFAULT_AZIMUTH_DEG,
    elevation_deg: float = DEFAULT_ELEVATION_DEG,
    title: str | None = None,
) -> Path:
    """Writes a picture of a cloud's normals from a view.

    Args:
        path: the picture file (:data:`PICTURE_EXTENSIONS`).
        points: (N, 3) coordinates.
        normals: (N, 3) normals (any signs; zero rows draw dark).
        style: "shade": each point's brightness is |cos| of the angle between its normal and
            a light from the upper left behind the viewer (unoriented normals shade alike);
            "glyphs": grey points and, for up to 700 of the points not hidden by a nearer
            surface (a fixed sample), a segment along the normal, blue where it faces the
            viewer, red where it faces away (on a visible surface: a flipped normal).
        azimuth_deg, elevation_deg: the view (:func:`view_rotation`).
        title: the picture's title; default: the style and the view.

    Returns:
        The path written.

    Raises:
        ValueError: naming the argument, for points that are not (N, 3) and finite, normals
            of another shape or not finite, or an unknown style.
    """
    owner = "render_normals"
    points = checked_points(owner, points)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != points.shape:
        raise ValueError(
            f"{owner}: expected normals of the points' shape {points.shape}, got {normals.shape}"
        )
    check_finite_rows(owner, "normals", normals)
    if style not in NORMAL_STYLES:
        raise ValueError(f"{owner}: expected style in {NORMAL_STYLES}, got {style!r}")
    rotation = _check_view(azimuth_deg, elevation_deg, owner)
    screen, order = _view(points, rotation)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    unit = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    in_view = unit @ rotation.T  # (right, depth, up)
    figure = Figure(figsize=(_PANEL_INCHES + 1, _PANEL_INCHES + 1), layout="constrained")
    axes = figure.add_subplot()
    area = _marker_area(len(order))
    if style == "shade":
        brightness = _SHADE_FLOOR + (1 - _SHADE_FLOOR) * np.abs(in_view @ _LIGHT)
        axes.scatter(
            *screen[order].T, c=brightness[order], s=area, cmap="bone", vmin=0,
            vmax=_SHADE_HEADROOM, linewidths=0,
        )  # fmt: skip
    else:
        axes.scatter(*screen[order].T, c="0.75", s=area, linewidths=0)
        sample = np.random.default_rng(_SAMPLE_SEED).permutation(order)[:_MAX_GLYPHS]
        extent = float(np.ptp(screen, axis=0).max()) or 1.0
        tips = screen[sample] + _GLYPH_LENGTH * extent * in_view[sample][:, [0, 2]]
        facing = in_view[sample, 1] <= 0  # the depth axis points away from the viewer
        for side, color, label in (
            (True, _FACING_COLOR, "facing the viewer"),
            (False, _AWAY_COLOR, "facing away"),
        ):
            chosen = facing == side
            segments = np.stack([screen[sample][chosen], tips[chosen]], axis=1)
            axes.add_collection(
                LineCollection(segments, colors=color, linewidths=_GLYPH_LINE_WIDTH, label=label)
            )
        axes.legend(loc="lower right", fontsize=_LEGEND_FONT_SIZE, frameon=False)
    _blank_axes(axes)
    axes.autoscale_view()
    shown = title or (
        f"normals of {len(points):,} points ({style}), view azimuth {azimuth_deg:g} deg, "
        f"elevation {elevation_deg:g} deg"
    )
    axes.set_title(shown, fontsize=_PANEL_TITLE_FONT_SIZE)
    return save_figure(figure, path, owner)
