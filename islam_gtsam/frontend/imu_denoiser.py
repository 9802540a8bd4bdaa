"""AirIMU-style IMU denoiser: 1-D convolution encoder, GRU, MLP heads.

Input: a window of raw IMU samples [B, T, 6] = [gyro (rad/s), accel (m/s^2)] of the body frame.
Output per sample: additive corrections [B, T, 6] (corrected = raw + correction, in the same
[gyro, accel] order; a constant correction is minus a bias) and a diagonal, positive white-noise
PSD [B, T, 6] ((rad/s)^2/Hz, (m/s^2)^2/Hz: a density squared, gtsam's gyroscopeCovariance unit and
the input of preintegration.py) for the preintegration covariance.

The correction head's last layer is zero-initialized, so an untrained model returns the raw
measurements exactly; the variance head's last layer is zero-weighted with its bias set so that
an untrained model returns the prior PSDs (the sensor's datasheet noise), and a bounded
log-scale (`max_log_ratio`) keeps every PSD within a factor exp(+-max_log_ratio) of that
prior, so a network can never output zero, negative or exploding covariances.
"""

from __future__ import annotations

import math

import torch
from torch import nn

# inputs are normalized with fixed, physically meaningful scales (not learned statistics), so one
# model serves sequences whose gravity direction in the body frame differs. The scales are those of
# what the network must see, the biases: a MEMS gyro's turn-on bias is ~0.01-0.05 rad/s, so 0.02
# rad/s makes a typical gyro bias an O(1) input (at 1 rad/s it was a 0.02 input, and the model
# learned no correction within the pretraining budget; docs/pretraining.md), and 1 m/s^2 keeps an
# accelerometer bias of ~0.1 m/s^2 a visible 0.1 next to gravity's 9.81.
GYRO_SCALE_RAD_S = 0.02
ACCEL_SCALE_M_S2 = 1.0


class ImuDenoiser(nn.Module):
    """[B, T, 6] raw IMU -> (correction [B, T, 6], noise PSD [B, T, 6]).

    Args:
        gyro_psd, acc_psd: prior PSDs ((rad/s)^2/Hz, (m/s^2)^2/Hz) of the untrained model
            (defaults: EuRoC's ADIS16448 densities squared).
        hidden: channels of the encoder and the GRU.
        kernel: temporal kernel of the convolutions (odd; 'same' padding keeps T).
        max_correction: corrections are bounded by tanh to +- this (gyro rad/s, accel m/s^2 x 10).
        max_log_ratio: bound of the learned log-PSD offset.
        gyro_scale, accel_scale: fixed input normalization (rad/s, m/s^2), the network sees
            [gyro / gyro_scale, accel / accel_scale]; stored in `config`, so a checkpoint's
            model_config rebuilds the scales it was trained with.
    """

    def __init__(self, gyro_psd: float = 1.6968e-4**2, acc_psd: float = 2.0e-3**2,
                 hidden: int = 64, kernel: int = 7, max_correction: float = 0.1,
                 max_log_ratio: float = 4.0, gyro_scale: float = GYRO_SCALE_RAD_S,
                 accel_scale: float = ACCEL_SCALE_M_S2):
        super().__init__()
        if kernel % 2 == 0:
            raise ValueError("kernel must be odd")
        pad = kernel // 2
        self.encoder = nn.Sequential(
            nn.Conv1d(6, hidden, kernel, padding=pad), nn.GELU(),
            nn.Conv1d(hidden, hidden, kernel, padding=pad), nn.GELU(),
        )
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.correction_head = nn.Sequential(nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 6))
        self.variance_head = nn.Sequential(nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 6))
        self.max_correction = float(max_correction)
        self.max_log_ratio = float(max_log_ratio)
        prior = torch.tensor([gyro_psd] * 3 + [acc_psd] * 3, dtype=torch.float64)
        if not bool((prior > 0).all()):
            raise ValueError("prior PSDs must be positive")
        self.register_buffer("log_prior_psd", prior.log().float())
        if not (gyro_scale > 0 and accel_scale > 0):
            raise ValueError("input scales must be positive")
        self.input_scale = (float(gyro_scale),) * 3 + (float(accel_scale),) * 3
        # accel corrections are allowed 10x the gyro bound (m/s^2 vs rad/s magnitudes of biases)
        self.register_buffer("correction_bound", torch.tensor([1.0] * 3 + [10.0] * 3) * self.max_correction)
        self.config = {"gyro_psd": gyro_psd, "acc_psd": acc_psd, "hidden": hidden, "kernel": kernel,
                       "max_correction": max_correction, "max_log_ratio": max_log_ratio,
                       "gyro_scale": float(gyro_scale), "accel_scale": float(accel_scale)}
        nn.init.zeros_(self.correction_head[-1].weight)
        nn.init.zeros_(self.correction_head[-1].bias)
        nn.init.zeros_(self.variance_head[-1].weight)
        nn.init.zeros_(self.variance_head[-1].bias)

    def forward(self, imu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if imu.ndim != 3 or imu.shape[-1] != 6:
            raise ValueError(f"imu must be [B, T, 6] ([gyro, accel]), got {tuple(imu.shape)}")
        scale = imu.new_tensor(self.input_scale)
        x = self.encoder((imu / scale).transpose(1, 2)).transpose(1, 2)  # [B, T, hidden]
        h, _ = self.gru(x)
        # tanh(0) = 0: zero last layer -> zero correction, i.e. the identity
        correction = torch.tanh(self.correction_head(h)) * self.correction_bound.to(imu.dtype)
        log_ratio = self.max_log_ratio * torch.tanh(self.variance_head(h) / self.max_log_ratio)
        psd = torch.exp(self.log_prior_psd.to(imu.dtype) + log_ratio)
        return correction, psd


def denoise_sequence(model: ImuDenoiser, gyro_rad_s: torch.Tensor, accel_m_s2: torch.Tensor,
                     window: int = 200, context: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run the denoiser over a whole log in windows, batched, keeping gradients.

    The log is cut into windows of `window` samples; each window also sees `context` samples
    before it (discarded from the output) so the GRU is warmed up at window starts.

    Args:
        gyro_rad_s, accel_m_s2: [M, 3].
    Returns:
        (gyro corrected [M, 3], accel corrected [M, 3], noise PSD [M, 6] in [gyro, accel] order).
    """
    if gyro_rad_s.shape != accel_m_s2.shape or gyro_rad_s.ndim != 2 or gyro_rad_s.shape[1] != 3:
        raise ValueError(f"gyro and accel must both be [M, 3], got {tuple(gyro_rad_s.shape)}, {tuple(accel_m_s2.shape)}")
    if window < 1 or context < 0:
        raise ValueError("window must be >= 1 and context >= 0")
    raw = torch.cat([gyro_rad_s, accel_m_s2], 1)
    M = raw.shape[0]
    n_win = math.ceil(M / window)
    total = n_win * window
    # pad: context replicated from the first sample at the start, the last sample at the end
    padded = torch.cat([raw[:1].expand(context, 6), raw, raw[-1:].expand(total - M, 6)], 0)
    starts = torch.arange(n_win, device=raw.device) * window
    idx = starts[:, None] + torch.arange(window + context, device=raw.device)[None]  # [n_win, window+context]
    batch = padded[idx]
    corr, var = model(batch)
    corr = corr[:, context:].reshape(total, 6)[:M]
    var = var[:, context:].reshape(total, 6)[:M]
    corrected = raw + corr
    return corrected[:, :3], corrected[:, 3:], var
