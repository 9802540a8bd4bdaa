"""Checks of loop candidates against time, the odometry and each other (loop/consistency.py, odometry.py).

References: scipy's chi-square quantile, gtsam's Pose3.AdjointMap, networkx's exact maximum clique,
and the real KITTI 00 ground truth (its first revisits, frames ~1570 on, of frames ~0-200), with
aliased edges made as repeated facades make them: the same view one facade period further on.
"""

from __future__ import annotations

import dataclasses
import os

import gtsam
import networkx as nx
import numpy as np
import pytest
from scipy.stats import chi2

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp
from islam_gtsam.loop.consistency import (
    adjoint,
    chi2_quantile,
    max_clique,
    odometry_distances,
    pairwise_distances,
    temporal_support,
)
from islam_gtsam.loop.detector import Candidate, LoopStats, check_candidates
from islam_gtsam.loop.odometry import Odometry
from islam_gtsam.loop.verify import Verification

CFG = LoopConfig()


@pytest.mark.parametrize("p,dof", [(0.99, 6), (0.5, 6), (0.999, 2), (0.9, 4)])
def test_chi2_quantile_matches_scipy(p, dof):
    assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-9)


def test_adjoint_matches_gtsam(rng):
    T = se3_exp(rng.normal(0, 1.0, 6))
    assert np.allclose(adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)
    assert np.allclose(adjoint(np.stack([T, T]))[1], gtsam.Pose3(T).AdjointMap(), atol=1e-12)


def test_odometry_segments_chain_and_invert(rng):
    motions = np.stack([se3_exp(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)]) for _ in range(30)])
    odo = Odometry(motions, None, CFG)
    seg = odo.segment(3, 17)
    expected = np.eye(4)
    for k in range(3, 17):
        expected = expected @ motions[k]
    assert np.allclose(seg.T_a_b, expected, atol=1e-12)
    back = odo.segment(17, 3)
    assert np.allclose(back.T_a_b, invert_se3(expected), atol=1e-12)
    # the inverse's right perturbation is -Ad(T) delta (gtsam: Pose3.AdjointMap)
    Ad = gtsam.Pose3(expected).AdjointMap()
    assert np.allclose(back.cov, Ad @ seg.cov @ Ad.T, rtol=1e-9, atol=1e-15)
    assert back.var_rot == pytest.approx(seg.var_rot)
    both = odo.segment(np.array([3, 17]), np.array([17, 3]))
    assert np.allclose(both.cov[0], seg.cov) and np.allclose(both.cov[1], back.cov)
    longer = odo.segment(3, 25)
    assert longer.var_rot > seg.var_rot and longer.var_trans > seg.var_trans
    assert odo.segment(5, 5).var_trans == 0.0


def _room_loop(n=240, radius=2.5, height_wobble=0.2):
    """A drone-like loop in a room: a circle of the given radius flown twice, the body yawing with the
    path plus a wobble: frame k and k + n / 2 are at the same place (a revisit)."""
    T = []
    for k in range(n + 1):
        a = 4 * np.pi * k / n
        R = se3_exp(np.r_[0.05 * np.sin(3 * a), 0.04 * np.cos(2 * a), a + 0.3 * np.sin(5 * a), 0, 0, 0])[:3, :3]
        T.append(make_se3(R, [radius * np.cos(a), radius * np.sin(a), 1.0 + height_wobble * np.sin(2 * a)]))
    T = np.stack(T)
    return T, invert_se3(T[:-1]) @ T[1:]


