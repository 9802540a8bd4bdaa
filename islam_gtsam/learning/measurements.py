"""Live (differentiable) measurements as the torch side of U sees them.

The measurement type itself, its `sanitize()` and the only `to_problem()` live in
islam_gtsam/frontend/measurements.py. Here: `live_tensors(problem, meas)` gives `PVGOTensors` for
`pvgo_residuals_torch` whose VO / IMU entries are differentiable, through the tangent trick
explained there (Z_live = Z0 . Exp(xi), xi = 0 in value with the exact first derivative); the
gradient with respect to xi is the gradient with respect to the measurement in the
right-perturbation tangent that GTSAM's linearization uses (xi_vo in PYPOSE order [tau, phi]).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import torch

from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.frontend.measurements import Measurements, pose_tangent_pypose, rotation_tangent

log = logging.getLogger(__name__)


@dataclass
class LiveTangents:
    """The differentiable leaves U depends on: xi_vo [K_valid, 6] (pypose order), w_rot [K, 3],
    dp [K, 3], dv [K, 3], all float64; vo_index [K_valid] the pair of each VO row."""

    xi_vo: torch.Tensor
    w_rot: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    vo_index: torch.Tensor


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
    return LiveTangents(pose_tangent_pypose(T_live, T0), rotation_tangent(R_live, R0),
                        live.dp.to(dtype), live.dv.to(dtype), vo_index)


def live_tensors(problem: PVGOProblem, live: Measurements | None = None, tangents: LiveTangents | None = None,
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
