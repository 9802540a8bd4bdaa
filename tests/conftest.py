"""Shared fixtures: the real-data folder (ISLAM_DATA) and small helpers.

Tests that need real data use `real_data("euroc/V1_01_easy_micro")`: outside CI a missing
folder skips with a reason; under CI (CI=true) it is a failure, so a wrong path cannot hide them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.paths import data_root


def _require(path: Path) -> Path:
    if path.exists():
        return path
    message = f"real data {path} is absent (set ISLAM_DATA to the shared data folder)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message + " -- under CI it must be there")
    pytest.skip(message)


@pytest.fixture
def real_data():
    """Callable: real_data('kitti/06_frames') -> Path, skipping (or failing under CI) if absent."""
    return lambda relative: _require(data_root() / relative)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
