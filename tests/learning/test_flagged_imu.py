"""A flagged IMU interval is handled identically in the first pass, in every learning solve and in the
final after-learning solve (DESIGN.md section 8; issue 13: the learning solves used to receive the
raw numbers of flagged intervals)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.frontend.measurements import INVALID_SIGMA
from islam_gtsam.pipeline import run_sequence

CLEAN_SIM = {
    "sim.profile": "street",
    "sim.camera": "kitti",
    "sim.duration_s": 1.5,
    "sim.width_px": 160,
    "sim.height_px": 64,
    "sim.imu_noise_scale": 0.0,
    "sim.bias0_gyro_sigma": 0.0,
    "sim.bias0_acc_sigma": 0.0,
}
BAD = 4  # the frame interval whose IMU log is corrupted


@pytest.fixture(scope="module")
def corrupted_sequence(tmp_path_factory):
    import cv2
    import torch

    from islam_gtsam.sim.synth import synthesize

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    clean = synthesize(tmp_path_factory.mktemp("flagged") / "street", load_config("synthetic", CLEAN_SIM).sim, seed=5)
    seq = tmp_path_factory.mktemp("flagged") / "street_bad_imu"
    shutil.copytree(clean, seq)
    t_cam = np.loadtxt(seq / "mav0/cam0/data.csv", delimiter=",", dtype=np.int64, usecols=0, comments="#")
    imu_csv = seq / "mav0/imu0/data.csv"
    lines = imu_csv.read_text().splitlines()
    t_imu = np.array([int(ln.split(",")[0]) for ln in lines[1:]])
    i = int(np.searchsorted(t_imu, (t_cam[BAD] + t_cam[BAD + 1]) // 2)) + 1  # +1: the header line
    fields = lines[i].split(",")
    fields[1] = "100.0"  # a 100 rad/s gyro sample: far beyond frontend's plausibility bound
    lines[i] = ",".join(fields)
    imu_csv.write_text("\n".join(lines) + "\n")
    return seq


@pytest.mark.slow
@pytest.mark.parametrize("use_covariances", [False, True], ids=["weights", "covariances"])
def test_a_flagged_imu_interval_is_the_same_in_every_solve(corrupted_sequence, tmp_path, monkeypatch, use_covariances):
    from islam_gtsam.backend import solvers

    solved = []
    real_solve = solvers.solve

    def recording_solve(problem, cfg, **kwargs):
        solved.append(problem)
        return real_solve(problem, cfg, **kwargs)

    monkeypatch.setattr(solvers, "solve", recording_solve)
    # the covariances variant also keeps the learning inputs on disk (same numbers, files removed after)
    cfg = load_config(
        "smoke",
        {
            "data.image_width_px": 160,
            "data.image_height_px": 64,
            "learning.iterations": 2,
            "backend.use_covariances": use_covariances,
            "learning.input_cache": "disk" if use_covariances else "memory",
        },
    )
    result = run_sequence(corrupted_sequence, cfg, tmp_path / "run")
    if use_covariances:
        assert (tmp_path / "run/input_cache").is_dir() and not any((tmp_path / "run/input_cache").iterdir())
    assert result.learning["iterations"] == 2
    assert any("IMU: 1 of" in n for n in result.notes)
    # first pass, 2 learning iterations, after learning, and the safe step's checks (learning.safe_step)
    assert len(solved) >= 4
    first = solved[0]
    for p in solved:
        np.testing.assert_array_equal(p.dR_imu[BAD], np.eye(3))
        assert not p.dp_imu[BAD].any() and not p.dv_imu[BAD].any()
        if use_covariances:
            np.testing.assert_array_equal(p.cov_imu[BAD], np.eye(9) * INVALID_SIGMA**2)
        else:
            assert p.cov_imu is None
        # the other intervals carry real (finite, moving) numbers
        others = np.delete(np.arange(p.num_frames - 1), BAD)
        assert np.isfinite(p.dR_imu).all() and np.abs(p.dp_imu[others]).sum(-1).min() > 0
        np.testing.assert_allclose(p.R_world_body_dr[BAD + 1], p.R_world_body_dr[BAD])
    # iteration 0 solves the first pass's measurements (same parameters): the same problem
    it0 = solved[1]
    for f in ("dt_s", "dR_imu", "dp_imu", "dv_imu", "R_world_body_dr", "T_world_body0"):
        np.testing.assert_allclose(getattr(it0, f), getattr(first, f), rtol=1e-9, atol=1e-12, err_msg=f)
    np.testing.assert_allclose(it0.T_vo, first.T_vo, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(it0.vo_valid, first.vo_valid)
    if first.v_world0 is not None:
        np.testing.assert_array_equal(it0.v_world0, first.v_world0)
