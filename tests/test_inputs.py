"""estimate_normals' inputs: repeated indices and masks, point containers of other libraries,
loose argument types, small clouds, scale, a quiet default, and a float64 model."""

import copy
import io
import sys
import types

import numpy as np
import pytest
import torch

from graphfit.inference import estimate_normals, patch_sampling
from graphfit.inputs import as_points, normalise_cloud
from graphfit.metrics import angle_errors_deg, rmse_deg
from graphfit.nn import PatchSampling
from graphfit.synthetic import sphere_cloud


def estimate(points, model, **kwargs):
    return estimate_normals(points, model=model, progress=False, **kwargs)


# --- repeated indices --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"points_per_pass": 2},
        {"points_per_pass": 4, "return_curvatures": True},
        {"points_per_pass": 3, "orient": "mst"},
        {"points_per_pass": 2, "orient": "direction", "return_curvatures": True},
    ],
)
def test_repeated_indices_give_repeated_rows(tiny_model, cloud, options, rng):
    """Every copy of a repeated index gets the row of the call without repeats (before the fix,
    points_per_pass >= 2 left the earlier copies as uninitialised memory)."""
    distinct = rng.permutation(600)[:300]
    picks = []  # rows of `distinct`: each first met in order, with earlier ones repeated between
    for row in range(300):
        picks += [row, *rng.integers(0, row + 1, rng.integers(0, 3))]
    repeated = estimate(cloud, tiny_model, indices=distinct[picks], **options)
    once = estimate(cloud, tiny_model, indices=distinct, **options)
    if options.get("return_curvatures"):
        np.testing.assert_array_equal(repeated[1], once[1][picks])
        repeated, once = repeated[0], once[0]
    np.testing.assert_array_equal(repeated, once[picks])


def test_repeated_indices_take_their_own_viewpoints(tiny_model, cloud):
    """One viewpoint per requested row: the same point asked twice, seen from both sides."""
    indices = np.array([7, 7, 8])
    normals = estimate(cloud, tiny_model, indices=indices)
    sensors = cloud[indices] + 2.0 * normals * np.array([[1.0], [-1.0], [1.0]])
    oriented = estimate(cloud, tiny_model, indices=indices, orient="viewpoint", viewpoint=sensors)
    np.testing.assert_allclose(oriented, normals * np.array([[1.0], [-1.0], [1.0]]), atol=1e-6)


def test_a_boolean_mask_selects_its_points(tiny_model, cloud, rng):
    mask = rng.random(600) < 0.3
    np.testing.assert_array_equal(
        estimate(cloud, tiny_model, indices=mask),
        estimate(cloud, tiny_model, indices=np.flatnonzero(mask)),
    )
    torch.testing.assert_close(
        estimate(torch.from_numpy(cloud), tiny_model, indices=torch.from_numpy(mask)),
        torch.from_numpy(estimate(cloud, tiny_model, indices=mask)),
    )
    assert estimate(cloud, tiny_model, indices=np.zeros(600, bool)).shape == (0, 3)


# --- point containers and array-likes ----------------------------------------------------------


def test_array_likes_come_back_as_float64_numpy(tiny_model, cloud):
    """Lists, float16 and integer arrays: read as float64, answered as float64 numpy arrays."""
    expected = estimate(cloud, tiny_model)
    as_list = estimate(cloud.tolist(), tiny_model)
    assert type(as_list) is np.ndarray and as_list.dtype == np.float64
    np.testing.assert_array_equal(as_list, expected)
    half = cloud.astype(np.float16)
    from_half = estimate(half, tiny_model)
    assert from_half.dtype == np.float64
    np.testing.assert_array_equal(from_half, estimate(half.astype(np.float64), tiny_model))
    grid = np.round(cloud * 1000).astype(np.int32)  # integer coordinates (millimetres)
    np.testing.assert_array_equal(estimate(grid, tiny_model), estimate(grid * 1.0, tiny_model))
    half_tensor = estimate(torch.from_numpy(half), tiny_model)
    assert isinstance(half_tensor, torch.Tensor) and half_tensor.dtype == torch.float64


def test_an_open3d_point_cloud(tiny_model, cloud):
    """Open3D's PointCloud is read through np.asarray(pcd.points)."""
    o3d = pytest.importorskip("open3d", reason="Open3D is not installed (pip install open3d)")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    np.testing.assert_array_equal(estimate(pcd, tiny_model), estimate(cloud, tiny_model))


