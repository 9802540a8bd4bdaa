"""TartanVO-style pose network: optical flow + intrinsics layer -> rotation (so3) and unit translation.

Input: flow [B, 2, h, w] at 1/4 of the working resolution (px of that resolution) and the
intrinsics layer [B, 2, h, w] of normalized pixel coordinates ((u - cx) / fx, (v - cy) / fy) at
the same resolution. Like TartanVO, the flow is divided by a fixed scale so one model sees inputs
of order 1, and the intrinsics layer lets one model serve cameras with different K.

Output: the camera motion T_cam0k_cam0k+1 (pose of camera k+1 in camera k), as a rotation vector
omega [B, 3] (gtsam Rot3 Expmap tangent) and a unit-length translation [B, 3].

The network is a stride-2 convolution stack (ResNet-style residual blocks) with a small MLP head,
sized for > 30 frames/s on 2 CPU cores at 160 x 112 (benchmarks/frontend_speed.py). The last
layers are initialized to output the identity rotation and a forward translation (+z), a
sensible prior for an untrained model.

Optionally (`refine_iterations` > 0, stored in the checkpoint's model_config) the regressed motion
is polished by a differentiable geometric layer, `epipolar_refine`: a few robust Gauss-Newton
steps on the Sampson epipolar error of the input flow, with the network's output as the initial
value and as a Gaussian prior, after a short multi-start stage (the network's direction and the
three axes) that escapes the rotation / translation ambiguity of sideways motion. Regression
alone is limited to ~1 deg of rotation error on DIS flow (docs/pretraining.md), while the flow
field pins the rotation to a few hundredths of a degree wherever the translation leaves
parallax; the prior keeps the directions the flow cannot observe (tiny translations) at the
network's values. The layer is plain torch arithmetic, so gradients reach the network through
the prior and the initial value, but only faintly where the flow determines the motion
(docs/pretraining.md measures it): set `refine_iterations` to 0 for the pure regression.

With `weight_head=True` (in the model_config) a small convolutional head (`ConfidenceHead`) outputs
per-pixel confidences on the same 1/4 grid that multiply the refinement's robust weights, so the
refined pose depends differentiably on learned parameters wherever the flow determines it
(DROID-SLAM's learning through the geometry): the path by which imperative learning's gradient
reaches the front-end.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from islam_gtsam.frontend.torch_lie import hat, so3_exp, so3_log

FLOW_SCALE_PX = 5.0  # flow at 1/4 resolution rarely exceeds ~20 px; TartanVO also rescales it


# hat(v) = v @ _HAT_GEN reshaped: one product instead of a stack of nine entries (the refinement runs ~12
# Gauss-Newton steps per pair, and at batch size 1 online their cost is the number of torch calls)
_HAT_GEN = hat(torch.eye(3, dtype=torch.float64)).reshape(3, 9)  # row k: hat(e_k) flattened
_AXES = torch.eye(3, dtype=torch.float64)


def _like(c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Constant c in x's dtype and device (itself when they match: no torch call, the refinement's usual case)."""
    return c if c.dtype == x.dtype and c.device == x.device else c.to(x)


def _hat(v: torch.Tensor) -> torch.Tensor:
    """Skew matrices of v [..., 3] -> [..., 3, 3], as torch_lie.hat, in one product."""
    return (v @ _like(_HAT_GEN, v)).unflatten(-1, (3, 3))


_SMALL_RAD = 1e-4  # torch_lie's series threshold


def _exp(omega: torch.Tensor) -> torch.Tensor:
    """torch_lie.so3_exp (Rodrigues, series below 1e-4 rad) in fewer torch calls: omega [B, 3] -> [B, 3, 3]."""
    theta2 = (omega * omega).sum(-1, keepdim=True)[..., None]  # [B, 1, 1]
    small = theta2 < _SMALL_RAD**2
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, theta.sin() / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - theta.cos()) / (theta * theta))
    K = _hat(omega)
    return _like(_AXES, omega) + a * K + b * (K @ K)


_VEE_INDEX = torch.tensor([7, 2, 3])  # (R - R^T) flattened: entries (2, 1), (0, 2), (1, 0)


