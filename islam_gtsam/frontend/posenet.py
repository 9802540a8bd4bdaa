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
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from islam_gtsam.frontend.torch_lie import so3_exp

FLOW_SCALE_PX = 5.0  # flow at 1/4 resolution rarely exceeds ~20 px; TartanVO also rescales it


def intrinsics_layer(K: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Normalized pixel coordinates of the h x w grid: K [B, 3, 3] -> [B, 2, h, w].

    Channel 0 is (u - cx) / fx, channel 1 is (v - cy) / fy, u, v at pixel centres of this grid.
    """
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must be [B, 3, 3], got {tuple(K.shape)}")
    v, u = torch.meshgrid(torch.arange(h, dtype=K.dtype, device=K.device),
                          torch.arange(w, dtype=K.dtype, device=K.device), indexing="ij")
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


class PoseNet(nn.Module):
    """flow [B, 2, h, w] + intrinsics layer [B, 2, h, w] -> (omega [B, 3], t_unit [B, 3]).

    Args:
        channels: output channels of the residual stages (each halves the resolution).
        hidden: width of the MLP head.
    """

    def __init__(self, channels: tuple[int, ...] = (32, 64, 96, 128, 192), hidden: int = 128):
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
        self.config = {"channels": list(channels), "hidden": hidden}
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
