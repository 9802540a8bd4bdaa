"""One residual kernel per IMU constraint (DESIGN.md section 2), vectorized over M frame pairs.

numpy only. The CustomFactors of factors/pvgo.py call these with a batch of one, the batched LM
(islam_gtsam/backend/batched.py) with all pairs at once, and the torch twin
(islam_gtsam/backend/pypose_backend.py) is tested equal to them. Residuals are UNWHITENED; the
caller whitens residual and Jacobians with the factor's noise model.

States and tangents (gtsam conventions, DESIGN.md section 4):
- pose X = (R, t) with Pose3 tangent [omega, v] and retraction (R Exp(omega), t + R v): a
  Jacobian block on a pose is [M, 3, 6], rotation columns first;
- velocity V (world frame), additive: [M, 3, 3];
- bias B = gtsam.imuBias.ConstantBias, additive, tangent [acc, gyro]: [M, 3, 6].

The preintegrated deltas (dR, dp, dv; body frame k, no gravity) were computed with biases b_hat;
with a bias state b_k = b_hat + db the first-order bias-corrected deltas are (Forster et al. 2017,
eq. 44; J from frontend/preintegration.py, Preintegrated.bias_jac)

    dR(b) = dR Exp(J_R^g db_g),  dp(b) = dp + J_p^a db_a + J_p^g db_g,  dv(b) = dv + J_v^a db_a + J_v^g db_g

and the three IMU constraints of section 2 become, with R_ref = R_k (imu_frame 'graph', the state's
own rotation) or the dead-reckoned R_dr_k (a constant, imu_frame 'dead_reckoning'):

| kernel | residual | Jacobian blocks |
|---|---|---|
| imu_rot | Log(dR(b)^-1 R_k^-1 R_k+1) | X_k, X_k+1, B_k |
| tv | (t_k+1 - t_k) - (v_k dt + R_ref dp(b) + g dt^2 / 2) | X_k, X_k+1, V_k, B_k |
| dv | R_ref dv(b) + g dt - (v_k+1 - v_k) | X_k, V_k, V_k+1, B_k |

Without bias arguments (imu_bias 'none') they are exactly the paper's residuals and return no bias
block.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


# ---------------------------------------------------------------- batched SO(3)
def hat(w: np.ndarray) -> np.ndarray:
    """[..., 3] -> [..., 3, 3] skew matrices."""
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _theta(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    th2 = np.einsum("...i,...i->...", w, w)
    return np.sqrt(th2), th2


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: [M, 3] -> [M, 3, 3]."""
    th, th2 = _theta(w)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    W = hat(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """[M, 3, 3] -> [M, 3] (angle in [0, pi]); accurate near 0 and near pi."""
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.einsum("...ii->...", R) - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-7
    scale = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    out = v * scale[..., None]
    near_pi = small & (c < 0)
    if np.any(near_pi):  # axis from the symmetric part: R + I = 2 a a^T at pi
        for idx in zip(*np.nonzero(near_pi)):
            M = R[idx]
            B = 0.5 * (M + np.eye(3))
            col = int(np.argmax(np.diag(B)))
            axis = B[:, col] / np.sqrt(max(B[col, col], 1e-300))
            out[idx] = axis * th[idx]
    return out


def so3_right_jacobian(w: np.ndarray) -> np.ndarray:
    """Jr(w) with Exp(w + d) = Exp(w) Exp(Jr(w) d): [M, 3] -> [M, 3, 3]."""
    th, th2 = _theta(w)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / (ths * ths * ths))
    W = hat(w)
    return np.eye(3) - a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_right_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """Jr(w)^-1: [M, 3] -> [M, 3, 3]."""
    th, th2 = _theta(w)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    c = np.where(
        small,
        1.0 / 12.0 + th2 / 720.0,
        1.0 / (ths * ths) - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(np.where(small, 1.0, ths))),
    )
    W = hat(w)
    return np.eye(3) + 0.5 * W + c[..., None, None] * (W @ W)


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", A, x)


def _bias_delta(db: np.ndarray | None) -> np.ndarray:
    """db [M, 6], which every kernel given a bias_jac needs."""
    if db is None:
        raise ValueError("bias_jac given without db (the bias minus b_hat, [M, 6])")
    return db


def _split_bias(bias_jac: np.ndarray | None, db: np.ndarray | None, rows: slice):
    """(J [M, 3, 6] of `rows` of bias_jac [M, 9, 6], J @ db [M, 3]) or (None, 0)."""
    if bias_jac is None:
        return None, 0.0
    J = bias_jac[:, rows, :]
    return J, _mv(J, _bias_delta(db))


