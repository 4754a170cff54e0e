"""Shared fixtures: fixed seeds, never the clock."""

import numpy as np
import pytest
import torch

import graphfit  # noqa: F401  (loads the operator library)

SEED = 0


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
