"""Live (differentiable) front-end measurements z = f_theta(x) and their bridge to the back-end.

The back-end solves on detached float64 numpy (`PVGOProblem`); the learning side keeps the same
numbers as torch tensors that still carry the autograd graph to the pose network and the IMU
denoiser. Two views of one measurement set:

- `to_problem(live, ...)`: the detached `PVGOProblem` the GTSAM (or PyPose) solve consumes;
- `live_tensors(problem, live)`: `PVGOTensors` for `pvgo_residuals_torch` whose VO / IMU entries
  are differentiable.

Why the tangent trick: pypose's LieTensor operations read the gradient of a LieTensor as a
tangent vector (their custom backward returns the left-perturbation gradient in the storage
slots), so a LieTensor built from a network's matrix with a Euclidean map (`pp.mat2SE3`) would
receive gradients in the wrong space. Instead every live pose / rotation is written as
    Z_live = Z0 . Exp(xi),   Z0 = the detached value,   xi = vee(Z0^-1 (Z - Z0)),
where xi is exactly zero in value and has the exact first derivative of the right perturbation
(Z = Z0 Exp(xi) gives dZ = Z0 hat(dxi) at xi = 0). Gradients then enter pypose only through
`se3.Exp` / `so3.Exp`, whose backward is exact, and the gradient with respect to xi is the
gradient with respect to the measurement in the right-perturbation tangent that GTSAM's
linearization uses (backend/linearization.py), up to the tangent order:
xi_vo is in PYPOSE order [tau, phi]; gtsam's Pose3 is [omega, v].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem

log = logging.getLogger(__name__)


@dataclass
class LiveMeasurements:
    """Front-end measurements of K = N - 1 frame pairs, torch (any float dtype; cast to float64 here).

    Attributes:
        dt_s: [K] camera intervals (tensor or array; never learned).
        T_vo: [K, 4, 4] VO motion T_bk_bk+1 in the body frame (live: gradients reach the pose net).
        vo_valid: [K] bool; False drops the pair's VO edge (IMU-only edge).
        dR: [K, 3, 3] preintegrated rotation R_bk_bk+1 (live: gradients reach the denoiser).
        dp, dv: [K, 3] preintegrated deltas in body frame k, zero start velocity, no gravity.
        cov_imu: [K, 9, 9] preintegration covariance [dR, dp, dv] or None (a constant for the solve).
    """

    dt_s: torch.Tensor | np.ndarray
    T_vo: torch.Tensor
    vo_valid: torch.Tensor | np.ndarray
    dR: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    cov_imu: torch.Tensor | None = None

    def __post_init__(self) -> None:
        K = int(self.T_vo.shape[0])
        checks = {"T_vo": (self.T_vo, (K, 4, 4)), "dR": (self.dR, (K, 3, 3)), "dp": (self.dp, (K, 3)),
                  "dv": (self.dv, (K, 3))}
        for name, (x, shape) in checks.items():
            if tuple(x.shape) != shape:
                raise ValueError(f"LiveMeasurements.{name} must be {list(shape)}, got {list(x.shape)}")
        if np.shape(self.dt_s) != (K,) or np.shape(self.vo_valid) != (K,):
            raise ValueError(f"dt_s and vo_valid must be [{K}]")

    @property
    def num_pairs(self) -> int:
        return int(self.T_vo.shape[0])


@dataclass(frozen=True)
class ProblemExtras:
    """What the back-end needs beyond the front-end's measurements (fixed during learning).

    Attributes:
        T_world_body0: [4, 4] prior / gauge anchor on the first pose.
        v_world0: [3] prior on the first velocity, or None.
        gravity_world: [3].
        loops: loop edges (not learned).
        cov_vo: [K, 6, 6] VO covariances (gtsam order) or None.
    """

    T_world_body0: np.ndarray
    v_world0: np.ndarray | None = None
    gravity_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    loops: tuple[LoopEdge, ...] = ()
    cov_vo: np.ndarray | None = None

    @staticmethod
    def from_problem(problem: PVGOProblem) -> "ProblemExtras":
        return ProblemExtras(np.asarray(problem.T_world_body0, float).copy(),
                             None if problem.v_world0 is None else np.asarray(problem.v_world0, float).copy(),
                             np.asarray(problem.gravity_world, float).copy(), tuple(problem.loops),
                             None if problem.cov_vo is None else np.asarray(problem.cov_vo, float).copy())


def _np64(x: torch.Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy().copy()
    return np.asarray(x, dtype=np.float64).copy()


def to_problem(live: LiveMeasurements, extras: ProblemExtras) -> PVGOProblem:
    """The detached float64 `PVGOProblem` of the live measurements (R_world_body_dr = None: the back-end
    chains dR from the first pose, so the dead reckoning follows the denoiser's current output)."""
    valid = _np64(live.vo_valid).astype(bool) if not isinstance(live.vo_valid, torch.Tensor) \
        else live.vo_valid.detach().cpu().numpy().astype(bool)
    T_vo = _np64(live.T_vo)
    T_vo[~valid] = np.eye(4)  # never pass an unusable motion on, even with its flag
    return PVGOProblem(
        dt_s=_np64(live.dt_s), T_vo=T_vo, dR_imu=_np64(live.dR), dp_imu=_np64(live.dp), dv_imu=_np64(live.dv),
        gravity_world=np.asarray(extras.gravity_world, float), T_world_body0=np.asarray(extras.T_world_body0, float),
        v_world0=None if extras.v_world0 is None else np.asarray(extras.v_world0, float),
        R_world_body_dr=None, cov_vo=extras.cov_vo,
        cov_imu=None if live.cov_imu is None else _np64(live.cov_imu),
        vo_valid=valid, loops=list(extras.loops))


# ---------------------------------------------------------------- first-order tangents
def _vee_skew(A: torch.Tensor) -> torch.Tensor:
    """vee of the skew part of A [..., 3, 3] -> [..., 3]."""
    return 0.5 * torch.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0],
                              A[..., 1, 0] - A[..., 0, 1]], -1)


