"""learning.bias (the IMU bias states of the learning's lower level) and learning.upper_kernel (a robust
upper level on the VO terms): the one-step gradient stays exact for the chosen lower-level problem
(finite differences of the re-solved U*), the held-bias graph is the bias-state graph at those biases,
and the robust reweighting is the gradient of the robust U at P* held fixed."""

from __future__ import annotations

import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from islam_gtsam.config import BackendConfig, LearningConfig, load_config
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.measurements import backward_measurements
from islam_gtsam.learning.measurements import ProblemExtras, zero_tangents
from islam_gtsam.learning.one_step import (
    fixed_bias_problem,
    kernel_rho,
    kernel_weight,
    measurement_gradient,
    one_step_objective,
    reweight_vo,
    robust_upper_cost,
    vo_pair_squares,
)
from islam_gtsam.learning.trainer import ImperativeTrainer
from tests.learning._standin import StandInFrontend

sys.path.insert(0, str(Path(__file__).parents[1] / "backend"))
from test_bias_backend import biased_flight

CFG = BackendConfig(
    init="vo",
    w_vo_rot=300.0,
    w_vo_trans=100.0,
    w_imu_rot=50.0,
    w_tv=200.0,
    w_dv=20.0,
    relative_tolerance=1e-14,
    max_iterations=100,
)


@pytest.fixture(scope="module")
def flight():
    problem, _ = biased_flight(seconds=1.5, vo_noise=1e-3)
    return problem


def _trainer(problem, **learning) -> tuple[ImperativeTrainer, StandInFrontend]:
    fe = StandInFrontend(problem)
    cfg = LearningConfig(iterations=4, schedule="vo", lr_vo=1e-3, lr_imu=1e-3, **learning)
    return ImperativeTrainer(fe, ProblemExtras.from_problem(problem), CFG, cfg, None), fe


def test_held_biases_graph_is_the_bias_state_graph_at_them(flight):
    """fixed_bias_problem solved without bias states: U of the bias-state graph at (P*, held biases) is
    stationary in the poses and velocities, i.e. P* is that graph's optimum with B fixed."""
    from islam_gtsam.backend import solve

    free = solve(flight, CFG)
    held = free.bias + np.r_[0.01, -0.02, 0.015, 0.002, -0.001, 0.0015]  # not the optimum's
    res = solve(fixed_bias_problem(flight, held), dataclasses.replace(CFG, imu_bias="none"))
    assert res.converged and res.bias is None
    import pypose as pp

    from islam_gtsam.backend.pypose_backend import problem_weights
    from islam_gtsam.learning.measurements import live_tensors
    from islam_gtsam.learning.one_step import grouped_cost, state_tensors

    meas, _ = live_tensors(flight, tangents=zero_tangents(flight, requires_grad=False))
    T0, v0 = state_tensors(res.T_world_body, res.v_world)
    xi = torch.zeros(T0.shape[0], 6, dtype=torch.float64, requires_grad=True)
    dv = torch.zeros_like(v0, requires_grad=True)
    U, _ = grouped_cost(
        meas, T0 @ pp.se3(xi).Exp(), v0 + dv, problem_weights(flight, CFG), CFG.imu_frame, torch.as_tensor(held)
    )
    U.backward()
    g = torch.cat([xi.grad.reshape(-1), dv.grad.reshape(-1)]).abs().max()
    # against the same gradient at the free optimum with these biases (not stationary there)
    T1, v1 = state_tensors(free.T_world_body, free.v_world)
    xi1 = torch.zeros_like(xi, requires_grad=True)
    U1, _ = grouped_cost(
        meas, T1 @ pp.se3(xi1).Exp(), v1, problem_weights(flight, CFG), CFG.imu_frame, torch.as_tensor(held)
    )
    U1.backward()
    assert float(g) < 1e-5 * float(xi1.grad.abs().max())


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["prior", "fixed"])
def test_one_step_is_exact_for_the_learning_bias_lower_level(flight, mode):
    """d U*(theta)/d theta by central differences, re-solving the learning's lower level (the tight bias
    prior, or the biases held at the first solve's) for every theta, equals the one-step gradient."""
    trainer, fe = _trainer(flight, bias=mode, bias_prior_sigma_gyro=1e-3, bias_prior_sigma_acc=1e-2)
    trainer._evaluate()  # the first solve ('fixed': the held biases are its)
    params = [p for m in fe.modules().values() for p in m.parameters()]
    torch.manual_seed(1)
    with torch.no_grad():  # away from the first solve's theta: the held biases are no longer optimal
        for p in params:
            p.copy_(0.01 * torch.randn_like(p))
    problem, result, _ = trainer._evaluate()
    assert result.converged
    if mode == "fixed":
        np.testing.assert_array_equal(result.bias, trainer._bias_fixed)
    grad, _ = measurement_gradient(problem, result, trainer.lower_cfg)
    assert backward_measurements(fe.forward(frozenset({"vo", "imu"})), problem, grad)
    g_one = torch.cat([p.grad.reshape(-1) for p in params]).numpy()
    h, g_fd = 1e-6, []
    for p in params:
        for i in range(p.numel()):
            vals = []
            for sign in (1.0, -1.0):
                with torch.no_grad():
                    p.view(-1)[i] += sign * h
                vals.append(trainer._evaluate()[1].cost)
                with torch.no_grad():
                    p.view(-1)[i] -= sign * h
            g_fd.append((vals[0] - vals[1]) / (2 * h))
    g_fd = np.array(g_fd)
    assert np.abs(g_fd).max() > 1e-2
    np.testing.assert_allclose(g_one, g_fd, rtol=2e-4, atol=1e-5 * np.abs(g_fd).max())
    # not vacuous: the free lower level gives another gradient at this theta
    free, _ = _trainer(flight)
    free.frontend = fe
    problem_f, result_f, _ = free._evaluate()
    grad_f, _ = measurement_gradient(problem_f, result_f, CFG)
    assert np.abs(grad_f.w_rot - grad.w_rot).max() > 1e-3 * np.abs(grad.w_rot).max()


