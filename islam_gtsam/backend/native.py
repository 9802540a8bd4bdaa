"""The PVGO in GTSAM's own factors only (backend.formulation 'native'): no Python in the solver's loop.

| constraint | native factor |
|---|---|
| C_VO, loop edges | BetweenFactorPose3 (the same factors and noise models as graph.py: NoiseModels.vo / loop) |
| C_IMU^R + C_txv + C_dv | one gtsam.ImuFactor per pair (factors/native.py), blocks weighted w3, w4, w2 |
| bias random walk, prior | BetweenFactorConstantBias, PriorFactorConstantBias (imu_bias 'estimate', as graph.py) |
| imu_bias 'none' | the ImuFactor's bias Jacobians are zero; its bias key B(k) is held by a unit prior and enters no residual |

With isotropic weights and imu_bias 'none' this is the same cost function as graph.build_graph (the
ImuFactor blocks are the paper's residuals rotated by R_j^T; tests/backend/test_native.py: cost and
optimum to 1e-9). With bias states the rotation's bias correction differs at second order, and with
per-edge covariances the C_txv / C_dv models are rotated (factors/native.py states both).
imu_frame 'dead_reckoning' has no native form and keeps the custom path (`native_unsupported`).

Solvers:
- `solve_lm_native`: GTSAM's LevenbergMarquardtOptimizer (C++, same damping schedule as ours:
  lambda0 backend.lm_lambda_initial, factor backend.lm_lambda_factor) on the native graph.
- `solve_isam2_native` / `NativeIsam2`: one ISAM2.update per frame with that frame's native
  factors; iSAM2 relinearizes them itself in C++. After the last frame, forced relinearizing
  updates, then a one-step Gauss-Newton certificate; if it fails, batch LM finishes from the iSAM2
  estimate (backend.isam2_final_batch).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors import native as nf
from factors import noise, pvgo
from factors.pvgo import B, V, X
from islam_gtsam.backend import graph as G
from islam_gtsam.backend.problem import PVGOProblem, PVGOResult
from islam_gtsam.backend.validate import check_graph, validate_problem
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

UNUSED_BIAS_SIGMA = 1.0  # imu_bias 'none': the prior on a bias key that no residual depends on
# imu_bias 'none': one bias key per pair ('per_pair': a leaf, 6 more dimensions per frame), or one
# B(0) shared by every ImuFactor ('shared'): measured much slower in iSAM2 (it sits in every clique's
# separator; 2000 KITTI frames: median update 19 ms against ~1 ms), kept for that comparison
UNUSED_BIAS = "per_pair"


def unused_bias_frame(k: int) -> int:
    """imu_bias 'none': the frame index of the (decoupled) bias key of pair k's ImuFactor."""
    return 0 if UNUSED_BIAS == "shared" else k


def native_unsupported(cfg: BackendConfig) -> str | None:
    """Why `cfg` has no native formulation, or None when it has one."""
    if cfg.imu_frame != "graph":
        return (
            "imu_frame 'dead_reckoning' rotates the IMU deltas by constant dead-reckoned rotations; "
            "GTSAM's ImuFactor always uses the state's own rotation"
        )
    return None


def use_native(cfg: BackendConfig, solver: str) -> bool:
    """Whether `solver` runs on the native graph: backend.formulation 'native', or 'auto' for iSAM2."""
    form = getattr(cfg, "formulation", "auto")
    if form not in ("auto", "custom", "native"):
        raise IslamError(f"unknown backend.formulation '{form}'; choose auto, custom or native")
    if form == "custom" or (form == "auto" and solver != "isam2"):
        return False
    why = native_unsupported(cfg)
    if why is None:
        return True
    if form == "native":
        raise IslamError(f"backend.formulation 'native' is not available: {why}; use formulation auto or custom")
    log.info("iSAM2 on the custom formulation: %s", why)
    return False


