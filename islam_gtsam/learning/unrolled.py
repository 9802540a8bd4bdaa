"""The unrolled baseline: differentiate through K iterations of a torch Gauss-Newton / LM solve.

The lower-level problem is the same PVGO (the back-end's `pvgo_residuals_torch`, same weights,
priors and loop kernel), solved by a dense damped Gauss-Newton in float64:

    x = [xi_0 .. xi_N-1 (pypose se3 [tau, phi]), dv_0 .. dv_N-1],  T_k <- T_k Exp(xi_k), v_k <- v_k + dv_k,
    (J^T J + lambda diag(J^T J) + eps I) delta = -J^T r,

with J the dense Jacobian of the stacked whitened residuals at x = 0 (reverse mode,
`torch.autograd.functional.jacobian(vectorize=True)`). With `create_graph=True` every
iteration's Jacobian, normal equations and solve stay on the autograd tape, so the gradient of
U = L(z, P_K(z)) flows through P_K as well: the unrolled gradient of the paper's comparison.
Dense, so for small problems (N of a few tens): memory O(K N^2), time O(K N^3).

The start P_0 is the back-end's own initializer (IMU dead reckoning by default), held constant.
A robust loop kernel enters as IRLS: the loop rows are scaled by sqrt(rho'(s)) at each iterate.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.measurements import Measurements
from islam_gtsam.learning.measurements import LiveTangents, live_tensors
from islam_gtsam.learning.one_step import Objective, grouped_cost, state_tensors

log = logging.getLogger(__name__)


@dataclass
class UnrolledResult:
    """U = L(z, P_K) with the autograd graph through all K iterations (when differentiable).

    Attributes:
        objective: U, its parts and the live tangents.
        T_world_body: [N, 4, 4] P_K poses (detached); v_world: [N, 3].
        costs: [K + 1] L after each iteration (float, index 0 = start).
        time_s: wall time of the forward (solve) part.
    """

    objective: Objective
    T_world_body: np.ndarray
    v_world: np.ndarray
    costs: list[float] = field(default_factory=list)
    time_s: float = 0.0


def _stacked_residual(meas, weights, imu_frame: str, T, v):
    """Stacked whitened residual vector r(T, v) [R] (loop and C_VO rows IRLS-weighted by their robust kernels)."""
    from islam_gtsam.backend.pypose_backend import pvgo_residuals_torch, robust_kernel

    r = pvgo_residuals_torch(meas, T, v, weights, imu_frame)
    rows = []
    for key, val in r.items():
        if val.numel() == 0:
            continue
        kind, k = robust_kernel(weights, key)
        if kind != "none":
            s = val.detach().square().sum(-1, keepdim=True)
            rows.append(val * _irls_sqrt_weight(s, kind, k))
        else:
            rows.append(val)
    return torch.cat([x.reshape(-1) for x in rows])


def _irls_sqrt_weight(s: torch.Tensor, kind: str, k: float) -> torch.Tensor:
    """sqrt(rho'(s)) of rho = 2 * gtsam's loss(sqrt(s)) (huber / cauchy), on squared norms s [..., 1]."""
    if kind == "huber":
        return torch.where(s.sqrt() <= k, torch.ones_like(s), (k / s.sqrt().clamp_min(1e-300))).sqrt()
    if kind == "cauchy":
        return (1.0 / (1.0 + s / (k * k))).sqrt()
    raise IslamError(f"unknown robust kernel '{kind}'; choose none, huber or cauchy")


def gauss_newton_step(meas, weights, imu_frame: str, T, v, damping: float, create_graph: bool):
    """One damped Gauss-Newton step from (T pypose SE3 [N, 7], v [N, 3]) -> (T', v')."""
    import pypose as pp

    N = v.shape[0]

    def residual(x: torch.Tensor) -> torch.Tensor:
        xi, dv = x[: 6 * N].view(N, 6), x[6 * N :].view(N, 3)
        return _stacked_residual(meas, weights, imu_frame, T @ pp.se3(xi).Exp(), v + dv)

    x0 = torch.zeros(9 * N, dtype=v.dtype, device=v.device)
    J = torch.autograd.functional.jacobian(residual, x0, create_graph=create_graph, vectorize=True)
    r = residual(x0)
    H = J.T @ J
    # Marquardt scaling plus a tiny ridge: the priors fix the gauge, so H is regular in exact math
    A = H + damping * torch.diag(torch.diagonal(H)) + 1e-12 * torch.eye(9 * N, dtype=H.dtype, device=H.device)
    delta = torch.linalg.solve(A, -(J.T @ r))
    return T @ pp.se3(delta[: 6 * N].view(N, 6)).Exp(), v + delta[6 * N :].view(N, 3)


def unrolled_objective(
    problem: PVGOProblem,
    cfg: BackendConfig,
    iterations: int,
    live: Measurements | None = None,
    tangents: LiveTangents | None = None,
    damping: float = 0.0,
    differentiable: bool = True,
    initial: tuple[np.ndarray, np.ndarray] | None = None,
) -> UnrolledResult:
    """U = L(z, P_K(z)) after K = `iterations` damped Gauss-Newton steps on the live measurements.

    Args:
        problem: the detached problem (values of the live measurements; priors, loops, dt).
        cfg: back-end config (weights, covariances, imu_frame, priors, loop kernel, init).
        iterations: K >= 1.
        live / tangents: the differentiable measurements (measurements.live_tensors).
        damping: Marquardt damping lambda of every step. 0 (plain Gauss-Newton) is the default: on
            the benchmark problem Gauss-Newton reaches GTSAM's optimum in 2 steps, while even
            lambda = 1e-4 (times diag(J^T J)) slows it to a linear crawl, because the strongly
            weighted priors and VO rows dominate the diagonal of the weakly determined directions.
        differentiable: False runs the same solve without the tape (torch.no_grad), e.g. to pair
            it with the one-step gradient.
        initial: start (T [N, 4, 4], v [N, 3]); default the back-end's initializer.
    """
    from islam_gtsam.backend.graph import initial_states
    from islam_gtsam.backend.pypose_backend import problem_weights

    if iterations < 1:
        raise IslamError(f"learning.unrolled_iterations must be >= 1, got {iterations}")
    meas, tangents = live_tensors(problem, live, tangents)
    weights = problem_weights(problem, cfg)
    T0, v0 = initial_states(problem, cfg) if initial is None else initial
    T, v = state_tensors(T0, v0)
    t0 = time.perf_counter()
    costs = []
    with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
        with torch.no_grad():
            costs.append(float(grouped_cost(meas, T, v, weights, cfg.imu_frame)[0]))
        for _ in range(iterations):
            T, v = gauss_newton_step(meas, weights, cfg.imu_frame, T, v, damping, create_graph=differentiable)
            with torch.no_grad():
                costs.append(float(grouped_cost(meas, T, v, weights, cfg.imu_frame)[0]))
        if not differentiable:
            T, v = T.detach(), v.detach()
        U, parts = grouped_cost(meas, T, v, weights, cfg.imu_frame)
    elapsed = time.perf_counter() - t0
    if costs[-1] > costs[0] * (1 + 1e-9):
        log.warning("unrolled Gauss-Newton increased the cost (%.6g -> %.6g); raise the damping", costs[0], costs[-1])
    from islam_gtsam.geometry import convert

    return UnrolledResult(
        Objective(U, parts, tangents),
        convert.matrix_from_se3_lietensor(T),
        v.detach().cpu().numpy().copy(),
        costs,
        elapsed,
    )
