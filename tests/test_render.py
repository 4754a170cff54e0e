"""graphfit.render and graphfit.plots: the pictures are written (atomically), show what they say
(colours follow values, clipped values in their own colour, flipped normals in red, shading by
angle), and every bad argument is refused."""

import numpy as np
import pytest
from matplotlib.image import imread

from graphfit.evaluation import MODEL_KEY, EvaluationReport, Scores, ShapeResult
from graphfit.plots import plot_evaluation
from graphfit.render import render_error_panels, render_normals, view_rotation

PINK = np.array([0xE8, 0x17, 0x5D]) / 255  # the colour of clipped values
RED = np.array([0xD6, 0x27, 0x28]) / 255  # glyphs facing away
BLUE = np.array([0x1F, 0x77, 0xB4]) / 255  # glyphs facing the viewer
# How close (per RGB channel, 0-1) a pixel must be to count as a colour.
COLOR_TOLERANCE = 0.02


def sphere(rng, count=4000):
    points = rng.normal(size=(count, 3))
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def pixels_of(image, color) -> int:
    return int((np.abs(image[..., :3] - color) < COLOR_TOLERANCE).all(-1).sum())


def test_error_panels_mark_clipped_values(tmp_path, rng):
    points = sphere(rng)
    low, high = np.full(4000, 3.0), np.where(np.arange(4000) % 2 == 0, 3.0, 45.0)
    path = render_error_panels(
        tmp_path / "errors.png", points, [("low", low), ("half clipped", high)], 30.0, title="t"
    )
    image = imread(path)
    assert image.shape[1] > image.shape[0] > 300  # two panels side by side, a colour bar below
    left, right = image[:, : image.shape[1] // 2], image[:, image.shape[1] // 2 :]
    # the colour bar's arrow is pink too (it sits under the middle): compare panel tops
    top = slice(0, int(image.shape[0] * 0.75))
    assert pixels_of(left[top], PINK) < 50
    assert pixels_of(right[top], PINK) > 2000
    assert [p.name for p in tmp_path.iterdir()] == ["errors.png"]  # no temporary file left


def test_normal_shading_follows_the_angle_to_the_light(tmp_path, rng):
    """A flat square seen face-on: normals towards the viewer shade brighter than normals
    across the view (rotated in the picture plane)."""
    rotation = view_rotation(35.0, 25.0)
    right, depth, up = rotation  # rows: the view's axes in world coordinates
    s, t = rng.uniform(-1, 1, (2, 3000))
    square = s[:, None] * right + t[:, None] * up
    brightness = {}
    for name, normal in (("facing", -depth), ("across", right)):
        path = render_normals(tmp_path / f"{name}.png", square, np.tile(normal, (3000, 1)))
        image = imread(path)[..., :3]
        drawn = image[(image < 0.97).any(-1)]  # not the white background
        brightness[name] = drawn.mean()
    assert brightness["facing"] > brightness["across"] + 0.2


def test_glyphs_show_flipped_normals_in_red(tmp_path, rng):
    points = sphere(rng)
    outward = render_normals(tmp_path / "out.png", points, points, style="glyphs")
    inward = render_normals(tmp_path / "in.png", points, -points, style="glyphs")
    out_image, in_image = imread(outward), imread(inward)
    assert pixels_of(out_image, BLUE) > 10 * pixels_of(out_image, RED)
    assert pixels_of(in_image, RED) > 10 * pixels_of(in_image, BLUE)


def test_pdf_and_svg(tmp_path, rng):
    points = sphere(rng, 500)
    assert render_normals(tmp_path / "n.pdf", points, points).read_bytes()[:4] == b"%PDF"
    assert b"<svg" in render_normals(tmp_path / "n.svg", points, points).read_bytes()[:1000]


def test_a_failed_write_leaves_the_older_picture(tmp_path, rng, monkeypatch):
    points = sphere(rng, 500)
    path = render_normals(tmp_path / "n.png", points, points)
    before = path.read_bytes()

    def broken(*_, **__):
        raise OSError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        render_normals(path, points, -points)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["n.png"]


@pytest.mark.parametrize(
    "call,error,message",
    [
        (
            lambda p, t: render_normals(t / "n.png", p[:, :2], p),
            ValueError,
            r"render_normals: expected points of shape \(N, 3\) with N >= 1, got \(50, 2\)",
        ),
        (
            lambda p, t: render_normals(t / "n.png", np.full((5, 3), np.nan), p[:5]),
            ValueError,
            r"render_normals: expected finite points, got \[nan, nan, nan\] at row 0",
        ),
        (
            lambda p, t: render_normals(t / "n.png", p, p[:7]),
            ValueError,
            r"render_normals: expected normals of the points' shape \(50, 3\), got \(7, 3\)",
        ),
        (
            lambda p, t: render_normals(
                t / "n.png", p, np.where(np.arange(50)[:, None] == 4, [0.0, np.inf, 1.0], p)
            ),
            ValueError,
            r"render_normals: expected finite normals, got \[0\.0, inf, 1\.0\] at row 4",
        ),
        (
            lambda p, t: render_error_panels(
                t / "e.png", np.where(np.arange(50)[:, None] == 2, np.nan, p), [], 30.0, title="t"
            ),
            ValueError,
            r"render_error_panels: expected finite points, got \[nan, nan, nan\] at row 2",
        ),
        (
            lambda p, t: render_normals(t / "n.png", p, p, style="arrows"),
            ValueError,
            r"render_normals: expected style in \('shade', 'glyphs'\), got 'arrows'",
        ),
        (
            lambda p, t: render_normals(t / "n.png", p, p, azimuth_deg=float("nan")),
            ValueError,
            "render_normals: expected a finite azimuth_deg, got nan",
        ),
        (
            lambda p, t: render_normals(t / "n.png", p, p, elevation_deg="up"),
            TypeError,
            "render_normals: expected elevation_deg as a number, got 'up'",
        ),
        (
            lambda p, t: render_normals(t / "n.jpeg", p, p),
            ValueError,
            r"render_normals: expected a picture file ending in one of \('.png', '.pdf', '.svg'\)",
        ),
        (
            lambda p, t: render_normals(t, p, p),
            ValueError,
            "render_normals: expected a picture file ending in one of",
        ),
        (
            lambda p, t: render_normals(t / "missing" / "n.png", p, p),
            FileNotFoundError,
            "render_normals: the folder of .* does not exist",
        ),
        (
            lambda p, t: render_error_panels(t / "e.png", p, [], 30.0, title="t"),
            ValueError,
            r"render_error_panels: expected at least one \(label, values\) panel, got none",
        ),
        (
            lambda p, t: render_error_panels(t / "e.png", p, [("a", np.ones(3))], 30.0, title="t"),
            ValueError,
            r"render_error_panels: expected values of shape \(50,\) for panel 'a', got \(3,\)",
        ),
        (
            lambda p, t: render_error_panels(t / "e.png", p, [("a", np.ones(50))], 0, title="t"),
            ValueError,
            "render_error_panels: expected maximum > 0, got 0",
        ),
        (
            lambda p, t: plot_evaluation({"clean": 3.0}, t / "e.png"),
            TypeError,
            "plot_evaluation: expected an EvaluationReport, got dict",
        ),
    ],
)
def test_errors(call, error, message, tmp_path, rng):
    with pytest.raises(error, match=message):
        call(sphere(rng, 50), tmp_path)


def report() -> EvaluationReport:
    def shape(name, setting, model, pca, jet):
        rmse = {MODEL_KEY: model, "pca@16": pca, "pca@32": pca + 1, "jet2@16": jet, "jet2@32": jet}
        return ShapeResult(name, setting, 100, {k: Scores(v, 0.5, 0.7) for k, v in rmse.items()})

    shapes = (
        shape("a_clean", "clean", 5.0, 7.0, 6.0),
        shape("a_noise_med", "noise_med", 17, 18, 19),
    )
    return EvaluationReport(shapes, (16, 32), ("pca", "jet2"), True)


def test_evaluation_bar_charts(tmp_path):
    """One panel per setting and the average; the model's bars in red (a colour of its own)."""
    path = plot_evaluation(report(), tmp_path / "bars.png")
    image = imread(path)
    assert image.shape[1] > image.shape[0]  # three panels in a row
    assert pixels_of(image, RED) > 1000
    classical_only = EvaluationReport(
        tuple(
            ShapeResult(
                s.name, s.setting, 100, {k: v for k, v in s.scores.items() if k != MODEL_KEY}
            )
            for s in report().shapes
        ),
        (16, 32),
        ("pca", "jet2"),
        False,
    )
    assert pixels_of(imread(plot_evaluation(classical_only, tmp_path / "c.png")), RED) == 0
