"""Build the PVGO factor graph of a PVGOProblem (DESIGN.md sections 2 and 7).

Which factor computes which constraint is in factors/pvgo.py; this module decides the noise
model of every factor (weights or per-edge covariances), the initial values, and records in a
FactorIndex which graph slot holds which constraint of which frame pair.

Covariances (BackendConfig.use_covariances): C_VO and loops take their [6, 6] covariance;
C_IMU^R the [dR, dR] block of the preintegration covariance; C_txv and C_dv its [dp, dp] and
[dv, dv] blocks, rotated into the world frame with the dead-reckoned R_k (a Gaussian noise
model cannot depend on the state; the dp-dv cross-correlation is dropped because the two
constraints are separate factors with separate weights in the paper).

IMU biases (BackendConfig.imu_bias 'estimate', the default): a bias state B(k) per frame
(gtsam.imuBias.ConstantBias, [acc, gyro], relative to the biases the preintegration used), a
random walk BetweenFactorConstantBias between B(k) and B(k+1) with sigma = random_walk sqrt(dt_k) (on
the absolute bias: where the front-end's biases b_hat change between pairs, PVGOProblem.bias_hat, the walk
is measured at b_hat_k - b_hat_k+1; a denoiser whose estimate moves faster than the sensor's walk would
otherwise force the bias states to undo that move against their random walk),
a weak prior on B(0), and the three IMU constraints in their bias-aware form (factors/kernels.py).
Why the paper's three constraints with first-order bias Jacobians rather than GTSAM's ImuFactor /
CombinedImuFactor: those put rotation, position and velocity under one 9-D noise model, while
the paper (and the learning's U) weighs C_IMU^R, C_txv and C_dv separately (w3, w4, w2) and keeps
C_txv / C_dv in the world frame; with isotropic weights the two are the same cost (a rotation does
not change an isotropic norm), which tests/factors check against ImuFactor on the same preintegrated
measurement. The random walk is physical (the sensor's datasheet density) in both noise modes;
the prior on B(0) is weak, a gauge (backend.bias_prior_sigma_*: 1 rad/s, 5 m/s^2): with the paper's
weights the IMU terms carry ~10^4 x less information than the IMU's noise warrants, and a
physical prior (0.01 rad/s) held the bias at zero where the denoiser had not seen it (real V1_02
IMU render: gyro bias error 0.079 rad/s left as it was; with the weak prior 0.014,
docs/imu_bias.md). `none` is exactly the paper's four-constraint graph.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from factors import noise, pvgo
from factors.pvgo import B, V, X
from islam_gtsam.backend.problem import INVALID_IMU_SIGMA, PVGOProblem, PVGOResult
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import compose_chain

log = logging.getLogger(__name__)

KINDS = ("vo", "imu_rot", "tv", "dv", "loop", "prior", "bias")


def bias_steps(problem: PVGOProblem) -> np.ndarray | None:
    """[N-1, 6] measurements of the bias random walks B(k) -> B(k+1): b_hat_k - b_hat_k+1 of the
    front-end's per-pair biases (PVGOProblem.bias_hat; the last frame's state takes the last pair's
    b_hat), so that b_hat + B follows the sensor's random walk; None when the problem has no bias_hat
    (every walk measured at zero)."""
    if problem.bias_hat is None:
        return None
    b = np.asarray(problem.bias_hat, dtype=np.float64)
    nxt = np.concatenate([b[1:], b[-1:]])
    return b - nxt


def bias_enabled(problem: PVGOProblem, cfg: BackendConfig) -> bool:
    """Whether the graph has bias states: imu_bias 'estimate' and the problem carries bias Jacobians."""
    if cfg.imu_bias not in ("none", "estimate"):
        raise IslamError(f"unknown backend.imu_bias '{cfg.imu_bias}'; choose none or estimate")
    if cfg.imu_bias == "none":
        return False
    if problem.bias_jac is None:
        log.info("backend.imu_bias is 'estimate' but the problem carries no bias Jacobians: no bias states")
        return False
    return True


@dataclass
class FactorIndex:
    """What each slot of the graph is.

    Attributes:
        kinds: per factor slot, one of KINDS.
        frames: per slot (i, j), the frames it links (priors: (k, k)).
        measurement: per slot, the index of its measurement: the pair k for vo/imu_rot/tv/dv/bias
            (the random walk B(k) -> B(k+1)), the position in problem.loops for loop, 0 (pose),
            1 (velocity) or 2 (bias) for prior.
        models: per slot, the noise model the factor was built with.
        has_bias: whether the graph has bias states B(k) (its IMU constraints are the bias-aware ones).
    """

    kinds: list[str] = field(default_factory=list)
    frames: list[tuple[int, int]] = field(default_factory=list)
    measurement: list[int] = field(default_factory=list)
    models: list[gtsam.noiseModel.Base] = field(default_factory=list)
    has_bias: bool = False

    def append(self, kind: str, i: int, j: int, m: int, model: gtsam.noiseModel.Base) -> None:
        self.kinds.append(kind)
        self.frames.append((i, j))
        self.measurement.append(m)
        self.models.append(model)

    def __len__(self) -> int:
        return len(self.kinds)

    def slots(self, kind: str) -> np.ndarray:
        """Graph slots of one kind, [M] int."""
        return np.array([s for s, k in enumerate(self.kinds) if k == kind], dtype=np.int64)

    def residual_sums(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> dict[str, float]:
        """Per kind, 2 * sum of factor errors: the sum of squared whitened residuals (robust cost for
        robust loops), so the values add up to the total cost L = 2 * graph.error()."""
        sums = dict.fromkeys(KINDS, 0.0)
        for slot, kind in enumerate(self.kinds):
            sums[kind] += 2.0 * graph.at(slot).error(values)
        return sums


@dataclass
class ImuConstants:
    """Per-pair constants derived once from the problem (float64).

    Attributes:
        R_world_body_dr: [N, 3, 3] dead-reckoned orientation (given, or chained from dR).
        dp_world: [N-1, 3] R_dr_k dp_k + g dt^2 / 2 (imu_frame dead_reckoning).
        dv_world: [N-1, 3] R_dr_k dv_k + g dt (imu_frame dead_reckoning).
    """

    R_world_body_dr: np.ndarray
    dp_world: np.ndarray
    dv_world: np.ndarray


def dead_reckoned_rotations(problem: PVGOProblem) -> np.ndarray:
    """R_world_body [N, 3, 3]: the problem's own, or the first pose's rotation chained with dR."""
    if problem.R_world_body_dr is not None:
        return np.asarray(problem.R_world_body_dr, dtype=np.float64)
    return compose_chain(problem.T_world_body0[:3, :3], problem.dR_imu)


def imu_constants(problem: PVGOProblem) -> ImuConstants:
    """World-frame IMU deltas rotated by the dead-reckoned orientation, with gravity."""
    R = dead_reckoned_rotations(problem)
    dt = problem.dt_s[:, None]
    g = np.asarray(problem.gravity_world, dtype=np.float64)[None, :]
    dp_world = np.einsum("kij,kj->ki", R[:-1], problem.dp_imu) + 0.5 * dt**2 * g
    dv_world = np.einsum("kij,kj->ki", R[:-1], problem.dv_imu) + dt * g
    return ImuConstants(R, dp_world, dv_world)


# ---------------------------------------------------------------- noise models
def vo_weights(cfg: BackendConfig) -> tuple[float, float]:
    """(rotation, translation) weights of C_VO and of loop edges without a covariance: backend.w_vo_rot /
    w_vo_trans, each falling back to w_vo when unset. (0, 0) leaves C_VO out; one zero is an error."""
    w_rot = cfg.w_vo if cfg.w_vo_rot is None else cfg.w_vo_rot
    w_trans = cfg.w_vo if cfg.w_vo_trans is None else cfg.w_vo_trans
    for name, w in (("w_vo_rot", w_rot), ("w_vo_trans", w_trans)):
        if not np.isfinite(w) or w < 0:
            raise IslamError(f"backend.{name} (or w_vo) must be a finite number >= 0, got {w!r}")
    if (w_rot > 0) != (w_trans > 0):
        raise IslamError(
            f"backend.w_vo_rot {w_rot:g} and w_vo_trans {w_trans:g}: one of them is 0; set both to 0 "
            "(or w_vo 0) to leave C_VO out, or give both a positive weight"
        )
    return float(w_rot), float(w_trans)


def vo_sigmas(cfg: BackendConfig) -> np.ndarray:
    """[6] sigmas of C_VO in gtsam order [omega, v] (1 / vo_weights); C_VO must be enabled."""
    w_rot, w_trans = vo_weights(cfg)
    if w_rot <= 0:
        raise IslamError("backend.w_vo is 0: C_VO has no sigmas")
    return np.array([1.0 / w_rot] * 3 + [1.0 / w_trans] * 3)


class NoiseModels:
    """The noise model of every factor, one place for the graph and the linearization."""

    def __init__(self, problem: PVGOProblem, cfg: BackendConfig, consts: ImuConstants):
        self.problem, self.cfg, self.consts = problem, cfg, consts
        # a flagged IMU interval (problem.imu_valid False) whitened by the weights gets sigma
        # INVALID_IMU_SIGMA instead of 1/w: no information, as its sanitized covariance would give
        self._flagged = problem.imu_flagged()
        w_bad = 1.0 / INVALID_IMU_SIGMA
        self._iso_flagged = {
            "tv": noise.isotropic(w_bad, 3),
            "dv": noise.isotropic(w_bad, 3),
            "imu_rot": noise.rotation_only_pose3(w_bad),
            "imu_rot3": noise.isotropic(w_bad, 3),
        }
        want_cov = cfg.use_covariances
        self.cov_vo = problem.cov_vo if want_cov else None
        self.cov_imu = problem.cov_imu if want_cov else None
        if want_cov and problem.cov_vo is None and problem.cov_imu is None:
            log.warning("backend.use_covariances is set but the problem carries no covariances; using the weights")
        for name in ("w_vo", "w_dv", "w_imu_rot", "w_tv"):
            w = getattr(cfg, name)
            if not np.isfinite(w) or w < 0:
                raise IslamError(f"backend.{name} must be a finite number >= 0, got {w!r}")
        w_vo_rot, w_vo_trans = vo_weights(cfg)
        self._vo_on = w_vo_rot > 0
        # Shared weight models: one object for all factors of a kind (C_VO diagonal with w_vo_rot / w_vo_trans).
        self._iso = {
            "vo": noise.pose_diagonal(w_vo_rot, w_vo_trans) if self._vo_on else None,
            "tv": noise.isotropic(cfg.w_tv, 3) if cfg.w_tv > 0 else None,
            "dv": noise.isotropic(cfg.w_dv, 3) if cfg.w_dv > 0 else None,
            "imu_rot": noise.rotation_only_pose3(cfg.w_imu_rot) if cfg.w_imu_rot > 0 else None,
        }
        # C_VO's shared model, in the VO kernel (backend.vo_robust; 'none' = the Gaussian model itself)
        self._vo_iso = (
            noise.robust(self._iso["vo"], cfg.vo_robust, cfg.vo_robust_k) if self._iso["vo"] is not None else None
        )
        self._loop_iso = (
            noise.robust(self._iso["vo"], cfg.loop_robust, cfg.loop_robust_k) if self._iso["vo"] is not None else None
        )
        self._iso3_rot = noise.isotropic(cfg.w_imu_rot, 3) if cfg.w_imu_rot > 0 else None
        self.bias_steps = bias_steps(problem)
        for name in ("bias_prior_sigma_gyro", "bias_prior_sigma_acc", "bias_random_walk_gyro", "bias_random_walk_acc"):
            val = getattr(cfg, name)
            if not np.isfinite(val) or val <= 0:
                raise IslamError(f"backend.{name} must be a positive finite number, got {val!r}")

    def enabled(self, kind: str) -> bool:
        """A kind with weight 0 is left out of the graph (unless covariances are given for it)."""
        if kind == "vo":
            return self._vo_on or self.cov_vo is not None
        if kind == "loop":
            return self._vo_on or any(e.covariance is not None for e in self.problem.loops)
        if kind in ("imu_rot", "tv", "dv"):
            return self._iso[kind] is not None or self.cov_imu is not None
        return True

    def vo(self, k: int) -> gtsam.noiseModel.Base:
        """C_VO of pair k: its covariance or the weights, in backend.vo_robust's kernel (if any)."""
        if self.cov_vo is not None:
            return noise.robust(
                noise.gaussian(self.cov_vo[k], f"frame {k} factor vo"), self.cfg.vo_robust, self.cfg.vo_robust_k
            )
        return self._vo_iso

    def loop(self, n: int) -> gtsam.noiseModel.Base:
        edge = self.problem.loops[n]
        if edge.covariance is not None:
            base = noise.gaussian(edge.covariance, f"loop {n} (frames {edge.i}-{edge.j}) factor loop")
            return noise.robust(base, self.cfg.loop_robust, self.cfg.loop_robust_k)
        if self._loop_iso is None:
            raise IslamError(f"loop {n} has no covariance and backend.w_vo is 0; give a covariance or a weight")
        return self._loop_iso

    def imu_rot(self, k: int) -> gtsam.noiseModel.Base:
        if self.cov_imu is not None:
            return noise.rotation_only_pose3(rot_cov=self.cov_imu[k][:3, :3], what=f"frame {k} factor imu_rot")
        return self._iso_flagged["imu_rot"] if self._flagged[k] else self._iso["imu_rot"]

    def _world_block(self, k: int, sl: slice, kind: str) -> gtsam.noiseModel.Base:
        R = self.consts.R_world_body_dr[k]
        cov = noise.check_covariance(self.cov_imu[k][sl, sl], f"frame {k} factor {kind}")
        return noise.gaussian(R @ cov @ R.T, f"frame {k} factor {kind}")

    def tv(self, k: int) -> gtsam.noiseModel.Base:
        if self.cov_imu is not None:
            return self._world_block(k, slice(3, 6), "tv")
        return self._iso_flagged["tv"] if self._flagged[k] else self._iso["tv"]

    def dv(self, k: int) -> gtsam.noiseModel.Base:
        if self.cov_imu is not None:
            return self._world_block(k, slice(6, 9), "dv")
        return self._iso_flagged["dv"] if self._flagged[k] else self._iso["dv"]

    def imu_rot3(self, k: int) -> gtsam.noiseModel.Base:
        """3-D model of the bias-aware C_IMU^R (a CustomFactor with a 3-D residual)."""
        if self.cov_imu is not None:
            return noise.gaussian(self.cov_imu[k][:3, :3], f"frame {k} factor imu_rot")
        return self._iso_flagged["imu_rot3"] if self._flagged[k] else self._iso3_rot

    def bias_walk(self, k: int) -> gtsam.noiseModel.Base:
        """Random walk B(k) -> B(k+1): sigma = density sqrt(dt_k), [acc, gyro]."""
        c = self.cfg
        sq = math.sqrt(float(self.problem.dt_s[k]))
        return gtsam.noiseModel.Diagonal.Sigmas(
            np.array([c.bias_random_walk_acc * sq] * 3 + [c.bias_random_walk_gyro * sq] * 3)
        )

    def bias_prior(self) -> gtsam.noiseModel.Base:
        """The weak prior on B(0), [acc, gyro] (physical sigmas; module doc)."""
        c = self.cfg
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([c.bias_prior_sigma_acc] * 3 + [c.bias_prior_sigma_gyro] * 3))

    def prior_pose(self) -> gtsam.noiseModel.Base:
        c = self.cfg
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([c.prior_sigma_rot] * 3 + [c.prior_sigma_pos_m] * 3))

    def prior_vel(self) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Isotropic.Sigma(3, self.cfg.prior_sigma_vel_m_s)


