"""The whole system at the paper's input size (640x448) on the CPU: per-stage cost and accuracy, old vs new front-end.

Two front-end modes run side by side in one process (frontend.vo / stereo / scale fields; `--set` them on the CLI):
- old: flow (DIS 'medium') at the full working size, SGBM ('sgbm', 5 paths) at 1/2, Canny at the
  working size, everything sequential (the front-end before issue 6 section 4);
- new (the defaults): flow, SGBM ('3way') and Canny on the working images shrunk to 1/2
  (DIS 'medium' then finishes on the 1/4 grid the pose net sees), flow in one thread while
  disparity + edges run in another, the pose net of one batch beside the next batch's flow,
  each frame resized once.

Part `speed` (real EuRoC V1_01_easy_micro: 95 raw 752x480 stereo frames, rectified and resized
to 640x448, the real IMU, the shipped networks): read + rectify (in the prefetch thread), resize,
flow, disparity, edge mask, pose net, scale, IMU (denoiser + preintegration), back-end solve
(GTSAM LM), per frame, wall and CPU time of the thread that ran the stage, and the total: frames
per wall second and per process-CPU second of read -> VO -> IMU -> back-end. In the new mode
stages overlap in time, so their wall times add up to more than the total.

Part `accuracy`, old vs new:
- flow end-point error and disparity error on the 1/4 grid the pose net and the scale corrector
  see, against the ground truth rendered by `islam.sim` (flow0/, depth0/) on a 640x448
  EuRoC-like sequence along the real V1_01 ground truth;
- the stereo scale on the real KITTI 06 pair 12 -> 13 with the true rotation and direction;
- VO ATE on that synthetic sequence: the shipped pose net + stereo scale, and the ground-truth
  (R, direction) + stereo scale (the front-end's share alone); median scale errors.

Usage:
    .venv/bin/python benchmarks/frontend_speed.py [--part speed|accuracy|all] [--threads 1]
        [--repeats 2] [--cache DIR] [--json out.json]
The machine is shared: the load average is printed with the figures; CPU times are what an idle
core would need, wall times include waiting for other jobs.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import platform
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `benchmarks.frontend` from a plain script run

log = logging.getLogger("benchmarks.frontend_speed")

DEFAULT_CACHE = Path(tempfile.gettempdir()) / "islam-gtsam-frontend-bench"
W, H = 640, 448
BATCH = 16
PREFETCH = 2
# the front-end before the 1/4-resolution work: every field the new defaults changed
OLD = {
    "frontend.vo.flow_compute_scale": 1,
    "frontend.stereo.compute_scale": 2,
    "frontend.stereo.sgbm_mode": "sgbm",
    "frontend.scale.edge_compute_scale": 1,
    "frontend.vo.threads": 1,
}
# system modes (config overrides of the front-end defaults): the old front-end, the new one without
# its threads (what the reduced resolution alone buys), the new defaults, and stereo on the 1/4 grid
MODES = {
    "old": OLD,
    "new, 1 thread": {"frontend.vo.threads": 1},
    "new": {},
    "new, SGBM /4": {"frontend.stereo.compute_scale": 4},
}
ACCURACY_MODES = (
    "old",
    "new",
    "new, SGBM /4",
)  # threads change the schedule, not the numbers (tests/frontend/test_vo.py)
SPEED_STAGES = ("read + rectify", "resize", "flow", "disparity", "edges", "pose net", "scale", "IMU", "back-end")


def mode_config(preset: str, mode: str):
    """The config of `preset` at 640x448 in front-end mode 'old' or 'new' (the defaults)."""
    from islam_gtsam.config import load_config

    return load_config(preset, {"data.image_width_px": W, "data.image_height_px": H, **MODES[mode]})


def describe(cfg) -> str:
    fe = cfg.frontend
    return (
        f"flow DIS {fe.vo.dis_preset} /{fe.vo.flow_compute_scale}, SGBM {fe.stereo.sgbm_mode} "
        f"/{fe.stereo.compute_scale}, Canny /{fe.scale.edge_compute_scale}, {fe.vo.threads} thread(s)"
    )


class FixedPose(torch.nn.Module):
    """A 'pose network' returning one camera motion T_cam0k_cam0k+1 [4, 4] as (omega, unit t): the true motion."""

    def __init__(self, T: np.ndarray):
        from islam_gtsam.geometry.lie import so3_log

        super().__init__()
        self.omega = torch.tensor(so3_log(T[:3, :3])[None], dtype=torch.float32)
        self.t = torch.tensor((T[:3, 3] / np.linalg.norm(T[:3, 3]))[None], dtype=torch.float32)

    def forward(self, flow, intrinsics):
        return self.omega.expand(flow.shape[0], 3), self.t.expand(flow.shape[0], 3)


# ------------------------------------------------------------------------------------------ speed
def networks(cfg):
    """(posenet, denoiser, sources): the pipeline's loader (shipped checkpoints). A denoiser checkpoint
    that does not fit the current model (being retrained) falls back to an untrained one of the same
    size, which costs the same time."""
    from islam_gtsam.errors import IslamError
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import (
        denoiser_prior,
        load_model,
        posenet_kwargs,
    )

    posenet, pose_src = load_model("posenet", cfg.frontend.vo.pose_checkpoint, lambda c: PoseNet(**posenet_kwargs(c)))
    try:
        denoiser, den_src = load_model(
            "imu_denoiser", cfg.frontend.imu.denoiser_checkpoint, lambda c: ImuDenoiser(**{**denoiser_prior(cfg), **c})
        )
    except IslamError as exc:
        log.warning("%s; timing an untrained denoiser instead", exc)
        denoiser, den_src = ImuDenoiser(**denoiser_prior(cfg)), "untrained (shipped checkpoint did not load)"
    return (
        posenet.eval(),
        denoiser.eval(),
        Path(pose_src).name,
        Path(den_src).name if den_src.endswith(".pt") else den_src,
    )


def timed_frames(sequence, timer, prefetch: int = PREFETCH) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """(left, right) of every frame, read and rectified ahead in one thread as the pipeline does it
    (`Sequence.frames` as StereoVO.measure reads them), each read timed under 'read + rectify'."""
    return ((left, right) for _, left, right in sequence.frames(prefetch, last_right=False, timed=timer))


def system_pass(cfg, sequence, posenet, denoiser) -> dict:
    """One pass of read -> VO -> IMU -> back-end; per-stage {'wall_ms', 'cpu_ms'} per frame and totals."""
    from islam_gtsam.backend import solve
    from islam_gtsam.frontend.imu import build_imu_frontend
    from islam_gtsam.frontend.vo import VOMeasurements, build_vo
    from islam_gtsam.pipeline import build_problem

    N = len(sequence)
    dt_s = np.diff(sequence.t_ns).astype(np.float64) * 1e-9
    t0, c0 = time.perf_counter(), time.process_time()
    vo = build_vo(cfg, sequence, posenet)
    outs = [out for _, _, out in vo.iter_batches(timed_frames(sequence, vo.timer), dt_s, BATCH)]
    cat = {f: torch.cat([getattr(o, f) for o in outs]) for f in ("T_body", "valid", "scale", "num_pixels", "rms_px")}
    valid = cat["valid"].numpy().astype(bool)
    T_vo = np.where(valid[:, None, None], cat["T_body"].double().numpy(), np.eye(4))
    meas = VOMeasurements(
        dt_s, T_vo, valid, cat["scale"].double().numpy(), cat["num_pixels"].numpy(), cat["rms_px"].double().numpy()
    )
    with vo.timer("IMU"), torch.inference_mode():
        margin = 250_000_000
        imu = sequence.imu.between(int(sequence.t_ns[0]) - margin, int(sequence.t_ns[-1]) + margin)
        arrays = build_imu_frontend(cfg, denoiser).measure(imu, sequence.t_ns).to_problem_arrays()
    T0, v0 = first_state(sequence)
    problem = build_problem(meas, arrays, sequence.gravity_world, T0, v0, cfg.backend.use_covariances)
    with vo.timer("back-end"):
        result = solve(problem, cfg.backend)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    vo.close()
    stages = vo.timer.per_pair_ms(N)  # per frame: N frames, N - 1 pairs, N - 1 IMU intervals
    return {
        "stages": stages,
        "total_wall_ms": 1e3 * wall / N,
        "total_cpu_ms": 1e3 * cpu / N,
        "frames": N,
        "fps_wall": N / wall,
        "fps_cpu": N / cpu,
        "vo_valid": f"{int(valid.sum())}/{len(valid)}",
        "backend": f"{result.solver}, {result.iterations} it, converged {result.converged}",
    }


def first_state(sequence) -> tuple[np.ndarray, np.ndarray | None]:
    """Ground-truth pose and velocity at the first frame where the sequence has them, else the identity."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is not None and len(gt) and int(gt.t_ns[0]) == int(sequence.t_ns[0]):
        return gt.T_world_body[0].astype(np.float64), None if gt.v_world is None else gt.v_world[0].astype(np.float64)
    return np.eye(4), None