def rotation_tangent(R_live: torch.Tensor, R0: torch.Tensor) -> torch.Tensor:
    """w [..., 3] with value 0 and dw = vee(R0^T dR): the right-perturbation tangent of R_live at R0.

    Args: R_live [..., 3, 3] (differentiable), R0 [..., 3, 3] its detached value.
    """
    return _vee_skew(R0.transpose(-1, -2) @ (R_live - R0))


def pose_tangent_pypose(T_live: torch.Tensor, T0: torch.Tensor) -> torch.Tensor:
    """xi [..., 6] in PYPOSE order [tau, phi], value 0, the right-perturbation tangent of T_live at T0.

    Args: T_live [..., 4, 4] (differentiable), T0 [..., 4, 4] its detached value.
    """
    R0 = T0[..., :3, :3]
    rho = (R0.transpose(-1, -2) @ (T_live[..., :3, 3] - T0[..., :3, 3]).unsqueeze(-1)).squeeze(-1)
    return torch.cat([rho, rotation_tangent(T_live[..., :3, :3], R0)], -1)


@dataclass
class LiveTangents:
    """The differentiable leaves U depends on: xi_vo [K_valid, 6] (pypose order), w_rot [K, 3],
    dp [K, 3], dv [K, 3], all float64; vo_index [K_valid] the pair of each VO row."""

    xi_vo: torch.Tensor
    w_rot: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    vo_index: torch.Tensor


def live_tangents(problem: PVGOProblem, live: LiveMeasurements) -> LiveTangents:
    """Tangent perturbations of the live measurements around the problem's (detached) values."""
    dtype = torch.float64
    valid = np.ones(problem.num_frames - 1, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    vo_index = torch.as_tensor(np.flatnonzero(valid), dtype=torch.long)
    T_live = live.T_vo.to(dtype)[vo_index]
    T0 = torch.as_tensor(np.asarray(problem.T_vo)[valid], dtype=dtype, device=T_live.device)
    R_live = live.dR.to(dtype)
    R0 = torch.as_tensor(np.asarray(problem.dR_imu), dtype=dtype, device=R_live.device)
    return LiveTangents(pose_tangent_pypose(T_live, T0), rotation_tangent(R_live, R0),
                        live.dp.to(dtype), live.dv.to(dtype), vo_index)


def live_tensors(problem: PVGOProblem, live: LiveMeasurements | None = None, tangents: LiveTangents | None = None,
                 device: str = "cpu"):
    """`PVGOTensors` of `problem` whose VO and IMU measurements carry the live gradients.

    Give either `live` (tangents are formed here) or ready `tangents` (e.g. leaf tensors of a test).
    Returns (PVGOTensors, LiveTangents).
    """
    import pypose as pp

    from islam_gtsam.backend.pypose_backend import problem_tensors

    meas = problem_tensors(problem, torch.float64, device)
    if tangents is None:
        if live is None:
            raise ValueError("give live measurements or their tangents")
        tangents = live_tangents(problem, live)
    if tangents.xi_vo.shape != (meas.T_vo.shape[0], 6):
        raise ValueError(f"xi_vo must be [{meas.T_vo.shape[0]}, 6], got {list(tangents.xi_vo.shape)}")
    # value unchanged (Exp(0) = I); gradients enter through the exact Exp backward
    meas = replace(meas, T_vo=meas.T_vo @ pp.se3(tangents.xi_vo).Exp(),
                   dR=meas.dR @ pp.so3(tangents.w_rot).Exp(), dp=tangents.dp, dv=tangents.dv)
    return meas, tangents


def zero_tangents(problem: PVGOProblem, requires_grad: bool = True) -> LiveTangents:
    """Leaf tangents of value 0 (dp, dv = the problem's values) for gradients with respect to z itself."""
    valid = np.ones(problem.num_frames - 1, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    K = problem.num_frames - 1

    def leaf(x: np.ndarray) -> torch.Tensor:
        return torch.tensor(np.asarray(x, dtype=np.float64), requires_grad=requires_grad)

    return LiveTangents(leaf(np.zeros((int(valid.sum()), 6))), leaf(np.zeros((K, 3))), leaf(problem.dp_imu),
                        leaf(problem.dv_imu), torch.as_tensor(np.flatnonzero(valid), dtype=torch.long))
