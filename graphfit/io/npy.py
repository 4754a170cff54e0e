"""NumPy ``.npy`` clouds: an (N, C >= 3) array or a structured array with named fields.

A plain (N, C) array holds x, y, z in its first three columns; its other columns are named
``column4``, ``column5``... unless ``columns=`` names them, and only columns named as normals
are normals (an (N, 6) xyzrgb array has no normals). A structured array names its own fields
and needs x, y, z among them.

Writing a cloud read from an ``.npy`` file keeps every column: a plain array gains the normals
(and curvatures) as its last columns, or has them written over the columns named as normals, in
its float dtype (integer arrays become float64); a structured array gains or replaces the fields
``nx ny nz`` (``k1 k2``). A cloud from elsewhere is written as a float64 (N, 3 + A + 3) array:
x, y, z, its A attributes, the normals (then k1, k2).
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from graphfit.io.cloud import (
    CURVATURE_NAMES,
    NORMAL_NAMES,
    PointCloud,
    coordinate_indices,
    curvature_name_indices,
    error_reason,
    normal_name_indices,
)

__all__ = ["read_npy", "write_npy"]

_MIN_COLUMNS = 3
_FINDERS = {NORMAL_NAMES: normal_name_indices, CURVATURE_NAMES: curvature_name_indices}


def _plain_names(path: Path, width: int, columns: Sequence[str] | None) -> list[str]:
    if columns is None:
        return ["x", "y", "z", *(f"column{index + 1}" for index in range(_MIN_COLUMNS, width))]
    if len(columns) != width:
        raise ValueError(
            f"expected one column name per column of {path} ({width}), got {len(columns)}: "
            f"{','.join(columns)}"
        )
    return list(columns)


def read_npy(path: Path, columns: Sequence[str] | None = None) -> PointCloud:
    """Reads an ``.npy`` cloud (see the module docstring).

    Raises:
        ValueError: not an .npy file, an array of objects, a shape other than (N, C >= 3) (or
            (N,) structured), no points, names without x, y, z, or ``columns`` for a
            structured array.
    """
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as error:
        raise ValueError(f"not a valid .npy file: {path} ({error_reason(error)})") from None
    if array.dtype.names is not None and array.ndim == 1:
        names = list(array.dtype.names)
        if columns is not None:
            raise ValueError(
                f"columns name the columns of a plain array, but {path} is a structured array "
                f"with the fields {names}; got columns={list(columns)}"
            )
        table = {name: array[name] for name in names}
    elif array.ndim == 2 and array.shape[1] >= _MIN_COLUMNS and array.dtype.kind in "fiub":
        names = _plain_names(path, array.shape[1], columns)
        table = {name: array[:, i] for i, name in enumerate(names)}
    else:
        raise ValueError(
            f"expected an (N, C >= 3) numeric or (N,) structured array in {path}, got "
            f"{array.dtype} {array.shape}"
        )
    if len(array) == 0:
        raise ValueError(f"no points in {path}: expected at least one row")
    coordinates = coordinate_indices(names)
    if coordinates is None:
        raise ValueError(f"expected columns named x, y, z in {path}, got {names}")
    found = normal_name_indices(names)

    def stacked(indices: list[int]) -> np.ndarray:
        return np.stack([np.asarray(table[names[i]], dtype=np.float64) for i in indices], 1)

    skipped = {*coordinates, *(found or ())}
    attributes = {name: np.asarray(table[name]) for i, name in enumerate(names) if i not in skipped}
    return PointCloud(
        stacked(coordinates),
        None if found is None else stacked(found),
        attributes,
        source=(array, tuple(names)),
        format=".npy",
        path=path,
    )


def _write_plain(
    array: np.ndarray, names: Sequence[str], estimates: list[tuple[tuple[str, ...], np.ndarray]]
) -> np.ndarray:
    dtype = array.dtype if array.dtype.kind == "f" else np.dtype(np.float64)
    result = array.astype(dtype)
    for estimate_names, values in estimates:
        found = _FINDERS[estimate_names](names)
        if found is None:
            result = np.concatenate([result, values.astype(dtype)], 1)
        else:
            result[:, found] = values
    return result


def _write_structured(
    array: np.ndarray, estimates: list[tuple[tuple[str, ...], np.ndarray]]
) -> np.ndarray:
    names = list(array.dtype.names)
    fields = [(name, array.dtype[name]) for name in names]
    columns: dict[str, np.ndarray] = {}
    for estimate_names, values in estimates:
        found = _FINDERS[estimate_names](names)
        targets = [names[i] for i in found] if found is not None else list(estimate_names)
        if found is None:
            fields += [(name, np.float64) for name in estimate_names]
        columns.update({name: values[:, i] for i, name in enumerate(targets)})
    result = np.empty(len(array), dtype=fields)
    for name in result.dtype.names:
        result[name] = columns[name] if name in columns else array[name]
    return result


def write_npy(
    path: Path, cloud: PointCloud, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """Writes ``cloud`` with normals (N, 3) and curvatures (N, 2), each optional (see the
    module docstring)."""
    pairs = ((NORMAL_NAMES, normals), (CURVATURE_NAMES, curvatures))
    estimates = [(names, values) for names, values in pairs if values is not None]
    if isinstance(cloud.source, tuple) and cloud.format == ".npy":
        array, names = cloud.source
        if array.dtype.names is not None:
            result = _write_structured(array, estimates)
        else:
            result = _write_plain(array, names, estimates)
    else:
        blocks = [cloud.points, *(np.asarray(v)[:, None] for v in cloud.attributes.values())]
        result = np.concatenate(
            [*(b.astype(np.float64) for b in blocks), *(v for _, v in estimates)], 1
        )
    with open(path, "wb") as file:
        np.save(file, result, allow_pickle=False)
