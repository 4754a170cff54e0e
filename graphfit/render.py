"""Pictures of per-point values on a point cloud, written as PNG with no plotting library.

Points are projected orthographically from a fixed three-quarter view, splatted as small squares
with a depth buffer (nearest point wins), and coloured by a perceptual colour ramp.
"""

import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["render_panels", "write_png"]

# A perceptually ordered ramp from dark blue (low) through green to yellow (high): anchor
# colours of the viridis map, interpolated linearly.
_RAMP = np.array([
    [68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
    [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37],
], dtype=np.float64)  # fmt: skip
_BACKGROUND = 255
_PANEL_SIZE = 480  # pixels per side of one panel
_MARGIN = 16
_SPLAT_RADIUS = 2  # a point covers (2r + 1)^2 pixels
_COLORBAR_HEIGHT = 14
# View: rotate about z by 35 degrees, then tilt by 25 degrees about x.
_VIEW_AZIMUTH_DEG = 35.0
_VIEW_ELEVATION_DEG = 25.0


def _colors(values: np.ndarray, maximum: float) -> np.ndarray:
    """(N, 3) uint8 colours of values clipped to [0, maximum]."""
    position = np.clip(values / maximum, 0.0, 1.0) * (len(_RAMP) - 1)
    low = np.floor(position).astype(int).clip(0, len(_RAMP) - 2)
    fraction = (position - low)[:, None]
    return (_RAMP[low] * (1 - fraction) + _RAMP[low + 1] * fraction).round().astype(np.uint8)


def _view_rotation() -> np.ndarray:
    azimuth = np.deg2rad(_VIEW_AZIMUTH_DEG)
    elevation = np.deg2rad(_VIEW_ELEVATION_DEG)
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


def _panel(points: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(S, S, 3) image of the points seen along the view's -y axis (x right, z up)."""
    view = (points - points.mean(0)) @ _view_rotation().T
    right, depth, up = view[:, 0], view[:, 1], view[:, 2]
    extent = max(np.ptp(right), np.ptp(up), 1e-12)
    usable = _PANEL_SIZE - 2 * _MARGIN
    columns = ((right - right.min()) / extent * (usable - 1) + _MARGIN).round().astype(int)
    rows = ((up.max() - up) / extent * (usable - 1) + _MARGIN).round().astype(int)
    image = np.full((_PANEL_SIZE, _PANEL_SIZE, 3), _BACKGROUND, dtype=np.uint8)
    nearest = np.full((_PANEL_SIZE, _PANEL_SIZE), np.inf)
    order = np.argsort(depth)[::-1]  # far to near: nearer points overwrite
    for dy in range(-_SPLAT_RADIUS, _SPLAT_RADIUS + 1):
        for dx in range(-_SPLAT_RADIUS, _SPLAT_RADIUS + 1):
            r = np.clip(rows[order] + dy, 0, _PANEL_SIZE - 1)
            c = np.clip(columns[order] + dx, 0, _PANEL_SIZE - 1)
            closer = depth[order] <= nearest[r, c]
            image[r[closer], c[closer]] = colors[order][closer]
            nearest[r[closer], c[closer]] = depth[order][closer]
    return image


def render_panels(points: np.ndarray, values: Sequence[np.ndarray], maximum: float) -> np.ndarray:
    """Side-by-side panels of the same cloud coloured by each array of per-point ``values``,
    on one colour scale [0, maximum], with a colour bar (low left, high right) underneath.

    Args:
        points: (N, 3) coordinates.
        values: one (N,) array per panel.
        maximum: the value shown in the brightest colour (larger values are clipped).

    Returns:
        (H, W, 3) uint8 RGB image.
    """
    panels = [
        _panel(np.asarray(points, dtype=np.float64), _colors(np.asarray(v), maximum))
        for v in values
    ]
    picture = np.concatenate(panels, axis=1)
    ramp = _colors(np.linspace(0, maximum, picture.shape[1] - 2 * _MARGIN), maximum)
    bar = np.full((_COLORBAR_HEIGHT + _MARGIN, picture.shape[1], 3), _BACKGROUND, np.uint8)
    bar[:_COLORBAR_HEIGHT, _MARGIN:-_MARGIN] = ramp[None]
    return np.concatenate([picture, bar], axis=0)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Writes an (H, W, 3) uint8 RGB image as an 8-bit PNG (zlib, no filtering)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width, _ = image.shape
    raw = b"".join(b"\x00" + image[row].tobytes() for row in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    Path(path).write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )
