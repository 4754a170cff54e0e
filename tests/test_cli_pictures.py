"""The command line's pictures and orientation options: graphfit render, graphfit evaluate
--plot, graphfit estimate --orient direction / --direction; their errors before any work."""

import numpy as np
import pytest
import torch
from matplotlib.image import imread

import graphfit.cli.estimate
import graphfit.cli.evaluate
import graphfit.cli.render
import graphfit.files
from graphfit.cli import main
from graphfit.io import read_point_cloud, write_point_cloud
from graphfit.synthetic import sphere_cloud


@pytest.fixture
def sphere_with_normals(tmp_path, generator):
    points, normals = sphere_cloud(2000, generator)
    path = tmp_path / "sphere.ply"
    write_point_cloud(path, points.numpy(), normals.numpy())
    return path


@pytest.fixture
def terrain_file(tmp_path, rng):
    x, y = rng.uniform(-1, 1, (2, 1500))
    path = tmp_path / "terrain.xyz"
    write_point_cloud(path, np.stack([x, y, 0.2 * np.sin(2 * x) * np.cos(2 * y)], 1))
    return path


@pytest.mark.parametrize("style", ["shade", "glyphs"])
def test_render_draws_the_normals_of_a_file(tmp_path, sphere_with_normals, style, capsys):
    output = tmp_path / "view.png"
    arguments = ["render", str(sphere_with_normals), "-o", str(output), "--style", style]
    assert main([*arguments, "--azimuth", "120", "--elevation", "40"]) == 0
    image = imread(output)
    assert image.shape[0] > 300 and (image[..., :3] < 0.9).any()  # something drawn
    assert "wrote" in capsys.readouterr().out


@pytest.fixture
def no_reading(monkeypatch):
    def forbidden(*_, **__):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(graphfit.cli.render, "read_point_cloud", forbidden)
    monkeypatch.setattr(graphfit.cli.evaluate, "evaluate", forbidden)


@pytest.mark.parametrize(
    "output,message",
    [
        (
            "{tmp}/view.jpg",
            r"--output: expected a picture file ending in one of ('.png', '.pdf', '.svg'), got "
            "'{tmp}/view.jpg'",
        ),
        (
            "{tmp}/missing/view.png",
            "--output: the folder of '{tmp}/missing/view.png' does not exist",
        ),
    ],
)
def test_render_checks_its_output_before_reading(
    tmp_path, sphere_with_normals, output, message, capsys, no_reading
):
    output = output.format(tmp=tmp_path)
    assert main(["render", str(sphere_with_normals), "-o", output]) == 1
    error = capsys.readouterr().err
    assert error == f"graphfit render: error: {message.format(tmp=tmp_path)}\n"


def test_render_refuses_a_file_without_normals(tmp_path, terrain_file, capsys):
    assert main(["render", str(terrain_file), "-o", str(tmp_path / "v.png")]) == 1
    assert "terrain.xyz holds no normals (nx ny nz, or NormalX/Y/Z): add them with graphfit " in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "v.png").exists()


def _two_shapes(root, generator):
    from graphfit.data.pcpnet import write_shape, write_shape_list

    points, normals = sphere_cloud(800, generator)
    noisy = points + 0.002 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    names = ("ball_clean", "ball_noise_low")
    for name, cloud in zip(names, (points, noisy), strict=True):
        write_shape(root, name, cloud.numpy(), normals.numpy(), eval_indices=np.arange(100))
    write_shape_list(root / "list.txt", names)


def test_evaluate_plot(tmp_path, generator, tiny_checkpoint):
    _two_shapes(tmp_path, generator)
    plot = tmp_path / "bars.png"
    arguments = ["--data", str(tmp_path), "--list", "list.txt", "--max-eval-points", "40"]
    code = main(["evaluate", *arguments, "--checkpoint", str(tiny_checkpoint), "--plot", str(plot)])
    assert code == 0
    image = imread(plot)
    assert image.shape[1] > 2 * image.shape[0]  # three panels: clean, noise_low, average


def test_evaluate_checks_the_plot_path_first(tmp_path, capsys, no_reading):
    (tmp_path / "list.txt").write_text("ball_clean\n")
    arguments = ["--data", str(tmp_path), "--list", "list.txt", "--plot", str(tmp_path / "b.e57")]
    assert main(["evaluate", *arguments]) == 1
    assert "--plot: expected a picture file ending in one of" in capsys.readouterr().err


def test_estimate_orient_direction_and_mst_on_a_terrain(tmp_path, terrain_file, tiny_checkpoint):
    """--orient direction (default up, or --direction) and --orient mst (open: up) on a
    height field."""
    cases = {
        "up": ["--orient", "direction"],
        "down": ["--orient", "direction", "--direction", "0", "0", "-1"],
        "mst": ["--orient", "mst"],
    }
    normals = {}
    for name, options in cases.items():
        output = tmp_path / f"{name}.ply"
        arguments = ["estimate", str(terrain_file), "-o", str(output), "-q"]
        assert main([*arguments, "--checkpoint", str(tiny_checkpoint), *options]) == 0
        normals[name] = read_point_cloud(output).normals
    assert (normals["up"][:, 2] >= 0).all() and (normals["down"][:, 2] <= 0).all()
    assert (normals["mst"][:, 2] > 0).mean() > 0.95


@pytest.mark.parametrize(
    "options,message",
    [
        (
            ["--orient", "viewpoint", "--viewpoint", "0", "0", "5", "--direction", "0", "0", "1"],
            "--direction is only used with --orient direction or mst, got --orient viewpoint",
        ),
        (["--direction", "0", "0", "1"], "--direction is only used with --orient direction or mst"),
        (
            ["--orient", "direction", "--direction", "0", "nan", "1"],
            "expected a finite non-zero --direction, got 0.0 nan 1.0",
        ),
        (
            ["--orient", "mst", "--direction", "0", "0", "0"],
            "expected a finite non-zero --direction, got 0.0 0.0 0.0",
        ),
    ],
)
def test_estimate_direction_errors(tmp_path, terrain_file, options, message, capsys, monkeypatch):
    def forbidden(*_, **__):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(graphfit.cli.estimate, "read_point_cloud", forbidden)
    monkeypatch.setattr(graphfit.files, "read_point_cloud", forbidden)
    arguments = ["estimate", str(terrain_file), "-o", str(tmp_path / "o.ply"), *options]
    assert main(arguments) == 1
    error = capsys.readouterr().err
    assert error.startswith("graphfit estimate: error: ") and message in error
