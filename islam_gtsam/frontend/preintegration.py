"""Differentiable IMU preintegration per camera interval, from a zero state, batched in torch.

For every camera interval [t_k, t_k+1] the IMU is integrated from R = I, p = 0, v = 0 in the
body frame of frame k, WITHOUT gravity and without the v_k * dt term (the back-end adds both,
see islam_gtsam/backend/problem.py). All intervals of a sequence are integrated at once: the
IMU samples are cut into segments at the camera timestamps, laid out as a padded [K, S] grid
(K intervals, S = most segments in one interval; padding has dt = 0 and is an exact no-op),
and one vectorized step per segment column is taken, so the cost is S small batched steps.

Two integration schemes (`scheme`):
- 'euler' (default, as frontend.imu.preintegration_scheme): each segment holds the last sample at or before its start (zero-order hold) and
  takes one Euler step: p += v dt + 1/2 R a dt^2, v += R a dt, R <- R Exp(w dt). This is exactly
  gtsam's PreintegratedImuMeasurements.integrateMeasurement(a, w, dt) on the same segments.
- 'midpoint': the measurements are linearly interpolated to both ends of each segment
  and averaged (w_mid for the rotation, the mean of the two rotated accelerations for v, p), as
  VINS-Mono does. It is second-order accurate in dt, where the Euler step is first order.

Covariance: first-order propagation of the per-sample measurement noise, returned in the
frame-k convention [phi, dp, dv]: the true delta is  R = dR_hat Exp(phi), p = dp_hat + dp,
v = dv_hat + dv, with dp, dv additive in body frame k -- the frame in which the back-end's
C_t×v / C_Δv residuals see them after rotating by R_k. It is gtsam's TangentPreintegration
preintMeasCov (the 4.3 wheel's scheme: additive p, v in frame i, rotation on theta = Log dR)
with its rotation block mapped by the right Jacobian, Sigma_phi = Jr(theta) Sigma_theta Jr^T;
tests/frontend/test_preintegration.py checks that to 1e-6 (correlation-normalized).
Internally the propagation runs in NavState-local coordinates (dp, dv in the frame at the end
of the interval, as gtsam's NavState.retract), converted at the end; `covariance_to_navstate`
gives that convention back.
Noise enters as a continuous-time power spectral density per sample [M, 3]: sigma_c^2 of a
white-noise density sigma_c, in (rad/s)^2/Hz and (m/s^2)^2/Hz -- the unit of gtsam's
setGyroscopeCovariance / setAccelerometerCovariance and of pypose's gyro_cov / acc_cov. A segment
of length dt gets the discrete variance psd / dt, exactly gtsam's aCov / dt, which stays right
where the sampling jitters or a camera timestamp splits a sample (a per-sample variance would not).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.torch_lie import hat, so3_exp, so3_right_jacobian

log = logging.getLogger(__name__)

Scheme = Literal["euler", "midpoint"]


@dataclass(frozen=True)
class SegmentGrid:
    """IMU samples cut at camera timestamps into a padded grid of segments.

    Attributes:
        dt_s: [K, S] segment durations (0 on padding).
        idx0: [K, S] int64 sample index held over the segment (zero-order hold, Euler).
        idx_a, w_a: [K, S] left sample index and weight of the linear interpolation at the segment start.
        idx_b, w_b: [K, S] the same at the segment end (value = (1-w) x[idx] + w x[idx+1]).
        interval_dt_s: [K] camera intervals.
        coverage_ok: [K] bool, False where the IMU does not cover the interval or has a gap.
    """

    dt_s: np.ndarray
    idx0: np.ndarray
    idx_a: np.ndarray
    w_a: np.ndarray
    idx_b: np.ndarray
    w_b: np.ndarray
    interval_dt_s: np.ndarray
    coverage_ok: np.ndarray


def _interp_index(t_imu_ns: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left index i and weight w with t = (1-w) t_i + w t_i+1 (clamped to the log's span)."""
    i = np.clip(np.searchsorted(t_imu_ns, t_ns, side="right") - 1, 0, len(t_imu_ns) - 2)
    span = (t_imu_ns[i + 1] - t_imu_ns[i]).astype(np.float64)
    w = np.clip((t_ns - t_imu_ns[i]).astype(np.float64) / span, 0.0, 1.0)
    return i, w


