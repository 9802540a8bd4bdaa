"""TartanAir-style relative motion error (RME).

The TartanAir tools (`tartanair_tools/evaluation`, the evaluator the iSLAM paper's TartanAir
table follows) report a "KITTI-like" error adapted to their short trajectories. Our definition,
which reproduces that evaluator:
1. Both trajectories are expressed relative to their first pose (T_0^-1 T_k).
2. With scale alignment (the default; the TartanAir evaluator's `scale=True`), the estimate's
   positions are multiplied by s = 1 / mean_k(|Δp_est,k| / |Δp_gt,k|) over the frame-to-frame
   steps whose ground-truth motion exceeds 1e-4 m (the tools' `rescale`).
3. KITTI segment errors (see `kitti_drift`) with segment lengths 5, 10, ..., 40 m and EVERY frame
   as a first frame (step 1).
4. Per segment length, the mean of t_err / L and of r_err / L; then the mean over the lengths
   that have segments (not over all segments, unlike the KITTI devkit).
Reported as t_rel in percent (100 x the tools' fraction) and r_rel in deg/m (the tools' unit).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from islam_gtsam.evaluation.kitti_drift import segment_errors

TARTANAIR_LENGTHS_M = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
TARTANAIR_STEP_FRAMES = 1
_MIN_STEP_M = 1e-4


def relative_to_first(T: np.ndarray) -> np.ndarray:
    """T [N, 4, 4] -> T_0^-1 @ T_k [N, 4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    R0t = T[0, :3, :3].T
    out = np.array(T, copy=True)
    out[:, :3, :3] = R0t @ T[:, :3, :3]
    out[:, :3, 3] = (T[:, :3, 3] - T[0, :3, 3]) @ R0t.T
    return out


def tartanair_scale(T_gt: np.ndarray, T_est: np.ndarray) -> float:
    """The TartanAir tools' scale: 1 / mean(|Δp_est| / |Δp_gt|) over steps with |Δp_gt| > 1e-4 m."""
    step_gt = np.linalg.norm(np.diff(np.asarray(T_gt)[:, :3, 3], axis=0), axis=1)
    step_est = np.linalg.norm(np.diff(np.asarray(T_est)[:, :3, 3], axis=0), axis=1)
    moving = step_gt > _MIN_STEP_M
    if not moving.any():
        return 1.0
    ratio = float(np.mean(step_est[moving] / step_gt[moving]))
    return 1.0 / ratio if ratio > 0 else 1.0


def relative_motion_error(
    T_gt: np.ndarray,
    T_est: np.ndarray,
    scale_align: bool = True,
    lengths_m=TARTANAIR_LENGTHS_M,
    step_frames: int = TARTANAIR_STEP_FRAMES,
) -> dict[str, Any]:
    """TartanAir RME of associated poses T_gt, T_est [N, 4, 4] (see the module docstring).

    Returns {'t_rel_percent', 'r_rel_deg_per_m', 'scale', 'num_segments', 'per_length', ...};
    the figures are None when the trajectory is shorter than the shortest length.
    """
    gt = relative_to_first(T_gt)
    est = relative_to_first(T_est)
    scale = tartanair_scale(gt, est) if scale_align else 1.0
    est[:, :3, 3] *= scale
    seg = segment_errors(gt, est, lengths_m, step_frames)
    out: dict[str, Any] = {
        "definition": "TartanAir tools: mean over lengths of per-length means",
        "lengths_m": [float(x) for x in lengths_m],
        "step_frames": int(step_frames),
        "scale_aligned": bool(scale_align),
        "scale": float(scale),
        "num_segments": len(seg),
        "t_rel_percent": None,
        "r_rel_deg_per_m": None,
        "per_length": {},
    }
    t_means, r_means = [], []
    for length in lengths_m:
        mask = seg.length_m == float(length)
        if not mask.any():
            continue
        t_mean = float(np.mean(seg.t_err_m[mask] / length))
        r_mean = float(np.degrees(np.mean(seg.r_err_rad[mask] / length)))
        t_means.append(t_mean)
        r_means.append(r_mean)
        out["per_length"][f"{float(length):g}"] = {
            "num_segments": int(mask.sum()),
            "t_rel_percent": 100.0 * t_mean,
            "r_rel_deg_per_m": r_mean,
        }
    if t_means:
        out["t_rel_percent"] = 100.0 * float(np.mean(t_means))
        out["r_rel_deg_per_m"] = float(np.mean(r_means))
    return out