def test_any_object_with_points_reads_like_open3d(tiny_model, cloud):
    """The duck-typed route Open3D takes, with a stand-in that holds a list (as Vector3dVector
    holds its own buffer)."""
    stand_in = types.SimpleNamespace(points=cloud.tolist())
    np.testing.assert_array_equal(estimate(stand_in, tiny_model), estimate(cloud, tiny_model))


def test_trimesh_point_clouds_and_meshes(tiny_model, cloud):
    trimesh = pytest.importorskip("trimesh", reason="trimesh is not installed")
    np.testing.assert_array_equal(
        estimate(trimesh.PointCloud(cloud), tiny_model), estimate(cloud, tiny_model)
    )
    mesh = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices
    normals = estimate(mesh, tiny_model)
    np.testing.assert_array_equal(normals, estimate(np.asarray(mesh.vertices), tiny_model))


def test_laspy_data_uses_its_scaled_coordinates(tiny_model, cloud):
    """LasData.xyz (the scaled, offset coordinates), not its raw integer records (.points)."""
    laspy = pytest.importorskip("laspy", reason="laspy is not installed")
    las = laspy.create(point_format=3, file_version="1.2")
    las.header.scales = [1e-4] * 3
    las.header.offsets = [500_000.0, 4_000_000.0, 100.0]
    las.xyz = cloud * 10 + las.header.offsets
    np.testing.assert_array_equal(estimate(las, tiny_model), estimate(las.xyz, tiny_model))


def test_a_dataframe_with_xyz_columns(tiny_model, cloud):
    pandas = pytest.importorskip("pandas", reason="pandas is not installed")
    frame = pandas.DataFrame({"intensity": 1.0, "x": cloud[:, 0], "y": cloud[:, 1]})
    frame["z"] = cloud[:, 2]
    np.testing.assert_array_equal(estimate(frame, tiny_model), estimate(cloud, tiny_model))
    upper = frame.rename(columns={"x": "X", "y": "Y", "z": "Z"})
    np.testing.assert_array_equal(estimate(upper, tiny_model), estimate(cloud, tiny_model))
    with pytest.raises(
        ValueError,
        match=r"graphfit.estimate_normals: expected a DataFrame with columns x, y, z \(or X, Y, "
        r"Z\), got columns \['intensity', 'x', 'y'\]",
    ):
        estimate(frame.drop(columns="z"), tiny_model)


def test_a_double_model_runs_as_float32(tiny_model, cloud):
    double = copy.deepcopy(tiny_model).double()
    # The same up to rounding: BatchNorm is folded in float64 before the copy turns float32. In
    # float32 (measured: 1.4e-7 apart); bfloat16 products (precision "auto" on some CPUs) round
    # the two copies' weights apart where a weight lies near a rounding boundary (0.014 deg).
    np.testing.assert_allclose(
        estimate(cloud, double, precision="float32"),
        estimate(cloud, tiny_model, precision="float32"),
        atol=1e-6,
    )
    assert next(double.parameters()).dtype == torch.float64  # the caller's model is untouched


# --- loose argument types ----------------------------------------------------------------------