def test_kernel_weight_is_the_derivative_of_rho():
    s = np.array([0.0, 0.3, 1.0, 4.0, 30.0])
    for kind in ("cauchy", "huber", "none"):
        h = 1e-6
        fd = (kernel_rho(s + h, kind, 1.5) - kernel_rho(np.maximum(s - h, 0), kind, 1.5)) / (
            s + h - np.maximum(s - h, 0)
        )
        np.testing.assert_allclose(kernel_weight(s, kind, 1.5), fd, rtol=1e-5, atol=1e-6)
        assert kernel_rho(np.array([1e-4]), kind, 1.5)[0] == pytest.approx(1e-4, rel=1e-3)
    with pytest.raises(IslamError, match="upper_kernel"):
        kernel_weight(s, "bogus", 1.0)


def test_reweighted_vo_gradient_is_that_of_the_robust_U_at_fixed_state(flight):
    """reweight_vo(dU/dz) = d/dz of U with the VO terms under the kernel, P* held fixed (central
    differences of that cost over a right perturbation of one pair's VO measurement)."""
    from islam_gtsam.backend import solve
    from islam_gtsam.geometry.convert import tangent_gtsam_to_pypose
    from islam_gtsam.geometry.lie import se3_exp

    T_vo = flight.T_vo.copy()
    k_out = 11
    T_vo[k_out] = T_vo[k_out] @ se3_exp(np.r_[0.02, -0.01, 0.015, 0.05, 0.0, -0.04])  # an outlier pair
    problem = dataclasses.replace(flight, T_vo=T_vo)
    res = solve(problem, CFG)
    squares = vo_pair_squares(problem, res, CFG)
    c = 2.0 * float(np.median(np.sqrt(squares)))
    grad, parts = measurement_gradient(problem, res, CFG)
    # |r|^2 sums to U_vo
    assert squares.sum() == pytest.approx(parts["vo"], rel=1e-9)
    w = reweight_vo(grad, squares, "cauchy", c)
    assert w[k_out] < 0.2 and np.median(w) > 0.7

    def robust(p) -> float:
        with torch.no_grad():
            obj = one_step_objective(p, res.T_world_body, res.v_world, CFG, tangents=zero_tangents(p), bias=res.bias)
        return robust_upper_cost(float(obj.U), vo_pair_squares(p, res, CFG), "cauchy", c)

    for k in (k_out, 3):
        for axis in range(6):
            vals = []
            for sign in (1, -1):
                d = np.zeros(6)
                d[axis] = sign * 1e-6
                Tp = problem.T_vo.copy()
                Tp[k] = Tp[k] @ se3_exp(d)  # gtsam order [omega, v]
                vals.append(robust(dataclasses.replace(problem, T_vo=Tp)))
            fd = (vals[0] - vals[1]) / 2e-6
            expect = tangent_gtsam_to_pypose(np.eye(6)[axis]) @ grad.xi_vo[k]
            assert fd == pytest.approx(expect, rel=1e-4, abs=1e-6 * np.abs(grad.xi_vo).max())


