"""The shipped checkpoint gives the normals it gave when it was shipped; checkpoints written before
the model config held the architecture only (format 1) load, their patch sampling from the old
config fields."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from graphfit.inference import load_pretrained, pretrained_path
from graphfit.metrics import rmse_deg
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling, save_checkpoint

DATA = Path(__file__).resolve().parent / "data"
# The shipped model's patches: 128 points from 160 neighbours (graphfit/pretrained/README.md).
SHIPPED_SAMPLING = PatchSampling(128, 160)
# The bounds on the normals before and after, degrees. float32 rounding differs between builds
# and CPUs (FMA contraction, the BLAS's kernels): between the baseline x86-64 build that made the
# reference and the x86-64-v3 one, 2e-6 to 7e-6 deg per point, and 0.019 deg at the one point of
# 200 whose patch a rounding changed. A change of behaviour moves many normals by degrees.
SAME_NORMALS_MEAN_DEG = 1e-3
SAME_NORMALS_MAX_DEG = 0.1
# RMSE of the stored normals against the spheres' exact ones, by cloud (measured with the
# weights of step 73,710: clean 2.90 automatic (96 from 96; 2.63 on the 64 from 64 of before
# 2026-12-25) / 3.36 the model's patches, noisy 13.89 / 17.23).
STORED_RMSE_DEG = {"sphere": 5.0, "noisy": 18.0}


def _reference_script():
    """tests/data/pretrained_normals.py, which wrote the stored normals."""
    spec = importlib.util.spec_from_file_location(
        "pretrained_normals", DATA / "pretrained_normals.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Oriented angles between rows, accurate near 0 (atan2 of the cross and dot products)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(1)))


def test_the_shipped_checkpoint_is_a_format_2_file_with_its_sampling_in_the_metadata():
    raw = torch.load(pretrained_path(), weights_only=True)
    assert raw["format_version"] == 2 and "points_per_patch" not in raw["config"]
    assert raw["metadata"]["patch_sampling"] == {"points": 128, "neighbors": 160}
    model = load_pretrained()
    assert model.patch_sampling == SHIPPED_SAMPLING
    assert model.config == GraphFitConfig.small() and not model.reference_ops


def test_the_shipped_model_gives_the_normals_it_gave_before():
    """estimate_normals with the shipped model on two 200-point spheres (clean, noisy), with
    "auto" and "model" patches: the normals stored when the weights were shipped, up to float32
    rounding (tests/data/pretrained_normals.npz, written by pretrained_normals.py)."""
    stored = np.load(DATA / "pretrained_normals.npz")
    now = _reference_script().normals()
    assert sorted(now) == sorted(stored.files) == [
        "noisy_auto", "noisy_model", "sphere_auto", "sphere_model"
    ]  # fmt: skip
    for name, normals in now.items():
        angles = _angles_deg(normals, stored[name])
        assert angles.mean() <= SAME_NORMALS_MEAN_DEG and angles.max() <= SAME_NORMALS_MAX_DEG, name


def test_the_stored_normals_are_good_normals():
    """The pin above is worth keeping: the stored normals are close to the exact ones of the unit
    sphere both clouds were drawn from (the noisy one's truth is its clean sphere's)."""
    stored = np.load(DATA / "pretrained_normals.npz")
    sphere = _reference_script().clouds()["sphere"]
    truth = sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    for name in stored.files:
        bound = STORED_RMSE_DEG[name.split("_")[0]]
        assert rmse_deg(stored[name], truth) <= bound, name


@pytest.mark.parametrize("neighbors", [None, 48])
def test_a_format_1_checkpoint_loads_with_its_sampling(tmp_path, neighbors):
    """A checkpoint as written before (format 1: P, K and use_reference_ops in the config):
    the same weights, its sampling from P and K (K = P for None), the switch dropped."""
    torch.manual_seed(0)
    model = GraphFit(GraphFitConfig.tiny())
    saved = save_checkpoint(tmp_path / "new.pt", model)
    old_config = {
        "points_per_patch": 32, "patch_neighbors": neighbors, **saved["config"],
        "use_reference_ops": True,
    }  # fmt: skip
    old = {**saved, "format_version": 1, "config": old_config}
    loaded = GraphFit.from_checkpoint(old)
    assert loaded.patch_sampling == PatchSampling(32, neighbors or 32)
    assert loaded.config == GraphFitConfig.tiny() and not loaded.reference_ops
    for name, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name


def test_a_new_checkpoint_holds_the_sampling_in_its_metadata(tmp_path):
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=PatchSampling(32, 48))
    saved = save_checkpoint(tmp_path / "model.pt", model, {"epoch": 1})
    assert saved["format_version"] == 2
    assert saved["metadata"] == {"epoch": 1, "patch_sampling": {"points": 32, "neighbors": 48}}
    assert "points_per_patch" not in saved["config"]
    assert GraphFit.from_checkpoint(tmp_path / "model.pt").patch_sampling == (32, 48)
    bare = save_checkpoint(tmp_path / "bare.pt", GraphFit(GraphFitConfig.tiny()))
    assert bare["metadata"] == {} and GraphFit.from_checkpoint(bare).patch_sampling is None


def test_checkpoint_sampling_errors(tmp_path):
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=PatchSampling(32, 32))
    with pytest.raises(
        ValueError, match=r"save_checkpoint: expected no 'patch_sampling' in extra .* got 7"
    ):
        save_checkpoint(tmp_path / "bad.pt", model, {"patch_sampling": 7})
    saved = save_checkpoint(tmp_path / "model.pt", model)
    bad = {**saved, "metadata": {"patch_sampling": {"points": 32}}}
    with pytest.raises(
        ValueError,
        match=r"GraphFit.from_checkpoint: expected a patch sampling \{'points': P, 'neighbors': "
        r"K\}, got \{'points': 32\}",
    ):
        GraphFit.from_checkpoint(bad)
    bad = {**saved, "metadata": {"patch_sampling": {"points": 32, "neighbors": 16}}}
    with pytest.raises(
        ValueError,
        match=r"GraphFit.from_checkpoint: expected patch_neighbors >= 32, got patch_neighbors=16",
    ):
        GraphFit.from_checkpoint(bad)
    old = {**saved, "format_version": 1, "config": {**saved["config"], "patch_neighbors": 48}}
    with pytest.raises(
        ValueError,
        match=r"GraphFit.from_checkpoint: expected the patch sampling apart from the "
        r"model's architecture, got patch_neighbors=48 in the model config",
    ):
        GraphFit.from_checkpoint(old)
    with pytest.raises(ValueError, match=r"expected format_version in \(1, 2\), got 99"):
        GraphFit.from_checkpoint({**saved, "format_version": 99})
