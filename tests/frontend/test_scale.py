"""Scale corrector (paper eqs. 4-9): synthetic truth, brute-force minimizers, gradcheck,
degenerate inputs and real KITTI 06 frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize_scalar

from islam_gtsam.frontend.scale import reprojection_error, solve_scale
from islam_gtsam.frontend.torch_lie import so3_exp
from tests.frontend._synthetic import scene


def _unit(t: torch.Tensor) -> torch.Tensor:
    return t / t.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_recovers_true_scale_of_synthetic_scene(dtype, tol):
    depth, flow, K, R, t = scene(B=3, dtype=dtype)
    mask = torch.ones_like(depth, dtype=torch.bool)
    res = solve_scale(flow, depth, mask, K, R, _unit(t))
    true = t.norm(dim=-1)
    assert res.valid.all()
    assert torch.allclose(res.s, true, rtol=tol, atol=0)
    assert (res.rms_px < 1e-2).all()


def _algebraic(s, flow, depth, K, R, tau):
    """||G s - eta||^2 of eq. 8, written out per pixel from eq. 7 independently of the module."""
    B, _, h, w = flow.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=flow.dtype), torch.arange(w, dtype=flow.dtype), indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
    alpha = K[0] @ tau[0]
    beta = depth[0].reshape(-1) * (K[0] @ R[0] @ torch.linalg.inv(K[0]) @ p)
    up, vp = u.reshape(-1) + flow[0, 0].reshape(-1), v.reshape(-1) + flow[0, 1].reshape(-1)
    r1 = (alpha[2] * up - alpha[0]) * s - (beta[0] - beta[2] * up)
    r2 = (alpha[2] * vp - alpha[1]) * s - (beta[1] - beta[2] * vp)
    return float((r1**2 + r2**2).sum())


def test_closed_form_equals_brute_force_minimum_of_eq8_and_irls_that_of_eq5():
    depth, flow, K, R, t = scene(B=1, noise_px=0.3, seed=3)
    tau = _unit(t)
    mask = torch.ones_like(depth, dtype=torch.bool)
    true = float(t.norm())
    closed = float(solve_scale(flow, depth, mask, K, R, tau).s)
    alg = minimize_scalar(
        lambda s: _algebraic(s, flow, depth, K, R, tau), bounds=(0.01, 5), method="bounded", options={"xatol": 1e-10}
    )
    assert closed == pytest.approx(alg.x, rel=1e-6)
    # eq. 5 itself (reprojection error in pixels) by brute force vs the IRLS refinement
    geo = minimize_scalar(
        lambda s: float(reprojection_error(torch.tensor([s], dtype=torch.float64), flow, depth, mask, K, R, tau)),
        bounds=(0.01, 5),
        method="bounded",
        options={"xatol": 1e-10},
    )
    refined = float(solve_scale(flow, depth, mask, K, R, tau, refine_iterations=20).s)
    assert refined == pytest.approx(geo.x, rel=1e-6)
    # with 0.3 px flow noise both are close to the truth, and to each other
    assert closed == pytest.approx(true, rel=2e-2) and geo.x == pytest.approx(true, rel=2e-2)
    assert closed == pytest.approx(geo.x, rel=2e-2)


def test_robust_irls_ignores_flow_outliers():
    depth, flow, K, R, t = scene(B=1, noise_px=0.1, seed=4)
    tau, true = _unit(t), float(t.norm())
    rng = np.random.default_rng(0)
    bad = torch.as_tensor(rng.random(depth.shape) < 0.15)  # 15 % of pixels with gross flow errors
    flow = flow + bad[:, None] * torch.as_tensor(rng.normal(0, 8.0, flow.shape))
    mask = torch.ones_like(depth, dtype=torch.bool)
    plain = float(solve_scale(flow, depth, mask, K, R, tau).s)
    robust = float(
        solve_scale(flow, depth, mask, K, R, tau, refine_iterations=10, robust="cauchy", robust_scale_px=0.5).s
    )
    assert abs(robust - true) / true < 5e-3
    assert abs(robust - true) < abs(plain - true)


@pytest.mark.parametrize("refine, robust", [(0, "none"), (3, "cauchy")])
def test_gradcheck_wrt_rotation_tangent_and_translation(refine, robust):
    depth, flow, K, R, t = scene(B=2, h=6, w=8, noise_px=0.2, seed=1)
    mask = torch.ones_like(depth, dtype=torch.bool)
    omega = torch.tensor([[0.02, -0.01, 0.03], [-0.015, 0.02, 0.005]], dtype=torch.float64, requires_grad=True)
    tau = _unit(t).clone().requires_grad_(True)

    def fn(omega, tau):
        # R perturbed on the right in its so3 tangent: R Exp(omega)
        return solve_scale(
            flow, depth, mask, K, R @ so3_exp(omega), tau, refine_iterations=refine, robust=robust, robust_scale_px=0.5
        ).s

    assert torch.autograd.gradcheck(fn, (omega, tau), eps=1e-6, atol=1e-6, rtol=1e-5)


def _assert_flagged(res, fallback):
    assert not res.valid.any()
    assert torch.equal(res.s, torch.full_like(res.s, fallback))
    assert torch.isfinite(res.s).all() and torch.isfinite(res.rms_px).all()


def test_degenerate_inputs_return_flagged_fallback_never_nan():
    depth, flow, K, R, t = scene(B=2, h=6, w=8)
    tau = _unit(t)
    none = torch.zeros_like(depth, dtype=torch.bool)
    _assert_flagged(solve_scale(flow, depth, none, K, R, tau, fallback=0.7), 0.7)
    sky = torch.full_like(depth, float("nan"))  # no valid depth at all (sky / failed stereo)
    _assert_flagged(solve_scale(flow, sky, ~none, K, R, tau, fallback=0.3), 0.3)
    inf_depth = torch.full_like(depth, float("inf"))
    _assert_flagged(solve_scale(flow, inf_depth, ~none, K, R, tau, fallback=0.3), 0.3)
    # G^T G ~ 0: a vanishing translation makes every row of G zero
    tau0 = torch.zeros_like(tau, requires_grad=True)
    res = solve_scale(flow, depth, ~none, K, R, tau0, fallback=1.0)
    _assert_flagged(res, 1.0)
    res.s.sum().backward()
    assert torch.isfinite(tau0.grad).all()
    # too few pixels
    few = none.clone()
    few[:, 0, :3] = True
    _assert_flagged(solve_scale(flow, depth, few, K, R, tau, min_pixels=20), 0.0)


def test_negative_scale_is_flagged():
    depth, flow, K, R, t = scene(B=1)
    res = solve_scale(flow, depth, torch.ones_like(depth, dtype=torch.bool), K, R, -_unit(t))
    _assert_flagged(res, 0.0)


@pytest.mark.parametrize("refine", [0, 3])
def test_reversed_direction_gives_the_signed_scale_when_allowed(refine):
    """The flow of a small translation barely tells +tau from -tau; the stereo depth does: with
    allow_negative the fit returns s* = -|t| for the reversed direction (the VO then flips it)."""
    depth, flow, K, R, t = scene(B=2, dtype=torch.float64)
    mask = torch.ones_like(depth, dtype=torch.bool)
    res = solve_scale(flow, depth, mask, K, R, -_unit(t), allow_negative=True, refine_iterations=refine)
    assert res.valid.all()
    assert torch.allclose(res.s, -t.norm(dim=-1), rtol=1e-9, atol=0)


def test_shapes_are_checked():
    depth, flow, K, R, t = scene(B=1)
    with pytest.raises(ValueError, match="flow"):
        solve_scale(flow[:, :1], depth, depth > 0, K, R, t)
    with pytest.raises(ValueError, match="tau"):
        solve_scale(flow, depth, depth > 0, K, R, t[:, :2])


@pytest.mark.data
def test_real_kitti06_stereo_scale_within_2_percent(real_data):
    """DIS flow + SGBM depth on real KITTI 06 frames 12 -> 13 (the excerpt has the right image of
    12) at 640x448, ground-truth direction and rotation: the paper's closed form alone is ~15 %
    short here (large-flow outliers dominate G); the robust refinement is within 1 %."""
    import cv2

    from islam_gtsam.data.sequence import PinholeCamera
    from islam_gtsam.frontend.disparity import SGBMDisparity, disparity_to_depth, downsample_disparity
    from islam_gtsam.frontend.flow import DISFlow
    from islam_gtsam.frontend.scale import downsample_flow, edge_mask, scale_mask
    from islam_gtsam.frontend.vo import resize_to

    root = real_data("kitti/06_frames")
    k = 12
    poses = np.loadtxt(root / "06_poses.txt").reshape(-1, 3, 4)
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, :3] = poses
    cam = PinholeCamera(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370).resized(160, 112)
    left0, left1 = (resize_to(cv2.imread(str(root / f"kitti06-{i}.png"), 0), 640, 448) for i in (k, k + 1))
    right0 = resize_to(cv2.imread(str(root / f"kitti06-{k}-R.png"), 0), 640, 448)
    flow = downsample_flow(DISFlow("medium").estimate(left0, left1)[None], 4)
    disp = downsample_disparity(SGBMDisparity().estimate(left0, right0), 4)[None]
    depth, _ = disparity_to_depth(disp, cam.fx, 0.537150)
    mask = scale_mask(torch.from_numpy(edge_mask(left0, (112, 160)))[None], disp, 0.25)
    T_c1_c0 = np.linalg.inv(T[k + 1]) @ T[k]
    true = np.linalg.norm(T_c1_c0[:3, 3])
    R = torch.tensor(T_c1_c0[None, :3, :3], dtype=torch.float32)
    tau = torch.tensor(T_c1_c0[None, :3, 3] / true, dtype=torch.float32)
    Kq = torch.tensor(cam.K[None], dtype=torch.float32)
    res = solve_scale(flow, depth, mask, Kq, R, tau, refine_iterations=8, robust="cauchy", robust_scale_px=0.25)
    assert res.valid.all()
    assert abs(float(res.s) - true) / true < 0.02
    assert float(res.rms_px) < 5.0
