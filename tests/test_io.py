"""graphfit.io: round trips through every format, and errors."""

import numpy as np
import pytest

from graphfit.io import SUPPORTED_EXTENSIONS, read_point_cloud, write_point_cloud

# Storage precision of each format for coordinates of magnitude ~10 (PLY: float32; LAS: 1e-4
# integer steps).
TOLERANCE = {
    ".ply": 2e-6,
    ".xyz": 1e-7,
    ".txt": 1e-7,
    ".pts": 1e-7,
    ".npy": 0.0,
    ".las": 6e-5,
    ".laz": 6e-5,
}


@pytest.mark.parametrize("extension", SUPPORTED_EXTENSIONS)
@pytest.mark.parametrize("with_normals", [True, False])
def test_round_trip(extension, with_normals, tmp_path, rng):
    points = rng.uniform(-10, 10, (200, 3))
    normals = rng.normal(size=(200, 3)) if with_normals else None
    path = tmp_path / f"cloud{extension}"
    write_point_cloud(path, points, normals)
    cloud = read_point_cloud(path)
    np.testing.assert_allclose(cloud.points, points, rtol=0, atol=TOLERANCE[extension])
    if with_normals:
        np.testing.assert_allclose(cloud.normals, normals, rtol=0, atol=1e-6)
    else:
        assert cloud.normals is None


def test_text_with_extra_columns(tmp_path):
    path = tmp_path / "scan.xyz"
    path.write_text("# x y z r g b\n1 2 3 255 0 0\n4 5 6 0 255 0\n")
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(cloud.normals, [[255, 0, 0], [0, 255, 0]])


def test_unsupported_extension(tmp_path):
    with pytest.raises(ValueError, match=r"unsupported point cloud format '\.obj' of .*cloud\.obj"):
        read_point_cloud(tmp_path / "cloud.obj")
    with pytest.raises(ValueError, match=r"unsupported point cloud format '\.e57'"):
        write_point_cloud(tmp_path / "cloud.e57", np.zeros((1, 3)))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such point cloud file: .*absent.ply"):
        read_point_cloud(tmp_path / "absent.ply")


def test_bad_contents(tmp_path):
    text = tmp_path / "two_columns.xyz"
    text.write_text("1 2\n3 4\n")
    with pytest.raises(ValueError, match=r"expected at least 3 columns \(x y z\) in .*, got 2"):
        read_point_cloud(text)
    garbage = tmp_path / "garbage.txt"
    garbage.write_text("1 2 three\n")
    with pytest.raises(ValueError, match="could not parse .*garbage.txt as text XYZ"):
        read_point_cloud(garbage)
    array = tmp_path / "wrong.npy"
    np.save(array, np.zeros((5, 4)))
    with pytest.raises(
        ValueError,
        match=r"expected an \(N, 3\) or \(N, 6\) array in .*, got "
        r"shape \(5, 4\)",
    ):
        read_point_cloud(array)


def test_ply_without_coordinates(tmp_path):
    from plyfile import PlyData, PlyElement

    path = tmp_path / "colors.ply"
    vertex = np.zeros(3, dtype=[("red", "u1")])
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))
    with pytest.raises(
        ValueError, match=r"expected vertex properties x, y, z in .*, got \['red'\]"
    ):
        read_point_cloud(path)
    faces_only = tmp_path / "faces.ply"
    face = np.zeros(1, dtype=[("value", "f4")])
    PlyData([PlyElement.describe(face, "face")]).write(str(faces_only))
    with pytest.raises(ValueError, match="expected a 'vertex' element in"):
        read_point_cloud(faces_only)


def test_write_errors(tmp_path):
    with pytest.raises(ValueError, match=r"expected points of shape \(N, 3\), got \(4, 2\)"):
        write_point_cloud(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"expected normals of shape \(4, 3\), got \(3, 3\)"):
        write_point_cloud(tmp_path / "a.ply", np.zeros((4, 3)), np.zeros((3, 3)))
