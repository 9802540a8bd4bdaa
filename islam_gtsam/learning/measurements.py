"""The only assembly of a back-end problem from measurements, and live measurements as torch's U sees them.

The measurement type itself and its `sanitize()` live in islam_gtsam/frontend/measurements.py (the
front-end's output). `to_problem(meas, extras)` lives here, in the first layer that sees both the
front-end and the back-end (DESIGN.md section 3: siblings do not import each other); the pipeline's
first pass, every learning solve and the final solve all call it. Here: `live_tensors(problem, meas)` gives `PVGOTensors` for
`pvgo_residuals_torch` whose VO / IMU entries are differentiable, through the tangent trick
explained there (Z_live = Z0 . Exp(xi), xi = 0 in value with the exact first derivative); the
gradient with respect to xi is the gradient with respect to the measurement in the
right-perturbation tangent that GTSAM's linearization uses (xi_vo in PYPOSE order [tau, phi]).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem
from islam_gtsam.frontend.measurements import (
    Measurements,
    _np64,
    pose_tangent_pypose,
    rotation_tangent,
)
from islam_gtsam.geometry.lie import compose_chain

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProblemExtras:
    """What the back-end needs beyond the front-end's measurements (fixed during learning).

    Attributes:
        T_world_body0: [4, 4] prior / gauge anchor on the first pose.
        v_world0: [3] prior on the first velocity, or None.
        gravity_world: [3].
        loops: loop edges; a PnP edge is a constant, a learned one (LoopEdge.learned, loop.measurement
            network) takes its value from the live Measurements.T_loop in `to_problem`.
        cov_vo: [K, 6, 6] VO covariances (gtsam order) or None.
        bias_jac: [K, 9, 6] bias Jacobians for measurements that carry none (a front-end without
            them keeps the first pass's: they barely change as the denoiser adapts), or None.
        bias_hat: [K, 6] the front-end's per-pair biases (PVGOProblem.bias_hat) for measurements that
            carry none (kept from the first pass, a constant of the solve like bias_jac), or None.
    """

    T_world_body0: np.ndarray
    v_world0: np.ndarray | None = None
    gravity_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    loops: tuple[LoopEdge, ...] = ()
    cov_vo: np.ndarray | None = None
    bias_jac: np.ndarray | None = None
    bias_hat: np.ndarray | None = None

    @staticmethod
    def from_problem(problem: PVGOProblem) -> ProblemExtras:
        return ProblemExtras(
            np.asarray(problem.T_world_body0, float).copy(),
            None if problem.v_world0 is None else np.asarray(problem.v_world0, float).copy(),
            np.asarray(problem.gravity_world, float).copy(),
            tuple(problem.loops),
            None if problem.cov_vo is None else np.asarray(problem.cov_vo, float).copy(),
            None if problem.bias_jac is None else np.asarray(problem.bias_jac, float).copy(),
            None if problem.bias_hat is None else np.asarray(problem.bias_hat, float).copy(),
        )


def to_problem(meas: Measurements, extras: ProblemExtras, use_covariances: bool = True) -> PVGOProblem:
    """The detached float64 `PVGOProblem` of the (sanitized) measurements: the only assembly of one.

    Args:
        meas: the measurements (sanitized here again; sanitize is idempotent).
        extras: first state, gravity, loops, VO covariances.
        use_covariances: False leaves cov_imu out (backend.use_covariances; the graph then uses the
            weights, and a flagged IMU interval, imu_valid False on the problem, enters as the
            zero-motion delta with sigma INVALID_IMU_SIGMA instead of the weight: never at full weight).
    The IMU's dead-reckoned orientation R_world_body_dr chains the sanitized dR from the first pose.
    """
    m = meas.sanitize()
    T0 = np.asarray(extras.T_world_body0, dtype=np.float64)
    loops = learned_loops_from(extras.loops, m.T_loop)
    dR = _np64(m.dR)
    return PVGOProblem(
        dt_s=_np64(m.dt_s),
        T_vo=_np64(m.T_vo),
        dR_imu=dR,
        dp_imu=_np64(m.dp),
        dv_imu=_np64(m.dv),
        imu_valid=np.asarray(m.imu_valid, bool),
        gravity_world=np.asarray(extras.gravity_world, dtype=np.float64),
        T_world_body0=T0,
        v_world0=None if extras.v_world0 is None else np.asarray(extras.v_world0, dtype=np.float64),
        R_world_body_dr=compose_chain(T0[:3, :3], dR),
        cov_vo=extras.cov_vo,
        cov_imu=_np64(m.cov_imu) if use_covariances else None,
        vo_valid=np.asarray(m.vo_valid, bool),
        loops=loops,
        bias_jac=_np64(m.bias_jac) if m.bias_jac is not None else extras.bias_jac,
        bias_hat=None if extras.bias_hat is None else np.asarray(extras.bias_hat, dtype=np.float64),
    )


def learned_loop_index(loops) -> np.ndarray:
    """[L] indices of the learned loop edges (LoopEdge.learned) among `loops`."""
    return np.array([n for n, e in enumerate(loops) if getattr(e, "learned", False)], dtype=np.int64)


def learned_loops_from(loops, T_loop) -> list[LoopEdge]:
    """The loop edges with the learned ones' T_bi_bj from the live T_loop [L, 4, 4] (detached, float64);
    a non-finite live motion keeps the edge's previous value (a constant then, with a warning)."""
    loops = list(loops)
    if T_loop is None:
        return loops
    idx = learned_loop_index(loops)
    T = _np64(T_loop)
    if T.shape != (idx.size, 4, 4):
        raise ValueError(
            f"Measurements.T_loop must be [{idx.size}, 4, 4] (the learned loop edges), got {list(T.shape)}"
        )
    for row, n in enumerate(idx):
        if np.isfinite(T[row]).all():
            loops[n] = replace(loops[n], T_bi_bj=T[row].copy())
        else:
            log.warning(
                "loop edge %d-%d: the network's motion is not finite; its previous value kept", loops[n].i, loops[n].j
            )
    return loops


@dataclass
class LiveTangents:
    """The differentiable leaves U depends on: xi_vo [K_valid, 6] (pypose order), w_rot [K, 3],
    dp [K, 3], dv [K, 3], all float64; vo_index [K_valid] the pair of each VO row; xi_loop [L, 6]
    (pypose order) of the learned loop edges, loop_index [L] their numbers among the problem's loops
    (None without learned loop edges)."""

    xi_vo: torch.Tensor
    w_rot: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    vo_index: torch.Tensor
    xi_loop: torch.Tensor | None = None
    loop_index: torch.Tensor | None = None


def live_tangents(problem: PVGOProblem, live: Measurements) -> LiveTangents:
    """Tangent perturbations of the live measurements around the problem's (detached) values
    (sanitized first, as `to_problem` did: a flagged pair's tangent is a constant 0)."""
    live = live.sanitize()
    dtype = torch.float64
    valid = np.ones(problem.num_frames - 1, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    vo_index = torch.as_tensor(np.flatnonzero(valid), dtype=torch.long)
    T_live = live.T_vo.to(dtype)[vo_index]
    T0 = torch.as_tensor(np.asarray(problem.T_vo)[valid], dtype=dtype, device=T_live.device)
    R_live = live.dR.to(dtype)
    R0 = torch.as_tensor(np.asarray(problem.dR_imu), dtype=dtype, device=R_live.device)
    xi_loop = loop_index = None
    if live.T_loop is not None and isinstance(live.T_loop, torch.Tensor):
        idx = learned_loop_index(problem.loops)
        T_loop0 = torch.as_tensor(
            np.stack([problem.loops[n].T_bi_bj for n in idx]) if idx.size else np.zeros((0, 4, 4)),
            dtype=dtype,
            device=live.T_loop.device,
        )
        xi_loop = pose_tangent_pypose(live.T_loop.to(dtype), T_loop0)
        loop_index = torch.as_tensor(idx, dtype=torch.long)
    return LiveTangents(
        pose_tangent_pypose(T_live, T0),
        rotation_tangent(R_live, R0),
        live.dp.to(dtype),
        live.dv.to(dtype),
        vo_index,
        xi_loop,
        loop_index,
    )


def live_tensors(
    problem: PVGOProblem, live: Measurements | None = None, tangents: LiveTangents | None = None, device: str = "cpu"
):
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
    meas = replace(
        meas,
        T_vo=meas.T_vo @ pp.se3(tangents.xi_vo).Exp(),
        dR=meas.dR @ pp.so3(tangents.w_rot).Exp(),
        dp=tangents.dp,
        dv=tangents.dv,
    )
    if tangents.xi_loop is not None and tangents.xi_loop.shape[0]:
        # the learned loop edges' rows get the live tangent, the PnP ones Exp(0) = I (constants)
        full = tangents.xi_loop.new_zeros((meas.T_loop.shape[0], 6)).index_put(
            (tangents.loop_index.to(tangents.xi_loop.device),), tangents.xi_loop
        )
        meas = replace(meas, T_loop=meas.T_loop @ pp.se3(full).Exp())
    return meas, tangents


def zero_tangents(problem: PVGOProblem, requires_grad: bool = True) -> LiveTangents:
    """Leaf tangents of value 0 (dp, dv = the problem's values) for gradients with respect to z itself."""
    valid = np.ones(problem.num_frames - 1, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    K = problem.num_frames - 1

    def leaf(x: np.ndarray) -> torch.Tensor:
        return torch.tensor(np.asarray(x, dtype=np.float64), requires_grad=requires_grad)

    idx = learned_loop_index(problem.loops)
    loop = (leaf(np.zeros((idx.size, 6))), torch.as_tensor(idx, dtype=torch.long)) if idx.size else (None, None)
    return LiveTangents(
        leaf(np.zeros((int(valid.sum()), 6))),
        leaf(np.zeros((K, 3))),
        leaf(problem.dp_imu),
        leaf(problem.dv_imu),
        torch.as_tensor(np.flatnonzero(valid), dtype=torch.long),
        *loop,
    )
