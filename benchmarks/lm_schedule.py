"""LM damping schedules side by side, and against GTSAM's own LevenbergMarquardtOptimizer.

    .venv/bin/python benchmarks/lm_schedule.py [--frames 4541] [--loops 50] [--small 200] [--repeats 2]

Part 1: a KITTI-00-length synthetic PVGO (islam_gtsam.testing.problems, the real KITTI 00 ground
truth with noisy VO / IMU, `kitti` preset weights, init 'vo') solved by the Python-driven LM with
- the first back-end's schedule (Nielsen's gain ratio, lambda0 1e-5),
- GTSAM's fixed 10x schedule from lambda0 1e-5 (GTSAM's default) and from 1e-9 (this project's default).

Part 2: the same problem with only built-in factors (imu_frame 'dead_reckoning', w_tv = 0, so
C_VO, loops, C_IMU^R and C_dv are all BetweenFactors): GTSAM's LevenbergMarquardtOptimizer
against ours on the identical graph and start (iterations, seconds, final cost).

Part 3: a small full PVGO (custom factors, `--small` frames), where GTSAM's own LM is affordable:
final cost of ours against GTSAM's at the same tolerances.

Times are the best of `--repeats` wall-clock runs (2 shared cores). Not a test: it prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def _gtsam_lm(graph, values, rel_tol: float, max_iterations: int, lambda_initial: float = 1e-5):
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(max_iterations)
    params.setlambdaInitial(lambda_initial)
    t = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    out = optimizer.optimize()
    return out, optimizer.iterations(), time.perf_counter() - t


def _best(fn, repeats: int):
    best = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        if best is None or dt < best[1]:
            best = (out, dt)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4541)
    parser.add_argument("--loops", type=int, default=50)
    parser.add_argument("--small", type=int, default=200, help="frames of the part-3 problem")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)

    from islam_gtsam.backend import build_graph, solve
    from islam_gtsam.backend.batched import PVGOObjective
    from islam_gtsam.backend.graph import imu_constants
    from islam_gtsam.backend.solvers import LMParams, levenberg_marquardt
    from islam_gtsam.config import load_config
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("kitti", args.frames, num_loops=args.loops, seed=0)
    problem = synth.problem
    base = dataclasses.replace(load_config("kitti").backend, init="vo")
    rel_tol = base.relative_tolerance
    rows = []
    print(
        f"KITTI 00 synthetic PVGO, {problem.num_frames} frames, {len(problem.loops)} loops, "
        f"relative tolerance {rel_tol:g}"
    )

    # Part 1: schedules on the full PVGO (what solve_lm runs).
    graph, values, index = build_graph(problem, base)
    objective = PVGOObjective(
        graph, index, problem, base.imu_frame, imu_constants(problem), np.arange(problem.num_frames)
    )
    schedules = {
        "nielsen, lambda0 1e-5 (first back-end)": LMParams(
            relative_tolerance=rel_tol, schedule="nielsen", lambda_initial=1e-5
        ),
        "gtsam 10x, lambda0 1e-5": LMParams(relative_tolerance=rel_tol, lambda_initial=1e-5),
        "gtsam 10x, lambda0 1e-9 (default)": LMParams(relative_tolerance=rel_tol, lambda_initial=1e-9),
    }
    for name, params in schedules.items():
        (out, stats), dt = _best(
            lambda params=params: levenberg_marquardt(graph, values, params, check=False, objective=objective),
            args.repeats,
        )
        rows.append(
            (
                "full PVGO",
                f"ours, {name}",
                stats.iterations,
                stats.rejected_steps,
                dt,
                2.0 * stats.error_final,
                stats.converged,
            )
        )
    res = solve(problem, base)
    rows.append(
        (
            "full PVGO",
            "solve_lm (build + LM + result)",
            res.iterations,
            res.info["lm_rejected_steps"],
            res.time_s,
            res.cost,
            res.converged,
        )
    )

    # Part 2: a built-in-only graph: GTSAM's own LM is fast on it, same graph and start for both.
    native_cfg = dataclasses.replace(base, imu_frame="dead_reckoning", w_tv=0.0)
    ngraph, nvalues, _ = build_graph(problem, native_cfg)
    for lam0 in (1e-5, 1e-9):
        (out, iters, _), dt = _best(lambda lam0=lam0: _gtsam_lm(ngraph, nvalues, rel_tol, 100, lam0), args.repeats)
        rows.append(
            (
                "built-in only",
                f"GTSAM LevenbergMarquardtOptimizer, lambda0 {lam0:g}",
                iters,
                None,
                dt,
                2.0 * ngraph.error(out),
                iters < 100,
            )
        )
    for name, params in schedules.items():
        (out, stats), dt = _best(
            lambda params=params: levenberg_marquardt(
                ngraph, nvalues, dataclasses.replace(params, max_iterations=100), check=False
            ),
            args.repeats,
        )
        rows.append(
            (
                "built-in only",
                f"ours, {name}",
                stats.iterations,
                stats.rejected_steps,
                dt,
                2.0 * stats.error_final,
                stats.converged,
            )
        )

    # Part 3: small full PVGO with custom factors: GTSAM's LM copies its Values per callback, so small N only.
    small = make_synthetic_problem("kitti", args.small, num_loops=5, seed=1).problem
    sgraph, svalues, sindex = build_graph(small, base)
    sobjective = PVGOObjective(sgraph, sindex, small, base.imu_frame, imu_constants(small), np.arange(small.num_frames))
    out, iters, dt = _gtsam_lm(sgraph, svalues, rel_tol, 100)
    rows.append(
        (
            f"full PVGO N={small.num_frames}",
            "GTSAM LevenbergMarquardtOptimizer, lambda0 1e-5",
            iters,
            None,
            dt,
            2.0 * sgraph.error(out),
            iters < 100,
        )
    )
    (o2, stats), dt = _best(
        lambda: levenberg_marquardt(
            sgraph, svalues, LMParams(relative_tolerance=rel_tol), check=False, objective=sobjective
        ),
        args.repeats,
    )
    rows.append(
        (
            f"full PVGO N={small.num_frames}",
            "ours, gtsam 10x, lambda0 1e-9 (default)",
            stats.iterations,
            stats.rejected_steps,
            dt,
            2.0 * sgraph.error(o2),
            stats.converged,
        )
    )

    header = ("graph", "solver", "iterations", "rejected", "time s", "final cost L", "converged")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for g, s, it, rej, dt, cost, conv in rows:
        print(f"| {g} | {s} | {it} | {'-' if rej is None else rej} | {dt:.2f} | {cost:.10g} | {conv} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
