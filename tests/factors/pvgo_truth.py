"""A small PVGO with a known true state, for the factor and back-end tests (not a test module)."""

from __future__ import annotations

import numpy as np

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp, so3_exp

GRAVITY = np.array([0.0, 0.0, -9.81])


def true_trajectory(num_frames: int, dt_s: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth 3-D path. Returns (T_world_body [N, 4, 4], v_world [N, 3], dt_s [N-1])."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) * dt_s
    amp, freq, phase = rng.uniform(0.5, 2.0, 3), rng.uniform(0.1, 0.4, 3), rng.uniform(0, 2 * np.pi, 3)
    pos = amp * np.sin(2 * np.pi * freq * t[:, None] + phase) + np.array([0.3, 0.1, 0.0]) * t[:, None]
    vel = amp * 2 * np.pi * freq * np.cos(2 * np.pi * freq * t[:, None] + phase) + np.array([0.3, 0.1, 0.0])
    omega = rng.normal(0, 0.3, 3)
    R = np.empty((num_frames, 3, 3))
    R[0] = so3_exp(rng.normal(0, 0.5, 3))
    for k in range(num_frames - 1):
        R[k + 1] = R[k] @ so3_exp((omega + 0.2 * np.sin(t[k] + np.arange(3))) * dt_s)
    return make_se3(R, pos), vel, np.full(num_frames - 1, dt_s)


def measurements_from_truth(T: np.ndarray, v: np.ndarray, dt: np.ndarray, g: np.ndarray = GRAVITY) -> dict:
    """Exact measurements: every PVGO residual is zero at (T, v)."""
    R, p = T[:, :3, :3], T[:, :3, 3]
    Rt = np.swapaxes(R[:-1], -1, -2)
    T_vo = invert_se3(T[:-1]) @ T[1:]
    dR = Rt @ R[1:]
    dp = np.einsum("kij,kj->ki", Rt, p[1:] - p[:-1] - v[:-1] * dt[:, None] - 0.5 * g * dt[:, None] ** 2)
    dv = np.einsum("kij,kj->ki", Rt, v[1:] - v[:-1] - g * dt[:, None])
    return {"T_vo": T_vo, "dR_imu": dR, "dp_imu": dp, "dv_imu": dv}


def make_problem(
    num_frames: int = 30,
    noise: float = 0.0,
    loops: tuple[tuple[int, int], ...] = (),
    seed: int = 0,
    with_v0: bool = True,
    dead_reckoning_truth: bool = True,
) -> tuple[PVGOProblem, np.ndarray, np.ndarray]:
    """(problem, T_true [N, 4, 4], v_true [N, 3]); `noise` scales the measurement noise (0 = exact)."""
    T, v, dt = true_trajectory(num_frames, seed=seed)
    m = measurements_from_truth(T, v, dt)
    rng = np.random.default_rng(seed + 1)
    if noise > 0:
        n = num_frames - 1
        m["T_vo"] = m["T_vo"] @ se3_exp_batch(rng.normal(0, noise, (n, 6)) * np.array([0.01] * 3 + [0.02] * 3))
        m["dR_imu"] = m["dR_imu"] @ so3_exp(rng.normal(0, 0.005 * noise, (n, 3)))
        m["dp_imu"] = m["dp_imu"] + rng.normal(0, 0.005 * noise, (n, 3))
        m["dv_imu"] = m["dv_imu"] + rng.normal(0, 0.01 * noise, (n, 3))
    loop_edges = []
    for i, j in loops:
        Z = invert_se3(T[i]) @ T[j]
        if noise > 0:
            Z = Z @ se3_exp(rng.normal(0, 0.01 * noise, 6))
        loop_edges.append(LoopEdge(i, j, Z))
    problem = PVGOProblem(
        dt_s=dt,
        gravity_world=GRAVITY.copy(),
        T_world_body0=T[0].copy(),
        v_world0=v[0].copy() if with_v0 else None,
        R_world_body_dr=T[:, :3, :3].copy() if dead_reckoning_truth else None,
        loops=loop_edges,
        **m,
    )
    return problem, T, v


def se3_exp_batch(xi: np.ndarray) -> np.ndarray:
    """[M, 6] gtsam-order tangents -> [M, 4, 4]."""
    return np.stack([se3_exp(x) for x in xi])
