"""Jacobians of the whitened residuals with respect to the MEASUREMENTS, against numerical derivatives."""

from __future__ import annotations

import copy
import dataclasses

import gtsam
import numpy as np
import pytest

from factors.pvgo import V, X
from islam_gtsam.backend import build_graph, measurement_linearization, solve
from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.config import BackendConfig
from islam_gtsam.geometry.lie import se3_exp, so3_exp
from tests.factors.pvgo_truth import make_problem

KINDS = ("vo", "imu_rot", "tv", "dv", "loop")
MEAS_DIM = {"vo": 6, "loop": 6, "imu_rot": 3, "tv": 3, "dv": 3}


def perturb_measurement(problem, kind, m, delta):
    """A copy of `problem` with measurement m of `kind` moved by the tangent `delta`."""
    if kind == "vo":
        T_vo = problem.T_vo.copy()
        T_vo[m] = T_vo[m] @ se3_exp(delta)
        return dataclasses.replace(problem, T_vo=T_vo)
    if kind == "imu_rot":
        dR = problem.dR_imu.copy()
        dR[m] = dR[m] @ so3_exp(delta)
        return dataclasses.replace(problem, dR_imu=dR)
    if kind == "tv":
        return dataclasses.replace(problem, dp_imu=problem.dp_imu + np.eye(problem.dp_imu.shape[0])[m][:, None] * delta)
    if kind == "dv":
        return dataclasses.replace(problem, dv_imu=problem.dv_imu + np.eye(problem.dv_imu.shape[0])[m][:, None] * delta)
    loops = copy.deepcopy(problem.loops)
    e = loops[m]
    loops[m] = LoopEdge(e.i, e.j, e.T_bi_bj @ se3_exp(delta), e.covariance)
    return dataclasses.replace(problem, loops=loops)


def whitened_residual(problem, cfg, values, kind, m):
    """The section-2-signed whitened residual of factor (kind, m), read from the GTSAM graph."""
    graph, _, index = build_graph(problem, cfg, validate=False)
    slot = next(s for s, (k, mm) in enumerate(zip(index.kinds, index.measurement)) if k == kind and mm == m)
    factor = graph.at(slot)
    model = index.models[slot]
    base = model.noise() if isinstance(model, gtsam.noiseModel.Robust) else model
    r = base.whiten(factor.unwhitenedError(values))
    if kind == "imu_rot":
        r = r[:3]
    if kind == "dv" and cfg.imu_frame == "dead_reckoning" and not index.has_bias:
        r = -r  # BetweenFactorPoint3's error is the negative of section 2's residual
    return r


def state_values(result):
    values = gtsam.Values()
    for k in range(result.T_world_body.shape[0]):
        values.insert(X(k), gtsam.Pose3(result.T_world_body[k]))
        values.insert(V(k), result.v_world[k].copy())
    return values


@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
@pytest.mark.parametrize("use_cov", [False, True])
def test_measurement_jacobians_match_numerical_derivatives(imu_frame, use_cov):
    problem, _, _ = make_problem(12, noise=1.0, loops=((1, 10), (2, 9)), seed=11)
    if use_cov:
        rng = np.random.default_rng(0)
        A = rng.normal(size=(11, 6, 6)) * 0.05
        B = rng.normal(size=(11, 9, 9)) * 0.05
        problem = dataclasses.replace(
            problem,
            cov_vo=A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(6),
            cov_imu=B @ np.swapaxes(B, 1, 2) + 1e-3 * np.eye(9),
        )
    cfg = BackendConfig(imu_frame=imu_frame, use_covariances=use_cov, loop_robust="none")
    result = solve(problem, cfg)
    # Evaluate away from the optimum too: perturb the state so residuals are not tiny.
    rng = np.random.default_rng(1)
    T = np.stack([Tk @ se3_exp(rng.normal(0, 0.05, 6)) for Tk in result.T_world_body])
    v = result.v_world + rng.normal(0, 0.05, result.v_world.shape)
    lin = measurement_linearization(problem, cfg, T, v)
    values = gtsam.Values()
    for k in range(T.shape[0]):
        values.insert(X(k), gtsam.Pose3(T[k]))
        values.insert(V(k), v[k].copy())
    h = 1e-6
    for kind in KINDS:
        kl = lin[kind]
        for row in (0, len(kl.measurement) - 1):
            m = int(kl.measurement[row])
            np.testing.assert_allclose(kl.residual[row], whitened_residual(problem, cfg, values, kind, m), atol=1e-9)
            J_num = np.empty((kl.residual.shape[1], MEAS_DIM[kind]))
            for c in range(MEAS_DIM[kind]):
                d = np.zeros(MEAS_DIM[kind])
                d[c] = h
                rp = whitened_residual(perturb_measurement(problem, kind, m, d), cfg, values, kind, m)
                rm = whitened_residual(perturb_measurement(problem, kind, m, -d), cfg, values, kind, m)
                J_num[:, c] = (rp - rm) / (2 * h)
            scale = max(1.0, np.abs(J_num).max())
            np.testing.assert_allclose(kl.jacobian[row], J_num, atol=1e-6 * scale, err_msg=f"{kind} {m}")


