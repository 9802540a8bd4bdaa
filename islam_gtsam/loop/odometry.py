"""The odometry between two frames, with a drift covariance, for checking loop edges against it.

`Odometry(T_k_k1, valid, cfg)` chains the per-pair motions T_bk_bk+1 (the run's VO, body frame)
into T_world_bk and answers, for any frames a, b, the chained motion T_ba_bb and an isotropic
covariance of its error (rotation and translation blocks, gtsam order [omega, v]). The model
has two parts, each 1-sigma, their variances added:

- a random walk per frame pair: rotation sigma loop.odometry_sigma_rot_deg, translation sigma
  loop.odometry_sigma_trans_m; summed over the pairs of the segment; a heading random walk also
  moves the end point sideways, bounded by var_rot * L^2 / 3 (L the distance travelled);
- a systematic drift, which is what a VO really does over long segments (a scale and a heading
  bias, fully correlated along the segment): rotation sigma
  odometry_rot_drift_deg_per_m * L + odometry_rot_drift_frac * (angle turned); translation sigma
  odometry_trans_drift * L + sigma_rot * L / 2 (a constant heading-drift rate bends the end point
  by half the final heading error times L).

Isotropic blocks are frame-independent, so every query is O(1) from prefix sums (no adjoint over
the segment) and stays well conditioned however far the frames are from the origin. The model is a
deliberate over-estimate for long segments: a check against it rejects only what no plausible
drift explains, and pairwise consistency (loop.consistency) does the fine work over short
segments. A frame pair whose VO is flagged unusable contributes identity with a 1 rad / 1 m sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from islam_gtsam.config import LoopConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import compose_chain, invert_se3, so3_log

UNUSABLE_SIGMA_ROT_RAD = 1.0
UNUSABLE_SIGMA_TRANS_M = 1.0


@dataclass(frozen=True)
class Segment:
    """Chained odometry between frames a and b: T_a_b [..., 4, 4], rotation and translation variances
    [...] (isotropic: rad^2 per axis, m^2 per axis) of the right perturbation T_a_b Exp(delta)."""

    T_a_b: np.ndarray
    var_rot: np.ndarray
    var_trans: np.ndarray


class Odometry:
    """Chained odometry of N frames with the drift model of the module docstring.

    Args:
        T_k_k1: [N-1, 4, 4] motion of each frame pair (T_bk_bk+1, body frame).
        valid: [N-1] bool or None; False = the pair's motion is unusable (identity, loose).
        cfg: the loop config (odometry_* fields).
    """

    def __init__(self, T_k_k1: np.ndarray, valid: np.ndarray | None, cfg: LoopConfig):
        T_k_k1 = np.asarray(T_k_k1, dtype=np.float64)
        if T_k_k1.ndim != 3 or T_k_k1.shape[1:] != (4, 4):
            raise IslamError(f"odometry motions must be [N-1, 4, 4], got {T_k_k1.shape}")
        valid = np.ones(T_k_k1.shape[0], bool) if valid is None else np.asarray(valid, bool)
        T = T_k_k1.copy()
        T[~valid] = np.eye(4)
        self.T_world = compose_chain(np.eye(4), T)  # [N, 4, 4]
        step_m = np.linalg.norm(T[:, :3, 3], axis=1)
        step_rad = np.linalg.norm(so3_log(T[:, :3, :3]), axis=-1)
        s_rot = np.where(valid, np.radians(cfg.odometry_sigma_rot_deg), UNUSABLE_SIGMA_ROT_RAD)
        s_trans = np.where(valid, cfg.odometry_sigma_trans_m, UNUSABLE_SIGMA_TRANS_M)
        zero = np.zeros(1)
        self._dist = np.concatenate([zero, np.cumsum(step_m)])  # distance travelled to frame k
        self._turn = np.concatenate([zero, np.cumsum(step_rad)])  # angle turned to frame k
        self._var_rot = np.concatenate([zero, np.cumsum(s_rot**2)])
        self._var_trans = np.concatenate([zero, np.cumsum(s_trans**2)])
        self.trans_drift = float(cfg.odometry_trans_drift)
        self.rot_drift_per_m = float(np.radians(cfg.odometry_rot_drift_deg_per_m))
        self.rot_drift_frac = float(cfg.odometry_rot_drift_frac)

    def __len__(self) -> int:
        return int(self.T_world.shape[0])

    def segment(self, a, b) -> Segment:
        """T_a_b and its variances for frame indices a, b (ints or arrays; b < a gives the inverse)."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        if np.any((a < 0) | (b < 0) | (a >= len(self)) | (b >= len(self))):
            raise IslamError(f"odometry frames must lie in 0..{len(self) - 1}")
        T = invert_se3(self.T_world[a]) @ self.T_world[b]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        L = self._dist[hi] - self._dist[lo]
        turn = self._turn[hi] - self._turn[lo]
        var_rw_rot = self._var_rot[hi] - self._var_rot[lo]
        var_rw_trans = self._var_trans[hi] - self._var_trans[lo] + var_rw_rot * L**2 / 3.0
        sys_rot = self.rot_drift_per_m * L + self.rot_drift_frac * turn
        sys_trans = self.trans_drift * L + 0.5 * sys_rot * L
        return Segment(T, var_rw_rot + sys_rot**2, var_rw_trans + sys_trans**2)

    def distance_m(self, a, b) -> np.ndarray:
        """Distance travelled between frames a and b (odometry path length)."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        return np.abs(self._dist[b] - self._dist[a])


__all__ = ["Odometry", "Segment"]
