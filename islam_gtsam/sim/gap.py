"""A domain gap between the pretraining renders and a target render (`synth --gap NAME`, `sim.gap.*`).

What differs between the clean procedural renders the networks are pretrained on and real
EuRoC / KITTI images, as continuous, seeded parameters (`config.GapConfig`; 0, or 1 for the
*_scale fields, is the pretraining domain):

- photometric, per image, in this order (the physical order of a camera):
  scene radiance (the render) -> motion blur along the true camera motion over the exposure ->
  residual lens distortion (resampling) -> vignetting x fixed-pattern gain (PRNU) x the frame's
  gain (auto exposure: a smooth random target with steps, followed with a lag; cam1 with its own
  gain mismatch) -> shot noise (variance proportional to the signal and the analog gain) + read
  noise (std proportional to the analog gain), in the linear sensor domain -> black offset ->
  clip -> camera response (gamma, S-shaped tone curve) -> 8 bit;
- optics and calibration: residual radial-tangential distortion, focal length and principal
  point errors (the images come from the true camera, sensor.yaml declares the ideal one), and a
  small rotation of cam1 left in the rectified pair;
- world: a texture family never used in pretraining (tileable 1/f^beta spectral noise with
  Voronoi patches) mixed into every material, contrast and feature size changed, the light's
  ambient share and direction changed;
- IMU: per-axis scale-factor errors and axis misalignment drawn per sequence, a larger turn-on
  bias and bias random walk than declared in imu0/sensor.yaml, a camera-IMU clock offset.

Every random part is drawn from the render's seed (its own stream, so the pretraining-domain
parts of a gap render are those of the render without the gap), and per-frame noise from
(seed, camera, frame), so frames can be rendered in any order or process. With every field at its
default, nothing here runs and a render is byte-identical to one made before the gap existed.

The frame-pair exposure process, the realized scale factors and misalignments, the distortion
and the rest are recorded in metadata.json ("gap").
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numba import njit

from islam_gtsam.config import GapConfig, SimConfig
from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import so3_exp
from islam_gtsam.sim.textures import MipTexture, build_mip
from islam_gtsam.sim.world import World

log = logging.getLogger(__name__)

LOG_GAIN_LIMIT = math.log(4.0)  # the auto-exposure keeps the total gain in [1/4, 4]
MID_GREY_DN = 128.0

# Named presets. Each is a set of sim.gap.* values; `synth --gap NAME` applies them before any
# --set sim.gap.KEY=VALUE (which overrides single keys). See docs/simulator.md for what each models.
GAP_PRESETS: dict[str, dict[str, Any]] = {
    "none": {},
    # EuRoC: MT9V034 global-shutter machine-vision sensor, auto exposure in dark rooms (exposure of
    # several ms, fast drone motion: visible blur), strong vignetting of its wide lens, nearly linear
    # response, noisy in the dark; walls and floors with much less fine texture than the procedural
    # grain of pretraining (smoother family, lower contrast, larger features); ADIS16448 with
    # datasheet-level scale and misalignment errors.
    "euroc_real": dict(
        exposure_walk=0.25,
        exposure_walk_tau_s=3.0,
        exposure_jump_hz=0.15,
        exposure_jump_sigma=0.3,
        exposure_lag_s=0.3,
        stereo_gain_mismatch=0.06,
        vignetting=0.35,
        vignetting_centre_px=8.0,
        gamma=1.1,
        response_s_curve=0.1,
        black_level_dn=3.0,
        shot_noise_dn=2.5,
        read_noise_dn=1.5,
        prnu=0.01,
        blur_exposure_s=0.008,
        distortion_k1=0.004,
        distortion_k2=-0.002,
        distortion_p1=0.0005,
        distortion_p2=-0.0004,
        focal_error=0.004,
        principal_point_error_px=1.5,
        rectification_error_deg=0.05,
        texture_mix=0.7,
        texture_beta=2.6,
        texture_contrast=0.6,
        texture_scale=2.0,
        light_ambient=0.45,
        light_tilt_deg=25.0,
        gyro_scale_sigma=0.005,
        acc_scale_sigma=0.005,
        gyro_misalignment_rad=0.002,
        acc_misalignment_rad=0.002,
        imu_bias0_scale=4.0,
        imu_bias_walk_scale=3.0,
        imu_time_offset_s=0.002,
    ),
    # KITTI: Flea2 CCDs outdoors: bright, high-contrast sunlit scenes with auto exposure (short
    # exposures, but 10 Hz at 10 m/s near the road), a gamma response that saturates highlights,
    # lower noise, moderate vignetting; road, facades and vegetation of other statistics than the
    # procedural bricks and asphalt (less fine grain, larger features) under harder light; an
    # OXTS-grade IMU (small scale errors) on a car-mounted rig.
    "kitti_real": dict(
        exposure_walk=0.3,
        exposure_walk_tau_s=4.0,
        exposure_jump_hz=0.2,
        exposure_jump_sigma=0.35,
        exposure_lag_s=0.4,
        stereo_gain_mismatch=-0.05,
        vignetting=0.25,
        vignetting_centre_px=10.0,
        gamma=2.0,
        response_s_curve=0.3,
        black_level_dn=2.0,
        shot_noise_dn=1.5,
        read_noise_dn=1.0,
        prnu=0.005,
        blur_exposure_s=0.004,
        distortion_k1=-0.003,
        distortion_k2=0.001,
        distortion_p1=-0.0004,
        distortion_p2=0.0003,
        focal_error=-0.003,
        principal_point_error_px=2.0,
        rectification_error_deg=0.03,
        texture_mix=0.8,
        texture_beta=2.2,
        texture_contrast=0.75,
        texture_scale=1.5,
        light_ambient=0.35,
        light_tilt_deg=40.0,
        gyro_scale_sigma=0.002,
        acc_scale_sigma=0.002,
        gyro_misalignment_rad=0.001,
        acc_misalignment_rad=0.001,
        imu_bias0_scale=3.0,
        imu_bias_walk_scale=2.0,
        imu_time_offset_s=-0.003,
    ),
    # Everything at once, harder than either dataset: the upper end a method should still survive.
    "strong": dict(
        exposure_walk=0.45,
        exposure_walk_tau_s=2.0,
        exposure_jump_hz=0.4,
        exposure_jump_sigma=0.5,
        exposure_lag_s=0.25,
        stereo_gain_mismatch=0.12,
        vignetting=0.5,
        vignetting_centre_px=20.0,
        gamma=2.2,
        response_s_curve=0.5,
        black_level_dn=5.0,
        shot_noise_dn=4.0,
        read_noise_dn=3.0,
        prnu=0.02,
        blur_exposure_s=0.015,
        distortion_k1=0.012,
        distortion_k2=-0.006,
        distortion_p1=0.0015,
        distortion_p2=-0.001,
        focal_error=0.01,
        principal_point_error_px=4.0,
        rectification_error_deg=0.12,
        texture_mix=1.0,
        texture_beta=3.0,
        texture_contrast=0.45,
        texture_scale=2.5,
        light_ambient=0.3,
        light_tilt_deg=50.0,
        gyro_scale_sigma=0.01,
        acc_scale_sigma=0.01,
        gyro_misalignment_rad=0.005,
        acc_misalignment_rad=0.005,
        imu_bias0_scale=8.0,
        imu_bias_walk_scale=6.0,
        imu_time_offset_s=0.005,
    ),
}

_PHOTOMETRIC = (
    "exposure_walk",
    "exposure_jump_sigma",
    "stereo_gain_mismatch",
    "vignetting",
    "black_level_dn",
    "shot_noise_dn",
    "read_noise_dn",
    "prnu",
    "blur_exposure_s",
    "response_s_curve",
)
_GEOMETRIC = (
    "distortion_k1",
    "distortion_k2",
    "distortion_p1",
    "distortion_p2",
    "focal_error",
    "principal_point_error_px",
    "rectification_error_deg",
)
_IMU = ("gyro_scale_sigma", "acc_scale_sigma", "gyro_misalignment_rad", "acc_misalignment_rad", "imu_time_offset_s")


def gap_preset(name: str) -> GapConfig:
    """The GapConfig of a named preset (GAP_PRESETS)."""
    if name not in GAP_PRESETS:
        raise IslamError(f"unknown gap preset '{name}'; choose one of {', '.join(GAP_PRESETS)}")
    return GapConfig(name=name, **GAP_PRESETS[name])


def preset_overrides(name: str) -> dict[str, Any]:
    """{'sim.gap.KEY': value} of a named preset, for load_config (what `synth --gap NAME` adds)."""
    gap = gap_preset(name)
    return {f"sim.gap.{f.name}": getattr(gap, f.name) for f in dataclasses.fields(gap)}


def with_gap(sim: SimConfig, name: str = "none", **changes: Any) -> SimConfig:
    """sim with the gap preset `name`, then single fields changed: with_gap(sim, 'strong', vignetting=0.2)."""
    return dataclasses.replace(sim, gap=dataclasses.replace(gap_preset(name), **changes))


def _differs(gap: GapConfig, names: tuple[str, ...]) -> bool:
    ref = GapConfig()
    return any(getattr(gap, n) != getattr(ref, n) for n in names)


def is_default(gap: GapConfig) -> bool:
    """True when the gap changes nothing (whatever its name)."""
    return dataclasses.replace(gap, name="none") == GapConfig()


def photometric_active(gap: GapConfig) -> bool:
    return _differs(gap, _PHOTOMETRIC + ("gamma",))


def geometric_active(gap: GapConfig) -> bool:
    return _differs(gap, _GEOMETRIC)


def world_active(gap: GapConfig) -> bool:
    return _differs(gap, ("texture_mix", "texture_contrast", "texture_scale", "light_ambient", "light_tilt_deg"))


def imu_active(gap: GapConfig) -> bool:
    return _differs(gap, _IMU + ("imu_bias0_scale", "imu_bias_walk_scale"))


def validate(gap: GapConfig, sim: SimConfig) -> None:
    """Raise IslamError for settings outside the model's domain."""
    checks = [
        (
            gap.exposure_walk >= 0 and gap.exposure_jump_sigma >= 0 and gap.exposure_jump_hz >= 0,
            "sim.gap.exposure_walk, exposure_jump_sigma and exposure_jump_hz must be >= 0",
        ),
        (
            gap.exposure_walk_tau_s > 0 and gap.exposure_lag_s >= 0,
            "sim.gap.exposure_walk_tau_s must be > 0 and exposure_lag_s >= 0",
        ),
        (gap.stereo_gain_mismatch > -0.9, "sim.gap.stereo_gain_mismatch must be > -0.9"),
        (0 <= gap.vignetting < 1, "sim.gap.vignetting must be in [0, 1)"),
        (
            gap.vignetting_centre_px >= 0 and gap.principal_point_error_px >= 0,
            "sim.gap.vignetting_centre_px and principal_point_error_px must be >= 0 (the direction comes from the seed)",
        ),
        (0.2 <= gap.gamma <= 5, "sim.gap.gamma must be in [0.2, 5]"),
        (
            0 <= gap.response_s_curve <= 1,
            "sim.gap.response_s_curve must be in [0, 1] (above 1 the curve is not monotone)",
        ),
        (
            min(gap.black_level_dn, gap.shot_noise_dn, gap.read_noise_dn, gap.prnu, gap.blur_exposure_s) >= 0,
            "sim.gap noise, black level, PRNU and blur exposure must be >= 0",
        ),
        (gap.blur_max_samples >= 2, "sim.gap.blur_max_samples must be >= 2"),
        (gap.focal_error > -0.5, "sim.gap.focal_error must be > -0.5"),
        (0 <= gap.texture_mix <= 1, "sim.gap.texture_mix must be in [0, 1]"),
        (
            gap.texture_beta >= 0 and gap.texture_contrast >= 0 and gap.texture_scale > 0,
            "sim.gap.texture_beta, texture_contrast must be >= 0 and texture_scale > 0",
        ),
        (0 <= gap.light_ambient <= 1, "sim.gap.light_ambient must be in [0, 1]"),
        (
            min(gap.gyro_scale_sigma, gap.acc_scale_sigma, gap.gyro_misalignment_rad, gap.acc_misalignment_rad) >= 0,
            "sim.gap IMU scale and misalignment sigmas must be >= 0",
        ),
        (gap.imu_bias0_scale >= 0 and gap.imu_bias_walk_scale >= 0, "sim.gap IMU bias scales must be >= 0"),
        (abs(gap.imu_time_offset_s) <= 0.04, "|sim.gap.imu_time_offset_s| must be at most 0.04 s"),
        (
            not (gap.blur_exposure_s > 0 and sim.motion_blur_samples > 1),
            "use either sim.motion_blur_samples (averaged renders) or sim.gap.blur_exposure_s, not both",
        ),
        (
            not (geometric_active(gap) and sim.flow),
            "ground-truth flow (--flow) is not written for a camera with a calibration gap; drop --flow or the "
            "sim.gap distortion / focal / principal point / rectification errors",
        ),
        (
            not (imu_active(gap) and sim.real_imu),
            "the IMU gap needs a synthetic IMU; drop --real-imu or the sim.gap IMU keys",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise IslamError(message)


# ---- plan: everything per sequence -------------------------------------------------------------


@dataclass
class GapPlan:
    """A gap realized for one sequence (N frames, output camera H x W)."""

    gap: GapConfig
    camera: PinholeCamera  # the ideal camera the rays are cast with (true intrinsics, padded)
    log_gain: np.ndarray  # [N, 2] total log gain of cam0, cam1
    analog_gain: np.ndarray  # [N] multiplier of the noise (the AE's gain share)
    exposure_s: np.ndarray  # [N] exposure time for the blur (the AE's exposure share)
    vignette: np.ndarray | None  # [H, W] float32 irradiance factor
    prnu: np.ndarray | None  # [2, H, W] float32 per-pixel gain of cam0, cam1
    map_xy: np.ndarray | None  # [H, W, 2] float32: output pixel -> pixel of `camera`'s image
    R_cam1_err: np.ndarray  # [3, 3] rotation of cam1 left in the rectified pair
    realized: dict[str, Any] = field(default_factory=dict)


def _unit_dir2(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0.0, 2.0 * np.pi)
    return np.array([np.cos(a), np.sin(a)])


def exposure_process(n: int, rate_hz: float, gap: GapConfig, rng: np.random.Generator) -> np.ndarray:
    """[n] log gain of cam0: the auto-exposure's target (a stationary Ornstein-Uhlenbeck process of std
    exposure_walk and correlation time exposure_walk_tau_s, plus a scene level redrawn with std
    exposure_jump_sigma at Poisson times of rate exposure_jump_hz), followed with a first-order lag
    exposure_lag_s, clipped to [-log 4, log 4]. Exact discretization at the frame interval."""
    dt = 1.0 / rate_hz
    a = math.exp(-dt / gap.exposure_walk_tau_s)
    z = rng.standard_normal(n)
    jumps = rng.random(n) < 1.0 - math.exp(-gap.exposure_jump_hz * dt)
    levels = rng.standard_normal(n) * gap.exposure_jump_sigma
    ou = np.empty(n)
    ou[0] = z[0] * gap.exposure_walk
    for k in range(1, n):
        ou[k] = a * ou[k - 1] + math.sqrt(1.0 - a * a) * gap.exposure_walk * z[k]
    jumps[0] = True
    scene = levels[np.maximum.accumulate(np.where(jumps, np.arange(n), 0))]
    target = ou + scene
    if gap.exposure_lag_s > 0:
        b = 1.0 - math.exp(-dt / gap.exposure_lag_s)
        out = np.empty(n)
        out[0] = target[0]
        for k in range(1, n):
            out[k] = out[k - 1] + b * (target[k] - out[k - 1])
        target = out
    return np.clip(target, -LOG_GAIN_LIMIT, LOG_GAIN_LIMIT)


def vignette_map(camera: PinholeCamera, strength: float, centre_px: np.ndarray) -> np.ndarray:
    """[H, W] float32 irradiance factor V = 1 - strength (2 r^2 - r^4), r = distance from the vignetting
    centre (principal point + centre_px) over that of the farthest image corner (which gets 1 - strength).

    Monotone in r on [0, 1] (derivative 4 strength r (r^2 - 1) <= 0), flat at the centre, the shape of
    a cos^4 falloff's first two terms."""
    H, W = camera.height_px, camera.width_px
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cu, cv = camera.cx + centre_px[0], camera.cy + centre_px[1]
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], np.float64)
    rmax = np.max(np.hypot(corners[:, 0] - cu, corners[:, 1] - cv))
    r2 = ((u - cu) ** 2 + (v - cv) ** 2) / rmax**2
    return (1.0 - strength * (2.0 * r2 - r2 * r2)).astype(np.float32)


