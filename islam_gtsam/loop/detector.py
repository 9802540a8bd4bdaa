"""`detect_loops(sequence, cfg, frame_ids=None) -> LoopDetection`: loop edges for the PVGO.

Three passes over the chosen frames (keyframes), each frame read once through the Sequence:
1. features: ORB on the left image and stereo 3-D points from the right (loop/features.py);
2. vocabulary: k-majority binary words trained on a sample of these frames' descriptors, and
   one L1-normalized tf-idf vector per frame (loop/vocabulary.py);
3. queries: for each frame q, the earlier frames m with q - m >= loop.min_frame_gap (in sequence
   frame indices) are scored against q, the top_k above min_score are verified geometrically
   (loop/verify.py).
Then the verified candidates are checked (`check_candidates`, loop/consistency.py), cheapest first:
each must agree with the chained odometry between its frames and have temporal support by
neighbouring candidates; per query, in order of inliers until one passes, the forward/backward check
and the accuracy check (its covariance bounds its error) decide the one edge; then pairwise
consistency maximization (PCM). Retrieved candidates that could never pass the temporal check are
not verified at all. What survives becomes
LoopEdge(i=m, j=q, T_bi_bj=T_bm_bq, covariance); every candidate records the check that decided it.

Bad input never raises: a frame whose right image is missing or unreadable keeps its left
features (it can still be a query) and has no 3-D points; frames without features drop out;
each reason is logged and counted in LoopStats. Config values that cannot work are an IslamError.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
import threading
import time
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.config import LoopConfig
from islam_gtsam.data.sequence import Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.loop.consistency import (
    chi2_quantile,
    evidence_counts,
    max_clique,
    odometry_distances,
    pairwise_distances,
    temporal_support,
)
from islam_gtsam.loop.features import FrameFeatures, extract_frame, make_orb
from islam_gtsam.loop.odometry import Odometry
from islam_gtsam.loop.verify import (
    Bidirectional,
    Verification,
    check_bidirectional,
    verify_pair,
)
from islam_gtsam.loop.vocabulary import frame_vectors, similarity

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
    ms_checks: float = 0.0  # odometry, temporal and PCM checks together
    verified: int = 0  # candidates that passed geometric verification
    rejected_by: dict[str, int] = field(default_factory=dict)  # first failed check -> count (all candidates)
    pcm_exact: bool = True  # the PCM clique search finished (else: best clique after its node budget)
    cpu_s: float = 0.0  # process CPU seconds of the whole detection (steadier than wall time under load)
    wall_s: float = 0.0  # wall seconds of the whole detection
    ms_verify_per_candidate: float = 0.0  # forward geometric verification of one candidate
    bidirectional_checked: int = 0  # verified candidates that went through the backward PnP
    bidirectional_skipped: int = 0  # ... of which the query had too few 3-D points (edge kept unchecked)
    ms_bidirectional_per_check: float = 0.0  # the backward PnP, the test and the joint refinement of one
    skipped_temporal: int = 0  # retrieved candidates not verified: they could not pass the temporal check
    rescued: int = 0  # candidates the VO odometry check rejected that the image-evidence check kept
    wait_s: float | None = None  # detect_loops' wait for proposals started beside the VO (start_proposals)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Candidate:
    """One retrieved pair (match m < query q, sequence frame indices) and what became of it.

    pos_m / pos_q: positions in the keyframe list; score: bag-of-words similarity; verification:
    the geometric verification (None when the score was too low); rejected_by: the first check it
    failed ('' = accepted): bow_score, verification:<code>, odometry, temporal, bidirectional, accuracy, per_query, pcm, and
    after the solve gnc / dcs; reason: why; odometry_d2: squared Mahalanobis distance from the
    odometry; bidirectional: the forward/backward check (None when not run);
    temporal_support: supporting candidates; pcm_consistent: edges it is consistent with;
    weight: the back-end's final weight of the edge (gnc / dcs), None before the solve.
    """

    match: int
    query: int
    pos_m: int
    pos_q: int
    score: float
    verification: Verification | None
    rejected_by: str = ""
    reason: str = ""
    odometry_d2: float | None = None
    temporal_support: int | None = None
    pcm_consistent: int | None = None
    weight: float | None = None
    bidirectional: Bidirectional | None = None
    loose_d2: float | None = None  # odometry Mahalanobis^2 with the gyro's rotation (image-evidence check)
    evidence: tuple[int, int] | None = None  # (supporting, conflicting) queries of the image-evidence check
    rescued: bool = False  # failed the VO odometry check, kept on image evidence

    @property
    def accepted(self) -> bool:
        return self.rejected_by == ""

    def reject(self, check: str, reason: str) -> None:
        self.rejected_by, self.reason = check, reason

    def as_dict(self) -> dict:
        v = self.verification
        return {
            "i": self.match,
            "j": self.query,
            "accepted": self.accepted,
            "rejected_by": self.rejected_by,
            "reason": self.reason,
            "bow_score": self.score,
            "matches": None if v is None else v.matches,
            "inliers": None if v is None else v.inliers,
            "rms_px": None if v is None or not np.isfinite(v.rms_px) else v.rms_px,
            "odometry_d2": self.odometry_d2,
            "temporal_support": self.temporal_support,
            "pcm_consistent": self.pcm_consistent,
            "weight": self.weight,
            "odometry_d2_gyro": self.loose_d2,
            "evidence_support": None if self.evidence is None else self.evidence[0],
            "evidence_conflicts": None if self.evidence is None else self.evidence[1],
            "rescued": self.rescued,
            **_bidirectional_dict(self.bidirectional),
            "T_bi_bj": None if v is None or v.T_bm_bq is None else np.asarray(v.T_bm_bq).tolist(),
        }


@dataclass
class LoopDetection:
    """Loop edges (sequence frame indices, i < j), every candidate with its fate, every verification
    tried, and stats."""

    edges: list[LoopEdge]
    verifications: list[Verification]
    stats: LoopStats
    candidates: list[Candidate] = field(default_factory=list)
    keyframes: np.ndarray | None = None  # the sequence frame indices used (keyframes)


def check_loop_config(cfg: LoopConfig) -> None:
    """IslamError for loop settings that cannot work (names the key and what to do)."""
    checks = [
        (cfg.min_frame_gap >= 1, "loop.min_frame_gap must be >= 1"),
        (
            cfg.keyframe_stride >= 0 and cfg.keyframe_rate_hz > 0,
            "loop.keyframe_stride must be >= 0 (0 = auto) and loop.keyframe_rate_hz > 0",
        ),
        (cfg.threads >= 1, "loop.threads must be >= 1"),
        (cfg.min_inliers >= 6, "loop.min_inliers must be >= 6 (a PnP pose needs at least 6 points)"),
        (cfg.orb_features >= 10, "loop.orb_features must be >= 10"),
        (cfg.top_k >= 1 and cfg.edges_per_query >= 1, "loop.top_k and loop.edges_per_query must be >= 1"),
        (0.0 < cfg.ratio_test <= 1.0, "loop.ratio_test must be in (0, 1]"),
        (0 < cfg.max_hamming <= 256, "loop.max_hamming must be in 1..256"),
        (cfg.pnp_threshold_px > 0 and cfg.max_rms_px > 0, "loop.pnp_threshold_px and loop.max_rms_px must be > 0"),
        (cfg.pnp_iterations >= 1, "loop.pnp_iterations must be >= 1"),
        (0.0 <= cfg.min_inlier_ratio <= 1.0, "loop.min_inlier_ratio must be in [0, 1]"),
        (
            cfg.covariance_scale > 0 and cfg.pixel_sigma_px > 0 and cfg.disparity_sigma_px >= 0,
            "loop.covariance_scale and loop.pixel_sigma_px must be > 0, loop.disparity_sigma_px >= 0",
        ),
        (cfg.vocabulary_samples >= cfg.vocabulary_words, "loop.vocabulary_samples must be >= loop.vocabulary_words"),
        (
            cfg.stereo_max_row_px >= 0 and cfg.stereo_min_disparity_px > 0,
            "loop.stereo_max_row_px must be >= 0 and loop.stereo_min_disparity_px > 0",
        ),
        (
            cfg.temporal_window >= 0 and cfg.temporal_min_support >= 0,
            "loop.temporal_window and loop.temporal_min_support must be >= 0",
        ),
        (
            0.0 < cfg.consistency_probability < 1.0 and 0.0 < cfg.robust_probability < 1.0,
            "loop.consistency_probability and loop.robust_probability must be in (0, 1)",
        ),
        (cfg.pcm_max_candidates >= 2, "loop.pcm_max_candidates must be >= 2"),
        (
            0.0 <= cfg.max_error_probability < 1.0 and cfg.max_error_rot_deg > 0 and cfg.max_error_trans_m >= 0,
            "loop.max_error_probability must be in [0, 1) (0 = check off), loop.max_error_rot_deg > 0, "
            "loop.max_error_trans_m >= 0 (0 = auto)",
        ),
        (
            0.0 < cfg.bidirectional_probability < 1.0
            and cfg.bidirectional_min_rot_deg >= 0
            and cfg.bidirectional_min_trans_m >= 0,
            "loop.bidirectional_probability must be in (0, 1), loop.bidirectional_min_* >= 0",
        ),
        (
            min(
                cfg.odometry_trans_drift,
                cfg.odometry_rot_drift_deg_per_m,
                cfg.odometry_rot_drift_frac,
                cfg.odometry_trans_bias_per_m,
            )
            >= 0
            and cfg.odometry_sigma_rot_deg > 0
            and cfg.odometry_sigma_trans_m > 0,
            "loop.odometry_* drifts must be >= 0 and loop.odometry_sigma_* > 0",
        ),
        (
            cfg.gnc_max_iterations >= 1 and cfg.gnc_mu_step > 1.0,
            "loop.gnc_max_iterations must be >= 1 and loop.gnc_mu_step > 1",
        ),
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


def extract_features(
    sequence: Sequence, frame_ids: np.ndarray, cfg: LoopConfig, stats: LoopStats
) -> list[FrameFeatures]:
    """ORB features with stereo points of each frame in frame_ids, read one pair at a time by each of
    loop.threads worker threads (OpenCV's reading, ORB and most of numpy release the GIL; the result
    does not depend on the number of threads)."""
    local = threading.local()

    def one(k: int) -> FrameFeatures:
        if not hasattr(local, "orb"):
            local.orb = make_orb(cfg)  # one detector per thread
        left, right, issue = _read_frame(sequence, k)
        if left is None:
            return FrameFeatures.empty(issue)
        feats = extract_frame(local.orb, left, right, sequence.camera, sequence.baseline_m, cfg)
        if issue:
            feats = FrameFeatures(feats.keypoints_px, feats.octaves, feats.descriptors, feats.points_cam0, issue)
        return feats

    t0 = time.perf_counter()
    out = _map(one, [int(k) for k in frame_ids], cfg.threads)
    for k, feats in zip(frame_ids, out):
        if feats.reason:
            key = feats.reason.split(" (")[0]
            stats.frame_issues[key] = stats.frame_issues.get(key, 0) + 1
            log.debug("loop: frame %d: %s", int(k), feats.reason)
    stats.ms_features_per_frame = 1e3 * (time.perf_counter() - t0) / max(1, len(frame_ids))
    for reason, count in stats.frame_issues.items():
        log.warning("loop: %d of %d frames: %s", count, len(frame_ids), reason)
    return out


def _map(fn, items: list, threads: int) -> list:
    """[fn(x) for x in items], by `threads` worker threads when more than 1 (same order, same results)."""
    if threads <= 1 or len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="loop") as pool:
        return list(pool.map(fn, items))


def keyframe_stride(sequence: Sequence, cfg: LoopConfig) -> int:
    """loop.keyframe_stride, or for 0 the stride giving about loop.keyframe_rate_hz keyframes per second
    (1 for sequences at or below that rate or without usable timestamps)."""
    if cfg.keyframe_stride > 0:
        return int(cfg.keyframe_stride)
    t = np.asarray(sequence.t_ns, dtype=np.int64)
    if t.size < 2:
        return 1
    rate_hz = 1e9 / float(np.median(np.diff(t)))
    return max(1, int(round(rate_hz / cfg.keyframe_rate_hz))) if np.isfinite(rate_hz) and rate_hz > 0 else 1


def _resolve_frame_ids(sequence: Sequence, frame_ids, stride: int) -> np.ndarray:
    if frame_ids is None:
        return np.arange(0, len(sequence), stride, dtype=np.int64)
    ids = np.asarray(frame_ids, dtype=np.int64).ravel()
    if ids.size and (ids.min() < 0 or ids.max() >= len(sequence)):
        raise IslamError(f"frame_ids must lie in 0..{len(sequence) - 1}; got {ids.min()}..{ids.max()}")
    if ids.size > 1 and np.any(np.diff(ids) <= 0):
        raise IslamError("frame_ids must be strictly increasing sequence frame indices")
    return ids


def detect_loops(
    sequence: Sequence,
    cfg: LoopConfig,
    frame_ids=None,
    seed: int = 0,
    odometry: Odometry | None = None,
    proposals: "LoopProposals | Future | None" = None,
) -> LoopDetection:
    """Detect, verify and check loop closures among the frames of `sequence`.

    Args:
        sequence: rectified stereo sequence (frames read lazily, each once).
        cfg: the loop section of the config (min_frame_gap and min_inliers among others).
        frame_ids: increasing sequence frame indices to use (keyframes), None = every
            keyframe_stride(sequence, cfg)-th frame.
            min_frame_gap counts sequence frames, not positions in frame_ids.
        seed: seed of the vocabulary's sampling and seeding (results are deterministic).
        odometry: the chained odometry of the sequence's frames (loop/odometry.py), e.g. the run's
            VO; None skips the odometry and PCM checks (logged).
        proposals: propose_loops' result, or the Future of start_proposals (waited for here), made
            with the same sequence, cfg and seed; None = computed now (frame_ids is then used).

    Returns:
        LoopDetection: edges (LoopEdge(i, j, T_bi_bj [4, 4] body frame, covariance [6, 6] gtsam
        order [omega, v]), i < j sequence frame indices), every candidate with the check that
        decided it, every verification, and LoopStats.
    """
    check_loop_config(cfg)
    if odometry is not None and len(odometry) != len(sequence):
        raise IslamError(f"the odometry has {len(odometry)} frames, the sequence {len(sequence)}")
    if proposals is None:
        proposals = propose_loops(sequence, cfg, frame_ids, seed)
    elif isinstance(proposals, Future):
        t_wait = time.perf_counter()
        proposals = proposals.result()
        proposals.stats.wait_s = time.perf_counter() - t_wait
    ids, feats, candidates, stats = proposals.keyframes, proposals.features, proposals.candidates, proposals.stats
    cpu0 = time.process_time()
    t0 = time.perf_counter()

    def bidirectional(c: Candidate) -> Bidirectional:
        done = proposals.bidirectional.get((c.match, c.query))  # computed ahead (beside the VO)
        if done is not None:
            return done
        return _bidirectional(c, feats, sequence, cfg)

    if candidates:
        check_candidates(
            candidates,
            ids,
            cfg,
            odometry,
            stats,
            bidirectional=bidirectional if cfg.bidirectional_check else None,
            baseline_m=float(sequence.baseline_m),
        )
    stats.ms_checks = 1e3 * (time.perf_counter() - t0)
    edges = [
        LoopEdge(c.match, c.query, c.verification.T_bm_bq, c.verification.covariance) for c in candidates if c.accepted
    ]
    stats.accepted = len(edges)
    stats.cpu_s += time.process_time() - cpu0
    stats.wall_s += time.perf_counter() - t0
    log.info(
        "loop: %d edges from %d queries (%d candidates verified; rejected by check: %s)",
        len(edges),
        stats.queries,
        stats.candidates,
        stats.rejected_by or "none",
    )
    return LoopDetection(edges, proposals.verifications, stats, candidates, keyframes=ids)


@dataclass
class LoopProposals:
    """What place recognition and the forward verification give before any check that needs the
    odometry: the keyframes (sequence frame indices), their features, every candidate (verified or
    rejected by bow_score / verification / the temporal pre-check) and every verification."""

    keyframes: np.ndarray
    features: list[FrameFeatures]
    candidates: list[Candidate]
    verifications: list[Verification]
    stats: LoopStats
    bidirectional: dict = field(default_factory=dict)  # (i, j) -> Bidirectional computed ahead


def _bidirectional(c: Candidate, feats: list[FrameFeatures], sequence: Sequence, cfg: LoopConfig) -> Bidirectional:
    return check_bidirectional(
        c.verification,
        feats[c.pos_m],
        feats[c.pos_q],
        sequence.camera.K,
        sequence.T_body_cam0,
        cfg,
        sequence.baseline_m,
    )


def propose_loops(
    sequence: Sequence, cfg: LoopConfig, frame_ids=None, seed: int = 0, bidirectional_ahead: bool = False
) -> LoopProposals:
    """Features, vocabulary, retrieval and forward verification of detect_loops (the part that needs
    no odometry, so it can run beside the VO: start_proposals).

    bidirectional_ahead: also run the forward/backward check on each query's verified candidate with
    most inliers, the one check_candidates tries first unless the odometry or temporal check removed
    it (the result is the same whenever it is computed; detect_loops reuses it)."""
    check_loop_config(cfg)
    ids = _resolve_frame_ids(sequence, frame_ids, keyframe_stride(sequence, cfg))
    stats = LoopStats(frames=int(ids.size))
    cpu0, t_start = time.process_time(), time.perf_counter()

    def done(feats, candidates, verifications) -> LoopProposals:
        stats.cpu_s = time.process_time() - cpu0
        stats.wall_s = time.perf_counter() - t_start
        return LoopProposals(ids, feats, candidates, verifications, stats)

    if ids.size < 2 or ids[-1] - ids[0] < cfg.min_frame_gap:
        log.info(
            "loop: %d frames spanning fewer than min_frame_gap=%d frames: no loop candidates",
            ids.size,
            cfg.min_frame_gap,
        )
        return done([], [], [])
    feats = extract_features(sequence, ids, cfg, stats)
    usable = [f.descriptors for f in feats if len(f) > 0]
    if len(usable) < 2:
        log.warning("loop: only %d frames have ORB features: no loop edges", len(usable))
        return done(feats, [], [])
    t0 = time.perf_counter()
    _, bows = frame_vectors(
        [f.descriptors for f in feats],
        cfg.vocabulary_words,
        cfg.vocabulary_iterations,
        cfg.vocabulary_samples,
        np.random.default_rng(seed),
    )  # [F, K]
    stats.ms_vocabulary = 1e3 * (time.perf_counter() - t0)
    candidates, verifications = _query_all(sequence, ids, feats, bows, cfg, stats)
    out = done(feats, candidates, verifications)
    if bidirectional_ahead and cfg.bidirectional_check:
        best: dict[int, Candidate] = {}
        for c in candidates:
            if c.rejected_by == "" and (
                c.query not in best or c.verification.inliers > best[c.query].verification.inliers
            ):
                best[c.query] = c
        ahead = list(best.values())
        t0 = time.perf_counter()
        results = _map(lambda c: _bidirectional(c, feats, sequence, cfg), ahead, cfg.threads)
        out.bidirectional = {(c.match, c.query): b for c, b in zip(ahead, results)}
        log.debug("loop: %d forward/backward checks ahead in %.1f s", len(ahead), time.perf_counter() - t0)
        stats.cpu_s = time.process_time() - cpu0
        stats.wall_s = time.perf_counter() - t_start
    return out


def _lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's nice value by `increment` (Linux: a thread's own; the threads it starts
    inherit it), so that beside the VO the loop stage takes the cores the VO leaves idle instead of
    slowing it; elsewhere, or when not permitted, nothing happens (logged)."""
    if increment <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(increment)))
    except OSError as exc:
        log.debug("loop: could not lower the loop thread's priority (%s)", exc)