class NativeModels:
    """Noise models of the native factors, taken from graph.NoiseModels (the one place they are defined)."""

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig, has_bias: bool):
        self.base = G.NoiseModels(problem, cfg, G.imu_constants(problem))
        self.problem, self.cfg, self.has_bias = problem, cfg, has_bias
        self._iso: dict[bool, gtsam.noiseModel.Base | None] = {}
        self.unused_bias = gtsam.noiseModel.Isotropic.Sigma(6, UNUSED_BIAS_SIGMA)
        self._unused_bias_in: set[int] = set()

    def first_use_of_unused_bias(self, k: int) -> bool:
        """imu_bias 'none': whether pair k is the first to use its bias key (which then gets its prior)."""
        key = unused_bias_frame(k)
        if key in self._unused_bias_in:
            return False
        self._unused_bias_in.add(key)
        return True

    def _sqrt_info(self, kind: str, k: int) -> np.ndarray | None:
        if not self.base.enabled(kind):
            return None
        m = {"imu_rot": self.base.imu_rot3, "tv": self.base.tv, "dv": self.base.dv}[kind](k)
        return noise.sqrt_information(m, 3)

    def imu(self, k: int) -> gtsam.noiseModel.Base | None:
        """The ImuFactor's 9-D model [rot, p, v] of pair k, or None when all three weights are 0.

        Weights: the blocks of graph.NoiseModels (isotropic: one shared Diagonal model). Covariances:
        the world-frame C_txv / C_dv models act on R_j^T-rotated residuals here, so their square-root
        information is multiplied by R_dr_k+1 (factors/native.py)."""
        valid = self.problem.imu_valid
        flagged = valid is not None and not bool(valid[k])
        if self.base._flagged[k] != flagged:  # an online problem is filled after NoiseModels was built
            self.base._flagged[k] = flagged
        if self.base.cov_imu is None:  # one shared model per flag state (a flagged interval: sigma 1e3)
            if flagged not in self._iso:
                self._iso[flagged] = nf.block_model(
                    self._sqrt_info("imu_rot", k), self._sqrt_info("tv", k), self._sqrt_info("dv", k)
                )
            return self._iso[flagged]
        R = self.base.consts.R_world_body_dr[k + 1]
        Wp, Wv = self._sqrt_info("tv", k), self._sqrt_info("dv", k)
        return nf.block_model(
            self._sqrt_info("imu_rot", k), None if Wp is None else Wp @ R, None if Wv is None else Wv @ R
        )


@dataclass
class NativeIndex:
    """What each slot of a native graph is: kinds ('vo', 'imu', 'loop', 'prior', 'bias'), frames (i, j)."""

    kinds: list[str] = field(default_factory=list)
    frames: list[tuple[int, int]] = field(default_factory=list)
    has_bias: bool = False

    def append(self, kind: str, i: int, j: int) -> None:
        self.kinds.append(kind)
        self.frames.append((i, j))

    def __len__(self) -> int:
        return len(self.kinds)


def _pim(problem: PVGOProblem, k: int, has_bias: bool) -> gtsam.PreintegratedImuMeasurements:
    return nf.pim_from_deltas(
        problem.gravity_world,
        float(problem.dt_s[k]),
        problem.dR_imu[k],
        problem.dp_imu[k],
        problem.dv_imu[k],
        problem.bias_jac[k] if has_bias else None,
    )


def add_pair(
    graph: gtsam.NonlinearFactorGraph, index: NativeIndex, problem: PVGOProblem, models: NativeModels, k: int
) -> None:
    """The native factors of frame pair k -> k+1."""
    base = models.base
    if (problem.vo_valid is None or bool(problem.vo_valid[k])) and base.enabled("vo"):
        graph.add(pvgo.vo_factor(k, k + 1, problem.T_vo[k], base.vo(k)))
        index.append("vo", k, k + 1)
    model = models.imu(k)
    if model is not None:
        bias_key = None if models.has_bias else B(unused_bias_frame(k))
        graph.add(nf.imu_factor(k, _pim(problem, k, models.has_bias), model, bias_key))
        index.append("imu", k, k + 1)
        if not models.has_bias and models.first_use_of_unused_bias(k):
            graph.add(pvgo.bias_prior_factor(unused_bias_frame(k), np.zeros(6), models.unused_bias))
            index.append("prior", k, k)
    if models.has_bias:
        graph.add(pvgo.bias_between_factor(k, base.bias_walk(k)))
        index.append("bias", k, k + 1)


