"""Online back-end benchmark: iSAM2 and batch LM, ours against a native GTSAM anchor in the same run.

    .venv/bin/python benchmarks/online.py [--sizes 1000,2000,4541] [--loops 50] [--repeats 1]
        [--custom-isam2-max 1000] [--lm-repeats 2]

Problem: the KITTI-00-length synthetic PVGO of the issue (islam_gtsam.testing.problems: the real
KITTI 00 ground truth with noisy VO / IMU, `kitti` preset weights, init 'vo', 50 loop edges), the
first N frames.

Rows, per N, each run in this process one after the other (paired; the order alternates per repeat):
- **ours, native** (backend.formulation 'native', the default for iSAM2): BetweenFactorPose3 for
  C_VO and loops, one gtsam.ImuFactor per pair for C_IMU^R, C_txv, C_dv (the paper's cost,
  factors/native.py); `NativeIsam2.add_frame` per frame (factor construction, ISAM2.update, current
  pose), then `finish`.
- **native anchor**: the same problem with built-in factors only as in docs/backend_gtsam.md
  (imu_frame 'dead_reckoning', w_tv = 0: BetweenFactorPose3 for C_VO, loops, rotation-only C_IMU^R,
  BetweenFactorPoint3 for C_dv), each frame's factors built when it arrives, one ISAM2.update +
  current pose per frame, same iSAM2 parameters.
- **ours, custom** (formulation 'custom', the first back-end's CustomFactor terms relinearized
  from Python): only up to --custom-isam2-max frames (it is O(N^2)).

Columns: update = ISAM2.update + the current pose (what a frame waits for once its factors exist);
frame = that plus building the frame's factors in Python (for ours: the ImuFactor's PIM is read from
GTSAM's text archive, factors/native.py); total = sum of frame times; final cost = L after the
run's final updates (and the batch-LM finish if its certificate failed), against the batch LM
optimum of the same formulation.

Batch LM at the largest N: ours custom (`solve_lm`, Python-driven), ours native (`solve_lm` with
formulation 'native': build + GTSAM's LM + result), GTSAM's LevenbergMarquardtOptimizer alone on
the same native graph and on the anchor graph (graph prebuilt). Best of --lm-repeats.

The machine is 2 shared cores; other jobs run beside this one, so compare rows within one run only.
Not a test: it prints tables (markdown).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def _stats_ms(x) -> tuple[float, float, float, float]:
    x = np.asarray(x, dtype=np.float64) * 1e3
    return float(np.median(x)), float(np.percentile(x, 99)), float(x.max()), float(x.sum())


def anchor_config(base, factorization: str = "cholesky"):
    """Built-in factors only: imu_frame dead_reckoning, w_tv 0, custom formulation (all BetweenFactors).
    GTSAM's default Cholesky; at 4541 frames it failed (indeterminate clique at frame 2668), so
    --anchor-qr runs it on QR like ours."""
    return dataclasses.replace(
        base,
        imu_frame="dead_reckoning",
        w_tv=0.0,
        formulation="custom",
        imu_bias="none",
        isam2_factorization=factorization,
    )


def run_anchor_isam2(problem, cfg) -> dict:
    """One ISAM2.update per frame with built-in factors only (anchor_config), each frame's factors
    built from the problem's arrays when the frame arrives (graph.add_pair_factors / add_loop_factor,
    the same constructors ours uses for C_VO and loops), same iSAM2 parameters."""
    import gtsam

    from factors.pvgo import V, X
    from islam_gtsam.backend import graph as G
    from islam_gtsam.backend.native import isam2_params

    models = G.NoiseModels(problem, cfg, G.imu_constants(problem))
    index = G.FactorIndex()
    loops_at: dict[int, list[int]] = {}
    for n, e in enumerate(problem.loops):
        loops_at.setdefault(max(e.i, e.j), []).append(n)
    full = gtsam.NonlinearFactorGraph()
    isam = gtsam.ISAM2(isam2_params(cfg))
    T, v = np.asarray(problem.T_world_body0, float), G.initial_velocity0(problem)
    upd, frame, upd_cpu, frame_cpu = [], [], [], []
    causal = np.empty((problem.num_frames, 3))
    for k in range(problem.num_frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        new = gtsam.NonlinearFactorGraph()
        if k == 0:
            G.add_priors(new, index, models, 0, T, problem.v_world0)
        else:
            G.add_pair_factors(new, index, problem, cfg, models, k - 1)
            for n in loops_at.get(k, ()):
                G.add_loop_factor(new, index, problem, models, n)
            T, v = G.predict_next(problem, cfg, k - 1, T, v)
        values = gtsam.Values()
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
        values.insert(V(k), np.asarray(v, float).copy())
        full.push_back(new)
        t1, c1 = time.perf_counter(), time.thread_time()
        isam.update(new, values)
        T = isam.calculateEstimatePose3(X(k)).matrix()
        v = np.asarray(isam.calculateEstimatePoint3(V(k)), float)
        t2, c2 = time.perf_counter(), time.thread_time()
        causal[k] = T[:3, 3]
        upd.append(t2 - t1)
        frame.append(t2 - t0)
        upd_cpu.append(c2 - c1)
        frame_cpu.append(c2 - c0)
    if "tv" in index.kinds:
        raise RuntimeError("the anchor graph has custom factors")
    t = time.perf_counter()
    est = isam.calculateBestEstimate()
    cost = 2.0 * full.error(est)
    return {
        "update": upd,
        "frame": frame,
        "update_cpu": upd_cpu,
        "frame_cpu": frame_cpu,
        "finish_s": time.perf_counter() - t,
        "cost": cost,
        "causal": causal,
    }


def run_native_isam2(problem, cfg) -> dict:
    from islam_gtsam.backend.native import NativeIsam2

    run = NativeIsam2(problem, cfg)
    loops_at: dict[int, list[int]] = {}
    for n, e in enumerate(problem.loops):
        loops_at.setdefault(max(e.i, e.j), []).append(n)
    causal = np.empty((problem.num_frames, 3))
    for k in range(problem.num_frames):
        causal[k] = run.add_frame(k, loops_at.get(k, []))[0][:3, 3]
    t = time.perf_counter()
    est, info = run.finish()
    finish_s = time.perf_counter() - t
    upd = np.asarray(run.update_s)
    cpu = np.asarray(run.update_cpu_s)
    return {
        "update": upd,
        "frame": upd + np.asarray(run.build_s),
        "update_cpu": cpu,
        "frame_cpu": cpu + np.asarray(run.build_cpu_s),
        "finish_s": finish_s,
        "cost": 2.0 * run.graph.error(est),
        "isam2_cost": info["isam2_cost"],
        "final_batch": info["final_batch_lm"] is not None,
        "recoveries": len(info["recoveries"]),
        "gn": info["gauss_newton_relative_decrease"],
        "causal": causal,
    }


def run_custom_isam2(problem, cfg) -> dict:
    from islam_gtsam.backend import solve

    t = time.perf_counter()
    res = solve(problem, dataclasses.replace(cfg, solver="isam2", formulation="custom"))
    wall = time.perf_counter() - t
    upd = np.asarray(res.info["update_latency_s"])
    fb = res.info.get("final_batch_lm")
    nan = np.full(upd.shape, np.nan)  # solve_isam2 times updates by wall clock only
    return {
        "update": upd,
        "frame": upd,
        "update_cpu": nan,
        "frame_cpu": nan,
        "finish_s": wall - upd.sum(),
        "cost": res.cost,
        "isam2_cost": fb["isam2_cost"] if fb else res.cost,
        "final_batch": fb is not None,
    }


def _best(fn, repeats: int):
    best = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        if best is None or dt < best[1]:
            best = (out, dt)
    return best


def lm_rows(problem, base, repeats: int) -> list[tuple]:

    from islam_gtsam.backend import graph as G
    from islam_gtsam.backend import native, solve

    nat = dataclasses.replace(base, formulation="native")
    rows = []
    res, dt = _best(lambda: solve(problem, dataclasses.replace(base, formulation="custom")), repeats)
    rows.append(("ours, custom: solve_lm (build + Python-driven LM + result)", res.iterations, dt, res.cost))
    res, dt = _best(lambda: solve(problem, nat), repeats)
    rows.append(("ours, native: solve_lm (build + GTSAM LM + result)", res.iterations, dt, res.cost))
    rows.append(("  of which build", "", res.info["build_s"], ""))
    graph, values, _ = native.build_native_graph(problem, nat)
    (out, info), dt = _best(lambda: native.gtsam_lm(graph, values, nat), repeats)
    rows.append(
        ("GTSAM LevenbergMarquardtOptimizer, native graph (prebuilt)", info["iterations"], dt, 2.0 * graph.error(out))
    )
    acfg = anchor_config(base)
    agraph, avalues, _ = G.build_graph(problem, acfg)
    (out, info), dt = _best(lambda: native.gtsam_lm(agraph, avalues, acfg), repeats)
    rows.append(
        ("GTSAM LevenbergMarquardtOptimizer, anchor graph (prebuilt)", info["iterations"], dt, 2.0 * agraph.error(out))
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,2000,4541")
    parser.add_argument("--loops", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument(
        "--custom-isam2-max", type=int, default=1000, help="run the custom-formulation iSAM2 up to this N (0: never)"
    )
    parser.add_argument("--lm-repeats", type=int, default=2)
    parser.add_argument("--no-lm", action="store_true")
    parser.add_argument("--cholesky", action="store_true", help="also ours with Cholesky factorization (restarts)")
    parser.add_argument("--anchor-qr", action="store_true", help="the anchor's iSAM2 on QR (default: Cholesky)")
    parser.add_argument(
        "--linear-threshold",
        type=float,
        default=None,
        help="also ours with this backend.isam2_relinearize_threshold_linear (e.g. 0.01: one threshold for all)",
    )
    args = parser.parse_args(argv)

    from islam_gtsam.backend import native
    from islam_gtsam.config import load_config
    from islam_gtsam.testing.problems import make_synthetic_problem

    sizes = [int(s) for s in args.sizes.split(",")]
    base = dataclasses.replace(load_config("kitti").backend, init="vo")
    full = make_synthetic_problem("kitti", max(sizes), num_loops=args.loops, seed=0)
    print(
        f"KITTI 00 synthetic PVGO, {args.loops} loop edges asked, kitti preset weights; iSAM2 relinearize "
        f"threshold {base.isam2_relinearize_threshold} (rotations; translations, velocities, biases: "
        f"{base.isam2_relinearize_threshold_linear}), skip {base.isam2_relinearize_skip}; 2 shared cores\n"
    )
    print("Wall-clock columns, then the same as this thread's CPU time (cpu), which the load inflates far less.\n")
    print(
        "| N | loops | solver | update median ms | p99 ms | max ms | frame median ms | frame p99 ms | "
        "frame max ms | total s | finish s | total / N ms | cpu: update median / p99 / max ms | cpu: total s | "
        "final cost L | vs batch LM (rel) | causal position RMSE m |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in sizes:
        synth = make_synthetic_problem("kitti", n, num_loops=args.loops, seed=0) if n != max(sizes) else full
        problem = synth.problem
        nat = dataclasses.replace(base, formulation="native")
        lm_native = native.solve_lm_native(
            problem, dataclasses.replace(nat, relative_tolerance=1e-10, max_iterations=100)
        )
        chol = dataclasses.replace(nat, isam2_factorization="cholesky")
        anchor_fact = "QR" if args.anchor_qr else "Cholesky"
        runs = {
            "ours, native (QR, default)": lambda p=problem, c=nat: run_native_isam2(p, c),
            f"native anchor (built-ins only, {anchor_fact})": lambda p=problem: run_anchor_isam2(
                p, anchor_config(base, "qr" if args.anchor_qr else "cholesky")
            ),
        }
        if args.linear_threshold is not None:
            lin = dataclasses.replace(nat, isam2_relinearize_threshold_linear=args.linear_threshold)
            runs[f"ours, native, linear threshold {args.linear_threshold:g}"] = lambda p=problem, c=lin: (
                run_native_isam2(p, c)
            )
        if args.cholesky:
            runs["ours, native, Cholesky"] = lambda p=problem, c=chol: run_native_isam2(p, c)
        if n <= args.custom_isam2_max:
            runs["ours, custom (first back-end)"] = lambda p=problem: run_custom_isam2(p, base)
        order = list(runs)
        results: dict[str, list[dict]] = {name: [] for name in order}
        for rep in range(args.repeats):
            for name in order if rep % 2 == 0 else order[::-1]:
                results[name].append(runs[name]())
        for name in order:
            r = min(results[name], key=lambda x: float(np.sum(x["frame"])))
            um, up, ux, _ = _stats_ms(r["update"])
            fm, fp, fx, ft = _stats_ms(r["frame"])
            rel = ""
            if name.startswith("ours"):
                rel = f"{(r['cost'] - lm_native.cost) / lm_native.cost:+.1e}"
                if r.get("recoveries"):
                    rel += f"; {r['recoveries']} restart(s)"
                if "isam2_cost" in r:
                    rel += (
                        f" (before finish {(r['isam2_cost'] - lm_native.cost) / lm_native.cost:+.1e}"
                        + (", batch-LM finish" if r.get("final_batch") else "")
                        + ")"
                    )
            cm, cp, cx, _ = _stats_ms(r["update_cpu"])
            ct = float(np.sum(r["frame_cpu"]))
            err = r["causal"] - synth.T_world_body[:, :3, 3]
            rmse = float(np.sqrt(np.mean(np.sum(err * err, axis=1))))
            print(
                f"| {n} | {len(problem.loops)} | {name} | {um:.3f} | {up:.2f} | {ux:.1f} | {fm:.3f} | {fp:.2f} | "
                f"{fx:.1f} | {ft / 1e3:.2f} | {r['finish_s']:.2f} | {ft / n:.3f} | {cm:.3f} / {cp:.2f} / {cx:.1f} | "
                f"{ct:.2f} | {r['cost']:.10g} | {rel} | {rmse:.4f} |",
                flush=True,
            )
    if not args.no_lm:
        n = max(sizes)
        print(f"\nBatch LM, N = {n}, {len(full.problem.loops)} loops (best of {args.lm_repeats}):\n")
        print("| solver | iterations | time s | final cost L |")
        print("|---|---|---|---|")
        for name, its, dt, cost in lm_rows(full.problem, base, args.lm_repeats):
            print(f"| {name} | {its} | {dt:.3f} | {cost if cost == '' else f'{cost:.10g}'} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
