"""ATE and RPE through evo: association, Umeyama alignment, error statistics.

The flow is evo's (the field's reference implementation), wrapped in small pure functions:
1. `associate`: TUM/EuRoC pairs by timestamp (`evo.core.sync.associate_trajectories`, nearest
   stamp within `max_diff_s`); pairs without timestamps (KITTI) by index.
2. `align`: Umeyama alignment of the estimate's positions onto the ground truth's — SE(3) by
   default (stereo-inertial scale is observable), Sim(3) on request, or none.
3. `ate` / `rpe`: `evo.core.metrics.APE` / `RPE` on the aligned estimate.

Poses are [N, 4, 4] float64 matrices throughout; evo objects never leave this module.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.data.trajectory_io import Trajectory
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

ALIGNMENTS = ("se3", "sim3", "none")
STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max")


@dataclass(frozen=True)
class AssociatedPair:
    """Ground truth and estimate matched pose for pose.

    Attributes:
        T_gt: [M, 4, 4] ground-truth poses.
        T_est: [M, 4, 4] estimated poses (not yet aligned).
        t_ns: [M] int64 stamps of the estimate's matched poses, or None (index association).
        method: 'timestamps' or 'index'.
        num_est: number of poses the estimate had before association.
        num_gt: number of poses the ground truth had before association.
    """

    T_gt: np.ndarray
    T_est: np.ndarray
    t_ns: np.ndarray | None
    method: str
    num_est: int
    num_gt: int

    def __len__(self) -> int:
        return int(self.T_gt.shape[0])


@dataclass(frozen=True)
class Alignment:
    """x_gt ≈ scale * R @ x_est + t, the Umeyama transform applied to the estimate."""

    method: str
    R: np.ndarray
    t: np.ndarray
    scale: float

    def apply(self, T: np.ndarray) -> np.ndarray:
        """Poses T [N, 4, 4] -> aligned poses [N, 4, 4] (positions scaled, then moved rigidly)."""
        out = np.array(T, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.R @ out[:, :3, :3]
        out[:, :3, 3] = self.scale * out[:, :3, 3] @ self.R.T + self.t
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "rotation": self.R.tolist(),
            "translation_m": self.t.tolist(),
            "scale": float(self.scale),
        }


def as_trajectory(obj: Any, name: str = "trajectory") -> Trajectory:
    """Accept a Trajectory, a GroundTruth, a (t_ns [N], T [N, 4, 4]) pair or poses [N, 4, 4].

    Non-finite poses (a diverged estimate) are an IslamError: no metric of them means anything.
    """
    traj = _as_trajectory(obj, name)
    bad = ~np.all(np.isfinite(traj.T_world_body), axis=(1, 2))
    if bad.any():
        raise IslamError(
            f"'{traj.name}' has {int(bad.sum())} non-finite poses of {len(traj)} (first at index "
            f"{int(np.flatnonzero(bad)[0])}); it diverged, so there is nothing to evaluate"
        )
    if len(traj) == 0:
        raise IslamError(f"'{traj.name}' has no poses")
    return traj


def _as_trajectory(obj: Any, name: str) -> Trajectory:
    if isinstance(obj, Trajectory):
        return obj
    if isinstance(obj, GroundTruth):
        return Trajectory(
            np.asarray(obj.T_world_body, dtype=np.float64), np.asarray(obj.t_ns, dtype=np.int64), "memory", name
        )
    if isinstance(obj, tuple) and len(obj) == 2:
        t_ns, T = obj
        T = np.asarray(T, dtype=np.float64)
        t_ns = None if t_ns is None else np.asarray(t_ns, dtype=np.int64)
        if t_ns is not None and t_ns.shape != (T.shape[0],):
            raise ValueError(f"{name}: t_ns {t_ns.shape} does not match poses {T.shape}")
        return Trajectory(T, t_ns, "memory", name)
    T = np.asarray(obj, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected poses [N, 4, 4], got {T.shape}")
    return Trajectory(T, None, "memory", name)


def _evo_trajectory(T: np.ndarray, t_ns: np.ndarray | None, name: str):
    from evo.core.trajectory import PosePath3D, PoseTrajectory3D

    poses = list(np.asarray(T, dtype=np.float64))
    if t_ns is None:
        return PosePath3D(poses_se3=poses, name=name)
    return PoseTrajectory3D(poses_se3=poses, timestamps=np.asarray(t_ns, dtype=np.float64) * 1e-9, name=name)


def associate(gt: Trajectory, est: Trajectory, max_diff_s: float = 0.01, offset_s: float = 0.0) -> AssociatedPair:
    """Match estimate poses to ground-truth poses.

    With timestamps on both sides: evo's nearest-timestamp association within `max_diff_s`
    (after adding `offset_s` to the estimate's stamps). Otherwise both must have the same
    number of poses and are paired by index (KITTI).
    """
    if gt.t_ns is not None and est.t_ns is not None:
        idx_gt, idx_est = _match_timestamps(gt.t_ns, est.t_ns, max_diff_s, offset_s)
        if idx_gt.size == 0:
            raise IslamError(
                f"no timestamps of '{est.name}' match '{gt.name}' within {max_diff_s} s; check both use the "
                "same clock and time unit, or raise --max-diff"
            )
        pair = AssociatedPair(
            gt.T_world_body[idx_gt], est.T_world_body[idx_est], est.t_ns[idx_est], "timestamps", len(est), len(gt)
        )
    else:
        if len(gt) != len(est):
            raise IslamError(
                f"'{est.name}' has {len(est)} poses and '{gt.name}' {len(gt)}, and without timestamps on both "
                "they are paired by index; give TUM files (with times) or trajectories of equal length"
            )
        pair = AssociatedPair(
            gt.T_world_body, est.T_world_body, est.t_ns if est.t_ns is not None else gt.t_ns, "index", len(est), len(gt)
        )
    log.debug("associated %d of %d estimate poses with %s (%s)", len(pair), len(est), gt.name, pair.method)
    return pair


def _match_timestamps(
    gt_ns: np.ndarray, est_ns: np.ndarray, max_diff_s: float, offset_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into gt, into est) of evo's nearest-timestamp matches.

    This is what `evo.core.sync.associate_trajectories` does (it walks the trajectory with fewer
    poses and takes the nearest stamp of the other within max_diff), called on
    `sync.matching_time_indices` directly so the indices, and with them the exact int64 stamps,
    are kept. Stamps are made relative to a common origin before the conversion to float
    seconds, so no precision is lost at epoch magnitudes (~1.4e9 s).
    """
    from evo.core import sync

    origin = min(int(gt_ns[0]), int(est_ns[0]))
    gt_s = (gt_ns - origin).astype(np.float64) * 1e-9
    est_s = (est_ns - origin).astype(np.float64) * 1e-9
    if est_s.shape[0] > gt_s.shape[0]:
        idx_gt, idx_est = sync.matching_time_indices(gt_s, est_s, max_diff_s, offset_s)
    else:
        idx_est, idx_gt = sync.matching_time_indices(est_s, gt_s, max_diff_s, -offset_s)
    return np.asarray(idx_gt, dtype=np.int64), np.asarray(idx_est, dtype=np.int64)


def align(pair: AssociatedPair, method: str = "se3") -> tuple[np.ndarray, Alignment]:
    """Umeyama-align the estimate's positions onto the ground truth's (evo's implementation).

    Returns (T_est_aligned [M, 4, 4], Alignment).
    """
    if method not in ALIGNMENTS:
        raise IslamError(f"unknown alignment '{method}'; use one of {', '.join(ALIGNMENTS)}")
    if method == "none":
        identity = Alignment("none", np.eye(3), np.zeros(3), 1.0)
        return np.array(pair.T_est, dtype=np.float64), identity
    if len(pair) < 3:
        raise IslamError(
            f"{method} alignment needs at least 3 matched poses, got {len(pair)}; "
            "use --align none or a longer trajectory"
        )
    from evo.core import geometry

    try:
        R, t, s = geometry.umeyama_alignment(
            pair.T_est[:, :3, 3].T, pair.T_gt[:, :3, 3].T, with_scale=(method == "sim3")
        )
    except geometry.GeometryException as exc:
        raise IslamError(
            f"{method} alignment failed ({exc}); the positions may be degenerate "
            "(a standing still or straight-line estimate): use --align none"
        ) from None
    alignment = Alignment(method, np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), float(s))
    return alignment.apply(pair.T_est), alignment