def add_loop(
    graph: gtsam.NonlinearFactorGraph, index: NativeIndex, problem: PVGOProblem, models: NativeModels, n: int
) -> None:
    edge = problem.loops[n]
    graph.add(pvgo.vo_factor(edge.i, edge.j, edge.T_bi_bj, models.base.loop(n)))
    index.append("loop", edge.i, edge.j)


def add_first(
    graph: gtsam.NonlinearFactorGraph,
    index: NativeIndex,
    problem: PVGOProblem,
    models: NativeModels,
) -> None:
    """Priors of frame 0 (pose, known velocity, weak bias prior with bias states)."""
    scratch = G.FactorIndex()
    G.add_priors(graph, scratch, models.base, 0, problem.T_world_body0, problem.v_world0)
    if models.has_bias:
        G.add_bias_prior(graph, scratch, models.base, 0)
    for _ in scratch.kinds:
        index.append("prior", 0, 0)


def bias_keys(problem: PVGOProblem, has_bias: bool, models: NativeModels) -> list[int]:
    """Frames whose B(k) exists: all with bias states; pairs with an ImuFactor without."""
    if has_bias:
        return list(range(problem.num_frames))
    return sorted({unused_bias_frame(k) for k in range(problem.num_frames - 1) if models.imu(k) is not None})


def build_native_graph(
    problem: PVGOProblem,
    cfg: BackendConfig,
    *,
    validate: bool = True,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, NativeIndex]:
    """The whole native PVGO and its initial values (cfg.init, as graph.build_graph)."""
    why = native_unsupported(cfg)
    if why is not None:
        raise IslamError(f"no native formulation: {why}; use backend.formulation custom")
    if validate:
        validate_problem(problem)
    has_bias = G.bias_enabled(problem, cfg)
    models = NativeModels(problem, cfg, has_bias)
    graph = gtsam.NonlinearFactorGraph()
    index = NativeIndex(has_bias=has_bias)
    add_first(graph, index, problem, models)
    for k in range(problem.num_frames - 1):
        add_pair(graph, index, problem, models, k)
    if models.base.enabled("loop"):
        for n in range(len(problem.loops)):
            add_loop(graph, index, problem, models, n)
    T0, v0 = G.initial_states(problem, cfg)
    values = gtsam.Values()
    G.insert_states(values, T0, v0)
    for k in bias_keys(problem, has_bias, models):
        values.insert(j=B(k), constant_bias=gtsam.imuBias.ConstantBias())
    if validate:
        check_graph(graph, values)
    return graph, values, index


# ---------------------------------------------------------------- results
def residual_sums(graph: gtsam.NonlinearFactorGraph, index: NativeIndex, values: gtsam.Values) -> dict[str, float]:
    """Per kind of graph.KINDS, the sum of squared whitened residuals (robust cost for robust loops),
    the ImuFactor's 9-D residual split into imu_rot, tv, dv (its model is block-diagonal)."""
    sums = dict.fromkeys(G.KINDS, 0.0)
    for slot, kind in enumerate(index.kinds):
        f = graph.at(slot)
        if kind == "imu":
            e = np.asarray(f.whitenedError(values))
            sums["imu_rot"] += float(e[0:3] @ e[0:3])
            sums["tv"] += float(e[3:6] @ e[3:6])
            sums["dv"] += float(e[6:9] @ e[6:9])
        else:
            sums[kind] += 2.0 * f.error(values)
    return sums


