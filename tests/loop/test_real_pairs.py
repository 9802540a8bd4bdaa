"""Geometric verification on real EuRoC V1_01 stereo pairs against two independent ground truths.

groundtruth.yaml holds the EuRoC ground truth shipped with the pairs; the OpenVINS vicon2gt
trajectory of V1_01 (euroc/groundtruth/V1_01_easy.csv) is a second, more accurate one. Measured
errors (loop.* defaults): pair (0, 1) 1.94 deg / 5.32 cm against groundtruth.yaml and
0.50 deg / 1.88 cm against vicon2gt; pair (2, 3) 0.52 deg / 4.15 cm and 0.45 deg / 1.33 cm.
The two ground truths disagree with each other by 1.5 deg on pair (0, 1). Both pairs pass the
forward/backward check (the two directions agree within 0.2 deg / 1.2 cm); its joint estimate is
0.38 deg / 1.39 cm and 0.25 deg / 0.80 cm off vicon2gt.
"""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, so3_log
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.detector import LoopStats, extract_features
from islam_gtsam.loop.pairs import read_loop_pairs
from islam_gtsam.loop.verify import verify_pair
from islam_gtsam.paths import data_root
from tests.conftest import _require

# (max rotation error deg, max translation error m) per pair, against each ground truth.
BOUNDS_YAML = {(0, 1): (2.3, 0.065), (2, 3): (0.7, 0.045)}
BOUNDS_VICON2GT = {(0, 1): (0.7, 0.025), (2, 3): (0.7, 0.02)}


@pytest.fixture(scope="module")
def pairs_data():
    # Module scope (features computed once), so the conftest's skip-or-fail check is called directly.
    lp = read_loop_pairs(_require(data_root() / "euroc" / "V1_01_easy_loop_pairs"))
    cfg = LoopConfig()
    feats = extract_features(lp.sequence, np.arange(len(lp.sequence)), cfg, LoopStats())
    return lp, feats, cfg


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    rot_deg = float(np.degrees(np.linalg.norm(so3_log(T_true[:3, :3].T @ T_est[:3, :3]))))
    return rot_deg, float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))


def _vicon2gt(lp) -> np.ndarray | None:
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.data.trajectory_io import read_euroc_csv

    path = data_root() / "euroc" / "groundtruth" / "V1_01_easy.csv"
    if not path.is_file():
        return None
    gt = interpolate_groundtruth(read_euroc_csv(path), lp.sequence.t_ns)
    assert np.array_equal(gt.t_ns, lp.sequence.t_ns)
    return gt.T_world_body


@pytest.mark.parametrize("pair", [(0, 1), (2, 3)])
def test_loop_pair_pose_matches_ground_truth(pairs_data, pair):
    lp, feats, cfg = pairs_data
    m, q = pair
    v = verify_pair(m, q, feats[m], feats[q], lp.sequence.camera.K, lp.sequence.T_body_cam0, cfg)
    assert v.accepted, v.reason
    assert v.inliers >= cfg.min_inliers and v.rms_px <= cfg.max_rms_px
    rot, trans = _errors(v.T_bm_bq, invert_se3(lp.T_world_body[m]) @ lp.T_world_body[q])
    assert rot < BOUNDS_YAML[pair][0] and trans < BOUNDS_YAML[pair][1], (rot, trans)
    T_vicon = _vicon2gt(lp)
    if T_vicon is not None:
        rot, trans = _errors(v.T_bm_bq, invert_se3(T_vicon[m]) @ T_vicon[q])
        assert rot < BOUNDS_VICON2GT[pair][0] and trans < BOUNDS_VICON2GT[pair][1], (rot, trans)
    # The covariance is a proper one in gtsam order: symmetric positive definite [6, 6].
    assert v.covariance.shape == (6, 6)
    assert np.allclose(v.covariance, v.covariance.T)
    assert np.all(np.linalg.eigvalsh(v.covariance) > 0)


@pytest.mark.parametrize("pair", [(0, 2), (0, 3), (1, 2), (1, 3)])
def test_non_loop_combinations_are_rejected(pairs_data, pair):
    lp, feats, cfg = pairs_data
    m, q = pair
    v = verify_pair(m, q, feats[m], feats[q], lp.sequence.camera.K, lp.sequence.T_body_cam0, cfg)
    assert not v.accepted
    assert v.code in ("few_matches", "pnp_failed", "few_inliers", "low_inlier_ratio", "high_rms")
    assert v.T_bm_bq is None


def test_detect_loops_finds_exactly_the_two_pairs(pairs_data):
    lp, _, _ = pairs_data
    # isolated pairs: no neighbouring frames can support a candidate, so the temporal check is off
    det = detect_loops(lp.sequence, LoopConfig(min_frame_gap=1, vocabulary_words=100, temporal_min_support=0))
    assert sorted((e.i, e.j) for e in det.edges) == [(0, 1), (2, 3)]
    assert det.stats.accepted == 2 and det.stats.queries == 3
    for e in det.edges:
        assert e.i < e.j and e.T_bi_bj.shape == (4, 4)


@pytest.mark.parametrize("pair", [(0, 1), (2, 3)])
def test_real_loop_pairs_pass_the_bidirectional_check(pairs_data, pair):
    """Both directions of a real revisit agree; the joint estimate keeps the accuracy bounds."""
    from islam_gtsam.loop.verify import check_bidirectional

    lp, feats, cfg = pairs_data
    m, q = pair
    K, C = lp.sequence.camera.K, lp.sequence.T_body_cam0
    v = verify_pair(m, q, feats[m], feats[q], K, C, cfg, lp.sequence.baseline_m)
    b = check_bidirectional(v, feats[m], feats[q], K, C, cfg, lp.sequence.baseline_m)
    assert b.accepted and not b.skipped, b.reason
    assert b.backward_inliers >= cfg.min_inliers
    rot, trans = _errors(b.T_bm_bq, invert_se3(lp.T_world_body[m]) @ lp.T_world_body[q])
    assert rot < BOUNDS_YAML[pair][0] and trans < BOUNDS_YAML[pair][1], (rot, trans)
    T_vicon = _vicon2gt(lp)
    if T_vicon is not None:
        rot, trans = _errors(b.T_bm_bq, invert_se3(T_vicon[m]) @ T_vicon[q])
        assert rot < BOUNDS_VICON2GT[pair][0] and trans < BOUNDS_VICON2GT[pair][1], (rot, trans)
    assert np.all(np.linalg.eigvalsh(b.covariance) > 0)
