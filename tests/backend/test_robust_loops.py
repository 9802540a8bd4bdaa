"""Loop edges the back-end switches off (backend/robust.py): GNC-TLS and DCS against an oracle.

The PVGO is built on the real EuRoC V1_01 ground truth (testing.problems) with a share of its
loop edges replaced by wrong relative poses; the oracle is the same problem solved with only the
correct loop edges.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from islam_gtsam.backend.robust import (
    RobustLoopSettings,
    dcs_weights,
    solve_robust_loops,
    tls_weights,
)
from islam_gtsam.backend.solvers import solve
from islam_gtsam.config import BackendConfig, LoopConfig


def ate(T, T_true):
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - T_true[:, :3, 3]) ** 2, axis=1))))


def test_tls_weights_are_the_gnc_closed_form():
    c2, mu = 16.8, 0.7
    lo, hi = mu / (mu + 1) * c2, (mu + 1) / mu * c2
    r2 = np.array([0.0, lo - 1e-9, lo + 1e-9, 0.5 * (lo + hi), hi - 1e-9, hi + 1e-9, 1e6])
    w = tls_weights(r2, mu, c2)
    assert w[0] == 1.0 and w[1] == 1.0 and w[-1] == 0.0 and w[-2] == 0.0
    assert w[2] == pytest.approx(1.0, abs=1e-6) and w[4] == pytest.approx(0.0, abs=1e-6)  # continuous
    assert w[3] == pytest.approx(np.sqrt(c2 * mu * (mu + 1) / r2[3]) - mu)
    assert np.all(np.diff(w) <= 0)
    assert dcs_weights(np.array([0.0, c2, 3 * c2]), c2).tolist() == pytest.approx([1.0, 1.0, 0.25])


@pytest.fixture(scope="module")
def outlier_problem():
    from islam_gtsam.testing.problems import make_synthetic_problem

    return make_synthetic_problem("euroc", 250, num_loops=24, loop_outlier_fraction=0.25, seed=5)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["gnc", "dcs"])
def test_wrong_loop_edges_are_switched_off_and_the_solution_matches_the_oracle(outlier_problem, method):
    sp = outlier_problem
    cfg = BackendConfig(use_covariances=True)
    outliers = set(np.flatnonzero(sp.loop_outlier).tolist())
    assert len(outliers) >= 4
    result = solve_robust_loops(sp.problem, cfg, RobustLoopSettings(method=method))
    info = result.info["robust_loops"]
    assert set(info["switched_off"]) == outliers
    inliers = [e for n, e in enumerate(sp.problem.loops) if n not in outliers]
    oracle = solve(dataclasses.replace(sp.problem, loops=inliers), dataclasses.replace(cfg, loop_robust="none"))
    assert ate(result.T_world_body, oracle.T_world_body) < 0.01
    assert result.converged
    assert result.cost == pytest.approx(sum(result.residual_norms.values()), rel=1e-9)
    huber = solve(sp.problem, cfg)
    assert ate(huber.T_world_body, oracle.T_world_body) > 3 * ate(result.T_world_body, oracle.T_world_body)


def test_solve_dispatches_on_loop_robust(outlier_problem):
    sp = outlier_problem
    cfg = BackendConfig(use_covariances=True)
    small = dataclasses.replace(sp.problem, loops=sp.problem.loops[:3])
    kernel = solve(small, cfg, LoopConfig(robust="kernel"))
    assert "robust_loops" not in kernel.info
    none = solve(dataclasses.replace(small, loops=[]), cfg, LoopConfig(robust="gnc"))
    assert "robust_loops" not in none.info


@pytest.mark.slow
def test_robust_weights_reach_the_isam2_solver(outlier_problem):
    sp = outlier_problem
    cfg = BackendConfig(use_covariances=True, solver="isam2")
    result = solve(sp.problem, cfg, LoopConfig(robust="gnc"))
    assert result.solver == "isam2"
    assert set(result.info["robust_loops"]["switched_off"]) == set(np.flatnonzero(sp.loop_outlier).tolist())


@pytest.fixture(scope="module")
def far_wrong_edge():
    """300 KITTI 00 frames (no revisit) and one loop edge 160 m and 40 deg off with a PnP-like covariance
    of centimetres: KITTI 03 full's kind of wrong edge (449 m off), which folded the least-squares start."""
    from islam_gtsam.backend.problem import LoopEdge
    from islam_gtsam.geometry.lie import invert_se3, so3_exp
    from islam_gtsam.testing.problems import make_synthetic_problem

    sp = make_synthetic_problem("kitti", 300, seed=3)
    off = np.eye(4)
    off[:3, :3], off[:3, 3] = so3_exp(np.array([0.0, 0.0, 0.7])), [150.0, -60.0, 2.0]
    T = sp.T_world_body
    edge = LoopEdge(30, 270, invert_se3(T[30]) @ T[270] @ off, np.diag([5e-5] * 3 + [1e-2] * 3))
    return sp, dataclasses.replace(sp.problem, loops=[edge])


@pytest.mark.slow
def test_a_far_wrong_edge_never_pulls_from_the_odometry_start(far_wrong_edge):
    """backend.loop_robust_start 'odometry' (default): the edge starts at weight ~0 (d2 in the tens of
    thousands), is switched off, and the solution is the loop-free optimum that GTSAM's own
    LevenbergMarquardtOptimizer finds on the same graph. (This synthetic graph does not fold the old
    least-squares start, which recovers here too; the real KITTI 03 full graph did: docs/fusion.md.)"""
    import gtsam

    from islam_gtsam.backend.graph import build_graph, extract_states

    sp, problem = far_wrong_edge
    cfg = BackendConfig(use_covariances=True, max_iterations=200)
    loop_cfg = LoopConfig(robust="dcs")
    new = solve(problem, cfg, loop_cfg)
    info = new.info["robust_loops"]
    assert info["switched_off"] == [0] and info["odometry"]["d2"][0] > 1e3
    assert new.converged
    graph, values, _ = build_graph(sp.problem, cfg)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-10)
    T_gtsam, _ = extract_states(gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize(), range(300))
    assert ate(new.T_world_body, T_gtsam) < 1e-3
    assert info["rounds"][0]["weights_sum"] < 1e-4  # the first round: the edge did not pull


def test_odometry_consistency_separates_right_and_wrong_edges(outlier_problem):
    """d2 of a right edge under its covariance plus the odometry's marginal is about chi2(6) (mean 6),
    however far the odometry drifted between its frames; the random wrong edges are far beyond the gate."""
    from islam_gtsam.backend.robust import _base_covariances, _Rounds, chi2_quantile, odometry_consistency

    sp = outlier_problem
    cfg = BackendConfig(use_covariances=True, loop_robust="none")
    covs = _base_covariances(sp.problem, cfg)
    runner = _Rounds(sp.problem, cfg, covs)
    values, stats, _ = runner.solve(np.zeros(len(covs)), None)
    assert stats.converged
    d2 = odometry_consistency(runner, values, sp.problem.loops, covs)
    wrong = np.asarray(sp.loop_outlier, dtype=bool)
    assert np.median(d2[~wrong]) < 12.0 and np.all(d2[~wrong] < chi2_quantile(0.9999))
    assert np.all(d2[wrong] > 10 * chi2_quantile(0.99))