def make_result(
    problem: PVGOProblem,
    graph: gtsam.NonlinearFactorGraph,
    index: NativeIndex,
    values: gtsam.Values,
    cost_initial: float,
    iterations: int,
    converged: bool,
    t0: float,
    solver: str,
    info: dict,
) -> PVGOResult:
    sums = residual_sums(graph, index, values)
    cost = 2.0 * graph.error(values)
    info = dict(info, formulation="native")
    return G.result_from_values(
        problem,
        values,
        index.has_bias,
        sums,
        cost,
        cost_initial,
        iterations,
        converged,
        t0,
        solver,
        info,
        f"{solver} (native)",
        log,
    )


# ---------------------------------------------------------------- batch LM
def gtsam_lm(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    cfg: BackendConfig,
) -> tuple[gtsam.Values, dict]:
    """GTSAM's LevenbergMarquardtOptimizer with the back-end's damping schedule and tolerances.

    GTSAM's LM treats a failed factorization as a rejected step (it raises lambda and retries)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setlambdaInitial(cfg.lm_lambda_initial)
    params.setlambdaFactor(cfg.lm_lambda_factor)
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_tolerance)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    error0 = graph.error(values)
    result = opt.optimize()
    its = int(opt.iterations())
    error = opt.error()
    converged = its < cfg.max_iterations and math.isfinite(error)
    return result, {
        "iterations": its,
        "converged": converged,
        "error_initial": error0,
        "error_final": error,
        "lambda_final": float(opt.lambda_()),
        "reason": (
            "relative decrease below tolerance or no further decrease"
            if converged
            else f"stopped at max_iterations={cfg.max_iterations}"
        ),
    }


def solve_lm_native(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Batch LM (GTSAM's own optimizer) on the native graph."""
    t0 = time.perf_counter()
    graph, values, index = build_native_graph(problem, cfg)
    t_build = time.perf_counter() - t0
    t = time.perf_counter()
    optimized, st = gtsam_lm(graph, values, cfg)
    info = {
        "reason": st["reason"],
        "build_s": t_build,
        "optimize_s": time.perf_counter() - t,
        "lambda_final": st["lambda_final"],
    }
    return make_result(
        problem, graph, index, optimized, 2.0 * st["error_initial"], st["iterations"], st["converged"], t0, "lm", info
    )


# ---------------------------------------------------------------- iSAM2
def isam2_params(cfg: BackendConfig, qr: bool = False) -> gtsam.ISAM2Params:
    """iSAM2's parameters from the config; QR when `qr` or backend.isam2_factorization is 'qr'.

    Wildfire threshold = the relinearization threshold (GTSAM's default 0.001 is 10x below our 0.01):
    after an update iSAM2 back-substitutes into a subtree only while its delta changed by more than
    this. The newest frame's variables sit in the root clique, which is always solved exactly, so the
    current pose does not depend on it; only older variables' deltas may lag by up to this much between
    relinearization checks (calculateBestEstimate, used for every full estimate, back-substitutes all).
    Measured at 1500 KITTI frames without loops: the per-frame back-substitution behind the current
    pose took 1.6 ms CPU at 0.001 and 0.24 ms at 0.01 (the weakly observed drift direction moves every
    old variable by a little at each frame); docs/online.md."""
    params = gtsam.ISAM2Params()
    rot = float(cfg.isam2_relinearize_threshold)
    lin = getattr(cfg, "isam2_relinearize_threshold_linear", None)
    lin = rot if lin is None else float(lin)
    if lin == rot:
        params.setRelinearizeThreshold(rot)
    else:  # per variable type: X = [omega, v] (rotation, translation), V (velocity), B (bias)
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.array([rot, rot, rot, lin, lin, lin])))
        thresholds.insert(("v", np.full(3, lin)))
        thresholds.insert(("b", np.full(6, lin)))
        params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = cfg.isam2_relinearize_skip
    gauss_newton = gtsam.ISAM2GaussNewtonParams()
    gauss_newton.setWildfireThreshold(max(min(rot, lin), 1e-12))
    params.setOptimizationParams(gauss_newton)
    if qr or getattr(cfg, "isam2_factorization", "qr") == "qr":
        params.setFactorization("QR")
    return params


