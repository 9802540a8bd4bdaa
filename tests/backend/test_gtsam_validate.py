"""Bad input (issue 4 section 5): clear IslamErrors naming frame and factor, never a GTSAM crash."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from factors.pvgo import V, X
from islam_gtsam.backend import build_graph, check_graph, levenberg_marquardt, solve
from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from tests.factors.pvgo_truth import make_problem


@pytest.fixture
def problem():
    return make_problem(20, noise=1.0, loops=((2, 15),))[0]


def _with(problem, name, index, value):
    arr = np.array(getattr(problem, name), dtype=np.float64, copy=True)
    arr[index] = value
    return dataclasses.replace(problem, **{name: arr})


@pytest.mark.parametrize(
    "field,index,value,match",
    [
        ("T_vo", (7, 0, 3), np.nan, "frame 7 factor vo"),
        ("T_vo", (3, 0, 0), 2.0, "frame 3 factor vo.*not a rotation"),
        ("dR_imu", (2, 1, 1), np.inf, "frame 2 factor imu_rot"),
        ("dR_imu", (4, 0, 0), -1.0, "frame 4 factor imu_rot.*not a rotation"),
        ("dp_imu", (3, 2), np.nan, "frame 3 factor tv"),
        ("dv_imu", (11, 0), -np.inf, "frame 11 factor dv"),
        ("dt_s", 5, 0.0, "frame 5 .*dt_s"),
        ("dt_s", 6, np.nan, "frame 6 .*dt_s"),
    ],
)
@pytest.mark.parametrize("solver", ["lm", "isam2", "window"])
def test_non_finite_or_malformed_measurements_name_frame_and_factor(problem, field, index, value, match, solver):
    bad = _with(problem, field, index, value)
    with pytest.raises(IslamError, match=match):
        solve(bad, BackendConfig(solver=solver))


def test_non_pd_covariances_name_frame_and_factor(problem):
    m = problem.num_frames - 1
    cov_imu = np.tile(np.eye(9) * 1e-4, (m, 1, 1))
    cov_imu[9, 4, 4] = -1e-4
    bad = dataclasses.replace(problem, cov_imu=cov_imu)
    with pytest.raises(IslamError, match="frame 9 factor imu.*not positive definite"):
        solve(bad, BackendConfig(use_covariances=True))
    cov_vo = np.tile(np.eye(6) * 1e-4, (m, 1, 1))
    cov_vo[13, 0, 1] = 5e-5  # not symmetric
    with pytest.raises(IslamError, match="frame 13 factor vo.*not symmetric"):
        solve(dataclasses.replace(problem, cov_vo=cov_vo), BackendConfig(use_covariances=True))
    cov_vo = np.tile(np.eye(6) * 1e-4, (m, 1, 1))
    cov_vo[1, 2, 2] = np.nan
    with pytest.raises(IslamError, match="frame 1 factor vo"):
        solve(dataclasses.replace(problem, cov_vo=cov_vo), BackendConfig(use_covariances=True))


def test_nan_vo_is_accepted_when_the_edge_is_flagged_invalid(problem):
    bad = _with(problem, "T_vo", (7,), np.nan)
    valid = np.ones(problem.num_frames - 1, dtype=bool)
    valid[7] = False
    result = solve(dataclasses.replace(bad, vo_valid=valid), BackendConfig())
    assert result.converged and np.isfinite(result.T_world_body).all()


@pytest.mark.parametrize(
    "edge,match",
    [
        (LoopEdge(3, 25, np.eye(4)), "loop 1 .*in \\[0, 19\\]"),
        (LoopEdge(4, 4, np.eye(4)), "loop 1 .*distinct"),
        (LoopEdge(1, 9, np.full((4, 4), np.nan)), "loop 1 .*finite"),
        (LoopEdge(1, 9, np.eye(4), covariance=-np.eye(6)), "loop 1 .*positive definite"),
    ],
)
def test_bad_loop_edges(problem, edge, match):
    with pytest.raises(IslamError, match=match):
        solve(dataclasses.replace(problem, loops=[*problem.loops, edge]), BackendConfig())


def test_wrong_shapes(problem):
    with pytest.raises(IslamError, match="dp_imu has shape"):
        solve(dataclasses.replace(problem, dp_imu=problem.dp_imu[:-1]), BackendConfig())
    with pytest.raises(IslamError, match="R_world_body_dr has shape"):
        solve(dataclasses.replace(problem, R_world_body_dr=problem.R_world_body_dr[:-1]), BackendConfig())


def test_negative_weight_is_rejected(problem):
    with pytest.raises(IslamError, match="w_tv"):
        solve(problem, BackendConfig(w_tv=-1.0))


def test_unconstrained_velocities_are_an_error_not_a_crash(problem):
    with pytest.raises(IslamError, match="variable v1 is not constrained"):
        solve(problem, BackendConfig(w_tv=0.0, w_dv=0.0))


def _pose_chain(n):
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    model = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    for k in range(n):
        values.insert(X(k), gtsam.Pose3())
    for k in range(n - 1):
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(), model))
    return graph, values, model


def test_graph_without_prior_is_a_clear_error():
    graph, values, _ = _pose_chain(5)
    with pytest.raises(IslamError, match="no prior"):
        check_graph(graph, values)
    with pytest.raises(IslamError, match="no prior"):
        levenberg_marquardt(graph, values)


def test_disconnected_piece_and_orphan_node_are_clear_errors():
    graph, values, model = _pose_chain(6)
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), model))
    check_graph(graph, values)  # fine
    graph.remove(3)  # the between x3 - x4: x4, x5 form a piece without a prior
    with pytest.raises(IslamError, match="x4 is not connected to any prior"):
        check_graph(graph, values)
    graph2, values2, model = _pose_chain(3)
    graph2.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), model))
    values2.insert(V(9), np.zeros(3))
    with pytest.raises(IslamError, match="v9 is not constrained by any factor"):
        check_graph(graph2, values2)
    graph2.add(gtsam.BetweenFactorPose3(X(2), X(7), gtsam.Pose3(), model))
    with pytest.raises(IslamError, match="x7, which has no initial value"):
        check_graph(graph2, values2)


def test_pvgo_graph_passes_the_check(problem):
    graph, values, _ = build_graph(problem, BackendConfig())
    check_graph(graph, values)


def test_singular_system_in_isam2_is_an_islam_error(problem):
    """No VO and no IMU rotation term: the last rotation is free; GTSAM's exception becomes an IslamError."""
    valid = np.zeros(problem.num_frames - 1, dtype=bool)
    bad = dataclasses.replace(problem, vo_valid=valid, loops=[])
    with pytest.raises(IslamError, match="unconstrained"):
        solve(bad, BackendConfig(solver="isam2", w_imu_rot=0.0))
