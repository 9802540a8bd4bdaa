"""Checks of verified loop candidates against time, the odometry and each other.

- `temporal_support`: how many other verified candidates lie near a candidate in (match, query)
  keyframe positions: a true revisit is seen by several consecutive queries against neighbouring
  match frames (ORB-SLAM's consecutive consistent candidates, here offline and symmetric in time).
- `odometry_distances`: squared Mahalanobis distance of each edge from the chained odometry between
  its frames, with the odometry's drift covariance (loop/odometry.py) and the edge's own.
- `pairwise_distances` + `max_clique`: pairwise consistency maximization (PCM, Mangelson et al.,
  ICRA 2018). Two edges a = (i, j), b = (k, l) are consistent when the cycle
  Z_a . O(j -> l) . Z_b^-1 . O(k -> i) is the identity within its covariance; the largest set of
  mutually consistent edges (a maximum clique of the consistency graph) is kept.

Covariances are in gtsam's Pose3 order [omega, v], right perturbation (T Exp(delta)); a cycle's
covariance is propagated term by term with adjoints. The residual of a cycle E is taken as
(Log_SO3(R_E), t_E), equal to Log(E) to first order near the identity (and any cycle far from it
fails the gate either way).
"""

from __future__ import annotations

import logging

import numpy as np

from islam_gtsam.backend.robust import chi2_quantile
from islam_gtsam.geometry.lie import invert_se3
from islam_gtsam.loop.odometry import Odometry, adjoint

log = logging.getLogger(__name__)

_PAIR_CHUNK = 20000  # pairs per vectorized block (memory: ~20 [P, 6, 6] arrays)


def temporal_support(pos_m: np.ndarray, pos_q: np.ndarray, window: int) -> np.ndarray:
    """[n] number of OTHER queries q' != q with at least one candidate (m', q') such that
    |q - q'| <= window and |m - m'| <= window (positions in the keyframe list), for candidates
    pos_m [n], pos_q [n]. A query's own top-k candidates do not support each other, and the top-k
    candidates of one other query count once: support is the number of separate detections of the
    revisit, not of retrieved frames (a single aliased neighbour query with two candidates near the
    same wrong place would otherwise give support 2)."""
    pos_m, pos_q = np.asarray(pos_m, np.int64), np.asarray(pos_q, np.int64)
    n = pos_m.size
    out = np.zeros(n, np.int64)
    order = np.argsort(pos_q, kind="stable")
    q_sorted = pos_q[order]
    for a in range(n):
        lo = np.searchsorted(q_sorted, pos_q[a] - window, side="left")
        hi = np.searchsorted(q_sorted, pos_q[a] + window, side="right")
        near = order[lo:hi]
        near = near[pos_q[near] != pos_q[a]]  # support comes from other queries (consecutive detections)
        near = near[np.abs(pos_m[near] - pos_m[a]) <= window]
        out[a] = int(np.unique(pos_q[near]).size)  # each supporting query once
    return out


