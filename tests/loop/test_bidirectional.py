"""The forward/backward (stereo-consistency) check of a verified loop edge (loop/verify.py).

References: central differences of the re-solved pose (the linear sensitivity), a Monte-Carlo spread
of the forward-backward difference under the modelled noise (its covariance), and exact synthetic
geometry with one frame's stereo corrupted (the decision).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from islam_gtsam.config import LoopConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, se3_exp, se3_log
from islam_gtsam.loop.detector import check_loop_config
from islam_gtsam.loop.features import FrameFeatures
from islam_gtsam.loop.verify import (
    _Observations,
    _residual_covariances,
    camera_relative_pose,
    check_bidirectional,
    difference_covariance,
    pose_sensitivity,
    project,
    refine_weighted,
    verify_pair,
)
from tests.loop.test_verify import T_BM_BQ, T_BODY_CAM0, K

BASELINE = 0.11


def _triangulate(uv: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    z = K[0, 0] * BASELINE / disparity
    return np.column_stack([(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z])


def _clean(n: int, seed: int = 1):
    """Exact measurements (u_m, v_m, d_m, u_q, v_q, d_q) of n points seen by both stereo frames."""
    rng = np.random.default_rng(seed)
    X_m = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)])
    T_cq_cm = camera_relative_pose(T_BM_BQ, T_BODY_CAM0)
    X_q = X_m @ T_cq_cm[:3, :3].T + T_cq_cm[:3, 3]
    return (
        project(K, np.eye(4), X_m),
        K[0, 0] * BASELINE / X_m[:, 2],
        project(K, T_cq_cm, X_m),
        K[0, 0] * BASELINE / X_q[:, 2],
    )


def _frames(uv_m, d_m, uv_q, d_q, seed: int = 2):
    n = uv_m.shape[0]
    desc = np.random.default_rng(seed).integers(0, 256, (n, 32), dtype=np.uint8)
    octaves = np.zeros(n, np.int64)
    return (
        FrameFeatures(uv_m, octaves, desc, _triangulate(uv_m, d_m)),
        FrameFeatures(uv_q, octaves, desc.copy(), _triangulate(uv_q, d_q)),
    )


def _noisy(rng, clean, sigma_px, sigma_d):
    uv_m, d_m, uv_q, d_q = clean
    return (
        uv_m + rng.normal(0, sigma_px, uv_m.shape),
        d_m + rng.normal(0, sigma_d, d_m.shape),
        uv_q + rng.normal(0, sigma_px, uv_q.shape),
        d_q + rng.normal(0, sigma_d, d_q.shape),
    )


def _observations(meas, cfg, forward: bool, backward: bool, T=T_BM_BQ):
    """Forward (match points in the query image) and / or backward residuals of every correspondence."""
    uv_m, d_m, uv_q, d_q = meas
    n = uv_m.shape[0]
    X_m, X_q = _triangulate(uv_m, d_m), _triangulate(uv_q, d_q)
    T_cq_cm = camera_relative_pose(T, T_BODY_CAM0)
    octaves, keys = np.zeros(n, np.int64), np.stack([np.arange(n), np.arange(n)], 1)
    obs = []
    if forward:
        obs.append(
            _Observations(
                X_m, uv_q, _residual_covariances(K, T_cq_cm, X_m, octaves, octaves, BASELINE, cfg), True, keys
            )
        )
    if backward:
        obs.append(
            _Observations(
                X_q,
                uv_m,
                _residual_covariances(K, invert_se3(T_cq_cm), X_q, octaves, octaves, BASELINE, cfg),
                False,
                keys,
            )
        )
    return obs


def test_pose_sensitivity_matches_central_differences():
    """d pose / d measurement of a two-view refinement (both residual directions) against re-solving
    with each measurement of one correspondence nudged by +-h."""
    cfg = LoopConfig()
    meas = _clean(60)  # exact measurements: at zero residual the Gauss-Newton sensitivity is the exact derivative
    obs = _observations(meas, cfg, True, True)
    T_hat = T_BM_BQ
    G, keys, _, _ = pose_sensitivity(K, T_hat, T_BODY_CAM0, obs, BASELINE)
    G0 = G[(keys == [0, 0]).all(1)].sum(0)  # both residuals of correspondence 0
    h = 1e-4
    for col, (array, index) in enumerate([(0, (0, 0)), (0, (0, 1)), (1, (0,)), (2, (0, 0)), (2, (0, 1)), (3, (0,))]):
        ends = []
        for sign in (1, -1):
            nudged = [m.copy() for m in meas]
            nudged[array][index] += sign * h
            # the residual covariances stay those of the unperturbed measurements (as in the linearization)
            o = [
                dataclasses.replace(a, points=b.points, uv=b.uv)
                for a, b in zip(obs, _observations(nudged, cfg, True, True))
            ]
            ends.append(se3_log(invert_se3(T_hat) @ refine_weighted(K, T_hat, T_BODY_CAM0, o, iterations=20)))
        np.testing.assert_allclose(G0[:, col], (ends[0] - ends[1]) / (2 * h), rtol=2e-3, atol=1e-8)


@pytest.mark.slow
def test_difference_covariance_matches_monte_carlo():
    """The forward estimate (match points in the query image) and the backward one (query points in
    the match image) of the same correspondences: their difference spreads as predicted, far less
    than the sum of their covariances (they share the keypoint noise). At the residual level of the
    rendered revisit sequence (0.3-0.4 px); at 1 px the direction in which the two estimates' linear
    terms cancel picks up second-order terms (twice the predicted variance there)."""
    cfg = LoopConfig(pixel_sigma_px=0.5, disparity_sigma_px=0.15)
    clean = _clean(80)
    rng = np.random.default_rng(4)
    diffs = []
    for _ in range(300):
        meas = _noisy(rng, clean, cfg.pixel_sigma_px, cfg.disparity_sigma_px)
        T_f = refine_weighted(K, T_BM_BQ, T_BODY_CAM0, _observations(meas, cfg, True, False), iterations=10)
        T_b = refine_weighted(K, T_BM_BQ, T_BODY_CAM0, _observations(meas, cfg, False, True), iterations=10)
        diffs.append(se3_log(invert_se3(T_f) @ T_b))
    diffs = np.array(diffs)
    G_f, keys_f, _, _ = pose_sensitivity(K, T_BM_BQ, T_BODY_CAM0, _observations(clean, cfg, True, False), BASELINE)
    G_b, keys_b, _, _ = pose_sensitivity(K, T_BM_BQ, T_BODY_CAM0, _observations(clean, cfg, False, True), BASELINE)
    octaves = np.zeros(80, np.int64)
    S = difference_covariance(G_f, keys_f, G_b, keys_b, octaves, octaves, cfg)
    L = np.linalg.cholesky(np.linalg.inv(S))
    ratio = np.linalg.eigvalsh(L.T @ np.cov(diffs.T) @ L)
    assert ratio.min() > 0.6 and ratio.max() < 1.6, ratio
    # Both estimates carry the small bias of depth from disparity (z ~ 1 / d): whitened, it stays well
    # under one sigma of the difference.
    assert np.linalg.norm(L.T @ diffs.mean(0)) < 0.5, L.T @ diffs.mean(0)
    S_sum = np.zeros((6, 6))
    for G in (G_f, G_b):
        S_sum += difference_covariance(
            G, keys_f, np.zeros((0, 6, 6)), np.zeros((0, 2), np.int64), octaves, octaves, cfg
        )
    assert np.trace(S_sum) > 4 * np.trace(S)  # the naive bound would hide a real disagreement


def _verified(frames, cfg):
    match, query = frames
    v = verify_pair(3, 90, match, query, K, T_BODY_CAM0, cfg, BASELINE)
    assert v.accepted, v.reason
    return v, match, query


def test_consistent_pair_passes_and_gets_the_joint_estimate():
    cfg = LoopConfig()
    v, match, query = _verified(_frames(*_noisy(np.random.default_rng(5), _clean(200), 0.5, 0.2)), cfg)
    b = check_bidirectional(v, match, query, K, T_BODY_CAM0, cfg, BASELINE)
    assert b.accepted and not b.skipped, b.reason
    assert b.backward_inliers >= 190 and b.rot_deg < 0.2 and b.trans_m < 0.01
    err = se3_log(invert_se3(b.T_bm_bq) @ T_BM_BQ)
    assert np.linalg.norm(err[:3]) < 2e-3 and np.linalg.norm(err[3:]) < 5e-3
    assert np.all(np.linalg.eigvalsh(b.covariance) > 0)
    # both directions' residuals: at least as tight (here every correspondence has stereo in both frames, so
    # the forward refinement already had both residuals and the two agree to rounding)
    assert np.linalg.det(b.covariance) <= np.linalg.det(v.covariance) * (1 + 1e-9)


def test_a_corrupted_query_stereo_is_rejected():
    """The query frame's 3-D points turned by 3 deg about its camera's vertical axis (a biased stereo
    frame): the forward direction, from the match frame's points, is right, the backward one 3 deg
    off, far beyond the uncertainty of their difference."""
    cfg = LoopConfig()
    match, query = _frames(*_noisy(np.random.default_rng(6), _clean(200), 0.5, 0.2))
    query = FrameFeatures(
        query.keypoints_px,
        query.octaves,
        query.descriptors,
        query.points_cam0 @ se3_exp(np.radians([0.0, 3.0, 0.0, 0, 0, 0]))[:3, :3].T,
    )
    v, match, query = _verified((match, query), cfg)
    assert np.degrees(np.linalg.norm(se3_log(invert_se3(v.T_bm_bq) @ T_BM_BQ)[:3])) < 0.2  # forward is right
    b = check_bidirectional(v, match, query, K, T_BODY_CAM0, cfg, BASELINE)
    assert not b.accepted and not b.skipped and b.T_bm_bq is None
    assert b.d2 > b.gate and (b.trans_m > cfg.bidirectional_min_trans_m or b.rot_deg > cfg.bidirectional_min_rot_deg)
    assert "disagree" in b.reason
    # The same disagreement under the floors passes: it is too small to matter.
    loose = dataclasses.replace(cfg, bidirectional_min_rot_deg=b.rot_deg + 1, bidirectional_min_trans_m=b.trans_m + 1)
    assert check_bidirectional(v, match, query, K, T_BODY_CAM0, loose, BASELINE).accepted


def test_backward_failure_rejects_and_missing_query_depth_skips():
    cfg = LoopConfig()
    uv_m, d_m, uv_q, d_q = _noisy(np.random.default_rng(7), _clean(200), 0.5, 0.2)
    match, query = _frames(uv_m, d_m, uv_q, d_q)
    v, _, _ = _verified((match, query), cfg)
    garbage = FrameFeatures(
        query.keypoints_px,
        query.octaves,
        query.descriptors,
        _triangulate(uv_q, np.random.default_rng(8).uniform(2, 40, 200)),
    )
    b = check_bidirectional(v, match, garbage, K, T_BODY_CAM0, cfg, BASELINE)
    # Random query depths: the backward PnP still finds a pose (little parallax), far from the forward one.
    assert not b.accepted and b.d2 > b.gate, b
    # The match frame's descriptors scrambled: the backward matching fails and that rejects the edge.
    scrambled = FrameFeatures(
        match.keypoints_px, match.octaves, np.random.default_rng(9).permutation(match.descriptors), match.points_cam0
    )
    b = check_bidirectional(v, scrambled, query, K, T_BODY_CAM0, cfg, BASELINE)
    assert not b.accepted and b.reason.startswith("backward verification failed"), b
    no_depth = FrameFeatures(query.keypoints_px, query.octaves, query.descriptors, np.full((200, 3), np.nan))
    b = check_bidirectional(v, match, no_depth, K, T_BODY_CAM0, cfg, BASELINE)
    assert b.accepted and b.skipped and b.T_bm_bq is None


def test_bidirectional_config_is_checked():
    for bad in (
        dict(bidirectional_probability=1.0),
        dict(bidirectional_min_rot_deg=-1.0),
        dict(bidirectional_min_trans_m=-0.1),
    ):
        with pytest.raises(IslamError, match="bidirectional"):
            check_loop_config(LoopConfig(**bad))
