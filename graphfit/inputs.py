"""The arguments of the public estimators, checked and converted: point containers of any kind,
indices and masks, and an exact power-of-two normalisation of a cloud.

Point containers are duck-typed, so that no optional package is imported: numpy arrays and torch
tensors, laspy ``LasData`` (``.xyz``), trimesh meshes and point clouds (``.vertices``), Open3D
``PointCloud`` (``.points``), DataFrames with x, y, z columns, and anything ``np.asarray`` reads
(lists, tuples, memoryviews).
"""

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "CloudNormalisation",
    "as_indices",
    "as_points",
    "like_input",
    "normalise_cloud",
]

# Column names of a DataFrame's coordinates, in the order tried.
_COORDINATE_COLUMNS = (("x", "y", "z"), ("X", "Y", "Z"))
# The attributes of point containers, in the order tried: laspy's LasData has both .xyz (scaled
# coordinates) and .points (its raw records), so .xyz comes first.
_CONTAINER_ATTRIBUTES = ("xyz", "vertices", "points")
# numpy dtype kinds read as coordinates: floats, signed and unsigned integers.
_REAL_KINDS = "fiu"
# Inputs returned as they came (other inputs come back as float64 numpy arrays).
_KEPT_NUMPY_DTYPES = (np.float32, np.float64)
_KEPT_TORCH_DTYPES = (torch.float32, torch.float64)
_INT64_MAX = np.iinfo(np.int64).max


def _coordinates_of(points: Any, owner: str) -> np.ndarray | Tensor:
    """The coordinate array inside a point container (the array itself for arrays)."""
    if isinstance(points, np.ndarray | Tensor):
        return points
    columns = getattr(points, "columns", None)
    if columns is not None and not isinstance(points, type):  # a DataFrame
        names = [str(column) for column in columns]
        for triple in _COORDINATE_COLUMNS:
            if set(triple) <= set(names):
                return np.column_stack([np.asarray(points[axis]) for axis in triple])
        raise ValueError(
            f"{owner}: expected a DataFrame with columns x, y, z (or X, Y, Z), got columns {names}"
        )
    for attribute in _CONTAINER_ATTRIBUTES:
        if hasattr(points, attribute) and not isinstance(points, type):
            return np.asarray(getattr(points, attribute))
    try:
        return np.asarray(points)
    except (TypeError, ValueError):  # ragged lists, objects numpy cannot read
        raise TypeError(
            f"{owner}: expected points as an (N, 3) array-like or a point container, got "
            f"{type(points).__name__}"
        ) from None


def as_points(points: Any, owner: str) -> Tensor:
    """The cloud ``points`` (any container of the module docstring) as a contiguous float64 CPU
    tensor of shape (N, 3).

    Raises:
        TypeError: for containers without coordinates or a dtype that is not real (bool,
            complex, strings, objects).
        ValueError: for a shape other than (N, 3) or non-finite coordinates (naming the row).
    """
    coordinates = _coordinates_of(points, owner)
    if isinstance(coordinates, Tensor):
        if coordinates.dtype == torch.bool or coordinates.dtype.is_complex:
            raise TypeError(
                f"{owner}: expected points of a real dtype (float or integer), got "
                f"{coordinates.dtype}"
            )
        tensor = coordinates.detach().cpu()
    else:
        if coordinates.dtype.kind not in _REAL_KINDS:
            raise TypeError(
                f"{owner}: expected points of a real dtype (float or integer), got "
                f"{coordinates.dtype}"
            )
        tensor = torch.from_numpy(np.ascontiguousarray(coordinates, dtype=np.float64))
    if tensor.dim() != 2 or tensor.shape[1] != 3:
        raise ValueError(f"{owner}: expected points of shape (N, 3), got {tuple(tensor.shape)}")
    tensor = tensor.double().contiguous()
    finite = torch.isfinite(tensor).all(1)
    if not bool(finite.all()):
        first = int((~finite).nonzero()[0, 0])
        raise ValueError(
            f"{owner}: expected finite points, got {tensor[first].tolist()} at row {first}"
        )
    return tensor


def like_input(values: Tensor, points: Any) -> np.ndarray | Tensor:
    """``values`` (float64, CPU) in the kind the caller passed ``points`` as: a float32 or
    float64 numpy array or torch tensor gets its own type, dtype and device back; a torch tensor
    of another dtype gets a float64 tensor on its device; every other input (lists, float16 or
    integer numpy arrays, point containers) gets a float64 numpy array."""
    if isinstance(points, np.ndarray) and points.dtype in _KEPT_NUMPY_DTYPES:
        return values.numpy().astype(points.dtype, copy=False)
    if isinstance(points, Tensor):
        dtype = points.dtype if points.dtype in _KEPT_TORCH_DTYPES else torch.float64
        return values.to(dtype=dtype, device=points.device)
    return values.numpy()


