"""One-step gradient: U in torch == 2 graph.error(P*) of GTSAM; dL/dz from GTSAM's linearization ==
torch autograd; and the stationarity argument: finite differences of U*(theta), re-solving P* for
every perturbed theta, agree with the one-step gradient."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from islam_gtsam.backend import build_graph, solve
from islam_gtsam.backend.graph import insert_states
from islam_gtsam.config import BackendConfig
from islam_gtsam.learning.measurements import ProblemExtras, to_problem, zero_tangents
from islam_gtsam.learning.one_step import gtsam_measurement_gradients, one_step_backward, one_step_objective
from islam_gtsam.testing.problems import make_synthetic_problem
from tests.learning._standin import StandInFrontend

CONFIGS = {
    "weights": BackendConfig(),
    "covariances": BackendConfig(use_covariances=True),
    "dead_reckoning": BackendConfig(imu_frame="dead_reckoning"),
    "diagonal_vo": BackendConfig(w_vo_rot=40.0, w_vo_trans=3.0),  # separate rotation / translation weights
    # a Cauchy kernel on C_VO (backend.vo_robust), k below the VO edges' whitened norms where the finite-
    # difference test below solves (~0.1 there: IRLS weights below 0.5; the weights rho'(e)/e fixed at P* give
    # the robust cost's gradient)
    "vo_cauchy": BackendConfig(vo_robust="cauchy", vo_robust_k=0.03),
}


@pytest.fixture(scope="module")
def synth():
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    return make_synthetic_problem("euroc", 30, num_loops=0, seed=3)


@pytest.fixture(scope="module")
def synth_loops():
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    # 260 frames of V1_01 revisit places: loop edges (one an outlier, so the Huber kernel is active)
    return make_synthetic_problem("euroc", 260, num_loops=6, loop_outlier_fraction=0.2, seed=4)


def _graph_cost(problem, cfg, T, v) -> float:
    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    insert_states(values, T, v)
    return 2.0 * graph.error(values)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_torch_U_equals_twice_graph_error(synth, name):
    cfg = CONFIGS[name]
    res = solve(synth.problem, cfg)
    assert res.converged
    obj = one_step_objective(synth.problem, res.T_world_body, res.v_world, cfg, tangents=zero_tangents(synth.problem))
    assert float(obj.U.detach()) == pytest.approx(
        _graph_cost(synth.problem, cfg, res.T_world_body, res.v_world), rel=1e-10
    )
    # away from the optimum too (the truth), and per factor type against the solver's own norms
    obj_true = one_step_objective(
        synth.problem, synth.T_world_body, synth.v_world, cfg, tangents=zero_tangents(synth.problem)
    )
    assert float(obj_true.U.detach()) == pytest.approx(
        _graph_cost(synth.problem, cfg, synth.T_world_body, synth.v_world), rel=1e-10
    )
    for key, val in obj.parts_float().items():
        assert val == pytest.approx(res.residual_norms[key], rel=1e-8, abs=1e-14)


def test_U_with_robust_loops_equals_graph_error(synth_loops):
    cfg = BackendConfig()
    res = solve(synth_loops.problem, cfg)
    obj = one_step_objective(
        synth_loops.problem, res.T_world_body, res.v_world, cfg, tangents=zero_tangents(synth_loops.problem)
    )
    assert obj.parts_float()["loop"] > 0
    assert float(obj.U.detach()) == pytest.approx(
        _graph_cost(synth_loops.problem, cfg, res.T_world_body, res.v_world), rel=1e-10
    )


@pytest.mark.parametrize("name", list(CONFIGS))
def test_gradient_wrt_measurements_matches_gtsam_linearization(synth, name):
    cfg = CONFIGS[name]
    # a state away from the optimum (truth) makes every residual and gradient non-trivial
    res = solve(synth.problem, cfg)
    for T, v in ((synth.T_world_body, synth.v_world), (res.T_world_body, res.v_world)):
        tangents = zero_tangents(synth.problem)
        one_step_objective(synth.problem, T, v, cfg, tangents=tangents).U.backward()
        ref = gtsam_measurement_gradients(synth.problem, T, v, cfg)
        for key, g_gtsam in ref.items():
            g_torch = getattr(tangents, key).grad.numpy()
            scale = np.abs(g_gtsam).max()
            assert scale > 0
            np.testing.assert_allclose(g_torch, g_gtsam, rtol=0, atol=1e-9 * scale, err_msg=key)


def test_gradient_wrt_measurements_by_finite_differences(synth):
    """Independent of both implementations: central differences of GTSAM's graph.error at fixed P
    with respect to a right perturbation of one VO measurement and one dp."""
    cfg = BackendConfig()
    T, v = synth.T_world_body, synth.v_world  # non-optimal state: larger gradients
    ref = gtsam_measurement_gradients(synth.problem, T, v, cfg)
    k, h = 7, 1e-6
    from islam_gtsam.geometry.convert import tangent_pypose_to_gtsam
    from islam_gtsam.geometry.lie import se3_exp

    g_vo = tangent_pypose_to_gtsam(ref["xi_vo"][k])
    for axis in range(6):
        costs = []
        for sign in (1, -1):
            d = np.zeros(6)
            d[axis] = sign * h
            T_vo = synth.problem.T_vo.copy()
            T_vo[k] = T_vo[k] @ se3_exp(d)
            costs.append(_graph_cost(dataclasses.replace(synth.problem, T_vo=T_vo), cfg, T, v))
        assert (costs[0] - costs[1]) / (2 * h) == pytest.approx(g_vo[axis], rel=1e-5, abs=1e-8)


def _U_star(frontend, cfg) -> float:
    with torch.no_grad():
        live = frontend.forward()
    res = solve(to_problem(live, ProblemExtras.from_problem(frontend.problem)), cfg)
    assert res.converged
    return res.cost


@pytest.mark.parametrize("name", ["weights", "covariances", "vo_cauchy"])
def test_one_step_equals_finite_differences_of_U_star(synth, name):
    """The paper's stationarity argument, checked: d U*(theta) / d theta (re-solving P* for each theta)
    equals the one-step gradient (P* held fixed)."""
    cfg = dataclasses.replace(CONFIGS[name], relative_tolerance=1e-14, max_iterations=100)
    torch.manual_seed(0)
    fe = StandInFrontend(synth.problem)
    params = [p for m in fe.modules().values() for p in m.parameters()]
    with torch.no_grad():  # a theta away from zero: the measurements are visibly mis-calibrated
        for p in params:
            p.copy_(0.02 * torch.randn_like(p))
    live = fe.forward()
    problem = to_problem(live, ProblemExtras.from_problem(synth.problem))
    res = solve(problem, cfg)
    assert res.converged
    if cfg.vo_robust != "none":  # the kernel is active at P*, not a quadratic in disguise
        from islam_gtsam.backend import measurement_linearization

        w = measurement_linearization(problem, cfg, res.T_world_body, res.v_world)["vo"].robust_weight
        assert np.median(w) < 0.9
    one_step_backward(problem, res, cfg, live)
    g_one_step = torch.cat([p.grad.reshape(-1) for p in params]).numpy()
    h = 1e-5
    g_fd = []
    for p in params:
        for i in range(p.numel()):
            vals = []
            for sign in (1.0, -1.0):
                with torch.no_grad():
                    p.view(-1)[i] += sign * h
                vals.append(_U_star(fe, cfg))
                with torch.no_grad():
                    p.view(-1)[i] -= sign * h
            g_fd.append((vals[0] - vals[1]) / (2 * h))
    g_fd = np.array(g_fd)
    assert np.abs(g_fd).max() > 1e-3  # the check is not vacuous
    np.testing.assert_allclose(g_one_step, g_fd, rtol=1e-4, atol=1e-6 * np.abs(g_fd).max())
    cos = g_one_step @ g_fd / np.linalg.norm(g_one_step) / np.linalg.norm(g_fd)
    assert cos > 1 - 1e-8


def test_one_step_methods_agree_and_reach_parameters(synth):
    """'gtsam' (inject GTSAM's dL/dz) and 'torch' (autograd of U) give the same parameter gradient."""
    cfg = BackendConfig()
    grads = {}
    for method in ("torch", "gtsam"):
        fe = StandInFrontend(synth.problem)
        with torch.no_grad():
            fe.vo.log_gain.fill_(0.05)
            fe.imu.gyro_corr.fill_(0.01)
        live = fe.forward()
        problem = to_problem(live, ProblemExtras.from_problem(synth.problem))
        out = one_step_backward(problem, solve(problem, cfg), cfg, live, method=method)
        assert out["U"] > 0
        grads[method] = torch.cat([p.grad.reshape(-1) for m in fe.modules().values() for p in m.parameters()])
    assert grads["torch"].abs().max() > 0
    torch.testing.assert_close(grads["gtsam"], grads["torch"], rtol=1e-8, atol=1e-12)


def test_unknown_method_is_islam_error(synth):
    from islam_gtsam.errors import IslamError

    fe = StandInFrontend(synth.problem)
    live = fe.forward()
    problem = to_problem(live, ProblemExtras.from_problem(synth.problem))
    with pytest.raises(IslamError, match="choose torch or gtsam"):
        one_step_backward(problem, solve(problem, BackendConfig()), BackendConfig(), live, method="bogus")


def test_U_with_bias_states_and_front_end_biases_equals_graph_error():
    """The learning's U with bias states, a diagonal C_VO and per-pair front-end biases (bias_hat: the
    random walk on the absolute bias) is 2 graph.error of the graph the solver used, at P*."""
    import sys
    from pathlib import Path

    from factors.pvgo import B, V, X

    sys.path.insert(0, str(Path(__file__).parents[1] / "backend"))
    from test_bias_backend import biased_flight

    problem, _ = biased_flight(seconds=2.0, vo_noise=1e-3)
    K = problem.num_frames - 1
    problem = dataclasses.replace(
        problem, bias_hat=np.linspace(0, 1, K)[:, None] * np.r_[0.02, 0, -0.01, 0.003, 0.001, -0.002]
    )
    cfg = BackendConfig(init="vo", w_vo_rot=300.0, w_vo_trans=100.0, w_imu_rot=50.0, w_tv=200.0, w_dv=20.0)
    res = solve(problem, cfg)
    assert res.converged and res.bias is not None
    obj = one_step_objective(
        problem, res.T_world_body, res.v_world, cfg, tangents=zero_tangents(problem), bias=res.bias
    )
    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    for k in range(problem.num_frames):
        values.insert(X(k), gtsam.Pose3(res.T_world_body[k]))
        values.insert(V(k), res.v_world[k])
        values.insert(B(k), gtsam.imuBias.ConstantBias(res.bias[k, :3], res.bias[k, 3:]))
    assert obj.parts_float()["bias"] > 0
    assert float(obj.U.detach()) == pytest.approx(2.0 * graph.error(values), rel=1e-9)
