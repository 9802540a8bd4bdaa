"""PVGO solvers: batch LM driven from Python, iSAM2 (one update per frame), chained windows.

Why LM is driven from Python (DESIGN.md section 7): GTSAM's own LevenbergMarquardtOptimizer
hands its C++-owned Values to every CustomFactor callback by copy, so each callback grows
with the graph. Here the Values is Python-owned; each iteration is graph.linearize ->
add damping sqrt(lambda) I per variable -> sparse multifrontal elimination (COLAMD order,
computed once) -> retract -> accept if the cost drops, with Nielsen's gain-ratio update of lambda.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.pvgo import V, X
from islam_gtsam.backend import graph as G
from islam_gtsam.backend.batched import GraphObjective, PVGOObjective
from islam_gtsam.backend.problem import PVGOProblem, PVGOResult
from islam_gtsam.backend.validate import check_graph, validate_problem
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- Levenberg-Marquardt
@dataclass(frozen=True)
class LMParams:
    """Stopping and damping parameters of `levenberg_marquardt`."""

    max_iterations: int = 50
    relative_tolerance: float = 1e-8
    absolute_tolerance: float = 1e-12
    lambda_initial: float = 1e-5
    lambda_max: float = 1e10
    max_rejections: int = 30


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
    linearize_s: float = 0.0
    solve_s: float = 0.0
    error_s: float = 0.0


def lm_params_from(cfg: BackendConfig) -> LMParams:
    return LMParams(max_iterations=cfg.max_iterations, relative_tolerance=cfg.relative_tolerance)


class _Damping:
    """sqrt(lambda) I_d priors on every variable (the LM term lambda |delta|^2).

    The identity blocks and zero right-hand sides are shared and lambda enters through one shared
    isotropic noise model per dimension, so a new lambda costs one pybind call per variable.
    """

    def __init__(self, dims: list[tuple[int, int]]):
        self.dims = dims
        self._eye = {d: np.eye(d) for _, d in dims}
        self._zero = {d: np.zeros(d) for _, d in dims}

    def graph(self, lam: float) -> gtsam.GaussianFactorGraph:
        models = {d: gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / math.sqrt(lam)) for d in self._eye}
        damp = gtsam.GaussianFactorGraph()
        eye, zero = self._eye, self._zero
        for key, d in self.dims:
            damp.add(key, eye[d], zero[d], models[d])
        return damp


def _solve_linear(gfg: gtsam.GaussianFactorGraph, ordering: gtsam.Ordering) -> gtsam.VectorValues:
    try:
        return gfg.optimize(ordering)
    except RuntimeError as exc:  # IndeterminantLinearSystemException and friends
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise IslamError(f"the linear system is singular ({msg}); a variable is unconstrained: "
                         "check priors, zero weights and vo_valid flags") from None


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                        params: LMParams = LMParams(), check: bool = True,
                        objective: "GraphObjective | PVGOObjective | None" = None) -> tuple[gtsam.Values, LMStats]:
    """Minimize graph.error over `values` (not modified); returns (optimized Values, stats).

    Any graph works (PVGO, pose graphs). `check` runs validate.check_graph first. `objective`
    (default: the graph itself) supplies error() and linearize(); PVGOObjective evaluates the
    same cost with the custom terms batched.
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
    lam, nu = params.lambda_initial, 2.0
    for it in range(params.max_iterations):
        stats.iterations = it + 1
        t = time.perf_counter()
        gfg = objective.linearize(values)
        stats.linearize_s += time.perf_counter() - t
        accepted = False
        for _ in range(params.max_rejections):
            t = time.perf_counter()
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(gfg)
            damped.push_back(damping.graph(lam))
            delta = _solve_linear(damped, ordering)
            # Predicted decrease of the undamped linear model (Gauss-Newton model of the cost).
            predicted = error - gfg.error(delta)
            stats.solve_s += time.perf_counter() - t
            t = time.perf_counter()
            candidate = values.retract(delta)
            new_error = objective.error(candidate)
            stats.error_s += time.perf_counter() - t
            actual = error - new_error
            if math.isfinite(new_error) and actual > 0:
                rho = actual / predicted if predicted > 0 else 1.0
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 1e-15)
                nu = 2.0
                accepted = True
                break
            lam *= nu
            nu *= 2.0
            if lam > params.lambda_max:
                break
        if not accepted:
            # No step lowers the cost: a minimum to machine precision if the gradient is tiny.
            grad = np.abs(gfg.gradientAtZero().vector()).max(initial=0.0)
            stats.converged = bool(grad <= 1e-6 * max(1.0, error))
            stats.reason = f"no decrease possible (lambda {lam:.1e}, max |gradient| {grad:.2e})"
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


