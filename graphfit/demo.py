"""The demo: normals of the point cloud shipped with the package, by the shipped model and by the
classical estimators, with their errors against the ground truth, a PLY and a picture."""

import time
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

from graphfit.baselines import CLASSICAL_KS, CLASSICAL_METHODS, classical_normals
from graphfit.data.meshes import NOISE_LEVELS, add_gaussian_noise, load_mesh, sample_surface
from graphfit.evaluation_report import Scores
from graphfit.inference import estimate_normals, load_pretrained, patch_sampling
from graphfit.io import write_point_cloud
from graphfit.metrics import angle_errors_deg
from graphfit.render import render_error_panels

__all__ = ["DemoCloud", "load_demo_cloud", "run_demo"]

DEMO_MESH = "pinion.off"
DEMO_POINTS = 100_000
DEMO_EVAL_POINTS = 5000
DEMO_SEED = 2022
# Angle error (degrees) shown in the brightest colour of the picture.
_PICTURE_MAX_ERROR_DEG = 30.0


class DemoCloud(NamedTuple):
    """points (N, 3) float32 with noise, ground-truth normals (N, 3), and the evaluation points
    (E,) int64 where normals are estimated."""

    points: np.ndarray
    normals: np.ndarray
    eval_indices: np.ndarray


def load_demo_cloud() -> DemoCloud:
    """The demo cloud, sampled from the shipped mesh (see graphfit/demo_data/README.md): the
    same points on every run."""
    rng = np.random.default_rng(DEMO_SEED)
    with resources.as_file(resources.files("graphfit") / "demo_data" / DEMO_MESH) as path:
        vertices, faces = load_mesh(path)
    points, normals, _ = sample_surface(vertices, faces, DEMO_POINTS, rng)
    noisy = add_gaussian_noise(points, NOISE_LEVELS["low"], rng)
    eval_indices = np.sort(rng.permutation(DEMO_POINTS)[:DEMO_EVAL_POINTS])
    return DemoCloud(noisy.astype(np.float32), normals.astype(np.float32), eval_indices)


def run_demo(output_dir: str | Path = "graphfit-demo", *, progress: bool = True) -> dict:
    """Runs the demo, prints its table and writes into ``output_dir``: ``normals.ply`` (the
    evaluation points with the model's normals) and ``angle_error.png`` (per-point error: the
    model left, the best classical estimator right). Returns the scores by method."""
    output = Path(output_dir)
    output.mkdir(parents=True, exist_ok=True)
    cloud, truth_all, indices = load_demo_cloud()
    truth = truth_all[indices]
    start = time.perf_counter()
    model = load_pretrained()
    normals = estimate_normals(cloud, indices, model, progress=progress)
    results = {
        "GraphFit (shipped model)": (
            Scores.of(normals, truth),
            time.perf_counter() - start,
            normals,
        )
    }
    start = time.perf_counter()
    sweep = classical_normals(cloud, indices, ks=CLASSICAL_KS)
    sweep_seconds = time.perf_counter() - start
    sweep_scores = {key: Scores.of(estimate, truth) for key, estimate in sweep.items()}
    for method in CLASSICAL_METHODS:
        best_k = min(CLASSICAL_KS, key=lambda k: sweep_scores[(method, k)].rmse)
        results[f"{method} at its best k = {best_k}"] = (
            sweep_scores[(method, best_k)],
            sweep_seconds / len(sweep),
            sweep[(method, best_k)],
        )

    sampling = patch_sampling(cloud, model=model)
    print(
        f"demo cloud: {DEMO_MESH} ({len(cloud):,} points, noise 0.125% of the diagonal), "
        f"normals at {len(indices):,} of them; "
        f"model: {sampling.points_per_patch} points per patch from {sampling.patch_neighbors}"
        " neighbours (chosen from the noise level)"
    )
    print(f"{'method':<32} {'RMSE (deg)':>10} {'PGP5':>7} {'PGP10':>7} {'seconds':>8}")
    for name, (scores, seconds, _) in results.items():
        print(
            f"{name:<32} {scores.rmse:>10.2f} {scores.pgp5:>7.3f} {scores.pgp10:>7.3f} "
            f"{seconds:>8.2f}"
        )
    print("(classical k chosen with the ground truth, in their favour)")

    points = cloud[indices]
    write_point_cloud(output / "normals.ply", points, normals)
    best_classical = min(
        (name for name in results if "best k" in name), key=lambda name: results[name][0].rmse
    )
    panels = [
        (f"{name}: RMSE {results[name][0].rmse:.2f} deg", angle_errors_deg(results[name][2], truth))
        for name in ("GraphFit (shipped model)", best_classical)
    ]
    picture = render_error_panels(
        output / "angle_error.png",
        points,
        panels,
        _PICTURE_MAX_ERROR_DEG,
        title=f"Normal angle error on {DEMO_MESH} ({len(cloud):,} points, noise 0.125% of the "
        f"diagonal), at {len(indices):,} of them",
    )
    print(
        f"wrote {output / 'normals.ply'} and {picture} (left: GraphFit, right: "
        f"{best_classical}; colour 0 to {_PICTURE_MAX_ERROR_DEG:.0f} degrees)"
    )
    return {name: scores for name, (scores, _, _) in results.items()}
