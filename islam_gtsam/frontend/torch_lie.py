"""Small batched SO(3) helpers in torch for the front-end (differentiable, stable near zero).

Tangent vectors are rotation vectors omega [..., 3] (rad), as in gtsam's Rot3 Expmap.
These are computations, not conversions: converting between libraries stays in geometry/convert.py.

Every closed form that divides by the angle has a series branch below _SMALL_RAD, selected with
torch.where. torch.where back-propagates into *both* branches (the one not taken gets a zero
upstream gradient, and 0 * inf = NaN), so the closed-form branch is always evaluated on a *safe*
angle: the real angle where it is large, a dummy 1 where it is small. No NaN or inf then enters the
autograd graph at any angle, zero included.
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
    """(safe theta, raw theta^2, small) for omega [..., 3]: safe theta is 1 where small.

    Only the safe theta may enter a closed-form branch (never the raw theta^2, which is 0 at 0).
    """
    theta2 = (omega * omega).sum(-1)
    small = theta2 < _SMALL_RAD**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return theta, theta2, small


def _one_minus_cos_over_theta2(theta: torch.Tensor) -> torch.Tensor:
    """(1 - cos t) / t^2 as 2 sin^2(t/2) / t^2: no cancellation at small t (matters in float32)."""
    s = torch.sin(0.5 * theta) / theta
    return 2.0 * s * s


def _coefficients(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(K, a, b) with K = [omega]x, a = (1 - cos t) / t^2, b = (t - sin t) / t^3; a, b as [..., 1, 1]."""
    theta, theta2, small = _theta_and_safe(omega)
    a = torch.where(small, 0.5 - theta2 / 24.0, _one_minus_cos_over_theta2(theta))
    b = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (theta * theta * theta))
    return hat(omega), a[..., None, None], b[..., None, None]


def _eye_like(K: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=K.dtype, device=K.device).expand(K.shape)


def _check_vec(omega: torch.Tensor, name: str) -> None:
    if omega.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected rotation vectors [..., 3], got {tuple(omega.shape)}")


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula (gtsam Rot3.Expmap). omega [..., 3] -> R [..., 3, 3]."""
    _check_vec(omega, "so3_exp")
    theta, theta2, small = _theta_and_safe(omega)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, _one_minus_cos_over_theta2(theta))
    K = hat(omega)
    return _eye_like(K) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_right_jacobian(omega: torch.Tensor) -> torch.Tensor:
    """Right Jacobian Jr(omega) of SO(3): Exp(w + dw) ~ Exp(w) Exp(Jr(w) dw). [..., 3] -> [..., 3, 3].

    gtsam: SO3.ExpmapDerivative(w).
    """
    _check_vec(omega, "so3_right_jacobian")
    K, a, b = _coefficients(omega)
    return _eye_like(K) - a * K + b * (K @ K)


def so3_left_jacobian(omega: torch.Tensor) -> torch.Tensor:
    """Left Jacobian Jl(omega) = Jr(-omega): Exp(w + dw) ~ Exp(Jl(w) dw) Exp(w). [..., 3] -> [..., 3, 3]."""
    _check_vec(omega, "so3_left_jacobian")
    K, a, b = _coefficients(omega)
    return _eye_like(K) + a * K + b * (K @ K)


def _inverse_coefficient(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, c) with c = 1/t^2 - (1 + cos t) / (2 t sin t) = 1/t^2 - cot(t/2) / (2 t); c as [..., 1, 1].

    The cot(t/2) form is finite at t = pi (the (1 + cos) / sin form is 0/0 there); Jr^-1 itself is
    singular only at t = 2 pi.
    """
    theta, theta2, small = _theta_and_safe(omega)
    half = 0.5 * theta
    closed = 1.0 / (theta * theta) - torch.cos(half) / (2.0 * theta * torch.sin(half))
    c = torch.where(small, 1.0 / 12.0 + theta2 / 720.0, closed)
    return hat(omega), c[..., None, None]


