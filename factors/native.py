"""The PVGO's IMU constraints as GTSAM's own C++ `ImuFactor` (no Python callback; numpy + gtsam only).

Why: a CustomFactor calls back into Python at every linearization and, inside GTSAM's optimizers,
receives a copy of the whole Values (DESIGN.md section 7), so an incremental solver built of them
cannot reach GTSAM's speed. `gtsam.ImuFactor(X_k, V_k, X_k+1, V_k+1, B_k, pim)` carries C_IMU^R,
C_txv and C_dv (imu_frame 'graph') in one 9-D residual, entirely in C++.

The preintegrated measurement (PIM) is built from the deltas the front-end computed (the paper's
own preintegration, with the denoiser's corrections), not re-integrated: the Python bindings have no
constructor from deltas, so `pim_from_deltas` writes GTSAM's own serialization archive of a
`PreintegratedImuMeasurements` (TangentPreintegration: preintegrated = [theta, dp, dv] with
dR = Exp(theta), and its bias Jacobians) and reads it back, checked against the deltas.

Residual, with `ImuFactorErrorMode.ComponentWise` and the bias state b = b_hat + db (b_hat = 0: B(k)
holds the increment, as in the custom path):

    e = [ Log(R_j^T R_i dR(b)),  R_j^T (p_i + v_i dt + g dt^2/2 + R_i dp(b) - p_j),  R_j^T (v_i + g dt + R_i dv(b) - v_j) ]

so e_rot = -C_IMU^R, e_p = -R_j^T C_txv, e_v = R_j^T C_dv (section 2, imu_frame 'graph'): each block
is the paper's residual rotated by R_j^T. Under isotropic weights (w3, w4, w2 on the three blocks)
the cost is the same function as the custom factors' (tests/backend/test_native.py checks it to
1e-9 and the optimum to 1e-9). What differs, stated:
- bias correction of the rotation: GTSAM's tangent PIM corrects theta additively,
  Exp(theta + H db_g) with H = Jr(theta)^-1 J_R^g (the custom path: dR Exp(J_R^g db_g)). Both are
  first-order models of the same bias effect and agree to first order in db; they differ by
  O(|theta| |J_R^g db_g|^2) rad per pair (measured 2e-8 rad at |db_g| = 0.01 rad/s, dt 0.1 s).
  dp(b), dv(b) are the same linear correction in both. Without bias states (imu_bias 'none')
  H = 0 and there is no difference.
- with per-edge covariances: the custom path whitens C_txv / C_dv in the world frame with the
  dead-reckoned R_dr_k (a constant); here the residual is in body frame j, so its model is the
  same world-frame model rotated by R_dr_k+1: identical where R_j = R_dr_k+1, otherwise the
  covariance is rotated by R_j^T R_dr_k+1 (the native form is the state-consistent one).
- imu_frame 'dead_reckoning' (constants rotated by R_dr) has no native equivalent: ImuFactor always
  rotates by the state's R_i. That mode keeps the custom path.
"""

from __future__ import annotations

from functools import lru_cache

import gtsam
import numpy as np

from factors.errors import IslamError
from factors.pvgo import B, V, X

# Token positions in the text archive of a PreintegratedImuMeasurements (gtsam 4.3, checked at
# runtime by _layout against a reference PIM: a different layout raises instead of building
# wrong factors).
_N_PRE, _N_H = 9, 27


@lru_cache(maxsize=8)
def _template(gravity: tuple[float, float, float]) -> tuple[list[str], dict[str, int]]:
    """Archive tokens of an empty PIM with gravity `gravity` and the positions of its fields."""
    params = imu_params(np.array(gravity))
    probe = gtsam.PreintegratedImuMeasurements(params)
    # Distinct values so every field can be found: two steps with rotation and acceleration.
    probe.integrateMeasurement(np.array([0.31, -0.27, 9.93]), np.array([0.011, -0.023, 0.037]), 0.0137)
    probe.integrateMeasurement(np.array([-0.19, 0.41, 9.71]), np.array([0.21, -0.13, 0.057]), 0.0119)
    toks = probe.serialize().split()
    layout = _layout(toks, probe)
    empty = gtsam.PreintegratedImuMeasurements(params).serialize().split()
    if len(empty) != len(toks):
        raise IslamError(
            "unexpected gtsam PreintegratedImuMeasurements archive layout; the native back-end "
            "needs gtsam 4.3 (set backend.formulation: custom)"
        )
    return empty, layout


