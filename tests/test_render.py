"""graphfit.render: the PNG decodes to the image written, and colours follow the values."""

import struct
import zlib

import numpy as np

from graphfit.render import render_panels, write_png


def decode_png(data: bytes) -> np.ndarray:
    """Minimal decoder for the 8-bit RGB, unfiltered PNGs that write_png produces."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    position, chunks = 8, {}
    while position < len(data):
        (length,) = struct.unpack(">I", data[position : position + 4])
        kind = data[position + 4 : position + 8]
        body = data[position + 8 : position + 8 + length]
        (crc,) = struct.unpack(">I", data[position + 8 + length : position + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        chunks[kind] = chunks.get(kind, b"") + body
        position += 12 + length
    width, height, depth, color_type = struct.unpack(">IIBB", chunks[b"IHDR"][:10])
    assert (depth, color_type) == (8, 2)
    rows = zlib.decompress(chunks[b"IDAT"])
    stride = 1 + 3 * width
    assert all(rows[r * stride] == 0 for r in range(height))  # filter type 0
    pixels = np.frombuffer(rows, dtype=np.uint8).reshape(height, stride)[:, 1:]
    return pixels.reshape(height, width, 3)


def test_png_round_trip(tmp_path, rng):
    image = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    write_png(tmp_path / "image.png", image)
    np.testing.assert_array_equal(decode_png((tmp_path / "image.png").read_bytes()), image)


def test_panels_colour_by_value(rng):
    points = rng.normal(size=(3000, 3))
    low, high = np.zeros(3000), np.full(3000, 100.0)  # above the maximum: clipped to the top
    image = render_panels(points, [low, high], maximum=30.0)
    height, width, _ = image.shape
    left, right = image[: width // 2, : width // 2], image[: width // 2, width // 2 :]
    drawn_left = left[(left != 255).any(-1)]
    drawn_right = right[(right != 255).any(-1)]
    assert len(drawn_left) > 1000 and len(drawn_right) > 1000  # the points are drawn
    np.testing.assert_array_equal(np.unique(drawn_left, axis=0), [[68, 1, 84]])  # ramp bottom
    np.testing.assert_array_equal(np.unique(drawn_right, axis=0), [[253, 231, 37]])  # ramp top
    assert height > width // 2  # the colour bar sits below the panels
