"""Pretraining of the IMU denoiser on simulated IMU with known clean signals and biases.

Trajectories are procedural (the room flight and street drive of sim/profiles.py, re-timed so
the platform also stands still now and then: a hand-held rig put down, a drone on its pad, a car
at a light), never a recorded ground truth. The clean IMU comes from the sampled poses:
    gyro_k  = Log(R_k^T R_k+1) / dt                 (the rate that Euler-integrates to R_k+1)
    accel_k = R_k^T ((p_k+2 - 2 p_k+1 + p_k) / dt^2 - g)
and the measurement adds the sim/imu_sim.py error model: white noise and bias random walk (EuRoC's
ADIS16448 densities) on a turn-on bias.

Sensor errors are drawn afresh for every training window (`_batch`): bias magnitudes log-uniform
over two decades (`BiasPrior`, gyro 1e-3 .. 1e-1 rad/s, accel 3e-3 .. 0.3 m/s^2) with a share of
exactly bias-free windows, white noise scaled log-uniformly (0.5 .. 3x the datasheet, real
vibrating platforms are noisier) with a share of noise-free windows. One Gaussian sigma trains a
model for one regime only; a wide, heavy-tailed prior and clean windows teach it both to remove a
large bias and to leave an unbiased IMU alone.

The denoiser (frontend/imu_denoiser.py) estimates the bias from learned rest weights. It is trained
on windows of `context + window` samples, as `denoise_sequence` feeds it, with
  - the squared error of its bias estimate, normalized per window by the scale its bias was drawn
    with (plus a floor): a 1e-3 rad/s error is as bad on a 1e-3 rad/s bias as 0.1 on 0.1, and on a
    bias-free window any correction costs (what keeps the model from hurting a good IMU);
  - a binary cross-entropy of the rest logits against the truth (a gyro sample is at rest when the
    clean rate is below 1e-4 rad/s, an accelerometer sample when | |f| - g | < 1e-3 m/s^2);
  - a Gaussian NLL of the corrected signal's camera-interval means (`segment` samples) under the
    learned PSDs, so the covariances describe what preintegration integrates.

`evaluate` measures the preintegration error per camera interval and over 1 s against the raw IMU
and the true-bias oracle on held-out logs; `evaluate_regimes` does so for several bias regimes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from islam_gtsam.data.sequence import GRAVITY_M_S2
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence
from islam_gtsam.frontend.preintegration import preintegrate
from islam_gtsam.frontend.torch_lie import so3_log
from islam_gtsam.geometry.lie import make_se3, quat_wxyz_to_rotmat
from islam_gtsam.geometry.lie import so3_log as lie_so3_log
from islam_gtsam.learning import distributed
from islam_gtsam.pretraining.steps import train_steps, warmup_cosine
from islam_gtsam.sim.imu_sim import ImuNoise
from islam_gtsam.sim.profiles import body_rotations, camera_preset

log = logging.getLogger(__name__)

IMU_RATE_HZ = 200.0
GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class BiasPrior:
    """How turn-on biases are drawn, per axis.

    kind 'gaussian': N(0, gyro^2), N(0, acc^2) with gyro / acc the sigmas (gyro_range[1], acc_range[1]).
    kind 'log_uniform': random sign times a magnitude log-uniform on gyro_range / acc_range.
    zero_fraction: share of draws with no bias at all (both sensors).
    """

    kind: str = "log_uniform"
    gyro_range: tuple[float, float] = (1e-3, 1e-1)  # rad/s
    acc_range: tuple[float, float] = (3e-3, 0.3)  # m/s^2
    zero_fraction: float = 0.0

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """[n, 6] biases ([gyro, accel])."""
        lo = np.array([self.gyro_range[0]] * 3 + [self.acc_range[0]] * 3)
        hi = np.array([self.gyro_range[1]] * 3 + [self.acc_range[1]] * 3)
        if self.kind == "gaussian":
            b = rng.standard_normal((n, 6)) * hi
        elif self.kind == "log_uniform":
            mag = np.exp(rng.uniform(np.log(lo), np.log(hi), (n, 6)))
            b = mag * rng.choice([-1.0, 1.0], (n, 6))
        else:
            raise ValueError(f"unknown bias prior kind '{self.kind}'")
        b[rng.random(n) < self.zero_fraction] = 0.0
        return b


# the held-out regimes of `evaluate_regimes`: the simulator's own defaults (sim/imu_sim.py via
# SimConfig: gyro sigma 5e-3 rad/s, accel 5e-2 m/s^2) and a wide one reaching real ADIS16448 biases
# (EuRoC's vicon2gt estimates reach 0.077 rad/s and 0.18 m/s^2)
EVAL_REGIMES = {
    "sim_bias": BiasPrior("gaussian", (0.0, 5e-3), (0.0, 5e-2)),
    "wide_bias": BiasPrior("log_uniform", (1e-3, 0.08), (5e-3, 0.2)),
}


@dataclass(frozen=True)
class DenoiserSettings:
    """Simulation, model and training of the IMU denoiser."""

    sequences: int = 16
    duration_s: float = 60.0
    eval_sequences: int = 6
    train_bias: BiasPrior = BiasPrior("log_uniform", (1e-3, 1e-1), (3e-3, 0.3), zero_fraction=0.15)
    eval_bias: BiasPrior = EVAL_REGIMES["sim_bias"]  # bias of the logs `simulate` makes
    noise_range: tuple[float, float] = (0.5, 3.0)  # white-noise factor of a training window (log-uniform)
    clean_fraction: float = 0.1  # training windows without white noise
    rest_fraction: float = 0.3  # share of time at rest (roughly)
    rest_window_fraction: float = 0.4  # training windows drawn overlapping a rest
    window: int = 200  # = frontend.imu.window
    context: int = 20  # = frontend.imu.context
    segment: int = 10  # samples per camera interval (200 Hz / 20 Hz)
    hidden: int = 48
    kernel: int = 7
    steps: int = 500
    batch_size: int = 32
    lr: float = 2e-3
    floor_gyro: float = 5e-4  # rad/s, floor of the bias-error normalization
    floor_acc: float = 5e-3  # m/s^2
    w_bias: float = 0.0  # normalized bias error (0: logged only; see docs/pretraining.md)
    max_negative_weight: float = 20.0  # cap of the false-rest BCE weight (rest_weights)
    w_rest: float = 1.0
    w_nll: float = 0.05


@dataclass(frozen=True)
class SimImu:
    """One simulated log: t_ns [M], raw and clean gyro/accel [M, 3], true biases [M, 3]."""

    t_ns: np.ndarray
    gyro_raw: np.ndarray
    accel_raw: np.ndarray
    gyro_clean: np.ndarray
    accel_clean: np.ndarray
    bias_gyro: np.ndarray
    bias_acc: np.ndarray


# ---------------------------------------------------------------------------------------- simulation
def rest_speed_profile(rng: np.random.Generator, n: int, dt: float, rest_fraction: float) -> np.ndarray:
    """Speed factor s [n] in [0, 1]: 1 in motion, 0 at rest, with smooth (C1) cosine ramps.

    Integrated, tau = cumsum(s) dt re-times a trajectory so it stops and starts smoothly.
    """
    s = np.ones(n)
    t = 0.0
    total = n * dt
    while t < total:
        t += rng.exponential(8.0)  # motion between rests
        rest = rng.uniform(1.0, 4.0) * rest_fraction / 0.25
        ramp = rng.uniform(0.4, 1.0)
        k0 = int(t / dt)
        for k in range(max(0, k0), min(n, int((t + 2 * ramp + rest) / dt))):
            x = k * dt - t
            if x < ramp:
                s[k] = 0.5 * (1 + math.cos(math.pi * x / ramp))
            elif x < ramp + rest:
                s[k] = 0.0
            else:
                s[k] = 0.5 * (1 - math.cos(math.pi * (x - ramp - rest) / ramp))
        t += 2 * ramp + rest
    return s


def room_poses(rng: np.random.Generator, tau: np.ndarray) -> np.ndarray:
    """T_world_body [n, 4, 4] of a room flight (sim/profiles.room_flight's motion) at re-timed tau [n]."""
    T_body_cam0 = camera_preset("euroc").T_body_cam0
    freq = rng.uniform([0.05, 0.07, 0.1], [0.09, 0.12, 0.2])
    phase = rng.uniform(0, 2 * np.pi, 3)
    amp = np.array([2.2, 1.6, 0.35])
    p = amp * np.sin(2 * np.pi * freq * tau[:, None] + phase) + np.array([0.0, 0.0, 1.4])
    yaw = (
        rng.uniform(-np.pi, np.pi)
        + 2 * np.pi * rng.uniform(0.03, 0.06) * tau
        + 0.6 * np.sin(2 * np.pi * 0.11 * tau + rng.uniform(0, 6))
    )
    pitch = 0.12 * np.sin(2 * np.pi * 0.23 * tau + rng.uniform(0, 6)) + 0.05
    roll = 0.08 * np.sin(2 * np.pi * 0.31 * tau + rng.uniform(0, 6))
    return make_se3(body_rotations(yaw, pitch, roll, T_body_cam0), p)


def street_poses(rng: np.random.Generator, s: np.ndarray, dt: float) -> np.ndarray:
    """T_world_body [n, 4, 4] of a street drive (sim/profiles.street_drive's motion), speed scaled by s [n]."""
    preset = camera_preset("kitti")
    n = len(s)
    t = np.arange(n) * dt
    speed = (9.0 + 2.5 * np.sin(2 * np.pi * t / rng.uniform(15, 25) + rng.uniform(0, 6))) * s
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    yaw = 0.25 * np.sin(2 * np.pi * dist / rng.uniform(180, 300) + rng.uniform(0, 6))  # curves follow the road
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, 0)])
    p = np.column_stack([xy, np.full(n, preset.body_height_m)])
    # suspension sway only while moving (a parked car is still)
    sway = np.clip(speed / 9.0, 0.0, 1.0)
    pitch = 0.006 * np.sin(2 * np.pi * 1.3 * t + rng.uniform(0, 6)) * sway
    roll = 0.004 * np.sin(2 * np.pi * 0.9 * t + rng.uniform(0, 6)) * sway
    return make_se3(body_rotations(yaw, pitch, roll, preset.T_body_cam0), p)


