"""Loop edges the back-end can switch off: GNC with a truncated least-squares cost, or DCS.

A loop edge that passed the front-end's checks can still be wrong (DESIGN.md section 8). Here the
solve itself decides: each loop edge n gets a weight w_n in [0, 1] that scales its information
(covariance Sigma_n / w_n), and the weights are re-estimated from the whitened residuals
r_n^2 = Log(Z_n^-1 T_i^-1 T_j)^T Sigma_n^-1 Log(...) of the current solution.

- 'gnc' (Yang, Antonante, Tzoumas, Carlone, RA-L 2020, "Graduated non-convexity for robust spatial
  perception"): truncated least squares, cost min(r^2, c^2) per loop edge, with c^2 the chi-square
  quantile loop.robust_probability (6 dof). GNC starts from the least-squares solution with every
  weight 1 and the convex surrogate mu_0 = c^2 / (2 max r^2 - c^2), then alternates the closed-form
  weight update
      w = 1                                 if r^2 <= mu / (mu + 1) c^2
      w = c sqrt(mu (mu + 1)) / r - mu      in between
      w = 0                                 if r^2 >= (mu + 1) / mu c^2
  with a weighted solve, mu *= loop.gnc_mu_step, until the weights are binary and stop changing.
  A rejected edge ends with weight 0: its residual no longer pulls the graph at all.
- 'dcs' (Agarwal et al., ICRA 2013, dynamic covariance scaling): iteratively reweighted with
  w = min(1, 2 Phi / (Phi + r^2))^2, Phi = c^2 (an edge within the gate keeps full weight).

Where the rounds start (backend.loop_robust_start):
- 'odometry' (default): the loop-free optimum P0 first; each edge's squared Mahalanobis distance d2_n from
  P0 under its covariance plus the odometry's marginal covariance of T_i^-1 T_j (odometry_consistency)
  gives the first round's weights by the DCS rule, min(1, 2 c^2 / (c^2 + d2))^2. An edge the odometry
  explains, even after a long drift, starts near full weight; one far off (KITTI 03 full: 449 m; KITTI 02
  full: three 180 m off) starts near zero, so it never folds the trajectory. The later rounds reweigh from
  the loop residuals alone, as before.
- 'all': the least-squares solution with every edge at full weight, GNC's textbook start. A gross
  outlier at a centimetre covariance folds that solution (KITTI 03 full: 1.75 m VO, 29.3 m PVGO with
  the edge switched off afterwards), and no local solver unfolds it.

Each round is our own LM (backend.solvers.levenberg_marquardt over PVGOObjective, DESIGN.md
section 7), warm-started from the previous round; only the loop noise models change. With
backend.solver 'lm' the last round is the result; other solvers (iSAM2, window, PyPose) solve once
more with the final weights (edges of weight < 0.5 left out for 'gnc').
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from factors.pvgo import X
from islam_gtsam.backend import graph as G
from islam_gtsam.backend.problem import LoopEdge, PVGOProblem, PVGOResult
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

METHODS = ("gnc", "dcs")
MIN_WEIGHT = 1e-6  # below this an edge is left out of the round's graph (a weight of 0)


@dataclass(frozen=True)
class RobustLoopSettings:
    """method 'gnc' | 'dcs'; probability: chi-square quantile (6 dof) of the inlier threshold c^2;
    max_iterations: most reweighting rounds; mu_step: growth of GNC's mu per round."""

    method: str = "dcs"
    probability: float = 0.99
    max_iterations: int = 40
    mu_step: float = 1.4

    @staticmethod
    def from_loop_config(loop_cfg) -> RobustLoopSettings:
        return RobustLoopSettings(
            loop_cfg.robust, loop_cfg.robust_probability, loop_cfg.gnc_max_iterations, loop_cfg.gnc_mu_step
        )


