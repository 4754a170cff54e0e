"""Tests of graphfit.data.meshes on meshes and clouds built here (no data files needed)."""

import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from graphfit.data.meshes import (
    GRADIENT_MIN_KEEP,
    NOISE_LEVELS,
    SETTINGS,
    STRIPE_BAND_FRACTION,
    STRIPE_COUNT,
    STRIPE_KEEP,
    add_gaussian_noise,
    apply_setting,
    bounding_box_diagonal,
    density_gradient,
    density_striped,
    load_mesh,
    make_benchmark_cloud,
    make_benchmark_clouds,
    sample_surface,
)
from graphfit.validation import check_finite_rows

SEED = 0
OTHER_SEED = 1
SURFACE_TOL = 1e-12
# Chi-square p-value below which face counts are judged not proportional to area.
CHI2_MIN_PVALUE = 1e-3
# Relative tolerance on a face count (60k samples: the smallest expected count is 3.3k).
COUNT_RTOL = 0.05
# Relative tolerance on a sample standard deviation (brief: within 5%).
STD_RTOL = 0.05
# Absolute tolerance on a kept fraction: several binomial standard deviations at these sizes.
FRACTION_TOL = 0.015
DENSITY_POINTS = 40_000
HISTOGRAM_BINS = 10


def box_mesh(sizes: tuple[float, float, float] = (1.0, 1.0, 1.0)):
    """Closed box [0, sizes] with 12 outward-facing triangles.

    Returns:
        vertices (8, 3), faces (12, 3), face_normals (12, 3) outward unit normals,
        face_planes (12,) as (axis, side) pairs of the face's plane x[axis] = side * sizes[axis].
    """
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    faces, normals, planes = [], [], []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3  # e_u x e_v = e_axis
        for side in (0, 1):
            square = []
            for a, b in ((0, 0), (1, 0), (1, 1), (0, 1)):
                corner = np.zeros(3)
                corner[[axis, u, v]] = side, a, b
                square.append(int(np.flatnonzero((corners == corner).all(axis=1))[0]))
            if side == 0:
                square.reverse()
            faces += [square[:3], [square[0], square[2], square[3]]]
            normal = np.zeros(3)
            normal[axis] = 1.0 if side else -1.0
            normals += [normal, normal]
            planes += [(axis, side), (axis, side)]
    return corners * np.asarray(sizes), np.array(faces), np.array(normals), planes


