"""LAS and LAZ files (laspy; LAZ through lazrs): normals as extra dimensions of the input.

A cloud read from a LAS/LAZ file keeps its ``laspy.LasData``; writing it back adds the normals
(``NormalX``, ``NormalY``, ``NormalZ``, PDAL's names, float32) and, when asked, curvatures
(``Curvature``, PDAL's name, here the jet's mean curvature (k1 + k2) / 2, and the principal
curvatures ``K1``, ``K2``) as extra dimensions of (a copy of) that same data: version, point
format, scales, offsets, VLRs (CRS included) and every dimension stay as they were.
"""

import copy
import logging
from pathlib import Path

import numpy as np

from graphfit.io.cloud import PointCloud, error_reason

__all__ = [
    "LAS_CURVATURE_NAMES",
    "LAS_EXTENSIONS",
    "LAS_NORMAL_NAMES",
    "read_las",
    "scales_and_offsets",
    "write_las",
]

#: Extensions of LAS files (.laz compressed).
LAS_EXTENSIONS = (".las", ".laz")

#: Extra dimensions that hold the normals (PDAL filters.normal's names).
LAS_NORMAL_NAMES = ("NormalX", "NormalY", "NormalZ")
#: Extra dimensions that hold the curvatures: mean (PDAL's name), then k1 >= k2.
LAS_CURVATURE_NAMES = ("Curvature", "K1", "K2")
_COORDINATE_DIMENSIONS = ("X", "Y", "Z")
# Stored integer coordinates span at most this many steps, well inside int32 (+-2**31) around
# an offset at the cloud's centre, whatever the cloud's size.
_INTEGER_STEPS = 2**30
# The scale of a cloud without extent (one point, or all points equal): any works.
_DEFAULT_SCALE = 1e-3
_NEW_VERSION, _NEW_POINT_FORMAT = "1.4", 6
# Added to an attribute's name that a standard dimension of a new file holds but cannot store.
_RENAMED_SUFFIX = "_original"


def read_las(path: Path) -> PointCloud:
    """Reads a LAS/LAZ file; every dimension but X, Y, Z and the normals goes to attributes.

    Raises:
        ValueError: not a LAS/LAZ file laspy can read (truncated included), or no points.
    """
    import laspy

    logger = logging.getLogger("laspy")
    level = logger.level
    logger.setLevel(logging.CRITICAL)  # a short file is reported below, not logged by laspy
    try:
        las = laspy.read(str(path))
    # RuntimeError: the LAZ backend's decompression errors (lazrs.LazrsError, on a cut file).
    except (laspy.errors.LaspyException, ValueError, OSError, EOFError, RuntimeError) as error:
        raise ValueError(f"not a valid LAS/LAZ file: {path} ({error_reason(error)})") from None
    finally:
        logger.setLevel(level)
    if len(las.points) < las.header.point_count:
        raise ValueError(
            f"not a valid LAS/LAZ file: {path} (truncated: {len(las.points)} of the header's "
            f"{las.header.point_count} points)"
        )
    if len(las.points) == 0:
        raise ValueError(f"no points in {path}: expected at least one")
    names = list(las.point_format.dimension_names)
    normals = None
    if set(LAS_NORMAL_NAMES) <= set(names):
        normals = np.stack(
            [np.asarray(las[name], dtype=np.float64) for name in LAS_NORMAL_NAMES], 1
        )
    skipped = {*_COORDINATE_DIMENSIONS, *(LAS_NORMAL_NAMES if normals is not None else ())}
    attributes = {name: np.asarray(las[name]) for name in names if name not in skipped}
    return PointCloud(
        np.asarray(las.xyz, dtype=np.float64),
        normals,
        attributes,
        source=las,
        format=path.suffix.lower(),
        path=path,
    )


def scales_and_offsets(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LAS scales and offsets for ``points`` (N, 3): offsets at the centre of the bounding box,
    one power-of-ten scale for all axes, the finest whose integers still fit int32, so a cloud
    1e-5 across keeps its points apart and one 3e5 across fits.

    Returns:
        (scales, offsets), each (3,) float64.
    """
    if len(points) == 0:
        return np.full(3, _DEFAULT_SCALE), np.zeros(3)
    low, high = points.min(0), points.max(0)
    span = float((high - low).max())
    scale = _DEFAULT_SCALE if span == 0 else 10.0 ** np.ceil(np.log10(span / _INTEGER_STEPS))
    return np.full(3, scale), (low + high) / 2


def _fits(values: np.ndarray, dimension) -> bool:
    """Whether ``values`` are stored exactly by the standard LAS ``dimension``."""
    if dimension.kind.name == "FloatingPoint":
        return values.dtype.kind in "fiub"
    if values.dtype.kind not in "fiub" or not np.isfinite(values).all():
        return False
    return bool(
        (values == np.round(values)).all()
        and values.min() >= dimension.min
        and values.max() <= dimension.max
    )


def _new_las(cloud: PointCloud):
    """A LAS 1.4 file of the cloud's points and attributes: each attribute in the standard
    dimension of its name where it holds the values exactly (intensity, classification,
    gps_time...), else in an extra dimension of its dtype (``<name>_original`` beside a standard
    dimension of the same name that cannot hold it)."""
    import laspy

    header = laspy.LasHeader(point_format=_NEW_POINT_FORMAT, version=_NEW_VERSION)
    header.scales, header.offsets = scales_and_offsets(cloud.points)
    standard = {d.name: d for d in header.point_format.dimensions}
    placed = {}
    for name, values in cloud.attributes.items():
        values = np.asarray(values)
        if name in standard and _fits(values, standard[name]):
            placed[name] = values
            continue
        extra = f"{name}{_RENAMED_SUFFIX}" if name in standard else name
        dtype = np.uint8 if values.dtype == bool else values.dtype
        header.add_extra_dims([laspy.ExtraBytesParams(name=extra, type=dtype)])
        placed[extra] = values
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    for name, values in placed.items():
        las[name] = values
    return las


def _set_extra(las, name: str, values: np.ndarray) -> None:
    """Sets the float32 extra dimension ``name``, adding it unless the file already has it."""
    import laspy

    if name not in las.point_format.dimension_names:
        las.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.float32)])
    las[name] = values.astype(np.float32)


def write_las(
    path: Path, cloud: PointCloud, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """Writes ``cloud`` with normals (N, 3) and curvatures (N, 2), each optional, to ``path``
    (compressed if it ends in .laz): into a copy of the cloud's own ``LasData`` if it came from
    a LAS/LAZ file, else a new LAS 1.4 point format 6 file with :func:`scales_and_offsets`
    and the cloud's attributes (see :func:`_new_las`)."""
    import laspy

    if isinstance(cloud.source, laspy.LasData):  # a copy: the cloud itself stays as read
        source = cloud.source
        las = laspy.LasData(header=copy.deepcopy(source.header), points=source.points.copy())
    else:
        las = _new_las(cloud)
    if normals is not None:
        for axis, name in enumerate(LAS_NORMAL_NAMES):
            _set_extra(las, name, normals[:, axis])
    if curvatures is not None:
        mean, first, second = curvatures.mean(1), curvatures[:, 0], curvatures[:, 1]
        for name, values in zip(LAS_CURVATURE_NAMES, (mean, first, second), strict=True):
            _set_extra(las, name, values)
    with open(path, "wb") as file:
        las.write(file, do_compress=path.suffix.lower() == ".laz")
