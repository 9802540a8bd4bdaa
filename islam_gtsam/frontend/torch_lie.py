"""Small batched SO(3) helpers in torch for the front-end (differentiable, stable near zero).

Tangent vectors are rotation vectors omega [..., 3] (rad), as in gtsam's Rot3 Expmap.
These are computations, not conversions: converting between libraries stays in geometry/convert.py.
"""

from __future__ import annotations

import torch

# Below this angle the series expansions are used; their truncation error (theta^4 terms)
# is far below float64 rounding there, and they keep gradients finite at exactly zero.
_SMALL_RAD = 1e-4


def hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew matrices. omega [..., 3] -> [..., 3, 3]."""
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def _theta_and_safe(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    theta2 = (omega * omega).sum(-1)
    small = theta2 < _SMALL_RAD**2
    # sqrt of a clamped value: the gradient of the unused branch stays finite at theta = 0
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return theta, theta2, small


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. omega [..., 3] -> R [..., 3, 3]."""
    theta, theta2, small = _theta_and_safe(omega)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    K = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_right_jacobian(omega: torch.Tensor) -> torch.Tensor:
    """Right Jacobian Jr(omega) of SO(3): Exp(w + dw) ~ Exp(w) Exp(Jr(w) dw). [..., 3] -> [..., 3, 3]."""
    theta, theta2, small = _theta_and_safe(omega)
    a = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    b = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (theta2 * theta))
    K = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(K.shape)
    return eye - a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector of R [..., 3, 3] -> [..., 3] for angles below pi - 1e-3 (relative motions).

    Uses atan2(|vee|, trace part) so it stays accurate at small angles; near pi the axis
    would be ill-conditioned, which frame-to-frame motions never reach.
    """
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos_theta = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    sin2 = (vee * vee).sum(-1)  # = (2 sin theta)^2
    small = sin2 < (2 * _SMALL_RAD) ** 2
    sin_theta = 0.5 * torch.sqrt(torch.where(small, torch.ones_like(sin2), sin2))
    theta = torch.atan2(sin_theta, cos_theta)
    scale = torch.where(small, 0.5 + sin2 / 48.0, theta / (2.0 * sin_theta))
    return scale[..., None] * vee
