"""Shared fixtures: fixed seeds, never the clock."""

import numpy as np
import pytest
import torch

import graphfit.ops  # noqa: F401  (loads the operator library)
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling, save_checkpoint
from graphfit.synthetic import sphere_cloud

SEED = 0
# The patches of configs/tiny.toml: 32 points from their 32 neighbours.
TINY_SAMPLING = PatchSampling(32, 32)


@pytest.fixture(autouse=True)
def _seed_everything():
    torch.manual_seed(SEED)
    yield


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(SEED)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


@pytest.fixture
def thread_counts():
    """Thread counts to compare (1 and all cores), restoring the setting afterwards."""
    previous = torch.get_num_threads()
    yield [1, max(2, previous)]
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def tiny_model() -> GraphFit:
    """A random tiny() network in eval mode, the same in every module, with the sampling of
    configs/tiny.toml (32 points from 32 neighbours) as its own."""
    torch.manual_seed(0)
    return GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING).eval()


@pytest.fixture
def cloud(generator) -> np.ndarray:
    """600 points on the unit sphere, float64."""
    points, _ = sphere_cloud(600, generator)
    return points.numpy()


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """A checkpoint file of a random tiny() network (32 points from 32 neighbours)."""
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING))
    return path