def speed_part(repeats: int) -> dict:
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.paths import data_root

    root = data_root() / "euroc" / "V1_01_easy_micro"
    cfgs = {m: mode_config("euroc", m) for m in MODES}
    sequence = open_sequence(root, cfgs["new"].data)
    posenet, denoiser, pose_src, den_src = networks(cfgs["new"])
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    system_pass(cfgs["new"], sequence, posenet, denoiser)  # warm-up: page cache, allocator, lazy imports
    for _ in range(repeats):  # interleaved, so a change of load hits both modes alike
        for m in MODES:
            runs[m].append(system_pass(cfgs[m], sequence, posenet, denoiser))
    best = {m: min(r, key=lambda x: x["total_wall_ms"]) for m, r in runs.items()}
    return {
        "sequence": f"{root.name}: {len(sequence)} frames {sequence.camera.width_px}x{sequence.camera.height_px} "
        f"rectified -> {W}x{H}",
        "networks": f"pose net {pose_src}, IMU denoiser {den_src}",
        "modes": {m: describe(cfgs[m]) for m in MODES},
        "best": best,
        "all": runs,
    }


def format_speed(res: dict) -> str:
    best = res["best"]
    modes = list(best)
    lines = [
        f"{res['sequence']}; {res['networks']}; ms per frame, wall / CPU of the thread that ran the stage",
        *(f"- {m}: {d}" for m, d in res["modes"].items()),
        "",
        "| stage | " + " | ".join(modes) + " |",
        "|---|" + "---:|" * len(modes),
    ]
    for stage in SPEED_STAGES:
        cells = []
        for m in modes:
            s = best[m]["stages"].get(stage, {"wall_ms": 0.0, "cpu_ms": 0.0})
            cells.append(f"{s['wall_ms']:.1f} / {s['cpu_ms']:.1f}")
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    lines.append(
        "| **total** read -> VO -> IMU -> back-end (wall / process CPU) | "
        + " | ".join(f"{best[m]['total_wall_ms']:.1f} / {best[m]['total_cpu_ms']:.1f}" for m in modes)
        + " |"
    )
    lines.append(
        "| **frames / s** (wall / per CPU-second) | "
        + " | ".join(f"**{best[m]['fps_wall']:.1f}** / {best[m]['fps_cpu']:.1f}" for m in modes)
        + " |"
    )
    lines.append("")
    lines.append(
        "all passes, frames/s wall: "
        + "; ".join(f"{m} " + ", ".join(f"{r['fps_wall']:.1f}" for r in res["all"][m]) for m in modes)
        + "; VO valid pairs "
        + ", ".join(f"{m} {best[m]['vo_valid']}" for m in modes)
        + f"; back-end {best['new']['backend']}"
    )
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ accuracy
def render_640(cache: Path, duration_s: float = 10.0, seed: int = 0) -> Path:
    """A 640x448 EuRoC-like render along the real V1_01 ground truth with flow0/ and depth0/, cached."""
    from islam_gtsam.config import load_config
    from islam_gtsam.paths import data_root
    from islam_gtsam.sim.synth import synthesize

    sim = dataclasses.replace(
        load_config().sim,
        trajectory=str(data_root() / "euroc/groundtruth/V1_01_easy.txt"),
        camera="euroc",
        width_px=W,
        height_px=H,
        start_s=10.0,
        duration_s=duration_s,
        flow=True,
        depth=True,
    )
    key = hashlib.sha256(json.dumps([dataclasses.asdict(sim), seed], sort_keys=True).encode()).hexdigest()[:10]
    out = cache / f"euroc_v1_01-{W}x{H}-gt-{key}"
    if (out / "metadata.json").is_file():
        return out
    log.warning(
        "rendering %.0f s of V1_01 at %dx%d with ground-truth flow and depth into %s (minutes; reused later)",
        duration_s,
        W,
        H,
        out,
    )
    cache.mkdir(parents=True, exist_ok=True)
    return synthesize(out, sim, seed)


