"""The GTSAM back-end: graph building, the Python-driven LM, iSAM2 and the window solver."""

from __future__ import annotations

import dataclasses
import itertools
import logging

import gtsam
import numpy as np
import pytest

from factors.pvgo import V, X
from islam_gtsam.backend import build_graph, levenberg_marquardt, solve
from islam_gtsam.backend.batched import PVGOObjective
from islam_gtsam.backend.graph import extract_states, imu_constants
from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.backend.solvers import LMParams, window_ranges
from islam_gtsam.config import BackendConfig
from islam_gtsam.geometry.lie import invert_se3, se3_exp, se3_log, so3_log
from tests.factors.pvgo_truth import make_problem

LOOPS = ((2, 33), (5, 36), (10, 38))


def numpy_cost(problem, cfg, T, v):
    """L = sum_type |w r|^2 from DESIGN.md section 2, written independently in numpy (no robust kernel)."""
    g = problem.gravity_world
    R_dr = problem.R_world_body_dr
    # C_VO's weights per block: [omega] rows w_vo_rot, [v] rows w_vo_trans (each w_vo when unset)
    w_rt = np.array(
        [cfg.w_vo if cfg.w_vo_rot is None else cfg.w_vo_rot] * 3
        + [cfg.w_vo if cfg.w_vo_trans is None else cfg.w_vo_trans] * 3
    )
    L = 0.0
    for k in range(problem.num_frames - 1):
        dt = problem.dt_s[k]
        Ri = T[k, :3, :3] if cfg.imu_frame == "graph" else R_dr[k]
        r_vo = se3_log(invert_se3(problem.T_vo[k]) @ invert_se3(T[k]) @ T[k + 1])
        r_rot = so3_log(problem.dR_imu[k].T @ T[k, :3, :3].T @ T[k + 1, :3, :3])
        r_tv = (T[k + 1, :3, 3] - T[k, :3, 3]) - (v[k] * dt + Ri @ problem.dp_imu[k] + 0.5 * g * dt * dt)
        r_dv = Ri @ problem.dv_imu[k] + g * dt - (v[k + 1] - v[k])
        L += np.sum((w_rt * r_vo) ** 2) + cfg.w_imu_rot**2 * r_rot @ r_rot
        L += cfg.w_tv**2 * r_tv @ r_tv + cfg.w_dv**2 * r_dv @ r_dv
    for e in problem.loops:
        r = se3_log(invert_se3(e.T_bi_bj) @ invert_se3(T[e.i]) @ T[e.j])
        L += np.sum((w_rt * r) ** 2)
    r0 = se3_log(invert_se3(problem.T_world_body0) @ T[0])
    L += r0[:3] @ r0[:3] / cfg.prior_sigma_rot**2 + r0[3:] @ r0[3:] / cfg.prior_sigma_pos_m**2
    if problem.v_world0 is not None:
        dv0 = v[0] - problem.v_world0
        L += dv0 @ dv0 / cfg.prior_sigma_vel_m_s**2
    return L


def perturbed_state(T, v, rng, scale=0.05):
    Tp = np.stack([Tk @ se3_exp(rng.normal(0, scale, 6)) for Tk in T])
    return Tp, v + rng.normal(0, scale, v.shape)


def values_of(T, v):
    values = gtsam.Values()
    for k in range(T.shape[0]):
        values.insert(X(k), gtsam.Pose3(T[k]))
        values.insert(V(k), v[k].copy())
    return values


def ate(T, T_true):
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - T_true[:, :3, 3]) ** 2, axis=1))))


