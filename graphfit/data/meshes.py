"""Ground-truth point clouds from triangle meshes, made the way PCPNet made its benchmark.

Points are sampled uniformly by area on the mesh and each point takes the unit normal of the
triangle it lies on. The six benchmark settings of a shape (:data:`SETTINGS`) are all derived from
one clean sample: the noisy settings displace its points and keep its normals; the density
settings keep a subset of its points (and their normals).

Density variants (PCPNet, Guerrero et al. 2018, simulate distance from a sensor and local
occlusions). Both work on ``t``, the position of each point along a direction ``axis``, mapped to
[0, 1] over the extent of the cloud along it; the axis is drawn uniformly on the unit sphere from
``rng`` unless given, so every shape gets its own direction, reproducibly for a seed:

- ``gradient``: keep probability falls off linearly, ``1 - (1 - GRADIENT_MIN_KEEP) * t``, from 1
  at one end of the shape to :data:`GRADIENT_MIN_KEEP` (0.05) at the other; about 52.5% of a
  uniformly spread cloud is kept.
- ``striped``: the extent is cut into :data:`STRIPE_COUNT` equal periods; the first
  :data:`STRIPE_BAND_FRACTION` of each period is a sparse band keeping only
  :data:`STRIPE_KEEP` (5%) of its points, the rest of the period keeps all of them; about 52.5% of
  a uniformly spread cloud is kept.

Example:
    >>> vertices, faces = load_mesh("bunny.off")  # doctest: +SKIP
    >>> cloud = make_benchmark_cloud(vertices, faces, "noise_med", count=100_000, seed=0)
"""

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from graphfit.io.mesh import read_mesh
from graphfit.validation import check_at_least, check_finite_rows, checked_points

__all__ = [
    "DENSITY_SETTINGS",
    "GRADIENT_MIN_KEEP",
    "NOISE_LEVELS",
    "SETTINGS",
    "STRIPE_BAND_FRACTION",
    "STRIPE_COUNT",
    "STRIPE_KEEP",
    "BenchmarkCloud",
    "add_gaussian_noise",
    "apply_setting",
    "bounding_box_diagonal",
    "density_gradient",
    "density_striped",
    "load_mesh",
    "make_benchmark_cloud",
    "make_benchmark_clouds",
    "sample_surface",
]

#: Gaussian noise sigma as a fraction of the bounding-box diagonal of the clean cloud (PCPNet:
#: 0.125%, 0.6% and 1.2% of the diagonal).
NOISE_LEVELS: dict[str, float] = {"none": 0.0, "low": 0.00125, "med": 0.006, "high": 0.012}

#: The six PCPNet test settings, in the order of the paper's tables.
SETTINGS: tuple[str, ...] = (
    "clean",
    "noise_low",
    "noise_med",
    "noise_high",
    "gradient",
    "striped",
)

#: The settings that keep a subset of the clean sample (the others keep every point).
DENSITY_SETTINGS: tuple[str, ...] = ("gradient", "striped")

#: Keep probability at the sparse end of the ``gradient`` variant (1 at the dense end).
GRADIENT_MIN_KEEP = 0.05
#: Number of sparse bands of the ``striped`` variant across the extent of the shape.
STRIPE_COUNT = 8
#: Share of each stripe period taken by its sparse band.
STRIPE_BAND_FRACTION = 0.5
#: Keep probability inside a sparse band of the ``striped`` variant (1 outside the bands).
STRIPE_KEEP = 0.05

# A face is degenerate when the sine of its angle at the first vertex is below this: its normal
# from the cross product would be dominated by round-off, and its area is negligible anyway.
_DEGENERATE_SINE = 1e-10

_NOISE_SETTINGS = {"noise_low": "low", "noise_med": "med", "noise_high": "high"}


