"""Synthetic training pairs for the pose network: procedural scenes, random cameras, flow with motion labels.

Every pair comes from a PROCEDURAL trajectory (sim/profiles.py room flights and street drives
with their own seeds), never from a recorded ground truth: those are for evaluation. A pair is
two camera poses a, b on the trajectory (a random frame gap, a small random extra motion, and
sometimes reversed), seen by a random rectified camera: random 1/4-resolution size and random
intrinsics (fx != fy is common: the pipeline resizes e.g. KITTI's 1241x376 to 640x448), so the
intrinsics layer sees many cameras.

Two kinds of flow input, both at 1/4 of the working resolution (what `StereoVO` feeds the net):
- 'gt': geometric flow from a depth render of view a at 1/4 resolution and the relative motion
  (points at infinity, sky, take the rotation-only flow), degraded by `degrade_flow` to look like
  DIS: smoothing across motion boundaries, correlated and white noise, blobs of outliers.
  Cheap (one small render per pair).
- 'dis': both views rendered at the working resolution, the configured flow estimator (OpenCV DIS)
  between them through `flow.flow_on_grid`, the chain of `StereoVO.pair_inputs` (the images shrunk
  by frontend.vo.flow_compute_scale, the flow pooled to the 1/4 grid). Expensive (two renders).

Label: the camera motion T_cam_a_cam_b (pose of b in a) as a rotation vector omega [3] and a
translation t [3] (m); the network is trained on the unit direction t / |t|.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from islam_gtsam.config import VOConfig
from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.frontend.flow import (
    DISFlow,
    FlowEstimator,
    flow_on_grid,
    make_flow_estimator,
)
from islam_gtsam.frontend.vo import auto_compute_scale
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp, so3_log
from islam_gtsam.sim.profiles import camera_preset, room_flight, street_drive
from islam_gtsam.sim.render import pixel_rays, render
from islam_gtsam.sim.textures import MipTexture, make_material_textures
from islam_gtsam.sim.world import World, room_world, street_world

log = logging.getLogger(__name__)

FACTOR = 4  # flow and pose at 1/4 of the working resolution (TartanVO, StereoVO)
# 1/4-resolution image sizes (w, h) and their sampling weights: the default 640x448 working size
# (160 x 112) dominates; 160 x 48 is KITTI's 1241x376 at a 640x192 working size (its aspect kept);
# the others teach the network that the image size is not fixed.
Q_SIZES = ((160, 112), (160, 48), (128, 96), (192, 96), (112, 80))
Q_SIZE_WEIGHTS = (0.45, 0.2, 0.1, 0.15, 0.1)
ALL_MATERIALS = ("asphalt", "brick", "car", "ceiling", "floor_tiles", "plaster", "poster", "wood")


@dataclass(frozen=True)
class Scene:
    """A procedural world and the camera trajectory through it: T_world_cam [K, 4, 4] at rate_hz."""

    kind: str
    world: World
    textures: dict[str, MipTexture]
    T_world_cam: np.ndarray
    rate_hz: float
    frame_dt_s: float  # the camera interval of this kind of platform (EuRoC 20 Hz, KITTI 10 Hz)


@dataclass(frozen=True)
class PairSample:
    """One training/evaluation pair: flow [2, h, w] float32 (1/4-res px), K [3, 3] at that resolution,
    omega [3] rad and t [3] m of T_cam_a_cam_b, and which flow it is ('gt' or 'dis')."""

    flow: np.ndarray
    K: np.ndarray
    omega: np.ndarray
    t: np.ndarray
    source: str


def make_textures(rng: np.random.Generator) -> dict[str, MipTexture]:
    """One texture per material (the costly part of a scene: shared by several scenes)."""
    return make_material_textures(rng, ALL_MATERIALS)


def make_scene(rng: np.random.Generator, kind: str, textures: dict[str, MipTexture], duration_s: float = 20.0) -> Scene:
    """A room flight or street drive (sim/profiles.py) and the world built around it."""
    rate = 200.0
    if kind == "room":
        preset = camera_preset("euroc")
        _, T_wb = room_flight(duration_s, rng, preset.T_body_cam0, rate_hz=rate)
        T_wc = T_wb @ preset.T_body_cam0
        path = np.concatenate([T_wb[::10, :3, 3], T_wc[::10, :3, 3]])
        world = room_world(path, rng, n_clutter=int(rng.integers(10, 40)))
        return Scene(kind, world, textures, T_wc, rate, 0.05)
    if kind == "street":
        preset = camera_preset("kitti")
        _, T_wb = street_drive(duration_s, rng, preset.T_body_cam0, preset.body_height_m, rate_hz=rate)
        world = street_world(T_wb[::10, :3, 3], rng, preset.body_height_m)
        return Scene(kind, world, textures, T_wb @ preset.T_body_cam0, rate, 0.1)
    raise ValueError(f"unknown scene kind {kind!r}")


def random_camera_q(rng: np.random.Generator, size_q: tuple[int, int]) -> PinholeCamera:
    """Random rectified intrinsics at 1/4 resolution of size (w, h).

    Horizontal FOV of the working image 60-100 deg; fy / fx from 0.8 to 2.5 (non-uniform resizes of
    wide sensors to the working size); principal point within 8 % of the centre.
    """
    w, h = size_q
    hfov = np.deg2rad(rng.uniform(60.0, 100.0))
    fx = 0.5 * w / np.tan(0.5 * hfov)
    fy = fx * float(np.exp(rng.uniform(np.log(0.8), np.log(2.5))))
    cx = (w - 1) / 2 + rng.uniform(-0.08, 0.08) * w
    cy = (h - 1) / 2 + rng.uniform(-0.08, 0.08) * h
    return PinholeCamera(float(fx), float(fy), float(cx), float(cy), w, h)


def _random_twist(rng: np.random.Generator, sigma_rot: float, sigma_t_m: float) -> np.ndarray:
    return make_se3(so3_exp(rng.normal(0.0, sigma_rot, 3)), rng.normal(0.0, sigma_t_m, 3))


def sample_poses(rng: np.random.Generator, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Two camera poses (T_world_cam_a, T_world_cam_b) of one pair.

    The gap is the platform's frame interval times log-uniform(0.5, 3) (slow to fast motion);
    a small random extra motion decorrelates rotation from translation direction; one pair in
    four is reversed (backward motion).
    """
    K = len(scene.T_world_cam)
    gap = max(1, int(round(scene.frame_dt_s * scene.rate_hz * np.exp(rng.uniform(np.log(0.5), np.log(3.0))))))
    i = int(rng.integers(0, K - gap))
    T_a, T_b = scene.T_world_cam[i], scene.T_world_cam[i + gap]
    if scene.kind == "room":
        T_b = T_b @ _random_twist(rng, 0.02, 0.02)
    else:
        T_b = T_b @ _random_twist(rng, 0.008, 0.05)
    if rng.random() < 0.25:
        T_a, T_b = T_b, T_a
    return T_a, T_b


