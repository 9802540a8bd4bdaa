"""Shared fixtures: the real-data folder (ISLAM_DATA) and small helpers (`run_cli`, `one_line_error`:
`from tests.conftest import run_cli, one_line_error`).

Tests that need real data use `real_data("euroc/V1_01_easy_micro")`: outside CI a missing
folder skips with a reason; under CI (CI=true) it is a failure, so a wrong path cannot hide them.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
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


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """Run `islam-gtsam ARGS` in-process (islam_gtsam.cli.main): (exit code, stdout, stderr)."""
    from islam_gtsam.cli import main

    with pytest.raises(SystemExit) as exc:
        main(args)
    captured = capsys.readouterr()
    code = exc.value.code
    return (0 if code is None else int(code)), captured.out, captured.err


def one_line_error(code: int, err: str, *needles: str) -> str:
    """Exit code 1 and exactly one 'error:' line on stderr, no traceback, containing every needle;
    returns that line."""
    assert code == 1, err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def wait_for_stage(proc: subprocess.Popen, out: Path, stage: str, timeout_s: float = 120.0) -> None:
    """Poll OUT/run.json until the child run reports STAGE (or ends, or TIMEOUT_S passes)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if json.loads((out / "run.json").read_text()).get("stage") == stage:
                return
        except (OSError, ValueError):
            pass  # not written yet, or caught mid-replace
        time.sleep(0.02)
