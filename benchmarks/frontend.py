"""The front-end alone: VO and IMU trajectories on synthetic sequences, module frame rates, real KITTI pairs.

Part 1, synthetic sequences rendered by `islam_gtsam.sim` along real ground truths (EuRoC V1_01
with the EuRoC-like camera, KITTI 00 with the KITTI-like camera, small renders, synthetic IMU
with EuRoC ADIS16448 noise and random initial biases):
- ATE (SE(3) Umeyama, `islam_gtsam.evaluation`) of VO alone: the body-frame VO motions
  T_bk_bk+1 (pose net + stereo scale) chained from the first ground-truth pose; a flagged pair
  is the identity, as the pipeline passes it on;
- ATE of IMU alone: preintegrated intervals dead-reckoned with gravity from the first
  ground-truth state (pose and velocity), with the biases the front-end knows (none: raw IMU,
  or the shipped denoiser), and with the true initial biases as a reference;
- per-pair errors of the pose net (rotation, translation direction) and of the stereo scale,
  both with the pose net's (R, t) and with the ground-truth (R, t) (the scale corrector alone);
- frame rates of flow, disparity, pose net, scale corrector and IMU module on these sequences.
Part 2, the real KITTI 06 frames of shared/data (pairs 12->13 and 435->436, the right image of 12),
at the default 640x448 working size and at 640x192 (KITTI's aspect, as tests/test_pipeline.py runs it):
relative-pose errors of (a) the pose net + scale corrector and (b) the ground-truth rotation
and direction + scale corrector, against the KITTI ground truth. Only frame 12 has a right image,
so the stereo scale exists for 12->13 only; 435->436 gets rotation and direction errors.

Networks: the shipped checkpoints (islam_gtsam/checkpoints/posenet.pt, imu_denoiser.pt) when
present, else the untrained models (the table says which). Renders are cached in --cache.

Usage:
    .venv/bin/python benchmarks/frontend.py [--quick] [--cache DIR] [--json out.json] [--posenet CKPT] [--kitti-only]
        [--untrained-denoiser]
Timings on a shared machine are noisy: report the command, the load and the machine with them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import platform
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from islam_gtsam.geometry.lie import compose_chain

log = logging.getLogger("benchmarks.frontend")

DEFAULT_CACHE = Path(tempfile.gettempdir()) / "islam-gtsam-frontend-bench"
VO_BATCH = 16


@dataclass(frozen=True)
class SynthSpec:
    """One synthetic sequence: a real ground truth followed by the simulator."""

    name: str
    trajectory: str  # relative to ISLAM_DATA
    camera: str  # simulator camera preset
    width_px: int
    height_px: int
    start_s: float
    duration_s: float
    quick_duration_s: float
    preset: str  # config preset the front-end runs with


SYNTH = (
    SynthSpec(
        "EuRoC V1_01 (synthetic)", "euroc/groundtruth/V1_01_easy.txt", "euroc", 320, 224, 10.0, 10.0, 4.0, "synthetic"
    ),
    SynthSpec("KITTI 00 (synthetic)", "kitti/poses/00.txt", "kitti", 620, 188, 0.0, 10.0, 4.0, "synthetic"),
)


# ------------------------------------------------------------------------------------------ timing
@dataclass
class Clock:
    """Accumulated wall and process-CPU seconds of `calls` calls covering `frames` frames."""

    wall_s: float = 0.0
    cpu_s: float = 0.0
    frames: int = 0

    def __enter__(self):
        self._t0, self._c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall_s += time.perf_counter() - self._t0
        self.cpu_s += time.process_time() - self._c0

    def rate(self) -> str:
        if self.frames == 0 or self.wall_s <= 0:
            return "n/a"
        return (
            f"{1e3 * self.wall_s / self.frames:.1f} ms/frame wall ({self.frames / self.wall_s:.1f} fps), "
            f"{1e3 * self.cpu_s / self.frames:.1f} ms CPU ({self.frames / max(self.cpu_s, 1e-9):.1f} fps/CPU-s)"
        )


class TimedEstimator:
    """A flow or disparity estimator whose `estimate` calls are timed (same interface)."""

    def __init__(self, inner, clock: Clock):
        self.inner, self.clock, self.name = inner, clock, inner.name

    def estimate(self, a, b):
        with self.clock:
            out = self.inner.estimate(a, b)
        self.clock.frames += 1
        return out


class TimedModule(nn.Module):
    """Wraps the pose network; every forward is timed and counted by its batch size."""

    def __init__(self, inner: nn.Module, clock: Clock):
        super().__init__()
        self.inner, self.clock = inner, clock

    def forward(self, flow, intrinsics):
        with self.clock:
            out = self.inner(flow, intrinsics)
        self.clock.frames += int(flow.shape[0])
        return out


# ------------------------------------------------------------------------------------------ data
def render_cached(spec: SynthSpec, cache: Path, quick: bool, seed: int = 0) -> Path:
    """Render `spec` into cache/<slug>-<hash> once; later calls reuse the complete folder."""
    from islam_gtsam.config import load_config
    from islam_gtsam.paths import data_root
    from islam_gtsam.sim.synth import synthesize

    sim = dataclasses.replace(
        load_config().sim,
        trajectory=str(data_root() / spec.trajectory),
        camera=spec.camera,
        width_px=spec.width_px,
        height_px=spec.height_px,
        start_s=spec.start_s,
        duration_s=spec.quick_duration_s if quick else spec.duration_s,
    )
    key = hashlib.sha256(json.dumps([dataclasses.asdict(sim), seed], sort_keys=True).encode()).hexdigest()[:10]
    slug = spec.name.split(" (")[0].lower().replace(" ", "_")
    out = cache / f"{slug}-{'quick' if quick else 'full'}-{key}"
    if (out / "metadata.json").is_file():
        return out
    log.warning(
        "rendering %s (%.0f s of %s) into %s; later runs reuse it", spec.name, sim.duration_s, spec.trajectory, out
    )
    cache.mkdir(parents=True, exist_ok=True)
    return synthesize(out, sim, seed)  # resumes an interrupted render of the same settings


def load_networks(cfg, untrained_denoiser: bool = False):
    """(posenet, denoiser, posenet source, denoiser source): shipped checkpoints, else untrained models.

    The pipeline's own loader, so the benchmark runs exactly the models `islam-gtsam run` would;
    untrained_denoiser skips the denoiser checkpoint (e.g. while it is being retrained).
    """
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import (
        denoiser_prior,
        load_model,
        posenet_kwargs,
    )

    posenet, pose_src = load_model("posenet", cfg.frontend.vo.pose_checkpoint, lambda c: PoseNet(**posenet_kwargs(c)))
    prior = denoiser_prior(cfg)
    if untrained_denoiser:
        denoiser, den_src = ImuDenoiser(**prior), "untrained (--untrained-denoiser)"
    else:
        denoiser, den_src = load_model(
            "imu_denoiser", cfg.frontend.imu.denoiser_checkpoint, lambda c: ImuDenoiser(**{**prior, **c})
        )
    return posenet.eval(), denoiser.eval(), _short(pose_src), _short(den_src)


def _short(source: str) -> str:
    return Path(source).name if source.endswith(".pt") else source


# ------------------------------------------------------------------------------------------ geometry
def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Angle of R_est^T R_true [N] (deg) for [N, 3, 3] rotations."""
    from islam_gtsam.evaluation.metrics import rotation_angle_deg

    return rotation_angle_deg(np.swapaxes(R_est, 1, 2) @ R_true)