def barycentric(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points projected into (N, 3, 3) triangles."""
    e1 = triangles[:, 1] - triangles[:, 0]
    e2 = triangles[:, 2] - triangles[:, 0]
    d = points - triangles[:, 0]
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d1, d2 = (d * e1).sum(1), (d * e2).sum(1)
    denom = d11 * d22 - d12**2
    b1 = (d22 * d1 - d12 * d2) / denom
    b2 = (d11 * d2 - d12 * d1) / denom
    return np.stack([1 - b1 - b2, b1, b2], axis=1)


def uniform_cube_points(count: int = DENSITY_POINTS) -> np.ndarray:
    return np.random.default_rng(SEED).random((count, 3))


def test_unit_cube_samples_lie_on_their_faces():
    vertices, faces, face_normals, planes = box_mesh()
    points, normals, face_index = sample_surface(
        vertices, faces, 20_000, np.random.default_rng(SEED)
    )
    triangles = vertices[faces[face_index]]
    plane_distance = np.abs(((points - triangles[:, 0]) * face_normals[face_index]).sum(1))
    assert plane_distance.max() < SURFACE_TOL
    assert barycentric(points, triangles).min() > -SURFACE_TOL
    axis, side = np.array([planes[i] for i in face_index]).T
    on_cube = np.abs(points[np.arange(len(points)), axis] - side)
    assert on_cube.max() < SURFACE_TOL
    assert np.abs(normals - face_normals[face_index]).max() < SURFACE_TOL


def test_face_frequency_is_proportional_to_area():
    sizes = (1.0, 2.0, 3.0)
    vertices, faces, _, planes = box_mesh(sizes)
    count = 60_000
    _, _, face_index = sample_surface(vertices, faces, count, np.random.default_rng(SEED))
    areas = np.array([np.prod(np.delete(sizes, axis)) / 2 for axis, _ in planes])
    expected = count * areas / areas.sum()
    observed = np.bincount(face_index, minlength=len(faces))
    assert stats.chisquare(observed, expected).pvalue > CHI2_MIN_PVALUE
    assert np.abs(observed / expected - 1).max() < COUNT_RTOL


def test_points_are_uniform_inside_a_triangle():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    count = 40_000
    points, _, _ = sample_surface(
        vertices, np.array([[0, 1, 2]]), count, np.random.default_rng(SEED)
    )
    weights = barycentric(points, np.broadcast_to(vertices, (count, 3, 3)))
    # The midpoints cut the triangle into four of equal area: three corners and the middle one.
    region = np.where(weights.max(axis=1) > 0.5, weights.argmax(axis=1), 3)
    observed = np.bincount(region, minlength=4)
    assert stats.chisquare(observed, np.full(4, count / 4)).pvalue > CHI2_MIN_PVALUE
    assert np.abs(points.mean(axis=0) - vertices.mean(axis=0)).max() < 0.005


def test_degenerate_faces_are_never_chosen():
    vertices, faces, _, _ = box_mesh()
    collinear = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 2.0], [3.0, 3.0, 2.0]])
    vertices = np.vstack([vertices, collinear])
    degenerate = np.array([[0, 0, 1], [8, 9, 10], [5, 5, 5]])
    faces = np.vstack([faces, degenerate])
    _, normals, face_index = sample_surface(vertices, faces, 20_000, np.random.default_rng(SEED))
    assert face_index.max() < len(faces) - len(degenerate)
    assert np.abs(np.linalg.norm(normals, axis=1) - 1).max() < SURFACE_TOL


def test_check_finite_rows_names_the_first_bad_row():
    check_finite_rows("f", "points", np.zeros((3, 3)))
    check_finite_rows("f", "points", np.zeros((0, 3)))
    values = np.zeros((4, 2))
    values[2, 1], values[3, 0] = np.inf, np.nan
    with pytest.raises(
        ValueError, match=re.escape("owner: expected finite values, got [0.0, inf] at row 2")
    ):
        check_finite_rows("owner", "values", values)


@pytest.mark.parametrize(
    ("vertices", "faces", "count", "message"),
    [
        (
            np.zeros((4, 2)),
            np.array([[0, 1, 2]]),
            10,
            "expected vertices of shape (V, 3), got (4, 2)",
        ),
        (
            np.array([[0.0, 0, 0], [1, 0, 0], [0, np.nan, 0]]),
            np.array([[0, 1, 2]]),
            10,
            "expected finite vertices, got [0.0, nan, 0.0] at row 2",
        ),
        (
            np.eye(3),
            np.array([[0.0, 1.0, 2.0]]),
            10,
            "expected integer faces of shape (F, 3), got float64 (1, 3)",
        ),
        (
            np.eye(3),
            np.array([[0, 1, 2], [2, 3, 0]]),
            10,
            "expected face indices in [0, 3) (the vertices), got 3 in face [2, 3, 0] at row 1 of "
            "faces",
        ),
        (
            np.eye(3),
            np.array([[-1, 1, 2]]),
            10,
            "expected face indices in [0, 3) (the vertices), got -1 in face [-1, 1, 2] at row 0",
        ),
        (np.eye(3), np.array([[0, 1, 2]]), 0, "expected count >= 1, got 0"),
        (
            np.eye(3),
            np.array([[0, 1, 1], [2, 2, 2]]),
            10,
            "expected faces with a non-zero area, got 2 faces, every one degenerate",
        ),
    ],
)
def test_sample_surface_rejects_bad_input(vertices, faces, count, message):
    with pytest.raises(ValueError, match=re.escape(f"sample_surface: {message}")):
        sample_surface(vertices, faces, count, np.random.default_rng(SEED))
    with pytest.raises(ValueError, match=re.escape(f"make_benchmark_clouds: {message}")):
        make_benchmark_clouds(vertices, faces, count, SEED)
    with pytest.raises(ValueError, match=re.escape(f"make_benchmark_cloud: {message}")):
        make_benchmark_cloud(vertices, faces, "clean", count, SEED)


@pytest.mark.parametrize("level", ["low", "med", "high"])
def test_noise_std_is_sigma_times_diagonal(level):
    points = uniform_cube_points() * np.array([1.0, 2.0, 0.5])
    noisy = add_gaussian_noise(points, NOISE_LEVELS[level], np.random.default_rng(SEED))
    sigma = NOISE_LEVELS[level] * bounding_box_diagonal(points)
    assert bounding_box_diagonal(points) == pytest.approx(np.sqrt(1 + 4 + 0.25), rel=1e-3)
    displacement = noisy - points
    assert np.abs(displacement.std(axis=0) / sigma - 1).max() < STD_RTOL
    assert np.abs(displacement.mean(axis=0)).max() < STD_RTOL * sigma


def test_zero_noise_keeps_points_and_negative_noise_is_rejected():
    points = uniform_cube_points(100)
    rng = np.random.default_rng(SEED)
    assert np.array_equal(add_gaussian_noise(points, NOISE_LEVELS["none"], rng), points)
    with pytest.raises(
        ValueError, match="add_gaussian_noise: expected sigma_fraction >= 0, got -0.1"
    ):
        add_gaussian_noise(points, -0.1, rng)
    points[7, 2] = np.inf
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"add_gaussian_noise: expected finite points, got {points[7].tolist()} at row 7"
        ),
    ):
        add_gaussian_noise(points, 0.1, rng)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "bounding_box_diagonal: expected points of shape (N, 3) with N >= 1, got (0, 3)"
        ),
    ):
        bounding_box_diagonal(np.zeros((0, 3)))


def test_gradient_keep_probability_falls_linearly():
    points = uniform_cube_points()
    keep = density_gradient(points, np.random.default_rng(SEED), axis=np.array([2.0, 0, 0]))
    assert keep.dtype == np.bool_
    assert keep.mean() == pytest.approx((1 + GRADIENT_MIN_KEEP) / 2, abs=FRACTION_TOL)
    bins = np.minimum((points[:, 0] * HISTOGRAM_BINS).astype(int), HISTOGRAM_BINS - 1)
    centres = (np.arange(HISTOGRAM_BINS) + 0.5) / HISTOGRAM_BINS
    expected = 1 - (1 - GRADIENT_MIN_KEEP) * centres
    kept = np.bincount(bins, weights=keep) / np.bincount(bins)
    assert np.abs(kept - expected).max() < 2 * FRACTION_TOL
    assert kept[0] > 0.9 and kept[-1] < 0.12


def test_striped_bands_keep_few_points():
    points = uniform_cube_points()
    keep = density_striped(points, np.random.default_rng(SEED), axis=np.array([0, 0, -0.5]))
    t = (points[:, 2].max() - points[:, 2]) / np.ptp(points[:, 2])
    in_band = np.modf(t * STRIPE_COUNT)[0] < STRIPE_BAND_FRACTION
    assert keep[in_band].mean() == pytest.approx(STRIPE_KEEP, abs=FRACTION_TOL / 2)
    assert keep[~in_band].all()
    expected = STRIPE_BAND_FRACTION * STRIPE_KEEP + 1 - STRIPE_BAND_FRACTION
    assert keep.mean() == pytest.approx(expected, abs=FRACTION_TOL)


@pytest.mark.parametrize("density", [density_gradient, density_striped])
def test_density_masks_are_seeded(density):
    points = uniform_cube_points(5000)
    first = density(points, np.random.default_rng(SEED))
    again = density(points, np.random.default_rng(SEED))
    other = density(points, np.random.default_rng(OTHER_SEED))
    assert np.array_equal(first, again)
    assert np.mean(first != other) > 0.1


@pytest.mark.parametrize("density", [density_gradient, density_striped])
def test_density_rejects_bad_input(density):
    rng = np.random.default_rng(SEED)
    owner = density.__name__
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"{owner}: expected points with a non-zero extent along the axis [0.0, 0.0, 1.0], "
            "got all 10 at position 2.0 along it"
        ),
    ):
        density(np.full((10, 3), 2.0), rng, axis=np.array([0.0, 0.0, 3.0]))
    with pytest.raises(ValueError, match=f"{owner}: expected points with a non-zero extent"):
        density(np.ones((10, 3)), rng)
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"{owner}: expected axis to be a finite non-zero vector of shape (3,), got [0.0, 0.0, 0.0]"
        ),
    ):
        density(uniform_cube_points(10), rng, axis=np.zeros(3))
    with pytest.raises(
        ValueError, match=re.escape(f"{owner}: expected points of shape (N, 3) with N >= 1, got")
    ):
        density(np.ones((10, 2)), rng)
    points = uniform_cube_points(10)
    points[4] = np.nan
    with pytest.raises(
        ValueError,
        match=re.escape(f"{owner}: expected finite points, got [nan, nan, nan] at row 4"),
    ):
        density(points, rng)


def test_benchmark_settings_derive_from_one_clean_sample():
    vertices, faces, _, _ = box_mesh((1.0, 2.0, 3.0))
    count = 20_000
    clouds = make_benchmark_clouds(vertices, faces, count, SEED)
    assert tuple(clouds) == SETTINGS
    clean = clouds["clean"]
    diagonal = bounding_box_diagonal(clean.points)
    for setting, level in (("noise_low", "low"), ("noise_med", "med"), ("noise_high", "high")):
        noisy = clouds[setting]
        assert np.array_equal(noisy.normals, clean.normals)
        std = (noisy.points - clean.points).std(axis=0)
        assert np.abs(std / (NOISE_LEVELS[level] * diagonal) - 1).max() < STD_RTOL
    for setting in ("gradient", "striped"):
        reduced = clouds[setting]
        assert np.array_equal(reduced.points, clean.points[reduced.source_index])
        assert np.array_equal(reduced.normals, clean.normals[reduced.source_index])
        assert 0.1 * count < len(reduced.points) < 0.9 * count
    assert np.abs(np.abs(clean.normals).sum(axis=1) - 1).max() < SURFACE_TOL


@pytest.mark.parametrize("setting", SETTINGS)
def test_benchmark_cloud_is_reproducible(setting):
    vertices, faces, _, _ = box_mesh()
    first = make_benchmark_cloud(vertices, faces, setting, 2000, SEED)
    again = make_benchmark_cloud(vertices, faces, setting, 2000, SEED)
    other = make_benchmark_cloud(vertices, faces, setting, 2000, OTHER_SEED)
    together = make_benchmark_clouds(vertices, faces, 2000, SEED)[setting]
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(a, b)
    for a, b in zip(first, together, strict=True):
        assert np.array_equal(a, b)
    assert not np.array_equal(first.points[:100], other.points[:100])


def test_benchmark_cloud_rejects_unknown_setting():
    vertices, faces, _, _ = box_mesh()
    with pytest.raises(
        ValueError,
        match=re.escape(f"make_benchmark_cloud: expected setting in {SETTINGS}, got 'noisy'"),
    ):
        make_benchmark_cloud(vertices, faces, "noisy", 100, SEED)


def test_apply_setting_rejects_bad_input():
    points = uniform_cube_points(20)
    rng = np.random.default_rng(SEED)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "apply_setting: expected normals of the points' shape (20, 3), got (19, 3)"
        ),
    ):
        apply_setting(points, points[:19], "clean", rng)
    normals = points.copy()
    normals[3] = [0.0, np.nan, 1.0]
    with pytest.raises(
        ValueError,
        match=re.escape("apply_setting: expected finite normals, got [0.0, nan, 1.0] at row 3"),
    ):
        apply_setting(points, normals, "clean", rng)
    with pytest.raises(
        ValueError,
        match=re.escape(f"apply_setting: expected setting in {SETTINGS}, got 'noisy'"),
    ):
        apply_setting(points, points, "noisy", rng)
    with pytest.raises(
        ValueError,
        match=re.escape("apply_setting: expected points of shape (N, 3) with N >= 1, got (0, 3)"),
    ):
        apply_setting(np.zeros((0, 3)), np.zeros((0, 3)), "clean", rng)
    for setting in ("gradient", "striped"):
        with pytest.raises(
            ValueError, match="apply_setting: expected points with a non-zero extent along the axis"
        ):
            apply_setting(np.ones((5, 3)), np.ones((5, 3)), setting, rng)


def write_off(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(repr(float(c)) for c in vertex) for vertex in vertices]
    lines += ["3 " + " ".join(str(i) for i in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_load_mesh_reads_off(tmp_path):
    vertices, faces, _, _ = box_mesh((1.0, 2.0, 3.0))
    loaded_vertices, loaded_faces = load_mesh(write_off(tmp_path / "box.off", vertices, faces))
    assert loaded_vertices.dtype == np.float64 and loaded_faces.dtype == np.int64
    assert np.array_equal(loaded_vertices, vertices)
    assert np.array_equal(loaded_faces, faces)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("garbage\n", "not a valid mesh file"),
        ("OFF\n0 0 0\n", "no vertices in .*: expected at least one"),
        ("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "has no triangle faces"),
    ],
)
def test_load_mesh_rejects_bad_files(tmp_path, text, message):
    path = tmp_path / "bad.off"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_load_mesh_missing_file(tmp_path):
    path = tmp_path / "missing.off"
    with pytest.raises(FileNotFoundError, match=re.escape(f"mesh file not found: {path}")):
        load_mesh(path)
