"""The IMU synthesizer: consistency with the spline (RK4 and GTSAM preintegration), noise statistics, yaml."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from islam_gtsam.data.sequence import ImuSamples
from islam_gtsam.data.trajectory_io import read_euroc_csv
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp, so3_log
from islam_gtsam.sim.imu_sim import (
    ImuNoise,
    NavState,
    ideal_imu,
    imu_times_ns,
    integrate_rk4,
    read_imu_yaml,
    synthesize_imu,
)
from islam_gtsam.sim.profiles import camera_preset, room_flight
from islam_gtsam.sim.spline import fit_spline


@pytest.fixture(scope="module")
def euroc_spline():
    from islam_gtsam.paths import data_root
    from tests.conftest import _require  # skips, or fails under CI, like the real_data fixture

    gt = read_euroc_csv(_require(data_root() / "euroc/groundtruth/V1_01_easy.csv"))
    keep = slice(300, 600)  # 15 s of the real V1_01 flight, with its motion
    t_s = (gt.t_ns[keep] - gt.t_ns[keep][0]) * 1e-9
    return fit_spline(t_s, gt.T_world_body[keep], 0.05)


def _state(spline, t):
    s = spline.sample(np.array([t]))
    return s, NavState(s.R_world_body[0], s.p_world[0], s.v_world[0])


def test_noise_free_imu_reproduces_the_spline_rk4(euroc_spline):
    """Dead reckoning 10 s of noise-free IMU along the real V1_01 motion drifts < 1 cm."""
    t_ns = imu_times_ns(int(2e9), int(12e9), 200.0)
    gyro, accel = ideal_imu(euroc_spline, t_ns * 1e-9)
    assert np.abs(gyro).max() > 0.3 and np.abs(accel - accel.mean(0)).max() > 1.0  # real motion, not hover
    _, state0 = _state(euroc_spline, 2.0)
    states = integrate_rk4(ImuSamples(t_ns, gyro, accel), state0, substeps=1)
    truth = euroc_spline.sample(t_ns * 1e-9)
    drift = np.linalg.norm(np.array([s.p_world for s in states]) - truth.p_world, axis=1)
    rot = np.linalg.norm(so3_log(np.swapaxes(truth.R_world_body[-1], -1, -2) @ states[-1].R_world_body))
    assert drift.max() < 0.01, drift.max()
    assert rot < 1e-4


def test_noise_free_imu_matches_gtsam_preintegration(euroc_spline):
    """GTSAM's PreintegratedImuMeasurements (held constant per interval, so fed the interval
    midpoints) predicts the spline's end state after 10 s within 1 cm."""
    t_ns = imu_times_ns(int(2e9), int(12e9), 200.0)
    gyro, accel = ideal_imu(euroc_spline, t_ns * 1e-9)
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    for setter in (params.setGyroscopeCovariance, params.setAccelerometerCovariance, params.setIntegrationCovariance):
        setter(1e-8 * np.eye(3))
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(len(t_ns) - 1):
        pim.integrateMeasurement(
            0.5 * (accel[k] + accel[k + 1]), 0.5 * (gyro[k] + gyro[k + 1]), (t_ns[k + 1] - t_ns[k]) * 1e-9
        )
    s0, _ = _state(euroc_spline, 2.0)
    start = gtsam.NavState(gtsam.Rot3(s0.R_world_body[0]), s0.p_world[0], s0.v_world[0])
    end = pim.predict(start, gtsam.imuBias.ConstantBias())
    truth = euroc_spline.sample(np.array([12.0]))
    assert np.linalg.norm(end.position() - truth.p_world[0]) < 0.01
    assert np.linalg.norm(end.velocity() - truth.v_world[0]) < 0.005


