"""The one `Sequence` type every reader returns.

A Sequence holds rectified stereo frames (loaded lazily, one pair at a time), int64 nanosecond
timestamps, the pinhole intrinsics and baseline of the rectified pair, `T_body_cam0`, IMU
samples, gravity in the world frame (z up) and optional ground truth of the body frame.
"""

from __future__ import annotations

import contextlib
import os
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from islam_gtsam.errors import IslamError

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
        return PinholeCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width_px, height_px
        )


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
        load_left: optional loader of the left image alone, for folders where some frames lack
            their right image (the KITTI 06 excerpt); None = take it from `load_stereo`.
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
    load_left: Callable[[int], np.ndarray] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def stereo(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) grayscale uint8 images [H, W] of frame k, read now."""
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range 0..{len(self) - 1}")
        return self.load_stereo(k)

    def left(self, k: int) -> np.ndarray:
        """Rectified left grayscale uint8 image [H, W] of frame k (needs no right image)."""
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range 0..{len(self) - 1}")
        return self.load_left(k) if self.load_left is not None else self.load_stereo(k)[0]

    def frames(
        self, prefetch: int = 1, last_right: bool = True, timed: Callable[[str], Any] | None = None
    ) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
        """Iterate (k, left, right) lazily: at most 1 + prefetch pairs in memory.

        With prefetch > 0 a background thread reads (and rectifies) the next pairs while the
        caller works on the current one; OpenCV releases the GIL in imread / remap, so reading
        overlaps computing. prefetch=0 reads each pair on demand in the calling thread.
        last_right=False reads the last frame without its right image (None; the VO's pairs never
        use it). `timed(name)`, e.g. a StereoVO.timer, gives a context manager timing each read.
        """
        N = len(self)

        def read(k: int) -> tuple[np.ndarray, np.ndarray | None]:
            with timed("read + rectify") if timed is not None else contextlib.nullcontext():
                return self.stereo(k) if last_right or k < N - 1 else (self.left(k), None)

        if prefetch <= 0:
            for k in range(N):
                left, right = read(k)
                yield k, left, right
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sequence-prefetch") as pool:
            pending: deque = deque()
            next_k = 0
            try:
                for k in range(N):
                    while next_k < N and next_k <= k + prefetch:
                        pending.append(pool.submit(read, next_k))
                        next_k += 1
                    left, right = pending.popleft().result()
                    yield k, left, right
            finally:  # a consumer that stops early must not leave reads running
                for future in pending:
                    future.cancel()

    @property
    def duration_s(self) -> float:
        return float((self.t_ns[-1] - self.t_ns[0]) * 1e-9) if len(self) > 1 else 0.0

    @property
    def frame_rate_hz(self) -> float:
        return float(1e9 / np.median(np.diff(self.t_ns))) if len(self) > 1 else 0.0

    def subset(self, start: int = 0, count: int = 0, stride: int = 1) -> "Sequence":
        """A view on frames start, start+stride, ... (count of them, 0 = to the end).

        Per-frame metadata (numpy arrays of length N, e.g. 'frame_index') are sliced with it.
        """
        idx = np.arange(start, len(self), max(1, stride))
        if count > 0:
            idx = idx[:count]
        parent, parent_left = self.load_stereo, self.load_left
        return Sequence(
            name=self.name,
            format=self.format,
            root=self.root,
            t_ns=self.t_ns[idx].copy(),
            camera=self.camera,
            baseline_m=self.baseline_m,
            T_body_cam0=self.T_body_cam0,
            load_stereo=lambda k: parent(int(idx[k])),
            imu=self.imu,
            gravity_world=self.gravity_world,
            groundtruth=self.groundtruth,
            metadata=dict(
                _slice_per_frame(self.metadata, len(self), idx), subset=dict(start=start, count=count, stride=stride)
            ),
            load_left=None if parent_left is None else (lambda k: parent_left(int(idx[k]))),
        )

    def groundtruth_at_frames(self) -> GroundTruth | None:
        """Ground truth interpolated at the frame timestamps (frames outside its span dropped)."""
        if self.groundtruth is None:
            return None
        from islam_gtsam.data.interpolate import (
            interpolate_groundtruth,  # lazy: interpolate imports this module
        )

        return interpolate_groundtruth(self.groundtruth, self.t_ns)


def _slice_per_frame(metadata: dict[str, Any], n_frames: int, idx: np.ndarray) -> dict[str, Any]:
    """metadata with every per-frame array (ndarray of length n_frames) indexed by idx."""
    return {
        key: value[idx] if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n_frames else value
        for key, value in metadata.items()
    }


# ------------------------------------------------------------------ reader building blocks
# Shared by the readers (euroc, kitti, tartanair) so every one reports bad input the same way:
# one IslamError line naming the file and the problem.


def check_increasing(t_ns: np.ndarray, source: str) -> None:
    """Raise IslamError if t_ns [N] is not strictly increasing (names the file and the row)."""
    t_ns = np.asarray(t_ns)
    if t_ns.size >= 2:
        bad = np.flatnonzero(np.diff(t_ns) <= 0)
        if bad.size:
            i = int(bad[0])
            raise IslamError(
                f"{source}: timestamps are not strictly increasing at sample {i + 1} "
                f"({int(t_ns[i])} then {int(t_ns[i + 1])} ns); fix or re-export the file"
            )


def check_imu(imu: ImuSamples, max_gap_s: float, source: str, span_ns: tuple[int, int] | None = None) -> None:
    """Raise IslamError for a log that is empty, non-finite, non-monotonic or has a gap > max_gap_s.

    span_ns (t_first, t_last): check gaps only where the log is used, between the last sample at or
    before t_first and the first one at or after t_last (a gap outside the frames does not matter).
    """
    if len(imu) == 0:
        raise IslamError(f"{source}: the IMU log holds no samples")
    check_increasing(imu.t_ns, source)
    finite = np.isfinite(imu.gyro_rad_s).all(axis=1) & np.isfinite(imu.accel_m_s2).all(axis=1)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise IslamError(f"{source}: IMU sample {i} (t={int(imu.t_ns[i])} ns) is not finite")
    if len(imu) >= 2 and max_gap_s > 0:
        i0, i1 = 0, len(imu)
        if span_ns is not None:
            i0 = max(0, int(np.searchsorted(imu.t_ns, span_ns[0], side="right")) - 1)
            i1 = min(len(imu), int(np.searchsorted(imu.t_ns, span_ns[1], side="left")) + 1)
        if i1 - i0 < 2:
            return
        gaps_s = np.diff(imu.t_ns[i0:i1]) * 1e-9
        j = int(np.argmax(gaps_s))
        if gaps_s[j] > max_gap_s:
            i = j + i0
            raise IslamError(
                f"{source}: IMU gap of {gaps_s[j]:.3f} s after t={int(imu.t_ns[i])} ns exceeds "
                f"data.max_imu_gap_s={max_gap_s:g}; raise it if the log is meant to be this sparse"
            )


MIN_BASELINE_M, MAX_BASELINE_M = 1e-3, 10.0  # a stereo rig outside this range is a calibration error


def check_intrinsics(fx: float, fy: float, cx: float, cy: float, width_px: int, height_px: int, source: str) -> None:
    """Raise IslamError unless focal lengths are finite and positive and the principal point lies in the image."""
    values = np.array([fx, fy, cx, cy], dtype=np.float64)
    if not np.isfinite(values).all():
        raise IslamError(f"{source}: the intrinsics [fx, fy, cx, cy] = {values.tolist()} are not finite")
    if width_px <= 0 or height_px <= 0:
        raise IslamError(f"{source}: the image size {width_px}x{height_px} must be positive")
    if fx <= 0 or fy <= 0:
        raise IslamError(
            f"{source}: focal lengths must be positive, got fx={fx:g}, fy={fy:g} (px); fix the calibration"
        )
    if not (0 <= cx <= width_px and 0 <= cy <= height_px):
        raise IslamError(
            f"{source}: the principal point ({cx:g}, {cy:g}) lies outside the {width_px}x{height_px} "
            "image; fix the calibration (are cx, cy given in pixels of this resolution?)"
        )


def check_rigid(T: np.ndarray, name: str, source: str) -> None:
    """Raise IslamError unless T [4, 4] is finite with a proper rotation (orthonormal, det +1) and last row 0 0 0 1."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise IslamError(f"{source}: '{name}' must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise IslamError(
            f"{source}: '{name}' is not a rigid transform (its rotation is not a proper orthonormal "
            f"matrix, det {np.linalg.det(R):.4g})"
        )
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise IslamError(f"{source}: '{name}' must end with the row 0 0 0 1, got {T[3].tolist()}")


