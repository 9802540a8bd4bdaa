"""frontend.torch_lie against factors/kernels.py's numpy SO(3) and gtsam's Rot3 / SO3 (Expmap, Logmap,
ExpmapDerivative = Jr, LogmapDerivative = Jr^-1) at angles 0, 1e-12, 1e-6, either side of the series
threshold, generic, and near pi; gradients finite and equal to torch.autograd.gradcheck (float64) at
and near zero; the preintegration's outputs have finite, correct gradients on a padded segment grid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from factors import kernels as KN
from islam_gtsam.frontend import preintegration as PI
from islam_gtsam.frontend import torch_lie as TL

gtsam = pytest.importorskip("gtsam")

ANGLES = [0.0, 1e-12, 1e-6, 0.99e-4, 1.01e-4, 1e-3, 0.5, 2.5, math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9]
# gradcheck's finite differences (step 1e-6) must not straddle the series threshold (1e-4)
GRAD_ANGLES = [0.0, 1e-12, 1e-6, 1e-3, 1.0, math.pi - 1e-3]
VECTOR_FUNCTIONS = [
    TL.so3_exp,
    TL.so3_right_jacobian,
    TL.so3_left_jacobian,
    TL.so3_right_jacobian_inv,
    TL.so3_left_jacobian_inv,
]


def _omegas(angles, seed=0) -> np.ndarray:
    """One random unit axis per angle, scaled: [len(angles), 3]."""
    axes = np.random.default_rng(seed).normal(size=(len(angles), 3))
    return axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.asarray(angles)[:, None]


def _gtsam_jr(w):
    return gtsam.SO3.ExpmapDerivative(np.asarray(w, dtype=float))


def test_exp_and_jacobians_equal_kernels_and_gtsam():
    w = _omegas(ANGLES)
    wt = torch.tensor(w)
    R, Jr, Jl = TL.so3_exp(wt).numpy(), TL.so3_right_jacobian(wt).numpy(), TL.so3_left_jacobian(wt).numpy()
    Jri, Jli = TL.so3_right_jacobian_inv(wt).numpy(), TL.so3_left_jacobian_inv(wt).numpy()
    # kernels' (1 - cos t) / t^2 cancels to ~eps / t^2 just above the threshold (2.3e-13 in Jr at 1.01e-4
    # rad, against a 40-digit mpmath evaluation); gtsam and torch_lie's 2 sin^2(t/2) / t^2 stay within 1e-17
    np.testing.assert_allclose(R, KN.so3_exp(w), rtol=0, atol=1e-15)
    np.testing.assert_allclose(Jr, KN.so3_right_jacobian(w), rtol=0, atol=1e-12)
    np.testing.assert_allclose(Jl, KN.so3_right_jacobian(-w), rtol=0, atol=1e-12)
    for i, wi in enumerate(w):
        np.testing.assert_allclose(R[i], gtsam.Rot3.Expmap(wi).matrix(), rtol=0, atol=1e-15, err_msg=str(ANGLES[i]))
        np.testing.assert_allclose(Jr[i], _gtsam_jr(wi), rtol=0, atol=1e-15)
        np.testing.assert_allclose(Jl[i], _gtsam_jr(-wi), rtol=0, atol=1e-15)
        # the inverses exactly invert gtsam's Jr; gtsam's LogmapDerivative itself drifts by ~5e-8 at pi - 1e-3
        np.testing.assert_allclose(Jri[i], np.linalg.inv(_gtsam_jr(wi)), rtol=0, atol=1e-14)
        np.testing.assert_allclose(Jli[i], np.linalg.inv(_gtsam_jr(-wi)), rtol=0, atol=1e-14)
        np.testing.assert_allclose(Jri[i], gtsam.SO3.LogmapDerivative(wi), rtol=0, atol=1e-7)
    far_from_pi = np.asarray(ANGLES) < 3.0  # kernels' Jr^-1 loses digits near pi ((1 + cos) / sin form)
    np.testing.assert_allclose(Jri[far_from_pi], KN.so3_right_jacobian_inv(w[far_from_pi]), rtol=0, atol=1e-14)


def test_log_equals_kernels_and_gtsam_up_to_pi():
    w = _omegas(ANGLES + [math.pi], seed=1)
    R = np.stack([gtsam.Rot3.Expmap(wi).matrix() for wi in w])
    log = TL.so3_log(torch.tensor(R)).numpy()
    np.testing.assert_allclose(log[:-1], w[:-1], rtol=0, atol=1e-15)
    for i in range(len(w) - 1):
        np.testing.assert_allclose(log[i], gtsam.Rot3.Logmap(gtsam.Rot3(R[i])), rtol=0, atol=1e-15)
    # kernels' log scales vee by t / sin t up to sin t = 1e-7: 1e-13 at pi - 1e-3, 8e-10 at pi - 1e-9
    np.testing.assert_allclose(log[:-1], KN.so3_log(R[:-1]), rtol=0, atol=1e-9)
    # at exactly pi both +axis and -axis are logarithms: the angle and the rotation must come back
    assert abs(np.linalg.norm(log[-1]) - math.pi) < 1e-14
    assert min(np.abs(log[-1] - w[-1]).max(), np.abs(log[-1] + w[-1]).max()) < 1e-14
    np.testing.assert_allclose(gtsam.Rot3.Expmap(log[-1]).matrix(), R[-1], rtol=0, atol=1e-15)


def test_batch_shapes_and_shape_errors():
    w = torch.tensor(_omegas(ANGLES[:6])).reshape(2, 3, 3)
    for f in VECTOR_FUNCTIONS:
        out = f(w)
        assert out.shape == (2, 3, 3, 3)
        assert torch.allclose(out[1, 2], f(w[1, 2]), rtol=0, atol=1e-15)
        with pytest.raises(ValueError):
            f(torch.zeros(4, 2))
    assert TL.so3_log(TL.so3_exp(w)).shape == (2, 3, 3)
    with pytest.raises(ValueError):
        TL.so3_log(torch.zeros(3, 4))


def test_float32_small_angles_keep_float32_accuracy():
    """(1 - cos t) / t^2 in float32 loses all digits near 1e-3 rad; the 2 sin^2(t/2) form does not."""
    w = torch.tensor(_omegas([1.01e-4, 3e-4, 1e-3, 1e-2, 0.1], seed=2))
    for f in VECTOR_FUNCTIONS:
        assert (f(w.float()).double() - f(w)).abs().max() < 1e-6, f.__name__
    R = TL.so3_exp(w)
    assert ((TL.so3_log(R.float()).double() - w).norm(dim=-1) / w.norm(dim=-1)).max() < 1e-2


@pytest.mark.parametrize("f", VECTOR_FUNCTIONS, ids=lambda f: f.__name__)
def test_gradients_finite_and_equal_gradcheck_at_and_near_zero(f):
    w = torch.tensor(_omegas(GRAD_ANGLES, seed=3))
    for wi in w:
        x = wi.clone().requires_grad_()
        (g,) = torch.autograd.grad((f(x) * torch.arange(9.0, dtype=x.dtype).reshape(3, 3)).sum(), x)
        assert torch.isfinite(g).all(), (f.__name__, wi.norm())
        assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-8, rtol=1e-6)
    # a batch mixing zero and large angles: the series and closed-form rows do not contaminate each other
    x = w.clone().requires_grad_()
    (g,) = torch.autograd.grad(f(x).sum(), x)
    assert torch.isfinite(g).all()
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_exp_gradient_is_the_right_jacobian():
    """R(w)^T dR/dw_i = [Jr(w) e_i]x: autograd through so3_exp against so3_right_jacobian, zero included."""
    for wi in torch.tensor(_omegas(GRAD_ANGLES, seed=4)):
        dR = torch.autograd.functional.jacobian(TL.so3_exp, wi)  # [3, 3, 3]: d R_ab / d w_i
        body = TL.so3_exp(wi).T @ dR.permute(2, 0, 1)  # [i, 3, 3]
        vee = torch.stack([body[:, 2, 1], body[:, 0, 2], body[:, 1, 0]], -1)  # row i = Jr e_i
        assert torch.allclose(vee.T, TL.so3_right_jacobian(wi), rtol=0, atol=1e-12), wi.norm()


@pytest.mark.parametrize("angle", GRAD_ANGLES + [math.pi - 1e-6], ids=lambda a: f"{a:.3g}")
def test_log_gradients_finite_gradcheck_and_identity_through_exp(angle):
    w = torch.tensor(_omegas([angle], seed=5)[0])
    R = TL.so3_exp(w).clone().requires_grad_()
    (g,) = torch.autograd.grad((TL.so3_log(R) * torch.tensor([1.0, -2.0, 3.0], dtype=R.dtype)).sum(), R)
    assert torch.isfinite(g).all()
    assert torch.autograd.gradcheck(TL.so3_log, (R,), eps=1e-7, atol=1e-7, rtol=1e-6)
    J = torch.autograd.functional.jacobian(lambda v: TL.so3_log(TL.so3_exp(v)), w)
    assert torch.allclose(J, torch.eye(3, dtype=J.dtype), rtol=0, atol=1e-6 if angle > 3.0 else 1e-9)


def test_log_gradient_finite_at_exactly_pi_and_identity():
    for R0 in (torch.eye(3, dtype=torch.float64), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))):
        R = R0.clone().requires_grad_()
        (g,) = torch.autograd.grad(TL.so3_log(R).sum(), R)
        assert torch.isfinite(g).all()


def _padded_imu():
    """40 samples at ~200 Hz with jitter, camera intervals of 3 to 15 samples: a segment grid with padding."""
    rng = np.random.default_rng(6)
    t_ns = np.cumsum(rng.integers(4_500_000, 5_500_000, 40)).astype(np.int64)
    t_cam = np.array([t_ns[1] + 1_000_000, t_ns[4] + 2_000_000, t_ns[19] + 10, t_ns[22] + 3_000_000, t_ns[37]])
    gyro = torch.tensor(rng.normal(0.0, 0.5, (40, 3)))
    gyro[10:14] = 0.0  # exactly zero rotation increments inside an interval, too
    acc = torch.tensor(rng.normal(0.0, 1.0, (40, 3)) + [0.0, 0.0, 9.81])
    return t_ns, gyro, acc, t_cam


@pytest.mark.parametrize("scheme", ["euler", "midpoint"])
def test_preintegration_gradients_finite_and_correct_on_a_padded_grid(scheme):
    t_ns, gyro, acc, t_cam = _padded_imu()
    grid = PI.build_segments(t_ns, t_cam, max_gap_s=0.5)
    assert (grid.dt_s == 0).any() and (grid.dt_s > 0).any(), "the grid must have padding"

    def outputs(g, a):
        pre = PI.preintegrate(t_ns, g, a, t_cam, None, None, 1e-3, 4e-2, scheme=scheme, max_gap_s=0.5)
        assert pre.valid.all()
        return pre.dR, pre.dp, pre.dv, pre.cov, pre.bias_jac

    g, a = gyro.clone().requires_grad_(), acc.clone().requires_grad_()
    for name, out in zip(("dR", "dp", "dv", "cov", "bias_jac"), outputs(g, a)):
        weights = torch.linspace(-1.0, 1.0, out.numel(), dtype=out.dtype).reshape(out.shape)
        d_g, d_a = torch.autograd.grad((weights * out).sum(), (g, a), allow_unused=True, retain_graph=True)
        for d, wrt in ((d_g, "gyro"), (d_a, "accel")):
            if d is not None:
                assert torch.isfinite(d).all(), f"d {name} / d {wrt} is not finite"
        assert d_g is not None and d_g.abs().sum() > 0, name  # every output depends on the gyro
    # and the finite gradients are the right ones (fast mode: random projections, 40x quicker than
    # the full Jacobian; samples 0-23 hold both short, padded intervals)
    sel = slice(0, 24)

    def flat(g_part, a_part):
        g_full = torch.cat([g_part, gyro[24:]])
        a_full = torch.cat([a_part, acc[24:]])
        return torch.cat([o.flatten() for o in outputs(g_full, a_full)])

    assert torch.autograd.gradcheck(
        flat,
        (gyro[sel].clone().requires_grad_(), acc[sel].clone().requires_grad_()),
        eps=1e-6,
        atol=1e-6,
        rtol=1e-5,
        fast_mode=True,
    )
