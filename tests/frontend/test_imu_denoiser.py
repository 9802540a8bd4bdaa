"""IMU denoiser: identity when untrained, the bias filter against closed-form posteriors, positive
bounded variances, gradients from the preintegrated deltas, windowing of a whole log, and the
shipped checkpoint on fresh simulated logs and on real EuRoC V1_02."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence, filter_bias
from islam_gtsam.frontend.preintegration import preintegrate

SHIPPED = Path(__file__).resolve().parents[2] / "islam_gtsam" / "checkpoints" / "imu_denoiser.pt"
G = 9.81


def _log(M=730, seed=0, still=False):
    """t_ns [M], gyro, acc [M, 3]: random motion, or (still) a biased IMU at rest with white noise."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(M, dtype=np.int64) * 5_000_000
    if still:
        gyro = torch.tensor(rng.normal(0, 2e-3, (M, 3)) + [0.02, -0.01, 0.03], dtype=torch.float32)
        acc = torch.tensor(rng.normal(0, 0.02, (M, 3)) + [0.01, 0.02, 9.9], dtype=torch.float32)
        return t_ns, gyro, acc
    gyro = torch.tensor(rng.normal(0, 0.3, (M, 3)), dtype=torch.float32)
    acc = torch.tensor(rng.normal(0, 1.0, (M, 3)) + [0.0, 0.0, 9.81], dtype=torch.float32)
    return t_ns, gyro, acc