def start_proposals(sequence: Sequence, cfg: LoopConfig, seed: int = 0) -> Future:
    """propose_loops in a background thread (a Future of LoopProposals for detect_loops(proposals=...)):
    the loop stage's features, vocabulary and verification then run while the VO does (OpenCV and
    most numpy work release the GIL), and only the odometry checks wait for the VO. CPU seconds in
    its stats are then the process's, VO included; wall_s is its own. The forward/backward check of
    each query's best candidate runs there too (propose_loops' bidirectional_ahead). The thread runs at
    loop.beside_vo_nice lower priority (Linux; 0, the default, = the VO's)."""

    def run() -> LoopProposals:
        _lower_thread_priority(cfg.beside_vo_nice)
        return propose_loops(sequence, cfg, None, seed, True)

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="loop-proposals")
    future = pool.submit(run)
    pool.shutdown(wait=False)
    return future


def retrieve(
    q: int, ids: np.ndarray, bows: np.ndarray, cfg: LoopConfig, with_low: bool = False
) -> list[tuple[int, float]]:
    """Top-k earlier positions m (ids[q] - ids[m] >= min_frame_gap) by similarity > min_score: [(m, score)].

    with_low: also return the top-k that score at most min_score (the caller records them as
    rejected by the bag-of-words score)."""
    last = int(np.searchsorted(ids, ids[q] - cfg.min_frame_gap, side="right"))
    if last == 0 or not bows[q].any():
        return []
    scores = similarity(bows[q], bows[:last])
    order = np.argsort(-scores, kind="stable")[: cfg.top_k]
    return [(int(m), float(scores[m])) for m in order if with_low or scores[m] > cfg.min_score]