def chi2_quantile(probability: float, dof: int = 6) -> float:
    """The chi-square quantile (even dof) used as the squared-Mahalanobis gate, by bisection of the
    closed-form CDF 1 - exp(-x/2) sum_{i < dof/2} (x/2)^i / i! (no scipy import on the hot path)."""
    if dof % 2 or dof <= 0 or not 0.0 < probability < 1.0:
        raise ValueError("chi2_quantile needs an even dof > 0 and a probability in (0, 1)")

    def cdf(x: float) -> float:
        term, total = 1.0, 1.0
        for i in range(1, dof // 2):
            term *= 0.5 * x / i
            total += term
        return 1.0 - np.exp(-0.5 * x) * total

    lo, hi = 0.0, 10.0 * dof + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < probability else (lo, mid)
    return 0.5 * (lo + hi)


def tls_weights(r2: np.ndarray, mu: float, c2: float) -> np.ndarray:
    """GNC-TLS weights [n] of squared residuals r2 [n] at control parameter mu, threshold c2."""
    r2 = np.asarray(r2, dtype=np.float64)
    w = np.empty_like(r2)
    lo, hi = mu / (mu + 1.0) * c2, (mu + 1.0) / mu * c2
    w[r2 <= lo] = 1.0
    w[r2 >= hi] = 0.0
    mid = (r2 > lo) & (r2 < hi)
    w[mid] = np.sqrt(c2 * mu * (mu + 1.0) / r2[mid]) - mu
    return np.clip(w, 0.0, 1.0)


def dcs_weights(r2: np.ndarray, phi: float) -> np.ndarray:
    """DCS information scales [n]: min(1, 2 phi / (phi + r2))^2."""
    return np.minimum(1.0, 2.0 * phi / (phi + np.asarray(r2, dtype=np.float64))) ** 2


def _base_covariances(problem: PVGOProblem, cfg: BackendConfig) -> list[np.ndarray]:
    out = []
    for n, e in enumerate(problem.loops):
        if e.covariance is not None:
            out.append(np.asarray(e.covariance, dtype=np.float64))
        elif G.vo_weights(cfg)[0] > 0:
            out.append(np.diag(G.vo_sigmas(cfg) ** 2))
        else:
            raise IslamError(f"loop {n} has no covariance and backend.w_vo is 0; give a covariance or a weight")
    return out


class _LoopResiduals:
    """Whitened squared residuals r_n^2 of every loop edge under its base covariance (BetweenFactorPose3)."""

    def __init__(self, loops: list[LoopEdge], covs: list[np.ndarray]):
        self.factors = [
            gtsam.BetweenFactorPose3(
                X(e.i), X(e.j), gtsam.Pose3(np.asarray(e.T_bi_bj)), gtsam.noiseModel.Gaussian.Covariance(c)
            )
            for e, c in zip(loops, covs)
        ]

    def __call__(self, values: gtsam.Values) -> np.ndarray:
        return np.array([2.0 * f.error(values) for f in self.factors])


def odometry_consistency(runner: "_Rounds", values: gtsam.Values, loops: list[LoopEdge], covs: list[np.ndarray]):
    """[n] squared Mahalanobis distance of each loop edge from the loop-free solution `values`:
    r^T (I + A Sigma A^T)^-1 r, with r and A = [A_i, A_j] the residual and Jacobians of the edge's
    BetweenFactorPose3 whitened by its covariance, and Sigma the joint marginal covariance of X(i), X(j)
    under the loop-free graph linearized at `values` (first order: the edge's covariance plus the
    odometry's uncertainty of the relative pose T_i^-1 T_j). An edge the odometry explains has d2 ~ chi2(6)
    even after a long drift; one hundreds of metres off has d2 in the thousands."""
    gfg = runner.objective.linearize(values)
    try:
        marginals = gtsam.Marginals(gfg, values)
    except RuntimeError as exc:  # a loop-free graph that cannot be factorized: no odometry covariance
        log.warning(
            "robust loops: no marginals of the loop-free solution (%s); every edge starts at full weight",
            " ".join(str(exc).split())[:200],
        )
        return np.zeros(len(loops))
    out = np.empty(len(loops))
    for n, (e, c) in enumerate(zip(loops, covs)):
        factor = gtsam.BetweenFactorPose3(
            X(e.i), X(e.j), gtsam.Pose3(np.asarray(e.T_bi_bj)), gtsam.noiseModel.Gaussian.Covariance(c)
        )
        A, b = factor.linearize(values).jacobian()  # whitened: A delta - b, delta = [xi_i, xi_j]
        keys = gtsam.KeyVector([X(e.i), X(e.j)])
        joint = marginals.jointMarginalCovariance(keys)
        S = np.block(
            [[joint.at(X(e.i), X(e.i)), joint.at(X(e.i), X(e.j))], [joint.at(X(e.j), X(e.i)), joint.at(X(e.j), X(e.j))]]
        )
        M = np.eye(6) + A @ S @ A.T
        out[n] = float(b @ np.linalg.solve(0.5 * (M + M.T), b))
    return out


ROUND_LM_ITERATIONS = 4  # LM iterations of an intermediate round (GNC needs no exact inner solve)


def _weighted_problem(problem: PVGOProblem, covs: list[np.ndarray], weights: np.ndarray) -> PVGOProblem:
    """The problem with loop edge n's covariance covs[n] / weights[n]; edges of weight ~0 left out."""
    loops = [
        LoopEdge(e.i, e.j, e.T_bi_bj, covs[n] / weights[n])
        for n, e in enumerate(problem.loops)
        if weights[n] > MIN_WEIGHT
    ]
    return dataclasses.replace(problem, loops=loops)


class _Rounds:
    """The PVGO without its loop edges, built once (graph, batched objective); each round adds the
    loop edges with that round's noise models (built-in BetweenFactorPose3, cheap to rebuild) and
    runs our LM warm-started. Building the PVGO graph is what costs (seconds at a few hundred
    frames); a loop factor costs microseconds."""

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig, covs: list[np.ndarray]):
        from islam_gtsam.backend.batched import PVGOObjective
        from islam_gtsam.backend.solvers import lm_params_from

        self.problem, self.cfg, self.covs = problem, cfg, covs
        base = dataclasses.replace(problem, loops=[])
        from islam_gtsam.backend.solvers import gaussian_vo_start

        self.graph, self.initial, self.index = G.build_graph(base, cfg)
        self.objective = PVGOObjective(
            self.graph, self.index, base, cfg.imu_frame, G.imu_constants(base), np.arange(problem.num_frames)
        )
        # a robust C_VO kernel (backend.vo_robust): every round starts from the Gaussian-VO optimum without loops
        self.initial, self.start_iterations = gaussian_vo_start(base, cfg, self.initial)
        self.params = lm_params_from(cfg)
        self.ordering_graph = gtsam.NonlinearFactorGraph()  # the same structure every round: one ordering
        self.ordering_graph.push_back(self.graph)
        self.ordering_graph.push_back(self.loop_graph(np.ones(len(problem.loops))))

    def loop_graph(self, weights: np.ndarray) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for n, e in enumerate(self.problem.loops):
            if weights[n] > MIN_WEIGHT:
                g.add(
                    gtsam.BetweenFactorPose3(
                        X(e.i),
                        X(e.j),
                        gtsam.Pose3(np.asarray(e.T_bi_bj)),
                        gtsam.noiseModel.Gaussian.Covariance(self.covs[n] / weights[n]),
                    )
                )
        return g

    def solve(self, weights: np.ndarray, values: gtsam.Values | None, max_iterations: int | None = None):
        """(optimized Values, LMStats, the loop graph of these weights)."""
        from islam_gtsam.backend.solvers import levenberg_marquardt

        loops = self.loop_graph(weights)
        params = self.params
        if max_iterations is not None:
            params = dataclasses.replace(params, max_iterations=min(params.max_iterations, max_iterations))
        optimized, stats = levenberg_marquardt(
            self.ordering_graph,
            self.initial if values is None else values,
            params,
            check=False,
            objective=_WithLoops(self.objective, loops),
        )
        return optimized, stats, loops


