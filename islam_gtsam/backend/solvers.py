"""PVGO solvers: batch LM driven from Python, iSAM2 (one update per frame), chained windows.

Why LM is driven from Python (DESIGN.md section 7): GTSAM's own LevenbergMarquardtOptimizer
hands its C++-owned Values to every CustomFactor callback by copy, so each callback grows
with the graph. Here the Values is Python-owned; each iteration is graph.linearize ->
add damping sqrt(lambda) I per variable -> sparse multifrontal elimination (COLAMD order,
computed once) -> retract -> accept if the cost drops, lambda 10x down on success and 10x up on a
rejected step (GTSAM's schedule). A damped system that cannot be factorized is a rejected step.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from factors import pvgo
from factors.pvgo import B, V, X
from islam_gtsam.backend import graph as G
from islam_gtsam.backend.batched import GraphObjective, PVGOObjective
from islam_gtsam.backend.problem import PVGOProblem, PVGOResult, frame_bias_hat
from islam_gtsam.backend.validate import check_graph, validate_problem
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- Levenberg-Marquardt
@dataclass(frozen=True)
class LMParams:
    """Stopping and damping parameters of `levenberg_marquardt`.

    Damping `schedule` 'gtsam' (default) is GTSAM's LevenbergMarquardtOptimizer with its default
    `useFixedLambdaFactor`: lambda / lambda_factor after an accepted step, lambda * lambda_factor
    after a rejected one. 'nielsen' is Nielsen's gain-ratio rule (lambda * max(1/3, 1 - (2 rho - 1)^3)
    on acceptance, doubling factor on rejection), the schedule of the first back-end: at 4541
    frames it took 13 iterations where 'gtsam' with lambda_initial 1e-9 takes 5 (docs/backend_gtsam.md).
    A step is rejected when its cost does not drop, when it is not finite, when its gain ratio is
    below min_model_fidelity ('gtsam'), or when the damped linear system cannot be factorized
    (GTSAM's IndeterminantLinearSystem): LM then raises lambda and tries again, up to lambda_max /
    max_rejections, and never raises. After qr_after_failures failed Cholesky factorizations in
    one iteration the same lambda is tried with QR elimination, used from then on if it succeeds.
    When no step lowers the cost the run has converged if the gradient is zero to rounding, or if the
    undamped Gauss-Newton step of the last linearization predicts a relative decrease below
    certificate_tolerance (scale-free: with stiff factors, e.g. IMU weights of 1e4, the gradient at a
    minimum is at rounding level far above an absolute threshold).
    """

    max_iterations: int = 50
    relative_tolerance: float = 1e-8
    absolute_tolerance: float = 1e-12
    lambda_initial: float = 1e-9
    lambda_factor: float = 10.0
    lambda_min: float = 1e-15
    lambda_max: float = 1e10
    max_rejections: int = 30
    min_model_fidelity: float = 1e-3
    qr_after_failures: int = 3
    schedule: Literal["gtsam", "nielsen"] = "gtsam"
    certificate_tolerance: float = 1e-6


@dataclass
class LMStats:
    """How one LM run went."""

    iterations: int = 0
    converged: bool = False
    error_initial: float = math.nan
    error_final: float = math.nan
    lambda_final: float = math.nan
    reason: str = ""
    errors: list[float] = field(default_factory=list)
    rejected_steps: int = 0
    failed_factorizations: int = 0
    qr: bool = False  # switched from Cholesky to QR elimination after a failed factorization
    linearize_s: float = 0.0
    solve_s: float = 0.0
    error_s: float = 0.0


def lm_params_from(cfg: BackendConfig) -> LMParams:
    return LMParams(
        max_iterations=cfg.max_iterations,
        relative_tolerance=cfg.relative_tolerance,
        lambda_initial=cfg.lm_lambda_initial,
        lambda_factor=cfg.lm_lambda_factor,
    )


class _Damping:
    """sqrt(lambda) I_d priors on every variable (the LM term lambda |delta|^2).

    The identity blocks and zero right-hand sides are shared and lambda enters through one shared
    isotropic noise model per dimension. With the fixed-factor schedule lambda lives on a grid
    (lambda_initial * factor^n), so the few most recent damping graphs are kept and a retried or
    revisited lambda costs nothing.
    """

    def __init__(self, dims: list[tuple[int, int]], keep: int = 4):
        self.dims = dims
        self._eye = {d: np.eye(d) for _, d in dims}
        self._zero = {d: np.zeros(d) for _, d in dims}
        self._cache: dict[float, gtsam.GaussianFactorGraph] = {}
        self._keep = keep

    def graph(self, lam: float) -> gtsam.GaussianFactorGraph:
        if lam in self._cache:
            return self._cache[lam]
        models = {d: gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / math.sqrt(lam)) for d in self._eye}
        damp = gtsam.GaussianFactorGraph()
        eye, zero = self._eye, self._zero
        for key, d in self.dims:
            damp.add(key, eye[d], zero[d], models[d])
        if len(self._cache) >= self._keep:
            self._cache.pop(next(iter(self._cache)))
        self._cache[lam] = damp
        return damp


def exception_summary(exc: BaseException) -> str:
    """The first sentence of an exception's message on one line (GTSAM's messages start with a
    newline and wrap: 'Indeterminate linear system detected while working near variable
    8646911284551352321 (Symbol: x1).'), or the exception's type name when it has no message."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    text = " ".join(lines)
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    params: LMParams = LMParams(),
    check: bool = True,
    objective: GraphObjective | PVGOObjective | None = None,
) -> tuple[gtsam.Values, LMStats]:
    """Minimize graph.error over `values` (not modified); returns (optimized Values, stats).

    Any graph works (PVGO, pose graphs, a GNC-reweighted graph). `check` runs
    validate.check_graph first. `objective` (default: the graph itself) supplies error() and
    linearize(); PVGOObjective evaluates the same cost with the custom terms batched; any object
    with those two methods over the same variables works. The COLAMD ordering comes from `graph`.

    Never raises on a graph whose initial cost is finite: a step whose damped system cannot be
    factorized, or whose cost is not finite or not lower, is rejected and lambda raised. When no
    lambda up to params.lambda_max gives a decrease, the run stops: converged if the gradient is
    zero to rounding (a minimum), else converged=False with the reason logged.
    """
    if check:
        check_graph(graph, values)
    objective = objective or GraphObjective(graph)
    stats = LMStats()
    ordering = graph.orderingCOLAMD()
    zero = values.zeroVectors()
    damping = _Damping([(key, int(zero.at(key).shape[0])) for key in values.keys()])
    t = time.perf_counter()
    error = objective.error(values)
    stats.error_s += time.perf_counter() - t
    stats.error_initial = error
    stats.errors.append(error)
    if not math.isfinite(error):
        raise IslamError(f"the initial cost is {error}; the initial values or measurements are not finite")
    lam, nu = float(params.lambda_initial), 2.0
    eliminate = None  # GTSAM's default EliminatePreferCholesky (not exposed to Python), or EliminateQR
    factor = float(params.lambda_factor)
    for it in range(params.max_iterations):
        stats.iterations = it + 1
        t = time.perf_counter()
        gfg = objective.linearize(values)
        # The linear model's own cost at delta = 0 (below the nonlinear cost for robust kernels).
        linear_error0 = gfg.error(zero)
        stats.linearize_s += time.perf_counter() - t
        accepted, last_failure, failures_here = False, "", 0
        for _ in range(params.max_rejections):
            t = time.perf_counter()
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(gfg)
            damped.push_back(damping.graph(lam))
            delta = None
            try:
                delta = damped.optimize(ordering) if eliminate is None else damped.optimize(ordering, eliminate)
            except RuntimeError as exc:  # IndeterminantLinearSystem: too little damping for this system
                stats.failed_factorizations += 1
                last_failure = exception_summary(exc)
                failures_here += 1
                if eliminate is None and failures_here >= params.qr_after_failures:
                    # Cholesky of J^T J squares J's condition number; QR on J does not. An ill-conditioned
                    # (not singular) system, e.g. loop edges 1e6 x stiffer than the velocity terms, then
                    # solves at the same lambda; the rest of this run uses QR (about 2.4x slower per solve
                    # on the hover graph of tests/backend/test_solvers.py, so not the first resort).
                    try:
                        delta = damped.optimize(ordering, gtsam.EliminateQR)
                        eliminate = gtsam.EliminateQR
                        stats.qr = True
                        log.info(
                            "LM iteration %d: Cholesky failed at lambda %.1e (%s); using QR elimination",
                            it + 1,
                            lam,
                            last_failure,
                        )
                    except RuntimeError as exc_qr:
                        last_failure = exception_summary(exc_qr)
                if delta is None:
                    log.debug(
                        "LM iteration %d: damped system not factorizable at lambda %.1e (%s); raising lambda",
                        it + 1,
                        lam,
                        last_failure,
                    )
            if delta is None:
                stats.solve_s += time.perf_counter() - t
            else:
                # Predicted decrease of the undamped linear model (Gauss-Newton model of the cost).
                predicted = linear_error0 - gfg.error(delta)
                stats.solve_s += time.perf_counter() - t
                t = time.perf_counter()
                candidate = values.retract(delta)
                new_error = objective.error(candidate)
                stats.error_s += time.perf_counter() - t
                actual = error - new_error
                if math.isfinite(new_error) and actual > 0:
                    rho = actual / predicted if predicted > 0 else 1.0
                    if params.schedule == "nielsen":
                        lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), params.lambda_min)
                        nu, accepted = 2.0, True
                    elif rho > params.min_model_fidelity:
                        lam, accepted = max(lam / factor, params.lambda_min), True
                    if accepted:
                        break
            stats.rejected_steps += 1
            if params.schedule == "nielsen":
                lam *= nu
                nu *= 2.0
            else:
                lam *= factor
            if lam > params.lambda_max:
                break
        if not accepted:
            # No step lowers the cost: a minimum to machine precision if the gradient is tiny.
            grad = np.abs(gfg.gradientAtZero().vector()).max(initial=0.0)
            stats.converged = bool(math.isfinite(grad) and grad <= 1e-6 * max(1.0, error))
            stats.reason = f"no decrease possible (lambda {lam:.1e}, max |gradient| {grad:.2e})"
            if not stats.converged:
                gn = _gauss_newton_prediction(gfg, ordering, eliminate, linear_error0) / max(error, 1.0)
                stats.converged = bool(gn < params.certificate_tolerance)
                stats.reason += f"; a Gauss-Newton step predicts a relative decrease of {gn:.1e}"
            if last_failure:
                stats.reason += f"; last factorization failure: {last_failure}"
            if not stats.converged:
                log.warning("LM stopped at iteration %d without converging: %s", it + 1, stats.reason)
            break
        values = candidate
        stats.errors.append(new_error)
        rel = actual / max(error, 1e-300)
        error = new_error
        if rel < params.relative_tolerance or actual < params.absolute_tolerance:
            stats.converged = True
            stats.reason = f"relative decrease {rel:.2e} below tolerance"
            break
    else:
        stats.reason = f"stopped at max_iterations={params.max_iterations}"
    stats.error_final = error
    stats.lambda_final = lam
    return values, stats


