"""Tests of graphfit.data.pcpnet: file round trips, list files, dataset generation, errors."""

import re
from pathlib import Path

import numpy as np
import pytest

from graphfit.data.meshes import DENSITY_SETTINGS, SETTINGS
from graphfit.data.pcpnet import (
    ALL_LIST_NAME,
    PointCloudShape,
    generate_dataset,
    read_shape,
    read_shape_list,
    shape_name,
    write_shape,
    write_shape_list,
)

SEED = 0
POINTS = 200
EVAL_POINTS = 20
TINY_COUNT = 500
TINY_EVAL = 50
# Clean points are stored as float32: their distance to the box surface is float32 round-off.
FLOAT32_SURFACE_TOL = 1e-6


def random_shape_arrays(count: int = POINTS):
    rng = np.random.default_rng(SEED)
    points = rng.normal(size=(count, 3)).astype(np.float32)
    normals = rng.normal(size=(count, 3)).astype(np.float32)
    curvatures = rng.normal(size=(count, 2)).astype(np.float32)
    indices = rng.choice(count, size=EVAL_POINTS, replace=False)
    return points, normals, curvatures, indices


def test_write_read_round_trip_is_exact(tmp_path):
    points, normals, curvatures, indices = random_shape_arrays()
    write_shape(tmp_path / "out", "shape_a", points, normals, curvatures, indices)
    shape = read_shape(tmp_path / "out", "shape_a")
    assert shape.name == "shape_a"
    assert shape.points.dtype == np.float32 and shape.eval_indices.dtype == np.int64
    assert np.array_equal(shape.points, points)
    assert np.array_equal(shape.normals, normals)
    assert np.array_equal(shape.curvatures, curvatures)
    assert np.array_equal(shape.eval_indices, indices)


def test_float64_input_reads_back_as_its_float32_value(tmp_path):
    points = np.random.default_rng(SEED).normal(size=(POINTS, 3)) * 1e3
    write_shape(tmp_path, "big", points, None)
    shape = read_shape(tmp_path, "big")
    assert np.array_equal(shape.points, points.astype(np.float32))
    assert shape.normals is None and shape.curvatures is None and shape.eval_indices is None


def test_rewriting_without_optional_fields_removes_their_files(tmp_path):
    points, normals, curvatures, indices = random_shape_arrays()
    write_shape(tmp_path, "s", points, normals, curvatures, indices)
    write_shape(tmp_path, "s", points, normals)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.normals", "s.xyz"]
    assert np.array_equal(read_shape(tmp_path, "s").normals, normals)


def test_shape_list_round_trip(tmp_path):
    names = ["bunny_clean", "cup-2_noise_low", "x.y"]
    write_shape_list(tmp_path / "lists" / "train.txt", names)
    assert (tmp_path / "lists" / "train.txt").read_text() == "bunny_clean\ncup-2_noise_low\nx.y\n"
    assert read_shape_list(tmp_path / "lists" / "train.txt") == names


def test_shape_list_ignores_blank_lines_and_spaces(tmp_path):
    (tmp_path / "list.txt").write_text("\n  a \n\nb\r\n")
    assert read_shape_list(tmp_path / "list.txt") == ["a", "b"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "expected at least one shape name in {path}, got none"),
        ("a\nb\na\n", "expected each shape once in {path}, got 'a' twice"),
        (
            "a b\n",
            "invalid shape name 'a b': expected a non-empty name without white space or "
            "path separators, in {path}",
        ),
        ("../escape\n", "invalid shape name '../escape'"),
    ],
)
def test_read_shape_list_errors(tmp_path, text, message):
    path = tmp_path / "list.txt"
    path.write_text(text)
    expected = "read_shape_list: " + message.format(path=path)
    with pytest.raises(ValueError, match=re.escape(expected)):
        read_shape_list(path)


