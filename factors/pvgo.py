"""The four PVGO constraints (DESIGN.md section 2) and loop edges as GTSAM factors.

Keys: X(k) gtsam.Pose3 T_world_bk, V(k) velocity v_world (Point3 = Vector3).
Pose3 tangent [omega, v], retraction T Exp(xi) (GTSAM_POSE3_EXPMAP), so a pose's translation
moves by R dv and its rotation by R Exp(domega).

| constraint | factor | residual |
|---|---|---|
| C_VO, loop | BetweenFactorPose3 | Log(T^-1 T_k^-1 T_k+1) |
| C_IMU^R | BetweenFactorPose3(Pose3(dR, 0)), rotation-only noise | Log(dR^-1 R_k^-1 R_k+1) (translation rows 0) |
| C_dv, dead_reckoning | BetweenFactorPoint3 on V keys | (v_k+1 - v_k) - dv_w  (= -section 2; same cost) |
| C_dv, graph | CustomFactor `dv_graph` | R_k dv + g dt - (v_k+1 - v_k) |
| C_txv, dead_reckoning | CustomFactor `tv_dead_reckoning` | (t_k+1 - t_k) - (v_k dt + dp_w) |
| C_txv, graph | CustomFactor `tv_graph` | (t_k+1 - t_k) - (v_k dt + R_k dp + g dt^2 / 2) |

With bias states B(k) (gtsam.imuBias.ConstantBias, backend.imu_bias 'estimate'):

| constraint | factor | residual |
|---|---|---|
| C_IMU^R | CustomFactor `imu_rot_bias` (X_k, X_k+1, B_k), 3-D | Log((dR Exp(J_R^g db_g))^-1 R_k^-1 R_k+1) |
| C_txv | CustomFactor `tv` (+ B_k) | as above with dp(b) = dp + J_p^a db_a + J_p^g db_g |
| C_dv | CustomFactor `dv` (+ B_k) | R_ref dv(b) + g dt - (v_k+1 - v_k) |
| random walk | BetweenFactorConstantBias | (b_k+1 - b_k) - (b_hat_k - b_hat_k+1) (absolute bias; b_hat: PVGOProblem.bias_hat) |
| bias prior | PriorFactorConstantBias on B(0) | b_0 - b_prior |

Every custom residual is computed by its kernel in factors/kernels.py (batch of one here); the
bodies are bound to precomputed constants with functools.partial and read their keys from the
closure (not `this.keys()`).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from factors import kernels

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
B = gtsam.symbol_shorthand.B


# ---------------------------------------------------------------- built-in factors
def vo_factor(i: int, j: int, T_bi_bj: np.ndarray, model: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPose3:
    """C_VO (and loop edges): BetweenFactorPose3 on X(i), X(j) with measurement T_bi_bj [4, 4]."""
    T = np.asarray(T_bi_bj, dtype=np.float64)
    return gtsam.BetweenFactorPose3(X(i), X(j), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()), model)


def imu_rot_factor(k: int, dR: np.ndarray, model: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPose3:
    """C_IMU^R: BetweenFactorPose3(X(k), X(k+1), Pose3(dR, 0)) under a rotation-only noise model.

    `model` must come from factors.noise.rotation_only_pose3, whose translation rows are zero; the
    rotation block of Log(Pose3(dR,0)^-1 T_k^-1 T_k+1) is Log(dR^-1 R_k^-1 R_k+1) exactly.
    """
    return gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(gtsam.Rot3(np.asarray(dR, float)), np.zeros(3)), model)


def dv_dead_reckoning_factor(k: int, dv_world: np.ndarray, model: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPoint3:
    """C_dv with constants in the world frame: BetweenFactorPoint3(V(k), V(k+1), dv_world [3]).

    Its error vector is (v_k+1 - v_k) - dv_world, the negative of section 2's residual; with a
    symmetric noise model the cost is identical.
    """
    return gtsam.BetweenFactorPoint3(V(k), V(k + 1), np.asarray(dv_world, dtype=np.float64).copy(), model)


# ---------------------------------------------------------------- custom factors (factors/kernels.py)
def _poses(values: gtsam.Values, key_i: int, key_j: int) -> tuple[np.ndarray, np.ndarray]:
    # One matrix() call per pose gives R and t together: each pybind call costs about 1 us.
    return values.atPose3(key_i).matrix()[None], values.atPose3(key_j).matrix()[None]


def _bias(values: gtsam.Values, key: int | None) -> np.ndarray | None:
    return None if key is None else values.atConstantBias(key).vector()[None]


def _tv_error(
    keys: tuple,
    dt: np.ndarray,
    dp: np.ndarray,
    g: np.ndarray,
    R_ref: np.ndarray | None,
    bias_jac: np.ndarray | None,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list | None,
) -> np.ndarray:
    Mi, Mj = _poses(values, keys[0], keys[1])
    vi = values.atPoint3(keys[2])[None]
    db = _bias(values, keys[3] if bias_jac is not None else None)
    out = kernels.tv(
        Mi[:, :3, :3],
        Mi[:, :3, 3],
        Mj[:, :3, :3],
        Mj[:, :3, 3],
        vi,
        dt,
        dp,
        g,
        R_ref,
        bias_jac,
        db,
        jacobians is not None,
    )
    if jacobians is None:
        return out[0]
    r, H = out
    for n in range(len(keys)):
        jacobians[n] = H[n][0]
    return r[0]


def tv_factor(
    k: int,
    dt_s: float,
    dp_body: np.ndarray,
    gravity_world: np.ndarray,
    model: gtsam.noiseModel.Base,
    R_ref: np.ndarray | None = None,
    bias_jac: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """C_txv (kernels.tv). Keys X(k), X(k+1), V(k) and, with bias_jac [9, 6], B(k).

    R_ref: None rotates dp by the graph's own R_k (imu_frame 'graph'); a [3, 3] constant (the
    dead-reckoned R_dr_k) for 'dead_reckoning'.
    """
    keys = (X(k), X(k + 1), V(k)) + ((B(k),) if bias_jac is not None else ())
    fn = partial(
        _tv_error,
        keys,
        np.array([float(dt_s)]),
        np.asarray(dp_body, dtype=np.float64).reshape(1, 3).copy(),
        np.asarray(gravity_world, dtype=np.float64).copy(),
        None if R_ref is None else np.asarray(R_ref, dtype=np.float64).reshape(1, 3, 3).copy(),
        None if bias_jac is None else np.asarray(bias_jac, dtype=np.float64).reshape(1, 9, 6).copy(),
    )
    return gtsam.CustomFactor(model, list(keys), fn)


def _dv_error(
    keys: tuple,
    dt: np.ndarray,
    dv_body: np.ndarray,
    g: np.ndarray,
    R_ref: np.ndarray | None,
    bias_jac: np.ndarray | None,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list | None,
) -> np.ndarray:
    Ri = values.atPose3(keys[0]).rotation().matrix()[None]
    vi, vj = values.atPoint3(keys[1])[None], values.atPoint3(keys[2])[None]
    db = _bias(values, keys[3] if bias_jac is not None else None)
    out = kernels.dv(Ri, vi, vj, dt, dv_body, g, R_ref, bias_jac, db, jacobians is not None)
    if jacobians is None:
        return out[0]
    r, H = out
    for n in range(len(keys)):
        jacobians[n] = np.ascontiguousarray(H[n][0])
    return r[0]


def dv_factor(
    k: int,
    dt_s: float,
    dv_body: np.ndarray,
    gravity_world: np.ndarray,
    model: gtsam.noiseModel.Base,
    R_ref: np.ndarray | None = None,
    bias_jac: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """C_dv (kernels.dv): R_ref dv(b) + g dt - (v_k+1 - v_k). Keys X(k), V(k), V(k+1) [, B(k)]."""
    keys = (X(k), V(k), V(k + 1)) + ((B(k),) if bias_jac is not None else ())
    fn = partial(
        _dv_error,
        keys,
        np.array([float(dt_s)]),
        np.asarray(dv_body, dtype=np.float64).reshape(1, 3).copy(),
        np.asarray(gravity_world, dtype=np.float64).copy(),
        None if R_ref is None else np.asarray(R_ref, dtype=np.float64).reshape(1, 3, 3).copy(),
        None if bias_jac is None else np.asarray(bias_jac, dtype=np.float64).reshape(1, 9, 6).copy(),
    )
    return gtsam.CustomFactor(model, list(keys), fn)


def _imu_rot_bias_error(
    keys: tuple,
    dR: np.ndarray,
    bias_jac: np.ndarray,
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    jacobians: list | None,
) -> np.ndarray:
    Ri = values.atPose3(keys[0]).rotation().matrix()[None]
    Rj = values.atPose3(keys[1]).rotation().matrix()[None]
    db = _bias(values, keys[2])
    out = kernels.imu_rot(Ri, Rj, dR, bias_jac, db, jacobians is not None)
    if jacobians is None:
        return out[0]
    r, H = out
    for n in range(3):
        jacobians[n] = H[n][0]
    return r[0]


def imu_rot_bias_factor(
    k: int, dR: np.ndarray, bias_jac: np.ndarray, model: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """Bias-aware C_IMU^R (kernels.imu_rot): Log((dR Exp(J_R^g db_g))^-1 R_k^-1 R_k+1), a 3-D model.
    Keys X(k), X(k+1), B(k). With a zero bias it equals imu_rot_factor's rotation block."""
    keys = (X(k), X(k + 1), B(k))
    fn = partial(
        _imu_rot_bias_error,
        keys,
        np.asarray(dR, dtype=np.float64).reshape(1, 3, 3).copy(),
        np.asarray(bias_jac, dtype=np.float64).reshape(1, 9, 6).copy(),
    )
    return gtsam.CustomFactor(model, list(keys), fn)


