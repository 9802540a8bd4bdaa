"""The bias-aware IMU constraints (factors/kernels.py, factors/pvgo.py): zero at truth, Jacobians
against numerical derivatives, equality with GTSAM's ImuFactor on the same preintegrated
measurement, and kernels equal for any batch size."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import kernels, noise, pvgo
from factors.pvgo import B, V, X
from islam_gtsam.geometry.lie import se3_exp, so3_exp
from tests.factors.test_pvgo_factors import numerical_jacobians

G = np.array([0.0, 0.0, -9.81])
DT = 0.05


def _bias_jac(rng):
    """Plausible first-order bias Jacobians [9, 6] ([phi, dp, dv] x [acc, gyro]) with random structure."""
    J = np.zeros((9, 6))
    J[0:3, 3:6] = -DT * np.eye(3) + rng.normal(0, 0.01, (3, 3))
    J[3:6, 0:3] = -0.5 * DT**2 * np.eye(3) + rng.normal(0, 1e-3, (3, 3))
    J[3:6, 3:6] = rng.normal(0, 1e-3, (3, 3))
    J[6:9, 0:3] = -DT * np.eye(3) + rng.normal(0, 0.01, (3, 3))
    J[6:9, 3:6] = rng.normal(0, 0.02, (3, 3))
    return J


def _state(rng):
    Ti, Tj = se3_exp(rng.normal(0, 1, 6)), se3_exp(rng.normal(0, 1, 6))
    vi, vj = rng.normal(0, 2, 3), rng.normal(0, 2, 3)
    b = np.r_[rng.normal(0, 0.2, 3), rng.normal(0, 0.02, 3)]
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3(Ti))
    values.insert(X(1), gtsam.Pose3(Tj))
    values.insert(V(0), vi)
    values.insert(V(1), vj)
    values.insert(B(0), gtsam.imuBias.ConstantBias(b[:3], b[3:]))
    return values, Ti, Tj, vi, vj, b


def _truth_measurements(Ti, Tj, vi, vj, b, J, R_ref=None):
    """dR, dp, dv that make every bias-aware residual exactly zero at (Ti, Tj, vi, vj, b)."""
    Ri, Rj = Ti[:3, :3], Tj[:3, :3]
    Rr = Ri if R_ref is None else R_ref
    dR = Ri.T @ Rj @ so3_exp(-(J[0:3] @ b))
    dp = Rr.T @ (Tj[:3, 3] - Ti[:3, 3] - vi * DT - 0.5 * G * DT**2) - J[3:6] @ b
    dv = Rr.T @ (vj - vi - G * DT) - J[6:9] @ b
    return dR, dp, dv


def _factors(dR, dp, dv, J, R_ref=None):
    iso = noise.isotropic(2.0, 3)
    return {
        "imu_rot": pvgo.imu_rot_bias_factor(0, dR, J, iso),
        "tv": pvgo.tv_factor(0, DT, dp, G, iso, R_ref, J),
        "dv": pvgo.dv_factor(0, DT, dv, G, iso, R_ref, J),
    }


@pytest.mark.parametrize("frame", ["graph", "dead_reckoning"])
def test_bias_factors_are_zero_at_truth_and_not_elsewhere(frame):
    rng = np.random.default_rng(1)
    values, Ti, Tj, vi, vj, b = _state(rng)
    J = _bias_jac(rng)
    R_ref = None if frame == "graph" else so3_exp(rng.normal(0, 1, 3))
    for name, f in _factors(*_truth_measurements(Ti, Tj, vi, vj, b, J, R_ref), J, R_ref).items():
        np.testing.assert_allclose(f.unwhitenedError(values), 0.0, atol=1e-10, err_msg=name)
        moved = gtsam.Values(values)
        moved.update(B(0), gtsam.imuBias.ConstantBias(b[:3] + 0.1, b[3:] + 0.01))
        assert np.linalg.norm(f.unwhitenedError(moved)) > 1e-4, name


@pytest.mark.parametrize("frame", ["graph", "dead_reckoning"])
def test_bias_factor_jacobians_match_numerical_derivatives(frame):
    rng = np.random.default_rng(2)
    for trial in range(3):
        values, Ti, Tj, vi, vj, b = _state(rng)
        J = _bias_jac(rng)
        R_ref = None if frame == "graph" else so3_exp(rng.normal(0, 1, 3))
        dR, dp, dv = so3_exp(rng.normal(0, 0.5, 3)), rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3)
        for name, f in _factors(dR, dp, dv, J, R_ref).items():
            lin = f.linearize(values)
            A = lin.jacobian()[0] / 2.0  # unwhiten the isotropic weight
            dims = [6 if chr(gtsam.Symbol(k).chr()) in "xb" else 3 for k in f.keys()]
            blocks = np.split(A, np.cumsum(dims)[:-1], axis=1)
            for key, Ha, Hn in zip(f.keys(), blocks, numerical_jacobians(f, values)):
                np.testing.assert_allclose(Ha, Hn, atol=1e-6, err_msg=f"{name} {gtsam.Symbol(key)} trial {trial}")


def test_without_bias_the_kernels_are_the_papers_residuals():
    """imu_bias 'none': a zero bias Jacobian or no bias at all gives the four-constraint residuals, and
    the bias-aware C_IMU^R at a zero bias equals the built-in BetweenFactorPose3 trick of pvgo.imu_rot_factor."""
    rng = np.random.default_rng(3)
    values, Ti, Tj, vi, vj, _ = _state(rng)
    values.update(B(0), gtsam.imuBias.ConstantBias())
    dR, dp, dv = so3_exp(rng.normal(0, 0.5, 3)), rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3)
    J = _bias_jac(rng)
    with_bias = _factors(dR, dp, dv, J)
    builtin = pvgo.imu_rot_factor(0, dR, noise.rotation_only_pose3(2.0))
    np.testing.assert_allclose(
        with_bias["imu_rot"].unwhitenedError(values), builtin.unwhitenedError(values)[:3], atol=1e-12
    )
    iso = noise.isotropic(2.0, 3)
    np.testing.assert_allclose(
        with_bias["tv"].unwhitenedError(values),
        pvgo.tv_graph_factor(0, DT, dp, G, iso).unwhitenedError(values),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        with_bias["dv"].unwhitenedError(values),
        pvgo.dv_graph_factor(0, DT, dv, G, iso).unwhitenedError(values),
        atol=1e-12,
    )


def test_kernels_agree_for_any_batch_size():
    """Theseus-style: a batch of M evaluates exactly as M batches of one."""
    rng = np.random.default_rng(4)
    for M in (1, 2, 7):
        Ri = np.stack([so3_exp(rng.normal(0, 1, 3)) for _ in range(M)])
        Rj = np.stack([so3_exp(rng.normal(0, 1, 3)) for _ in range(M)])
        dR = np.stack([so3_exp(rng.normal(0, 0.3, 3)) for _ in range(M)])
        ti, tj, vi, vj, dp, dv = (rng.normal(0, 1, (M, 3)) for _ in range(6))
        J = np.stack([_bias_jac(rng) for _ in range(M)])
        db = rng.normal(0, 0.05, (M, 6))
        dt = np.full(M, DT)
        batch = [
            kernels.imu_rot(Ri, Rj, dR, J, db, True),
            kernels.tv(Ri, ti, Rj, tj, vi, dt, dp, G, None, J, db, True),
            kernels.dv(Ri, vi, vj, dt, dv, G, None, J, db, True),
        ]
        for m in range(M):
            s = slice(m, m + 1)
            one = [
                kernels.imu_rot(Ri[s], Rj[s], dR[s], J[s], db[s], True),
                kernels.tv(Ri[s], ti[s], Rj[s], tj[s], vi[s], dt[s], dp[s], G, None, J[s], db[s], True),
                kernels.dv(Ri[s], vi[s], vj[s], dt[s], dv[s], G, None, J[s], db[s], True),
            ]
            for (rb, Hb), (r1, H1) in zip(batch, one):
                np.testing.assert_allclose(rb[m], r1[0], atol=1e-14)
                for a, c in zip(Hb, H1):
                    np.testing.assert_allclose(a[m], c[0], atol=1e-14)


def test_so3_helpers_match_gtsam():
    rng = np.random.default_rng(5)
    w = np.concatenate([rng.normal(0, 1, (5, 3)), rng.normal(0, 1e-6, (2, 3)), [[np.pi - 1e-9, 0, 0]]])
    R = kernels.so3_exp(w)
    for n in range(len(w)):
        np.testing.assert_allclose(R[n], gtsam.Rot3.Expmap(w[n]).matrix(), atol=1e-12)
        np.testing.assert_allclose(kernels.so3_log(R[n : n + 1])[0], gtsam.Rot3.Logmap(gtsam.Rot3(R[n])), atol=1e-7)
        H = np.zeros((3, 3), order="F")
        gtsam.Rot3.Expmap(w[n], H)
        np.testing.assert_allclose(kernels.so3_right_jacobian(w[n : n + 1])[0], H, atol=1e-9)
        np.testing.assert_allclose(kernels.so3_right_jacobian_inv(w[n : n + 1])[0] @ H, np.eye(3), atol=1e-7)


def _imu_log(rng, M=41):
    """Smooth IMU samples at 200 Hz (body rates, specific force) over one camera interval."""
    t = np.arange(M) * 0.005
    gyro = np.column_stack([0.5 * np.sin(2.0 * t + k) for k in range(3)])
    acc = np.column_stack([1.5 * np.cos(1.3 * t + k) for k in range(3)]) + [0.0, 0.0, 9.81]
    return t, gyro, acc


def test_bias_aware_constraints_equal_gtsam_imu_factor():
    """On the same preintegrated measurement (gtsam's own PreintegratedImuMeasurements, whose deltas and bias
    Jacobians the project's euler preintegration reproduces, tests/frontend/test_preintegration.py), the three
    constraints are ImuFactor's residual blocks: at a state that fits the measurement both vanish and their
    linearizations (with respect to X_i, V_i, X_j, V_j, B_i) are the same up to sign and the rotation R_j
    from ImuFactor's body frame to the world frame, which an isotropic weight does not see; so the two give
    the same Gauss-Newton step. Away from it they agree to first order (ImuFactor's NavState log couples
    rotation and translation errors)."""
    import torch

    from islam_gtsam.frontend.preintegration import preintegrate

    rng = np.random.default_rng(6)
    t, gyro, acc = _imu_log(rng)
    t_ns = np.round(t * 1e9).astype(np.int64)
    pre = preintegrate(t_ns, torch.tensor(gyro), torch.tensor(acc), t_ns[[0, -1]], scheme="euler")
    dR, dp, dv = pre.dR[0].numpy(), pre.dp[0].numpy(), pre.dv[0].numpy()
    J = pre.bias_jac[0].numpy()
    dt = float(pre.dt_s[0])
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for n in range(len(t) - 1):
        pim.integrateMeasurement(acc[n], gyro[n], t[n + 1] - t[n])
    imu = gtsam.ImuFactor(X(0), V(0), X(1), V(1), B(0), pim)
    iso = noise.isotropic(1.0, 3)
    ours = {
        "imu_rot": pvgo.imu_rot_bias_factor(0, dR, J, iso),
        "tv": pvgo.tv_factor(0, dt, dp, G, iso, None, J),
        "dv": pvgo.dv_factor(0, dt, dv, G, iso, None, J),
    }
    values, Ti, Tj, vi, vj, _ = _state(rng)
    values.update(B(0), gtsam.imuBias.ConstantBias())
    pred = pim.predict(gtsam.NavState(gtsam.Pose3(Ti), vi), gtsam.imuBias.ConstantBias())
    values.update(X(1), pred.pose())
    values.update(V(1), pred.velocity())
    Rj = pred.attitude().matrix()
    np.testing.assert_allclose(imu.unwhitenedError(values), 0.0, atol=1e-9)
    for f in ours.values():
        np.testing.assert_allclose(f.unwhitenedError(values), 0.0, atol=1e-6)  # gtsam's dR: to 1e-7 rad
    # linearizations, per key: ours = S @ ImuFactor's block rows (S = -I, -R_j, +R_j)
    H_imu = dict(zip(imu.keys(), numerical_jacobians(imu, values)))
    rows = {"imu_rot": (slice(0, 3), -np.eye(3)), "tv": (slice(3, 6), -Rj), "dv": (slice(6, 9), Rj)}
    for name, f in ours.items():
        sl, S = rows[name]
        for key, H in zip(f.keys(), numerical_jacobians(f, values)):
            np.testing.assert_allclose(H, S @ H_imu[key][sl], atol=2e-5, err_msg=f"{name} {gtsam.Symbol(key)}")
    # and near it, the residuals themselves to first order
    values.update(X(1), gtsam.Pose3(pred.pose().matrix() @ se3_exp(rng.normal(0, 1e-3, 6))))
    values.update(V(1), pred.velocity() + rng.normal(0, 1e-3, 3))
    values.update(B(0), gtsam.imuBias.ConstantBias(rng.normal(0, 1e-3, 3), rng.normal(0, 1e-4, 3)))
    e = imu.unwhitenedError(values)
    for name, f in ours.items():
        sl, S = rows[name]
        np.testing.assert_allclose(f.unwhitenedError(values), S @ e[sl], atol=2e-6, err_msg=name)