def check_calibration(sequence: "Sequence") -> None:
    """The rectified calibration every reader returns: intrinsics, T_body_cam0 and a plausible baseline."""
    c = sequence.camera
    source = sequence.root
    check_intrinsics(c.fx, c.fy, c.cx, c.cy, c.width_px, c.height_px, f"{source} (rectified camera)")
    check_rigid(sequence.T_body_cam0, "T_body_cam0", source)
    b = float(sequence.baseline_m)
    if not (np.isfinite(b) and MIN_BASELINE_M <= b <= MAX_BASELINE_M):
        raise IslamError(
            f"{source}: stereo baseline {b:g} m is implausible (expected {MIN_BASELINE_M:g}.."
            f"{MAX_BASELINE_M:g} m); check the cameras' extrinsics (metres, not millimetres?)"
        )


def list_images(folder: Path) -> list[Path]:
    """The PNG / JPEG files of an image folder, sorted by name; IslamError when absent or empty."""
    if not folder.is_dir():
        raise IslamError(f"{folder}: folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg"))
    if not files:
        raise IslamError(f"{folder}: no images")
    return files


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read one image as grayscale uint8 [H, W]; an unreadable file is an IslamError naming it."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise IslamError(f"{path}: cannot read the image (missing, truncated or not an image)")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype != np.uint8:  # 16-bit PNGs (some simulators) scaled to 8 bits
        if np.issubdtype(image.dtype, np.integer):
            top = float(np.iinfo(str(image.dtype)).max)  # an integer dtype here
            image = (image.astype(np.float32) * (255.0 / top)).round()
        image = np.clip(image, 0, 255).astype(np.uint8)
    return image
