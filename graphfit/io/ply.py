"""PLY files (plyfile): every element and property kept, normals as vertex nx, ny, nz.

Writing a cloud read from a PLY file keeps its encoding (ASCII or binary, byte order),
comments, every element (faces included) and every vertex property in its dtype; the normals
replace existing ``nx ny nz`` properties or are added after the others, in the coordinates'
dtype (float64 for double coordinates, else float32), and likewise curvatures as ``k1 k2``.
"""

from pathlib import Path

import numpy as np

from graphfit.io.cloud import (
    CURVATURE_NAMES,
    NORMAL_NAMES,
    PointCloud,
    curvature_name_indices,
    error_reason,
    normal_name_indices,
)

__all__ = ["read_ply", "write_ply"]

_COORDINATES = ("x", "y", "z")
_FACE_INDEX_TYPE = "i4"
# The face element's vertex list, as PLY writers spell it.
_FACE_INDEX_NAMES = ("vertex_indices", "vertex_index")
_TRIANGLE = 3
_FACE_LENGTH_TYPE = "u1"


def read_ply(path: Path) -> PointCloud:
    """Reads a PLY file: vertex x, y, z (any numeric dtype) and every other scalar property.

    Raises:
        ValueError: not a PLY file, no vertex element, no x, y, z, or no vertices.
    """
    from plyfile import PlyData

    try:
        data = PlyData.read(str(path))
    except Exception as error:  # noqa: BLE001  (plyfile raises many kinds on a bad file)
        raise ValueError(f"not a valid PLY file: {path} ({error_reason(error)})") from None
    if "vertex" not in data:
        found = [element.name for element in data.elements]
        raise ValueError(f"expected a 'vertex' element in {path}, got elements {found}")
    vertex = data["vertex"].data
    names = list(vertex.dtype.names)
    if not set(_COORDINATES) <= set(names):
        raise ValueError(f"expected vertex properties x, y, z in {path}, got {names}")
    if len(vertex) == 0:
        raise ValueError(f"no vertices in {path}: expected at least one")
    points = np.stack([np.asarray(vertex[name], dtype=np.float64) for name in _COORDINATES], 1)
    found = normal_name_indices(names)
    normals = None
    if found is not None:
        normals = np.stack([np.asarray(vertex[names[i]], dtype=np.float64) for i in found], 1)
    skipped = {*_COORDINATES, *(names[i] for i in found or ())}
    attributes = {
        name: np.asarray(vertex[name])
        for name in names
        if name not in skipped and vertex.dtype[name].kind != "O"
    }
    return PointCloud(
        points, normals, attributes, faces=_triangles(data), source=data, format=".ply", path=path
    )


def _triangles(data) -> np.ndarray | None:
    """The (F, 3) faces of a PLY whose faces are all triangles, else None (kept all the same
    in the file's own data)."""
    if "face" not in data:
        return None
    names = data["face"].data.dtype.names
    name = next((n for n in _FACE_INDEX_NAMES if n in names), None)
    if name is None or len(data["face"]) == 0:
        return None
    faces = data["face"][name]
    if any(len(face) != _TRIANGLE for face in faces):
        return None
    return np.stack(faces).astype(np.int64)


def _with_columns(vertex: np.ndarray, columns: dict[str, np.ndarray], dtype) -> np.ndarray:
    """``vertex`` (a structured array) with each of ``columns`` replacing the property that
    already holds it (nx/Nx/normal_x..., k1/K1; kept in its dtype) or added after the others in
    ``dtype``."""
    names = list(vertex.dtype.names)
    existing = {}
    for targets, found in (
        (NORMAL_NAMES, normal_name_indices(names)),
        (CURVATURE_NAMES, curvature_name_indices(names)),
    ):
        existing.update({names[i]: target for i, target in zip(found or (), targets, strict=False)})
    existing = {name: target for name, target in existing.items() if target in columns}
    sources = {name: existing.get(name) for name in names}
    sources.update({name: name for name in columns if name not in existing.values()})
    fields = [
        (field, vertex.dtype[field] if field in names else np.dtype(dtype)) for field in sources
    ]
    result = np.empty(len(vertex), dtype=fields)
    for field, column in sources.items():
        result[field] = vertex[field] if column is None else columns[column]
    return result


def _estimate_columns(
    normals: np.ndarray | None, curvatures: np.ndarray | None
) -> dict[str, np.ndarray]:
    columns = {}
    for names, values in ((NORMAL_NAMES, normals), (CURVATURE_NAMES, curvatures)):
        if values is not None:
            columns.update({name: values[:, i] for i, name in enumerate(names)})
    return columns


def write_ply(
    path: Path, cloud: PointCloud, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """Writes ``cloud`` with normals (N, 3) and curvatures (N, 2), each optional: the cloud's
    own ``PlyData`` if it came from a PLY file, else a binary PLY of x, y, z (float64), its
    attributes, nx, ny, nz and k1, k2, with the faces of a mesh input."""
    from plyfile import PlyData, PlyElement

    columns = _estimate_columns(normals, curvatures)
    if isinstance(cloud.source, PlyData):
        data = cloud.source
        old = data["vertex"]
        dtype = old.data.dtype["x"] if old.data.dtype["x"].kind == "f" else np.float32
        vertex = _with_columns(old.data, columns, dtype)
        lists = [p for p in old.properties if hasattr(p, "len_dtype")]
        element = PlyElement.describe(
            vertex,
            "vertex",
            len_types={p.name: p.len_dtype for p in lists},
            val_types={p.name: p.val_dtype for p in lists},
            comments=list(old.comments),
        )
        elements = [element if e.name == "vertex" else e for e in data.elements]
        output = PlyData(
            elements,
            text=data.text,
            byte_order=data.byte_order,
            comments=list(data.comments),
            obj_info=list(data.obj_info),
        )
    else:
        fields = {name: cloud.points[:, i] for i, name in enumerate(_COORDINATES)}
        fields.update({name: np.asarray(v) for name, v in cloud.attributes.items()})
        fields.update(columns)
        vertex = np.empty(len(cloud), dtype=[(name, v.dtype) for name, v in fields.items()])
        for name, values in fields.items():
            vertex[name] = values
        elements = [PlyElement.describe(vertex, "vertex")]
        if cloud.faces is not None:
            faces = np.empty(len(cloud.faces), dtype=[("vertex_indices", "O")])
            faces["vertex_indices"] = list(cloud.faces.astype(_FACE_INDEX_TYPE))
            elements.append(
                PlyElement.describe(
                    faces,
                    "face",
                    len_types={"vertex_indices": _FACE_LENGTH_TYPE},
                    val_types={"vertex_indices": _FACE_INDEX_TYPE},
                )
            )
        output = PlyData(elements, text=False)
    output.write(str(path))