def gauss_newton_decrease(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
    """Relative cost decrease one Gauss-Newton step from `values` predicts (inf if singular)."""
    gfg = graph.linearize(values)
    try:
        delta = gfg.optimize()
    except RuntimeError:
        try:
            delta = gfg.optimize(graph.orderingCOLAMD(), gtsam.EliminateQR)
        except RuntimeError:
            return math.inf
    error = graph.error(values)
    return max(0.0, gfg.error(values.zeroVectors()) - gfg.error(delta)) / max(error, 1e-300)


class NativeIsam2:
    """Online PVGO: `add_frame(k)` after frame k's measurements are in `problem` (pair k-1 and loop
    edges closing at k); the current estimate of frame k is available right after.

    The problem's arrays may be sized for the whole sequence or filled by the caller as frames come;
    only pair k-1 (and the loop edges passed) are read at frame k. A failed update (a system GTSAM's
    Cholesky cannot factorize) is recovered: a fresh iSAM2 is seeded with every factor so far at the
    current estimate (QR factorization from the second failure on).
    """

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig):
        why = native_unsupported(cfg)
        if why is not None:
            raise IslamError(f"no native formulation: {why}; use backend.formulation custom")
        self.problem, self.cfg = problem, cfg
        self.has_bias = G.bias_enabled(problem, cfg)
        self.models = NativeModels(problem, cfg, self.has_bias)
        self.graph = gtsam.NonlinearFactorGraph()
        self.index = NativeIndex(has_bias=self.has_bias)
        self.initial = gtsam.Values()  # every variable's first prediction (cost_initial)
        self.qr = getattr(cfg, "isam2_factorization", "qr") == "qr"
        self.recoveries: list[dict] = []
        self.isam = gtsam.ISAM2(isam2_params(cfg))
        self.num_frames = 0
        self.update_s: list[float] = []  # wall time of ISAM2.update + the current estimate, per frame
        self.build_s: list[float] = []  # wall time of building the frame's factors and values
        self.update_cpu_s: list[float] = []  # the same as this thread's CPU time (robust to a loaded machine)
        self.build_cpu_s: list[float] = []
        # per update, from GTSAM's ISAM2Result: variables relinearized, variables re-eliminated
        self.relinearized: list[int] = []
        self.reeliminated: list[int] = []
        self._T = np.asarray(problem.T_world_body0, dtype=np.float64)
        self._v = G.initial_velocity0(problem)
        self._b = np.zeros(6)

    def add_frame(self, k: int, loops: list[int] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Frame k with the loop edges `loops` (indices into problem.loops, both ends <= k);
        returns its estimate (T_world_body [4, 4], v_world [3])."""
        if k != self.num_frames:
            raise IslamError(f"frames must be added in order: expected {self.num_frames}, got {k}")
        t, c = time.perf_counter(), time.thread_time()
        problem, models = self.problem, self.models
        new = gtsam.NonlinearFactorGraph()
        first = len(self.index)
        values = gtsam.Values()
        if k == 0:
            add_first(new, self.index, problem, models)
            from islam_gtsam.backend.solvers import _add_weak_velocity0

            scratch = G.FactorIndex()
            _add_weak_velocity0(new, scratch, problem, self._v)
            for _ in scratch.kinds:
                self.index.append("prior", 0, 0)
            T_pred, v_pred = self._T, self._v
            if self.has_bias:
                values.insert(j=B(0), constant_bias=gtsam.imuBias.ConstantBias())
        else:
            add_pair(new, self.index, problem, models, k - 1)
            if models.base.enabled("loop"):
                for n in loops:
                    add_loop(new, self.index, problem, models, n)
            T_pred, v_pred = G.predict_next(problem, self.cfg, k - 1, self._T, self._v)
            if self.has_bias:  # a random walk: the new bias starts at the last estimate
                values.insert(j=B(k), constant_bias=gtsam.imuBias.ConstantBias(self._b[:3].copy(), self._b[3:].copy()))
            elif self.index.kinds[first:].count("imu") and not self.initial.exists(B(unused_bias_frame(k - 1))):
                values.insert(j=B(unused_bias_frame(k - 1)), constant_bias=gtsam.imuBias.ConstantBias())
        # keywords pick the overload at once: gtsam.Values.insert has ~50, and a ConstantBias passed
        # positionally is tried against each (measured 280 us against 90 us; Pose3 40 against 22 us)
        values.insert(j=X(k), pose3=gtsam.Pose3(gtsam.Rot3(T_pred[:3, :3]), T_pred[:3, 3].copy()))
        values.insert(V(k), np.asarray(v_pred, dtype=np.float64).copy())
        self.initial.insert(values)
        self.graph.push_back(new)
        t_built, c_built = time.perf_counter(), time.thread_time()
        relin = reelim = -1  # -1: the update failed (a restart, _recover)
        try:
            result = self.isam.update(new, values)
            relin, reelim = result.getVariablesRelinearized(), result.getVariablesReeliminated()
            self._T = self.isam.calculateEstimatePose3(X(k)).matrix()
            self._v = np.asarray(self.isam.calculateEstimatePoint3(V(k)), dtype=np.float64)
            if self.has_bias:
                self._b = self.isam.calculateEstimateConstantBias(B(k)).vector()
        except RuntimeError as exc:
            self._recover(k, exc)
        self.relinearized.append(relin)
        self.reeliminated.append(reelim)
        self.num_frames = k + 1
        done, c_done = time.perf_counter(), time.thread_time()
        self.build_s.append(t_built - t)
        self.update_s.append(done - t_built)
        self.build_cpu_s.append(c_built - c)
        self.update_cpu_s.append(c_done - c_built)
        return self._T, self._v

    def _recover(self, k: int, exc: RuntimeError) -> None:
        from islam_gtsam.backend.solvers import exception_summary

        what = exception_summary(exc)
        if self.qr:  # already on QR after a restart: the graph itself is singular
            raise IslamError(
                f"iSAM2 cannot factorize the graph of frames 0-{k} even with QR after a restart "
                f"({what}); a variable is unconstrained: check priors, zero weights and "
                "vo_valid flags"
            ) from None
        try:
            start = self.isam.calculateEstimate()
        except RuntimeError:
            start = gtsam.Values()
        values = gtsam.Values()
        for key in self.initial.keys():
            src = start if start.exists(key) else self.initial
            sym = chr(gtsam.Symbol(key).chr())
            if sym == "x":
                values.insert(key, src.atPose3(key))
            elif sym == "v":
                values.insert(key, src.atPoint3(key))
            else:
                values.insert(key, src.atConstantBias(key))
        # The estimate so far is iSAM2's own (good up to the failed update): a fresh iSAM2 relinearizes
        # everything there and eliminates once (a batch LM first, as the custom path does, cost seconds
        # at thousands of frames for no better start).
        solution = values
        self.qr = self.qr or bool(self.recoveries)
        log.warning(
            "iSAM2 update at frame %d failed (%s); restarted iSAM2 from its estimate of frames 0-%d%s",
            k,
            what,
            k,
            " with QR factorization" if self.qr else "",
        )
        self.recoveries.append({"frame": k, "error": what, "qr": self.qr})
        # the newest frame's variables last (at the root), as incremental updates leave them: with a
        # plain COLAMD of the whole graph the next frames would re-eliminate a deep path every update
        last = gtsam.KeyGroupMap()
        for key in (X(k), V(k)) + ((B(k),) if self.has_bias else ()):
            last.insert2(key, 1)
        while True:
            self.isam = gtsam.ISAM2(isam2_params(self.cfg, self.qr))
            try:
                self.isam.update(self.graph, solution, [], last)
                break
            except RuntimeError as exc2:
                if self.qr:
                    raise IslamError(
                        f"iSAM2 cannot factorize the graph of frames 0-{k} even with QR after a "
                        f"restart ({exception_summary(exc2)}); a variable is unconstrained: check "
                        "priors, zero weights and vo_valid flags"
                    ) from None
                self.qr = True
        self._T = self.isam.calculateEstimatePose3(X(k)).matrix()
        self._v = np.asarray(self.isam.calculateEstimatePoint3(V(k)), dtype=np.float64)
        if self.has_bias:
            self._b = self.isam.calculateEstimateConstantBias(B(k)).vector()

    def estimate(self) -> gtsam.Values:
        """Current full estimate (full back-substitution: calculateBestEstimate)."""
        try:
            return self.isam.calculateBestEstimate()
        except RuntimeError as exc:
            from islam_gtsam.backend.solvers import exception_summary

            raise IslamError(
                f"iSAM2 cannot solve the graph of frames 0-{self.num_frames - 1} "
                f"({exception_summary(exc)}); a variable is unconstrained: check priors, zero "
                "weights and vo_valid flags"
            ) from None

    def finish(self) -> tuple[gtsam.Values, dict]:
        """Settle after the last frame: forced relinearizing updates until the cost stops changing,
        a Gauss-Newton certificate, and batch LM from the iSAM2 estimate when it fails (and
        backend.isam2_final_batch). Returns (values, info)."""
        cfg = self.cfg
        estimate = self.estimate()
        error = self.graph.error(estimate)
        extra = 0
        for extra in range(1, cfg.isam2_final_updates + 1):  # noqa: B007 (the count is reported after the loop)
            try:
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
            except RuntimeError as exc:
                self._recover(self.num_frames - 1, exc)
            new = self.estimate()
            new_error = self.graph.error(new)
            change = abs(error - new_error) / max(error, 1e-300)
            estimate, error = new, new_error
            if change < 1e-10:
                break
        isam_cost = 2.0 * error
        decrease = gauss_newton_decrease(self.graph, estimate)
        converged = bool(decrease < cfg.isam2_tolerance)
        reason = (
            f"a Gauss-Newton step would lower the cost by {decrease:.1e} (relative); "
            f"tolerance {cfg.isam2_tolerance:.0e}"
        )
        final_batch = None
        if not converged and cfg.isam2_final_batch:
            estimate, st = gtsam_lm(self.graph, estimate, cfg)
            converged = st["converged"]
            final_batch = {"isam2_cost": isam_cost, "lm_iterations": st["iterations"], "lm_converged": converged}
            reason += f"; then batch LM from the iSAM2 estimate: {st['reason']}"
            log.info(
                "iSAM2 estimate not converged; batch LM from it: cost %.6g -> %.6g in %d iterations",
                isam_cost,
                2.0 * st["error_final"],
                st["iterations"],
            )
        upd = np.asarray(self.update_s)
        info = {
            "reason": reason,
            "converged": converged,
            "gauss_newton_relative_decrease": decrease,
            "isam2_cost": isam_cost,
            "final_batch_lm": final_batch,
            "extra_updates": extra,
            "update_latency_s": upd,
            "build_latency_s": np.asarray(self.build_s),
            "latency_median_s": float(np.median(upd)) if upd.size else math.nan,
            "latency_max_s": float(upd.max()) if upd.size else math.nan,
            "recoveries": self.recoveries,
            "qr": self.qr,
        }
        return estimate, info


def solve_isam2_native(problem: PVGOProblem, cfg: BackendConfig) -> PVGOResult:
    """Incremental: one ISAM2.update per frame on the native graph (frame k: pair k-1 and the loop
    edges closing at k), then `NativeIsam2.finish`."""
    t0 = time.perf_counter()
    validate_problem(problem)
    run = NativeIsam2(problem, cfg)
    loops_at: dict[int, list[int]] = {}
    for n, e in enumerate(problem.loops):
        loops_at.setdefault(max(e.i, e.j), []).append(n)
    for k in range(problem.num_frames):
        run.add_frame(k, loops_at.get(k, []))
    estimate, info = run.finish()
    cost_initial = 2.0 * run.graph.error(run.initial)
    return make_result(
        problem,
        run.graph,
        run.index,
        estimate,
        cost_initial,
        problem.num_frames,
        info.pop("converged"),
        t0,
        "isam2",
        info,
    )
