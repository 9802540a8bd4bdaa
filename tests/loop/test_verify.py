"""PnP verification, the body-frame conversion and the edge covariance on exact synthetic geometry.

References: gtsam.Pose3 compositions and Logmap (not the project's lie helpers), and a Monte-Carlo
covariance of the estimated pose under known pixel noise.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import se3_exp
from islam_gtsam.loop.features import FrameFeatures
from islam_gtsam.loop.verify import body_relative_pose, camera_relative_pose, match_descriptors, project, verify_pair
from islam_gtsam.sim.profiles import camera_preset

K = np.array([[458.654, 0.0, 367.215], [0.0, 457.296, 248.375], [0.0, 0.0, 1.0]])
T_BODY_CAM0 = camera_preset("euroc").T_body_cam0
T_BM_BQ = se3_exp(np.array([0.05, -0.12, 0.08, 0.25, -0.1, 0.15]))


def _scene(rng: np.random.Generator, n: int, sigma_px: float, outliers: int = 0):
    """FrameFeatures of a match frame (3-D points) and a query frame seeing them through T_BM_BQ."""
    points = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 6, n)])
    T_cq_cm = camera_relative_pose(T_BM_BQ, T_BODY_CAM0)
    uv = project(K, T_cq_cm, points) + rng.normal(0, sigma_px, (n, 2))
    if outliers:
        uv[:outliers] = rng.uniform([0, 0], [752, 480], (outliers, 2))
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    octaves = np.zeros(n, np.int64)
    match = FrameFeatures(np.zeros((n, 2)), octaves, desc, points)
    query = FrameFeatures(uv, octaves, desc.copy(), np.full((n, 3), np.nan))
    return match, query


def test_body_relative_pose_agrees_with_gtsam_composition(rng):
    T_cq_cm = se3_exp(rng.normal(0, 0.3, 6))
    ref = (gtsam.Pose3(T_BODY_CAM0) * gtsam.Pose3(T_cq_cm).inverse() * gtsam.Pose3(T_BODY_CAM0).inverse()).matrix()
    assert np.allclose(body_relative_pose(T_cq_cm, T_BODY_CAM0), ref, atol=1e-12)
    assert np.allclose(camera_relative_pose(ref, T_BODY_CAM0), T_cq_cm, atol=1e-12)


def test_verify_recovers_the_pose_with_outliers(rng):
    match, query = _scene(rng, 200, 0.5, outliers=60)
    v = verify_pair(3, 90, match, query, K, T_BODY_CAM0, LoopConfig())
    assert v.accepted, v.reason
    assert (v.match, v.query) == (3, 90)
    assert 130 <= v.inliers <= 145  # the 140 true correspondences, give or take outliers landing close
    err = gtsam.Pose3.Logmap(gtsam.Pose3(v.T_bm_bq).between(gtsam.Pose3(T_BM_BQ)))
    assert np.linalg.norm(err[:3]) < 2e-3 and np.linalg.norm(err[3:]) < 5e-3


def test_query_stereo_points_join_the_refinement(rng):
    """Query keypoints with their own (noisy) stereo points add match-image residuals; a query
    point with a grossly wrong depth is gated out instead of pulling the pose."""
    match, query = _scene(rng, 150, 0.5)
    T_cq_cm = camera_relative_pose(T_BM_BQ, T_BODY_CAM0)
    X_q = match.points_cam0 @ T_cq_cm[:3, :3].T + T_cq_cm[:3, 3]
    X_q *= 1.0 + rng.normal(0, 0.005, (150, 1))  # 0.5 % depth noise along the ray
    X_q[:10] *= 1.5  # ten wrong disparities
    query = FrameFeatures(query.keypoints_px, query.octaves, query.descriptors, X_q)
    match = FrameFeatures(project(K, np.eye(4), match.points_cam0), match.octaves, match.descriptors, match.points_cam0)
    v = verify_pair(3, 90, match, query, K, T_BODY_CAM0, LoopConfig(), 0.11)
    assert v.accepted, v.reason
    err = gtsam.Pose3.Logmap(gtsam.Pose3(v.T_bm_bq).between(gtsam.Pose3(T_BM_BQ)))
    assert np.linalg.norm(err[:3]) < 2e-3 and np.linalg.norm(err[3:]) < 5e-3


def test_verify_rejects_too_few_matches_and_pure_outliers(rng):
    match, query = _scene(rng, 20, 0.5)
    v = verify_pair(0, 60, match, query, K, T_BODY_CAM0, LoopConfig(min_inliers=30))
    assert not v.accepted and v.code == "no_points"  # 20 stereo points cannot give 30 inliers
    match, query = _scene(rng, 200, 0.5)
    foreign = rng.integers(0, 256, (180, 32), dtype=np.uint8)  # only 20 query features look alike
    query = FrameFeatures(
        query.keypoints_px, query.octaves, np.concatenate([query.descriptors[:20], foreign]), query.points_cam0
    )
    v = verify_pair(0, 60, match, query, K, T_BODY_CAM0, LoopConfig(min_inliers=30))
    assert not v.accepted and v.code == "few_matches" and v.matches < 30
    match, query = _scene(rng, 200, 0.5, outliers=200)
    v = verify_pair(0, 60, match, query, K, T_BODY_CAM0, LoopConfig())
    assert not v.accepted and v.code in ("few_inliers", "pnp_failed", "low_inlier_ratio")


def test_match_descriptors_ratio_test_and_uniqueness(rng):
    train = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    query = np.concatenate([train[:10], train[:1]])  # row 10 duplicates row 0: one of them must go
    pairs = match_descriptors(query, train, 0.8, 64)
    assert {tuple(p) for p in pairs} == {(i, i) for i in range(10)}


@pytest.mark.slow
def test_covariance_matches_monte_carlo_spread():
    """The edge covariance (gtsam order, right perturbation) equals the spread of the estimate when
    the match keypoints, the disparities and the query keypoints carry the modelled noise."""
    rng = np.random.default_rng(7)
    sigma_px, sigma_d, baseline_m = 0.7, 0.3, 0.11
    cfg = LoopConfig(pixel_sigma_px=sigma_px, disparity_sigma_px=sigma_d, pnp_threshold_px=6.0, max_rms_px=4.0)
    truth = _scene(np.random.default_rng(1), 120, 0.0)[0]  # one fixed scene, fresh noise per run
    X = truth.points_cam0
    uv_m = X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    d = K[0, 0] * baseline_m / X[:, 2]
    clean_uv_q = project(K, camera_relative_pose(T_BM_BQ, T_BODY_CAM0), X)
    errors, covs = [], []
    for _ in range(300):
        u, v = (uv_m + rng.normal(0, sigma_px, uv_m.shape)).T
        z = K[0, 0] * baseline_m / (d + rng.normal(0, sigma_d, d.shape))
        X_noisy = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        match = FrameFeatures(uv_m, truth.octaves, truth.descriptors, X_noisy)
        query = FrameFeatures(
            clean_uv_q + rng.normal(0, sigma_px, clean_uv_q.shape),
            truth.octaves,
            truth.descriptors.copy(),
            np.full_like(X, np.nan),
        )
        v = verify_pair(0, 100, match, query, K, T_BODY_CAM0, cfg, baseline_m)
        assert v.accepted and v.inliers >= 115
        # delta with T_true = T_est Exp(delta), gtsam order [omega, v]
        errors.append(gtsam.Pose3.Logmap(gtsam.Pose3(v.T_bm_bq).between(gtsam.Pose3(T_BM_BQ))))
        covs.append(v.covariance)
    errors = np.array(errors)
    C_pred = np.mean(covs, axis=0)
    C_emp = errors.T @ errors / errors.shape[0]
    L = np.linalg.cholesky(np.linalg.inv(C_pred))
    ratio = np.linalg.eigvalsh(L.T @ C_emp @ L)
    assert ratio.min() > 0.55 and ratio.max() < 1.6, ratio  # 300 samples: extremes spread by ~0.2
    nees = np.mean([e @ np.linalg.solve(C, e) for e, C in zip(errors, covs)])
    assert 5.0 < nees < 7.2, nees


def test_analytic_refinement_jacobian_matches_central_differences(rng):
    from islam_gtsam.loop.verify import _numerical_jacobian, _Observations, _residuals_and_jacobian

    K = np.array([[400.0, 0, 320], [0, 410.0, 240], [0, 0, 1]])
    T = se3_exp(np.r_[rng.normal(0, 0.2, 3), rng.normal(0, 0.5, 3)])
    X = np.c_[rng.uniform(-2, 2, (40, 2)), rng.uniform(3, 8, 40)]
    obs = [
        _Observations(X, rng.uniform(0, 600, (40, 2)), np.tile(np.eye(2), (40, 1, 1)), True),
        _Observations(X[:25] * 0.9, rng.uniform(0, 600, (25, 2)), np.tile(np.eye(2), (25, 1, 1)), False),
    ]
    r, J = _residuals_and_jacobian(K, T, T_BODY_CAM0, obs)
    r_num, J_num = _numerical_jacobian(K, T, T_BODY_CAM0, obs)
    np.testing.assert_allclose(r, r_num, atol=1e-9)
    np.testing.assert_allclose(J, J_num, rtol=1e-5, atol=1e-4)


def test_an_edge_longer_than_the_stereo_range_is_rejected(rng):
    """|t| of T_BM_BQ is 0.31 m: 2.8 baselines of 0.11 m. With a 0.005 m baseline it would be 62
    baselines, past ORB-SLAM's 40-baseline 'close' range: a translation rejection."""
    match, query = _scene(rng, 200, 0.5)
    assert verify_pair(3, 90, match, query, K, T_BODY_CAM0, LoopConfig(), 0.11).accepted
    v = verify_pair(3, 90, match, query, K, T_BODY_CAM0, LoopConfig(), 0.005)
    assert not v.accepted and v.code == "translation" and "max_translation_baselines" in v.reason
    assert verify_pair(3, 90, match, query, K, T_BODY_CAM0, LoopConfig(max_translation_baselines=0), 0.005).accepted


