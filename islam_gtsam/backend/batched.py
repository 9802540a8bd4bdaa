"""Vectorized evaluation of the custom PVGO terms (C_txv, and C_dv for imu_frame 'graph') for the
Python-driven LM.

A CustomFactor calls into Python once per factor and linearization (about 30-100 us each on these
machines, growing with the Values), while the same residuals and Jacobians for ALL pairs cost a few
numpy operations on [M, 3] arrays plus one JacobianFactor per factor (about 10 us). The LM therefore
optimizes `PVGOObjective` = the graph of built-in factors (C++) + these batched terms; the
CustomFactor graph of build_graph stays the reference (tests check both give the same error and the
same linear system to 1e-9) and is what iSAM2 uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.pvgo import V, X
from islam_gtsam.backend.graph import FactorIndex, ImuConstants
from islam_gtsam.backend.problem import PVGOProblem

CUSTOM_KINDS = {"graph": ("tv", "dv"), "dead_reckoning": ("tv",)}


def _hat_batch(w: np.ndarray) -> np.ndarray:
    """[M, 3] -> [M, 3, 3] skew matrices."""
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


@dataclass
class _Terms:
    """One kind's factors: pairs k [M] (frames k, k+1), whitening W [M, 3, 3], and the gtsam keys
    of the three Jacobian blocks per factor (tv: X_k, X_k+1, V_k; dv: X_k, V_k, V_k+1)."""

    kind: str
    k: np.ndarray
    W: np.ndarray
    keys: list[tuple[int, int, int]]


class BatchedImuTerms:
    """C_txv (and C_dv for imu_frame 'graph') of the slots of `index`, evaluated with numpy."""

    def __init__(self, problem: PVGOProblem, imu_frame: str, consts: ImuConstants, index: FactorIndex,
                 frames: np.ndarray):
        self.imu_frame = imu_frame
        self.frames = np.asarray(frames, dtype=np.int64)  # sorted frames present in the Values
        self.dt = np.asarray(problem.dt_s, dtype=np.float64)
        self.g = np.asarray(problem.gravity_world, dtype=np.float64)
        self.dp_body = np.asarray(problem.dp_imu, dtype=np.float64)
        self.dv_body = np.asarray(problem.dv_imu, dtype=np.float64)
        self.dp_world = consts.dp_world
        self.terms: list[_Terms] = []
        w_cache: dict[int, np.ndarray] = {}
        for kind in CUSTOM_KINDS[imu_frame]:
            slots = index.slots(kind)
            if slots.size == 0:
                continue
            ks = np.array([index.measurement[s] for s in slots], dtype=np.int64)
            W = np.empty((slots.size, 3, 3))
            for n, s in enumerate(slots):
                model = index.models[s]
                key = id(model)
                if key not in w_cache:  # isotropic models are shared: whiten once
                    w_cache[key] = np.asarray(model.Whiten(np.eye(3)), dtype=np.float64)
                W[n] = w_cache[key]
            if kind == "tv":
                keys = [(X(int(k)), X(int(k) + 1), V(int(k))) for k in ks]
            else:
                keys = [(X(int(k)), V(int(k)), V(int(k) + 1)) for k in ks]
            self.terms.append(_Terms(kind, ks, W, keys))

    def _states(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R [F, 3, 3], t [F, 3], v [F, 3]) in the order of self.frames."""
        P = gtsam.utilities.extractPose3(values)  # [F, 12]: rows of R, then t, in key order
        v = gtsam.utilities.extractPoint3(values)
        if P.shape[0] != self.frames.size or v.shape[0] != self.frames.size:
            raise ValueError(f"Values hold {P.shape[0]} poses / {v.shape[0]} velocities, expected {self.frames.size}")
        return P[:, :9].reshape(-1, 3, 3), P[:, 9:], v

    def _rows(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.searchsorted(self.frames, k)
        return i, i + 1

    def residuals(self, values: gtsam.Values, jacobians: bool = False) -> list[tuple]:
        """Per kind (terms, whitened r [M, 3], and if asked the whitened Jacobian blocks 3 x [M, 3, d])."""
        R, t, v = self._states(values)
        out = []
        for term in self.terms:
            i, j = self._rows(term.k)
            rw, blocks = evaluate_terms(self, term.kind, term.k, term.W, R, t, v, i, j, jacobians)
            out.append((term, rw, blocks))
        return out

    def error(self, values: gtsam.Values) -> float:
        """0.5 * sum of squared whitened residuals (what the CustomFactors' graph.error adds)."""
        return 0.5 * sum(float(np.sum(rw * rw)) for _, rw, _ in self.residuals(values))

    def add_linear(self, gfg: gtsam.GaussianFactorGraph, values: gtsam.Values) -> None:
        """Append one whitened JacobianFactor per term: min |A delta - b|^2 with b = -r_w."""
        unit = gtsam.noiseModel.Unit.Create(3)
        add = gfg.add
        for term, rw, (A1, A2, A3) in self.residuals(values, jacobians=True):
            b = -rw
            for n, (k1, k2, k3) in enumerate(term.keys):
                add(k1, A1[n], k2, A2[n], k3, A3[n], b[n], unit)


def evaluate_terms(consts: "BatchedImuTerms | TermConstants", kind: str, k: np.ndarray, W: np.ndarray,
                   R: np.ndarray, t: np.ndarray, v: np.ndarray, i: np.ndarray, j: np.ndarray,
                   jacobians: bool) -> tuple[np.ndarray, tuple | None]:
    """Whitened residuals [M, 3] of the `kind` terms of pairs k at states (R [F, 3, 3], t [F, 3],
    v [F, 3]), rows i (frame k) and j (frame k+1); with `jacobians`, also the whitened Jacobian
    blocks (tv: X_k [M, 3, 6], X_k+1 [M, 3, 6], V_k [M, 3, 3]; dv: X_k, V_k, V_k+1)."""
    dt = consts.dt[k][:, None]
    Ri = R[i]
    if kind == "tv":
        if consts.imu_frame == "graph":
            Rdp = np.einsum("kab,kb->ka", Ri, consts.dp_body[k])
            pred = Rdp + 0.5 * dt * dt * consts.g
        else:
            pred = consts.dp_world[k]
        r = (t[j] - t[i]) - (v[i] * dt + pred)
    else:
        Rdv = np.einsum("kab,kb->ka", Ri, consts.dv_body[k])
        r = (Rdv + dt * consts.g) - (v[j] - v[i])
    rw = np.einsum("kab,kb->ka", W, r)
    if not jacobians:
        return rw, None
    m = k.size
    Hi = np.zeros((m, 3, 6))
    if kind == "tv":
        if consts.imu_frame == "graph":
            # d(R_i Exp(w) dp)/dw = -[R_i dp]x R_i, and r carries -R_i dp.
            Hi[:, :, :3] = _hat_batch(Rdp) @ Ri
        Hi[:, :, 3:] = -Ri
        Hj = np.zeros((m, 3, 6))
        Hj[:, :, 3:] = R[j]
        Hv = -dt[:, :, None] * np.eye(3)
        return rw, (W @ Hi, W @ Hj, W @ Hv)
    Hi[:, :, :3] = -_hat_batch(Rdv) @ Ri
    return rw, (W @ Hi, W, -W)


@dataclass
class TermConstants:
    """The per-pair constants evaluate_terms reads (BatchedImuTerms carries the same fields)."""

    imu_frame: str
    dt: np.ndarray
    g: np.ndarray
    dp_body: np.ndarray
    dv_body: np.ndarray
    dp_world: np.ndarray

    @classmethod
    def of(cls, problem: PVGOProblem, imu_frame: str, consts: ImuConstants) -> "TermConstants":
        return cls(imu_frame, np.asarray(problem.dt_s, dtype=np.float64),
                   np.asarray(problem.gravity_world, dtype=np.float64),
                   np.asarray(problem.dp_imu, dtype=np.float64), np.asarray(problem.dv_imu, dtype=np.float64),
                   consts.dp_world)


class GraphObjective:
    """The LM objective of a plain factor graph."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph):
        self.graph = graph

    def error(self, values: gtsam.Values) -> float:
        return self.graph.error(values)

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        return self.graph.linearize(values)


class PVGOObjective:
    """Built-in factors of a PVGO graph (C++) + its custom terms evaluated in batch (same cost)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, index: FactorIndex, problem: PVGOProblem,
                 imu_frame: str, consts: ImuConstants, frames: np.ndarray):
        custom = set(CUSTOM_KINDS[imu_frame])
        self.builtin = gtsam.NonlinearFactorGraph()
        for slot, kind in enumerate(index.kinds):
            if kind not in custom:
                self.builtin.add(graph.at(slot))
        self.batched = BatchedImuTerms(problem, imu_frame, consts, index, frames)
        self.graph = graph

    def error(self, values: gtsam.Values) -> float:
        return self.builtin.error(values) + self.batched.error(values)

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        gfg = self.builtin.linearize(values)
        self.batched.add_linear(gfg, values)
        return gfg


