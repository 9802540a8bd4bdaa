"""The one `Sequence` type every reader returns.

A Sequence holds rectified stereo frames (loaded lazily, one pair at a time), int64 nanosecond
timestamps, the pinhole intrinsics and baseline of the rectified pair, `T_body_cam0`, IMU
samples, gravity in the world frame (z up) and optional ground truth of the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of the rectified left camera (the right one shares them)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width_px: int
    height_px: int

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width_px: int, height_px: int) -> "PinholeCamera":
        """Intrinsics after resizing the image to width x height (pixel-corner convention)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return PinholeCamera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                             (self.cy + 0.5) * sy - 0.5, width_px, height_px)


@dataclass(frozen=True)
class ImuSamples:
    """IMU log of the body frame: t_ns [M] int64, gyro_rad_s [M, 3], accel_m_s2 [M, 3] (specific force)."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def rate_hz(self) -> float:
        """Median sample rate."""
        if len(self) < 2:
            return 0.0
        return float(1e9 / np.median(np.diff(self.t_ns)))

    def between(self, t0_ns: int, t1_ns: int) -> "ImuSamples":
        """Samples with t0_ns <= t < t1_ns (a half-open window, so consecutive windows tile)."""
        i0, i1 = np.searchsorted(self.t_ns, [t0_ns, t1_ns], side="left")
        return ImuSamples(self.t_ns[i0:i1], self.gyro_rad_s[i0:i1], self.accel_m_s2[i0:i1])


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of the body frame: t_ns [K], T_world_body [K, 4, 4], optional v_world [K, 3]
    and IMU biases [K, 3] where the source gives them."""

    t_ns: np.ndarray
    T_world_body: np.ndarray
    v_world: np.ndarray | None = None
    bias_gyro: np.ndarray | None = None
    bias_acc: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


StereoLoader = Callable[[int], tuple[np.ndarray, np.ndarray]]


@dataclass
class Sequence:
    """A rectified stereo(-inertial) sequence with lazy frame access.

    Attributes:
        name: human-readable name (usually the folder name).
        format: 'euroc' | 'kitti' | 'kitti_raw' | 'tartanair' (synthetic sequences read as 'euroc').
        root: the folder it was read from.
        t_ns: int64 [N] timestamps of the stereo frames.
        camera: intrinsics of the rectified pair.
        baseline_m: distance between the rectified optical centres (cam1 at +x of cam0).
        T_body_cam0: [4, 4] pose of the rectified left camera in the body (IMU) frame.
        imu: IMU samples, or None (KITTI odometry has no IMU).
        gravity_world: [3] gravity vector in the world frame (default [0, 0, -9.81]).
        groundtruth: body-frame ground truth, or None.
        metadata: free-form facts (real vs synthetic parts, source files, notes).
    """

    name: str
    format: str
    root: str
    t_ns: np.ndarray
    camera: PinholeCamera
    baseline_m: float
    T_body_cam0: np.ndarray
    load_stereo: StereoLoader = field(repr=False)
    imu: ImuSamples | None = None
    gravity_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    groundtruth: GroundTruth | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def stereo(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) grayscale uint8 images [H, W] of frame k, read now."""
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range 0..{len(self) - 1}")
        return self.load_stereo(k)

    def frames(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """Iterate (k, left, right) lazily, one pair in memory at a time."""
        for k in range(len(self)):
            left, right = self.stereo(k)
            yield k, left, right

    @property
    def duration_s(self) -> float:
        return float((self.t_ns[-1] - self.t_ns[0]) * 1e-9) if len(self) > 1 else 0.0

    @property
    def frame_rate_hz(self) -> float:
        return float(1e9 / np.median(np.diff(self.t_ns))) if len(self) > 1 else 0.0

    def subset(self, start: int = 0, count: int = 0, stride: int = 1) -> "Sequence":
        """A view on frames start, start+stride, ... (count of them, 0 = to the end)."""
        idx = np.arange(start, len(self), max(1, stride))
        if count > 0:
            idx = idx[:count]
        parent = self.load_stereo
        return Sequence(
            name=self.name, format=self.format, root=self.root, t_ns=self.t_ns[idx].copy(),
            camera=self.camera, baseline_m=self.baseline_m, T_body_cam0=self.T_body_cam0,
            load_stereo=lambda k: parent(int(idx[k])), imu=self.imu,
            gravity_world=self.gravity_world, groundtruth=self.groundtruth,
            metadata=dict(self.metadata, subset=dict(start=start, count=count, stride=stride)),
        )

    def groundtruth_at_frames(self) -> GroundTruth | None:
        """Ground truth interpolated at the frame timestamps (frames outside its span dropped)."""
        if self.groundtruth is None:
            return None
        from islam_gtsam.data.interpolate import interpolate_groundtruth

        return interpolate_groundtruth(self.groundtruth, self.t_ns)
