"""Half-split adaptation (the paper's Table V): adapt the VO on half of the sequences, test on the rest.

    .venv/bin/python benchmarks/half_split.py --quick
    .venv/bin/python benchmarks/half_split.py [--splits 4] [--iterations 6] [--lr-vo 3e-4] [--scale 2]

The paper trains its pose network with imperative learning on five random KITTI sequences and tests
it, without further learning, on the other five: ATE -14 % to -43 % against the pretrained network.
Here every sequence is a synthetic stereo-inertial render (`islam-gtsam synth`, its own procedural
street world: the render seed is the sequence's index) along one of the real KITTI ground truths in
../shared/data/kitti/poses (00..04), which pretraining never saw. For each random split:

1. adapt: `run_sequence` on each training render in turn, `learning.schedule=vo`, N iterations,
   each run starting from the checkpoint the previous one wrote (`out/checkpoints/posenet.pt`), the
   first from the shipped pose network: what a user does with `islam-gtsam run --iterations N`
   and `--set frontend.vo.pose_checkpoint=...`;
2. test: `run_sequence` with 0 iterations on each held-out render, once with the shipped and once with
   the adapted pose network; the VO and PVGO ATE (SE(3)-aligned RMSE) of both.

Renders and runs are cached in --cache; the table is printed as markdown.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import imperative

PAPER_TABLE_V = "-14.0 % to -43.4 % (KITTI, 5 train / 5 test sequences, 4 random splits)"


def kitti_spec(num: str, duration_s: float, scale: int, start_s: float) -> dict:
    spec = imperative.sequence_spec(f"KITTI_{num}", duration_s, scale)
    spec["start_s"] = start_s
    return spec


def run(seq_dir: Path, out_dir: Path, spec: dict, iterations: int, lr_vo: float, pose_checkpoint: str) -> dict:
    """One run_sequence; returns VO / PVGO ATE, frames and the adapted checkpoint path."""
    from islam_gtsam.config import load_config
    from islam_gtsam.pipeline import CHECKPOINT_DIR, run_sequence

    result_file = out_dir / "half_split_row.json"
    if result_file.is_file():
        return json.loads(result_file.read_text())
    cfg = load_config(
        spec["preset"],
        {
            "data.image_width_px": spec["width"],
            "data.image_height_px": spec["height"],
            "learning.iterations": iterations,
            "learning.schedule": "vo",
            "learning.lr_vo": lr_vo,
            "frontend.vo.pose_checkpoint": pose_checkpoint,
            "eval.plots": False,
        },
    )
    t0 = time.time()
    res = run_sequence(seq_dir, cfg, out_dir)
    row = {
        "frames": res.num_frames,
        "wall_s": time.time() - t0,
        "VO": res.ate_m.get("VO"),
        "PVGO": res.ate_m.get("PVGO"),
        "VO_before": res.ate_before_m.get("VO"),
        "PVGO_before": res.ate_before_m.get("PVGO"),
        "checkpoint": str(out_dir / CHECKPOINT_DIR / "posenet.pt"),
    }
    result_file.write_text(json.dumps(row))
    return row


def splits(names: list[str], count: int, train_size: int, seed: int) -> list[tuple[list[str], list[str]]]:
    """`count` distinct random (train, test) partitions of `names`."""
    rng = np.random.default_rng(seed)
    seen, out = set(), []
    for _ in range(1000):
        if len(out) == count:
            break
        train = tuple(sorted(rng.choice(names, size=train_size, replace=False).tolist()))
        if train in seen:
            continue
        seen.add(train)
        out.append((list(train), [n for n in names if n not in train]))
    return out


def pct(before: float | None, after: float | None) -> float:
    if before is None or after is None or not before or not math.isfinite(before) or not math.isfinite(after):
        return float("nan")
    return 100.0 * (after - before) / before


def _m(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", nargs="+", default=["00", "01", "02", "03", "04"], help="KITTI sequence numbers")
    ap.add_argument("--splits", type=int, default=4)
    ap.add_argument("--train-size", type=int, default=0, help="training sequences per split (0 = half, rounded down)")
    ap.add_argument("--iterations", type=int, default=6, help="imperative iterations per training sequence")
    ap.add_argument("--lr-vo", type=float, default=3e-4)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--start-s", type=float, default=0.0, help="where in each KITTI ground truth the render starts")
    ap.add_argument("--scale", type=int, default=2, help="render size factor: 1 = 256 x 80, 2 = 512 x 160")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random splits")
    ap.add_argument("--quick", action="store_true", help="3 sequences of 4 s, 2 splits, 2 iterations, 256 x 80")
    ap.add_argument("--cache", default="/tmp/islam-half-split")
    ap.add_argument("--json", default="", help="also write the rows to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.quick:
        args.sequences, args.splits, args.iterations, args.duration_s, args.scale = ["00", "01", "02"], 2, 2, 4.0, 1

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    renders = {}
    for index, num in enumerate(args.sequences):
        spec = kitti_spec(num, args.duration_s, args.scale, args.start_s)
        renders[num] = (spec, imperative.render(spec, cache, seed=index))
    tag = f"it{args.iterations}_lr{args.lr_vo:g}"
    pre = {
        num: run(d, cache / "runs" / f"{d.name}_pretrained", s, 0, args.lr_vo, "") for num, (s, d) in renders.items()
    }
    train_size = args.train_size or len(args.sequences) // 2
    rows = []
    for train, test in splits(args.sequences, args.splits, train_size, args.seed):
        checkpoint, chain, fit = "", [], {}
        for num in train:
            spec, d = renders[num]
            chain.append(num)
            out = cache / "runs" / f"adapt_{'-'.join(chain)}_{tag}"
            adapt = run(d, out, spec, args.iterations, args.lr_vo, checkpoint)
            checkpoint, fit[num] = adapt["checkpoint"], (adapt.get("VO_before"), adapt["VO"])
        adapted = {
            num: run(
                renders[num][1],
                cache / "runs" / f"test_{num}_after_{'-'.join(train)}_{tag}",
                renders[num][0],
                0,
                args.lr_vo,
                checkpoint,
            )
            for num in test
        }
        row = {"train": train, "test": test, "per_sequence": {}, "fit": fit}
        for est in ("VO", "PVGO"):
            b = [pre[n][est] for n in test]
            a = [adapted[n][est] for n in test]
            row[est] = (statistics.fmean(b), statistics.fmean(a))
        row["per_sequence"] = {
            n: {"VO": (pre[n]["VO"], adapted[n]["VO"]), "PVGO": (pre[n]["PVGO"], adapted[n]["PVGO"])} for n in test
        }
        rows.append(row)
        print(
            f"train {train} test {test}: VO {row['VO'][0]:.3f} -> {row['VO'][1]:.3f} m, "
            f"PVGO {row['PVGO'][0]:.3f} -> {row['PVGO'][1]:.3f} m",
            flush=True,
        )

    print()
    print(
        "| trained on | tested on | VO ATE pretrained (m) | VO ATE adapted (m) | VO change | "
        "PVGO pretrained (m) | PVGO adapted (m) | PVGO change |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {', '.join(r['train'])} | {', '.join(r['test'])} | {r['VO'][0]:.3f} | {r['VO'][1]:.3f} | "
            f"{pct(*r['VO']):+.1f} % | {r['PVGO'][0]:.3f} | {r['PVGO'][1]:.3f} | {pct(*r['PVGO']):+.1f} % |"
        )
    vo = [pct(*r["VO"]) for r in rows]
    pv = [pct(*r["PVGO"]) for r in rows]
    print(f"| **mean** | | | | **{statistics.fmean(vo):+.1f} %** | | | **{statistics.fmean(pv):+.1f} %** |")
    print(f"| paper Table V | | | | {PAPER_TABLE_V} | | | |")
    print()
    print("Per held-out sequence, VO ATE pretrained -> adapted (m):")
    for r in rows:
        cells = ", ".join(f"{n}: {v['VO'][0]:.3f} -> {v['VO'][1]:.3f}" for n, v in r["per_sequence"].items())
        fitted = ", ".join(f"{n}: {_m(b)} -> {_m(a)}" for n, (b, a) in r["fit"].items())
        print(f"- trained on {', '.join(r['train'])}: {cells} (training sequences while adapting: {fitted})")
    print(
        f"\n{args.iterations} imperative iterations (schedule vo, lr_vo {args.lr_vo:g}) per training sequence; "
        f"renders {renders[args.sequences[0]][0]['width']} x {renders[args.sequences[0]][0]['height']}, "
        f"{args.duration_s:g} s each from {args.start_s:g} s; change = (adapted - pretrained) / pretrained, "
        "negative = better."
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"pretrained": pre, "splits": rows}, indent=2, default=str))


if __name__ == "__main__":
    main()