def _index_array(indices: Any, owner: str) -> np.ndarray:
    """``indices`` as a numpy array, refusing values that no int64 holds."""
    if isinstance(indices, Tensor):
        return indices.detach().cpu().numpy()
    array = np.asarray(indices)
    if array.dtype == object:  # Python ints beyond int64, or mixed objects
        for value in array.reshape(-1):
            if not isinstance(value, int | np.integer) or isinstance(value, bool):
                raise TypeError(
                    f"{owner}: expected indices as integers or a boolean mask, got {value!r}"
                )
            if not -_INT64_MAX - 1 <= value <= _INT64_MAX:
                raise TypeError(f"{owner}: expected indices that fit in int64, got {value}")
    return array


def as_indices(indices: Any, count: int, owner: str) -> Tensor:
    """The rows of an N = ``count`` point cloud that ``indices`` selects, as an int64 tensor.

    Args:
        indices: None (every point), a 1-D array-like of integers in [0, N) (repeats allowed),
            or a boolean mask of length N.
        count: N.
        owner: the name that starts the error messages.

    Raises:
        TypeError: for integers beyond int64 (a Python int of 2**70, a uint64 of 2**64 - 1).
        ValueError: for another shape or dtype, a mask of another length, or indices out of
            range.
    """
    if indices is None:
        return torch.arange(count)
    array = _index_array(indices, owner)
    if array.dtype == np.bool_:
        if array.shape != (count,):
            raise ValueError(
                f"{owner}: expected a boolean mask of shape ({count},) (one per point), got "
                f"shape {array.shape}"
            )
        return torch.from_numpy(np.flatnonzero(array))
    if array.ndim != 1 or (array.dtype.kind not in "iu" and array.dtype != object):
        raise ValueError(
            f"{owner}: expected indices as a 1-D integer array or a boolean mask, got shape "
            f"{array.shape} and dtype {array.dtype}"
        )
    if array.dtype == np.uint64 and array.size and int(array.max()) > _INT64_MAX:
        raise TypeError(f"{owner}: expected indices that fit in int64, got {int(array.max())}")
    array = array.astype(np.int64)
    if array.size and (int(array.min()) < 0 or int(array.max()) >= count):
        bad = int(array.min()) if int(array.min()) < 0 else int(array.max())
        raise ValueError(f"{owner}: expected indices in [0, {count}), got {bad}")
    return torch.from_numpy(array)


class CloudNormalisation(NamedTuple):
    """The exact map of a cloud's coordinates onto [-1, 1): ``x -> (x * 2**-coarse - centre) *
    2**-fine``. Both scalings are by powers of two, so they round nothing (barring underflow of
    points far smaller than the cloud's largest coordinate); lengths shrink by 2**exponent.

    Attributes:
        coarse: power of two of the first scaling (the largest absolute coordinate into [0.5, 1),
            so that the mean cannot overflow).
        centre: (3,) float64 mean of the coarsely scaled cloud.
        fine: power of two of the second scaling (the largest centred coordinate into
            [0.5, 1)).
    """

    coarse: int
    centre: np.ndarray
    fine: int

    @property
    def exponent(self) -> int:
        """Lengths in normalised units are world lengths times 2**-exponent."""
        return self.coarse + self.fine

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world coordinates in normalised units."""
        return np.ldexp(np.ldexp(points, -self.coarse) - self.centre, -self.fine)


def _exponent(values: np.ndarray) -> int:
    """The power of two that brings the largest absolute value into [0.5, 1) (0 if none)."""
    largest = float(np.abs(values).max()) if values.size else 0.0
    return int(np.frexp(largest)[1])


def normalise_cloud(points: np.ndarray) -> tuple[np.ndarray, CloudNormalisation]:
    """(N, 3) finite float64 world coordinates, centred on their mean and scaled by powers of two
    into [-1, 1): float32 kd-trees and squared distances then neither overflow (clouds of 1e150
    units and up) nor lose their digits to underflow (1e-22 units and below).

    Returns:
        The normalised (N, 3) float64 cloud and the :class:`CloudNormalisation` that made it.
    """
    coarse = _exponent(points)
    scaled = np.ldexp(points, -coarse)
    centre = scaled.mean(0) if len(scaled) else np.zeros(3)
    fine = _exponent(scaled - centre)
    normalisation = CloudNormalisation(coarse, centre, fine)
    return normalisation.apply(points), normalisation