def groundtruth_on_grid(root: Path, sequence, k: int, factor: int = 4):
    """(flow [2, h, w] in 1/4-grid px, flow-valid [h, w], disparity [h, w] in 1/4-grid px, NaN = none) of frame k.

    Flow: the mean of each 4x4 block where all 16 pixels have flow (what average pooling of a perfect
    estimate gives); disparity: fx * b / depth at the working size, block median (the VO's pooling).
    """
    import torch.nn.functional as F

    from islam_gtsam.frontend.disparity import downsample_disparity
    from islam_gtsam.sim.writer import read_depth_png, read_flow_png

    t = int(sequence.t_ns[k])
    flow, valid = read_flow_png(root / "mav0" / "flow0" / "data" / f"{t}.png")
    flow_t = torch.from_numpy(np.ascontiguousarray(flow.transpose(2, 0, 1)))[None]
    flow_q = F.avg_pool2d(flow_t, factor)[0] / factor
    valid_q = F.avg_pool2d(torch.from_numpy(valid.astype(np.float32))[None, None], factor)[0, 0] > 0.999
    depth = torch.from_numpy(read_depth_png(root / "mav0" / "depth0" / "data" / f"{t}.png"))
    cam = sequence.camera.resized(W, H)
    disp = torch.where(
        depth > 0, cam.fx * sequence.baseline_m / depth.clamp(min=1e-6), torch.full_like(depth, float("nan"))
    )
    return flow_q, valid_q, downsample_disparity(disp, factor)


