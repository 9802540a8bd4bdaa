"""A synthetic scene with known depth and motion for the scale corrector and VO tests."""

from __future__ import annotations

import numpy as np
import torch

from islam_gtsam.geometry.lie import so3_exp


def scene(
    B: int = 2, h: int = 28, w: int = 40, noise_px: float = 0.0, seed: int = 0, dtype: torch.dtype = torch.float64
):
    """Depth [B, h, w], flow [B, 2, h, w] of a known motion, K [B, 3, 3], R [B, 3, 3], t [B, 3].

    (R, t) maps points of camera k into camera k+1 (T_cam0k+1_cam0k); the depth is a slanted
    plane with bumps (2-12 m), so the scale is well constrained.
    """
    rng = np.random.default_rng(seed)
    fx, fy = 0.9 * w, 0.9 * w
    K = np.array([[fx, 0, (w - 1) / 2], [0, fy, (h - 1) / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    depths, flows, Rs, ts = [], [], [], []
    for b in range(B):
        d = 4.0 + 6.0 * v / h + 1.5 * np.sin(u / 3.0 + b) * np.cos(v / 4.0)
        R = so3_exp(rng.normal(0, 0.03, 3))
        t = rng.normal(0, 1, 3) * np.array([0.3, 0.1, 1.0])
        t = t / np.linalg.norm(t) * rng.uniform(0.2, 1.5)
        X = np.linalg.inv(K) @ p * d.ravel()
        Y = K @ (R @ X + t[:, None])
        proj = Y[:2] / Y[2]
        flow = (proj - p[:2]).reshape(2, h, w) + rng.normal(0, noise_px, (2, h, w))
        depths.append(d)
        flows.append(flow)
        Rs.append(R)
        ts.append(t)
    T = lambda x: torch.as_tensor(np.stack(x), dtype=dtype)
    return T(depths), T(flows), T([K] * B), T(Rs), T(ts)
