"""Solvers that never fail on a solvable graph, and initial values that do not diverge (issue 10).

The hover graphs are built from the real EuRoC V1_01 ground truth (shared data): its attitude
motion, with the positions shrunk about their mean to a hover, the camera revisiting the same
spot all the time, so loop edges a few frames apart are everywhere. With loop edges as stiff as a
well-conditioned PnP at a hover gives (sigma 1e-5), the first back-end's LM raised at its first
failed Cholesky factorization and its iSAM2 stopped at frame 40 (both measured on the old code:
docs/backend_gtsam.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math

import gtsam
import numpy as np
import pytest

from factors.pvgo import V, X
from islam_gtsam.backend import build_graph, levenberg_marquardt, solve
from islam_gtsam.backend.graph import initial_states
from islam_gtsam.backend.solvers import LMParams, exception_summary
from islam_gtsam.config import BackendConfig
from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import so3_exp
from islam_gtsam.paths import data_root

V1_01 = data_root() / "euroc/groundtruth/V1_01_easy.csv"
needs_v1_01 = pytest.mark.skipif(not V1_01.is_file(), reason=f"shared ground truth {V1_01} is absent (set ISLAM_DATA)")


def hover_problem(seconds: float, num_loops: int, loop_sigma: float, seed: int = 0):
    """(problem, truth T [N, 4, 4], v [N, 3]): a hover from V1_01's ground truth, short loops, unknown v0."""
    from islam_gtsam.testing.problems import (
        SyntheticNoise,
        load_source_groundtruth,
        make_problem_from_groundtruth,
        sample_frames,
    )

    gt = load_source_groundtruth("euroc")
    frames, _ = sample_frames(gt, int(seconds * 20), None, start_index=100)  # 20 Hz, in flight
    p = frames.T_world_body[:, :3, 3]
    shrink = 0.05
    T = frames.T_world_body.copy()
    T[:, :3, 3] = p.mean(0) + shrink * (p - p.mean(0))
    hover = GroundTruth(frames.t_ns, T, shrink * frames.v_world)
    noise = SyntheticNoise(loop_rot_rad=loop_sigma, loop_trans_m=loop_sigma)
    problem, _ = make_problem_from_groundtruth(
        hover, noise=noise, num_loops=num_loops, loop_radius_m=0.5, loop_min_gap=5, loop_max_gap=60, seed=seed
    )
    return dataclasses.replace(problem, v_world0=None), T, hover.v_world


def ate_m(T_true, T_est):
    return float(np.sqrt(np.mean(np.sum((T_true[:, :3, 3] - T_est[:, :3, 3]) ** 2, axis=1))))


def cost_at(problem, cfg, T, v):
    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    for k in range(T.shape[0]):
        values.insert(X(k), gtsam.Pose3(T[k]))
        values.insert(V(k), np.asarray(v[k], dtype=np.float64).copy())
    return 2.0 * graph.error(values)


# ---------------------------------------------------------------- failed factorizations
def test_exception_summary_never_empty():
    exc = RuntimeError(
        "\nIndeterminate linear system detected while working near variable\n"
        "8646911284551352321 (Symbol: x1).\n\nThrown when a linear system is ill-posed."
    )
    assert exception_summary(exc) == (
        "Indeterminate linear system detected while working near variable 8646911284551352321 (Symbol: x1)."
    )
    assert exception_summary(RuntimeError("")) == "RuntimeError"


def _free_velocity_gauge_graph():
    """A PVGO with no velocity prior and w_tv = 0: velocities enter only through C_dv (their
    differences), so a common velocity offset is a 3-dimensional null space of the Hessian."""
    from tests.factors.pvgo_truth import make_problem

    problem, T, v = make_problem(30, noise=1.0, with_v0=False, seed=4)
    cfg = BackendConfig(w_tv=0.0, init="vo")
    graph, values, _ = build_graph(problem, cfg, validate=False)
    return problem, cfg, graph, values, T, v