def flow_disparity_errors(root: Path, posenet, max_pairs: int = 80) -> dict[str, dict]:
    """Per mode: flow EPE and |disparity error| on the 1/4 grid (1/4-grid px) against the rendered ground truth."""
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.vo import build_vo

    out = {}
    for m in ACCURACY_MODES:
        cfg = mode_config("synthetic", m)
        seq = open_sequence(root, cfg.data)
        if (seq.camera.width_px, seq.camera.height_px) != (W, H):
            raise SystemExit(f"error: {root} is not a {W}x{H} render")
        vo = build_vo(cfg, seq, posenet)
        epe, derr, dsigned, dvalid, dtotal, edges = [], [], [], 0, 0, []
        n = min(len(seq) - 1, max_pairs)
        for k in range(n):
            left, right = seq.stereo(k)
            inputs = vo.pair_inputs(left, seq.left(k + 1), right)
            flow_gt, flow_ok, disp_gt = groundtruth_on_grid(root, seq, k)
            epe.append((inputs.flow[0] - flow_gt).norm(dim=0)[flow_ok])
            d = inputs.disparity[0]
            both = torch.isfinite(d) & torch.isfinite(disp_gt)
            derr.append((d - disp_gt)[both].abs())
            dsigned.append((d - disp_gt)[both] / disp_gt[both])
            dvalid += int(both.sum())
            dtotal += int(torch.isfinite(disp_gt).sum())
            edges.append(int(inputs.edges.sum()))
        vo.close()
        e, de, rel = torch.cat(epe), torch.cat(derr), torch.cat(dsigned)
        out[m] = {
            "pairs": n,
            "epe_mean": float(e.mean()),
            "epe_median": float(e.median()),
            "epe_p90": float(e.quantile(0.9)),
            "epe_gt1": 100.0 * float((e > 1.0).float().mean()),
            "disp_mean": float(de.mean()),
            "disp_median": float(de.median()),
            "disp_p90": float(de.quantile(0.9)),
            "disp_rel_bias_pct": 100.0 * float(rel.median()),
            "disp_valid_pct": 100.0 * dvalid / max(dtotal, 1),
            "edges": float(np.mean(edges)),
        }
    return out