def _log(R: torch.Tensor) -> torch.Tensor:
    """torch_lie.so3_log (atan2 form, series below 1e-4 rad) in fewer torch calls: R [B, 3, 3] -> [B, 3]."""
    vee = (R - R.transpose(-1, -2)).flatten(-2)[..., _VEE_INDEX]
    cos_theta = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1.0)
    sin2 = (vee * vee).sum(-1, keepdim=True)  # = (2 sin theta)^2
    small = sin2 < (2 * _SMALL_RAD) ** 2
    sin_theta = 0.5 * torch.where(small, torch.ones_like(sin2), sin2).sqrt()
    theta = torch.atan2(sin_theta, cos_theta)
    return torch.where(small, 0.5 + sin2 / 48.0, theta / (2.0 * sin_theta)) * vee


def _tangent_basis(t_unit: torch.Tensor) -> torch.Tensor:
    """Two unit vectors orthogonal to each unit vector t [B, 3] -> [B, 3, 2]."""
    axes = _like(_AXES, t_unit)
    ref = torch.where(t_unit[:, :1].abs() < 0.9, axes[0], axes[1])
    b1 = torch.linalg.cross(t_unit, ref)
    b1 = b1 / b1.norm(dim=-1, keepdim=True)
    return torch.stack([b1, torch.linalg.cross(t_unit, b1)], -1)


def _cheirality_sign(
    x_a: torch.Tensor,
    x_b: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    w: torch.Tensor,
    inv_f: torch.Tensor,
    min_parallax_px: float = 0.5,
    decisive: float = 0.2,
) -> torch.Tensor:
    """+1 or -1 per pair [B, 1]: the sign of t that puts the points in front of the camera.

    The epipolar error cannot tell t from -t. With R x_b ~ z x_a - t, the depth of a point has
    the sign of (t x R x_b) . (x_a x R x_b). Only pixels whose derotated displacement exceeds
    `min_parallax_px` vote (weights w [B, N]), and t is flipped only where the vote against it is
    over `decisive` of the weight of ALL pixels: a translation too small to show parallax (or
    a residual rotation error) never overrides the network's guess.
    """
    Rx_b = x_b @ R.transpose(1, 2)
    parallax_px = ((Rx_b[..., :2] / Rx_b[..., 2:].clamp_min(1e-9) - x_a[..., :2]) / inv_f[:, None]).norm(dim=-1)
    side = (torch.linalg.cross(t[:, None].expand_as(Rx_b), Rx_b) * torch.linalg.cross(x_a, Rx_b)).sum(-1)
    vote = (w * torch.sign(side) * (parallax_px > min_parallax_px)).sum(-1) / w.sum(-1).clamp_min(1e-30)
    return torch.where(vote < -decisive, -1.0, 1.0).to(t.dtype)[:, None]


def _points(flow: torch.Tensor, intrinsics: torch.Tensor, stride: int):
    """(x_a, x_b [B, N, 3] homogeneous normalized points, P [B, N, 9] = x_b x_a^T flattened, 1/f [B, 2])."""
    inv_f = torch.stack(
        [intrinsics[:, 0, 0, 1] - intrinsics[:, 0, 0, 0], intrinsics[:, 1, 1, 0] - intrinsics[:, 1, 0, 0]], -1
    )  # 1/fx, 1/fy
    xy_a = intrinsics[:, :, ::stride, ::stride].flatten(2).transpose(1, 2)
    xy_b = xy_a + flow[:, :, ::stride, ::stride].flatten(2).transpose(1, 2) * inv_f[:, None]
    ones = torch.ones_like(xy_a[..., :1])
    x_a, x_b = torch.cat([xy_a, ones], -1), torch.cat([xy_b, ones], -1)
    # e = x_b^T E x_a is linear in E = R^T [t]x: e = P vec(E) with P[n, 3i + j] = x_b[n, i] x_a[n, j],
    # so residuals and Jacobians are matrix products with per-pair 3x3 matrices
    return x_a, x_b, (x_b[..., :, None] * x_a[..., None, :]).flatten(2), inv_f


# _LINE_SEL[i, j, c]: entry E[i // 3, i % 3] -> row j of column c of the line maps (module of _residual_maps)
_LINE_SEL = torch.zeros(9, 9, 4, dtype=torch.float64)
for _k in range(3):
    for _c in range(2):
        _LINE_SEL[3 * _c + _k, 6 + _k, _c] = 1.0  # (x_a E^T)_c = sum_k x_a[k] E[c, k], x_a[k] = P[6 + k]
        _LINE_SEL[3 * _k + _c, 3 * _k + 2, 2 + _c] = 1.0  # (x_b E)_c = sum_i x_b[i] E[i, c], x_b[i] = P[3 i + 2]