class _WithLoops:
    """An LM objective: the base objective plus a graph of loop factors."""

    def __init__(self, base, loops: gtsam.NonlinearFactorGraph):
        self.base, self.loops = base, loops

    def error(self, values: gtsam.Values) -> float:
        return self.base.error(values) + self.loops.error(values)

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        gfg = self.base.linearize(values)
        gfg.push_back(self.loops.linearize(values))
        return gfg


def solve_robust_loops(problem: PVGOProblem, backend_cfg: BackendConfig, settings: RobustLoopSettings) -> PVGOResult:
    """Solve the PVGO with reweighted loop edges (module docstring); result.info['robust_loops'] holds
    the method, the rounds, each edge's final weight and residual, and which edges were switched off."""
    from islam_gtsam.backend.solvers import solve

    if settings.method not in METHODS:
        raise IslamError(f"unknown robust loop method '{settings.method}'; choose one of {', '.join(METHODS)}")
    cfg = dataclasses.replace(backend_cfg, loop_robust="none")  # the weights replace the M-estimator
    if not problem.loops:
        return solve(problem, cfg)
    t0 = time.perf_counter()
    covs = _base_covariances(problem, cfg)
    c2 = chi2_quantile(settings.probability)
    residuals = _LoopResiduals(problem.loops, covs)
    n = len(problem.loops)
    runner = _Rounds(problem, cfg, covs)
    ones = np.ones(n)
    cost_initial = 2.0 * (runner.objective.error(runner.initial) + runner.loop_graph(ones).error(runner.initial))
    start = getattr(backend_cfg, "loop_robust_start", "odometry")
    iterations, odometry = 0, None
    if start == "odometry":
        # The odometry optimum first (no loop edge), and each edge's consistency with it under the loop's
        # covariance plus the odometry's own uncertainty of the relative pose: the first round weighs the
        # edges by it, so a wrong edge (hundreds of metres off) never pulls the graph at full weight.
        values, stats, _ = runner.solve(np.zeros(n), None)
        iterations += stats.iterations
        d2 = odometry_consistency(runner, values, problem.loops, covs)
        weights = dcs_weights(d2, c2)
        odometry = {
            "lm_iterations": stats.iterations,
            "converged": stats.converged,
            "d2": [float(x) for x in d2],
            "weights": [float(w) for w in weights],
        }
        log.info(
            "robust loops: odometry optimum in %d LM iterations; %d of %d loop edges consistent with it (d2 <= %.1f)",
            stats.iterations,
            int(np.sum(d2 <= c2)),
            n,
            c2,
        )
    elif start == "all":
        values, weights = None, ones
    else:
        raise IslamError(f"unknown backend.loop_robust_start '{start}'; choose odometry or all")
    values, stats, _ = runner.solve(weights, values)
    iterations += stats.iterations
    r2 = residuals(values)
    rounds = [
        {"mu": None, "weights_sum": float(weights.sum()), "max_r2": float(r2.max()), "lm_iterations": stats.iterations}
    ]
    mu = c2 / max(2.0 * float(r2.max()) - c2, 1e-12) if settings.method == "gnc" else None
    if settings.method == "gnc" and r2.max() <= c2:
        log.info("GNC: every loop edge is within the inlier threshold of the least-squares solution")
        weights = ones  # all inliers (the odometry start's first weights may have been soft)
    else:
        for _ in range(settings.max_iterations):
            new = tls_weights(r2, mu, c2) if settings.method == "gnc" else dcs_weights(r2, c2)
            binary = bool(np.all((new < 1e-3) | (new > 1 - 1e-3)))
            changed = float(np.abs(new - weights).max())
            weights = new
            values, stats, _ = runner.solve(weights, values, ROUND_LM_ITERATIONS)
            iterations += stats.iterations
            r2 = residuals(values)
            rounds.append(
                {
                    "mu": mu,
                    "weights_sum": float(weights.sum()),
                    "max_r2": float(r2.max()),
                    "lm_iterations": stats.iterations,
                }
            )
            if (binary or settings.method == "dcs") and changed < 1e-3:
                break
            if mu is not None:
                mu *= settings.mu_step
    if settings.method == "gnc":
        weights = (weights >= 0.5).astype(np.float64)
    switched_off = [int(k) for k in np.flatnonzero(weights < (0.5 if settings.method == "gnc" else 1e-2))]
    if backend_cfg.backend == "gtsam" and backend_cfg.solver == "lm":
        values, stats, loops = runner.solve(weights, values)
        iterations += stats.iterations
        r2 = residuals(values)
        T, v = G.extract_states(values, range(problem.num_frames))
        sums = runner.index.residual_sums(runner.graph, values)
        sums["loop"] = 2.0 * loops.error(values)
        result = PVGOResult(
            T_world_body=T,
            v_world=v,
            cost=float(sum(sums.values())),
            cost_initial=cost_initial,
            residual_norms=sums,
            iterations=iterations,
            converged=stats.converged,
            time_s=0.0,
            solver="lm",
            info={"reason": stats.reason, "lambda_final": stats.lambda_final},
            bias=G.extract_biases(values, range(problem.num_frames)) if runner.index.has_bias else None,
        )
    else:
        result = solve(_weighted_problem(problem, covs, weights), cfg)
        result.cost_initial = cost_initial
    result.time_s = time.perf_counter() - t0
    result.info["robust_loops"] = {
        "method": settings.method,
        "threshold_r2": c2,
        "rounds": rounds,
        "weights": [float(w) for w in weights],
        "r2": [float(x) for x in r2],
        "switched_off": switched_off,
        "edges": [[e.i, e.j] for e in problem.loops],
        "start": start,
        "odometry": odometry,
    }
    log.info(
        "%s over %d loop edges: %d switched off, %d rounds, %.2f s",
        settings.method.upper(),
        n,
        len(switched_off),
        len(rounds),
        result.time_s,
    )
    return result


__all__ = ["RobustLoopSettings", "chi2_quantile", "dcs_weights", "solve_robust_loops", "tls_weights"]