def batched_costs(num_pairs: int = 2000, repeats: int = 3) -> dict[str, tuple[float, float]]:
    """Per-factor cost (us) of the batched custom terms: (add_linear, error) / number of terms,
    on an N-pair PVGO, for each imu_frame. Compare with factors.timing.factor_costs."""
    import time

    from islam_gtsam.backend.graph import build_graph, imu_constants
    from islam_gtsam.config import BackendConfig

    m = num_pairs
    T_vo = np.tile(np.eye(4), (m, 1, 1))
    T_vo[:, 0, 3] = 0.1
    problem = PVGOProblem(dt_s=np.full(m, 0.1), T_vo=T_vo, dR_imu=np.tile(np.eye(3), (m, 1, 1)),
                          dp_imu=np.full((m, 3), 0.01), dv_imu=np.full((m, 3), 0.02), v_world0=np.zeros(3))
    out = {}
    for imu_frame in ("dead_reckoning", "graph"):
        graph, values, index = build_graph(problem, BackendConfig(imu_frame=imu_frame))
        objective = PVGOObjective(graph, index, problem, imu_frame, imu_constants(problem), np.arange(m + 1))
        terms = objective.batched
        count = sum(t.k.size for t in terms.terms)

        def best(fn):
            times = []
            for _ in range(repeats):
                t = time.process_time()
                fn()
                times.append(time.process_time() - t)
            return 1e6 * min(times) / count

        lin = best(lambda: terms.add_linear(gtsam.GaussianFactorGraph(), values))
        err = best(lambda: terms.error(values))
        out[f"{'+'.join(CUSTOM_KINDS[imu_frame])} {imu_frame} (batched numpy)"] = (lin, err)
    return out
