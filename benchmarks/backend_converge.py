"""Why a PVGO solve does not converge: re-solves of a run's problem.npz with several solvers and loop sets.

    PYTHONPATH=. python benchmarks/backend_converge.py RUN_DIR [RUN_DIR ...] \
        [--variants ours:none,ours:all:dcs,gtsam:none,gnc:all] [--set backend.max_iterations=200]

Each RUN_DIR is a folder of benchmarks/fusion.py (problem.npz, run.json naming the render, whose ground
truth marks each loop edge right or wrong, as the benchmark does). A variant is SOLVER:LOOPS[:ROBUST]:

- SOLVER `ours`: islam_gtsam.backend.solve (our LM over the batched objective) with the run's preset;
  `gtsam`: GTSAM's own LevenbergMarquardtOptimizer on the native graph (backend/native.py; loop edges
  with the backend.loop_robust kernel); `gnc`: GTSAM's GncLMOptimizer (TLS) on the native graph, every
  factor but the loop edges a known inlier.
- LOOPS `none` | `right` (only the edges the ground truth calls right) | `all`.
- ROBUST (ours only): the loop.robust of the solve, `dcs` (the default) | `gnc` | `kernel`.

Prints one row per variant: converged, iterations, final cost L, ATE, KITTI t_rel / r_rel, seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

from fusion import WRONG_EDGE, loop_edge_errors
from fusion_weights import _chain, evaluate, load_run_problem, run_info

log = logging.getLogger("backend_converge")

DEFAULT_VARIANTS = "ours:none,gtsam:none,ours:right:dcs,ours:all:dcs,ours:all:gnc,gtsam:right,gnc:all"


def split_loops(problem, T_gt: np.ndarray, preset: str):
    """(right edges, wrong edges) of the problem against the ground truth (fusion.py's rule)."""
    edges = [{"i": e.i, "j": e.j, "T_bi_bj": e.T_bi_bj} for e in problem.loops]
    max_deg, max_m = WRONG_EDGE[preset]
    right, wrong = [], []
    for e, (r, t) in zip(problem.loops, loop_edge_errors(edges, T_gt)):
        (right if r <= max_deg and t <= max_m else wrong).append(e)
    return right, wrong


def _as_row(res) -> dict:
    """A PVGOResult as the dict the solvers below return (T, converged, iterations, cost, reason, info)."""
    return {
        "T": res.T_world_body,
        "converged": res.converged,
        "iterations": res.iterations,
        "cost": res.cost,
        "reason": res.info.get("reason", ""),
        "info": res.info,
    }


def solve_variant(problem, cfg_all, solver: str, robust: str | None):
    """(PVGOResult-like dict: T, converged, iterations, cost, reason)."""
    from islam_gtsam.backend import solve

    if solver == "ours":
        loop_cfg = dataclasses.replace(cfg_all.loop, robust=robust or "dcs")
        res = solve(problem, cfg_all.backend, loop_cfg=loop_cfg)
        return _as_row(res)
    from islam_gtsam.backend import native

    cfg = dataclasses.replace(cfg_all.backend, formulation="native")
    if solver == "gtsam":
        res = native.solve_lm_native(problem, cfg)
        return _as_row(res)
    import gtsam

    from islam_gtsam.backend import graph as G

    cfg = dataclasses.replace(cfg, loop_robust="none")
    graph, values, index = native.build_native_graph(problem, cfg)
    loop_slots = {s for s, k in enumerate(index.kinds) if k == "loop"}
    params = gtsam.GncLMParams()
    params.setKnownInliers([s for s in range(graph.size()) if s not in loop_slots])
    params.setLossType(gtsam.GncLossType.TLS)
    opt = gtsam.GncLMOptimizer(graph, values, params)
    out = opt.optimize()
    weights = np.asarray(opt.getWeights())
    T, _ = G.extract_states(out, range(problem.num_frames))
    return {
        "T": T,
        "converged": None,
        "iterations": None,
        "cost": 2.0 * graph.error(out),
        "reason": f"GNC weights of the loop edges: {np.round(weights[sorted(loop_slots)], 3).tolist()}",
        "info": {},
    }


def study(run_dir: Path, variants: list[str], sets: list[str]) -> list[dict]:
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence

    render, preset = run_info(run_dir)
    seq = open_sequence(render)
    gt = seq.groundtruth_at_frames()
    problem = load_run_problem(run_dir)
    cfg = load_config(run_dir / "config.yaml", dict(s.split("=", 1) for s in sets) or None)
    right, wrong = split_loops(problem, gt.T_world_body, preset)
    kitti = preset == "kitti"
    rows = [
        {
            "run": run_dir.name,
            "variant": "VO chain",
            "loops": "-",
            **evaluate(seq.t_ns, gt.T_world_body, _chain(problem), kitti),
        }
    ]
    print(
        f"{run_dir.name}: {problem.num_frames} frames, {len(problem.loops)} loop edges "
        f"({len(wrong)} wrong: {[(e.i, e.j) for e in wrong]})",
        flush=True,
    )
    for spec in variants:
        parts = spec.split(":")
        solver, loops = parts[0], parts[1]
        robust = parts[2] if len(parts) > 2 else None
        edges = {"none": [], "right": right, "all": list(problem.loops)}[loops]
        if loops != "none" and not problem.loops:
            continue
        prob = dataclasses.replace(problem, loops=edges)
        t = time.perf_counter()
        try:
            out = solve_variant(prob, cfg, solver, robust)
        except Exception as exc:  # a failing solver is a row
            rows.append({"run": run_dir.name, "variant": spec, "loops": len(edges), "reason": f"failed: {exc}"})
            continue
        row = {
            "run": run_dir.name,
            "variant": spec,
            "loops": len(edges),
            "converged": out["converged"],
            "iterations": out["iterations"],
            "cost": out["cost"],
            "seconds": time.perf_counter() - t,
            "reason": out["reason"][:120],
            **evaluate(seq.t_ns, gt.T_world_body, out["T"], kitti),
        }
        rl = out["info"].get("robust_loops")
        if rl:
            row["switched_off"] = len(rl["switched_off"])
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items()}, default=str), flush=True)
    return rows


def format_rows(rows: list[dict]) -> str:
    head = "| run | variant | loops | converged | iterations | cost L | ATE [m] | t_rel [%] | r_rel [deg/100m] | s |"
    lines = [head, "|---|---|---:|---|---:|---:|---:|---:|---:|---:|"]

    def f(x, fmt):
        return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)

    for r in rows:
        lines.append(
            f"| {r['run']} | {r['variant']} | {r.get('loops', '-')} | {r.get('converged', '-')} | "
            f"{r.get('iterations') if r.get('iterations') is not None else '-'} | {f(r.get('cost'), '.6g')} | "
            f"{f(r.get('ate'), '.3f')} | {f(r.get('t_rel'), '.2f')} | {f(r.get('r_rel'), '.2f')} | "
            f"{f(r.get('seconds'), '.1f')} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--variants", default=DEFAULT_VARIANTS)
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE config override")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rows = []
    for run in args.runs:
        rows += study(run, args.variants.split(","), args.sets)
    print()
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