def _floats(toks: list[str], start: int, n: int) -> np.ndarray | None:
    try:
        return np.array([float(t) for t in toks[start : start + n]])
    except ValueError:
        return None


def _find(toks: list[str], target: np.ndarray, after: int = 0) -> int:
    n = target.size
    for i in range(after, len(toks) - n + 1):
        vals = _floats(toks, i, n)
        if vals is not None and np.array_equal(vals, target):
            return i
    raise IslamError(
        "cannot locate a field in gtsam's PreintegratedImuMeasurements archive; the native "
        "back-end needs gtsam 4.3 (set backend.formulation: custom)"
    )


def _layout(toks: list[str], pim: gtsam.PreintegratedImuMeasurements) -> dict[str, int]:
    """Token index of deltaTij, preintegrated [9], its bias Jacobians [9, 3] (column-major)."""
    # serialize() writes 17 significant digits, so the parsed values are the doubles themselves.
    i_dt = _find(toks, np.array([pim.deltaTij()]))
    i_pre = _find(toks, np.asarray(pim.preintegrated(), dtype=np.float64), i_dt + 1)
    # The bias Jacobians are not exposed to Python: they follow preintegrated as two 9x3 blocks,
    # each preceded by its '9 3' shape; the covariance (9x9) comes last.
    i_ha = i_pre + _N_PRE
    while toks[i_ha : i_ha + 2] != ["9", "3"]:
        i_ha += 1
    i_ha += 2
    i_hw = i_ha + _N_H
    if toks[i_hw : i_hw + 2] != ["9", "3"]:
        raise IslamError("unexpected gtsam PreintegratedImuMeasurements archive layout (bias Jacobians)")
    i_hw += 2
    i_cov = i_hw + _N_H
    while toks[i_cov : i_cov + 2] != ["9", "9"]:
        i_cov += 1
    i_cov += 2
    cov = _floats(toks, i_cov, 81)  # Eigen's column-major order
    if cov is None or not np.array_equal(cov.reshape(9, 9).T, pim.preintMeasCov()):
        raise IslamError("unexpected gtsam PreintegratedImuMeasurements archive layout (covariance)")
    return {"dt": i_dt, "pre": i_pre, "ha": i_ha, "hw": i_hw, "cov": i_cov}


def imu_params(gravity_world: np.ndarray) -> gtsam.PreintegrationParams:
    """PreintegrationParams with gravity `gravity_world` [3] and the component-wise error (module doc).

    The sensor covariances are unused: the factor's noise model is set by `imu_factor`."""
    params = gtsam.PreintegrationParams(np.asarray(gravity_world, dtype=np.float64).copy())
    params.setImuFactorErrorMode(gtsam.ImuFactorErrorMode.ComponentWise)
    params.setAccelerometerCovariance(np.eye(3))
    params.setGyroscopeCovariance(np.eye(3))
    params.setIntegrationCovariance(np.eye(3))
    return params


@lru_cache(maxsize=8)
def _params(gravity: tuple[float, float, float]) -> gtsam.PreintegrationParams:
    return imu_params(np.array(gravity))


def _fmt(values: np.ndarray) -> list[str]:
    return [repr(float(x)) for x in values]


@lru_cache(maxsize=8)
def _pieces(gravity: tuple[float, float, float]) -> tuple[str, str, str, str, str, str]:
    """The constant text between the fields pim_from_deltas writes (the covariance is I: unused)."""
    toks, at = _template(gravity)
    eye = " ".join("1" if r == c else "0" for c in range(9) for r in range(9))
    return (
        " ".join(toks[: at["dt"]]),
        " ".join(toks[at["dt"] + 1 : at["pre"]]),
        " ".join(toks[at["pre"] + _N_PRE : at["ha"]]),
        " ".join(toks[at["ha"] + _N_H : at["hw"]]),
        " ".join(toks[at["hw"] + _N_H : at["cov"]]),
        eye + " " + " ".join(toks[at["cov"] + 81 :]),
    )