def kitti_scale() -> dict[str, dict]:
    """Per mode: the stereo scale of the real KITTI 06 pair 12 -> 13 with the true rotation and direction."""
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.vo import PairInputs, build_vo
    from islam_gtsam.geometry.lie import invert_se3
    from islam_gtsam.paths import data_root

    out = {}
    for m in ACCURACY_MODES:
        cfg = mode_config("kitti", m)
        seq = open_sequence(data_root() / "kitti" / "06_frames", cfg.data)
        index = {int(n): i for i, n in enumerate(seq.metadata["frame_index"])}
        T_wc = seq.groundtruth.T_world_body
        T_true = invert_se3(T_wc[12]) @ T_wc[13]
        true_len = float(np.linalg.norm(T_true[:3, 3]))
        vo = build_vo(cfg, seq, FixedPose(T_true))
        left, right = seq.stereo(index[12])
        inputs = vo.pair_inputs(left, seq.left(index[13]), right)
        with torch.no_grad():
            res = vo.forward(PairInputs.stack([inputs]), torch.tensor([0.1]))
        vo.close()
        out[m] = {
            "true_m": true_len,
            "scale_m": float(res.scale[0]),
            "valid": bool(res.valid[0]),
            "error_pct": 100.0 * (float(res.scale[0]) - true_len) / true_len,
            "pixels": int(res.num_pixels[0]),
        }
    return out


def vo_ate(root: Path, posenet) -> dict[str, dict]:
    """Per mode: ATE of VO alone and of the ground-truth-(R, direction) chain with the stereo scale, scale errors."""
    from benchmarks import frontend as fb
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.frontend.vo import build_vo
    from islam_gtsam.geometry.lie import invert_se3

    out = {}
    for m in ACCURACY_MODES:
        cfg = mode_config("synthetic", m)
        seq = open_sequence(root, cfg.data)
        gt = interpolate_groundtruth(seq.groundtruth, seq.t_ns)
        T_gt = gt.T_world_body
        T_wc = T_gt @ seq.T_body_cam0
        T_cam_true = invert_se3(T_wc[:-1]) @ T_wc[1:]
        clocks = {c: fb.Clock() for c in ("VO pair", "scale")}
        vo = build_vo(cfg, seq, posenet)
        res = fb.run_vo(vo, seq, T_cam_true, clocks)
        vo.close()
        T_vo = np.where(res["valid"][:, None, None], res["T_body"], np.eye(4))
        true_len = np.linalg.norm(T_cam_true[:, :3, 3], axis=1)
        T_oracle = T_cam_true.copy()
        s_or = np.where(res["oracle_valid"], res["oracle_scale"], 0.0)
        T_oracle[:, :3, 3] *= (s_or / np.maximum(true_len, 1e-12))[:, None]
        T_body_oracle = seq.T_body_cam0 @ T_oracle @ invert_se3(seq.T_body_cam0)
        moving = true_len > 1e-3

        def med_err(s, ok):
            use = ok & moving
            return float(np.median(100 * np.abs(s[use] - true_len[use]) / true_len[use])) if use.any() else float("nan")

        out[m] = {
            "frames": len(seq),
            "path_m": float(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()),
            "ate_vo_m": fb.ate_se3_m(seq.t_ns, T_gt, fb.chain(T_gt[0], T_vo)),
            "ate_oracle_m": fb.ate_se3_m(seq.t_ns, T_gt, fb.chain(T_gt[0], T_body_oracle)),
            "valid": f"{int(res['valid'].sum())}/{len(T_vo)}",
            "scale_err_net_pct": med_err(res["scale"], res["valid"]),
            "scale_err_oracle_pct": med_err(res["oracle_scale"], res["oracle_valid"]),
        }
    return out


