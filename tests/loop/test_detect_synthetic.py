"""Loop detection on a rendered sequence that revisits its start, and the PVGO it corrects.

The sequence (islam_gtsam.testing.revisit) flies 1.45 laps of a shrinking circle in a simulated
room at 4 Hz (47 frames, 32 per lap). Measured with the settings below (main's numba renderer):
16 edges, every one between overlapping views (precision 1.0); median pose error 0.11 deg /
0.6 cm, the worst 0.31 deg / 1.7 cm; all 16 queries that have a revisit within 0.5 m and 25 deg
get an edge (recall 1.0). The forward/backward check rejects (0, 29) and (0, 30) (4.25 and 2.02 deg
off; frame 0 is dominated by a texture that runs along the rows, which stereo matching handles
badly): their two directions disagree by 4.5 and 2.1 deg (good edges: at most 0.2 deg / 1.2 cm).
Without the check they stay, and the PVGO's ATE on a VO drifting 1 deg of yaw per frame pair drops
from 0.588 m only to 0.165 m; with it, to 0.072 m.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from islam_gtsam.config import BackendConfig, LoopConfig
from islam_gtsam.loop import detect_loops
from islam_gtsam.testing.revisit import rotation_error_deg

pytestmark = pytest.mark.slow

GAP = 16  # half a lap: frames closer in time are odometry's business
CFG = LoopConfig(min_frame_gap=GAP, vocabulary_words=200, vocabulary_samples=8000)


@pytest.fixture(scope="module")
def detection():
    import torch

    torch.set_num_threads(1)
    from islam_gtsam.testing.revisit import revisit_sequence

    rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
    return rs, detect_loops(rs.sequence, CFG)


def test_detected_loops_are_true_revisits_with_accurate_poses(detection):
    rs, det = detection
    # Precision against overlapping views (cameras within 1 m and 40 deg); recall over the
    # queries with a close revisit (0.5 m, 25 deg).
    loose = {tuple(p) for p in rs.true_revisits(GAP, radius_m=1.0, angle_deg=40.0)}
    strict_queries = {int(q) for _, q in rs.true_revisits(GAP, radius_m=0.5, angle_deg=25.0)}
    assert len(det.edges) >= 10
    rot_deg, trans_m = [], []
    for e in det.edges:
        assert (e.i, e.j) in loose, (e.i, e.j)
        assert e.j - e.i >= GAP
        T_true = rs.relative_pose(e.i, e.j)
        rot_deg.append(rotation_error_deg(T_true, e.T_bi_bj))
        trans_m.append(np.linalg.norm(T_true[:3, 3] - e.T_bi_bj[:3, 3]))
    rot_deg, trans_m = np.array(rot_deg), np.array(trans_m)
    assert rot_deg.max() < 2.0 and trans_m.max() < 0.12, (rot_deg.max(), trans_m.max())
    assert np.median(rot_deg) < 0.3 and np.median(trans_m) < 0.015
    assert np.mean((rot_deg < 0.5) & (trans_m < 0.03)) >= 0.9
    found = {e.j for e in det.edges}
    recall = len(found & strict_queries) / len(strict_queries)
    assert len(strict_queries) >= 10 and recall >= 0.9, recall
    assert det.stats.accepted == len(det.edges) and det.stats.queries == len(rs.sequence) - GAP
    # The forward/backward check ran on the candidates that reached the per-query step, in order of
    # inliers until one passed; its rejections are counted under their own name and recorded with the
    # disagreement (loops.json).
    from islam_gtsam.loop.detector import detection_to_dict

    by_check = [c for c in det.candidates if c.rejected_by == "bidirectional"]
    checked = [c for c in det.candidates if c.bidirectional is not None]
    assert det.stats.rejected_by.get("bidirectional", 0) == len(by_check) >= 1
    assert det.stats.bidirectional_checked == len(checked) <= det.stats.verified
    assert {c.rejected_by for c in checked} <= {"", "bidirectional", "accuracy", "pcm"}
    assert all(
        c.bidirectional is None for c in det.candidates if c.rejected_by in ("odometry", "temporal", "per_query")
    )
    record = {(c["i"], c["j"]): c for c in detection_to_dict(det)["candidates"]}
    for c in by_check:
        r = record[(c.match, c.query)]
        assert r["bidirectional_d2"] > c.bidirectional.gate and r["bidirectional_rot_deg"] >= 0


def test_no_edge_between_frames_closer_than_the_gap(detection):
    rs, _ = detection
    # 5 queries only: their 2 verified candidates cannot reach temporal support 2 (not this test's subject)
    cfg = dataclasses.replace(
        CFG, min_frame_gap=36, vocabulary_words=100, vocabulary_samples=3000, temporal_min_support=0
    )
    det = detect_loops(rs.sequence, cfg, frame_ids=np.arange(0, len(rs.sequence), 2))
    assert det.edges and all(e.j - e.i >= 36 for e in det.edges)
    assert all(e.i % 2 == 0 and e.j % 2 == 0 for e in det.edges)  # edges name sequence frames


def test_loop_edges_reduce_the_pvgo_drift(detection):
    from islam_gtsam.backend import solve
    from islam_gtsam.data.sequence import GroundTruth
    from islam_gtsam.evaluation.metrics import ate
    from islam_gtsam.geometry.lie import se3_exp
    from islam_gtsam.testing.problems import SyntheticNoise, make_problem_from_groundtruth

    rs, det = detection
    truth = GroundTruth(rs.sequence.t_ns, rs.T_world_body, rs.v_world)
    noise = SyntheticNoise(vo_rot_rad=0.01, vo_trans_m=0.02, imu_rot_rad=0.01, imu_dp_m=0.02, imu_dv_m_s=0.05)
    problem, _ = make_problem_from_groundtruth(truth, noise=noise, seed=0)
    # A drifting VO: 1 deg of extra yaw per frame pair on top of the noise.
    bias = se3_exp(np.array([0.0, 0.0, np.radians(1.0), 0.0, 0.0, 0.0]))
    problem = dataclasses.replace(problem, T_vo=problem.T_vo @ bias)
    cfg = BackendConfig()
    without = solve(problem, cfg)
    with_loops = solve(dataclasses.replace(problem, loops=det.edges), cfg)
    assert without.converged and with_loops.converged
    ate_without = ate(rs.T_world_body, without.T_world_body)[0]["rmse"]
    ate_with = ate(rs.T_world_body, with_loops.T_world_body)[0]["rmse"]
    assert ate_without > 0.3  # the VO really drifts
    assert ate_with < 0.25 * ate_without, (ate_with, ate_without)


def test_odometry_and_pcm_keep_the_revisits_and_reject_texture_period_aliases(detection):
    """The demo render's wrong edges had the right rotation and a translation off by one period of
    a tiled texture (~2 m): the same pixels seen from another place. With an odometry (the truth
    with VO-like noise) the checks must reject such edges and keep the real ones."""
    from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp
    from islam_gtsam.loop.detector import LoopStats, check_candidates
    from islam_gtsam.loop.odometry import Odometry

    rs, det = detection
    rng = np.random.default_rng(0)
    T = rs.T_world_body
    motions = np.stack(
        [
            invert_se3(T[k]) @ T[k + 1] @ se3_exp(np.r_[rng.normal(0, 0.003, 3), rng.normal(0, 0.01, 3)])
            for k in range(len(T) - 1)
        ]
    )
    real = [dataclasses.replace(c, rejected_by="", reason="") for c in det.candidates if c.accepted]
    aliases = []
    for c in real[::3]:
        v = dataclasses.replace(c.verification, T_bm_bq=c.verification.T_bm_bq @ make_se3(np.eye(3), [2.0, 0.0, 0.5]))
        aliases.append(dataclasses.replace(c, query=c.query, verification=v))
    cands = real + aliases
    check_candidates(
        cands,
        np.arange(len(rs.sequence)),
        dataclasses.replace(CFG, edges_per_query=2),
        Odometry(motions, None, CFG),
        LoopStats(),
    )
    assert all(not c.accepted for c in aliases), [c.rejected_by for c in aliases]
    assert np.mean([c.accepted for c in real]) >= 0.9, [c.rejected_by for c in real]


def test_proposals_started_in_the_background_give_the_same_edges(detection):
    """start_proposals (features, vocabulary, verification and the forward/backward check of each
    query's best candidate, in a background thread, as beside the VO) then detect_loops(proposals=...)
    accepts exactly the edges of a plain detect_loops."""
    from islam_gtsam.loop.detector import start_proposals

    rs, det = detection
    future = start_proposals(rs.sequence, CFG)
    again = detect_loops(rs.sequence, CFG, proposals=future)
    assert again.stats.wait_s is not None and future.result().bidirectional
    assert [(e.i, e.j) for e in again.edges] == [(e.i, e.j) for e in det.edges]
    for a, b in zip(again.edges, det.edges):
        np.testing.assert_allclose(a.T_bi_bj, b.T_bi_bj, atol=1e-12)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-18)
    assert [c.rejected_by for c in again.candidates] == [c.rejected_by for c in det.candidates]
