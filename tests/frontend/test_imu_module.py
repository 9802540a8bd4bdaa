"""IMU module: real EuRoC log -> PVGOProblem arrays, plausibility flags."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.config import load_config
from islam_gtsam.data.sequence import ImuSamples
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.imu import ImuFrontend, build_imu_frontend, dead_reckon_rotations
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser


@pytest.mark.data
def test_real_euroc_log_gives_problem_arrays(real_data):
    root = real_data("euroc/V1_02_medium_40s/mav0")
    raw = np.loadtxt(root / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = ImuSamples(raw[:, 0].astype(np.int64), raw[:, 1:4], raw[:, 4:7])
    t_cam = np.arange(imu.t_ns[0] + 1_000_000, imu.t_ns[-1], 50_000_000, dtype=np.int64)[:200]
    front = build_imu_frontend(load_config(), ImuDenoiser())
    meas = front.measure(imu, t_cam)
    arrays = meas.to_problem_arrays()
    K = len(t_cam) - 1
    assert arrays["dR_imu"].shape == (K, 3, 3) and arrays["cov_imu"].shape == (K, 9, 9)
    assert arrays["dR_imu"].dtype == np.float64 and arrays["imu_valid"].all()
    # an untrained denoiser is the identity: same as no denoiser at all
    plain = ImuFrontend(None, gyro_psd=front.gyro_psd, acc_psd=front.acc_psd).measure(imu, t_cam)
    assert np.allclose(arrays["dv_imu"], plain.dv.numpy(), atol=1e-6)
    assert np.allclose(arrays["cov_imu"], plain.cov.numpy(), rtol=1e-4, atol=1e-15)
    fields = {f.name for f in dataclasses.fields(PVGOProblem)}
    problem = PVGOProblem(T_vo=np.tile(np.eye(4), (K, 1, 1)),
                          R_world_body_dr=dead_reckon_rotations(arrays["dR_imu"], np.eye(3)),
                          **{k: v for k, v in arrays.items() if k in fields})
    assert problem.num_frames == len(t_cam)
    assert np.allclose(problem.dt_s, np.diff(t_cam) * 1e-9)
    # the body holds gravity in hover: |dv| ~ 9.81 m/s^2 * dt
    speed = np.linalg.norm(arrays["dv_imu"], axis=1) / arrays["dt_s"]
    assert 8.0 < np.median(speed) < 11.5


def test_implausible_intervals_are_flagged():
    t = np.arange(0, 1_000_000_000, 5_000_000, dtype=np.int64)
    gyro = np.zeros((len(t), 3))
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    gyro[60:70] = [0.0, 0.0, 500.0]  # a corrupt burst: 500 rad/s
    acc[120:125] = [1e4, 0.0, 0.0]
    meas = ImuFrontend().measure(ImuSamples(t, gyro, acc), t[::20])
    valid = meas.valid.numpy()
    assert not valid[3] and not valid[6]
    assert valid[[0, 1, 2, 4, 5, 7, 8]].all()
    arrays = meas.to_problem_arrays()
    assert np.array_equal(arrays["imu_valid"], valid)
    assert np.allclose(arrays["dR_imu"][3], np.eye(3)) and np.allclose(arrays["dv_imu"][6], 0.0)
    assert arrays["cov_imu"][3, 0, 0] >= 1e6 and np.isfinite(arrays["cov_imu"]).all()


def test_non_finite_samples_are_flagged_and_never_leave_as_nan():
    t = np.arange(0, 500_000_000, 5_000_000, dtype=np.int64)
    gyro = np.zeros((len(t), 3))
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    acc[45] = np.nan
    meas = ImuFrontend().measure(ImuSamples(t, gyro, acc), t[::20])
    arrays = meas.to_problem_arrays()
    assert arrays["imu_valid"].tolist() == [True, True, False, True]
    assert all(np.isfinite(v).all() for v in arrays.values() if v is not None)


def test_build_from_config():
    cfg = load_config()
    model = ImuDenoiser()
    assert build_imu_frontend(cfg, model).denoiser is model
    with pytest.raises(TypeError):  # the earlier (cfg, imu_rate_hz, denoiser) form is gone
        build_imu_frontend(cfg, 200.0, model)
    front = build_imu_frontend(cfg)
    assert front.denoiser is None and front.gyro_psd == pytest.approx(cfg.frontend.gyro_noise_density**2)


def test_missing_imu_is_a_user_error():
    with pytest.raises(IslamError, match="no IMU"):
        ImuFrontend().measure(None, np.array([0, 1]))
