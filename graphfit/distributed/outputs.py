"""Writing a file's normals next to everything it held, chunk by chunk, atomically.

The normals (and curvatures) of a file's tiles are first gathered into memory-mapped arrays in
the run's work folder; the output is then streamed from the input and those arrays into a
temporary file in the output folder, renamed over the output once complete. Formats, as
:mod:`graphfit.io` writes them:

==============  ===============================================================================
LAS/LAZ         every dimension, VLR and scale of the input kept; NormalX/Y/Z (float32) added
                (replaced if present), with curvatures Curvature = (k1 + k2) / 2, K1, K2;
                compressed if the output is .laz
NPY             every column of the input kept, then nx ny nz (then k1 k2), in its dtype
PLY, text       read whole and written back with everything they held, normals added, by
                :func:`graphfit.io.write_point_cloud` (text: .xyz .txt .pts .csv)
==============  ===============================================================================

An ``.npy`` output of another format holds x y z nx ny nz (then k1 k2), float64.
"""

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from graphfit.distributed.sources import CHUNK_POINTS, Source, iterate_chunks
from graphfit.io import (
    LAS_CURVATURE_NAMES,
    LAS_NORMAL_NAMES,
    read_point_cloud,
    write_point_cloud,
)
from graphfit.io.atomic import atomic_path

__all__ = ["write_output"]

# Columns of the normals and of the curvatures in an NPY output.
_NORMAL_COLUMNS, _CURVATURE_COLUMNS = 3, 2


def write_output(
    source: Source,
    output: Path,
    normals: np.ndarray,
    output_format: str,
    curvatures: np.ndarray | None = None,
) -> None:
    """Writes ``source``'s points (and attributes) with ``normals`` to ``output``.

    Args:
        source: the input file.
        output: the file to write (never the input: the caller checks).
        normals: (N, 3), e.g. memory-mapped, in the input's point order.
        output_format: "same" (the input's format) or "npy" (points, normals, float64).
        curvatures: (N, 2) k1 >= k2 to write too, or None.
    """
    extra = 0 if curvatures is None else _CURVATURE_COLUMNS
    with atomic_path(output) as temporary:
        if output_format == "npy":
            columns = 3 + _NORMAL_COLUMNS + extra
            chunks = iterate_chunks(source)
            _write_npy(chunks, source.count, columns, np.float64, temporary, normals, curvatures)
        elif source.kind == "las":
            _write_las(source, temporary, normals, curvatures)
        elif source.kind == "npy":
            array = np.load(source.path, mmap_mode="r", allow_pickle=False)
            columns = array.shape[1] + _NORMAL_COLUMNS + extra
            chunks = _npy_chunks(array)
            _write_npy(chunks, len(array), columns, array.dtype, temporary, normals, curvatures)
        else:  # PLY and text: read whole anyway, written back with all they held
            write_point_cloud(
                temporary,
                read_point_cloud(source.path),
                np.asarray(normals),
                curvatures=None if curvatures is None else np.asarray(curvatures),
            )


def _npy_chunks(array: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    for start in range(0, len(array), CHUNK_POINTS):
        yield start, np.asarray(array[start : start + CHUNK_POINTS])


def _write_npy(chunks, count, columns, dtype, path: Path, normals, curvatures) -> None:
    """An NPY of ``columns`` columns: the chunks' columns, the normals, the curvatures."""
    extra = 0 if curvatures is None else _CURVATURE_COLUMNS
    kept = columns - _NORMAL_COLUMNS - extra
    if not count:  # a file cannot map zero bytes
        np.save(path, np.zeros((0, columns), dtype=dtype))
        return
    out = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=(count, columns))
    for start, chunk in chunks:
        stop = start + len(chunk)
        out[start:stop, :kept] = chunk[:, :kept]
        out[start:stop, kept : kept + _NORMAL_COLUMNS] = normals[start:stop]
        if curvatures is not None:
            out[start:stop, kept + _NORMAL_COLUMNS :] = curvatures[start:stop]
    out.flush()
    del out


def _write_las(source: Source, path: Path, normals: np.ndarray, curvatures) -> None:
    import laspy

    names = LAS_NORMAL_NAMES + (() if curvatures is None else LAS_CURVATURE_NAMES)
    with laspy.open(source.path) as reader:
        header = reader.header.copy()
        present = set(header.point_format.dimension_names)
        missing = [name for name in names if name not in present]
        if missing:
            header.add_extra_dims(
                [laspy.ExtraBytesParams(name=name, type=np.float32) for name in missing]
            )
        compress = path.suffix.lower() == ".laz"
        with laspy.open(path, mode="w", header=header, do_compress=compress) as writer:
            start = 0
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                stop = start + len(chunk)
                record = laspy.ScaleAwarePointRecord.zeros(len(chunk), header=header)
                for name in chunk.point_format.dimension_names:
                    record[name] = chunk[name]
                values = [normals[start:stop, axis] for axis in range(3)]
                if curvatures is not None:
                    k1, k2 = curvatures[start:stop, 0], curvatures[start:stop, 1]
                    values += [(k1 + k2) / 2, k1, k2]  # mean curvature, then k1 >= k2
                for name, value in zip(names, values, strict=True):
                    record[name] = np.asarray(value, dtype=np.float32)
                writer.write_points(record)
                start = stop