def _query_all(
    sequence: Sequence, ids: np.ndarray, feats: list[FrameFeatures], bows: np.ndarray, cfg: LoopConfig, stats: LoopStats
) -> tuple[list[Candidate], list[Verification]]:
    """Retrieval and geometric verification of every query: one Candidate per retrieved pair."""
    K = sequence.camera.K
    candidates: list[Candidate] = []
    verifications: list[Verification] = []
    rejected: Counter = Counter()
    t_retrieval = t_verify = 0.0
    t_start = time.perf_counter()
    jobs: list[tuple[int, int, float]] = []  # (m, q, score) in query order
    for q in range(ids.size):
        if ids[q] - ids[0] < cfg.min_frame_gap:
            continue
        stats.queries += 1
        t0 = time.perf_counter()
        jobs.extend((m, q, score) for m, score in retrieve(q, ids, bows, cfg, with_low=True))
        t_retrieval += time.perf_counter() - t0

    def verify(job: tuple[int, int, float]) -> tuple[Verification, float]:
        m, q, _ = job
        t1 = time.perf_counter()
        v = verify_pair(int(ids[m]), int(ids[q]), feats[m], feats[q], K, sequence.T_body_cam0, cfg, sequence.baseline_m)
        return v, time.perf_counter() - t1

    scored = [job for job in jobs if job[2] > cfg.min_score]
    needed = _may_pass_temporal(scored, cfg)
    verified = iter(_map(verify, [job for job, n in zip(scored, needed) if n], cfg.threads))
    needed = iter(needed)
    for m, q, score in jobs:
        if score <= cfg.min_score:
            candidates.append(
                Candidate(
                    int(ids[m]),
                    int(ids[q]),
                    m,
                    q,
                    score,
                    None,
                    "bow_score",
                    f"bag-of-words score {score:.3f} <= min_score={cfg.min_score}",
                )
            )
            rejected["bow_score"] += 1
            continue
        if not next(needed):
            candidates.append(
                Candidate(
                    int(ids[m]),
                    int(ids[q]),
                    m,
                    q,
                    score,
                    None,
                    "temporal",
                    f"not verified: fewer than temporal_min_support={cfg.temporal_min_support} "
                    f"other queries retrieved a candidate within {cfg.temporal_window} keyframes, "
                    f"nor did any such neighbour have enough",
                )
            )
            stats.skipped_temporal += 1
            continue
        v, seconds = next(verified)
        t_verify += seconds
        verifications.append(v)
        stats.candidates += 1
        if v.accepted:
            candidates.append(Candidate(v.match, v.query, m, q, score, v))
        else:
            rejected[v.code] += 1
            candidates.append(Candidate(v.match, v.query, m, q, score, v, "verification:" + v.code, v.reason))
    t_query = time.perf_counter() - t_start
    stats.verified = sum(c.rejected_by == "" for c in candidates)
    stats.rejected = dict(rejected)
    stats.ms_per_query = 1e3 * t_query / max(1, stats.queries)
    stats.ms_retrieval_per_query = 1e3 * t_retrieval / max(1, stats.queries)
    stats.ms_verify_per_candidate = 1e3 * t_verify / max(1, stats.candidates)
    return candidates, verifications