def test_lm_returns_when_the_system_is_singular_at_small_lambda(caplog):
    _, _, graph, values, _, v = _free_velocity_gauge_graph()
    # The undamped system cannot be factorized: that is what LM meets at a tiny lambda.
    with pytest.raises(RuntimeError):
        graph.linearize(values).optimize()
    params = LMParams(lambda_initial=1e-15, relative_tolerance=1e-12)
    with caplog.at_level(logging.DEBUG, logger="islam_gtsam.backend.solvers"):
        out, stats = levenberg_marquardt(graph, values, params, check=False)
    assert stats.failed_factorizations >= 1
    assert any("not factorizable" in r.getMessage() or "QR" in r.getMessage() for r in caplog.records)
    # The minimum: the same cost as with the gauge fixed by a velocity prior at the truth, which a
    # free offset leaves at zero cost (GTSAM's own LM on that well-posed graph is the reference).
    anchored = gtsam.NonlinearFactorGraph()
    anchored.push_back(graph)
    anchored.add(gtsam.PriorFactorPoint3(V(0), v[0].copy(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-14)
    p.setAbsoluteErrorTol(1e-16)
    reference = gtsam.LevenbergMarquardtOptimizer(anchored, values, p).optimize()
    assert stats.converged
    assert 2.0 * graph.error(out) == pytest.approx(2.0 * graph.error(reference), rel=1e-6)


@pytest.mark.parametrize("penalty", [1e9, math.nan, math.inf])
def test_lm_stops_cleanly_at_lambda_max_without_raising(caplog, penalty):
    """An objective that no step can lower from a non-minimum (every step costs more, or is not
    finite) ends with converged False and a warning, not an exception."""
    _, _, graph, values, _, _ = _free_velocity_gauge_graph()

    class Liar:
        def error(self, vals):
            return graph.error(vals) if vals is values else graph.error(vals) + penalty

        def linearize(self, vals):
            return graph.linearize(vals)

    with caplog.at_level(logging.WARNING, logger="islam_gtsam.backend.solvers"):
        _, stats = levenberg_marquardt(graph, values, LMParams(lambda_max=1e3), check=False, objective=Liar())
    assert not stats.converged and "no decrease possible" in stats.reason
    assert any("without converging" in r.getMessage() for r in caplog.records)


@needs_v1_01
@pytest.mark.slow
def test_hover_with_600_stiff_short_loops_is_solved_by_lm():
    """The case of issue 10 where LM stopped with an error (the old code raised at its first failed
    Cholesky factorization on this graph, with either init)."""
    problem, T_true, v_true = hover_problem(40.0, 600, 1e-5)
    assert len(problem.loops) == 600
    cfg = BackendConfig(init="vo", relative_tolerance=1e-6)
    lm = solve(problem, cfg)
    assert lm.converged
    assert lm.info["lm_failed_factorizations"] >= 1  # the path the old code raised on
    # The minimum lies below the cost at the truth, and near it.
    assert lm.cost < cost_at(problem, cfg, T_true, v_true)
    assert ate_m(T_true, lm.T_world_body) < 0.05  # short loops only: VO drift between them remains


@needs_v1_01
@pytest.mark.slow
def test_hover_with_stiff_short_loops_is_solved_by_isam2(caplog):
    """Half of that hover (20 s, 300 loops; the old iSAM2 stopped at frame 41): iSAM2 meets failed
    updates, recovers from them and ends at the batch optimum."""
    problem, T_true, _ = hover_problem(20.0, 300, 1e-5)
    cfg = BackendConfig(init="vo", relative_tolerance=1e-6)
    lm = solve(problem, cfg)
    # the custom-factor iSAM2 on Cholesky is the path that meets failed updates and must recover
    custom = dataclasses.replace(cfg, solver="isam2", formulation="custom", isam2_factorization="cholesky")
    with caplog.at_level(logging.WARNING, logger="islam_gtsam.backend.solvers"):
        isam = solve(problem, custom)
    assert isam.info["recoveries"], "iSAM2 was expected to meet a failed update here"
    assert any("iSAM2 update at frame" in r.getMessage() and "()" not in r.getMessage() for r in caplog.records)
    assert lm.converged and isam.converged
    assert isam.cost == pytest.approx(lm.cost, rel=1e-4)
    assert ate_m(T_true, isam.T_world_body) < 0.05
    # the default iSAM2 (native factors, QR) solves the same graph to the same optimum
    native = solve(problem, dataclasses.replace(cfg, solver="isam2"))
    assert native.converged and native.cost == pytest.approx(lm.cost, rel=1e-4)


def test_isam2_on_a_truly_unconstrained_graph_is_still_a_clear_error():
    from tests.factors.pvgo_truth import make_problem

    problem, _, _ = make_problem(20, noise=0.0)
    bad = dataclasses.replace(problem, vo_valid=np.zeros(problem.num_frames - 1, dtype=bool), loops=[])
    with pytest.raises(IslamError) as info:
        solve(bad, BackendConfig(solver="isam2", w_imu_rot=0.0))
    assert "()" not in str(info.value) and "Symbol: x" in str(info.value)


# ---------------------------------------------------------------- initialization
def biased_imu(problem, accel_bias_m_s2: np.ndarray, gyro_bias_rad_s: np.ndarray):
    """The problem with its preintegrated deltas from an IMU with constant biases (body frame)."""
    dt = problem.dt_s[:, None]
    dv = problem.dv_imu + accel_bias_m_s2[None] * dt
    dp = problem.dp_imu + 0.5 * accel_bias_m_s2[None] * dt**2
    dR = problem.dR_imu @ so3_exp(gyro_bias_rad_s[None] * dt)
    return dataclasses.replace(problem, dv_imu=dv, dp_imu=dp, dR_imu=dR, R_world_body_dr=None)


@needs_v1_01
@pytest.mark.slow
def test_vo_initialization_holds_on_a_long_sequence_with_a_biased_imu():
    """60 s of V1_01 (no loops) from an IMU with a constant bias: IMU dead reckoning drifts by
    hundreds of metres and LM does not recover from it (measured: 50 iterations, cost 3.8e4, ATE
    694 m); VO chaining stays within VO's own drift and LM converges from it to the minimum that LM
    started at the truth finds."""
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("euroc", 1200, seed=2)
    problem = biased_imu(synth.problem, np.array([0.1, -0.1, 0.1]), np.array([0.005, -0.005, 0.005]))
    T_true, v_true = synth.T_world_body, synth.v_world
    cfg_vo = BackendConfig(init="vo")
    cfg_imu = dataclasses.replace(cfg_vo, init="imu")
    assert BackendConfig().init == "vo"  # the default
    T_vo, v_vo = initial_states(problem, cfg_vo)
    T_imu, v_imu = initial_states(problem, cfg_imu)
    assert ate_m(T_true, T_imu) > 100.0
    assert ate_m(T_true, T_vo) < 2.0

    def rms(a, b):
        return float(np.sqrt(np.mean(np.sum((a - b) ** 2, 1))))

    # VO's heading drift turns the velocities with it, nothing more.
    assert rms(v_vo, v_true) < 0.3 and rms(v_imu, v_true) > 5.0
    res_vo = solve(problem, cfg_vo)
    assert res_vo.converged and res_vo.iterations <= 10
    assert ate_m(T_true, res_vo.T_world_body) < 1.0
    # The reference minimum: LM started at the truth.
    graph, _, _ = build_graph(problem, cfg_vo)
    values = gtsam.Values()
    for k in range(problem.num_frames):
        values.insert(X(k), gtsam.Pose3(T_true[k]))
        values.insert(V(k), v_true[k].copy())
    _, stats = levenberg_marquardt(graph, values, LMParams(relative_tolerance=1e-10), check=False)
    assert stats.converged
    assert res_vo.cost == pytest.approx(2.0 * stats.error_final, rel=1e-5)
    res_imu = solve(problem, dataclasses.replace(cfg_imu, max_iterations=10))
    assert not res_imu.converged and res_imu.cost > 1e3 * res_vo.cost


def test_vo_initial_velocities_are_smoothed_vo_differences():
    """Exact measurements: VO chaining reproduces the truth; the velocities are centered differences
    of it (the neighbours with a zero window, a wider box with a wider window), and an invalid VO
    edge is bridged by the IMU without leaving the truth."""
    from tests.factors.pvgo_truth import make_problem

    problem, T, v = make_problem(40, noise=0.0, with_v0=False)
    p = T[:, :3, 3]
    T0, v0 = initial_states(problem, BackendConfig(init="vo", init_velocity_window_s=0.0))
    np.testing.assert_allclose(T0, T, atol=1e-9)
    time_s = np.concatenate([[0.0], np.cumsum(problem.dt_s)])
    np.testing.assert_allclose(v0[1:-1], (p[2:] - p[:-2]) / (time_s[2:] - time_s[:-2])[:, None], atol=1e-9)
    np.testing.assert_allclose(v0[0], (p[1] - p[0]) / problem.dt_s[0], atol=1e-9)
    dt = float(problem.dt_s[0])
    _, v1 = initial_states(problem, BackendConfig(init="vo", init_velocity_window_s=2.5 * dt))
    k = 20
    lo, hi = k - 2, k + 2
    if np.allclose(problem.dt_s, dt):
        np.testing.assert_allclose(v1[k], (p[hi] - p[lo]) / (time_s[hi] - time_s[lo]), atol=1e-9)
    assert np.abs(v1[5:-5] - v[5:-5]).max() < 0.2 * np.abs(v).max()
    gap = np.ones(problem.num_frames - 1, dtype=bool)
    gap[15:18] = False
    T2, _ = initial_states(dataclasses.replace(problem, vo_valid=gap), BackendConfig(init="vo"))
    assert np.abs(T2[:, :3, 3] - p).max() < 0.05


def test_a_stiff_minimum_is_certified_by_the_gauss_newton_step():
    """At the minimum of a stiff graph (two conflicting 1e-6 priors on a pose 1 km out) the gradient
    stays at rounding level (~0.2) far above 1e-6 x cost, no step lowers the cost, and LM still reports
    convergence: the undamped Gauss-Newton step predicts no decrease (LMParams.certificate_tolerance)."""
    T = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1000.0, -700.0, 300.0]))
    T2 = T.compose(gtsam.Pose3(gtsam.Rot3.Rx(1e-4), np.array([1e-4, 0.0, 0.0])))
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    graph.add(gtsam.PriorFactorPose3(X(0), T, model))
    graph.add(gtsam.PriorFactorPose3(X(0), T2, model))
    values = gtsam.Values()
    values.insert(X(0), T)
    solved, stats = levenberg_marquardt(graph, values, LMParams(max_iterations=20))
    assert stats.converged, stats.reason
    assert "Gauss-Newton step predicts" in stats.reason
    assert 2.0 * stats.error_final == pytest.approx(1e4, rel=1e-6)  # the midpoint: (1e-4 / 1e-6)^2 in two rows, halved
    _, strict = levenberg_marquardt(graph, values, LMParams(max_iterations=20, certificate_tolerance=0.0))
    assert not strict.converged  # the gradient test alone does not certify it