OWNER = "graphfit.estimate_normals: "


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"batch_size": 2.5}, "expected batch_size as an int, got 2.5"),
        ({"batch_size": "8"}, "expected batch_size as an int, got '8'"),
        ({"num_threads": 2.5}, "expected num_threads as an int, got 2.5"),
        ({"num_threads": True}, "expected num_threads as an int, got True"),
        ({"points_per_pass": True}, "expected points_per_pass as an int, got True"),
        ({"support_passes": 2.0}, "expected support_passes as an int, got 2.0"),
        ({"support_passes": True}, "expected support_passes as an int, got True"),
        ({"frame_flips": 4.0}, "expected frame_flips as an int, got 4.0"),
        ({"frame_flips": "4"}, "expected frame_flips as an int, got '4'"),
        ({"frame_flips": True}, "expected frame_flips as an int, got True"),
        (
            {"return_curvatures": "yes"},
            r"expected return_curvatures as a bool \(True or False\), got 'yes'",
        ),
        ({"progress": "no"}, r"expected progress as a bool \(True or False\), got 'no'"),
        ({"indices": [3, 2**70]}, "expected indices that fit in int64, got 1180591620717411303424"),
        (
            {"indices": np.array([3, 2**64 - 1], dtype=np.uint64)},
            "expected indices that fit in int64, got 18446744073709551615",
        ),
        (
            {"indices": [1, None]},
            "expected indices as integers or a boolean mask, got None",
        ),
        ({"model": "small"}, "expected model as a graphfit.nn.GraphFit, got str"),
    ],
)
def test_loose_types_are_refused(tiny_model, cloud, kwargs, message):
    arguments = {"model": tiny_model, "progress": False, **kwargs}
    with pytest.raises(TypeError, match=OWNER + message):
        estimate_normals(cloud, **arguments)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (
            {"indices": np.zeros(599, dtype=bool)},
            r"expected a boolean mask of shape \(600,\) \(one per point\), got shape \(599,\)",
        ),
        ({"indices": np.array([600], dtype=np.uint64)}, r"expected indices in \[0, 600\), got 600"),
        (
            {"orient": "viewpoint", "viewpoint": [0.0, float("nan"), 1.0]},
            r"expected a finite viewpoint, got \[0.0, nan, 1.0\] at row 0",
        ),
        (
            {"orient": "viewpoint", "viewpoint": np.zeros((599, 3))},
            r"expected viewpoint of shape \(3,\) or \(600, 3\) \(one per point\), got shape \(599, 3\)",
        ),
        (
            {"orient": "viewpoint"},
            r"orient='viewpoint' needs viewpoint=\(x, y, z\) or one per point \(600, 3\), got None",
        ),
        (
            {"viewpoint": [0, 0, 1]},
            "viewpoint is only used with orient='viewpoint', got orient=None",
        ),
        (
            {"direction": [0, 0, 1]},
            "direction is only used with orient='direction' or 'mst', got orient=None",
        ),
        ({"support_passes": 0}, "expected support_passes >= 1, got 0"),
        ({"frame_flips": 0}, r"expected frame_flips in \(1, 2, 4\), got 0"),
        ({"frame_flips": 3}, r"expected frame_flips in \(1, 2, 4\), got 3"),
        (
            {"support_passes": "every"},
            "expected support_passes as 'all' or an int >= 1, got 'every'",
        ),
        (
            {"orient": "direction", "direction": [0, 0, 0]},
            r"expected a finite non-zero direction, got \[0.0, 0.0, 0.0\]",
        ),
    ],
)
def test_bad_values_are_refused(tiny_model, cloud, kwargs, message):
    with pytest.raises(ValueError, match=OWNER + message):
        estimate(cloud, tiny_model, **kwargs)


def test_patch_sampling_checks_its_arguments(tiny_model, cloud):
    with pytest.raises(
        TypeError, match="graphfit.patch_sampling: expected return_curvatures as a bool"
    ):
        patch_sampling(cloud, model=tiny_model, return_curvatures=1)
    with pytest.raises(TypeError, match="graphfit.patch_sampling: expected model as a graph"):
        patch_sampling(cloud, model=object())


# --- orientation -------------------------------------------------------------------------------


def test_orient_direction_and_mst_upward_on_a_terrain(tiny_model, rng):
    """A height field: "direction" (default up) and "mst" give normals with z >= 0 everywhere
    the untrained model's normals are not horizontal, and "mst" follows a direction given."""
    x, y = rng.uniform(-1, 1, (2, 1500))
    terrain = np.stack([x, y, 0.2 * np.sin(2 * x) * np.cos(2 * y)], 1)
    up = estimate(terrain, tiny_model, orient="direction")
    assert (up[:, 2] >= 0).all()
    east = estimate(terrain, tiny_model, orient="direction", direction=(1, 0, 0))
    assert (east[:, 0] >= 0).all()
    mst = estimate(terrain, tiny_model, orient="mst")
    assert (mst[:, 2] > 0).mean() > 0.95
    down = estimate(terrain, tiny_model, orient="mst", direction=(0, 0, -1))
    np.testing.assert_array_equal(down, -mst)


def test_pretrained_mst_on_a_terrain_and_a_plane_is_upward(rng):
    """The shipped model's normals on a height field and a plane, oriented by "mst": all up
    (measured 100% of 4,000 points on both; before the open-surface rule, 0%)."""
    x, y = rng.uniform(-1, 1, (2, 3000))
    terrain = np.stack([x, y, 0.25 * np.sin(3 * x) * np.cos(2 * y) + 0.1 * x + 0.3 * y**2], 1)
    for cloud in (terrain, terrain * [1, 1, 0]):
        normals = estimate_normals(cloud, orient="mst", progress=False)
        assert (normals[:, 2] > 0).mean() > 0.99