def build_segments(t_imu_ns: np.ndarray, t_cam_ns: np.ndarray, max_gap_s: float = 0.05) -> SegmentGrid:
    """Cut the IMU timeline at the camera timestamps.

    Args:
        t_imu_ns: [M] int64 increasing IMU timestamps.
        t_cam_ns: [N] int64 increasing camera timestamps (N >= 2).
        max_gap_s: an interval containing a larger gap between IMU samples is flagged.
    """
    t_imu_ns = np.asarray(t_imu_ns, dtype=np.int64)
    t_cam_ns = np.asarray(t_cam_ns, dtype=np.int64)
    if t_imu_ns.ndim != 1 or len(t_imu_ns) < 2:
        raise IslamError("the IMU log needs at least 2 samples; check the sequence's imu0/data.csv")
    if t_cam_ns.ndim != 1 or len(t_cam_ns) < 2:
        raise IslamError("preintegration needs at least 2 camera timestamps")
    if np.any(np.diff(t_imu_ns) <= 0) or np.any(np.diff(t_cam_ns) <= 0):
        raise IslamError("IMU and camera timestamps must be strictly increasing; sort or deduplicate the log")
    K = len(t_cam_ns) - 1
    # segment boundaries of interval k: t_k, the IMU samples strictly inside, t_k+1
    first = np.searchsorted(t_imu_ns, t_cam_ns[:-1], side="right")
    last = np.searchsorted(t_imu_ns, t_cam_ns[1:], side="left")
    inner = np.maximum(last - first, 0)
    S = int(inner.max()) + 1
    bounds = np.empty((K, S + 1), dtype=np.int64)
    cols = np.arange(S + 1)[None, :]
    sample_idx = np.clip(first[:, None] + cols - 1, 0, len(t_imu_ns) - 1)
    bounds[:] = np.where(cols <= inner[:, None], t_imu_ns[sample_idx], t_cam_ns[1:, None])
    bounds[:, 0] = t_cam_ns[:-1]
    bounds = np.minimum(bounds, t_cam_ns[1:, None])
    dt = (np.diff(bounds, axis=1)).astype(np.float64) * 1e-9
    start = bounds[:, :-1]
    idx0 = np.clip(np.searchsorted(t_imu_ns, start, side="right") - 1, 0, len(t_imu_ns) - 1)
    idx_a, w_a = _interp_index(t_imu_ns, start)
    idx_b, w_b = _interp_index(t_imu_ns, bounds[:, 1:])
    covered = (t_imu_ns[0] <= t_cam_ns[:-1]) & (t_imu_ns[-1] >= t_cam_ns[1:])
    gaps = np.diff(bounds, axis=1).max(axis=1) * 1e-9 <= max_gap_s
    return SegmentGrid(dt, idx0, idx_a, w_a, idx_b, w_b, np.diff(t_cam_ns) * 1e-9, covered & gaps)


@dataclass
class Preintegrated:
    """Per-interval preintegrated deltas (torch, differentiable).

    Attributes:
        dR: [K, 3, 3] R_bk_bk+1.
        dp: [K, 3] position delta in body frame k (zero start velocity, no gravity).
        dv: [K, 3] velocity delta in body frame k (no gravity).
        cov: [K, 9, 9] covariance [phi, dp, dv] in the frame-k convention (module docstring), or None.
        dt_s: [K] interval durations.
        valid: [K] bool, IMU covers the interval without gaps and the numbers are finite.
        bias_jac: [K, 9, 6] first-order bias Jacobians d[phi, dp, dv] / d[b_acc, b_gyro] (rows in the
            frame-k convention of `cov`, columns in gtsam.imuBias.ConstantBias order): the deltas of
            biases b_hat + db (b_hat = the biases the samples were corrected with) are
            dR Exp(J_R^g db_g), dp + J_p^a db_a + J_p^g db_g, dv + J_v^a db_a + J_v^g db_g
            (Forster et al. 2017, eqs. 44; J_R^a = 0).
    """

    dR: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    cov: torch.Tensor | None
    dt_s: torch.Tensor
    valid: torch.Tensor
    bias_jac: torch.Tensor | None = None


def _per_sample(x: torch.Tensor | np.ndarray | float | None, M: int, like: torch.Tensor, name: str) -> torch.Tensor:
    """A scalar, [3] or [M, 3] quantity as a [M, 3] tensor (zeros for None)."""
    if x is None:
        return torch.zeros((M, 3), dtype=like.dtype, device=like.device)
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if x.shape in ((), (3,)):
        return x.expand(M, 3)
    if x.shape != (M, 3):
        raise ValueError(f"{name} must be [3] or [{M}, 3], got {tuple(x.shape)}")
    return x


