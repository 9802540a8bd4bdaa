"""Issue 14's table: what a new user runs into, each case one clear line and exit 1 (or the right thing).

Read-only folders are simulated by refusing file creation under them (these machines run the tests
as root, for whom chmod does not forbid writing); disk full by an atomic writer whose writes fail
with ENOSPC. Both go through the same code the real faults take (tempfile.mkstemp / os.mkdir
raising PermissionError, a file's write raising OSError).
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.errors import IslamError
from tests.conftest import one_line_error, run_cli, wait_for_stage
from tests.data.builders import write_csv, write_euroc


@pytest.fixture
def read_only(monkeypatch):
    """read_only(folder) -> folder, in which no file or folder can be created (EACCES)."""
    roots: list[Path] = []
    real_mkstemp, real_mkdir = tempfile.mkstemp, os.mkdir

    def under(path) -> bool:
        return any(Path(os.path.abspath(path)).is_relative_to(r) for r in roots)

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and under(dir):
            raise PermissionError(errno.EACCES, "Permission denied", str(dir))
        return real_mkstemp(*args, dir=dir, **kwargs)

    def mkdir(path, *args, **kwargs):
        if under(path):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "mkdir", mkdir)

    def make(folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        roots.append(folder.resolve())
        if os.geteuid() != 0:
            folder.chmod(0o555)
        return folder

    yield make
    for root in roots:
        root.chmod(0o755)


def _fail_if_called(name):
    def fail(*args, **kwargs):
        raise AssertionError(f"{name} ran although its output folder cannot be written")

    return fail


# ---------------------------------------------------------------------------------------------- read-only
def test_run_into_a_read_only_folder_stops_before_reading(read_only, tmp_path, capsys, monkeypatch):
    seq = tmp_path / "seq"
    write_euroc(seq, np.random.default_rng(0))
    import islam_gtsam.pipeline as pipeline

    monkeypatch.setattr(pipeline, "_run", _fail_if_called("the pipeline"))
    out = read_only(tmp_path / "ro") / "out"
    code, _, err = run_cli(["run", str(seq), "--out", str(out), "--config", "smoke"], capsys)
    one_line_error(code, err, "cannot write", str(tmp_path / "ro"), "Permission denied")


def test_eval_into_a_read_only_folder(read_only, tmp_path, capsys, real_data):
    kitti = real_data("peers/kitti")
    code, _, err = run_cli(
        [
            "eval",
            str(kitti / "KITTI_00_gt.txt"),
            str(kitti / "KITTI_00_ORB.txt"),
            "-o",
            str(read_only(tmp_path / "ro")),
        ],
        capsys,
    )
    one_line_error(code, err, "cannot write", "ro", "writable --out")


def test_synth_into_a_read_only_folder(read_only, tmp_path, capsys, monkeypatch):
    import islam_gtsam.sim.synth as synth

    monkeypatch.setattr(synth, "synthesize", _fail_if_called("synthesize"))
    code, _, err = run_cli(["synth", str(read_only(tmp_path / "ro") / "seq"), "--profile", "room"], capsys)
    one_line_error(code, err, "cannot write", "Permission denied")


def test_loops_into_a_read_only_folder(read_only, tmp_path, capsys, monkeypatch, real_data):
    import islam_gtsam.loop as loop

    monkeypatch.setattr(loop, "detect_loops", _fail_if_called("loop detection"))
    code, _, err = run_cli(
        ["loops", str(real_data("euroc/V1_01_easy_loop_pairs")), "-o", str(read_only(tmp_path / "ro"))], capsys
    )
    one_line_error(code, err, "cannot write", "Permission denied")


def test_pretrain_into_a_read_only_folder(read_only, tmp_path, capsys, monkeypatch):
    import islam_gtsam.pretraining.run as pretrain

    monkeypatch.setattr(pretrain, "run_pretrain", _fail_if_called("pretraining"))
    code, _, err = run_cli(["pretrain", "--quick", "-o", str(read_only(tmp_path / "ro"))], capsys)
    one_line_error(code, err, "cannot write", "Permission denied")


# ---------------------------------------------------------------------------------------------- disk full
@pytest.fixture
def disk_full(monkeypatch):
    """disk_full(predicate): atomic writes of paths for which predicate(path) is true fail with ENOSPC
    after 100 bytes, as a full disk makes them fail."""
    import islam_gtsam.io_utils as io_utils

    real_fdopen = os.fdopen

    class Full:
        def __init__(self, handle):
            self.handle, self.written = handle, 0

        def write(self, data):
            self.written += len(data)
            if self.written > 100:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.handle.write(data)

        def __getattr__(self, name):
            return getattr(self.handle, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.close()

    def install(predicate):
        def fdopen(fd, mode="r", *args, **kwargs):
            handle = real_fdopen(fd, mode, *args, **kwargs)
            name = os.readlink(f"/proc/self/fd/{handle.fileno()}") if os.path.exists("/proc/self/fd") else ""
            return Full(handle) if predicate(name) else handle

        monkeypatch.setattr(io_utils.os, "fdopen", fdopen)

    return install


def test_atomic_writer_reports_a_full_disk_in_one_line(tmp_path, disk_full):
    import torch

    from islam_gtsam.io_utils import write_text_atomic
    from islam_gtsam.learning.checkpoint import save_checkpoint

    disk_full(lambda name: True)
    with pytest.raises(IslamError, match=r"cannot write .*big.txt: No space left on device \(disk full\?\)"):
        write_text_atomic(tmp_path / "big.txt", "x" * 1000)
    # torch.save wraps the OSError in "enforce fail at inline_container.cc"; the cause is still found
    with pytest.raises(IslamError, match=r"cannot write .*m.pt: No space left on device"):
        save_checkpoint(tmp_path / "m.pt", "posenet", {"w": torch.zeros(1000)})
    assert list(tmp_path.iterdir()) == []  # no temporary file left


def test_disk_full_during_a_run_is_one_line_and_recorded(real_data, tmp_path, capsys, disk_full):
    disk_full(lambda name: "/checkpoints/" in name)
    out = tmp_path / "out"
    code, _, err = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--config",
            "smoke",
            "--max-frames",
            "3",
            "--frontend-only",
        ],
        capsys,
    )
    line = one_line_error(code, err, "checkpoints", "No space left on device", "free space")
    assert "inline_container" not in line
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and "No space left on device" in run["error"]
    assert not list(out.rglob("*.tmp"))


def test_disk_full_during_synth_leaves_a_resumable_render(tmp_path, capsys, disk_full):
    disk_full(lambda name: name.endswith(".png.tmp") or ".png." in name)
    out = tmp_path / "seq"
    args = ["synth", str(out), "--profile", "room", "--duration-s", "0.2", "--width", "64", "--height", "48"]
    code, _, err = run_cli(args, capsys)
    one_line_error(code, err, "No space left on device", "a rerun resumes")
    assert (tmp_path / "seq.partial").is_dir() and not out.exists()


# ---------------------------------------------------------------------------------------------- calibration
def _set_yaml(path: Path, key: str, value: str) -> None:
    lines = [f"{key}: {value}" if line.startswith(f"{key}:") else line for line in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("intrinsics", "[-100.0, 100.0, 79.5, 59.5]", "focal lengths must be positive"),
        ("intrinsics", "[100.0, 100.0, 400.0, 59.5]", "principal point"),
        ("intrinsics", "[.nan, 100.0, 79.5, 59.5]", "not finite"),
    ],
)
def test_bad_intrinsics_are_rejected(tmp_path, key, value, message):
    from islam_gtsam.data.detect import open_sequence

    write_euroc(tmp_path / "s", np.random.default_rng(0))
    _set_yaml(tmp_path / "s" / "mav0" / "cam0" / "sensor.yaml", key, value)
    with pytest.raises(IslamError, match=message) as exc:
        open_sequence(tmp_path / "s")
    assert "cam0/sensor.yaml" in str(exc.value)


def test_improper_or_non_finite_extrinsics_and_implausible_baselines_are_rejected(tmp_path):
    from islam_gtsam.data.detect import open_sequence
    from tests.data.builders import write_camera_yaml

    w = write_euroc(tmp_path / "s", np.random.default_rng(0))
    cam1 = tmp_path / "s" / "mav0" / "cam1" / "sensor.yaml"
    mirror = w["T_B_cam1"].copy()
    mirror[:3, 0] *= -1  # det -1: a reflection, not a rotation
    write_camera_yaml(cam1, w["K"], (160, 120), mirror)
    with pytest.raises(IslamError, match="not a rigid transform"):
        open_sequence(tmp_path / "s")
    nan = w["T_B_cam1"].copy()
    nan[0, 3] = np.nan
    write_camera_yaml(cam1, w["K"], (160, 120), nan)
    with pytest.raises(IslamError, match="finite"):
        open_sequence(tmp_path / "s")
    far = w["T_B_cam1"].copy()
    far[:3, 3] += w["T_B_cam0"][:3, 0] * 120.0  # 120 m: a baseline in millimetres
    write_camera_yaml(cam1, w["K"], (160, 120), far)
    with pytest.raises(IslamError, match="baseline .* implausible"):
        open_sequence(tmp_path / "s")


# ---------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "key, value",
    [
        ("backend.w_vo", "-1"),
        ("backend.max_iterations", "0"),
        ("loop.ratio_test", "1.5"),
        ("data.duration_s", "-2"),
        ("backend.prior_sigma_rot", ".nan"),
    ],
)
def test_config_values_are_checked_when_resolved(key, value):
    with pytest.raises(IslamError, match=rf"'{key}' must be"):
        load_config("smoke", {key: value})


def test_bad_config_value_stops_run_before_reading(tmp_path, capsys, monkeypatch):
    import islam_gtsam.pipeline as pipeline

    monkeypatch.setattr(pipeline, "run_sequence", _fail_if_called("the pipeline"))
    seq = tmp_path / "seq"
    write_euroc(seq, np.random.default_rng(0))
    code, _, err = run_cli(["run", str(seq), "--out", str(tmp_path / "o"), "--set", "backend.w_vo=-1"], capsys)
    one_line_error(code, err, "backend.w_vo", "> 0", "-1")


def test_every_numeric_field_has_a_range():
    """A new int / float field (or tuple of them) must say its range; Literal fields check themselves."""
    import dataclasses
    import types
    import typing

    from islam_gtsam.config import RANGES, Config

    def numeric(cls, prefix=""):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            hint = hints[f.name]
            optional = [a for a in typing.get_args(hint) if a is not type(None)]
            if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(optional) == 1:
                hint = optional[0]  # float | None: None means "unset", the number still needs a range
            if dataclasses.is_dataclass(hint):
                yield from numeric(hint, f"{prefix}{f.name}.")
            elif hint in (int, float) or (
                typing.get_origin(hint) is tuple and typing.get_args(hint)[0] in (int, float)
            ):
                yield f"{prefix}{f.name}"

    keys = list(numeric(Config))
    assert len(keys) > 100 and [k for k in keys if k not in RANGES] == []
    assert set(RANGES) <= set(keys)  # no rule for a field that does not exist


# ---------------------------------------------------------------------------------------------- IMU gaps
def _euroc_with_imu_hole(root: Path, hole_after_s: float, hole_s: float) -> dict:
    w = write_euroc(root, np.random.default_rng(0), n_frames=10)
    t = w["imu_t_ns"]
    t0 = int(w["t_ns"][0]) + int(hole_after_s * 1e9)
    keep = (t < t0) | (t >= t0 + int(hole_s * 1e9))
    write_csv(root / "mav0" / "imu0" / "data.csv", "#t", t[keep], np.hstack([w["gyro"], w["accel"]])[keep])
    return w


def test_an_imu_gap_after_the_selected_frames_does_not_matter(tmp_path):
    from islam_gtsam.config import DataConfig
    from islam_gtsam.data.detect import open_sequence

    _euroc_with_imu_hole(tmp_path / "s", hole_after_s=0.27, hole_s=0.1)  # frames every 50 ms
    seq = open_sequence(tmp_path / "s", DataConfig(max_frames=5))  # frames up to 0.20 s
    assert len(seq) == 5
    with pytest.raises(IslamError, match=r"imu0/data.csv: IMU gap of 0.10\d s .* data.max_imu_gap_s=0.05"):
        open_sequence(tmp_path / "s", DataConfig(max_frames=7))  # 0.30 s: the gap lies between frames


def test_a_gap_allowed_by_max_imu_gap_still_brackets_the_last_frame(tmp_path):
    from islam_gtsam.config import DataConfig
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.imu import imu_window

    # the gap starts before the last selected frame (0.20 s) and ends 0.3 s after it, beyond the
    # window's 0.25 s margin
    _euroc_with_imu_hole(tmp_path / "s", hole_after_s=0.19, hole_s=0.31)
    seq = open_sequence(tmp_path / "s", DataConfig(max_imu_gap_s=0.5, max_frames=5))
    window = imu_window(seq)
    assert window.t_ns[0] <= seq.t_ns[0] and window.t_ns[-1] >= seq.t_ns[-1]


# ---------------------------------------------------------------------------------------------- Ctrl-C
def test_ctrl_c_during_synth_says_how_to_resume(tmp_path, capsys, monkeypatch):
    import islam_gtsam.sim.synth as synth

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(synth, "synthesize", interrupted)
    code, _, err = run_cli(["synth", str(tmp_path / "seq"), "--profile", "room"], capsys)
    assert code == 130 and "rerun the same command to resume" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------- options
def test_verbose_works_after_the_subcommand(tmp_path, capsys):
    from islam_gtsam.cli import _verbose_first

    assert _verbose_first(["config", "-v", "--fields"]) == ["-v", "config", "--fields"]
    assert _verbose_first(["eval", "a", "--", "-v"]) == ["eval", "a", "--", "-v"]
    code, out, _ = run_cli(["config", "--fields", "-v"], capsys)
    assert code == 0 and "backend.w_vo" in out


def test_eval_delta_larger_than_the_trajectory_is_said(real_data, capsys):
    kitti = real_data("peers/kitti")
    code, out, err = run_cli(
        ["eval", str(kitti / "KITTI_00_gt.txt"), str(kitti / "KITTI_00_ORB.txt"), "--delta", "100000", "--no-plots"],
        capsys,
    )
    assert code == 0 and "RPE needs more than --delta 100000 matched poses" in err
    code, _, err = run_cli(
        ["eval", str(kitti / "KITTI_00_gt.txt"), str(kitti / "KITTI_00_ORB.txt"), "--delta", "0"], capsys
    )
    one_line_error(code, err, "--delta")


def test_time_range_in_seconds_selects_frames(tmp_path):
    from islam_gtsam.config import DataConfig
    from islam_gtsam.data.detect import open_sequence

    w = write_euroc(tmp_path / "s", np.random.default_rng(0), n_frames=10)  # 20 Hz
    seq = open_sequence(tmp_path / "s", DataConfig(start_s=0.1, duration_s=0.2))
    np.testing.assert_array_equal(seq.t_ns, w["t_ns"][2:7])
    seq = open_sequence(tmp_path / "s", DataConfig(start_s=0.1, duration_s=0.2, stride=2))
    np.testing.assert_array_equal(seq.t_ns, w["t_ns"][2:7:2])
    with pytest.raises(IslamError, match="select no frame"):
        open_sequence(tmp_path / "s", DataConfig(start_s=5.0))


def test_run_options_reach_the_config(tmp_path, capsys, monkeypatch):
    """-g, --start-s, --duration-s, --topics and --overwrite, as `info -g` and the config keys."""
    import islam_gtsam.pipeline as pipeline

    seen = {}

    class Stop(Exception):
        pass

    def capture(sequence, cfg, out_dir, progress=None, overwrite=False):
        seen.update(cfg=cfg, out=out_dir, overwrite=overwrite)
        raise IslamError("captured")

    monkeypatch.setattr(pipeline, "run_sequence", capture)
    seq = tmp_path / "seq"
    write_euroc(seq, np.random.default_rng(0))
    gt = tmp_path / "gt.txt"
    gt.write_text("1000.0 0 0 0 0 0 0 1\n")
    code, _, err = run_cli(
        [
            "run",
            str(seq),
            "-g",
            str(gt),
            "--start-s",
            "0.5",
            "--duration-s",
            "2",
            "--topics",
            "imu=/imu",
            "--overwrite",
            "-v",
        ],
        capsys,
    )
    assert code == 1 and "captured" in err
    data = seen["cfg"].data
    assert (data.groundtruth, data.start_s, data.duration_s, data.rosbag_topics) == (str(gt), 0.5, 2.0, "imu=/imu")
    assert seen["overwrite"] is True and seen["out"] == Path("runs") / "seq"


def test_eval_prints_small_ate_with_significant_digits():
    from islam_gtsam.evaluation.report import evaluate, format_table

    t = np.arange(50, dtype=np.int64) * 100_000_000
    T = np.tile(np.eye(4), (50, 1, 1))
    T[:, 0, 3] = np.linspace(0, 5, 50)
    est = T.copy()
    est[::2, 1, 3] += 0.000878 * np.sqrt(2)  # RMSE of the error: 0.000878 m
    table = format_table(evaluate((t, T), {"est": (t, est)}, "none"))
    assert "0.000878" in table


@pytest.mark.slow
def test_sigkill_then_rerun_marks_the_run_killed_and_finishes(real_data, tmp_path):
    """A real SIGKILL during `run` leaves run.json 'running'; the next start sees the dead owner, marks
    it, removes the temporary files of the interrupted writes, and completes the folder."""
    import signal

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
        "smoke",
        "--max-frames",
        "4",
        "--frontend-only",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.getcwd())
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        wait_for_stage(proc, out, "vo")
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert json.loads((out / "run.json").read_text())["status"] == "running"
    stale = out / ".vo.tum.Ab3dE5g7.tmp"  # what a kill inside an atomic write leaves
    stale.write_bytes(b"")
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "stopped during stage 'vo' without finishing (killed?)" in done.stderr
    assert not stale.exists() and not list(out.rglob("*.tmp"))
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
