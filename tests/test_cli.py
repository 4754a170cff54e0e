"""The graphfit command line: subcommands end to end, and one-line errors with exit code 1."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from graphfit.cli import main
from graphfit.inference import estimate_normals
from graphfit.io import read_point_cloud, write_point_cloud
from graphfit.nn import GraphFit, GraphFitConfig, save_checkpoint
from graphfit.synthetic import sphere_cloud


@pytest.fixture
def tiny_checkpoint(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, GraphFit(GraphFitConfig.tiny()))
    return path


@pytest.fixture
def sphere_file(tmp_path, generator):
    points, _ = sphere_cloud(400, generator)
    path = tmp_path / "sphere.xyz"
    write_point_cloud(path, points.numpy())
    return path


def run_estimate(source, output, checkpoint, *options) -> int:
    return main(
        [
            "estimate",
            str(source),
            "-o",
            str(output),
            "--checkpoint",
            str(checkpoint),
            *options,
            "-q",
        ]
    )


def test_estimate_writes_unit_normals(tmp_path, tiny_checkpoint, sphere_file):
    output = tmp_path / "sphere.ply"
    code = run_estimate(sphere_file, output, tiny_checkpoint, "--threads", "1")
    assert code == 0
    cloud = read_point_cloud(output)
    assert cloud.points.shape == (400, 3)
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)


@pytest.mark.parametrize(
    "arguments,message",
    [
        (["estimate", "{tmp}/absent.xyz", "-o", "{tmp}/out.ply"], "no such point cloud file"),
        (["estimate", "{sphere}", "-o", "{tmp}/out.obj"], "cannot write point cloud format '.obj'"),
        (
            ["estimate", "{sphere}", "-o", "{tmp}/out.ply", "--checkpoint", "{tmp}/none.pt"],
            "No such file",
        ),
        (
            ["estimate", "{sphere}", "-o", "{tmp}/out.ply", "--batch-size", "0"],
            "expected batch_size >= 1, got 0",
        ),
        (
            ["estimate", "{sphere}", "-o", "{tmp}/out.ply", "--points-per-pass", "0"],
            "expected points_per_pass in [1, 32] (the model's patch), got 0",
        ),
        (
            ["estimate", "{sphere}", "-o", "{tmp}/out.ply", "--patch-neighbors", "wide"],
            "expected patch_neighbors in ('auto', 'model') or an int, got 'wide'",
        ),
    ],
)
def test_errors_are_one_line(tmp_path, sphere_file, tiny_checkpoint, capsys, arguments, message):
    filled = [a.format(tmp=tmp_path, sphere=sphere_file) for a in arguments]
    if "--checkpoint" not in filled:
        filled += ["--checkpoint", str(tiny_checkpoint)]
    assert main([*filled, "-q"]) == 1
    error = capsys.readouterr().err
    assert error.startswith("graphfit estimate: error: ") and message in error
    assert error.count("\n") == 1


def test_estimate_with_orientation(tmp_path, tiny_checkpoint, sphere_file):
    output = tmp_path / "sphere.ply"
    code = run_estimate(
        sphere_file, output, tiny_checkpoint, "--orient", "viewpoint", "--viewpoint", "0", "0", "0"
    )
    assert code == 0
    cloud = read_point_cloud(output)
    assert (np.einsum("ij,ij->i", cloud.normals, cloud.points) <= 0).all()


@pytest.mark.parametrize(
    ("flag", "value", "option"),
    [
        ("--points-per-pass", "4", {"points_per_pass": 4}),
        ("--patch-neighbors", "64", {"patch_neighbors": 64}),
    ],
)
def test_estimate_options_reach_estimate_normals(
    tmp_path, tiny_checkpoint, sphere_file, flag, value, option
):
    """The file holds the normals of estimate_normals with the option, which differ from those
    of the defaults (one pass per point, automatic patches)."""
    output = tmp_path / "normals.ply"
    assert run_estimate(sphere_file, output, tiny_checkpoint, flag, value) == 0
    written = read_point_cloud(output)
    model = GraphFit.from_checkpoint(tiny_checkpoint)
    expected = estimate_normals(written.points, model=model, progress=False, **option)
    default = estimate_normals(written.points, model=model, progress=False)
    np.testing.assert_allclose(written.normals, expected, atol=1e-5)
    assert np.abs(np.einsum("ij,ij->i", written.normals, default)).min() < 0.999


def test_estimate_in_bfloat16_is_close_to_float32(tmp_path, tiny_checkpoint, sphere_file):
    normals = []
    for precision in ("float32", "bfloat16"):
        output = tmp_path / f"{precision}.ply"
        assert run_estimate(sphere_file, output, tiny_checkpoint, "--precision", precision) == 0
        normals.append(read_point_cloud(output).normals)
    alignment = np.abs(np.einsum("ij,ij->i", *normals))
    assert alignment.min() > np.cos(np.radians(1.0))  # within a degree


def test_module_entry_point():
    completed = subprocess.run(
        [sys.executable, "-P", "-m", "graphfit", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert completed.returncode == 0 and "estimate" in completed.stdout


def test_evaluate_classical_only(tmp_path, generator, capsys):
    from graphfit.data.pcpnet import write_shape, write_shape_list

    points, normals = sphere_cloud(800, generator)
    names = ["ball_clean", "ball_noise_low"]
    noisy = points + 0.002 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    for name, cloud in zip(names, (points, noisy), strict=True):
        write_shape(tmp_path, name, cloud.numpy(), normals.numpy(), eval_indices=np.arange(100))
    write_shape_list(tmp_path / "list.txt", names)
    report = tmp_path / "report.json"
    code = main(
        [
            "evaluate",
            "--data",
            str(tmp_path),
            "--list",
            str(tmp_path / "list.txt"),
            "--max-eval-points",
            "40",
            "--json",
            str(report),
            "-q",
        ]
    )
    assert code == 0 and report.is_file()
    table = capsys.readouterr().out
    assert "best classical" in table and "noise_low" in table


def test_evaluate_passes_the_patch_support(tmp_path, generator, tiny_checkpoint):
    """--patch-neighbors reaches graphfit.evaluate: the written report's model score is the
    library's for the same support."""
    from graphfit.data.pcpnet import write_shape, write_shape_list
    from graphfit.evaluation import MODEL_KEY, EvaluationReport, evaluate

    points, normals = sphere_cloud(800, generator)
    write_shape(tmp_path, "ball_clean", points.numpy(), normals.numpy(), eval_indices=np.arange(60))
    write_shape_list(tmp_path / "list.txt", ["ball_clean"])
    report = tmp_path / "report.json"
    arguments = ["--data", str(tmp_path), "--list", str(tmp_path / "list.txt"), "--checkpoint"]
    code = main(
        ["evaluate", *arguments, str(tiny_checkpoint), "--patch-neighbors", "48"]
        + ["--json", str(report), "-q"]
    )
    assert code == 0
    expected = evaluate(
        tmp_path,
        ["ball_clean"],
        model=GraphFit.from_checkpoint(tiny_checkpoint),
        progress=False,
        patch_neighbors=48,
    )
    written = EvaluationReport.from_json(report)
    assert written.average(MODEL_KEY).rmse == expected.average(MODEL_KEY).rmse
