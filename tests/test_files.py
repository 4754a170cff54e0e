"""graphfit.files: one file in, the same file with normals out; the pairs of a run over files."""

import numpy as np
import pytest
import torch
import trimesh

import graphfit
import graphfit.files
from graphfit.files import OUTPUT_SUFFIX, estimate_file, output_paths
from graphfit.inference import estimate_normals, load_pretrained
from graphfit.io import PointCloud, read_point_cloud, write_point_cloud
from graphfit.metrics import angle_errors_deg
from graphfit.synthetic import sphere_cloud

POINTS = 500
# The shipped model on a clean 500-point unit sphere, unoriented RMSE against the radial
# normals: measured 1.5 degrees (2026-12-25, seed 0).
SPHERE_RMSE_BOUND_DEG = 3.0


@pytest.fixture
def sphere_with_intensity(tmp_path, generator):
    points = sphere_cloud(POINTS, generator)[0].numpy().astype(np.float64)
    intensity = np.arange(POINTS, dtype=np.float32)
    path = tmp_path / "sphere.ply"
    write_point_cloud(path, PointCloud(points, attributes={"intensity": intensity}))
    return path, points, intensity


def test_estimate_file_writes_the_shipped_models_normals_with_the_files_attributes(
    tmp_path, sphere_with_intensity
):
    source, points, intensity = sphere_with_intensity
    target = tmp_path / "out.ply"
    summary = graphfit.estimate_file(source, target, orient="direction")
    written = read_point_cloud(target)
    np.testing.assert_array_equal(written.points, points)
    np.testing.assert_array_equal(written.attributes["intensity"], intensity)
    expected = estimate_normals(points, orient="direction")
    np.testing.assert_allclose(written.normals, expected, rtol=0, atol=1e-6)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    errors = angle_errors_deg(torch.from_numpy(written.normals), torch.from_numpy(radial))
    assert errors.square().mean().sqrt() <= SPHERE_RMSE_BOUND_DEG
    assert (summary.source, summary.target, summary.points) == (source, target, POINTS)
    assert summary.automatic and summary.sampling == graphfit.patch_sampling(points)
    assert "points, patches of" in summary.line()


def test_estimate_file_takes_a_model_and_curvatures(tmp_path, sphere_with_intensity):
    source, points, _ = sphere_with_intensity
    model = load_pretrained().for_inference()
    summary = estimate_file(source, tmp_path / "out.npy", model, curvatures=True, batch_size=64)
    table = np.load(tmp_path / "out.npy")
    normals, curvatures = estimate_normals(points, model=model, return_curvatures=True)
    np.testing.assert_allclose(table[:, -5:-2], normals, rtol=0, atol=1e-6)
    np.testing.assert_allclose(table[:, -2:], curvatures, rtol=0, atol=1e-5)
    assert summary.points == POINTS


def test_estimate_file_errors_name_the_file(tmp_path, sphere_with_intensity):
    source, _, _ = sphere_with_intensity
    with pytest.raises(
        ValueError, match=rf"^{source}: graphfit.estimate_normals: expected batch_size >= 1"
    ):
        estimate_file(source, tmp_path / "out.ply", batch_size=0)
    assert not (tmp_path / "out.ply").exists()


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (
            {"target": "same"},
            ValueError,
            "output .*sphere.ply is the input .*sphere.ply: choose another output, or pass "
            "overwrite",
        ),
        ({"target": "out.doc"}, ValueError, "cannot write point cloud format '.doc'"),
        ({"target": "none/out.ply"}, FileNotFoundError, "output folder does not exist"),
        (
            {"model": "model.pt"},
            TypeError,
            r"estimate_file: expected model as a graphfit.nn.GraphFit or None \(the shipped one\)"
            ", got str",
        ),
        (
            {"return_curvatures": True},
            TypeError,
            r"estimate_file: expected no return_curvatures option \(pass curvatures=True\), got "
            "return_curvatures=True",
        ),
        (
            {"indices": [0, 1]},
            TypeError,
            r"estimate_file: expected no indices option \(every point's normal is written\)",
        ),
        (
            {"orient": "viewpoint", "viewpoint": (0, 0, 5), "viewpoint_columns": ("a", "b", "c")},
            ValueError,
            r"estimate_file: expected a viewpoint or viewpoint_columns, got both "
            r"\(viewpoint_columns=\['a', 'b', 'c'\]\)",
        ),
    ],
)
def test_estimate_file_refuses_bad_arguments_before_reading(
    tmp_path, sphere_with_intensity, monkeypatch, call, error, message
):
    def forbidden(*_, **__):
        raise AssertionError("the file was read before the arguments were checked")

    monkeypatch.setattr(graphfit.files, "read_point_cloud", forbidden)
    source, _, _ = sphere_with_intensity
    call = dict(call)
    target = call.pop("target", "out.ply")
    target = source if target == "same" else tmp_path / target
    with pytest.raises(error, match=message):
        estimate_file(source, target, **call)


def test_output_paths_name_the_outputs_of_a_folder(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    np.savetxt(scans / "a.xyz", np.eye(3))
    trimesh.creation.box().export(scans / "b.off")
    out = tmp_path / "out"
    out.mkdir()
    assert output_paths([str(scans)], f"{out}/") == [
        (scans / "a.xyz", out / f"a{OUTPUT_SUFFIX}.xyz"),
        (scans / "b.off", out / f"b{OUTPUT_SUFFIX}.ply"),  # a mesh format is written as PLY
    ]
    with pytest.raises(ValueError, match="expected an output folder for 2 inputs, got the file"):
        output_paths([str(scans)], str(tmp_path / "one.ply"))
    with pytest.raises(FileNotFoundError, match=f"output folder does not exist: {tmp_path}/none"):
        output_paths([str(scans / "a.xyz")], f"{tmp_path}/none/")
