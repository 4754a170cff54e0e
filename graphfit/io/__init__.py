"""Reading and writing point clouds without losing anything; the format follows the extension.

=====================  ===================================================================
``.las .laz``          LAS/LAZ (laspy, LAZ through lazrs): normals become extra dimensions
                       NormalX/Y/Z of the input's own file (:mod:`graphfit.io.las`)
``.ply``               PLY (plyfile): every element and property kept, normals nx ny nz
                       (:mod:`graphfit.io.ply`)
``.xyz .txt .pts .csv``  text, every column kept as written, headers understood
                       (:mod:`graphfit.io.text`)
``.npy``               an (N, C >= 3) or structured array, every column kept
                       (:mod:`graphfit.io.npy`)
``.off .obj .stl``     meshes, read only (trimesh); ``.e57`` (pye57) and ``.pcd`` (pypcd4),
                       read only, with the optional extras ``e57`` / ``pcd``
                       (:mod:`graphfit.io.mesh`)
=====================  ===================================================================

:func:`read_point_cloud` returns a :class:`PointCloud` that carries its file's own data;
:func:`write_point_cloud` writes it back in the same format with the normals (and curvatures)
added, every other value bit for bit, or converts it to another format. Every write goes to a
temporary file in the target's folder, renamed over the target when complete
(:func:`atomic_path`), and a file is never written over the cloud's own input unless
``overwrite=True``.
"""

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from graphfit.io.atomic import atomic_path
from graphfit.io.cloud import CURVATURE_NAMES, NORMAL_NAMES, PointCloud, check_estimates
from graphfit.io.las import (
    LAS_CURVATURE_NAMES,
    LAS_EXTENSIONS,
    LAS_NORMAL_NAMES,
    read_las,
    write_las,
)
from graphfit.io.mesh import TRIMESH_EXTENSIONS, read_e57, read_mesh, read_pcd
from graphfit.io.npy import read_npy, write_npy
from graphfit.io.ply import read_ply, write_ply
from graphfit.io.text import TEXT_EXTENSIONS, read_text, write_text

__all__ = [
    "COLUMN_NAMED_EXTENSIONS",
    "CURVATURE_NAMES",
    "LAS_CURVATURE_NAMES",
    "LAS_EXTENSIONS",
    "LAS_NORMAL_NAMES",
    "NORMAL_NAMES",
    "PointCloud",
    "SUPPORTED_EXTENSIONS",
    "TEXT_EXTENSIONS",
    "WRITABLE_EXTENSIONS",
    "atomic_path",
    "check_output_path",
    "read_point_cloud",
    "write_point_cloud",
]

_READERS = {
    **dict.fromkeys(LAS_EXTENSIONS, read_las),
    ".ply": read_ply,
    **dict.fromkeys(TEXT_EXTENSIONS, read_text),
    ".npy": read_npy,
    **dict.fromkeys(TRIMESH_EXTENSIONS, read_mesh),
    ".e57": read_e57,
    ".pcd": read_pcd,
}
_WRITERS = {
    **dict.fromkeys(LAS_EXTENSIONS, write_las),
    ".ply": write_ply,
    **dict.fromkeys(TEXT_EXTENSIONS, write_text),
    ".npy": write_npy,
}
#: Extensions whose readers take column names (formats whose columns may carry no names).
COLUMN_NAMED_EXTENSIONS = (*TEXT_EXTENSIONS, ".npy")
#: Extensions :func:`read_point_cloud` reads.
SUPPORTED_EXTENSIONS = tuple(_READERS)
#: Extensions :func:`write_point_cloud` writes.
WRITABLE_EXTENSIONS = tuple(_WRITERS)


def _extension(path: Path, known: Sequence[str], verb: str, kind: str = "point cloud") -> str:
    extension = path.suffix.lower()
    if extension not in known:
        raise ValueError(
            f"cannot {verb} {kind} format {path.suffix or '(no extension)'!r} of {path}; "
            f"expected one of {', '.join(known)}"
        )
    return extension