def test_gradient_of_the_cost_with_robust_loops_matches_numerical_derivative():
    """dL/dz (L = 2 graph.error) including a Huber loop edge in its linear (outlier) regime."""
    problem, _, _ = make_problem(15, noise=1.0, loops=((1, 12),), seed=12)
    bad = LoopEdge(2, 13, se3_exp(np.array([0.3, 0.2, -0.1, 1.0, 0.5, -0.4])))
    problem = dataclasses.replace(problem, loops=[*problem.loops, bad])
    cfg = BackendConfig(loop_robust="huber", loop_robust_k=1.0)
    result = solve(problem, cfg)
    values = state_values(result)
    lin = measurement_linearization(problem, cfg, result.T_world_body, result.v_world)
    assert lin["loop"].robust_weight.min() < 1.0  # the bad loop is down-weighted
    h = 1e-6
    for kind in KINDS:
        kl = lin[kind]
        grad = kl.gradient()
        for row in range(len(kl.measurement)) if kind == "loop" else (0, 5):
            m = int(kl.measurement[row])
            num = np.empty(MEAS_DIM[kind])
            for c in range(MEAS_DIM[kind]):
                d = np.zeros(MEAS_DIM[kind])
                d[c] = h
                gp = build_graph(perturb_measurement(problem, kind, m, d), cfg, validate=False)[0]
                gm = build_graph(perturb_measurement(problem, kind, m, -d), cfg, validate=False)[0]
                num[c] = (2 * gp.error(values) - 2 * gm.error(values)) / (2 * h)
            np.testing.assert_allclose(grad[row], num, atol=1e-5 * max(1.0, np.abs(num).max()), err_msg=kind)


def test_shapes_and_frames():
    problem, _, _ = make_problem(10, noise=1.0, loops=((1, 8),))
    result = solve(problem, BackendConfig())
    lin = measurement_linearization(problem, BackendConfig(), result.T_world_body, result.v_world)
    assert lin["vo"].jacobian.shape == (9, 6, 6) and lin["imu_rot"].jacobian.shape == (9, 3, 3)
    assert lin["tv"].residual.shape == (9, 3) and lin["loop"].frames.tolist() == [[1, 8]]
    np.testing.assert_array_equal(lin["dv"].measurement, np.arange(9))
    np.testing.assert_array_equal(lin["vo"].frames[:, 1] - lin["vo"].frames[:, 0], 1)


@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_measurement_jacobians_with_bias_states_match_numerical_derivatives(imu_frame):
    """backend.imu_bias 'estimate': the bias-aware residuals at given biases, and their derivatives with
    respect to the same measurements (dR, dp, dv), against central differences on the GTSAM graph."""
    from factors.pvgo import B

    problem, _, _ = make_problem(8, noise=1.0, seed=12)
    rng = np.random.default_rng(2)
    J = np.zeros((7, 9, 6))
    J[:, 0:3, 3:6] = -0.1 * np.eye(3) + rng.normal(0, 0.01, (7, 3, 3))
    J[:, 3:9, :] = rng.normal(0, 0.05, (7, 6, 6))
    problem = dataclasses.replace(problem, bias_jac=J)
    cfg = BackendConfig(imu_frame=imu_frame, loop_robust="none", imu_bias="estimate")
    result = solve(problem, cfg)
    assert result.bias is not None
    T = np.stack([Tk @ se3_exp(rng.normal(0, 0.05, 6)) for Tk in result.T_world_body])
    v = result.v_world + rng.normal(0, 0.05, result.v_world.shape)
    b = result.bias + rng.normal(0, 0.05, result.bias.shape)
    lin = measurement_linearization(problem, cfg, T, v, b)
    values = gtsam.Values()
    for k in range(T.shape[0]):
        values.insert(X(k), gtsam.Pose3(T[k]))
        values.insert(V(k), v[k].copy())
        values.insert(B(k), gtsam.imuBias.ConstantBias(b[k, :3], b[k, 3:]))
    h = 1e-6
    for kind in ("imu_rot", "tv", "dv"):
        kl = lin[kind]
        for row in (0, len(kl.measurement) - 1):
            m = int(kl.measurement[row])
            np.testing.assert_allclose(kl.residual[row], whitened_residual(problem, cfg, values, kind, m), atol=1e-9)
            J_num = np.empty((3, 3))
            for c in range(3):
                d = np.zeros(3)
                d[c] = h
                rp = whitened_residual(perturb_measurement(problem, kind, m, d), cfg, values, kind, m)
                rm = whitened_residual(perturb_measurement(problem, kind, m, -d), cfg, values, kind, m)
                J_num[:, c] = (rp - rm) / (2 * h)
            np.testing.assert_allclose(
                kl.jacobian[row], J_num, atol=1e-6 * max(1.0, np.abs(J_num).max()), err_msg=f"{kind} {m}"
            )
