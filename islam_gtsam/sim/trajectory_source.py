"""Ground-truth trajectory files that drive the simulator, as body poses in a z-up world.

Files are parsed by `islam_gtsam.data.trajectory_io` (format detected from the content):
- an EuRoC/ASL folder (OUT/ or OUT/mav0) with state_groundtruth_estimate0/data.csv or gt0/data.csv,
  and its imu0/data.csv when there is one (same recording: usable with sim.real_imu);
- a EuRoC ground-truth csv: t_ns, p_xyz, q_wxyz [, v_xyz, b_w_xyz, b_a_xyz] (body = IMU frame);
- a TUM file: t_s x y z qx qy qz qw (body poses in a gravity-aligned world);
- a KITTI poses file: 12 numbers per line, T_world_cam0 row-major in KITTI's camera world
  (y down), times from a sibling times.txt / NN_times.txt or 10 Hz. Converted to body poses with
  the camera preset's T_body_cam0 in a world whose axes are the first body frame's, so z is up.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from islam_gtsam.data import trajectory_io
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceTrajectory:
    """t_ns [K] int64, T_world_body [K, 4, 4]; optional v_world, biases [K, 3]; imu_csv if recorded with one."""

    t_ns: np.ndarray
    T_world_body: np.ndarray
    format: str
    path: Path
    v_world: np.ndarray | None = None
    bias_gyro: np.ndarray | None = None
    bias_acc: np.ndarray | None = None
    imu_csv: Path | None = None


def _asl_groundtruth(folder: Path) -> tuple[Path, Path | None] | None:
    for mav in (folder, folder / "mav0"):
        for name in ("state_groundtruth_estimate0", "gt0"):
            csv = mav / name / "data.csv"
            if csv.is_file():
                imu = mav / "imu0" / "data.csv"
                return csv, (imu if imu.is_file() else None)
    return None


def load_trajectory(path: str | Path, T_body_cam0: np.ndarray) -> SourceTrajectory:
    """Read a trajectory file or ASL folder (see the module docstring)."""
    path = Path(path)
    if path.is_dir():
        found = _asl_groundtruth(path)
        if found is None:
            raise IslamError(
                f"{path}: no mav0/state_groundtruth_estimate0/data.csv or mav0/gt0/data.csv inside; "
                "give a trajectory file or an EuRoC ASL folder"
            )
        return _euroc(found[0], found[1])
    if not path.is_file():
        raise IslamError(f"trajectory {path} does not exist; give a TUM, EuRoC csv or KITTI poses file")
    fmt = trajectory_io.detect_format(path)
    if fmt == "euroc":
        imu = path.parent.parent / "imu0" / "data.csv"
        return _euroc(path, imu if imu.is_file() else None)
    if fmt == "tum":
        t_ns, T = trajectory_io.read_tum(path)
        return SourceTrajectory(t_ns, T, "tum", path)
    return _kitti(path, T_body_cam0)


def _euroc(path: Path, imu_csv: Path | None) -> SourceTrajectory:
    gt = trajectory_io.read_euroc_csv(path)
    return SourceTrajectory(gt.t_ns, gt.T_world_body, "euroc_csv", path, gt.v_world, gt.bias_gyro, gt.bias_acc, imu_csv)


def _kitti_times(path: Path, n: int) -> np.ndarray:
    stem = path.stem.split("_")[0]
    for cand in (path.with_name(f"{stem}_times.txt"), path.with_name("times.txt")):
        if cand.is_file() and cand != path:
            t_ns = trajectory_io.read_kitti_times(cand)
            if len(t_ns) == n:
                return t_ns
            log.warning("%s has %d times for %d poses; ignored", cand, len(t_ns), n)
    log.warning("%s: no matching times file; assuming 10 Hz", path)
    return np.arange(n, dtype=np.int64) * 100_000_000


def _kitti(path: Path, T_body_cam0: np.ndarray) -> SourceTrajectory:
    T_kw_cam0 = trajectory_io.read_kitti_poses(path)
    # Re-orthonormalize for the spline: KITTI's printed rotations carry ~1e-7 errors.
    U, _, Vt = np.linalg.svd(T_kw_cam0[:, :3, :3])
    T_kw_cam0 = make_se3(U @ Vt, T_kw_cam0[:, :3, 3])
    # world := KITTI's world rotated so that cam0 at frame 0 maps to body axes (z up).
    T_world_body = T_body_cam0 @ T_kw_cam0 @ invert_se3(T_body_cam0)
    return SourceTrajectory(_kitti_times(path, len(T_kw_cam0)), T_world_body, "kitti", path)
