"""Loop-closure experiments: what loop closure buys, with and without imperative learning, per loop mode.

    PYTHONPATH=. .venv/bin/python benchmarks/loop_experiments.py --quick [--iterations 3] [--out runs/loop_exp]
    PYTHONPATH=. .venv/bin/python benchmarks/loop_experiments.py --tiers aliasing --modes pnp,network --learning off
    PYTHONPATH=. .venv/bin/python benchmarks/loop_experiments.py            # + KITTI 00 f0-2000 (hours)

Per sequence (cached renders under $ISLAM_RENDERS, default /work/cache/renders, see benchmarks/fusion.py)
one `islam-gtsam run` per loop mode (none / pnp / network: loop.measurement) x learning (off / on with
--iterations imperative iterations), each in its own folder (skipped when done). One row per run:
VO and PVGO ATE before and after learning, KITTI t_rel / r_rel (KITTI-like renders), loop edges
proposed / verified / accepted / wrong against the ground truth (the edges that entered the graph,
checked with benchmarks/fusion.py's thresholds), how the accepted edges were measured
(network / pnp-fallback / dropped), the loop stage's time, and the share of U carried by the loop
terms at the final solve. --plot draws the trajectories with the loop edges of one run per sequence.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

from benchmarks import fusion
from benchmarks.fusion import (
    WRONG_EDGE,
    Spec,
    _get,
    frame_groundtruth,
    loop_edge_errors,
    run_one,
)

log = logging.getLogger("loop_experiments")
DEFAULT_RENDERS = Path(os.environ.get("ISLAM_RENDERS", "/work/cache/renders"))
MODES = ("none", "pnp", "network")


# (spec, cached render folder, tier): sequences that revisit places. "quick": the EuRoC-like renders and
# the KITTI 00 segment with revisits; "aliasing": renders of the aliasing world (sim.aliasing_period_m,
# docs/simulator.md) along the same trajectories; "full": KITTI 00 frames 0-2000 (2074 frames).
_DUMMY = Path("/dev/null")
CATALOGUE: list[tuple[Spec, str, str]] = [
    (Spec("demo_room_5s", _DUMMY, "euroc", 5.0, width=320, height=224), "demo_room_5s_320x224_seed0", "demo"),
    (Spec("euroc_MH_01_30s", _DUMMY, "euroc", 30.0), "euroc_MH_01_30s", "quick"),
    (Spec("euroc_V1_01_30s", _DUMMY, "euroc", 30.0), "euroc_V1_01_30s", "quick"),
    # KITTI 00 frames 2330-3430: frames 2341-2469 are revisited at 3276-3429 (the shortest stretch of
    # KITTI 00 with a revisit inside it; no 800-frame window has one)
    (
        Spec("kitti_00_f2330-3430", _DUMMY, "kitti", 110.0, width=640, height=192),
        "kitti_00_f2330-3430_640x192_seed0",
        "quick",
    ),
    (
        Spec("euroc_MH_01_t30-60s_alias2m", _DUMMY, "euroc", 30.0),
        "euroc_MH_01_t30-60s_640x448_seed0_alias2m",
        "aliasing",
    ),
    (  # MH_01 90-120 s: 172 of 601 samples (10 Hz) come back within 1 m of a place left >= 10 s before
        Spec("euroc_MH_01_t90-120s_alias2m", _DUMMY, "euroc", 30.0),
        "euroc_MH_01_t90-120s_640x448_seed0_alias2m",
        "aliasing",
    ),
    (
        Spec("kitti_00_f2330-3430_alias24m", _DUMMY, "kitti", 110.0, width=640, height=192),
        "kitti_00_f2330-3430_640x192_seed0_alias24m",
        "aliasing",
    ),
    (Spec("kitti_00_f0-2000", _DUMMY, "kitti", 0.0), "kitti_00_f0-2000", "full"),
]


def specs(tiers: set[str]) -> list[tuple[Spec, str]]:
    """(spec, cached render folder name) of the catalogue's sequences in `tiers`."""
    return [(spec, folder) for spec, folder, tier in CATALOGUE if tier in tiers]


def run_args(mode: str, iterations: int) -> list[str]:
    """Extra CLI arguments of one cell (fusion.run_command adds --loops; `run_cell` drops it for mode none)."""
    args = ["--set", f"learning.iterations={iterations}"]
    if mode != "none":
        args += ["--set", f"loop.measurement={mode}"]
    return args