def _may_pass_temporal(jobs: list[tuple[int, int, float]], cfg: LoopConfig) -> list[bool]:
    """Which retrieved candidates (m, q, score) (keyframe positions) need verifying: the temporal check
    counts supporting queries among verified candidates, a subset of the retrieved ones, so a candidate
    whose retrieved neighbours come from fewer than temporal_min_support other queries can never pass
    it, and it can only support neighbours in the same position. Skipping exactly those (neither
    enough retrieved support of its own nor a neighbour with enough) leaves every accepted edge as it was."""
    if cfg.temporal_min_support <= 0 or not jobs:
        return [True] * len(jobs)
    pm = np.array([j[0] for j in jobs], np.int64)
    pq = np.array([j[1] for j in jobs], np.int64)
    alive = temporal_support(pm, pq, cfg.temporal_window) >= cfg.temporal_min_support
    needed = alive.copy()
    for a in np.flatnonzero(~alive):
        near = (np.abs(pq - pq[a]) <= cfg.temporal_window) & (pq != pq[a]) & (np.abs(pm - pm[a]) <= cfg.temporal_window)
        needed[a] = bool((near & alive).any())
    return needed.tolist()


def error_bounds(cfg: LoopConfig, baseline_m: float) -> tuple[float, float]:
    """(rotation rad, translation m) an accepted edge's error must stay within (loop.max_error_*, 'auto'
    resolved as the evaluation does: 0.5 m for a stereo baseline over 0.3 m, KITTI-like, else 0.2 m)."""
    trans = cfg.max_error_trans_m or (0.5 if baseline_m > 0.3 else 0.2)
    return float(np.radians(cfg.max_error_rot_deg)), float(trans)


