"""Fixtures of the learning tests."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.types import Dataset
from tests.synth import drag_flight


@pytest.fixture
def flights() -> Dataset:
    """Three objects (drag 0, 0.1, 0.3 1/m) with 10 throws each."""
    rng = np.random.default_rng(7)
    trajs = [drag_flight(rng, name, i, drag) for name, drag in (("ball", 0.0), ("box", 0.1), ("leaf", 0.3))
             for i in range(10)]
    return Dataset(tuple(trajs), "synthetic")


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One intra-op thread: the machine's cores are shared, oversubscription is 10x slower."""
    import torch

    torch.set_num_threads(1)
