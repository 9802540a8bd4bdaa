"""The trajectory spline: analytic derivatives against finite differences, C2 continuity, fit accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.data.trajectory_io import read_euroc_csv
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp, so3_log
from islam_gtsam.sim.spline import TrajectorySpline, fit_residuals, fit_spline


def _random_spline(rng: np.random.Generator, n: int = 12, dt: float = 0.2) -> TrajectorySpline:
    ctrl_p = np.cumsum(rng.normal(0, 0.3, (n, 3)), 0)
    ctrl_R = so3_exp(np.cumsum(rng.normal(0, 0.3, (n, 3)), 0))
    return TrajectorySpline(0.5, dt, ctrl_p, ctrl_R)


def test_derivatives_match_finite_differences(rng):
    spline = _random_spline(rng)
    t = rng.uniform(spline.t0_s + 1e-3, spline.t_end_s - 1e-3, 40)
    h = 1e-6
    s = spline.sample(t)
    v_num = (spline.position(t + h) - spline.position(t - h)) / (2 * h)
    a_num = (spline.position(t + h, 1) - spline.position(t - h, 1)) / (2 * h)
    R_plus, _ = spline.rotation(t + h)
    R_minus, _ = spline.rotation(t - h)
    w_num = so3_log(np.swapaxes(R_minus, -1, -2) @ R_plus) / (2 * h)
    np.testing.assert_allclose(s.v_world, v_num, atol=1e-6)
    np.testing.assert_allclose(s.a_world, a_num, atol=1e-4)
    np.testing.assert_allclose(s.omega_body, w_num, atol=1e-6)


def test_c2_continuity_across_knots(rng):
    spline = _random_spline(rng)
    knots = spline.t0_s + spline.dt_s * np.arange(1, len(spline.ctrl_p) - 3)
    eps = 1e-9
    for order in (0, 1, 2):
        left, right = spline.position(knots - eps, order), spline.position(knots + eps, order)
        np.testing.assert_allclose(left, right, atol=1e-6)
    (R_l, w_l), (R_r, w_r) = spline.rotation(knots - eps), spline.rotation(knots + eps)
    np.testing.assert_allclose(R_l, R_r, atol=1e-7)
    np.testing.assert_allclose(w_l, w_r, atol=1e-6)
    # angular acceleration continuous too (C2 on the group): compare one-sided differences
    h = 1e-4
    dw_l = (spline.rotation(knots - eps)[1] - spline.rotation(knots - h)[1]) / h
    dw_r = (spline.rotation(knots + h)[1] - spline.rotation(knots + eps)[1]) / h
    np.testing.assert_allclose(dw_l, dw_r, atol=5e-2 * (1 + np.abs(dw_l).max()))


def test_fit_recovers_a_spline_from_its_samples(rng):
    truth = _random_spline(rng, n=10, dt=0.1)
    t = np.linspace(truth.t0_s, truth.t_end_s, 400)
    s = truth.sample(t)
    fitted = fit_spline(t - truth.t0_s, s.T_world_body, knot_spacing_s=0.1, smoothing=0.0, rotation_iterations=20)
    res = fit_residuals(fitted, t - truth.t0_s, s.T_world_body)
    assert res["position_max_m"] < 1e-8
    assert res["rotation_max_rad"] < 1e-7


def test_fit_follows_real_euroc_groundtruth(real_data):
    gt = read_euroc_csv(real_data("euroc/groundtruth/V1_01_easy.csv"))
    t_s = (gt.t_ns[:600] - gt.t_ns[0]) * 1e-9
    spline = fit_spline(t_s, gt.T_world_body[:600], knot_spacing_s=0.05)
    res = fit_residuals(spline, t_s, gt.T_world_body[:600])
    assert res["position_rms_m"] < 2e-4 and res["rotation_rms_rad"] < 2e-4
    # its velocity agrees with the file's (vicon2gt) velocities
    v = spline.sample(t_s[5:-5]).v_world
    assert np.median(np.linalg.norm(v - gt.v_world[5:595], axis=1)) < 0.02


def test_fit_rejects_bad_input():
    T = np.tile(np.eye(4), (5, 1, 1))
    with pytest.raises(IslamError):
        fit_spline(np.array([0.0, 1.0, 1.0, 2.0, 3.0]), T, 0.1)
    with pytest.raises(IslamError):
        fit_spline(np.arange(3.0), T[:3], 0.1)
    with pytest.raises(ValueError):
        TrajectorySpline(0.0, 0.1, np.zeros((5, 3)), np.tile(np.eye(3), (5, 1, 1))).sample(np.array([1.0]))


def test_fit_smooths_jitter(rng):
    t = np.arange(0, 5, 0.005)
    p = np.stack([np.sin(t), np.cos(0.5 * t), 0.1 * t], 1)
    R = so3_exp(np.stack([0.2 * np.sin(t), 0.1 * t, np.zeros_like(t)], 1))
    noisy = make_se3(R, p + rng.normal(0, 1e-3, p.shape))
    spline = fit_spline(t, noisy, knot_spacing_s=0.05, smoothing=1e-2)
    s = spline.sample(t[100:-100])
    assert np.sqrt(np.mean(np.sum((s.p_world - p[100:-100]) ** 2, 1))) < 5e-4  # below the 1.7 mm jitter
