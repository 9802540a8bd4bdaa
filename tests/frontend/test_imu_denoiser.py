"""IMU denoiser: identity when untrained, positive bounded variances, gradients from the
preintegrated deltas into every parameter, windowing of a whole log."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence
from islam_gtsam.frontend.preintegration import preintegrate


def _log(M=730, seed=0):
    rng = np.random.default_rng(seed)
    t_ns = np.arange(M, dtype=np.int64) * 5_000_000
    gyro = torch.tensor(rng.normal(0, 0.3, (M, 3)), dtype=torch.float32)
    acc = torch.tensor(rng.normal(0, 1.0, (M, 3)) + [0.0, 0.0, 9.81], dtype=torch.float32)
    return t_ns, gyro, acc


def test_untrained_model_is_the_identity_with_prior_psds():
    torch.manual_seed(0)
    model = ImuDenoiser(gyro_psd=2e-5, acc_psd=3e-3)
    _, gyro, acc = _log()
    g, a, var = denoise_sequence(model, gyro, acc, window=200, context=20)
    assert torch.equal(g, gyro) and torch.equal(a, acc)
    assert torch.allclose(var[:, :3], torch.full_like(var[:, :3], 2e-5), rtol=1e-5)
    assert torch.allclose(var[:, 3:], torch.full_like(var[:, 3:], 3e-3), rtol=1e-5)


def test_input_scales_are_fixed_bias_sized_and_rebuilt_from_the_config():
    """A ~0.02 rad/s gyro bias must reach the network as an O(1) input (at 1 rad/s it learned nothing)."""
    model = ImuDenoiser(gyro_scale=0.05, accel_scale=2.0)
    assert model.config["gyro_scale"] == 0.05 and model.config["accel_scale"] == 2.0
    assert ImuDenoiser(**model.config).config == model.config
    assert ImuDenoiser().config["gyro_scale"] <= 0.05  # default: bias-sized
    with pytest.raises(ValueError, match="scales"):
        ImuDenoiser(gyro_scale=0.0)


def test_psds_stay_positive_and_bounded_for_any_weights():
    torch.manual_seed(1)
    model = ImuDenoiser(gyro_psd=1e-4, acc_psd=1e-2, max_log_ratio=3.0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 5.0)  # wild weights
    _, gyro, acc = _log(M=100)
    corr, var = model(torch.cat([gyro, acc], 1)[None] * 50)
    assert torch.isfinite(corr).all() and torch.isfinite(var).all()
    prior = torch.tensor([1e-4] * 3 + [1e-2] * 3)
    assert (var > 0).all()
    assert (var <= prior * np.exp(3.0) * 1.0001).all() and (var >= prior * np.exp(-3.0) * 0.9999).all()
    assert (corr[..., :3].abs() <= 0.1 + 1e-6).all() and (corr[..., 3:].abs() <= 1.0 + 1e-6).all()


@pytest.mark.slow
def test_gradients_reach_every_denoiser_parameter_from_the_deltas():
    """The authors ran their denoiser without gradients; here dR, dp, dv each reach it."""
    torch.manual_seed(2)
    model = ImuDenoiser(hidden=16).double()  # small: the mechanism, not the capacity, is tested
    t_ns, gyro, acc = _log(M=210)
    t_cam = t_ns[::10]
    targets = {"dR": lambda o: o.dR.sum(), "dp": lambda o: o.dp.sum(), "dv": lambda o: o.dv.sum()}
    for name, loss_fn in targets.items():
        model.zero_grad()
        g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
        out = preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:])
        loss_fn(out).backward()
        last = model.correction_head[-1]
        assert last.weight.grad is not None and last.weight.grad.abs().sum() > 0, name
    # the covariance path reaches the variance head
    model.zero_grad()
    g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
    preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:]).cov.diagonal(dim1=1, dim2=2).sum().backward()
    assert model.variance_head[-1].weight.grad.abs().sum() > 0
    # after one optimizer step (last layers no longer zero) every parameter gets a gradient
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    opt.step()
    model.zero_grad()
    g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
    out = preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:])
    (out.dR.sum() + out.dp.sum() + out.dv.sum() + out.cov.diagonal(dim1=1, dim2=2).sum()).backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


def test_a_learned_constant_correction_removes_a_bias():
    """A correction head biased to -b is the same as preintegrating with bias b."""
    model = ImuDenoiser().double()
    b = torch.tensor([0.01, -0.02, 0.03, 0.1, -0.05, 0.2], dtype=torch.float64)
    with torch.no_grad():
        model.correction_head[-1].bias.copy_(torch.atanh(-b / model.correction_bound.double()))
    t_ns, gyro, acc = _log(M=205)
    g, a, _ = denoise_sequence(model, gyro.double(), acc.double(), window=64, context=8)
    t_cam = t_ns[::20]
    ours = preintegrate(t_ns, g, a, t_cam)
    ref = preintegrate(t_ns, gyro.double(), acc.double(), t_cam, bias_gyro=b[:3], bias_acc=b[3:])
    assert torch.allclose(ours.dR, ref.dR, atol=1e-12) and torch.allclose(ours.dv, ref.dv, atol=1e-12)


def test_windowing_covers_logs_of_any_length():
    model = ImuDenoiser(hidden=16)
    for M in (1, 199, 200, 201, 1000):
        _, gyro, acc = _log(M=M)
        g, a, var = denoise_sequence(model, gyro, acc, window=200, context=5)
        assert g.shape == (M, 3) and a.shape == (M, 3) and var.shape == (M, 6)


def test_shapes_are_checked():
    model = ImuDenoiser()
    with pytest.raises(ValueError, match="B, T, 6"):
        model(torch.zeros(2, 10, 3))
    with pytest.raises(ValueError, match="M, 3"):
        denoise_sequence(model, torch.zeros(10, 3), torch.zeros(9, 3))
