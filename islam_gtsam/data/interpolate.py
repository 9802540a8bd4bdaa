"""Pose interpolation at query timestamps: linear in position, slerp in rotation."""

from __future__ import annotations

import numpy as np

from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.geometry.lie import make_se3, so3_exp, so3_log


def interpolate_poses(t_ns: np.ndarray, T: np.ndarray, query_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate poses T [K, 4, 4] at times t_ns [K] to query_ns [Q].

    Returns (T_query [Q', 4, 4], mask [Q] of the queries inside [t_ns[0], t_ns[-1]]).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    query_ns = np.asarray(query_ns, dtype=np.int64)
    inside = (query_ns >= t_ns[0]) & (query_ns <= t_ns[-1])
    q = query_ns[inside]
    i1 = np.clip(np.searchsorted(t_ns, q, side="left"), 1, len(t_ns) - 1)
    i0 = i1 - 1
    span = (t_ns[i1] - t_ns[i0]).astype(np.float64)
    alpha = np.where(span > 0, (q - t_ns[i0]) / np.where(span > 0, span, 1.0), 0.0)
    R0, R1 = T[i0, :3, :3], T[i1, :3, :3]
    dR = so3_exp(alpha[:, None] * so3_log(np.swapaxes(R0, -1, -2) @ R1))
    p = (1 - alpha)[:, None] * T[i0, :3, 3] + alpha[:, None] * T[i1, :3, 3]
    return make_se3(R0 @ dR, p), inside


def interpolate_groundtruth(gt: GroundTruth, query_ns: np.ndarray) -> GroundTruth:
    """Ground truth at query_ns (queries outside its time span are dropped)."""
    T, inside = interpolate_poses(gt.t_ns, gt.T_world_body, query_ns)
    q = np.asarray(query_ns, dtype=np.int64)[inside]

    def lerp(values: np.ndarray | None) -> np.ndarray | None:
        if values is None:
            return None
        tf = gt.t_ns.astype(np.float64)
        return np.stack([np.interp(q.astype(np.float64), tf, values[:, i]) for i in range(values.shape[1])], 1)

    return GroundTruth(q, T, lerp(gt.v_world), lerp(gt.bias_gyro), lerp(gt.bias_acc))
