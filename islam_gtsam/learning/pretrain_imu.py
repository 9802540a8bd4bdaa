"""Pretraining of the IMU denoiser on simulated IMU with known clean signals and biases.

Trajectories are procedural (the room flight and street drive of sim/profiles.py, re-timed so
the platform also stands still now and then: a hand-held rig put down, a drone on its pad, a car
at a light), never a recorded ground truth. The clean IMU comes from the sampled poses:
    gyro_k  = Log(R_k^T R_k+1) / dt                 (the rate that Euler-integrates to R_k+1)
    accel_k = R_k^T ((p_k+2 - 2 p_k+1 + p_k) / dt^2 - g)
and the measurement adds the sim/imu_sim.py error model: ADIS16448 white noise and bias random
walk (EuRoC's imu0 densities) on a random turn-on bias, drawn afresh for every training window
(`_batch`) and once per log for the held-out logs (`simulate_sequence`).

The denoiser sees windows of `context + window` samples, as `denoise_sequence` feeds it at run
time, and is trained on the last `window` of them with
  - a Gaussian NLL of the corrected sample against the clean one (learns the corrections and the
    per-sample variances), and
  - the squared error of the corrected signal averaged over camera intervals (`segment` samples),
    normalized by the bias scale: what preintegration integrates, where white noise averages out
    and only the systematic (bias) part remains.

What it can learn is what the window makes observable: at rest the gyro bias (and the
accelerometer bias along gravity) shows directly; in motion a constant bias looks like motion, so
there the best correction is small and the variance head widens instead. `evaluate` measures the
preintegration error per camera interval and over 1 s against the raw IMU and the true-bias oracle.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from islam_gtsam.data.sequence import GRAVITY_M_S2
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence
from islam_gtsam.frontend.preintegration import preintegrate
from islam_gtsam.frontend.torch_lie import so3_log
from islam_gtsam.geometry.lie import make_se3
from islam_gtsam.sim.imu_sim import ImuNoise
from islam_gtsam.sim.profiles import body_rotations, camera_preset

log = logging.getLogger(__name__)

IMU_RATE_HZ = 200.0
GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class DenoiserSettings:
    """Simulation, model and training of the IMU denoiser."""

    sequences: int = 16
    duration_s: float = 60.0
    eval_sequences: int = 6
    bias0_gyro_sigma: float = 0.02        # rad/s, turn-on gyro bias (MEMS: 0.01-0.05)
    bias0_acc_sigma: float = 0.08         # m/s^2
    rest_fraction: float = 0.3            # share of time at rest (roughly)
    rest_window_fraction: float = 0.4     # training windows drawn overlapping a rest
    window: int = 200                     # = FrontendConfig.imu_window
    context: int = 20                     # = FrontendConfig.imu_context
    segment: int = 10                     # samples per camera interval (200 Hz / 20 Hz)
    hidden: int = 64
    kernel: int = 7
    steps: int = 400
    batch_size: int = 32
    lr: float = 2e-3
    w_segment: float = 1.0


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
    yaw = rng.uniform(-np.pi, np.pi) + 2 * np.pi * rng.uniform(0.03, 0.06) * tau \
        + 0.6 * np.sin(2 * np.pi * 0.11 * tau + rng.uniform(0, 6))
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


def simulate_sequence(rng: np.random.Generator, kind: str, settings: DenoiserSettings,
                      noise: ImuNoise = ImuNoise()) -> SimImu:
    """One procedural log at 200 Hz with rests, ADIS16448 noise and a random turn-on bias."""
    dt = 1.0 / IMU_RATE_HZ
    n = int(settings.duration_s * IMU_RATE_HZ) + 2
    s = rest_speed_profile(rng, n, dt, settings.rest_fraction)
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
    bg = rng.normal(0.0, settings.bias0_gyro_sigma, 3) + np.cumsum(walk_g, 0)
    ba = rng.normal(0.0, settings.bias0_acc_sigma, 3) + np.cumsum(walk_a, 0)
    wg = rng.standard_normal((m, 3)) * noise.gyro_noise_density / math.sqrt(dt)
    wa = rng.standard_normal((m, 3)) * noise.accel_noise_density / math.sqrt(dt)
    t_ns = 1_000_000_000_000 + np.arange(m, dtype=np.int64) * int(round(dt * 1e9))
    return SimImu(t_ns, gyro + bg + wg, accel + ba + wa, gyro, accel, bg, ba)


def simulate(rng: np.random.Generator, n: int, settings: DenoiserSettings) -> list[SimImu]:
    """n logs, alternating room flights and street drives."""
    return [simulate_sequence(rng, "room" if i % 2 == 0 else "street", settings) for i in range(n)]


# ---------------------------------------------------------------------------------------- training
def make_model(settings: DenoiserSettings) -> ImuDenoiser:
    """The denoiser with its default prior: EuRoC's ADIS16448 white-noise densities (as sim/imu_sim.ImuNoise)."""
    return ImuDenoiser(hidden=settings.hidden, kernel=settings.kernel)