_LINE_SEL = _LINE_SEL.reshape(9, 36)


def _residual_maps(E: torch.Tensor, inv_f: torch.Tensor, dE: torch.Tensor | None = None) -> torch.Tensor:
    """[B, 9, C]: the linear maps that give, from P = x_b x_a^T [B, N, 9] in one product (P @ maps, computed
    transposed by `_products`), everything a Gauss-Newton step needs of the Sampson residual of essential matrices E [B, 3, 3].

    Columns (C = 10 with dE [B, 5, 3, 3], else 5): [dE_0 .. dE_4 (the Jacobian's numerators, P vec(dE_m)),]
    e = x_b^T E x_a = P vec(E), and the epipolar lines' first two coefficients scaled by 1/fx, 1/fy:
    (x_a E^T)_0,1 and (x_b E)_0,1. Those are linear in P because the homogeneous coordinates are exactly
    1: P[n, 6 + k] = x_a[n, k] and P[n, 3 i + 2] = x_b[n, i].
    """
    B = E.shape[0]
    vec = E.reshape(B, 1, 9)
    lines = (vec @ _like(_LINE_SEL, E)).reshape(B, 9, 4) * inv_f.repeat(1, 2)[:, None]
    parts = [vec.transpose(1, 2), lines]
    if dE is not None:
        parts.insert(0, dE.reshape(B, 5, 9).transpose(1, 2))
    return torch.cat(parts, 2)


