"""Imperative-learning benchmark: ATE of VO, IMU and PVGO before and after N imperative iterations.

    .venv/bin/python benchmarks/imperative.py --quick
    .venv/bin/python benchmarks/imperative.py [--iterations 6] [--sequences V1_01 MH_01 KITTI_00] [--cache DIR]

Each sequence is a synthetic stereo-inertial render (`islam-gtsam synth`) along a real ground truth
(EuRoC V1_01 / MH_01 / ..., KITTI 00 ...) that pretraining never saw. Renders are cached in --cache
(default /tmp/islam-imperative-bench) so reruns only pay for the pipeline. Each render is then run
through `islam_gtsam.pipeline.run_sequence` with learning.iterations=N (lr_vo 3e-4, lr_imu 3e-5, as
in islam_gtsam/demo.py), and the RunResult's ATE before / after learning is printed as one markdown
table, with the mean change and the paper's reference (iSLAM on EuRoC: -22 % VO, -4 % IMU, -10 % PVGO).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import torch

EUROC_GT = Path("/work/shared/data/euroc/groundtruth")
KITTI_POSES = Path("/work/shared/data/kitti/poses")
ESTIMATES = ("VO", "IMU", "PVGO")
PAPER = {"VO": -22.0, "IMU": -4.0, "PVGO": -10.0}
WIDTH, HEIGHT = 160, 112
KITTI_WIDTH, KITTI_HEIGHT = 256, 80
# seconds of the ground truth skipped before the first frame: EuRoC flights start standing still
# (V1_01 for ~5 s; MH_01 shakes for its initialization, then rests from 20 s to 45 s)
START_S = {"V1_01": 15.0, "V1_02": 15.0, "V1_03": 15.0, "MH_01": 50.0, "MH_02": 50.0, "MH_03": 30.0}


def sequence_spec(name: str, duration_s: float, scale: int = 1) -> dict:
    """name: 'V1_01', 'MH_01', ... (EuRoC ground truth) or 'KITTI_00' ... (KITTI poses)."""
    if name.upper().startswith("KITTI_"):
        num = name.split("_", 1)[1]
        return {
            "name": name,
            "trajectory": KITTI_POSES / f"{num}.txt",
            "camera": "kitti",
            "preset": "kitti",
            "width": KITTI_WIDTH * scale,
            "height": KITTI_HEIGHT * scale,
            "duration_s": duration_s,
            "start_s": 0.0,
        }
    matches = sorted(EUROC_GT.glob(f"{name}*.txt"))
    if not matches:
        raise SystemExit(f"no EuRoC ground truth for {name} in {EUROC_GT}")
    return {
        "name": name,
        "trajectory": matches[0],
        "camera": "euroc",
        "preset": "synthetic",
        "width": WIDTH * scale,
        "height": HEIGHT * scale,
        "duration_s": duration_s,
        "start_s": START_S.get(name.upper(), 15.0),
    }


def render(spec: dict, cache: Path, seed: int) -> Path:
    """Render (or reuse) the synthetic sequence with the `islam-gtsam synth` command."""
    out = (
        cache
        / f"{spec['name']}_from{spec['start_s']:g}s_{spec['duration_s']:g}s_{spec['width']}x{spec['height']}_s{seed}"
    )
    meta = out / "metadata.json"
    if meta.is_file():
        try:
            if json.loads(meta.read_text()).get("complete"):
                return out
        except ValueError:
            pass
    exe = Path(sys.executable).with_name("islam-gtsam")
    cmd = [
        str(exe),
        "synth",
        str(out),
        "--trajectory",
        str(spec["trajectory"]),
        "--camera",
        spec["camera"],
        "--duration-s",
        str(spec["duration_s"]),
        "--width",
        str(spec["width"]),
        "--height",
        str(spec["height"]),
        "--seed",
        str(seed),
        "--set",
        f"sim.start_s={spec['start_s']}",
    ]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return out


def run_one(
    spec: dict,
    seq_dir: Path,
    out_dir: Path,
    iterations: int,
    lr_vo: float = 3e-4,
    lr_imu: float = 3e-5,
    extra: dict | None = None,
) -> dict:
    from islam_gtsam.config import load_config
    from islam_gtsam.pipeline import run_sequence

    cfg = load_config(
        spec["preset"],
        {
            "data.image_width_px": spec["width"],
            "data.image_height_px": spec["height"],
            "learning.iterations": iterations,
            "learning.lr_vo": lr_vo,
            "learning.lr_imu": lr_imu,
            **(extra or {}),
        },
    )
    t0 = time.time()
    res = run_sequence(seq_dir, cfg, out_dir)
    row = {"sequence": spec["name"], "frames": res.num_frames, "wall_s": time.time() - t0, "learning": res.learning}
    for est in ESTIMATES:
        before, after = res.ate_before_m.get(est), res.ate_m.get(est)
        row[est] = (before, after)
    return row


def pct(before, after) -> float:
    if before is None or after is None or not before or not math.isfinite(before) or not math.isfinite(after):
        return float("nan")
    return 100.0 * (after - before) / before


def fmt_m(x) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.3f}"


def table(rows: list[dict], iterations: int) -> str:
    head = (
        "| sequence | frames | " + " | ".join(f"{e} before (m) | {e} after (m) | {e} change" for e in ESTIMATES) + " |"
    )
    sep = "|" + "---|" * (2 + 3 * len(ESTIMATES))
    lines = [head, sep]
    changes = {e: [] for e in ESTIMATES}
    for r in rows:
        cells = [r["sequence"], str(r["frames"])]
        for e in ESTIMATES:
            b, a = r[e]
            c = pct(b, a)
            if math.isfinite(c):
                changes[e].append(c)
            cells += [fmt_m(b), fmt_m(a), "n/a" if not math.isfinite(c) else f"{c:+.1f} %"]
        lines.append("| " + " | ".join(cells) + " |")
    mean = ["**mean change**", ""]
    for e in ESTIMATES:
        v = changes[e]
        mean += ["", "", f"**{sum(v) / len(v):+.1f} %**" if v else "n/a"]
    lines.append("| " + " | ".join(mean) + " |")
    ref = ["paper (iSLAM, EuRoC)", ""]
    for e in ESTIMATES:
        ref += ["", "", f"{PAPER[e]:+.0f} %"]
    lines.append("| " + " | ".join(ref) + " |")
    lines.append(f"\n{iterations} imperative iterations; change = (after - before) / before; negative = better.")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="EuRoC V1_01 only, 5 s")
    ap.add_argument(
        "--sequences",
        nargs="+",
        default=["V1_01", "MH_01", "KITTI_00"],
        help="EuRoC names (V1_01, MH_01, ...) and/or KITTI_NN",
    )
    ap.add_argument(
        "--duration-s", type=float, default=8.0, help="render length (EuRoC); KITTI uses --kitti-duration-s"
    )
    ap.add_argument("--kitti-duration-s", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr-vo", type=float, default=3e-4, help="learning.lr_vo (demo.py's rate)")
    ap.add_argument("--lr-imu", type=float, default=3e-5, help="learning.lr_imu (demo.py's rate)")
    ap.add_argument("--scale", type=int, default=1, help="render size factor: 1 = 160 x 112 (EuRoC), 256 x 80 (KITTI)")
    ap.add_argument("--cache", default="/tmp/islam-imperative-bench", help="render + run folder")
    ap.add_argument("--json", default="", help="also write the rows to this JSON file")
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra config overrides of every run (e.g. frontend.vo.pose_refine_iterations=0)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)

    names = ["V1_01"] if args.quick else args.sequences
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        dur = 5.0 if args.quick else (args.kitti_duration_s if name.upper().startswith("KITTI_") else args.duration_s)
        spec = sequence_spec(name, dur, args.scale)
        seq_dir = render(spec, cache, args.seed)
        extra = dict(item.split("=", 1) for item in args.overrides)
        suffix = "".join(f"_{k.split('.')[-1]}{v}" for k, v in sorted(extra.items()))
        out_dir = cache / "runs" / f"{seq_dir.name}_it{args.iterations}_lr{args.lr_vo:g}_{args.lr_imu:g}{suffix}"
        print(f"running {name} ({seq_dir}) -> {out_dir}", flush=True)
        row = run_one(spec, seq_dir, out_dir, args.iterations, args.lr_vo, args.lr_imu, extra)
        print(
            f"  {name}: {row['frames']} frames, {row['wall_s']:.0f} s, "
            + ", ".join(f"{e} {fmt_m(row[e][0])} -> {fmt_m(row[e][1])}" for e in ESTIMATES),
            flush=True,
        )
        rows.append(row)
    print()
    print(table(rows, args.iterations))
    print(
        f"lr_vo {args.lr_vo:g}, lr_imu {args.lr_imu:g}, seed {args.seed}, render scale {args.scale}"
        + (f", overrides {' '.join(args.overrides)}" if args.overrides else "")
    )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2, default=str))


if __name__ == "__main__":
    main()
