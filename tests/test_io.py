"""graphfit.io: lossless round trips (bit for bit, normals added), header and column rules,
atomic writes, and one test per error message."""

import errno
import subprocess
import sys

import laspy
import numpy as np
import pytest
from plyfile import PlyData, PlyElement

import graphfit.io.npy
from graphfit.io import (
    LAS_CURVATURE_NAMES,
    LAS_NORMAL_NAMES,
    SUPPORTED_EXTENSIONS,
    WRITABLE_EXTENSIONS,
    PointCloud,
    atomic_path,
    check_output_path,
    read_point_cloud,
    write_point_cloud,
)
from graphfit.io.las import scales_and_offsets

COUNT = 64
# Formats whose written files name their normal columns (PTS has no header of names; a plain
# .npy array has no names at all).
NAMED_NORMALS = (".ply", ".xyz", ".txt", ".csv", ".las", ".laz")
# LAS stores normals and curvatures as float32 extra dimensions.
FLOAT32_EPS = 6e-8


@pytest.fixture
def estimates(rng):
    normals = rng.normal(size=(COUNT, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    curvatures = np.sort(rng.normal(size=(COUNT, 2)), axis=1)[:, ::-1]
    return normals, curvatures


@pytest.mark.parametrize("extension", WRITABLE_EXTENSIONS)
def test_round_trip_from_arrays(extension, tmp_path, rng, estimates):
    normals, curvatures = estimates
    points = rng.uniform(-10, 10, (COUNT, 3))
    path = tmp_path / f"cloud{extension}"
    write_point_cloud(path, points, normals, curvatures=curvatures)
    columns = None
    if extension in (".pts", ".npy"):  # no names in the file: name the columns
        columns = ["x", "y", "z", "nx", "ny", "nz", "k1", "k2"]
    cloud = read_point_cloud(path, columns=columns)
    if extension in (".las", ".laz"):
        scale = scales_and_offsets(points)[0][0]
        np.testing.assert_allclose(cloud.points, points, rtol=0, atol=scale / 2)
        np.testing.assert_allclose(cloud.normals, normals, rtol=0, atol=FLOAT32_EPS)
        for name, values in zip(
            LAS_CURVATURE_NAMES,
            (curvatures.mean(1), curvatures[:, 0], curvatures[:, 1]),
            strict=True,
        ):
            np.testing.assert_allclose(cloud.attributes[name], values, rtol=1e-6)
    else:
        np.testing.assert_array_equal(cloud.points, points)
        np.testing.assert_array_equal(cloud.normals, normals)
        np.testing.assert_array_equal(cloud.attributes["k1"], curvatures[:, 0])
        np.testing.assert_array_equal(cloud.attributes["k2"], curvatures[:, 1])


def test_named_normals_are_read_back_without_columns(tmp_path, rng, estimates):
    for extension in NAMED_NORMALS:
        path = tmp_path / f"cloud{extension}"
        write_point_cloud(path, rng.uniform(-1, 1, (COUNT, 3)), estimates[0])
        assert read_point_cloud(path).normals is not None, extension


def _las_with_every_dimension(rng, point_format: int = 7) -> laspy.LasData:
    """A LAS 1.4 cloud with random values in every standard dimension, an extra dimension
    and a VLR."""
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.0001])
    header.offsets = np.array([651_000.0, 5_123_000.0, 100.0])
    header.add_extra_dims([laspy.ExtraBytesParams(name="Reflectance", type=np.float32)])
    header.vlrs.append(laspy.VLR("graphfit_test", 42, "a VLR", b"kept as it is"))
    las = laspy.LasData(header)
    las.x = 651_000 + rng.uniform(0, 500, COUNT)
    las.y = 5_123_000 + rng.uniform(0, 500, COUNT)
    las.z = 100 + rng.uniform(0, 50, COUNT)
    for dimension in header.point_format.dimensions:
        if dimension.name in ("X", "Y", "Z"):
            continue
        if dimension.kind == laspy.DimensionKind.FloatingPoint:
            las[dimension.name] = rng.uniform(0, 1e6, COUNT)
        else:
            las[dimension.name] = rng.integers(dimension.min, dimension.max, COUNT, endpoint=True)
    return las