def direction_error_deg(t_est: np.ndarray, t_true: np.ndarray) -> np.ndarray:
    """Angle between translations [N, 3] (deg)."""
    a = t_est / np.linalg.norm(t_est, axis=1, keepdims=True)
    b = t_true / np.linalg.norm(t_true, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(1)))


def chain(T0: np.ndarray, T_rel: np.ndarray) -> np.ndarray:
    """T_world_body [K + 1, 4, 4] from T0 and relative motions T_bk_bk+1 [K, 4, 4]."""
    return compose_chain(T0, np.asarray(T_rel))


def dead_reckon(
    T0: np.ndarray,
    v0: np.ndarray,
    dt_s: np.ndarray,
    dR: np.ndarray,
    dp: np.ndarray,
    dv: np.ndarray,
    gravity_world: np.ndarray,
) -> np.ndarray:
    """IMU alone: T_world_body [K + 1, 4, 4] from the first state and body-frame-k deltas [K, ...].

    p+ = p + v dt + 1/2 g dt^2 + R dp,  v+ = v + g dt + R dv,  R+ = R dR (DESIGN.md section 2).
    """
    T = np.tile(np.eye(4), (len(dt_s) + 1, 1, 1))
    T[0] = T0
    v = np.asarray(v0, dtype=np.float64).copy()
    for k, dt in enumerate(dt_s):
        R, p = T[k, :3, :3], T[k, :3, 3]
        T[k + 1, :3, 3] = p + v * dt + 0.5 * gravity_world * dt**2 + R @ dp[k]
        T[k + 1, :3, :3] = R @ dR[k]
        v = v + gravity_world * dt + R @ dv[k]
    return T


