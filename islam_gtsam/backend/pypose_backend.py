"""The PVGO of DESIGN.md section 2 in torch float64, solved by PyPose's Levenberg-Marquardt.

Same residuals, weights, priors and robust loop kernel as the GTSAM graph, so both back-ends
minimize the same L (= 2 * graph.error()) and reach the same P* from the same start.
The solver is `pypose.optim.LM` with the Cholesky solver and the TrustRegion strategy, as in
the paper. PyPose's LM is dense (functorch Jacobian, dense J^T J and Cholesky): memory grows as
N^2 and time as N^3, so it is for small problems and for differentiable use; a size bound
(BackendConfig.pypose_max_jacobian_mb) turns a hopeless solve into a clear error.

Tangent orders at the boundary (DESIGN.md section 4), all through islam_gtsam.geometry.convert:
- poses cross as matrices -> pypose SE3 LieTensors [t, quat_xyzw] and back;
- pypose's se3 Log is [tau, phi] (translation first), gtsam's Pose3 Logmap [omega, v]: the 6-D
  residuals here (vo, loop, prior_pose) are in PYPOSE order, and every 6x6 covariance /
  information matrix coming from the problem (gtsam order) is permuted with
  `information_gtsam_to_pypose` before it whitens them; prior sigmas likewise with
  `tangent_gtsam_to_pypose`. Isotropic weights are order-free.
- 3-D residuals (imu_rot, tv, dv, prior_vel) have the same order in both libraries.

`pvgo_residuals_torch` is also the differentiable residual function for the learning code
(one-step gradient at a fixed P*, and the unrolled baseline): gradients flow to the
measurement tensors as well as to the state.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from islam_gtsam.backend.problem import INVALID_IMU_SIGMA, PVGOProblem, PVGOResult

if TYPE_CHECKING:  # torch is imported lazily at run time: the GTSAM-only paths never load it
    import torch
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry import convert

log = logging.getLogger(__name__)

# Residual groups, in the order the model returns them to pypose.optim.LM.
RESIDUAL_KEYS = ("vo", "imu_rot", "tv", "dv", "loop", "prior_pose", "prior_vel", "bias", "prior_bias")
# Which PVGOResult.residual_norms entry each group adds to.
NORM_KEYS = {
    "vo": "vo",
    "imu_rot": "imu_rot",
    "tv": "tv",
    "dv": "dv",
    "loop": "loop",
    "prior_pose": "prior",
    "prior_vel": "prior",
    "bias": "bias",
    "prior_bias": "prior",
}


@dataclass
class PVGOTensors:
    """The measurements of a PVGOProblem as torch tensors (M = N-1 frame pairs, K valid VO edges, L loops).

    Attributes:
        dt_s: [M] camera intervals.
        vo_index: [K] long, the frame pair k of each VO edge (invalid VO edges are left out).
        T_vo: pypose SE3 [K, 7], T_bk_bk+1.
        dR: pypose SO3 [M, 4]; dp, dv: [M, 3] body-frame preintegrated deltas (no gravity).
        gravity_world: [3].
        R_dr: pypose SO3 [N, 4] dead-reckoned orientation (the problem's, else dR chained from the
            first pose, as the GTSAM graph does); used by imu_frame 'dead_reckoning'.
        loop_i, loop_j: [L] long; T_loop: pypose SE3 [L, 7], T_bi_bj.
        T_prior: pypose SE3 [1, 7]; v_prior: [1, 3] or None.
        bias_jac: [M, 9, 6] first-order bias Jacobians of the deltas (PVGOProblem.bias_jac), or None.
        bias_step: [M, 6] measurements of the bias random walks (graph.bias_steps: b_hat_k - b_hat_k+1),
            or None (zero).
    """

    dt_s: Any
    vo_index: Any
    T_vo: Any
    dR: Any
    dp: Any
    dv: Any
    gravity_world: Any
    R_dr: Any
    loop_i: Any
    loop_j: Any
    T_loop: Any
    T_prior: Any
    v_prior: Any
    bias_jac: Any = None
    bias_step: Any = None


@dataclass
class PVGOWeights:
    """Whitening of each residual group: a float w (whitened = w r, sigma = 1/w), a tensor w [d] of
    per-component weights (a diagonal model, whitened = w * r; C_VO with w_vo_rot != w_vo_trans), or a
    tensor W [..., d, d] of square-root information per edge (whitened = W r), 6-D ones in pypose order.

    loop_robust / loop_robust_k: the loop-edge kernel ('none' | 'huber' | 'cauchy'), applied to
    the squared whitened norm s of each edge as rho(s) = 2 * gtsam's loss(sqrt(s)), so the cost
    is exactly 2 * graph.error() of the GTSAM graph. vo_robust / vo_robust_k: the same for the C_VO
    edges (backend.vo_robust).
    """

    vo: Any
    imu_rot: Any
    tv: Any
    dv: Any
    loop: Any
    prior_pose: Any
    prior_vel: Any
    loop_robust: str = "none"
    loop_robust_k: float = 1.345
    vo_robust: str = "none"
    vo_robust_k: float = 1.0
    bias: Any = 1.0  # random walk B(k) -> B(k+1): [M, 6, 6] diagonal square-root information ([acc, gyro])
    prior_bias: Any = 1.0  # weak prior on B(0): [1, 6, 6]


# ---------------------------------------------------------------- numpy -> torch
def problem_tensors(problem: PVGOProblem, dtype: Any = None, device: str = "cpu") -> PVGOTensors:
    """Convert the problem's measurements (gtsam conventions, numpy) to torch tensors."""
    import torch

    dtype = dtype or torch.float64
    M = problem.num_frames - 1
    valid = np.ones(M, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    vo_index = np.flatnonzero(valid)

    def t(a: np.ndarray) -> "torch.Tensor":
        return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype, device=device)

    loops = problem.loops
    T_loop = np.stack([e.T_bi_bj for e in loops]) if loops else np.zeros((0, 4, 4))
    from islam_gtsam.backend.graph import bias_steps, dead_reckoned_rotations

    R_dr = convert.so3_lietensor_from_matrix(dead_reckoned_rotations(problem), dtype=dtype, device=device)
    return PVGOTensors(
        dt_s=t(problem.dt_s),
        vo_index=torch.as_tensor(vo_index, dtype=torch.long, device=device),
        T_vo=convert.se3_lietensor_from_matrix(
            np.asarray(problem.T_vo)[vo_index].reshape(-1, 4, 4), dtype=dtype, device=device
        ),
        dR=convert.so3_lietensor_from_matrix(problem.dR_imu, dtype=dtype, device=device),
        dp=t(problem.dp_imu),
        dv=t(problem.dv_imu),
        gravity_world=t(problem.gravity_world),
        R_dr=R_dr,
        loop_i=torch.as_tensor([e.i for e in loops], dtype=torch.long, device=device),
        loop_j=torch.as_tensor([e.j for e in loops], dtype=torch.long, device=device),
        T_loop=convert.se3_lietensor_from_matrix(T_loop, dtype=dtype, device=device),
        T_prior=convert.se3_lietensor_from_matrix(problem.T_world_body0[None], dtype=dtype, device=device),
        v_prior=None if problem.v_world0 is None else t(np.asarray(problem.v_world0)[None]),
        bias_jac=None if problem.bias_jac is None else t(problem.bias_jac),
        bias_step=None if problem.bias_hat is None else t(bias_steps(problem)),
    )


