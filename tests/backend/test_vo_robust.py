"""backend.vo_robust: a robust kernel on the C_VO edges, honoured by every solver and by the torch twin.

A VO outlier pair (a flow / pose failure) is bridged by the IMU instead of bending the trajectory; the
kernel is GTSAM's own mEstimator on each VO BetweenFactorPose3 (noise.robust), so LM, the loop
reweighting, windows and iSAM2 (native factors) see the same cost; the PyPose twin / the learning's U
apply rho(s) = 2 loss(sqrt(s)) to the same whitened norms.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import torch

from islam_gtsam.backend import build_graph, measurement_linearization, solve
from islam_gtsam.backend.graph import insert_states
from islam_gtsam.config import BackendConfig, load_config
from islam_gtsam.geometry.lie import se3_exp
from tests.backend.test_gtsam_linearization import perturb_measurement, state_values
from tests.factors.pvgo_truth import make_problem

OUTLIERS = (9, 21)  # frame pairs whose VO is replaced by a gross error (20 cm, 4 deg off)
# weights that match make_problem's noise (VO 0.01 rad / 0.02 m per component at noise 1, IMU 0.005-0.01)
CFG = BackendConfig(w_vo_rot=100.0, w_vo_trans=50.0, w_imu_rot=200.0, w_tv=200.0, w_dv=100.0, loop_robust="none")


def _with_vo_outliers(problem):
    T_vo = problem.T_vo.copy()
    for k in OUTLIERS:
        T_vo[k] = T_vo[k] @ se3_exp(np.array([0.05, -0.04, 0.03, 0.2, -0.1, 0.1]))
    return dataclasses.replace(problem, T_vo=T_vo)


@pytest.fixture(scope="module")
def outlier_problem():
    problem, T, v = make_problem(30, noise=1.0, seed=21)
    return _with_vo_outliers(problem), T, v


def _ate(T, T_true):
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - T_true[:, :3, 3]) ** 2, axis=1))))


def test_kernel_wraps_every_vo_model_and_default_is_gaussian(outlier_problem):
    problem, _, _ = outlier_problem
    for cfg, robust in ((CFG, False), (dataclasses.replace(CFG, vo_robust="cauchy"), True)):
        for use_cov in (False, True):
            c = dataclasses.replace(cfg, use_covariances=use_cov)
            p = dataclasses.replace(problem, cov_vo=np.tile(np.diag([1e-4] * 3 + [4e-4] * 3), (29, 1, 1)))
            _, _, index = build_graph(p, c)
            models = [m for m, k in zip(index.models, index.kinds) if k == "vo"]
            assert len(models) == 29
            assert all(isinstance(m, gtsam.noiseModel.Robust) == robust for m in models)
    assert load_config("euroc").backend.vo_robust == "cauchy"  # the EuRoC preset uses it (docs/fusion.md)


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_kernel_bridges_vo_outlier_pairs_with_lm_and_isam2(outlier_problem, kind):
    """The outlier pairs pull the Gaussian solution; the kernel lets the IMU bridge them (closer to the
    truth), and iSAM2 (native factors, GTSAM's own robust linearization) reaches LM's robust optimum."""
    problem, T, _ = outlier_problem
    clean, _, _ = make_problem(30, noise=1.0, seed=21)
    plain = solve(problem, CFG)
    cfg = dataclasses.replace(CFG, vo_robust=kind, vo_robust_k=1.0)
    lm = solve(problem, cfg)
    reference = solve(clean, CFG)  # what the graph gives without the outliers
    assert lm.converged and plain.converged
    assert lm.info["vo_robust_start_iterations"] > 0  # started from the Gaussian optimum
    assert _ate(lm.T_world_body, T) < 0.6 * _ate(plain.T_world_body, T)
    assert _ate(lm.T_world_body, reference.T_world_body) < 0.5 * _ate(plain.T_world_body, reference.T_world_body)
    inc = solve(problem, dataclasses.replace(cfg, solver="isam2"))
    assert inc.converged
    assert inc.cost == pytest.approx(lm.cost, rel=1e-3)
    np.testing.assert_allclose(inc.T_world_body[:, :3, 3], lm.T_world_body[:, :3, 3], atol=5e-3)
    # the cost the solvers report is the robust one: the outliers' residuals enter as rho, not r^2
    graph, _, _ = build_graph(problem, cfg)
    values = gtsam.Values()
    insert_states(values, lm.T_world_body, lm.v_world, bias=None)
    assert lm.cost == pytest.approx(2.0 * graph.error(values), rel=1e-9)


def test_robust_loop_reweighting_keeps_the_vo_kernel(outlier_problem):
    """loop.robust dcs (the presets'): its rounds build the graph with the same VO kernel."""
    from islam_gtsam.backend.problem import LoopEdge
    from islam_gtsam.config import LoopConfig
    from islam_gtsam.geometry.lie import invert_se3

    problem, T, _ = outlier_problem
    loops = [LoopEdge(2, 27, invert_se3(T[2]) @ T[27], np.diag([1e-6] * 3 + [1e-4] * 3))]
    p = dataclasses.replace(problem, loops=loops)
    cfg = dataclasses.replace(CFG, vo_robust="cauchy")
    dcs = solve(p, cfg, loop_cfg=LoopConfig(robust="dcs"))
    plain = solve(p, CFG, loop_cfg=LoopConfig(robust="dcs"))
    assert dcs.info["robust_loops"]["switched_off"] == []
    assert _ate(dcs.T_world_body, T) < 0.7 * _ate(plain.T_world_body, T)


@pytest.mark.parametrize("use_cov", [False, True])
@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_twin_cost_equals_twice_graph_error(outlier_problem, kind, use_cov):
    from islam_gtsam.backend import pypose_backend as PB
    from islam_gtsam.geometry import convert

    problem, T, v = outlier_problem
    p = dataclasses.replace(problem, cov_vo=np.tile(np.diag([1e-4] * 3 + [4e-4] * 3), (29, 1, 1)))
    cfg = dataclasses.replace(CFG, vo_robust=kind, vo_robust_k=0.7, use_covariances=use_cov)
    meas = PB.problem_tensors(p)
    weights = PB.problem_weights(p, cfg)
    Tt = convert.se3_lietensor_from_matrix(T, dtype=torch.float64)
    vt = torch.as_tensor(v, dtype=torch.float64)
    r = PB.pvgo_residuals_torch(meas, Tt, vt, weights, cfg.imu_frame)
    parts = PB.pvgo_cost_torch(r, weights)
    graph, _, index = build_graph(p, cfg)
    values = gtsam.Values()
    insert_states(values, T, v)
    assert float(sum(parts.values())) == pytest.approx(2.0 * graph.error(values), rel=1e-9)
    vo_graph = sum(2.0 * graph.at(s).error(values) for s in index.slots("vo"))
    assert float(parts["vo"]) == pytest.approx(vo_graph, rel=1e-9)
    assert float(parts["vo"]) < float(r["vo"].square().sum())  # the kernel is active on the outliers


def test_measurement_gradient_with_the_vo_kernel_matches_numerical_derivative(outlier_problem):
    """dL/dz of the VO measurements at the robust optimum (the outlier pairs in the kernel's tail, weight
    well below 1) against central differences of 2 graph.error: the one-step gradient with the IRLS
    weights fixed at the optimum is the robust cost's gradient."""
    problem, _, _ = outlier_problem
    cfg = dataclasses.replace(CFG, vo_robust="cauchy", vo_robust_k=1.0)
    result = solve(problem, cfg)
    values = state_values(result)
    lin = measurement_linearization(problem, cfg, result.T_world_body, result.v_world)
    kl = lin["vo"]
    assert kl.robust_weight[list(OUTLIERS)].max() < 0.2 and kl.robust_weight.max() > 0.5
    grad = kl.gradient()
    h = 1e-6
    for row in (*OUTLIERS, 3):
        m = int(kl.measurement[row])
        num = np.empty(6)
        for c in range(6):
            d = np.zeros(6)
            d[c] = h
            gp = build_graph(perturb_measurement(problem, "vo", m, d), cfg, validate=False)[0]
            gm = build_graph(perturb_measurement(problem, "vo", m, -d), cfg, validate=False)[0]
            num[c] = (2 * gp.error(values) - 2 * gm.error(values)) / (2 * h)
        np.testing.assert_allclose(grad[row], num, atol=1e-5 * max(1.0, np.abs(num).max()))