@functools.lru_cache(maxsize=16)
def chi2_quantile_3dof(probability: float) -> float:
    """The chi-square quantile with 3 degrees of freedom, by bisection of its closed-form CDF
    erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2) (scipy.stats' import alone costs ~2 s of the loop stage)."""
    if not 0.0 < probability < 1.0:
        raise ValueError("chi2_quantile_3dof needs a probability in (0, 1)")

    def cdf(x: float) -> float:
        return math.erf(math.sqrt(0.5 * x)) - math.sqrt(2.0 * x / math.pi) * math.exp(-0.5 * x)

    lo, hi = 0.0, 1.0
    while cdf(hi) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def predicted_error(covariance: np.ndarray, probability: float) -> tuple[float, float]:
    """Radii (rotation rad, translation m) of the probability confidence ellipsoids of an edge's rotation
    and translation errors under its own covariance [6, 6] (gtsam order [omega, v]): the largest
    standard deviation of each 3x3 block times sqrt(chi-square quantile, 3 dof). For T Exp(delta) the
    translation error is R v, so the v block is the translation's covariance."""
    k = float(np.sqrt(chi2_quantile_3dof(probability)))
    lam_rot = float(np.linalg.eigvalsh(covariance[:3, :3])[-1])
    lam_trans = float(np.linalg.eigvalsh(covariance[3:, 3:])[-1])
    return k * float(np.sqrt(max(lam_rot, 0.0))), k * float(np.sqrt(max(lam_trans, 0.0)))


