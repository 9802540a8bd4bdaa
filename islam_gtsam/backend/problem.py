"""The back-end's input: per-frame-pair measurements of the PVGO (DESIGN.md section 2).

All arrays are float64 numpy. Frame pair k links nodes k and k+1 (k = 0..N-2).
IMU deltas are preintegrated per camera interval from a zero state in the body frame of
frame k, without gravity and without the v_k * dt term: the graph adds those
(Δp̂^world = R_k Δp_k + ½ g Δt², Δv̂^world = R_k Δv_k + g Δt for imu_frame 'graph').
Covariances use gtsam tangent orders: Pose3 [omega, v]; IMU [dR, dp, dv] (NavState order).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# sigma (rad, m, m/s) of the IMU terms of a flagged interval (imu_valid False) when the graph uses the
# config weights: the same "no information" as the covariance frontend.measurements.sanitize gives
# it (INVALID_SIGMA there; equal, tested), so a flagged interval weighs the same with or without
# backend.use_covariances and never enters at full weight
INVALID_IMU_SIGMA = 1e3


@dataclass(frozen=True)
class LoopEdge:
    """A relative-pose constraint between non-consecutive frames i < j: T_bi_bj [4, 4]."""

    i: int
    j: int
    T_bi_bj: np.ndarray
    covariance: np.ndarray | None = None  # [6, 6] gtsam order, None = isotropic weight w_vo
    learned: bool = False  # measured by the VO network (loop.measurement network): live during learning


@dataclass
class PVGOProblem:
    """Measurements of N frames.

    Attributes:
        dt_s: [N-1] camera intervals.
        T_vo: [N-1, 4, 4] VO motion T_bk_bk+1, already conjugated into the body frame.
        dR_imu: [N-1, 3, 3] preintegrated rotation R_bk_bk+1.
        dp_imu: [N-1, 3] preintegrated position delta in body frame k (zero start velocity, no gravity).
        dv_imu: [N-1, 3] preintegrated velocity delta in body frame k (no gravity).
        gravity_world: [3] gravity in the world frame.
        T_world_body0: [4, 4] prior (and gauge anchor) on the first pose.
        v_world0: [3] prior on the first velocity, or None when unknown.
        R_world_body_dr: [N, 3, 3] the IMU's own dead-reckoned orientation (used by
            imu_frame 'dead_reckoning' and by IMU initialization), or None.
        cov_vo: [N-1, 6, 6] VO covariances (gtsam order) or None.
        cov_imu: [N-1, 9, 9] preintegration covariances [dR, dp, dv] or None.
        vo_valid: [N-1] bool; False drops the VO edge of that pair (IMU-only edge).
        imu_valid: [N-1] bool, or None (all valid); False marks an implausible IMU interval: its IMU
            terms are whitened with sigma INVALID_IMU_SIGMA wherever the weights (not cov_imu) whiten
            them (graph.NoiseModels, pypose_backend.problem_weights; cov_imu of a flagged interval is
            already that uninformative, see frontend.measurements.sanitize).
        loops: loop edges.
        bias_jac: [N-1, 9, 6] first-order bias Jacobians of the deltas, rows [dR (right
            perturbation), dp, dv] in body frame k, columns [b_acc, b_gyro] (gtsam ConstantBias order;
            frontend/preintegration.py), or None: backend.imu_bias 'estimate' needs them.
        bias_hat: [N-1, 6] the biases ([acc, gyro]) the preintegration of pair k removed (the front-end's
            estimate, e.g. the IMU denoiser's bias filter), or None (zero, or constant over the sequence).
            The bias states are relative to them, and the sensor's random walk is on the absolute bias
            b_hat_k + B(k): where the front-end's estimate changes between pairs, the walk B(k) -> B(k+1)
            is measured at b_hat_k - b_hat_k+1 (graph.py).
    """

    dt_s: np.ndarray
    T_vo: np.ndarray
    dR_imu: np.ndarray
    dp_imu: np.ndarray
    dv_imu: np.ndarray
    gravity_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    T_world_body0: np.ndarray = field(default_factory=lambda: np.eye(4))
    v_world0: np.ndarray | None = None
    R_world_body_dr: np.ndarray | None = None
    cov_vo: np.ndarray | None = None
    cov_imu: np.ndarray | None = None
    vo_valid: np.ndarray | None = None
    imu_valid: np.ndarray | None = None
    loops: list[LoopEdge] = field(default_factory=list)
    bias_jac: np.ndarray | None = None
    bias_hat: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.dt_s.shape[0]) + 1

    def imu_flagged(self) -> np.ndarray:
        """[N-1] bool: True where the IMU interval is flagged (imu_valid False)."""
        if self.imu_valid is None:
            return np.zeros(self.num_frames - 1, dtype=bool)
        return ~np.asarray(self.imu_valid, dtype=bool).reshape(self.num_frames - 1)


def frame_bias_hat(problem: PVGOProblem) -> np.ndarray | None:
    """[N, 6] per frame the biases the preintegration removed: pair k's bias_hat for frame k, the last
    pair's for the last frame (as graph.bias_steps pairs them with the bias states), or None."""
    if problem.bias_hat is None:
        return None
    b = np.asarray(problem.bias_hat, dtype=np.float64).reshape(problem.num_frames - 1, 6)
    return np.concatenate([b, b[-1:]])


@dataclass
class PVGOResult:
    """The solved graph P* and how the solve went.

    Attributes:
        T_world_body: [N, 4, 4] optimized poses.
        v_world: [N, 3] optimized velocities.
        bias: [N, 6] optimized IMU biases ([acc, gyro], relative to the biases the preintegration
            used) with backend.imu_bias 'estimate', else None.
        cost: final L (= 2 * graph.error()).
        cost_initial: L at the initial values.
        residual_norms: {'vo', 'dv', 'imu_rot', 'tv', 'loop', 'prior'} -> sum of squared whitened residuals.
        iterations: solver iterations (or updates for iSAM2).
        converged: whether the stopping criterion was met (never silently False).
        time_s: wall time of the solve.
        solver: 'lm' | 'isam2' | 'window' | 'pypose-lm'.
        info: solver-specific extras (e.g. iSAM2 per-update latencies).
        bias_hat: [N, 6] per frame, the biases the preintegration removed (PVGOProblem.bias_hat of
            pair k for frame k, the last pair's for the last frame; `frame_bias_hat`), or None (zero):
            `bias_hat + bias` is the estimate of the sensor's absolute bias. solvers.solve sets it.
    """

    T_world_body: np.ndarray
    v_world: np.ndarray
    cost: float
    cost_initial: float
    residual_norms: dict[str, float]
    iterations: int
    converged: bool
    time_s: float
    solver: str
    info: dict = field(default_factory=dict)
    bias: np.ndarray | None = None
    bias_hat: np.ndarray | None = None

    def absolute_bias(self) -> np.ndarray | None:
        """[N, 6] the estimated absolute biases ([acc, gyro]): bias_hat + bias, or None without bias states."""
        if self.bias is None:
            return None
        return self.bias if self.bias_hat is None else self.bias + self.bias_hat

    def summary(self) -> dict:
        """The JSON-able summary of the solve (metrics.json 'backend', report.md)."""
        absolute = self.absolute_bias()
        extra = (
            {}
            if self.bias is None or absolute is None
            else {
                # estimated IMU biases ([acc, gyro], on top of the denoiser's correction): first and last frame, mean
                "bias_first": self.bias[0].tolist(),
                "bias_last": self.bias[-1].tolist(),
                "bias_mean": self.bias.mean(0).tolist(),
                # the absolute bias (b_hat + B, what the sensor's bias is estimated to be), mean over frames
                "bias_abs_mean": absolute.mean(0).tolist(),
            }
        )
        return {
            **extra,
            "solver": self.solver,
            "cost_initial": self.cost_initial,
            "cost": self.cost,
            "residuals": dict(self.residual_norms),
            "iterations": self.iterations,
            "converged": self.converged,
            "time_s": self.time_s,
            "reason": self.info.get("reason", ""),
        }
