"""A C2 trajectory spline with analytic derivatives, for IMU synthesis and rendering.

Positions: a uniform cubic B-spline in R^3 (C2, so acceleration is continuous).
Rotations: a uniform cumulative cubic B-spline on SO(3) (Kim et al. 1995, derivatives as in
Sommer et al., "Efficient derivative computation for cumulative B-splines on Lie groups",
CVPR 2020), which is C2 on the group, so body angular rate is C1.

Segment i covers t in [t0 + i dt, t0 + (i+1) dt) and uses control points i..i+3; with n
control points the spline is valid on [t0, t0 + (n-3) dt]. Control point k sits near time
t0 + (k-1) dt.

The spline is fitted to sampled poses by linear least squares (positions) and a few
fixed-point Gauss-Newton rounds in the tangent space (rotations), with a small penalty on the
second difference of the control points that smooths motion-capture jitter. The fitted spline,
not the input samples, is the ground truth of a synthetic sequence: images, IMU and the
written ground-truth file are all sampled from it, so they agree exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp, so3_log

log = logging.getLogger(__name__)

# Uniform cubic B-spline basis: weights = _M @ [1, u, u^2, u^3].
_M = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]).T / 6.0
# Cumulative basis (row j gives B~_j): B~ = _C @ [1, u, u^2, u^3]; B~_0 = 1.
_C = np.array([[6.0, 0.0, 0.0, 0.0], [5.0, 3.0, -3.0, 1.0], [1.0, 3.0, 3.0, -2.0], [0.0, 0.0, 0.0, 1.0]]) / 6.0


def _powers(u: np.ndarray, order: int) -> np.ndarray:
    """[N] -> [N, 4]: the order-th derivative of [1, u, u^2, u^3] with respect to u."""
    one, zero = np.ones_like(u), np.zeros_like(u)
    if order == 0:
        return np.stack([one, u, u * u, u * u * u], -1)
    if order == 1:
        return np.stack([zero, one, 2 * u, 3 * u * u], -1)
    if order == 2:
        return np.stack([zero, zero, 2 * one, 6 * u], -1)
    raise ValueError(order)


@dataclass(frozen=True)
class PoseSample:
    """Spline state at query times t [N] (s): body pose, velocity, acceleration, body rate."""

    t_s: np.ndarray
    R_world_body: np.ndarray  # [N, 3, 3]
    p_world: np.ndarray  # [N, 3] body origin in world
    v_world: np.ndarray  # [N, 3]
    a_world: np.ndarray  # [N, 3] (kinematic acceleration, no gravity)
    omega_body: np.ndarray  # [N, 3] rad/s, R^T dR/dt = hat(omega_body)

    @property
    def T_world_body(self) -> np.ndarray:
        """[N, 4, 4]."""
        return make_se3(self.R_world_body, self.p_world)


@dataclass(frozen=True)
class TrajectorySpline:
    """Uniform cubic B-spline on R^3 x SO(3).

    Attributes:
        t0_s: start time of the first segment.
        dt_s: knot spacing.
        ctrl_p: [n, 3] position control points.
        ctrl_R: [n, 3, 3] rotation control points.
    """

    t0_s: float
    dt_s: float
    ctrl_p: np.ndarray
    ctrl_R: np.ndarray

    @property
    def t_end_s(self) -> float:
        return self.t0_s + (len(self.ctrl_p) - 3) * self.dt_s

    def _segment(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        span = len(self.ctrl_p) - 3
        x = (t_s - self.t0_s) / self.dt_s
        if np.any(x < -1e-9) or np.any(x > span + 1e-9):
            raise ValueError(f"query outside spline span [{self.t0_s}, {self.t_end_s}]")
        i = np.clip(np.floor(x).astype(np.int64), 0, span - 1)
        return i, x - i

    def position(self, t_s: np.ndarray, order: int = 0) -> np.ndarray:
        """Position (order 0), velocity (1) or acceleration (2) in world. [N] -> [N, 3]."""
        i, u = self._segment(t_s)
        w = _powers(u, order) @ _M.T / self.dt_s**order  # [N, 4]
        idx = i[:, None] + np.arange(4)[None, :]
        return np.einsum("nj,njk->nk", w, self.ctrl_p[idx])

    def rotation(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R_world_body [N, 3, 3] and body angular rate omega_body [N, 3] (rad/s)."""
        i, u = self._segment(t_s)
        Bt = _powers(u, 0) @ _C.T  # [N, 4]
        dBt = _powers(u, 1) @ _C.T / self.dt_s
        R = self.ctrl_R[i].copy()
        omega = np.zeros((len(i), 3))
        for j in range(1, 4):
            d = so3_log(np.swapaxes(self.ctrl_R[i + j - 1], -1, -2) @ self.ctrl_R[i + j])  # [N, 3]
            A = so3_exp(Bt[:, j : j + 1] * d)
            R = R @ A
            # Body-frame rate recursion: omega_j = A_j^T omega_{j-1} + dB~_j d_j.
            omega = np.einsum("nki,nk->ni", A, omega) + dBt[:, j : j + 1] * d
        return R, omega

    def sample(self, t_s: np.ndarray) -> PoseSample:
        """Full state at times t_s [N]."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        R, omega = self.rotation(t_s)
        return PoseSample(t_s, R, self.position(t_s, 0), self.position(t_s, 1), self.position(t_s, 2), omega)


def _basis_matrix(t_s: np.ndarray, t0_s: float, dt_s: float, n_ctrl: int) -> sp.csr_matrix:
    """Sparse [N, n_ctrl] matrix of B-spline weights at t_s.

    Positions use it directly; the rotation fit uses it as the first-order effect of
    right-perturbing every control rotation (exact when consecutive controls are close).
    """
    x = (t_s - t0_s) / dt_s
    i = np.clip(np.floor(x).astype(np.int64), 0, n_ctrl - 4)
    u = x - i
    w = _powers(u, 0) @ _M.T
    rows = np.repeat(np.arange(len(t_s)), 4)
    cols = (i[:, None] + np.arange(4)).ravel()
    return sp.csr_matrix((w.ravel(), (rows, cols)), shape=(len(t_s), n_ctrl))


def _second_difference(n: int) -> sp.csr_matrix:
    return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n)).tocsr()


def fit_spline(
    t_s: np.ndarray,
    T_world_body: np.ndarray,
    knot_spacing_s: float,
    smoothing: float = 1e-3,
    rotation_iterations: int = 6,
) -> TrajectorySpline:
    """Fit a TrajectorySpline to poses T_world_body [K, 4, 4] sampled at t_s [K] (s, increasing).

    The spline covers [t_s[0], t_s[-1]]. `smoothing` weights the second difference of the control
    points (in units of the data residual, per knot); 0 gives a pure least-squares fit.
    """
    t_s = np.asarray(t_s, dtype=np.float64)
    T_world_body = np.asarray(T_world_body, dtype=np.float64)
    if len(t_s) < 4 or T_world_body.shape != (len(t_s), 4, 4):
        raise IslamError(f"a trajectory needs at least 4 poses with times, got {len(t_s)}")
    if np.any(np.diff(t_s) <= 0):
        raise IslamError("trajectory timestamps must be strictly increasing; sort or deduplicate the file")
    if knot_spacing_s <= 0:
        raise IslamError(f"sim.knot_spacing_s must be positive, got {knot_spacing_s}")
    t0 = t_s[0]
    span = max(1, int(np.ceil((t_s[-1] - t0) / knot_spacing_s - 1e-9)))
    dt = (t_s[-1] - t0) / span  # exact fit of the span, so the last sample is inside
    n = span + 3
    B = _basis_matrix(t_s, t0, dt, n)
    D = _second_difference(n)
    # Weight the regularizer per knot relative to the data density.
    samples_per_knot = max(1.0, len(t_s) / span)
    A = B.T @ B + smoothing * samples_per_knot * (D.T @ D)
    # A tiny relative ridge only guards knots without data when smoothing = 0 (it would pull the
    # positions towards the origin, so it is kept far below any fit tolerance).
    A = (A + 1e-13 * A.diagonal().mean() * sp.eye(n)).tocsc()
    solve = spla.factorized(A)
    p = T_world_body[:, :3, 3]
    ctrl_p = np.stack([solve(B.T @ p[:, k]) for k in range(3)], 1)
    ctrl_R = _initial_rotations(t_s, T_world_body[:, :3, :3], t0, dt, n)
    R_meas = T_world_body[:, :3, :3]
    for _it in range(rotation_iterations):
        spline = TrajectorySpline(t0, dt, ctrl_p, ctrl_R)
        R_fit, _ = spline.rotation(np.clip(t_s, t0, spline.t_end_s))
        r = so3_log(np.swapaxes(R_fit, -1, -2) @ R_meas)  # [K, 3] right residuals
        # Smoothness: the change of consecutive relative control rotations, a = rel_k - rel_k-1,
        # moves by about (D delta) under right perturbations, so Gauss-Newton solves
        # (B^T B + lambda D^T D) delta = B^T r - lambda D^T a with the positions' matrix.
        rel = so3_log(np.swapaxes(ctrl_R[:-1], -1, -2) @ ctrl_R[1:])  # [n-1, 3]
        rhs = B.T @ r - smoothing * samples_per_knot * (D.T @ (rel[1:] - rel[:-1]))
        delta = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
        ctrl_R = ctrl_R @ so3_exp(delta)
        if np.max(np.abs(delta)) < 1e-10:
            break
    spline = TrajectorySpline(t0, dt, ctrl_p, ctrl_R)
    log.debug("spline fit: %d samples, %d control points, dt %.4f s", len(t_s), n, dt)
    return spline


def _initial_rotations(t_s: np.ndarray, R: np.ndarray, t0: float, dt: float, n: int) -> np.ndarray:
    """Control rotations at their nominal times t0 + (k-1) dt, from the nearest sample (slerp)."""
    t_ctrl = np.clip(t0 + (np.arange(n) - 1) * dt, t_s[0], t_s[-1])
    i1 = np.clip(np.searchsorted(t_s, t_ctrl), 1, len(t_s) - 1)
    i0 = i1 - 1
    alpha = ((t_ctrl - t_s[i0]) / (t_s[i1] - t_s[i0]))[:, None]
    rel = so3_log(np.swapaxes(R[i0], -1, -2) @ R[i1])
    return R[i0] @ so3_exp(alpha * rel)


def fit_residuals(spline: TrajectorySpline, t_s: np.ndarray, T_world_body: np.ndarray) -> dict[str, float]:
    """RMS and max position (m) and rotation (rad) difference of the spline from the samples."""
    s = spline.sample(np.clip(t_s, spline.t0_s, spline.t_end_s))
    dp = np.linalg.norm(s.p_world - T_world_body[:, :3, 3], axis=1)
    dr = np.linalg.norm(so3_log(np.swapaxes(s.R_world_body, -1, -2) @ T_world_body[:, :3, :3]), axis=1)
    return {
        "position_rms_m": float(np.sqrt(np.mean(dp**2))),
        "position_max_m": float(dp.max()),
        "rotation_rms_rad": float(np.sqrt(np.mean(dr**2))),
        "rotation_max_rad": float(dr.max()),
    }


__all__ = ["TrajectorySpline", "PoseSample", "fit_spline", "fit_residuals"]
