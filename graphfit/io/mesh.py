"""Read-only formats through well-kept readers: meshes (trimesh), E57 (pye57), PCD (pypcd4).

Meshes (``.off .obj .stl``) give their vertices as points and their triangles as faces (an STL's
corners are merged into shared vertices); E57 and PCD need their optional extras
(``pip install "graphfit[e57]"`` / ``"graphfit[pcd]"``), and are never imported before a file of
theirs is read.
"""

import importlib
from pathlib import Path
from types import ModuleType

import numpy as np

from graphfit.io.cloud import PointCloud, coordinate_indices, error_reason, normal_name_indices

__all__ = ["OPTIONAL_EXTENSIONS", "TRIMESH_EXTENSIONS", "read_e57", "read_mesh", "read_pcd"]

#: Formats read as meshes through trimesh (PLY goes to the point-cloud reader).
TRIMESH_EXTENSIONS = (".off", ".obj", ".stl")
#: Formats that need an optional extra: extension -> (module, extra).
OPTIONAL_EXTENSIONS = {".e57": ("pye57", "e57"), ".pcd": ("pypcd4", "pcd")}
_E57_COORDINATES = ("cartesianX", "cartesianY", "cartesianZ")


def _optional(extension: str) -> ModuleType:
    module, extra = OPTIONAL_EXTENSIONS[extension]
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(
            f"reading {extension} files needs the optional package {module}: "
            f'pip install "graphfit[{extra}]"'
        ) from None


def read_mesh(path: Path) -> PointCloud:
    """Reads a mesh's vertices and triangles with trimesh.

    Raises:
        ValueError: a file trimesh cannot read as a mesh, or one without vertices.
    """
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except OSError:  # a file that cannot be opened is not a bad mesh
        raise
    except Exception as error:  # noqa: BLE001  (trimesh raises many kinds on a bad file)
        raise ValueError(f"not a valid mesh file: {path} ({error_reason(error)})") from None
    if path.suffix.lower() == ".stl":
        mesh.merge_vertices()
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(vertices) == 0:
        raise ValueError(f"no vertices in {path}: expected at least one")
    faces = np.asarray(mesh.faces, dtype=np.int64) if len(mesh.faces) else None
    return PointCloud(vertices, faces=faces, source=mesh, format=path.suffix.lower(), path=path)


def read_e57(path: Path) -> PointCloud:
    """Reads every scan of an E57 file (pye57), in the file's coordinates, with intensity and
    colours where the scans have them.

    Raises:
        ImportError: pye57 is not installed (naming the extra to install).
        ValueError: a file pye57 cannot read, or no points.
    """
    pye57 = _optional(".e57")
    try:
        file = pye57.E57(str(path))
        scans = [
            file.read_scan(i, ignore_missing_fields=True, intensity=True, colors=True,
                           transform=True)
            for i in range(file.scan_count)
        ]  # fmt: skip
        if not scans:
            raise ValueError("no scans")
    except Exception as error:  # noqa: BLE001  (libE57Format raises its own kinds)
        raise ValueError(f"not a valid E57 file: {path} ({error_reason(error)})") from None
    fields = {name: np.concatenate([np.asarray(s[name]) for s in scans]) for name in scans[0]}
    if len(fields[_E57_COORDINATES[0]]) == 0:
        raise ValueError(f"no points in {path}: expected at least one")
    points = np.stack([fields.pop(name) for name in _E57_COORDINATES], 1)
    return PointCloud(points, attributes=fields, format=".e57", path=path)


def read_pcd(path: Path) -> PointCloud:
    """Reads a PCL ``.pcd`` file (pypcd4): x, y, z, normal_x/y/z where present, every other
    field as an attribute.

    Raises:
        ImportError: pypcd4 is not installed (naming the extra to install).
        ValueError: a file pypcd4 cannot read, no x, y, z, or no points.
    """
    pypcd4 = _optional(".pcd")
    try:
        cloud = pypcd4.PointCloud.from_path(str(path))
        names = list(cloud.fields)
        table = cloud.numpy()
    except Exception as error:  # noqa: BLE001  (pypcd4 raises many kinds on a bad file)
        raise ValueError(f"not a valid PCD file: {path} ({error_reason(error)})") from None
    coordinates = coordinate_indices(names)
    if coordinates is None:
        raise ValueError(f"expected fields x, y, z in {path}, got {names}")
    if len(table) == 0:
        raise ValueError(f"no points in {path}: expected at least one")
    found = normal_name_indices(names)
    skipped = {*coordinates, *(found or ())}
    return PointCloud(
        table[:, coordinates],
        None if found is None else table[:, found],
        {name: table[:, i] for i, name in enumerate(names) if i not in skipped},
        format=".pcd",
        path=path,
    )