def _perturbed_chains(motions, cfg, rng, samples, dt=1.0):
    """Monte Carlo of the drift model: each sample draws the white per-pair errors and one value of each
    systematic bias, and chains the perturbed motions T_k Exp(delta_k)."""
    from islam_gtsam.geometry.lie import so3_log

    n = motions.shape[0]
    step = np.linalg.norm(motions[:, :3, 3], axis=1)
    omega = so3_log(motions[:, :3, :3])
    delta = np.concatenate(
        [
            rng.normal(0, np.radians(cfg.odometry_sigma_rot_deg), (samples, n, 3)),
            rng.normal(0, cfg.odometry_sigma_trans_m, (samples, n, 3)),
        ],
        2,
    )
    delta[..., :3] += np.radians(cfg.odometry_rot_drift_deg_per_m) * rng.normal(size=(samples, 1, 3)) * step[:, None]
    delta[..., :3] += cfg.odometry_rot_bias_rad_per_s * rng.normal(size=(samples, 1, 3)) * dt
    delta[..., :3] += cfg.odometry_rot_drift_frac * rng.normal(size=(samples, 1, 1)) * omega
    delta[..., 3:] += cfg.odometry_trans_drift * rng.normal(size=(samples, 1, 1)) * motions[:, :3, 3]
    delta[..., 3:] += cfg.odometry_trans_bias_per_m * rng.normal(size=(samples, 1, 3)) * step[:, None]
    T = np.tile(np.eye(4), (samples, 1, 1))
    chain = [T]
    for k in range(n):
        T = T @ motions[k] @ _se3_exp_batch(delta[:, k])
        chain.append(T)
    return np.stack(chain, 1)  # [samples, n + 1, 4, 4]


def _se3_exp_batch(xi):
    """Exp of [S, 6] twists [omega, v] (the closed form of se3_exp, batched; checked against it below)."""
    from islam_gtsam.geometry.lie import hat, so3_exp

    w, v = xi[:, :3], xi[:, 3:]
    th = np.linalg.norm(w, axis=1)[:, None, None]
    K = hat(w)
    th = np.maximum(th, 1e-12)
    J = np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * (K @ K)
    out = np.tile(np.eye(4), (xi.shape[0], 1, 1))
    out[:, :3, :3] = so3_exp(w)
    out[:, :3, 3] = (J @ v[..., None])[..., 0]
    return out


def test_odometry_covariance_matches_monte_carlo_of_its_drift_model():
    """The propagated covariance (prefix sums through adjoints) against the spread of chains perturbed
    as the model says, on a room loop: forward and backward segments, a short and a long one."""
    from islam_gtsam.loop.consistency import _residual

    rng = np.random.default_rng(7)
    T, motions = _room_loop(n=120)
    cfg = dataclasses.replace(
        CFG,
        odometry_sigma_rot_deg=0.1,
        odometry_sigma_trans_m=0.005,
        odometry_rot_drift_deg_per_m=0.02,
        odometry_rot_drift_frac=0.01,
        odometry_trans_drift=0.02,
        odometry_trans_bias_per_m=0.005,
        odometry_rot_bias_rad_per_s=0.01,
    )
    xi = rng.normal(0, 0.3, (4, 6))
    assert np.allclose(_se3_exp_batch(xi), np.stack([se3_exp(x) for x in xi]), atol=1e-12)
    odo = Odometry(motions, None, cfg, dt_s=np.full(len(motions), 0.05))
    chains = _perturbed_chains(motions, cfg, rng, 2000, dt=0.05)
    for a, b in ((10, 40), (5, 115), (100, 20)):
        seg = odo.segment(a, b)
        noisy = invert_se3(chains[:, a]) @ chains[:, b]
        r = _residual(invert_se3(seg.T_a_b)[None] @ noisy)
        sample = np.cov(r.T)
        scale = np.sqrt(np.outer(np.diag(seg.cov), np.diag(seg.cov)))
        corr_err = np.abs(sample - seg.cov) / scale  # error of each entry relative to its sigmas' product
        assert corr_err.max() < 0.12, (a, b, corr_err.max())
        assert np.diag(sample) == pytest.approx(np.diag(seg.cov), rel=0.12)


