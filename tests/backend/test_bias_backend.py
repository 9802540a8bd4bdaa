"""IMU bias states in the back-end (backend.imu_bias): a small graph from a biased IMU recovers the
bias with every GTSAM solver, the batched LM objective equals the CustomFactor graph, and 'none'
is exactly the paper's four-constraint graph."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from factors.pvgo import B
from islam_gtsam.backend.batched import PVGOObjective
from islam_gtsam.backend.graph import build_graph, imu_constants
from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.backend.solvers import solve
from islam_gtsam.config import BackendConfig
from islam_gtsam.frontend.preintegration import preintegrate
from islam_gtsam.geometry.lie import invert_se3, so3_exp, so3_log

G = np.array([0.0, 0.0, -9.81])
B_TRUE = np.array([0.08, -0.05, 0.12, 0.006, -0.004, 0.005])  # [acc, gyro]


def biased_flight(seconds=8.0, rate_hz=200, every=10, bias=B_TRUE, vo_noise=0.0, seed=0):
    """A smooth flight, its biased IMU preintegrated per frame pair (bias Jacobians included), exact
    (or noisy) VO, and the true poses [N, 4, 4]."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    M = int(seconds * rate_hz) + 1
    t = np.arange(M) * dt
    w = np.column_stack([0.3 * np.sin(0.7 * t), 0.4 * np.sin(0.5 * t + 1.0), 0.5 * np.cos(0.3 * t)])
    a = np.column_stack([0.8 * np.sin(0.9 * t), 0.6 * np.cos(1.1 * t), 0.4 * np.sin(1.3 * t)])
    R, p, v = np.eye(3), np.zeros(3), np.array([0.5, 0.0, 0.1])
    Rs, ps, vs, f = [], [], [], []
    for n in range(M):  # Euler: exactly what the 'euler' preintegration undoes
        Rs.append(R), ps.append(p), vs.append(v)
        f.append(R.T @ (a[n] - G))
        p = p + v * dt + 0.5 * a[n] * dt * dt
        v = v + a[n] * dt
        R = R @ so3_exp(w[n] * dt)
    t_ns = np.round(t * 1e9).astype(np.int64)
    frames = np.arange(0, M, every)
    pre = preintegrate(t_ns, torch.tensor(w + bias[3:]), torch.tensor(np.array(f) + bias[:3]), t_ns[frames],
                       gyro_psd=1.6968e-4**2, acc_psd=2.0e-3**2, scheme="euler")
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    for i, n in enumerate(frames):
        T[i, :3, :3], T[i, :3, 3] = Rs[n], ps[n]
    T_vo = np.stack([invert_se3(T[i]) @ T[i + 1] for i in range(len(frames) - 1)])
    if vo_noise:
        for k in range(len(T_vo)):
            T_vo[k, :3, :3] = T_vo[k, :3, :3] @ so3_exp(rng.normal(0, vo_noise, 3))
            T_vo[k, :3, 3] += rng.normal(0, vo_noise, 3)
    sigma_vo = max(vo_noise, 1e-5)
    problem = PVGOProblem(dt_s=pre.dt_s.numpy(), T_vo=T_vo, dR_imu=pre.dR.numpy(), dp_imu=pre.dp.numpy(),
                          dv_imu=pre.dv.numpy(), gravity_world=G, T_world_body0=T[0], v_world0=vs[0],
                          bias_jac=pre.bias_jac.numpy(), cov_imu=pre.cov.numpy(),
                          cov_vo=np.tile(np.eye(6) * sigma_vo**2, (len(T_vo), 1, 1)))
    return problem, T


def _cfg(**kw):
    """Physical noise (the preintegration's covariances, the VO's): the bias is estimated from the data
    (with the paper's weights its prior holds it; backend/graph.py)."""
    return BackendConfig(init="vo", **{"use_covariances": True, **kw})


def _rot_err_deg(T, T_true):
    return max(np.degrees(np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3]))) for a, b in zip(T, T_true))


