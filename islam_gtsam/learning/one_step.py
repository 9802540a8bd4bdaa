"""The one-step gradient of the bilevel problem (paper eq. 1-3, DESIGN.md section 1).

    min_theta U(f_theta, P*)   s.t.   P* = argmin_P L(f_theta(x), P),   U = L.

At the converged P* the graph is stationary, dL/dP* = 0, so the total derivative
dU*/dtheta = dL/dz . dz/dtheta + dL/dP* . dP*/dtheta reduces to its first term: evaluate L with
P* held constant (detached) and the measurements z live, and back-propagate. No derivative of
the solver is needed (contrast learning/unrolled.py).

Two equivalent ways to get dL/dz (both tested equal):
- 'torch': L is re-evaluated in torch with the back-end's own residuals and weights
  (`pvgo_residuals_torch`, `problem_weights`: the same noise models as the GTSAM graph, so
  U == 2 * graph.error(P*)), and autograd gives dL/dz;
- 'gtsam': GTSAM's converged linearization with respect to the measurements
  (`measurement_linearization`: dL/dz = 2 rho' J_z^T r_w per factor) is injected as the
  upstream gradient of the live tangents; torch only back-propagates it into theta.

Batch by batch: dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta) over frame pairs, so the trainer takes
dU/dz at P* first (`measurement_gradient`, by either route, with no network involved) and the
front-end pulls it back one batch of pairs at a time (frontend/cached.py, PipelineFrontend.backward):
at most one batch's activations are alive. `one_step_backward` is the all-at-once form (live
measurements of the whole sequence), kept as the reference the batchwise one is tested against.

The weights / covariances are constants of U: letting the denoiser's covariances change U's
weights would let it lower U by inflating them (a degenerate direction), so the covariances only
shape the solve (as in the paper, whose U uses the fixed weights w1..w4).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from islam_gtsam.backend.problem import PVGOProblem, PVGOResult
from islam_gtsam.config import BackendConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.measurements import MeasurementGradient, Measurements
from islam_gtsam.geometry import convert
from islam_gtsam.learning.measurements import (
    LiveTangents,
    learned_loop_index,
    live_tensors,
    zero_tangents,
)

log = logging.getLogger(__name__)

# pypose residual groups -> the factor-type names of PVGOResult.residual_norms
# factor kinds of the measurement linearization -> the live tangent their measurement is; kinds whose
# measurement no network produces (PnP loop edges, priors, bias random walks, ...) feed no gradient;
# the learned loop edges (LoopEdge.learned: measured by the VO network) feed 'xi_loop'.
MEASUREMENT_OF_KIND = {"vo": "xi_vo", "imu_rot": "w_rot", "tv": "dp", "dv": "dv"}
CONSTANT_KINDS = {"loop", "prior", "bias", "prior_bias"}
_warned_kinds: set[str] = set()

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
class Objective:
    """U (= L) and its parts, as torch scalars with the autograd graph to the live measurements.

    Attributes:
        U: the upper-level cost (= 2 * graph.error(P) of the GTSAM graph at the state used).
        parts: factor type ('vo', 'imu_rot', 'tv', 'dv', 'loop', 'prior') -> its share of U.
        tangents: the live tangents U was formed from.
    """

    U: torch.Tensor
    parts: dict[str, torch.Tensor]
    tangents: LiveTangents

    def parts_float(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in self.parts.items()}


def state_tensors(T_world_body: np.ndarray, v_world: np.ndarray, device: str = "cpu"):
    """Detached float64 state: (pypose SE3 [N, 7], v [N, 3]) from T [N, 4, 4], v [N, 3]."""
    T = convert.se3_lietensor_from_matrix(np.asarray(T_world_body, float), dtype=torch.float64, device=device)
    return T, torch.as_tensor(np.asarray(v_world, float), dtype=torch.float64, device=device)


def grouped_cost(meas, T, v, weights, imu_frame: str, bias=None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L and its per-factor-type parts from the back-end's torch residuals (robust kernel on loops)."""
    from islam_gtsam.backend.pypose_backend import pvgo_cost_torch, pvgo_residuals_torch

    costs = pvgo_cost_torch(pvgo_residuals_torch(meas, T, v, weights, imu_frame, bias=bias), weights)
    parts: dict[str, torch.Tensor] = {}
    for key, val in costs.items():
        name = NORM_KEYS[key]
        parts[name] = parts[name] + val if name in parts else val
    return sum(parts.values()), parts