# ---------------------------------------------------------------- graph
@pytest.mark.parametrize("vo_split", [None, (40.0, 3.0)])
@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_graph_error_is_half_the_weighted_cost_of_section2(imu_frame, vo_split):
    """Also with separate rotation / translation weights of C_VO (and of loop edges without a covariance)."""
    problem, T, v = make_problem(20, noise=1.0, loops=((1, 15), (3, 18)), seed=2)
    cfg = BackendConfig(imu_frame=imu_frame, loop_robust="none", w_vo=4.0, w_dv=0.3, w_imu_rot=2.0, w_tv=0.5)
    if vo_split is not None:
        cfg = dataclasses.replace(cfg, w_vo_rot=vo_split[0], w_vo_trans=vo_split[1])
    graph, _, index = build_graph(problem, cfg)
    Tp, vp = perturbed_state(T, v, np.random.default_rng(0))
    values = values_of(Tp, vp)
    assert 2.0 * graph.error(values) == pytest.approx(numpy_cost(problem, cfg, Tp, vp), rel=1e-9)
    sums = index.residual_sums(graph, values)
    assert sum(sums.values()) == pytest.approx(2.0 * graph.error(values), rel=1e-12)
    n = problem.num_frames - 1
    assert [index.kinds.count(k) for k in ("vo", "imu_rot", "tv", "dv", "loop", "prior")] == [n, n, n, n, 2, 2]


def test_vo_weights_fall_back_to_w_vo_and_reject_half_zero():
    from islam_gtsam.backend.graph import NoiseModels, vo_sigmas, vo_weights
    from islam_gtsam.errors import IslamError

    assert vo_weights(BackendConfig(w_vo=4.0)) == (4.0, 4.0)
    assert vo_weights(BackendConfig(w_vo=4.0, w_vo_rot=500.0)) == (500.0, 4.0)
    assert vo_weights(BackendConfig(w_vo=4.0, w_vo_trans=30.0)) == (4.0, 30.0)
    np.testing.assert_allclose(vo_sigmas(BackendConfig(w_vo_rot=500.0, w_vo_trans=30.0)), [2e-3] * 3 + [1 / 30] * 3)
    problem, _, _ = make_problem(5, noise=1.0)
    # paper-exact: both unset is the isotropic model the paper's weight gives
    iso = NoiseModels(problem, BackendConfig(w_vo=4.0), imu_constants(problem)).vo(0)
    assert isinstance(iso, gtsam.noiseModel.Isotropic)
    diag = NoiseModels(problem, BackendConfig(w_vo_rot=500.0, w_vo_trans=30.0), imu_constants(problem)).vo(0)
    np.testing.assert_allclose(diag.sigmas(), [2e-3] * 3 + [1 / 30] * 3)
    with pytest.raises(IslamError, match="one of them is 0"):
        vo_weights(BackendConfig(w_vo=4.0, w_vo_rot=0.0))
    with pytest.raises(IslamError, match="w_vo_trans"):
        vo_weights(BackendConfig(w_vo_trans=float("nan")))
    # both zero leaves C_VO out, as w_vo 0 does
    graph, _, index = build_graph(problem, BackendConfig(w_vo_rot=0.0, w_vo_trans=0.0))
    assert "vo" not in index.kinds


@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_zero_cost_at_the_true_state(imu_frame):
    problem, T, v = make_problem(25, noise=0.0, loops=((2, 20),))
    graph, _, _ = build_graph(problem, BackendConfig(imu_frame=imu_frame))
    assert graph.error(values_of(T, v)) < 1e-18


