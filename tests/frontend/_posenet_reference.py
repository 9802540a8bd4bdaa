"""The epipolar refinement of frontend/posenet.py as it was before its vectorized rewrite (commit cfbee8d):
per-iteration Sampson residuals, Jacobians [B, N, 5] and normal equations by separate batched products.
Kept verbatim as the reference the rewrite is tested against (tests/frontend/test_posenet_refine_speed.py)."""

from __future__ import annotations

import torch

from islam_gtsam.frontend.torch_lie import hat, so3_exp, so3_log


def _tangent_basis(t_unit: torch.Tensor) -> torch.Tensor:
    """Two unit vectors orthogonal to each unit vector t [B, 3] -> [B, 3, 2]."""
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=t_unit.dtype, device=t_unit.device).expand_as(t_unit)
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=t_unit.dtype, device=t_unit.device).expand_as(t_unit)
    ref = torch.where((t_unit[:, :1].abs() < 0.9), ex, ey)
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


def _sampson_px(P, x_a, x_b, inv_f, E):
    """Sampson epipolar error in px [B, N] and its gradient norm [B, N] for essential matrices E [B, 3, 3]."""
    B = E.shape[0]
    e = (P @ E.reshape(B, 9, 1))[..., 0]
    l_b = x_a @ E.transpose(1, 2)  # epipolar line of x_a in view b
    l_a = x_b @ E  # and of x_b in view a
    # line coefficients scaled by 1/fx, 1/fy: distances in px even for non-square pixels
    grad_px = (
        ((l_b[..., :2] * inv_f[:, None]).square().sum(-1) + (l_a[..., :2] * inv_f[:, None]).square().sum(-1))
        .clamp_min(1e-18)
        .sqrt()
    )
    return e / grad_px, grad_px


def _gauss_newton(P, x_a, x_b, inv_f, R, t, R_prior, t_prior, iterations, robust_px, prior, conf=None):
    """Robust GN steps from (R, t) with a Gaussian prior at (R_prior, t_prior); returns (R, t, weights [B, N]).

    conf [B, N] (or None): per-point confidences multiplying the Cauchy IRLS weights (learned, `PoseNet`).
    """
    B = R.shape[0]
    hat_axes = hat(torch.eye(3, dtype=R.dtype, device=R.device))  # [3, 3, 3]: hat(e_k)
    w = torch.ones(P.shape[:2], dtype=R.dtype, device=R.device)
    for k in range(iterations):
        c = robust_px[min(k, len(robust_px) - 1)]
        Rt = R.transpose(1, 2)
        E = Rt @ hat(t)
        basis = _tangent_basis(t)
        r, grad_px = _sampson_px(P, x_a, x_b, inv_f, E)
        # dE/d_omega_k = -hat(e_k) E (R <- R Exp(d_omega)); dE/da_j = R^T hat(b_j) (t <- t + basis a)
        dE = torch.cat([-(hat_axes[None] @ E[:, None]), Rt[:, None] @ hat(basis.transpose(1, 2))], 1)  # [B, 5, 3, 3]
        J = (P @ dE.reshape(B, 5, 9).transpose(1, 2)) / grad_px[..., None]  # [B, N, 5]
        w = 1.0 / (1.0 + (r / c).square()) / (c * c)  # Cauchy IRLS weight, residuals in units of c
        if conf is not None:
            w = w * conf
        H = (J * w[..., None]).transpose(1, 2) @ J
        g = ((w * r)[:, None] @ J)[:, 0]
        deviation = torch.cat([so3_log(R_prior.transpose(1, 2) @ R), (basis * (t - t_prior)[..., None]).sum(1)], -1)
        step = -torch.linalg.solve(H + prior, (g + (prior @ deviation[..., None])[..., 0]))
        R = R @ so3_exp(step[:, :3])
        t = t + (basis @ step[:, 3:, None])[..., 0]
        t = t / t.norm(dim=-1, keepdim=True)
    return R, t, w


def _cauchy_cost(P, x_a, x_b, inv_f, R, t, c: float, conf=None) -> torch.Tensor:
    """Sum over points of (conf *) log(1 + (r / c)^2), the robust cost of (R, t) [B]."""
    r, _ = _sampson_px(P, x_a, x_b, inv_f, R.transpose(1, 2) @ hat(t))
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
