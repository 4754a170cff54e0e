"""Reading and writing point clouds: PLY, text XYZ, NumPy and LAS/LAZ.

The format follows the file extension:

=================  ==========================================================================
``.ply``           binary or ASCII PLY (plyfile); vertex x, y, z and optional nx, ny, nz
``.xyz .txt .pts`` whitespace-separated text, one point per line; x y z are the first columns
                   (written as ``x y z nx ny nz``)
``.npy``           an (N, 3) array of points, or (N, 6) with normals (written as (N, 6) float)
``.las .laz``      LAS/LAZ (laspy, LAZ through lazrs); normals as extra dimensions
                   NormalX, NormalY, NormalZ
=================  ==========================================================================
"""

from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["PointCloud", "SUPPORTED_EXTENSIONS", "read_point_cloud", "write_point_cloud"]

_TEXT = (".xyz", ".txt", ".pts")
SUPPORTED_EXTENSIONS = (".ply", *_TEXT, ".npy", ".las", ".laz")
_NORMAL_NAMES = ("nx", "ny", "nz")
_LAS_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")
# Columns of an .npy file that holds points and normals.
_POINTS_AND_NORMALS = 6


class PointCloud(NamedTuple):
    """points: (N, 3) float64; normals: (N, 3) float64 or None when the file has none."""

    points: np.ndarray
    normals: np.ndarray | None


def _extension(path: Path) -> str:
    extension = path.suffix.lower()
    if extension not in SUPPORTED_EXTENSIONS:
        raise ValueError(
            f"unsupported point cloud format {path.suffix!r} of {path}; expected one "
            f"of {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    return extension


def read_point_cloud(path: str | Path) -> PointCloud:
    """Reads a point cloud (and its normals, if the file has them); the format follows the
    extension (see the module docstring).

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unsupported extension, or a file without 3-D points.
    """
    path = Path(path)
    extension = _extension(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such point cloud file: {path}")
    if extension == ".ply":
        cloud = _read_ply(path)
    elif extension in _TEXT:
        cloud = _read_text(path)
    elif extension == ".npy":
        cloud = _read_npy(path)
    else:
        cloud = _read_las(path)
    if cloud.points.ndim != 2 or cloud.points.shape[1] != 3:
        raise ValueError(f"expected (N, 3) points in {path}, got shape {cloud.points.shape}")
    return cloud


def _read_ply(path: Path) -> PointCloud:
    from plyfile import PlyData

    data = PlyData.read(str(path))
    if "vertex" not in data:
        raise ValueError(f"expected a 'vertex' element in {path}")
    vertex = data["vertex"]
    names = vertex.data.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"expected vertex properties x, y, z in {path}, got {list(names)}")
    points = np.stack([np.asarray(vertex[name], dtype=np.float64) for name in "xyz"], 1)
    normals = None
    if set(_NORMAL_NAMES) <= set(names):
        normals = np.stack(
            [np.asarray(vertex[name], dtype=np.float64) for name in _NORMAL_NAMES], 1
        )
    return PointCloud(points, normals)


def _read_text(path: Path) -> PointCloud:
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"))
    except ValueError as error:
        raise ValueError(f"could not parse {path} as text XYZ: {error}") from None
    if table.shape[0] and table.shape[1] < 3:
        raise ValueError(f"expected at least 3 columns (x y z) in {path}, got {table.shape[1]}")
    if table.shape[0] == 0:
        table = np.zeros((0, 3))
    normals = table[:, 3:6] if table.shape[1] >= _POINTS_AND_NORMALS else None
    return PointCloud(table[:, :3], normals)


def _read_npy(path: Path) -> PointCloud:
    array = np.load(path, allow_pickle=False)
    if array.ndim != 2 or array.shape[1] not in (3, _POINTS_AND_NORMALS):
        raise ValueError(f"expected an (N, 3) or (N, 6) array in {path}, got shape {array.shape}")
    array = array.astype(np.float64)
    normals = array[:, 3:] if array.shape[1] == _POINTS_AND_NORMALS else None
    return PointCloud(array[:, :3], normals)


def _read_las(path: Path) -> PointCloud:
    import laspy

    las = laspy.read(str(path))
    points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], 1)
    names = set(las.point_format.dimension_names)
    normals = None
    if set(_LAS_NORMAL_NAMES) <= names:
        normals = np.stack(
            [np.asarray(las[name], dtype=np.float64) for name in _LAS_NORMAL_NAMES], 1
        )
    return PointCloud(points.astype(np.float64), normals)


def write_point_cloud(
    path: str | Path, points: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """Writes points (N, 3) and optional normals (N, 3); the format follows the extension.

    Raises:
        ValueError: an unsupported extension, or arrays of the wrong shapes.
    """
    path = Path(path)
    extension = _extension(path)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"expected points of shape (N, 3), got {points.shape}")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"expected normals of shape {points.shape}, got {normals.shape}")
    if extension == ".ply":
        _write_ply(path, points, normals)
    elif extension in _TEXT:
        columns = points if normals is None else np.concatenate([points, normals], 1)
        np.savetxt(path, columns, fmt="%.9g")
    elif extension == ".npy":
        np.save(path, points if normals is None else np.concatenate([points, normals], 1))
    else:
        _write_las(path, points, normals)


def _write_ply(path: Path, points: np.ndarray, normals: np.ndarray | None) -> None:
    from plyfile import PlyData, PlyElement

    names = ["x", "y", "z"] + (list(_NORMAL_NAMES) if normals is not None else [])
    vertex = np.empty(points.shape[0], dtype=[(name, "f4") for name in names])
    for d, name in enumerate("xyz"):
        vertex[name] = points[:, d]
    if normals is not None:
        for d, name in enumerate(_NORMAL_NAMES):
            vertex[name] = normals[:, d]
    PlyData([PlyElement.describe(vertex, "vertex")], text=False).write(str(path))


# Coordinates in LAS files are integers times a scale; 0.1 mm keeps double-precision inputs of
# scanner scale (metres) exact to well below their noise.
_LAS_SCALE = 1e-4


def _write_las(path: Path, points: np.ndarray, normals: np.ndarray | None) -> None:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = points.min(0) if len(points) else np.zeros(3)
    header.scales = np.full(3, _LAS_SCALE)
    if normals is not None:
        header.add_extra_dims(
            [laspy.ExtraBytesParams(name=name, type=np.float32) for name in _LAS_NORMAL_NAMES]
        )
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    if normals is not None:
        for d, name in enumerate(_LAS_NORMAL_NAMES):
            las[name] = normals[:, d].astype(np.float32)
    las.write(str(path))