# ---------------------------------------------------------------- results
def _result(problem: PVGOProblem, cfg: BackendConfig, graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex,
            values: gtsam.Values, cost_initial: float, iterations: int, converged: bool, t0: float,
            solver: str, info: dict) -> PVGOResult:
    T, v = G.extract_states(values, range(problem.num_frames))
    sums = index.residual_sums(graph, values)
    cost = 2.0 * graph.error(values)
    if not converged:
        log.warning("PVGO %s solve did not converge (%s); cost %.6g -> %.6g", solver, info.get("reason", "?"),
                    cost_initial, cost)
    return PVGOResult(T_world_body=T, v_world=v, cost=cost, cost_initial=cost_initial, residual_norms=sums,
                      iterations=iterations, converged=converged, time_s=time.perf_counter() - t0,
                      solver=solver, info=info)


def solve_lm(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Batch LM over the whole trajectory."""
    t0 = time.perf_counter()
    graph, values, index = G.build_graph(problem, cfg)
    t_build = time.perf_counter() - t0
    objective = PVGOObjective(graph, index, problem, cfg.imu_frame, G.imu_constants(problem),
                              np.arange(problem.num_frames))
    optimized, stats = levenberg_marquardt(graph, values, lm_params_from(cfg), check=False, objective=objective)
    info = {"reason": stats.reason, "build_s": t_build, "linearize_s": stats.linearize_s,
            "linear_solve_s": stats.solve_s, "error_eval_s": stats.error_s, "lambda_final": stats.lambda_final,
            "cost_history": [2.0 * e for e in stats.errors]}
    return _result(problem, cfg, graph, index, optimized, 2.0 * stats.error_initial, stats.iterations,
                   stats.converged, t0, "lm", info)


# ---------------------------------------------------------------- iSAM2
def _isam2_params(cfg: BackendConfig) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.isam2_relinearize_threshold)
    params.relinearizeSkip = cfg.isam2_relinearize_skip
    return params


def solve_isam2(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Incremental: frame k+1's factors (and loop edges closing at it) in one iSAM2 update."""
    t0 = time.perf_counter()
    validate_problem(problem)
    models = G.NoiseModels(problem, cfg, G.imu_constants(problem))
    full_graph = gtsam.NonlinearFactorGraph()
    index = G.FactorIndex()
    loops_at: dict[int, list[int]] = {}
    if models.enabled("loop"):
        for n, e in enumerate(problem.loops):
            loops_at.setdefault(max(e.i, e.j), []).append(n)
    isam = gtsam.ISAM2(_isam2_params(cfg))
    latencies = np.empty(problem.num_frames)
    T0 = np.asarray(problem.T_world_body0, dtype=np.float64)
    v0 = G.initial_velocity0(problem)
    initial = _values_for_frame(0, T0, v0)
    new = gtsam.NonlinearFactorGraph()
    G.add_priors(new, index, models, 0, T0, problem.v_world0)
    T_prev, v_prev = T0, v0
    init_all = [(T0, v0)]
    try:
        for k in range(problem.num_frames):
            if k > 0:
                new = gtsam.NonlinearFactorGraph()
                G.add_pair_factors(new, index, problem, cfg, models, k - 1)
                for n in loops_at.get(k, ()):
                    G.add_loop_factor(new, index, problem, models, n)
                T_pred, v_pred = G.predict_next(problem, cfg, k - 1, T_prev, v_prev)
                init_all.append((T_pred, v_pred))
                initial = _values_for_frame(k, T_pred, v_pred)
            t = time.perf_counter()
            isam.update(new, initial)
            latencies[k] = time.perf_counter() - t
            full_graph.push_back(new)
            T_prev = isam.calculateEstimatePose3(X(k)).matrix()
            v_prev = np.asarray(isam.calculateEstimatePoint3(V(k)), dtype=np.float64)
        # iSAM2 relinearizes lazily: a few extra updates let the final estimate settle.
        estimate = isam.calculateEstimate()
        error = full_graph.error(estimate)
        extra = 0
        for extra in range(1, cfg.isam2_final_updates + 1):
            isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
            new_estimate = isam.calculateEstimate()
            new_error = full_graph.error(new_estimate)
            change = abs(error - new_error) / max(error, 1e-300)
            estimate, error = new_estimate, new_error
            if change < 1e-9:
                break
    except RuntimeError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise IslamError(f"iSAM2 failed at frame {k} ({msg}); a variable is unconstrained: "
                         "check priors, zero weights and vo_valid flags") from None
    # A settled estimate is not necessarily a minimum (variables below the relinearization threshold
    # keep their old linearization point): certify it with one batch Gauss-Newton step.
    gn_decrease = _gauss_newton_decrease(full_graph, index, problem, cfg, estimate, error)
    converged = gn_decrease < cfg.isam2_tolerance
    init_values = gtsam.Values()
    G.insert_states(init_values, np.stack([a for a, _ in init_all]), np.stack([b for _, b in init_all]))
    cost_initial = 2.0 * full_graph.error(init_values)
    info = {"reason": (f"a Gauss-Newton step would lower the cost by {gn_decrease:.1e} (relative); "
                       f"tolerance {cfg.isam2_tolerance:.0e}"), "gauss_newton_relative_decrease": gn_decrease,
            "update_latency_s": latencies, "latency_median_s": float(np.median(latencies)),
            "latency_max_s": float(latencies.max()), "extra_updates": extra}
    return _result(problem, cfg, full_graph, index, estimate, cost_initial, problem.num_frames, converged, t0,
                   "isam2", info)


def _gauss_newton_decrease(graph: gtsam.NonlinearFactorGraph, index: G.FactorIndex, problem: PVGOProblem,
                           cfg: BackendConfig, values: gtsam.Values, error: float) -> float:
    """Relative cost decrease the Gauss-Newton model predicts for one step from `values`."""
    objective = PVGOObjective(graph, index, problem, cfg.imu_frame, G.imu_constants(problem),
                              np.arange(problem.num_frames))
    gfg = objective.linearize(values)
    delta = _solve_linear(gfg, graph.orderingCOLAMD())
    return max(0.0, error - gfg.error(delta)) / max(error, 1e-300)


def _values_for_frame(k: int, T: np.ndarray, v: np.ndarray) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(X(k), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
    values.insert(V(k), np.asarray(v, dtype=np.float64).copy())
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
    used_loops = [ln for ln, e in enumerate(problem.loops)
                  if any(min(e.i, e.j) >= w.start and max(e.i, e.j) < w.stop for w in windows)]
    dropped = len(problem.loops) - len(used_loops)
    if dropped and models.enabled("loop"):
        log.warning("window solver: %d of %d loop edges span several windows and are left out",
                    dropped, len(problem.loops))
    params = lm_params_from(cfg)
    iterations, all_converged, reasons = 0, True, []
    for w_idx, w in enumerate(windows):
        graph = gtsam.NonlinearFactorGraph()
        index = G.FactorIndex()
        v_anchor = problem.v_world0 if w_idx == 0 else v[w.start]
        G.add_priors(graph, index, models, w.start, T[w.start], v_anchor)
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
        objective = PVGOObjective(graph, index, problem, cfg.imu_frame, models.consts, np.arange(w.start, w.stop))
        optimized, stats = levenberg_marquardt(graph, values, params, check=True, objective=objective)
        iterations += stats.iterations
        if not stats.converged:
            all_converged = False
            reasons.append(f"window {w_idx}: {stats.reason}")
        T[w.start:w.stop], v[w.start:w.stop] = G.extract_states(optimized, w)
    full_graph, init_values, full_index = G.build_graph(problem, cfg, validate=False)
    cost_initial = 2.0 * full_graph.error(init_values)
    solution = gtsam.Values()
    G.insert_states(solution, T, v)
    info = {"reason": "; ".join(reasons) if reasons else "every window converged", "windows": len(windows),
            "loops_dropped": dropped}
    return _result(problem, cfg, full_graph, full_index, solution, cost_initial, iterations, all_converged, t0,
                   "window", info)


# ---------------------------------------------------------------- dispatch
_SOLVERS = {"lm": solve_lm, "isam2": solve_isam2, "window": solve_window}


def solve(problem: PVGOProblem, backend_cfg: BackendConfig) -> PVGOResult:
    """Solve the PVGO with the GTSAM solver named by backend_cfg.solver ('lm' | 'isam2' | 'window')."""
    if backend_cfg.backend != "gtsam":
        from islam_gtsam.backend.pypose_backend import solve_pypose  # owned by the PyPose back-end

        return solve_pypose(problem, backend_cfg)
    try:
        fn = _SOLVERS[backend_cfg.solver]
    except KeyError:
        raise IslamError(f"unknown backend.solver '{backend_cfg.solver}'; choose one of {', '.join(_SOLVERS)}") from None
    return fn(problem, backend_cfg)
