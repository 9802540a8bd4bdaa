"""`synthesize(out_dir, sim, seed)`: plan a sequence, render it frame by frame, write EuRoC layout.

A plan fixes everything cheap and global up front (spline, IMU, world, textures, exposure
gains, frame times), from one seed split into independent streams; frames are then rendered
one at a time and streamed to OUT.partial/, so memory stays bounded for any length. Each
frame's pixel noise uses its own generator seeded by (seed, frame), so a resumed render gives
the same bytes as an uninterrupted one. The folder is renamed to OUT only when complete,
with metadata.json last; rerunning the same command on an interrupted render resumes it
(frames already on disk and decodable are kept), a different command is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from islam_gtsam.config import SimConfig, to_dict
from islam_gtsam.data.sequence import ImuSamples, PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3
from islam_gtsam.io_utils import provenance, write_json_atomic, write_text_atomic
from islam_gtsam.sim import gap as gapmod
from islam_gtsam.sim import writer
from islam_gtsam.sim.imu_sim import ImuNoise, read_imu_yaml, read_real_imu_csv, synthesize_imu
from islam_gtsam.sim.profiles import camera_preset, resolve_camera, room_flight, street_drive
from islam_gtsam.sim.render import RenderOutput, render
from islam_gtsam.sim.spline import TrajectorySpline, fit_residuals, fit_spline
from islam_gtsam.sim.textures import MipTexture, make_material_textures
from islam_gtsam.sim.trajectory_source import SourceTrajectory, load_trajectory
from islam_gtsam.sim.world import World, room_world, street_world

log = logging.getLogger(__name__)

PROFILE_DEFAULT_DURATION_S = 20.0
_STREAMS = ("trajectory", "world", "textures", "imu", "exposure")


@dataclass
class SynthPlan:
    """Everything a render needs, fixed before the first frame."""

    sim: SimConfig
    seed: int
    camera: PinholeCamera
    baseline_m: float
    T_body_cam0: np.ndarray
    rate_hz: float
    spline: TrajectorySpline
    t_origin_ns: int  # timestamp of spline time 0
    frame_t_ns: np.ndarray  # [N] int64
    imu: ImuSamples
    imu_real: bool
    noise: ImuNoise
    gt_t_ns: np.ndarray  # [M] ground-truth sample times (= IMU times)
    gt_bias_gyro: np.ndarray  # [M, 3]
    gt_bias_acc: np.ndarray  # [M, 3]
    world: World
    textures: dict[str, MipTexture] = field(repr=False)
    exposure_gain: np.ndarray = field(repr=False)  # [N]
    metadata: dict[str, Any] = field(default_factory=dict)
    gap: gapmod.GapPlan | None = field(default=None, repr=False)  # None: the pretraining domain

    @property
    def render_cam(self) -> PinholeCamera:
        """The camera rays are cast with: the output camera, or sim.supersample times finer.

        With an odd factor s the centre sub-pixel of output pixel (u, v) is (s u + s//2, s v + s//2),
        whose ray is exactly the output pixel's centre ray (so depth stays exact).
        """
        s, c = self.sim.supersample, self.ideal_camera
        if s == 1:
            return c
        return PinholeCamera(
            c.fx * s, c.fy * s, (c.cx + 0.5) * s - 0.5, (c.cy + 0.5) * s - 0.5, c.width_px * s, c.height_px * s
        )

    @property
    def ideal_camera(self) -> PinholeCamera:
        """The pinhole camera images are rendered with before any resampling: the declared camera, or
        under a calibration gap the true one (padded where residual distortion needs a margin)."""
        return self.camera if self.gap is None else self.gap.camera

    @property
    def T_cam0_cam1(self) -> np.ndarray:
        return make_se3(np.eye(3), np.array([self.baseline_m, 0.0, 0.0]))

    @property
    def T_cam0_cam1_rendered(self) -> np.ndarray:
        """cam1 as rendered: T_cam0_cam1, times the rotation a rectification gap leaves in it."""
        if self.gap is None:
            return self.T_cam0_cam1
        return self.T_cam0_cam1 @ make_se3(self.gap.R_cam1_err, np.zeros(3))

    def seconds(self, t_ns: np.ndarray | int) -> np.ndarray:
        return (np.asarray(t_ns, dtype=np.int64) - self.t_origin_ns) * 1e-9

    def T_world_cam0(self, t_ns: np.ndarray | int) -> np.ndarray:
        """[N, 4, 4] left-camera poses at t_ns."""
        return self.spline.sample(self.seconds(np.atleast_1d(t_ns))).T_world_body @ self.T_body_cam0


def _streams(seed: int) -> dict[str, np.random.Generator]:
    children = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    return {name: np.random.default_rng(s) for name, s in zip(_STREAMS, children)}


_GAP_STREAMS = ("camera", "textures", "world", "imu")


def _gap_streams(seed: int) -> dict[str, np.random.Generator]:
    """Streams of the gap's random parts: the seed's child after those of _STREAMS (which it leaves as
    they are), split per part so that changing one part's settings leaves the others' draws alone."""
    gap_ss = np.random.SeedSequence(seed).spawn(len(_STREAMS) + 1)[-1]
    return {name: np.random.default_rng(s) for name, s in zip(_GAP_STREAMS, gap_ss.spawn(len(_GAP_STREAMS)))}


def _source(
    sim: SimConfig, T_body_cam0: np.ndarray, body_height_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, SourceTrajectory | None, str]:
    """(t_ns [K], T_world_body [K, 4, 4], source or None, description)."""
    if sim.trajectory:
        src = load_trajectory(sim.trajectory, T_body_cam0)
        return src.t_ns, src.T_world_body, src, f"{src.format} file {src.path}"
    duration = sim.duration_s or PROFILE_DEFAULT_DURATION_S
    pad = 1.0  # beyond the sequence, so the spline's ends stay outside the used span
    if sim.profile == "room":
        t_s, T = room_flight(duration + 2 * pad, rng, T_body_cam0)
    else:
        t_s, T = street_drive(duration + 2 * pad, rng, T_body_cam0, body_height_m)
    t0_ns = 1_000_000_000_000  # a plausible non-zero clock start (1000 s)
    return t0_ns + np.round(t_s * 1e9).astype(np.int64), T, None, f"procedural profile '{sim.profile}'"


def _fit_window(t_ns: np.ndarray, T: np.ndarray, sim: SimConfig, src: SourceTrajectory | None):
    """Restrict a file to [start_s - 1 s, start_s + duration + 1 s] before fitting."""
    if src is None:
        return t_ns, T
    lo = t_ns[0] + int((sim.start_s - 1.0) * 1e9)
    hi = t_ns[-1] if not sim.duration_s else t_ns[0] + int((sim.start_s + sim.duration_s + 1.0) * 1e9)
    keep = (t_ns >= lo) & (t_ns <= hi)
    if keep.sum() < 4:
        raise IslamError(f"sim.start_s={sim.start_s} leaves fewer than 4 poses of the trajectory; lower it")
    return t_ns[keep], T[keep]


def make_plan(sim: SimConfig, seed: int) -> SynthPlan:
    """Resolve camera, trajectory spline, IMU, world and per-frame exposure for `sim`."""
    _validate(sim)
    gap_cfg = sim.gap
    gap_on = not gapmod.is_default(gap_cfg)
    rng = _streams(seed)
    rng_gap = _gap_streams(seed) if gap_on else {}
    preset = camera_preset(sim.camera)
    camera = resolve_camera(preset, sim.width_px, sim.height_px, sim.intrinsics)
    baseline = sim.baseline_m or preset.baseline_m
    rate = sim.camera_rate_hz or preset.rate_hz
    t_ns, T, src, described = _source(sim, preset.T_body_cam0, preset.body_height_m, rng["trajectory"])
    t_file0 = int(t_ns[0])
    _check_real_imu(sim, src)
    t_ns, T = _fit_window(t_ns, T, sim, src)
    t_origin = int(t_ns[0])
    t_s = (t_ns - t_origin) * 1e-9
    spline, residual = _fit_trajectory(t_s, T, sim, src)
    noise = read_imu_yaml(sim.imu_yaml) if sim.imu_yaml else ImuNoise()
    noise = noise.scaled(sim.imu_noise_scale)
    t_lo, t_hi = _time_span(spline, t_origin, t_file0, sim, src)
    frame_t, imu, gt_t, bg, ba, imu_note, imu_gap = _imu_samples(
        sim, src, spline, t_origin, t_lo, t_hi, rate, noise, rng["imu"], rng_gap.get("imu")
    )
    if len(frame_t) < 2:
        raise IslamError("the trajectory is too short for two frames; give a longer file or sim.duration_s")
    world = _world(sim, src, spline, t_origin, frame_t, preset, rng["world"])
    textures = make_material_textures(rng["textures"], world.materials, period_m=sim.aliasing_period_m)
    gains = _exposure_gains(len(frame_t), rate, sim.exposure_change, rng["exposure"])
    gap_plan = None
    if gap_on:
        gap_plan, world, textures = _apply_gap(gap_cfg, camera, len(frame_t), rate, rng_gap, world, textures, imu_gap)
    meta = _metadata(
        sim, seed, described, src, imu_note, spline, residual, world, preset, camera, baseline, rate, frame_t, imu
    )
    if gap_plan is not None:
        meta["gap"] = gap_plan.realized
        meta["synthetic"].append("domain gap (metadata 'gap')")
    return SynthPlan(
        sim,
        seed,
        camera,
        baseline,
        preset.T_body_cam0,
        rate,
        spline,
        t_origin,
        frame_t,
        imu,
        sim.real_imu,
        noise,
        gt_t,
        bg,
        ba,
        world,
        textures,
        gains,
        meta,
        gap_plan,
    )


def _check_real_imu(sim: SimConfig, src: SourceTrajectory | None) -> None:
    if sim.real_imu and (src is None or src.imu_csv is None):
        raise IslamError(
            "--real-imu needs a trajectory recorded with an IMU: an EuRoC ASL folder or its "
            "mav0/*/data.csv next to mav0/imu0/data.csv"
        )


def _imu_samples(sim: SimConfig, src, spline, t_origin: int, t_lo: int, t_hi: int, rate: float, noise, rng, rng_gap):
    """(frame_t_ns, imu, gt_t_ns, bias_gyro, bias_acc, note, the IMU part of the domain gap or None):
    the recorded IMU log with --real-imu, else the IMU simulated along the spline."""
    if sim.real_imu:
        frame_t, imu, gt_t, bg, ba, imu_note = _real_imu(src, t_lo, t_hi, rate)
        return frame_t, imu, gt_t, bg, ba, imu_note, None
    return _synthetic_imu(spline, t_origin, t_lo, t_hi, rate, sim, noise, rng, rng_gap)


def _fit_trajectory(t_s: np.ndarray, T: np.ndarray, sim: SimConfig, src: SourceTrajectory | None):
    """(spline, fit residuals) of the trajectory samples; a warning when it departs from a file."""
    knot = sim.knot_spacing_s or max(0.05, float(np.median(np.diff(t_s))))
    spline = fit_spline(t_s, T, knot, sim.spline_smoothing)
    residual = fit_residuals(spline, t_s, T)
    if src is not None and (residual["position_rms_m"] > 0.05 or residual["rotation_rms_rad"] > 0.02):
        log.warning(
            "the spline departs from the trajectory file by %.3f m / %.3f rad RMS; "
            "lower sim.knot_spacing_s or sim.spline_smoothing if that matters",
            residual["position_rms_m"],
            residual["rotation_rms_rad"],
        )
    return spline, residual


def _time_span(spline, t_origin: int, t_file0: int, sim: SimConfig, src: SourceTrajectory | None) -> tuple[int, int]:
    """(t_lo, t_hi) [ns] of the frames: one knot inside each end of the spline. Profiles are sampled
    1 s beyond both ends; a file starts sim.start_s after its first pose."""
    margin_ns = int(round(spline.dt_s * 1e9))
    t_lo = max(t_origin + margin_ns, t_file0 + (int(sim.start_s * 1e9) if src is not None else int(1e9)))
    t_hi = t_origin + int(spline.t_end_s * 1e9) - margin_ns
    if src is None or sim.duration_s:
        duration = sim.duration_s or PROFILE_DEFAULT_DURATION_S
        t_hi = min(t_hi, t_lo + int(duration * 1e9))
    return t_lo, t_hi


def _apply_gap(gap_cfg, camera, n_frames: int, rate: float, rng_gap: dict, world, textures, imu_gap):
    """(gap plan, world, textures) with the domain gap's camera plan, textures and lighting."""
    gap_plan = gapmod.make_gap_plan(gap_cfg, camera, n_frames, rate, rng_gap["camera"])
    if gap_cfg.texture_mix > 0 or gap_cfg.texture_contrast != 1.0 or gap_cfg.texture_scale != 1.0:
        textures = gapmod.gap_textures(textures, gap_cfg, rng_gap["textures"])
    if gap_cfg.light_ambient != 0.55 or gap_cfg.light_tilt_deg != 0.0:
        world = gapmod.gap_world(world, gap_cfg, rng_gap["world"])
    gap_plan.realized["light_dir_world"] = list(world.light_dir_world)
    gap_plan.realized["imu"] = imu_gap
    return gap_plan, world, textures


def _metadata(
    sim: SimConfig,
    seed: int,
    described: str,
    src: SourceTrajectory | None,
    imu_note: str,
    spline,
    residual: dict,
    world,
    preset,
    camera,
    baseline: float,
    rate: float,
    frame_t: np.ndarray,
    imu,
) -> dict:
    """metadata.json of the render (without the domain gap's part)."""
    return {
        "generator": "islam-gtsam synth",
        "trajectory": described,
        "real": [p for p, real in (("trajectory", src is not None), ("imu", sim.real_imu)) if real],
        "synthetic": ["images", "world"]
        + [p for p, on in (("depth", sim.depth), ("flow", sim.flow)) if on]
        + [p for p, real in (("trajectory", src is not None), ("imu", sim.real_imu)) if not real],
        "imu": imu_note,
        "groundtruth": (
            "sampled from a C2 cubic B-spline (R^3 x SO(3)) fitted to the trajectory; "
            "images, synthetic IMU and this file all come from the spline"
        ),
        "spline": {
            "knot_spacing_s": spline.dt_s,
            "smoothing": sim.spline_smoothing,
            "fit_to_source": residual if src is not None else "procedural (fitted to closed-form samples)",
            **({"fit_residual": residual} if src is None else {}),
        },
        "supersample": sim.supersample,
        "world": _world_metadata(sim, world),
        "camera": _camera_metadata(preset, camera, baseline, rate),
        "seed": seed,
        "profile": sim.profile if src is None else None,
        "frames": len(frame_t),
        "imu_samples": len(imu),
        "duration_s": float((frame_t[-1] - frame_t[0]) * 1e-9),
        "versions": _versions(),
    }


def _world_metadata(sim: SimConfig, world) -> dict:
    """metadata.json's world: its kind, boxes, materials, textures (and the aliasing pattern's period)."""
    return {
        "kind": world.kind,
        "boxes": len(world.boxes),
        "materials": list(world.materials),
        "textures": "procedural (seeded value-noise fBm and patterns), trilinear mipmapped lookup",
        **({"aliasing": _aliasing_note(sim.aliasing_period_m, world.kind)} if sim.aliasing_period_m > 0 else {}),
    }


def _camera_metadata(preset, camera, baseline: float, rate: float) -> dict:
    """metadata.json's camera: the preset, pinhole intrinsics (px), baseline (m), rate (Hz), T_body_cam0."""
    return {
        "preset": preset.name,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "width_px": camera.width_px,
        "height_px": camera.height_px,
        "baseline_m": baseline,
        "rate_hz": rate,
        "T_body_cam0": preset.T_body_cam0,
    }


def _validate(sim: SimConfig) -> None:
    checks = [
        (sim.imu_rate_hz > 0, "sim.imu_rate_hz must be positive"),
        (sim.camera_rate_hz >= 0, "sim.camera_rate_hz must be >= 0"),
        (sim.duration_s >= 0 and sim.start_s >= 0, "sim.duration_s and sim.start_s must be >= 0"),
        (sim.baseline_m >= 0, "sim.baseline_m must be >= 0"),
        (sim.imu_noise_scale >= 0, "sim.imu_noise_scale must be >= 0"),
        (sim.motion_blur_samples >= 1, "sim.motion_blur_samples must be >= 1"),
        (sim.supersample >= 1 and sim.supersample % 2 == 1, "sim.supersample must be an odd number >= 1 (1, 3, 5)"),
        (sim.image_noise_dn >= 0 and sim.exposure_change >= 0, "image noise and exposure change must be >= 0"),
        (not sim.real_imu or bool(sim.trajectory), "--real-imu needs --trajectory with a recorded IMU log"),
        (sim.aliasing_period_m >= 0, "sim.aliasing_period_m must be >= 0 (0 = no aliasing)"),
    ]
    for ok, message in checks:
        if not ok:
            raise IslamError(message)
    gapmod.validate(sim.gap, sim)


def _synthetic_imu(spline, t_origin, t_lo, t_hi, rate, sim, noise, rng, rng_gap=None):
    """Synthetic IMU; with an IMU gap (rng_gap given and sim.gap's IMU keys set) the true sensor has
    scale-factor and misalignment errors, a larger turn-on bias and bias walk than imu0/sensor.yaml
    declares (`noise`), and a clock offset."""
    step_imu = int(round(1e9 / sim.imu_rate_hz))
    t_first = t_origin + int(np.ceil((t_lo - t_origin) / step_imu)) * step_imu
    t_imu = np.arange(t_first, t_hi + 1, step_imu, dtype=np.int64)
    frame_step = int(round(1e9 / rate))
    frame_t = np.arange(t_first, t_imu[-1] + 1, frame_step, dtype=np.int64)
    g = sim.gap
    imu_gap = rng_gap is not None and gapmod.imu_active(g)
    s0 = g.imu_bias0_scale if imu_gap else 1.0
    b0g = rng.standard_normal(3) * sim.bias0_gyro_sigma * s0
    b0a = rng.standard_normal(3) * sim.bias0_acc_sigma * s0
    note = (
        f"synthetic from the spline at {sim.imu_rate_hz:g} Hz: white noise and bias random walk of "
        f"imu0/sensor.yaml, initial bias drawn with sigma {sim.bias0_gyro_sigma:g} rad/s, "
        f"{sim.bias0_acc_sigma:g} m/s^2; true biases in state_groundtruth_estimate0"
    )
    if not imu_gap:
        syn = synthesize_imu(spline, t_imu, t_origin, noise, rng, b0g, b0a)
        return frame_t, syn.samples, t_imu, syn.bias_gyro, syn.bias_acc, note, None
    M_g, M_a = gapmod.imu_sensor_matrices(g, rng_gap)
    w = g.imu_bias_walk_scale
    true_noise = dataclasses.replace(
        noise, gyro_random_walk=noise.gyro_random_walk * w, accel_random_walk=noise.accel_random_walk * w
    )
    syn = synthesize_imu(
        spline, t_imu, t_origin, true_noise, rng, b0g, b0a, M_gyro=M_g, M_acc=M_a, time_offset_s=g.imu_time_offset_s
    )
    note += (
        f"; domain gap: turn-on bias sigma x{s0:g} and bias walk x{w:g} of the declared, scale-factor and "
        f"misalignment errors (measured = M true + bias + noise), clock offset {g.imu_time_offset_s:g} s "
        "(metadata 'gap')"
    )
    details = {
        "M_gyro": M_g.tolist(),
        "M_acc": M_a.tolist(),
        "bias0_gyro": b0g.tolist(),
        "bias0_acc": b0a.tolist(),
        "bias_walk_scale": w,
        "time_offset_s": g.imu_time_offset_s,
    }
    return frame_t, syn.samples, t_imu, syn.bias_gyro, syn.bias_acc, note, details


def _real_imu(src: SourceTrajectory | None, t_lo: int, t_hi: int, rate: float):
    assert src is not None and src.imu_csv is not None  # make_plan checked (--real-imu needs both)
    real = read_real_imu_csv(src.imu_csv)
    imu = real.between(t_lo, t_hi + 1)
    if len(imu) < 2:
        raise IslamError(f"{src.imu_csv} does not overlap the trajectory in time; it is not the same recording")
    step = max(1, int(round(imu.rate_hz / rate)))
    frame_t = imu.t_ns[::step]  # frames on IMU ticks, as the EuRoC hardware triggers them
    tf = imu.t_ns.astype(np.float64)

    def interp(values):
        if values is None:
            return np.zeros((len(imu), 3))
        ts = src.t_ns.astype(np.float64)
        return np.stack([np.interp(tf, ts, values[:, i]) for i in range(3)], 1)

    note = f"real: {src.imu_csv} (same recording as the trajectory, timestamps as recorded)"
    if src.bias_gyro is None:
        note += "; biases unknown, written as 0 in the ground truth"
    return frame_t, imu, imu.t_ns, interp(src.bias_gyro), interp(src.bias_acc), note


def _world(sim, src, spline, t_origin, frame_t, preset, rng) -> World:
    t = np.linspace(
        (frame_t[0] - t_origin) * 1e-9, (frame_t[-1] - t_origin) * 1e-9, max(50, int((frame_t[-1] - frame_t[0]) * 1e-8))
    )
    T_wb = spline.sample(t).T_world_body
    path = np.concatenate([T_wb[:, :3, 3], (T_wb @ preset.T_body_cam0)[:, :3, 3]])
    kind = sim.world
    if kind == "auto":
        if src is None:
            kind = sim.profile
        else:
            extent = np.ptp(path[:, :2], axis=0).max()
            kind = "street" if src.format == "kitti" or extent > 40.0 else "room"
    period = sim.aliasing_period_m
    if kind == "room":
        if period > 0:
            return room_world(path, rng, n_clutter=sim.clutter, period_m=period)
        return room_world(path, rng, n_clutter=sim.clutter)
    if period > 0:
        return street_world(T_wb[:, :3, 3], rng, preset.body_height_m, period_m=period)
    return street_world(T_wb[:, :3, 3], rng, preset.body_height_m)


def _aliasing_note(period_m: float, kind: str) -> dict[str, Any]:
    """metadata.json's world.aliasing: what repeats, and at which period."""
    if kind == "room":
        what = "clutter and wall panels of one cell on a lattice, wall/floor/ceiling textures periodic"
        period = period_m
    else:
        period = 8.0 * max(1, round(period_m / 8.0))
        what = "facades and parked cars of one block of road tiles repeated along the road"
    return {"period_m": period, "asked_period_m": period_m, "repeats": what}


def _exposure_gains(n: int, rate: float, change: float, rng: np.random.Generator) -> np.ndarray:
    """Per-frame gain: exp of a random walk with std `change` per sqrt(s), kept in [0.5, 2]."""
    steps = rng.standard_normal(n) * change / np.sqrt(rate)
    steps[0] = 0.0
    return np.exp(np.clip(np.cumsum(steps), np.log(0.5), np.log(2.0)))


def _versions() -> dict[str, str]:
    import scipy

    return {**provenance(), "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__}


# ---- rendering ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoFrame:
    """left, right uint8 [H, W]; depth0, depth1 float32 [H, W] (m, 0 = none)."""

    left: np.ndarray
    right: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray


def render_camera(plan: SynthPlan, t_ns: int, right: bool, k: int | None = None) -> RenderOutput:
    """Noise-free render of cam0 (or cam1) at t_ns: supersampled and motion-blurred if asked.

    Under a gap (plan.gap) it is the irradiance on the sensor of frame k: blurred along the true motion
    over the frame's exposure, resampled through the residual distortion (depth likewise, nearest)."""
    T_cam = plan.T_world_cam0(t_ns)[0]
    if right:
        T_cam = T_cam @ plan.T_cam0_cam1_rendered
    out = _downsample(plan, render(plan.world, plan.textures, plan.render_cam, T_cam))
    if plan.gap is not None:
        return _gap_optics(plan, out, t_ns, right, k, T_cam)
    n = plan.sim.motion_blur_samples
    if n <= 1:
        return out
    acc = np.zeros_like(out.intensity)
    for j in range(n):
        dt = (j / (n - 1) - 0.5) * plan.sim.exposure_time_s
        t = int(t_ns + round(dt * 1e9))
        t = int(np.clip(t, plan.t_origin_ns, plan.t_origin_ns + int(plan.spline.t_end_s * 1e9)))
        T_j = plan.T_world_cam0(t)[0] @ (plan.T_cam0_cam1 if right else np.eye(4))
        acc += _downsample(plan, render(plan.world, plan.textures, plan.render_cam, T_j)).intensity
    return RenderOutput(acc / n, out.depth_m)


def _gap_optics(
    plan: SynthPlan, out: RenderOutput, t_ns: int, right: bool, k: int | None, T_world_cam: np.ndarray
) -> RenderOutput:
    gp = plan.gap
    assert gp is not None  # called only with a domain gap
    intensity, depth = out.intensity, out.depth_m
    if gp.gap.blur_exposure_s > 0:
        if k is None:
            k = int(np.searchsorted(plan.frame_t_ns, t_ns))
        exposure = float(gp.exposure_s[min(k, len(gp.exposure_s) - 1)])
        m = 2 * gp.gap.blur_max_samples + 1
        t = t_ns + np.round(np.linspace(-0.5, 0.5, m) * exposure * 1e9).astype(np.int64)
        t = np.clip(t, plan.t_origin_ns, plan.t_origin_ns + int(plan.spline.t_end_s * 1e9))
        T_j = plan.T_world_cam0(t) @ (plan.T_cam0_cam1_rendered if right else np.eye(4))
        intensity = gapmod.motion_blur(
            intensity, depth, plan.ideal_camera, invert_se3(T_j) @ T_world_cam, gp.gap.blur_max_samples
        )
    intensity, depth = gapmod.resample(gp, intensity, depth)
    return RenderOutput(intensity, depth)


def _downsample(plan: SynthPlan, out: RenderOutput) -> RenderOutput:
    """Box-average s x s sub-pixels (edge anti-aliasing); depth of the centre sub-pixel (exact)."""
    s = plan.sim.supersample
    if s == 1:
        return out
    H, W = plan.ideal_camera.height_px, plan.ideal_camera.width_px
    intensity = out.intensity.reshape(H, s, W, s).mean(axis=(1, 3))
    return RenderOutput(intensity.astype(np.float32), np.ascontiguousarray(out.depth_m[s // 2 :: s, s // 2 :: s]))


def _to_uint8(plan: SynthPlan, intensity: np.ndarray, k: int, side: int) -> np.ndarray:
    img = intensity * (255.0 * plan.exposure_gain[k])
    if plan.sim.image_noise_dn > 0:
        rng = np.random.default_rng([plan.seed, 1000 + side, k])
        img = img + rng.standard_normal(img.shape) * plan.sim.image_noise_dn
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_frame(plan: SynthPlan, k: int) -> StereoFrame:
    """Stereo pair k with exposure and noise effects applied."""
    t = int(plan.frame_t_ns[k])
    left = render_camera(plan, t, False, k)
    right = render_camera(plan, t, True, k)
    if plan.gap is not None and gapmod.photometric_active(plan.gap.gap):
        images = [
            gapmod.sensor_image(
                plan.gap, cam.intensity, k, side, plan.seed, float(plan.exposure_gain[k]), plan.sim.image_noise_dn
            )
            for side, cam in enumerate((left, right))
        ]
    else:
        images = [_to_uint8(plan, cam.intensity, k, side) for side, cam in enumerate((left, right))]
    return StereoFrame(images[0], images[1], left.depth_m, right.depth_m)


def flow_from_depth(
    camera: PinholeCamera, depth_m: np.ndarray, T_cam_b_cam_a: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flow [H, W, 2] (px) of a static scene from view a (depth [H, W]) to view b, and its valid mask.

    Valid where a surface is seen in a and lies in front of b (it may leave the image or be occluded in b).
    """
    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = depth_m.astype(np.float64)
    X = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], -1)
    Xb = X @ T_cam_b_cam_a[:3, :3].T + T_cam_b_cam_a[:3, 3]
    zb = Xb[..., 2]
    valid = (z > 0) & (zb > 1e-3)
    zs = np.where(valid, zb, 1.0)
    ub = camera.fx * Xb[..., 0] / zs + camera.cx
    vb = camera.fy * Xb[..., 1] / zs + camera.cy
    flow = np.stack([ub - u, vb - v], -1)
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def frame_flow(plan: SynthPlan, k: int, depth0_k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow of cam0 from frame k to k+1."""
    T_a, T_b = plan.T_world_cam0(plan.frame_t_ns[k : k + 2])
    return flow_from_depth(plan.camera, depth0_k, invert_se3(T_b) @ T_a)


# ---- output ------------------------------------------------------------------------------------


def fingerprint(sim: SimConfig, seed: int) -> str:
    """Hash of everything that determines the output (settings, seed, input file bytes, code version)."""
    settings = to_dict(sim)
    if gapmod.is_default(sim.gap):
        del settings["gap"]  # renders without a gap keep the fingerprint they had before it existed
    if not sim.aliasing_period_m:
        del settings["aliasing_period_m"]  # likewise renders without aliasing
    h = hashlib.sha256(
        json.dumps({"sim": settings, "seed": seed, "version": provenance()["package_version"]}, sort_keys=True).encode()
    )
    if sim.trajectory:
        src = Path(sim.trajectory)
        files = [p for p in sorted(src.rglob("*.csv"))] if src.is_dir() else [src]
        for p in files:
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


ProgressCallback = Callable[[int, int], None]


def synthesize(
    out_dir: str | Path,
    sim: SimConfig,
    seed: int = 0,
    progress: ProgressCallback | None = None,
    config_yaml: str | None = None,
    jobs: int = 1,
) -> Path:
    """Render the sequence of `sim` into out_dir (EuRoC layout); resumes an interrupted render.

    progress(done, total) is called after every frame (the CLI draws a bar from it). jobs > 1
    renders frames in that many worker processes; the output is byte-identical to jobs=1 (each
    frame depends only on the plan and its index) and resumes the same way. Workers are forked on
    Linux and spawned elsewhere (where a script calling this needs the `if __name__ == "__main__":` guard).
    """
    if jobs < 1:
        raise IslamError(f"--jobs must be >= 1 (on the command line 0 = one per CPU), got {jobs}")
    out_dir = Path(out_dir)
    writer.check_output_folder(out_dir)
    partial = out_dir.with_name(out_dir.name + ".partial")
    plan = make_plan(sim, seed)  # user errors surface here, before anything is written
    fp = fingerprint(sim, seed)
    _prepare_partial(partial, fp)
    mav0 = partial / "mav0"
    _write_static(plan, mav0)
    n = len(plan.frame_t_ns)
    if jobs == 1:
        for k in range(n):
            _write_frame(plan, mav0, k)
            if progress is not None:
                progress(k + 1, n)
    else:
        _write_frames_parallel(plan, mav0, jobs, progress)
    for name in ("cam0", "cam1") + (("depth0", "depth1") if sim.depth else ()):
        writer.write_frame_csv(mav0 / name / "data.csv", plan.frame_t_ns)
    if sim.flow:
        writer.write_frame_csv(mav0 / "flow0" / "data.csv", plan.frame_t_ns[:-1])
    if config_yaml is not None:
        write_text_atomic(partial / "config.yaml", config_yaml)
    write_json_atomic(partial / "metadata.json", dict(plan.metadata, fingerprint=fp, complete=True))
    (partial / "plan.json").unlink()
    if out_dir.exists():
        out_dir.rmdir()  # empty, checked above
    os.replace(partial, out_dir)
    log.info("wrote %d stereo frames to %s", n, out_dir)
    return out_dir


# Worker processes of synthesize(jobs > 1): each holds the plan (sent once, pickled) and writes whole frames.
_WORKER: dict[str, Any] = {}


def _worker_init(plan: SynthPlan, mav0: str) -> None:
    _WORKER["plan"], _WORKER["mav0"] = plan, Path(mav0)


def _worker_frame(k: int) -> int:
    _write_frame(_WORKER["plan"], _WORKER["mav0"], k)
    return k


def _worker_context():
    """fork on Linux (a worker starts in milliseconds and shares the plan's memory; the pool forks all
    its workers before it starts a thread, and they run only numpy / OpenCV / compiled numba code),
    spawn elsewhere (fresh interpreters, the plan pickled to each; ~2 s of start-up a worker)."""
    import multiprocessing

    method = "fork" if sys.platform.startswith("linux") else "spawn"
    return multiprocessing.get_context(method)


def _write_frames_parallel(plan: SynthPlan, mav0: Path, jobs: int, progress: ProgressCallback | None) -> None:
    """Frames not yet on disk, rendered and written by `jobs` worker processes, a few in flight per process.

    Each frame is written atomically by the worker that renders it, so an interruption (of the
    parent or a worker) leaves only complete frames, which a rerun keeps.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    n = len(plan.frame_t_ns)
    todo = [k for k in range(n) if not _frame_done(plan, mav0, k)]
    done = n - len(todo)
    if progress is not None and done:
        progress(done, n)
    if not todo:
        return
    pool = ProcessPoolExecutor(
        min(jobs, len(todo)), mp_context=_worker_context(), initializer=_worker_init, initargs=(plan, str(mav0))
    )
    pending: set = set()
    queue = iter(todo)
    try:
        for k in queue:
            pending.add(pool.submit(_worker_frame, k))
            if len(pending) >= 2 * jobs:
                break
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                f.result()  # a worker's exception surfaces here
                done += 1
                if progress is not None:
                    progress(done, n)
                following = next(queue, None)
                if following is not None:
                    pending.add(pool.submit(_worker_frame, following))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # frames in flight finish (each a few 0.01 s)


def _prepare_partial(partial: Path, fp: str) -> None:
    marker = partial / "plan.json"
    if partial.exists():
        try:
            previous = json.loads(marker.read_text()).get("fingerprint")
        except (OSError, ValueError):
            previous = None
        if previous != fp:
            raise IslamError(
                f"{partial} holds an unfinished render with other settings; delete it or rerun "
                "the command that started it"
            )
        stale = list(partial.rglob(".*.tmp"))  # temporaries of a process killed mid-write
        for tmp in stale:
            tmp.unlink()
        log.info(
            "resuming the unfinished render in %s%s",
            partial,
            f" (removed {len(stale)} stale temporary files)" if stale else "",
        )
        return
    partial.mkdir(parents=True)
    write_json_atomic(marker, {"fingerprint": fp})


def _write_static(plan: SynthPlan, mav0: Path) -> None:
    """Sensor yamls, IMU and ground truth (cheap; rewritten on resume, identical bytes)."""
    T_body_cam1 = plan.T_body_cam0 @ plan.T_cam0_cam1
    writer.write_sensor_files(
        mav0, plan.camera, plan.T_body_cam0, T_body_cam1, plan.rate_hz, plan.noise, plan.imu.rate_hz, plan.imu_real
    )
    writer.write_imu_csv(mav0 / "imu0" / "data.csv", plan.imu)
    s = plan.spline.sample(plan.seconds(plan.gt_t_ns))
    writer.write_groundtruth_csv(
        mav0 / "state_groundtruth_estimate0" / "data.csv",
        plan.gt_t_ns,
        s.T_world_body,
        s.v_world,
        plan.gt_bias_gyro,
        plan.gt_bias_acc,
    )


def _frame_paths(plan: SynthPlan, mav0: Path, k: int) -> dict[str, Path]:
    t = int(plan.frame_t_ns[k])
    paths = {"cam0": mav0 / "cam0" / "data" / f"{t}.png", "cam1": mav0 / "cam1" / "data" / f"{t}.png"}
    if plan.sim.depth:
        paths["depth0"] = mav0 / "depth0" / "data" / f"{t}.png"
        paths["depth1"] = mav0 / "depth1" / "data" / f"{t}.png"
    if plan.sim.flow and k + 1 < len(plan.frame_t_ns):
        paths["flow0"] = mav0 / "flow0" / "data" / f"{t}.png"
    return paths


def _frame_done(plan: SynthPlan, mav0: Path, k: int) -> bool:
    """Every file of frame k is on disk and decodes (written by an earlier, interrupted run)."""
    return all(writer.png_is_valid(p) for p in _frame_paths(plan, mav0, k).values())


def _write_frame(plan: SynthPlan, mav0: Path, k: int) -> None:
    paths = _frame_paths(plan, mav0, k)
    if all(writer.png_is_valid(p) for p in paths.values()):
        return  # written by an earlier, interrupted run
    frame = render_frame(plan, k)
    writer.write_png(paths["cam0"], frame.left)
    writer.write_png(paths["cam1"], frame.right)
    if "depth0" in paths:
        writer.write_png(paths["depth0"], writer.encode_depth(frame.depth0))
        writer.write_png(paths["depth1"], writer.encode_depth(frame.depth1))
    if "flow0" in paths:
        flow, valid = frame_flow(plan, k, frame.depth0)
        writer.write_png(paths["flow0"], writer.encode_flow(flow, valid))


def discard_partial(out_dir: str | Path) -> None:
    """Remove an unfinished render of out_dir (OUT.partial), if any."""
    partial = Path(out_dir).with_name(Path(out_dir).name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)


__all__ = [
    "SynthPlan",
    "make_plan",
    "render_frame",
    "render_camera",
    "frame_flow",
    "flow_from_depth",
    "synthesize",
    "fingerprint",
    "discard_partial",
]