def preintegrate(
    t_imu_ns: np.ndarray,
    gyro_rad_s: torch.Tensor,
    accel_m_s2: torch.Tensor,
    t_cam_ns: np.ndarray,
    bias_gyro: torch.Tensor | np.ndarray | None = None,
    bias_acc: torch.Tensor | np.ndarray | None = None,
    gyro_psd: torch.Tensor | np.ndarray | float | None = None,
    acc_psd: torch.Tensor | np.ndarray | float | None = None,
    scheme: Scheme = "euler",
    max_gap_s: float = 0.05,
    integration_var: float = 0.0,
) -> Preintegrated:
    """Preintegrate the IMU over every camera interval from a zero state.

    Args:
        t_imu_ns: [M] int64 IMU timestamps.
        gyro_rad_s, accel_m_s2: [M, 3] measurements (torch keeps the autograd graph; numpy is
            converted to float64).
        t_cam_ns: [N] int64 camera timestamps -> K = N - 1 intervals.
        bias_gyro, bias_acc: [3] or [M, 3] biases subtracted from the measurements.
        gyro_psd, acc_psd: scalar, [3] or [M, 3] white-noise PSDs ((rad/s)^2/Hz, (m/s^2)^2/Hz,
            i.e. density^2) per sample; None = no covariance.
        scheme: 'euler' (default, as frontend.imu.preintegration_scheme and ImuFrontend; identical to gtsam's
            integration) or 'midpoint'.
        integration_var: gtsam's integrationCovariance (m^2/s), added as var * dt to the dp block.
    Returns:
        Preintegrated with K intervals.
    """
    if scheme not in ("euler", "midpoint"):
        raise IslamError(f"unknown preintegration scheme '{scheme}'; use 'euler' or 'midpoint'")
    gyro = torch.as_tensor(gyro_rad_s) if not torch.is_tensor(gyro_rad_s) else gyro_rad_s
    if not torch.is_floating_point(gyro):
        gyro = gyro.double()
    acc = torch.as_tensor(accel_m_s2, dtype=gyro.dtype, device=gyro.device)
    M = len(t_imu_ns)
    if gyro.shape != (M, 3) or acc.shape != (M, 3):
        raise ValueError(f"gyro and accel must be [{M}, 3], got {tuple(gyro.shape)} and {tuple(acc.shape)}")
    grid = build_segments(t_imu_ns, t_cam_ns, max_gap_s)
    gyro = gyro - _per_sample(bias_gyro, M, gyro, "bias_gyro")
    acc = acc - _per_sample(bias_acc, M, gyro, "bias_acc")
    with_cov = gyro_psd is not None or acc_psd is not None
    gpsd = _per_sample(gyro_psd, M, gyro, "gyro_psd")
    apsd = _per_sample(acc_psd, M, gyro, "acc_psd")
    out = _integrate(grid, gyro, acc, gpsd, apsd, scheme, with_cov, integration_var)
    finite = torch.isfinite(out[0]).flatten(1).all(1) & torch.isfinite(out[1]).all(1) & torch.isfinite(out[2]).all(1)
    valid = torch.as_tensor(grid.coverage_ok, device=gyro.device) & finite
    if not bool(valid.all()):
        log.warning(
            "preintegration: %d of %d intervals flagged (IMU gap, not covered or non-finite)",
            int((~valid).sum()),
            len(valid),
        )
    dt_s = torch.as_tensor(grid.interval_dt_s, dtype=gyro.dtype, device=gyro.device)
    return Preintegrated(out[0], out[1], out[2], out[3] if with_cov else None, dt_s, valid, out[4])


def _gather(x: torch.Tensor, idx: np.ndarray, w: np.ndarray | None = None) -> torch.Tensor:
    """x [M, 3] sampled on the grid: [K, S, 3] (linear interpolation when w is given)."""
    i = torch.as_tensor(idx, device=x.device)
    if w is None:
        return x[i]
    wt = torch.as_tensor(w, dtype=x.dtype, device=x.device)[..., None]
    return (1.0 - wt) * x[i] + wt * x[torch.clamp(i + 1, max=x.shape[0] - 1)]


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


def _eye3_like(t: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=t.dtype, device=t.device)


def _rotate_pv(cov: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """J cov J^T with J = blockdiag(I, M, M): re-express the dp, dv perturbations by M [K, 3, 3]."""
    K = cov.shape[0]
    J = torch.zeros((K, 9, 9), dtype=cov.dtype, device=cov.device)
    J[:, 0:3, 0:3] = _eye3_like(cov)
    J[:, 3:6, 3:6] = M
    J[:, 6:9, 6:9] = M
    return J @ cov @ J.transpose(-1, -2)


def _navstate_to_frame_k(cov: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    # NavState-local dp_true = dp_hat + dR_hat delta: the frame-k perturbation is dR_hat delta
    return _rotate_pv(cov, dR)


def covariance_to_navstate(cov: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    """Frame-k covariances [K, 9, 9] -> gtsam NavState-local convention (dp, dv perturbations in the
    body frame at the end of the interval, as NavState.retract applies them): J = blockdiag(I, dR^T, dR^T)."""
    return _rotate_pv(cov, dR.transpose(-1, -2))