class BenchmarkCloud(NamedTuple):
    """One benchmark setting of a shape.

    Attributes:
        points: (M, 3) float64 positions (M = count, fewer for the density settings).
        normals: (M, 3) float64 unit normals of the clean sample (noise leaves them unchanged).
        source_index: (M,) int64 index of each point in the clean sample (``arange(count)``
            except for the density settings).
    """

    points: np.ndarray
    normals: np.ndarray
    source_index: np.ndarray


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh with trimesh (:func:`graphfit.io.mesh.read_mesh`: vertices and faces
    as stored, an STL's repeated corners merged).

    Polygons with more than three corners are triangulated by trimesh.

    Args:
        path: a mesh file trimesh reads (OFF, PLY, OBJ, STL, ...).

    Returns:
        vertices: (V, 3) float64.
        faces: (F, 3) int64 vertex indices, each in [0, V).

    Raises:
        FileNotFoundError: ``path`` is not a file.
        ValueError: the file cannot be parsed, or holds no vertices or no triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    mesh = read_mesh(path)
    if mesh.faces is None:
        raise ValueError(f"mesh {path} has no triangle faces")
    return mesh.points, mesh.faces


def _check_mesh(
    vertices: np.ndarray, faces: np.ndarray, owner: str
) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces, or a ValueError starting with ``owner``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{owner}: expected vertices of shape (V, 3), got {vertices.shape}")
    check_finite_rows(owner, "vertices", vertices)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(
            f"{owner}: expected integer faces of shape (F, 3), got {faces.dtype} {faces.shape}"
        )
    outside = (faces < 0) | (faces >= len(vertices))
    if outside.any():
        row, column = (int(i) for i in np.argwhere(outside)[0])
        raise ValueError(
            f"{owner}: expected face indices in [0, {len(vertices)}) (the vertices), got "
            f"{faces[row, column]} in face {faces[row].tolist()} at row {row} of faces"
        )
    return vertices, faces.astype(np.int64)


def _check_setting(setting: str, owner: str) -> None:
    if setting not in SETTINGS:
        raise ValueError(f"{owner}: expected setting in {SETTINGS}, got {setting!r}")


def _face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas and unit normals of the faces; degenerate faces get area 0 and normal 0."""
    corners = vertices[faces]  # (F, 3 corners, 3)
    edge1 = corners[:, 1] - corners[:, 0]
    edge2 = corners[:, 2] - corners[:, 0]
    cross = np.cross(edge1, edge2)
    cross_norm = np.linalg.norm(cross, axis=1)
    edge_product = np.linalg.norm(edge1, axis=1) * np.linalg.norm(edge2, axis=1)
    valid = cross_norm > _DEGENERATE_SINE * edge_product
    areas = np.where(valid, 0.5 * cross_norm, 0.0)
    normals = np.zeros_like(cross)
    normals[valid] = cross[valid] / cross_norm[valid, None]
    return areas, normals


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample points uniformly by area on a triangle mesh, each with its triangle's normal.

    A triangle is chosen with probability proportional to its area, then a point uniformly inside
    it: with ``r1, r2 ~ U[0, 1)`` and ``s = sqrt(r1)``, ``p = (1 - s) a + s (1 - r2) b + s r2 c``.
    Degenerate (zero-area or needle) faces are never chosen.

    Args:
        vertices: (V, 3) float array, finite.
        faces: (F, 3) integer vertex indices; the normal of face (a, b, c) is the unit vector
            along ``(b - a) x (c - a)`` (outward for a counter-clockwise, outward-facing mesh).
        count: number of points, >= 1.
        rng: the random generator (e.g. ``numpy.random.default_rng(seed)``).

    Returns:
        points: (count, 3) float64 positions on the surface.
        normals: (count, 3) float64 unit normals of the faces the points lie on.
        face_index: (count,) int64 index into ``faces`` of each point's face.

    Raises:
        ValueError: naming the argument and its value, for a malformed mesh (vertices not
            (V, 3) and finite, faces not (F, 3) integers in [0, V)), ``count < 1``, or no face
            with a non-zero area.
    """
    return _sample_surface(vertices, faces, count, rng, "sample_surface")


def _sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator, owner: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sample_surface`, its errors starting with ``owner``."""
    vertices, faces = _check_mesh(vertices, faces, owner)
    check_at_least(owner, "count", count, 1)
    areas, face_normals = _face_geometry(vertices, faces)
    total_area = areas.sum()
    if total_area <= 0.0:
        raise ValueError(
            f"{owner}: expected faces with a non-zero area, got {len(faces)} faces, every one "
            "degenerate (zero area or a needle)"
        )
    face_index = rng.choice(len(faces), size=count, p=areas / total_area)
    sqrt_r1 = np.sqrt(rng.random(count))[:, None]
    r2 = rng.random(count)[:, None]
    corners = vertices[faces[face_index]]  # (count, 3 corners, 3)
    points = (
        (1.0 - sqrt_r1) * corners[:, 0]
        + sqrt_r1 * (1.0 - r2) * corners[:, 1]
        + sqrt_r1 * r2 * corners[:, 2]
    )
    return points, face_normals[face_index], face_index.astype(np.int64)


def bounding_box_diagonal(points: np.ndarray) -> float:
    """Length of the diagonal of the axis-aligned bounding box of (N, 3) ``points``.

    Raises:
        ValueError: ``points`` not (N, 3) with N >= 1, or not finite.
    """
    points = checked_points("bounding_box_diagonal", points)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def add_gaussian_noise(
    points: np.ndarray, sigma_fraction: float, rng: np.random.Generator
) -> np.ndarray:
    """Displace points by isotropic Gaussian noise scaled to the size of the cloud.

    Args:
        points: (N, 3) float array, finite (the clean cloud).
        sigma_fraction: standard deviation per coordinate as a fraction of the bounding-box
            diagonal of ``points``, >= 0 (see :data:`NOISE_LEVELS`).
        rng: the random generator.

    Returns:
        (N, 3) float64 noisy points (a new array; normals are meant to stay the clean ones).

    Raises:
        ValueError: ``points`` not (N, 3) with N >= 1, or not finite; ``sigma_fraction`` < 0
            or NaN.
    """
    points = checked_points("add_gaussian_noise", points)
    if not sigma_fraction >= 0.0:
        raise ValueError(f"add_gaussian_noise: expected sigma_fraction >= 0, got {sigma_fraction}")
    sigma = sigma_fraction * bounding_box_diagonal(points)
    return points + rng.normal(0.0, sigma, size=points.shape)


def _axis_position(
    points: np.ndarray, rng: np.random.Generator, axis: np.ndarray | None, owner: str
) -> np.ndarray:
    """Position t in [0, 1] of each point along ``axis`` (random unit direction if None)."""
    points = checked_points(owner, points)
    if axis is None:
        axis = rng.normal(size=3)
    axis = np.asarray(axis, dtype=np.float64)
    if axis.shape != (3,) or not np.all(np.isfinite(axis)) or not np.any(axis):
        raise ValueError(
            f"{owner}: expected axis to be a finite non-zero vector of shape (3,), got "
            f"{axis.tolist()}"
        )
    unit = axis / np.linalg.norm(axis)
    height = points @ unit
    extent = height.max() - height.min()
    if extent <= 0.0:
        raise ValueError(
            f"{owner}: expected points with a non-zero extent along the axis {unit.tolist()}, "
            f"got all {len(points)} at position {float(height[0])} along it"
        )
    return (height - height.min()) / extent


def _keep_mask(
    setting: str,
    points: np.ndarray,
    rng: np.random.Generator,
    axis: np.ndarray | None,
    owner: str,
) -> np.ndarray:
    """The keep mask of the density ``setting`` ("gradient" or "striped")."""
    t = _axis_position(points, rng, axis, owner)
    if setting == "gradient":
        keep_probability = 1.0 - (1.0 - GRADIENT_MIN_KEEP) * t
    else:
        in_band = np.modf(t * STRIPE_COUNT)[0] < STRIPE_BAND_FRACTION
        keep_probability = np.where(in_band, STRIPE_KEEP, 1.0)
    return rng.random(len(t)) < keep_probability


def density_gradient(
    points: np.ndarray, rng: np.random.Generator, axis: np.ndarray | None = None
) -> np.ndarray:
    """Keep mask of the ``gradient`` density variant: density falls off linearly along an axis.

    A point at position ``t`` in [0, 1] along ``axis`` (0 and 1 at the extremes of the cloud) is
    kept with probability ``1 - (1 - GRADIENT_MIN_KEEP) * t``: from 1 down to 0.05.

    Args:
        points: (N, 3) float array, finite, not all at the same position along the axis.
        rng: the random generator (draws the axis if not given, then the keep decisions).
        axis: (3,) direction of the falloff, any non-zero length; default: uniform on the sphere.

    Returns:
        (N,) bool mask, True for the points that are kept.

    Raises:
        ValueError: naming the argument and its value, for ``points`` not (N, 3) and finite,
            an ``axis`` not a finite non-zero (3,) vector, or points with no extent along it.
    """
    return _keep_mask("gradient", points, rng, axis, "density_gradient")


def density_striped(
    points: np.ndarray, rng: np.random.Generator, axis: np.ndarray | None = None
) -> np.ndarray:
    """Keep mask of the ``striped`` density variant: parallel sparse bands across the shape.

    The extent of the cloud along ``axis`` is cut into :data:`STRIPE_COUNT` equal periods; a point
    in the first :data:`STRIPE_BAND_FRACTION` of its period is kept with probability
    :data:`STRIPE_KEEP`, any other point is kept.

    Args:
        points: (N, 3) float array, finite, not all at the same position along the axis.
        rng: the random generator (draws the axis if not given, then the keep decisions).
        axis: (3,) direction across the stripes, any non-zero length; default: uniform on the
            sphere.

    Returns:
        (N,) bool mask, True for the points that are kept.

    Raises:
        ValueError: naming the argument and its value, for ``points`` not (N, 3) and finite,
            an ``axis`` not a finite non-zero (3,) vector, or points with no extent along it.
    """
    return _keep_mask("striped", points, rng, axis, "density_striped")


def apply_setting(
    points: np.ndarray, normals: np.ndarray, setting: str, rng: np.random.Generator
) -> BenchmarkCloud:
    """Derive one benchmark setting from a clean sample.

    Args:
        points: (N, 3) float array, the clean sample.
        normals: (N, 3) float array, its normals.
        setting: one of :data:`SETTINGS`.
        rng: the random generator of this setting (unused for ``"clean"``).

    Returns:
        :class:`BenchmarkCloud`: noisy points with the clean normals, or the kept subset.

    Raises:
        ValueError: naming the argument and its value, for ``points`` not (N, 3) and finite,
            ``normals`` of another shape or not finite, an unknown ``setting``, or (density
            settings) points with no extent along the drawn axis.
    """
    owner = "apply_setting"
    points = checked_points(owner, points)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != points.shape:
        raise ValueError(
            f"{owner}: expected normals of the points' shape {points.shape}, got {normals.shape}"
        )
    check_finite_rows(owner, "normals", normals)
    _check_setting(setting, owner)
    all_index = np.arange(len(points), dtype=np.int64)
    if setting == "clean":
        return BenchmarkCloud(points, normals, all_index)
    if setting in _NOISE_SETTINGS:
        noisy = add_gaussian_noise(points, NOISE_LEVELS[_NOISE_SETTINGS[setting]], rng)
        return BenchmarkCloud(noisy, normals, all_index)
    kept = np.flatnonzero(_keep_mask(setting, points, rng, None, owner))
    return BenchmarkCloud(points[kept], normals[kept], kept)


def _clean_sample(
    vertices: np.ndarray, faces: np.ndarray, count: int, seed: int | Sequence[int], owner: str
) -> tuple[np.ndarray, np.ndarray, list[np.random.Generator]]:
    """The clean sample of a shape and one independent generator per setting."""
    rng = np.random.default_rng(seed)
    points, normals, _ = _sample_surface(vertices, faces, count, rng, owner)
    return points, normals, rng.spawn(len(SETTINGS))


def make_benchmark_cloud(
    vertices: np.ndarray,
    faces: np.ndarray,
    setting: str,
    count: int,
    seed: int | Sequence[int],
) -> BenchmarkCloud:
    """One PCPNet benchmark setting of a mesh, reproducibly.

    ``numpy.random.default_rng(seed)`` first draws the clean sample of ``count`` points, which is
    the same for every setting of a given seed; then it spawns one independent generator per
    setting (in the order of :data:`SETTINGS`) for that setting's noise or density mask.

    Args:
        vertices: (V, 3) float array.
        faces: (F, 3) integer array.
        setting: one of :data:`SETTINGS`.
        count: points in the clean sample, >= 1.
        seed: anything ``numpy.random.default_rng`` accepts as a seed (int or sequence of ints).

    Returns:
        :class:`BenchmarkCloud` with ``count`` points (fewer for ``gradient`` and ``striped``).

    Raises:
        ValueError: an unknown ``setting``, or bad input as for :func:`sample_surface`; the
            message starts with ``make_benchmark_cloud``.
    """
    owner = "make_benchmark_cloud"
    _check_setting(setting, owner)
    points, normals, streams = _clean_sample(vertices, faces, count, seed, owner)
    return apply_setting(points, normals, setting, streams[SETTINGS.index(setting)])


def make_benchmark_clouds(
    vertices: np.ndarray, faces: np.ndarray, count: int, seed: int | Sequence[int]
) -> dict[str, BenchmarkCloud]:
    """All six settings of a mesh, sampled once; equal to :func:`make_benchmark_cloud` per setting.

    Args:
        vertices: (V, 3) float array.
        faces: (F, 3) integer array.
        count: points in the clean sample, >= 1.
        seed: anything ``numpy.random.default_rng`` accepts as a seed.

    Returns:
        dict from each name of :data:`SETTINGS` (in that order) to its :class:`BenchmarkCloud`.

    Raises:
        ValueError: bad input as for :func:`sample_surface`; the message starts with
            ``make_benchmark_clouds``.
    """
    points, normals, streams = _clean_sample(vertices, faces, count, seed, "make_benchmark_clouds")
    return {
        setting: apply_setting(points, normals, setting, stream)
        for setting, stream in zip(SETTINGS, streams, strict=True)
    }
