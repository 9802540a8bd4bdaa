"""How the VO's per-pair errors are distributed, and what a robust C_VO does with them (docs/fusion.md).

    .venv/bin/python benchmarks/vo_residuals.py RUN_DIR [RUN_DIR ...]
    .venv/bin/python benchmarks/vo_residuals.py RUN_DIR --resolve "vo_robust=none;vo_robust=cauchy,vo_robust_k=1" \
        --loops none,all

Each RUN_DIR is a folder of benchmarks/fusion.py (problem.npz from fusion_capture.py). Per run it prints,
from the VO's residuals at the ground truth (fusion_weights.constraint_errors):
- percentiles of the per-pair translation error |t| (m) and rotation error (deg), their RMS;
- the share of the squared translation error held by the worst 1 % / 5 % of the pairs (heavy tails);
- the VO's scale: median and sum ratio of |t_vo| / |t_true| per pair (a systematic scale error);
- per block the Gaussian (RMS) and robust (1.4826 MAD) sigma per component, and the fraction of pairs
  beyond 3 robust sigmas.
With --resolve, the PVGO ATE re-solved for each `;`-separated set of backend.KEY=VALUE changes (on top of the
run's preset), without loops and / or with the run's loop edges (reweighted by DCS as a run does).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

import fusion_weights as fw


def vo_error_summary(problem, T_gt: np.ndarray) -> dict[str, float]:
    """The statistics above of one run's VO (all pairs with a VO edge)."""
    e = fw.constraint_errors(problem, T_gt, None)
    T_rel = np.linalg.inv(T_gt[:-1]) @ T_gt[1:]
    ok = np.ones(len(T_rel), bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
    motion = np.linalg.norm(T_rel[ok, :3, 3], axis=1)
    t_vo = np.linalg.norm(problem.T_vo[ok, :3, 3], axis=1)
    et = np.linalg.norm(e["vo_trans"], axis=1)
    er = np.degrees(np.linalg.norm(e["vo_rot"], axis=1))
    sq = np.sort(et**2)[::-1]
    moving = motion > 0.01
    out = {
        "pairs": int(ok.sum()),
        "motion_median_m": float(np.median(motion)),
        "t_p50": float(np.percentile(et, 50)),
        "t_p99": float(np.percentile(et, 99)),
        "t_max": float(et.max()),
        "t_rms": float(np.sqrt(np.mean(et**2))),
        "r_p50_deg": float(np.percentile(er, 50)),
        "r_p99_deg": float(np.percentile(er, 99)),
        "r_max_deg": float(er.max()),
        "top1_share": float(sq[: max(1, len(sq) // 100)].sum() / sq.sum()),
        "top5_share": float(sq[: max(1, len(sq) // 20)].sum() / sq.sum()),
        "scale_median": float(np.median(t_vo[moving] / motion[moving])),
        "scale_sum": float(t_vo.sum() / motion.sum()),
    }
    for name in ("vo_rot", "vo_trans"):
        x = e[name]
        med = np.median(x, axis=0)
        mad = 1.4826 * np.median(np.abs(x - med), axis=0)
        out[f"{name}_rms"] = float(np.sqrt(np.mean(x**2)))
        out[f"{name}_mad_sigma"] = float(np.sqrt(np.mean(mad**2)))
        out[f"{name}_beyond3"] = float(np.mean(np.abs(x - med) > 3 * mad))
    return out


def parse_changes(spec: str) -> dict:
    out = {}
    for kv in filter(None, spec.split(",")):
        k, v = kv.split("=", 1)
        k = k.removeprefix("backend.")
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--resolve", default="", help="';'-separated sets of backend.KEY=VALUE changes to re-solve with")
    p.add_argument("--loops", default="none,all", help="re-solves: none (no loop edges) and / or all (the run's, DCS)")
    args = p.parse_args(argv)
    from islam_gtsam.data.detect import open_sequence

    print(
        "| run | pairs | motion p50 [m] | |t| p50 / p99 / max [m] | |t| rms | rot p50 / p99 / max [deg] | "
        "worst 1 % / 5 % share of |t|^2 | scale median / sum | rot sigma rms / MAD [rad] | trans sigma rms / MAD [m] "
        "| beyond 3 MAD rot / trans |"
    )
    print("|---|---:|---:|---|---:|---|---|---|---|---|---|")
    cache = {}
    for run in args.runs:
        render, preset = fw.run_info(run)
        seq = open_sequence(render)
        gt = seq.groundtruth_at_frames()
        problem = fw.load_run_problem(run)
        cache[run] = (seq, gt, problem, preset)
        s = vo_error_summary(problem, gt.T_world_body)
        print(
            f"| {run.name} | {s['pairs']} | {s['motion_median_m']:.4f} | {s['t_p50']:.4f} / {s['t_p99']:.4f} / "
            f"{s['t_max']:.4f} | {s['t_rms']:.4f} | {s['r_p50_deg']:.3f} / {s['r_p99_deg']:.2f} / {s['r_max_deg']:.2f} | "
            f"{s['top1_share']:.2f} / {s['top5_share']:.2f} | {s['scale_median']:.3f} / {s['scale_sum']:.3f} | "
            f"{s['vo_rot_rms']:.2e} / {s['vo_rot_mad_sigma']:.2e} | {s['vo_trans_rms']:.2e} / {s['vo_trans_mad_sigma']:.2e} "
            f"| {s['vo_rot_beyond3']:.2f} / {s['vo_trans_beyond3']:.2f} |",
            flush=True,
        )
    if not args.resolve:
        return 0
    print("\n| run | changes | loops | PVGO ATE [m] | converged | LM iterations | solve [s] |")
    print("|---|---|---|---:|---|---:|---:|")
    for run, (seq, gt, problem, preset) in cache.items():
        for spec in args.resolve.split(";"):
            changes = parse_changes(spec)
            for mode in args.loops.split(","):
                prob = problem if mode == "all" else dataclasses.replace(problem, loops=[])
                t0 = time.perf_counter()
                res = fw.resolve(prob, changes, preset, robust="dcs")
                ate = fw.evaluate(seq.t_ns, gt.T_world_body, res.T_world_body, preset == "kitti")["ate"]
                print(
                    f"| {run.name} | {spec or 'preset'} | {mode} ({len(prob.loops)}) | {ate:.3f} | {res.converged} | "
                    f"{res.iterations} | {time.perf_counter() - t0:.0f} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