def distort_normalized(x: np.ndarray, y: np.ndarray, k1: float, k2: float, p1: float, p2: float):
    """OpenCV's radial-tangential model on normalized coordinates."""
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def make_gap_plan(
    gap: GapConfig, camera: PinholeCamera, n_frames: int, rate_hz: float, rng: np.random.Generator
) -> GapPlan:
    """Realize `gap` for a sequence of n_frames seen by the declared `camera`."""
    H, W = camera.height_px, camera.width_px
    # calibration: the true camera differs from the declared one
    pp_dir = _unit_dir2(rng)
    f_true = 1.0 + gap.focal_error
    true = PinholeCamera(
        camera.fx * f_true,
        camera.fy * f_true,
        camera.cx + gap.principal_point_error_px * pp_dir[0],
        camera.cy + gap.principal_point_error_px * pp_dir[1],
        W,
        H,
    )
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R_err = so3_exp(axis * np.deg2rad(gap.rectification_error_deg))
    k = (gap.distortion_k1, gap.distortion_k2, gap.distortion_p1, gap.distortion_p2)
    render_cam, map_xy = true, None
    if any(c != 0.0 for c in k):
        # output pixel p shows the ray of normalized point distort(K_true^-1 p), cast by a padded camera
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        xd, yd = distort_normalized((u - true.cx) / true.fx, (v - true.cy) / true.fy, *k)
        qu, qv = xd * true.fx + true.cx, yd * true.fy + true.cy
        left = int(math.ceil(max(0.0, -qu.min()))) + 2
        top = int(math.ceil(max(0.0, -qv.min()))) + 2
        right = int(math.ceil(max(0.0, qu.max() - (W - 1)))) + 2
        bottom = int(math.ceil(max(0.0, qv.max() - (H - 1)))) + 2
        render_cam = PinholeCamera(true.fx, true.fy, true.cx + left, true.cy + top, W + left + right, H + top + bottom)
        map_xy = np.stack([qu + left, qv + top], -1).astype(np.float32)
    # photometric
    log_gain0 = exposure_process(n_frames, rate_hz, gap, rng)
    log_gain = np.stack([log_gain0, log_gain0 + math.log1p(gap.stereo_gain_mismatch)], 1)
    # the auto exposure raises exposure time and analog gain alike (half the log gain each)
    analog = np.exp(0.5 * log_gain0)
    exposure = gap.blur_exposure_s * np.exp(0.5 * log_gain0)
    vig_centre = _unit_dir2(rng) * gap.vignetting_centre_px
    vignette = vignette_map(camera, gap.vignetting, vig_centre) if gap.vignetting > 0 else None
    prnu_field = rng.standard_normal((2, H, W)).astype(np.float32)
    prnu = (1.0 + gap.prnu * prnu_field).astype(np.float32) if gap.prnu > 0 else None
    realized = {
        "preset": gap.name if gap.name != "none" else "none, with single sim.gap keys set",
        "settings": dataclasses.asdict(gap),
        "true_camera": {"fx": true.fx, "fy": true.fy, "cx": true.cx, "cy": true.cy},
        "declared_camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy},
        "distortion_k1_k2_p1_p2": list(k),
        "R_cam1_error": R_err.tolist(),
        "vignetting_centre_offset_px": vig_centre.tolist(),
        "log_gain_cam0": {"min": float(log_gain0.min()), "max": float(log_gain0.max()), "std": float(log_gain0.std())},
    }
    return GapPlan(gap, render_cam, log_gain, analog, exposure, vignette, prnu, map_xy, R_err, realized)


