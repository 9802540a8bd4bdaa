"""`detect_loops(sequence, cfg, frame_ids=None) -> LoopDetection`: loop edges for the PVGO.

Three passes over the chosen frames (keyframes), each frame read once through the Sequence:
1. features: ORB on the left image and stereo 3-D points from the right (loop/features.py);
2. vocabulary: k-majority binary words trained on a sample of these frames' descriptors, and
   one L1-normalized tf-idf vector per frame (loop/vocabulary.py);
3. queries: for each frame q, the earlier frames m with q - m >= loop.min_frame_gap (in sequence
   frame indices) are scored against q, the top_k above min_score are verified geometrically
   (loop/verify.py), and up to edges_per_query verified candidates (most inliers) become
   LoopEdge(i=m, j=q, T_bi_bj=T_bm_bq, covariance).

Bad input never raises: a frame whose right image is missing or unreadable keeps its left
features (it can still be a query) and has no 3-D points; frames without features drop out;
each reason is logged and counted in LoopStats. Config values that cannot work are an IslamError.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.config import LoopConfig
from islam_gtsam.data.sequence import Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.loop.features import FrameFeatures, extract_frame, make_orb
from islam_gtsam.loop.verify import Verification, verify_pair
from islam_gtsam.loop.vocabulary import similarity, train_vocabulary

log = logging.getLogger(__name__)


@dataclass
class LoopStats:
    """How a detection went; times are wall milliseconds (noisy on a shared machine).

    frames: frames examined; queries: frames with at least one eligible earlier frame;
    candidates: pairs verified; accepted: loop edges; rejected: Verification.code -> count;
    frame_issues: reason -> count of frames without features or 3-D points;
    ms_features_per_frame, ms_vocabulary, ms_per_query (retrieval + verification of one query).
    """

    frames: int = 0
    queries: int = 0
    candidates: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    frame_issues: dict[str, int] = field(default_factory=dict)
    ms_features_per_frame: float = 0.0
    ms_vocabulary: float = 0.0
    ms_per_query: float = 0.0
    ms_retrieval_per_query: float = 0.0
    cpu_s: float = 0.0  # process CPU seconds of the whole detection (steadier than wall time under load)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class LoopDetection:
    """Loop edges (sequence frame indices, i < j), every verification tried, and stats."""

    edges: list[LoopEdge]
    verifications: list[Verification]
    stats: LoopStats


def check_loop_config(cfg: LoopConfig) -> None:
    """IslamError for loop settings that cannot work (names the key and what to do)."""
    checks = [
        (cfg.min_frame_gap >= 1, "loop.min_frame_gap must be >= 1"),
        (cfg.keyframe_stride >= 1, "loop.keyframe_stride must be >= 1"),
        (cfg.min_inliers >= 6, "loop.min_inliers must be >= 6 (a PnP pose needs at least 6 points)"),
        (cfg.orb_features >= 10, "loop.orb_features must be >= 10"),
        (cfg.top_k >= 1 and cfg.edges_per_query >= 1, "loop.top_k and loop.edges_per_query must be >= 1"),
        (0.0 < cfg.ratio_test <= 1.0, "loop.ratio_test must be in (0, 1]"),
        (0 < cfg.max_hamming <= 256, "loop.max_hamming must be in 1..256"),
        (cfg.pnp_threshold_px > 0 and cfg.max_rms_px > 0, "loop.pnp_threshold_px and loop.max_rms_px must be > 0"),
        (cfg.pnp_iterations >= 1, "loop.pnp_iterations must be >= 1"),
        (0.0 <= cfg.min_inlier_ratio <= 1.0, "loop.min_inlier_ratio must be in [0, 1]"),
        (cfg.covariance_scale > 0 and cfg.pixel_sigma_px > 0 and cfg.disparity_sigma_px >= 0,
         "loop.covariance_scale and loop.pixel_sigma_px must be > 0, loop.disparity_sigma_px >= 0"),
        (cfg.vocabulary_samples >= cfg.vocabulary_words, "loop.vocabulary_samples must be >= loop.vocabulary_words"),
        (cfg.stereo_max_row_px >= 0 and cfg.stereo_min_disparity_px > 0,
         "loop.stereo_max_row_px must be >= 0 and loop.stereo_min_disparity_px > 0"),
    ]
    for ok, message in checks:
        if not ok:
            raise IslamError(message)


def _read_frame(sequence: Sequence, k: int) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """(left, right, issue) of frame k; a missing right image leaves the left one (issue says why)."""
    try:
        left, right = sequence.stereo(k)
        return left, right, ""
    except (IslamError, OSError, ValueError) as exc:
        issue = f"stereo pair unreadable ({exc})"
    try:
        return sequence.left(k), None, issue
    except (IslamError, OSError, ValueError) as exc:
        return None, None, f"left image unreadable ({exc})"


def extract_features(sequence: Sequence, frame_ids: np.ndarray, cfg: LoopConfig,
                     stats: LoopStats) -> list[FrameFeatures]:
    """ORB features with stereo points of each frame in frame_ids, read one pair at a time."""
    orb = make_orb(cfg)
    out = []
    t0 = time.perf_counter()
    for k in frame_ids:
        left, right, issue = _read_frame(sequence, int(k))
        if left is None:
            feats = FrameFeatures.empty(issue)
        else:
            feats = extract_frame(orb, left, right, sequence.camera, sequence.baseline_m, cfg)
            if issue:
                feats = FrameFeatures(feats.keypoints_px, feats.octaves, feats.descriptors, feats.points_cam0,
                                      issue)
        if feats.reason:
            key = feats.reason.split(" (")[0]
            stats.frame_issues[key] = stats.frame_issues.get(key, 0) + 1
            log.debug("loop: frame %d: %s", int(k), feats.reason)
        out.append(feats)
    stats.ms_features_per_frame = 1e3 * (time.perf_counter() - t0) / max(1, len(frame_ids))
    for reason, count in stats.frame_issues.items():
        log.warning("loop: %d of %d frames: %s", count, len(frame_ids), reason)
    return out


def _resolve_frame_ids(sequence: Sequence, frame_ids, stride: int) -> np.ndarray:
    if frame_ids is None:
        return np.arange(0, len(sequence), stride, dtype=np.int64)
    ids = np.asarray(frame_ids, dtype=np.int64).ravel()
    if ids.size and (ids.min() < 0 or ids.max() >= len(sequence)):
        raise IslamError(f"frame_ids must lie in 0..{len(sequence) - 1}; got {ids.min()}..{ids.max()}")
    if ids.size > 1 and np.any(np.diff(ids) <= 0):
        raise IslamError("frame_ids must be strictly increasing sequence frame indices")
    return ids


def detect_loops(sequence: Sequence, cfg: LoopConfig, frame_ids=None, seed: int = 0) -> LoopDetection:
    """Detect and verify loop closures among the frames of `sequence`.

    Args:
        sequence: rectified stereo sequence (frames read lazily, each once).
        cfg: the loop section of the config (min_frame_gap and min_inliers among others).
        frame_ids: increasing sequence frame indices to use (keyframes), None = every
            loop.keyframe_stride-th frame.
            min_frame_gap counts sequence frames, not positions in frame_ids.
        seed: seed of the vocabulary's sampling and seeding (results are deterministic).

    Returns:
        LoopDetection: edges (LoopEdge(i, j, T_bi_bj [4, 4] body frame, covariance [6, 6] gtsam
        order [omega, v]), i < j sequence frame indices), every verification, and LoopStats.
    """
    check_loop_config(cfg)
    ids = _resolve_frame_ids(sequence, frame_ids, cfg.keyframe_stride)
    stats = LoopStats(frames=int(ids.size))
    cpu0 = time.process_time()
    if ids.size < 2 or ids[-1] - ids[0] < cfg.min_frame_gap:
        log.info("loop: %d frames spanning fewer than min_frame_gap=%d frames: no loop candidates",
                 ids.size, cfg.min_frame_gap)
        return LoopDetection([], [], stats)
    feats = extract_features(sequence, ids, cfg, stats)
    usable = [f.descriptors for f in feats if len(f) > 0]
    if len(usable) < 2:
        log.warning("loop: only %d frames have ORB features: no loop edges", len(usable))
        return LoopDetection([], [], stats)
    t0 = time.perf_counter()
    vocab = train_vocabulary([f.descriptors for f in feats], cfg.vocabulary_words, cfg.vocabulary_iterations,
                             cfg.vocabulary_samples, np.random.default_rng(seed))
    bows = np.stack([vocab.transform(f.descriptors) for f in feats])  # [F, K]
    stats.ms_vocabulary = 1e3 * (time.perf_counter() - t0)
    edges, verifications = _query_all(sequence, ids, feats, bows, cfg, stats)
    stats.cpu_s = time.process_time() - cpu0
    log.info("loop: %d edges from %d queries (%d candidates verified; rejected: %s)", len(edges), stats.queries,
             stats.candidates, stats.rejected or "none")
    return LoopDetection(edges, verifications, stats)


def retrieve(q: int, ids: np.ndarray, bows: np.ndarray, cfg: LoopConfig) -> list[tuple[int, float]]:
    """Top-k earlier positions m (ids[q] - ids[m] >= min_frame_gap) by similarity > min_score: [(m, score)]."""
    last = int(np.searchsorted(ids, ids[q] - cfg.min_frame_gap, side="right"))
    if last == 0 or not bows[q].any():
        return []
    scores = similarity(bows[q], bows[:last])
    order = np.argsort(-scores, kind="stable")[:cfg.top_k]
    return [(int(m), float(scores[m])) for m in order if scores[m] > cfg.min_score]


def _query_all(sequence: Sequence, ids: np.ndarray, feats: list[FrameFeatures], bows: np.ndarray,
               cfg: LoopConfig, stats: LoopStats) -> tuple[list[LoopEdge], list[Verification]]:
    K = sequence.camera.K
    edges: list[LoopEdge] = []
    verifications: list[Verification] = []
    rejected: Counter = Counter()
    t_query = t_retrieval = 0.0
    for q in range(ids.size):
        if ids[q] - ids[0] < cfg.min_frame_gap:
            continue
        stats.queries += 1
        t0 = time.perf_counter()
        candidates = retrieve(q, ids, bows, cfg)
        t_retrieval += time.perf_counter() - t0
        accepted = []
        for m, _score in candidates:
            v = verify_pair(int(ids[m]), int(ids[q]), feats[m], feats[q], K, sequence.T_body_cam0, cfg,
                            sequence.baseline_m)
            verifications.append(v)
            stats.candidates += 1
            if v.accepted:
                accepted.append(v)
            else:
                rejected[v.code] += 1
        for v in sorted(accepted, key=lambda v: -v.inliers)[:cfg.edges_per_query]:
            edges.append(LoopEdge(v.match, v.query, v.T_bm_bq, v.covariance))
        t_query += time.perf_counter() - t0
    stats.accepted = len(edges)
    stats.rejected = dict(rejected)
    stats.ms_per_query = 1e3 * t_query / max(1, stats.queries)
    stats.ms_retrieval_per_query = 1e3 * t_retrieval / max(1, stats.queries)
    return edges, verifications


def detection_to_dict(detection: LoopDetection) -> dict:
    """A JSON-ready record: edges (i, j, T_bi_bj row-major, covariance in gtsam order), rejections, stats."""
    return {
        "convention": "T_bi_bj maps points of body frame j into body frame i (i < j, sequence frame indices); "
                      "covariance [6, 6] in gtsam Pose3 tangent order [omega, v], right perturbation",
        "edges": [{"i": e.i, "j": e.j, "T_bi_bj": np.asarray(e.T_bi_bj).tolist(),
                   "covariance": None if e.covariance is None else np.asarray(e.covariance).tolist()}
                  for e in detection.edges],
        "verifications": [{"match": v.match, "query": v.query, "accepted": v.accepted, "code": v.code,
                           "reason": v.reason, "matches": v.matches, "inliers": v.inliers,
                           "rms_px": None if not np.isfinite(v.rms_px) else v.rms_px}
                          for v in detection.verifications],
        "stats": detection.stats.as_dict(),
    }


__all__ = ["detection_to_dict", "detect_loops", "LoopDetection", "LoopStats", "check_loop_config",
           "extract_features", "retrieve"]
