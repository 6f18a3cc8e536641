"""Shared test fixtures: the ``../shared`` data folder and deterministic randomness."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """The ``shared/`` folder beside the checkout (override with ``SPREG_SHARED``)."""
    return Path(os.environ.get("SPREG_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; skips the test with a reason when it is absent (a user's clone)."""
    data = shared_dir() / "data"
    if not data.is_dir():
        pytest.skip(f"shared test data not found at {data} (set SPREG_SHARED to its folder)")
    return data


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
