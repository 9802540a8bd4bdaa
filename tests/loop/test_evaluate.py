"""Loop candidates against ground truth (loop/evaluate.py): errors, wrong edges, revisit recall."""

from __future__ import annotations

import numpy as np

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp, so3_exp
from islam_gtsam.loop.detector import Candidate
from islam_gtsam.loop.evaluate import (
    edge_error,
    evaluate_candidates,
    thresholds,
    true_revisits,
)
from islam_gtsam.loop.verify import Verification

T_BODY_CAM0 = np.eye(4)


def _circle(n=80, laps=2.0, radius=3.0):
    """Body on a circle looking along +x of its body (camera z = body z here: optical axis = heading)."""
    out = []
    for k in range(n):
        a = 2 * np.pi * laps * k / n
        heading = so3_exp(np.array([0.0, 0.0, a]))
        # camera z along the tangent: rotate body so that its z axis is the direction of travel
        R = heading @ so3_exp(np.array([0.0, np.pi / 2, 0.0]))
        out.append(make_se3(R, [radius * np.cos(a), radius * np.sin(a), 1.0]))
    return np.stack(out)


def test_true_revisits_match_a_brute_force_search():
    T = _circle()
    ids = np.arange(0, 80, 2)
    got = {tuple(p) for p in true_revisits(T, T_BODY_CAM0, ids, 20, 0.8, 30.0)}
    want = set()
    for a in ids:
        for b in ids:
            if b - a < 20:
                continue
            d = np.linalg.norm(T[a, :3, 3] - T[b, :3, 3])
            ang = np.degrees(np.arccos(np.clip(T[a, :3, 2] @ T[b, :3, 2], -1, 1)))
            if d < 0.8 and ang < 30.0:
                want.add((int(a), int(b)))
    assert got == want and len(want) > 10  # the second lap revisits the first


def _cand(T, m, q, error=(0.0,) * 6, accepted=True):
    Z = invert_se3(T[m]) @ T[q] @ se3_exp(np.asarray(error, dtype=float))
    v = Verification(m, q, True, "", 100, 80, 0.9, "", Z, np.eye(6) * 1e-4)
    c = Candidate(m, q, m, q, 0.4, v)
    if not accepted:
        c.reject("pcm", "test")
    return c


def test_errors_wrong_edges_precision_and_recall():
    T = _circle()
    cfg = LoopConfig(min_frame_gap=20, eval_revisit_radius_m=0.8)
    ids = np.arange(80)
    revisits = true_revisits(T, T_BODY_CAM0, ids, 20, 0.8, 30.0)
    queries = sorted({int(q) for q in revisits[:, 1]})
    pairs = [(int(m), int(q)) for m, q in revisits if q in queries[:6]][:6]
    good = [_cand(T, m, q, np.r_[0.001, 0, 0, 0.01, 0, 0]) for m, q in pairs[:4]]
    bad_rot = _cand(T, *pairs[4], np.r_[0, 0, np.radians(3.0), 0, 0, 0])
    bad_trans = _cand(T, *pairs[5], np.r_[0, 0, 0, 0.3, 0, 0])
    rejected_wrong = _cand(T, 0, 60, np.r_[0, 0, 0, 2.0, 0, 0], accepted=False)
    no_pose = Candidate(1, 61, 1, 61, 0.01, None, "bow_score", "low")
    cands = good + [bad_rot, bad_trans, rejected_wrong, no_pose]
    ev = evaluate_candidates(cands, T, T_BODY_CAM0, ids, cfg, baseline_m=0.11)
    assert ev["thresholds"]["max_trans_m"] == 0.2 and ev["thresholds"]["revisit_radius_m"] == 0.8
    assert ev["accepted"] == 6 and ev["wrong"] == 2 and ev["precision"] == 4 / 6
    assert ev["verified"] == 7 and ev["rejected_wrong"] == 1 and ev["proposed"] == 8
    found = {q for _, q in pairs[:4]}
    assert ev["recall"] == len(found) / len(queries)
    assert ev["errors"][-1] is None
    rot, trans = edge_error(T, *pairs[5], bad_trans.verification.T_bm_bq)
    assert abs(trans - 0.3) < 1e-9 and rot < 1e-9


def test_auto_thresholds_follow_the_baseline():
    assert thresholds(LoopConfig(), 0.54)["max_trans_m"] == 0.5
    assert abs(thresholds(LoopConfig(), 0.54)["revisit_radius_m"] - 5.4) < 1e-12
    assert thresholds(LoopConfig(), 0.11)["max_trans_m"] == 0.2
    assert thresholds(LoopConfig(eval_max_trans_m=0.1), 0.54)["max_trans_m"] == 0.1
