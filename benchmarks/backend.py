"""Back-end benchmark: GTSAM lm / isam2 / window and PyPose LM side by side, plus real pose graphs.

    .venv/bin/python benchmarks/backend.py [--quick] [--sizes 50,200,1000,4000] [--loops 50]
        [--sources euroc,kitti] [--pose-graphs/--no-pose-graphs] [--write-docs]

Part 1, synthetic PVGO problems (islam_gtsam.testing.problems) built from the REAL EuRoC V1_01
and KITTI 00 ground truth with noisy VO / IMU measurements, each size with and without loop
edges: final cost L, ATE RMSE against the truth (SE(3) Umeyama alignment, evo), wall time, and for
iSAM2 the median / max per-update latency. EuRoC V1_01 holds 2895 frames at 20 Hz, so N > 2895
is sampled at 30 Hz (interpolated ground truth, said in the table). PyPose's LM is dense: it is
refused above a memory bound (BackendConfig.pypose_max_jacobian_mb) and stopped at a time
bound; the table says so instead of leaving the row out.

Part 2, the real 3D pose graphs (../shared/data/pose_graphs and gtsam's sphere2500.txt): our
C_VO / loop factors (BetweenFactorPose3 with each edge's information) solved by the back-end's
Python-driven LM, against GTSAM's own graph from gtsam.readG2o solved by
gtsam.LevenbergMarquardtOptimizer; both with the same prior on the first pose and tolerances.

Not a test: it prints one table (and with --write-docs writes it into docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("benchmarks.backend")

SIZES = (50, 200, 1000, 4000)
QUICK_SIZES = (50, 200)
POSE_GRAPHS = ("parking-garage", "cubicle", "torus3D", "sphere2500")
PYPOSE_TIME_LIMIT_S = 120.0
# VO chaining: IMU dead reckoning of the noisy deltas drifts by kilometres over 4000 frames
# (gravity leaks through the rotation random walk) and leaves LM stuck at L ~ 1e6 (measured:
# euroc N=4000 with loops, init imu L = 1.02e6 after 14 iterations; init vo L = 1.53 after 6).
INIT = "vo"
EUROC_MAX_FRAMES_20HZ = 2895


def ate_rmse_m(T_true: np.ndarray, T_est: np.ndarray) -> float:
    """Position ATE RMSE (m) after SE(3) Umeyama alignment (evo)."""
    from evo.core.geometry import umeyama_alignment

    from islam_gtsam.evaluation.metrics import ate

    R, t, _ = umeyama_alignment(T_est[:, :3, 3].T, T_true[:, :3, 3].T, False)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    stats, _ = ate(T_true, A @ T_est)
    return float(stats["rmse"])


def _backend_config(source: str, **changes):
    from islam_gtsam.config import load_config

    cfg = load_config(source).backend  # the dataset's weights (authors' scripts)
    return dataclasses.replace(cfg, **changes)


def run_synthetic(source: str, num_frames: int, num_loops: int, seed: int = 0) -> list[dict]:
    """Rows (one per solver) for one synthetic problem."""
    from islam_gtsam.backend import solve
    from islam_gtsam.backend.pypose_backend import dense_problem_size
    from islam_gtsam.errors import IslamError
    from islam_gtsam.testing.problems import make_synthetic_problem

    rate = 30.0 if (source == "euroc" and num_frames > EUROC_MAX_FRAMES_20HZ) else None
    synth = make_synthetic_problem(source, num_frames, num_loops=num_loops, rate_hz=rate, seed=seed)
    problem = synth.problem
    base = {
        "problem": f"{source} N={num_frames}" + (f" @{synth.rate_hz:.0f}Hz" if rate else ""),
        "loops": len(problem.loops),
    }
    rows = []
    for solver in ("lm", "isam2", "window", "pypose"):
        row = dict(base, solver=solver if solver != "pypose" else "pypose-lm")
        cfg = _backend_config(
            source,
            init=INIT,
            solver=solver if solver != "pypose" else "lm",
            backend="pypose" if solver == "pypose" else "gtsam",
            pypose_time_limit_s=PYPOSE_TIME_LIMIT_S,
        )
        if solver == "pypose":
            _, _, mb = dense_problem_size(problem)
            if mb > cfg.pypose_max_jacobian_mb:
                row["note"] = (
                    f"skipped: dense LM needs ~{mb / 1024:.1f} GB > {cfg.pypose_max_jacobian_mb / 1024:.1f} GB"
                )
                rows.append(row)
                continue
        try:
            res = solve(problem, cfg)
        except IslamError as exc:
            row["note"] = f"error: {exc}"
            rows.append(row)
            continue
        row.update(
            cost=res.cost,
            ate_m=ate_rmse_m(synth.T_world_body, res.T_world_body),
            time_s=res.time_s,
            iterations=res.iterations,
            converged=res.converged,
        )
        if solver == "isam2" and "latency_median_s" in res.info:
            row["latency_ms"] = (1e3 * res.info["latency_median_s"], 1e3 * res.info["latency_max_s"])
        if not res.converged:
            row["note"] = f"not converged ({res.info.get('stopped_by', res.info.get('reason', ''))})".replace(" ()", "")
        rows.append(row)
    return rows


def run_pose_graph(path: Path, label: str) -> list[dict]:
    """Our BetweenFactorPose3 graph with the Python-driven LM vs gtsam.readG2o + LevenbergMarquardtOptimizer."""
    import gtsam

    from islam_gtsam.backend.solvers import LMParams, levenberg_marquardt
    from islam_gtsam.data.g2o import non_positive_definite_edges, pose_graph_factors, pose_graph_from_gtsam, read_g2o_3d

    max_iterations, rel_tol = 100, 1e-8
    t = time.perf_counter()
    toro = path.suffix == ".txt"  # gtsam's sphere2500.txt: TORO EDGE3 lines, no vertices
    if toro:
        ref_graph, _ = gtsam.readG2o(str(path), True)
        graph = pose_graph_from_gtsam(ref_graph, None, path.stem)
    else:
        graph = read_g2o_3d(path)
    size = f"{graph.num_vertices} poses, {graph.num_edges} edges"
    row = {"problem": label, "loops": graph.num_edges - graph.num_vertices + 1, "solver": "ours: C_VO/loop + LM"}
    bad = non_positive_definite_edges(graph)
    if bad.size:
        row["note"] = (
            f"{size}; rejected: {bad.size} edges have non-PD information as published "
            f"(readG2o's Cholesky silently alters them)"
        )
        rows = [row]
    else:
        ours_graph, ours_values = pose_graph_factors(graph)
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        values, stats = levenberg_marquardt(
            ours_graph, ours_values, LMParams(max_iterations=max_iterations, relative_tolerance=rel_tol)
        )
        t_ours = time.perf_counter() - t
        row.update(
            cost=2.0 * ours_graph.error(values),
            time_s=t_ours,
            iterations=stats.iterations,
            converged=stats.converged,
            note=f"{size}; read+build {t_build:.2f} s"
            + ("" if stats.converged else f"; not converged ({stats.reason})"),
        )
        rows = [row]
    t = time.perf_counter()
    ref_graph, ref_values = gtsam.readG2o(str(path), True)
    if toro:  # no vertices in the file: the same chained start as ours
        ref_values = gtsam.Values()
        for key, T in zip(graph.vertex_ids, graph.T_world_vertex):
            ref_values.insert(int(key), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
    first = int(graph.vertex_ids[0])
    ref_graph.add(
        gtsam.PriorFactorPose3(first, ref_values.atPose3(first), gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6)))
    )
    t_read = time.perf_counter() - t
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(rel_tol)
    params.setAbsoluteErrorTol(1e-12)
    t = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values, params)
    result = optimizer.optimize()
    t_ref = time.perf_counter() - t
    hit_max = optimizer.iterations() >= max_iterations
    rows.append(
        {
            "problem": label,
            "loops": rows[0]["loops"],
            "solver": "gtsam readG2o + LM optimizer",
            "cost": 2.0 * ref_graph.error(result),
            "time_s": t_ref,
            "iterations": optimizer.iterations(),
            "converged": not hit_max,
            "note": f"readG2o {t_read:.2f} s"
            + (f"; not converged (stopped at max_iterations={max_iterations})" if hit_max else ""),
        }
    )
    return rows


def format_table(rows: list[dict]) -> str:
    """One markdown table of every row."""
    head = "| problem | loops | solver | final cost L | ATE RMSE (m) | time (s) | iSAM2 update median / max (ms) | iters | note |"
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lat = r.get("latency_ms")
        lines.append(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |".format(
                r["problem"],
                r.get("loops", ""),
                r["solver"],
                f"{r['cost']:.6g}" if "cost" in r else "-",
                f"{r['ate_m']:.4f}" if "ate_m" in r else "-",
                f"{r['time_s']:.3f}" if "time_s" in r else "-",
                f"{lat[0]:.3f} / {lat[1]:.3f}" if lat else "",
                r.get("iterations", ""),
                r.get("note", ""),
            )
        )
    return "\n".join(lines)


def compare_backends(
    sizes=SIZES, num_loops: int = 50, sources=("euroc", "kitti"), pose_graphs: bool = True, seed: int = 0, progress=None
) -> tuple[str, list[dict]]:
    """Run everything and return (markdown table, rows)."""
    rows: list[dict] = []
    for source in sources:
        for n in sizes:
            for loops in (0, num_loops) if num_loops > 0 else (0,):
                if progress:
                    progress(f"{source} N={n} loops={loops}")
                new = run_synthetic(source, n, loops, seed)
                rows += new
                if progress:  # rows as they finish: a long run shows its results before the end
                    progress("\n" + format_table(new).split("\n", 2)[2])
    if pose_graphs:
        import gtsam

        from islam_gtsam.paths import data_root

        graphs = [(data_root() / "pose_graphs" / f"{name}.g2o", name) for name in POSE_GRAPHS]
        graphs.append((Path(gtsam.findExampleDataFile("sphere2500.txt")), "gtsam sphere2500.txt"))
        for path, label in graphs:
            if not path.is_file():
                rows.append({"problem": label, "solver": "-", "note": f"skipped: {path} absent"})
                continue
            if progress:
                progress(label)
            rows += run_pose_graph(path, label)
            if progress:
                progress("  " + "; ".join(f"{r['solver']}: {r.get('time_s', float('nan')):.2f} s" for r in rows[-2:]))
    return format_table(rows), rows


def _write_docs(table: str, command: str) -> Path:
    import platform

    from islam_gtsam.io_utils import write_text_atomic
    from islam_gtsam.paths import repo_root

    path = repo_root() / "docs" / "benchmarks.md"
    marker = "<!-- backend benchmark -->"
    old = path.read_text() if path.is_file() else "# Benchmarks\n"
    section = (
        f"{marker}\n## Back-end: GTSAM lm / isam2 / window vs PyPose LM, and real pose graphs\n\n"
        f"Command: `{command}`  \nDate: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M UTC}, "
        f"{platform.processor() or platform.machine()}, torch threads 1, machine shared with other jobs "
        f"(timings noisy).\n\n"
        "**Problems.** `islam_gtsam.testing.problems.make_synthetic_problem`: real ground truth "
        "(EuRoC V1_01 vicon csv at 20 Hz with velocities; KITTI 00 poses at 9.65 Hz with their real "
        "timestamps, body = cam0 turned to x forward / z up, velocities by central differences), true "
        "VO relative poses and IMU deltas (dR, dp, dv from a zero state without gravity) plus seeded "
        "Gaussian noise (EuRoC: VO 0.005 rad / 0.01 m, KITTI: 0.002 rad / 0.03 m; IMU 5e-4 rad, "
        "5e-4 m, 2e-3 m/s per frame pair), R_world_body_dr chained from the noisy dR, loop edges between "
        "frames < 0.5 m (EuRoC) / 5 m (KITTI) apart and >= 100 frames apart in time (the first N frames "
        "of KITTI 00 revisit nothing before frame ~1570, so its small problems have 0 loops: the "
        "'loops' column gives the real count). EuRoC V1_01 has 2895 frames at 20 Hz, so N = 4000 is "
        "sampled at 30 Hz (interpolated). Seed 0.\n\n"
        "**Columns.** L = 2 * graph.error() with the dataset's weights (configs/euroc.yaml, kitti.yaml), "
        "imu_frame graph, VO-chaining init (IMU dead reckoning drifts by kilometres over 4000 frames: "
        "there LM stalls at L ~ 1e6, measured on euroc N=4000), Huber (k = 1.345) on loop edges; the same number for "
        "every solver (the PyPose back-end evaluates the identical residuals, tested to 1e-9). ATE: "
        "position RMSE after SE(3) Umeyama alignment (evo). 'window' chains windows of 8 frames and "
        "drops loop edges that span windows (the authors' scheme; its log says so), which is why its "
        "cost and ATE differ with loops. PyPose's LM (Cholesky, TrustRegion) is dense: refused above "
        "backend.pypose_max_jacobian_mb (2 GB; estimated as J^T J + 6 dense Jacobians, calibrated at "
        f"N = 400) and stopped after {PYPOSE_TIME_LIMIT_S:g} s.\n\n"
        "**Pose graphs.** Our C_VO/loop factors (BetweenFactorPose3 with each edge's information, read by "
        "`islam_gtsam.data.g2o`, g2o [t, r] permuted to gtsam [r, t]) solved by the back-end's "
        "Python-driven LM, against gtsam.readG2o's graph solved by gtsam.LevenbergMarquardtOptimizer; "
        "both from the file's initial poses (gtsam's sphere2500.txt is TORO EDGE3 without vertices: "
        "poses chained along the edges), a 1e-6 prior on the first pose, relative tolerance 1e-8, at "
        "most 100 iterations. 'loops' = edges beyond a spanning tree. cubicle.g2o as published has "
        "5021 edges whose information matrix is not positive definite; our reader rejects them (a "
        "clear error), gtsam.readG2o accepts the file and its Cholesky silently builds different "
        "noise models.\n\n"
        f"{table}\n{marker}\n"
    )
    if marker in old:
        start = old.index(marker)
        end = old.index(marker, start + len(marker)) + len(marker) + 1
        new = old[:start] + section + old[end:]
    else:
        new = old.rstrip("\n") + "\n\n" + section
    return write_text_atomic(path, new)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"sizes {QUICK_SIZES} only, no pose graphs")
    parser.add_argument("--sizes", default=None, help="comma-separated N, e.g. 50,200,1000,4000")
    parser.add_argument("--loops", type=int, default=50, help="loop edges of the 'with loops' rows")
    parser.add_argument("--sources", default="euroc,kitti")
    parser.add_argument("--no-pose-graphs", action="store_true")
    parser.add_argument("--write-docs", action="store_true", help="write the table into docs/benchmarks.md")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)
    sizes = QUICK_SIZES if args.quick else SIZES
    if args.sizes:
        sizes = tuple(int(x) for x in args.sizes.split(","))
    table, _ = compare_backends(
        sizes,
        args.loops,
        tuple(args.sources.split(",")),
        pose_graphs=not (args.quick or args.no_pose_graphs),
        progress=lambda msg: print(f"... {msg}", file=sys.stderr, flush=True),
    )
    print(table)
    if args.write_docs:
        command = "python benchmarks/backend.py " + " ".join(argv if argv is not None else sys.argv[1:])
        print(f"written to {_write_docs(table, command.strip())}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