# ---------------------------------------------------------------- factors
def add_pair_factors(
    graph: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    problem: PVGOProblem,
    cfg: BackendConfig,
    models: NoiseModels,
    k: int,
) -> None:
    """Append the factors of frame pair k (k -> k+1) to `graph` and `index` (with bias states when
    index.has_bias: the bias-aware IMU constraints and the random walk B(k) -> B(k+1))."""
    consts = models.consts
    vo_ok = problem.vo_valid is None or bool(problem.vo_valid[k])
    J = problem.bias_jac[k] if index.has_bias else None
    R_ref = None if cfg.imu_frame == "graph" else consts.R_world_body_dr[k]
    if vo_ok and models.enabled("vo"):
        m = models.vo(k)
        graph.add(pvgo.vo_factor(k, k + 1, problem.T_vo[k], m))
        index.append("vo", k, k + 1, k, m)
    if models.enabled("imu_rot"):
        if J is None:
            m = models.imu_rot(k)
            graph.add(pvgo.imu_rot_factor(k, problem.dR_imu[k], m))
        else:
            m = models.imu_rot3(k)
            graph.add(pvgo.imu_rot_bias_factor(k, problem.dR_imu[k], J, m))
        index.append("imu_rot", k, k + 1, k, m)
    dt = float(problem.dt_s[k])
    if models.enabled("tv"):
        m = models.tv(k)
        if J is not None:
            graph.add(pvgo.tv_factor(k, dt, problem.dp_imu[k], problem.gravity_world, m, R_ref, J))
        elif cfg.imu_frame == "graph":
            graph.add(pvgo.tv_graph_factor(k, dt, problem.dp_imu[k], problem.gravity_world, m))
        else:
            graph.add(pvgo.tv_dead_reckoning_factor(k, dt, consts.dp_world[k], m))
        index.append("tv", k, k + 1, k, m)
    if models.enabled("dv"):
        m = models.dv(k)
        if J is not None:
            graph.add(pvgo.dv_factor(k, dt, problem.dv_imu[k], problem.gravity_world, m, R_ref, J))
        elif cfg.imu_frame == "graph":
            graph.add(pvgo.dv_graph_factor(k, dt, problem.dv_imu[k], problem.gravity_world, m))
        else:
            graph.add(pvgo.dv_dead_reckoning_factor(k, consts.dv_world[k], m))
        index.append("dv", k, k + 1, k, m)
    if index.has_bias:
        m = models.bias_walk(k)
        graph.add(pvgo.bias_between_factor(k, m, None if models.bias_steps is None else models.bias_steps[k]))
        index.append("bias", k, k + 1, k, m)