def _smooth_motion(M=220, seed=0, amplitude=0.3, noise=(2e-3, 0.02)):
    """gyro, acc [M, 3] of a smooth (band-limited) motion at 200 Hz with white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(M)[:, None] / 200.0
    f = rng.uniform(0.3, 2.0, (1, 3))
    ph = rng.uniform(0, 2 * np.pi, (2, 3))
    gyro = amplitude * np.sin(2 * np.pi * f * t + ph[0]) + rng.normal(0, noise[0], (M, 3))
    acc = 3 * amplitude * np.sin(2 * np.pi * f * t + ph[1]) + [0.0, 0.0, G] + rng.normal(0, noise[1], (M, 3))
    return torch.tensor(gyro, dtype=torch.float32), torch.tensor(acc, dtype=torch.float32)


def test_a_window_of_inconsistent_or_few_rests_gives_no_evidence():
    """The gates: rest weights on a moving log (its block means wander far beyond the noise) or on a
    handful of samples count for nothing; the same weights on a still log do."""
    model = ImuDenoiser().arm(rest_logit=5.0)  # the detector claims rest everywhere
    for noise in ((2e-3, 0.02), (0.05, 0.6)):  # a quiet IMU, and one vibrating 20x its datasheet
        gyro, acc = _smooth_motion(noise=noise)
        lam, eta, _, _ = model.evidence(torch.cat([gyro, acc], 1)[None])
        assert lam.abs().max() == 0 and eta.abs().max() == 0, noise
        # a slow turn too: 0.05 rad/s swings are far above a block mean's noise (gyro block)
        gyro, acc = _smooth_motion(amplitude=0.05, noise=noise)
        lam, eta, _, _ = model.evidence(torch.cat([gyro, acc], 1)[None])
        assert lam[:, 0].abs().max() == 0 and eta[:, 0].abs().max() == 0, noise
    _, gyro, acc = _log(M=220, still=True)
    lam, _, _, _ = model.evidence(torch.cat([gyro, acc], 1)[None])
    assert (torch.diagonal(lam, dim1=-2, dim2=-1) > 0).any(-1).all()
    few = torch.zeros(1, 220, dtype=torch.bool)
    few[0, :30] = True
    lam, _, _, _ = model.evidence(torch.cat([gyro, acc], 1)[None], few)
    assert lam.abs().max() == 0


def test_a_vibrating_standstill_counts_with_its_own_noise():
    """A drone at rest with its rotors on (noise 20x the datasheet, as real EuRoC V1_01): the window
    passes the consistency test and its information is n / (measured variance), not n / datasheet."""
    model = ImuDenoiser().arm(rest_logit=5.0)
    rng = np.random.default_rng(7)
    b_g = np.array([0.002, -0.02, 0.08])
    gyro = torch.tensor(rng.normal(0, 0.05, (400, 3)) + b_g, dtype=torch.float32)
    acc = torch.tensor(rng.normal(0, 0.6, (400, 3)) + [0.0, 0.0, G], dtype=torch.float32)
    with torch.no_grad():
        lam, eta, _, _ = model.evidence(torch.cat([gyro, acc], 1)[None])
    info = float(lam[0, 0, 0, 0])
    assert 400 / 0.05**2 * 0.85 < info < 400 / 0.05**2 * 1.15  # not 400 / (datasheet 2.4e-3)^2
    bias = torch.linalg.solve(model.prior_precision() + lam, eta[..., None])[0, 0, :, 0].numpy()
    np.testing.assert_allclose(bias, b_g, atol=4 * 0.05 / np.sqrt(400))


class _StillnessOracle(ImuDenoiser):
    """The denoiser with a perfect rest detector for noise-free test logs: a sample is at rest when
    it equals its neighbours exactly. Isolates the bias filter from the network."""

    def rest_logits_and_psd(self, imu):
        _, psd = super().rest_logits_and_psd(imu)
        d = (imu[:, 1:] - imu[:, :-1]).abs().amax(-1)
        still = torch.zeros(imu.shape[:2], dtype=torch.bool)
        still[:, 1:-1] = (d[:, 1:] == 0) & (d[:, :-1] == 0)
        return torch.where(still, 30.0, -30.0)[..., None].expand(-1, -1, 2).to(imu.dtype), psd


def test_untrained_model_is_the_identity_with_prior_psds():
    torch.manual_seed(0)
    model = ImuDenoiser(gyro_psd=2e-5, acc_psd=3e-3)
    _, gyro, acc = _log()
    g, a, var = denoise_sequence(model, gyro, acc, window=200, context=20)
    assert torch.equal(g, gyro) and torch.equal(a, acc)
    assert torch.allclose(var[:, :3], torch.full_like(var[:, :3], 2e-5), rtol=1e-5)
    assert torch.allclose(var[:, 3:], torch.full_like(var[:, 3:], 3e-3), rtol=1e-5)


def test_the_learned_offset_shifts_every_correction_and_trains_even_in_a_fresh_model():
    """bias_offset is the imperative loop's handle: preintegrating with offset b equals preintegrating
    the raw IMU with bias b (an independent path: preintegrate's own bias arguments), and it gets a
    gradient from the deltas although a fresh model's rest detector is off."""
    model = ImuDenoiser().double()
    b = torch.tensor([0.01, -0.02, 0.03, 0.1, -0.05, 0.2], dtype=torch.float64)
    with torch.no_grad():
        model.bias_offset.copy_(b)
    t_ns, gyro, acc = _log(M=205)
    g, a, _ = denoise_sequence(model, gyro.double(), acc.double(), window=64, context=8)
    t_cam = t_ns[::20]
    ours = preintegrate(t_ns, g, a, t_cam, scheme="midpoint")
    ref = preintegrate(t_ns, gyro.double(), acc.double(), t_cam, bias_gyro=b[:3], bias_acc=b[3:], scheme="midpoint")
    assert torch.allclose(ours.dR, ref.dR, atol=1e-12) and torch.allclose(ours.dv, ref.dv, atol=1e-12)
    fresh = ImuDenoiser().double()
    g, a, _ = denoise_sequence(fresh, gyro.double(), acc.double(), window=64, context=8)
    preintegrate(t_ns, g, a, t_cam, scheme="midpoint").dv.sum().backward()
    assert fresh.bias_offset.grad is not None and fresh.bias_offset.grad[3:].abs().sum() > 0


def test_config_rebuilds_the_model_and_bad_values_are_rejected():
    model = ImuDenoiser(gyro_scale=0.05, accel_scale=2.0, acc_bias_sigma=0.1, correct_accel=True)
    assert model.config["gyro_scale"] == 0.05 and model.config["correct_accel"] is True
    assert ImuDenoiser(**model.config).config == model.config
    assert ImuDenoiser().config["gyro_scale"] <= 0.05  # default: bias-sized
    for bad in ({"gyro_scale": 0.0}, {"gyro_bias_sigma": -1.0}, {"rest_threshold": 1.0}, {"kernel": 4}):
        with pytest.raises(ValueError):
            ImuDenoiser(**bad)


def test_single_window_bias_is_the_gaussian_posterior_of_the_rest_samples():
    """Closed form (numpy): gyro b = sum w_t / s2 / (1 / sigma0^2 + n / s2); accel: least squares of
    f_hat . b = |f| - g over the rest samples with the prior; both constant over the window."""
    rng = np.random.default_rng(3)
    b_g, b_a = np.array([0.03, -0.05, 0.01]), np.array([0.05, -0.02, 0.08])
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    f_rest = R @ np.array([0.0, 0.0, G]) + b_a
    T, n_rest = 140, 100  # 98 samples count: above 2 x min_rest_samples, the window's evidence has full weight
    gyro = np.concatenate([np.tile(b_g, (n_rest, 1)), rng.normal(0, 0.5, (T - n_rest, 3))])
    acc = np.concatenate([np.tile(f_rest, (n_rest, 1)), rng.normal(0, 2.0, (T - n_rest, 3)) + f_rest])
    model = _StillnessOracle(correct_accel=True, acc_bias_sigma=0.2).double().arm()
    corr, _ = model(torch.from_numpy(np.concatenate([gyro, acc], 1))[None])
    rest = np.arange(1, n_rest - 1)  # the oracle needs a neighbour on both sides
    s2_g, s2_a = model.sample_var
    expected_g = gyro[rest].sum(0) / s2_g / (1 / 0.05**2 + len(rest) / s2_g)
    f_hat = acc[rest] / np.linalg.norm(acc[rest], axis=1, keepdims=True)
    A = np.eye(3) / 0.2**2 + f_hat.T @ f_hat / s2_a
    expected_a = np.linalg.solve(A, f_hat.T @ (np.linalg.norm(acc[rest], axis=1) - G) / s2_a)
    np.testing.assert_allclose(-corr[0, 0, :3].detach().numpy(), expected_g, rtol=1e-9)
    np.testing.assert_allclose(-corr[0, 0, 3:].detach().numpy(), expected_a, rtol=1e-9)
    assert torch.equal(corr[0], corr[0, :1].expand(T, 6))  # one bias for the window
    np.testing.assert_allclose(expected_a @ f_rest / G, b_a @ f_rest / G, atol=1e-3)  # along gravity: seen


def test_filter_without_random_walk_equals_the_batch_posterior_of_all_windows():
    rng = np.random.default_rng(4)
    model = ImuDenoiser(gyro_random_walk=0.0, acc_random_walk=0.0)
    W = 5
    lam = np.zeros((W, 2, 3, 3))
    eta = rng.normal(0, 1e3, (W, 2, 3))
    for w in range(W):
        for k in range(2):
            J = rng.normal(0, 100.0, (3, 3)) * (w % 2)  # every other window without evidence
            lam[w, k] = J @ J.T
    out = filter_bias(model, torch.from_numpy(lam), torch.from_numpy(eta), window_s=1.0)
    prior = np.stack([np.eye(3) / 0.05**2, np.eye(3) / 0.02**2])
    for w in range(W):
        expected = np.linalg.solve(prior + lam[: w + 1].sum(0), eta[: w + 1].sum(0)[..., None])[..., 0]
        np.testing.assert_allclose(out[w].numpy(), expected, rtol=1e-9, atol=1e-15)
    # the smoother gives every window the posterior of all windows
    smooth = filter_bias(model, torch.from_numpy(lam), torch.from_numpy(eta), window_s=1.0, smooth=True)
    expected = np.linalg.solve(prior + lam.sum(0), eta.sum(0)[..., None])[..., 0]
    for w in range(W):
        np.testing.assert_allclose(smooth[w].numpy(), expected, rtol=1e-9, atol=1e-15)
    # with a random walk, the smoother's last window is the filter's
    walk = ImuDenoiser(gyro_random_walk=1e-2, acc_random_walk=1e-1)
    f = filter_bias(walk, torch.from_numpy(lam), torch.from_numpy(eta), window_s=1.0)
    sm = filter_bias(walk, torch.from_numpy(lam), torch.from_numpy(eta), window_s=1.0, smooth=True)
    np.testing.assert_allclose(sm[-1].numpy(), f[-1].numpy(), rtol=1e-12)
    assert not np.allclose(sm[0].numpy(), f[0].numpy())


def test_a_bias_seen_at_rest_is_removed_from_the_motion_that_follows():
    """The causal filter carries a standstill's gyro bias into later windows; the window before the
    standstill is left alone, and padding and context never count as evidence."""
    rng = np.random.default_rng(5)
    b = np.array([0.02, -0.06, 0.04])
    M = 1000
    t = np.arange(M) / 200.0
    gyro = np.column_stack([0.3 * np.sin(2 * np.pi * 0.7 * t + k) for k in range(3)])
    gyro[250:450] = 0.0  # a standstill in the second window
    gyro = gyro + b
    acc = np.tile([0.0, 0.0, G], (M, 1)) + rng.normal(0, 0.5, (M, 3)) * (np.abs(gyro - b).sum(1, keepdims=True) > 0)
    model = _StillnessOracle().double().arm()
    g, a, _ = denoise_sequence(model, torch.from_numpy(gyro), torch.from_numpy(acc), window=200, context=20)
    corrected = g.detach().numpy()
    np.testing.assert_array_equal(corrected[:200], gyro[:200])  # before any rest: untouched
    np.testing.assert_allclose(corrected[400:] - (gyro[400:] - b), 0.0, atol=1e-5)  # carried on
    # at rest |f| = g exactly: no accelerometer bias to remove (to rounding of the rest-weighted mean)
    np.testing.assert_allclose(a.detach().numpy(), acc, rtol=0, atol=1e-9)
    per_window = denoise_sequence(model, torch.from_numpy(gyro), torch.from_numpy(acc), 200, 20, carry_bias=False)[0]
    np.testing.assert_array_equal(per_window[600:].detach().numpy(), gyro[600:])  # without the filter: nothing to see
    # a log that ends at rest: the replicated last sample is padding, not 100 more samples of evidence
    still = np.tile(b, (150, 1))
    g_end, _, _ = denoise_sequence(
        model, torch.from_numpy(still), torch.zeros(150, 3, dtype=torch.float64) + G, 200, 20
    )
    s2 = model.sample_var[0]
    n = 150  # every real sample (the replicated padding makes the first and last look still), no padding
    np.testing.assert_allclose(b - g_end[0].detach().numpy(), b * n / s2 / (1 / 0.05**2 + n / s2), rtol=1e-9)


def test_psds_stay_positive_and_bounded_and_corrections_bounded_for_any_weights():
    torch.manual_seed(1)
    model = ImuDenoiser(gyro_psd=1e-4, acc_psd=1e-2, max_log_ratio=3.0, correct_accel=True).arm()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 5.0)  # wild weights
    _, gyro, acc = _log(M=100)
    corr, var = model(torch.cat([gyro, acc], 1)[None] * 50)
    assert torch.isfinite(corr).all() and torch.isfinite(var).all()
    prior = torch.tensor([1e-4] * 3 + [1e-2] * 3)
    assert (var > 0).all()
    assert (var <= prior * np.exp(3.0) * 1.0001).all() and (var >= prior * np.exp(-3.0) * 0.9999).all()
    assert (corr[..., :3].abs() <= 0.2 + 1e-6).all() and (corr[..., 3:].abs() <= 2.0 + 1e-6).all()