def test_covariance_noise_models_give_mahalanobis_cost():
    problem, T, v = make_problem(12, noise=1.0, seed=4)
    rng = np.random.default_rng(1)
    m = problem.num_frames - 1
    A = rng.normal(size=(m, 6, 6)) * 0.1
    B = rng.normal(size=(m, 9, 9)) * 0.1
    cov_vo = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(6)
    cov_imu = B @ np.swapaxes(B, 1, 2) + 0.01 * np.eye(9)
    problem = dataclasses.replace(problem, cov_vo=cov_vo, cov_imu=cov_imu)
    cfg = BackendConfig(use_covariances=True, imu_frame="dead_reckoning")
    graph, _, index = build_graph(problem, cfg)
    Tp, vp = perturbed_state(T, v, rng)
    values = values_of(Tp, vp)
    R = problem.R_world_body_dr
    g = problem.gravity_world
    expected = {"vo": 0.0, "imu_rot": 0.0, "tv": 0.0, "dv": 0.0}
    for k in range(m):
        dt = problem.dt_s[k]
        r_vo = se3_log(invert_se3(problem.T_vo[k]) @ invert_se3(Tp[k]) @ Tp[k + 1])
        r_rot = so3_log(problem.dR_imu[k].T @ Tp[k, :3, :3].T @ Tp[k + 1, :3, :3])
        r_tv = Tp[k + 1, :3, 3] - Tp[k, :3, 3] - vp[k] * dt - R[k] @ problem.dp_imu[k] - 0.5 * g * dt * dt
        r_dv = R[k] @ problem.dv_imu[k] + g * dt - (vp[k + 1] - vp[k])
        expected["vo"] += r_vo @ np.linalg.solve(cov_vo[k], r_vo)
        expected["imu_rot"] += r_rot @ np.linalg.solve(cov_imu[k][:3, :3], r_rot)
        C_p = R[k] @ cov_imu[k][3:6, 3:6] @ R[k].T
        C_v = R[k] @ cov_imu[k][6:9, 6:9] @ R[k].T
        expected["tv"] += r_tv @ np.linalg.solve(C_p, r_tv)
        expected["dv"] += r_dv @ np.linalg.solve(C_v, r_dv)
    sums = index.residual_sums(graph, values)
    for kind, value in expected.items():
        assert sums[kind] == pytest.approx(value, rel=1e-8), kind


@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
@pytest.mark.parametrize("use_cov", [False, True])
def test_batched_objective_equals_the_custom_factor_graph(imu_frame, use_cov):
    """The LM's vectorized custom terms give the same error and normal equations as the CustomFactors."""
    problem, T, v = make_problem(15, noise=1.0, loops=((1, 12),), seed=5)
    if use_cov:
        rng = np.random.default_rng(2)
        B = rng.normal(size=(14, 9, 9)) * 0.1
        problem = dataclasses.replace(problem, cov_imu=B @ np.swapaxes(B, 1, 2) + 0.01 * np.eye(9))
    cfg = BackendConfig(imu_frame=imu_frame, use_covariances=use_cov)
    graph, _, index = build_graph(problem, cfg)
    objective = PVGOObjective(graph, index, problem, imu_frame, imu_constants(problem), np.arange(15))
    Tp, vp = perturbed_state(T, v, np.random.default_rng(3), 0.2)
    values = values_of(Tp, vp)
    assert objective.error(values) == pytest.approx(graph.error(values), rel=1e-10)
    H_ref = graph.linearize(values).augmentedHessian()
    H = objective.linearize(values).augmentedHessian()
    np.testing.assert_allclose(H, H_ref, atol=1e-9 * np.abs(H_ref).max())


# ---------------------------------------------------------------- LM
@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_python_lm_matches_gtsam_levenberg_marquardt(imu_frame):
    """Same minimum as GTSAM's own LevenbergMarquardtOptimizer on the same graph (small N, so its
    Values copies are affordable)."""
    problem, T, v = make_problem(40, noise=1.0, loops=LOOPS, seed=1)
    cfg = BackendConfig(imu_frame=imu_frame, init="imu")
    graph, initial, _ = build_graph(problem, cfg)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(100)
    reference = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    result = solve(problem, cfg)
    assert result.converged
    assert result.cost == pytest.approx(2.0 * graph.error(reference), rel=1e-6)
    T_ref, v_ref = extract_states(reference, range(problem.num_frames))
    np.testing.assert_allclose(result.T_world_body, T_ref, atol=1e-5)
    np.testing.assert_allclose(result.v_world, v_ref, atol=1e-5)
    assert result.cost < result.cost_initial
    assert sum(result.residual_norms.values()) == pytest.approx(result.cost, rel=1e-9)
    assert result.T_world_body.dtype == np.float64 and result.T_world_body.shape == (40, 4, 4)
    assert result.solver == "lm" and result.iterations >= 1 and result.time_s > 0