def per_sample_variance(psd: torch.Tensor) -> torch.Tensor:
    """The denoiser's white-noise PSD ((rad/s)^2/Hz, (m/s^2)^2/Hz) as the variance of one 200 Hz sample."""
    return psd * IMU_RATE_HZ


def _batch(rng: np.random.Generator, logs: list[SimImu], settings: DenoiserSettings,
           noise: ImuNoise = ImuNoise()) -> tuple[torch.Tensor, torch.Tensor]:
    """Random windows: raw [B, T, 6] and clean [B, T, 6] ([gyro, accel]), T = context + window.

    The sensor errors are drawn afresh for every window (turn-on bias, bias random walk, white
    noise): with one bias per simulated log the network would memorize which trajectory came with
    which bias instead of learning what a window reveals about it.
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
        clean[j, :, :3] = lg.gyro_clean[i:i + T]
        clean[j, :, 3:] = lg.accel_clean[i:i + T]
    sigma0 = np.array([settings.bias0_gyro_sigma] * 3 + [settings.bias0_acc_sigma] * 3)
    walk = np.array([noise.gyro_random_walk] * 3 + [noise.accel_random_walk] * 3) * math.sqrt(dt)
    white = np.array([noise.gyro_noise_density] * 3 + [noise.accel_noise_density] * 3) / math.sqrt(dt)
    bias = rng.normal(0.0, 1.0, (B, 1, 6)) * sigma0 + np.cumsum(rng.normal(0.0, 1.0, (B, T, 6)) * walk, 1)
    raw = clean + bias + rng.normal(0.0, 1.0, (B, T, 6)) * white
    return torch.from_numpy(raw).float(), torch.from_numpy(clean).float()


def denoiser_loss(model: ImuDenoiser, raw: torch.Tensor, clean: torch.Tensor,
                  settings: DenoiserSettings) -> tuple[torch.Tensor, dict[str, float]]:
    """Gaussian NLL per sample + normalized squared error of camera-interval means (module doc)."""
    corr, psd = model(raw)
    c = settings.context
    r = (raw + corr - clean)[:, c:]
    var = per_sample_variance(psd[:, c:])
    nll = 0.5 * (r * r / var + var.log()).mean()
    B, T, _ = r.shape
    S = settings.segment
    seg = r[:, : T // S * S].reshape(B, T // S, S, 6).mean(2)
    scale = r.new_tensor([settings.bias0_gyro_sigma] * 3 + [settings.bias0_acc_sigma] * 3)
    seg_loss = ((seg / scale) ** 2).mean()
    loss = nll + settings.w_segment * seg_loss
    return loss, {"nll": nll.item(), "segment": seg_loss.item()}


def train(logs: list[SimImu], settings: DenoiserSettings, seed: int,
          progress: Progress | None = None) -> tuple[ImuDenoiser, list[dict[str, float]]]:
    """Train a fresh denoiser on windows of `logs`; deterministic given seed."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = make_model(settings)
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=1e-5)
    warmup = max(1, settings.steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: (k + 1) / warmup if k < warmup else
                                              0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (k - warmup) / max(1, settings.steps - warmup))))
    history = []
    model.train()
    t0 = time.perf_counter()
    for step in range(settings.steps):
        raw, clean = _batch(rng, logs, settings)
        loss, parts = denoiser_loss(model, raw, clean, settings)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        if not math.isfinite(loss.item()):
            raise RuntimeError(f"denoiser pretraining diverged at step {step} (loss {float(loss)})")
        history.append({"step": step, "loss": loss.item(), **parts})
        if progress is not None:
            progress("denoiser train", step + 1, settings.steps)
    log.info("denoiser: %d steps in %.0f s, last loss %.4f", settings.steps, time.perf_counter() - t0,
             float(np.mean([h["loss"] for h in history[-20:]])))
    model.eval()
    return model, history