@pytest.mark.parametrize("extension", [".las", ".laz"])
def test_las_round_trip_keeps_every_dimension_bit_for_bit(extension, tmp_path, rng, estimates):
    normals, curvatures = estimates
    original = _las_with_every_dimension(rng)
    source = tmp_path / f"scan{extension}"
    original.write(str(source))
    cloud = read_point_cloud(source)
    assert cloud.normals is None and "gps_time" in cloud.attributes
    output = tmp_path / f"scan_normals{extension}"
    write_point_cloud(output, cloud, normals, curvatures=curvatures)

    before, after = laspy.read(str(source)), laspy.read(str(output))
    assert str(after.header.version) == "1.4" and after.header.point_format.id == 7
    np.testing.assert_array_equal(after.header.scales, before.header.scales)
    np.testing.assert_array_equal(after.header.offsets, before.header.offsets)
    kept = [vlr for vlr in after.header.vlrs if vlr.user_id == "graphfit_test"]
    assert len(kept) == 1 and kept[0].record_data == b"kept as it is"
    for name in before.point_format.dimension_names:
        assert np.array_equal(np.asarray(after[name]), np.asarray(before[name])), name
    assert set(LAS_NORMAL_NAMES + LAS_CURVATURE_NAMES) <= set(
        after.point_format.extra_dimension_names
    )
    np.testing.assert_array_equal(
        np.stack([after[name] for name in LAS_NORMAL_NAMES], 1), normals.astype(np.float32)
    )
    np.testing.assert_array_equal(after["Curvature"], curvatures.mean(1).astype(np.float32))
    np.testing.assert_array_equal(after["K2"], curvatures[:, 1].astype(np.float32))
    np.testing.assert_allclose(read_point_cloud(output).normals, normals, atol=FLOAT32_EPS)


def test_las_scales_follow_the_data(tmp_path, rng):
    """A 1e-5-sized cloud keeps its points apart; one 3e5 units across fits int32."""
    tiny = rng.uniform(0, 1e-5, (COUNT, 3))
    huge = rng.uniform(0, 3e5, (COUNT, 3)) + [4e5, 5e6, 0]
    for name, points in (("tiny", tiny), ("huge", huge)):
        path = tmp_path / f"{name}.las"
        write_point_cloud(path, points)
        back = read_point_cloud(path).points
        scale = scales_and_offsets(points)[0][0]
        steps = np.ptp(points, 0).max() / scale  # integer steps across: fit int32, yet fine
        assert 2**30 / 10 < steps <= 2**30
        np.testing.assert_allclose(back, points, rtol=0, atol=scale / 2 * (1 + 1e-9))
    assert len(np.unique(read_point_cloud(tmp_path / "tiny.las").points, axis=0)) == COUNT


def _double_ply(tmp_path, rng, text: bool, with_normals: bool = False):
    names = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    names += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")] if with_normals else []
    names += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("quality", "f4")]
    vertex = np.empty(COUNT, dtype=names)
    for name in ("x", "y", "z"):
        vertex[name] = rng.uniform(-1, 1, COUNT) + 6.5e5  # UTM-like: float32 would lose cm
    for name in ("red", "green", "blue"):
        vertex[name] = rng.integers(0, 256, COUNT)
    vertex["quality"] = rng.normal(size=COUNT)
    if with_normals:
        for name in ("nx", "ny", "nz"):
            vertex[name] = 1
    faces = np.empty(COUNT - 2, dtype=[("vertex_indices", "O")])
    faces["vertex_indices"] = [np.array([i, i + 1, i + 2], dtype="i4") for i in range(COUNT - 2)]
    data = PlyData(
        [
            PlyElement.describe(vertex, "vertex"),
            PlyElement.describe(
                faces,
                "face",
                len_types={"vertex_indices": "u1"},
                val_types={"vertex_indices": "i4"},
            ),
        ],  # fmt: skip
        text=text,
        comments=["made by the graphfit tests"],
    )
    path = tmp_path / "mesh.ply"
    data.write(str(path))
    return path