def ate_se3_m(t_ns: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray) -> float:
    """ATE RMSE (m) after SE(3) Umeyama alignment, through islam_gtsam.evaluation (evo)."""
    from islam_gtsam.evaluation import align, as_trajectory, associate, ate

    pair = associate(as_trajectory((t_ns, T_gt), "gt"), as_trajectory((t_ns, T_est), "est"))
    aligned, _ = align(pair, "se3")
    return ate(pair.T_gt, aligned)[0]["rmse"]


# ------------------------------------------------------------------------------------------ part 1
@dataclass
class SynthResult:
    spec: SynthSpec
    frames: int
    path_m: float
    rows: list[tuple[str, str]] = field(default_factory=list)


def run_vo(vo, sequence, T_cam_true: np.ndarray, clocks: dict[str, Clock]):
    """VO of every pair, batched like StereoVO.measure, plus the ground-truth-motion scale.

    T_cam_true: [K, 4, 4] true T_cam0k_cam0k+1. Returns dict of numpy arrays.
    """
    from islam_gtsam.frontend.posenet import invert_motion
    from islam_gtsam.frontend.scale import scale_mask, solve_scale
    from islam_gtsam.frontend.vo import PairInputs

    N = len(sequence)
    dt = torch.as_tensor(np.diff(sequence.t_ns) * 1e-9)
    outs, oracle_s, oracle_valid, pending = [], [], [], []
    prev_left, prev_right = sequence.stereo(0)
    for k in range(N - 1):
        left, right = sequence.stereo(k + 1)
        with clocks["VO pair"]:
            pending.append(vo.pair_inputs(prev_left, left, prev_right))
        clocks["VO pair"].frames += 1
        prev_left, prev_right = left, right
        if len(pending) < VO_BATCH and k < N - 2:
            continue
        k0, batch = k + 1 - len(pending), PairInputs.stack(pending)
        pending = []
        with torch.inference_mode():
            with clocks["VO pair"]:
                outs.append(vo.forward(batch, dt[k0 : k + 1]))
            # the scale corrector alone: ground-truth (R, tau) of T_cam0k+1_cam0k, the VO's settings
            T_inv = invert_motion(torch.as_tensor(T_cam_true[k0 : k + 1], dtype=torch.float32))
            tau = T_inv[:, :3, 3] / T_inv[:, :3, 3].norm(dim=-1, keepdim=True)
            mask = scale_mask(batch.edges, batch.disparity, vo.min_disparity_px / vo.factor)
            with clocks["scale"]:
                res = solve_scale(
                    batch.flow,
                    batch.depth,
                    mask,
                    batch.K,
                    T_inv[:, :3, :3],
                    tau,
                    min_pixels=vo.min_pixels,
                    refine_iterations=vo.refine_iterations,
                    robust=vo.robust,
                    robust_scale_px=vo.robust_px_q,
                )
            clocks["scale"].frames += len(res.s)
        oracle_s.append(res.s.double().numpy())
        oracle_valid.append(res.valid.numpy())
    cat = {f: torch.cat([getattr(o, f) for o in outs]).double().numpy() for f in ("T_cam", "T_body", "t_unit", "scale")}
    cat["valid"] = torch.cat([o.valid for o in outs]).numpy().astype(bool)
    cat["oracle_scale"], cat["oracle_valid"] = np.concatenate(oracle_s), np.concatenate(oracle_valid)
    return cat


