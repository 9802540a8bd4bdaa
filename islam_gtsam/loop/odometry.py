"""The odometry between two frames, with a drift covariance, for checking loop edges against it.

`Odometry(T_k_k1, valid, cfg)` chains the per-pair motions T_bk_bk+1 (the run's VO, body frame)
into T_world_bk and answers, for any frames a, b, the chained motion T_ba_bb and the full 6x6
covariance of its error (gtsam order [omega, v], right perturbation T_a_b Exp(delta)).

The error model is a per-pair error delta_k on each motion, T_k Exp(delta_k), propagated to first
order through the chain: moved to the end of the segment, delta_k becomes
Ad(T_{k+1,b}^-1) delta_k = Ad(T_w_b)^-1 Ad(T_w_{k+1}) delta_k, so the segment's error is
delta = Ad(T_w_b)^-1 sum_{k=a}^{b-1} Ad(T_w_{k+1}) delta_k. Every sum over the segment is a
difference of prefix sums in the world frame: O(1) per query. delta_k has two parts:

- white (independent per pair): rotation sigma loop.odometry_sigma_rot_deg, translation sigma
  loop.odometry_sigma_trans_m. Through the adjoints a pair's rotation error moves the end point by
  its lever arm, the distance from that pair to the segment's END frame (not the path length: on a
  revisit the path comes back, and the lever arms stay short);
- systematic (the same unknown vector for every pair of the segment, fully correlated: what makes a
  VO drift over long segments), each an independent Gaussian per axis:
  - a rotation bias per metre travelled, body frame, sigma loop.odometry_rot_drift_deg_per_m:
    delta_k = [b d_k, 0];
  - a rotation scale error, sigma loop.odometry_rot_drift_frac: delta_k = [s omega_k, 0] with
    omega_k = Log(R_k) (an angle turned there and back again cancels, as a scale error does);
  - a translation scale error, sigma loop.odometry_trans_drift: delta_k = [0, s t_k] (it moves the
    end point along the net displacement, not along the path);
  - a translation bias per metre travelled, body frame, sigma loop.odometry_trans_bias_per_m:
    delta_k = [0, c d_k] (a sideways or vertical drift while moving).

Because rotation and translation errors are propagated together, a heading drift that would move
the end point sideways also turns the end frame, so an edge whose rotation agrees with the odometry
but whose translation is metres off (a repeated texture one period further on) stays far outside
the gate, where an isotropic per-block model (translation sigma ~ heading sigma x path length)
admits it. A frame pair whose VO is flagged unusable contributes identity with a 1 rad / 1 m white
sigma. The world frame is re-centred on the trajectory's centroid for the prefix sums (the relative
poses do not depend on it, the lever arms' magnitudes stay those of the trajectory's extent).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from islam_gtsam.config import LoopConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import compose_chain, invert_se3, so3_exp, so3_log

log = logging.getLogger(__name__)

UNUSABLE_SIGMA_ROT_RAD = 1.0
UNUSABLE_SIGMA_TRANS_M = 1.0


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint [..., 6, 6] of T [..., 4, 4] in gtsam's tangent order [omega, v]: [[R, 0], [t^ R, R]]."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    hat = np.zeros(T.shape[:-2] + (3, 3))
    hat[..., 0, 1], hat[..., 0, 2], hat[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    hat[..., 1, 0], hat[..., 2, 0], hat[..., 2, 1] = t[..., 2], -t[..., 1], t[..., 0]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = hat @ R
    return out


@dataclass(frozen=True)
class Segment:
    """Chained odometry between frames a and b: T_a_b [..., 4, 4] and the covariance cov [..., 6, 6]
    (gtsam order [omega, v]) of the right perturbation T_a_b Exp(delta)."""

    T_a_b: np.ndarray
    cov: np.ndarray

    @property
    def var_rot(self) -> np.ndarray:
        """Largest rotation variance (rad^2) of any axis (the largest eigenvalue of the rotation block)."""
        return np.linalg.eigvalsh(_sym(self.cov[..., :3, :3]))[..., -1]

    @property
    def var_trans(self) -> np.ndarray:
        """Largest translation variance (m^2) of any axis (the largest eigenvalue of the translation block)."""
        return np.linalg.eigvalsh(_sym(self.cov[..., 3:, 3:]))[..., -1]


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + np.swapaxes(M, -1, -2))


class Odometry:
    """Chained odometry of N frames with the drift model of the module docstring.

    Args:
        T_k_k1: [N-1, 4, 4] motion of each frame pair (T_bk_bk+1, body frame).
        valid: [N-1] bool or None; False = the pair's motion is unusable (identity, loose).
        cfg: the loop config (odometry_* fields).
    """

    def __init__(
        self,
        T_k_k1: np.ndarray,
        valid: np.ndarray | None,
        cfg: LoopConfig,
        dt_s: np.ndarray | None = None,
        sigma_rot_deg: float | None = None,
    ):
        T_k_k1 = np.asarray(T_k_k1, dtype=np.float64)
        if T_k_k1.ndim != 3 or T_k_k1.shape[1:] != (4, 4):
            raise IslamError(f"odometry motions must be [N-1, 4, 4], got {T_k_k1.shape}")
        valid = np.ones(T_k_k1.shape[0], bool) if valid is None else np.asarray(valid, bool)
        T = T_k_k1.copy()
        T[~valid] = np.eye(4)
        self.T_world = compose_chain(np.eye(4), T)  # [N, 4, 4]
        centred = self.T_world.copy()
        centred[:, :3, 3] -= self.T_world[:, :3, 3].mean(0)
        self._Ad_inv = adjoint(invert_se3(centred))  # Ad(T_w_b)^-1 for every frame b
        A = adjoint(centred[1:])  # [N-1, 6, 6]: Ad(T_w_{k+1}) for pair k
        step_m = np.linalg.norm(T[:, :3, 3], axis=1)
        omega = so3_log(T[:, :3, :3])
        white_rot = cfg.odometry_sigma_rot_deg if sigma_rot_deg is None else sigma_rot_deg
        s_rot = np.where(valid, np.radians(white_rot), UNUSABLE_SIGMA_ROT_RAD)
        s_trans = np.where(valid, cfg.odometry_sigma_trans_m, UNUSABLE_SIGMA_TRANS_M)
        q = np.concatenate([np.repeat(s_rot[:, None] ** 2, 3, 1), np.repeat(s_trans[:, None] ** 2, 3, 1)], 1)
        white = (A * q[:, None, :]) @ np.swapaxes(A, -1, -2)  # A Q A^T, Q diagonal
        # systematic parts: J = sum_k A_k B_k, each column one unit-variance bias scaled by its sigma
        rot_per_m = np.radians(cfg.odometry_rot_drift_deg_per_m) * A[:, :, :3] * step_m[:, None, None]  # [N-1, 6, 3]
        dt = np.ones(T.shape[0]) if dt_s is None else np.asarray(dt_s, np.float64)
        rot_per_s = cfg.odometry_rot_bias_rad_per_s * np.where(valid, dt, 0.0)[:, None, None] * A[:, :, :3]
        rot_scale = cfg.odometry_rot_drift_frac * np.einsum("kij,kj->ki", A[:, :, :3], omega)[:, :, None]  # [N-1, 6, 1]
        trans_scale = cfg.odometry_trans_drift * np.einsum("kij,kj->ki", A[:, :, 3:], T[:, :3, 3])[:, :, None]
        trans_per_m = cfg.odometry_trans_bias_per_m * A[:, :, 3:] * step_m[:, None, None]  # [N-1, 6, 3]
        sys = np.concatenate([rot_per_m, rot_per_s, rot_scale, trans_scale, trans_per_m], axis=2)  # [N-1, 6, 11]
        zero6 = np.zeros((1, 6, 6))
        self._white = np.concatenate([zero6, np.cumsum(white, 0)])  # [N, 6, 6]
        self._sys = np.concatenate([np.zeros((1, 6, sys.shape[2])), np.cumsum(sys, 0)])  # [N, 6, 11]
        self._dist = np.concatenate([np.zeros(1), np.cumsum(step_m)])  # distance travelled to frame k
        self.loose: Odometry | None = None  # the gyro-rotation odometry of the image-evidence check (loop_odometry)

    def __len__(self) -> int:
        return int(self.T_world.shape[0])

    def segment(self, a, b) -> Segment:
        """T_a_b and its covariance for frame indices a, b (ints or arrays; b < a gives the inverse)."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        if np.any((a < 0) | (b < 0) | (a >= len(self)) | (b >= len(self))):
            raise IslamError(f"odometry frames must lie in 0..{len(self) - 1}")
        T = invert_se3(self.T_world[a]) @ self.T_world[b]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        Ad = self._Ad_inv[hi]  # the error expressed at the later frame
        J = Ad @ (self._sys[hi] - self._sys[lo])
        cov = Ad @ (self._white[hi] - self._white[lo]) @ np.swapaxes(Ad, -1, -2) + J @ np.swapaxes(J, -1, -2)
        # b < a: T_a_b = T_b_a^-1, whose right perturbation is -Ad(T_b_a) delta
        back = (b < a)[..., None, None]
        if np.any(back):
            Ad_ba = adjoint(invert_se3(T))  # T_b_a = T^-1
            cov = np.where(back, Ad_ba @ cov @ np.swapaxes(Ad_ba, -1, -2), cov)
        return Segment(T, _sym(cov))

    def distance_m(self, a, b) -> np.ndarray:
        """Distance travelled between frames a and b (odometry path length)."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        return np.abs(self._dist[b] - self._dist[a])


def gyro_rotation_motions(
    T_vo: np.ndarray, vo_valid: np.ndarray, dR_imu: np.ndarray, imu_valid: np.ndarray, dt_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pair motions with the gyro's rotation and the VO's translation, for the loop checks.

    The gyro's preintegrated rotation dR_imu [K, 3, 3] drifts with its bias only (its white noise is
    negligible over a loop), where a VO's rotation also drifts with the scene (tens of degrees in
    30 s on the EuRoC-like renders). The gyro bias left in dR_imu is fitted to the VO's rotations:
    b = median over the pairs usable by both of Log(R_vo^T R_imu) / dt (rad/s, body frame; the
    median resists the VO's failures), and removed, R = R_imu Exp(-b dt). What is left is the
    fit's error, a constant body-frame rate bias of the size of the VO's own rotation drift per
    second: the Odometry's loop.odometry_rot_bias_rad_per_s. Pairs the IMU cannot use keep the VO's
    rotation. Returns (motions [K, 4, 4], valid [K] = vo_valid, the fitted bias [3])."""
    T = np.array(T_vo, np.float64, copy=True)
    dt = np.asarray(dt_s, np.float64)
    ok = np.asarray(vo_valid, bool) & np.asarray(imu_valid, bool) & (dt > 0)
    if not np.any(ok):
        return T, np.asarray(vo_valid, bool), np.zeros(3)
    e = so3_log(np.swapaxes(T[ok, :3, :3], -1, -2) @ dR_imu[ok])
    bias = np.median(e / dt[ok, None], axis=0)
    R = np.asarray(dR_imu, np.float64) @ so3_exp(-bias[None] * dt[:, None])
    use = np.asarray(imu_valid, bool)
    T[use, :3, :3] = R[use]
    return T, np.asarray(vo_valid, bool), bias


