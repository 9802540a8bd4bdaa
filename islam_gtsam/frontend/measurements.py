"""The measurement seam: what the front-end measures, z = f_theta(x), and the one rule for flagged pairs.

One type, `Measurements`, carries the VO and IMU measurements of K = N - 1 frame pairs with their
validity flags (`vo_valid`, `imu_valid`). Its fields are torch tensors while they still carry
the autograd graph to the pose network and the IMU denoiser (learning), or float64 numpy arrays
(the first pass). Every pass of the system (the first solve, every learning solve, the final
after-learning solve) goes through the same two steps:

    meas.sanitize()        flagged pairs lose their numbers: VO -> identity motion (the graph leaves
                           the VO edge out), IMU -> zero-motion delta with an uninformative
                           covariance (INVALID_SIGMA); a non-finite value flags its pair
    to_problem(meas, ...)  the detached float64 PVGOProblem (the only place one is assembled:
                           islam_gtsam/learning/measurements.py, see below)

so a flagged interval is handled identically everywhere (DESIGN.md section 8). The tangent helpers
(`pose_tangent_pypose`, `rotation_tangent`) and `MeasurementGradient` + `backward_measurements`
are the other half of the seam: dU/dz, computed by the learning side at the converged state, is
pulled back into the networks through these tangents, batch by batch (islam_gtsam/frontend/cached.py).

Where it lives (DESIGN.md section 3, tests/test_layering.py): the type is the front-end's output
and `PipelineFrontend` (front-end) builds it, so it lives in the front-end; the front-end may not
import the back-end (a sibling), so `to_problem()` and `ProblemExtras`, which need `PVGOProblem`,
live in the first layer that sees both, `learning/measurements.py`, which the pipeline's first
pass imports too. Nothing here imports gtsam (tested).

Why the tangent trick: pypose's LieTensor operations read the gradient of a LieTensor as a
tangent vector, so a LieTensor built from a network's matrix with a Euclidean map would receive
gradients in the wrong space. Instead every live pose / rotation is written as
    Z_live = Z0 . Exp(xi),   Z0 = the detached value,   xi = vee(Z0^-1 (Z - Z0)),
where xi is exactly zero in value and has the exact first derivative of the right perturbation
(Z = Z0 Exp(xi) gives dZ = Z0 hat(dxi) at xi = 0), the tangent GTSAM's linearization uses
(backend/linearization.py), up to the tangent order: xi_vo is in PYPOSE order [tau, phi];
gtsam's Pose3 is [omega, v].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

log = logging.getLogger(__name__)

INVALID_SIGMA = 1e3  # sigma (rad, m, m/s) given to flagged IMU intervals: no information

Array = torch.Tensor | np.ndarray


def _bool_np(x: Array | None, K: int) -> np.ndarray:
    if x is None:
        return np.ones(K, bool)
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy().astype(bool).reshape(K)
    return np.asarray(x, dtype=bool).reshape(K).copy()


def _np64(x: Array | None) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy().copy()
    return np.asarray(x, dtype=np.float64).copy()


def _finite_rows(x: Array) -> np.ndarray:
    """[K] bool: row k of x [K, ...] is finite everywhere."""
    if isinstance(x, torch.Tensor):
        return torch.isfinite(x.detach()).reshape(x.shape[0], -1).all(1).cpu().numpy()
    return np.isfinite(np.asarray(x)).reshape(len(x), -1).all(1)


def _where_rows(keep: np.ndarray, x: Array, fill: np.ndarray) -> Array:
    """x [K, ...] with the rows where keep is False replaced by `fill` (a constant, no gradient)."""
    if keep.all():
        return x
    if isinstance(x, torch.Tensor):
        mask = torch.as_tensor(keep, device=x.device).reshape((-1,) + (1,) * (x.dim() - 1))
        return torch.where(mask, x, torch.as_tensor(fill, dtype=x.dtype, device=x.device).expand_as(x))
    out = np.array(x, dtype=np.float64, copy=True)
    out[~keep] = fill
    return out


@dataclass
class Measurements:
    """Front-end measurements of K = N - 1 frame pairs (torch tensors with gradients, or numpy).

    Attributes:
        dt_s: [K] camera intervals (never learned).
        T_vo: [K, 4, 4] VO motion T_bk_bk+1 in the body frame.
        vo_valid: [K] bool; False drops the pair's VO edge (IMU-only edge).
        dR: [K, 3, 3] preintegrated rotation R_bk_bk+1.
        dp, dv: [K, 3] preintegrated deltas in body frame k, zero start velocity, no gravity.
        imu_valid: [K] bool; False marks an interval whose IMU numbers are unusable.
        cov_imu: [K, 9, 9] preintegration covariance [dR, dp, dv] or None (a constant for the solve).
        bias_jac: [K, 9, 6] first-order bias Jacobians of the deltas (PVGOProblem.bias_jac) or None
            (a constant for the solve).
        T_loop: [L, 4, 4] the VO network's motions T_bi_bj of the learned loop edges (LoopEdge.learned,
            in the order of the problem's loops; loop/network_edges.py), or None.
    """

    dt_s: Array
    T_vo: Array
    vo_valid: Array
    dR: Array
    dp: Array
    dv: Array
    imu_valid: Array | None = None
    cov_imu: Array | None = None
    bias_jac: Array | None = None
    T_loop: Array | None = None

    def __post_init__(self) -> None:
        K = int(self.T_vo.shape[0])
        checks = {
            "T_vo": (self.T_vo, (K, 4, 4)),
            "dR": (self.dR, (K, 3, 3)),
            "dp": (self.dp, (K, 3)),
            "dv": (self.dv, (K, 3)),
        }
        if self.cov_imu is not None:
            checks["cov_imu"] = (self.cov_imu, (K, 9, 9))
        if self.bias_jac is not None:
            checks["bias_jac"] = (self.bias_jac, (K, 9, 6))
        for name, (x, shape) in checks.items():
            if tuple(x.shape) != shape:
                raise ValueError(f"Measurements.{name} must be {list(shape)}, got {list(x.shape)}")
        if np.shape(self.dt_s) != (K,) or np.shape(self.vo_valid) != (K,):
            raise ValueError(f"dt_s and vo_valid must be [{K}]")
        if self.imu_valid is not None and np.shape(self.imu_valid) != (K,):
            raise ValueError(f"imu_valid must be [{K}]")

    @property
    def num_pairs(self) -> int:
        return int(self.T_vo.shape[0])

    @staticmethod
    def combine(dt_s: Array, T_vo: Array, vo_valid: Array, imu: Any) -> Measurements:
        """Measurements of VO outputs and an ImuMeasurements-like `imu` (dR, dp, dv, cov, valid, bias_jac)."""
        return Measurements(
            dt_s, T_vo, vo_valid, imu.dR, imu.dp, imu.dv, imu.valid, imu.cov, getattr(imu, "bias_jac", None)
        )

    def sanitize(self) -> Measurements:
        """The measurements the graph may see: a pair whose VO (IMU) is flagged, or non-finite,
        gets vo_valid (imu_valid) False and neutral numbers (identity motion; zero-motion IMU delta
        with covariance INVALID_SIGMA^2 I and zero bias Jacobians). Gradients of the kept rows are untouched; replaced rows
        are constants (a flagged pair feeds no gradient). Idempotent."""
        K = self.num_pairs
        vo_given = _bool_np(self.vo_valid, K)
        vo_ok = vo_given & _finite_rows(self.T_vo)
        if int((vo_given & ~vo_ok).sum()):
            log.warning(
                "VO: %d of %d pairs carry non-finite numbers; flagged unusable", int((vo_given & ~vo_ok).sum()), K
            )
        dR, dp, dv, cov, imu_ok, bias_jac = sanitize_imu(
            self.dR, self.dp, self.dv, self.cov_imu, self.imu_valid, self.bias_jac
        )
        return Measurements(
            self.dt_s, _where_rows(vo_ok, self.T_vo, np.eye(4)), vo_ok, dR, dp, dv, imu_ok, cov, bias_jac, self.T_loop
        )


def sanitize_imu(
    dR: Array, dp: Array, dv: Array, cov: Array | None, valid: Array | None, bias_jac: Array | None = None
) -> tuple[Array, Array, Array, Array | None, np.ndarray, Array | None]:
    """The IMU half of `Measurements.sanitize` (one rule for every caller):
    (dR, dp, dv, cov, valid [K] bool numpy, bias_jac), flagged or non-finite intervals neutralised."""
    K = int(dR.shape[0])
    given = _bool_np(valid, K)
    ok = given & _finite_rows(dR) & _finite_rows(dp) & _finite_rows(dv)
    if cov is not None:
        ok &= _finite_rows(cov)
    if int((given & ~ok).sum()):
        log.warning("IMU: %d of %d intervals carry non-finite numbers; flagged unusable", int((given & ~ok).sum()), K)
    cov_out = None if cov is None else _where_rows(ok, cov, np.eye(9) * INVALID_SIGMA**2)
    jac_out = None if bias_jac is None else _where_rows(ok, bias_jac, np.zeros((9, 6)))
    return (
        _where_rows(ok, dR, np.eye(3)),
        _where_rows(ok, dp, np.zeros(3)),
        _where_rows(ok, dv, np.zeros(3)),
        cov_out,
        ok,
        jac_out,
    )


# ---------------------------------------------------------------- first-order tangents
def _vee_skew(A: torch.Tensor) -> torch.Tensor:
    """vee of the skew part of A [..., 3, 3] -> [..., 3]."""
    return 0.5 * torch.stack(
        [A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]], -1
    )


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
class MeasurementGradient:
    """dU/dz per frame pair, in the tangents of the measurements (float64 numpy).

    Attributes:
        xi_vo: [K, 6] w.r.t. the right perturbation of T_vo, PYPOSE order [tau, phi] (0 where VO is flagged).
        w_rot: [K, 3] w.r.t. the right perturbation of dR.
        dp, dv: [K, 3] w.r.t. the additive body-frame dp, dv.
        xi_loop: [L, 6] w.r.t. the right perturbation of the learned loop edges' T_bi_bj (PYPOSE
            order, in the order of Measurements.T_loop), or None when no loop edge is learned.
    """

    xi_vo: np.ndarray
    w_rot: np.ndarray
    dp: np.ndarray
    dv: np.ndarray
    xi_loop: np.ndarray | None = None

    @staticmethod
    def zeros(K: int) -> MeasurementGradient:
        return MeasurementGradient(np.zeros((K, 6)), np.zeros((K, 3)), np.zeros((K, 3)), np.zeros((K, 3)))

    def rows(self, sl: slice) -> MeasurementGradient:
        return MeasurementGradient(self.xi_vo[sl], self.w_rot[sl], self.dp[sl], self.dv[sl])


def vo_tangent_pairs(
    live_T_vo: torch.Tensor, T0: np.ndarray, grad_xi: np.ndarray, valid: np.ndarray
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(tangent, upstream gradient) of the valid VO rows of one batch, for torch.autograd.backward.

    live_T_vo [B, 4, 4] (differentiable), T0 [B, 4, 4] its detached (sanitized) value, grad_xi [B, 6]
    (PYPOSE order), valid [B] bool.
    """
    idx = np.flatnonzero(valid)
    if idx.size == 0 or not live_T_vo.requires_grad:
        return []
    it = torch.as_tensor(idx, dtype=torch.long, device=live_T_vo.device)
    xi = pose_tangent_pypose(live_T_vo.to(torch.float64)[it], torch.as_tensor(T0[idx], dtype=torch.float64))
    return [(xi, torch.as_tensor(grad_xi[idx], dtype=torch.float64))]