@pytest.mark.slow
def test_gradients_reach_every_denoiser_parameter_from_the_deltas():
    """The authors ran their denoiser without gradients; here dR, dp, dv each reach it."""
    torch.manual_seed(2)
    # small: the mechanism, not the capacity, is tested; armed with rest weights above the dead zone
    model = ImuDenoiser(hidden=16, correct_accel=True).double().arm(rest_logit=3.0)
    t_ns, gyro, acc = _log(M=210, still=True)  # a standstill: the windows pass the evidence gates
    t_cam = t_ns[::10]
    targets = {"dR": lambda o: o.dR.sum(), "dp": lambda o: o.dp.sum(), "dv": lambda o: o.dv.sum()}
    for name, loss_fn in targets.items():
        model.zero_grad()
        g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
        out = preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:], scheme="midpoint")
        loss_fn(out).backward()
        last = model.rest_head[-1]
        assert last.weight.grad is not None and last.weight.grad.abs().sum() > 0, name
    # the covariance path reaches the variance head
    model.zero_grad()
    g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
    preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:], scheme="midpoint").cov.diagonal(
        dim1=1, dim2=2
    ).sum().backward()
    assert model.variance_head[-1].weight.grad.abs().sum() > 0
    # after one optimizer step (variance head no longer zero) every parameter gets a gradient
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    opt.step()
    model.zero_grad()
    g, a, var = denoise_sequence(model, gyro.double(), acc.double(), window=100, context=10)
    out = preintegrate(t_ns, g, a, t_cam, gyro_psd=var[:, :3], acc_psd=var[:, 3:], scheme="midpoint")
    (out.dR.sum() + out.dp.sum() + out.dv.sum() + out.cov.diagonal(dim1=1, dim2=2).sum()).backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


