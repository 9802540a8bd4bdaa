"""Vectorized evaluation of the custom PVGO terms (C_txv, C_dv for imu_frame 'graph', and with bias
states all three IMU constraints) for the Python-driven LM.

A CustomFactor calls into Python once per factor and linearization (about 30-100 us each on these
machines, growing with the Values), while the same residuals and Jacobians for ALL pairs cost a few
numpy operations on [M, 3] arrays (the kernels of factors/kernels.py, the ones the CustomFactors
call with a batch of one) plus one JacobianFactor per factor (about 10 us). The LM therefore
optimizes `PVGOObjective` = the graph of built-in factors (C++) + these batched terms; the
CustomFactor graph of build_graph stays the reference (tests check both give the same error and the
same linear system to 1e-9).

Terms with four keys (C_txv and C_dv with a bias key) cannot be added as a JacobianFactor from
Python (its constructors stop at three keys): they are linearized through persistent CustomFactors
whose body only hands back the batched whitened residual and blocks (a lookup, no arithmetic).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from factors import kernels
from factors.pvgo import B, V, X
from islam_gtsam.backend.graph import FactorIndex, ImuConstants
from islam_gtsam.backend.problem import PVGOProblem

CUSTOM_KINDS = {"graph": ("tv", "dv"), "dead_reckoning": ("tv",)}
BIAS_KINDS = ("imu_rot", "tv", "dv")


def custom_kinds(imu_frame: str, has_bias: bool) -> tuple[str, ...]:
    """The kinds a graph builds as CustomFactors (the rest are built-in)."""
    return BIAS_KINDS if has_bias else CUSTOM_KINDS[imu_frame]


def term_keys(kind: str, k: int, has_bias: bool) -> tuple[int, ...]:
    """gtsam keys of the Jacobian blocks of one term, in the kernel's block order."""
    if kind == "tv":
        keys = (X(k), X(k + 1), V(k))
    elif kind == "dv":
        keys = (X(k), V(k), V(k + 1))
    else:  # imu_rot (custom only with a bias)
        keys = (X(k), X(k + 1))
    return keys + ((B(k),) if has_bias else ())


@dataclass
class TermConstants:
    """The per-pair constants evaluate_terms reads.

    Attributes: imu_frame; dt [N-1]; g [3]; dR [N-1, 3, 3]; dp_body, dv_body [N-1, 3];
    R_dr [N, 3, 3] dead-reckoned orientation (the R_ref of imu_frame 'dead_reckoning');
    bias_jac [N-1, 9, 6] or None (no bias states).
    """

    imu_frame: str
    dt: np.ndarray
    g: np.ndarray
    dR: np.ndarray
    dp_body: np.ndarray
    dv_body: np.ndarray
    R_dr: np.ndarray
    bias_jac: np.ndarray | None

    @property
    def has_bias(self) -> bool:
        return self.bias_jac is not None

    @classmethod
    def of(cls, problem: PVGOProblem, imu_frame: str, consts: ImuConstants, has_bias: bool = False) -> "TermConstants":
        return cls(
            imu_frame,
            np.asarray(problem.dt_s, dtype=np.float64),
            np.asarray(problem.gravity_world, dtype=np.float64),
            np.asarray(problem.dR_imu, dtype=np.float64),
            np.asarray(problem.dp_imu, dtype=np.float64),
            np.asarray(problem.dv_imu, dtype=np.float64),
            consts.R_world_body_dr,
            np.asarray(problem.bias_jac, dtype=np.float64) if has_bias else None,
        )


def evaluate_terms(
    consts: TermConstants,
    kind: str,
    k: np.ndarray,
    W: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    jacobians: bool,
    b: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple | None]:
    """Whitened residuals [M, 3] of the `kind` terms of pairs k at states (R [F, 3, 3], t [F, 3],
    v [F, 3], biases b [F, 6] when consts.has_bias), rows i (frame k) and j (frame k+1); with
    `jacobians`, also the whitened Jacobian blocks in the order of term_keys."""
    dt = consts.dt[k]
    R_ref = None if consts.imu_frame == "graph" else consts.R_dr[k]
    J = consts.bias_jac[k] if consts.has_bias else None
    db = b[i] if consts.has_bias else None
    if kind == "tv":
        out = kernels.tv(R[i], t[i], R[j], t[j], v[i], dt, consts.dp_body[k], consts.g, R_ref, J, db, jacobians)
    elif kind == "dv":
        out = kernels.dv(R[i], v[i], v[j], dt, consts.dv_body[k], consts.g, R_ref, J, db, jacobians)
    elif kind == "imu_rot":
        out = kernels.imu_rot(R[i], R[j], consts.dR[k], J, db, jacobians)
    else:
        raise ValueError(f"no batched kernel for kind '{kind}'")
    if not jacobians:
        return np.einsum("kab,kb->ka", W, out), None
    r, blocks = out
    rw = np.einsum("kab,kb->ka", W, r)
    return rw, tuple(W @ H for H in blocks if H is not None)


@dataclass
class _Terms:
    """One kind's factors: pairs k [M] (frames k, k+1), whitening W [M, 3, 3], and the gtsam keys
    of the Jacobian blocks per factor (term_keys)."""

    kind: str
    k: np.ndarray
    W: np.ndarray
    keys: list[tuple[int, ...]]


def _lookup_error(
    buf: dict, kind: str, n: int, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None
) -> np.ndarray:
    """Body of a four-key term's linearization proxy: the batched whitened residual and blocks."""
    if jacobians is not None:
        for m, H in enumerate(buf[kind][1]):
            jacobians[m] = H[n]
    return buf[kind][0][n]


