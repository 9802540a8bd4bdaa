"""The real ground-truth trajectories the synthetic PVGO problems are built from, and their resampling.

`load_source_groundtruth('euroc' | 'kitti')`: EuRoC V1_01 (vicon csv with velocities, 20 Hz) or
KITTI 00 (poses at 9.65 Hz with their real timestamps). KITTI odometry has no IMU and its poses
are T_world_cam0 of the first camera (x right, y down, z forward). The body here is cam0 with axes
turned to x forward, y left, z up (same origin) and the world is that frame at time 0, so gravity
is close to -z as DESIGN.md section 4 requires (KITTI's first camera is nearly level; the residual
tilt only changes the world's gravity direction, which synthesized IMU deltas use consistently).
Velocities of KITTI come from central differences of the positions over the real timestamps.
`sample_frames` takes N frames at a camera rate (a stride, else interpolation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from islam_gtsam.data.interpolate import interpolate_groundtruth
from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.data.trajectory_io import (
    read_euroc_csv,
    read_kitti_poses,
    read_kitti_times,
)
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3
from islam_gtsam.paths import data_root

Source = Literal["euroc", "kitti"]

# Real ground-truth files (relative to data_root()), both already at their camera's rate
# (V1_01 csv: 20 Hz; KITTI 00: one pose per 9.65 Hz camera frame, real timestamps).
SOURCE_FILES: dict[str, str] = {
    "euroc": "euroc/groundtruth/V1_01_easy.csv",
    "kitti": "kitti/poses/00.txt",
}
KITTI_TIMES_FILE = "kitti/poses/00_times.txt"

# Body axes (x forward, y left, z up) expressed in KITTI's cam0 axes (x right, y down, z forward).
R_CAM_FLU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def load_source_groundtruth(source: Source, root: Path | None = None) -> GroundTruth:
    """The real ground truth of `source` with velocities: EuRoC V1_01 (csv) or KITTI 00 (body = cam0 in FLU)."""
    if source not in SOURCE_FILES:
        raise IslamError(f"unknown synthetic source '{source}'; choose one of {', '.join(SOURCE_FILES)}")
    root = data_root() if root is None else Path(root)
    path = root / SOURCE_FILES[source]
    if not path.is_file():
        raise IslamError(f"ground truth {path} is absent; set ISLAM_DATA to the shared data folder")
    if source == "euroc":
        return read_euroc_groundtruth_csv(path)
    return read_kitti_groundtruth(path, root / KITTI_TIMES_FILE)


def read_euroc_groundtruth_csv(path: Path) -> GroundTruth:
    """EuRoC ground-truth csv (t_ns, p[3], q_wxyz[4], v[3], ...) -> GroundTruth with v_world."""
    gt = read_euroc_csv(path)
    if gt.v_world is None:
        raise IslamError(f"{path}: has no velocity columns; synthetic PVGO problems need EuRoC csv with velocities")
    return gt


def read_kitti_groundtruth(poses_path: Path, times_path: Path) -> GroundTruth:
    """KITTI poses (T_world_cam0, 3x4 per line) + times -> GroundTruth of the FLU body (see module doc)."""
    poses_path, times_path = Path(poses_path), Path(times_path)
    T_cw_c = read_kitti_poses(poses_path).copy()
    if not times_path.is_file():
        raise IslamError(f"timestamps {times_path} are absent; KITTI poses need their times.txt")
    t_ns = read_kitti_times(times_path)
    if t_ns.shape[0] != T_cw_c.shape[0]:
        raise IslamError(f"{times_path}: {t_ns.shape[0]} times for {T_cw_c.shape[0]} poses in {poses_path}")
    # The file prints 7 significant digits, so its rotations are orthonormal only to ~1e-6:
    # project each onto SO(3) (nearest rotation, SVD) so the truth is a proper trajectory.
    U, _, Vt = np.linalg.svd(T_cw_c[:, :3, :3])
    T_cw_c[:, :3, :3] = U @ Vt
    A = make_se3(R_CAM_FLU, np.zeros(3))  # T_cam_body
    T_world_body = invert_se3(A) @ T_cw_c @ A
    v_world = np.gradient(T_world_body[:, :3, 3], t_ns * 1e-9, axis=0)
    return GroundTruth(t_ns, T_world_body, v_world)


# ---------------------------------------------------------------- resampling
def sample_frames(
    gt: GroundTruth, num_frames: int, rate_hz: float | None = None, start_index: int = 0
) -> tuple[GroundTruth, dict]:
    """Frames at `rate_hz` from ground truth: a stride of the real samples when the rates divide
    (None = every sample, for files already at camera rate), else interpolation (slerp / linear)
    on a uniform grid. Returns (frames, how it was done)."""
    if gt.v_world is None:
        raise IslamError("the ground truth has no velocities; synthetic PVGO problems need them")
    if num_frames < 2:
        raise IslamError(f"a PVGO problem needs at least 2 frames, got {num_frames}")
    if not 0 <= start_index < len(gt) - 1:
        raise IslamError(f"start_index {start_index} is outside the {len(gt)} ground-truth samples")
    src_rate = 1e9 / float(np.median(np.diff(gt.t_ns)))
    if rate_hz is None:
        rate_hz = src_rate
    if rate_hz <= 0:
        raise IslamError(f"rate_hz must be positive, got {rate_hz}")
    stride = src_rate / rate_hz
    if abs(stride - round(stride)) < 0.02 and round(stride) >= 1:
        stride_i = int(round(stride))
        idx = np.arange(start_index, len(gt), stride_i)[:num_frames]
        if idx.shape[0] < num_frames:
            raise _too_long(num_frames, idx.shape[0], rate_hz)
        frames = GroundTruth(gt.t_ns[idx], gt.T_world_body[idx], gt.v_world[idx])
        return frames, {"resampling": f"stride {stride_i} of {src_rate:.1f} Hz samples"}
    t0 = int(gt.t_ns[min(start_index, len(gt) - 1)])
    query = t0 + np.round(np.arange(num_frames) * 1e9 / rate_hz).astype(np.int64)
    frames = interpolate_groundtruth(gt, query)
    if len(frames) < num_frames:
        raise _too_long(num_frames, len(frames), rate_hz)
    return frames, {"resampling": f"interpolated from {src_rate:.1f} Hz to {rate_hz:g} Hz"}


def _too_long(wanted: int, available: int, rate_hz: float) -> IslamError:
    return IslamError(
        f"the ground truth holds only {available} frames at {rate_hz:g} Hz, {wanted} asked; "
        f"ask for fewer frames or a higher rate_hz"
    )