def check_candidates(
    candidates: list[Candidate],
    ids: np.ndarray,
    cfg: LoopConfig,
    odometry: Odometry | None,
    stats: LoopStats,
    bidirectional=None,
    baseline_m: float = 0.0,
) -> None:
    """The checks after geometric verification, cheapest first (each sees only what passed the ones before):

    1. odometry: the edge agrees with the chained odometry between its frames (loop/odometry.py);
       1b. image evidence (loop.evidence_rescue, _evidence_rescue): a candidate 1 rejected is kept again
       when the odometry's gyro-rotation twin (`odometry.loose`) agrees with it at loop.evidence_probability
       and more neighbouring queries re-detect its place consistently than show another place;
    2. temporal: at least temporal_min_support other queries with a candidate that passed 1 lie
       within temporal_window keyframes of it in both match and query;
    3. per query, the query's candidates in order of inliers, until edges_per_query pass both:
       - bidirectional: `bidirectional` (a callable Candidate -> Bidirectional,
         verify.check_bidirectional; None = not run); a passing edge takes the joint estimate of both
         directions;
       - accuracy: the edge's own (final) covariance bounds its error within loop.max_error_rot_deg /
         loop.max_error_trans_m at loop.max_error_probability (predicted_error), so that an edge that
         is right on average but too uncertain to be trusted (e.g. a view of a place 20 m ahead)
         stays out;
       the rest are per_query;
    4. PCM: the largest set of pairwise-consistent edges (maximum clique) is kept.
    The expensive backward verification of 3 thus runs on the few candidates that could still become
    edges. A candidate rejected by check X gets rejected_by = X and a reason; the accepted keep ''.
    baseline_m: the stereo baseline, for the 'auto' error bound of the accuracy check.
    """
    gate = chi2_quantile(cfg.consistency_probability)
    alive = [c for c in candidates if c.rejected_by == ""]
    max_rot, max_trans = error_bounds(cfg, baseline_m)
    if odometry is None and (cfg.odometry_check or cfg.pcm) and alive:
        log.info("loop: no odometry given: the odometry and PCM checks are skipped")
    loose = None if odometry is None else getattr(odometry, "loose", None)
    if odometry is not None and cfg.odometry_check and alive:
        d2 = odometry_distances(*_edge_arrays(alive), odometry)
        for c, d in zip(alive, d2):
            c.odometry_d2 = float(d)
            if not d <= gate:
                c.reject("odometry", f"disagrees with the chained odometry: Mahalanobis^2 {d:.1f} > {gate:.1f}")
        if cfg.evidence_rescue and loose is not None:
            stats.rescued = _evidence_rescue(alive, cfg, loose, gate)
        alive = [c for c in alive if c.rejected_by == ""]
    if cfg.temporal_min_support > 0 and alive:
        support = temporal_support([c.pos_m for c in alive], [c.pos_q for c in alive], cfg.temporal_window)
        for c, s in zip(alive, support):
            c.temporal_support = int(s)
            if s < cfg.temporal_min_support:
                c.reject(
                    "temporal",
                    f"{s} supporting candidates within {cfg.temporal_window} keyframes "
                    f"< temporal_min_support={cfg.temporal_min_support}",
                )
        alive = [c for c in alive if c.rejected_by == ""]
    by_query: dict[int, list[Candidate]] = {}
    for c in alive:
        by_query.setdefault(c.query, []).append(c)
    t_bidir = 0.0
    for group in by_query.values():
        kept = 0
        for c in sorted(group, key=lambda c: -c.verification.inliers):
            if kept >= cfg.edges_per_query:
                c.reject(
                    "per_query",
                    f"another candidate of this query has more inliers (edges_per_query={cfg.edges_per_query})",
                )
                continue
            if bidirectional is not None:
                t0 = time.perf_counter()
                b = bidirectional(c)
                t_bidir += time.perf_counter() - t0
                c.bidirectional = b
                stats.bidirectional_checked += 1
                stats.bidirectional_skipped += int(b.skipped)
                if not b.accepted:
                    log.debug("loop: (%d, %d) %s", c.match, c.query, b.reason)
                    c.reject("bidirectional", b.reason)
                    continue
                if b.T_bm_bq is not None:  # the joint estimate of both directions
                    c.verification = dataclasses.replace(c.verification, T_bm_bq=b.T_bm_bq, covariance=b.covariance)
            if cfg.max_error_probability > 0:
                rot, trans = predicted_error(c.verification.covariance, cfg.max_error_probability)
                if rot > max_rot or trans > max_trans:
                    c.reject(
                        "accuracy",
                        f"its covariance allows {np.degrees(rot):.2f} deg / {trans:.2f} m at "
                        f"p={cfg.max_error_probability:g} > {np.degrees(max_rot):.2f} deg / "
                        f"{max_trans:.2f} m",
                    )
                    continue
            kept += 1
    stats.ms_bidirectional_per_check = 1e3 * t_bidir / max(1, stats.bidirectional_checked)
    alive = [c for c in alive if c.rejected_by == ""]
    if odometry is not None and cfg.pcm and len(alive) > 1:
        if len(alive) > cfg.pcm_max_candidates:
            alive.sort(key=lambda c: -c.verification.inliers)
            for c in alive[cfg.pcm_max_candidates :]:
                c.reject("pcm", f"beyond pcm_max_candidates={cfg.pcm_max_candidates} (fewest inliers)")
            alive = alive[: cfg.pcm_max_candidates]
        d2 = pairwise_distances(*_edge_arrays(alive), odometry)
        rescued = np.array([c.rescued for c in alive])
        if rescued.any() and loose is not None:  # a kept-on-evidence edge is judged by the odometry that kept it
            d2 = np.where(rescued[:, None] | rescued[None, :], pairwise_distances(*_edge_arrays(alive), loose), d2)
        clique, exact = max_clique(d2 <= gate)
        stats.pcm_exact = bool(exact)
        inside = np.zeros(len(alive), bool)
        inside[clique] = True
        consistent = (d2 <= gate).sum(1) - 1
        for n, c in enumerate(alive):
            c.pcm_consistent = int(consistent[n])
            if not inside[n]:
                c.reject(
                    "pcm",
                    f"not in the largest pairwise-consistent set ({clique.size} edges); "
                    f"consistent with {int(consistent[n])} of {len(alive) - 1} others",
                )
    rejected_by: Counter = Counter(c.rejected_by.split(":")[0] for c in candidates if c.rejected_by)
    stats.rejected_by = dict(rejected_by)