@pytest.mark.slow
def test_fixed_bias_run_holds_the_biases_and_safe_step_never_raises_U(flight, tmp_path):
    trainer, _ = _trainer(flight, bias="fixed", upper_kernel="cauchy")
    trainer.out_dir = tmp_path
    rows = trainer.run(4, plot=False)
    held = [r["bias_gyro_norm"] for r in rows]
    assert all(h == pytest.approx(held[0], rel=1e-12) for h in held)
    for a, b in itertools.pairwise(rows):
        assert b["U_upper"] <= a["U_upper"] + 1e-9
    # resume keeps the held biases and the kernel's width
    again, _ = _trainer(flight, bias="fixed", upper_kernel="cauchy")
    again.out_dir = tmp_path
    again.load(tmp_path / "trainer.pt")
    np.testing.assert_array_equal(again._bias_fixed, trainer._bias_fixed)
    assert again._kernel_c == trainer._kernel_c


def test_config_keys_and_bad_values():
    cfg = load_config(None, {"learning.bias": "prior", "learning.upper_kernel": "huber"})
    assert cfg.learning.bias == "prior" and cfg.learning.upper_kernel == "huber"
    for key in ("learning.bias_prior_sigma_gyro", "learning.bias_prior_sigma_acc", "learning.upper_kernel_width"):
        with pytest.raises(IslamError):
            load_config(None, {key: "0"})
    for key, bad in (("learning.bias", "loose"), ("learning.upper_kernel", "tukey")):
        with pytest.raises(IslamError):
            load_config(None, {key: bad})


def test_a_degenerate_estimate_gives_a_nan_ate_not_an_error():
    """A network learning drove to a standing-still trajectory: the ATE column is NaN, the run goes on."""
    from islam_gtsam.learning.trainer import GroundTruthPoses, ate_or_nan

    N = 12
    gt = np.tile(np.eye(4), (N, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 5, N)
    gt[:, 1, 3] = np.sin(np.linspace(0, 3, N))
    truth = GroundTruthPoses(np.arange(N, dtype=np.int64) * 10**8, gt)
    assert ate_or_nan(truth, gt) == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(ate_or_nan(truth, np.tile(np.eye(4), (N, 1, 1))))


class _FlaggingFrontend(StandInFrontend):
    """A stand-in whose VO output becomes unusable (flagged) on the first half of the pairs once its
    rotation offset moves more than 1e-3 from where it started: the degenerate direction of U that
    plain SGD found on a KITTI render (every pair flagged, U_vo = 0)."""

    def forward(self, train=frozenset({"vo", "imu"})):
        meas = super().forward(train)
        if float((self.vo.rot_offset.detach() - self.start).abs().max()) > 1e-3:
            valid = np.array(meas.vo_valid, bool, copy=True)
            valid[: valid.size // 2] = False
            meas = dataclasses.replace(meas, vo_valid=valid)
        return meas


def test_safe_step_rejects_a_step_that_lowers_U_by_dropping_vo_edges(monkeypatch):
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("euroc", 25, num_loops=0, seed=11, start_index=600)
    fe = _FlaggingFrontend(synth.problem)
    with torch.no_grad():
        fe.vo.rot_offset.copy_(torch.tensor([0.02, -0.015, 0.01], dtype=torch.float64))  # miscalibrated
    fe.start = fe.vo.rot_offset.detach().clone()
    flagged = dataclasses.replace(fe.forward(frozenset()), vo_valid=np.arange(24) >= 12)
    from islam_gtsam.backend import solve
    from islam_gtsam.learning.measurements import to_problem

    extras = ProblemExtras.from_problem(synth.problem)
    U_full = solve(to_problem(fe.forward(frozenset()), extras), BackendConfig()).cost
    assert solve(to_problem(flagged, extras), BackendConfig()).cost < 0.7 * U_full  # dropping edges lowers U
    cfg = LearningConfig(iterations=1, schedule="vo", lr_vo=1e-2, optimizer="sgd", safe_step_backtracks=0)
    trainer = ImperativeTrainer(fe, extras, BackendConfig(), cfg, None)
    row = trainer.step()
    assert row["vo_valid_pairs"] == 24
    assert row["step_fraction"] == 0.0  # the step would flag 12 pairs: rejected, though U* fell
    torch.testing.assert_close(fe.vo.rot_offset.detach(), fe.start)
    # without the edge count, the same step is accepted: it lowered U* by dropping the 12 edges
    import islam_gtsam.learning.trainer as trainer_module

    monkeypatch.setattr(trainer_module, "vo_valid_count", lambda problem: 0)
    again = ImperativeTrainer(fe, extras, BackendConfig(), cfg, None)
    assert again.step()["step_fraction"] == 1.0
    assert float((fe.vo.rot_offset.detach() - fe.start).abs().max()) > 1e-3
