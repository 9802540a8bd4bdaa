"""Which preintegration scheme a car needs: noise-free IMU along a real KITTI drive, against the spline's truth.

The renders' IMU is the ideal IMU of a C2 cubic B-spline fitted to the real poses (knots every 0.1 s, as
`islam-gtsam synth` makes it): its specific force is piecewise linear with a jerk of tens of m/s^3 from the
GPS/INS poses' own roughness. A zero-order hold ('euler') integrates a piecewise-linear signal with an
error of half a sample times its change over the interval; the trapezoid ('midpoint') integrates it
exactly up to the rotation's second-order terms. The kitti preset uses 'midpoint' for this
(docs/fusion.md, section "Branch kscale").
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.config import load_config
from islam_gtsam.frontend.preintegration import preintegrate
from islam_gtsam.sim.imu_sim import ideal_imu, imu_times_ns
from islam_gtsam.sim.profiles import camera_preset
from islam_gtsam.sim.spline import fit_spline
from islam_gtsam.sim.trajectory_source import load_trajectory

GRAVITY = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def kitti_drive():
    """(spline, t_cam_ns, t_imu_ns): 30 s of the real KITTI 00 drive (frames 100-400), body frame z up."""
    from islam_gtsam.paths import data_root
    from tests.conftest import _require  # skips, or fails under CI, like the real_data fixture

    src = load_trajectory(_require(data_root() / "kitti/poses/00.txt"), camera_preset("kitti").T_body_cam0)
    keep = slice(100, 400)
    t_s = (src.t_ns[keep] - src.t_ns[keep][0]) * 1e-9
    spline = fit_spline(t_s, src.T_world_body[keep], 0.1)
    t_imu = imu_times_ns(int(0.5e9), int(29.5e9), 200.0)
    t_cam = np.arange(int(1e9), int(29e9), 100_000_000, dtype=np.int64)  # 10 Hz, on the IMU grid as in synth
    return spline, t_cam, t_imu


def _dv_errors(spline, t_cam, t_imu, scheme):
    """[K, 3] body-frame Δv of `scheme` minus the spline's exact R_k^T (v_k+1 - v_k - g dt) (m/s)."""
    gyro, accel = ideal_imu(spline, t_imu * 1e-9)
    out = preintegrate(t_imu, torch.tensor(gyro), torch.tensor(accel), t_cam, scheme=scheme)
    s = spline.sample(t_cam * 1e-9)
    dt = np.diff(t_cam)[:, None] * 1e-9
    dv_world = np.diff(s.v_world, axis=0) - GRAVITY * dt
    truth = np.einsum("kji,kj->ki", s.R_world_body[:-1], dv_world)
    return out.dv.double().numpy() - truth


def test_midpoint_integrates_a_cars_specific_force_to_below_the_noise_and_euler_does_not(kitti_drive):
    spline, t_cam, t_imu = kitti_drive
    sigma_white = 2.0e-3 * np.sqrt(0.1)  # the renders' accelerometer (ADIS16448, 2e-3 m/s^2/sqrt(Hz)) per 0.1 s
    gyro, accel = ideal_imu(spline, t_imu * 1e-9)
    jerk = np.abs(np.diff(accel, axis=0)).max() * 200.0
    assert jerk > 5.0, jerk  # a real drive's spline: its specific force changes fast between samples
    rms = {s: float(np.sqrt(np.mean(_dv_errors(spline, t_cam, t_imu, s) ** 2))) for s in ("euler", "midpoint")}
    assert rms["midpoint"] < 0.2 * sigma_white, rms  # well below the sensor's own noise
    assert rms["euler"] > 2.0 * sigma_white, rms  # the zero-order hold's error dominates the noise
    assert rms["euler"] > 20 * rms["midpoint"], rms


def test_kitti_presets_integrate_with_the_midpoint_scheme():
    for preset in ("kitti", "kitti_paper"):
        assert load_config(preset).frontend.imu.preintegration_scheme == "midpoint"