def _evidence_rescue(verified: list[Candidate], cfg: LoopConfig, loose: Odometry, gate: float) -> int:
    """The image-evidence check (loop.evidence_rescue) on the verified candidates after the odometry check:
    each one the VO's odometry rejected that agrees with the gyro-rotation odometry `loose` (Mahalanobis^2
    within the loop.evidence_probability quantile, stricter than the gate it failed) is kept when at least loop.temporal_min_support (and at least 1) neighbouring queries
    re-detect its place consistently and those exceed loop.evidence_ratio times the queries showing another
    place for the same view (consistency.evidence_counts, through `loose`); the others stay rejected, their
    reason saying why. Returns how many were kept."""
    pool = [n for n, c in enumerate(verified) if c.rejected_by == "odometry"]
    if not pool:
        return 0
    i, j, Z, cov = _edge_arrays(verified)
    pool = np.array(pool, np.int64)
    d2 = odometry_distances(i[pool], j[pool], Z[pool], cov[pool], loose)
    for n, d in zip(pool, d2):
        verified[n].loose_d2 = float(d)
    pool = pool[d2 <= chi2_quantile(cfg.evidence_probability)]
    if pool.size == 0:
        return 0
    pos_m = np.array([c.pos_m for c in verified], np.int64)
    pos_q = np.array([c.pos_q for c in verified], np.int64)
    support, conflicts = evidence_counts(
        pool, pos_m, pos_q, i, j, Z, cov, loose, gate, cfg.evidence_window, cfg.evidence_conflict_window
    )
    need = max(1, cfg.temporal_min_support)
    kept = 0
    for n, sp, cf in zip(pool, support, conflicts):
        c = verified[n]
        c.evidence = (int(sp), int(cf))
        if sp >= need and sp > cfg.evidence_ratio * cf:
            c.rescued = True
            c.rejected_by = ""
            c.reason = (
                f"kept on image evidence: VO odometry Mahalanobis^2 {c.odometry_d2:.1f} > {gate:.1f}, gyro "
                f"{c.loose_d2:.1f}; {sp} queries re-detect the place, {cf} show another"
            )
            kept += 1
        else:
            c.reason += (  # (a candidate outside the stricter gyro gate keeps the odometry check's reason alone)
                f"; not kept on image evidence: gyro Mahalanobis^2 {c.loose_d2:.1f}, {sp} queries re-detect the "
                f"place, {cf} show another (needs >= {need} and > {cfg.evidence_ratio:g} x)"
            )
    return kept