def test_lm_returns_to_the_truth_from_a_perturbed_start():
    problem, T, v = make_problem(30, noise=0.0, loops=((2, 25), (5, 28)))
    cfg = BackendConfig()
    graph, _, index = build_graph(problem, cfg)
    Tp, vp = perturbed_state(T, v, np.random.default_rng(9), 0.1)
    objective = PVGOObjective(graph, index, problem, cfg.imu_frame, imu_constants(problem), np.arange(30))
    out, stats = levenberg_marquardt(graph, values_of(Tp, vp), LMParams(relative_tolerance=1e-14), objective=objective)
    assert stats.converged and stats.error_final < 1e-14
    T_out, v_out = extract_states(out, range(30))
    np.testing.assert_allclose(T_out, T, atol=1e-6)
    np.testing.assert_allclose(v_out, v, atol=1e-6)


def test_vo_and_imu_initialization_reach_the_same_minimum():
    problem, T, _ = make_problem(40, noise=1.0, loops=LOOPS, seed=3)
    a = solve(problem, BackendConfig(init="imu"))
    b = solve(problem, BackendConfig(init="vo"))
    assert a.converged and b.converged
    assert a.cost == pytest.approx(b.cost, rel=1e-6)
    np.testing.assert_allclose(a.T_world_body, b.T_world_body, atol=1e-5)
    assert ate(a.T_world_body, T) < 0.5


def test_unknown_first_velocity_is_still_solved():
    problem, T, v = make_problem(30, noise=0.0, with_v0=False)
    result = solve(problem, BackendConfig(relative_tolerance=1e-14))
    assert result.converged
    np.testing.assert_allclose(result.v_world, v, atol=1e-5)


def test_invalid_vo_edges_are_left_out():
    problem, T, v = make_problem(20, noise=0.0)
    valid = np.ones(19, dtype=bool)
    valid[[4, 5]] = False
    T_vo = problem.T_vo.copy()
    T_vo[4] = np.nan  # an unusable front-end output, flagged
    problem = dataclasses.replace(problem, vo_valid=valid, T_vo=T_vo)
    graph, _, index = build_graph(problem, BackendConfig())
    assert index.kinds.count("vo") == 17
    result = solve(problem, BackendConfig(relative_tolerance=1e-14))
    np.testing.assert_allclose(result.T_world_body, T, atol=1e-6)


def test_not_converging_is_reported_and_logged(caplog):
    problem, _, _ = make_problem(30, noise=1.0, loops=((2, 25),))
    with caplog.at_level(logging.WARNING):
        result = solve(problem, BackendConfig(max_iterations=1, init="imu"))
    assert not result.converged
    assert "max_iterations" in result.info["reason"]
    assert any("did not converge" in r.message for r in caplog.records)


# ---------------------------------------------------------------- iSAM2
@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_isam2_reaches_the_batch_minimum(imu_frame):
    problem, T, _ = make_problem(40, noise=1.0, loops=LOOPS, seed=6)
    lm = solve(problem, BackendConfig(imu_frame=imu_frame))
    inc = solve(problem, BackendConfig(imu_frame=imu_frame, solver="isam2"))
    assert inc.converged and inc.solver == "isam2"
    assert inc.cost == pytest.approx(lm.cost, rel=1e-4)
    assert inc.info["gauss_newton_relative_decrease"] < 1e-4
    np.testing.assert_allclose(inc.T_world_body[:, :3, 3], lm.T_world_body[:, :3, 3], atol=5e-3)
    lat = inc.info["update_latency_s"]
    assert lat.shape == (40,) and np.all(lat > 0)
    assert inc.info["latency_median_s"] <= inc.info["latency_max_s"]