def add_loop_factor(
    graph: gtsam.NonlinearFactorGraph, index: FactorIndex, problem: PVGOProblem, models: NoiseModels, n: int
) -> None:
    """Append loop edge n of problem.loops."""
    edge = problem.loops[n]
    m = models.loop(n)
    graph.add(pvgo.vo_factor(edge.i, edge.j, edge.T_bi_bj, m))
    index.append("loop", edge.i, edge.j, n, m)


def add_priors(
    graph: gtsam.NonlinearFactorGraph,
    index: FactorIndex,
    models: NoiseModels,
    k: int,
    T_world_body: np.ndarray,
    v_world: np.ndarray | None,
) -> None:
    """Prior on X(k) (and V(k) when v_world is given): the gauge anchor."""
    m = models.prior_pose()
    T = np.asarray(T_world_body, dtype=np.float64)
    graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()), m))
    index.append("prior", k, k, 0, m)
    if v_world is not None:
        m = models.prior_vel()
        graph.add(gtsam.PriorFactorPoint3(V(k), np.asarray(v_world, dtype=np.float64).copy(), m))
        index.append("prior", k, k, 1, m)


def add_bias_prior(
    graph: gtsam.NonlinearFactorGraph, index: FactorIndex, models: NoiseModels, k: int, bias: np.ndarray | None = None
) -> None:
    """The weak prior on B(k) (at `bias` [6], default zero: the preintegration's own biases)."""
    m = models.bias_prior()
    graph.add(pvgo.bias_prior_factor(k, np.zeros(6) if bias is None else bias, m))
    index.append("prior", k, k, 2, m)


