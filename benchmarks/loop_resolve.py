"""The loop stage of this checkout on a finished run's front-end, and the PVGO re-solved with its edges.

    python benchmarks/loop_resolve.py RUN:RENDER [RUN:RENDER ...] [--set loop.KEY=VALUE ...]
        [--cache DIR] [--json FILE] [--loops-dir DIR]

RUN is a run folder of `benchmarks/fusion.py` (its config.yaml and problem.npz, which holds the VO and
IMU terms the back-end solved), RENDER the sequence it ran on. The front-end (VO, IMU) is not re-run:
this measures a change of the loop stage alone, on exactly the measurements the run's back-end had.
For each sequence: the loop stage (benchmarks/loop_stage.py's run_one: detection with this checkout's
checks against the run's odometry, `--cache` as there), then `backend.solve` of the run's problem with
the new loop edges instead of its own, with the run's backend and loop settings (the robust loop
handling included), and the same figures as benchmarks/fusion.py: ATE of the PVGO (and KITTI drift),
loop edges in the graph and how many are wrong against the ground truth (fusion.py's WRONG_EDGE), next
to the run's own. The run's config.yaml is the run's resolved config: preset values that this checkout
adds or changes are not in it, so pass them with --set (e.g. the euroc preset's loop.odometry_rotation).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fusion import WRONG_EDGE, loop_edge_errors
from fusion_capture import load_problem
from fusion_weights import evaluate
from loop_stage import run_one

from islam_gtsam.backend import solve
from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence


def _wrong(edges, T_gt, preset: str) -> tuple[int, str]:
    errs = loop_edge_errors([{"i": e.i, "j": e.j, "T_bi_bj": e.T_bi_bj} for e in edges], T_gt)
    max_deg, max_m = WRONG_EDGE[preset]
    wrong = sum(1 for r, t in errs if r > max_deg or t > max_m)
    worst = f"{max(r for r, _ in errs):.1f} deg / {max(t for _, t in errs):.2f} m" if errs else "-"
    return wrong, worst


def resolve_one(run: Path, render: Path, overrides: dict, cache: Path | None, loops_dir: Path | None = None) -> dict:
    cfg = load_config(run / "config.yaml", overrides)
    preset = "kitti" if float(open_sequence(render, cfg.data).baseline_m) > 0.3 else "euroc"
    row = run_one(run, render, overrides, None, loops_dir, cache)
    seq = open_sequence(render, cfg.data)
    T_gt = seq.groundtruth_at_frames().T_world_body
    metrics = json.loads((run / "metrics.json").read_text())
    before = metrics["estimates"]["PVGO"]["ate_m"]["rmse"] if "PVGO" in metrics["estimates"] else float("nan")
    problem = load_problem(run / "problem.npz", with_loops=True)
    old_edges = list(problem.loops)
    edges = [LoopEdge(int(i), int(j), np.asarray(T), np.asarray(c)) for i, j, T, c in row.pop("_edges")]
    t0 = time.perf_counter()
    res = solve(dataclasses.replace(problem, loops=edges), cfg.backend, loop_cfg=cfg.loop)
    solve_s = time.perf_counter() - t0
    ev = evaluate(seq.t_ns, T_gt, res.T_world_body, preset == "kitti")
    w_old, worst_old = _wrong(old_edges, T_gt, preset)
    w_new, worst_new = _wrong(edges, T_gt, preset)
    return {
        "sequence": render.name,
        "edges_before": len(old_edges),
        "wrong_before": w_old,
        "worst_before": worst_old,
        "pvgo_ate_before": before,
        "edges_after": len(edges),
        "wrong_after": w_new,
        "worst_after": worst_new,
        "recall_after": row.get("recall"),
        "revisits": f"{row.get('revisit_queries_found')} / {row.get('revisit_queries')}",
        "pvgo_ate_after": ev["ate"],
        "t_rel_after": ev.get("t_rel"),
        "r_rel_after": ev.get("r_rel"),
        "converged": bool(res.converged),
        "solve_s": solve_s,
        "loop_stage": {k: row[k] for k in ("accepted", "wrong", "rejected_by") if k in row},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("pairs", nargs="+", help="RUN:RENDER")
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE (repeatable)")
    p.add_argument("--cache", type=Path, help="loop_stage.py's proposals cache")
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    p.add_argument("--loops-dir", type=Path, help="write each sequence's loops.json record (with errors) here")
    args = p.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.sets)}
    rows = []
    print(
        "| sequence | loop edges before (wrong) | PVGO ATE before [m] | loop edges after (wrong) | worst after | "
        "recall after | PVGO ATE after [m] | t_rel / r_rel after | converged |"
    )
    print("|---|---:|---:|---:|---|---:|---:|---|---|")
    for pair in args.pairs:
        run, render = (Path(x) for x in pair.split(":", 1))
        r = resolve_one(run, render, overrides, args.cache, args.loops_dir)
        rows.append(r)
        rel = "-" if r["t_rel_after"] is None else f"{r['t_rel_after']:.2f} % / {r['r_rel_after']:.2f}"
        rec = "-" if r["recall_after"] is None else f"{r['recall_after']:.3f} ({r['revisits']})"
        print(
            f"| {r['sequence']} | {r['edges_before']} ({r['wrong_before']}) | {r['pvgo_ate_before']:.3f} | "
            f"{r['edges_after']} ({r['wrong_after']}) | {r['worst_after']} | {rec} | {r['pvgo_ate_after']:.3f} | "
            f"{rel} | {r['converged']} |",
            flush=True,
        )
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1, default=float))
    for r in rows:
        print(f"{r['sequence']}: loop stage {r['loop_stage']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