_ZERO_H = " ".join(["0"] * _N_H)


def _text(x: np.ndarray) -> str:
    return " ".join(map(repr, x.tolist()))


def pim_from_deltas(
    gravity_world: np.ndarray,
    dt_s: float,
    dR: np.ndarray,
    dp: np.ndarray,
    dv: np.ndarray,
    bias_jac: np.ndarray | None = None,
) -> gtsam.PreintegratedImuMeasurements:
    """A GTSAM PIM holding exactly the given deltas (body frame k, zero start velocity, no gravity).

    Args:
        gravity_world: [3]; dt_s: the interval; dR [3, 3], dp [3], dv [3]: the preintegrated deltas;
        bias_jac: [9, 6] rows [dR (right perturbation), dp, dv], columns [acc, gyro] (PVGOProblem.bias_jac),
            or None for no bias dependence (H = 0).
    Returns:
        PreintegratedImuMeasurements with biasHat 0, deltaRij = dR, deltaPij = dp, deltaVij = dv.
        Costs one parse of GTSAM's text archive (~0.1-0.3 ms on these machines).
    """
    g = tuple(float(x) for x in np.asarray(gravity_world, dtype=np.float64))
    p0, p1, p2, p3, p4, p5 = _pieces(g)
    Jr_inv = np.zeros((3, 3), order="F")
    theta = gtsam.Rot3.Logmap(gtsam.Rot3(np.asarray(dR, dtype=np.float64)), Jr_inv)  # C++: ~50x numpy's for one
    pre = np.concatenate([theta, np.asarray(dp, dtype=np.float64), np.asarray(dv, dtype=np.float64)])
    if bias_jac is None:
        ha = hw = _ZERO_H
    else:
        J = np.asarray(bias_jac, dtype=np.float64)
        H = np.empty((9, 6))
        # dR Exp(J_R db) = Exp(theta + Jr(theta)^-1 J_R db) to first order
        H[0:3] = Jr_inv @ J[0:3]
        H[3:9] = J[3:9]
        ha, hw = _text(H[:, :3].T.ravel()), _text(H[:, 3:].T.ravel())  # column-major
    pim = gtsam.PreintegratedImuMeasurements(_params(g))
    pim.deserialize(" ".join((p0, repr(float(dt_s)), p1, _text(pre), p2, ha, p3, hw, p4, p5)))
    return pim


def block_model(
    sqrt_info_rot: np.ndarray | None, sqrt_info_p: np.ndarray | None, sqrt_info_v: np.ndarray | None
) -> gtsam.noiseModel.Base | None:
    """The 9-D noise model of an ImuFactor from the [3, 3] square-root information of each block
    ([rot, p, v], already in the factor's residual frame); None = the block carries no weight.
    Diagonal blocks give a Diagonal model (GTSAM's fast path), anything else a Gaussian one."""
    W = np.zeros((9, 9))
    for n, Wb in enumerate((sqrt_info_rot, sqrt_info_p, sqrt_info_v)):
        if Wb is not None:
            W[3 * n : 3 * n + 3, 3 * n : 3 * n + 3] = Wb
    if not W.any():
        return None
    if np.count_nonzero(W - np.diag(np.diag(W))) == 0:
        return gtsam.noiseModel.Diagonal.Precisions(np.diag(W) ** 2)
    return gtsam.noiseModel.Gaussian.SqrtInformation(W, False)


def imu_factor(
    k: int, pim: gtsam.PreintegratedImuMeasurements, model: gtsam.noiseModel.Base, bias_key: int | None = None
) -> gtsam.NonlinearFactor:
    """gtsam.ImuFactor on X(k), V(k), X(k+1), V(k+1), B(k) (or bias_key) with noise model `model` [9]."""
    f = gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k) if bias_key is None else bias_key, pim)
    return f.cloneWithNewNoiseModel(model)
