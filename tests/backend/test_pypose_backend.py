"""PyPose back-end: same residuals, cost and P* as the GTSAM graph and an independent scipy solve."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from islam_gtsam.backend import pypose_backend as PB
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry import convert
from islam_gtsam.geometry.lie import invert_se3, se3_exp, se3_log, so3_log
from islam_gtsam.testing.problems import SyntheticNoise, make_synthetic_problem

torch.set_num_threads(1)
FRAMES = ("graph", "dead_reckoning")


@pytest.fixture(scope="module")
def synth(request):
    """A 20-frame EuRoC-derived problem with 4 loop edges (short gap so a tiny problem has loops)."""
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    return make_synthetic_problem("euroc", 20, num_loops=4, loop_min_gap=8, loop_radius_m=2.0, seed=3)


def _perturbed_state(synth, rng, rot=0.05, trans=0.1, vel=0.1):
    T = np.stack([Ti @ se3_exp(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)]) for Ti in synth.T_world_body])
    return T, synth.v_world + rng.normal(0, vel, synth.v_world.shape)


def _residuals(problem, cfg, T, v, whiten=True):
    meas = PB.problem_tensors(problem)
    weights = PB.problem_weights(problem, cfg)
    with torch.no_grad():
        r = PB.pvgo_residuals_torch(
            meas, convert.se3_lietensor_from_matrix(T), torch.as_tensor(v), weights if whiten else None, cfg.imu_frame
        )
    return r, weights


def _gtsam_cost(problem, cfg, T, v):
    """L = 2 * graph.error() of the GTSAM graph (built-in evaluation) at the state (T, v)."""
    from islam_gtsam.backend.graph import build_graph, insert_states

    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    insert_states(values, T, v)
    return 2.0 * graph.error(values)


@pytest.mark.parametrize("imu_frame", FRAMES)
def test_residuals_vanish_at_truth_with_exact_measurements(real_data, imu_frame):
    real_data("euroc/groundtruth/V1_01_easy.csv")
    zero = SyntheticNoise(0, 0, 0, 0, 0, 0, 0)
    s = make_synthetic_problem("euroc", 15, num_loops=3, loop_min_gap=5, loop_radius_m=2.0, noise=zero)
    assert len(s.problem.loops) == 3
    r, _ = _residuals(s.problem, BackendConfig(imu_frame=imu_frame), s.T_world_body, s.v_world, whiten=False)
    assert set(r) == set(PB.RESIDUAL_KEYS) - {"bias", "prior_bias"}  # no bias states in this problem
    for key, val in r.items():
        assert val.numel() > 0, key
        assert val.abs().max().item() < 1e-9, key


@pytest.mark.parametrize("imu_frame", FRAMES)
def test_residuals_equal_numpy_reference_in_gtsam_order(synth, rng, imu_frame):
    """Each group against section 2 written in numpy (gtsam tangent order), after the permutation."""
    p = synth.problem
    cfg = BackendConfig(imu_frame=imu_frame)
    T, v = _perturbed_state(synth, rng)
    raw, _ = _residuals(p, cfg, T, v)  # whitened by the isotropic weights (and loop covariances)
    w = {"vo": cfg.w_vo, "imu_rot": cfg.w_imu_rot, "tv": cfg.w_tv, "dv": cfg.w_dv, "loop": cfg.w_vo}
    R_dr = p.R_world_body_dr
    g = p.gravity_world
    for k in range(p.num_frames - 1):
        dt = p.dt_s[k]
        vo = se3_log(invert_se3(p.T_vo[k]) @ invert_se3(T[k]) @ T[k + 1])
        np.testing.assert_allclose(convert.tangent_pypose_to_gtsam(raw["vo"][k].numpy()), w["vo"] * vo, atol=1e-9)
        rot = so3_log(p.dR_imu[k].T @ T[k, :3, :3].T @ T[k + 1, :3, :3])
        np.testing.assert_allclose(raw["imu_rot"][k].numpy(), w["imu_rot"] * rot, atol=1e-9)
        R = T[k, :3, :3] if imu_frame == "graph" else R_dr[k]
        tv = (T[k + 1, :3, 3] - T[k, :3, 3]) - (v[k] * dt + R @ p.dp_imu[k] + 0.5 * g * dt**2)
        np.testing.assert_allclose(raw["tv"][k].numpy(), w["tv"] * tv, atol=1e-9)
        dv = (R @ p.dv_imu[k] + g * dt) - (v[k + 1] - v[k])
        np.testing.assert_allclose(raw["dv"][k].numpy(), w["dv"] * dv, atol=1e-9)
    for n, e in enumerate(p.loops):
        loop = se3_log(invert_se3(e.T_bi_bj) @ invert_se3(T[e.i]) @ T[e.j])
        W = np.linalg.cholesky(np.linalg.inv(e.covariance)).T  # loops carry covariances
        assert np.linalg.norm(raw["loop"][n].numpy()) == pytest.approx(np.linalg.norm(W @ loop), rel=1e-9)


def test_diagonal_vo_weights_are_permuted_to_pypose_order(synth, rng):
    """w_vo_rot / w_vo_trans: the twin whitens [tau, phi] by [w_trans, w_rot], the graph [omega, v] by
    [w_rot, w_trans]; loop edges without a covariance take the same weights."""
    p = dataclasses.replace(synth.problem, loops=[dataclasses.replace(e, covariance=None) for e in synth.problem.loops])
    cfg = BackendConfig(w_vo_rot=50.0, w_vo_trans=3.0)
    T, v = _perturbed_state(synth, rng)
    r, weights = _residuals(p, cfg, T, v)
    w = np.array([50.0] * 3 + [3.0] * 3)
    for k in range(p.num_frames - 1):
        vo = se3_log(invert_se3(p.T_vo[k]) @ invert_se3(T[k]) @ T[k + 1])
        np.testing.assert_allclose(convert.tangent_pypose_to_gtsam(r["vo"][k].numpy()), w * vo, atol=1e-9)
    for n, e in enumerate(p.loops):
        loop = se3_log(invert_se3(e.T_bi_bj) @ invert_se3(T[e.i]) @ T[e.j])
        np.testing.assert_allclose(convert.tangent_pypose_to_gtsam(r["loop"][n].numpy()), w * loop, atol=1e-9)
    cost = float(sum(PB.pvgo_cost_torch(r, weights).values()))
    assert cost == pytest.approx(_gtsam_cost(p, cfg, T, v), rel=1e-9)


@pytest.mark.parametrize("vo_split", [False, True])
@pytest.mark.parametrize("use_cov", [False, True])
@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
def test_cost_equals_twice_gtsam_graph_error(synth, rng, use_cov, robust, vo_split):
    """Weights (C_VO isotropic or diagonal), per-edge covariances (permuted to pypose order) and robust loop kernels."""
    cfg = BackendConfig(use_covariances=use_cov, loop_robust=robust, loop_robust_k=0.5)
    if vo_split:
        cfg = dataclasses.replace(cfg, w_vo_rot=60.0, w_vo_trans=2.5)
    T, v = _perturbed_state(synth, rng)
    r, weights = _residuals(synth.problem, cfg, T, v)
    cost = float(sum(PB.pvgo_cost_torch(r, weights).values()))
    assert cost == pytest.approx(_gtsam_cost(synth.problem, cfg, T, v), rel=1e-9)


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_robust_rho_is_twice_gtsam_mestimator_loss(kind):
    k = 1.345
    est = (gtsam.noiseModel.mEstimator.Huber if kind == "huber" else gtsam.noiseModel.mEstimator.Cauchy).Create(k)
    norms = np.array([0.0, 0.3, 1.0, 1.345, 2.0, 10.0])
    rho = PB.robust_rho(torch.as_tensor(norms**2), kind, k).numpy()
    np.testing.assert_allclose(rho, [2.0 * est.loss(x) for x in norms], rtol=1e-12, atol=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("imu_frame", FRAMES)
def test_same_cost_and_state_as_gtsam_lm(synth, imu_frame):
    """The issue's acceptance test: both back-ends reach the same cost (1e-6) and the same P*."""
    from islam_gtsam.backend import solve

    cfg = BackendConfig(imu_frame=imu_frame, use_covariances=True, relative_tolerance=1e-12, max_iterations=100)
    ours = PB.solve_pypose(synth.problem, cfg)
    ref = solve(synth.problem, cfg)
    assert ours.converged and ref.converged
    assert ours.cost_initial == pytest.approx(ref.cost_initial, rel=1e-9)
    assert ours.cost < ours.cost_initial
    assert ours.cost == pytest.approx(ref.cost, rel=1e-6)
    np.testing.assert_allclose(ours.T_world_body, ref.T_world_body, atol=1e-6)
    np.testing.assert_allclose(ours.v_world, ref.v_world, atol=1e-6)
    assert sum(ours.residual_norms.values()) == pytest.approx(ours.cost, rel=1e-12)


