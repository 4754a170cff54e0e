"""The PCPNet dataset format: text files per shape and list files of shape names.

A shape ``<name>`` in a folder ``root`` is a set of text files, one row per point, values separated
by white space:

- ``<name>.xyz``: N rows ``x y z`` (required);
- ``<name>.normals``: N rows ``nx ny nz`` (ground truth, optional);
- ``<name>.curv``: N rows of the two principal curvatures (optional);
- ``<name>.pidx``: one point index per row, the evaluation points (optional).

A list file holds one shape name per line (e.g. ``trainingset_whitenoise.txt``).

:func:`generate_dataset` writes the six benchmark settings of meshes in this format. A mesh file
``<stem>.<ext>`` gives the shapes ``<stem>_<setting>`` for each setting of
:data:`graphfit.data.meshes.SETTINGS`, e.g. ``bunny_clean``, ``bunny_noise_low``,
``bunny_noise_med``, ``bunny_noise_high``, ``bunny_gradient``, ``bunny_striped``, and the list
files ``<setting>.txt`` (one shape per mesh) and ``all.txt`` (every shape, mesh by mesh).

Example:
    >>> shape = read_shape("pcpnet", "bunny_noise_med")  # doctest: +SKIP
    >>> shape.points.shape, shape.eval_indices.shape  # doctest: +SKIP
    ((100000, 3), (5000,))
"""

import warnings
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphfit.data.meshes import DENSITY_SETTINGS, SETTINGS, load_mesh, make_benchmark_clouds
from graphfit.validation import checked_points

__all__ = [
    "ALL_LIST_NAME",
    "DEFAULT_EVAL_POINTS",
    "DEFAULT_SHAPE_POINTS",
    "PointCloudShape",
    "check_shape_names",
    "generate_dataset",
    "read_shape",
    "read_shape_list",
    "shape_name",
    "write_shape",
    "write_shape_list",
]

#: File name of the list of every shape written by :func:`generate_dataset`.
ALL_LIST_NAME = "all.txt"
#: Points sampled per shape by default (PCPNet's shapes have 100,000).
DEFAULT_SHAPE_POINTS = 100_000
#: Evaluation points (``.pidx``) per shape by default (PCPNet's 5,000).
DEFAULT_EVAL_POINTS = 5000

# 9 significant digits round-trip any float32 exactly.
_FLOAT_FORMAT = "%.9g"
_INDEX_FORMAT = "%d"
_POINT_COLUMNS = 3
_CURVATURE_COLUMNS = 2
# Mixed into the seed of a mesh to draw its evaluation points independently of its clouds.
_EVAL_SEED_TAG = 1
_FORBIDDEN_NAMES = {".", ".."}


def _check_name(name: str) -> str:
    """Raise ValueError unless ``name`` is usable as a file stem inside a folder."""
    if (
        not isinstance(name, str)
        or not name
        or name in _FORBIDDEN_NAMES
        or any(c.isspace() or c in "/\\" for c in name)
    ):
        raise ValueError(
            f"invalid shape name {name!r}: expected a non-empty name without white space or "
            "path separators"
        )
    return name


def _check_rows(array: np.ndarray | None, field: str, count: int, columns: int, owner: str) -> None:
    if array is not None and array.shape != (count, columns):
        raise ValueError(
            f"{owner}: expected {field} of shape ({count}, {columns}), got {array.shape}"
        )


def _as_float32(array: np.ndarray | None) -> np.ndarray | None:
    return None if array is None else np.asarray(array, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class PointCloudShape:
    """One PCPNet shape. Arrays are converted to the dtypes below and checked on construction.

    Attributes:
        name: the shape's file stem.
        points: (N, 3) float32 positions, N >= 1, finite.
        normals: (N, 3) float32 ground-truth normals, or None.
        curvatures: (N, 2) float32 principal curvatures, or None.
        eval_indices: (E,) int64 indices of the evaluation points, each in [0, N), or None.
    """

    name: str
    points: np.ndarray
    normals: np.ndarray | None = None
    curvatures: np.ndarray | None = None
    eval_indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_name(self.name)
        owner = f"PointCloudShape {self.name!r}"
        points = checked_points(owner, self.points, np.float32)
        normals, curvatures = _as_float32(self.normals), _as_float32(self.curvatures)
        _check_rows(normals, "normals", len(points), _POINT_COLUMNS, owner)
        _check_rows(curvatures, "curvatures", len(points), _CURVATURE_COLUMNS, owner)
        indices = _checked_indices(self.eval_indices, len(points), owner)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "curvatures", curvatures)
        object.__setattr__(self, "eval_indices", indices)