# ---------------------------------------------------------------- the three IMU constraints
def imu_rot(
    Ri: np.ndarray,
    Rj: np.ndarray,
    dR: np.ndarray,
    bias_jac: np.ndarray | None = None,
    db: np.ndarray | None = None,
    jacobians: bool = False,
):
    """C_IMU^R: r = Log((dR Exp(J_R^g db_g))^-1 R_i^-1 R_j) [M, 3].

    Args:
        Ri, Rj, dR: [M, 3, 3]; bias_jac: [M, 9, 6] or None; db: [M, 6] bias minus b_hat ([acc, gyro]).
    Returns:
        r, and with `jacobians` the blocks (H_Xi [M, 3, 6], H_Xj [M, 3, 6], H_B [M, 3, 6] or None).
    """
    Rc = dR
    if bias_jac is not None:
        J = bias_jac[:, 0:3, :]
        x = _mv(J, _bias_delta(db))
        Rc = dR @ so3_exp(x)
    RiT_Rj = np.swapaxes(Ri, -1, -2) @ Rj
    Rerr = np.swapaxes(Rc, -1, -2) @ RiT_Rj
    r = so3_log(Rerr)
    if not jacobians:
        return r
    m = r.shape[0]
    Jinv = so3_right_jacobian_inv(r)
    Hi = np.zeros((m, 3, 6))
    Hi[:, :, :3] = -Jinv @ np.swapaxes(RiT_Rj, -1, -2)
    Hj = np.zeros((m, 3, 6))
    Hj[:, :, :3] = Jinv
    Hb = None
    if bias_jac is not None:
        # dR Exp(x + J e) = dR Exp(x) Exp(Jr(x) J e) -> Rerr Exp(-Rerr^T Jr(x) J e)
        Hb = -Jinv @ np.swapaxes(Rerr, -1, -2) @ so3_right_jacobian(x) @ J
    return r, (Hi, Hj, Hb)


def tv(
    Ri: np.ndarray,
    ti: np.ndarray,
    Rj: np.ndarray,
    tj: np.ndarray,
    vi: np.ndarray,
    dt: np.ndarray,
    dp: np.ndarray,
    g: np.ndarray,
    R_ref: np.ndarray | None = None,
    bias_jac: np.ndarray | None = None,
    db: np.ndarray | None = None,
    jacobians: bool = False,
):
    """C_t×v: r = (t_j - t_i) - (v_i dt + R_ref dp(b) + g dt^2 / 2) [M, 3].

    Args:
        Ri, Rj [M, 3, 3], ti, tj, vi [M, 3]; dt [M]; dp [M, 3] body frame k; g [3];
        R_ref: None = the state's own R_i (imu_frame 'graph'), else [M, 3, 3] constants (dead reckoning);
        bias_jac [M, 9, 6], db [M, 6] as in imu_rot.
    Returns:
        r, and with `jacobians` (H_Xi, H_Xj [M, 3, 6], H_Vi [M, 3, 3], H_B [M, 3, 6] or None).
    """
    R = Ri if R_ref is None else R_ref
    J, corr = _split_bias(bias_jac, db, slice(3, 6))
    dt1 = dt[:, None]
    Rdp = _mv(R, dp + corr)
    r = (tj - ti) - (vi * dt1 + Rdp + 0.5 * dt1 * dt1 * g)
    if not jacobians:
        return r
    m = r.shape[0]
    Hi = np.zeros((m, 3, 6))
    if R_ref is None:
        # d(R_i Exp(w) x)/dw = -R_i [x]x = -[R_i x]x R_i, and r carries -R_i x
        Hi[:, :, :3] = hat(Rdp) @ Ri
    Hi[:, :, 3:] = -Ri
    Hj = np.zeros((m, 3, 6))
    Hj[:, :, 3:] = Rj
    Hv = -dt[:, None, None] * np.eye(3)
    Hb = None if J is None else -R @ J
    return r, (Hi, Hj, Hv, Hb)


def dv(
    Ri: np.ndarray,
    vi: np.ndarray,
    vj: np.ndarray,
    dt: np.ndarray,
    dv_body: np.ndarray,
    g: np.ndarray,
    R_ref: np.ndarray | None = None,
    bias_jac: np.ndarray | None = None,
    db: np.ndarray | None = None,
    jacobians: bool = False,
):
    """C_Δv: r = R_ref dv(b) + g dt - (v_j - v_i) [M, 3].

    Args: as tv (dv_body [M, 3] in body frame k).
    Returns:
        r, and with `jacobians` (H_Xi [M, 3, 6], H_Vi [M, 3, 3], H_Vj [M, 3, 3], H_B [M, 3, 6] or None).
    """
    R = Ri if R_ref is None else R_ref
    J, corr = _split_bias(bias_jac, db, slice(6, 9))
    Rdv = _mv(R, dv_body + corr)
    r = (Rdv + dt[:, None] * g) - (vj - vi)
    if not jacobians:
        return r
    m = r.shape[0]
    Hi = np.zeros((m, 3, 6))
    if R_ref is None:
        Hi[:, :, :3] = -hat(Rdv) @ Ri
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    Hb = None if J is None else R @ J
    return r, (Hi, eye, -eye, Hb)


def vo(Ti: np.ndarray, Tj: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """C_VO / loop (reference, no Jacobians: the graph uses BetweenFactorPose3): Log(T^-1 T_i^-1 T_j)
    [M, 6] in gtsam order [omega, v], from [M, 4, 4] matrices."""
    E = np.linalg.inv(T_meas) @ np.linalg.inv(Ti) @ Tj
    w = so3_log(E[:, :3, :3])
    # Pose3 Logmap: v = Jl(w)^-1 t = Jr(-w)^-1 t
    v = _mv(so3_right_jacobian_inv(-w), E[:, :3, 3])
    return np.concatenate([w, v], -1)