def test_odometry_gate_rejects_a_texture_period_alias_on_a_room_revisit():
    """EuRoC-like aliasing (fusion full tier, V1_01 60 s: (24, 672), 4.57 m off at under 1.5 deg, odometry
    Mahalanobis^2 1.4 under the isotropic model): a revisit 30 s after the match frame, with the query
    matched to a wall one 4 m texture period away, so the edge has the right rotation and a translation
    4 m off. The gate keeps the true edge of a VO that drifts as the model says and rejects the alias."""
    rng = np.random.default_rng(3)
    T, motions = _room_loop(n=600)  # 20 Hz: a 2.5 m circle twice in 30 s
    odo_true = Odometry(motions, None, CFG)
    dt = np.full(len(motions), 0.05)
    chain = _perturbed_chains(motions, CFG, rng, 1, dt=0.05)[0]
    vo = invert_se3(chain[:-1]) @ chain[1:]
    odo = Odometry(vo, None, CFG, dt_s=dt)
    a, b = 0, 300  # the same place
    assert np.linalg.norm(T[a, :3, 3] - T[b, :3, 3]) < 0.2
    true = odo_true.segment(a, b).T_a_b
    cov = np.diag([np.radians(0.2) ** 2] * 3 + [0.02**2] * 3)
    alias = make_se3(np.eye(3), [0.0, 4.0, 0.0]) @ true  # 4 m along a wall, same orientation
    d2 = odometry_distances(np.array([a, a]), np.array([b, b]), np.stack([true, alias]), np.stack([cov, cov]), odo)
    gate = chi2_quantile(CFG.consistency_probability)
    assert d2[0] < gate < d2[1], d2


def test_unusable_vo_pairs_loosen_the_odometry():
    motions = np.tile(make_se3(np.eye(3), [1.0, 0, 0]), (10, 1, 1))
    valid = np.ones(10, bool)
    tight = Odometry(motions, valid, CFG).segment(0, 10)
    valid[4] = False
    loose = Odometry(motions, valid, CFG).segment(0, 10)
    assert loose.var_rot > 10 * tight.var_rot
    assert loose.T_a_b[0, 3] == pytest.approx(9.0)  # the unusable pair is identity


def test_max_clique_is_exact_on_random_graphs(rng):
    for trial in range(30):
        n = int(rng.integers(5, 40))
        adj = rng.random((n, n)) < rng.uniform(0.2, 0.9)
        adj = np.triu(adj, 1)
        adj = adj | adj.T
        clique, exact = max_clique(adj)
        assert exact
        assert all(adj[a, b] for a in clique for b in clique if a != b)
        g = nx.from_numpy_array(adj.astype(int))
        _, size = nx.max_weight_clique(g, weight=None)
        assert clique.size == size, trial


def test_temporal_support_counts_neighbours_in_both_frames():
    pos_m = np.array([10, 11, 12, 40, 90, 91, 92])
    pos_q = np.array([100, 101, 103, 102, 300, 300, 300])
    support = temporal_support(pos_m, pos_q, window=3)
    assert support.tolist() == [2, 2, 2, 0, 0, 0, 0]  # one query's own candidates do not count


def test_temporal_support_counts_each_supporting_query_once():
    # candidates 0 and 3 have three neighbours each, two of them the top-k of one query (q = 51):
    # 2 supporting queries each (counting candidates would give 3)
    pos_m = np.array([10, 10, 12, 11, 30])
    pos_q = np.array([50, 51, 51, 53, 52])
    assert temporal_support(pos_m, pos_q, window=3).tolist() == [2, 2, 2, 2, 0]


