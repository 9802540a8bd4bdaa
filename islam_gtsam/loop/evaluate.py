"""Loop candidates against ground truth: each edge's pose error, wrong edges, revisit precision / recall.

Definitions (docs/loop.md):
- an edge's error: rotation angle and translation norm of T_true^-1 T_edge, with T_true = the ground
  truth's T_bi_bj;
- a wrong edge: an accepted edge whose error exceeds loop.eval_max_rot_deg or loop.eval_max_trans_m
  (auto: 0.5 m for a stereo baseline over 0.3 m, KITTI-like; else 0.2 m, EuRoC-like);
- a true revisit: a keyframe pair (m, q), q - m >= loop.min_frame_gap, whose left cameras are within
  loop.eval_revisit_radius_m (auto: 10 stereo baselines, 1.1 m EuRoC, 5.4 m KITTI) and whose optical
  axes are within loop.eval_revisit_angle_deg; a revisit query is a keyframe q with a true revisit;
- recall: the share of revisit queries that have an accepted edge that is not wrong;
- precision: the share of accepted edges that are not wrong.
"""

from __future__ import annotations

import numpy as np

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, so3_log


def thresholds(cfg: LoopConfig, baseline_m: float) -> dict[str, float]:
    """The evaluation thresholds with the 'auto' values resolved for this stereo baseline."""
    return {
        "max_rot_deg": cfg.eval_max_rot_deg,
        "max_trans_m": cfg.eval_max_trans_m or (0.5 if baseline_m > 0.3 else 0.2),
        "revisit_radius_m": cfg.eval_revisit_radius_m or 10.0 * baseline_m,
        "revisit_angle_deg": cfg.eval_revisit_angle_deg,
    }


def edge_error(T_world_body: np.ndarray, i: int, j: int, T_bi_bj: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error m) of an edge T_bi_bj against the truth T_world_body [N, 4, 4]."""
    E = invert_se3(invert_se3(T_world_body[i]) @ T_world_body[j]) @ np.asarray(T_bi_bj)
    return float(np.degrees(np.linalg.norm(so3_log(E[:3, :3])))), float(np.linalg.norm(E[:3, 3]))


def true_revisits(
    T_world_body: np.ndarray,
    T_body_cam0: np.ndarray,
    frame_ids: np.ndarray,
    min_frame_gap: int,
    radius_m: float,
    angle_deg: float,
) -> np.ndarray:
    """[P, 2] keyframe pairs (m, q) (sequence frame indices) that are true revisits (module docstring)."""
    ids = np.asarray(frame_ids, np.int64)
    T_wc = T_world_body[ids] @ T_body_cam0
    p, z = T_wc[:, :3, 3], T_wc[:, :3, 2]
    out = []
    cos_min = np.cos(np.radians(angle_deg))
    for b in range(ids.size):
        last = int(np.searchsorted(ids, ids[b] - min_frame_gap, side="right"))
        if last == 0:
            continue
        near = (np.linalg.norm(p[:last] - p[b], axis=1) < radius_m) & (z[:last] @ z[b] > cos_min)
        out.extend((int(ids[a]), int(ids[b])) for a in np.flatnonzero(near))
    return np.array(out, np.int64).reshape(-1, 2)


def evaluate_candidates(
    candidates,
    T_world_body: np.ndarray,
    T_body_cam0: np.ndarray,
    frame_ids: np.ndarray,
    cfg: LoopConfig,
    baseline_m: float,
) -> dict:
    """Errors of every candidate with a pose (written into each candidate's record as rot_err_deg /
    trans_err_m / wrong), counts per stage, and revisit precision / recall.

    candidates: loop.detector.Candidate list (accepted = what the back-end got, minus what it
    switched off when the caller marked that); T_world_body: [N, 4, 4] truth at every sequence frame.
    Returns a JSON-ready dict (the records are returned under 'errors', aligned with candidates).
    """
    th = thresholds(cfg, baseline_m)
    errors = []
    for c in candidates:
        v = c.verification
        if v is None or v.T_bm_bq is None:
            errors.append(None)
            continue
        rot, trans = edge_error(T_world_body, c.match, c.query, v.T_bm_bq)
        errors.append(
            {
                "rot_err_deg": rot,
                "trans_err_m": trans,
                "wrong": bool(rot > th["max_rot_deg"] or trans > th["max_trans_m"]),
            }
        )
    accepted = [n for n, c in enumerate(candidates) if c.accepted]
    wrong = [n for n in accepted if errors[n] is not None and errors[n]["wrong"]]
    revisits = true_revisits(
        T_world_body, T_body_cam0, frame_ids, cfg.min_frame_gap, th["revisit_radius_m"], th["revisit_angle_deg"]
    )
    revisit_queries = {int(q) for q in revisits[:, 1]}
    found = {candidates[n].query for n in accepted if not errors[n]["wrong"]} & revisit_queries
    verified = [n for n, e in enumerate(errors) if e is not None]
    accurate_verified = [n for n in verified if not errors[n]["wrong"]]
    rej_wrong = [n for n in verified if not candidates[n].accepted and errors[n]["wrong"]]
    rej_right = [n for n in verified if not candidates[n].accepted and not errors[n]["wrong"]]
    a_err = [errors[n] for n in accepted]
    return {
        "thresholds": th,
        "proposed": len(candidates),
        "verified": len(verified),
        "verified_wrong": len(verified) - len(accurate_verified),
        "accepted": len(accepted),
        "wrong": len(wrong),
        "wrong_edges": [[candidates[n].match, candidates[n].query] for n in wrong],
        "rejected_wrong": len(rej_wrong),
        "rejected_correct": len(rej_right),
        "max_rot_err_deg": max((e["rot_err_deg"] for e in a_err), default=None),
        "max_trans_err_m": max((e["trans_err_m"] for e in a_err), default=None),
        "median_trans_err_m": float(np.median([e["trans_err_m"] for e in a_err])) if a_err else None,
        "precision": (len(accepted) - len(wrong)) / len(accepted) if accepted else None,
        "revisit_pairs": int(revisits.shape[0]),
        "revisit_queries": len(revisit_queries),
        "revisit_queries_found": len(found),
        "recall": len(found) / len(revisit_queries) if revisit_queries else None,
        "errors": errors,
    }


__all__ = ["edge_error", "evaluate_candidates", "thresholds", "true_revisits"]