def _gauss_newton_prediction(gfg: gtsam.GaussianFactorGraph, ordering, eliminate, linear_error0: float) -> float:
    """Decrease of the linear model's cost that the undamped Gauss-Newton step predicts (inf when the
    system cannot be factorized)."""
    try:
        delta = gfg.optimize(ordering) if eliminate is None else gfg.optimize(ordering, eliminate)
    except RuntimeError:
        try:
            delta = gfg.optimize(ordering, gtsam.EliminateQR)
        except RuntimeError:
            return math.inf
    return max(0.0, linear_error0 - gfg.error(delta))


# ---------------------------------------------------------------- results
def _result(
    problem: PVGOProblem,
    cfg: BackendConfig,
    graph: gtsam.NonlinearFactorGraph,
    index: G.FactorIndex,
    values: gtsam.Values,
    cost_initial: float,
    iterations: int,
    converged: bool,
    t0: float,
    solver: str,
    info: dict,
) -> PVGOResult:
    sums = _residual_sums(graph, index, problem, cfg, values)
    return G.result_from_values(
        problem,
        values,
        index.has_bias,
        sums,
        sum(sums.values()),
        cost_initial,
        iterations,
        converged,
        t0,
        solver,
        info,
        f"{solver} solve",
        log,
    )


def _residual_sums(
    graph: gtsam.NonlinearFactorGraph,
    index: G.FactorIndex,
    problem: PVGOProblem,
    cfg: BackendConfig,
    values: gtsam.Values,
) -> dict[str, float]:
    """index.residual_sums, with the custom IMU terms evaluated in batch (the same numbers; one Python
    callback per custom factor would cost ~0.1-0.3 ms each)."""
    from islam_gtsam.backend.batched import BatchedImuTerms, custom_kinds

    custom = set(custom_kinds(cfg.imu_frame, index.has_bias))
    sums = dict.fromkeys(G.KINDS, 0.0)
    for slot, kind in enumerate(index.kinds):
        if kind not in custom:
            sums[kind] += 2.0 * graph.at(slot).error(values)
    frames = np.arange(problem.num_frames)
    terms = BatchedImuTerms(problem, cfg.imu_frame, G.imu_constants(problem), index, frames)
    for term, rw, _ in terms.residuals(values):
        sums[term.kind] += float(np.sum(rw * rw))
    return sums