# ---- IMU ---------------------------------------------------------------------------------------


def imu_sensor_matrices(gap: GapConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(M_gyro, M_acc) [3, 3]: I + diag(scale errors) + off-diagonal misalignment, drawn per sequence;
    a sensor measures M @ (true rate / specific force)."""
    out = []
    for s_scale, s_mis in (
        (gap.gyro_scale_sigma, gap.gyro_misalignment_rad),
        (gap.acc_scale_sigma, gap.acc_misalignment_rad),
    ):
        M = np.eye(3) + np.diag(rng.standard_normal(3) * s_scale)
        off = rng.standard_normal((3, 3)) * s_mis
        M += off - np.diag(np.diag(off))
        out.append(M)
    return out[0], out[1]


# ---- world -------------------------------------------------------------------------------------


def spectral_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Tileable Gaussian noise with power spectrum ~ 1/f^beta (random phases), scaled to [0, 1] (1-99 %)."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2.0)
    amp[0, 0] = 0.0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    img = np.fft.irfft2(spec, s=(size, size))
    lo, hi = np.percentile(img, [1, 99])
    return np.clip((img - lo) / max(hi - lo, 1e-12), 0.0, 1.0).astype(np.float32)


def voronoi_cells(rng: np.random.Generator, size: int, n_cells: int) -> np.ndarray:
    """[size, size] int labels of a tileable Voronoi partition: the nearest of n_cells random points on the
    torus (OpenCV's distance transform with labels over 3 x 3 tiles, 5x5 L2 mask: boundaries within a
    fraction of a texel of the exact ones)."""
    pts = np.minimum((rng.random((n_cells, 2)) * size).astype(np.int64), size - 1)
    big = np.ones((3 * size, 3 * size), np.uint8)
    ids = np.full((3 * size, 3 * size), -1, np.int64)
    for dy in range(3):
        for dx in range(3):
            big[pts[:, 1] + dy * size, pts[:, 0] + dx * size] = 0
            ids[pts[:, 1] + dy * size, pts[:, 0] + dx * size] = np.arange(n_cells)
    _, labels = cv2.distanceTransformWithLabels(big, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    seeds = ids[big == 0]  # labels 1.. number the zero pixels in raster order
    return seeds[labels[size : 2 * size, size : 2 * size] - 1]


def target_family(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """A texture of the family pretraining never saw: Voronoi patches (stones, leaves, panels) of random
    albedo with dark seams, modulated by 1/f^beta noise pushed through a random contrast curve."""
    n_cells = int(rng.integers(12, 90))
    cells = voronoi_cells(rng, size, n_cells)
    albedo = rng.uniform(0.1, 0.9, n_cells).astype(np.float32)[cells]
    seam = (cells != np.roll(cells, 1, axis=1)) | (cells != np.roll(cells, 1, axis=0))  # wraps: tileable
    n = spectral_noise(rng, size, beta)
    slope = float(rng.uniform(2.0, 8.0))
    stain = 1.0 / (1.0 + np.exp(-slope * (n - float(rng.uniform(0.35, 0.65)))))
    w = float(rng.uniform(0.3, 0.7))
    img = (1.0 - w) * albedo + w * stain
    img = np.where(seam, 0.6 * img, img)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def gap_textures(textures: dict[str, MipTexture], gap: GapConfig, rng: np.random.Generator) -> dict[str, MipTexture]:
    """Each material's texture with the target family mixed in (at equal mean and std-dev), its contrast
    scaled around its mean, and its tile size scaled."""
    out = {}
    for name in sorted(textures):
        tex = textures[name]
        base = tex.levels[0].astype(np.float64)
        mu, sd = base.mean(), base.std()
        dev = base - mu
        if gap.texture_mix > 0:
            g = target_family(rng, base.shape[0], gap.texture_beta).astype(np.float64)
            g_dev = (g - g.mean()) * (sd / max(g.std(), 1e-9))
            dev = (1.0 - gap.texture_mix) * dev + gap.texture_mix * g_dev
        img = np.clip(mu + gap.texture_contrast * dev, 0.0, 1.0).astype(np.float32)
        out[name] = build_mip(img, tex.metres_per_tile * gap.texture_scale)
    return out


def gap_world(world: World, gap: GapConfig, rng: np.random.Generator) -> World:
    """The world with its light tilted by light_tilt_deg (azimuth from rng) and the ambient share changed."""
    light = np.asarray(world.light_dir_world, np.float64)
    az = rng.uniform(0.0, 2.0 * np.pi)
    perp = np.cross(light, [np.cos(az), np.sin(az), 0.0])
    if np.linalg.norm(perp) < 1e-9:
        perp = np.cross(light, [1.0, 0.0, 0.0])
    perp /= np.linalg.norm(perp)
    light = so3_exp(perp * np.deg2rad(gap.light_tilt_deg)) @ light
    return dataclasses.replace(
        world,
        light_dir_world=(float(light[0]), float(light[1]), float(light[2])),
        shade_ambient=gap.light_ambient,
        shade_diffuse=1.0 - gap.light_ambient,
    )


# ---- per image ---------------------------------------------------------------------------------


@njit(cache=True, nogil=True, error_model="numpy")
def _project(R, t, j, X0, X1, X2, far, fx, fy, cx, cy):
    """Pixel of the point X (a direction when far) in the camera of sample j; w <= 1e-3: behind (ok False)."""
    x = R[j, 0, 0] * X0 + R[j, 0, 1] * X1 + R[j, 0, 2] * X2
    y = R[j, 1, 0] * X0 + R[j, 1, 1] * X1 + R[j, 1, 2] * X2
    w = R[j, 2, 0] * X0 + R[j, 2, 1] * X1 + R[j, 2, 2] * X2
    if not far:
        x += t[j, 0]
        y += t[j, 1]
        w += t[j, 2]
    if w > 1e-3:
        return fx * x / w + cx, fy * y / w + cy, True
    return 0.0, 0.0, False


@njit(cache=True, nogil=True, error_model="numpy")
def _motion_blur(img, depth, fx, fy, cx, cy, R, t, max_samples, out):
    """out[v, u] = mean over exposure samples of img at the projection of pixel (u, v)'s surface point
    into the camera at that sample time (R [M, 3, 3], t [M, 3]: T_cam_j_cam_mid, M odd, symmetric in time).

    For a static scene the image at sample time j is img warped by that motion; to first order its value
    at a pixel is img at the point the pixel's surface moves to (sample times are symmetric). The number
    of samples per pixel follows the distance (px) between the path's two ends, from 1 (no motion: out =
    img exactly) to max_samples, spread evenly over the M poses; depth 0 (sky) is a point at infinity."""
    H, W = img.shape
    M = R.shape[0]
    for v in range(H):
        b = (v - cy) / fy
        for u in range(W):
            a = (u - cx) / fx
            z = depth[v, u]
            far = not z > 0.0
            X0 = a * z if not far else a
            X1 = b * z if not far else b
            X2 = z if not far else 1.0
            xa, ya, oka = _project(R, t, 0, X0, X1, X2, far, fx, fy, cx, cy)
            xb, yb, okb = _project(R, t, M - 1, X0, X1, X2, far, fx, fy, cx, cy)
            length = math.sqrt((xb - xa) ** 2 + (yb - ya) ** 2) if (oka and okb) else 0.0
            n = min(max_samples, int(math.ceil(length)) + 1)
            if n <= 1:
                out[v, u] = img[v, u]
                continue
            acc = 0.0
            cnt = 0
            for i in range(n):
                j = int(round(i * (M - 1) / (n - 1)))
                px, py, ok = _project(R, t, j, X0, X1, X2, far, fx, fy, cx, cy)
                if not ok:
                    continue
                px = min(max(px, 0.0), W - 1.0)
                py = min(max(py, 0.0), H - 1.0)
                x0 = min(int(px), W - 2)
                y0 = min(int(py), H - 2)
                fxr = px - x0
                fyr = py - y0
                top = img[y0, x0] * (1.0 - fxr) + img[y0, x0 + 1] * fxr
                bot = img[y0 + 1, x0] * (1.0 - fxr) + img[y0 + 1, x0 + 1] * fxr
                acc += top * (1.0 - fyr) + bot * fyr
                cnt += 1
            out[v, u] = acc / cnt if cnt > 0 else img[v, u]


def motion_blur(
    img: np.ndarray, depth_m: np.ndarray, camera: PinholeCamera, T_cam_j_cam_mid: np.ndarray, max_samples: int
) -> np.ndarray:
    """Blur img [H, W] float32 along the per-pixel motion of T_cam_j_cam_mid [M, 4, 4] (M odd, symmetric
    sample times around the mid-exposure pose). Returns float32 [H, W]."""
    out = np.empty_like(img, dtype=np.float32)
    T = np.ascontiguousarray(T_cam_j_cam_mid, np.float64)
    _motion_blur(
        np.ascontiguousarray(img, np.float32),
        np.ascontiguousarray(depth_m, np.float32),
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        np.ascontiguousarray(T[:, :3, :3]),
        np.ascontiguousarray(T[:, :3, 3]),
        int(max_samples),
        out,
    )
    return out


def response(x: np.ndarray, gamma: float, s_curve: float) -> np.ndarray:
    """Camera response on [0, 1]: u = x^(1/gamma), then u - s sin(2 pi u) / (2 pi) (monotone for s <= 1,
    slope 1 + s at mid grey and 1 - s at the ends: more mid-tone contrast, compressed toe and shoulder)."""
    u = np.power(x, 1.0 / gamma, dtype=np.float32) if gamma != 1.0 else x
    if s_curve > 0:
        u = u - np.float32(s_curve / (2.0 * np.pi)) * np.sin(np.float32(2.0 * np.pi) * u)
    return u


@njit(cache=True, nogil=True, error_model="numpy")
def _sensor(irr, scale, vignette, prnu, z, z2, shot_var, read_var, black, inv_gamma, s_curve, extra_noise, out):
    """The per-pixel chain of sensor_image (one pass): linear DN -> noise -> black -> clip -> response -> 8 bit."""
    H, W = irr.shape
    k = s_curve / (2.0 * math.pi)
    for v in range(H):
        for u in range(W):
            x = irr[v, u] * scale * vignette[v, u] * prnu[v, u]
            if shot_var > 0.0 or read_var > 0.0:
                x += math.sqrt(shot_var * max(x, 0.0) + read_var) * z[v, u]
            x = min(max(x + black, 0.0), 255.0) / 255.0
            if inv_gamma != 1.0:
                x = x**inv_gamma
            if k != 0.0:
                x -= k * math.sin(2.0 * math.pi * x)
            y = x * 255.0
            if extra_noise > 0.0:
                y += z2[v, u] * extra_noise
            out[v, u] = np.uint8(min(max(round(y), 0.0), 255.0))


def sensor_image(
    gp: GapPlan,
    irradiance: np.ndarray,
    k: int,
    side: int,
    seed: int,
    extra_gain: float = 1.0,
    extra_noise_dn: float = 0.0,
) -> np.ndarray:
    """8-bit image [H, W] from irradiance [H, W] (the render, blurred and resampled; 1 = full scale at unit
    gain) of frame k, camera side (0 = cam0, 1 = cam1).

    DN = 255 irradiance x gain x vignette x PRNU; + sqrt(shot^2 a DN / 128 + (read a)^2) N(0, 1) (a: the
    frame's analog gain); + black level; clipped to [0, 255]; 255 response(DN / 255); rounded.
    extra_gain / extra_noise_dn carry sim.exposure_change and sim.image_noise_dn (the latter added
    after the response, in grey levels, as without a gap). Noise from a generator seeded by
    (seed, 2000 + side, k)."""
    g = gp.gap
    H, W = irradiance.shape
    ones = np.ones((1, 1), np.float32)
    vignette = gp.vignette if gp.vignette is not None else np.broadcast_to(ones, (H, W))
    prnu = gp.prnu[side] if gp.prnu is not None else np.broadcast_to(ones, (H, W))
    rng = np.random.default_rng([seed, 2000 + side, k])
    noisy = g.shot_noise_dn > 0 or g.read_noise_dn > 0
    z = rng.standard_normal((H, W), dtype=np.float32) if noisy else np.broadcast_to(ones, (H, W))
    z2 = rng.standard_normal((H, W), dtype=np.float32) if extra_noise_dn > 0 else np.broadcast_to(ones, (H, W))
    a = float(gp.analog_gain[k])
    out = np.empty((H, W), np.uint8)
    _sensor(
        np.ascontiguousarray(irradiance, np.float32),
        255.0 * extra_gain * math.exp(gp.log_gain[k, side]),
        vignette,
        prnu,
        z,
        z2,
        g.shot_noise_dn**2 * a / MID_GREY_DN,
        (g.read_noise_dn * a) ** 2,
        float(g.black_level_dn),
        1.0 / g.gamma,
        float(g.response_s_curve),
        float(extra_noise_dn),
        out,
    )
    return out


def resample(gp: GapPlan, intensity: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The render of gp.camera brought to the output pixels (residual distortion): bilinear for the
    intensity (as a rectification remap does), nearest for the depth."""
    if gp.map_xy is None:
        return intensity, depth_m
    mx, my = gp.map_xy[..., 0], gp.map_xy[..., 1]
    img = cv2.remap(intensity, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dep = cv2.remap(depth_m, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return img, dep


__all__ = [
    "GAP_PRESETS",
    "GapPlan",
    "gap_preset",
    "preset_overrides",
    "with_gap",
    "is_default",
    "validate",
    "make_gap_plan",
    "exposure_process",
    "vignette_map",
    "distort_normalized",
    "imu_sensor_matrices",
    "spectral_noise",
    "voronoi_cells",
    "target_family",
    "gap_textures",
    "gap_world",
    "motion_blur",
    "response",
    "sensor_image",
    "resample",
]
