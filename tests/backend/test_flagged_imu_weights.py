"""A flagged IMU interval (PVGOProblem.imu_valid False) never enters the graph at full weight when the
back-end whitens with the config weights (backend.use_covariances false; issue 13, DESIGN.md section 8).

The interval carries what `Measurements.sanitize` leaves of it (the zero-motion delta). At the weights
that delta pulls the two frames together; flagged, its IMU terms get sigma INVALID_IMU_SIGMA (the
covariance sanitize gives it), so every solver and the learning objective U see the same "no
information" as with covariances, and the estimate stays near where the clean problem puts it (the
IMU information of that one interval is lost). LM, iSAM2 and the window solver share
graph.NoiseModels (tested directly); the accuracy is checked on LM, iSAM2 and the PyPose twin (the
window scheme hands an estimated velocity on as the next window's prior, so without that interval's
IMU information its later windows drift whatever the flag: not a test of the flag).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from islam_gtsam.backend import solve
from islam_gtsam.backend.graph import build_graph, insert_states
from islam_gtsam.backend.problem import INVALID_IMU_SIGMA
from islam_gtsam.config import BackendConfig
from islam_gtsam.frontend.measurements import INVALID_SIGMA, Measurements
from islam_gtsam.learning.measurements import ProblemExtras, to_problem, zero_tangents
from islam_gtsam.learning.one_step import one_step_objective

torch.set_num_threads(1)
BAD = 12
# IMU weights that matter next to the VO (the default w_tv = w_dv = 0.1 makes any IMU delta negligible)
W = {"w_vo": 4.0, "w_tv": 10.0, "w_dv": 10.0, "w_imu_rot": 20.0}
SOLVERS = {
    "lm": BackendConfig(**W),
    "isam2": BackendConfig(solver="isam2", **W),
    "pypose": BackendConfig(backend="pypose", **W),
}


@pytest.fixture(scope="module")
def synth():
    from islam_gtsam.paths import data_root
    from islam_gtsam.testing.problems import make_synthetic_problem

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    s = make_synthetic_problem("euroc", 30, start_index=600, seed=4)  # in flight: a zero-motion delta is wrong
    return dataclasses.replace(s, problem=dataclasses.replace(s.problem, cov_vo=None, cov_imu=None, loops=[]))


def _zero_motion(problem, flag: bool):
    """The problem with interval BAD replaced by the sanitized zero-motion delta, flagged or not."""
    dR, dp, dv = problem.dR_imu.copy(), problem.dp_imu.copy(), problem.dv_imu.copy()
    dR[BAD], dp[BAD], dv[BAD] = np.eye(3), 0.0, 0.0
    valid = np.ones(problem.num_frames - 1, bool)
    valid[BAD] = not flag
    return dataclasses.replace(problem, dR_imu=dR, dp_imu=dp, dv_imu=dv, imu_valid=valid)


def _pos_err(T, truth):
    return float(np.abs(T[:, :3, 3] - truth[:, :3, 3]).max())


def test_the_flagged_sigma_is_the_sanitized_covariance_sigma():
    assert INVALID_IMU_SIGMA == INVALID_SIGMA


def test_noise_models_give_a_flagged_interval_no_information(synth):
    from islam_gtsam.backend.graph import NoiseModels, imu_constants

    problem = _zero_motion(synth.problem, flag=True)
    cfg = SOLVERS["lm"]
    models = NoiseModels(problem, cfg, imu_constants(problem))
    for kind, w in (("tv", cfg.w_tv), ("dv", cfg.w_dv), ("imu_rot3", cfg.w_imu_rot)):
        np.testing.assert_allclose(getattr(models, kind)(BAD).sigmas(), INVALID_IMU_SIGMA, err_msg=kind)
        np.testing.assert_allclose(getattr(models, kind)(BAD + 1).sigmas(), 1.0 / w, err_msg=kind)
    W_rot = np.asarray(models.imu_rot(BAD).Whiten(np.eye(6)))
    np.testing.assert_allclose(np.diag(W_rot), [1.0 / INVALID_IMU_SIGMA] * 3 + [0.0] * 3)


@pytest.mark.parametrize("name", ["lm", "isam2", pytest.param("pypose", marks=pytest.mark.slow)])
def test_a_flagged_interval_is_not_at_full_weight_in_any_solver(synth, name):
    cfg = SOLVERS[name]
    assert not cfg.use_covariances
    clean = solve(synth.problem, cfg)
    flagged = solve(_zero_motion(synth.problem, flag=True), cfg)
    unflagged = solve(_zero_motion(synth.problem, flag=False), cfg)  # what a full-weight delta does
    e_clean, e_flag, e_full = (_pos_err(r.T_world_body, synth.T_world_body) for r in (clean, flagged, unflagged))
    assert flagged.converged
    # the full-weight zero-motion delta visibly bends the estimate (the test can fail) ...
    assert e_full > 2.0 * e_clean + 0.02, (e_clean, e_full)
    # ... the flagged one leaves it where the clean problem puts it (within the lost IMU information)
    assert e_flag < e_clean + 0.25 * (e_full - e_clean), (e_clean, e_flag, e_full)


def test_the_twin_and_U_whiten_a_flagged_interval_like_the_graph(synth):
    cfg = SOLVERS["lm"]
    problem = _zero_motion(synth.problem, flag=True)
    r = solve(problem, cfg)
    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    insert_states(values, r.T_world_body, r.v_world)
    L_gtsam = 2.0 * graph.error(values)
    with torch.no_grad():
        U = one_step_objective(problem, r.T_world_body, r.v_world, cfg, tangents=zero_tangents(problem, False)).U
    np.testing.assert_allclose(float(U), L_gtsam, rtol=1e-7)
    # and the flag is what makes the difference: without it the same numbers cost more at this state
    graph_full, _, _ = build_graph(dataclasses.replace(problem, imu_valid=None), cfg)
    assert 2.0 * graph_full.error(values) > L_gtsam + 1.0


def test_to_problem_carries_imu_valid():
    K = 3
    meas = Measurements(
        np.full(K, 0.1),
        np.tile(np.eye(4), (K, 1, 1)),
        np.ones(K, bool),
        np.tile(np.eye(3), (K, 1, 1)),
        np.zeros((K, 3)),
        np.zeros((K, 3)),
        np.array([True, False, True]),
    )
    problem = to_problem(meas, ProblemExtras(np.eye(4)), use_covariances=False)
    np.testing.assert_array_equal(problem.imu_valid, [True, False, True])
    assert problem.cov_imu is None
