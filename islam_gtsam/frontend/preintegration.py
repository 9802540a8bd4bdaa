"""Differentiable IMU preintegration per camera interval, from a zero state, batched in torch.

For every camera interval [t_k, t_k+1] the IMU is integrated from R = I, p = 0, v = 0 in the
body frame of frame k, WITHOUT gravity and without the v_k * dt term (the back-end adds both,
see islam_gtsam/backend/problem.py). All intervals of a sequence are integrated at once: the
IMU samples are cut into segments at the camera timestamps, laid out as a padded [K, S] grid
(K intervals, S = most segments in one interval; padding has dt = 0 and is an exact no-op),
and every segment of every interval is integrated at once: the recursions are sums (cumulative sums over
the segments) but for the orientations, whose chain is a log-depth scan of batched 3 x 3 products
(`_integrate`), so an interval of ~10 samples costs about what a whole sequence does.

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


def _prefix_products(E: torch.Tensor) -> torch.Tensor:
    """Ordered prefix products along dim 1: out[:, j] = E[:, 0] @ E[:, 1] @ ... @ E[:, j] for E [K, S, 3, 3],
    in ceil(log2 S) batched products (Hillis-Steele scan: each step joins a block with the one before it)."""
    out, d, S = E, 1, E.shape[1]
    while d < S:
        out = torch.cat([out[:, :d], out[:, :-d] @ out[:, d:]], 1)
        d *= 2
    return out


def _exclusive_cumsum(x: torch.Tensor) -> torch.Tensor:
    """Sums over dim 1 of the entries before each one: [K, S, ...] -> [K, S, ...] (0 at j = 0)."""
    return torch.cat([torch.zeros_like(x[:, :1]), torch.cumsum(x, 1)[:, :-1]], 1)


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
    """Every segment of every interval at once: the per-segment recursions (module doc) in closed form.

    Segment j of an interval has rotation E_j = Exp(w_j dt_j), orientation R_j = E_0 .. E_j-1 at its start
    (R_j+1 at its end), body-frame-k acceleration a_k,j (R_j a_j, or the midpoint mean). Then
    v = sum_j a_k,j dt_j, p = sum_j (v_j dt_j + a_k,j dt_j^2 / 2) with v_j the sum before j, and the
    bias Jacobians are sums of the same form (J_R,j = -R_j^T sum_{i<j} R_i+1 Jr_i dt_i). The covariance is
    the sum over segments i of G_i diag(noise_i) G_i^T, G_i the first-order map of segment i's gyro and
    accelerometer noise to the end state, written in frame-k coordinates (theta = R phi, dp, dv):
      theta <- R_i+1 Jr_i dt_i n_g;  dv <- -[U_i]x R_i+1 Jr_i dt_i n_g + R_i dt_i n_a;
      dp <- -[W_i]x R_i+1 Jr_i dt_i n_g + R_i dt_i (dt_i / 2 + T_i) n_a,
    with u_j = R_j a_j dt_j, U_i = sum_{j>i} u_j, T_i = sum_{j>i} dt_j and
    W_i = sum_{j>i} dt_j (sum_{i<l<j} u_l + u_j / 2): the same linear map as propagating the 9 x 9
    covariance segment by segment (first-order steps in NavState-local coordinates), composed. Only the orientations are a
    chain, taken as a log-depth scan; padding segments (dt = 0) contribute nothing.
    """
    K, S = grid.dt_s.shape
    dtype, device = gyro.dtype, gyro.device
    dt = torch.as_tensor(grid.dt_s, dtype=dtype, device=device)  # [K, S]
    dt1, dt2 = dt[..., None], dt[..., None, None]
    if scheme == "euler":
        w0 = w1 = _gather(gyro, grid.idx0)
        a0 = a1 = _gather(acc, grid.idx0)
    else:
        w0, w1 = _gather(gyro, grid.idx_a, grid.w_a), _gather(gyro, grid.idx_b, grid.w_b)
        a0, a1 = _gather(acc, grid.idx_a, grid.w_a), _gather(acc, grid.idx_b, grid.w_b)
    phi = 0.5 * (w0 + w1) * dt1  # [K, S, 3]
    E = so3_exp(phi)
    R_end = _prefix_products(E)  # R_j+1
    eye = torch.eye(3, dtype=dtype, device=device)
    R_start = torch.cat([eye.expand(K, 1, 3, 3), R_end[:, :-1]], 1)  # R_j
    B_theta = R_end @ so3_right_jacobian(phi) * dt2  # R_j+1 Jr_j dt_j: gyro noise / bias -> theta
    C = _exclusive_cumsum(B_theta)
    J_R_start = -R_start.transpose(-1, -2) @ C  # J_R at the start of segment j
    J_R_end = -R_end.transpose(-1, -2) @ (C + B_theta)
    Ra0 = (R_start @ a0[..., None])[..., 0]
    if scheme == "euler":
        a_k = Ra0
        A_a = -R_start  # d a_k / d b_a
        A_g = -R_start @ hat(a0) @ J_R_start  # d(R Exp(J_R db) a) / d b_g = -R [a]x J_R
    else:
        a_k = 0.5 * (Ra0 + (R_end @ a1[..., None])[..., 0])
        A_a = -0.5 * (R_start + R_end)
        A_g = -0.5 * (R_start @ hat(a0) @ J_R_start + R_end @ hat(a1) @ J_R_end)
    dv = a_k * dt1
    v_before = _exclusive_cumsum(dv)
    p = (v_before * dt1 + 0.5 * a_k * dt1 * dt1).sum(1)
    v = dv.sum(1)
    R = R_end[:, -1]
    J = {}
    for name, A in (("a", A_a), ("g", A_g)):
        dJ_v = A * dt2
        J["v" + name] = dJ_v.sum(1)
        J["p" + name] = (_exclusive_cumsum(dJ_v) * dt2 + 0.5 * A * dt2 * dt2).sum(1)
    bias_jac = torch.zeros((K, 9, 6), dtype=dtype, device=device)
    bias_jac[:, 0:3, 3:6] = J_R_end[:, -1]
    bias_jac[:, 3:6, 0:3], bias_jac[:, 3:6, 3:6] = J["pa"], J["pg"]
    bias_jac[:, 6:9, 0:3], bias_jac[:, 6:9, 3:6] = J["va"], J["vg"]
    cov = torch.zeros((K, 9, 9), dtype=dtype, device=device)
    if with_cov:
        cov = _covariance(dt, R_start, B_theta, 0.5 * (a0 + a1), gpsd, apsd, grid, integration_var)
        cov = _theta_to_phi(cov, R)
    return R, p, v, cov, bias_jac


def _covariance(dt, R_start, B_theta, a_body, gpsd, apsd, grid: SegmentGrid, integration_var: float):
    """[K, 9, 9] covariance of (theta, dp, dv) in frame k (`_integrate`'s doc), theta = dR phi."""
    K, S = dt.shape
    dt1, dt2 = dt[..., None], dt[..., None, None]
    # white noise of PSD q averaged over a segment of length dt has variance q / dt (gtsam: aCov / dt);
    # padding (dt = 0) gets 0, and its maps are 0 anyway
    inv_dt = torch.where(dt > 0, 1.0 / torch.where(dt > 0, dt, torch.ones_like(dt)), torch.zeros_like(dt))[..., None]
    noise = torch.cat([_gather(gpsd, grid.idx0), _gather(apsd, grid.idx0)], -1) * inv_dt  # [K, S, 6]
    u = (R_start @ a_body[..., None])[..., 0] * dt1  # R_j a_j dt_j
    U_incl = torch.cumsum(u, 1)
    U_after = U_incl[:, -1:] - U_incl  # sum_{j>i} u_j
    T_after = dt.sum(1, keepdim=True) - torch.cumsum(dt, 1)  # sum_{j>i} dt_j
    q = dt1 * (U_incl - u + 0.5 * u)  # dt_j (sum_{l<j} u_l + u_j / 2)
    Q_after = q.sum(1, keepdim=True) - torch.cumsum(q, 1)  # sum_{j>i} q_j
    W = Q_after - U_incl * T_after[..., None]
    G = torch.zeros((K, S, 9, 6), dtype=dt.dtype, device=dt.device)
    G[..., 0:3, 0:3] = B_theta
    G[..., 3:6, 0:3] = -hat(W) @ B_theta
    G[..., 6:9, 0:3] = -hat(U_after) @ B_theta
    G[..., 3:6, 3:6] = R_start * (dt2 * (0.5 * dt2 + T_after[..., None, None]))
    G[..., 6:9, 3:6] = R_start * dt2
    Gt = G.permute(0, 2, 1, 3).reshape(K, 9, S * 6)
    cov = (Gt * noise.reshape(K, 1, S * 6)) @ Gt.transpose(1, 2)
    if integration_var:
        cov[:, 3:6, 3:6] = cov[:, 3:6, 3:6] + integration_var * dt.sum(1)[:, None, None] * _eye3_like(cov)
    return cov


def _theta_to_phi(cov: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    """(theta, dp, dv) -> (phi, dp, dv) with theta = dR phi: J = blockdiag(dR^T, I, I)."""
    K = cov.shape[0]
    J = torch.zeros((K, 9, 9), dtype=cov.dtype, device=cov.device)
    J[:, 0:3, 0:3] = dR.transpose(-1, -2)
    J[:, 3:6, 3:6] = _eye3_like(cov)
    J[:, 6:9, 6:9] = _eye3_like(cov)
    return J @ cov @ J.transpose(-1, -2)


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


def covariance_to_navstate(cov: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    """Frame-k covariances [K, 9, 9] -> gtsam NavState-local convention (dp, dv perturbations in the
    body frame at the end of the interval, as NavState.retract applies them): J = blockdiag(I, dR^T, dR^T)."""
    return _rotate_pv(cov, dR.transpose(-1, -2))
