"""TartanAir-style RME against a loop transcription of the TartanAir tools, and its invariances."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.evaluation.rme import relative_motion_error, relative_to_first, tartanair_scale
from islam_gtsam.geometry.lie import make_se3, so3_exp


def tartanair_reference(T_gt, T_est, scale, lengths=(5, 10, 15, 20, 25, 30, 35, 40)):
    """The tools' evaluate(): shift to the first pose, rescale, step-1 segments, mean of per-length means."""
    gt = np.array([np.linalg.inv(T_gt[0]) @ T for T in T_gt])
    est = np.array([np.linalg.inv(T_est[0]) @ T for T in T_est])
    if scale:
        steps_gt = [np.linalg.norm(gt[k + 1, :3, 3] - gt[k, :3, 3]) for k in range(len(gt) - 1)]
        steps_est = [np.linalg.norm(est[k + 1, :3, 3] - est[k, :3, 3]) for k in range(len(est) - 1)]
        ratios = [e / g for e, g in zip(steps_est, steps_gt) if g > 1e-4]
        est[:, :3, 3] *= 1.0 / np.mean(ratios)
    dist = [0.0]
    for k in range(1, len(gt)):
        dist.append(dist[-1] + np.linalg.norm(gt[k, :3, 3] - gt[k - 1, :3, 3]))
    per_length_r, per_length_t = [], []
    for length in lengths:
        r_errs, t_errs = [], []
        for first in range(len(gt)):
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            E = np.linalg.inv(np.linalg.inv(est[first]) @ est[last]) @ (np.linalg.inv(gt[first]) @ gt[last])
            r_errs.append(np.arccos(max(min(0.5 * (np.trace(E[:3, :3]) - 1), 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(E[:3, 3]) / length)
        if r_errs:
            per_length_r.append(np.degrees(np.mean(r_errs)))
            per_length_t.append(np.mean(t_errs))
    return np.mean(per_length_r), 100.0 * np.mean(per_length_t)


def wandering_flight(n: int, rng: np.random.Generator) -> np.ndarray:
    R = so3_exp(np.cumsum(rng.normal(scale=0.03, size=(n, 3)), 0))
    velocity = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), 0) + np.array([0.3, 0.1, 0.0])
    return make_se3(R, np.cumsum(velocity, 0) * 0.5)


@pytest.mark.parametrize("scale_align", [True, False])
def test_rme_equals_the_tartanair_tools_loops(rng, scale_align):
    T_gt = wandering_flight(260, rng)
    noise = make_se3(so3_exp(rng.normal(scale=3e-3, size=(260, 3))), rng.normal(scale=0.03, size=(260, 3)))
    T_est = T_gt @ noise
    T_est[:, :3, 3] *= 1.3  # a scale error that the alignment must remove (or not)
    result = relative_motion_error(T_gt, T_est, scale_align=scale_align)
    r_ref, t_ref = tartanair_reference(T_gt, T_est, scale_align)
    assert result["num_segments"] > 0
    assert result["r_rel_deg_per_m"] == pytest.approx(r_ref, rel=1e-9)
    assert result["t_rel_percent"] == pytest.approx(t_ref, rel=1e-9)


def test_scaled_and_moved_estimate_has_zero_rme(rng):
    T_gt = wandering_flight(200, rng)
    T_est = make_se3(so3_exp(np.array([0.5, -0.1, 2.0])), np.array([4.0, 1.0, -3.0])) @ T_gt
    T_est[:, :3, 3] *= 0.25
    result = relative_motion_error(T_gt, T_est)
    assert result["scale"] == pytest.approx(4.0, rel=1e-9)
    assert result["t_rel_percent"] == pytest.approx(0.0, abs=1e-9)
    assert result["r_rel_deg_per_m"] == pytest.approx(0.0, abs=1e-6)
    # Without the scale alignment the estimate covers a quarter of every segment's chord: about
    # 75 % of its length (chords are a little shorter, and travelled lengths a little longer, than L).
    unscaled = relative_motion_error(T_gt, T_est, scale_align=False)["t_rel_percent"]
    assert unscaled == pytest.approx(tartanair_reference(T_gt, T_est, False)[1], rel=1e-9)
    assert unscaled == pytest.approx(75.0, abs=3.0)


def test_scale_ignores_steps_without_ground_truth_motion():
    n = 10
    p_gt = np.zeros((n, 3))
    p_gt[5:, 0] = np.arange(5) * 1.0  # standing still for 5 frames, then 1 m steps
    p_est = p_gt * 2.0
    p_est[1:5, 1] = 1e-3 * np.arange(1, 5)  # jitter while the ground truth stands still
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    assert tartanair_scale(make_se3(eye, p_gt), make_se3(eye, p_est)) == pytest.approx(0.5)


def test_relative_to_first_starts_at_identity(rng):
    T = wandering_flight(20, rng)
    rel = relative_to_first(T)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(rel[7], np.linalg.inv(T[0]) @ T[7], atol=1e-9)
