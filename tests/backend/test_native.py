"""The native formulation (backend/native.py, factors/native.py) against the paper-exact custom path.

imu_bias 'none' with isotropic weights is the same cost function: equal cost, gradient, Gauss-Newton
Hessian and optimum to 1e-9. With bias states the rotation's bias correction differs at second order
in the bias (bounded here); iSAM2 on the native graph reaches the batch LM optimum."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from factors import kernels
from factors import native as nf
from factors.pvgo import B, V, X
from islam_gtsam.backend import native
from islam_gtsam.backend.batched import PVGOObjective
from islam_gtsam.backend.graph import build_graph, imu_constants
from islam_gtsam.backend.solvers import solve
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from tests.backend.test_bias_backend import biased_flight
from tests.factors.pvgo_truth import make_problem

G = np.array([0.0, 0.0, -9.81])


def _random_pair(rng):
    dR = kernels.so3_exp(rng.normal(0, 0.2, (1, 3)))[0]
    Ri = kernels.so3_exp(rng.normal(0, 1.0, (1, 3)))[0]
    Rj = Ri @ dR @ kernels.so3_exp(rng.normal(0, 0.05, (1, 3)))[0]
    J = rng.normal(0, 0.1, (9, 6))
    J[0:3, :3] = 0.0  # the rotation does not depend on the accelerometer bias
    return dR, Ri, Rj, rng.normal(0, 1, 3), rng.normal(0, 1, 3), J, rng.normal(0, 1, (4, 3))


def _values(Ri, ti, Rj, tj, vi, vj, db):
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3(Ri), ti))
    vals.insert(X(1), gtsam.Pose3(gtsam.Rot3(Rj), tj))
    vals.insert(V(0), vi)
    vals.insert(V(1), vj)
    vals.insert(B(0), gtsam.imuBias.ConstantBias(db[:3], db[3:]))
    return vals


def test_pim_holds_the_given_deltas():
    rng = np.random.default_rng(0)
    dR, *_, J, _ = _random_pair(rng)
    pim = nf.pim_from_deltas(G, 0.0973, dR, np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0]), J)
    np.testing.assert_allclose(pim.deltaRij().matrix(), dR, atol=1e-15)
    np.testing.assert_array_equal(pim.deltaPij(), [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(pim.deltaVij(), [1.0, 2.0, -3.0])
    assert pim.deltaTij() == 0.0973
    np.testing.assert_array_equal(pim.biasHatVector(), np.zeros(6))


@pytest.mark.parametrize("with_bias", [False, True])
def test_imu_factor_blocks_are_the_papers_residuals_rotated(with_bias):
    """e = [-C_IMU^R, -R_j^T C_txv, R_j^T C_dv] (imu_frame 'graph'); p and v exact with a bias too,
    the rotation within the stated second-order bound."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        dR, Ri, Rj, dp, dv, J, (ti, tj, vi, vj) = _random_pair(rng)
        db = rng.normal(0, 0.02, 6) if with_bias else np.zeros(6)
        dt = np.array([0.1])
        pim = nf.pim_from_deltas(G, 0.1, dR, dp, dv, J if with_bias else None)
        f = gtsam.ImuFactor(X(0), V(0), X(1), V(1), B(0), pim)
        e = f.unwhitenedError(_values(Ri, ti, Rj, tj, vi, vj, db))
        Jb, dbb = (J[None], db[None]) if with_bias else (None, None)
        r_rot = kernels.imu_rot(Ri[None], Rj[None], dR[None], Jb, dbb)[0]
        r_tv = kernels.tv(Ri[None], ti[None], Rj[None], tj[None], vi[None], dt, dp[None], G, None, Jb, dbb)[0]
        r_dv = kernels.dv(Ri[None], vi[None], vj[None], dt, dv[None], G, None, Jb, dbb)[0]
        np.testing.assert_allclose(e[3:6], -Rj.T @ r_tv, atol=1e-12)
        np.testing.assert_allclose(e[6:9], Rj.T @ r_dv, atol=1e-12)
        if not with_bias:
            np.testing.assert_allclose(e[0:3], -r_rot, atol=1e-12)
        else:
            theta = np.linalg.norm(kernels.so3_log(dR[None])[0])
            x = np.linalg.norm(J[0:3] @ db)
            assert np.linalg.norm(e[0:3] + r_rot) <= theta * x * x + 1e-12