def test_windowing_covers_logs_of_any_length():
    model = ImuDenoiser(hidden=16).arm(rest_logit=3.0)
    for M in (1, 199, 200, 201, 1000):
        _, gyro, acc = _log(M=M)
        g, a, var = denoise_sequence(model, gyro, acc, window=200, context=5)
        assert g.shape == (M, 3) and a.shape == (M, 3) and var.shape == (M, 6)
        assert torch.isfinite(g).all() and torch.isfinite(var).all()


def test_shapes_are_checked():
    model = ImuDenoiser()
    with pytest.raises(ValueError, match="B, T, 6"):
        model(torch.zeros(2, 10, 3))
    with pytest.raises(ValueError, match="M, 3"):
        denoise_sequence(model, torch.zeros(10, 3), torch.zeros(9, 3))


# ------------------------------------------------------------------------------- shipped checkpoint
def _shipped() -> ImuDenoiser:
    from islam_gtsam.learning.checkpoint import load_checkpoint

    payload = load_checkpoint(SHIPPED, "imu_denoiser")
    model = ImuDenoiser(**payload["model_config"])
    model.load_state_dict(payload["state_dict"])
    return model.eval()


def test_shipped_denoiser_beats_raw_rotation_with_wide_biases_and_leaves_unbiased_motion_alone():
    """Fresh simulated logs (seeds never used in pretraining): with a large gyro bias and a rest, the
    1 s rotation error falls well below the raw IMU's; without bias, in motion, nothing gets worse."""
    from islam_gtsam.pretraining import imu as pi

    model = _shipped()
    settings = pi.DenoiserSettings(duration_s=20.0)
    wide = pi.BiasPrior("log_uniform", (2e-2, 8e-2), (5e-3, 0.2))
    logs = pi.simulate(np.random.default_rng(2718), 2, settings, bias=wide)
    assert all((np.abs(lg.gyro_clean).sum(1) < 1e-9).mean() > 0.05 for lg in logs)  # each log stops
    m = pi.evaluate(model, logs, settings)["interval_1s"]
    # (the seconds before a log's first standstill keep their raw error: the filter is causal)
    assert m["denoised"]["rotation_deg"] < 0.7 * m["raw"]["rotation_deg"], m
    for q in ("velocity_m_s", "position_m"):
        assert m["denoised"][q] <= 1.01 * m["raw"][q], (q, m)
    moving = pi.simulate(
        np.random.default_rng(3141), 2, settings, bias=pi.BiasPrior("gaussian", (0, 0), (0, 0)), rest_fraction=0.0
    )
    m = pi.evaluate(model, moving, settings)
    for span in m:
        for q in ("rotation_deg", "velocity_m_s", "position_m"):
            assert m[span]["denoised"][q] <= 1.01 * m[span]["raw"][q], (span, q, m[span])


