"""Closed-form stereo scale of the unit VO translation (paper section III-B, eqs. 3-9), batched.

The pose network gives the rotation R and unit translation tau that map points of camera
k into camera k+1 (X_k+1 = R X_k + s tau, i.e. T_cam0k+1_cam0k; the network itself predicts the
camera motion T_cam0k_cam0k+1, whose inverse this is: see vo.py). With pixel p = [u, v, 1] of
frame k, its depth d (from stereo) and the optical flow F to frame k+1:

    alpha = K tau,  beta = d K R K^-1 p                                     (eq. 5)
    E(s) = pi(beta + s alpha) - (p + F)                                      (eq. 4)
    algebraic rows:  (alpha3 u' - alpha1) s = beta1 - beta3 u',  u' = u + F_x  (eq. 6)
    s* = (G^T G)^-1 G^T eta = sum(G eta) / sum(G^2) over kept pixels          (eqs. 7-9)

Eq. 6 multiplies the reprojection error of eq. 4 by the projected depth z = beta3 + s alpha3,
so eq. 9 minimizes an algebraic error; it equals the reprojection minimizer when the data are
consistent and is close otherwise. `refine_iterations` > 0 continues from s* with Gauss-Newton
steps on eq. 4 itself (optionally under a robust kernel, iteratively re-weighted), converging to
the minimizer of the (robust) reprojection error; the default 0 is the paper's closed form. Everything stays differentiable in R, tau, flow, depth.

Pixels are kept where `mask` is True (Canny edges with a disparity above a threshold, built by
`scale_mask`) and the depth is finite and positive. A pair with too few kept pixels, G^T G near
zero, a non-finite or non-positive s* gets `valid = False` and s = `fallback` (never NaN).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from islam_gtsam.errors import IslamError

RobustKernel = Literal["none", "huber", "cauchy"]


@dataclass
class ScaleResult:
    """s: [B] scale (fallback where invalid); valid: [B] bool; num_pixels: [B] kept pixels;
    rms_px: [B] RMS reprojection error (eq. 4) at s over the kept pixels (0 where invalid)."""

    s: torch.Tensor
    valid: torch.Tensor
    num_pixels: torch.Tensor
    rms_px: torch.Tensor


def pixel_grid(
    h: int, w: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates u [h, w] (column) and v [h, w] (row)."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=dtype, device=device), torch.arange(w, dtype=dtype, device=device), indexing="ij"
    )
    return u, v


def _check_inputs(
    flow: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, R: torch.Tensor, tau: torch.Tensor
) -> None:
    if flow.ndim != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow must be [B, 2, h, w], got {tuple(flow.shape)}")
    B, _, h, w = flow.shape
    expect = {
        "depth": (depth, (B, h, w)),
        "mask": (mask, (B, h, w)),
        "K": (K, (B, 3, 3)),
        "R": (R, (B, 3, 3)),
        "tau": (tau, (B, 3)),
    }
    for name, (x, shape) in expect.items():
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)}, got {tuple(x.shape)}")


def _rows(flow, depth, K, R, tau):
    """G and eta of eq. 8 for every pixel: (G, eta) each [B, 2, h*w], and the pieces of eq. 4."""
    B, _, h, w = flow.shape
    u, v = pixel_grid(h, w, flow.dtype, flow.device)
    p = torch.stack([u.flatten(), v.flatten(), torch.ones_like(u.flatten())], 0)  # [3, N]
    alpha = (K @ tau[..., None])[..., 0]  # [B, 3]
    M = K @ R @ torch.linalg.inv(K)  # [B, 3, 3]
    beta = (M @ p) * depth.reshape(B, 1, -1)  # [B, 3, N]
    target = p[:2][None] + flow.reshape(B, 2, -1)  # u + F_x, v + F_y  [B, 2, N]
    G = alpha[:, 2, None, None] * target - alpha[:, :2, None]  # [B, 2, N]
    eta = beta[:, :2] - beta[:, 2:3] * target  # [B, 2, N]
    return G, eta, alpha, beta, target


def solve_scale(
    flow: torch.Tensor,
    depth: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    tau: torch.Tensor,
    min_pixels: int = 20,
    fallback: float = 0.0,
    refine_iterations: int = 0,
    robust: RobustKernel = "none",
    robust_scale_px: float = 1.0,
    rel_eps: float = 1e-9,
    allow_negative: bool = False,
) -> ScaleResult:
    """Optimal scale s* of eq. 9 for a batch of frame pairs.

    Args:
        flow: [B, 2, h, w] optical flow of frame k to k+1 (px of this resolution).
        depth: [B, h, w] depth of frame k (m); non-finite or <= 0 is ignored.
        mask: [B, h, w] bool pixels to use.
        K: [B, 3, 3] intrinsics at this resolution.
        R: [B, 3, 3] rotation R_cam0k+1_cam0k.
        tau: [B, 3] unit translation of T_cam0k+1_cam0k.
        min_pixels: fewer kept pixels make the pair invalid.
        fallback: s of invalid pairs (e.g. the previous scale or an IMU speed times dt).
        refine_iterations: Gauss-Newton steps on the reprojection error after s* (0 = paper).
        robust: kernel on the per-pixel reprojection error used by the refinement steps ('none',
            'huber', 'cauchy'); flow outliers (occlusions, large displacements) otherwise
            dominate the fit, since G grows with the flow.
        robust_scale_px: kernel width in pixels of this resolution.
        rel_eps: G^T G below rel_eps * sum over kept pixels of |alpha|^2 counts as degenerate.
        allow_negative: a negative s* is valid (the motion is along -tau: the stereo depth settles
            the sign that monocular flow leaves open); otherwise it flags the pair.
    """
    _check_inputs(flow, depth, mask, K, R, tau)
    B = flow.shape[0]
    finite_depth = torch.isfinite(depth) & (depth > 0)
    keep = (mask.bool() & finite_depth).reshape(B, 1, -1).to(flow.dtype)  # [B, 1, N]
    safe_depth = torch.where(finite_depth, depth, torch.zeros_like(depth))
    G, eta, alpha, beta, target = _rows(flow, safe_depth, K, R, tau)
    n = keep.sum((1, 2))
    weight = keep.expand_as(G)
    s = _weighted_solution(G, eta, weight)
    for _ in range(refine_iterations):
        s = _gauss_newton_step(s, alpha, beta, target, keep, robust, robust_scale_px)
    gtg = (weight * G * G).sum((1, 2))
    scale_ref = (weight.sum((1, 2)) * (alpha * alpha).sum(-1)).clamp_min(torch.finfo(flow.dtype).tiny)
    signed_ok = (s != 0) if allow_negative else (s > 0)
    valid = (n >= min_pixels) & (gtg > rel_eps * scale_ref) & torch.isfinite(s) & signed_ok
    s_out = torch.where(valid, s, torch.full_like(s, fallback))
    rms = _reprojection_rms(s_out, alpha, beta, target, keep, valid)
    return ScaleResult(s_out, valid, n.long(), rms)


def _gauss_newton_step(s, alpha, beta, target, keep, robust: str, c: float) -> torch.Tensor:
    """One robust Gauss-Newton step on the reprojection error of eq. 4 in the scalar s.

    e(s) = (beta_12 + s alpha_12) / z - (p + F), z = beta3 + s alpha3, de/ds = (alpha_12 - pi alpha3) / z.
    The robust kernel enters as iteratively re-weighted least squares: w = rho'(|e|) / |e| of the
    pixel's 2-D error. Pixels projecting behind the camera get weight 0.
    """
    z = beta[:, 2:3] + s[:, None, None] * alpha[:, 2, None, None]  # [B, 1, N]
    z_ok = z > 1e-6
    safe_z = torch.where(z_ok, z, torch.ones_like(z))
    proj = (beta[:, :2] + s[:, None, None] * alpha[:, :2, None]) / safe_z  # [B, 2, N]
    e = proj - target
    J = (alpha[:, :2, None] - proj * alpha[:, 2, None, None]) / safe_z
    w = keep * z_ok.to(keep.dtype)  # [B, 1, N]
    if robust != "none":
        e2 = (e * e).sum(1, keepdim=True)
        if robust == "huber":
            norm = torch.sqrt(e2 + 1e-12)
            w = w * torch.where(norm <= c, torch.ones_like(norm), c / norm)
        elif robust == "cauchy":
            w = w / (1.0 + e2 / (c * c))
        else:
            raise IslamError(f"unknown robust kernel '{robust}'; use none, huber or cauchy")
    num = (w * J * e).sum((1, 2))
    den = (w * J * J).sum((1, 2))
    tiny = torch.finfo(s.dtype).tiny
    step = torch.where(den > tiny, num / torch.where(den > tiny, den, torch.ones_like(den)), torch.zeros_like(num))
    return s - step


def _weighted_solution(G: torch.Tensor, eta: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """argmin_s sum weight (G s - eta)^2, with a guarded denominator (no NaN, no inf gradient)."""
    num = (weight * G * eta).sum((1, 2))
    den = (weight * G * G).sum((1, 2))
    tiny = torch.finfo(G.dtype).tiny
    safe = torch.where(den > tiny, den, torch.ones_like(den))
    return torch.where(den > tiny, num / safe, torch.zeros_like(num))


def _reprojection_rms(s, alpha, beta, target, keep, valid) -> torch.Tensor:
    """RMS of eq. 4 (px) at s over kept pixels with a positive projected depth."""
    with torch.no_grad():
        proj = beta + s[:, None, None] * alpha[..., None]  # [B, 3, N]
        z = proj[:, 2:3]
        ok = keep * (z > 1e-6).to(keep.dtype)
        err = proj[:, :2] / torch.where(z > 1e-6, z, torch.ones_like(z)) - target
        sq = (ok * err * err).sum((1, 2)) / ok.sum((1, 2)).clamp_min(1.0)
        return torch.where(valid, torch.sqrt(sq), torch.zeros_like(sq))


def reprojection_error(
    s: torch.Tensor,
    flow: torch.Tensor,
    depth: torch.Tensor,
    mask: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    tau: torch.Tensor,
) -> torch.Tensor:
    """The objective of eq. 3: sum of squared reprojection errors (eq. 4) per pair, [B] for s [B]."""
    _check_inputs(flow, depth, mask, K, R, tau)
    B = flow.shape[0]
    keep = (mask.bool() & torch.isfinite(depth) & (depth > 0)).reshape(B, 1, -1).to(flow.dtype)
    _, _, alpha, beta, target = _rows(flow, torch.nan_to_num(depth, 0.0, 0.0, 0.0), K, R, tau)
    proj = beta + s[:, None, None] * alpha[..., None]
    err = proj[:, :2] / proj[:, 2:3] - target
    return (keep * err * err).sum((1, 2))


def edge_mask(image_u8: np.ndarray, out_hw: tuple[int, int], low: int = 50, high: int = 150) -> np.ndarray:
    """Canny edges of a grayscale uint8 image [H, W], max-pooled to out_hw -> bool [h, w].

    Edges are where flow and stereo are best constrained; pooling keeps an output pixel when
    any pixel of its block is an edge.
    """
    if image_u8.ndim != 2 or image_u8.dtype != np.uint8:
        raise IslamError(f"edge_mask needs a grayscale uint8 image, got {image_u8.dtype} {image_u8.shape}")
    edges = cv2.Canny(image_u8, low, high) > 0
    H, W = edges.shape
    h, w = out_hw
    if H % h or W % w:
        raise IslamError(f"image {W}x{H} is not a multiple of the {w}x{h} working grid; resize it first")
    return np.asarray(edges.reshape(h, H // h, w, W // w).any(axis=(1, 3)))


def scale_mask(edges: torch.Tensor, disparity_px: torch.Tensor, min_disparity_px: float) -> torch.Tensor:
    """Pixels kept by the scale fit: edges [B, h, w] bool and a finite disparity >= the threshold."""
    return edges.bool() & torch.isfinite(disparity_px) & (disparity_px >= min_disparity_px)


def downsample_flow(flow_px: torch.Tensor, factor: int) -> torch.Tensor:
    """Average-pool flow [B, 2, H, W] by factor and rescale its values to the coarse pixels."""
    return F.avg_pool2d(flow_px, factor) / factor