def test_shape_list_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="shape list not found: .*missing.txt"):
        read_shape_list(tmp_path / "missing.txt")
    with pytest.raises(
        ValueError,
        match=re.escape("write_shape_list: expected at least one shape name in names, got none"),
    ):
        write_shape_list(tmp_path / "empty.txt", iter([]))
    with pytest.raises(ValueError, match="write_shape_list: invalid shape name 'sub/dir'"):
        write_shape_list(tmp_path / "bad.txt", ["ok", "sub/dir"])
    assert not (tmp_path / "empty.txt").exists() and not (tmp_path / "bad.txt").exists()


@pytest.mark.parametrize(
    ("extension", "text", "message"),
    [
        ("normals", "0 0 1\n" * (POINTS - 1), f"has {POINTS - 1} lines, expected {POINTS}"),
        ("curv", "1 2 3\n" * POINTS, "has 3 columns per line, expected 2"),
        ("normals", "0 0 x\n" * POINTS, "cannot parse"),
        ("pidx", "0\n1.5\n", "cannot parse"),
        ("pidx", f"0\n{POINTS}\n", f"has indices outside \\[0, {POINTS}\\)"),
        ("xyz", "", "holds no data"),
    ],
)
def test_read_shape_reports_the_bad_file(tmp_path, extension, text, message):
    points, normals, _, _ = random_shape_arrays()
    write_shape(tmp_path, "s", points, normals)
    path = tmp_path / f"s.{extension}"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        read_shape(tmp_path, "s")
    assert str(path) in str(info.value)


def test_read_shape_missing_points_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(f"file not found: {tmp_path}/s.xyz")):
        read_shape(tmp_path, "s")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"points": np.zeros((4, 2))}, re.escape("expected points of shape (N, 3)")),
        (
            {"points": np.array([[0, 0, 0], [1, 2, 3], [1, np.inf, 0], [0, 0, np.nan]])},
            re.escape("PointCloudShape 's': expected finite points, got [1.0, inf, 0.0] at row 2"),
        ),
        ({"normals": np.zeros((3, 3))}, re.escape("expected normals of shape (4, 3), got (3, 3)")),
        ({"curvatures": np.zeros((4, 3))}, re.escape("expected curvatures of shape (4, 2)")),
        ({"eval_indices": np.array([0, 4])}, re.escape("eval_indices must be in [0, 4)")),
        ({"eval_indices": np.array([0.0, 1.0])}, "expected eval_indices of shape"),
        ({"name": "a b"}, "invalid shape name 'a b'"),
        ({"name": ".."}, "invalid shape name '..'"),
    ],
)
def test_point_cloud_shape_validation(kwargs, message):
    fields = {"name": "s", "points": np.zeros((4, 3))} | kwargs
    with pytest.raises(ValueError, match=message):
        PointCloudShape(**fields)


def test_shape_name_rejects_unknown_setting():
    assert shape_name("bunny", "noise_med") == "bunny_noise_med"
    with pytest.raises(
        ValueError, match=re.escape(f"shape_name: expected setting in {SETTINGS}, got 'noisy'")
    ):
        shape_name("bunny", "noisy")


def write_box_off(path: Path, sizes: tuple[float, float, float]) -> Path:
    """A closed box [0, sizes] as 6 quads (trimesh splits them into 12 triangles)."""
    corners = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]) * sizes
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["OFF", "8 6 0"] + [" ".join(map(str, corner.tolist())) for corner in corners]
    lines += ["4 " + " ".join(map(str, quad)) for quad in quads]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def mesh_dir(tmp_path) -> Path:
    folder = tmp_path / "meshes"
    folder.mkdir()
    write_box_off(folder / "box.off", (1.0, 2.0, 3.0))
    write_box_off(folder / "slab.off", (2.0, 2.0, 0.5))
    return folder


def test_generate_dataset_writes_six_settings_and_lists(tmp_path, mesh_dir):
    out = tmp_path / "out"
    meshes = [mesh_dir / "box.off", mesh_dir / "slab.off"]
    names = generate_dataset(meshes, out, count=TINY_COUNT, eval_count=TINY_EVAL, seed=SEED)
    expected = [f"{stem}_{setting}" for stem in ("box", "slab") for setting in SETTINGS]
    assert names == expected == [shape_name(s, t) for s in ("box", "slab") for t in SETTINGS]
    assert read_shape_list(out / ALL_LIST_NAME) == expected
    for setting in SETTINGS:
        assert read_shape_list(out / f"{setting}.txt") == [f"box_{setting}", f"slab_{setting}"]
    assert sorted(p.name for p in mesh_dir.iterdir()) == ["box.off", "slab.off"]
    assert {p.parent for p in tmp_path.rglob("*") if p.is_file()} == {mesh_dir, out}


