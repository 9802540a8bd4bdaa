"""The PVGO factors against DESIGN.md section 2, numerical derivatives and GTSAM built-ins."""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors import noise, pvgo
from factors.pvgo import V, X
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, se3_exp, so3_exp, so3_log

G = np.array([0.0, 0.0, -9.81])


def random_state(rng: np.random.Generator) -> tuple[gtsam.Values, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Values with X(0), X(1) (random poses) and V(0), V(1); returns (values, Ti, Tj, vi, vj)."""
    Ti, Tj = se3_exp(rng.normal(0, 1, 6)), se3_exp(rng.normal(0, 1, 6))
    vi, vj = rng.normal(0, 2, 3), rng.normal(0, 2, 3)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3(Ti))
    values.insert(X(1), gtsam.Pose3(Tj))
    values.insert(V(0), vi)
    values.insert(V(1), vj)
    return values, Ti, Tj, vi, vj


def numerical_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values) -> list[np.ndarray]:
    """d unwhitenedError / d (tangent of each key), by central differences (gtsam's numericalDerivative11)."""
    out = []
    for key in factor.keys():
        c = chr(gtsam.Symbol(key).chr())
        x0 = {"x": values.atPose3, "v": values.atPoint3, "b": values.atConstantBias}[c](key)

        def h(x, key=key):
            vals = gtsam.Values(values)
            vals.update(key, x)
            return factor.unwhitenedError(vals)

        out.append(numericalDerivative11(h, x0, delta=1e-6))
    return out


def analytic_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values, weight: float) -> list[np.ndarray]:
    """The Jacobians GTSAM linearizes with, unwhitened by an isotropic weight."""
    A = factor.linearize(values).jacobian()[0] / weight
    dims = [6 if gtsam.Symbol(k).chr() == ord("x") else 3 for k in factor.keys()]
    return np.split(A, np.cumsum(dims)[:-1], axis=1)


def custom_factor_cases(rng):
    """(name, factor, weight, reference residual fn(Ti, Tj, vi, vj)) for every PVGO factor."""
    dt = 0.1
    dp, dv = rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3)
    dp_w, dv_w = rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3)
    dR = so3_exp(rng.normal(0, 0.3, 3))
    Z = se3_exp(rng.normal(0, 0.3, 6))
    w = 3.0
    iso3 = noise.isotropic(w, 3)
    return [
        ("vo", pvgo.vo_factor(0, 1, Z, noise.isotropic(w, 6)), w, lambda Ti, Tj, vi, vj: pvgo.residual_vo(Ti, Tj, Z)),
        (
            "imu_rot",
            pvgo.imu_rot_factor(0, dR, noise.rotation_only_pose3(w)),
            w,
            lambda Ti, Tj, vi, vj: np.r_[pvgo.residual_imu_rot(Ti[:3, :3], Tj[:3, :3], dR), 0, 0, 0],
        ),
        (
            "tv_dead_reckoning",
            pvgo.tv_dead_reckoning_factor(0, dt, dp_w, iso3),
            w,
            lambda Ti, Tj, vi, vj: (Tj[:3, 3] - Ti[:3, 3]) - (vi * dt + dp_w),
        ),
        (
            "tv_graph",
            pvgo.tv_graph_factor(0, dt, dp, G, iso3),
            w,
            lambda Ti, Tj, vi, vj: (Tj[:3, 3] - Ti[:3, 3]) - (vi * dt + Ti[:3, :3] @ dp + 0.5 * G * dt * dt),
        ),
        (
            "dv_graph",
            pvgo.dv_graph_factor(0, dt, dv, G, iso3),
            w,
            lambda Ti, Tj, vi, vj: Ti[:3, :3] @ dv + G * dt - (vj - vi),
        ),
        # BetweenFactorPoint3 computes the negative of section 2's residual (same cost).
        (
            "dv_dead_reckoning",
            pvgo.dv_dead_reckoning_factor(0, dv_w, iso3),
            w,
            lambda Ti, Tj, vi, vj: -(dv_w - (vj - vi)),
        ),
    ]


CASE_NAMES = ["vo", "imu_rot", "tv_dead_reckoning", "tv_graph", "dv_graph", "dv_dead_reckoning"]


