"""The per-segment preintegration loop of frontend/preintegration.py before its vectorized rewrite (commit
cfbee8d), kept verbatim as the reference the rewrite is tested against (tests/frontend/test_preintegration_fast.py)."""

from __future__ import annotations

import torch

from islam_gtsam.frontend.preintegration import Scheme, SegmentGrid, _gather, _rotate_pv
from islam_gtsam.frontend.torch_lie import hat, so3_exp, so3_right_jacobian


def _eye3_like(t: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=t.dtype, device=t.device)


def _navstate_to_frame_k(cov: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    # NavState-local dp_true = dp_hat + dR_hat delta: the frame-k perturbation is dR_hat delta
    return _rotate_pv(cov, dR)


def _integrate(
    grid: SegmentGrid,
    gyro: torch.Tensor,
    acc: torch.Tensor,
    gpsd: torch.Tensor,
    apsd: torch.Tensor,
    scheme: Scheme,
    with_cov: bool,
    integration_var: float,
):
    K, S = grid.dt_s.shape
    dtype, device = gyro.dtype, gyro.device
    dt_all = torch.as_tensor(grid.dt_s, dtype=dtype, device=device)
    if scheme == "euler":
        w0 = w1 = _gather(gyro, grid.idx0)
        a0 = a1 = _gather(acc, grid.idx0)
    else:
        w0, w1 = _gather(gyro, grid.idx_a, grid.w_a), _gather(gyro, grid.idx_b, grid.w_b)
        a0, a1 = _gather(acc, grid.idx_a, grid.w_a), _gather(acc, grid.idx_b, grid.w_b)
    # white noise of PSD q averaged over a segment of length dt has variance q / dt (gtsam: aCov / dt);
    # padding (dt = 0) gets 0, and its B matrices are 0 anyway
    inv_dt = torch.where(
        dt_all > 0, 1.0 / torch.where(dt_all > 0, dt_all, torch.ones_like(dt_all)), torch.zeros_like(dt_all)
    )[..., None]
    gv, av = _gather(gpsd, grid.idx0) * inv_dt, _gather(apsd, grid.idx0) * inv_dt
    eye = torch.eye(3, dtype=dtype, device=device)
    R = eye.expand(K, 3, 3)
    p = torch.zeros((K, 3), dtype=dtype, device=device)
    v = torch.zeros((K, 3), dtype=dtype, device=device)
    cov = torch.zeros((K, 9, 9), dtype=dtype, device=device)
    # bias Jacobians (module doc of Preintegrated.bias_jac): J_R = dphi/db_g, J_pa, J_pg, J_va, J_vg
    zero3 = torch.zeros((K, 3, 3), dtype=dtype, device=device)
    J_R, J_pa, J_pg, J_va, J_vg = zero3, zero3, zero3, zero3, zero3
    for j in range(S):
        dt = dt_all[:, j, None]
        w_mid = 0.5 * (w0[:, j] + w1[:, j])
        E = so3_exp(w_mid * dt)
        R_next = R @ E
        dt3 = dt[..., None]
        # R(b) = R_hat Exp(J_R db_g); one step: J_R+ = E^T J_R - Jr(w dt) dt
        J_R_next = E.transpose(-1, -2) @ J_R - so3_right_jacobian(w_mid * dt) * dt3
        # body-frame-k acceleration over the segment: rotated at the start (Euler, as gtsam),
        # or the mean of both ends, each rotated by its own orientation (midpoint)
        if scheme == "euler":
            a_k = (R @ a0[:, j, :, None])[..., 0]
            A_a = -R  # d a_k / d b_a
            A_g = -R @ hat(a0[:, j]) @ J_R  # d(R Exp(J_R db) a) / d b_g = -R [a]x J_R
        else:
            a_k = 0.5 * ((R @ a0[:, j, :, None]) + (R_next @ a1[:, j, :, None]))[..., 0]
            A_a = -0.5 * (R + R_next)
            A_g = -0.5 * (R @ hat(a0[:, j]) @ J_R + R_next @ hat(a1[:, j]) @ J_R_next)
        if with_cov:
            a_body = 0.5 * (a0[:, j] + a1[:, j])
            cov = _propagate_cov(cov, E, a_body, w_mid, dt, gv[:, j], av[:, j], integration_var)
        p = p + v * dt + 0.5 * a_k * dt * dt
        v = v + a_k * dt
        J_pa = J_pa + J_va * dt3 + 0.5 * A_a * dt3 * dt3
        J_pg = J_pg + J_vg * dt3 + 0.5 * A_g * dt3 * dt3
        J_va = J_va + A_a * dt3
        J_vg = J_vg + A_g * dt3
        R, J_R = R_next, J_R_next
    if with_cov:
        cov = _navstate_to_frame_k(cov, R)
    bias_jac = torch.zeros((K, 9, 6), dtype=dtype, device=device)
    bias_jac[:, 0:3, 3:6] = J_R
    bias_jac[:, 3:6, 0:3], bias_jac[:, 3:6, 3:6] = J_pa, J_pg
    bias_jac[:, 6:9, 0:3], bias_jac[:, 6:9, 3:6] = J_va, J_vg
    return R, p, v, cov, bias_jac


def _propagate_cov(
    cov: torch.Tensor,
    E: torch.Tensor,
    a: torch.Tensor,
    w: torch.Tensor,
    dt: torch.Tensor,
    gvar: torch.Tensor,
    avar: torch.Tensor,
    integration_var: float,
) -> torch.Tensor:
    """One first-order step in NavState-local coordinates (derivation in the module docstring).

    phi+ = E^T phi + Jr(w dt) dt n_g;  dv+ = E^T (dv - [a]x phi dt + n_a dt);
    dp+ = E^T (dp + dv dt - 1/2 [a]x phi dt^2 + 1/2 n_a dt^2).
    """
    K = cov.shape[0]
    Et = E.transpose(-1, -2)
    ax = hat(a)
    dt3 = dt[..., None]
    A = torch.zeros((K, 9, 9), dtype=cov.dtype, device=cov.device)
    A[:, 0:3, 0:3] = Et
    A[:, 3:6, 0:3] = -0.5 * Et @ ax * dt3 * dt3
    A[:, 3:6, 3:6] = Et
    A[:, 3:6, 6:9] = Et * dt3
    A[:, 6:9, 0:3] = -Et @ ax * dt3
    A[:, 6:9, 6:9] = Et
    Bg = so3_right_jacobian(w * dt) * dt3  # [K, 3, 3] on phi
    Ba_p, Ba_v = 0.5 * Et * dt3 * dt3, Et * dt3
    new = A @ cov @ A.transpose(-1, -2)
    noise = torch.zeros_like(cov)
    noise[:, 0:3, 0:3] = Bg @ (gvar[..., None] * Bg.transpose(-1, -2))
    Ba = torch.cat([Ba_p, Ba_v], 1)  # [K, 6, 3] on [dp, dv]
    noise[:, 3:9, 3:9] = Ba @ (avar[..., None] * Ba.transpose(-1, -2))
    if integration_var:
        noise[:, 3:6, 3:6] += integration_var * dt3 * _eye3_like(cov)
    # padded segments have dt = 0: E = I, A = I and zero noise, so they change nothing
    return new + noise