def one_step_objective(
    problem: PVGOProblem,
    T_world_body: np.ndarray,
    v_world: np.ndarray,
    cfg: BackendConfig,
    live: Measurements | None = None,
    tangents: LiveTangents | None = None,
    bias: np.ndarray | None = None,
) -> Objective:
    """U evaluated in torch at the fixed state P* = (T_world_body [N, 4, 4], v_world [N, 3], bias [N, 6]
    = PVGOResult.bias when the graph has bias states, else None).

    Args:
        problem: the detached problem that was solved (its measurements are the live values).
        T_world_body, v_world: the converged state (constants).
        cfg: the back-end config of the solve (weights, covariances, imu_frame, priors, loop kernel).
        live / tangents: the differentiable measurements (see measurements.live_tensors).
    """
    from islam_gtsam.backend.pypose_backend import problem_weights

    meas, tangents = live_tensors(problem, live, tangents)
    weights = problem_weights(problem, cfg)
    T, v = state_tensors(T_world_body, v_world)
    b = None if bias is None else torch.as_tensor(np.asarray(bias), dtype=torch.float64)
    U, parts = grouped_cost(meas, T, v, weights, cfg.imu_frame, b)
    return Objective(U, parts, tangents)


def gtsam_measurement_gradients(
    problem: PVGOProblem,
    T_world_body: np.ndarray,
    v_world: np.ndarray,
    cfg: BackendConfig,
    bias: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """dL/dz from GTSAM's linearization at the state, per measurement kind, in the live tangents' layout.

    Returns {'xi_vo' [K_valid, 6] (PYPOSE order [tau, phi]), 'w_rot' [K, 3], 'dp' [K, 3], 'dv' [K, 3],
    and 'xi_loop' [L, 6] (PYPOSE order) where the problem has learned loop edges}:
    gtsam's right-perturbation gradients [omega, v] permuted at this boundary; for dp / dv the
    measurement is additive in the body frame, as in the torch tangents.
    """
    from islam_gtsam.backend.linearization import measurement_linearization

    lin = measurement_linearization(problem, cfg, T_world_body, v_world, bias)
    K = problem.num_frames - 1
    valid = np.ones(K, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    out = {
        "xi_vo": np.zeros((int(valid.sum()), 6)),
        "w_rot": np.zeros((K, 3)),
        "dp": np.zeros((K, 3)),
        "dv": np.zeros((K, 3)),
    }
    # pair index k -> row of the VO tangent (only valid pairs have a VO factor)
    row_of_pair = np.full(K, -1)
    row_of_pair[valid] = np.arange(int(valid.sum()))
    loop_idx = learned_loop_index(problem.loops)
    if loop_idx.size:
        out["xi_loop"] = np.zeros((loop_idx.size, 6))
        row_of_loop = np.full(len(problem.loops), -1)
        row_of_loop[loop_idx] = np.arange(loop_idx.size)
    for kind in lin.kinds:
        if kind == "loop" and loop_idx.size:
            kl = lin[kind]
            rows = row_of_loop[kl.measurement]
            keep = rows >= 0
            np.add.at(out["xi_loop"], rows[keep], convert.tangent_gtsam_to_pypose(kl.gradient()[keep]))
            continue
        if kind not in MEASUREMENT_OF_KIND:
            if kind not in CONSTANT_KINDS and kind not in _warned_kinds:
                _warned_kinds.add(kind)
                log.warning(
                    "factor kind '%s' has no learned measurement in the one-step gradient; its dU/dz is left out", kind
                )
            continue
        name = MEASUREMENT_OF_KIND[kind]
        kl = lin[kind]
        grad = kl.gradient()
        rows = row_of_pair[kl.measurement] if kind == "vo" else kl.measurement
        if kind == "vo":
            grad = convert.tangent_gtsam_to_pypose(grad)
        np.add.at(out[name], rows, grad)
    return out


def backward_one_step(tangents: LiveTangents, grads: dict[str, np.ndarray]) -> None:
    """Back-propagate given dL/dz (e.g. from `gtsam_measurement_gradients`) into whatever the live
    tangents depend on (accumulates into .grad like `U.backward()`)."""
    pairs = [
        (getattr(tangents, name), torch.as_tensor(g, dtype=torch.float64))
        for name, g in grads.items()
        if getattr(tangents, name) is not None and getattr(tangents, name).requires_grad
    ]
    if not pairs:
        raise IslamError("no live measurement requires a gradient; enable gradients of the network being trained")
    torch.autograd.backward([p[0] for p in pairs], [p[1] for p in pairs])


def one_step_backward(
    problem: PVGOProblem, result: PVGOResult, cfg: BackendConfig, live: Measurements, method: str = "torch"
) -> dict[str, float]:
    """One-step gradient of U at the solved P* into the live measurements' parameters (accumulated in .grad).

    Args:
        problem, result: the solved problem and its solution P*.
        cfg: the back-end config of the solve.
        live: differentiable measurements (must equal the problem's values).
        method: 'torch' (evaluate U in torch and call backward) or 'gtsam' (inject GTSAM's dL/dz).
    Returns:
        U and its parts (floats), evaluated in torch at P*.
    """
    if not result.converged:
        # the stationarity argument needs dL/dP* = 0; the gradient is still a descent direction
        # of L at fixed P, but no longer the gradient of U*(theta)
        log.warning(
            "one-step gradient at a solve that did not converge (%s); it approximates dU*/dtheta only",
            result.info.get("reason", result.solver),
        )
    bias = getattr(result, "bias", None)
    obj = one_step_objective(problem, result.T_world_body, result.v_world, cfg, live, bias=bias)
    if method == "torch":
        obj.U.backward()
    elif method == "gtsam":
        backward_one_step(
            obj.tangents, gtsam_measurement_gradients(problem, result.T_world_body, result.v_world, cfg, bias)
        )
    else:
        raise IslamError(f"unknown one-step method '{method}'; choose torch or gtsam")
    return {"U": float(obj.U.detach()), **obj.parts_float()}


def measurement_gradient(
    problem: PVGOProblem, result: PVGOResult, cfg: BackendConfig, method: str = "torch"
) -> tuple[MeasurementGradient, dict[str, float]]:
    """dU/dz per frame pair at the solved P* (no network involved), and U with its parts.

    The first factor of the one-step gradient dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta): the
    front-end pulls it back into the networks batch by batch (PipelineFrontend.backward), so the
    networks' activations are never alive for the whole sequence at once.

    Args:
        method: 'torch' (autograd of U, evaluated in torch at P*, w.r.t. leaf tangents of the
            measurements) or 'gtsam' (GTSAM's converged linearization, `gtsam_measurement_gradients`).
    Returns:
        (MeasurementGradient with xi_vo [K, 6] zero where VO is flagged, {'U': ..., parts}).
    """
    if not result.converged:
        log.warning(
            "one-step gradient at a solve that did not converge (%s); it approximates dU*/dtheta only",
            result.info.get("reason", result.solver),
        )
    K = problem.num_frames - 1
    valid = np.ones(K, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    grad = MeasurementGradient.zeros(K)
    bias = getattr(result, "bias", None)  # the bias states of P*, when the graph has them
    if method == "torch":
        leaves = zero_tangents(problem, requires_grad=True)
        obj = one_step_objective(problem, result.T_world_body, result.v_world, cfg, tangents=leaves, bias=bias)
        obj.U.backward()
        parts = {"U": float(obj.U.detach()), **obj.parts_float()}
        names = ("xi_vo", "w_rot", "dp", "dv") + (("xi_loop",) if leaves.xi_loop is not None else ())
        got = {
            n: (
                getattr(leaves, n).grad if getattr(leaves, n).grad is not None else torch.zeros_like(getattr(leaves, n))
            ).numpy()
            for n in names
        }
    elif method == "gtsam":
        with torch.no_grad():
            obj = one_step_objective(
                problem,
                result.T_world_body,
                result.v_world,
                cfg,
                tangents=zero_tangents(problem, requires_grad=False),
                bias=bias,
            )
        parts = {"U": float(obj.U), **obj.parts_float()}
        got = gtsam_measurement_gradients(problem, result.T_world_body, result.v_world, cfg, bias)
    else:
        raise IslamError(f"unknown one-step method '{method}'; choose torch or gtsam")
    grad.xi_vo[valid] = got["xi_vo"]
    grad.w_rot[:], grad.dp[:], grad.dv[:] = got["w_rot"], got["dp"], got["dv"]
    grad.xi_loop = got.get("xi_loop")
    return grad, parts


# ---------------------------------------------------------------------------------------------
# per frame pair: U's share, a held-out portion, a robust (clipped) dU/dz

PAIR_GROUPS = ("vo", "imu_rot", "tv", "dv", "bias")  # residual groups that belong to one frame pair


def pair_costs(problem: PVGOProblem, result: PVGOResult, cfg: BackendConfig) -> np.ndarray:
    """Each frame pair's share of U at the solved P* [K]: its VO factor, its IMU rotation, translation
    and velocity terms and (with bias states) its bias random walk. Loop edges and priors belong to
    no pair, so sum(pair_costs) = U - U_loop - U_prior."""
    from islam_gtsam.backend.pypose_backend import problem_weights, pvgo_residuals_torch

    K = problem.num_frames - 1
    bias = getattr(result, "bias", None)
    with torch.no_grad():
        meas, _ = live_tensors(problem, tangents=zero_tangents(problem, requires_grad=False))
        T, v = state_tensors(result.T_world_body, result.v_world)
        b = None if bias is None else torch.as_tensor(np.asarray(bias), dtype=torch.float64)
        r = pvgo_residuals_torch(meas, T, v, problem_weights(problem, cfg), cfg.imu_frame, bias=b)
    out = np.zeros(K)
    np.add.at(out, meas.vo_index.numpy(), r["vo"].square().sum(-1).numpy())
    for key in PAIR_GROUPS[1:]:
        if key in r and r[key].shape[0] == K:
            out += r[key].square().sum(-1).numpy()
    return out


def validation_pairs(K: int, fraction: float, block: int) -> np.ndarray:
    """[K] bool: the frame pairs held out from the gradient, contiguous blocks of `block` pairs spread
    evenly over the sequence (block b is held out where floor((b+1) f) > floor(b f)), so that about
    `fraction` of the pairs, from every part of the trajectory, are held out. All False for
    fraction 0 or fewer than two blocks' pairs."""
    mask = np.zeros(K, bool)
    if fraction <= 0 or 2 * block > K:
        return mask
    nblocks = -(-K // block)
    for b in range(nblocks):
        if math.floor((b + 1) * fraction) > math.floor(b * fraction):
            mask[b * block : (b + 1) * block] = True
    if mask.all():  # a tiny sequence: keep at least one training block
        mask[:block] = False
    return mask


def hold_out(grad: MeasurementGradient, held: np.ndarray) -> MeasurementGradient:
    """dU/dz with the rows of the held-out pairs zeroed (they are in the graph but teach nothing)."""
    if not held.any():
        return grad
    for arr in (grad.xi_vo, grad.w_rot, grad.dp, grad.dv):
        arr[held] = 0.0
    return grad


def clip_pair_gradients(grad: MeasurementGradient, factor: float) -> tuple[MeasurementGradient, dict[str, float]]:
    """Each pair's dU/dz clipped to `factor` x the median norm over the pairs whose norm is not 0,
    separately for its VO part (xi_vo [6]) and its IMU part ([w_rot, dp, dv], 9): a Huber-like upper
    level, in which no pair's pull exceeds a multiple of the typical pair's. In place; returns the
    gradient and, per part, the share of pairs clipped. factor 0: no clipping."""
    info: dict[str, float] = {}
    if factor <= 0:
        return grad, info
    parts = {"vo": [grad.xi_vo], "imu": [grad.w_rot, grad.dp, grad.dv]}
    for name, arrays in parts.items():
        norm = np.sqrt(sum(np.square(a).sum(-1) for a in arrays))
        nz = norm > 0
        if not nz.any():
            continue
        cap = factor * float(np.median(norm[nz]))
        scale = np.where(norm > cap, cap / np.maximum(norm, 1e-300), 1.0)
        for a in arrays:
            a *= scale[:, None]
        info[name] = float(np.mean(norm[nz] > cap))
    return grad, info


def top_pair_share(grad: MeasurementGradient, share: float = 0.05) -> float:
    """Share of sum_k |dU/dz_k|^2 (all measurement kinds of pair k) held by the largest `share` of
    the pairs: near `share` when every pair pulls alike, near 1 when a few pairs dominate."""
    sq = sum(np.square(a).sum(-1) for a in (grad.xi_vo, grad.w_rot, grad.dp, grad.dv))
    total = float(sq.sum())
    if total <= 0:
        return float("nan")
    n = max(1, int(math.ceil(share * sq.size)))
    return float(np.sort(sq)[-n:].sum() / total)


# ---------------------------------------------------------------------------------------------
# the bias states of the learning's lower level (learning.bias), a robust upper level (learning.upper_kernel)


def fixed_bias_problem(problem: PVGOProblem, bias: np.ndarray) -> PVGOProblem:
    """The problem with its IMU bias states held at `bias` [N, 6] ([acc, gyro], relative to the
    front-end's biases, as PVGOResult.bias): the deltas corrected to first order exactly as the
    bias-aware constraints do at those states (dR Exp(J_R b_k), dp + J_p b_k, dv + J_v b_k;
    pypose_backend.pvgo_residuals_torch, factors/kernels.py), and no bias Jacobians, so a solve with
    backend.imu_bias 'none' is the bias-state graph with every B(k) fixed at b_k (its random walk and
    prior are then constants)."""
    from islam_gtsam.geometry.lie import so3_exp

    if problem.bias_jac is None:
        raise IslamError("learning.bias fixed needs bias Jacobians in the problem (backend.imu_bias estimate)")
    b = np.asarray(bias, dtype=np.float64)
    K = problem.num_frames - 1
    if b.shape != (K + 1, 6):
        raise IslamError(f"learning.bias fixed: the held biases must be [{K + 1}, 6], got {b.shape}")
    corr = np.einsum("kij,kj->ki", np.asarray(problem.bias_jac, float), b[:-1])  # [K, 9]: [dphi, dp, dv]
    dR = np.asarray(problem.dR_imu, float) @ np.stack([so3_exp(c) for c in corr[:, 0:3]])
    from dataclasses import replace

    return replace(
        problem,
        dR_imu=dR,
        dp_imu=np.asarray(problem.dp_imu, float) + corr[:, 3:6],
        dv_imu=np.asarray(problem.dv_imu, float) + corr[:, 6:9],
        bias_jac=None,
    )


def vo_pair_squares(problem: PVGOProblem, result: PVGOResult, cfg: BackendConfig) -> np.ndarray:
    """[K] each pair's squared whitened VO residual |r_k|^2 at the solved P* (its share of U_vo; 0 where
    the pair has no VO edge)."""
    from islam_gtsam.backend.pypose_backend import problem_weights, pvgo_residuals_torch

    K = problem.num_frames - 1
    with torch.no_grad():
        meas, _ = live_tensors(problem, tangents=zero_tangents(problem, requires_grad=False))
        T, v = state_tensors(result.T_world_body, result.v_world)
        r = pvgo_residuals_torch(meas, T, v, problem_weights(problem, cfg), cfg.imu_frame, bias=None)
    out = np.zeros(K)
    np.add.at(out, meas.vo_index.numpy(), r["vo"].square().sum(-1).numpy())
    return out


def kernel_rho(s: np.ndarray, kind: str, c: float) -> np.ndarray:
    """rho(s) of the upper level's kernel on squared whitened norms s (rho(s) ~ s for s << c^2)."""
    s = np.asarray(s, dtype=np.float64)
    if kind == "none":
        return s
    if kind == "cauchy":
        return c * c * np.log1p(s / (c * c))
    if kind == "huber":
        n = np.sqrt(s)
        return np.where(n <= c, s, 2.0 * c * n - c * c)
    raise IslamError(f"unknown learning.upper_kernel '{kind}'; choose none, cauchy or huber")


def kernel_weight(s: np.ndarray, kind: str, c: float) -> np.ndarray:
    """rho'(s) = d rho / d s: the IRLS weight of a pair with squared whitened norm s (1 for small s)."""
    s = np.asarray(s, dtype=np.float64)
    if kind == "none":
        return np.ones_like(s)
    if kind == "cauchy":
        return 1.0 / (1.0 + s / (c * c))
    if kind == "huber":
        n = np.sqrt(s)
        return np.where(n <= c, 1.0, c / np.maximum(n, 1e-300))
    raise IslamError(f"unknown learning.upper_kernel '{kind}'; choose none, cauchy or huber")


def robust_upper_cost(cost: float, squares: np.ndarray, kind: str, c: float) -> float:
    """U with the VO terms under the kernel: the solve's cost with each pair's |r_k|^2 replaced by rho."""
    if kind == "none":
        return float(cost)
    return float(cost - squares.sum() + kernel_rho(squares, kind, c).sum())


def reweight_vo(grad: MeasurementGradient, squares: np.ndarray, kind: str, c: float) -> np.ndarray:
    """Each pair's VO dU/dz times rho'(|r_k|^2) (the robust U's gradient at P* held fixed), in place;
    returns the weights [K]."""
    w = kernel_weight(squares, kind, c)
    grad.xi_vo *= w[:, None]
    return w
