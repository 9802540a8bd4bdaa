"""Trajectories with their loop edges drawn, one panel per run (the figure of docs/loop.md).

    PYTHONPATH=. .venv/bin/python benchmarks/loop_figure.py RUN_DIR:RENDER_DIR [RUN_DIR:RENDER_DIR ...] -o OUT.png

Each panel: the ground truth (black; the run's groundtruth.tum, in the frame of its estimates), the VO (blue, dashed) and the PVGO (orange) in x-y, and every loop
edge of the run's loops.json drawn between the PVGO poses of its two frames: green when the VO network
measured it, magenta when PnP did (mode pnp, or the network's PnP fallback), red when it is wrong against
the ground truth (benchmarks/fusion.py's thresholds: 2 deg / 0.2 m EuRoC-like, 2 deg / 0.5 m KITTI-like),
dashed when the back-end's robust kernel switched it off (loops.json: rejected_by dcs / gnc).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

from benchmarks.fusion import WRONG_EDGE, frame_groundtruth, loop_edge_errors


def _preset(render_dir: Path) -> str:
    meta = json.loads((render_dir / "metadata.json").read_text())
    return "kitti" if (meta.get("camera") or {}).get("preset") == "kitti" else "euroc"


def panel(ax, run_dir: Path, render_dir: Path, title: str) -> dict:
    """Draw one run on ax; returns the edge counts drawn."""
    from islam_gtsam.data.trajectory_io import read_trajectory

    T_gt = frame_groundtruth(render_dir)  # for the edge errors (relative poses: any world frame)
    gt_tum = run_dir / "groundtruth.tum"  # the run's ground truth, in the frame of its estimates
    if gt_tum.is_file():
        xyz = read_trajectory(gt_tum).T_world_body[:, :3, 3]
        ax.plot(xyz[:, 0], xyz[:, 1], "k-", lw=0.8, label="ground truth")
    elif T_gt is not None:
        ax.plot(T_gt[:, 0, 3], T_gt[:, 1, 3], "k-", lw=0.8, label="ground truth")
    p = None
    for name, style in (("vo", "C0--"), ("pvgo", "C1-")):
        f = run_dir / f"{name}.tum"
        if f.is_file():
            xyz = read_trajectory(f).T_world_body[:, :3, 3]
            ax.plot(xyz[:, 0], xyz[:, 1], style, lw=0.8, label=name.upper())
            p = xyz if name == "pvgo" else p
    counts = {"network": 0, "pnp": 0, "wrong": 0}
    lj_path = run_dir / "loops.json"
    if p is None or not lj_path.is_file():
        return counts
    lj = json.loads(lj_path.read_text())
    edges = lj.get("edges", [])
    off = {(c["i"], c["j"]) for c in lj.get("candidates", []) if c.get("rejected_by") in ("dcs", "gnc")}
    wrong = [False] * len(edges)
    if T_gt is not None:
        max_deg, max_m = WRONG_EDGE[_preset(render_dir)]
        wrong = [not (r <= max_deg and t <= max_m) for r, t in loop_edge_errors(edges, T_gt)]
    styles = {
        "network": ("g", 1.0, "-"),
        "pnp": ("m", 0.6, "-"),
        "wrong": ("r", 1.6, "-"),
        "wrong_off": ("r", 1.0, "--"),
    }
    names = {
        "network": "loop: network",
        "pnp": "loop: PnP",
        "wrong": "loop: wrong",
        "wrong_off": "loop: wrong, switched off by the back-end",
    }
    labelled = set()
    counts["wrong_off"] = 0
    for e, bad in sorted(zip(edges, wrong), key=lambda x: x[1]):  # wrong edges drawn last, on top
        kind = "network" if e.get("measured_by") == "network" else "pnp"
        if bad:
            kind = "wrong_off" if (e["i"], e["j"]) in off else "wrong"
            counts["wrong"] += 1
        counts[kind] += kind != "wrong"
        color, lw, ls = styles[kind]
        ax.plot(
            [p[e["i"], 0], p[e["j"], 0]],
            [p[e["i"], 1], p[e["j"], 1]],
            ls,
            color=color,
            lw=lw,
            alpha=0.7,
            zorder=3,
            label=None if kind in labelled else names[kind],
        )
        labelled.add(kind)
    ax.set_aspect("equal", "datalim")
    ax.set_title(
        f"{title}\nloop edges: {counts['network']} network, {counts['pnp']} PnP, "
        f"{counts['wrong']} wrong ({counts['wrong_off']} switched off)",
        fontsize=7,
    )
    ax.tick_params(labelsize=6)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    ax.legend(fontsize=5, loc="best")
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "runs", nargs="+", help="RUN_DIR:RENDER_DIR (a run folder of islam-gtsam run --loops and its render)"
    )
    p.add_argument("-o", "--out", type=Path, required=True)
    p.add_argument("--titles", default="", help="panel titles separated by ; (default: the run folders)")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = [t.strip() for t in args.titles.split(";") if t.strip()]
    fig, axes = plt.subplots(1, len(args.runs), figsize=(3.6 * len(args.runs), 3.4), dpi=100, squeeze=False)
    for n, (ax, spec) in enumerate(zip(axes[0], args.runs)):
        run, render = spec.split(":", 1)
        title = titles[n] if n < len(titles) else f"{Path(run).parent.name}/{Path(run).name}"
        print(title, panel(ax, Path(run), Path(render), title))
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    print("wrote", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
