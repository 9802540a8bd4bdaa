"""How large the simulator's domain gaps are for the shipped front-end: pose-net errors per frame pair.

For each scene (an EuRoC-like room along the real V1_01 ground truth at 640x448, a KITTI-like street
along the real KITTI 00 poses at 640x192) and each gap preset (sim/gap.py: none = the pretraining
domain, euroc_real, kitti_real, strong), a short render (cached under --cache) is run through the
StereoVO front-end with the shipped pose net (islam_gtsam/checkpoints/posenet.pt, config preset
'synthetic', as `islam-gtsam run` would), and every frame pair's pose-net output is compared with
the ground truth:
- rotation error: angle of R_est^T R_true (deg);
- translation-direction error: angle between t_est and t_true (deg; pairs that move > 1 mm);
- VO ATE: the body-frame VO motions (pose net + stereo scale) chained from the first ground-truth
  pose, SE(3)-aligned RMSE (m); a flagged pair is the identity, as the pipeline passes it on.
Each gap row gives its change against the same scene, trajectory and seed without the gap.

    PYTHONPATH=. python benchmarks/sim_gap.py [--presets none,euroc_real,kitti_real,strong] [--scenes room,street]
        [--duration-s 8] [--seeds 0] [--start-s room=40,street=100] [--cache /work/cache/renders]
        [--pictures docs/img] [--json OUT.json]
        [--set sim.gap.KEY=VALUE ...]   # applied on top of every preset but 'none'

--pictures writes one PNG per preset: the same frame of each scene without (left) and with (right) the gap.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from frontend import ate_se3_m, chain, direction_error_deg, load_networks, rotation_error_deg

from islam_gtsam.config import load_config
from islam_gtsam.paths import data_root
from islam_gtsam.sim.gap import GAP_PRESETS, preset_overrides

log = logging.getLogger("benchmarks.sim_gap")

SCENES = {  # name -> (trajectory under ISLAM_DATA, camera preset, width, height, start_s, label)
    "room": ("euroc/groundtruth/V1_01_easy.txt", "euroc", 640, 448, 10.0, "EuRoC V1_01 room"),
    "street": ("kitti/poses/00.txt", "kitti", 640, 192, 0.0, "KITTI 00 street"),
}


START_S: dict[str, float] = {}  # --start-s: scene -> start (s) replacing SCENES' own


def sim_config(scene: str, preset: str, duration_s: float, seed: int, extra: dict[str, str]):
    traj, camera, w, h, start, _ = SCENES[scene]
    start = START_S.get(scene, start)
    overrides = {
        "sim.trajectory": str(data_root() / traj),
        "sim.camera": camera,
        "sim.width_px": w,
        "sim.height_px": h,
        "sim.start_s": start,
        "sim.duration_s": duration_s,
        "seed": seed,
    }
    if preset != "none":
        overrides = {**preset_overrides(preset), **extra, **overrides}
    return load_config(None, overrides)


def render_name(scene: str, preset: str, duration_s: float, seed: int, cfg) -> str:
    from islam_gtsam.sim.synth import fingerprint

    traj, _, w, h, start, _ = SCENES[scene]
    start = START_S.get(scene, start)
    stem = Path(traj).stem.split("_easy")[0]
    src = "euroc" if "euroc" in traj else "kitti"
    fp = fingerprint(cfg.sim, seed)[:8]
    return f"gap_{src}_{stem}_{start:g}s+{duration_s:g}s_{w}x{h}_seed{seed}_{preset}_{fp}"


def render_cached(cache: Path, scene: str, preset: str, duration_s: float, seed: int, extra, jobs: int) -> Path:
    from islam_gtsam.config import to_yaml
    from islam_gtsam.sim.synth import synthesize

    cfg = sim_config(scene, preset, duration_s, seed, extra)
    out = cache / render_name(scene, preset, duration_s, seed, cfg)
    if (out / "metadata.json").is_file():
        return out
    log.warning("rendering %s into %s", f"{scene}/{preset}", out)
    t0 = time.time()
    synthesize(out, cfg.sim, seed, config_yaml=to_yaml(cfg), jobs=jobs)
    log.warning("rendered %s in %.0f s", out.name, time.time() - t0)
    return out


def pair_errors(root: Path, posenet) -> dict[str, float]:
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.frontend.vo import build_vo
    from islam_gtsam.geometry.lie import invert_se3

    cfg = load_config("synthetic")
    seq = open_sequence(root, cfg.data)
    gt = interpolate_groundtruth(seq.groundtruth, seq.t_ns)
    T_gt = gt.T_world_body
    T_wc = T_gt @ seq.T_body_cam0
    T_cam_true = invert_se3(T_wc[:-1]) @ T_wc[1:]
    vo = build_vo(cfg, seq, posenet)
    frames = ((left, right) for _, left, right in seq.frames(prefetch=2))
    outs = [out for _, _, out in vo.iter_batches(frames, np.diff(seq.t_ns) * 1e-9, 16)]
    vo.close()
    T_cam = torch.cat([o.T_cam for o in outs]).double().numpy()
    T_body = torch.cat([o.T_body for o in outs]).double().numpy()
    t_unit = torch.cat([o.t_unit for o in outs]).double().numpy()
    valid = torch.cat([o.valid for o in outs]).numpy().astype(bool)
    moving = np.linalg.norm(T_cam_true[:, :3, 3], axis=1) > 1e-3
    rot = rotation_error_deg(T_cam[:, :3, :3], T_cam_true[:, :3, :3])
    dirn = direction_error_deg(t_unit[moving], T_cam_true[moving, :3, 3])
    T_vo = np.where(valid[:, None, None], T_body, np.eye(4))
    return {
        "pairs": int(len(rot)),
        "valid": float(valid.mean()),
        "rot_median_deg": float(np.median(rot)),
        "rot_mean_deg": float(rot.mean()),
        "dir_median_deg": float(np.median(dirn)),
        "dir_mean_deg": float(dirn.mean()),
        "ate_vo_m": float(ate_se3_m(seq.t_ns, T_gt, chain(T_gt[0], T_vo))),
    }


def picture(path: Path, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Rows of (without | with) images, each shrunk to at most 320 px wide; written as 8-bit PNG."""
    rows = []
    for a, b in pairs:
        s = min(1.0, 320.0 / a.shape[1])
        size = (int(round(a.shape[1] * s)), int(round(a.shape[0] * s)))
        a, b = (cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in (a, b))
        rows.append(np.hstack([a, np.full((a.shape[0], 4), 255, np.uint8), b]))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1])), constant_values=255) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    cv2.imwrite(str(tmp), np.vstack(rows)[:-4], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    os.replace(tmp, path)


def middle_frame(root: Path) -> np.ndarray:
    files = sorted((root / "mav0" / "cam0" / "data").glob("*.png"))
    return cv2.imread(str(files[len(files) // 2]), cv2.IMREAD_GRAYSCALE)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="none,euroc_real,kitti_real,strong")
    p.add_argument("--scenes", default="room,street")
    p.add_argument("--duration-s", type=float, default=8.0)
    p.add_argument("--seeds", default="0")
    p.add_argument("--cache", type=Path, default=Path("/work/cache/renders"))
    p.add_argument("--pictures", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--start-s", default="", help="scene=seconds,... to start the trajectories elsewhere (e.g. room=40)")
    p.add_argument("--set", dest="sets", action="append", default=[], help="sim.gap.KEY=VALUE on every gap preset")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    presets = args.presets.split(",")
    if "none" not in presets:
        presets = ["none"] + presets
    for name in presets:
        if name not in GAP_PRESETS:
            raise SystemExit(f"unknown preset {name}; choose from {', '.join(GAP_PRESETS)}")
    extra = dict(kv.split("=", 1) for kv in args.sets)
    START_S.update({k: float(v) for k, v in (kv.split("=") for kv in args.start_s.split(",") if kv)})
    scenes = args.scenes.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    posenet, _, pose_src, _ = load_networks(load_config("synthetic"))
    results: dict = {}
    for scene in scenes:
        for seed in seeds:
            for preset in presets:
                root = render_cached(args.cache, scene, preset, args.duration_s, seed, extra, args.jobs)
                t0 = time.time()
                r = pair_errors(root, posenet)
                r["vo_s"] = time.time() - t0
                r["render"] = root.name
                results[f"{scene}/{seed}/{preset}"] = r
                print(
                    f"{scene:6s} seed {seed} {preset:10s} rot med {r['rot_median_deg']:.3f} mean {r['rot_mean_deg']:.3f} "
                    f"dir med {r['dir_median_deg']:.2f} mean {r['dir_mean_deg']:.2f} ATE {r['ate_vo_m']:.3f} "
                    f"valid {r['valid']:.2f}",
                    flush=True,
                )
    print(f"\npose net: {pose_src}; {args.duration_s:g} s per render; seeds {seeds}\n")
    print(
        "| scene | gap | pairs | rotation error median / mean (deg) | change of mean | direction error median / mean (deg) "
        "| change of mean | VO ATE (m) | change |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for scene in scenes:
        for preset in presets:
            rs = [results[f"{scene}/{s}/{preset}"] for s in seeds]
            base = [results[f"{scene}/{s}/none"] for s in seeds]
            m = {
                k: float(np.mean([r[k] for r in rs]))
                for k in ("rot_median_deg", "rot_mean_deg", "dir_median_deg", "dir_mean_deg", "ate_vo_m")
            }
            b = {k: float(np.mean([r[k] for r in base])) for k in m}
            ch = {k: ("" if preset == "none" else f"{100 * (m[k] / b[k] - 1):+.0f} %") for k in m}
            print(
                f"| {SCENES[scene][5]} | {preset} | {sum(r['pairs'] for r in rs)} | {m['rot_median_deg']:.3f} / "
                f"{m['rot_mean_deg']:.3f} | {ch['rot_mean_deg']} | {m['dir_median_deg']:.2f} / {m['dir_mean_deg']:.2f} "
                f"| {ch['dir_mean_deg']} | {m['ate_vo_m']:.3f} | {ch['ate_vo_m']} |"
            )
    if args.pictures is not None:
        for preset in presets:
            if preset == "none":
                continue
            pairs = [
                (
                    middle_frame(args.cache / results[f"{sc}/{seeds[0]}/none"]["render"]),
                    middle_frame(args.cache / results[f"{sc}/{seeds[0]}/{preset}"]["render"]),
                )
                for sc in scenes
            ]
            out = args.pictures / f"gap_{preset}.png"
            picture(out, pairs)
            print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