def _stats(metric) -> dict[str, float]:
    stats = metric.get_all_statistics()
    return {key: float(stats[key]) for key in STAT_KEYS}


def _array_stats(err: np.ndarray) -> dict[str, float]:
    """evo's statistics (population std) of an error array."""
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
    }


def ate(T_gt: np.ndarray, T_est_aligned: np.ndarray) -> tuple[dict[str, float], np.ndarray]:
    """Absolute trajectory error of positions (m) through evo's APE (translation part).

    Args:
        T_gt, T_est_aligned: [M, 4, 4] associated and aligned poses.
    Returns:
        (statistics rmse/mean/median/std/min/max, per-pose errors [M] in metres).
    """
    from evo.core import metrics

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((_evo_trajectory(T_gt, None, "gt"), _evo_trajectory(T_est_aligned, None, "est")))
    return _stats(ape), np.asarray(ape.error, dtype=np.float64)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles (deg) of R [N, 3, 3]; atan2 form, accurate near 0 and 180 degrees."""
    R = np.asarray(R, dtype=np.float64)
    sin_2 = np.linalg.norm(
        np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1), axis=1
    )
    cos_2 = np.trace(R, axis1=1, axis2=2) - 1.0
    return np.degrees(np.arctan2(sin_2, cos_2))


def ate_rotation_deg(T_gt: np.ndarray, T_est_aligned: np.ndarray) -> dict[str, float]:
    """Absolute rotation error (deg): angle of R_gt^T R_est per pose, with evo's statistics.

    On position-aligned poses this is evo_ape's `-r angle_deg -a` (tested against the CLI): for an
    estimate whose positions drift, the alignment's rotation dominates it; see
    ate_rotation_orientation_aligned_deg for the orientation drift alone.

    The same quantity as evo's APE with PoseRelation.rotation_angle_deg (tested equal), computed
    vectorized: evo's per-pose scipy conversion costs ~0.3 ms a pose (2.5 s on KITTI 00).
    """
    R_err = np.swapaxes(T_gt[:, :3, :3], 1, 2) @ T_est_aligned[:, :3, :3]
    return _array_stats(rotation_angle_deg(R_err))


def orientation_alignment(R_gt: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """The rotation R_a [3, 3] that best maps the estimate's orientations onto the ground truth's,
    R_gt_k ~ R_a R_est_k (least squares in the chordal metric: the SO(3) projection of sum_k R_gt_k R_est_k^T)."""
    M = np.einsum("kij,klj->il", np.asarray(R_gt, dtype=np.float64), np.asarray(R_est, dtype=np.float64))
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def ate_rotation_orientation_aligned_deg(T_gt: np.ndarray, T_est: np.ndarray) -> dict[str, float]:
    """Absolute rotation error (deg) after the estimate's orientations alone are aligned
    (orientation_alignment), with evo's statistics.

    `ate_rotation_deg` (evo's APE rotation_angle_deg with `-a`) measures the orientations after the
    Umeyama alignment of the *positions*: for an estimate whose positions drift (a VO or IMU dead
    reckoning metres off) that rotation is set by the position fit, not by the orientations, and the
    error can reach 170-180 deg while the orientations themselves drifted by a few degrees (EuRoC-like
    MH_04 60 s: IMU 169.6 deg after the position alignment, 1.3 deg unaligned; docs/fusion.md). This
    one is the orientation drift itself, independent of the positions and of the world frame's gauge.
    """
    R_gt, R_est = T_gt[:, :3, :3], T_est[:, :3, :3]
    R_a = orientation_alignment(R_gt, R_est)
    R_err = np.swapaxes(R_gt, 1, 2) @ (R_a @ R_est)
    return _array_stats(rotation_angle_deg(R_err))


def rpe(T_gt: np.ndarray, T_est: np.ndarray, delta_frames: int = 1, all_pairs: bool = False) -> dict[str, Any]:
    """Relative pose error through evo's RPE over pairs `delta_frames` apart.

    As `evo_rpe`: by default consecutive, non-overlapping pairs (0, d), (d, 2d), ...; with
    `all_pairs` every (i, i + d). The error of a pair is (ΔT_gt)^-1 ΔT_est, ΔT = T_i^-1 T_j.
    Returns {'delta_frames', 'all_pairs', 'num_pairs', 'translation_m': stats, 'rotation_deg': stats}.
    """
    from evo.core import metrics

    if delta_frames < 1:
        raise IslamError(f"RPE delta must be at least 1 frame, got {delta_frames}")
    if T_gt.shape[0] <= delta_frames:
        raise IslamError(
            f"RPE over {delta_frames} frames needs more than {delta_frames} matched poses, got {T_gt.shape[0]}"
        )
    metric = metrics.RPE(
        metrics.PoseRelation.translation_part, delta=delta_frames, delta_unit=metrics.Unit.frames, all_pairs=all_pairs
    )
    metric.process_data((_evo_trajectory(T_gt, None, "gt"), _evo_trajectory(T_est, None, "est")))
    # evo keeps every pair's full error transform E; its rotation angles are taken from those
    # same matrices, vectorized (evo's own per-pair scipy path costs ~0.3 ms a pair; tested equal).
    E = np.asarray(metric.E, dtype=np.float64)
    return {
        "delta_frames": int(delta_frames),
        "all_pairs": bool(all_pairs),
        "num_pairs": int(E.shape[0]),
        "translation_m": _stats(metric),
        "rotation_deg": _array_stats(rotation_angle_deg(E[:, :3, :3])),
    }


def path_length_m(T: np.ndarray) -> float:
    """Travelled distance of poses T [N, 4, 4] (sum of position steps)."""
    steps = np.diff(np.asarray(T)[:, :3, 3], axis=0)
    return float(np.linalg.norm(steps, axis=1).sum())