@pytest.mark.parametrize("case", range(len(CASE_NAMES)), ids=CASE_NAMES)
def test_residual_matches_section2_and_error_is_half_weighted_square(case):
    rng = np.random.default_rng(10 + case)
    for _ in range(5):
        values, Ti, Tj, vi, vj = random_state(rng)
        name, factor, w, ref = custom_factor_cases(rng)[case]
        r = ref(Ti, Tj, vi, vj)
        np.testing.assert_allclose(
            factor.unwhitenedError(values)[: r.size] if name != "imu_rot" else factor.whitenedError(values) / w,
            r,
            atol=1e-9,
        )
        assert factor.error(values) == pytest.approx(0.5 * w**2 * float(r @ r), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("case", range(len(CASE_NAMES)), ids=CASE_NAMES)
def test_jacobians_match_numerical_derivatives(case):
    rng = np.random.default_rng(100 + case)
    for _ in range(3):
        values, *_ = random_state(rng)
        _, factor, w, _ = custom_factor_cases(rng)[case]
        for H_num, H in zip(numerical_jacobians(factor, values), analytic_jacobians(factor, values, w)):
            if CASE_NAMES[case] == "imu_rot":  # the translation rows are whitened to exactly zero
                H_num = H_num.copy()
                np.testing.assert_array_equal(H[3:], 0.0)
                H_num[3:] = 0.0
            np.testing.assert_allclose(H, H_num, atol=1e-6)


@pytest.mark.parametrize("case", range(len(CASE_NAMES)), ids=CASE_NAMES)
def test_zero_error_at_truth(case):
    """Measurements made from the state itself give zero residual."""
    rng = np.random.default_rng(200 + case)
    values, Ti, Tj, vi, vj = random_state(rng)
    dt = 0.1
    Ri = Ti[:3, :3]
    if CASE_NAMES[case] == "vo":
        f = pvgo.vo_factor(0, 1, invert_se3(Ti) @ Tj, noise.isotropic(1, 6))
    elif CASE_NAMES[case] == "imu_rot":
        f = pvgo.imu_rot_factor(0, Ri.T @ Tj[:3, :3], noise.rotation_only_pose3(1.0))
    elif CASE_NAMES[case] == "tv_dead_reckoning":
        f = pvgo.tv_dead_reckoning_factor(0, dt, Tj[:3, 3] - Ti[:3, 3] - vi * dt, noise.isotropic(1, 3))
    elif CASE_NAMES[case] == "tv_graph":
        dp = Ri.T @ (Tj[:3, 3] - Ti[:3, 3] - vi * dt - 0.5 * G * dt * dt)
        f = pvgo.tv_graph_factor(0, dt, dp, G, noise.isotropic(1, 3))
    elif CASE_NAMES[case] == "dv_graph":
        f = pvgo.dv_graph_factor(0, dt, Ri.T @ (vj - vi - G * dt), G, noise.isotropic(1, 3))
    else:
        f = pvgo.dv_dead_reckoning_factor(0, vj - vi, noise.isotropic(1, 3))
    assert f.error(values) < 1e-20


# ---------------------------------------------------------------- C_IMU^R trick vs references
def _rot_reference_error(dR: np.ndarray, this, values, jacobians):
    """A plain CustomFactor for Log(dR^-1 R_i^-1 R_j) with gtsam's own Jacobians (reference only)."""
    Ri = values.atPose3(this.keys()[0]).rotation().matrix()
    Rj = values.atPose3(this.keys()[1]).rotation().matrix()
    E = Ri.T @ Rj
    Hl = np.zeros((3, 3), order="F")
    r = gtsam.Rot3.Logmap(gtsam.Rot3(dR.T @ E), Hl)  # Hl = Jr^-1(r)
    if jacobians is not None:
        # R_i Exp(w) turns A into A Exp(-E^T w): -Jr^-1 E^T; R_j Exp(w) into A Exp(w): Jr^-1.
        jacobians[0] = np.hstack([-Hl @ E.T, np.zeros((3, 3))])
        jacobians[1] = np.hstack([Hl, np.zeros((3, 3))])
    return r


@pytest.mark.parametrize("use_cov", [False, True])
def test_imu_rot_between_trick_equals_rotation_only_factor(use_cov):
    """The BetweenFactorPose3 with rotation-only noise gives exactly the 3-D residual's cost and
    linear system (its translation rows are zero), against a BetweenFactorRot3 on Rot3 keys and a
    reference CustomFactor."""
    rng = np.random.default_rng(7)
    w = 2.0
    cov = None
    if use_cov:
        A = rng.normal(size=(3, 3))
        cov = A @ A.T + 0.1 * np.eye(3)
    for _ in range(5):
        values, Ti, Tj, _, _ = random_state(rng)
        dR = so3_exp(rng.normal(0, 0.3, 3))
        model6 = noise.rotation_only_pose3(w, cov)
        trick = pvgo.imu_rot_factor(0, dR, model6)
        model3 = (
            gtsam.noiseModel.Isotropic.Sigma(3, 1 / w) if cov is None else gtsam.noiseModel.Gaussian.Covariance(cov)
        )
        rot_vals = gtsam.Values()
        rot_vals.insert(1, gtsam.Rot3(Ti[:3, :3]))
        rot_vals.insert(2, gtsam.Rot3(Tj[:3, :3]))
        builtin = gtsam.BetweenFactorRot3(1, 2, gtsam.Rot3(dR), model3)
        ref = gtsam.CustomFactor(model3, [X(0), X(1)], partial(_rot_reference_error, dR))
        assert trick.error(values) == pytest.approx(builtin.error(rot_vals), rel=1e-9)
        assert trick.error(values) == pytest.approx(ref.error(values), rel=1e-9)
        A_t, b_t = trick.linearize(values).jacobian()
        A_r, b_r = ref.linearize(values).jacobian()
        # Same normal equations (the whitened systems may differ by an orthogonal row rotation).
        np.testing.assert_allclose(A_t.T @ A_t, A_r.T @ A_r, atol=1e-9)
        np.testing.assert_allclose(A_t.T @ b_t, A_r.T @ b_r, atol=1e-9)
        r = so3_log(dR.T @ Ti[:3, :3].T @ Tj[:3, :3])
        info = w**2 * np.eye(3) if cov is None else np.linalg.inv(cov)
        assert trick.error(values) == pytest.approx(0.5 * r @ info @ r, rel=1e-9)


def test_vo_between_equals_section2_and_custom_reference():
    """C_VO is BetweenFactorPose3: its error is Log(T^-1 T_i^-1 T_j), and the numpy residual agrees."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        values, Ti, Tj, _, _ = random_state(rng)
        Z = se3_exp(rng.normal(0, 0.3, 6))
        f = pvgo.vo_factor(0, 1, Z, noise.isotropic(1.0, 6))
        np.testing.assert_allclose(f.unwhitenedError(values), pvgo.residual_vo(Ti, Tj, Z), atol=1e-9)


def test_dv_dead_reckoning_between_equals_custom_with_section2_sign():
    """BetweenFactorPoint3 error = -(dv_w - (v_j - v_i)): same cost and normal equations as the
    section-2 residual written as a CustomFactor."""
    rng = np.random.default_rng(4)
    dv_w = rng.normal(size=3)
    model = noise.isotropic(0.7, 3)

    def section2(this, values, jacobians):
        vi, vj = values.atPoint3(V(0)), values.atPoint3(V(1))
        if jacobians is not None:
            jacobians[0], jacobians[1] = np.eye(3), -np.eye(3)
        return dv_w - (vj - vi)

    ref = gtsam.CustomFactor(model, [V(0), V(1)], section2)
    f = pvgo.dv_dead_reckoning_factor(0, dv_w, model)
    for _ in range(3):
        values, *_ = random_state(rng)
        assert f.error(values) == pytest.approx(ref.error(values), rel=1e-12)
        np.testing.assert_allclose(f.unwhitenedError(values), -ref.unwhitenedError(values), atol=1e-12)
        A1, b1 = f.linearize(values).jacobian()
        A2, b2 = ref.linearize(values).jacobian()
        np.testing.assert_allclose(A1.T @ A1, A2.T @ A2, atol=1e-12)
        np.testing.assert_allclose(A1.T @ b1, A2.T @ b2, atol=1e-12)


# ---------------------------------------------------------------- small graph convergence
@pytest.mark.parametrize("imu_frame", ["graph", "dead_reckoning"])
def test_small_graph_converges_to_truth_from_perturbed_start(imu_frame):
    """5 frames, exact measurements of all four constraints, prior on frame 0, GTSAM's own LM."""
    rng = np.random.default_rng(5)
    n, dt = 5, 0.2
    T = [se3_exp(np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 1, 3)])]
    for _ in range(n - 1):
        T.append(T[-1] @ se3_exp(rng.normal(0, 0.2, 6)))
    v = rng.normal(0, 1, (n, 3))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(T[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    graph.add(gtsam.PriorFactorPoint3(V(0), v[0], gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    for k in range(n - 1):
        Ri, ti, tj = T[k][:3, :3], T[k][:3, 3], T[k + 1][:3, 3]
        graph.add(pvgo.vo_factor(k, k + 1, invert_se3(T[k]) @ T[k + 1], noise.isotropic(2.0, 6)))
        graph.add(pvgo.imu_rot_factor(k, Ri.T @ T[k + 1][:3, :3], noise.rotation_only_pose3(2.0)))
        dp_w = tj - ti - v[k] * dt
        dv_w = v[k + 1] - v[k]
        if imu_frame == "graph":
            graph.add(pvgo.tv_graph_factor(k, dt, Ri.T @ (dp_w - 0.5 * G * dt * dt), G, noise.isotropic(1.0, 3)))
            graph.add(pvgo.dv_graph_factor(k, dt, Ri.T @ (dv_w - G * dt), G, noise.isotropic(1.0, 3)))
        else:
            graph.add(pvgo.tv_dead_reckoning_factor(k, dt, dp_w, noise.isotropic(1.0, 3)))
            graph.add(pvgo.dv_dead_reckoning_factor(k, dv_w, noise.isotropic(1.0, 3)))
    initial = gtsam.Values()
    for k in range(n):
        initial.insert(X(k), gtsam.Pose3(T[k] @ se3_exp(rng.normal(0, 0.1, 6))))
        initial.insert(V(k), v[k] + rng.normal(0, 0.3, 3))
    assert graph.error(initial) > 1.0
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    assert graph.error(result) < 1e-16
    for k in range(n):
        np.testing.assert_allclose(result.atPose3(X(k)).matrix(), T[k], atol=1e-7)
        np.testing.assert_allclose(result.atPoint3(V(k)), v[k], atol=1e-7)


# ---------------------------------------------------------------- noise models
def test_isotropic_weight_gives_half_weighted_square():
    m = noise.isotropic(4.0, 6)
    r = np.arange(6.0)
    assert 0.5 * m.squaredMahalanobisDistance(r) == pytest.approx(0.5 * 16.0 * r @ r)


def test_gaussian_whitening_is_inverse_covariance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + np.eye(6)
    W = noise.sqrt_information(noise.gaussian(cov, "test"), 6)
    np.testing.assert_allclose(W.T @ W, np.linalg.inv(cov), atol=1e-10)


@pytest.mark.parametrize(
    "bad",
    [
        np.diag([1.0, -1.0, 1.0]),
        np.diag([1.0, 0.0, 1.0]),
        np.array([[1.0, 2.0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
        np.diag([1.0, np.nan, 1.0]),
    ],
)
def test_bad_covariances_are_rejected_with_their_label(bad):
    with pytest.raises(IslamError, match="frame 3 factor vo"):
        noise.gaussian(bad, "frame 3 factor vo")


@pytest.mark.parametrize("w", [0.0, -1.0, np.inf, np.nan])
def test_bad_weights_are_rejected(w):
    with pytest.raises(IslamError):
        noise.isotropic(w, 3)


@pytest.mark.parametrize("kind,k", [("huber", 1.345), ("cauchy", 0.5)])
def test_robust_kernels_match_their_loss(kind, k):
    base = noise.isotropic(2.0, 6)
    model = noise.robust(base, kind, k)
    rng = np.random.default_rng(1)
    Z = se3_exp(rng.normal(0, 0.1, 6))
    f = pvgo.vo_factor(0, 1, Z, model)
    values, Ti, Tj, _, _ = random_state(rng)
    e = np.linalg.norm(2.0 * pvgo.residual_vo(Ti, Tj, Z))
    if kind == "huber":
        rho = 0.5 * e * e if e <= k else k * (e - 0.5 * k)
    else:
        rho = 0.5 * k * k * np.log1p((e / k) ** 2)
    assert f.error(values) == pytest.approx(rho, rel=1e-9)
    assert noise.robust(base, "none", k) is base
    with pytest.raises(IslamError):
        noise.robust(base, "tukey-typo", k)
