"""The README's main job: the demo on the shipped cloud with the shipped model."""

import numpy as np
from matplotlib.image import imread

from graphfit.demo import load_demo_cloud, run_demo

# Bound on the shipped model's RMSE (degrees) on the demo cloud (pinion, 0.125% noise; measured
# 10.8 for the shipped checkpoint with its automatic patches, 11.3 on its own patches, where PCA
# at its best k, chosen with the ground truth, has 12.3).
DEMO_MODEL_RMSE_DEG = 16.0


def test_demo_cloud_is_reproducible():
    first, second = load_demo_cloud(), load_demo_cloud()
    assert first.points.shape == first.normals.shape == (100_000, 3)
    assert first.eval_indices.shape == (5000,)
    np.testing.assert_allclose(np.linalg.norm(first.normals, axis=1), 1, atol=1e-5)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)


def test_demo_writes_its_files_and_scores(tmp_path):
    scores = run_demo(tmp_path, progress=False)
    model = scores["GraphFit (shipped model)"]
    assert model.rmse < DEMO_MODEL_RMSE_DEG
    assert all(0 < value.rmse < 90 for value in scores.values())
    assert (tmp_path / "normals.ply").stat().st_size > 5000 * 24
    picture = imread(tmp_path / "angle_error.png")
    assert picture.shape[1] > picture.shape[0] > 300  # two panels and a colour bar