# ---------------------------------------------------------------------------------------- evaluation
def preintegration_errors(lg: SimImu, gyro: np.ndarray | torch.Tensor, accel: np.ndarray | torch.Tensor,
                          interval: int) -> dict[str, np.ndarray]:
    """Per-interval errors of Euler preintegration of (gyro, accel) against the clean signals.

    Intervals of `interval` samples from a zero state; rotation error = angle of dR_clean^T dR (deg),
    velocity / position errors = norms of the differences (m/s, m). Each [K].
    """
    t_cam = lg.t_ns[::interval]
    est = preintegrate(lg.t_ns, torch.as_tensor(gyro, dtype=torch.float64), torch.as_tensor(accel, dtype=torch.float64),
                       t_cam, scheme="euler")
    ref = preintegrate(lg.t_ns, torch.as_tensor(lg.gyro_clean), torch.as_tensor(lg.accel_clean), t_cam, scheme="euler")
    rot = torch.rad2deg(so3_log(ref.dR.transpose(-1, -2) @ est.dR).norm(dim=-1))
    return {"rotation_deg": rot.numpy(), "velocity_m_s": (est.dv - ref.dv).norm(dim=-1).numpy(),
            "position_m": (est.dp - ref.dp).norm(dim=-1).numpy()}


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@torch.no_grad()
def evaluate(model: ImuDenoiser, logs: list[SimImu], settings: DenoiserSettings,
             intervals: dict[str, int] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """RMS preintegration errors (per camera interval and per 1 s) of raw, denoised and oracle IMU.

    'oracle' subtracts the true biases (what a perfect bias estimate would give: the white-noise floor).
    """
    intervals = intervals or {"interval_50ms": settings.segment, "interval_1s": int(IMU_RATE_HZ)}
    model.eval()
    acc: dict[str, dict[str, dict[str, list[np.ndarray]]]] = {}
    for lg in logs:
        g, a, _ = denoise_sequence(model, torch.from_numpy(lg.gyro_raw).float(), torch.from_numpy(lg.accel_raw).float(),
                                   settings.window, settings.context)
        inputs = {"raw": (lg.gyro_raw, lg.accel_raw), "denoised": (g.double(), a.double()),
                  "oracle": (lg.gyro_raw - lg.bias_gyro, lg.accel_raw - lg.bias_acc)}
        for span, n in intervals.items():
            for name, (gg, aa) in inputs.items():
                errs = preintegration_errors(lg, gg, aa, n)
                for q, e in errs.items():
                    acc.setdefault(span, {}).setdefault(name, {}).setdefault(q, []).append(e)
    return {span: {name: {q: _rms(np.concatenate(v)) for q, v in qs.items()} for name, qs in names.items()}
            for span, names in acc.items()}