def _sqrt_information(cov: np.ndarray, what: str) -> np.ndarray:
    """Upper-triangular W with W^T W = cov^-1 (gtsam's convention), [d, d]; IslamError if not SPD."""
    cov = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(cov)):
        raise IslamError(f"{what}: covariance has NaN or infinite entries; fix the measurement source")
    try:
        return np.linalg.cholesky(np.linalg.inv(0.5 * (cov + cov.T))).T
    except np.linalg.LinAlgError:
        raise IslamError(f"{what}: covariance is not positive definite") from None


def _batched_sqrt_information(covs: np.ndarray, factor: str, frames: np.ndarray) -> np.ndarray:
    return (
        np.stack([_sqrt_information(c, f"frame {k} factor {factor}") for c, k in zip(covs, frames)])
        if len(covs)
        else np.zeros((0,) + np.shape(covs)[1:])
    )


def problem_weights(
    problem: PVGOProblem,
    cfg: BackendConfig,
    R_world_ref: np.ndarray | None = None,
    dtype: Any = None,
    device: str = "cpu",
) -> PVGOWeights:
    """`_config_weights`, with a flagged IMU interval (problem.imu_valid False) whitened by sigma
    INVALID_IMU_SIGMA wherever the IMU groups use the config weights (as graph.NoiseModels)."""
    import torch

    weights = _config_weights(problem, cfg, R_world_ref, dtype, device)
    if problem.cov_imu is not None and cfg.use_covariances:  # the sanitized covariance already says it
        return weights
    return dataclasses.replace(
        weights, **_imu_weights(problem, cfg, lambda a: torch.as_tensor(a, dtype=dtype or torch.float64, device=device))
    )


