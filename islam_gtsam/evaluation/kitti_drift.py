"""KITTI odometry drift: t_rel (%) and r_rel (deg/100 m), the devkit's definition.

The KITTI odometry devkit (evaluate_odometry.cpp) computes, for every `step_frames`-th frame
(10: one second at 10 Hz) as the first frame and every segment length L in 100, 200, ..., 800 m:
- last frame = the first frame whose ground-truth travelled distance exceeds dist[first] + L
  (segments that run past the end are skipped);
- E = (T_est[first]^-1 T_est[last])^-1 (T_gt[first]^-1 T_gt[last]), the relative-motion error;
- t_err = |translation(E)| / L and r_err = angle(E) / L, angle = acos((trace(R_E) - 1) / 2).
The reported figures are the means over all segments: t_rel = 100 * mean(t_err) in percent and
r_rel = mean(r_err) in deg/100 m. Distances come from the ground truth.

The errors depend only on relative motions, so a rigid (SE(3)) alignment does not change them;
a Sim(3) alignment does (through its scale), which is why the evaluation passes the aligned
estimate. They are computed in whatever frame the poses describe (KITTI files: cam0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10


@dataclass(frozen=True)
class SegmentErrors:
    """Per-segment relative-motion errors.

    Attributes (all [S]):
        first, last: frame indices of each segment.
        length_m: the nominal segment length L it was cut for.
        t_err_m: |translation| of the error transform (m).
        r_err_rad: rotation angle of the error transform (rad).
    """

    first: np.ndarray
    last: np.ndarray
    length_m: np.ndarray
    t_err_m: np.ndarray
    r_err_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.first.shape[0])


def trajectory_distances(T: np.ndarray) -> np.ndarray:
    """Cumulative travelled distance [N] of poses T [N, 4, 4] (dist[0] = 0)."""
    steps = np.linalg.norm(np.diff(np.asarray(T)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _relative(T: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """T[first]^-1 @ T[last] for index arrays -> [S, 4, 4]."""
    A, B = T[first], T[last]
    Rt = np.swapaxes(A[:, :3, :3], 1, 2)
    out = np.zeros_like(A)
    out[:, :3, :3] = Rt @ B[:, :3, :3]
    out[:, :3, 3] = np.einsum("sij,sj->si", Rt, B[:, :3, 3] - A[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def segment_errors(
    T_gt: np.ndarray, T_est: np.ndarray, lengths_m=KITTI_LENGTHS_M, step_frames: int = KITTI_STEP_FRAMES
) -> SegmentErrors:
    """Relative-motion errors over segments of the given ground-truth lengths (devkit rules).

    Args:
        T_gt, T_est: [N, 4, 4] associated poses (same index = same time).
        lengths_m: segment lengths in metres.
        step_frames: stride of the first frames.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    if T_gt.shape != T_est.shape or T_gt.ndim != 3 or T_gt.shape[1:] != (4, 4):
        raise ValueError(f"T_gt {T_gt.shape} and T_est {T_est.shape} must both be [N, 4, 4]")
    if step_frames < 1:
        raise ValueError(f"step_frames must be >= 1, got {step_frames}")
    dist = trajectory_distances(T_gt)
    starts = np.arange(0, T_gt.shape[0], step_frames)
    firsts, lasts, lens = [], [], []
    for length in lengths_m:
        # First index with dist > dist[first] + L (the devkit's strict inequality).
        last = np.searchsorted(dist, dist[starts] + float(length), side="right")
        keep = last < T_gt.shape[0]
        firsts.append(starts[keep])
        lasts.append(last[keep])
        lens.append(np.full(int(keep.sum()), float(length)))
    first = np.concatenate(firsts).astype(np.int64)
    last = np.concatenate(lasts).astype(np.int64)
    length_m = np.concatenate(lens)
    # Keep the devkit's order (by first frame, then by length) for anyone reading them out.
    order = np.lexsort((length_m, first))
    first, last, length_m = first[order], last[order], length_m[order]
    delta_gt = _relative(T_gt, first, last)
    delta_est = _relative(T_est, first, last)
    # E = delta_est^-1 @ delta_gt
    Rt = np.swapaxes(delta_est[:, :3, :3], 1, 2)
    R_err = Rt @ delta_gt[:, :3, :3]
    t_err = np.einsum("sij,sj->si", Rt, delta_gt[:, :3, 3] - delta_est[:, :3, 3])
    cos_angle = np.clip(0.5 * (np.trace(R_err, axis1=1, axis2=2) - 1.0), -1.0, 1.0)
    return SegmentErrors(first, last, length_m, np.linalg.norm(t_err, axis=1), np.arccos(cos_angle))


def kitti_drift(
    T_gt: np.ndarray, T_est: np.ndarray, lengths_m=KITTI_LENGTHS_M, step_frames: int = KITTI_STEP_FRAMES
) -> dict[str, Any]:
    """KITTI t_rel (%) and r_rel (deg/100 m), means over all segments, plus per-length means.

    A trajectory shorter than the shortest length has no segments: the figures are None.
    """
    seg = segment_errors(T_gt, T_est, lengths_m, step_frames)
    out: dict[str, Any] = {
        "definition": "KITTI devkit: mean over all segments",
        "lengths_m": [float(x) for x in lengths_m],
        "step_frames": int(step_frames),
        "num_segments": len(seg),
        "t_rel_percent": None,
        "r_rel_deg_per_100m": None,
        "per_length": {},
    }
    if len(seg) == 0:
        return out
    t_rel = seg.t_err_m / seg.length_m
    r_rel = seg.r_err_rad / seg.length_m
    out["t_rel_percent"] = float(100.0 * t_rel.mean())
    out["r_rel_deg_per_100m"] = float(np.degrees(r_rel.mean()) * 100.0)
    for length in lengths_m:
        mask = seg.length_m == float(length)
        if mask.any():
            out["per_length"][f"{float(length):g}"] = {
                "num_segments": int(mask.sum()),
                "t_rel_percent": float(100.0 * t_rel[mask].mean()),
                "r_rel_deg_per_100m": float(np.degrees(r_rel[mask].mean()) * 100.0),
            }
    return out
