"""Shared test fixtures: where the real recordings are, small random generators."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from oipp_learn.kernels import request_portable

request_portable()  # before any torch operation: the tests train on portable kernels, as oipp train does

SHARED_DATA = Path(os.environ.get("OIPP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
"""The real recordings: ``../shared/data`` beside the project root (override: OIPP_SHARED_DATA)."""


def real_folder(name: str) -> Path:
    """Path of a real-data folder, or skip the test with the reason when it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real recordings not found at {path} (set OIPP_SHARED_DATA to their folder)")
    return path


@pytest.fixture
def oipp_real() -> Path:
    """The OIPP authors' CSV folders (skips when absent)."""
    return real_folder("oipp-real")


@pytest.fixture
def nae_real() -> Path:
    """The NAE dataset's npz folders (skips when absent)."""
    return real_folder("nae")


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, fresh for each test."""
    return np.random.default_rng(12345)