class BatchedImuTerms:
    """The custom IMU terms of the slots of `index`, evaluated with the kernels in batch."""

    def __init__(
        self, problem: PVGOProblem, imu_frame: str, consts: ImuConstants, index: FactorIndex, frames: np.ndarray
    ):
        self.imu_frame = imu_frame
        self.has_bias = bool(index.has_bias)
        self.frames = np.asarray(frames, dtype=np.int64)  # sorted frames present in the Values
        self.consts = TermConstants.of(problem, imu_frame, consts, self.has_bias)
        self.terms: list[_Terms] = []
        self._buf: dict[str, tuple] = {}
        self._proxy = gtsam.NonlinearFactorGraph()
        w_cache: dict[int, np.ndarray] = {}
        for kind in custom_kinds(imu_frame, self.has_bias):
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
            keys = [term_keys(kind, int(k), self.has_bias) for k in ks]
            self.terms.append(_Terms(kind, ks, W, keys))
        self._proxied = False  # the lookup proxies are built on the first add_linear (error() needs none)

    def _build_proxies(self) -> None:
        unit = gtsam.noiseModel.Unit.Create(3)
        for term in self.terms:
            if len(term.keys[0]) > 3:
                for n, kk in enumerate(term.keys):
                    self._proxy.add(gtsam.CustomFactor(unit, list(kk), partial(_lookup_error, self._buf, term.kind, n)))
        self._proxied = True

    def _states(self, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(R [F, 3, 3], t [F, 3], v [F, 3], b [F, 6] or None) in the order of self.frames."""
        P = gtsam.utilities.extractPose3(values)  # [F, 12]: rows of R, then t, in key order
        v = gtsam.utilities.extractPoint3(values)
        if P.shape[0] != self.frames.size or v.shape[0] != self.frames.size:
            raise ValueError(f"Values hold {P.shape[0]} poses / {v.shape[0]} velocities, expected {self.frames.size}")
        b = None
        if self.has_bias:
            b = np.stack([values.atConstantBias(B(int(k))).vector() for k in self.frames])
        return P[:, :9].reshape(-1, 3, 3), P[:, 9:], v, b

    def _rows(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.searchsorted(self.frames, k)
        return i, i + 1

    def residuals(self, values: gtsam.Values, jacobians: bool = False) -> list[tuple]:
        """Per kind (terms, whitened r [M, 3], and if asked the whitened Jacobian blocks)."""
        R, t, v, b = self._states(values)
        out = []
        for term in self.terms:
            i, j = self._rows(term.k)
            rw, blocks = evaluate_terms(self.consts, term.kind, term.k, term.W, R, t, v, i, j, jacobians, b)
            out.append((term, rw, blocks))
        return out

    def error(self, values: gtsam.Values) -> float:
        """0.5 * sum of squared whitened residuals (what the CustomFactors' graph.error adds)."""
        return 0.5 * sum(float(np.sum(rw * rw)) for _, rw, _ in self.residuals(values))

    def add_linear(self, gfg: gtsam.GaussianFactorGraph, values: gtsam.Values) -> None:
        """Append one whitened JacobianFactor per term: min |A delta - b|^2 with b = -r_w."""
        unit = gtsam.noiseModel.Unit.Create(3)
        add = gfg.add
        proxied = False
        if not self._proxied:
            self._build_proxies()
        for term, rw, blocks in self.residuals(values, jacobians=True):
            if len(blocks) > 3:
                self._buf[term.kind] = (rw, blocks)
                proxied = True
                continue
            b = -rw
            if len(blocks) == 3:
                A1, A2, A3 = blocks
                for n, (k1, k2, k3) in enumerate(term.keys):
                    add(k1, A1[n], k2, A2[n], k3, A3[n], b[n], unit)
            else:
                A1, A2 = blocks
                for n, (k1, k2) in enumerate(term.keys):
                    add(k1, A1[n], k2, A2[n], b[n], unit)
        if proxied:
            gfg.push_back(self._proxy.linearize(values))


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

    def __init__(
        self,
        graph: gtsam.NonlinearFactorGraph,
        index: FactorIndex,
        problem: PVGOProblem,
        imu_frame: str,
        consts: ImuConstants,
        frames: np.ndarray,
    ):
        custom = set(custom_kinds(imu_frame, index.has_bias))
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
    on an N-pair PVGO, for each imu_frame (and with bias states). Compare with factors.timing.factor_costs."""
    import dataclasses
    import time

    from islam_gtsam.backend.graph import build_graph, imu_constants
    from islam_gtsam.config import BackendConfig

    m = num_pairs
    T_vo = np.tile(np.eye(4), (m, 1, 1))
    T_vo[:, 0, 3] = 0.1
    problem = PVGOProblem(
        dt_s=np.full(m, 0.1),
        T_vo=T_vo,
        dR_imu=np.tile(np.eye(3), (m, 1, 1)),
        dp_imu=np.full((m, 3), 0.01),
        dv_imu=np.full((m, 3), 0.02),
        v_world0=np.zeros(3),
    )
    biased = dataclasses.replace(problem, bias_jac=np.tile(np.eye(9, 6) * -0.1, (m, 1, 1)))
    out = {}
    for imu_frame, prob, mode in (
        ("dead_reckoning", problem, "none"),
        ("graph", problem, "none"),
        ("graph", biased, "estimate"),
    ):
        graph, values, index = build_graph(prob, BackendConfig(imu_frame=imu_frame, imu_bias=mode))
        objective = PVGOObjective(graph, index, prob, imu_frame, imu_constants(prob), np.arange(m + 1))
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
        kinds = custom_kinds(imu_frame, index.has_bias)
        label = f"{'+'.join(kinds)} {imu_frame}{' + bias' if index.has_bias else ''} (batched numpy)"
        out[label] = (lin, err)
    return out