def synthetic_benchmark(spec: SynthSpec, root: Path, posenet, denoiser, denoiser_source: str = "") -> SynthResult:
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.frontend.disparity import make_disparity_estimator
    from islam_gtsam.frontend.flow import DISFlow
    from islam_gtsam.frontend.imu import build_imu_frontend
    from islam_gtsam.frontend.vo import build_vo
    from islam_gtsam.geometry.lie import invert_se3

    cfg = load_config(spec.preset)
    seq = open_sequence(root, cfg.data)
    gt = interpolate_groundtruth(seq.groundtruth, seq.t_ns)
    T_gt, t_ns = gt.T_world_body, seq.t_ns
    T_wc = T_gt @ seq.T_body_cam0
    T_cam_true = invert_se3(T_wc[:-1]) @ T_wc[1:]
    clocks = {m: Clock() for m in ("flow", "disparity", "pose net", "scale", "IMU", "VO pair")}
    flow = TimedEstimator(DISFlow(cfg.frontend.vo.dis_preset), clocks["flow"])
    disparity = TimedEstimator(make_disparity_estimator(cfg.frontend.stereo.disparity), clocks["disparity"])
    vo = build_vo(cfg, seq, TimedModule(posenet, clocks["pose net"]), flow=flow, disparity=disparity)
    out = run_vo(vo, seq, T_cam_true, clocks)
    T_vo = np.where(out["valid"][:, None, None], out["T_body"], np.eye(4))
    true_len = np.linalg.norm(T_cam_true[:, :3, 3], axis=1)
    moving = true_len > 1e-3  # a direction and a relative scale error need motion
    res = SynthResult(spec, len(seq), float(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()))
    dur = (t_ns[-1] - t_ns[0]) * 1e-9
    res.rows.append(
        (
            "frames",
            f"{len(seq)} at {seq.camera.width_px}x{seq.camera.height_px} "
            f"(VO at {cfg.data.image_width_px}x{cfg.data.image_height_px}), {dur:.1f} s, "
            f"path {res.path_m:.1f} m",
        )
    )
    res.rows.append(
        (
            "ATE VO alone (SE(3))",
            f"{ate_se3_m(t_ns, T_gt, chain(T_gt[0], T_vo)):.3f} m ({int(out['valid'].sum())}/{len(T_vo)} pairs valid)",
        )
    )
    # the same chain with the ground-truth rotation and direction and the stereo scale: the scale corrector's share
    T_cam_oracle = T_cam_true.copy()
    T_cam_oracle[:, :3, 3] *= (np.where(out["oracle_valid"], out["oracle_scale"], 0.0) / np.maximum(true_len, 1e-12))[
        :, None
    ]
    T_body_oracle = seq.T_body_cam0 @ T_cam_oracle @ invert_se3(seq.T_body_cam0)
    res.rows.append(
        (
            "ATE VO, ground-truth (R, direction) + stereo scale (reference)",
            f"{ate_se3_m(t_ns, T_gt, chain(T_gt[0], T_body_oracle)):.3f} m",
        )
    )
    rot = rotation_error_deg(out["T_cam"][:, :3, :3], T_cam_true[:, :3, :3])
    dirn = direction_error_deg(out["t_unit"][moving], T_cam_true[moving, :3, 3])
    zero_dir = direction_error_deg(np.tile([0.0, 0.0, 1.0], (int(moving.sum()), 1)), T_cam_true[moving, :3, 3])
    true_rot = rotation_error_deg(np.tile(np.eye(3), (len(rot), 1, 1)), T_cam_true[:, :3, :3])
    res.rows.append(
        (
            "pose net rotation error",
            f"median {np.median(rot):.3f} deg, mean {rot.mean():.3f} "
            f"(zero-rotation prior: median {np.median(true_rot):.3f})",
        )
    )
    res.rows.append(
        (
            "pose net direction error",
            f"median {np.median(dirn):.2f} deg, mean {dirn.mean():.2f} (+z prior: median {np.median(zero_dir):.2f})",
        )
    )
    for label, s, ok in (
        ("scale, pose net (R, t)", out["scale"], out["valid"]),
        ("scale, ground-truth (R, t)", out["oracle_scale"], out["oracle_valid"]),
    ):
        use = ok & moving
        err = 100 * np.abs(s[use] - true_len[use]) / true_len[use]
        res.rows.append(
            (
                label,
                f"abs. error median {np.median(err):.1f} %, 90 % {np.percentile(err, 90):.1f} % "
                f"({int(use.sum())} pairs valid of {int(moving.sum())})"
                if use.any()
                else "no valid pair",
            )
        )
    # IMU alone from the first ground-truth state
    T0, v0 = T_gt[0], gt.v_world[0]
    imu_rows = [("raw, zero bias", build_imu_frontend(cfg, None), None, None)]
    if denoiser is not None:
        imu_rows.append((f"denoiser ({denoiser_source})", build_imu_frontend(cfg, denoiser), None, None))
    imu_rows.append(
        ("raw, true initial biases (reference)", build_imu_frontend(cfg, None), gt.bias_gyro[0], gt.bias_acc[0])
    )
    for label, frontend, bg, ba in imu_rows:
        clock = clocks["IMU"] if label.startswith("denoiser") else Clock()
        with clock, torch.inference_mode():
            arrays = frontend.measure(seq.imu, t_ns, bg, ba).to_problem_arrays()
        clock.frames += len(t_ns) - 1
        T_imu = dead_reckon(
            T0, v0, arrays["dt_s"], arrays["dR_imu"], arrays["dp_imu"], arrays["dv_imu"], seq.gravity_world
        )
        res.rows.append((f"ATE IMU alone, {label}", f"{ate_se3_m(t_ns, T_gt, T_imu):.3f} m"))
    details = {
        "flow": f"DIS {cfg.frontend.vo.dis_preset} at the VO size",
        "disparity": f"{cfg.frontend.stereo.disparity} at half the VO size",
        "pose net": f"1/4 of the VO size, batch {VO_BATCH}",
        "scale": f"closed form + {vo.refine_iterations} robust GN steps",
        "IMU": "denoiser + preintegration + covariance, per camera interval",
        "VO pair": "resize + flow + disparity + masks + pose net + scale + checks",
    }
    for module, detail in details.items():
        res.rows.append((f"speed: {module} ({detail})", clocks[module].rate()))
    return res


