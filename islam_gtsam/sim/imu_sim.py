"""IMU synthesis from a trajectory spline, the real-IMU alternative, and an RK4 check integrator.

Synthetic IMU (body = IMU frame):
    gyro_k  = omega_body(t_k) + b_g(t_k) + n_g,   n_g ~ N(0, sigma_g^2 / dt)
    accel_k = R(t_k)^T (a_world(t_k) - g) + b_a(t_k) + n_a,   n_a ~ N(0, sigma_a^2 / dt)
    b(t_k+1) = b(t_k) + sigma_bw sqrt(dt) N(0, I)
with the continuous-time densities of a Kalibr/EuRoC imu yaml (the discretization Kalibr
documents). g = [0, 0, -9.81] in the world frame (z up).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from islam_gtsam.data.sequence import GRAVITY_M_S2, ImuSamples
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import so3_exp
from islam_gtsam.sim.spline import TrajectorySpline

log = logging.getLogger(__name__)

GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (EuRoC's ADIS16448 values by default)."""

    gyro_noise_density: float = 1.6968e-4  # rad/s/sqrt(Hz)
    gyro_random_walk: float = 1.9393e-5  # rad/s^2/sqrt(Hz)
    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)

    def scaled(self, factor: float) -> "ImuNoise":
        return ImuNoise(
            *(
                factor * v
                for v in (
                    self.gyro_noise_density,
                    self.gyro_random_walk,
                    self.accel_noise_density,
                    self.accel_random_walk,
                )
            )
        )


_YAML_KEYS = (
    "gyroscope_noise_density",
    "gyroscope_random_walk",
    "accelerometer_noise_density",
    "accelerometer_random_walk",
)


def read_imu_yaml(path: str | Path) -> ImuNoise:
    """Noise densities from a Kalibr/EuRoC imu yaml (keys gyroscope_noise_density, ...)."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"IMU yaml {path} does not exist; give a Kalibr/EuRoC imu0/sensor.yaml")
    text = path.read_text()
    # EuRoC yamls start with an OpenCV '%YAML:1.0' directive that PyYAML rejects.
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError:
        raise IslamError(f"{path}: not valid YAML; fix the syntax") from None
    missing = [k for k in _YAML_KEYS if not isinstance(data.get(k), (int, float))]
    if missing:
        raise IslamError(f"{path}: IMU yaml lacks numeric {', '.join(missing)}")
    values = [float(data[k]) for k in _YAML_KEYS]
    if any(v < 0 for v in values):
        raise IslamError(f"{path}: IMU noise densities must be non-negative")
    return ImuNoise(*values)


@dataclass(frozen=True)
class SyntheticImu:
    """Synthesized IMU and the biases that went into it (ground truth)."""

    samples: ImuSamples
    bias_gyro: np.ndarray  # [M, 3]
    bias_acc: np.ndarray  # [M, 3]


def imu_times_ns(t0_ns: int, t1_ns: int, rate_hz: float) -> np.ndarray:
    """Sample times t0, t0 + 1/rate, ... <= t1 as int64 ns (on an exact integer grid)."""
    step_ns = int(round(1e9 / rate_hz))
    return np.arange(t0_ns, t1_ns + 1, step_ns, dtype=np.int64)


def ideal_imu(
    spline: TrajectorySpline, t_s: np.ndarray, gravity_world: np.ndarray = GRAVITY_WORLD
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (gyro_rad_s [M, 3], accel_m_s2 [M, 3]) at times t_s [M] (spline seconds)."""
    s = spline.sample(t_s)
    f_world = s.a_world - gravity_world
    accel = np.einsum("nji,nj->ni", s.R_world_body, f_world)  # R^T (a - g)
    return s.omega_body, accel