def loop_odometry(
    T_vo: np.ndarray,
    vo_valid: np.ndarray | None,
    cfg: LoopConfig,
    dt_s: np.ndarray | None = None,
    dR_imu: np.ndarray | None = None,
    imu_valid: np.ndarray | None = None,
    gyro_noise_density: float | None = None,
) -> Odometry:
    """The odometry the loop checks use: the VO, or with loop.odometry_rotation 'gyro' and an IMU the
    gyro's rotation (gyro_rotation_motions) with the VO's translation, whose white rotation sigma per
    pair is then the gyro's, gyro_noise_density sqrt(dt) (the VO's loop.odometry_sigma_rot_deg otherwise).
    With the VO's rotation, loop.evidence_rescue and an IMU, the gyro's odometry rides along as `.loose`
    for the image-evidence check (detector.check_candidates)."""
    have_gyro = dR_imu is not None and dt_s is not None

    def gyro() -> Odometry:
        assert dR_imu is not None and dt_s is not None  # have_gyro
        valid = np.ones(len(T_vo), bool) if vo_valid is None else np.asarray(vo_valid, bool)
        imu_ok = np.ones(len(T_vo), bool) if imu_valid is None else np.asarray(imu_valid, bool)
        motions, valid, bias = gyro_rotation_motions(T_vo, valid, dR_imu, imu_ok, dt_s)
        white = None
        if gyro_noise_density is not None:
            white = float(np.degrees(gyro_noise_density * np.sqrt(np.median(dt_s))))
        log.info("loop: odometry with the gyro's rotation (bias fitted to the VO: %s rad/s)", np.round(bias, 5))
        return Odometry(motions, valid, cfg, dt_s=dt_s, sigma_rot_deg=white)

    if cfg.odometry_rotation == "gyro" and have_gyro:
        return gyro()
    odometry = Odometry(T_vo, vo_valid, cfg, dt_s=dt_s)
    if cfg.evidence_rescue and have_gyro:
        odometry.loose = gyro()
    return odometry


__all__ = ["Odometry", "Segment", "adjoint", "gyro_rotation_motions", "loop_odometry"]