def _kitti_pair():
    """(old-mode VO with the true motion as its 'pose net', inputs of 12 -> 13 (old chain), the working
    images left 12, left 13, right 12, true length)."""
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.vo import build_vo, resize_to
    from islam_gtsam.geometry.lie import invert_se3
    from islam_gtsam.paths import data_root

    cfg = mode_config("kitti", "old")
    seq = open_sequence(data_root() / "kitti" / "06_frames", cfg.data)
    index = {int(n): i for i, n in enumerate(seq.metadata["frame_index"])}
    T_wc = seq.groundtruth.T_world_body
    T_true = invert_se3(T_wc[12]) @ T_wc[13]
    vo = build_vo(cfg, seq, FixedPose(T_true))
    left, right = seq.stereo(index[12])
    left13 = seq.left(index[13])
    inputs = vo.pair_inputs(left, left13, right)
    images = tuple(resize_to(x, W, H) for x in (left, left13, right))
    return vo, inputs, images, float(np.linalg.norm(T_true[:3, 3]))


def _kitti_scale_error_pct(vo, inputs, true_len: float, **replace) -> float:
    from islam_gtsam.frontend.disparity import disparity_to_depth
    from islam_gtsam.frontend.vo import PairInputs

    x = dataclasses.replace(inputs, **replace)
    if "disparity" in replace:
        x = dataclasses.replace(x, depth=disparity_to_depth(x.disparity, vo.camera_q.fx, vo.baseline_m)[0])
    with torch.no_grad():
        out = vo.forward(PairInputs.stack([x]), torch.tensor([0.1]))
    return 100.0 * (float(out.scale[0]) - true_len) / true_len if bool(out.valid[0]) else float("nan")


def _cpu_ms(fn, items) -> tuple[list, float]:
    """(fn(item) for each item, median thread-CPU ms per call)."""
    outs, cpu = [], []
    for item in items:
        c0 = time.thread_time()
        outs.append(fn(item))
        cpu.append(time.thread_time() - c0)
    return outs, 1e3 * float(np.median(cpu))