@pytest.mark.parametrize("text", [False, True], ids=["binary", "ascii"])
def test_ply_round_trip_keeps_doubles_colours_and_faces(text, tmp_path, rng, estimates):
    normals, curvatures = estimates
    source = _double_ply(tmp_path, rng, text)
    output = tmp_path / "mesh_normals.ply"
    write_point_cloud(output, read_point_cloud(source), normals, curvatures=curvatures)
    before, after = PlyData.read(str(source)), PlyData.read(str(output))
    assert after.text == text and after.comments == before.comments
    for name in before["vertex"].data.dtype.names:
        assert after["vertex"].data.dtype[name] == before["vertex"].data.dtype[name], name
        assert np.array_equal(after["vertex"][name], before["vertex"][name]), name
    for name, axis in zip(("nx", "ny", "nz"), range(3), strict=True):
        assert after["vertex"].data.dtype[name] == np.float64  # the coordinates' dtype
        np.testing.assert_array_equal(after["vertex"][name], normals[:, axis])
    np.testing.assert_array_equal(after["vertex"]["k1"], curvatures[:, 0])
    np.testing.assert_array_equal(
        np.stack(after["face"]["vertex_indices"]), np.stack(before["face"]["vertex_indices"])
    )


def test_ply_existing_normals_are_replaced(tmp_path, rng, estimates):
    source = _double_ply(tmp_path, rng, text=False, with_normals=True)
    cloud = read_point_cloud(source)
    np.testing.assert_array_equal(cloud.normals, np.ones((COUNT, 3)))
    output = tmp_path / "out.ply"
    write_point_cloud(output, cloud, estimates[0])
    vertex = PlyData.read(str(output))["vertex"].data
    assert list(vertex.dtype.names) == list(PlyData.read(str(source))["vertex"].data.dtype.names)
    assert vertex.dtype["nx"] == np.float32  # kept in its own dtype
    np.testing.assert_array_equal(vertex["nz"], estimates[0][:, 2].astype(np.float32))


CLOUDCOMPARE = (
    "//X Y Z R G B\n"
    "651234.123456789 5123456.987654321 12.3456789012 255 0 7\n"
    "651234.5 5123456.25 12.0000000001 0 255 8\n"
    "0.1 0.2 0.30000000000000004 3 2 1\n"
)


def test_cloudcompare_text_round_trip_is_bit_exact(tmp_path, estimates):
    source = tmp_path / "scan.txt"
    source.write_text(CLOUDCOMPARE)
    cloud = read_point_cloud(source)
    assert cloud.normals is None  # R G B are colours, never normals
    assert list(cloud.attributes) == ["R", "G", "B"]
    rows = CLOUDCOMPARE.splitlines()
    expected = [[float(token) for token in row.split()[:3]] for row in rows[1:]]
    np.testing.assert_array_equal(cloud.points, expected)
    normals = estimates[0][:3]
    output = tmp_path / "scan_normals.txt"
    write_point_cloud(output, cloud, normals)
    written = output.read_text().splitlines()
    assert written[0] == "//X Y Z R G B Nx Ny Nz"
    for row, line, normal in zip(rows[1:], written[1:], normals, strict=True):
        assert line.startswith(row + " ")
        assert [float(token) for token in line.split()[6:]] == normal.tolist()
    np.testing.assert_array_equal(read_point_cloud(output).normals, normals)


@pytest.mark.parametrize(
    ("name", "text", "names", "attributes"),
    [
        (
            "leica.pts",
            "2\n1 2 3 -1200 10 20 30\n4 5 6 -300 40 50 60\n",
            None,
            ["intensity", "r", "g", "b"],
        ),
        ("table.csv", "x,y,z,intensity\n1,2,3,9\n4,5,6,8\n", None, ["intensity"]),
        ("quoted.csv", '"x","y","z","intensity"\n1,2,3,9\n4,5,6,8\n', None, ["intensity"]),
        ("comment.xyz", "# scanned today\n1 2 3 0.5\n4 5 6 0.25\n", None, ["column4"]),
        ("named.xyz", "1 2 3 0.5\n4 5 6 0.25\n", ["x", "y", "z", "reflectance"], ["reflectance"]),
        ("semicolons.txt", "1;2;3\n4;5;6\n", None, []),
    ],
)
def test_text_headers_and_column_names(tmp_path, name, text, names, attributes, estimates):
    path = tmp_path / name
    path.write_text(text)
    cloud = read_point_cloud(path, columns=names)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    assert cloud.normals is None and list(cloud.attributes) == attributes
    output = tmp_path / f"out{path.suffix}"
    write_point_cloud(output, cloud, estimates[0][:2])
    lines = output.read_text().splitlines()
    assert lines[-2].startswith(text.splitlines()[-2])  # every row kept as written
    # Only the CSV header names its columns; the others are named by hand.
    reread = None if name.endswith(".csv") else ["x", "y", "z", *attributes, "nx", "ny", "nz"]
    again = read_point_cloud(output, columns=reread)
    np.testing.assert_array_equal(again.normals, estimates[0][:2])