def _rot_log(R: np.ndarray) -> np.ndarray:
    """Vectorized Log of rotations [..., 3, 3] -> [..., 3] (near pi the axis is approximate: such a
    rotation is an inconsistency whatever its exact axis)."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(s > 1e-7, theta / (2.0 * s), 0.5 + theta**2 / 12.0)
    out = k[..., None] * w
    near_pi = (s <= 1e-7) & (theta > 1.0)
    if np.any(near_pi):  # axis from the diagonal of (R + I) / 2 = a a^T
        diag = np.sqrt(np.clip((np.diagonal(R[near_pi], axis1=-2, axis2=-1) + 1.0) * 0.5, 0.0, None))
        out[near_pi] = np.pi * diag
    return out


def _residual(E: np.ndarray) -> np.ndarray:
    return np.concatenate([_rot_log(E[..., :3, :3]), E[..., :3, 3]], -1)


def _push(Ad: np.ndarray, cov: np.ndarray) -> np.ndarray:
    return Ad @ cov @ np.swapaxes(Ad, -1, -2)


def _mahalanobis2(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + 1e-12 * np.eye(6)
    try:
        return np.einsum("ni,ni->n", r, np.linalg.solve(cov, r[..., None])[..., 0])
    except np.linalg.LinAlgError:
        out = np.full(r.shape[0], np.inf)
        for n in range(r.shape[0]):
            try:
                out[n] = float(r[n] @ np.linalg.solve(cov[n], r[n]))
            except np.linalg.LinAlgError:
                pass
        return out


def odometry_distances(i: np.ndarray, j: np.ndarray, Z: np.ndarray, cov_Z: np.ndarray, odo: Odometry) -> np.ndarray:
    """[n] squared Mahalanobis distances of loop edges Z [n, 4, 4] = T_bi_bj (covariances cov_Z
    [n, 6, 6]) from the chained odometry O = T_i_j: residual Log(Z^-1 O), covariance
    Ad_{D^-1} cov_Z Ad^T + cov_O with D = Z^-1 O."""
    seg = odo.segment(i, j)
    D = invert_se3(Z) @ seg.T_a_b
    cov = _push(adjoint(invert_se3(D)), cov_Z) + seg.cov
    return _mahalanobis2(_residual(D), cov)


def cycle_distances(
    a: np.ndarray, b: np.ndarray, i: np.ndarray, j: np.ndarray, Z: np.ndarray, cov_Z: np.ndarray, odo: Odometry
) -> np.ndarray:
    """[P] squared Mahalanobis distances of the cycles of the edge pairs (a[p], b[p]) (indices into the
    edges i, j, Z [n, 4, 4], cov_Z [n, 6, 6]; module docstring): Z_a . O(j_a -> j_b) . Z_b^-1 . O(i_b -> i_a)."""
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    out = np.zeros(a.size)
    if a.size == 0:
        return out
    for s in range(0, a.size, _PAIR_CHUNK):
        aa, bb = a[s : s + _PAIR_CHUNK], b[s : s + _PAIR_CHUNK]
        B = odo.segment(j[aa], j[bb])  # O(j -> l)
        D = odo.segment(i[bb], i[aa])  # O(k -> i)
        CD = invert_se3(Z[bb]) @ D.T_a_b
        BCD = B.T_a_b @ CD
        E = Z[aa] @ BCD
        cov = (
            _push(adjoint(invert_se3(BCD)), cov_Z[aa])
            + _push(adjoint(invert_se3(CD)), B.cov)
            + _push(adjoint(invert_se3(D.T_a_b)), _push(adjoint(Z[bb]), cov_Z[bb]))  # Z_b^-1's covariance
            + D.cov
        )
        out[s : s + aa.size] = _mahalanobis2(_residual(E), cov)
    return out


def pairwise_distances(i: np.ndarray, j: np.ndarray, Z: np.ndarray, cov_Z: np.ndarray, odo: Odometry) -> np.ndarray:
    """[n, n] symmetric squared Mahalanobis distances of the cycles of every pair of edges
    (module docstring, cycle_distances); the diagonal is 0."""
    n = int(np.size(i))
    out = np.zeros((n, n))
    if n < 2:
        return out
    a, b = np.triu_indices(n, 1)
    d2 = cycle_distances(a, b, np.asarray(i, np.int64), np.asarray(j, np.int64), Z, cov_Z, odo)
    out[a, b] = d2
    out[b, a] = d2
    return out


def evidence_counts(
    pool: np.ndarray,
    pos_m: np.ndarray,
    pos_q: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    Z: np.ndarray,
    cov_Z: np.ndarray,
    odo: Odometry,
    gate: float,
    window: int,
    conflict_window: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Image evidence for each candidate of `pool` (indices into n verified candidates with keyframe
    positions pos_m, pos_q [n] and edges i, j, Z, cov_Z): (support [P], conflicts [P]).

    support: other queries q' (|q - q'| <= window keyframes) with a candidate (m', q'), |m - m'| <= window,
    whose cycle with the candidate through the odometry is within the gate (the same revisit seen again,
    consistently); conflicts: queries, the candidate's own included, with a candidate within window in q and
    conflict_window in m whose cycle is outside the gate (another place hypothesis for the same view, e.g. a
    repeated texture one period further on). Each query counts once. Both segments of such a cycle are short,
    so the test is tight whatever the odometry's drift over the loop itself."""
    pool = np.asarray(pool, np.int64)
    pos_m, pos_q = np.asarray(pos_m, np.int64), np.asarray(pos_q, np.int64)
    support = np.zeros(pool.size, np.int64)
    conflicts = np.zeros(pool.size, np.int64)
    reach = max(window, conflict_window)
    pa, pb = [], []
    for k in pool:
        near = np.flatnonzero(
            (np.abs(pos_q - pos_q[k]) <= window) & (np.abs(pos_m - pos_m[k]) <= reach) & (np.arange(pos_q.size) != k)
        )
        pa.append(np.full(near.size, k))
        pb.append(near)
    if not pa:
        return support, conflicts
    owner = np.repeat(np.arange(pool.size), [x.size for x in pb])
    a, b = np.concatenate(pa), np.concatenate(pb)
    d2 = cycle_distances(a, b, np.asarray(i, np.int64), np.asarray(j, np.int64), Z, cov_Z, odo)
    dm = np.abs(pos_m[b] - pos_m[a])
    for n in range(pool.size):
        sel = owner == n
        bq, ok, m_near = pos_q[b[sel]], d2[sel] <= gate, dm[sel]
        own_q = pos_q[pool[n]]
        support[n] = np.unique(bq[ok & (m_near <= window) & (bq != own_q)]).size
        conflicts[n] = np.unique(bq[~ok & (m_near <= conflict_window)]).size
    return support, conflicts