def synthesize_imu(
    spline: TrajectorySpline,
    t_ns: np.ndarray,
    t_origin_ns: int,
    noise: ImuNoise,
    rng: np.random.Generator,
    bias0_gyro: np.ndarray,
    bias0_acc: np.ndarray,
    gravity_world: np.ndarray = GRAVITY_WORLD,
    M_gyro: np.ndarray | None = None,
    M_acc: np.ndarray | None = None,
    time_offset_s: float = 0.0,
) -> SyntheticImu:
    """IMU at t_ns [M] (int64) with white noise and bias random walk.

    t_origin_ns is the timestamp of spline time 0. The random draws are in a fixed order
    (bias walk gyro, accel, then white noise gyro, accel), so a seed fixes the output.
    Sensor errors (a domain gap, sim/gap.py): M_gyro, M_acc [3, 3] multiply the true rate and specific
    force (scale factors on the diagonal, axis misalignment off it) before bias and noise are added;
    time_offset_s shifts the IMU's clock: the sample stamped t measures the motion at t + offset.
    """
    t_s = (t_ns - t_origin_ns) * 1e-9
    if time_offset_s:
        gyro, accel = ideal_imu(spline, t_s + time_offset_s, gravity_world)
    else:
        gyro, accel = ideal_imu(spline, t_s, gravity_world)
    if M_gyro is not None:
        gyro = gyro @ np.asarray(M_gyro, np.float64).T
    if M_acc is not None:
        accel = accel @ np.asarray(M_acc, np.float64).T
    m = len(t_ns)
    dt = np.diff(t_s, prepend=t_s[0] - (t_s[1] - t_s[0] if m > 1 else 0.005))
    walk_g = rng.standard_normal((m, 3)) * noise.gyro_random_walk * np.sqrt(dt)[:, None]
    walk_a = rng.standard_normal((m, 3)) * noise.accel_random_walk * np.sqrt(dt)[:, None]
    walk_g[0] = walk_a[0] = 0.0
    bias_g = np.asarray(bias0_gyro, dtype=np.float64) + np.cumsum(walk_g, 0)
    bias_a = np.asarray(bias0_acc, dtype=np.float64) + np.cumsum(walk_a, 0)
    white_g = rng.standard_normal((m, 3)) * noise.gyro_noise_density / np.sqrt(dt)[:, None]
    white_a = rng.standard_normal((m, 3)) * noise.accel_noise_density / np.sqrt(dt)[:, None]
    samples = ImuSamples(np.asarray(t_ns, dtype=np.int64), gyro + bias_g + white_g, accel + bias_a + white_a)
    return SyntheticImu(samples, bias_g, bias_a)


def read_real_imu_csv(path: str | Path) -> ImuSamples:
    """A EuRoC imu0/data.csv (t_ns, w_xyz, a_xyz) as ImuSamples."""
    path = Path(path)
    try:
        data = np.loadtxt(path, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
        t_ns = np.loadtxt(path, delimiter=",", comments="#", dtype=np.int64, usecols=0, ndmin=1)
    except (OSError, ValueError) as exc:
        raise IslamError(f"{path}: not a EuRoC imu0/data.csv ({exc.__class__.__name__}); check the file") from None
    if data.shape[1] != 7 or len(t_ns) < 2:
        raise IslamError(f"{path}: expected 7 columns (t_ns, w_xyz, a_xyz), got {data.shape[1]}")
    if np.any(np.diff(t_ns) <= 0):
        raise IslamError(f"{path}: IMU timestamps must be strictly increasing")
    return ImuSamples(t_ns, data[:, 1:4], data[:, 4:7])


@dataclass(frozen=True)
class NavState:
    """State of the RK4 check integrator: R_world_body [3, 3], p_world [3], v_world [3]."""

    R_world_body: np.ndarray
    p_world: np.ndarray
    v_world: np.ndarray


def integrate_rk4(
    imu: ImuSamples, state0: NavState, gravity_world: np.ndarray = GRAVITY_WORLD, substeps: int = 4
) -> list[NavState]:
    """Dead-reckon the IMU from state0 at imu.t_ns[0]; one state per sample.

    Between samples the rates are interpolated linearly; rotation uses the exponential map on
    the midpoint rate of each substep and positions/velocities RK4, so the integration error is
    far below the spline's own curvature error at 200 Hz.
    """
    t_s = imu.t_ns * 1e-9
    R, p, v = state0.R_world_body.copy(), state0.p_world.copy(), state0.v_world.copy()
    out = [NavState(R.copy(), p.copy(), v.copy())]
    for k in range(len(imu) - 1):
        dt = (t_s[k + 1] - t_s[k]) / substeps
        for j in range(substeps):
            a0, a1 = j / substeps, (j + 1) / substeps
            w = lambda a: (1 - a) * imu.gyro_rad_s[k] + a * imu.gyro_rad_s[k + 1]
            f = lambda a: (1 - a) * imu.accel_m_s2[k] + a * imu.accel_m_s2[k + 1]
            am = 0.5 * (a0 + a1)
            # Rotation at substep start, mid, end (midpoint rate; third-order accurate enough).
            R_mid = R @ so3_exp(0.5 * dt * w(0.5 * (a0 + am)))
            R_end = R @ so3_exp(dt * w(am))
            acc0 = R @ f(a0) + gravity_world
            accm = R_mid @ f(am) + gravity_world
            acc1 = R_end @ f(a1) + gravity_world
            # RK4 on (p, v) with the rotation-dependent force sampled at start / mid / end.
            k1v, k1p = acc0, v
            k2v, k2p = accm, v + 0.5 * dt * k1v
            k3v, k3p = accm, v + 0.5 * dt * k2v
            k4v, k4p = acc1, v + dt * k3v
            p = p + dt / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
            v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
            R = R_end
        out.append(NavState(R.copy(), p.copy(), v.copy()))
    return out