def test_text_columns_name_normals(tmp_path, estimates):
    path = tmp_path / "oriented.xyz"
    path.write_text("1 2 3 0 0 1\n4 5 6 0 1 0\n")
    assert read_point_cloud(path).normals is None  # unnamed columns are never normals
    cloud = read_point_cloud(path, columns=["x", "y", "z", "nx", "ny", "nz"])
    np.testing.assert_array_equal(cloud.normals, [[0, 0, 1], [0, 1, 0]])
    output = tmp_path / "out.xyz"
    write_point_cloud(output, cloud, estimates[0][:2])
    lines = output.read_text().splitlines()
    assert [line.split()[:3] for line in lines] == [["1", "2", "3"], ["4", "5", "6"]]
    assert [float(v) for v in lines[1].split()[3:]] == estimates[0][1].tolist()  # replaced


def test_npy_columns_are_kept_and_never_guessed(tmp_path, rng, estimates):
    xyzrgb = np.concatenate([rng.uniform(-1, 1, (COUNT, 3)), rng.integers(0, 256, (COUNT, 3))], 1)
    path = tmp_path / "xyzrgb.npy"
    np.save(path, xyzrgb.astype(np.float32))
    cloud = read_point_cloud(path)
    assert cloud.normals is None and list(cloud.attributes) == ["column4", "column5", "column6"]
    output = tmp_path / "out.npy"
    write_point_cloud(output, cloud, estimates[0])
    written = np.load(output)
    assert written.shape == (COUNT, 9) and written.dtype == np.float32
    np.testing.assert_array_equal(written[:, :6], xyzrgb.astype(np.float32))
    np.testing.assert_array_equal(written[:, 6:], estimates[0].astype(np.float32))
    xyzi = tmp_path / "xyzi.npy"
    np.save(xyzi, xyzrgb[:, :4])
    assert read_point_cloud(xyzi).points.shape == (COUNT, 3)


def test_npy_structured_fields(tmp_path, rng, estimates):
    array = np.zeros(COUNT, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("label", "i4")])
    array["x"] = rng.normal(size=COUNT)
    array["label"] = np.arange(COUNT)
    path = tmp_path / "labelled.npy"
    np.save(path, array)
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.points[:, 0], array["x"])
    output = tmp_path / "out.npy"
    write_point_cloud(output, cloud, estimates[0])
    written = np.load(output)
    assert written.dtype.names == ("x", "y", "z", "label", "nx", "ny", "nz")
    np.testing.assert_array_equal(written["label"], array["label"])
    np.testing.assert_array_equal(read_point_cloud(output).normals, estimates[0])
    with pytest.raises(
        ValueError,
        match=r"columns name the columns of a plain array, but .*labelled\.npy is a structured array with the fields \['x', 'y', 'z', 'label'\]; got columns=\['a', 'b', 'c', 'd'\]",
    ):
        read_point_cloud(path, columns=["a", "b", "c", "d"])


@pytest.mark.parametrize("extension", [".off", ".obj", ".stl"])
def test_meshes_through_trimesh(extension, tmp_path, estimates):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=1)
    path = tmp_path / f"ball{extension}"
    mesh.export(str(path))
    cloud = read_point_cloud(path)
    assert cloud.points.shape == mesh.vertices.shape and cloud.faces.shape == mesh.faces.shape
    np.testing.assert_allclose(np.linalg.norm(cloud.points, axis=1), 1, atol=1e-6)
    output = tmp_path / "ball.ply"
    write_point_cloud(output, cloud, np.zeros_like(cloud.points))
    data = PlyData.read(str(output))
    assert len(data["face"]) == len(mesh.faces) and "nx" in data["vertex"].data.dtype.names


@pytest.mark.parametrize(("extension", "package"), [(".e57", "pye57"), (".pcd", "pypcd4")])
def test_optional_formats_name_their_extra(extension, package, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, package, None)  # as if not installed
    path = tmp_path / f"scan{extension}"
    path.write_bytes(b"not read")
    extra = extension[1:]
    with pytest.raises(
        ImportError, match=rf'reading \{extension} files needs the optional package {package}: '
        rf'pip install "graphfit\[{extra}\]"'
    ):  # fmt: skip
        read_point_cloud(path)