def _bidirectional_dict(b: Bidirectional | None) -> dict:
    """The forward/backward check's figures for loops.json (None when it did not run or was skipped)."""

    def num(x: float | None) -> float | None:
        return None if b is None or b.skipped or x is None or not np.isfinite(x) else float(x)

    return {
        "bidirectional_rot_deg": num(None if b is None else b.rot_deg),
        "bidirectional_trans_m": num(None if b is None else b.trans_m),
        "bidirectional_d2": num(None if b is None else b.d2),
    }


def _edge_arrays(cands: list[Candidate]):
    i = np.array([c.match for c in cands], np.int64)
    j = np.array([c.query for c in cands], np.int64)
    Z = np.stack([c.verification.T_bm_bq for c in cands])
    cov = np.stack([c.verification.covariance for c in cands])
    return i, j, Z, cov


def detection_to_dict(detection: LoopDetection) -> dict:
    """A JSON-ready record: edges (i, j, T_bi_bj row-major, covariance in gtsam order), every candidate
    with the check that rejected it (or accepted), and the stats."""
    return {
        "convention": "T_bi_bj maps points of body frame j into body frame i (i < j, sequence frame indices); "
        "covariance [6, 6] in gtsam Pose3 tangent order [omega, v], right perturbation",
        "checks": "a candidate's rejected_by names the first check it failed: bow_score, verification:<code> "
        "(ORB matches / PnP inliers / RMS ...), odometry, temporal (also 'not verified' when it could never pass), "
        "bidirectional (forward and backward PnP disagree) and accuracy (the edge's covariance allows more "
        "than loop.max_error_*), both run on a query's candidates in order of inliers until one passes, "
        "per_query, pcm; after the solve, "
        "gnc / dcs (the back-end switched the edge off); '' = accepted",
        "edges": [
            {
                "i": e.i,
                "j": e.j,
                "T_bi_bj": np.asarray(e.T_bi_bj).tolist(),
                "covariance": None if e.covariance is None else np.asarray(e.covariance).tolist(),
            }
            for e in detection.edges
        ],
        "candidates": [c.as_dict() for c in detection.candidates],
        "stats": detection.stats.as_dict(),
        "keyframes": None if detection.keyframes is None else [int(k) for k in detection.keyframes],
    }


__all__ = [
    "Candidate",
    "LoopProposals",
    "propose_loops",
    "start_proposals",
    "check_candidates",
    "error_bounds",
    "predicted_error",
    "keyframe_stride",
    "detection_to_dict",
    "detect_loops",
    "LoopDetection",
    "LoopStats",
    "check_loop_config",
    "extract_features",
    "retrieve",
]
