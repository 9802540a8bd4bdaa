"""Camera presets and procedural trajectories (room flight, street drive).

Procedural trajectories are sampled densely from smooth closed-form functions and then go
through the same spline fit as trajectory files, so every source is handled one way.
The body orientation is built so that the chosen camera looks along the motion heading:
R_world_body = R_world_heading @ R_heading_cam @ R_body_cam0^T, where the heading frame is
(x forward, y left, z up) and the nominal camera looks along heading x with image y down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp

# Camera z along heading x, camera x along heading -y (right), camera y along heading -z (down).
R_HEADING_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# EuRoC cam0 T_BS (VI-Sensor, from EuRoC's mav0/cam0/sensor.yaml), rotation re-orthonormalized.
_EUROC_T_BS = np.array(
    [
        [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
        [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
        [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _orthonormalize(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    return make_se3(R, T[:3, 3])


@dataclass(frozen=True)
class CameraPreset:
    """A rectified stereo rig: intrinsics at native size, baseline, mounting, frame rate."""

    name: str
    camera: PinholeCamera
    baseline_m: float
    T_body_cam0: np.ndarray
    rate_hz: float
    body_height_m: float  # body origin above the ground, for street worlds and drives


def camera_preset(name: str) -> CameraPreset:
    """'euroc' (752x480 rectified, 0.11 m, EuRoC T_BS) or 'kitti' (1241x376, 0.54 m)."""
    if name == "euroc":
        # EuRoC cam0's focal length and principal point, as an ideal rectified camera (square pixels).
        cam = PinholeCamera(458.654, 458.654, 367.215, 248.375, 752, 480)
        return CameraPreset("euroc", cam, 0.11, _orthonormalize(_EUROC_T_BS), 20.0, 1.3)
    if name == "kitti":
        # KITTI odometry P0 of sequences 00-02; body = vehicle/IMU frame (x forward, y left, z up),
        # camera 1.08 m ahead of and 0.72 m above the IMU (KITTI's sensor layout, approximately).
        cam = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
        return CameraPreset("kitti", cam, 0.54, make_se3(R_HEADING_CAM, np.array([1.08, 0.0, 0.72])), 10.0, 0.93)
    raise IslamError(f"unknown camera preset '{name}'; choose euroc or kitti")


def resolve_camera(
    preset: CameraPreset, width_px: int = 0, height_px: int = 0, intrinsics: tuple[float, ...] = ()
) -> PinholeCamera:
    """The preset's camera at width x height (same horizontal FOV, square pixels), or the given [fx, fy, cx, cy]."""
    w = width_px or preset.camera.width_px
    h = height_px or preset.camera.height_px
    if w < 8 or h < 8:
        raise IslamError(f"image size {w}x{h} is too small; use at least 8x8 pixels")
    if intrinsics:
        if len(intrinsics) != 4 or min(intrinsics[:2]) <= 0:
            raise IslamError(
                f"sim.intrinsics must be [fx, fy, cx, cy] with positive focal lengths, got {list(intrinsics)}"
            )
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        return PinholeCamera(fx, fy, cx, cy, w, h)
    # Keep square pixels (a rectified pair has them) and the horizontal field of view; the
    # principal point scales with the image (pixel-centre convention).
    c = preset.camera
    f = c.fx * w / c.width_px
    return PinholeCamera(f, f, (c.cx + 0.5) * w / c.width_px - 0.5, (c.cy + 0.5) * h / c.height_px - 0.5, w, h)


def body_rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray, T_body_cam0: np.ndarray) -> np.ndarray:
    """R_world_body [K, 3, 3] for heading angles [K] (rad), camera looking along the heading."""
    R_world_heading = (
        so3_exp(np.stack([np.zeros_like(yaw), np.zeros_like(yaw), yaw], 1))
        @ so3_exp(np.stack([np.zeros_like(yaw), pitch, np.zeros_like(yaw)], 1))
        @ so3_exp(np.stack([roll, np.zeros_like(yaw), np.zeros_like(yaw)], 1))
    )
    return R_world_heading @ R_HEADING_CAM @ T_body_cam0[:3, :3].T


def room_flight(
    duration_s: float, rng: np.random.Generator, T_body_cam0: np.ndarray, rate_hz: float = 100.0
) -> tuple[np.ndarray, np.ndarray]:
    """A smooth handheld/drone flight inside about 5 x 4 x 1 m, looking around.

    Returns (t_s [K], T_world_body [K, 4, 4]); the room is built around it later.
    """
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    freq = rng.uniform([0.05, 0.07, 0.1], [0.09, 0.12, 0.2])
    phase = rng.uniform(0, 2 * np.pi, 3)
    amp = np.array([2.2, 1.6, 0.35])
    p = amp * np.sin(2 * np.pi * freq * t[:, None] + phase) + np.array([0.0, 0.0, 1.4])
    # Yaw sweeps around the room; pitch and roll wobble like a hand or a small drone.
    f_yaw = rng.uniform(0.03, 0.06)
    yaw = rng.uniform(-np.pi, np.pi) + 2 * np.pi * f_yaw * t + 0.6 * np.sin(2 * np.pi * 0.11 * t + rng.uniform(0, 6))
    pitch = 0.12 * np.sin(2 * np.pi * 0.23 * t + rng.uniform(0, 6)) + 0.05
    roll = 0.08 * np.sin(2 * np.pi * 0.31 * t + rng.uniform(0, 6))
    return t, make_se3(body_rotations(yaw, pitch, roll, T_body_cam0), p)


def street_drive(
    duration_s: float, rng: np.random.Generator, T_body_cam0: np.ndarray, body_height_m: float, rate_hz: float = 100.0
) -> tuple[np.ndarray, np.ndarray]:
    """A car at 6-12 m/s on a gently curving road, heading along its velocity, with suspension sway."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    speed = 9.0 + 2.5 * np.sin(2 * np.pi * t / rng.uniform(15, 25) + rng.uniform(0, 6))
    yaw = 0.25 * np.sin(2 * np.pi * t / rng.uniform(20, 35) + rng.uniform(0, 6))
    dt = 1.0 / rate_hz
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, 0)])
    p = np.column_stack([xy, np.full(len(t), body_height_m)])
    pitch = 0.006 * np.sin(2 * np.pi * 1.3 * t + rng.uniform(0, 6))
    roll = 0.004 * np.sin(2 * np.pi * 0.9 * t + rng.uniform(0, 6))
    return t, make_se3(body_rotations(yaw, pitch, roll, T_body_cam0), p)