@pytest.mark.slow
def test_same_optimum_as_scipy_least_squares(real_data):
    """An independent solver (scipy, numeric Jacobian, gtsam-order residuals) on a tiny problem."""
    from scipy.optimize import least_squares

    real_data("euroc/groundtruth/V1_01_easy.csv")
    s = make_synthetic_problem("euroc", 8, seed=5)
    p = s.problem
    cfg = BackendConfig(imu_frame="graph", relative_tolerance=1e-14, max_iterations=100)
    T0, v0 = PB.initial_values(p, cfg)
    N, g = p.num_frames, p.gravity_world
    sig = np.r_[[cfg.prior_sigma_rot] * 3, [cfg.prior_sigma_pos_m] * 3]

    def unpack(x):
        xi, dv = x[: 6 * N].reshape(N, 6), x[6 * N :].reshape(N, 3)
        return np.stack([T0[k] @ se3_exp(xi[k]) for k in range(N)]), v0 + dv

    def residual(x):
        T, v = unpack(x)
        out = [se3_log(invert_se3(p.T_world_body0) @ T[0]) / sig, (v[0] - p.v_world0) / cfg.prior_sigma_vel_m_s]
        for k in range(N - 1):
            dt, R = p.dt_s[k], T[k, :3, :3]
            out.append(cfg.w_vo * se3_log(invert_se3(p.T_vo[k]) @ invert_se3(T[k]) @ T[k + 1]))
            out.append(cfg.w_imu_rot * so3_log(p.dR_imu[k].T @ R.T @ T[k + 1, :3, :3]))
            out.append(cfg.w_tv * ((T[k + 1, :3, 3] - T[k, :3, 3]) - (v[k] * dt + R @ p.dp_imu[k] + 0.5 * g * dt**2)))
            out.append(cfg.w_dv * ((R @ p.dv_imu[k] + g * dt) - (v[k + 1] - v[k])))
        return np.concatenate(out)

    ref = least_squares(residual, np.zeros(9 * N), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    ours = PB.solve_pypose(p, cfg)
    T_ref, v_ref = unpack(ref.x)
    assert ours.cost == pytest.approx(2.0 * ref.cost, rel=1e-6)
    np.testing.assert_allclose(ours.T_world_body, T_ref, atol=1e-6)
    np.testing.assert_allclose(ours.v_world, v_ref, atol=1e-6)


def test_gradient_reaches_measurements(synth):
    """The residual function is differentiable in the measurements (for the learning code)."""
    p = synth.problem
    cfg = BackendConfig()
    meas = PB.problem_tensors(p)
    weights = PB.problem_weights(p, cfg)
    T = convert.se3_lietensor_from_matrix(synth.T_world_body)
    v = torch.as_tensor(synth.v_world)
    dp = meas.dp.clone().requires_grad_(True)

    def cost_of(dp_):  # the C_txv term: the only one dp enters (a small sum keeps the FD exact)
        r = PB.pvgo_residuals_torch(dataclasses.replace(meas, dp=dp_), T, v, weights, "graph")
        return PB.pvgo_cost_torch(r, weights)["tv"]

    (grad,) = torch.autograd.grad(cost_of(dp), dp)
    eps = 1e-6
    bump = torch.zeros_like(dp)
    bump[3, 1] = eps
    numeric = (cost_of(meas.dp + bump) - cost_of(meas.dp - bump)) / (2 * eps)
    assert grad.abs().sum() > 0
    assert grad[3, 1].item() == pytest.approx(numeric.item(), rel=1e-6, abs=1e-12)


def test_dispatch_through_solve_and_time_limit(synth):
    from islam_gtsam.backend import solve

    cfg = BackendConfig(backend="pypose", pypose_time_limit_s=1e-9, max_iterations=5)
    res = solve(synth.problem, cfg)
    assert res.solver == "pypose-lm"
    assert not res.converged and "time limit" in res.info["stopped_by"]
    assert res.iterations == 1


def test_bad_input_and_size_bound(synth):
    bad = dataclasses.replace(synth.problem, dp_imu=synth.problem.dp_imu.copy())
    bad.dp_imu[5, 0] = np.nan
    with pytest.raises(IslamError, match="frame 5"):
        PB.solve_pypose(bad, BackendConfig())
    with pytest.raises(IslamError, match="pypose_max_jacobian_mb"):
        PB.solve_pypose(synth.problem, BackendConfig(pypose_max_jacobian_mb=0.01))


@pytest.mark.parametrize("bias_hat", [False, True])
@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_bias_aware_twin_equals_the_kernels_and_the_gtsam_graph(imu_frame, bias_hat):
    """With bias states the torch residuals are factors/kernels.py's (per pair, raw) and their cost is
    2 * graph.error of the GTSAM graph with bias keys (random walk and bias prior included)."""
    import sys
    from pathlib import Path

    from factors import kernels
    from factors.pvgo import B
    from islam_gtsam.backend.graph import build_graph, dead_reckoned_rotations

    sys.path.insert(0, str(Path(__file__).parent))
    from test_bias_backend import biased_flight

    problem, _ = biased_flight(seconds=1.0, vo_noise=1e-3)
    if bias_hat:  # front-end biases that change between pairs: the random walk on the absolute bias
        K = problem.num_frames - 1
        problem = dataclasses.replace(
            problem, bias_hat=np.linspace(0, 1, K)[:, None] * np.r_[0.02, 0, -0.01, 0.003, 0.001, -0.002]
        )
    cfg = BackendConfig(imu_frame=imu_frame, init="vo")
    graph, values, index = build_graph(problem, cfg)
    rng = np.random.default_rng(3)
    N = problem.num_frames
    T = np.stack(
        [values.atPose3(gtsam.symbol_shorthand.X(k)).matrix() @ se3_exp(rng.normal(0, 1e-2, 6)) for k in range(N)]
    )
    v = np.stack([values.atPoint3(gtsam.symbol_shorthand.V(k)) for k in range(N)]) + rng.normal(0, 1e-2, (N, 3))
    b = np.r_[[0.05, -0.02, 0.1, 0.004, -0.003, 0.002]] + rng.normal(0, 1e-3, (N, 6))
    moved = gtsam.Values()
    for k in range(N):
        moved.insert(gtsam.symbol_shorthand.X(k), gtsam.Pose3(T[k]))
        moved.insert(gtsam.symbol_shorthand.V(k), v[k])
        moved.insert(B(k), gtsam.imuBias.ConstantBias(b[k, :3], b[k, 3:]))
    meas = PB.problem_tensors(problem)
    Tt = convert.se3_lietensor_from_matrix(T, dtype=torch.float64)
    raw = PB.pvgo_residuals_torch(meas, Tt, torch.tensor(v), None, imu_frame, torch.tensor(b))
    R_ref = None if imu_frame == "graph" else dead_reckoned_rotations(problem)[:-1]
    J, dt = problem.bias_jac, problem.dt_s
    ref = {
        "imu_rot": kernels.imu_rot(T[:-1, :3, :3], T[1:, :3, :3], problem.dR_imu, J, b[:-1]),
        "tv": kernels.tv(
            T[:-1, :3, :3],
            T[:-1, :3, 3],
            T[1:, :3, :3],
            T[1:, :3, 3],
            v[:-1],
            dt,
            problem.dp_imu,
            problem.gravity_world,
            R_ref,
            J,
            b[:-1],
        ),
        "dv": kernels.dv(T[:-1, :3, :3], v[:-1], v[1:], dt, problem.dv_imu, problem.gravity_world, R_ref, J, b[:-1]),
    }
    for key, r in ref.items():
        np.testing.assert_allclose(raw[key].detach().numpy(), r, atol=1e-10, err_msg=key)
    weights = PB.problem_weights(problem, cfg)
    whitened = PB.pvgo_residuals_torch(meas, Tt, torch.tensor(v), weights, imu_frame, torch.tensor(b))
    cost = float(sum(PB.pvgo_cost_torch(whitened, weights).values()))
    assert cost == pytest.approx(2.0 * graph.error(moved), rel=1e-9)