@pytest.mark.parametrize("solver", ["lm", "isam2", "window"])
def test_a_small_graph_recovers_a_known_bias(solver):
    """5 s of flight, VO with 1 mrad / 1 mm noise per frame pair (1.5e-3 rad/s of bias noise over 5 s):
    every solver finds the IMU's bias and the
    trajectory is several times closer to the truth than without bias states."""
    problem, T_true = biased_flight(seconds=5.0, vo_noise=1e-3)
    res = solve(problem, _cfg(solver=solver, window_size=40))
    if solver == "lm":
        assert res.converged
    assert res.bias is not None and res.bias.shape == (problem.num_frames, 6)
    est = res.bias.mean(0)
    if solver == "window":  # windows of 2 s, chained through the bias marginal: a noisier estimate
        assert np.linalg.norm(est[3:] - B_TRUE[3:]) < 0.6 * np.linalg.norm(B_TRUE[3:])
        assert np.linalg.norm(est[:3] - B_TRUE[:3]) < 0.5 * np.linalg.norm(B_TRUE[:3])
    else:
        np.testing.assert_allclose(est[3:], B_TRUE[3:], atol=1.5e-3)  # gyro: rad/s (truth up to 6e-3)
        np.testing.assert_allclose(est[:3], B_TRUE[:3], atol=1.5e-2)  # accelerometer: m/s^2 (truth up to 0.12)
    err = np.linalg.norm(res.T_world_body[:, :3, 3] - T_true[:, :3, 3], axis=1).max()
    none = solve(problem, _cfg(solver=solver, window_size=40, imu_bias="none"))
    err_none = np.linalg.norm(none.T_world_body[:, :3, 3] - T_true[:, :3, 3], axis=1).max()
    assert none.bias is None
    assert err < (0.5 if solver == "window" else 0.3) * err_none, (err, err_none)


def test_with_the_papers_weights_the_gyro_bias_is_partly_seen():
    """backend.imu_bias 'estimate' with the paper's weights (IMU terms ~10^4 weaker than the IMU's noise):
    the weak prior lets the gyro bias move towards the truth from 5 s of data; the solve converges."""
    problem, _ = biased_flight(seconds=5.0, vo_noise=1e-3)
    res = solve(problem, _cfg(use_covariances=False))
    assert res.converged
    assert np.linalg.norm(res.bias.mean(0)[3:] - B_TRUE[3:]) < 0.6 * np.linalg.norm(B_TRUE[3:])


def test_batched_objective_equals_the_custom_factor_graph_with_bias_keys():
    problem, _ = biased_flight(seconds=2.0, vo_noise=1e-3)
    cfg = _cfg()
    graph, values, index = build_graph(problem, cfg)
    assert index.has_bias and "bias" in index.kinds
    rng = np.random.default_rng(1)
    moved = gtsam.Values(values)  # a state off the measurements, biases non-zero
    for k in range(problem.num_frames):
        moved.update(B(k), gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.005, 3)))
    delta = gtsam.VectorValues()
    for key in moved.keys():
        delta.insert(key, rng.normal(0, 1e-2, moved.zeroVectors().at(key).shape[0]))
    moved = moved.retract(delta)
    objective = PVGOObjective(graph, index, problem, cfg.imu_frame, imu_constants(problem),
                              np.arange(problem.num_frames))
    assert objective.error(moved) == pytest.approx(graph.error(moved), rel=1e-10)
    ordering = graph.orderingCOLAMD()
    a = objective.linearize(moved).optimize(ordering)
    b = graph.linearize(moved).optimize(ordering)
    for key in moved.keys():
        np.testing.assert_allclose(a.at(key), b.at(key), atol=1e-9)


def test_imu_bias_none_is_the_four_constraint_graph():
    """With imu_bias 'none' the bias Jacobians change nothing: same factors, same error, same solution as a
    problem without them; and estimate without Jacobians falls back to the same graph."""
    problem, _ = biased_flight(seconds=2.0, vo_noise=1e-3)
    plain = dataclasses.replace(problem, bias_jac=None)
    g1, v1, i1 = build_graph(problem, _cfg(imu_bias="none"))
    g2, v2, i2 = build_graph(plain, _cfg(imu_bias="estimate"))
    assert not i1.has_bias and not i2.has_bias and i1.kinds == i2.kinds and "bias" not in i1.kinds
    assert g1.error(v1) == g2.error(v2)
    assert all(not v1.exists(B(k)) for k in range(problem.num_frames))
    r1, r2 = solve(problem, _cfg(imu_bias="none")), solve(plain, _cfg())
    np.testing.assert_array_equal(r1.T_world_body, r2.T_world_body)
    assert r1.cost == r2.cost


def test_dead_reckoning_frame_with_bias_states_solves():
    """imu_frame 'dead_reckoning' rotates the deltas by the IMU's own orientation, which a gyro bias tilts
    too (a constant the bias states cannot undo; measured here: gyro bias off by up to 8e-3 rad/s, so
    imu_frame 'graph' is the one to estimate biases with): the bias states enter its C_txv / C_dv
    through R_dr J db, and the solve runs to convergence."""
    problem, _ = biased_flight(seconds=5.0, vo_noise=1e-3)
    res = solve(problem, _cfg(imu_frame="dead_reckoning"))
    assert res.converged and res.bias is not None
    assert np.all(np.isfinite(res.bias)) and np.abs(res.bias[:, 3:]).max() < 0.05