def run_cell(spec: Spec, render_dir: Path, out_dir: Path, python: str, mode: str, extra: list[str]) -> dict:
    """fusion.run_one (same subprocess, bench.json, skip when done), without --loops for mode none."""
    original = fusion.run_command

    def command(*args, **kw):
        cmd = original(*args, **kw)
        return [x for x in cmd if x != "--loops"] if mode == "none" else cmd

    fusion.run_command = command
    try:
        return run_one(spec, render_dir, out_dir, python, REPO, extra, capture=False)
    finally:
        fusion.run_command = original


def read_cell(spec: Spec, render_dir: Path, out_dir: Path, mode: str, learning: bool) -> dict:
    nan = float("nan")
    row = {
        "sequence": spec.name,
        "loops": mode,
        "learning": "on" if learning else "off",
        "vo_before": nan,
        "vo": nan,
        "pvgo_before": nan,
        "pvgo": nan,
        "t_rel": nan,
        "r_rel": nan,
        "proposed": None,
        "verified": None,
        "verified_wrong": None,
        "accepted": None,
        "wrong": None,
        "wrong_on": None,
        "how": "",
        "loop_s": nan,
        "U_loop_share": nan,
        "status": "not run",
    }
    bench = out_dir / "bench.json"
    rec = json.loads(bench.read_text()) if bench.is_file() else {}
    if rec.get("returncode", 0) != 0:
        row["status"] = f"failed: {rec.get('error', '')}"
    if not (out_dir / "metrics.json").is_file():
        return row
    m = json.loads((out_dir / "metrics.json").read_text())
    row["status"] = "ok"
    before = m.get("ate_rmse_before_learning_m") or {}
    row["vo"] = _get(m, "estimates", "VO", "ate_m", "rmse", default=nan)
    row["pvgo"] = _get(m, "estimates", "PVGO", "ate_m", "rmse", default=nan)
    row["vo_before"], row["pvgo_before"] = before.get("VO", row["vo"]), before.get("PVGO", row["pvgo"])
    if spec.preset == "kitti":
        row["t_rel"] = _get(m, "estimates", "PVGO", "kitti_drift", "t_rel_percent", default=nan)
        row["r_rel"] = _get(m, "estimates", "PVGO", "kitti_drift", "r_rel_deg_per_100m", default=nan)
    res = _get(m, "backend", "residuals", default={}) or {}
    total = sum(v for v in res.values() if isinstance(v, (int, float)))
    if total > 0:
        row["U_loop_share"] = float(res.get("loop", 0.0)) / total
    loops_path = out_dir / "loops.json"
    if loops_path.is_file():
        lj = json.loads(loops_path.read_text())
        gt = lj.get("groundtruth") or {}
        row["proposed"], row["verified"] = gt.get("proposed"), gt.get("verified")
        row["verified_wrong"] = gt.get("verified_wrong")
        row["accepted"] = len(lj.get("edges", []))
        row["loop_s"] = lj.get("stage_seconds") or nan
        T_gt = frame_groundtruth(render_dir)
        if T_gt is not None:
            max_deg, max_m = WRONG_EDGE[spec.preset]
            edges = lj.get("edges", [])
            errs = loop_edge_errors(edges, T_gt)
            bad = [not (r <= max_deg and t <= max_m) for r, t in errs]
            row["wrong"] = sum(bad)
            # the back-end's robust kernel (loop.robust) may switch an edge off: rejected_by 'dcs' / 'gnc'
            off = {(c["i"], c["j"]) for c in lj.get("candidates", []) if c.get("rejected_by") in ("dcs", "gnc")}
            row["wrong_on"] = sum(1 for e, b in zip(edges, bad) if b and (e["i"], e["j"]) not in off)
        counts = _get(lj, "edge_measurements", "counts")
        if counts:
            row["how"] = "/".join(str(counts.get(k, 0)) for k in ("network", "pnp-fallback", "dropped"))
    return row


def _f(x, fmt: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt)


def format_table(rows: list[dict]) -> str:
    head = (
        "| sequence | loops | learning | VO ATE before -> after (m) | PVGO ATE before -> after (m) | t_rel % | "
        "r_rel deg/100m | proposed / verified (wrong) / in graph / wrong (left on) | net / pnp-fallback / dropped | loop stage s | "
        "U share of loops | status |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r['sequence']} | {r['loops']} | {r['learning']} | {_f(r['vo_before'], '.5f')} -> {_f(r['vo'], '.5f')} | "
            f"{_f(r['pvgo_before'], '.5f')} -> {_f(r['pvgo'], '.5f')} | {_f(r['t_rel'], '.2f')} | {_f(r['r_rel'], '.2f')} | "
            f"{_f(r['proposed'], 'd')} / {_f(r['verified'], 'd')} ({_f(r['verified_wrong'], 'd')}) / {_f(r['accepted'], 'd')} / "
            f"{_f(r['wrong'], 'd')} ({_f(r['wrong_on'], 'd')}) | "
            f"{r['how'] or '-'} | {_f(r['loop_s'], '.1f')} | {_f(r['U_loop_share'], '.3f')} | {r['status']} |"
        )
    return "\n".join(lines)