def _moved(values, rng, scale=1e-2):
    delta = gtsam.VectorValues()
    zero = values.zeroVectors()
    for key in values.keys():
        delta.insert(key, rng.normal(0, scale, zero.at(key).shape[0]))
    return values.retract(delta)


def _hessian_gradient(gfg, keys):
    ordering = gtsam.Ordering()
    for k in keys:
        ordering.push_back(k)
    H, eta = gfg.hessian(ordering)
    return H, eta


def _with_biases(values, native_values):
    out = gtsam.Values(values)
    for key in native_values.keys():
        if not out.exists(key):
            out.insert(key, native_values.atConstantBias(key))
    return out


def test_native_is_the_same_cost_and_gradient_without_bias():
    """imu_bias 'none', isotropic weights: cost and gradient on (X, V) equal the CustomFactor graph's
    at a state off the measurements (the bias keys are decoupled). The Gauss-Newton Hessians differ
    by terms in the residual (e = R_j^T r is another parametrization of the same |r|), so they are
    equal only where the residuals vanish: checked at the truth of exact measurements."""
    keys_of = lambda n: [X(k) for k in range(n)] + [V(k) for k in range(n)]
    problem, _, _ = make_problem(25, noise=0.05, loops=((2, 20),), seed=3)
    cfg = BackendConfig(imu_bias="none", init="vo")
    g1, v1, _ = build_graph(problem, cfg)
    g2, v2, _ = native.build_native_graph(problem, cfg)
    moved = _moved(v1, np.random.default_rng(2))
    moved2 = _with_biases(moved, v2)
    assert 2 * g2.error(moved2) == pytest.approx(2 * g1.error(moved), rel=1e-10)
    keys = keys_of(problem.num_frames)
    # the native graph's bias keys go last; they couple to nothing but their unit priors
    bkeys = [k for k in v2.keys() if gtsam.Symbol(k).chr() == ord("b")]
    H1, e1 = _hessian_gradient(g1.linearize(moved), keys)
    H2, e2 = _hessian_gradient(g2.linearize(moved2), keys + bkeys)
    n = H1.shape[0]
    np.testing.assert_allclose(e2[:n], e1, atol=1e-9 * max(np.abs(e1).max(), 1.0))
    assert np.abs(H2[:n, n:]).max() == 0.0

    exact, T_true, v_true = make_problem(25, noise=0.0, seed=3)
    g1, v1, _ = build_graph(exact, cfg)
    g2, v2, _ = native.build_native_graph(exact, cfg)
    truth = gtsam.Values()
    for k in range(exact.num_frames):
        truth.insert(X(k), gtsam.Pose3(gtsam.Rot3(T_true[k, :3, :3]), T_true[k, :3, 3].copy()))
        truth.insert(V(k), v_true[k].copy())
    H1, _ = _hessian_gradient(g1.linearize(truth), keys)
    H2, _ = _hessian_gradient(g2.linearize(_with_biases(truth, v2)), keys + bkeys)
    np.testing.assert_allclose(H2[:n, :n], H1, atol=1e-9 * np.abs(H1).max())


