"""IMU denoiser: a learned rest detector (dilated 1-D convolutions, bidirectional GRU, MLP heads) feeding a
bias filter, plus learned white-noise PSDs.

Input: a window of raw IMU samples [B, T, 6] = [gyro (rad/s), accel (m/s^2)] of the body frame.
Output: additive corrections [B, T, 6] (corrected = raw + correction, [gyro, accel] order) and a
diagonal, positive white-noise PSD [B, T, 6] ((rad/s)^2/Hz, (m/s^2)^2/Hz: a density squared,
gtsam's gyroscopeCovariance unit and the input of preintegration.py).

Why not per-sample corrections (AirIMU): what an IMU window reveals about its errors is the
bias, and only where the platform does not rotate (the gyro reads its bias) or does not
accelerate (|f| = g, which fixes the accelerometer bias along f). In motion a constant bias looks
like motion, and a per-sample correction there can only inject motion-band errors (measured: a
per-sample model trained on rests made a moving log's IMU ATE 28 % worse; docs/pretraining.md).
So the network does what is observable, and a filter does the rest:

- per sample t the network gives a rest probability p_t for the gyro (not rotating) and for the
  accelerometer (not accelerating), trained against the simulator's truth, and a rest weight
  r_t = max(0, (p_t - tau) / (1 - tau)) with a dead zone below tau (`rest_threshold`);
- each weighted sample is a measurement of the bias under the rest hypothesis, with the per-sample
  white-noise variance s2 (the datasheet's psd x rate_hz, or the samples' own where they are
  noisier: `_window_gate`):
      gyro:   b_g = w_t                           (H = I)
      accel:  f_hat . b_a = |f_mean| - g          (H = f_hat^T, f_hat = f_mean / |f_mean|, f_mean the
                                                   rest-weighted mean specific force of the window)
  summed into an information matrix Lam = sum r_t H^T H / s2 and vector eta = sum r_t H^T z / s2;
- the bias posterior N(m, P) from the prior N(0, diag(bias_sigma^2)) is a Kalman (information)
  update, and the correction is -m, constant over the window: it cannot add noise in the motion
  band, and where nothing is at rest it is exactly the prior mean, zero.

`ImuDenoiser.forward` treats every window on its own (training). `denoise_sequence` runs the
same evidence through a causal Kalman filter across the windows of a log (bias random walk as
process noise): a bias seen at a standstill keeps correcting the motion that follows, which is
what a VIO's static initialization does, but learned and continuous.

A learned constant `bias_offset` (zero after pretraining) is added to the estimate: the handle that
imperative learning has on a bias only the fused VO + IMU problem can see.

An untrained model is exactly the identity (the rest weights carry a gain buffer that is 0 until
pretraining arms it, `arm()`); the
variance head's last layer is zero-weighted with its bias set so that an untrained model returns
the prior PSDs, and a bounded log-scale (`max_log_ratio`) keeps every PSD within exp(+-max_log_ratio)
of that prior, so a network can never output zero, negative or exploding covariances.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from islam_gtsam.config import ImuConfig
from islam_gtsam.data.sequence import GRAVITY_M_S2

# inputs are compressed with fixed, physically meaningful scales (no learned statistics), so one model
# serves sequences whose gravity direction in the body frame differs: asinh(gyro / 0.01 rad/s) keeps a
# 1e-3 .. 1e-1 rad/s bias and the 2.4e-3 rad/s white noise of one ADIS16448 sample in the near-linear
# range while a 3 rad/s turn stays a bounded input (~6.4); accel / 1 m/s^2; and the deviation of |f|
# from g, asinh((|f| - g) / 0.05 m/s^2), the quantity that tells a non-accelerating sample.
GYRO_SCALE_RAD_S = 0.01
ACCEL_SCALE_M_S2 = 1.0
NORM_SCALE_M_S2 = 0.05


class ImuDenoiser(nn.Module):
    """[B, T, 6] raw IMU -> (correction [B, T, 6], noise PSD [B, T, 6]).

    Args:
        gyro_psd, acc_psd: white-noise PSDs ((rad/s)^2/Hz, (m/s^2)^2/Hz): the variance head's prior and
            the per-sample measurement noise of the bias filter (defaults: frontend.imu's densities squared,
            EuRoC's ADIS16448).
        hidden: channels of the encoder and of each direction of the GRU.
        kernel: temporal kernel of the convolutions (odd; 'same' padding keeps T).
        max_correction: the bias estimate is clamped to +- this (gyro rad/s; accel 10x this, m/s^2).
        max_log_ratio: bound of the learned log-PSD offset.
        gyro_scale, accel_scale, norm_scale: fixed input compression (module constants above).
        gyro_bias_sigma, acc_bias_sigma: prior sigma of the bias per axis (rad/s, m/s^2). The accelerometer's
            is deliberately tight: rests determine its component along gravity to ~2e-3 m/s^2, but the
            components across it only through the small tilt differences between rests, 1 / sin(tilt)
            amplified noise and random walk (measured: 0.1 m/s^2 errors with a 0.2 prior and perfect
            rest labels); a tight prior keeps those at zero and leaves the well-seen one free.
        gyro_random_walk, acc_random_walk: bias random walk densities (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)),
            the filter's process noise between windows.
        rate_hz: IMU rate the model assumes (per-sample variance = psd x rate_hz; window length in s).
        rest_threshold, acc_rest_threshold: gyro / accelerometer rest probabilities below these give
            exactly zero weight (module doc). Not learned: chosen on validation logs (docs/pretraining.md);
            the accelerometer's is stricter, since a false rest there costs more (measured).
        correct_accel: whether the accelerometer bias is corrected at all. The |f| = g hypothesis is
            the fragile one on a real, vibrating drone (vibration alone raises the mean |f| by
            ~sigma^2 / g, and the accelerometer detector fired in flight): measured on EuRoC V1_02,
            1 s velocity predictions, raw 0.44 m/s; with the window gates below gyro-only 0.136,
            gyro + accel 0.134; before the gates gyro + accel 0.141, and 1.12 with a 0.2 m/s^2
            accelerometer prior (docs/pretraining.md). Switch it off to correct the gyro only.
        min_rest_samples, max_rest_spread: a window's evidence counts only if its rest weights add up
            to a standstill (full weight from 2 x min_rest_samples, none below min_rest_samples) and
            its rest samples agree (their spread at most max_rest_spread x one sample's datasheet
            noise): the filter carries a bias for the rest of the log, so one burst of false rests
            in motion must not count (measured: 13 samples in a turn put 2 deg/s of error into a
            moving log's remaining 40 s).
        rest_consistency, rest_block: the test for an IMU noisier than its datasheet (a drone's rotors,
            a car's engine): the means of rest_block-sample blocks scatter at most rest_consistency x
            what the samples' own measured white noise predicts (`_window_gate`).
    All arguments are stored in `config`, so a checkpoint's model_config rebuilds the model.
    """

    def __init__(
        self,
        gyro_psd: float = ImuConfig.gyro_noise_density**2,
        acc_psd: float = ImuConfig.accel_noise_density**2,
        hidden: int = 48,
        kernel: int = 7,
        max_correction: float = 0.2,
        max_log_ratio: float = 4.0,
        gyro_scale: float = GYRO_SCALE_RAD_S,
        accel_scale: float = ACCEL_SCALE_M_S2,
        norm_scale: float = NORM_SCALE_M_S2,
        gyro_bias_sigma: float = 0.05,
        acc_bias_sigma: float = 0.02,
        gyro_random_walk: float = 1.9393e-5,
        acc_random_walk: float = 3.0e-3,
        rate_hz: float = 200.0,
        rest_threshold: float = 0.7,
        acc_rest_threshold: float = 0.9,
        correct_accel: bool = True,
        min_rest_samples: int = 40,
        max_rest_spread: float = 4.0,
        rest_consistency: float = 2.0,
        rest_block: int = 20,
    ):
        super().__init__()
        if kernel % 2 == 0:
            raise ValueError("kernel must be odd")
        if not (gyro_psd > 0 and acc_psd > 0):
            raise ValueError("prior PSDs must be positive")
        if not (gyro_scale > 0 and accel_scale > 0 and norm_scale > 0):
            raise ValueError("input scales must be positive")
        if not (gyro_bias_sigma > 0 and acc_bias_sigma > 0 and rate_hz > 0 and max_correction > 0):
            raise ValueError("bias sigmas, rate_hz and max_correction must be positive")
        if not (0.0 <= rest_threshold < 1.0 and 0.0 <= acc_rest_threshold < 1.0):
            raise ValueError("rest thresholds must be in [0, 1)")
        if gyro_random_walk < 0 or acc_random_walk < 0:
            raise ValueError("random walk densities must be non-negative")
        pad = kernel // 2
        # dilations 1, 4, 16: a +-0.3 s view at 200 Hz, so that "constant up to white noise" (rest) is
        # seen where one sample's change of a slow motion (~1e-3 rad/s) is below the noise (2.4e-3)
        self.encoder = nn.Sequential(
            nn.Conv1d(7, hidden, kernel, padding=pad),
            nn.GELU(),
            nn.Conv1d(hidden, hidden, kernel, padding=4 * pad, dilation=4),
            nn.GELU(),
            nn.Conv1d(hidden, hidden, kernel, padding=16 * pad, dilation=16),
            nn.GELU(),
        )
        # bidirectional: whether a sample is at rest depends on what follows it as much as on what precedes it
        self.gru = nn.GRU(hidden, hidden, batch_first=True, bidirectional=True)
        self.rest_head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 2))
        self.variance_head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 6))
        # gain of the rest weights [gyro, accel]: 0 (a fresh model) switches the bias filter off, so an
        # untrained model is exactly the identity; pretraining arms it (1). A buffer, not a parameter:
        # a gradient step can never switch a trained detector off or on.
        self.register_buffer("rest_gain", torch.zeros(2))
        # a learned constant added to the filter's bias estimate ([gyro, accel], rad/s, m/s^2), 0 after
        # pretraining (nothing there gives it a gradient): the handle imperative learning has on biases
        # that only the fused VO + IMU problem can see, in motion
        self.bias_offset = nn.Parameter(torch.zeros(6))
        self.max_log_ratio = float(max_log_ratio)
        prior = torch.tensor([gyro_psd] * 3 + [acc_psd] * 3, dtype=torch.float64)
        self.register_buffer("log_prior_psd", prior.log().float())
        self.input_scale = (float(gyro_scale), float(accel_scale), float(norm_scale))
        self.bias_sigma = (float(gyro_bias_sigma), float(acc_bias_sigma))
        self.random_walk = (float(gyro_random_walk), float(acc_random_walk))
        self.sample_var = (float(gyro_psd) * rate_hz, float(acc_psd) * rate_hz)  # one sample, (unit)^2
        self.bound = (float(max_correction), 10.0 * float(max_correction))
        self.rate_hz = float(rate_hz)
        self.rest_threshold = (float(rest_threshold), float(acc_rest_threshold))
        self.correct_accel = bool(correct_accel)
        if min_rest_samples < 1 or max_rest_spread <= 0:
            raise ValueError("min_rest_samples must be >= 1 and max_rest_spread > 0")
        self.min_rest_samples = int(min_rest_samples)
        self.max_rest_spread = float(max_rest_spread)
        if rest_consistency < 1.0:
            raise ValueError("rest_consistency must be >= 1 (a ratio of variances)")
        self.rest_consistency = float(rest_consistency)
        if rest_block < 2:
            raise ValueError("rest_block must be >= 2 samples")
        self.rest_block = int(rest_block)
        self.config = {
            "gyro_psd": gyro_psd,
            "acc_psd": acc_psd,
            "hidden": hidden,
            "kernel": kernel,
            "max_correction": max_correction,
            "max_log_ratio": max_log_ratio,
            "gyro_scale": float(gyro_scale),
            "accel_scale": float(accel_scale),
            "norm_scale": float(norm_scale),
            "gyro_bias_sigma": float(gyro_bias_sigma),
            "acc_bias_sigma": float(acc_bias_sigma),
            "gyro_random_walk": float(gyro_random_walk),
            "acc_random_walk": float(acc_random_walk),
            "rate_hz": float(rate_hz),
            "rest_threshold": float(rest_threshold),
            "acc_rest_threshold": float(acc_rest_threshold),
            "correct_accel": bool(correct_accel),
            "min_rest_samples": int(min_rest_samples),
            "max_rest_spread": float(max_rest_spread),
            "rest_consistency": float(rest_consistency),
            "rest_block": int(rest_block),
        }
        nn.init.zeros_(self.variance_head[-1].weight)
        nn.init.zeros_(self.variance_head[-1].bias)

    def arm(self, rest_logit: float = -6.0) -> "ImuDenoiser":
        """Switch the bias filter on (rest gain 1) with rest weights sigmoid(rest_logit) to start from:
        the starting point of pretraining (a fresh model is the identity)."""
        with torch.no_grad():
            self.rest_gain.fill_(1.0)
            self.rest_head[-1].bias.fill_(rest_logit)
        return self

    # ------------------------------------------------------------------------------------ network
    def _features(self, imu: torch.Tensor) -> torch.Tensor:
        """[B, T, 6] -> [B, T, 7]: asinh(gyro / s_g), accel / s_a, asinh((|f| - g) / s_n)."""
        s_g, s_a, s_n = self.input_scale
        dev = imu[..., 3:].norm(dim=-1, keepdim=True) - GRAVITY_M_S2
        return torch.cat([torch.asinh(imu[..., :3] / s_g), imu[..., 3:] / s_a, torch.asinh(dev / s_n)], -1)

    def rest_logits_and_psd(self, imu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest logits [B, T, 2] ([not rotating, not accelerating]) and noise PSD [B, T, 6] of raw imu [B, T, 6]."""
        if imu.ndim != 3 or imu.shape[-1] != 6:
            raise ValueError(f"imu must be [B, T, 6] ([gyro, accel]), got {tuple(imu.shape)}")
        x = self.encoder(self._features(imu).transpose(1, 2)).transpose(1, 2)  # [B, T, hidden]
        h, _ = self.gru(x)
        # the variance head reads the features without shaping them: its NLL is dominated by the residual
        # bias of windows without rest (hundreds of sigmas) and would drown the rest detector's gradient
        log_ratio = self.max_log_ratio * torch.tanh(self.variance_head(h.detach()) / self.max_log_ratio)
        psd = torch.exp(self.log_prior_psd.to(imu.dtype) + log_ratio)
        return self.rest_head(h), psd

    def evidence(
        self, imu: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bias information of each window under the learned rest weights.

        Args:
            imu: [B, T, 6] raw; mask: [B, T] bool, samples that may count as evidence (None = all).
        Returns:
            (Lam [B, 2, 3, 3], eta [B, 2, 3]) float64 in [gyro, accel] blocks (module doc),
            rest logits [B, T, 2], noise PSD [B, T, 6].
        """
        logits, psd = self.rest_logits_and_psd(imu)
        # dead zone: one sample at rest is worth 1 / s2 ~ 1.7e5 (rad/s)^-2 of gyro bias information
        # against a prior of 400, so even a 1 % weight on every sample of a moving window would
        # override the prior with the mean turn rate; below the threshold a sample counts not at all
        tau = logits.new_tensor(self.rest_threshold)
        r = ((torch.sigmoid(logits) - tau) / (1.0 - tau)).clamp_min(0.0) * self.rest_gain.to(logits.dtype)
        if not self.correct_accel:
            r = r * r.new_tensor([1.0, 0.0])
        if mask is not None:
            r = r * mask[..., None].to(r.dtype)
        r = r.double()
        gyro, acc = imu[..., :3].double(), imu[..., 3:].double()
        norm_dev = acc.norm(dim=-1, keepdim=True) - GRAVITY_M_S2
        gate, s2 = self._window_gate(r, gyro, norm_dev)  # [B, 2] each, no gradient
        r = r * gate[:, None, :]
        n = r.sum(1)  # [B, 2] rest samples that count
        eye = torch.eye(3, dtype=torch.float64, device=imu.device)
        lam_g = (n[:, 0] / s2[:, 0])[:, None, None] * eye
        eta_g = (r[..., :1] * gyro).sum(1) / s2[:, :1]
        # |f| = g on the rest-weighted MEAN specific force: the mean of |f_t| is raised by vibration
        # (by ~ sigma_perp^2 / 2g: 0.04 m/s^2 on a real EuRoC drone with its rotors on), the norm of
        # the mean is not; on a quiet IMU the two agree to sigma^2 / 2g (~4e-5 m/s^2)
        f_mean = (r[..., 1:] * acc).sum(1) / n[:, 1:].clamp_min(1e-12)
        f_norm = f_mean.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        f_hat = f_mean / f_norm
        w_a = (n[:, 1] / s2[:, 1])[:, None]
        lam_a = w_a[..., None] * f_hat[:, :, None] * f_hat[:, None, :]
        eta_a = w_a * f_hat * (f_norm - GRAVITY_M_S2)
        return torch.stack([lam_g, lam_a], 1), torch.stack([eta_g, eta_a], 1), logits, psd

    @torch.no_grad()
    def _window_gate(
        self, r: torch.Tensor, gyro: torch.Tensor, norm_dev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per window [B, 2] ([gyro, accel]): the weight of its evidence, and the per-sample noise variance
        the evidence is weighted with. A gate, not a learned quantity: no gradient flows through it.

        r: [B, T, 2] rest weights; gyro [B, T, 3]; norm_dev [B, T, 1] = |f| - g.

        The evidence counts if the rest weights add up to a standstill (full weight from
        2 x min_rest_samples, none below min_rest_samples) and the rest samples are consistent with
        a constant signal plus noise, by either of two tests:
        - quiet IMU: their spread around their mean is at most max_rest_spread^2 x the datasheet
          variance of one sample;
        - noisy IMU: the means of consecutive blocks of `rest_block` samples scatter at most
          rest_consistency x what the samples' own white noise predicts for them. That noise is
          measured from successive differences (E|x_t - x_t-1|^2 / 2, von Neumann), which a slow motion
          barely raises. Why: a drone at rest with its rotors spinning reads 5-25x the datasheet noise
          (EuRoC V1_01: gyro up to 0.08 rad/s, accel 0.6 m/s^2 per sample against 2.4e-3 and 2.8e-2),
          partly coloured, and the quiet test rejects every such window, so the bias filter never
          engaged on that real log; averaging over a block (0.1 s) removes the rotor band, and what
          remains of the block means is motion.
        The noise variance that weights the evidence is the measured one, never below the datasheet's,
        so a vibrating standstill gives honest (smaller) information.
        """
        n = r.sum(1)  # [B, 2]
        enough = ((n - self.min_rest_samples) / self.min_rest_samples).clamp(0.0, 1.0)
        datasheet = torch.tensor(self.sample_var, dtype=r.dtype, device=r.device)
        L = self.rest_block
        nb = r.shape[1] // L
        quiet, consistent, white = [], [], []
        for k, h in ((0, gyro), (1, norm_dev)):
            w = r[..., k : k + 1]
            dims = h.shape[-1]
            mean = (w * h).sum(1, keepdim=True) / n[:, None, k : k + 1].clamp_min(1e-12)
            spread = (w * (h - mean) ** 2).sum((1, 2)) / (dims * n[:, k].clamp_min(1e-12))
            quiet.append(spread <= datasheet[k] * self.max_rest_spread**2)
            pair = w[:, 1:] * w[:, :-1]  # both samples of a difference at rest
            hf = (pair * (h[:, 1:] - h[:, :-1]) ** 2).sum((1, 2)) / (2.0 * dims * pair.sum((1, 2)).clamp_min(1e-12))
            white.append(hf)
            if nb >= 2:
                wb, hb = w[:, : nb * L].reshape(-1, nb, L, 1), h[:, : nb * L].reshape(-1, nb, L, dims)
                sb = wb.sum(2)  # [B, nb, 1] block weights
                mb = (wb * hb).sum(2) / sb.clamp_min(1e-12)
                unit_var = (wb * wb).sum(2) / sb.clamp_min(1e-12) ** 2  # var of a block mean per unit noise
                use = (sb > 0.5 * L).to(h.dtype)  # blocks mostly at rest
                z = use * (mb - mean) ** 2 / unit_var.clamp_min(1e-12)
                stat = z.sum((1, 2)) / (dims * use.sum((1, 2)).clamp_min(1e-12))
                consistent.append((use.sum((1, 2)) >= 2) & (stat <= self.rest_consistency * hf))
            else:
                consistent.append(torch.zeros_like(hf, dtype=torch.bool))
        ok = torch.stack(quiet, 1) | torch.stack(consistent, 1)
        s2 = torch.maximum(torch.stack(white, 1), datasheet)
        return enough * ok.to(enough.dtype), s2

    def prior_precision(self, device=None) -> torch.Tensor:
        """[2, 3, 3] float64: diag(1 / bias_sigma^2) of the gyro and accel blocks."""
        sig = torch.tensor(self.bias_sigma, dtype=torch.float64, device=device)
        return torch.eye(3, dtype=torch.float64, device=device) / sig[:, None, None] ** 2

    def offset(self) -> torch.Tensor:
        """[2, 3] float64 learned bias offset (gyro, accel blocks)."""
        return self.bias_offset.double().reshape(2, 3)

    def clamp_bias(self, bias: torch.Tensor) -> torch.Tensor:
        """[..., 2, 3] bias estimate clamped to +- (max_correction, 10 max_correction)."""
        bound = bias.new_tensor(self.bound)[:, None]
        return torch.maximum(torch.minimum(bias, bound), -bound)

    def forward(self, imu: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Each window on its own: correction = -(posterior bias mean), constant over the window."""
        lam, eta, _, psd = self.evidence(imu, mask)
        bias = torch.linalg.solve(self.prior_precision(imu.device) + lam, eta[..., None])[..., 0]
        correction = -self.clamp_bias(bias + self.offset()).reshape(-1, 1, 6).to(imu.dtype)
        return correction.expand(-1, imu.shape[1], -1), psd


def filter_bias(
    model: ImuDenoiser, lam: torch.Tensor, eta: torch.Tensor, window_s: float, smooth: bool = False
) -> torch.Tensor:
    """Kalman filter (or, with `smooth`, Rauch-Tung-Striebel smoother) of a constant-plus-random-walk
    bias over consecutive windows.

    Args:
        lam, eta: [W, 2, 3, 3], [W, 2, 3] float64 evidence of W consecutive windows (ImuDenoiser.evidence).
        window_s: window length (s); the process noise per window is random_walk^2 x window_s.
        smooth: False: causal, the estimate after each window (its own evidence included); True: every
            window's estimate from the evidence of the whole log (a standstill anywhere corrects the
            motion before it too; for batch use, where the whole log is at hand).
    Returns:
        [W, 2, 3] posterior bias mean of each window.
    """
    P_inv = model.prior_precision(lam.device)
    q = torch.tensor(model.random_walk, dtype=torch.float64, device=lam.device) ** 2 * window_s
    Q = torch.eye(3, dtype=torch.float64, device=lam.device) * q[:, None, None]
    m = torch.zeros(2, 3, dtype=torch.float64, device=lam.device)
    out, covs = [], []
    for w in range(lam.shape[0]):
        if w:
            P_inv = torch.linalg.inv(torch.linalg.inv(P_inv) + Q)  # predict: P += Q
        info = P_inv @ m[..., None]
        P_inv = P_inv + lam[w]
        m = torch.linalg.solve(P_inv, info + eta[w][..., None])[..., 0]
        out.append(m)
        covs.append(torch.linalg.inv(P_inv))
    if not smooth:
        return torch.stack(out, 0)
    smoothed = [out[-1]]
    for w in range(lam.shape[0] - 2, -1, -1):
        gain = covs[w] @ torch.linalg.inv(covs[w] + Q)  # P_w (P_w + Q)^-1; the prediction of w + 1 is m_w
        smoothed.append(out[w] + (gain @ (smoothed[-1] - out[w])[..., None])[..., 0])
    return torch.stack(smoothed[::-1], 0)


def sequence_windows(
    raw: torch.Tensor, window: int, context: int, sample_mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The windows `denoise_sequence` runs the network on: ([W, window + context, 6] samples, [W, window +
    context] bool evidence mask) of raw [M, 6]; padding and context samples never count as evidence, nor
    do the samples where `sample_mask` [M] (bool, None = all) is False (e.g. where the VO says the body
    moves: ImuFrontend.set_vo_motion)."""
    M = raw.shape[0]
    n_win = math.ceil(M / window)
    total = n_win * window
    # pad: context replicated from the first sample at the start, the last sample at the end
    padded = torch.cat([raw[:1].expand(context, 6), raw, raw[-1:].expand(total - M, 6)], 0)
    starts = torch.arange(n_win, device=raw.device) * window
    idx = starts[:, None] + torch.arange(window + context, device=raw.device)[None]  # [n_win, window+context]
    real = (idx >= context) & (idx < context + M)
    evidence_mask = real & (torch.arange(window + context, device=raw.device)[None] >= context)
    if sample_mask is not None:
        if tuple(sample_mask.shape) != (M,):
            raise ValueError(f"sample_mask must be [{M}], got {tuple(sample_mask.shape)}")
        allowed = torch.cat(
            [
                torch.zeros(context, dtype=torch.bool, device=raw.device),
                sample_mask.to(device=raw.device, dtype=torch.bool),
                torch.zeros(total - M, dtype=torch.bool, device=raw.device),
            ]
        )
        evidence_mask = evidence_mask & allowed[idx]
    return padded[idx], evidence_mask


def denoise_sequence(
    model: ImuDenoiser,
    gyro_rad_s: torch.Tensor,
    accel_m_s2: torch.Tensor,
    window: int = 200,
    context: int = 0,
    carry_bias: bool = True,
    smooth: bool = False,
    evidence=None,
    sample_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run the denoiser over a whole log in windows, batched, keeping gradients.

    The log is cut into windows of `window` samples; each window also sees `context` samples
    before it (discarded from the output) so the GRU is warmed up at window starts. Padding (before
    the first and after the last sample) and context samples never count as evidence.
    With carry_bias (default) the bias evidence is filtered causally across windows (filter_bias);
    without it every window is corrected from its own evidence only. `smooth` (with carry_bias)
    uses the whole log's evidence for every window (filter_bias).

    Args:
        gyro_rad_s, accel_m_s2: [M, 3].
        evidence: optional (lam [W, 2, 3, 3], eta [W, 2, 3], psd [W, window + context, 6]) of the
            windows of `sequence_windows`, used instead of running the network (e.g. leaves of a
            batchwise vector-Jacobian product, frontend/cached.py).
        sample_mask: [M] bool, samples that may count as rest evidence (None = all; `sequence_windows`).
    Returns:
        (gyro corrected [M, 3], accel corrected [M, 3], noise PSD [M, 6] in [gyro, accel] order).
    """
    if gyro_rad_s.shape != accel_m_s2.shape or gyro_rad_s.ndim != 2 or gyro_rad_s.shape[1] != 3:
        raise ValueError(
            f"gyro and accel must both be [M, 3], got {tuple(gyro_rad_s.shape)}, {tuple(accel_m_s2.shape)}"
        )
    if window < 1 or context < 0:
        raise ValueError("window must be >= 1 and context >= 0")
    raw = torch.cat([gyro_rad_s, accel_m_s2], 1)
    M = raw.shape[0]
    n_win = math.ceil(M / window)
    total = n_win * window
    if evidence is None:
        lam, eta, _, psd = model.evidence(*sequence_windows(raw, window, context, sample_mask))
    else:
        lam, eta, psd = evidence
    if carry_bias:
        bias = filter_bias(model, lam, eta, window / model.rate_hz, smooth=smooth)
    else:
        bias = torch.linalg.solve(model.prior_precision(raw.device) + lam, eta[..., None])[..., 0]
    corr = (
        -model.clamp_bias(bias + model.offset())
        .reshape(n_win, 1, 6)
        .to(raw.dtype)
        .expand(-1, window, -1)
        .reshape(total, 6)[:M]
    )
    psd = psd[:, context:].reshape(total, 6)[:M]
    corrected = raw + corr
    return corrected[:, :3], corrected[:, 3:], psd