def test_procedural_room_flight_is_consistent():
    rng = np.random.default_rng(3)
    preset = camera_preset("euroc")
    t, T = room_flight(12.0, rng, preset.T_body_cam0)
    spline = fit_spline(t, T, 0.05)
    t_ns = imu_times_ns(int(1e9), int(11e9), 200.0)
    gyro, accel = ideal_imu(spline, t_ns * 1e-9)
    _, state0 = _state(spline, 1.0)
    end = integrate_rk4(ImuSamples(t_ns, gyro, accel), state0, substeps=1)[-1]
    assert np.linalg.norm(end.p_world - spline.sample(np.array([11.0])).p_world[0]) < 0.01


def test_imu_at_rest_measures_gravity_only():
    """A body at rest, tilted: gyro 0, accelerometer R^T [0, 0, 9.81] (independent of the spline code)."""
    R = so3_exp(np.array([0.3, -0.2, 1.0]))
    t = np.linspace(0, 2, 50)
    T = np.tile(make_se3(R, np.array([1.0, 2.0, 3.0])), (50, 1, 1))
    spline = fit_spline(t, T, 0.1)
    gyro, accel = ideal_imu(spline, np.linspace(0.2, 1.8, 20))
    np.testing.assert_allclose(gyro, 0.0, atol=1e-9)
    np.testing.assert_allclose(accel, np.tile(R.T @ [0, 0, 9.81], (20, 1)), atol=1e-9)


def test_noise_statistics_follow_the_densities():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 60, 100)
    spline = fit_spline(t, np.tile(np.eye(4), (100, 1, 1)), 1.0)
    t_ns = imu_times_ns(0, int(59e9), 200.0)
    noise = ImuNoise()
    imu = synthesize_imu(spline, t_ns, 0, noise, rng, np.zeros(3), np.zeros(3))
    dt = 0.005
    white_g = imu.samples.gyro_rad_s - imu.bias_gyro
    assert np.std(white_g) == pytest.approx(noise.gyro_noise_density / np.sqrt(dt), rel=0.03)
    white_a = imu.samples.accel_m_s2 - imu.bias_acc - [0, 0, 9.81]
    assert np.std(white_a) == pytest.approx(noise.accel_noise_density / np.sqrt(dt), rel=0.03)
    assert np.std(np.diff(imu.bias_gyro, axis=0)) == pytest.approx(noise.gyro_random_walk * np.sqrt(dt), rel=0.03)
    assert np.std(np.diff(imu.bias_acc, axis=0)) == pytest.approx(noise.accel_random_walk * np.sqrt(dt), rel=0.03)


def test_seeded_imu_is_deterministic():
    t = np.linspace(0, 3, 30)
    spline = fit_spline(t, np.tile(np.eye(4), (30, 1, 1)), 0.5)
    t_ns = imu_times_ns(0, int(2e9), 200.0)
    a = synthesize_imu(spline, t_ns, 0, ImuNoise(), np.random.default_rng(7), np.zeros(3), np.zeros(3))
    b = synthesize_imu(spline, t_ns, 0, ImuNoise(), np.random.default_rng(7), np.zeros(3), np.zeros(3))
    c = synthesize_imu(spline, t_ns, 0, ImuNoise(), np.random.default_rng(8), np.zeros(3), np.zeros(3))
    np.testing.assert_array_equal(a.samples.accel_m_s2, b.samples.accel_m_s2)
    assert not np.array_equal(a.samples.accel_m_s2, c.samples.accel_m_s2)


def test_read_real_euroc_imu_yaml(real_data):
    noise = read_imu_yaml(real_data("euroc/V1_01_easy_micro/mav0/imu0/sensor.yaml"))
    assert noise == ImuNoise()  # the ADIS16448 defaults are EuRoC's values


def test_bad_imu_yaml_is_a_user_error(tmp_path):
    with pytest.raises(IslamError):
        read_imu_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "imu.yaml"
    bad.write_text("gyroscope_noise_density: 1e-4\n")
    with pytest.raises(IslamError, match="accelerometer_noise_density"):
        read_imu_yaml(bad)