def _checked_indices(indices: np.ndarray | None, count: int, owner: str) -> np.ndarray | None:
    if indices is None:
        return None
    indices = np.asarray(indices)
    if indices.ndim != 1 or not (np.issubdtype(indices.dtype, np.integer) or indices.size == 0):
        raise ValueError(
            f"{owner}: expected eval_indices of shape (E,) and integer dtype, got {indices.dtype} "
            f"{indices.shape}"
        )
    if indices.size and (indices.min() < 0 or indices.max() >= count):
        raise ValueError(
            f"{owner}: eval_indices must be in [0, {count}), got [{indices.min()}, {indices.max()}]"
        )
    return indices.astype(np.int64)


def _read_table(path: Path, columns: int, dtype: type) -> np.ndarray:
    """Read a whitespace-separated table of ``columns`` columns; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"file not found: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # numpy warns on empty input
            table = np.loadtxt(path, dtype=dtype, ndmin=2)
    except ValueError as err:
        raise ValueError(f"cannot parse {path}: {err}") from err
    if table.size == 0:
        raise ValueError(f"{path} holds no data")
    if table.shape[1] != columns:
        raise ValueError(f"{path} has {table.shape[1]} columns per line, expected {columns}")
    return table


def _read_optional(
    path: Path, columns: int, dtype: type, expected_rows: int | None
) -> np.ndarray | None:
    """Read ``path`` if it exists; ``expected_rows`` (if given) must match its line count."""
    if not path.exists():
        return None
    table = _read_table(path, columns, dtype)
    if expected_rows is not None and len(table) != expected_rows:
        raise ValueError(f"{path} has {len(table)} lines, expected {expected_rows} (one per point)")
    return table


def read_shape(root: str | Path, name: str) -> PointCloudShape:
    """Read the PCPNet shape ``name`` from the folder ``root``.

    Args:
        root: folder holding ``<name>.xyz`` and its optional companions.
        name: the shape's file stem.

    Returns:
        :class:`PointCloudShape`; fields whose file is absent are None.

    Raises:
        FileNotFoundError: ``<name>.xyz`` is missing.
        ValueError: a file cannot be parsed, has the wrong number of columns, a line count that
            differs from that of ``<name>.xyz``, or evaluation indices out of range.
    """
    root = Path(root)
    xyz_path = root / f"{_check_name(name)}.xyz"
    points = _read_table(xyz_path, _POINT_COLUMNS, np.float32)
    count = len(points)
    normals = _read_optional(root / f"{name}.normals", _POINT_COLUMNS, np.float32, count)
    curvatures = _read_optional(root / f"{name}.curv", _CURVATURE_COLUMNS, np.float32, count)
    pidx_path = root / f"{name}.pidx"
    indices = _read_optional(pidx_path, 1, np.int64, None)
    if indices is not None:
        indices = indices[:, 0]
        if indices.min() < 0 or indices.max() >= count:
            raise ValueError(f"{pidx_path} has indices outside [0, {count}) of {xyz_path}")
    return PointCloudShape(name, points, normals, curvatures, indices)


def write_shape(
    root: str | Path,
    name: str,
    points: np.ndarray,
    normals: np.ndarray | None,
    curvatures: np.ndarray | None = None,
    eval_indices: np.ndarray | None = None,
) -> PointCloudShape:
    """Write a shape in the PCPNet format, creating ``root`` if needed.

    Values are stored as float32 with 9 significant digits, so :func:`read_shape` gives back
    exactly ``points.astype(np.float32)`` (and likewise for normals and curvatures). Files for
    fields that are None are not written (an existing one from an earlier write is removed, so the
    folder always matches the shape written last).

    Args:
        root: output folder.
        name: the shape's file stem (no white space or path separators).
        points: (N, 3) float array, finite.
        normals: (N, 3) float array, or None.
        curvatures: (N, 2) float array, or None.
        eval_indices: (E,) integer array with entries in [0, N), or None.

    Returns:
        the :class:`PointCloudShape` that was written (float32 / int64 arrays).
    """
    shape = PointCloudShape(name, points, normals, curvatures, eval_indices)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    tables = {
        "xyz": (shape.points, _FLOAT_FORMAT),
        "normals": (shape.normals, _FLOAT_FORMAT),
        "curv": (shape.curvatures, _FLOAT_FORMAT),
        "pidx": (shape.eval_indices, _INDEX_FORMAT),
    }
    for extension, (table, fmt) in tables.items():
        path = root / f"{name}.{extension}"
        if table is None:
            path.unlink(missing_ok=True)
        else:
            np.savetxt(path, table, fmt=fmt)
    return shape


def read_shape_list(path: str | Path) -> list[str]:
    """Read a list file: one shape name per line; blank lines and surrounding spaces ignored.

    Args:
        path: the list file.

    Returns:
        the shape names, in file order.

    Raises:
        FileNotFoundError: ``path`` is missing.
        ValueError: no names, an invalid name (white space inside, path separators), or a name
            listed twice.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"shape list not found: {path}")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    return check_shape_names("read_shape_list", str(path), names)


