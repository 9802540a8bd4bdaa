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

The CustomFactor bodies are bound to precomputed constants with functools.partial, read their
keys from the closure (not `this.keys()`), and reuse constant Jacobian blocks.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V

_I3 = np.eye(3)
_NEG_I3 = -np.eye(3)


def _hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix of a [3] vector."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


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


def dv_dead_reckoning_factor(k: int, dv_world: np.ndarray,
                             model: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPoint3:
    """C_dv with constants in the world frame: BetweenFactorPoint3(V(k), V(k+1), dv_world [3]).

    Its error vector is (v_k+1 - v_k) - dv_world, the negative of section 2's residual; with a
    symmetric noise model the cost is identical.
    """
    return gtsam.BetweenFactorPoint3(V(k), V(k + 1), np.asarray(dv_world, dtype=np.float64).copy(), model)


# ---------------------------------------------------------------- custom factors
def _tv_dead_reckoning_error(keys: tuple[int, int, int], dt: float, c: np.ndarray, neg_dt_I: np.ndarray,
                             this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
    """r = t_j - t_i - v_i dt - c with c = dp_world (gravity included)."""
    # One matrix() call per pose gives R and t together: each pybind call costs about 1 us.
    Mi = values.atPose3(keys[0]).matrix()
    Mj = values.atPose3(keys[1]).matrix()
    r = (Mj[:3, 3] - Mi[:3, 3]) - (dt * values.atPoint3(keys[2]) + c)
    if jacobians is not None:
        Hi = np.zeros((3, 6))
        np.negative(Mi[:3, :3], out=Hi[:, 3:])
        Hj = np.zeros((3, 6))
        Hj[:, 3:] = Mj[:3, :3]
        jacobians[0] = Hi
        jacobians[1] = Hj
        jacobians[2] = neg_dt_I
    return r


def tv_dead_reckoning_factor(k: int, dt_s: float, dp_world: np.ndarray,
                             model: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """C_txv with a constant world-frame displacement dp_world = R_dr_k dp_k + g dt^2 / 2.

    Keys X(k), X(k+1), V(k).
    """
    keys = (X(k), X(k + 1), V(k))
    fn = partial(_tv_dead_reckoning_error, keys, float(dt_s), np.asarray(dp_world, dtype=np.float64).copy(),
                 -float(dt_s) * _I3)
    return gtsam.CustomFactor(model, list(keys), fn)


def _tv_graph_error(keys: tuple[int, int, int], dt: float, dp_body: np.ndarray, half_g_dt2: np.ndarray,
                    neg_dt_I: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                    jacobians: list | None) -> np.ndarray:
    """r = t_j - t_i - v_i dt - R_i dp - g dt^2 / 2."""
    Mi = values.atPose3(keys[0]).matrix()
    Mj = values.atPose3(keys[1]).matrix()
    Ri = Mi[:3, :3]
    Rdp = Ri @ dp_body
    r = (Mj[:3, 3] - Mi[:3, 3]) - (dt * values.atPoint3(keys[2]) + Rdp + half_g_dt2)
    if jacobians is not None:
        Hi = np.empty((3, 6))
        # d(R_i Exp(w) dp)/dw = -R_i [dp]x = -[R_i dp]x R_i, and r carries -R_i dp.
        Hi[:, :3] = _hat(Rdp) @ Ri
        np.negative(Ri, out=Hi[:, 3:])
        Hj = np.zeros((3, 6))
        Hj[:, 3:] = Mj[:3, :3]
        jacobians[0] = Hi
        jacobians[1] = Hj
        jacobians[2] = neg_dt_I
    return r


def tv_graph_factor(k: int, dt_s: float, dp_body: np.ndarray, gravity_world: np.ndarray,
                    model: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """C_txv with the body-frame dp rotated by the graph's own R_k. Keys X(k), X(k+1), V(k)."""
    keys = (X(k), X(k + 1), V(k))
    dt = float(dt_s)
    fn = partial(_tv_graph_error, keys, dt, np.asarray(dp_body, dtype=np.float64).copy(),
                 0.5 * dt * dt * np.asarray(gravity_world, dtype=np.float64), -dt * _I3)
    return gtsam.CustomFactor(model, list(keys), fn)


def _dv_graph_error(keys: tuple[int, int, int], dv_body: np.ndarray, g_dt: np.ndarray, this: gtsam.CustomFactor,
                    values: gtsam.Values, jacobians: list | None) -> np.ndarray:
    """r = R_i dv + g dt - (v_j - v_i)."""
    Ri = values.atPose3(keys[0]).rotation().matrix()
    Rdv = Ri @ dv_body
    r = (Rdv + g_dt) - (values.atPoint3(keys[2]) - values.atPoint3(keys[1]))
    if jacobians is not None:
        Hi = np.zeros((3, 6))
        # d(R_i Exp(w) dv)/dw = -[R_i dv]x R_i.
        Hi[:, :3] = _hat(-Rdv) @ Ri
        jacobians[0] = Hi
        jacobians[1] = _I3
        jacobians[2] = _NEG_I3
    return r


def dv_graph_factor(k: int, dt_s: float, dv_body: np.ndarray, gravity_world: np.ndarray,
                    model: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """C_dv with the body-frame dv rotated by the graph's own R_k. Keys X(k), V(k), V(k+1)."""
    keys = (X(k), V(k), V(k + 1))
    fn = partial(_dv_graph_error, keys, np.asarray(dv_body, dtype=np.float64).copy(),
                 float(dt_s) * np.asarray(gravity_world, dtype=np.float64))
    return gtsam.CustomFactor(model, list(keys), fn)


# ---------------------------------------------------------------- reference residuals (section 2, numpy)
def residual_vo(T_i: np.ndarray, T_j: np.ndarray, T_meas: np.ndarray) -> np.ndarray:
    """Log(T_meas^-1 T_i^-1 T_j) [6] in gtsam order, from numpy [4, 4] matrices."""
    from islam_gtsam.geometry.lie import invert_se3, se3_log

    return se3_log(invert_se3(T_meas) @ invert_se3(T_i) @ T_j)


def residual_imu_rot(R_i: np.ndarray, R_j: np.ndarray, dR: np.ndarray) -> np.ndarray:
    """Log(dR^-1 R_i^-1 R_j) [3]."""
    from islam_gtsam.geometry.lie import so3_log

    return so3_log(dR.T @ R_i.T @ R_j)