# ---------------------------------------------------------------- initial values
def _vo_ok(problem: PVGOProblem, k: int) -> bool:
    return problem.vo_valid is None or bool(problem.vo_valid[k])


def _imu_step(problem: PVGOProblem, k: int, T_k: np.ndarray, v_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IMU dead reckoning of one pair from (T_k, v_k), gravity with the current R_k: (T_k+1, v_k+1)."""
    dt = float(problem.dt_s[k])
    g = np.asarray(problem.gravity_world, dtype=np.float64)
    R_k, t_k = T_k[:3, :3], T_k[:3, 3]
    T_next = np.eye(4)
    T_next[:3, :3] = R_k @ problem.dR_imu[k]
    T_next[:3, 3] = t_k + v_k * dt + R_k @ problem.dp_imu[k] + 0.5 * g * dt * dt
    return T_next, v_k + R_k @ problem.dv_imu[k] + g * dt


def predict_next(
    problem: PVGOProblem,
    cfg: BackendConfig,
    k: int,
    T_k: np.ndarray,
    v_k: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Predict (T_world_bk+1 [4, 4], v_world_k+1 [3]) from frame k's current estimate by cfg.init.

    'imu': IMU dead reckoning with gravity from the current R_k. 'vo': the pose T_k T_vo_k (IMU
    dead reckoning where the VO edge is invalid), the velocity propagated by one IMU step. One step
    from an estimate that the solver keeps correcting (iSAM2, windows) cannot drift; for a whole
    trajectory use initial_states.
    """
    T_imu, v_imu = _imu_step(problem, k, T_k, v_k)
    if cfg.init == "vo" and _vo_ok(problem, k):
        return T_k @ problem.T_vo[k], v_imu
    return T_imu, v_imu


def initial_velocity0(problem: PVGOProblem) -> np.ndarray:
    """v_world0 when known, else the first VO displacement over dt (zero without a first VO edge)."""
    if problem.v_world0 is not None:
        return np.asarray(problem.v_world0, dtype=np.float64)
    R0 = problem.T_world_body0[:3, :3]
    if _vo_ok(problem, 0):
        return R0 @ problem.T_vo[0][:3, 3] / float(problem.dt_s[0])
    # Without VO nothing observes v0 before the solve: start at rest and let the graph fix it.
    return np.zeros(3)


def _velocity_at_end(problem: PVGOProblem, T: np.ndarray, time_s: np.ndarray, k: int, half: float) -> np.ndarray:
    """v_world at frame k from the chained positions of frames j..k (j: half seconds back, at least k-1):
    their mean velocity plus the IMU's velocity changes weighted by how late in the span they happen
    (v_k = v_mean + sum_l dv_l (mid_l - t_j) / (t_k - t_j) for piecewise-constant acceleration)."""
    j = min(int(np.searchsorted(time_s, time_s[k] - half)), k - 1)
    span = time_s[k] - time_s[j]
    v = (T[k, :3, 3] - T[j, :3, 3]) / span
    g = np.asarray(problem.gravity_world, dtype=np.float64)
    for m in range(j, k):
        dt = float(problem.dt_s[m])
        dv_world = T[m, :3, :3] @ problem.dv_imu[m] + g * dt
        v = v + dv_world * (time_s[m] + 0.5 * dt - time_s[j]) / span
    return v


def initial_states(problem: PVGOProblem, cfg: BackendConfig) -> tuple[np.ndarray, np.ndarray]:
    """Initial (T_world_body [N, 4, 4], v_world [N, 3]) by cfg.init.

    'imu': dead reckoning of the whole trajectory from the first pose and velocity. Its error grows
    with t^2 (accelerometer bias) and t^3 (gyro bias through gravity), so with an unknown bias it
    leaves LM kilometres from the minimum on sequences longer than a few seconds.

    'vo' (default): poses chained from the VO motions, IMU dead reckoning across pairs whose VO is
    invalid (from the velocity at the gap's start, _velocity_at_end); velocities are centered differences of the
    chained positions over +-cfg.init_velocity_window_s (at least the neighbouring frames), i.e. VO
    finite differences smoothed by a box filter, with v_world0 at frame 0 when known. The IMU's
    velocity deltas are left to the graph: rotated into the world with a chained rotation they would
    leak gravity through its drift (0.1 rad of VO heading drift is ~1 m/s^2), so VO alone gives the
    start and nothing in it drifts faster than VO.
    """
    n = problem.num_frames
    T = np.empty((n, 4, 4))
    v = np.empty((n, 3))
    T[0] = problem.T_world_body0
    v[0] = initial_velocity0(problem)
    if cfg.init != "vo":
        for k in range(n - 1):
            T[k + 1], v[k + 1] = _imu_step(problem, k, T[k], v[k])
        return T, v
    time_s = np.concatenate([[0.0], np.cumsum(problem.dt_s)])
    half = max(float(cfg.init_velocity_window_s), 0.0)
    v_gap = v[0]  # velocity an IMU-only stretch starts from
    for k in range(n - 1):
        if _vo_ok(problem, k):
            T[k + 1] = T[k] @ problem.T_vo[k]
            continue
        if k > 0 and _vo_ok(problem, k - 1):  # a gap starts: the velocity at frame k from the frames before
            v_gap = _velocity_at_end(problem, T, time_s, k, half)
        T[k + 1], v_gap = _imu_step(problem, k, T[k], v_gap)
    idx = np.arange(n)
    lo = np.minimum(np.searchsorted(time_s, time_s - half, side="left"), np.maximum(idx - 1, 0))
    hi = np.maximum(np.searchsorted(time_s, time_s + half, side="right") - 1, np.minimum(idx + 1, n - 1))
    t = T[:, :3, 3]
    v = (t[hi] - t[lo]) / (time_s[hi] - time_s[lo])[:, None]
    if problem.v_world0 is not None:
        v[0] = problem.v_world0
    return T, v


def imu_dead_reckoning(problem: PVGOProblem, cfg: BackendConfig) -> np.ndarray:
    """T_world_body [N, 4, 4] of the IMU alone, dead-reckoned with gravity from the first state."""
    imu_only = replace(problem, vo_valid=np.zeros(problem.num_frames - 1, dtype=bool))
    T, _ = initial_states(imu_only, replace(cfg, init="imu"))
    return T


def insert_states(
    values: gtsam.Values, T: np.ndarray, v: np.ndarray, frames: range | None = None, bias: np.ndarray | None = None
) -> None:
    """Insert X(k), V(k) (and B(k) when bias [N, 6] is given) for k in frames (default all) from
    [N, 4, 4] and [N, 3]."""
    for k in frames if frames is not None else range(T.shape[0]):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(T[k, :3, :3]), T[k, :3, 3].copy()))
        values.insert(V(k), np.asarray(v[k], dtype=np.float64).copy())
        if bias is not None:
            values.insert(B(k), gtsam.imuBias.ConstantBias(bias[k, :3].copy(), bias[k, 3:].copy()))


