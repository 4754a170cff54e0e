"""Writing a file's normals next to everything it held, chunk by chunk, atomically.

The normals of a file's tiles are first gathered into a memory-mapped (N, 3) array in the run's
work folder; the output is then streamed from the input and that array into a temporary file in
the output folder, renamed over the output once complete. Formats:

==============  ===============================================================================
LAS/LAZ         every dimension, VLR and scale of the input kept; NormalX/Y/Z (float32) added
                (replaced if present); compressed if the output is .laz
NPY             the input's columns with normals: (N, 3) and (N, 6) inputs give (N, 6) (x, y, z,
                nx, ny, nz, as :mod:`graphfit.io` reads them), wider ones get 3 more columns
PLY, XYZ/TXT    read whole and written back with everything they held, normals added, by
                :func:`graphfit.io.write_point_cloud`
==============  ===============================================================================
"""

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from graphfit.distributed.sources import CHUNK_POINTS, Source, iterate_chunks

__all__ = ["LAS_NORMAL_NAMES", "write_output"]

LAS_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")
# Columns of an NPY file of points and normals (graphfit.io's convention).
_POINTS_AND_NORMALS = 6


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[Path]:
    """A temporary path in ``path``'s folder, with its suffix, renamed to ``path`` when the
    block succeeds and removed when it fails."""
    handle, temporary = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix
    )
    os.close(handle)
    try:
        yield Path(temporary)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_output(source: Source, output: Path, normals: np.ndarray, output_format: str) -> None:
    """Writes ``source``'s points (and attributes) with ``normals`` (N, 3) to ``output``.

    Args:
        source: the input file.
        output: the file to write (never the input: the caller checks).
        normals: (N, 3), e.g. memory-mapped, in the input's point order.
        output_format: "same" (the input's format) or "npy" ((N, 6) float64 points and normals).
    """
    with _atomic(output) as temporary:
        if output_format == "npy":
            columns = _POINTS_AND_NORMALS
            _write_npy(
                iterate_chunks(source), source.count, columns, np.float64, temporary, normals
            )
        elif source.kind == "las":
            _write_las(source, temporary, normals)
        elif source.kind == "npy":
            array = np.load(source.path, mmap_mode="r", allow_pickle=False)
            width = array.shape[1]
            columns = _POINTS_AND_NORMALS if width in (3, _POINTS_AND_NORMALS) else width + 3
            _write_npy(_npy_chunks(array), len(array), columns, array.dtype, temporary, normals)
        else:  # PLY and text: read whole anyway, written back with all they held
            from graphfit.io import read_point_cloud, write_point_cloud

            write_point_cloud(temporary, read_point_cloud(source.path), np.asarray(normals))


def _npy_chunks(array: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    for start in range(0, len(array), CHUNK_POINTS):
        yield start, np.asarray(array[start : start + CHUNK_POINTS])


def _write_npy(chunks, count: int, columns: int, dtype, path: Path, normals: np.ndarray) -> None:
    """An NPY of ``columns`` columns: the chunks' first ``columns - 3``, then the normals."""
    out = None
    for start, chunk in chunks:
        if out is None:
            out = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=(count, columns))
        stop = start + len(chunk)
        out[start:stop, : min(chunk.shape[1], columns - 3)] = chunk[:, : columns - 3]
        out[start:stop, columns - 3 :] = normals[start:stop]
    if out is None:  # no points at all
        np.save(path, np.zeros((0, columns), dtype=dtype))
        return
    out.flush()
    del out


def _write_las(source: Source, path: Path, normals: np.ndarray) -> None:
    import laspy

    with laspy.open(source.path) as reader:
        header = reader.header.copy()
        present = set(header.point_format.dimension_names)
        missing = [name for name in LAS_NORMAL_NAMES if name not in present]
        if missing:
            header.add_extra_dims(
                [laspy.ExtraBytesParams(name=name, type=np.float32) for name in missing]
            )
        compress = path.suffix.lower() == ".laz"
        with laspy.open(path, mode="w", header=header, do_compress=compress) as writer:
            start = 0
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                record = laspy.ScaleAwarePointRecord.zeros(len(chunk), header=header)
                for name in chunk.point_format.dimension_names:
                    record[name] = chunk[name]
                for axis, name in enumerate(LAS_NORMAL_NAMES):
                    record[name] = normals[start : start + len(chunk), axis].astype(np.float32)
                writer.write_points(record)
                start += len(chunk)