def test_native_lm_reaches_the_custom_optimum():
    problem, _, _ = make_problem(30, noise=0.05, loops=((3, 25),), seed=4)
    cfg = BackendConfig(imu_bias="none", init="vo", relative_tolerance=1e-14, max_iterations=100)
    custom = solve(problem, dataclasses.replace(cfg, formulation="custom"))
    nat = solve(problem, dataclasses.replace(cfg, formulation="native"))
    assert nat.info["formulation"] == "native" and nat.converged
    assert nat.cost == pytest.approx(custom.cost, rel=1e-9)
    np.testing.assert_allclose(nat.T_world_body, custom.T_world_body, atol=1e-6)
    np.testing.assert_allclose(nat.v_world, custom.v_world, atol=1e-6)
    for kind in ("vo", "imu_rot", "tv", "dv", "loop"):
        assert nat.residual_norms[kind] == pytest.approx(custom.residual_norms[kind], rel=1e-6, abs=1e-12)


def test_isam2_native_reaches_the_batch_optimum():
    """One update per frame, then the final updates: the batch LM cost to 1e-6 (relative)."""
    problem, _, _ = make_problem(60, noise=0.05, loops=((5, 50), (10, 58)), seed=5)
    cfg = BackendConfig(imu_bias="none", init="vo")
    lm = solve(problem, dataclasses.replace(cfg, formulation="native", relative_tolerance=1e-14, max_iterations=100))
    inc = solve(problem, dataclasses.replace(cfg, solver="isam2"))
    assert inc.solver == "isam2" and inc.info["formulation"] == "native" and inc.converged
    assert inc.cost == pytest.approx(lm.cost, rel=1e-6)
    # iSAM2's own updates (relinearization threshold 0.01) get within 1e-5; the certificate (1e-7)
    # then lets batch LM take the last step
    assert inc.info["isam2_cost"] == pytest.approx(lm.cost, rel=1e-5)
    assert inc.info["update_latency_s"].shape == (problem.num_frames,)


def test_with_bias_states_native_and_custom_optima_agree():
    """imu_bias 'estimate': the rotation's bias correction differs at second order, so the optima differ
    by far less than the bias and trajectory errors themselves."""
    problem, _ = biased_flight(seconds=3.0, vo_noise=1e-3)
    cfg = BackendConfig(init="vo", use_covariances=False, relative_tolerance=1e-12, max_iterations=100)
    custom = solve(problem, dataclasses.replace(cfg, formulation="custom"))
    nat = solve(problem, dataclasses.replace(cfg, formulation="native"))
    assert nat.bias is not None and nat.bias.shape == custom.bias.shape
    assert nat.cost == pytest.approx(custom.cost, rel=1e-5)
    np.testing.assert_allclose(nat.bias, custom.bias, atol=1e-4)
    np.testing.assert_allclose(nat.T_world_body[:, :3, 3], custom.T_world_body[:, :3, 3], atol=1e-4)


def test_covariance_models_match_where_the_graph_follows_the_dead_reckoning():
    """use_covariances: the native C_txv / C_dv models are the custom world-frame ones rotated by
    R_dr_k+1, so the costs are equal at states whose rotations are the dead-reckoned ones."""
    problem, _ = biased_flight(seconds=1.0, vo_noise=1e-3)
    problem = dataclasses.replace(problem, bias_jac=None)
    cfg = BackendConfig(imu_bias="none", use_covariances=True, init="vo")
    g1, v1, _ = build_graph(problem, cfg)
    g2, v2, _ = native.build_native_graph(problem, cfg)
    R_dr = imu_constants(problem).R_world_body_dr
    rng = np.random.default_rng(0)
    vals1, vals2 = gtsam.Values(), gtsam.Values(v2)
    for k in range(problem.num_frames):
        t = v1.atPose3(X(k)).translation() + rng.normal(0, 0.01, 3)
        pose = gtsam.Pose3(gtsam.Rot3(R_dr[k]), t)
        vel = v1.atPoint3(V(k)) + rng.normal(0, 0.01, 3)
        vals1.insert(X(k), pose)
        vals1.insert(V(k), vel)
        vals2.update(X(k), pose)
        vals2.update(V(k), vel)
    obj = PVGOObjective(
        g1, build_graph(problem, cfg)[2], problem, cfg.imu_frame, imu_constants(problem), np.arange(problem.num_frames)
    )
    assert g2.error(vals2) == pytest.approx(obj.error(vals1), rel=1e-9)