def test_writing_over_the_input_needs_overwrite(tmp_path, estimates):
    path = tmp_path / "scan.txt"
    path.write_text(CLOUDCOMPARE)
    cloud = read_point_cloud(path)
    with pytest.raises(ValueError, match=r"output .*scan\.txt is the input .*scan\.txt: choose"):
        write_point_cloud(path, cloud, estimates[0][:3])
    assert path.read_text() == CLOUDCOMPARE
    write_point_cloud(path, cloud, estimates[0][:3], overwrite=True)
    assert read_point_cloud(path).normals.shape == (3, 3)


@pytest.mark.parametrize(
    "fault", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()]
)
def test_a_failing_write_leaves_the_old_file_and_no_partial_one(fault, tmp_path, monkeypatch):
    path = tmp_path / "out.npy"
    np.save(path, np.zeros((2, 3)))
    old = path.read_bytes()

    def half_written(file, array, **_):
        file.write(b"\x93NUMPY half a file")
        raise fault

    monkeypatch.setattr(graphfit.io.npy.np, "save", half_written)
    with pytest.raises(type(fault)):
        write_point_cloud(path, np.ones((4, 3)), np.ones((4, 3)))
    assert path.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["out.npy"]


def test_atomic_path_gives_a_readable_file(tmp_path):
    target = tmp_path / "new.txt"
    with atomic_path(target) as temporary:
        assert temporary.parent == tmp_path and temporary.suffix == ".txt"
        temporary.write_text("complete")
    assert target.read_text() == "complete" and target.stat().st_mode & 0o044  # readable


def _truncated(path, extension, rng, fraction=None):
    """A LAS/LAZ file cut short: at a fixed length inside its header, or at ``fraction`` of it."""
    _las_with_every_dimension(rng).write(str(path))
    data = path.read_bytes()
    length = (
        (400 if extension == ".las" else 700) if fraction is None else int(fraction * len(data))
    )
    path.write_bytes(data[:length])


@pytest.mark.parametrize(
    ("name", "make", "message"),
    [
        (
            "empty.xyz",
            lambda p: p.write_text(""),
            r"no points in .*empty\.xyz: expected at least one line",
        ),
        ("header.csv", lambda p: p.write_text("x,y,z\n"), r"no points in .*header\.csv"),
        (
            "empty.ply",
            lambda p: PlyData(
                [
                    PlyElement.describe(
                        np.zeros(0, [("x", "f4"), ("y", "f4"), ("z", "f4")]), "vertex"
                    )
                ]
            ).write(str(p)),
            r"no vertices in .*empty\.ply",
        ),
        (
            "empty.npy",
            lambda p: np.save(p, np.zeros((0, 3))),
            r"no points in .*empty\.npy: expected at least one row",
        ),
        (
            "empty.las",
            lambda p: laspy.LasData(laspy.LasHeader(point_format=6, version="1.4")).write(str(p)),
            r"no points in .*empty\.las",
        ),
        (
            "garbage.las",
            lambda p: p.write_bytes(b"LASF" + bytes(50)),
            r"not a valid LAS/LAZ file: .*garbage\.las \(",
        ),
        (
            "garbage.ply",
            lambda p: p.write_bytes(b"ply\nnonsense\n"),
            r"not a valid PLY file: .*garbage\.ply \(",
        ),
        (
            "garbage.off",
            lambda p: p.write_text("OFF\nnot numbers\n"),
            r"not a valid mesh file: .*garbage\.off \(",
        ),
        (
            "binary.xyz",
            lambda p: p.write_bytes(b"\xff\xfe\x00 1 2"),
            r"not a text point cloud: .*binary\.xyz",
        ),
        (
            "two_columns.xyz",
            lambda p: p.write_text("1 2\n3 4\n"),
            r"expected at least 3 columns \(x y z\) in .*, got 2",
        ),
        (
            "ragged.txt",
            lambda p: p.write_text("1 2 3\n4 5\n"),
            r"could not parse .*ragged\.txt as a text point cloud",
        ),
        (
            "wrong.npy",
            lambda p: np.save(p, np.zeros((5, 2))),
            r"expected an \(N, C >= 3\) numeric or \(N,\) structured array in .*, got float64 \(5, 2\)",
        ),
        (
            "pickle.npy",
            lambda p: np.save(p, np.array([{}], dtype=object)),
            r"not a valid \.npy file: .*pickle\.npy",
        ),
        (
            "nameless.npy",
            lambda p: np.save(p, np.zeros(3, [("a", "f4"), ("b", "f4"), ("c", "f4")])),
            r"expected columns named x, y, z in .*, got \['a', 'b', 'c'\]",
        ),
        (
            "colors.ply",
            lambda p: PlyData([PlyElement.describe(np.zeros(3, [("red", "u1")]), "vertex")]).write(
                str(p)
            ),
            r"expected vertex properties x, y, z in .*, got \['red'\]",
        ),
        (
            "faces.ply",
            lambda p: PlyData([PlyElement.describe(np.zeros(1, [("v", "f4")]), "face")]).write(
                str(p)
            ),
            r"expected a 'vertex' element in .*faces\.ply, got elements \['face'\]",
        ),
        (
            "badnames.csv",
            lambda p: p.write_text("a,b,c\n1,2,3\n"),
            r"expected columns named x, y, z in .*, got \['a', 'b', 'c'\]",
        ),
    ],
)
def test_bad_files_name_the_file(tmp_path, name, make, message):
    path = tmp_path / name
    make(path)
    with pytest.raises(ValueError, match=message):
        read_point_cloud(path)