def test_hamming_knn_and_word_assignment_match_brute_force_with_ties():
    """features.hamming_knn against numpy brute force: the same distances, and nearest_words keeps the
    lowest index on ties (words repeated on purpose), as np.argmin does."""
    from islam_gtsam.loop.features import hamming_knn
    from islam_gtsam.loop.vocabulary import hamming_to_words, nearest_words, unpack_bits

    rng = np.random.default_rng(5)
    base = rng.integers(0, 256, (60, 32), dtype=np.uint8)
    words = np.concatenate([base, base[:20], base[5:15]])  # exact duplicates: ties at every distance
    flips = rng.random((400, 256)) < 0.08
    query = np.packbits(unpack_bits(base[rng.integers(0, 60, 400)]).astype(bool) ^ flips, axis=1)
    D = hamming_to_words(unpack_bits(query), unpack_bits(words))
    idx, dist = nearest_words(query, words)
    assert np.array_equal(idx, np.argmin(D, axis=1)) and np.array_equal(dist, D.min(1).astype(np.int32))
    d2, i2 = hamming_knn(query, words, 2)
    assert np.array_equal(d2, np.sort(D, axis=1)[:, :2].astype(np.int32))
    assert np.all(D[np.arange(400)[:, None], i2] == d2)
    d_none, i_none = hamming_knn(query[:3], words[:1], 2)  # fewer train rows than k
    assert np.all(i_none[:, 1] == -1) and np.all(d_none[:, 1] > 256)