def read_point_cloud(
    path: str | os.PathLike[str], *, columns: Sequence[str] | None = None
) -> PointCloud:
    """Reads a point cloud file; the format follows the extension (see the module docstring).

    Args:
        path: the file.
        columns: names of the columns of a text or ``.npy`` file, one per column (x, y, z
            among them; nx, ny, nz for normals), overriding its header; default: the header's
            names, else x, y, z, column4, ...

    Returns:
        :class:`PointCloud`: float64 points, the normals stored in the file (None if there are
        none), every other per-point value as ``attributes``, and the file's own data.

    Raises:
        FileNotFoundError: no such file.
        ImportError: an E57/PCD file without its optional extra (named in the message).
        ValueError: an unknown extension, ``columns`` for another format, or a file that is
            not of its format, holds no points or has no x, y, z (naming the file).
    """
    path = Path(path)
    extension = _extension(path, SUPPORTED_EXTENSIONS, "read")
    if not path.is_file():
        raise FileNotFoundError(f"no such point cloud file: {path}")
    if columns is None:
        return _READERS[extension](path)
    if extension not in COLUMN_NAMED_EXTENSIONS:
        raise ValueError(
            f"columns name the columns of text and .npy files only, got columns={columns!r} "
            f"for {path}"
        )
    return _READERS[extension](path, columns)


def check_output_path(
    path: str | os.PathLike[str],
    inputs: Sequence[str | os.PathLike[str]] = (),
    *,
    overwrite: bool = False,
    extensions: Sequence[str] = WRITABLE_EXTENSIONS,
    kind: str = "point cloud",
) -> Path:
    """Checks, before any work, that :func:`write_point_cloud` (or another writer of one of
    ``extensions``) can write ``path``.

    Args:
        path: the output file.
        inputs: files that must not be written over (the inputs of the run).
        overwrite: allow ``path`` to be one of ``inputs``.
        extensions: the extensions the writer knows.
        kind: what the file holds, for the message about an unknown extension.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: an extension that cannot be written, a folder, or one of ``inputs``
            without ``overwrite``.
        FileNotFoundError: the output's folder does not exist.
        PermissionError: the folder is not writable.
    """
    path = Path(path)
    _extension(path, extensions, "write", kind)
    if path.is_dir():
        raise ValueError(f"expected an output file, got the folder {path}")
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {folder} (for {path})")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"output folder is not writable: {folder} (for {path})")
    if not overwrite:
        for source in inputs:
            if _same_file(path, Path(source)):
                raise ValueError(
                    f"output {path} is the input {source}: choose another output, or pass "
                    "overwrite (--overwrite) to replace it"
                )
    return path


def _same_file(first: Path, second: Path) -> bool:
    if first.exists() and second.exists():
        return os.path.samefile(first, second)
    return first.resolve() == second.resolve()


def write_point_cloud(
    path: str | os.PathLike[str],
    cloud: PointCloud | Any,
    normals: Any = None,
    *,
    curvatures: Any = None,
    overwrite: bool = False,
) -> None:
    """Writes a cloud with its normals and curvatures, atomically; the format follows the
    extension.

    A :class:`PointCloud` read from a file of the same format (``.las`` and ``.laz`` alike, any
    text extension) is written back with everything it held (see the format modules); other
    clouds are converted (points, attributes, normals, curvatures).

    Args:
        path: the output file; its folder must exist.
        cloud: a :class:`PointCloud` from :func:`read_point_cloud`, or (N, 3) points.
        normals: (N, 3) normals to add, or None.
        curvatures: (N, 2) principal curvatures k1 >= k2 to add, or None.
        overwrite: allow writing over the file ``cloud`` was read from.

    Raises:
        ValueError: an extension that cannot be written, arrays of the wrong shapes, or
            ``path`` the cloud's own input without ``overwrite``.
        OSError: the write failed (the previous file at ``path``, if any, is unchanged).
    """
    if not isinstance(cloud, PointCloud):
        points = np.asarray(cloud, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != len(NORMAL_NAMES):
            raise ValueError(
                f"graphfit.io.write_point_cloud: expected points of shape (N, 3), got "
                f"{points.shape}"
            )
        cloud = PointCloud(points)
    inputs = [] if cloud.path is None else [cloud.path]
    path = check_output_path(path, inputs, overwrite=overwrite)
    normals, curvatures = check_estimates(cloud, normals, curvatures)
    with atomic_path(path) as temporary:
        _WRITERS[path.suffix.lower()](temporary, cloud, normals, curvatures)