def gaussian_vo_start(problem: PVGOProblem, cfg: BackendConfig, values: gtsam.Values) -> tuple[gtsam.Values, int]:
    """Where a solve with a robust C_VO kernel (backend.vo_robust) starts: the optimum of the same graph with
    Gaussian C_VO edges, from `values`; (that optimum, its LM iterations). `values` itself when vo_robust is
    'none'. A redescending kernel (Cauchy) started at the chained VO converges slowly (EuRoC-like MH_04 60 s:
    100 LM iterations without converging, docs/fusion.md); from the Gaussian optimum the IMU has already
    pulled the trajectory where the outlier pairs stand out."""
    if cfg.vo_robust == "none":
        return values, 0
    plain = dataclasses.replace(cfg, vo_robust="none")
    graph, _, index = G.build_graph(problem, plain, validate=False)
    objective = PVGOObjective(
        graph, index, problem, plain.imu_frame, G.imu_constants(problem), np.arange(problem.num_frames)
    )
    optimized, stats = levenberg_marquardt(graph, values, lm_params_from(plain), check=False, objective=objective)
    log.info("robust C_VO (%s): Gaussian start in %d LM iterations", cfg.vo_robust, stats.iterations)
    return optimized, stats.iterations


def solve_lm(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Batch LM over the whole trajectory (GTSAM's own LM on the native graph with backend.formulation
    'native', backend/native.py)."""
    from islam_gtsam.backend import native

    if native.use_native(cfg, "lm"):
        return native.solve_lm_native(problem, cfg)
    t0 = time.perf_counter()
    graph, values, index = G.build_graph(problem, cfg)
    t_build = time.perf_counter() - t0
    objective = PVGOObjective(
        graph, index, problem, cfg.imu_frame, G.imu_constants(problem), np.arange(problem.num_frames)
    )
    values, start_iterations = gaussian_vo_start(problem, cfg, values)
    optimized, stats = levenberg_marquardt(graph, values, lm_params_from(cfg), check=False, objective=objective)
    info = {
        "reason": stats.reason,
        "vo_robust_start_iterations": start_iterations,
        "build_s": t_build,
        "linearize_s": stats.linearize_s,
        "linear_solve_s": stats.solve_s,
        "error_eval_s": stats.error_s,
        "lambda_final": stats.lambda_final,
        "lm_rejected_steps": stats.rejected_steps,
        "lm_failed_factorizations": stats.failed_factorizations,
        "lm_qr": stats.qr,
        "cost_history": [2.0 * e for e in stats.errors],
    }
    return _result(
        problem,
        cfg,
        graph,
        index,
        optimized,
        2.0 * stats.error_initial,
        stats.iterations,
        stats.converged,
        t0,
        "lm",
        info,
    )


# ---------------------------------------------------------------- iSAM2
def _isam2_params(cfg: BackendConfig) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.isam2_relinearize_threshold)
    params.relinearizeSkip = cfg.isam2_relinearize_skip
    return params


class _LinearizedCustomTerms:
    """The custom PVGO terms of an iSAM2 solve, handed to iSAM2 as LinearContainerFactors that this
    class relinearizes itself, with iSAM2's own rule.

    Why: inside ISAM2 every CustomFactor callback receives a pybind copy of ISAM2's whole Values
    (DESIGN.md section 7), so each relinearization costs O(N) per factor; at 1000 frames single
    updates took seconds. A LinearContainerFactor is pure C++. Each variable has a linearization
    point for these terms (a new frame: its prediction); every `skip` updates the variables whose
    estimate moved more than `threshold` (max |tangent component|) get the estimate as their new
    point and every term touching them is relinearized there (vectorized, evaluate_terms) and swapped
    into iSAM2 (remove + add), as iSAM2 does for its own factors.
    """

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig, consts: G.ImuConstants, has_bias: bool = False):
        from islam_gtsam.backend.batched import TermConstants, custom_kinds

        self.has_bias = bool(has_bias)
        self.kinds = custom_kinds(cfg.imu_frame, self.has_bias)
        self.threshold, self.skip = cfg.isam2_relinearize_threshold, max(1, cfg.isam2_relinearize_skip)
        self.consts = TermConstants.of(problem, cfg.imu_frame, consts, self.has_bias)
        n = problem.num_frames
        self.lin_R, self.lin_t, self.lin_v = np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self.lin_b = np.zeros((n, 6))
        self.W = {kind: np.zeros((n - 1, 3, 3)) for kind in self.kinds}
        self.present = {kind: np.zeros(n - 1, dtype=bool) for kind in self.kinds}
        self.isam_index = {kind: np.full(n - 1, -1, dtype=np.int64) for kind in self.kinds}
        self._w_cache: dict[int, np.ndarray] = {}
        self.num_frames_in = 0

    def set_frame(self, k: int, T: np.ndarray, v: np.ndarray, b: np.ndarray | None = None) -> None:
        """Linearization point of a new frame k: its prediction."""
        self.lin_R[k], self.lin_t[k], self.lin_v[k] = T[:3, :3], T[:3, 3], v
        if b is not None:
            self.lin_b[k] = b
        self.num_frames_in = k + 1

    def split(
        self, new: gtsam.NonlinearFactorGraph, index: G.FactorIndex, first_slot: int
    ) -> tuple[gtsam.NonlinearFactorGraph, list[tuple[str, int]]]:
        """(built-in factors of `new`, its custom terms as (kind, pair k)); the latter are recorded."""
        keep = gtsam.NonlinearFactorGraph()
        terms = []
        for n in range(new.size()):
            slot = first_slot + n
            kind = index.kinds[slot]
            if kind in self.kinds:
                k = index.measurement[slot]
                model = index.models[slot]
                if id(model) not in self._w_cache:
                    self._w_cache[id(model)] = np.asarray(model.Whiten(np.eye(3)), dtype=np.float64)
                self.W[kind][k] = self._w_cache[id(model)]
                self.present[kind][k] = True
                terms.append((kind, k))
            else:
                keep.add(new.at(n))
        return keep, terms

    def moved_frames(self, estimate: gtsam.Values) -> np.ndarray:
        """Frames whose estimate is more than threshold from their linearization point (which moves there)."""
        n = self.num_frames_in
        P = gtsam.utilities.extractPose3(estimate)
        R, t = P[:n, :9].reshape(-1, 3, 3), P[:n, 9:]
        v = gtsam.utilities.extractPoint3(estimate)[:n]
        dR = np.swapaxes(self.lin_R[:n], 1, 2) @ R
        # Small-angle rotation vector and body-frame translation change: enough for a trigger
        # (a rotation beyond 90 degrees, trace < 1, always triggers).
        w = 0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], -1)
        dt = np.einsum("kba,kb->ka", self.lin_R[:n], t - self.lin_t[:n])
        parts = [
            np.abs(w).max(1),
            np.abs(dt).max(1),
            np.abs(v - self.lin_v[:n]).max(1),
            np.where(np.einsum("kii->k", dR) < 1.0, np.inf, 0.0),
        ]
        if self.has_bias:
            b = np.stack([estimate.atConstantBias(B(k)).vector() for k in range(n)])
            parts.append(np.abs(b - self.lin_b[:n]).max(1))
        delta = np.maximum.reduce(parts)
        moved = np.flatnonzero(delta > self.threshold)
        self.lin_R[moved], self.lin_t[moved], self.lin_v[moved] = R[moved], t[moved], v[moved]
        if self.has_bias:
            self.lin_b[moved] = b[moved]
        return moved

    def terms_touching(self, frames: np.ndarray) -> list[tuple[str, int]]:
        """Terms already in iSAM2 whose pair k has frame k or k+1 in `frames`."""
        pairs = np.unique(np.concatenate([frames, frames - 1]))
        out = []
        for kind in self.kinds:
            p = pairs[(pairs >= 0) & (pairs < self.present[kind].size)]
            out += [(kind, int(k)) for k in p[self.present[kind][p] & (self.isam_index[kind][p] >= 0)]]
        return out

    def _lin_value(self, values: gtsam.Values, key: int) -> None:
        sym = gtsam.Symbol(key)
        k = int(sym.index())
        c = chr(sym.chr())
        if c == "x":
            values.insert(key, gtsam.Pose3(gtsam.Rot3(self.lin_R[k]), self.lin_t[k].copy()))
        elif c == "v":
            values.insert(key, self.lin_v[k].copy())
        else:
            values.insert(key, gtsam.imuBias.ConstantBias(self.lin_b[k, :3].copy(), self.lin_b[k, 3:].copy()))

    def linear_factors(self, terms: list[tuple[str, int]]) -> tuple[gtsam.NonlinearFactorGraph, list]:
        """(LinearContainerFactors of `terms` at the current linearization points, their (kind, k) order)."""
        from functools import partial

        from islam_gtsam.backend.batched import _lookup_error, evaluate_terms, term_keys

        graph = gtsam.NonlinearFactorGraph()
        emitted = []
        unit = gtsam.noiseModel.Unit.Create(3)
        for kind in self.kinds:
            ks = np.array([k for kd, k in terms if kd == kind], dtype=np.int64)
            if ks.size == 0:
                continue
            rw, blocks = evaluate_terms(
                self.consts,
                kind,
                ks,
                self.W[kind][ks],
                self.lin_R,
                self.lin_t,
                self.lin_v,
                ks,
                ks + 1,
                True,
                self.lin_b if self.has_bias else None,
            )
            buf = {kind: (rw, blocks)}
            for n, k in enumerate(ks.tolist()):
                keys = term_keys(kind, k, self.has_bias)
                lin = gtsam.Values()
                for key in keys:
                    self._lin_value(lin, key)
                if len(keys) == 3:
                    jf = gtsam.JacobianFactor(
                        keys[0], blocks[0][n], keys[1], blocks[1][n], keys[2], blocks[2][n], -rw[n], unit
                    )
                else:  # four keys: no such JacobianFactor constructor in Python; linearize a lookup proxy
                    jf = gtsam.CustomFactor(unit, list(keys), partial(_lookup_error, buf, kind, n)).linearize(lin)
                graph.add(gtsam.LinearContainerFactor(jf, lin))
                emitted.append((kind, k))
        return graph, emitted

    def update(
        self,
        isam: gtsam.ISAM2,
        builtin: gtsam.NonlinearFactorGraph,
        initial: gtsam.Values,
        new_terms: list[tuple[str, int]],
        refresh: list[tuple[str, int]],
        force: bool = False,
    ) -> None:
        """One iSAM2 update: built-in factors, new custom terms and the refreshed ones (swapped in)."""
        linear, emitted = self.linear_factors(list(new_terms) + list(refresh))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(builtin)
        graph.push_back(linear)
        remove = [int(self.isam_index[kind][k]) for kind, k in refresh]
        result = isam.update(graph, initial, remove, force_relinearize=force)
        for (kind, k), idx in zip(emitted, list(result.getNewFactorsIndices())[builtin.size() :]):
            self.isam_index[kind][k] = int(idx)


WEAK_VELOCITY_SIGMA_M_S = 1e3  # only removes the rank deficiency; its pull on P* is ~1e-6 of the IMU terms


def _add_weak_velocity0(
    graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex, problem: PVGOProblem, v_guess: np.ndarray
) -> None:
    """A weak prior on V(0) for iSAM2's first updates when no velocity is known and pair 0 has no VO.

    Why: incrementally, frame 1's position and both velocities are then fixed only by C_txv and
    C_dv (6 equations, 9 unknowns) until later frames arrive, so the first update is singular.
    Batch LM sees the whole trajectory and needs no such prior.
    """
    first_vo_ok = problem.vo_valid is None or bool(problem.vo_valid[0])
    if problem.v_world0 is not None or first_vo_ok:
        return
    model = gtsam.noiseModel.Isotropic.Sigma(3, WEAK_VELOCITY_SIGMA_M_S)
    graph.add(gtsam.PriorFactorPoint3(V(0), np.asarray(v_guess, dtype=np.float64).copy(), model))
    index.append("prior", 0, 0, 1, model)
    logging.getLogger(__name__).info(
        "iSAM2: no first velocity and no first VO edge; weak prior (sigma %.0f m/s) on V(0)", WEAK_VELOCITY_SIGMA_M_S
    )


class _Isam2Run:
    """An iSAM2 instance, its custom-term bookkeeping, and the recovery from a failed update.

    A failed update (GTSAM cannot factorize the system iSAM2 eliminates, e.g. loop edges 1e6 times
    stiffer than the velocity terms make Cholesky lose positive definiteness) does not stop the solve:
    the graph of the frames so far is re-solved in batch by `levenberg_marquardt` (which rejects
    such steps and raises its damping), and a fresh iSAM2 is seeded with every factor so far,
    linearized at that solution. From the second failure on the fresh iSAM2 factorizes by QR
    (slower, but it works on J, not on J^T J, so it does not square the condition number). Only a
    re-seed that fails with QR too, a graph with a truly unconstrained variable, is an IslamError.
    """

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig, models: G.NoiseModels, has_bias: bool = False):
        self.problem, self.cfg, self.models = problem, cfg, models
        self.has_bias = bool(has_bias)
        self.qr = False
        self.recoveries: list[dict] = []
        self._start()

    def _start(self) -> None:
        params = _isam2_params(self.cfg)
        if self.qr:
            params.setFactorization("QR")
        self.isam = gtsam.ISAM2(params)
        self.terms = _LinearizedCustomTerms(self.problem, self.cfg, self.models.consts, self.has_bias)

    def update_frame(
        self,
        k: int,
        new: gtsam.NonlinearFactorGraph,
        index: G.FactorIndex,
        first_slot: int,
        T_pred: np.ndarray,
        v_pred: np.ndarray,
        full_graph: gtsam.NonlinearFactorGraph,
        init_all: list,
        b_pred: np.ndarray | None = None,
    ) -> None:
        """Add frame k (its factors `new` at graph slots first_slot...) with its prediction (and bias
        prediction b_pred [6] when the graph has bias states)."""
        terms = self.terms
        builtin, new_terms = terms.split(new, index, first_slot)
        try:
            refresh = []
            if k > 0 and k % terms.skip == 0:
                refresh = terms.terms_touching(terms.moved_frames(self.isam.calculateEstimate()))
            terms.set_frame(k, T_pred, v_pred, b_pred)
            terms.update(self.isam, builtin, _values_for_frame(k, T_pred, v_pred, b_pred), new_terms, refresh)
        except RuntimeError as exc:
            self.recover(k, exc, full_graph, index, init_all)

    def settle(
        self, estimate: gtsam.Values, full_graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex, init_all: list
    ) -> None:
        """One settling update: relinearize every term whose frames moved, at `estimate`."""
        try:
            refresh = self.terms.terms_touching(self.terms.moved_frames(estimate))
            self.terms.update(self.isam, gtsam.NonlinearFactorGraph(), gtsam.Values(), [], refresh, force=True)
        except RuntimeError as exc:
            self.recover(self.problem.num_frames - 1, exc, full_graph, index, init_all)

    def recover(
        self, k: int, exc: RuntimeError, full_graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex, init_all: list
    ) -> None:
        """Batch-solve frames 0..k, then restart iSAM2 from that solution (QR from the second failure)."""
        what = exception_summary(exc)
        frames = np.arange(k + 1)
        values = self._last_estimate(frames, init_all)
        objective = PVGOObjective(full_graph, index, self.problem, self.cfg.imu_frame, self.models.consts, frames)
        solution, stats = levenberg_marquardt(
            full_graph, values, lm_params_from(self.cfg), check=False, objective=objective
        )
        if self.recoveries:
            self.qr = True
        log.warning(
            "iSAM2 update at frame %d failed (%s); re-solved frames 0-%d in batch (LM, %d iterations, %s) "
            "and restarted iSAM2 from it%s",
            k,
            what,
            k,
            stats.iterations,
            "converged" if stats.converged else "not converged",
            " with QR factorization" if self.qr else "",
        )
        self.recoveries.append(
            {
                "frame": k,
                "error": what,
                "lm_iterations": stats.iterations,
                "lm_converged": stats.converged,
                "qr": self.qr,
            }
        )
        while True:
            self._start()
            try:
                self._seed(full_graph, index, solution, k)
                return
            except RuntimeError as exc2:
                if self.qr:
                    raise IslamError(
                        f"iSAM2 cannot factorize the graph of frames 0-{k} even with QR after a batch "
                        f"re-solve ({exception_summary(exc2)}); a variable is unconstrained: check "
                        "priors, zero weights and vo_valid flags"
                    ) from None
                self.qr = True
                log.warning(
                    "iSAM2 restart at frame %d failed (%s); restarting with QR factorization",
                    k,
                    exception_summary(exc2),
                )

    def _seed(
        self, full_graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex, solution: gtsam.Values, k: int
    ) -> None:
        """Every factor so far in one update, custom terms linearized at `solution`."""
        T, v = G.extract_states(solution, range(k + 1))
        b = G.extract_biases(solution, range(k + 1)) if self.has_bias else None
        for f in range(k + 1):
            self.terms.set_frame(f, T[f], v[f], None if b is None else b[f])
        builtin, new_terms = self.terms.split(full_graph, index, 0)
        initial = gtsam.Values()
        G.insert_states(initial, T, v, bias=b)
        self.terms.update(self.isam, builtin, initial, new_terms, [])

    def _last_estimate(self, frames: np.ndarray, init_all: list) -> gtsam.Values:
        """iSAM2's estimate of `frames` where it has one, else their predictions."""
        try:
            estimate = self.isam.calculateEstimate()
        except RuntimeError:
            estimate = gtsam.Values()
        values = gtsam.Values()
        for f in frames.tolist():
            if estimate.exists(X(f)) and estimate.exists(V(f)):
                values.insert(X(f), estimate.atPose3(X(f)))
                values.insert(V(f), estimate.atPoint3(V(f)))
            else:
                T, v = init_all[f]
                values.insert(X(f), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
                values.insert(V(f), np.asarray(v, dtype=np.float64).copy())
            if self.has_bias:
                values.insert(
                    B(f), estimate.atConstantBias(B(f)) if estimate.exists(B(f)) else gtsam.imuBias.ConstantBias()
                )
        return values


def solve_isam2(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Incremental: frame k's factors (and loop edges closing at it) in one iSAM2 update per frame.

    A failed update is recovered (batch re-solve, restart; see _Isam2Run), never a stop. With
    backend.formulation 'auto' (default) or 'native' the graph is GTSAM's own factors only
    (backend/native.py, no Python in iSAM2's relinearization); this custom path remains for
    imu_frame 'dead_reckoning' and formulation 'custom'."""
    from islam_gtsam.backend import native

    if native.use_native(cfg, "isam2"):
        return native.solve_isam2_native(problem, cfg)
    t0 = time.perf_counter()
    validate_problem(problem)
    models = G.NoiseModels(problem, cfg, G.imu_constants(problem))
    full_graph = gtsam.NonlinearFactorGraph()
    index = G.FactorIndex(has_bias=G.bias_enabled(problem, cfg))
    loops_at: dict[int, list[int]] = {}
    if models.enabled("loop"):
        for n, e in enumerate(problem.loops):
            loops_at.setdefault(max(e.i, e.j), []).append(n)
    run = _Isam2Run(problem, cfg, models, index.has_bias)
    latencies = np.empty(problem.num_frames)
    T_prev = np.asarray(problem.T_world_body0, dtype=np.float64)
    v_prev = G.initial_velocity0(problem)
    b_prev = np.zeros(6) if index.has_bias else None
    init_all = []
    for k in range(problem.num_frames):
        new = gtsam.NonlinearFactorGraph()
        first_slot = len(index)
        if k == 0:
            T_pred, v_pred = T_prev, v_prev
            G.add_priors(new, index, models, 0, T_pred, problem.v_world0)
            if index.has_bias:
                G.add_bias_prior(new, index, models, 0)
            _add_weak_velocity0(new, index, problem, v_pred)
        else:
            G.add_pair_factors(new, index, problem, cfg, models, k - 1)
            for n in loops_at.get(k, ()):
                G.add_loop_factor(new, index, problem, models, n)
            T_pred, v_pred = G.predict_next(problem, cfg, k - 1, T_prev, v_prev)
        init_all.append((T_pred, v_pred))
        full_graph.push_back(new)
        t = time.perf_counter()
        run.update_frame(k, new, index, first_slot, T_pred, v_pred, full_graph, init_all, b_prev)
        T_prev = run.isam.calculateEstimatePose3(X(k)).matrix()
        v_prev = np.asarray(run.isam.calculateEstimatePoint3(V(k)), dtype=np.float64)
        if index.has_bias:  # the next frame's bias starts at this one's estimate (a random walk)
            b_prev = run.isam.calculateEstimateConstantBias(B(k)).vector()
        latencies[k] = time.perf_counter() - t
    # Settle: relinearize every moved term at the final estimate until the cost stops changing.
    objective = PVGOObjective(full_graph, index, problem, cfg.imu_frame, models.consts, np.arange(problem.num_frames))
    # with bias states the best estimate (full back-substitution): calculateEstimate stops propagating
    # changes below iSAM2's wildfire threshold (1e-3), far above what a bias random walk (~1e-5) resolves
    best = run.isam.calculateBestEstimate if index.has_bias else run.isam.calculateEstimate
    estimate = best()
    error = objective.error(estimate)
    extra = 0
    for extra in range(1, cfg.isam2_final_updates + 1):  # noqa: B007 (the count is reported after the loop)
        run.settle(estimate, full_graph, index, init_all)
        new_estimate = best()
        new_error = objective.error(new_estimate)
        change = abs(error - new_error) / max(error, 1e-300)
        estimate, error = new_estimate, new_error
        if change < 1e-9:
            break
    # A settled estimate is not necessarily a minimum (variables below the relinearization threshold
    # keep their old linearization point): certify it with one batch Gauss-Newton step.
    gn_decrease = _gauss_newton_decrease(full_graph, index, problem, cfg, estimate)
    converged = bool(gn_decrease < cfg.isam2_tolerance)
    reason = (
        f"a Gauss-Newton step would lower the cost by {gn_decrease:.1e} (relative); tolerance {cfg.isam2_tolerance:.0e}"
    )
    final_batch = None
    if not converged and cfg.isam2_final_batch:
        # iSAM2's estimate is not a minimum (e.g. stiff loop edges move the cost more than the
        # relinearization threshold lets iSAM2 see): finish with batch LM from it.
        isam_cost = 2.0 * error
        estimate, stats = levenberg_marquardt(
            full_graph, estimate, lm_params_from(cfg), check=False, objective=objective
        )
        converged = stats.converged
        final_batch = {
            "isam2_cost": isam_cost,
            "lm_iterations": stats.iterations,
            "lm_converged": stats.converged,
            "lm_reason": stats.reason,
        }
        log.info(
            "iSAM2 estimate not converged (%s); batch LM from it: cost %.6g -> %.6g in %d iterations",
            reason,
            isam_cost,
            2.0 * stats.error_final,
            stats.iterations,
        )
        reason += f"; then batch LM from the iSAM2 estimate: {stats.reason}"
    init_values = gtsam.Values()
    G.insert_states(
        init_values,
        np.stack([a for a, _ in init_all]),
        np.stack([b for _, b in init_all]),
        bias=np.zeros((problem.num_frames, 6)) if index.has_bias else None,
    )
    cost_initial = 2.0 * objective.error(init_values)
    info = {
        "reason": reason,
        "gauss_newton_relative_decrease": gn_decrease,
        "final_batch_lm": final_batch,
        "update_latency_s": latencies,
        "latency_median_s": float(np.median(latencies)),
        "latency_max_s": float(latencies.max()),
        "extra_updates": extra,
        "recoveries": run.recoveries,
        "qr": run.qr,
    }
    return _result(
        problem, cfg, full_graph, index, estimate, cost_initial, problem.num_frames, converged, t0, "isam2", info
    )


def _gauss_newton_decrease(
    graph: gtsam.NonlinearFactorGraph,
    index: G.FactorIndex,
    problem: PVGOProblem,
    cfg: BackendConfig,
    values: gtsam.Values,
) -> float:
    """Relative decrease of the linear model's cost that one Gauss-Newton step from `values` predicts
    (relative to the nonlinear cost; the model's own cost at zero, so robust kernels count right).
    Cholesky first, then QR; inf when neither can factorize the system."""
    objective = PVGOObjective(
        graph, index, problem, cfg.imu_frame, G.imu_constants(problem), np.arange(problem.num_frames)
    )
    gfg = objective.linearize(values)
    ordering = graph.orderingCOLAMD()
    try:
        delta = gfg.optimize(ordering)
    except RuntimeError:
        try:
            delta = gfg.optimize(ordering, gtsam.EliminateQR)
        except RuntimeError as exc:
            log.warning("iSAM2 certificate: the Gauss-Newton system is singular (%s)", exception_summary(exc))
            return math.inf
    error = objective.error(values)
    return max(0.0, gfg.error(values.zeroVectors()) - gfg.error(delta)) / max(error, 1e-300)


def _values_for_frame(k: int, T: np.ndarray, v: np.ndarray, b: np.ndarray | None = None) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(X(k), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
    values.insert(V(k), np.asarray(v, dtype=np.float64).copy())
    if b is not None:
        values.insert(B(k), gtsam.imuBias.ConstantBias(b[:3].copy(), b[3:].copy()))
    return values


# ---------------------------------------------------------------- chained windows
def window_ranges(num_frames: int, window_size: int) -> list[range]:
    """Consecutive windows of window_size frames sharing their boundary frame: [0..N-1], [N-1..2N-2], ..."""
    if window_size < 2:
        raise IslamError(f"backend.window_size must be >= 2, got {window_size}")
    out, start = [], 0
    while start < num_frames - 1:
        stop = min(start + window_size, num_frames)
        out.append(range(start, stop))
        start = stop - 1
    return out


def solve_window(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """The authors' scheme: solve windows in order, each anchored by a prior on its first node at the
    previous window's solution; loop edges that do not fit inside one window are left out."""
    t0 = time.perf_counter()
    validate_problem(problem)
    models = G.NoiseModels(problem, cfg, G.imu_constants(problem))
    windows = window_ranges(problem.num_frames, cfg.window_size)
    n = problem.num_frames
    T = np.empty((n, 4, 4))
    v = np.empty((n, 3))
    T_init, v_init = G.initial_states(problem, cfg)
    T[0], v[0] = T_init[0], v_init[0]
    has_bias = G.bias_enabled(problem, cfg)
    bias = np.zeros((n, 6)) if has_bias else None
    bias_model = None  # after the first window: the previous window's marginal of its last bias
    used_loops = [
        ln
        for ln, e in enumerate(problem.loops)
        if any(min(e.i, e.j) >= w.start and max(e.i, e.j) < w.stop for w in windows)
    ]
    dropped = len(problem.loops) - len(used_loops)
    if dropped and models.enabled("loop"):
        log.warning(
            "window solver: %d of %d loop edges span several windows and are left out", dropped, len(problem.loops)
        )
    params = lm_params_from(cfg)
    iterations, all_converged, reasons = 0, True, []
    for w_idx, w in enumerate(windows):
        graph = gtsam.NonlinearFactorGraph()
        index = G.FactorIndex(has_bias=has_bias)
        v_anchor = problem.v_world0 if w_idx == 0 else v[w.start]
        G.add_priors(graph, index, models, w.start, T[w.start], v_anchor)
        if has_bias:  # the weak prior; later windows: the previous window's estimate and marginal covariance
            if bias_model is None:
                G.add_bias_prior(graph, index, models, w.start, bias[w.start])
            else:
                graph.add(pvgo.bias_prior_factor(w.start, bias[w.start], bias_model))
                index.append("prior", w.start, w.start, 2, bias_model)
        for k in range(w.start, w.stop - 1):
            G.add_pair_factors(graph, index, problem, cfg, models, k)
        if models.enabled("loop"):
            for ln in used_loops:
                e = problem.loops[ln]
                if min(e.i, e.j) >= w.start and max(e.i, e.j) < w.stop:
                    G.add_loop_factor(graph, index, problem, models, ln)
        Tw, vw = np.empty((len(w), 4, 4)), np.empty((len(w), 3))
        Tw[0], vw[0] = T[w.start], v[w.start]
        for i, k in enumerate(range(w.start, w.stop - 1)):
            Tw[i + 1], vw[i + 1] = G.predict_next(problem, cfg, k, Tw[i], vw[i])
        values = gtsam.Values()
        for i, k in enumerate(w):
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(Tw[i, :3, :3]), Tw[i, :3, 3].copy()))
            values.insert(V(k), vw[i].copy())
            if has_bias:
                values.insert(B(k), gtsam.imuBias.ConstantBias(bias[w.start, :3].copy(), bias[w.start, 3:].copy()))
        objective = PVGOObjective(graph, index, problem, cfg.imu_frame, models.consts, np.arange(w.start, w.stop))
        optimized, stats = levenberg_marquardt(graph, values, params, check=True, objective=objective)
        iterations += stats.iterations
        if not stats.converged:
            all_converged = False
            reasons.append(f"window {w_idx}: {stats.reason}")
        T[w.start : w.stop], v[w.start : w.stop] = G.extract_states(optimized, w)
        if has_bias:
            bias[w.start : w.stop] = G.extract_biases(optimized, w)
            try:  # what this window knows about its last bias carries over (as a batch solve would)
                cov = gtsam.Marginals(graph, optimized).marginalCovariance(B(w.stop - 1))
                bias_model = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
            except RuntimeError:
                bias_model = None
    full_graph, init_values, full_index = G.build_graph(problem, cfg, validate=False)
    cost_initial = 2.0 * full_graph.error(init_values)
    solution = gtsam.Values()
    G.insert_states(solution, T, v, bias=bias)
    info = {
        "reason": "; ".join(reasons) if reasons else "every window converged",
        "windows": len(windows),
        "loops_dropped": dropped,
    }
    return _result(
        problem, cfg, full_graph, full_index, solution, cost_initial, iterations, all_converged, t0, "window", info
    )


# ---------------------------------------------------------------- dispatch
_SOLVERS = {"lm": solve_lm, "isam2": solve_isam2, "window": solve_window}


def solve(problem: PVGOProblem, backend_cfg: BackendConfig, loop_cfg=None) -> PVGOResult:
    """Solve the PVGO with the GTSAM solver named by backend_cfg.solver ('lm' | 'isam2' | 'window').

    loop_cfg (a LoopConfig, optional): with loop_cfg.robust 'gnc' or 'dcs' and loop edges in the
    problem, the loop edges are reweighted by backend/robust.py (a wrong edge switched off).
    """
    result = _dispatch(problem, backend_cfg, loop_cfg)
    if result.bias is not None and result.bias_hat is None:
        result.bias_hat = frame_bias_hat(problem)
    return result


def _dispatch(problem: PVGOProblem, backend_cfg: BackendConfig, loop_cfg) -> PVGOResult:
    if loop_cfg is not None and problem.loops and getattr(loop_cfg, "robust", "kernel") != "kernel":
        from islam_gtsam.backend.robust import RobustLoopSettings, solve_robust_loops

        return solve_robust_loops(problem, backend_cfg, RobustLoopSettings.from_loop_config(loop_cfg))
    if backend_cfg.backend != "gtsam":
        from islam_gtsam.backend.pypose_backend import (
            solve_pypose,  # owned by the PyPose back-end
        )

        return solve_pypose(problem, backend_cfg)
    try:
        fn = _SOLVERS[backend_cfg.solver]
    except KeyError:
        raise IslamError(
            f"unknown backend.solver '{backend_cfg.solver}'; choose one of {', '.join(_SOLVERS)}"
        ) from None
    return fn(problem, backend_cfg)