@pytest.mark.parametrize("extension", [".las", ".laz"])
@pytest.mark.parametrize("fraction", [None, 0.5, 0.8, 0.95, 0.99])
def test_truncated_las_is_not_a_valid_file(extension, fraction, tmp_path, rng):
    """Cut in the header or in the points (where the LAZ backend raises its own error)."""
    path = tmp_path / f"cut{extension}"
    _truncated(path, extension, rng, fraction)
    with pytest.raises(ValueError, match=rf"not a valid LAS/LAZ file: .*cut\{extension} \("):
        read_point_cloud(path)


def test_argument_errors(tmp_path, monkeypatch):
    cloud_path = tmp_path / "a.xyz"
    cloud_path.write_text("1 2 3\n")
    with pytest.raises(
        ValueError,
        match=r"cannot read point cloud format '\.e58' of .*x\.e58; expected one of \.las",
    ):
        read_point_cloud(tmp_path / "x.e58")
    with pytest.raises(
        ValueError,
        match=r"cannot write point cloud format '\.e57' of .*x\.e57; expected one of \.las",
    ):
        write_point_cloud(tmp_path / "x.e57", np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"cannot write point cloud format '\(no extension\)'"):
        check_output_path(tmp_path / "noext")
    with pytest.raises(FileNotFoundError, match="no such point cloud file: .*absent.ply"):
        read_point_cloud(tmp_path / "absent.ply")
    with pytest.raises(
        ValueError, match=r"expected one column name per column of .*a\.xyz \(3\), got 2: x,y"
    ):
        read_point_cloud(cloud_path, columns=["x", "y"])
    np.save(tmp_path / "a.npy", np.zeros((2, 3)))
    with pytest.raises(
        ValueError, match=r"expected one column name per column of .*a\.npy \(3\), got 1: x"
    ):
        read_point_cloud(tmp_path / "a.npy", columns=["x"])
    with pytest.raises(
        ValueError,
        match=r"columns name the columns of text and \.npy files only, got columns=\['x'\] for .*b\.ply",
    ):
        (tmp_path / "b.ply").write_bytes(b"")
        read_point_cloud(tmp_path / "b.ply", columns=["x"])
    with pytest.raises(
        FileNotFoundError, match=r"output folder does not exist: .*missing \(for .*out\.ply\)"
    ):
        check_output_path(tmp_path / "missing" / "out.ply")
    with pytest.raises(ValueError, match=r"expected an output file, got the folder .*\.ply"):
        (tmp_path / "folder.ply").mkdir()
        check_output_path(tmp_path / "folder.ply")
    monkeypatch.setattr("graphfit.io.os.access", lambda *_: False)  # a read-only folder
    with pytest.raises(
        PermissionError, match=r"output folder is not writable: .* \(for .*out\.ply\)"
    ):
        check_output_path(tmp_path / "out.ply")