def max_clique(adjacent: np.ndarray, max_nodes: int = 200_000) -> tuple[np.ndarray, bool]:
    """Largest clique of the graph adjacent [n, n] (bool, symmetric, diagonal ignored).

    Exact branch and bound with a greedy-colouring bound (Tomita and Seki's MCQ, 2003: the vertices
    of the candidate set are coloured greedily, so no clique among them is larger than the number
    of colours), seeded with a greedy clique; on the near-complete consistency graphs of a revisit
    (tens of mutually consistent edges) this bound prunes at once where the plain |clique| +
    |candidates| bound of Pattabiraman et al. (2015), which PCM uses, ran out of its node budget.
    After max_nodes search nodes it stops with the best clique so far. Returns (sorted vertex
    indices, exact).
    """
    adj = np.asarray(adjacent, bool).copy()
    n = adj.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), True
    np.fill_diagonal(adj, False)
    deg = adj.sum(1)
    nb = [sum(1 << int(k) for k in np.flatnonzero(adj[v])) for v in range(n)]
    best = _greedy_clique(adj, deg)
    nodes = 0
    exact = True

    def colour_sort(cand: int) -> tuple[list[int], list[int]]:
        """Vertices of cand in order of increasing greedy colour, and each one's colour (1-based)."""
        order, colours = [], []
        colour = 0
        while cand:
            colour += 1
            free = cand
            while free:
                v = (free & -free).bit_length() - 1
                free &= ~nb[v] & ~(1 << v)
                cand &= ~(1 << v)
                order.append(v)
                colours.append(colour)
        return order, colours

    def expand(members: list[int], cand: int) -> None:
        nonlocal best, nodes, exact
        order, colours = colour_sort(cand)
        for k in range(len(order) - 1, -1, -1):
            if len(members) + colours[k] <= len(best):
                return
            nodes += 1
            if nodes > max_nodes:
                exact = False
                return
            v = order[k]
            members.append(v)
            nxt = cand & nb[v]
            if nxt:
                expand(members, nxt)
            elif len(members) > len(best):
                best = list(members)
            members.pop()
            if not exact:
                return
            cand &= ~(1 << v)

    expand([], (1 << n) - 1)
    if not exact:
        log.warning(
            "PCM: clique search stopped after %d nodes; using the best clique found (%d edges)", max_nodes, len(best)
        )
    return np.array(sorted(best), np.int64), exact


def _greedy_clique(adj: np.ndarray, deg: np.ndarray) -> list[int]:
    """A large clique: from each of the 10 highest-degree vertices, add the candidate with most
    neighbours among the remaining candidates until none is left; keep the largest."""
    best: list[int] = []
    for v in np.argsort(-deg, kind="stable")[:10]:
        members = [int(v)]
        cand = adj[v].copy()
        while cand.any():
            idx = np.flatnonzero(cand)
            w = int(idx[np.argmax(adj[np.ix_(idx, idx)].sum(1))])
            members.append(w)
            cand &= adj[w]
            cand[w] = False
        if len(members) > len(best):
            best = members
    return best


__all__ = [
    "adjoint",
    "chi2_quantile",
    "cycle_distances",
    "evidence_counts",
    "max_clique",
    "odometry_distances",
    "pairwise_distances",
    "temporal_support",
]