def check_shape_names(owner: str, where: str, names: Iterable[str]) -> list[str]:
    """``names`` as a list, or a ValueError starting with ``owner`` and naming ``where`` (the
    argument or file they came from) for no names, an invalid name (empty, white space inside,
    path separators, "." or "..") or a name given twice."""
    names = list(names)
    if not names:
        raise ValueError(f"{owner}: expected at least one shape name in {where}, got none")
    seen: set[str] = set()
    for name in names:
        try:
            _check_name(name)
        except ValueError as err:
            raise ValueError(f"{owner}: {err}, in {where}") from None
        if name in seen:
            raise ValueError(f"{owner}: expected each shape once in {where}, got {name!r} twice")
        seen.add(name)
    return names


def write_shape_list(path: str | Path, names: Iterable[str]) -> None:
    """Write a list file, one name per line, creating its folder if needed.

    Args:
        path: the list file.
        names: at least one shape name; no duplicates, no white space or path separators.

    Raises:
        ValueError: ``names`` is empty, holds an invalid name or a name twice.
    """
    names = check_shape_names("write_shape_list", "names", names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{name}\n" for name in names))


def shape_name(mesh_stem: str, setting: str) -> str:
    """Name of the shape of ``setting`` generated from the mesh file ``<mesh_stem>.<ext>``.

    Raises:
        ValueError: ``setting`` is not one of :data:`~graphfit.data.meshes.SETTINGS`, or the
            name is not a valid shape name.
    """
    if setting not in SETTINGS:
        raise ValueError(f"shape_name: expected setting in {SETTINGS}, got {setting!r}")
    return _check_name(f"{mesh_stem}_{setting}")


def _eval_indices(
    point_count: int, eval_count: int, rng: np.random.Generator, label: str
) -> np.ndarray:
    if point_count < eval_count:
        raise ValueError(
            f"{label} has {point_count} points, fewer than eval_count={eval_count}; "
            "raise count or lower eval_count"
        )
    return np.sort(rng.choice(point_count, size=eval_count, replace=False)).astype(np.int64)


def _check_mesh_stems(mesh_paths: Sequence[Path]) -> None:
    """Raise ValueError unless the meshes are at least one and their stems valid and distinct."""
    if not mesh_paths:
        raise ValueError("generate_dataset: expected at least one mesh in mesh_paths, got none")
    stems: dict[str, Path] = {}
    for path in mesh_paths:
        if path.stem in stems:
            raise ValueError(
                f"generate_dataset: meshes {stems[path.stem]} and {path} of mesh_paths have the "
                "same stem (it names their shapes)"
            )
        try:
            stems[_check_name(path.stem)] = path
        except ValueError as err:
            raise ValueError(f"generate_dataset: {err}, the stem of {path}") from None


def _write_mesh_settings(
    mesh_path: Path, out_root: Path, count: int, eval_count: int, seed: int
) -> list[str]:
    """Write the six settings of one mesh; returns the shape names in :data:`SETTINGS` order."""
    stem = mesh_path.stem
    vertices, faces = load_mesh(mesh_path)
    mesh_seed = (seed, zlib.crc32(stem.encode()))
    clouds = make_benchmark_clouds(vertices, faces, count, mesh_seed)
    eval_rng = np.random.default_rng((*mesh_seed, _EVAL_SEED_TAG))
    shared_indices = _eval_indices(count, eval_count, eval_rng, f"mesh {mesh_path}")
    names = []
    for setting, cloud in clouds.items():
        name = shape_name(stem, setting)
        indices = shared_indices
        if setting in DENSITY_SETTINGS:
            indices = _eval_indices(len(cloud.points), eval_count, eval_rng, f"shape {name}")
        write_shape(out_root, name, cloud.points, cloud.normals, eval_indices=indices)
        names.append(name)
    return names


def generate_dataset(
    mesh_paths: Iterable[str | Path],
    out_root: str | Path,
    count: int = DEFAULT_SHAPE_POINTS,
    eval_count: int = DEFAULT_EVAL_POINTS,
    seed: int = 0,
) -> list[str]:
    """Write the six PCPNet benchmark settings of each mesh as PCPNet shapes, with list files.

    For a mesh ``<stem>.<ext>`` the shapes are ``<stem>_<setting>`` (see :func:`shape_name`),
    made by :func:`graphfit.data.meshes.make_benchmark_clouds` with the seed
    ``(seed, crc32(stem))``, so a mesh gets the same data whatever else is in ``mesh_paths``. The
    clean and noisy shapes of a mesh share their points' order, normals and ``.pidx``
    (``eval_count`` distinct sorted indices); each density shape gets its own ``eval_count``
    indices into its reduced cloud. List files ``<setting>.txt`` (one shape per mesh, in
    ``mesh_paths`` order) and ``all.txt`` are written last. Nothing is written outside
    ``out_root``; a failure part-way leaves the shapes written so far.

    Args:
        mesh_paths: triangle mesh files (see :func:`graphfit.data.meshes.load_mesh`) with
            distinct, valid stems.
        out_root: output folder, created if needed.
        count: points sampled per clean shape, >= eval_count.
        eval_count: evaluation points per shape, >= 1.
        seed: non-negative base seed.

    Returns:
        every shape name written, mesh by mesh in :data:`SETTINGS` order (as in ``all.txt``).

    Raises:
        FileNotFoundError: a mesh file is missing.
        ValueError: no meshes, duplicate or invalid stems, bad counts, a mesh that cannot be read,
            or a density shape with fewer than ``eval_count`` points.
    """
    mesh_paths = [Path(path) for path in mesh_paths]
    _check_mesh_stems(mesh_paths)
    if not 1 <= eval_count <= count:
        raise ValueError(
            f"generate_dataset: expected 1 <= eval_count <= count, got eval_count={eval_count} "
            f"and count={count}"
        )
    out_root = Path(out_root)
    per_mesh = [
        _write_mesh_settings(path, out_root, count, eval_count, seed) for path in mesh_paths
    ]
    for index, setting in enumerate(SETTINGS):
        write_shape_list(out_root / f"{setting}.txt", [names[index] for names in per_mesh])
    all_names = [name for names in per_mesh for name in names]
    write_shape_list(out_root / ALL_LIST_NAME, all_names)
    return all_names