# ------------------------------------------------------------------------------------------ part 2
def kitti_pair_errors(
    posenet, flow_preset: str | None = None, working_size: tuple[int, int] | None = None
) -> list[tuple[str, str, str]]:
    """Relative-pose errors on the real KITTI 06 pairs (see the module docstring); rows (pair, method, errors)."""
    rows = []
    for r in kitti_real_pairs(posenet, flow_preset, working_size=working_size):
        length = f"length {r['len_pct']:+.1f} %" if r["len_pct"] is not None else f"length n/a ({r['len_note']})"
        errs = f"rotation {r['rot_deg']:.3f} deg, direction {r['dir_deg']:.2f} deg, {length}"
        rows.append((f"{r['pair'][0]}->{r['pair'][1]}", r["method"], errs))
    return rows


def kitti_real_pairs(
    posenet, flow_preset: str | None = None, pairs=((12, 13), (435, 436)), working_size: tuple[int, int] | None = None
) -> list[dict]:
    """For each pair: the pose net + scale, the ground-truth (R, direction) + scale, and the untrained prior.

    working_size (width, height) overrides the config's (640 x 448; 640 x 192 keeps KITTI's aspect).

    Pairs whose first frame has a right image go through the whole VO (`StereoVO.forward`); others get
    the pose net on the flow alone (rotation and direction; no stereo, so no scale).
    """
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.flow import flow_on_grid
    from islam_gtsam.frontend.posenet import (
        intrinsics_layer,
        invert_motion,
        motion_matrix,
    )
    from islam_gtsam.frontend.scale import scale_mask, solve_scale
    from islam_gtsam.frontend.torch_lie import so3_exp, so3_log
    from islam_gtsam.frontend.vo import PairInputs, build_vo, resize_to
    from islam_gtsam.geometry.lie import invert_se3
    from islam_gtsam.paths import data_root

    cfg = (
        load_config("kitti")
        if working_size is None
        else load_config("kitti", {"data.image_width_px": working_size[0], "data.image_height_px": working_size[1]})
    )
    if flow_preset:
        fe = cfg.frontend
        cfg = dataclasses.replace(
            cfg, frontend=dataclasses.replace(fe, vo=dataclasses.replace(fe.vo, dis_preset=flow_preset))
        )
    seq = open_sequence(data_root() / "kitti" / "06_frames", cfg.data)
    index = list(seq.metadata["frame_index"])
    has_right = seq.metadata["has_right"]
    T_wc = seq.groundtruth.T_world_body  # body = cam0 for KITTI odometry
    vo = build_vo(cfg, seq, posenet)
    W, H = vo.working_size
    out = []
    for a, b in pairs:
        ia, ib = index.index(a), index.index(b)
        T_true = invert_se3(T_wc[a]) @ T_wc[b]  # T_cam0a_cam0b
        true_len = float(np.linalg.norm(T_true[:3, 3]))
        left_a, left_b = seq.left(ia), seq.left(ib)
        with torch.inference_mode():
            if has_right[ia]:
                inputs = vo.pair_inputs(left_a, left_b, seq.stereo(ia)[1])
                vo_out = vo.forward(PairInputs.stack([inputs]), torch.tensor([(seq.t_ns[ib] - seq.t_ns[ia]) * 1e-9]))
                omega, t_unit = vo_out.omega, vo_out.t_unit
                s_net = float(vo_out.scale[0]) if bool(vo_out.valid[0]) else None
                mask = scale_mask(inputs.edges, inputs.disparity, vo.min_disparity_px / vo.factor)

                def stereo_scale(R_c_c1: torch.Tensor, t_unit_c_c1: torch.Tensor) -> float | None:
                    """s* of the VO's scale fit for a unit camera motion T_cam0a_cam0b = (R, t)."""
                    T_inv = invert_motion(motion_matrix(so3_log(R_c_c1[None]), t_unit_c_c1[None]))
                    res = solve_scale(
                        inputs.flow,
                        inputs.depth,
                        mask,
                        inputs.K,
                        T_inv[:, :3, :3],
                        T_inv[:, :3, 3],
                        min_pixels=vo.min_pixels,
                        refine_iterations=vo.refine_iterations,
                        robust=vo.robust,
                        robust_scale_px=vo.robust_px_q,
                    )
                    return float(res.s[0]) if bool(res.valid[0]) else None

                R_true = torch.as_tensor(T_true[:3, :3], dtype=torch.float32)
                t_true_unit = torch.as_tensor(T_true[:3, 3] / true_len, dtype=torch.float32)
                R_net = so3_exp(omega)[0]
                s_gt = stereo_scale(R_true, t_true_unit)
                # which of the network's two outputs costs the scale: swap one for the truth at a time
                s_gt_rot = stereo_scale(R_true, t_unit[0])
                s_gt_dir = stereo_scale(R_net, t_true_unit)
            else:
                # the chain of StereoVO.pair_inputs: flow on the shrunk images, pooled to the 1/4 grid
                flow_q = flow_on_grid(
                    vo.flow, resize_to(left_a, W, H), resize_to(left_b, W, H), vo.factor, vo.flow_scale
                )
                K = torch.as_tensor(vo.camera_q.K, dtype=torch.float32)[None]
                omega, t_unit = posenet(flow_q, intrinsics_layer(K, *flow_q.shape[-2:]))
                s_net = s_gt = s_gt_rot = s_gt_dir = None
        T_est = motion_matrix(omega, t_unit)[0].double().numpy()  # unit translation: direction only
        pct = lambda s: None if s is None else 100.0 * (s - true_len) / true_len
        rot = float(rotation_error_deg(T_est[None, :3, :3], T_true[None, :3, :3])[0])
        dirn = float(direction_error_deg(T_est[None, :3, 3], T_true[None, :3, 3])[0])
        prior_dir = float(direction_error_deg(np.array([[0.0, 0.0, 1.0]]), T_true[None, :3, 3])[0])
        prior_rot = float(rotation_error_deg(np.eye(3)[None], T_true[None, :3, :3])[0])
        no_scale = (
            f"no right image of frame {a}: no stereo depth" if not has_right[ia] else "scale fit flagged the pair"
        )
        out.append(
            {
                "pair": (a, b),
                "method": "(a) pose net + scale corrector",
                "rot_deg": rot,
                "dir_deg": dirn,
                "len_pct": pct(s_net),
                "len_note": no_scale,
                "true_len_m": true_len,
            }
        )
        if has_right[ia]:
            out.append(
                {
                    "pair": (a, b),
                    "method": "(b) ground-truth R, direction + scale corrector",
                    "rot_deg": 0.0,
                    "dir_deg": 0.0,
                    "len_pct": pct(s_gt),
                    "len_note": "scale fit flagged the pair",
                    "true_len_m": true_len,
                }
            )
        if has_right[ia]:
            rot_net = float(rotation_error_deg(T_est[None, :3, :3], T_true[None, :3, :3])[0])
            dir_net = float(direction_error_deg(T_est[None, :3, 3], T_true[None, :3, 3])[0])
            out.append(
                {
                    "pair": (a, b),
                    "method": "(c) ground-truth R, pose-net direction + scale corrector",
                    "rot_deg": 0.0,
                    "dir_deg": dir_net,
                    "len_pct": pct(s_gt_rot),
                    "len_note": "scale fit flagged the pair",
                    "true_len_m": true_len,
                }
            )
            out.append(
                {
                    "pair": (a, b),
                    "method": "(d) pose-net R, ground-truth direction + scale corrector",
                    "rot_deg": rot_net,
                    "dir_deg": 0.0,
                    "len_pct": pct(s_gt_dir),
                    "len_note": "scale fit flagged the pair",
                    "true_len_m": true_len,
                }
            )
        out.append(
            {
                "pair": (a, b),
                "method": "identity rotation, +z direction (untrained prior)",
                "rot_deg": prior_rot,
                "dir_deg": prior_dir,
                "len_pct": None,
                "len_note": "the prior has no scale",
                "true_len_m": true_len,
            }
        )
    return out