def test_write_shape_errors(tmp_path):
    with pytest.raises(
        ValueError, match=r"write_point_cloud: expected points of shape \(N, 3\), got \(4, 2\)"
    ):
        write_point_cloud(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(
        ValueError, match=r"write_point_cloud: expected normals of shape \(4, 3\), got \(3, 3\)"
    ):
        write_point_cloud(tmp_path / "a.ply", np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(
        ValueError, match=r"write_point_cloud: expected curvatures of shape \(4, 2\), got \(4,\)"
    ):
        write_point_cloud(tmp_path / "a.ply", np.zeros((4, 3)), curvatures=np.zeros(4))
    with pytest.raises(
        ValueError, match=r"PointCloud: expected points of shape \(N, 3\), got \(2,\)"
    ):
        PointCloud(np.zeros(2))
    with pytest.raises(
        ValueError, match=r"PointCloud: expected normals of shape \(2, 3\), got \(3, 3\)"
    ):
        PointCloud(np.zeros((2, 3)), np.zeros((3, 3)))


def test_every_readable_extension_is_listed():
    assert set(WRITABLE_EXTENSIONS) < set(SUPPORTED_EXTENSIONS)
    assert {".off", ".obj", ".stl", ".e57", ".pcd", ".csv"} <= set(SUPPORTED_EXTENSIONS)


def test_e57_through_pye57(tmp_path, rng):
    pye57 = pytest.importorskip("pye57")
    points = rng.normal(size=(COUNT, 3))
    path = tmp_path / "scan.e57"
    writer = pye57.E57(str(path), mode="w")
    fields = {f"cartesian{axis}": points[:, i] for i, axis in enumerate("XYZ")}
    writer.write_scan_raw({**fields, "intensity": rng.uniform(0, 1, COUNT)})
    writer.close()
    cloud = read_point_cloud(path)
    np.testing.assert_allclose(cloud.points, points, rtol=0, atol=1e-6)  # pye57 stores floats
    assert list(cloud.attributes) == ["intensity"]


def test_pcd_through_pypcd4(tmp_path, rng, estimates):
    pypcd4 = pytest.importorskip("pypcd4")
    table = np.concatenate(
        [rng.normal(size=(COUNT, 3)), estimates[0], rng.uniform(size=(COUNT, 1))], 1
    )
    names = ("x", "y", "z", "normal_x", "normal_y", "normal_z", "curvature")
    path = tmp_path / "scan.pcd"
    pypcd4.PointCloud.from_points(table.astype(np.float32), names, (np.float32,) * 7).save(
        str(path)
    )
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.points, table[:, :3].astype(np.float32))
    np.testing.assert_array_equal(cloud.normals, table[:, 3:6].astype(np.float32))
    output = tmp_path / "scan.ply"
    write_point_cloud(output, cloud, estimates[0])
    assert "curvature" in PlyData.read(str(output))["vertex"].data.dtype.names


def test_e57_whose_scans_hold_no_points(tmp_path, monkeypatch):
    """Other tools write scans without points (pye57 cannot): read as pye57 returns them."""
    pye57 = pytest.importorskip("pye57")
    path = tmp_path / "hollow.e57"
    writer = pye57.E57(str(path), mode="w")
    writer.write_scan_raw({f"cartesian{axis}": np.zeros(1) for axis in "XYZ"})
    writer.close()
    empty = {f"cartesian{axis}": np.zeros(0) for axis in "XYZ"}
    monkeypatch.setattr(pye57.E57, "read_scan", lambda *args, **kwargs: dict(empty))
    with pytest.raises(ValueError, match=r"no points in .*hollow\.e57: expected at least one$"):
        read_point_cloud(path)


def _pcd(path, names, rows):
    pypcd4 = pytest.importorskip("pypcd4")
    table = np.zeros((rows, len(names)), np.float32)
    pypcd4.PointCloud.from_points(table, names, (np.float32,) * len(names)).save(str(path))


def _e57_without_scans(path):
    pytest.importorskip("pye57").E57(str(path), mode="w").close()


@pytest.mark.parametrize(
    ("name", "make", "message"),
    [
        (
            "empty.off",
            lambda p: p.write_text("OFF\n0 0 0\n"),
            r"no vertices in .*empty\.off: expected at least one$",
        ),
        ("none.e57", _e57_without_scans, r"not a valid E57 file: .*none\.e57 \(no scans\)$"),
        (
            "garbage.e57",
            lambda p: p.write_bytes(b"garbage" * 100),
            r"not a valid E57 file: .*garbage\.e57 \(read\(\) failed \(ErrorReadFailed\)\)$",
        ),
        (
            "garbage.pcd",
            lambda p: p.write_bytes(b"garbage\n" * 10),
            r"not a valid PCD file: .*garbage\.pcd \([^\n]+\)$",
        ),
        (
            "abc.pcd",
            lambda p: _pcd(p, ("a", "b", "c"), 3),
            r"expected fields x, y, z in .*abc\.pcd, got \['a', 'b', 'c'\]",
        ),
        (
            "empty.pcd",
            lambda p: _pcd(p, ("x", "y", "z"), 0),
            r"no points in .*empty\.pcd: expected at least one",
        ),
    ],
)
def test_bad_mesh_e57_and_pcd_files(tmp_path, name, make, message):
    """Errors of the third-party readers come as one line naming the file."""
    path = tmp_path / name
    make(path)
    with pytest.raises(ValueError, match=message):
        read_point_cloud(path)


def test_las_from_another_format_keeps_the_attributes(tmp_path, estimates):
    source = tmp_path / "scan.txt"
    source.write_text("//X Y Z intensity classification R\n1 2 3 0.5 2 255\n4 5 6 0.25 6 0\n")
    output = tmp_path / "scan.las"
    write_point_cloud(output, read_point_cloud(source), estimates[0][:2])
    las = laspy.read(str(output))
    np.testing.assert_array_equal(las.classification, [2, 6])  # fits the standard dimension
    np.testing.assert_array_equal(las["intensity_original"], [0.5, 0.25])  # uint16 cannot
    np.testing.assert_array_equal(las["R"], [255, 0])
    np.testing.assert_array_equal(las.xyz, [[1, 2, 3], [4, 5, 6]])


def test_atomic_path_keeps_the_permissions_it_replaces(tmp_path):
    target = tmp_path / "old.txt"
    target.write_text("old")
    target.chmod(0o640)
    with atomic_path(target) as temporary:
        temporary.write_text("new")
    assert target.read_text() == "new" and target.stat().st_mode & 0o777 == 0o640


def test_semicolon_text_with_decimal_points(tmp_path):
    path = tmp_path / "export.csv"
    path.write_text("x;y;z;intensity\n1.5;2.5;3.5;7\n")
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.points, [[1.5, 2.5, 3.5]])
    assert list(cloud.attributes) == ["intensity"]


