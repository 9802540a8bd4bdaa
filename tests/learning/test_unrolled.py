"""Unrolled baseline: the torch Gauss-Newton reaches GTSAM's P*, its gradient is the exact derivative
of U_K(theta) (finite differences of the unrolled solve itself), and at convergence it equals the
one-step gradient."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.backend import solve
from islam_gtsam.config import BackendConfig
from islam_gtsam.learning.measurements import ProblemExtras, to_problem
from islam_gtsam.learning.one_step import one_step_backward
from islam_gtsam.learning.unrolled import unrolled_objective
from islam_gtsam.testing.problems import make_synthetic_problem
from tests.learning._standin import StandInFrontend


@pytest.fixture(scope="module")
def synth():
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    return make_synthetic_problem("euroc", 8, num_loops=0, seed=5)


def _frontend(synth, scale: float = 0.03):
    fe = StandInFrontend(synth.problem)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in fe.modules().values():
            for p in m.parameters():
                p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return fe


def _params(fe):
    return [p for m in fe.modules().values() for p in m.parameters()]


def test_unrolled_solve_reaches_gtsam_optimum(synth):
    # IMU dead reckoning: a start far enough from the optimum for the unrolled steps to have work to do
    cfg = BackendConfig(relative_tolerance=1e-14, init="imu")
    res = solve(synth.problem, cfg)
    with torch.no_grad():
        out = unrolled_objective(
            synth.problem, cfg, 8, tangents=None, live=StandInFrontend(synth.problem).forward(), differentiable=False
        )
    assert out.costs[-1] == pytest.approx(res.cost, rel=1e-8)
    assert out.costs[0] > 10 * out.costs[-1]  # it did have work to do
    np.testing.assert_allclose(out.T_world_body[:, :3, 3], res.T_world_body[:, :3, 3], atol=1e-7)
    np.testing.assert_allclose(out.v_world, res.v_world, atol=1e-6)


@pytest.mark.slow
def test_unrolled_gradient_is_derivative_of_unrolled_cost(synth):
    """Finite differences of U_K(theta) (K = 2 steps: far from converged, so the path through P_K matters)."""
    cfg = BackendConfig()
    K = 2
    fe = _frontend(synth)
    live = fe.forward()
    problem = to_problem(live, ProblemExtras.from_problem(synth.problem))
    out = unrolled_objective(problem, cfg, K, live=live)
    out.objective.U.backward()
    g = torch.cat([p.grad.reshape(-1) for p in _params(fe)]).numpy()

    def U_K() -> float:
        with torch.no_grad():
            lv = fe.forward()
            pr = to_problem(lv, ProblemExtras.from_problem(synth.problem))
            # the same start as the differentiated run: the start is a constant of U_K
            return float(
                unrolled_objective(
                    pr, cfg, K, live=lv, differentiable=False, initial=(out_start[0], out_start[1])
                ).objective.U
            )

    from islam_gtsam.backend.graph import initial_states

    out_start = initial_states(problem, cfg)
    h = 1e-6
    g_fd = []
    for p in _params(fe):
        for i in range(p.numel()):
            vals = []
            for sign in (1.0, -1.0):
                with torch.no_grad():
                    p.view(-1)[i] += sign * h
                vals.append(U_K())
                with torch.no_grad():
                    p.view(-1)[i] -= sign * h
            g_fd.append((vals[0] - vals[1]) / (2 * h))
    g_fd = np.array(g_fd)
    np.testing.assert_allclose(g, g_fd, rtol=1e-4, atol=1e-5 * np.abs(g_fd).max())


@pytest.mark.slow
def test_unrolled_gradient_converges_to_one_step(synth):
    cfg = BackendConfig(relative_tolerance=1e-14, max_iterations=100)
    grads = {}
    for name, K in (("one_step", None), ("unrolled_1", 1), ("unrolled_8", 8)):
        fe = _frontend(synth)
        live = fe.forward()
        problem = to_problem(live, ProblemExtras.from_problem(synth.problem))
        if K is None:
            one_step_backward(problem, solve(problem, cfg), cfg, live)
        else:
            unrolled_objective(problem, cfg, K, live=live).objective.U.backward()
        grads[name] = torch.cat([p.grad.reshape(-1) for p in _params(fe)]).numpy()

    def rel(a, b):
        return np.linalg.norm(a - b) / np.linalg.norm(b)

    assert rel(grads["unrolled_8"], grads["one_step"]) < 1e-6
    # one step from the dead-reckoning start is not yet the optimum: visibly different
    assert rel(grads["unrolled_1"], grads["one_step"]) > 10 * rel(grads["unrolled_8"], grads["one_step"])


def test_bad_iterations_is_islam_error(synth):
    from islam_gtsam.errors import IslamError

    with pytest.raises(IslamError, match="unrolled_iterations"):
        unrolled_objective(synth.problem, BackendConfig(), 0, live=StandInFrontend(synth.problem).forward())