def _config_weights(
    problem: PVGOProblem,
    cfg: BackendConfig,
    R_world_ref: np.ndarray | None = None,
    dtype: Any = None,
    device: str = "cpu",
) -> PVGOWeights:
    """Whitening of every residual group from the config weights or the problem's covariances.

    Follows islam_gtsam.backend.graph.NoiseModels exactly. With `cfg.use_covariances`, VO / loop
    covariances (gtsam [omega, v]) are permuted to pypose order; the IMU covariance [dR, dp, dv]
    gives its rotation block to C_IMU^R and its dp / dv blocks, rotated into the world by the
    fixed reference orientation `R_world_ref` [N, 3, 3] (default: the dead-reckoned one), to the
    world-frame C_txv / C_dv residuals. A covariance the problem lacks falls back to the weight;
    loop edges without a covariance use C_VO's weights (graph.vo_weights: w_vo_rot / w_vo_trans, else w_vo).
    """
    import torch

    dtype = dtype or torch.float64

    def t(a: np.ndarray) -> "torch.Tensor":
        return torch.as_tensor(a, dtype=dtype, device=device)

    sig_pose = np.array([cfg.prior_sigma_rot] * 3 + [cfg.prior_sigma_pos_m] * 3)  # gtsam order
    prior_pose = t(np.diag(1.0 / convert.tangent_gtsam_to_pypose(sig_pose)))
    prior_vel = 1.0 / cfg.prior_sigma_vel_m_s
    M = problem.num_frames - 1
    valid = np.ones(M, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    vo_frames = np.flatnonzero(valid)
    from islam_gtsam.backend import graph as G

    # C_VO's weights (backend.w_vo_rot / w_vo_trans, else w_vo): a float when isotropic (the paper's), else
    # a [6] vector in pypose order [tau, phi] = [translation, rotation]
    w_vo_rot, w_vo_trans = G.vo_weights(cfg)
    w_vo_pp = convert.tangent_gtsam_to_pypose(np.array([w_vo_rot] * 3 + [w_vo_trans] * 3))
    vo_w: Any = float(w_vo_rot) if w_vo_rot == w_vo_trans else t(w_vo_pp)
    loop_w: Any = vo_w
    if any(e.covariance is not None for e in problem.loops):
        iso = np.diag(w_vo_pp)
        # P W P^T is a square root of the permuted information P C^-1 P^T (P a permutation).
        loop_w = t(
            np.stack(
                [
                    iso
                    if e.covariance is None
                    else convert.information_gtsam_to_pypose(
                        _sqrt_information(e.covariance, f"loop {e.i}-{e.j} factor loop")
                    )
                    for e in problem.loops
                ]
            )
        )
    common = dict(
        prior_pose=prior_pose,
        prior_vel=prior_vel,
        loop=loop_w,
        loop_robust=cfg.loop_robust,
        loop_robust_k=cfg.loop_robust_k,
        vo_robust=cfg.vo_robust,
        vo_robust_k=cfg.vo_robust_k,
    )
    if G.bias_enabled(problem, cfg):  # the graph's own noise models: one place for the bias sigmas
        models = G.NoiseModels(problem, cfg, G.imu_constants(problem))
        common["bias"] = torch.diag_embed(t(np.stack([1.0 / models.bias_walk(k).sigmas() for k in range(M)])))
        common["prior_bias"] = torch.diag_embed(t(1.0 / models.bias_prior().sigmas()[None]))
    if not cfg.use_covariances:
        return PVGOWeights(vo=vo_w, imu_rot=float(cfg.w_imu_rot), tv=float(cfg.w_tv), dv=float(cfg.w_dv), **common)
    if problem.cov_vo is None and problem.cov_imu is None:
        log.warning("backend.use_covariances is set but the problem carries no covariances; using the weights")
    W_vo: Any = vo_w
    if problem.cov_vo is not None:
        # P W P^T is a square root of the permuted information P C^-1 P^T (P a permutation).
        W_vo = t(
            convert.information_gtsam_to_pypose(
                _batched_sqrt_information(np.asarray(problem.cov_vo)[vo_frames], "vo", vo_frames)
            )
        )
    W_rot: Any = float(cfg.w_imu_rot)
    W_tv: Any = float(cfg.w_tv)
    W_dv: Any = float(cfg.w_dv)
    if problem.cov_imu is not None:
        from islam_gtsam.backend.graph import dead_reckoned_rotations

        cov_imu = np.asarray(problem.cov_imu)
        frames = np.arange(M)
        R_ref = dead_reckoned_rotations(problem)[:M] if R_world_ref is None else np.asarray(R_world_ref)[:M]
        R_ref_T = np.swapaxes(R_ref, -1, -2)
        W_rot = t(_batched_sqrt_information(cov_imu[:, :3, :3], "imu_rot", frames))
        # Sigma_world = R Sigma_body R^T, so W_world = W_body R^T.
        W_tv = t(_batched_sqrt_information(cov_imu[:, 3:6, 3:6], "tv", frames) @ R_ref_T)
        W_dv = t(_batched_sqrt_information(cov_imu[:, 6:9, 6:9], "dv", frames) @ R_ref_T)
    return PVGOWeights(vo=W_vo, imu_rot=W_rot, tv=W_tv, dv=W_dv, **common)


def _imu_weights(problem: PVGOProblem, cfg: BackendConfig, t: Callable[[np.ndarray], Any]) -> dict[str, Any]:
    """Per-edge diagonal W [K, 3, 3] of the IMU groups (imu_rot, tv, dv) from the config weights, with
    sigma INVALID_IMU_SIGMA at flagged intervals; {} (keep the weights) where nothing is flagged."""
    weights = {"imu_rot": float(cfg.w_imu_rot), "tv": float(cfg.w_tv), "dv": float(cfg.w_dv)}
    flagged = problem.imu_flagged()
    if not flagged.any():
        return {}
    out: dict[str, Any] = {}
    for key, w in weights.items():
        per_edge = np.where(flagged, 1.0 / INVALID_IMU_SIGMA if w > 0 else 0.0, w)
        out[key] = t(per_edge[:, None, None] * np.eye(3))
    return out


# ---------------------------------------------------------------- residuals (torch)
def _whiten(r: "torch.Tensor", W: Any) -> "torch.Tensor":
    """r [..., d] whitened by a float or by W [..., d, d]."""
    import torch

    if isinstance(W, torch.Tensor) and W.dim() >= 2:
        return (W @ r.unsqueeze(-1)).squeeze(-1)
    return r * W


def pvgo_residuals_torch(
    meas: PVGOTensors,
    T_world_body: Any,
    v_world: Any,
    weights: PVGOWeights | None,
    imu_frame: str = "graph",
    bias: Any = None,
) -> dict[str, "torch.Tensor"]:
    """The residuals of DESIGN.md section 2, whitened (unless weights is None), differentiable.

    The torch twin of factors/kernels.py (tests/backend/test_pypose_backend.py checks them equal).

    Args:
        meas: measurement tensors (problem_tensors); may require grad.
        T_world_body: pypose SE3 [N, 7]; v_world: [N, 3].
        weights: PVGOWeights, or None for the raw residuals.
        imu_frame: 'graph' (rotate body deltas by the graph's R_k) or 'dead_reckoning' (by meas.R_dr).
        bias: [N, 6] IMU bias states ([acc, gyro], PVGOResult.bias) or None (backend.imu_bias 'none', or a
            problem without bias Jacobians): the IMU constraints take their bias-aware form
            (factors/kernels.py) and the random walk and bias prior groups are added.
    Returns:
        {'vo' [K, 6], 'loop' [L, 6], 'prior_pose' [1, 6] (pypose order [tau, phi]),
         'imu_rot' [M, 3], 'tv' [M, 3], 'dv' [M, 3], 'prior_vel' [1, 3] or [0, 3], and with bias states
         'bias' [M, 6] (random walk), 'prior_bias' [1, 6]}.
    """
    import pypose as pp

    N = v_world.shape[0]
    if T_world_body.shape != (N, 7) or v_world.shape != (N, 3) or meas.dt_s.shape[0] != N - 1:
        raise ValueError(
            f"state shapes T {tuple(T_world_body.shape)}, v {tuple(v_world.shape)} do not fit "
            f"{meas.dt_s.shape[0]} frame pairs"
        )
    T = T_world_body if isinstance(T_world_body, pp.LieTensor) else pp.SE3(T_world_body)
    Ti, Tj = T[:-1], T[1:]
    dt = meas.dt_s.unsqueeze(-1)
    g = meas.gravity_world
    if imu_frame == "graph":
        R_ref = Ti.rotation()
    elif imu_frame == "dead_reckoning":
        R_ref = meas.R_dr[:-1]
    else:
        raise IslamError(f"unknown imu_frame '{imu_frame}'; choose graph or dead_reckoning")
    # Positions through the group action, not .translation(): pypose reads a LieTensor's gradient
    # as a tangent (left perturbation), which only group operations honour; slicing the stored
    # translation would drop its -[t]x rotation term and LM would stall short of the minimum.
    p = T.Act(v_world.new_zeros(v_world.shape))
    k = meas.vo_index
    dR, dp, dv = meas.dR, meas.dp, meas.dv
    r_bias = None
    if bias is not None and meas.bias_jac is not None:
        if bias.shape != (N, 6):
            raise ValueError(f"bias must be [{N}, 6] ([acc, gyro]), got {tuple(bias.shape)}")
        corr = (meas.bias_jac @ bias[:-1].unsqueeze(-1)).squeeze(-1)  # [M, 9]: [dphi, dp, dv] of db
        dR = dR @ pp.so3(corr[:, 0:3]).Exp()
        dp, dv = dp + corr[:, 3:6], dv + corr[:, 6:9]
        walk = bias[1:] - bias[:-1]
        if meas.bias_step is not None:  # the walk on the absolute bias (graph.bias_steps)
            walk = walk - meas.bias_step
        r_bias = {"bias": walk, "prior_bias": bias[:1]}
    r = {
        "vo": (meas.T_vo.Inv() @ Ti[k].Inv() @ Tj[k]).Log().tensor(),
        "imu_rot": (dR.Inv() @ Ti.rotation().Inv() @ Tj.rotation()).Log().tensor(),
        "tv": (p[1:] - p[:-1]) - (v_world[:-1] * dt + R_ref.Act(dp) + 0.5 * g * dt * dt),
        "dv": (R_ref.Act(dv) + g * dt) - (v_world[1:] - v_world[:-1]),
        "loop": (meas.T_loop.Inv() @ T[meas.loop_i].Inv() @ T[meas.loop_j]).Log().tensor()
        if meas.loop_i.numel()
        else v_world.new_zeros((0, 6)),
        "prior_pose": (meas.T_prior.Inv() @ T[:1]).Log().tensor(),
        "prior_vel": v_world[:1] - meas.v_prior if meas.v_prior is not None else v_world.new_zeros((0, 3)),
    }
    if r_bias is not None:
        r.update(r_bias)
    if weights is None:
        return r
    return {key: _whiten(val, getattr(weights, key)) for key, val in r.items()}


def robust_kernel(weights: PVGOWeights, key: str) -> tuple[str, float]:
    """(kind, k) of the robust kernel on residual group `key` ('loop': loop_robust, 'vo': vo_robust, else none)."""
    if key == "loop":
        return weights.loop_robust, float(weights.loop_robust_k)
    if key == "vo":
        return getattr(weights, "vo_robust", "none"), float(getattr(weights, "vo_robust_k", 1.0))
    return "none", 1.0


def robust_rho(squared: "torch.Tensor", kind: str, k: float) -> "torch.Tensor":
    """rho(s) of a kernel on squared whitened norms s: 2 * gtsam mEstimator loss(sqrt(s))."""
    import torch

    if kind == "none":
        return squared
    if kind == "huber":
        norm = squared.sqrt()
        return torch.where(norm <= k, squared, 2.0 * k * norm - k * k)
    if kind == "cauchy":
        return k * k * torch.log1p(squared / (k * k))
    raise IslamError(f"unknown robust kernel '{kind}'; choose none, huber or cauchy")


def pvgo_cost_torch(whitened: dict[str, "torch.Tensor"], weights: PVGOWeights) -> dict[str, "torch.Tensor"]:
    """Contribution of each residual group to L (robust kernels on loops and C_VO). Sum = L = 2 * graph.error()."""
    out = {}
    for key, val in whitened.items():
        s = val.square().sum(-1)
        kind, k = robust_kernel(weights, key)
        if kind != "none":
            s = robust_rho(s, kind, k)
        out[key] = s.sum()
    return out


# ---------------------------------------------------------------- initial values
def initial_values(problem: PVGOProblem, cfg: BackendConfig) -> tuple[np.ndarray, np.ndarray]:
    """Initial (T_world_body [N, 4, 4], v_world [N, 3]) by cfg.init ('imu' dead reckoning or 'vo'
    chaining): the GTSAM graph's own initializer, so both back-ends start from the same P."""
    from islam_gtsam.backend.graph import initial_states

    return initial_states(problem, cfg)


# ---------------------------------------------------------------- the solve
def dense_problem_size(problem: PVGOProblem) -> tuple[int, int, float]:
    """(residual rows, parameter columns, MB) of PyPose's dense LM on this problem.

    Memory is J^T J plus six dense Jacobians: J, its corrected copy and the per-row reverse-mode
    intermediates of the vectorized Jacobian (calibrated on N = 400: ~1.9 GB peak RSS).
    """
    N, M = problem.num_frames, problem.num_frames - 1
    K = M if problem.vo_valid is None else int(np.count_nonzero(problem.vo_valid))
    rows = 6 * K + 9 * M + 6 * len(problem.loops) + 6 + (3 if problem.v_world0 is not None else 0)
    cols = 7 * N + 3 * N  # pypose differentiates the 7 stored numbers of each SE3
    if problem.bias_jac is not None:  # with bias states (an upper bound when imu_bias is 'none')
        rows, cols = rows + 6 * M + 6, cols + 6 * N
    mb = 8.0 * (6.0 * rows * cols + cols * cols) / 1e6
    return rows, cols, mb


def _make_model(T0: Any, v0: Any, meas: PVGOTensors, weights: PVGOWeights, imu_frame: str, b0: Any = None) -> Any:
    import pypose as pp
    import torch

    class PVGOModule(torch.nn.Module):
        """State P = (T_world_body, v_world[, bias]); forward returns the whitened residual groups."""

        def __init__(self) -> None:
            super().__init__()
            self.T_world_body = pp.Parameter(T0)
            self.v_world = torch.nn.Parameter(v0)
            self.bias = None if b0 is None else torch.nn.Parameter(b0)
            r = pvgo_residuals_torch(meas, T0, v0, weights, imu_frame, b0)
            self.keys = tuple(k for k in RESIDUAL_KEYS if k in r and r[k].numel())

        def forward(self, _input: Any) -> tuple:
            r = pvgo_residuals_torch(meas, self.T_world_body, self.v_world, weights, imu_frame, self.bias)
            return tuple(r[k] for k in self.keys)

    return PVGOModule()


def solve_pypose(
    problem: PVGOProblem, cfg: BackendConfig, initial: tuple[np.ndarray, np.ndarray] | None = None
) -> PVGOResult:
    """Solve the PVGO with pypose.optim.LM (Cholesky, TrustRegion) in float64.

    Args:
        problem: the measurements.
        cfg: weights, imu_frame, init, priors, loop kernel, max_iterations, relative_tolerance,
            pypose_max_jacobian_mb, pypose_time_limit_s, pypose_device.
        initial: optional start (T_world_body [N, 4, 4], v_world [N, 3]); default `initial_values`.
    Returns:
        PVGOResult with solver 'pypose-lm'; info holds the dense size and why it stopped.
    """
    import pypose as pp
    import torch

    from islam_gtsam.backend.validate import validate_problem

    validate_problem(problem)  # NaN / inf / non-SPD covariances -> IslamError naming frame and factor
    rows, cols, mb = dense_problem_size(problem)
    if mb > cfg.pypose_max_jacobian_mb:
        raise IslamError(
            f"PyPose's dense LM needs ~{mb:.0f} MB for {problem.num_frames} frames "
            f"(limit backend.pypose_max_jacobian_mb={cfg.pypose_max_jacobian_mb:g}); "
            f"use backend gtsam or raise the limit"
        )
    from islam_gtsam.devices import resolve_device

    dtype, device = torch.float64, resolve_device(cfg.pypose_device)
    t_start = time.perf_counter()
    T_init, v_init = initial_values(problem, cfg) if initial is None else initial
    meas = problem_tensors(problem, dtype, device)
    weights = problem_weights(problem, cfg, dtype=dtype, device=device)
    T0 = convert.se3_lietensor_from_matrix(np.asarray(T_init), dtype=dtype, device=device)
    v0 = torch.as_tensor(np.asarray(v_init, float), dtype=dtype, device=device)
    from islam_gtsam.backend.graph import bias_enabled

    b0 = torch.zeros((problem.num_frames, 6), dtype=dtype, device=device) if bias_enabled(problem, cfg) else None
    model = _make_model(T0, v0, meas, weights, cfg.imu_frame, b0)
    optimizer = pp.optim.LM(
        model,
        solver=pp.optim.solver.Cholesky(),
        strategy=pp.optim.strategy.TrustRegion(),
        **_kernel_arguments(model.keys, weights),
    )
    dummy = torch.zeros(1, dtype=dtype, device=device)
    with torch.no_grad():
        cost_initial = _cost(model, meas, weights, cfg)
    cost, converged, stop, iterations = cost_initial, False, "max_iterations", 0
    for iterations in range(1, cfg.max_iterations + 1):  # noqa: B007 (the count is reported after the loop)
        new_cost = float(optimizer.step(input=dummy))
        decrease = cost - new_cost
        cost = new_cost
        if cost <= 1e-30 or abs(decrease) <= cfg.relative_tolerance * max(cost, 1e-300):
            converged, stop = True, "relative decrease below tolerance"
            break
        if cfg.pypose_time_limit_s > 0 and time.perf_counter() - t_start > cfg.pypose_time_limit_s:
            stop = f"time limit {cfg.pypose_time_limit_s:g} s"
            break
    elapsed = time.perf_counter() - t_start
    with torch.no_grad():
        parts = pvgo_cost_torch(
            pvgo_residuals_torch(meas, model.T_world_body, model.v_world, weights, cfg.imu_frame, model.bias), weights
        )
    norms = {name: 0.0 for name in ("vo", "dv", "imu_rot", "tv", "loop", "prior", "bias")}
    for key, val in parts.items():
        norms[NORM_KEYS[key]] += float(val)
    cost = float(sum(norms.values()))
    if not converged:
        log.warning("pypose LM did not converge: stopped by %s after %d iterations (cost %.6g)", stop, iterations, cost)
    return PVGOResult(
        T_world_body=convert.matrix_from_se3_lietensor(model.T_world_body),
        v_world=model.v_world.detach().cpu().double().numpy().copy(),
        cost=cost,
        cost_initial=cost_initial,
        residual_norms=norms,
        iterations=iterations,
        converged=converged,
        time_s=elapsed,
        solver="pypose-lm",
        info={"stopped_by": stop, "dense_rows": rows, "dense_cols": cols, "dense_mb": mb, "device": str(device)},
        bias=None if model.bias is None else model.bias.detach().cpu().double().numpy().copy(),
    )


def _cost(model: Any, meas: PVGOTensors, weights: PVGOWeights, cfg: BackendConfig) -> float:
    parts = pvgo_cost_torch(
        pvgo_residuals_torch(meas, model.T_world_body, model.v_world, weights, cfg.imu_frame, model.bias), weights
    )
    return float(sum(parts.values()))


def _kernel_arguments(keys: tuple[str, ...], weights: PVGOWeights) -> dict:
    """kernel / corrector lists for pypose.optim.LM: the robust kernels on the loop and C_VO groups."""
    if all(robust_kernel(weights, key)[0] == "none" for key in keys):
        return {}
    import pypose as pp

    kernels = []
    for key in keys:
        kind, k = robust_kernel(weights, key)
        if kind == "none":
            kernels.append(None)
            continue
        if not math.isfinite(k) or k <= 0:
            raise IslamError(f"backend.{key}_robust_k must be positive, got {k}")
        kernel_type = {"huber": pp.optim.kernel.Huber, "cauchy": pp.optim.kernel.Cauchy}.get(kind)
        if kernel_type is None:
            raise IslamError(f"unknown robust kernel '{kind}'; choose none, huber or cauchy")
        kernels.append(kernel_type(delta=k))
    correctors = [pp.optim.corrector.FastTriggs(kernel) if kernel is not None else None for kernel in kernels]
    return {"kernel": kernels, "corrector": correctors}