# --- small clouds and small supports -----------------------------------------------------------

# The shipped model on 60 points of a sphere, patches of 30: measured 13.9 degrees RMSE (25.0 on
# patches of all 60 points).
SMALL_SPHERE_RMSE_DEG = 25.0
# 2,000 points with patches of 32 from 32 neighbours, far below the 128 from 160 the model
# trained on: measured 4.69 with the weights of campaign step 73,710 (0.93 on 64 from 64); those
# of step 31,590 had 7.0 (1.2 on 64 from 64) and of step 13,338 3.7 (1.4).
SMALL_SUPPORT_RMSE_DEG = 6.0


def test_small_clouds_get_patches_of_half_their_points(generator):
    points, truth = sphere_cloud(60, generator)
    assert patch_sampling(points) == PatchSampling(30, 30)
    normals = estimate_normals(points, progress=False)
    assert rmse_deg(normals, truth) < SMALL_SPHERE_RMSE_DEG
    assert patch_sampling(points[:25]) == PatchSampling(20, 20)  # no fewer than the model's 20
    with pytest.raises(
        ValueError,
        match=OWNER
        + r"expected at least 20 points \(the fewest points the model runs on\), got 19",
    ):
        estimate_normals(points[:19], progress=False)


def test_supports_below_the_models_patch(generator):
    points, truth = sphere_cloud(2000, generator)
    assert patch_sampling(points, patch_neighbors=32) == PatchSampling(32, 32)
    normals = estimate_normals(points, progress=False, patch_neighbors=32)
    assert rmse_deg(normals, truth) < SMALL_SUPPORT_RMSE_DEG
    with pytest.raises(
        ValueError,
        match=OWNER + r"expected patch_neighbors >= 20 \(the fewest points the model runs on: "
        r"its k1 and its jet's coefficients\), got 19",
    ):
        estimate_normals(points, progress=False, patch_neighbors=19)


# --- scale -------------------------------------------------------------------------------------

# Normals at any scale against those at unit scale, degrees (the cloud is normalised by powers of
# two, so only the rounding of a scale that is not one differs).
SCALE_INVARIANCE_DEG = 0.05


@pytest.mark.parametrize("scale", [1e-30, 1e-200, 1e150, 1e300])
def test_any_finite_scale(tiny_model, cloud, scale):
    """Before, normals degraded below 1e-22 units and 1e150 failed as "not finite"."""
    normals, curvatures = estimate(cloud, tiny_model, return_curvatures=True)
    scaled, scaled_curvatures = estimate(cloud * scale, tiny_model, return_curvatures=True)
    assert angle_errors_deg(scaled, normals).max() < SCALE_INVARIANCE_DEG
    np.testing.assert_allclose(scaled_curvatures * scale, curvatures, rtol=1e-3, atol=1e-3)


def test_normalisation_is_exact_and_in_range(cloud):
    """Powers of two: a cloud scaled by 2**k normalises to the same bits."""
    normalised, transform = normalise_cloud(cloud * 3.0 + 1e6)
    again, other = normalise_cloud(np.ldexp(cloud * 3.0 + 1e6, 40))
    np.testing.assert_array_equal(again, normalised)
    assert other.exponent == transform.exponent + 40
    assert 0.5 <= np.abs(normalised).max() < 1
    np.testing.assert_allclose(normalised.mean(0), 0, atol=1e-9)
    np.testing.assert_array_equal(transform.apply(cloud * 3.0 + 1e6), normalised)


def test_as_points_names_its_owner():
    with pytest.raises(ValueError, match=r"someone: expected points of shape \(N, 3\), got \(2,\)"):
        as_points([1.0, 2.0], "someone")


# --- a quiet library ---------------------------------------------------------------------------


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_only_on_a_terminal(tiny_model, cloud, monkeypatch):
    """progress=None (the default): a bar when stderr is a terminal, nothing otherwise."""
    for terminal, drawn in ((False, False), (True, True)):
        stderr = _Terminal() if terminal else io.StringIO()
        monkeypatch.setattr(sys, "stderr", stderr)
        estimate_normals(cloud, model=tiny_model)
        assert ("normals" in stderr.getvalue()) is drawn
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    estimate_normals(cloud, model=tiny_model, progress=False)
    assert terminal.getvalue() == ""
