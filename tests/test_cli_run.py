"""`islam-gtsam run` and `islam-gtsam demo` through islam_gtsam.cli.main: exit codes, one-line
errors, Ctrl-C, and the demo's before/after table."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import one_line_error, run_cli, wait_for_stage


def test_missing_sequence_folder(tmp_path, capsys):
    code, _, err = run_cli(["run", str(tmp_path / "nope"), "--out", str(tmp_path / "out")], capsys)
    one_line_error(code, err, "nope", "not found")


def test_unknown_format(tmp_path, capsys):
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "readme.txt").write_text("not a sequence")
    code, _, err = run_cli(["run", str(tmp_path / "seq"), "--out", str(tmp_path / "out")], capsys)
    one_line_error(code, err, "unknown sequence format")


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--backend", "ceres"], ("backend.backend", "ceres")),
        (["--solver", "dogleg"], ("backend.solver", "dogleg")),
        (["--set", "backend.nonsense=1"], ("unknown config key", "backend.nonsense")),
        (["--set", "no-equals-sign"], ("KEY=VALUE",)),
        (["--config", "no_such_preset"], ("unknown config preset",)),
        (["--max-frames", "1"], ("at least 2",)),
        (["--iterations", "-1"], ("learning.iterations", "-1")),
        (["--set", "data.stride=0"], ("data.stride",)),
    ],
)
def test_bad_options_are_one_line(real_data, tmp_path, capsys, args, needles):
    euroc = real_data("euroc/V1_01_easy_micro")
    code, _, err = run_cli(["run", str(euroc), "--out", str(tmp_path / "out"), *args], capsys)
    one_line_error(code, err, *needles)


def test_out_is_a_file(real_data, tmp_path, capsys):
    (tmp_path / "taken").write_text("x")
    code, _, err = run_cli(["run", str(real_data("euroc/V1_01_easy_micro")), "--out", str(tmp_path / "taken")], capsys)
    one_line_error(code, err, "is a file")


def test_missing_argument_is_a_usage_error(capsys):
    code, _, err = run_cli(["run"], capsys)
    assert code == 2 and "Traceback" not in err


@pytest.mark.slow
def test_run_real_euroc(real_data, tmp_path, capsys):
    out = tmp_path / "out"
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--config",
            "smoke",
            "--max-frames",
            "8",
            "--solver",
            "window",
            "--iterations",
            "0",
        ],
        capsys,
    )
    assert code == 0
    assert "frames/s" in stdout and str(out) in stdout
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend"]["solver"] == "window" and metrics["sequence"]["num_frames"] == 8
    assert metrics["learning"]["iterations"] == 0
    assert (out / "config.yaml").read_text().count("solver: window") == 1


def test_frontend_only_writes_vo_and_imu_but_no_pvgo(real_data, tmp_path, capsys):
    out = tmp_path / "fo"
    gt = real_data("euroc/groundtruth/V1_01_easy.csv")
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--config",
            "smoke",
            "--max-frames",
            "8",
            "--frontend-only",
            "--set",
            f"data.groundtruth={gt}",
        ],
        capsys,
    )
    assert code == 0, stdout
    assert (out / "vo.tum").is_file() and (out / "imu.tum").is_file()
    assert not (out / "pvgo.tum").exists()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend"] is None and metrics["learning"]["iterations"] == 0
    assert "enabled: false" in (out / "config.yaml").read_text()
    assert "front-end only" in (out / "report.md").read_text()


@pytest.mark.slow
def test_ctrl_c_leaves_an_interrupted_folder(real_data, tmp_path):
    """A real SIGINT to a running `islam-gtsam run`: exit 130, run.json 'interrupted', no partial files."""
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "islam_gtsam.cli",
        "run",
        str(real_data("euroc/V1_01_easy_micro")),
        "--out",
        str(out),
        "--config",
        "euroc",
    ]  # 95 frames at 640 x 448: VO runs for a while
    env = dict(os.environ, OMP_NUM_THREADS="1")
    # a shell that started this test run in the background (CI, nohup, `&`) hands SIGINT down ignored,
    # and Python then never installs its Ctrl-C handler: give the child the default disposition
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        wait_for_stage(proc, out, "vo")
        assert proc.poll() is None, "the run ended before it could be interrupted"
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and run["stage"] == "vo"
    assert all((out / path).is_file() for path in run["files"].values())
    assert not list(out.rglob("*.tmp"))


DEMO_TINY = ["--set", "sim.duration_s=0.6", "--set", "data.max_frames=10", "--set", "learning.iterations=1"]


@pytest.mark.slow
def test_demo_prints_the_table_and_reuses_its_sequence(tmp_path, capsys):
    out = tmp_path / "demo"
    code, stdout, _ = run_cli(["demo", "--out", str(out), *DEMO_TINY], capsys)
    assert code == 0
    for name in ("VO", "IMU", "PVGO"):
        assert f"| {name} |" in stdout
    assert (out / "sequence" / "metadata.json").is_file() and (out / "report.md").is_file()
    png = sorted((out / "sequence" / "mav0" / "cam0" / "data").glob("*.png"))[0]
    mtime = png.stat().st_mtime_ns

    code, _, _ = run_cli(["demo", "--out", str(out), *DEMO_TINY], capsys)
    assert code == 0 and png.stat().st_mtime_ns == mtime  # not rendered again

    code, _, err = run_cli(["demo", "--out", str(out), "--set", "sim.duration_s=0.8"], capsys)
    one_line_error(code, err, "other settings")