def test_generated_shapes_follow_the_protocol(tmp_path, mesh_dir):
    out = tmp_path / "out"
    generate_dataset([mesh_dir / "box.off"], out, TINY_COUNT, TINY_EVAL, SEED)
    shapes = {setting: read_shape(out, f"box_{setting}") for setting in SETTINGS}
    clean = shapes["clean"]
    sizes = np.array([1.0, 2.0, 3.0], dtype=np.float32)
    to_surface = np.minimum(np.abs(clean.points), np.abs(clean.points - sizes)).min(axis=1)
    assert len(clean.points) == TINY_COUNT and to_surface.max() < FLOAT32_SURFACE_TOL
    assert np.abs(np.abs(clean.normals).sum(axis=1) - 1).max() == 0
    clean_rows = set(map(tuple, clean.points.tolist()))
    for setting, shape in shapes.items():
        indices = shape.eval_indices
        assert len(indices) == TINY_EVAL == len(np.unique(indices))
        if setting in DENSITY_SETTINGS:
            assert TINY_EVAL < len(shape.points) < 0.9 * TINY_COUNT
            assert set(map(tuple, shape.points.tolist())) <= clean_rows
        else:
            assert np.array_equal(shape.normals, clean.normals)
            assert np.array_equal(indices, clean.eval_indices)
    displacement = np.abs(shapes["noise_high"].points - clean.points)
    assert 0 < displacement.mean() < 0.012 * np.linalg.norm(sizes)


def test_generate_dataset_is_reproducible_per_mesh(tmp_path, mesh_dir):
    both = [mesh_dir / "box.off", mesh_dir / "slab.off"]
    generate_dataset(both, tmp_path / "a", TINY_COUNT, TINY_EVAL, SEED)
    generate_dataset(both[1:], tmp_path / "b", TINY_COUNT, TINY_EVAL, SEED)
    generate_dataset(both[1:], tmp_path / "c", TINY_COUNT, TINY_EVAL, SEED + 1)
    for extension in ("xyz", "normals", "pidx"):
        name = f"slab_striped.{extension}"
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes()


def test_generate_dataset_errors(tmp_path, mesh_dir):
    out = tmp_path / "out"
    box = mesh_dir / "box.off"
    other = tmp_path / "box.off"
    write_box_off(other, (1.0, 1.0, 1.0))
    with pytest.raises(
        ValueError, match="generate_dataset: expected at least one mesh in mesh_paths, got none"
    ):
        generate_dataset([], out)
    with pytest.raises(ValueError, match=f"meshes {re.escape(str(box))} and .* the same stem"):
        generate_dataset([box, other], out, TINY_COUNT, TINY_EVAL)
    with pytest.raises(
        ValueError,
        match="generate_dataset: expected 1 <= eval_count <= count, got eval_count=600 and count=500",
    ):
        generate_dataset([box], out, TINY_COUNT, 600)
    with pytest.raises(FileNotFoundError, match="mesh file not found"):
        generate_dataset([mesh_dir / "nothing.off"], out, TINY_COUNT, TINY_EVAL)
    spaced = tmp_path / "a b.off"
    write_box_off(spaced, (1.0, 1.0, 1.0))
    with pytest.raises(
        ValueError,
        match=rf"generate_dataset: invalid shape name 'a b': .*, the stem of {re.escape(str(spaced))}",
    ):
        generate_dataset([spaced], out, TINY_COUNT, TINY_EVAL)
    assert not out.exists()
    with pytest.raises(ValueError, match="shape box_gradient has .* fewer than eval_count=450"):
        generate_dataset([box], out, TINY_COUNT, 450)