def extract_states(values: gtsam.Values, frames: range) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_body [M, 4, 4], v_world [M, 3]) of `frames` from a Values."""
    T = np.stack([values.atPose3(X(k)).matrix() for k in frames])
    v = np.stack([np.asarray(values.atPoint3(V(k)), dtype=np.float64) for k in frames])
    return T, v


def extract_biases(values: gtsam.Values, frames: range) -> np.ndarray | None:
    """B(k) of `frames` [M, 6] ([acc, gyro]), or None when the Values has no bias states."""
    if len(frames) == 0 or not values.exists(B(frames[0])):
        return None
    return np.stack([values.atConstantBias(B(k)).vector() for k in frames])


def result_from_values(
    problem: PVGOProblem,
    values: gtsam.Values,
    has_bias: bool,
    residual_norms: dict[str, float],
    cost: float,
    cost_initial: float,
    iterations: int,
    converged: bool,
    t0: float,
    solver: str,
    info: dict,
    what: str,
    logger: logging.Logger = log,
) -> PVGOResult:
    """The PVGOResult of a finished GTSAM solve (custom or native factors): the states (and biases)
    read from `values`, the wall time since t0 (time.perf_counter), and a warning naming `what`
    ('lm solve', 'isam2 (native)', ...) on `logger` when it did not converge."""
    T, v = extract_states(values, range(problem.num_frames))
    bias = extract_biases(values, range(problem.num_frames)) if has_bias else None
    if not converged:
        logger.warning(
            "PVGO %s did not converge (%s); cost %.6g -> %.6g", what, info.get("reason", "?"), cost_initial, cost
        )
    return PVGOResult(
        T_world_body=T,
        v_world=v,
        cost=cost,
        cost_initial=cost_initial,
        residual_norms=residual_norms,
        iterations=iterations,
        converged=converged,
        time_s=time.perf_counter() - t0,
        solver=solver,
        info=info,
        bias=bias,
    )


# ---------------------------------------------------------------- the whole graph
def build_graph(
    problem: PVGOProblem,
    cfg: BackendConfig,
    *,
    validate: bool = True,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, FactorIndex]:
    """The full PVGO: priors on frame 0, the factors of every pair, every loop edge.

    Returns:
        (graph, initial values from cfg.init, FactorIndex of the graph's slots).
    """
    from islam_gtsam.backend.validate import check_graph, validate_problem

    if validate:
        validate_problem(problem)
    models = NoiseModels(problem, cfg, imu_constants(problem))
    graph = gtsam.NonlinearFactorGraph()
    index = FactorIndex(has_bias=bias_enabled(problem, cfg))
    add_priors(graph, index, models, 0, problem.T_world_body0, problem.v_world0)
    if index.has_bias:
        add_bias_prior(graph, index, models, 0)
    for k in range(problem.num_frames - 1):
        add_pair_factors(graph, index, problem, cfg, models, k)
    if models.enabled("loop"):
        for n in range(len(problem.loops)):
            add_loop_factor(graph, index, problem, models, n)
    T0, v0 = initial_states(problem, cfg)
    values = gtsam.Values()
    insert_states(values, T0, v0, bias=np.zeros((problem.num_frames, 6)) if index.has_bias else None)
    if validate:
        check_graph(graph, values)
    return graph, values, index
