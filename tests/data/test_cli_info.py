"""`islam-gtsam info`: what it prints for real sequences, and one line + exit 1 for bad input."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import run_cli
from tests.data.builders import write_euroc


@pytest.mark.data
def test_info_euroc_with_groundtruth(real_data, capsys):
    gt = real_data("euroc/groundtruth") / "V1_01_easy.csv"
    code, out, _ = run_cli(["info", str(real_data("euroc/V1_01_easy_micro")), "--groundtruth", str(gt)], capsys)
    assert code == 0
    assert "format        euroc" in out
    assert "frames        95 stereo frames" in out
    assert "duration      4.700 s" in out
    assert "frame rate    20.000 Hz" in out
    assert "resolution    752 x 480 px" in out
    assert "baseline      0.110" in out
    assert "intrinsics    fx=436." in out
    assert "imu           29120 samples at 200.0" in out
    assert "groundtruth   present" in out and "velocities: yes" in out
    matrix_rows = [line for line in out.splitlines() if line.strip().startswith("[")]
    assert len(matrix_rows) == 4
    T = np.array([[float(v) for v in row.strip()[1:-1].split()] for row in matrix_rows])
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


@pytest.mark.data
def test_info_kitti_frames_and_frame_selection(real_data, capsys):
    code, out, _ = run_cli(["info", str(real_data("kitti/06_frames")), "--set", "data.max_frames=2"], capsys)
    assert code == 0
    assert "format        kitti" in out and "baseline      0.537150 m" in out
    assert "imu           absent" in out
    assert "frame index   1, 12" in out and "groundtruth   present: 1101 poses" in out
    assert "subset        start=0 count=2 stride=1" in out


def test_info_synthetic_folder_without_groundtruth_velocity(tmp_path, rng, capsys):
    write_euroc(tmp_path / "sim", rng)
    code, out, _ = run_cli(["info", str(tmp_path / "sim")], capsys)
    assert code == 0 and "baseline      0.120000 m" in out and "velocities: yes" in out


@pytest.mark.parametrize(
    "make_bad, message",
    [
        (lambda p: p / "absent", "folder not found"),
        (lambda p: (p / "empty").mkdir() or p / "empty", "unknown sequence format"),
    ],
)
def test_info_bad_input_is_one_line_exit_1(tmp_path, capsys, make_bad, message):
    code, out, err = run_cli(["info", str(make_bad(tmp_path))], capsys)
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err


def test_info_bad_input_through_the_console_script(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    csv = tmp_path / "sim" / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:10] + lines[30:]) + "\n")  # a 0.1 s hole in the IMU log
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.run(
        [sys.executable, "-m", "islam_gtsam.cli", "info", str(tmp_path / "sim")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 1 and proc.stdout == ""
    assert "Traceback" not in proc.stderr
    error_lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(error_lines) == 1 and "imu0/data.csv: IMU gap of" in error_lines[0]
    assert written["imu_t_ns"].size > 30
