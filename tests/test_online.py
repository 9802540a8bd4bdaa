"""`islam-gtsam run --online` (islam_gtsam/online.py): the streaming run on the real EuRoC excerpt."""

from __future__ import annotations

import json

import numpy as np

from islam_gtsam.data.trajectory_io import read_tum
from tests.conftest import run_cli


def test_online_run_writes_the_batch_outputs_and_latency(real_data, tmp_path, capsys):
    out = tmp_path / "online"
    frames = []
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--online",
            "--config",
            "smoke",
            "--max-frames",
            "8",
            "--iterations",
            "2",
        ],
        capsys,
    )
    assert code == 0, stdout
    assert "online: 8 frames" in stdout and "frame latency median" in stdout
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete" and run["mode"] == "online"
    for name in ("vo.tum", "imu.tum", "pvgo.tum", "pvgo_causal.tum", "metrics.json", "report.md", "config.yaml"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend"]["solver"] == "isam2" and metrics["sequence"]["num_frames"] == 8
    online = metrics["backend"]["online"]
    assert online["frames"] == 8 and online["recoveries"] == 0
    lat = json.loads((out / "online_latency.json").read_text())
    assert len(lat["per_frame_s"]["frame"]) == 8
    assert (
        lat["latency"]["frame"]["median_ms"] > 0 and lat["isam2_update"]["max_ms"] >= lat["isam2_update"]["median_ms"]
    )
    assert any("imperative learning is not run" in n for n in metrics["notes"])
    # the causal trajectory is each frame's pose right after its own update: the last one is the
    # final estimate before settling, so both trajectories start at the same pose
    t_c, T_c = read_tum(out / "pvgo_causal.tum")
    t_f, T_f = read_tum(out / "pvgo.tum")
    np.testing.assert_array_equal(t_c, t_f)
    np.testing.assert_allclose(T_c[0], T_f[0], atol=1e-6)
    del frames


def test_online_frames_reach_the_callback(real_data, tmp_path):
    from islam_gtsam.config import load_config
    from islam_gtsam.online import run_online

    seen = []
    cfg = load_config("smoke", {"data.max_frames": 5})
    result = run_online(real_data("euroc/V1_01_easy_micro"), cfg, tmp_path / "cb", on_frame=seen.append)
    assert [f.k for f in seen] == list(range(5))
    assert seen[0].inputs is None and seen[1].inputs is not None
    np.testing.assert_allclose(seen[-1].T_world_body[:3, 3], result.trajectories["PVGO"][-1][:3, 3], atol=0.05)


def test_imu_pair_equals_the_front_end_on_the_same_window(real_data):
    """online.imu_pair preintegrates only the interval's samples: the same deltas, covariance and bias
    Jacobians as ImuFrontend.measure over the whole context window."""
    import torch

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.imu import build_imu_frontend
    from islam_gtsam.learning.checkpoint import load_models
    from islam_gtsam.online import imu_pair

    cfg = load_config("euroc", {"data.max_frames": 6})
    seq = open_sequence(real_data("euroc/V1_01_easy_micro"), cfg.data)
    models = load_models(cfg, True, [])
    fe = build_imu_frontend(cfg, models.denoiser)
    ctx = int(0.5e9)
    with torch.no_grad():
        for k in (1, 4):
            t0, t1 = int(seq.t_ns[k - 1]), int(seq.t_ns[k])
            a = imu_pair(fe, seq.imu, t0, t1, ctx)
            b = fe.measure(seq.imu.between(t0 - ctx, t1 + 1), np.array([t0, t1]))
            for name in ("dR", "dp", "dv", "cov", "bias_jac"):
                np.testing.assert_allclose(getattr(a, name).numpy(), getattr(b, name).numpy(), rtol=1e-9, atol=1e-12)
            assert bool(a.valid.all()) == bool(b.valid.all())


def test_online_run_records_a_rerun_file(real_data, tmp_path, capsys):
    import pytest

    pytest.importorskip("rerun")
    out, rrd = tmp_path / "v", tmp_path / "rec" / "run.rrd"
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--online",
            "--save-rrd",
            str(rrd),
            "--config",
            "smoke",
            "--max-frames",
            "5",
        ],
        capsys,
    )
    assert code == 0, stdout
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    assert json.loads((out / "run.json").read_text())["files"]["viewer_recording"] == str(rrd)
    lat = json.loads((out / "online_latency.json").read_text())
    assert lat["latency"]["callback"]["max_ms"] > 0  # the viewer's cost per frame is measured


def test_viewer_without_online_is_a_one_line_error(real_data, tmp_path, capsys):
    code, _, err = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(tmp_path / "x"),
            "--save-rrd",
            str(tmp_path / "r.rrd"),
            "--config",
            "smoke",
        ],
        capsys,
    )
    assert code == 1 and "add --online" in err