def imu_tangent_pairs(
    dR: torch.Tensor, dp: torch.Tensor, dv: torch.Tensor, dR0: np.ndarray, grad: MeasurementGradient
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(tangent, upstream gradient) of the IMU measurements [K, ...] (those that carry gradients)."""
    out = []
    if dR.requires_grad:
        out.append(
            (
                rotation_tangent(dR.to(torch.float64), torch.as_tensor(dR0, dtype=torch.float64)),
                torch.as_tensor(grad.w_rot, dtype=torch.float64),
            )
        )
    for x, g in ((dp, grad.dp), (dv, grad.dv)):
        if x.requires_grad:
            out.append((x.to(torch.float64), torch.as_tensor(g, dtype=torch.float64)))
    return out


def loop_tangent_pairs(
    live_T_loop: torch.Tensor, loops: Any, grad_xi_loop: np.ndarray
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(tangent, upstream gradient) of the learned loop edges: live_T_loop [L, 4, 4] (differentiable),
    `loops` the problem's LoopEdges (the learned ones' T_bi_bj are its detached values, in order),
    grad_xi_loop [L, 6] (PYPOSE order)."""
    T0 = np.array([e.T_bi_bj for e in loops if getattr(e, "learned", False)], dtype=np.float64).reshape(-1, 4, 4)
    if T0.shape[0] != live_T_loop.shape[0]:
        raise ValueError(f"{live_T_loop.shape[0]} live loop motions for {T0.shape[0]} learned loop edges")
    return vo_tangent_pairs(live_T_loop, T0, grad_xi_loop, np.ones(T0.shape[0], bool))


def backward_measurements(meas: Measurements, problem: Any, grad: MeasurementGradient) -> bool:
    """Pull dU/dz back through live measurements of ALL pairs at once (accumulates into .grad).

    The all-at-once route, for front-ends without a batchwise `backward` (memory grows with K);
    `meas` must be the live measurements whose values `problem` (a PVGOProblem: T_vo, dR_imu are
    read) holds. Returns whether anything
    required a gradient.
    """
    live = meas.sanitize()
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
    if isinstance(live.T_vo, torch.Tensor):
        pairs += vo_tangent_pairs(live.T_vo, np.asarray(problem.T_vo), grad.xi_vo, np.asarray(live.vo_valid, bool))
    if isinstance(live.dR, torch.Tensor) and isinstance(live.dp, torch.Tensor) and isinstance(live.dv, torch.Tensor):
        pairs += imu_tangent_pairs(live.dR, live.dp, live.dv, np.asarray(problem.dR_imu), grad)
    if isinstance(live.T_loop, torch.Tensor) and grad.xi_loop is not None:
        pairs += loop_tangent_pairs(live.T_loop, problem.loops, grad.xi_loop)
    if not pairs:
        return False
    torch.autograd.backward([p[0] for p in pairs], [p[1] for p in pairs])
    return True


__all__ = [
    "INVALID_SIGMA",
    "MeasurementGradient",
    "Measurements",
    "backward_measurements",
    "imu_tangent_pairs",
    "loop_tangent_pairs",
    "pose_tangent_pypose",
    "rotation_tangent",
    "sanitize_imu",
    "vo_tangent_pairs",
]