# ------------------------------------------------------------------------------------------ main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 s excerpts instead of 10 s")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"render cache (default {DEFAULT_CACHE})")
    parser.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads (default 1: shared cores)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows (and provenance) here")
    parser.add_argument("--posenet", type=Path, default=None, help="pose-net checkpoint (default: the shipped one)")
    parser.add_argument("--kitti-only", action="store_true", help="only part 2, the real KITTI 06 pairs")
    parser.add_argument("--untrained-denoiser", action="store_true", help="do not load the denoiser checkpoint")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from islam_gtsam.config import load_config
    from islam_gtsam.errors import IslamError

    try:
        overrides = {"frontend.vo.pose_checkpoint": str(args.posenet)} if args.posenet else {}
        posenet, denoiser, pose_src, den_src = load_networks(
            load_config("synthetic", overrides), args.untrained_denoiser
        )
        rows: list[tuple[str, str, str]] = []
        for spec in () if args.kitti_only else SYNTH:
            root = render_cached(spec, args.cache, args.quick)
            result = synthetic_benchmark(spec, root, posenet, denoiser, den_src)
            rows += [(spec.name, k, v) for k, v in result.rows]
        for size in ((640, 448), (640, 192)):  # the default working size, and KITTI's aspect kept
            rows += [
                (f"KITTI 06 real {pair} at {size[0]}x{size[1]}", method, errs)
                for pair, method, errs in kitti_pair_errors(posenet, working_size=size)
            ]
    except IslamError as exc:
        raise SystemExit(f"error: {exc}") from None
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"front-end alone; pose net: {pose_src}; IMU denoiser: {den_src}; {args.threads} thread(s), "
        f"{os.cpu_count()} CPUs ({platform.machine()}), load average {load:.1f}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print("| sequence | quantity | value |\n|---|---|---|")
    for seq_name, key, value in rows:
        print(f"| {seq_name} | {key} | {value} |")
    if args.json:
        from islam_gtsam.io_utils import provenance, write_json_atomic

        write_json_atomic(
            args.json,
            {
                "posenet": pose_src,
                "denoiser": den_src,
                "quick": args.quick,
                "rows": [list(r) for r in rows],
                "provenance": provenance(),
            },
        )


if __name__ == "__main__":
    main()