def tv_dead_reckoning_factor(
    k: int, dt_s: float, dp_world: np.ndarray, model: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """C_txv with a constant world-frame displacement dp_world = R_dr_k dp_k + g dt^2 / 2 (gravity
    included): tv_factor with R_ref = I and no gravity term. Keys X(k), X(k+1), V(k)."""
    return tv_factor(k, dt_s, dp_world, np.zeros(3), model, R_ref=np.eye(3))


def tv_graph_factor(
    k: int, dt_s: float, dp_body: np.ndarray, gravity_world: np.ndarray, model: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """C_txv with the body-frame dp rotated by the graph's own R_k. Keys X(k), X(k+1), V(k)."""
    return tv_factor(k, dt_s, dp_body, gravity_world, model)


def dv_graph_factor(
    k: int, dt_s: float, dv_body: np.ndarray, gravity_world: np.ndarray, model: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """C_dv with the body-frame dv rotated by the graph's own R_k. Keys X(k), V(k), V(k+1)."""
    return dv_factor(k, dt_s, dv_body, gravity_world, model)


# ---------------------------------------------------------------- bias states
def bias_between_factor(
    k: int, model: gtsam.noiseModel.Base, measured: np.ndarray | None = None
) -> gtsam.BetweenFactorConstantBias:
    """Random walk B(k) -> B(k+1): built-in BetweenFactorConstantBias, error (b_k+1 - b_k) - measured.

    measured [6] ([acc, gyro], default zero): b_hat_k - b_hat_k+1 when the bias states are relative to
    per-pair front-end biases b_hat (PVGOProblem.bias_hat), so that the walk is on the absolute bias."""
    if measured is None:
        return gtsam.BetweenFactorConstantBias(B(k), B(k + 1), gtsam.imuBias.ConstantBias(), model)
    m = np.asarray(measured, dtype=np.float64)
    return gtsam.BetweenFactorConstantBias(
        B(k), B(k + 1), gtsam.imuBias.ConstantBias(m[:3].copy(), m[3:].copy()), model
    )


def bias_prior_factor(k: int, bias: np.ndarray, model: gtsam.noiseModel.Base) -> gtsam.PriorFactorConstantBias:
    """Prior on B(k) at bias [6] ([acc, gyro])."""
    b = np.asarray(bias, dtype=np.float64)
    return gtsam.PriorFactorConstantBias(B(k), gtsam.imuBias.ConstantBias(b[:3].copy(), b[3:].copy()), model)


# ---------------------------------------------------------------- reference residuals (section 2, numpy)
def residual_vo(T_i: np.ndarray, T_j: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """Log(T_meas^-1 T_i^-1 T_j) [6] in gtsam order, from numpy [4, 4] matrices."""
    return kernels.vo(np.asarray(T_i)[None], np.asarray(T_j)[None], np.asarray(T_meas)[None])[0]


def residual_imu_rot(R_i: np.ndarray, R_j: np.ndarray, dR: np.ndarray) -> np.ndarray:
    """Log(dR^-1 R_i^-1 R_j) [3]."""
    return kernels.imu_rot(np.asarray(R_i)[None], np.asarray(R_j)[None], np.asarray(dR)[None])[0]