def options_part(root: Path, max_pairs: int = 40) -> dict:
    """Each direction on its own, one module at a time: cost (median single-thread CPU ms per pair,
    shrinking included) and accuracy against the rendered ground truth, and the KITTI 06 12 -> 13
    stereo scale with the true motion when only that module changes (the others as in the old chain)."""
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.disparity import SGBMDisparity, downsample_disparity
    from islam_gtsam.frontend.flow import DISFlow, flow_on_grid, shrink
    from islam_gtsam.frontend.scale import edge_mask

    seq = open_sequence(root, mode_config("synthetic", "new").data)
    n = min(len(seq) - 1, max_pairs)
    frames = [seq.stereo(k) for k in range(n + 1)]
    gts = [groundtruth_on_grid(root, seq, k) for k in range(n)]
    vo, k_inputs, (kl, kl1, kr), true_len = _kitti_pair()
    rows = []
    flows = [
        ("DIS medium on 640x448 (old)", DISFlow("medium"), 1),
        ("DIS medium on 640x448, finest scale 1/4", DISFlow("medium", finest_scale=2), 1),
        ("DIS medium on 320x224 (new)", DISFlow("medium"), 2),
        ("DIS medium on 160x112", DISFlow("medium"), 4),
        ("DIS fast on 640x448", DISFlow("fast"), 1),
        ("DIS fast on 320x224", DISFlow("fast"), 2),
    ]
    for name, est, scale in flows:
        outs, cpu = _cpu_ms(lambda k: flow_on_grid(est, frames[k][0], frames[k + 1][0], 4, scale), range(n))
        e = torch.cat([(o[0] - g[0]).norm(dim=0)[g[1]] for o, g in zip(outs, gts)])
        kitti = _kitti_scale_error_pct(vo, k_inputs, true_len, flow=flow_on_grid(est, kl, kl1, 4, scale))
        rows.append(("flow", name, cpu, f"EPE mean {e.mean():.3f}, median {e.median():.3f} (1/4-grid px)", kitti))
    for mode, scale, note in (
        ("sgbm", 1, ""),
        ("sgbm", 2, " (old)"),
        ("3way", 2, " (new)"),
        ("hh", 2, ""),
        ("sgbm", 4, ""),
        ("3way", 4, ""),
    ):
        est = SGBMDisparity(max_disparity_px=128 // scale, mode=mode, downscale=1)

        def disp(pair, est=est, scale=scale):
            return downsample_disparity(est.estimate(shrink(pair[0], scale), shrink(pair[1], scale)), 4 // scale)

        outs, cpu = _cpu_ms(disp, frames[:n])
        err = [(o - g[2])[torch.isfinite(o) & torch.isfinite(g[2])] for o, g in zip(outs, gts)]
        rel = torch.cat([((o - g[2]) / g[2])[torch.isfinite(o) & torch.isfinite(g[2])] for o, g in zip(outs, gts)])
        e = torch.cat(err).abs()
        kitti = _kitti_scale_error_pct(vo, k_inputs, true_len, disparity=disp((kl, kr))[None])
        rows.append(
            (
                "disparity",
                f"SGBM {mode} on {W // scale}x{H // scale}{note}",
                cpu,
                f"|error| mean {e.mean():.3f}, median {e.median():.3f} (1/4-grid px), bias {100 * rel.median():+.2f} %",
                kitti,
            )
        )
    for scale, note in ((1, " (old)"), (2, " (new)"), (4, "")):
        outs, cpu = _cpu_ms(lambda k: edge_mask(shrink(frames[k][0], scale), (H // 4, W // 4)), range(n))
        kitti = _kitti_scale_error_pct(
            vo, k_inputs, true_len, edges=torch.from_numpy(edge_mask(shrink(kl, scale), (H // 4, W // 4)))[None]
        )
        rows.append(
            (
                "edge mask",
                f"Canny on {W // scale}x{H // scale}, max-pooled{note}",
                cpu,
                f"{np.mean([o.sum() for o in outs]):.0f} edge pixels of {W * H // 16}",
                kitti,
            )
        )
    vo.close()
    return {"pairs": n, "rows": rows}


def format_options(res: dict) -> str:
    lines = [
        f"each module alone, {res['pairs']} pairs of the 640x448 render; KITTI: the real pair 12 -> 13 with the "
        "true motion, only this module changed (the others as in the old chain)",
        "",
        "| module | option | CPU ms / pair (1 thread) | accuracy vs rendered ground truth | KITTI 12 -> 13 scale error |",
        "|---|---|---:|---|---:|",
    ]
    lines += [f"| {m} | {name} | {cpu:.1f} | {acc} | {kitti:+.2f} % |" for m, name, cpu, acc, kitti in res["rows"]]
    return "\n".join(lines)


def accuracy_part(cache: Path) -> dict:
    from islam_gtsam.config import load_config

    posenet, _, pose_src, _ = networks(load_config("synthetic"))
    root = render_640(cache)
    return {
        "render": str(root),
        "posenet": pose_src,
        "flow_disparity": flow_disparity_errors(root, posenet),
        "kitti": kitti_scale(),
        "vo": vo_ate(root, posenet),
        "options": options_part(root),
    }


def format_accuracy(res: dict) -> str:
    fd, ki, vo = res["flow_disparity"], res["kitti"], res["vo"]
    rows = [
        (
            "flow EPE on the 1/4 grid (1/4-grid px): mean / median / 90 %",
            lambda m: f"{fd[m]['epe_mean']:.3f} / {fd[m]['epe_median']:.3f} / {fd[m]['epe_p90']:.3f}",
        ),
        ("flow EPE > 1 px (1/4 grid)", lambda m: f"{fd[m]['epe_gt1']:.2f} %"),
        (
            "disparity error on the 1/4 grid (1/4-grid px): mean / median / 90 %",
            lambda m: f"{fd[m]['disp_mean']:.3f} / {fd[m]['disp_median']:.3f} / {fd[m]['disp_p90']:.3f}",
        ),
        ("disparity relative bias (median of (d - d_true) / d_true)", lambda m: f"{fd[m]['disp_rel_bias_pct']:+.2f} %"),
        ("disparity valid (of the rendered surface)", lambda m: f"{fd[m]['disp_valid_pct']:.1f} %"),
        ("edge-mask pixels per pair (1/4 grid)", lambda m: f"{fd[m]['edges']:.0f}"),
        (
            "KITTI 06 real 12 -> 13: stereo scale, true R and direction",
            lambda m: (
                f"{ki[m]['scale_m']:.4f} m vs {ki[m]['true_m']:.4f} m ({ki[m]['error_pct']:+.2f} %, {ki[m]['pixels']} px)"
            ),
        ),
        (
            "synthetic VO ATE, pose net + stereo scale (SE(3))",
            lambda m: f"{vo[m]['ate_vo_m']:.3f} m ({vo[m]['valid']} valid)",
        ),
        ("synthetic VO ATE, ground-truth (R, direction) + stereo scale", lambda m: f"{vo[m]['ate_oracle_m']:.4f} m"),
        (
            "synthetic scale error, median: pose net (R, t) / ground-truth (R, t)",
            lambda m: f"{vo[m]['scale_err_net_pct']:.2f} % / {vo[m]['scale_err_oracle_pct']:.2f} %",
        ),
    ]
    lines = [
        f"synthetic: {res['render']} ({vo['new']['frames']} frames, path {vo['new']['path_m']:.2f} m, "
        f"{fd['new']['pairs']} pairs for flow / disparity); pose net {res['posenet']}",
        "",
        "| quantity | " + " | ".join(ACCURACY_MODES) + " |",
        "|---|" + "---|" * len(ACCURACY_MODES),
    ]
    lines += [f"| {name} | " + " | ".join(fn(m) for m in ACCURACY_MODES) + " |" for name, fn in rows]
    return "\n".join(lines) + "\n\n" + format_options(res["options"])


# ------------------------------------------------------------------------------------------ main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("speed", "accuracy", "all"), default="all")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch and OpenCV threads of each stage (default 1, as `islam-gtsam run`; the front-end's "
        "own concurrency is frontend.vo.threads)",
    )
    parser.add_argument("--repeats", type=int, default=2, help="passes per mode, interleaved (the fastest is shown)")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help=f"render cache (default {DEFAULT_CACHE})")
    parser.add_argument("--json", type=Path, default=None, help="also write the results (and provenance) here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from islam_gtsam.errors import IslamError

    results: dict = {}
    load0 = os.getloadavg()
    try:
        if args.part in ("speed", "all"):
            results["speed"] = speed_part(args.repeats)
        load1 = os.getloadavg()
        if args.part in ("accuracy", "all"):
            results["accuracy"] = accuracy_part(args.cache)
    except IslamError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {args.threads} torch/OpenCV thread(s) per stage, "
        f"{os.cpu_count()} CPUs ({platform.machine()}), torch {torch.__version__}, OpenCV {cv2.__version__}; "
        f"load average (1/5/15 min) {load0[0]:.1f}/{load0[1]:.1f}/{load0[2]:.1f} at start"
        + (f", {load1[0]:.1f}/{load1[1]:.1f}/{load1[2]:.1f} after the speed part" if "speed" in results else "")
    )
    if "speed" in results:
        print("\n" + format_speed(results["speed"]))
    if "accuracy" in results:
        print("\n" + format_accuracy(results["accuracy"]))
    if args.json:
        from islam_gtsam.io_utils import provenance, write_json_atomic

        write_json_atomic(
            args.json, {**results, "threads": args.threads, "load_average_start": load0, "provenance": provenance()}
        )


if __name__ == "__main__":
    main()