def test_dead_reckoning_has_no_native_form():
    problem, _, _ = make_problem(10, noise=0.01)
    cfg = BackendConfig(imu_frame="dead_reckoning", imu_bias="none")
    with pytest.raises(IslamError, match="dead_reckoning"):
        solve(problem, dataclasses.replace(cfg, formulation="native"))
    res = solve(problem, dataclasses.replace(cfg, solver="isam2"))  # auto: the custom path
    assert res.converged and "formulation" not in res.info


def test_online_estimate_is_available_after_every_frame():
    problem, T_true, _ = make_problem(20, noise=0.0)
    run = native.NativeIsam2(problem, BackendConfig(imu_bias="none", init="vo"))
    for k in range(problem.num_frames):
        T, _ = run.add_frame(k)
        np.testing.assert_allclose(T, T_true[k], atol=1e-6)
    with pytest.raises(IslamError, match="in order"):
        run.add_frame(problem.num_frames + 3)


def test_a_flagged_imu_interval_weighs_the_same_in_both_formulations():
    """problem.imu_valid False: sigma INVALID_IMU_SIGMA on that pair's IMU terms, native as custom."""
    problem, _, _ = make_problem(20, noise=0.05, seed=6)
    valid = np.ones(problem.num_frames - 1, dtype=bool)
    valid[[3, 11]] = False
    problem = dataclasses.replace(problem, imu_valid=valid)
    cfg = BackendConfig(imu_bias="none", init="vo")
    g1, v1, _ = build_graph(problem, cfg)
    g2, v2, _ = native.build_native_graph(problem, cfg)
    moved = _moved(v1, np.random.default_rng(7))
    assert g2.error(_with_biases(moved, v2)) == pytest.approx(g1.error(moved), rel=1e-10)


@pytest.mark.parametrize(
    ("offset", "linear", "relinearized"),
    [
        ("translation", 0.1, False),  # 0.05 m below the translation threshold
        ("translation", None, True),  # one threshold (0.01) for everything
        ("rotation", 0.1, True),  # 0.05 rad above the rotation threshold
    ],
)
def test_isam2_thresholds_by_variable_type(offset, linear, relinearized):
    """backend.isam2_relinearize_threshold_linear: translations, velocities and biases get their own
    relinearization threshold, rotations keep isam2_relinearize_threshold (GTSAM's own check decides)."""
    cfg = BackendConfig(isam2_relinearize_threshold=0.01, isam2_relinearize_threshold_linear=linear)
    params = native.isam2_params(cfg)
    isam = gtsam.ISAM2(params)
    graph = gtsam.NonlinearFactorGraph()
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), tight))
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(), tight))
    start = gtsam.Values()
    start.insert(X(0), gtsam.Pose3())
    if offset == "translation":
        start.insert(X(1), gtsam.Pose3(gtsam.Rot3(), np.array([0.05, 0.0, 0.0])))
    else:
        start.insert(X(1), gtsam.Pose3(gtsam.Rot3.Rz(0.05), np.zeros(3)))
    isam.update(graph, start)
    result = isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
    assert (result.getVariablesRelinearized() > 0) == relinearized


def test_isam2_updates_record_what_they_relinearized():
    problem, _, _ = make_problem(30, noise=0.05, loops=((3, 25),), seed=2)
    run = native.NativeIsam2(problem, BackendConfig(imu_bias="none", init="vo", isam2_relinearize_skip=1))
    for k in range(problem.num_frames):
        run.add_frame(k, [0] if k == 25 else [])
    assert len(run.relinearized) == len(run.reeliminated) == problem.num_frames
    # every update re-eliminates at least the new frame's variables; the loop edge re-eliminates the
    # path from frame 3 up to the root
    assert min(run.reeliminated) >= 1 and run.reeliminated[25] > 2 * (25 - 3)