def plot_run(render_dir: Path, out_dir: Path, path: Path, title: str) -> Path | None:
    """Ground truth, VO and PVGO (x-y) with the loop edges of loops.json drawn between their PVGO poses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from islam_gtsam.data.trajectory_io import read_trajectory

    if not (out_dir / "pvgo.tum").is_file():
        return None
    fig, ax = plt.subplots(figsize=(4.5, 4), dpi=90)
    T_gt = frame_groundtruth(render_dir)
    if T_gt is not None:
        ax.plot(T_gt[:, 0, 3], T_gt[:, 1, 3], "k-", lw=1, label="ground truth")
    p = None
    for name, style in (("vo", "C0--"), ("pvgo", "C1-")):
        if (out_dir / f"{name}.tum").is_file():
            tr = read_trajectory(out_dir / f"{name}.tum")
            xyz = tr.T_world_body[:, :3, 3]
            ax.plot(xyz[:, 0], xyz[:, 1], style, lw=1, label=name.upper())
            p = xyz if name == "pvgo" else p
    if p is not None and (out_dir / "loops.json").is_file():
        lj = json.loads((out_dir / "loops.json").read_text())
        for how, color, lw in (("pnp", "m", 0.5), ("pnp-fallback", "m", 0.5), ("network", "g", 1.5)):
            edges = [e for e in lj.get("edges", []) if e.get("measured_by", "pnp") == how]
            for n, e in enumerate(edges):
                ax.plot(
                    [p[e["i"], 0], p[e["j"], 0]],
                    [p[e["i"], 1], p[e["j"], 1]],
                    "-",
                    color=color,
                    lw=lw,
                    alpha=0.8,
                    zorder=3,
                    marker="." if how == "network" else None,
                    ms=3,
                    label=f"loop edges: {how} ({len(edges)})" if n == 0 else None,
                )
    ax.set_aspect("equal", "datalim")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=6)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiers demo, quick and aliasing (not KITTI 00 f0-2000)")
    p.add_argument("--tiers", default="", help="comma-separated tiers of the catalogue (demo, quick, aliasing, full)")
    p.add_argument("--only", default="", help="comma-separated sequence names")
    p.add_argument("--modes", default=",".join(MODES), help="loop modes (none, pnp, network)")
    p.add_argument("--learning", default="off,on", help="learning off / on")
    p.add_argument("--iterations", type=int, default=3, help="imperative iterations of 'learning on'")
    p.add_argument("--renders", type=Path, default=DEFAULT_RENDERS)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "loop_experiments")
    p.add_argument("--python", default=sys.executable)
    p.add_argument("--plot", type=Path, default=None, help="folder for one trajectory figure per sequence")
    p.add_argument("--table-only", action="store_true", help="read the runs that exist; run nothing")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config override passed to every run")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    only = {s for s in args.only.split(",") if s}
    rows = []
    tiers = {t for t in args.tiers.split(",") if t} or (
        {"demo", "quick", "aliasing"} if args.quick else {"demo", "quick", "aliasing", "full"}
    )
    for spec, folder in specs(tiers):
        if only and spec.name not in only:
            continue
        render_dir = args.renders / folder
        if not (render_dir / "metadata.json").is_file():
            log.warning("%s: no cached render at %s; skipped", spec.name, render_dir)
            continue
        for learning in [x == "on" for x in args.learning.split(",") if x]:
            for mode in [m for m in args.modes.split(",") if m]:
                out_dir = args.out / spec.name / f"{mode}_{'learn' if learning else 'nolearn'}"
                if not args.table_only:
                    extra = run_args(mode, args.iterations if learning else 0)
                    run_cell(
                        spec,
                        render_dir,
                        out_dir,
                        args.python,
                        mode,
                        extra + [x for s in args.sets for x in ("--set", s)],
                    )
                rows.append(read_cell(spec, render_dir, out_dir, mode, learning))
                print(format_table(rows[-1:]).splitlines()[-1], flush=True)
        if args.plot is not None:
            args.plot.mkdir(parents=True, exist_ok=True)
            for mode in ("network", "pnp"):
                out_dir = args.out / spec.name / f"{mode}_nolearn"
                if plot_run(render_dir, out_dir, args.plot / f"loops_{spec.name}.png", f"{spec.name}: loops {mode}"):
                    break
    table = format_table(rows)
    print(table)
    if rows:
        from islam_gtsam.io_utils import write_text_atomic

        args.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out / "table.md", table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
