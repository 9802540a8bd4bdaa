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
    pre = preintegrate(
        t_ns,
        torch.tensor(w + bias[3:]),
        torch.tensor(np.array(f) + bias[:3]),
        t_ns[frames],
        gyro_psd=1.6968e-4**2,
        acc_psd=2.0e-3**2,
        scheme="euler",
    )
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    for i, n in enumerate(frames):
        T[i, :3, :3], T[i, :3, 3] = Rs[n], ps[n]
    T_vo = np.stack([invert_se3(T[i]) @ T[i + 1] for i in range(len(frames) - 1)])
    if vo_noise:
        for k in range(len(T_vo)):
            T_vo[k, :3, :3] = T_vo[k, :3, :3] @ so3_exp(rng.normal(0, vo_noise, 3))
            T_vo[k, :3, 3] += rng.normal(0, vo_noise, 3)
    sigma_vo = max(vo_noise, 1e-5)
    problem = PVGOProblem(
        dt_s=pre.dt_s.numpy(),
        T_vo=T_vo,
        dR_imu=pre.dR.numpy(),
        dp_imu=pre.dp.numpy(),
        dv_imu=pre.dv.numpy(),
        gravity_world=G,
        T_world_body0=T[0],
        v_world0=vs[0],
        bias_jac=pre.bias_jac.numpy(),
        cov_imu=pre.cov.numpy(),
        cov_vo=np.tile(np.eye(6) * sigma_vo**2, (len(T_vo), 1, 1)),
    )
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
    objective = PVGOObjective(
        graph, index, problem, cfg.imu_frame, imu_constants(problem), np.arange(problem.num_frames)
    )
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


def test_the_random_walk_is_on_the_absolute_bias_when_the_front_end_biases_change():
    """bias_hat (the biases the front-end removed per pair) ramps while the sensor's bias is constant:
    the states that put b_hat + B at the true bias cost nothing in the random walk; without bias_hat
    the walk would have to absorb the ramp."""
    from islam_gtsam.backend.graph import insert_states

    problem, T = biased_flight(seconds=4.0)
    K = problem.num_frames - 1
    ramp = np.linspace(0.0, 1.0, K)[:, None] * np.r_[0.05, -0.03, 0.04, 0.02, -0.01, 0.015]
    problem = dataclasses.replace(problem, bias_hat=ramp)  # only the walk is checked: the deltas stay as they are
    cfg = _cfg()
    graph, _, index = build_graph(problem, cfg)
    b_state = np.concatenate([B_TRUE[None] - ramp, B_TRUE[None] - ramp[-1:]])  # b_hat + B = B_TRUE
    values = gtsam.Values()
    v = np.zeros((problem.num_frames, 3))
    insert_states(values, T, v, bias=b_state)
    walk = sum(2.0 * graph.at(s).error(values) for s in index.slots("bias"))
    assert walk < 1e-18
    no_hat = dataclasses.replace(problem, bias_hat=None)
    g2, _, i2 = build_graph(no_hat, cfg)
    assert sum(2.0 * g2.at(s).error(values) for s in i2.slots("bias")) > 1e3
    # measured walk = b_hat_k - b_hat_k+1, the last state's as the last pair's
    from islam_gtsam.backend.graph import bias_steps

    steps = bias_steps(problem)
    np.testing.assert_allclose(steps[:-1], ramp[:-1] - ramp[1:])
    np.testing.assert_allclose(steps[-1], 0.0)


def test_front_end_bias_hat_is_the_time_average_of_what_it_removed():
    """ImuMeasurements.bias_hat: a given bias is removed everywhere (bias_hat = it, [acc, gyro]); a bias
    that switches inside an interval is time-averaged over the interval (zero-order hold)."""
    from islam_gtsam.data.sequence import ImuSamples
    from islam_gtsam.frontend.imu import ImuFrontend, interval_means

    t_ns = np.arange(0, 1_000_000_001, 5_000_000, dtype=np.int64)  # 200 Hz, 1 s
    x = np.zeros((len(t_ns), 2))
    x[t_ns >= 515_000_000, 0] = 1.0  # switches at a sample inside the 0.5-0.6 s interval
    x[:, 1] = np.arange(len(t_ns))
    cam = np.arange(0, 1_000_000_001, 100_000_000, dtype=np.int64)
    m = interval_means(t_ns, x, cam)
    np.testing.assert_allclose(m[:5, 0], 0.0)
    assert m[5, 0] == pytest.approx(0.85)  # 85 ms of the 100 ms at 1
    np.testing.assert_allclose(m[6:, 0], 1.0)
    np.testing.assert_allclose(m[:, 1], np.arange(10) * 20 + 9.5)  # sample n held over [n, n+1)
    imu = ImuSamples(
        t_ns=t_ns, gyro_rad_s=np.zeros((len(t_ns), 3)), accel_m_s2=np.tile([0.0, 0.0, 9.81], (len(t_ns), 1))
    )
    meas = ImuFrontend().measure(imu, cam, bias_gyro=np.r_[0.01, 0.02, 0.03], bias_acc=np.r_[0.1, 0.2, 0.3])
    np.testing.assert_allclose(meas.bias_hat, np.tile([0.1, 0.2, 0.3, 0.01, 0.02, 0.03], (10, 1)), atol=1e-12)
    assert ImuFrontend().measure(imu, cam).bias_hat is None  # nothing removed


@pytest.mark.parametrize("robust", [None, "dcs"])
def test_the_absolute_bias_is_bias_hat_plus_the_states_on_every_solve_path(robust):
    """The front-end removed part of the sensor's bias (bias_hat): the states estimate the rest, and the
    result reports b_hat + B (PVGOResult.absolute_bias, summary 'bias_abs_mean') at the sensor's bias,
    also through the robust loop solve (which returned no bias before)."""
    from islam_gtsam.backend.problem import LoopEdge
    from islam_gtsam.config import LoopConfig

    b_hat = np.array([0.05, -0.02, 0.06, 0.004, -0.001, 0.002])
    problem, T = biased_flight(seconds=5.0, bias=B_TRUE - b_hat, vo_noise=1e-3)
    problem = dataclasses.replace(problem, bias_hat=np.tile(b_hat, (problem.num_frames - 1, 1)))
    loop_cfg = None
    if robust:
        i, j = 2, problem.num_frames - 3
        cov = np.diag([1e-6] * 3 + [1e-4] * 3)
        problem = dataclasses.replace(problem, loops=[LoopEdge(i, j, invert_se3(T[i]) @ T[j], cov)])
        loop_cfg = LoopConfig(robust=robust)
    res = solve(problem, _cfg(), loop_cfg)
    assert res.bias is not None and res.bias_hat is not None
    np.testing.assert_allclose(res.bias.mean(0)[3:], (B_TRUE - b_hat)[3:], atol=1.5e-3)
    est = np.asarray(res.summary()["bias_abs_mean"])
    np.testing.assert_allclose(est, res.absolute_bias().mean(0))
    np.testing.assert_allclose(est[3:], B_TRUE[3:], atol=1.5e-3)
    np.testing.assert_allclose(est[:3], B_TRUE[:3], atol=1.5e-2)