def test_isam2_reaches_the_batch_minimum_with_a_diagonal_vo():
    problem, _, _ = make_problem(40, noise=1.0, loops=LOOPS[:1], seed=7)
    cfg = BackendConfig(w_vo_rot=30.0, w_vo_trans=2.0)
    lm = solve(problem, cfg)
    inc = solve(problem, dataclasses.replace(cfg, solver="isam2"))
    assert lm.converged and inc.converged
    assert inc.cost == pytest.approx(lm.cost, rel=1e-4)
    np.testing.assert_allclose(inc.T_world_body[:, :3, 3], lm.T_world_body[:, :3, 3], atol=5e-3)


def test_isam2_recovers_the_truth_with_exact_measurements():
    problem, T, v = make_problem(30, noise=0.0, loops=((2, 25),))
    result = solve(problem, BackendConfig(solver="isam2"))
    np.testing.assert_allclose(result.T_world_body, T, atol=1e-6)
    np.testing.assert_allclose(result.v_world, v, atol=1e-6)


def test_isam2_without_first_velocity_and_first_vo_edge():
    """Seen on real EuRoC: unknown v0 and an unusable first VO pair made the first update singular."""
    problem, _, _ = make_problem(30, noise=1.0, with_v0=False, seed=3)
    valid = np.ones(29, dtype=bool)
    valid[0] = False
    problem = dataclasses.replace(problem, vo_valid=valid)
    result = solve(problem, BackendConfig(solver="isam2"))
    lm = solve(problem, BackendConfig())
    assert result.converged
    assert result.cost == pytest.approx(lm.cost, rel=1e-3)  # the weak prior barely pulls
    np.testing.assert_allclose(result.T_world_body[:, :3, 3], lm.T_world_body[:, :3, 3], atol=1e-3)


# ---------------------------------------------------------------- window
def test_window_ranges_share_their_boundary_frame():
    ws = window_ranges(22, 8)
    assert [(w.start, w.stop) for w in ws] == [(0, 8), (7, 15), (14, 22)]
    assert [(w.start, w.stop) for w in window_ranges(9, 8)] == [(0, 8), (7, 9)]
    for a, b in itertools.pairwise(ws):
        assert a.stop - 1 == b.start


def test_window_solver_with_exact_measurements_is_the_truth():
    problem, T, v = make_problem(30, noise=0.0)
    result = solve(problem, BackendConfig(solver="window", window_size=8, relative_tolerance=1e-14))
    assert result.converged and result.info["windows"] == 5
    np.testing.assert_allclose(result.T_world_body, T, atol=1e-6)
    np.testing.assert_allclose(result.v_world, v, atol=1e-6)


def test_window_solver_is_no_better_than_batch_and_drops_long_loops(caplog):
    problem, _, _ = make_problem(40, noise=1.0, loops=LOOPS + ((22, 25),), seed=7)
    lm = solve(problem, BackendConfig())
    with caplog.at_level(logging.WARNING):
        win = solve(problem, BackendConfig(solver="window"))
    assert win.converged
    assert win.info["loops_dropped"] == 3
    assert any("loop edges span several windows" in r.message for r in caplog.records)
    assert win.cost >= lm.cost * (1 - 1e-9)
    # Each window starts where the previous one ended.
    assert sum(win.residual_norms.values()) == pytest.approx(win.cost, rel=1e-9)


def test_robust_loop_kernel_limits_an_outlier_loop():
    problem, T, _ = make_problem(40, noise=0.5, loops=LOOPS, seed=8)
    bad = LoopEdge(4, 35, se3_exp(np.array([0.5, -0.3, 0.8, 3.0, -2.0, 1.0])))
    problem = dataclasses.replace(problem, loops=[*problem.loops, bad])
    plain = solve(problem, BackendConfig(loop_robust="none"))
    huber = solve(problem, BackendConfig(loop_robust="huber"))
    cauchy = solve(problem, BackendConfig(loop_robust="cauchy", loop_robust_k=1.0))
    assert ate(cauchy.T_world_body, T) < ate(huber.T_world_body, T) < ate(plain.T_world_body, T)