def test_a_link_to_the_input_is_the_input(tmp_path):
    source = tmp_path / "scan.txt"
    source.write_text(CLOUDCOMPARE)
    link = tmp_path / "link.txt"
    link.symlink_to(source)
    with pytest.raises(ValueError, match=r"output .*link\.txt is the input .*scan\.txt"):
        check_output_path(link, [source])
    assert check_output_path(link, [source], overwrite=True) == link


def test_optional_readers_are_not_imported_with_graphfit():
    code = "import sys, graphfit.io; print(sorted({'laspy', 'plyfile', 'pye57', 'pypcd4'} & set(sys.modules)))"
    completed = subprocess.run(
        [sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True
    )
    assert completed.stdout.strip() == "[]"


def test_writing_twice_leaves_the_cloud_as_read(tmp_path, rng, estimates):
    source = tmp_path / "scan.las"
    _las_with_every_dimension(rng).write(str(source))
    cloud = read_point_cloud(source)
    write_point_cloud(tmp_path / "with.las", cloud, estimates[0], curvatures=estimates[1])
    write_point_cloud(tmp_path / "without.las", cloud, estimates[0])
    assert "Curvature" not in laspy.read(str(tmp_path / "without.las")).point_format.dimension_names
    assert "NormalX" not in cloud.source.point_format.dimension_names


def test_windows_line_ends_are_kept(tmp_path, estimates):
    source = tmp_path / "scan.xyz"
    source.write_bytes(b"//X Y Z\r\n1 2 3\r\n4 5 6\r\n")
    output = tmp_path / "out.xyz"
    write_point_cloud(output, read_point_cloud(source), estimates[0][:2])
    lines = output.read_bytes().split(b"\r\n")
    assert lines[0] == b"//X Y Z Nx Ny Nz" and lines[1].startswith(b"1 2 3 ") and lines[-1] == b""
