"""The point cloud that the readers return and the writers take, and its column names."""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CURVATURE_NAMES",
    "NORMAL_NAMES",
    "PointCloud",
    "check_estimates",
    "error_reason",
    "find_columns",
    "normal_name_indices",
]

#: Names of the normal columns that graphfit writes (PLY, text, NPY); LAS uses NormalX/Y/Z.
NORMAL_NAMES = ("nx", "ny", "nz")
#: Names of the principal-curvature columns that graphfit writes (k1 >= k2); LAS: see las.py.
CURVATURE_NAMES = ("k1", "k2")
_COORDINATE_NAMES = ("x", "y", "z")
# Spellings of the normal columns in the tools users come from (PLY and CloudCompare nx/Nx,
# PDAL NormalX, normal_x), compared lower-cased without underscores.
_NORMAL_SPELLINGS = (
    ("nx", "normalx"),
    ("ny", "normaly"),
    ("nz", "normalz"),
)


def error_reason(error: BaseException) -> str:
    """The first line of a reader's error, for the "not a valid ... file: PATH (reason)"
    messages (third-party readers add pages of debug output)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def _folded(name: str) -> str:
    return name.lower().replace("_", "")


def find_columns(names: Sequence[str], spellings: Sequence[Sequence[str]]) -> list[int] | None:
    """Indices in ``names`` of one column per entry of ``spellings`` (each a tuple of accepted
    lower-case spellings, compared case- and underscore-blind), or None unless all are there."""
    folded = [_folded(name) for name in names]
    indices = []
    for accepted in spellings:
        matches = [i for i, name in enumerate(folded) if name in accepted]
        if not matches:
            return None
        indices.append(matches[0])
    return indices


def coordinate_indices(names: Sequence[str]) -> list[int] | None:
    """Indices of the x, y, z columns in ``names`` (any case), or None."""
    return find_columns(names, [(name,) for name in _COORDINATE_NAMES])


def normal_name_indices(names: Sequence[str]) -> list[int] | None:
    """Indices of the normal columns in ``names`` (nx/Nx/NormalX/normal_x ...), or None."""
    return find_columns(names, _NORMAL_SPELLINGS)


def curvature_name_indices(names: Sequence[str]) -> list[int] | None:
    """Indices of the k1, k2 columns in ``names``, or None."""
    return find_columns(names, [(name,) for name in CURVATURE_NAMES])


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud read from a file, with what is needed to write the same file back.

    Attributes:
        points: (N, 3) float64 coordinates.
        normals: (N, 3) float64 normals stored in the file (only columns named as normals:
            nx/ny/nz, NormalX/Y/Z), or None.
        attributes: ``{name: (N,) array}``, every other per-point value of the file in file
            order, in its stored dtype (text: float64).
        faces: (F, 3) int64 triangles of a mesh input, or None.
        source: the format's own parsed file (``laspy.LasData``, ``plyfile.PlyData``, a
            text table, the ``.npy`` array), which the writer of the same format writes back
            with the normals added; None for a cloud made from arrays.
        format: the extension it was read from (".las", ".ply", ...), or None.
        path: the file it was read from, or None.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    attributes: Mapping[str, np.ndarray] = field(default_factory=dict)
    faces: np.ndarray | None = None
    source: Any = None
    format: str | None = None
    path: Path | None = None

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != len(_COORDINATE_NAMES):
            raise ValueError(
                f"graphfit.io.PointCloud: expected points of shape (N, 3), got {points.shape}"
            )
        object.__setattr__(self, "points", points)
        if self.normals is not None:
            normals = np.asarray(self.normals, dtype=np.float64)
            if normals.shape != points.shape:
                raise ValueError(
                    f"graphfit.io.PointCloud: expected normals of shape {points.shape}, got "
                    f"{normals.shape}"
                )
            object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "attributes", dict(self.attributes))

    def __len__(self) -> int:
        return self.points.shape[0]


def check_estimates(
    cloud: PointCloud, normals: Any, curvatures: Any
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``normals`` (N, 3) and ``curvatures`` (N, 2) (each optional) as float64 arrays.

    Raises:
        ValueError: a shape that does not match the cloud's N.
    """
    count = len(cloud)
    checked = []
    for name, values, columns in (("normals", normals, 3), ("curvatures", curvatures, 2)):
        if values is None:
            checked.append(None)
            continue
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (count, columns):
            raise ValueError(
                f"graphfit.io.write_point_cloud: expected {name} of shape ({count}, "
                f"{columns}), got {values.shape}"
            )
        checked.append(values)
    return checked[0], checked[1]
