"""Point sources that tiles read their own points from, chunk by chunk, without loading a file.

A :class:`Source` is one file: LAS/LAZ read with laspy's chunked reader, NPY memory-mapped, PLY
and text (.xyz, .txt, .pts, .csv) read whole through :func:`graphfit.io.read_point_cloud`
(those formats have no random access; a worker keeps the last one it read). Sources are small
picklable descriptions (a path and a kind), so that what travels to a worker is the path, never
the points.
"""

import functools
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphfit.io import LAS_EXTENSIONS, TEXT_EXTENSIONS, read_point_cloud

__all__ = ["CHUNK_POINTS", "Box", "Source", "open_source", "read_box"]

#: Points per chunk of every chunked read (24 bytes each as float64 coordinates: 48 MB).
CHUNK_POINTS = 2_000_000

# Formats without random access, read whole.
_WHOLE_FILE_SUFFIXES = (".ply", *TEXT_EXTENSIONS)
# Sources are named in the messages of the package's public functions.
_OWNER = "graphfit.distributed"


@dataclass(frozen=True)
class Box:
    """An axis-aligned region ``lower <= p <= upper`` (inclusive; +-inf for an open side)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: which of ``points`` (n, 3) lie in the box."""
        return np.all((points >= self.lower) & (points <= self.upper), axis=1)

    def meets(self, lower: np.ndarray, upper: np.ndarray) -> bool:
        """Whether the box overlaps the bounds ``lower``, ``upper`` (3,) of a source."""
        return bool(
            np.all(np.asarray(self.upper) >= lower) and np.all(np.asarray(self.lower) <= upper)
        )


@dataclass(frozen=True)
class Source:
    """One input file of points.

    Attributes:
        path: the file (absolute).
        kind: "las", "npy" or "whole" (PLY or text, read whole).
        count: number of points.
        lower, upper: (3,) bounds of its points, as tuples.
        signature: size and modification time, so that a changed file is never mistaken for the
            one whose tiles a work folder holds.
    """

    path: str
    kind: str
    count: int
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    signature: tuple[int, int]


def open_source(path: str | os.PathLike[str]) -> Source:
    """Describes a point file: its kind, point count and bounds (one pass over an NPY or a
    PLY/XYZ file; the header of a LAS/LAZ file).

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file, for an unsupported extension, an array that is not (N, 3+)
            floats, a non-finite point (naming its row), or a file that cannot be parsed.
    """
    path = Path(path).absolute()
    suffix = path.suffix.lower()
    if suffix not in (*LAS_EXTENSIONS, ".npy", *_WHOLE_FILE_SUFFIXES):
        raise ValueError(
            f"{_OWNER}: unsupported point cloud format {path.suffix!r} of {path}; expected one of "
            f"{', '.join((*LAS_EXTENSIONS, '.npy', *_WHOLE_FILE_SUFFIXES))}"
        )
    if not path.is_file():
        raise FileNotFoundError(f"{_OWNER}: no such point cloud file: {path}")
    stat = path.stat()
    signature = (stat.st_size, stat.st_mtime_ns)
    try:
        if suffix in LAS_EXTENSIONS:
            import laspy

            with laspy.open(str(path)) as reader:
                header = reader.header
                count = int(header.point_count)
                lower, upper = np.asarray(header.mins), np.asarray(header.maxs)
            kind = "las"
        else:
            kind = "npy" if suffix == ".npy" else "whole"
            source = Source(str(path), kind, 0, (0.0,) * 3, (0.0,) * 3, signature)
            lower, upper = np.full(3, np.inf), np.full(3, -np.inf)
            count = 0
            for start, points in iterate_chunks(source):
                finite = np.isfinite(points).all(1)
                if not finite.all():
                    row = int(np.flatnonzero(~finite)[0])
                    raise ValueError(
                        f"expected finite points, got {points[row].tolist()} at row {start + row}"
                    )
                count += len(points)
                if len(points):
                    lower = np.minimum(lower, points.min(0))
                    upper = np.maximum(upper, points.max(0))
    except (OSError, ValueError) as error:
        raise ValueError(f"{_OWNER}: could not read {path}: {error}") from error
    except Exception as error:  # laspy and plyfile raise their own types for corrupt files
        raise ValueError(f"{_OWNER}: could not read {path}: {error!r}") from error
    return Source(
        str(path), kind, count, tuple(map(float, lower)), tuple(map(float, upper)), signature
    )


def iterate_chunks(source: Source) -> Iterator[tuple[int, np.ndarray]]:
    """The points of ``source`` in order, as (start, (n, 3) float64) chunks of up to
    :data:`CHUNK_POINTS` points, ``start`` the position of the chunk's first point in the file.

    Raises:
        ValueError: an NPY file that does not hold an (N, 3) or wider float array; naming the
            file, any failure of a LAS/LAZ or PLY/XYZ reader (a file truncated or corrupt
            after its header), so that a task's error says which input it was.
    """
    if source.kind == "npy":
        yield from _chunks(source)
        return
    try:
        yield from _chunks(source)
    except Exception as error:  # laspy, lazrs and plyfile raise their own types
        raise ValueError(f"{_OWNER}: could not read {source.path}: {error!r}") from error


def _chunks(source: Source) -> Iterator[tuple[int, np.ndarray]]:
    """:func:`iterate_chunks` without its error wrapping."""
    if source.kind == "las":
        import laspy

        with laspy.open(source.path) as reader:
            start = 0
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                points = np.stack(
                    [np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], 1
                )
                yield start, points.astype(np.float64, copy=False)
                start += len(points)
    elif source.kind == "npy":
        array = np.load(source.path, mmap_mode="r", allow_pickle=False)
        if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind != "f":
            raise ValueError(
                f"expected an (N, 3) (or wider) float array, got shape {array.shape} and dtype "
                f"{array.dtype}"
            )
        for start in range(0, array.shape[0], CHUNK_POINTS):
            yield start, np.asarray(array[start : start + CHUNK_POINTS, :3], dtype=np.float64)
    else:
        points = _whole_file(source.path, source.signature)
        for start in range(0, points.shape[0], CHUNK_POINTS):
            yield start, points[start : start + CHUNK_POINTS]


@functools.lru_cache(maxsize=1)
def _whole_file(path: str, signature: tuple[int, int]) -> np.ndarray:
    """The points of a PLY or text file; the last one read stays cached, keyed by its
    signature, because every tile of such a file reads all of it."""
    return np.ascontiguousarray(read_point_cloud(path).points, dtype=np.float64)


def read_box(sources: list[Source], box: Box) -> tuple[np.ndarray, np.ndarray]:
    """The points of ``sources`` (one cloud, numbered source after source) inside ``box``.

    Args:
        sources: the cloud's files, in the order that numbers its points.
        box: the region to read.

    Returns:
        ``(points, indices)``: (n, 3) float64 and their (n,) int64 positions in the cloud,
        ascending (the order of the cloud, which ties between equal distances follow).
    """
    points, indices = [], []
    offset = 0
    for source in sources:
        if source.count and box.meets(np.asarray(source.lower), np.asarray(source.upper)):
            for start, chunk in iterate_chunks(source):
                inside = np.flatnonzero(box.contains(chunk))
                points.append(chunk[inside])
                indices.append(offset + start + inside)
        offset += source.count
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(points), np.concatenate(indices).astype(np.int64)
