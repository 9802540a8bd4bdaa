"""Where iSAM2's update time goes on the KITTI-length synthetic PVGO (docs/online.md).

    python benchmarks/isam2_profile.py [--frames 2000] [--loops 50] [--set backend.KEY=VALUE ...]
        [--wildfire W] [--partial-check]

One `NativeIsam2.add_frame` per frame (the benchmark's problem: islam_gtsam.testing.problems, kitti
weights, init 'vo'); per update this thread's CPU time and GTSAM's ISAM2Result counts (variables
relinearized / re-eliminated). Prints the update CPU median / p99 / max / total, the share of loop-
closing updates, relinearization steps and the rest, the slowest updates, and the cost before and
after `finish` (the batch optimum is reached there). --wildfire / --partial-check override GTSAM
parameters that the config does not expose (experiments only).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--loops", type=int, default=50)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        help="backend config override, e.g. isam2_relinearize_threshold_linear=0.01",
    )
    parser.add_argument("--wildfire", type=float, default=None)
    parser.add_argument("--partial-check", action="store_true")
    parser.add_argument("--slowest", type=int, default=8)
    args = parser.parse_args(argv)

    import gtsam

    from islam_gtsam.backend import native
    from islam_gtsam.config import load_config
    from islam_gtsam.testing.problems import make_synthetic_problem

    overrides = {"backend.init": "vo", "backend.formulation": "native"}
    for item in args.set:
        key, value = item.split("=", 1)
        overrides[key if key.startswith("backend.") else f"backend.{key}"] = value
    cfg = load_config("kitti", overrides).backend
    if args.wildfire is not None or args.partial_check:
        base_params = native.isam2_params

        def params(c, qr=False):
            p = base_params(c, qr)
            if args.wildfire is not None:
                gn = gtsam.ISAM2GaussNewtonParams()
                gn.setWildfireThreshold(args.wildfire)
                p.setOptimizationParams(gn)
            p.enablePartialRelinearizationCheck = args.partial_check
            return p

        native.isam2_params = params
    problem = make_synthetic_problem("kitti", args.frames, num_loops=args.loops, seed=0).problem
    run = native.NativeIsam2(problem, cfg)
    loops_at: dict[int, list[int]] = {}
    for n, e in enumerate(problem.loops):
        loops_at.setdefault(max(e.i, e.j), []).append(n)
    for k in range(problem.num_frames):
        run.add_frame(k, loops_at.get(k, []))
    cpu = np.asarray(run.update_cpu_s) * 1e3
    relin, reelim = np.asarray(run.relinearized), np.asarray(run.reeliminated)
    is_loop = np.array([k in loops_at for k in range(problem.num_frames)])
    is_relin = (relin > 0) & ~is_loop
    print(
        f"{args.frames} frames, {len(problem.loops)} loops; threshold {cfg.isam2_relinearize_threshold} "
        f"(linear {cfg.isam2_relinearize_threshold_linear}), skip {cfg.isam2_relinearize_skip}, wildfire "
        f"{args.wildfire if args.wildfire is not None else 'default'}, partial check {args.partial_check}"
    )
    print(
        f"update cpu ms: median {np.median(cpu):.3f}, p99 {np.percentile(cpu, 99):.2f}, max {cpu.max():.1f}; "
        f"total {cpu.sum() / 1e3:.2f} s; factor build cpu total {np.sum(run.build_cpu_s):.2f} s"
    )
    total = cpu.sum()
    print(
        f"share of update cpu: loop-closing updates {cpu[is_loop].sum() / total:.0%}, relinearization steps "
        f"{cpu[is_relin].sum() / total:.0%}, the rest {cpu[~is_loop & ~is_relin].sum() / total:.0%}; "
        f"relinearized per relinearization step: median {np.median(relin[relin > 0]) if (relin > 0).any() else 0:.0f}"
    )
    for k in np.argsort(-cpu)[: args.slowest]:
        print(
            f"  frame {k}: {cpu[k]:.1f} ms, relinearized {relin[k]}, re-eliminated {reelim[k]}, loop {bool(is_loop[k])}"
        )
    t = time.process_time()
    before = 2.0 * run.graph.error(run.estimate())
    estimate, info = run.finish()
    print(
        f"cost before finish {before:.6f}, after {2.0 * run.graph.error(estimate):.6f} "
        f"(batch-LM finish: {info['final_batch_lm'] is not None}; finish cpu {time.process_time() - t:.2f} s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
