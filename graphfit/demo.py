"""The demo: normals of the point cloud shipped with the package, by the shipped model and by the
classical estimators, with their errors against the ground truth, a PLY and a picture."""

import time
from importlib import resources
from pathlib import Path

import numpy as np

from graphfit.baselines import CLASSICAL_KS, classical_normals
from graphfit.evaluate import Scores
from graphfit.inference import estimate_normals, load_pretrained
from graphfit.io import write_point_cloud
from graphfit.metrics import angle_errors_deg
from graphfit.render import render_panels, write_png

__all__ = ["DEMO_CLOUD", "load_demo_cloud", "run_demo"]

DEMO_CLOUD = "pinion.npz"
# Angle error (degrees) shown in the brightest colour of the picture.
_PICTURE_MAX_ERROR_DEG = 30.0


def load_demo_cloud() -> tuple[np.ndarray, np.ndarray]:
    """The shipped demo cloud: points (20000, 3) float32 and ground-truth normals (see
    scripts/make_demo_cloud.py: the pinion gear, which training held out, with 0.125% noise)."""
    with resources.as_file(resources.files("graphfit") / "demo_data" / DEMO_CLOUD) as path:
        data = np.load(path)
        return data["points"], data["normals"]


def run_demo(output_dir: str | Path = "graphfit-demo", *, progress: bool = True) -> dict:
    """Runs the demo, prints its table and writes ``normals.ply`` (points with the model's
    normals) and ``angle_error.png`` (per-point error: the model left, the best classical
    estimator right) into ``output_dir``. Returns the scores by method."""
    output = Path(output_dir)
    output.mkdir(parents=True, exist_ok=True)
    points, truth = load_demo_cloud()
    start = time.perf_counter()
    model = load_pretrained()
    normals = estimate_normals(points, model=model, progress=progress)
    results = {
        "GraphFit (shipped model)": (
            Scores.of(normals, truth),
            time.perf_counter() - start,
            normals,
        )
    }
    start = time.perf_counter()
    sweep = classical_normals(points, ks=CLASSICAL_KS)
    sweep_seconds = time.perf_counter() - start
    for method in ("pca", "jet2", "jet3"):
        best_k = min(CLASSICAL_KS, key=lambda k: Scores.of(sweep[(method, k)], truth).rmse)
        estimate = sweep[(method, best_k)]
        results[f"{method} at its best k = {best_k}"] = (
            Scores.of(estimate, truth),
            sweep_seconds / len(sweep),
            estimate,
        )

    print(
        f"demo cloud: {DEMO_CLOUD} ({len(points):,} points, noise 0.125% of the diagonal); "
        f"model: {model.config.points_per_patch} points from {model.config.neighbors_per_patch}"
        " neighbours"
    )
    print(f"{'method':<32} {'RMSE (deg)':>10} {'PGP5':>7} {'PGP10':>7} {'seconds':>8}")
    for name, (scores, seconds, _) in results.items():
        print(
            f"{name:<32} {scores.rmse:>10.2f} {scores.pgp5:>7.3f} {scores.pgp10:>7.3f} "
            f"{seconds:>8.2f}"
        )
    print("(classical k chosen with the ground truth, in their favour)")

    write_point_cloud(output / "normals.ply", points, normals)
    best_classical = min(
        (name for name in results if "best k" in name), key=lambda name: results[name][0].rmse
    )
    errors = [
        angle_errors_deg(results[name][2], truth)
        for name in ("GraphFit (shipped model)", best_classical)
    ]
    write_png(output / "angle_error.png", render_panels(points, errors, _PICTURE_MAX_ERROR_DEG))
    print(
        f"wrote {output / 'normals.ply'} and {output / 'angle_error.png'} (left: GraphFit, "
        f"right: {best_classical}; colour 0 to {_PICTURE_MAX_ERROR_DEG:.0f} degrees)"
    )
    return {name: scores for name, (scores, _, _) in results.items()}