def motion_label(T_world_cam_a: np.ndarray, T_world_cam_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(omega [3], t [3]) of T_cam_a_cam_b = T_world_cam_a^-1 T_world_cam_b."""
    T = invert_se3(T_world_cam_a) @ T_world_cam_b
    return so3_log(T[:3, :3]), T[:3, 3].copy()


def geometric_flow(camera: PinholeCamera, depth_m: np.ndarray, T_cam_b_cam_a: np.ndarray) -> np.ndarray:
    """Flow [2, H, W] (px) of view a to b; depth 0 (sky) is a point at infinity (rotation only).

    Points that end behind camera b get zero flow (nothing to match there).
    """
    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    z = depth_m.astype(np.float64)
    far = z <= 0
    R, t = T_cam_b_cam_a[:3, :3], T_cam_b_cam_a[:3, 3]
    # X_b = R X_a + t with X_a = z ray; for far points only the direction R ray counts
    Xb = ray @ R.T * np.where(far, 1.0, z)[..., None] + np.where(far, 0.0, 1.0)[..., None] * t
    zb = Xb[..., 2]
    ok = zb > 1e-3
    zs = np.where(ok, zb, 1.0)
    flow = np.stack([camera.fx * Xb[..., 0] / zs + camera.cx - u, camera.fy * Xb[..., 1] / zs + camera.cy - v], 0)
    flow[:, ~ok] = 0.0
    return flow.astype(np.float32)


def degrade_flow(rng: np.random.Generator, flow: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Make geometric flow [2, h, w] look like pooled DIS flow: smoothed, noisy, with outlier blobs.

    DIS is a coarse-to-fine patch method with variational refinement: its errors are spatially
    smooth, motion boundaries are blurred, textureless and far regions are filled in from their
    neighbours, and whole patches sometimes lock onto a wrong match. The magnitudes are drawn per
    pair so the network sees clean and bad estimates (calibrated against DIS on rendered pairs:
    docs/pretraining.md).
    """
    h, w = depth_m.shape
    out = flow.copy()
    # large displacements (beyond DIS's coarsest pyramid search) are underestimated, towards a
    # heavily smoothed flow; textureless sky is filled in from its surroundings
    smooth = np.stack([cv2.GaussianBlur(c, (0, 0), max(h, w) / 8.0) for c in out])
    mag_px = np.linalg.norm(flow, axis=0)
    lost = np.clip((mag_px - rng.uniform(3.0, 8.0)) / 4.0, 0.0, 1.0)
    if rng.random() < 0.6:
        lost = np.maximum(lost, (depth_m <= 0).astype(np.float32))
    out = out * (1.0 - lost) + smooth * lost
    sigma_blur = rng.uniform(0.3, 1.5)
    out = np.stack([cv2.GaussianBlur(c, (0, 0), sigma_blur) for c in out])
    # correlated error: a low-resolution random field, upsampled, scaled with the flow magnitude
    mag = float(np.median(np.linalg.norm(flow, axis=0))) + 0.2
    for c in range(2):
        coarse = rng.normal(0.0, 1.0, (max(2, h // 16), max(2, w // 16))).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        out[c] += field * rng.uniform(0.02, 0.12) * mag
    out += rng.normal(0.0, rng.uniform(0.02, 0.15), out.shape).astype(np.float32)
    for _ in range(int(rng.poisson(1.5))):  # outlier blobs: a patch moved by a wrong offset
        bw, bh = int(rng.integers(3, max(4, w // 5))), int(rng.integers(3, max(4, h // 5)))
        x0, y0 = int(rng.integers(0, w - bw + 1)), int(rng.integers(0, h - bh + 1))
        out[:, y0 : y0 + bh, x0 : x0 + bw] += rng.normal(0.0, 0.5 * mag + 0.5, (2, 1, 1)).astype(np.float32)
    return out


def _image_u8(rng: np.random.Generator, intensity: np.ndarray, gain: float) -> np.ndarray:
    img = intensity * 255.0 * gain + rng.normal(0.0, rng.uniform(0.0, 2.0), intensity.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def sample_gt_pair(rng: np.random.Generator, scene: Scene, size_q: tuple[int, int], degrade: bool = True) -> PairSample:
    """A pair with degraded geometric flow at 1/4 resolution (one small depth render)."""
    cam = random_camera_q(rng, size_q)
    T_a, T_b = sample_poses(rng, scene)
    depth = render(scene.world, scene.textures, cam, T_a, pixel_rays(cam)).depth_m
    flow = geometric_flow(cam, depth, invert_se3(T_b) @ T_a)
    if degrade:
        flow = degrade_flow(rng, flow, depth)
    omega, t = motion_label(T_a, T_b)
    return PairSample(flow, cam.K.astype(np.float32), omega, t, "gt")


def working_camera(cam_q: PinholeCamera) -> PinholeCamera:
    """The working-resolution camera whose 1/4 resize is cam_q (pixel-corner convention, as PinholeCamera.resized)."""
    return PinholeCamera(
        cam_q.fx * FACTOR,
        cam_q.fy * FACTOR,
        (cam_q.cx + 0.5) * FACTOR - 0.5,
        (cam_q.cy + 0.5) * FACTOR - 0.5,
        cam_q.width_px * FACTOR,
        cam_q.height_px * FACTOR,
    )


def sample_dis_pair(
    rng: np.random.Generator,
    scene: Scene,
    size_q: tuple[int, int],
    dis: FlowEstimator,
    compute_scale: int | None = None,
) -> PairSample:
    """A pair with estimated flow (`dis`: OpenCV DIS or any FlowEstimator) between two renders at
    the working resolution, brought to the 1/4 grid exactly as StereoVO.pair_inputs does it
    (`flow.flow_on_grid`: the estimator on the images shrunk by `compute_scale`, default the
    configured frontend.vo.flow_compute_scale, then average-pooled to the grid).
    """
    cam_q = random_camera_q(rng, size_q)
    cam = working_camera(cam_q)
    if compute_scale is None:
        # what StereoVO uses at this working width (0 = auto)
        compute_scale = auto_compute_scale(VOConfig().flow_compute_scale, int(cam.width_px))
    rays = pixel_rays(cam)
    T_a, T_b = sample_poses(rng, scene)
    gain = float(np.exp(rng.normal(0.0, 0.15)))
    img_a = _image_u8(rng, render(scene.world, scene.textures, cam, T_a, rays).intensity, gain)
    img_b = _image_u8(
        rng, render(scene.world, scene.textures, cam, T_b, rays).intensity, gain * float(np.exp(rng.normal(0.0, 0.03)))
    )
    flow = flow_on_grid(dis, img_a, img_b, FACTOR, compute_scale)[0].numpy()
    omega, t = motion_label(T_a, T_b)
    return PairSample(flow, cam_q.K.astype(np.float32), omega, t, "dis")


def configured_flow() -> FlowEstimator:
    """The flow estimator the pipeline runs by default (frontend.vo's flow and DIS preset), built
    the way `build_vo` builds it, so DIS pairs follow any change of flow.py or of the defaults."""
    vo = VOConfig()
    return DISFlow(vo.dis_preset) if vo.flow == "dis" else make_flow_estimator(vo.flow)


def stack_pairs(pairs: list[PairSample]) -> dict[str, torch.Tensor]:
    """Pairs of one size -> flow [B, 2, h, w], K [B, 3, 3], omega [B, 3], t [B, 3] (float32)."""
    return {
        "flow": torch.from_numpy(np.stack([p.flow for p in pairs])).float(),
        "K": torch.from_numpy(np.stack([p.K for p in pairs])).float(),
        "omega": torch.from_numpy(np.stack([p.omega for p in pairs])).float(),
        "t": torch.from_numpy(np.stack([p.t for p in pairs])).float(),
    }


def seeds(seed: int) -> dict[str, int]:
    """Independent streams per purpose, so e.g. the held-out data never depends on the training data's size."""
    names = ("posenet_data", "posenet_eval", "posenet_train", "imu_data", "imu_eval", "imu_train")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {n: int(c.generate_state(1)[0]) for n, c in zip(names, children)}
