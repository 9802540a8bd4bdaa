"""The loop stage alone on cached renders, with a finished run's VO as the odometry: its cost per
sequence frame and what it accepts, against the render's ground truth.

    python benchmarks/loop_stage.py RUN:RENDER [RUN:RENDER ...] [--set loop.KEY=VALUE ...]
        [--profile FILE] [--json FILE] [--loops-dir DIR] [--cache DIR [--top-k K]]

RUN is a run folder of `islam-gtsam run --loops` (its config.yaml and problem.npz: the VO that the
odometry and PCM checks use), RENDER the sequence it ran on. Prints one row per sequence: frames,
keyframes, the stage's process CPU and wall seconds (and per sequence frame), loop edges accepted and
wrong, revisit recall and the largest error of an accepted edge (loop/evaluate.py's definitions).
It only uses the loop package's public API (detect_loops, Odometry, evaluate_candidates), so the same
script times another checkout's code with PYTHONPATH pointing there.

--cache DIR keeps each sequence's proposals (features, retrieval, forward verification: what needs
no odometry) and every forward/backward check computed so far in DIR/<render>.pkl, so that a rerun
with other settings of the checks (odometry, temporal, per query, accuracy, PCM) takes seconds; the
checks see exactly what they would in a full run. Only for settings that leave the proposals as
they are (not the features, vocabulary, retrieval or verification ones), and the timings of a
cached run are those of the checks alone.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pickle
import time
from pathlib import Path

import numpy as np
import yaml

from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.loop.detector import detect_loops, propose_loops
from islam_gtsam.loop.evaluate import evaluate_candidates
from islam_gtsam.loop.odometry import loop_odometry


def _first_k_per_query(proposals, k: int):
    """The cached proposals as loop.top_k = k would have retrieved them: each query's first k retrieved
    candidates (retrieve() lists them by score). Exact for the checks, since a smaller top_k only removes
    retrieved candidates (the temporal pre-check then skips a subset of what it skipped)."""
    import copy

    out = copy.copy(proposals)
    seen: dict[int, int] = {}
    kept = []
    for c in proposals.candidates:
        seen[c.query] = seen.get(c.query, 0) + 1
        if seen[c.query] <= k:
            kept.append(c)
    out.candidates = kept
    return out


def run_one(
    run: Path,
    render: Path,
    overrides: dict,
    profile: Path | None = None,
    loops_dir: Path | None = None,
    cache: Path | None = None,
    top_k: int | None = None,
) -> dict:
    cfg = load_config(run / "config.yaml", overrides)
    seq = open_sequence(render, cfg.data)
    problem = np.load(run / "problem.npz")
    odometry = loop_odometry(
        problem["T_vo"],
        problem["vo_valid"],
        cfg.loop,
        problem["dt_s"],
        problem["dR_imu"] if seq.imu is not None else None,
        problem["imu_valid"],
        cfg.frontend.imu.gyro_noise_density,
    )
    prof = cProfile.Profile(time.process_time) if profile else None  # CPU seconds: steadier under load
    cpu0, wall0 = time.process_time(), time.perf_counter()
    if prof:
        prof.enable()
    proposals = None
    cached = None if cache is None else cache / f"{render.name}.pkl"
    if cached is not None:
        if cached.exists():
            proposals = pickle.loads(cached.read_bytes())
        else:
            proposals = propose_loops(seq, cfg.loop, seed=cfg.seed)
            cache.mkdir(parents=True, exist_ok=True)
            cached.write_bytes(pickle.dumps(proposals))
        proposals_pristine = cached.read_bytes()
    if proposals is not None and top_k is not None:
        proposals = _first_k_per_query(proposals, top_k)
    det = detect_loops(seq, cfg.loop, seed=cfg.seed, odometry=odometry, proposals=proposals)
    if cached is not None:  # keep the backward checks computed here for the next run
        fresh = pickle.loads(proposals_pristine)
        fresh.bidirectional.update(
            {(c.match, c.query): c.bidirectional for c in det.candidates if c.bidirectional is not None}
        )
        tmp = cached.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps(fresh))
        tmp.replace(cached)
    if prof:
        prof.disable()
        prof.dump_stats(str(profile))
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    row = {
        "sequence": render.name,
        "frames": len(seq),
        "keyframes": int(det.stats.frames),
        "cpu_s": cpu,
        "wall_s": wall,
        "cpu_ms_per_frame": 1e3 * cpu / len(seq),
        "wall_ms_per_frame": 1e3 * wall / len(seq),
        "accepted": len(det.edges),
        "rejected_by": det.stats.rejected_by,
        "bidirectional_checked": det.stats.bidirectional_checked,
        "_edges": [(e.i, e.j, e.T_bi_bj, e.covariance) for e in det.edges],  # for loop_resolve.py; not printed
    }
    gt = seq.groundtruth_at_frames() if seq.groundtruth is not None else None
    if gt is not None:
        ev = evaluate_candidates(
            det.candidates,
            np.asarray(gt.T_world_body, np.float64),
            seq.T_body_cam0,
            det.keyframes,
            cfg.loop,
            float(seq.baseline_m),
        )
        errors = ev.pop("errors")
        if loops_dir is not None:  # loops.json's record, each candidate with its errors against the truth
            from islam_gtsam.loop.detector import detection_to_dict

            record = detection_to_dict(det)
            for c, e in zip(record["candidates"], errors):
                c.update(e or {})
            record["groundtruth"] = ev
            loops_dir.mkdir(parents=True, exist_ok=True)
            (loops_dir / f"{render.name}.json").write_text(json.dumps(record, default=float))
        row.update(
            {
                k: ev[k]
                for k in (
                    "wrong",
                    "wrong_edges",
                    "recall",
                    "revisit_queries",
                    "revisit_queries_found",
                    "max_rot_err_deg",
                    "max_trans_err_m",
                    "median_trans_err_m",
                )
            }
        )
    return row


PARTS = (  # (label, function name, file it must come from)
    ("ORB, both images", "detectAndCompute", None),
    ("stereo matching + sub-pixel disparity", "stereo_points", "features.py"),
    ("bag of words (vocabulary, vectors)", "frame_vectors", "vocabulary.py"),
    ("forward verification", "verify", "detector.py"),
    ("checks (odometry ... PCM)", "check_candidates", "detector.py"),
    ("- of which forward/backward", "_bidirectional", "detector.py"),
    ("- of which the scipy.stats import", "<module>", "scipy/stats/__init__.py"),
    ("descriptor matching, both directions", "match_descriptors", "verify.py"),
    ("PnP RANSAC + LM, both directions", "_solve_pnp", "verify.py"),
)


def print_parts(profile: Path) -> None:
    """CPU seconds per part of the loop stage from --profile's stats (cProfile's cumulative time of each
    function; the last two rows cut across the others: matching and PnP of the forward verification and of
    the backward one inside the forward/backward check)."""
    import pstats

    stats = pstats.Stats(str(profile)).stats
    print("| part | CPU s (profiled) |\n|---|---:|")
    for label, name, where in PARTS:
        total = sum(
            v[3]
            for (path, _, fn), v in stats.items()
            if (fn == name or f"'{name}'" in fn) and (where is None or where in path)
        )
        print(f"| {label} | {total:.2f} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("pairs", nargs="+", help="RUN:RENDER")
    p.add_argument("--set", dest="sets", action="append", default=[], help="loop.KEY=VALUE (repeatable)")
    p.add_argument(
        "--profile", type=Path, help="cProfile stats (CPU time) of the last sequence to this file, and its parts"
    )
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    p.add_argument("--loops-dir", type=Path, help="write each sequence's loops.json record (with errors) here")
    p.add_argument("--cache", type=Path, help="cache of the proposals and backward checks (docstring)")
    p.add_argument(
        "--top-k", type=int, help="with --cache: keep each query's first K retrieved candidates (loop.top_k = K)"
    )
    args = p.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.sets)}
    rows = []
    print(
        "| sequence | frames | keyframes | CPU s | wall s | CPU ms/frame | wall ms/frame | accepted | wrong | "
        "recall (found / revisit queries) | worst accepted edge |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for pair in args.pairs:
        run, render = (Path(x) for x in pair.split(":", 1))
        r = run_one(run, render, overrides, args.profile, args.loops_dir, args.cache, args.top_k)
        rows.append(r)
        worst = (
            f"{r['max_rot_err_deg']:.2f} deg / {r['max_trans_err_m']:.2f} m"
            if r.get("max_rot_err_deg") is not None
            else "-"
        )
        recall = (
            f"{r['recall']:.3f} ({r['revisit_queries_found']} / {r['revisit_queries']})"
            if r.get("recall") is not None
            else "-"
        )
        print(
            f"| {r['sequence']} | {r['frames']} | {r['keyframes']} | {r['cpu_s']:.1f} | {r['wall_s']:.1f} | "
            f"{r['cpu_ms_per_frame']:.1f} | {r['wall_ms_per_frame']:.1f} | {r['accepted']} | {r.get('wrong', '-')} | "
            f"{recall} | {worst} |",
            flush=True,
        )
    for r in rows:
        print(
            f"{r['sequence']}: rejected_by {r['rejected_by']}; bidirectional checks {r['bidirectional_checked']}; "
            f"wrong edges {r.get('wrong_edges')}"
        )
    if args.profile is not None:
        print_parts(args.profile)
    if args.json:
        rows = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
        args.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