def _sampson_from(G: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(e [B, N], Sampson gradient norm in px [B, N]) from the last five rows of G = maps^T @ P^T [B, C, N]."""
    line = G[:, -4:]
    grad_px = (line[:, 0].square() + line[:, 1].square() + line[:, 2].square() + line[:, 3].square()).clamp_min(1e-18)
    return G[:, -5], grad_px.sqrt()


def _products(P_t: torch.Tensor, maps: torch.Tensor) -> torch.Tensor:
    """G [B, C, N] = maps^T [B, C, 9] @ P^T [B, 9, N]: rows contiguous over the points (a long inner loop per
    row: several times faster at B = 1 than [B, N, 9] @ [B, 9, C])."""
    return maps.transpose(1, 2) @ P_t


def _sampson_px(P, x_a, x_b, inv_f, E):
    """Sampson epipolar error in px [B, N] and its gradient norm [B, N] for essential matrices E [B, 3, 3]."""
    e, grad_px = _sampson_from(_products(P.transpose(1, 2), _residual_maps(E, inv_f)))
    return e / grad_px, grad_px


def _gauss_newton(P, x_a, x_b, inv_f, R, t, R_prior, t_prior, iterations, robust_px, prior, conf=None):
    """Robust GN steps from (R, t) with a Gaussian prior at (R_prior, t_prior); returns (R, t, weights [B, N]).

    conf [B, N] (or None): per-point confidences multiplying the Cauchy IRLS weights (learned, `PoseNet`).

    Each step is two batched products over the N points: G = maps^T P^T [B, 10, N] (residual numerators,
    Sampson line coefficients, Jacobian numerators: `_residual_maps`), then the normal equations
    [J, r]^T W [J, r] [B, 6, 6] with J = G_dE / |grad|, r = e / |grad|.
    """
    P_t = P.transpose(1, 2).contiguous()  # [B, 9, N]
    minus_hat_axes = -_hat(_like(_AXES, R))[None]  # [1, 3, 3, 3]: -hat(e_k)
    w = torch.ones(P.shape[:2], dtype=R.dtype, device=R.device)
    last_width = len(robust_px) - 1
    for k in range(iterations):
        c = robust_px[min(k, last_width)]
        Rt = R.transpose(1, 2)
        E = Rt @ _hat(t)
        basis = _tangent_basis(t)
        # dE/d_omega_k = -hat(e_k) E (R <- R Exp(d_omega)); dE/da_j = R^T hat(b_j) (t <- t + basis a)
        dE = torch.cat([minus_hat_axes @ E[:, None], Rt[:, None] @ _hat(basis.transpose(1, 2))], 1)  # [B, 5, 3, 3]
        G = _products(P_t, _residual_maps(E, inv_f, dE))  # [B, 10, N]
        e, grad_px = _sampson_from(G)
        r = e / grad_px
        w = 1.0 / (1.0 + (r / c).square()) / (c * c)  # Cauchy IRLS weight, residuals in units of c
        if conf is not None:
            w = w * conf
        # [J, r] = G[:, :6] / |grad| (row 5 of G is e): one product gives H = J^T W J and g = J^T W r
        Jr = G[:, :6] / grad_px[:, None]
        normal = (Jr * w[:, None]) @ Jr.transpose(1, 2)  # [B, 6, 6]
        H, g = normal[:, :5, :5], normal[:, :5, 5]
        deviation = torch.cat([_log(R_prior.transpose(1, 2) @ R), (basis * (t - t_prior)[..., None]).sum(1)], -1)
        # H + prior is symmetric positive definite: a Cholesky solve (no pivoting; _ex does not raise, so a pair
        # with non-finite flow gets a non-finite step and keeps its initial value at the end, as with LU)
        L = torch.linalg.cholesky_ex(H + prior).L
        step = -torch.cholesky_solve(g[..., None] + prior @ deviation[..., None], L)[..., 0]
        R = R @ _exp(step[:, :3])
        t = t + (basis @ step[:, 3:, None])[..., 0]
        t = t / t.norm(dim=-1, keepdim=True)
    return R, t, w


def _cauchy_cost(P, x_a, x_b, inv_f, R, t, c: float, conf=None) -> torch.Tensor:
    """Sum over points of (conf *) log(1 + (r / c)^2), the robust cost of (R, t) [B]."""
    r, _ = _sampson_px(P, x_a, x_b, inv_f, R.transpose(1, 2) @ _hat(t))
    cost = torch.log1p((r / c).square())
    return (cost if conf is None else cost * conf).sum(-1)


# directions tried besides the network's, by the multi-start stage: the six axis directions
# (the epipolar error is blind to the sign; the cheirality vote sets it afterwards)
_START_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _multi_start(P, x_a, x_b, inv_f, R0, t0, iterations, robust_px, prior, margin, conf=None):
    """The best of short refinements from the network's direction and from the axis directions.

    Sideways and oblique motions have a second minimum of the epipolar error (the rotation /
    translation ambiguity of a narrow field of view) into which a start ~30 deg off falls; a
    start near the truth does not. An axis start replaces the network's only if its robust cost
    is lower by more than `margin` (relative), so flow without parallax keeps the network's guess.
    """
    B, S = R0.shape[0], 1 + len(_START_AXES)
    axes = torch.tensor(_START_AXES, dtype=t0.dtype, device=t0.device)
    t_s = torch.cat([t0[:, None], axes[None].expand(B, -1, -1)], 1).reshape(B * S, 3)
    rep = lambda x: x.repeat_interleave(S, 0)
    R_s = rep(R0)
    prior_s = prior.repeat_interleave(S, 0) if prior.shape[0] == B else prior[:1].expand(B * S, 5, 5)
    Pr, xa, xb, f = rep(P), rep(x_a), rep(x_b), rep(inv_f)
    conf_s = None if conf is None else rep(conf)
    R_s, t_s, _ = _gauss_newton(Pr, xa, xb, f, R_s, t_s, R_s, t_s, iterations, robust_px, prior_s, conf_s)
    cost = _cauchy_cost(Pr, xa, xb, f, R_s, t_s, robust_px[-1], conf_s).reshape(B, S).clone()
    cost[:, 0] = cost[:, 0] * (1.0 - margin)
    best = cost.argmin(1)
    pick = torch.arange(B, device=best.device) * S + best
    return R_s[pick], t_s[pick]


def epipolar_refine(
    flow: torch.Tensor,
    intrinsics: torch.Tensor,
    omega: torch.Tensor,
    t_unit: torch.Tensor,
    iterations: int = 8,
    robust_px: tuple[float, ...] = (2.0, 1.0, 0.5, 0.3, 0.2),
    prior_rot_rad: float = 0.01,
    prior_dir_rad: float = 0.05,
    stride: int = 1,
    multi_start: bool = True,
    start_margin: float = 0.05,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust Gauss-Newton on the Sampson epipolar error of a flow field, from (omega, t_unit).

    Args:
        flow: [B, 2, h, w] px of the 1/4 image (view a -> view b).
        intrinsics: [B, 2, h, w] normalized pixel coordinates of view a (`intrinsics_layer`);
            1/fx, 1/fy are read off its pixel spacing, so no K is needed.
        omega, t_unit: [B, 3] initial T_cam_a_cam_b (rotation vector, unit translation).
        iterations: Gauss-Newton steps; step k uses the Cauchy width robust_px[min(k, last)] (px),
            wide first (the initial value may be ~1 deg off) and narrow last (DIS noise).
        prior_rot_rad, prior_dir_rad: standard deviations of the Gaussian prior on the deviation
            from the initial rotation / direction, against pixel residuals of unit sigma per
            robust width: they only matter where the flow leaves a direction unobserved.
        stride: use every stride-th pixel in both directions (speed).
        multi_start: first try short refinements (at twice the stride) from the network's direction
            and from the axis directions and continue from the best (`_multi_start`).
        start_margin: relative robust-cost advantage an axis start needs to replace the network's.
        weights: optional [B, 1, h, w] non-negative per-pixel confidences on the flow's grid that
            multiply the Cauchy weights of every step, the multi-start costs and the cheirality
            vote (`PoseNet`'s learned head); None, or all ones, is the unweighted refinement
            exactly. The refined pose is differentiable in them.
    Returns:
        (omega [B, 3], t_unit [B, 3]) refined, in the dtype of the input; the sign of t is then
        set by a cheirality vote (`_cheirality_sign`), which the epipolar error cannot see. A pair
        whose refinement is not finite (e.g. NaN flow) keeps its initial value.

    The residual of pixel i is x_b^T R^T [t]x x_a (x_b = x_a + flow / f, normalized coordinates; it
    vanishes for X_b = R^T (X_a - t) whatever the depth) divided by its Sampson gradient norm in px.
    The direction moves on its sphere through a 2-D tangent basis; the rotation on the right,
    R <- R Exp(d_omega).
    """
    if flow.ndim != 4 or flow.shape[1] != 2 or intrinsics.shape != flow.shape:
        raise ValueError(
            f"flow and intrinsics must both be [B, 2, h, w], got {tuple(flow.shape)}, {tuple(intrinsics.shape)}"
        )
    if flow.shape[-1] < 2 or flow.shape[-2] < 2:
        raise ValueError(f"flow of {tuple(flow.shape[-2:])} px is too small to refine")
    if weights is not None and weights.shape != (flow.shape[0], 1, *flow.shape[-2:]):
        raise ValueError(
            f"weights must be [B, 1, h, w] = {(flow.shape[0], 1, *flow.shape[-2:])}, got {tuple(weights.shape)}"
        )
    dtype = flow.dtype
    # float64: normal equations sum ~1e4 squared residuals
    flow, intrinsics, omega0, t0 = (x.double() for x in (flow, intrinsics, omega, t_unit))
    B = flow.shape[0]
    R0 = so3_exp(omega0)
    t0 = t0 / t0.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    prior = torch.diag(
        torch.tensor([prior_rot_rad**-2] * 3 + [prior_dir_rad**-2] * 2, dtype=torch.float64, device=flow.device)
    ).expand(B, 5, 5)
    weights = None if weights is None else weights.double()
    sample = lambda s: None if weights is None else weights[:, 0, ::s, ::s].flatten(1)
    R_start, t_start = R0, t0
    if multi_start and iterations:
        coarse = _points(flow, intrinsics, 2 * stride)
        R_start, t_start = _multi_start(
            coarse[2],
            coarse[0],
            coarse[1],
            coarse[3],
            R0,
            t0,
            min(iterations, 4),
            robust_px[:3],
            prior,
            start_margin,
            sample(2 * stride),
        )
    x_a, x_b, P, inv_f = _points(flow, intrinsics, stride)
    R, t, w = _gauss_newton(
        P, x_a, x_b, inv_f, R_start, t_start, R0, t_start, iterations, robust_px, prior, sample(stride)
    )
    if iterations:
        t = _cheirality_sign(x_a, x_b, R, t, w, inv_f) * t
    omega_out = so3_log(R)
    # a pair whose flow was unusable (non-finite) keeps the network's own output
    ok = (torch.isfinite(omega_out).all(-1) & torch.isfinite(t).all(-1))[:, None]
    omega_out = torch.where(ok, omega_out, omega0)
    t = torch.where(ok, t, t0)
    return omega_out.to(dtype), t.to(dtype)


def intrinsics_layer(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Normalized pixel coordinates of the h x w grid: K [B, 3, 3] -> [B, 2, h, w].

    Channel 0 is (u - cx) / fx, channel 1 is (v - cy) / fy, u, v at pixel centres of this grid.
    """
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must be [B, 3, 3], got {tuple(K.shape)}")
    v, u = torch.meshgrid(
        torch.arange(h, dtype=K.dtype, device=K.device), torch.arange(w, dtype=K.dtype, device=K.device), indexing="ij"
    )
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    x = (u[None] - cx[:, None, None]) / fx[:, None, None]
    y = (v[None] - cy[:, None, None]) / fy[:, None, None]
    return torch.stack([x, y], 1)


class _ResBlock(nn.Module):
    """conv(stride 2) -> conv, with a strided 1x1 shortcut."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=2)
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.conv1(x))
        return self.act(self.conv2(y) + self.skip(x))


class ConfidenceHead(nn.Module):
    """Per-pixel confidence of the flow: (flow, intrinsics) [B, 2, h, w] each -> sigmoid [B, 1, h, w].

    Input channels: the network's own input (flow / FLOW_SCALE_PX, the intrinsics layer) and the
    flow's deviation from its 3x3 mean (|du|, |dv| in px / FLOW_SCALE_PX), which marks motion
    boundaries and outlier blobs, the pixels DIS gets wrong. Three 3x3 convolutions (dilations 1, 2, 4:
    a 15 px receptive field) at the full 1/4 grid and a 1x1 output. The output layer starts at zero, so
    an untrained head gives 0.5 everywhere: after the mean normalization in `PoseNet.confidence`, the
    unweighted refinement exactly.
    """

    def __init__(self, width: int = 12):
        super().__init__()
        act = lambda: nn.LeakyReLU(0.1, inplace=True)
        self.net = nn.Sequential(
            nn.Conv2d(6, width, 3, padding=1),
            act(),
            nn.Conv2d(width, width, 3, padding=2, dilation=2),
            act(),
            nn.Conv2d(width, width, 3, padding=4, dilation=4),
            act(),
            nn.Conv2d(width, 1, 1),
        )
        last = self.net[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, flow: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
        scaled = flow / FLOW_SCALE_PX
        local_mean = nn.functional.avg_pool2d(scaled, 3, stride=1, padding=1, count_include_pad=False)
        x = torch.cat([scaled, intrinsics, (scaled - local_mean).abs()], 1)
        return torch.sigmoid(self.net(x))


class PoseNet(nn.Module):
    """flow [B, 2, h, w] + intrinsics layer [B, 2, h, w] -> (omega [B, 3], t_unit [B, 3]).

    Args:
        channels: output channels of the residual stages (each halves the resolution).
        hidden: width of the MLP head.
        refine_iterations: Gauss-Newton steps of `epipolar_refine` after the regression (0: none).
        refine_stride: pixel stride of the refinement (speed).
        weight_head: learn per-pixel confidences (`ConfidenceHead`) that weight the refinement's
            residuals, so the refined pose depends differentiably on learned parameters (learning
            through the geometry, as DROID-SLAM does); False (old checkpoints): unweighted.
    """

    def __init__(
        self,
        channels: tuple[int, ...] = (32, 64, 96, 128, 192),
        hidden: int = 128,
        refine_iterations: int = 0,
        refine_stride: int = 1,
        weight_head: bool = False,
    ):
        super().__init__()
        stages, c = [], 4
        for c_out in channels:
            stages.append(_ResBlock(c, c_out))
            c = c_out
        self.encoder = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d((2, 3))  # keeps coarse spatial layout (needed for rotation vs translation)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c * 6, hidden), nn.LeakyReLU(0.1, inplace=True))
        self.rot = nn.Linear(hidden, 3)
        self.trans = nn.Linear(hidden, 3)
        if refine_iterations < 0 or refine_stride < 1:
            raise ValueError(
                f"refine_iterations must be >= 0 and refine_stride >= 1, got {refine_iterations}, {refine_stride}"
            )
        self.refine_iterations, self.refine_stride = int(refine_iterations), int(refine_stride)
        self.config = {
            "channels": list(channels),
            "hidden": hidden,
            "refine_iterations": self.refine_iterations,
            "refine_stride": self.refine_stride,
        }
        # only a model with a head records it, so old model_configs and state_dicts stay as they were
        self.weight_head = ConfidenceHead() if weight_head else None
        if weight_head:
            self.config["weight_head"] = True
        self._init_output()

    def _init_output(self) -> None:
        # identity rotation and forward translation: the prior of an untrained model
        nn.init.zeros_(self.rot.weight)
        nn.init.zeros_(self.rot.bias)
        nn.init.normal_(self.trans.weight, std=1e-3)
        with torch.no_grad():
            self.trans.bias.copy_(torch.tensor([0.0, 0.0, 1.0]))

    def forward(self, flow: torch.Tensor, intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if flow.ndim != 4 or flow.shape[1] != 2:
            raise ValueError(f"flow must be [B, 2, h, w], got {tuple(flow.shape)}")
        if intrinsics.shape != flow.shape:
            raise ValueError(f"intrinsics layer must be {tuple(flow.shape)}, got {tuple(intrinsics.shape)}")
        omega, t_unit = self.regress(flow, intrinsics)
        return self.refine(flow, intrinsics, omega, t_unit)

    def refine(
        self, flow: torch.Tensor, intrinsics: torch.Tensor, omega: torch.Tensor, t_unit: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The second half of `forward`: `epipolar_refine` of the regressed (omega, t_unit) [B, 3] with this
        model's iterations, stride and learned weights (unchanged with refine_iterations 0). `run --online`
        regresses a pair in one thread and refines it in another."""
        if not self.refine_iterations:
            return omega, t_unit
        return epipolar_refine(
            flow,
            intrinsics,
            omega,
            t_unit,
            self.refine_iterations,
            stride=self.refine_stride,
            weights=self.confidence(flow, intrinsics),
        )

    def confidence(self, flow: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor | None:
        """Weights [B, 1, h, w] for `epipolar_refine` (None without a head): the head's sigmoid
        confidences divided by their mean over the image, so only their relative values matter and
        the balance between the flow and the refinement's prior stays that of the unweighted layer."""
        if self.weight_head is None:
            return None
        conf = self.weight_head(flow, intrinsics)
        return conf / conf.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)

    def regress(self, flow: torch.Tensor, intrinsics: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's own output, before any refinement: (omega [B, 3], t_unit [B, 3])."""
        x = torch.cat([flow / FLOW_SCALE_PX, intrinsics], 1)
        feat = self.head(self.pool(self.encoder(x)))
        omega = self.rot(feat)
        t = self.trans(feat)
        # a norm floor keeps the gradient finite; a near-zero raw translation is flagged by the VO module
        t_unit = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return omega, t_unit


def motion_matrix(omega: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Homogeneous transforms from rotation vectors [B, 3] and translations [B, 3] -> [B, 4, 4]."""
    B = omega.shape[0]
    T = torch.zeros((B, 4, 4), dtype=omega.dtype, device=omega.device)
    T[:, :3, :3] = so3_exp(omega)
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def invert_motion(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms [..., 4, 4] (differentiable)."""
    R = T[..., :3, :3]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def camera_to_body_motion(T_cam0k_cam0k1: torch.Tensor, T_body_cam0: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Conjugate camera motion into the body frame: T_bk_bk+1 = T_body_cam0 T_c T_body_cam0^-1.

    Args:
        T_cam0k_cam0k1: [B, 4, 4] motion of the left camera (pose of camera k+1 in camera k).
        T_body_cam0: [4, 4] extrinsics of the rectified left camera in the body frame.
    Returns:
        [B, 4, 4] T_bk_bk+1.
    """
    if T_cam0k_cam0k1.ndim != 3 or T_cam0k_cam0k1.shape[1:] != (4, 4):
        raise ValueError(f"T_cam0k_cam0k1 must be [B, 4, 4], got {tuple(T_cam0k_cam0k1.shape)}")
    X = torch.as_tensor(T_body_cam0, dtype=T_cam0k_cam0k1.dtype, device=T_cam0k_cam0k1.device)
    if X.shape != (4, 4):
        raise ValueError(f"T_body_cam0 must be [4, 4], got {tuple(X.shape)}")
    return X @ T_cam0k_cam0k1 @ invert_motion(X)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