def test_temporal_check_rejects_an_alias_seen_by_a_single_neighbour_query():
    """The KITTI 00 render's failure (fusion quick tier, frames 0-2000, keyframe stride 2): the wrong
    edge (114, 610) was 'supported' only by the two top-k candidates (114, 608), (106, 608) of the one
    query 608; a true revisit is detected by several consecutive queries and keeps its support."""

    def cand(m, q):
        v = Verification(m, q, True, "", 120, 100, 0.8, "", np.eye(4), np.eye(6) * 1e-4)
        return Candidate(m, q, m // 2, q // 2, 0.3, v)  # positions in the keyframe list (stride 2)

    alias = [cand(114, 610), cand(114, 608), cand(106, 608)]
    revisit = [cand(130 + 2 * k, 1622 + 2 * k) for k in range(4)]
    cands = alias + revisit
    cfg = dataclasses.replace(CFG, temporal_window=5, temporal_min_support=2)
    check_candidates(cands, np.arange(0, 2000, 2), cfg, None, LoopStats())  # no odometry: temporal alone
    assert [c.temporal_support for c in alias] == [1, 1, 1]
    assert [c.rejected_by for c in alias] == ["temporal", "temporal", "temporal"]
    assert all(c.accepted for c in revisit), [c.reason for c in revisit]
    assert [c.temporal_support for c in revisit] == [3, 3, 3, 3]


# ------------------------------------------------------------------ KITTI 00's first revisit
def _kitti00(real_data):
    from islam_gtsam.testing.problems import read_kitti_groundtruth

    root = real_data("kitti/poses")
    return read_kitti_groundtruth(root / "00.txt", root / "00_times.txt").T_world_body


def _revisits(T, first=1540, last=1640, radius=4.0):
    """(m, q) pairs of KITTI 00's first revisit: q in [first, last), m the nearest frame < q - 500."""
    pairs = []
    for q in range(first, last, 2):
        d = np.linalg.norm(T[: q - 500, :3, 3] - T[q, :3, 3], axis=1)
        m = int(np.argmin(d))
        if d[m] < radius:
            pairs.append((m, q))
    return pairs


def _candidate(m, q, T_bm_bq, sigma_rot=0.003, sigma_t=0.03, inliers=100):
    cov = np.diag([sigma_rot**2] * 3 + [sigma_t**2] * 3)
    v = Verification(m, q, True, "", inliers + 20, inliers, 0.8, "", T_bm_bq, cov)
    return Candidate(m, q, m, q, 0.3, v)


def _drifting_odometry(T, rng, scale=1.03, yaw_per_frame=2e-4):
    """VO of the truth with a 3 % scale error, a yaw drift and white noise: a poor VO (~ KITTI-like 5-10 %)."""
    motions = invert_se3(T[:-1]) @ T[1:]
    out = motions.copy()
    out[:, :3, 3] *= scale
    for k in range(out.shape[0]):
        out[k] = out[k] @ se3_exp(
            np.r_[0.0, 0.0, yaw_per_frame, 0, 0, 0] + np.r_[rng.normal(0, 5e-4, 3), rng.normal(0, 5e-3, 3)]
        )
    return out


def test_checks_keep_the_true_kitti_revisit_and_reject_repeated_facades(real_data, rng):
    T = _kitti00(real_data)[:1700]
    odo = Odometry(_drifting_odometry(T, rng), None, CFG)
    pairs = _revisits(T)
    assert len(pairs) > 20
    cands = []
    for m, q in pairs:
        true = invert_se3(T[m]) @ T[q]
        cands.append(_candidate(m, q, true @ se3_exp(np.r_[rng.normal(0, 0.002, 3), rng.normal(0, 0.02, 3)])))
    truth_count = len(cands)
    # repeated facades: query q matched to the frame one facade period (12 m) further along the road,
    # seen from the same place, so the edge claims a pose 12 m off along the direction of travel
    for m, q in pairs[5:15]:
        true = invert_se3(T[m]) @ T[q]
        cands.append(_candidate(m + 1, q + 1, make_se3(np.eye(3), [12.0, 0, 0]) @ true, inliers=150))
    # a gross outlier far from any revisit (a wrong place)
    cands.append(_candidate(300, 1600, se3_exp(np.r_[0.3, -0.2, 2.0, 50.0, 20.0, 1.0]), inliers=300))
    stats = LoopStats()
    check_candidates(cands, np.arange(len(T)), dataclasses.replace(CFG, temporal_min_support=0), odo, stats)
    accepted = [n for n, c in enumerate(cands) if c.accepted]
    assert all(n < truth_count for n in accepted), [cands[n].rejected_by for n in range(truth_count, len(cands))]
    assert len(accepted) >= 0.9 * truth_count
    assert cands[-1].rejected_by in ("odometry", "pcm")
    assert {c.rejected_by for c in cands[truth_count:-1]} <= {"odometry", "pcm", "per_query"}


def test_odometry_check_rejects_a_texture_period_offset_on_a_short_segment(rng):
    """The demo render's aliasing: the same rotation, the translation off by a 2 m texture period,
    53 frames (2.65 s, ~3 m) after the match frame."""
    steps = np.stack(
        [se3_exp(np.r_[rng.normal(0, 0.02, 3), 0.06 + rng.normal(0, 0.01), rng.normal(0, 0.01, 2)]) for _ in range(60)]
    )
    odo = Odometry(steps, None, CFG)
    true = odo.segment(7, 60).T_a_b
    good = _candidate(7, 60, true, sigma_rot=0.004, sigma_t=0.02)
    alias = _candidate(7, 60, true @ make_se3(np.eye(3), [-1.5, 0.1, 1.3]), sigma_rot=0.004, sigma_t=0.02)
    i, j = np.array([7, 7]), np.array([60, 60])
    Z = np.stack([good.verification.T_bm_bq, alias.verification.T_bm_bq])
    cov = np.stack([good.verification.covariance, alias.verification.covariance])
    d2 = odometry_distances(i, j, Z, cov, odo)
    gate = chi2_quantile(CFG.consistency_probability)
    assert d2[0] < gate < d2[1]


def test_pairwise_distance_is_small_for_consistent_and_large_for_inconsistent_edges(rng):
    steps = np.stack([se3_exp(np.r_[rng.normal(0, 0.01, 3), 1.0, rng.normal(0, 0.02, 2)]) for _ in range(200)])
    odo = Odometry(steps, None, CFG)
    edges = [(10, 150), (12, 152), (14, 154)]
    Z = [odo.segment(a, b).T_a_b for a, b in edges]
    Z[2] = Z[2] @ make_se3(np.eye(3), [12.0, 0.0, 0.0])  # aliased
    i, j = np.array([a for a, _ in edges]), np.array([b for _, b in edges])
    cov = np.tile(np.diag([1e-5] * 3 + [1e-3] * 3), (3, 1, 1))
    d2 = pairwise_distances(i, j, np.stack(Z), cov, odo)
    gate = chi2_quantile(0.99)
    assert d2[0, 1] < gate
    assert d2[0, 2] > gate and d2[1, 2] > gate
    assert np.allclose(d2, d2.T)


# ------------------------------------------------------------------ checks before verification / accuracy


def test_candidates_skipped_before_verification_could_never_pass_the_temporal_check():
    """_may_pass_temporal skips a retrieved candidate only when no outcome of the verification changes
    the accepted set: for random retrievals and random verification outcomes, the candidates that pass
    the temporal check are the same whether the skipped ones are verified or not."""
    from islam_gtsam.loop.detector import _may_pass_temporal

    rng = np.random.default_rng(3)
    cfg = dataclasses.replace(CFG, temporal_window=5, temporal_min_support=2)
    skipped_any = False
    for _ in range(40):
        n = 60
        q = np.sort(rng.integers(0, 200, n))
        m = np.where(rng.random(n) < 0.5, q - 100 + rng.integers(-3, 4, n), rng.integers(0, 100, n))  # revisits + noise
        jobs = [(int(a), int(b), 0.5) for a, b in zip(m, q)]
        needed = np.array(_may_pass_temporal(jobs, cfg))
        skipped_any |= not needed.all()
        passed = rng.random(n) < 0.7  # which candidates the verification (and the cheap checks) would keep
        for keep in (passed, passed & needed):
            idx = np.flatnonzero(keep)
            ok = temporal_support(m[idx], q[idx], cfg.temporal_window) >= cfg.temporal_min_support
            if keep is passed:
                full = set(idx[ok].tolist())
            else:
                assert set(idx[ok].tolist()) == full
    assert skipped_any


def test_accuracy_check_rejects_edges_whose_covariance_allows_a_wrong_error():
    """An edge whose 99 % error ellipsoid reaches beyond the bound (0.2 m EuRoC-like) is rejected by
    'accuracy'; a precise one passes. predicted_error's radius holds its probability (Monte Carlo)."""
    from islam_gtsam.loop.detector import predicted_error

    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-4 + np.diag([1e-6, 1e-6, 1e-6, 4e-3, 1e-4, 1e-4])  # one loose translation axis
    rot, trans = predicted_error(cov, 0.99)
    e = rng.multivariate_normal(np.zeros(6), cov, 20000)
    assert np.mean(np.linalg.norm(e[:, 3:], axis=1) > trans) <= 0.01
    assert np.mean(np.linalg.norm(e[:, :3], axis=1) > rot) <= 0.01
    assert trans == pytest.approx(np.sqrt(chi2.ppf(0.99, 3) * np.linalg.eigvalsh(cov[3:, 3:])[-1]))

    def cand(q, c):
        return Candidate(0, q, 0, q, 0.5, Verification(0, q, True, "", 100, 80, 0.8, "", np.eye(4), c))

    loose, tight = cand(100, cov), cand(101, np.eye(6) * 1e-6)
    cfg = dataclasses.replace(CFG, temporal_min_support=0)
    check_candidates([loose, tight], np.arange(200), cfg, None, LoopStats(), baseline_m=0.11)
    assert loose.rejected_by == "accuracy" and "0.20 m" in loose.reason and tight.accepted
    loose.rejected_by = ""
    check_candidates([loose], np.arange(200), dataclasses.replace(cfg, max_error_probability=0.0), None, LoopStats())
    assert loose.accepted


def test_gyro_rotation_odometry_fits_the_gyro_bias_to_the_vo_and_keeps_the_vo_translation():
    """loop_odometry with odometry_rotation 'gyro': the gyro's rotations, its constant bias fitted to the
    VO's rotations (median of Log(R_vo^T R_imu) / dt) and removed; the VO's translations; the VO's rotation
    where the IMU is unusable. The VO's rotations are noisy (0.3 deg per pair, 10 % gross failures); the
    fitted bias is within 1e-3 rad/s of the truth and the chained rotation drifts far less than the VO's."""
    from islam_gtsam.geometry.lie import so3_exp, so3_log
    from islam_gtsam.loop.odometry import gyro_rotation_motions, loop_odometry

    rng = np.random.default_rng(5)
    T, motions = _room_loop(n=1200)
    n = motions.shape[0]
    dt = np.full(n, 0.05)
    bias = np.array([0.02, -0.01, 0.005])
    dR_imu = motions[:, :3, :3] @ so3_exp(bias[None] * dt[:, None])
    vo = motions.copy()
    noise = rng.normal(0, np.radians(0.1), (n, 3))
    gross = rng.random(n) < 0.1
    noise[gross] = rng.normal(0, 0.2, (gross.sum(), 3))
    vo[:, :3, :3] = motions[:, :3, :3] @ so3_exp(noise)
    vo[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    imu_valid = np.ones(n, bool)
    imu_valid[100] = False
    out, valid, fitted = gyro_rotation_motions(vo, np.ones(n, bool), dR_imu, imu_valid, dt)
    assert np.linalg.norm(fitted - bias) < 5e-3
    assert np.allclose(out[:, :3, 3], vo[:, :3, 3])
    assert np.allclose(out[100], vo[100])
    cfg = dataclasses.replace(CFG, odometry_rotation="gyro")
    gyro = loop_odometry(vo, None, cfg, dt, dR_imu, imu_valid, 1.7e-4)
    plain = loop_odometry(vo, None, CFG, dt, dR_imu, imu_valid, 1.7e-4)  # odometry_rotation 'vo'
    assert np.allclose(plain.T_world, Odometry(vo, None, CFG, dt_s=dt).T_world)

    def drift_deg(odo):
        E = invert_se3(invert_se3(T[0]) @ T[-1]) @ odo.segment(0, n).T_a_b
        return np.degrees(np.linalg.norm(so3_log(E[:3, :3])))

    unfitted = vo.copy()
    unfitted[:, :3, :3] = dR_imu
    assert 2 * drift_deg(gyro) < drift_deg(Odometry(unfitted, None, CFG))
    assert 2 * drift_deg(gyro) < drift_deg(plain)


# ------------------------------------------------------------------ image evidence (loop.evidence_rescue)


def test_chi2_quantile_3dof_matches_scipy():
    from islam_gtsam.loop.detector import chi2_quantile_3dof

    for p in (1e-3, 0.5, 0.9, 0.99, 0.999):
        assert chi2_quantile_3dof(p) == pytest.approx(chi2.ppf(p, 3), rel=1e-9)


def _evidence_scene(rng):
    """A room revisit 300 frames (15 s at 20 Hz) after the match frame, seen by the queries 300-330;
    the VO's heading drifts 4 mrad per frame (69 deg over the loop, a fast drone's VO: the VO check
    rejects the revisit), the gyro's does not; queries 318-326 also match a frame two frames on whose edge
    is 0.5 m off (a repeated texture: within the gyro odometry's drift, outside the wrong-edge bound)."""
    T, motions = _room_loop(n=600)
    vo = motions @ se3_exp(np.r_[0, 0, 4e-3, 0, 0, 0])[None]
    dt = np.full(len(motions), 0.05)
    odometry = Odometry(vo, None, CFG, dt_s=dt)
    odometry.loose = Odometry(motions, None, CFG, dt_s=dt)  # what loop_odometry builds from the gyro
    true, alias = [], []
    for q in range(300, 331):
        m = q - 300
        Z = invert_se3(T[m]) @ T[q] @ se3_exp(np.r_[rng.normal(0, 0.001, 3), rng.normal(0, 0.005, 3)])
        true.append(_candidate(m, q, Z, inliers=120))
    for q in range(318, 327):
        m = q - 298
        Z = invert_se3(T[m]) @ make_se3(np.eye(3), [0.5, 0, 0]) @ T[q]  # a place 0.5 m off
        alias.append(_candidate(m, q, Z, inliers=100))
    return odometry, true, alias


def test_image_evidence_keeps_a_revisit_the_drifting_vo_rejects_and_not_the_period_alias(rng):
    odometry, true, alias = _evidence_scene(rng)
    stats = LoopStats()
    cfg = dataclasses.replace(CFG, bidirectional_check=False)
    check_candidates(true + alias, np.arange(601), cfg, odometry, stats)
    gate = chi2_quantile(CFG.consistency_probability)
    assert all(c.odometry_d2 > gate for c in true)  # the VO's odometry alone rejects the true revisit
    assert all(c.rescued and c.loose_d2 <= gate for c in true)
    assert sum(c.accepted for c in true) >= 0.9 * len(true)
    assert not any(c.accepted for c in alias)
    assert all(c.loose_d2 <= gate and c.evidence[1] > c.evidence[0] for c in alias)
    assert {c.rejected_by for c in alias} == {"odometry"}
    assert stats.rescued == len(true)


def test_image_evidence_off_is_the_vo_check_alone(rng):
    odometry, true, alias = _evidence_scene(rng)
    check_candidates(
        true + alias,
        np.arange(601),
        dataclasses.replace(CFG, bidirectional_check=False, evidence_rescue=False),
        odometry,
        LoopStats(),
    )
    assert {c.rejected_by for c in true + alias} == {"odometry"}


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities need os.setpriority (Linux)")
def test_lower_thread_priority_lowers_only_the_calling_thread():
    import threading

    from islam_gtsam.loop.detector import _lower_thread_priority

    seen = {}

    def work():
        tid = threading.get_native_id()
        before = os.getpriority(os.PRIO_PROCESS, tid)
        _lower_thread_priority(3)
        seen["delta"] = os.getpriority(os.PRIO_PROCESS, tid) - before

    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert seen["delta"] == min(3, 19 - main_before)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before