@pytest.mark.data
@pytest.mark.slow
def test_shipped_denoiser_improves_one_second_predictions_on_real_euroc_v102(real_data):
    """Real ADIS16448 log (V1_02, 40 s: 0.5 s on the ground, then flight): 1 s predictions from the
    ground-truth state, raw vs denoised vs the ground truth's own bias estimate."""
    from islam_gtsam.pretraining import imu as pi

    root = real_data("euroc/V1_02_medium_40s/mav0")
    imu = np.loadtxt(root / "imu0" / "data.csv", delimiter=",", comments="#")
    gt = np.loadtxt(root / "gt0" / "data.csv", delimiter=",", comments="#")
    t_ns = imu[:, 0].astype(np.int64)
    runs = {
        name: pi.real_log_predictions(model, t_ns, imu[:, 1:4], imu[:, 4:7], gt, use_gt_bias=oracle)
        for name, model, oracle in (("raw", None, False), ("denoised", _shipped(), False), ("gt_bias", None, True))
    }
    raw, den, ref = runs["raw"], runs["denoised"], runs["gt_bias"]
    assert raw["count"] > 1000
    # the gyro bias (0.078 rad/s) is learned at the standstill and carried through the flight
    assert den["rotation_deg_rms"] < 0.1 * raw["rotation_deg_rms"], runs
    assert den["rotation_deg_rms"] < 2.0 * ref["rotation_deg_rms"], runs
    for q in ("velocity_m_s_rms", "position_m_rms"):
        assert den[q] < raw[q], (q, runs)