def clean_imu(T_world_body: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (gyro [n-2, 3], accel [n-2, 3]) from poses [n, 4, 4] sampled every dt (see module doc)."""
    R = torch.from_numpy(T_world_body[:, :3, :3])
    gyro = so3_log(R[:-2].transpose(-1, -2) @ R[1:-1]).numpy() / dt
    p = T_world_body[:, :3, 3]
    a_world = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    accel = np.einsum("nji,nj->ni", T_world_body[:-2, :3, :3], a_world - GRAVITY_WORLD)
    return gyro, accel


def simulate_sequence(
    rng: np.random.Generator,
    kind: str,
    settings: DenoiserSettings,
    noise: ImuNoise = ImuNoise(),
    bias: BiasPrior | None = None,
) -> SimImu:
    """One procedural log at 200 Hz with rests, ADIS16448 noise and a turn-on bias drawn from
    `bias` (default settings.eval_bias)."""
    dt = 1.0 / IMU_RATE_HZ
    n = int(settings.duration_s * IMU_RATE_HZ) + 2
    s = rest_speed_profile(rng, n, dt, settings.rest_fraction) if settings.rest_fraction > 0 else np.ones(n)
    if kind == "room":
        tau = np.concatenate([[0.0], np.cumsum(s[:-1])]) * dt * rng.uniform(0.7, 1.6)
        T = room_poses(rng, tau)
    else:
        T = street_poses(rng, s, dt)
    gyro, accel = clean_imu(T, dt)
    m = len(gyro)
    walk_g = rng.standard_normal((m, 3)) * noise.gyro_random_walk * math.sqrt(dt)
    walk_a = rng.standard_normal((m, 3)) * noise.accel_random_walk * math.sqrt(dt)
    walk_g[0] = walk_a[0] = 0.0
    b0 = (bias or settings.eval_bias).draw(rng, 1)[0]
    bg = b0[:3] + np.cumsum(walk_g, 0)
    ba = b0[3:] + np.cumsum(walk_a, 0)
    wg = rng.standard_normal((m, 3)) * noise.gyro_noise_density / math.sqrt(dt)
    wa = rng.standard_normal((m, 3)) * noise.accel_noise_density / math.sqrt(dt)
    t_ns = 1_000_000_000_000 + np.arange(m, dtype=np.int64) * int(round(dt * 1e9))
    return SimImu(t_ns, gyro + bg + wg, accel + ba + wa, gyro, accel, bg, ba)


def simulate(
    rng: np.random.Generator,
    n: int,
    settings: DenoiserSettings,
    bias: BiasPrior | None = None,
    rest_fraction: float | None = None,
) -> list[SimImu]:
    """n logs, alternating room flights and street drives (rest_fraction 0: always moving)."""
    if rest_fraction is not None:
        settings = dataclasses.replace(settings, rest_fraction=rest_fraction)
    return [simulate_sequence(rng, "room" if i % 2 == 0 else "street", settings, bias=bias) for i in range(n)]


# ---------------------------------------------------------------------------------------- training
def make_model(settings: DenoiserSettings) -> ImuDenoiser:
    """The denoiser with its default prior (EuRoC's ADIS16448 white-noise densities, as sim/imu_sim.ImuNoise),
    its bias filter armed: the starting point of training."""
    return ImuDenoiser(hidden=settings.hidden, kernel=settings.kernel).arm()


def per_sample_variance(psd: torch.Tensor) -> torch.Tensor:
    """The denoiser's white-noise PSD ((rad/s)^2/Hz, (m/s^2)^2/Hz) as the variance of one 200 Hz sample."""
    return psd * IMU_RATE_HZ


@dataclass(frozen=True)
class Batch:
    """Training windows [B, T, 6] ([gyro, accel]) raw and clean, the mean bias [B, 6] over the
    output part, the per-axis normalization [B, 6] of the bias error, rest labels and BCE weights [B, T, 2]."""

    raw: torch.Tensor
    clean: torch.Tensor
    bias: torch.Tensor
    scale: torch.Tensor
    rest: torch.Tensor
    rest_weight: torch.Tensor


def rest_errors(clean: np.ndarray) -> np.ndarray:
    """[..., T, 6] clean IMU -> [..., T, 2]: the error a sample's rest hypothesis would put into the
    bias estimate, |w| (rad/s) for the gyro and | |f| - g | (m/s^2) for the accelerometer."""
    return np.stack(
        [np.linalg.norm(clean[..., :3], axis=-1), np.abs(np.linalg.norm(clean[..., 3:], axis=-1) - GRAVITY_M_S2)], -1
    )


def rest_labels(clean: np.ndarray) -> np.ndarray:
    """[..., T, 6] clean IMU -> [..., T, 2] float: not rotating (|w| < 1e-4 rad/s), not accelerating
    (| |f| - g | < 1e-3 m/s^2): where the rest hypotheses of the denoiser's bias filter hold."""
    return (rest_errors(clean) < np.array([1e-4, 1e-3])).astype(np.float64)


def rest_weights(clean: np.ndarray, settings: "DenoiserSettings") -> np.ndarray:
    """BCE weights [..., T, 2]: a false rest costs in proportion to the error it would inject, in units
    of one sample's white noise (1 + error / sigma, capped): firing on a fast turn is far worse than on
    a sample that is almost still, and one wrong sample outweighs hundreds at rest."""
    sigma = np.array([ImuNoise().gyro_noise_density, ImuNoise().accel_noise_density]) * math.sqrt(IMU_RATE_HZ)
    w = 1.0 + np.minimum(rest_errors(clean) / sigma, settings.max_negative_weight)
    return np.where(rest_labels(clean) > 0, 1.0, w)


def _batch(
    rng: np.random.Generator, logs: list[SimImu], settings: DenoiserSettings, noise: ImuNoise = ImuNoise()
) -> Batch:
    """Random windows, T = context + window, with sensor errors drawn afresh for every window.

    With one bias per simulated log the network would memorize which trajectory came with which
    bias instead of learning what a window reveals about it.
    """
    T = settings.context + settings.window
    B = settings.batch_size
    dt = 1.0 / IMU_RATE_HZ
    clean = np.empty((B, T, 6))
    for j in range(B):
        lg = logs[int(rng.integers(0, len(logs)))]
        i = int(rng.integers(0, len(lg.t_ns) - T))
        rest = np.flatnonzero(np.abs(lg.gyro_clean).sum(1) < 1e-9)  # Log(I) up to rounding
        if len(rest) and rng.random() < settings.rest_window_fraction:
            # a window overlapping a rest at a random phase: where the biases are observable
            i = int(np.clip(rest[int(rng.integers(0, len(rest)))] - rng.integers(0, T), 0, len(lg.t_ns) - T))
        clean[j, :, :3] = lg.gyro_clean[i : i + T]
        clean[j, :, 3:] = lg.accel_clean[i : i + T]
    b0 = settings.train_bias.draw(rng, B)
    walk = np.array([noise.gyro_random_walk] * 3 + [noise.accel_random_walk] * 3) * math.sqrt(dt)
    white = np.array([noise.gyro_noise_density] * 3 + [noise.accel_noise_density] * 3) / math.sqrt(dt)
    lo, hi = settings.noise_range
    factor = np.exp(rng.uniform(math.log(lo), math.log(hi), B))
    factor[rng.random(B) < settings.clean_fraction] = 0.0
    bias = b0[:, None] + np.cumsum(rng.normal(0.0, 1.0, (B, T, 6)) * walk, 1)
    raw = clean + bias + rng.normal(0.0, 1.0, (B, T, 6)) * white * factor[:, None, None]
    floor = np.array([settings.floor_gyro] * 3 + [settings.floor_acc] * 3)
    scale = np.sqrt(b0**2 + floor**2)
    return Batch(
        torch.from_numpy(raw).float(),
        torch.from_numpy(clean).float(),
        torch.from_numpy(bias[:, settings.context :].mean(1)),
        torch.from_numpy(scale),
        torch.from_numpy(rest_labels(clean)).float(),
        torch.from_numpy(rest_weights(clean, settings)).float(),
    )


def denoiser_loss(
    model: ImuDenoiser, batch: Batch, settings: DenoiserSettings, bias_weight: float | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Normalized bias error (weight bias_weight, default settings.w_bias) + rest BCE + camera-interval NLL (module doc)."""
    lam, eta, logits, psd = model.evidence(batch.raw)
    bias = torch.linalg.solve(model.prior_precision() + lam, eta[..., None])[..., 0]
    bias = model.clamp_bias(bias + model.offset()).reshape(-1, 6)
    bias_loss = (((bias - batch.bias) / batch.scale) ** 2).mean()
    rest_loss = nn.functional.binary_cross_entropy_with_logits(logits, batch.rest, weight=batch.rest_weight)
    c = settings.context
    # the NLL trains the variance head only: through the bias it would be an unnormalized bias loss
    r = (batch.raw - bias.detach()[:, None].float() - batch.clean)[:, c:]
    B, T, _ = r.shape
    S = settings.segment
    seg = r[:, : T // S * S].reshape(B, T // S, S, 6).mean(2)
    var = per_sample_variance(psd[:, c:][:, : T // S * S].reshape(B, T // S, S, 6).mean(2)) / S
    nll = 0.5 * (seg * seg / var + var.log()).mean()
    loss = (
        (settings.w_bias if bias_weight is None else bias_weight) * bias_loss
        + settings.w_rest * rest_loss
        + settings.w_nll * nll
    )
    return loss, {"bias": bias_loss.item(), "rest": rest_loss.item(), "nll": nll.item()}


def shard_batch(batch: Batch, part: slice) -> Batch:
    """The samples `part` of a batch (every field's first axis)."""
    return Batch(*(getattr(batch, f.name)[part] for f in dataclasses.fields(Batch)))


def _shard_loss(
    model: ImuDenoiser, batch: Batch, settings: DenoiserSettings, bias_weight: float, ctx: distributed.DistContext
) -> tuple[torch.Tensor | None, dict[str, float]]:
    """This rank's share of the global batch's loss (every term is a mean over samples, so a shard's
    mean loss weighted by its share of the batch; None when its shard is empty) and the global
    batch's loss and parts (summed over the ranks)."""
    n = batch.raw.shape[0]
    local = shard_batch(batch, distributed.shard(n, ctx))
    loss, parts = None, {"loss": 0.0, "bias": 0.0, "rest": 0.0, "nll": 0.0}
    if local.raw.shape[0]:
        w = distributed.weight_of_shard(local.raw.shape[0], n)
        mean_loss, mean_parts = denoiser_loss(model, local, settings, bias_weight=bias_weight)
        loss = mean_loss * w
        parts = {"loss": loss.item(), **{k: v * w for k, v in mean_parts.items()}}
    return loss, {k: distributed.sum_scalar(v, ctx) for k, v in parts.items()}


def train(
    logs: list[SimImu], settings: DenoiserSettings, seed: int, progress: Progress | None = None
) -> tuple[ImuDenoiser, list[dict[str, float]]]:
    """Train a fresh denoiser on windows of `logs`; deterministic given seed."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = make_model(settings)
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=1e-5)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(settings.steps))
    ctx = distributed.context()  # under torchrun: every rank draws the same batch and trains on its shard

    def step_loss(step: int) -> tuple[torch.Tensor | None, float, dict[str, float]]:
        batch = _batch(rng, logs, settings)
        # the rest detector learns first (BCE); the bias term, whose errors are huge while the detector
        # still fires in motion, is ramped in over the second quarter of the run
        ramp = float(np.clip((step - settings.steps / 4) / (settings.steps / 4), 0.0, 1.0))
        if ctx.enabled:
            shard_loss, parts = _shard_loss(model, batch, settings, ramp * settings.w_bias, ctx)
            return shard_loss, parts.pop("loss"), parts
        loss, parts = denoiser_loss(model, batch, settings, bias_weight=ramp * settings.w_bias)
        return loss, loss.item(), parts

    history = train_steps(model, opt, sched, settings.steps, step_loss, "denoiser", ctx, progress)
    return model, history


# ---------------------------------------------------------------------------------------- evaluation
def preintegration_errors(
    lg: SimImu, gyro: np.ndarray | torch.Tensor, accel: np.ndarray | torch.Tensor, interval: int
) -> dict[str, np.ndarray]:
    """Per-interval errors of Euler preintegration of (gyro, accel) against the clean signals.

    Intervals of `interval` samples from a zero state; rotation error = angle of dR_clean^T dR (deg),
    velocity / position errors = norms of the differences (m/s, m). Each [K].
    """
    t_cam = lg.t_ns[::interval]
    est = preintegrate(
        lg.t_ns,
        torch.as_tensor(gyro, dtype=torch.float64),
        torch.as_tensor(accel, dtype=torch.float64),
        t_cam,
        scheme="euler",
    )
    ref = preintegrate(lg.t_ns, torch.as_tensor(lg.gyro_clean), torch.as_tensor(lg.accel_clean), t_cam, scheme="euler")
    rot = torch.rad2deg(so3_log(ref.dR.transpose(-1, -2) @ est.dR).norm(dim=-1))
    return {
        "rotation_deg": rot.numpy(),
        "velocity_m_s": (est.dv - ref.dv).norm(dim=-1).numpy(),
        "position_m": (est.dp - ref.dp).norm(dim=-1).numpy(),
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@torch.no_grad()
def evaluate(
    model: ImuDenoiser, logs: list[SimImu], settings: DenoiserSettings, intervals: dict[str, int] | None = None
) -> dict[str, dict[str, dict[str, float]]]:
    """RMS preintegration errors (per camera interval and per 1 s) of raw, denoised and oracle IMU.

    'oracle' subtracts the true biases (what a perfect bias estimate would give: the white-noise floor);
    'oracle_gyro' only the gyro's (the best a gyro-only correction can do: where the raw errors of gyro
    and accelerometer bias partly cancel, as they do by chance on a few logs, it is worse than raw).
    """
    intervals = intervals or {"interval_50ms": settings.segment, "interval_1s": int(IMU_RATE_HZ)}
    model.eval()
    acc: dict[str, dict[str, dict[str, list[np.ndarray]]]] = {}
    for lg in logs:
        g, a, _ = denoise_sequence(
            model,
            torch.from_numpy(lg.gyro_raw).float(),
            torch.from_numpy(lg.accel_raw).float(),
            settings.window,
            settings.context,
        )
        inputs = {
            "raw": (lg.gyro_raw, lg.accel_raw),
            "denoised": (g.double(), a.double()),
            "oracle": (lg.gyro_raw - lg.bias_gyro, lg.accel_raw - lg.bias_acc),
            "oracle_gyro": (lg.gyro_raw - lg.bias_gyro, lg.accel_raw),
        }
        for span, n in intervals.items():
            for name, (gg, aa) in inputs.items():
                errs = preintegration_errors(lg, gg, aa, n)
                for q, e in errs.items():
                    acc.setdefault(span, {}).setdefault(name, {}).setdefault(q, []).append(e)
    return {
        span: {name: {q: _rms(np.concatenate(v)) for q, v in qs.items()} for name, qs in names.items()}
        for span, names in acc.items()
    }


def evaluate_regimes(
    model: ImuDenoiser, logs_by_regime: dict[str, list[SimImu]], settings: DenoiserSettings
) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """`evaluate` per bias regime: {regime: {span: {raw | denoised | oracle: {quantity: RMS}}}}."""
    return {name: evaluate(model, logs, settings) for name, logs in logs_by_regime.items()}


def heldout_logs(rng_seed: int, settings: DenoiserSettings) -> dict[str, list[SimImu]]:
    """The held-out logs of every regime of EVAL_REGIMES (each its own stream), plus 'unbiased_moving':
    logs without turn-on bias that never stop (white noise and bias random walk only: nothing a
    window can correct, so the denoiser must leave them alone)."""
    children = np.random.SeedSequence(rng_seed).spawn(len(EVAL_REGIMES) + 1)
    out = {
        name: simulate(np.random.default_rng(c), settings.eval_sequences, settings, bias=prior)
        for (name, prior), c in zip(EVAL_REGIMES.items(), children)
    }
    out["unbiased_moving"] = simulate(
        np.random.default_rng(children[-1]),
        max(2, settings.eval_sequences // 2),
        settings,
        bias=BiasPrior("gaussian", (0.0, 0.0), (0.0, 0.0)),
        rest_fraction=0.0,
    )
    return out


# ---------------------------------------------------------------------------------------- real logs
@torch.no_grad()
def real_log_predictions(
    model: ImuDenoiser | None,
    t_ns: np.ndarray,
    gyro_rad_s: np.ndarray,
    accel_m_s2: np.ndarray,
    gt: np.ndarray,
    span_s: float = 1.0,
    window: int = 200,
    context: int = 20,
    use_gt_bias: bool = False,
) -> dict[str, float]:
    """Predictions over `span_s` from the ground-truth state on a real log, against the ground truth.

    The whole log goes through the denoiser (as the pipeline feeds it; model None = raw IMU), then
    every span between ground-truth samples is preintegrated (Euler) and propagated from the true
    state: R1 = R0 dR, v1 = v0 + g dt + R0 dv, p1 = p0 + v0 dt + g dt^2 / 2 + R0 dp.
    use_gt_bias subtracts the ground truth's bias (the reference's own estimate: the oracle).

    Args:
        t_ns [M], gyro_rad_s / accel_m_s2 [M, 3]: the IMU log.
        gt: [G, 17] EuRoC ground truth rows (t_ns, p, q_wxyz, v, b_gyro, b_acc).
    Returns:
        RMS and median errors: rotation_deg, velocity_m_s, position_m (keys '<q>_rms', '<q>_median'), count.
    """
    gyro = torch.as_tensor(gyro_rad_s, dtype=torch.float64)
    acc = torch.as_tensor(accel_m_s2, dtype=torch.float64)
    if model is not None:
        g, a, _ = denoise_sequence(model, gyro.float(), acc.float(), window, context)
        gyro, acc = g.double(), a.double()
    tg = gt[:, 0].astype(np.int64)
    P, R, V, BG, BA = gt[:, 1:4], quat_wxyz_to_rotmat(gt[:, 4:8]), gt[:, 8:11], gt[:, 11:14], gt[:, 14:17]
    inside = np.flatnonzero((tg > t_ns[0]) & (tg < t_ns[-1]))
    step = max(1, int(round(span_s / np.median(np.diff(tg[inside]) * 1e-9))))
    errs: dict[str, list[np.ndarray]] = {"rotation_deg": [], "velocity_m_s": [], "position_m": []}
    for offset in range(step):  # every phase of the ground truth's rate
        idx = inside[offset::step]
        if len(idx) < 2:
            continue
        kwargs: dict[str, Any] = {}
        if use_gt_bias:
            k = np.clip(np.searchsorted(tg[idx], t_ns, side="right") - 1, 0, len(idx) - 1)
            kwargs = {"bias_gyro": torch.from_numpy(BG[idx][k]), "bias_acc": torch.from_numpy(BA[idx][k])}
        out = preintegrate(t_ns, gyro, acc, tg[idx], scheme="euler", **kwargs)
        i0, i1 = idx[:-1], idx[1:]
        dt = ((tg[i1] - tg[i0]) * 1e-9)[:, None]
        R0 = R[i0]
        R1 = R0 @ out.dR.numpy()
        v1 = V[i0] + GRAVITY_WORLD * dt + (R0 @ out.dv.numpy()[..., None])[..., 0]
        p1 = P[i0] + V[i0] * dt + 0.5 * GRAVITY_WORLD * dt**2 + (R0 @ out.dp.numpy()[..., None])[..., 0]
        errs["rotation_deg"].append(np.rad2deg(np.linalg.norm(lie_so3_log(np.swapaxes(R1, 1, 2) @ R[i1]), axis=1)))
        errs["velocity_m_s"].append(np.linalg.norm(v1 - V[i1], axis=1))
        errs["position_m"].append(np.linalg.norm(p1 - P[i1], axis=1))
    result: dict[str, float] = {}
    for q, parts in errs.items():
        e = np.concatenate(parts)
        result[f"{q}_rms"] = _rms(e)
        result[f"{q}_median"] = float(np.median(e))
    result["count"] = int(len(np.concatenate(errs["position_m"])))
    return result