def so3_right_jacobian_inv(omega: torch.Tensor) -> torch.Tensor:
    """Jr(omega)^-1 = I + K/2 + c K^2 (gtsam SO3.LogmapDerivative), for |omega| < 2 pi. [..., 3] -> [..., 3, 3]."""
    _check_vec(omega, "so3_right_jacobian_inv")
    K, c = _inverse_coefficient(omega)
    return _eye_like(K) + 0.5 * K + c * (K @ K)


def so3_left_jacobian_inv(omega: torch.Tensor) -> torch.Tensor:
    """Jl(omega)^-1 = Jr(-omega)^-1 = I - K/2 + c K^2, for |omega| < 2 pi. [..., 3] -> [..., 3, 3]."""
    _check_vec(omega, "so3_left_jacobian_inv")
    K, c = _inverse_coefficient(omega)
    return _eye_like(K) - 0.5 * K + c * (K @ K)


# A rotation by pi about x: the dummy input of the near-pi branch where that branch is not taken.
_PI_ABOUT_X = (1.0, -1.0, -1.0)
# Above ~3.0 rad (cos t < -0.99) the axis comes from the symmetric part: vee = 2 sin t a shrinks
# towards pi, and scaling its rounding up by t / (2 sin t) would cost digits (1e-13 at pi - 1e-3).
_NEAR_PI_COS = -0.99


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector of R [..., 3, 3] -> [..., 3], angle in [0, pi] (gtsam Rot3.Logmap).

    Three branches, each evaluated on safe inputs:
    - generic: atan2(|vee| / 2, (tr R - 1) / 2) scaled onto vee = R - R^T (accurate at small angles);
    - near 0 (|vee| / 2 = sin t < 1e-4, cos t > 0): the series t / (2 sin t) ~ 1/2 + sin^2 t / 12;
    - near pi (cos t < -0.99, t > ~3.0 rad): vee = 2 sin t a loses the axis there, so the axis comes
      from the symmetric part, (R + R^T) / 2 = cos t I + (1 - cos t) a a^T, its largest column
      normalised, its sign set by vee, and t = atan2(a . vee / 2, cos t). At exactly pi either sign
      is a valid logarithm.
    On rotation matrices the branches agree to rounding, and so do their derivatives along SO(3).
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"so3_log: expected rotation matrices [..., 3, 3], got {tuple(R.shape)}")
    vee = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos_theta = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    sin2 = (vee * vee).sum(-1)  # = (2 sin theta)^2
    small_sin = sin2 < (2 * _SMALL_RAD) ** 2
    near_zero = small_sin & (cos_theta > 0)
    near_pi = cos_theta < _NEAR_PI_COS

    sin_theta = 0.5 * torch.sqrt(torch.where(small_sin, torch.ones_like(sin2), sin2))
    theta = torch.atan2(sin_theta, cos_theta)
    scale = torch.where(near_zero, 0.5 + sin2 / 48.0, theta / (2.0 * sin_theta))
    out = scale[..., None] * vee

    if bool(near_pi.any()):
        dummy = torch.diag(torch.tensor(_PI_ABOUT_X, dtype=R.dtype, device=R.device))
        Rs = torch.where(near_pi[..., None, None], R, dummy.expand(R.shape))
        vee_s = torch.where(near_pi[..., None], vee, torch.zeros_like(vee))
        cos_s = 0.5 * (Rs.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
        c = cos_s[..., None, None]
        aat = (0.5 * (Rs + Rs.transpose(-1, -2)) - c * _eye_like(Rs)) / (1.0 - c)  # a a^T
        col = aat.diagonal(dim1=-2, dim2=-1).argmax(-1)  # its diagonal a_i^2 >= 1/3
        pick = torch.nn.functional.one_hot(col, 3).to(R.dtype)
        column = (aat * pick[..., None, :]).sum(-1)  # a_col * a
        axis = column / torch.sqrt((column * pick).sum(-1))[..., None]
        dot = (axis * vee_s).sum(-1)  # = 2 sin t (a . axis): its sign orients the axis
        axis = torch.where((dot >= 0)[..., None], axis, -axis)
        theta_pi = torch.atan2(0.5 * (axis * vee_s).sum(-1), cos_s)  # sin t = a . vee / 2, no sqrt at 0
        out = torch.where(near_pi[..., None], theta_pi[..., None] * axis, out)
    return out
