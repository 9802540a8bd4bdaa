"""Re-run the loop checks (odometry gate, temporal support, one per query, PCM) of a finished run from
its saved data, without re-running the VO: the candidates that passed geometric verification in
RUN/loops.json are verified again on the render's images (features of their frames only), checked
with the current code against RUN/problem.npz's VO, and scored against the ground truth.

    python benchmarks/loop_replay.py RUN SEQUENCE [--set loop.KEY=VALUE ...] [-v]

Prints accepted / wrong edges and revisit recall, after (this code) and as recorded in loops.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.loop.detector import Candidate, LoopStats, check_candidates, extract_features
from islam_gtsam.loop.evaluate import evaluate_candidates
from islam_gtsam.loop.odometry import loop_odometry
from islam_gtsam.loop.verify import verify_pair

KEYS = (
    "verified",
    "verified_wrong",
    "accepted",
    "wrong",
    "wrong_edges",
    "revisit_queries_found",
    "revisit_queries",
    "recall",
)


def replay(run: Path, sequence: Path, overrides: dict, verbose: bool = False) -> dict:
    cfg = load_config(run / "config.yaml", overrides)
    record = json.loads((run / "loops.json").read_text())
    seq = open_sequence(sequence, cfg.data)
    ids = np.asarray(record["keyframes"], np.int64)
    pos = {int(k): n for n, k in enumerate(ids)}
    verified = [c for c in record["candidates"] if not c["rejected_by"].startswith(("verification", "bow_score"))]
    frames = sorted({c["i"] for c in verified} | {c["j"] for c in verified})
    feats = dict(zip(frames, extract_features(seq, np.asarray(frames, np.int64), cfg.loop, LoopStats())))
    cands = []
    for c in verified:
        v = verify_pair(
            c["i"], c["j"], feats[c["i"]], feats[c["j"]], seq.camera.K, seq.T_body_cam0, cfg.loop, seq.baseline_m
        )
        cands.append(
            Candidate(
                c["i"],
                c["j"],
                pos[c["i"]],
                pos[c["j"]],
                c["bow_score"],
                v,
                "" if v.accepted else "verification:" + v.code,
                v.reason,
            )
        )
    problem = np.load(run / "problem.npz")
    stats = LoopStats()
    odometry = loop_odometry(
        problem["T_vo"],
        problem["vo_valid"],
        cfg.loop,
        problem["dt_s"],
        problem["dR_imu"] if seq.imu is not None else None,
        problem["imu_valid"],
        cfg.frontend.imu.gyro_noise_density,
    )
    check_candidates(cands, ids, cfg.loop, odometry, stats)
    gt = seq.groundtruth_at_frames()
    ev = evaluate_candidates(
        cands, np.asarray(gt.T_world_body, np.float64), seq.T_body_cam0, ids, cfg.loop, float(seq.baseline_m)
    )
    errors = ev.pop("errors")
    if verbose:
        for c, e in zip(cands, errors):
            d2 = "-" if c.odometry_d2 is None else f"{c.odometry_d2:.1f}"
            err = "-" if e is None else f"{e['rot_err_deg']:.1f} deg / {e['trans_err_m']:.2f} m"
            print(
                f"{c.match:6d} {c.query:6d} {c.rejected_by or 'accepted':12s} odo_d2 {d2:>6s} "
                f"support {c.temporal_support} pcm {c.pcm_consistent}  {err}{'  WRONG' if e and e['wrong'] else ''}"
            )
    return {**{k: ev[k] for k in KEYS}, "rejected_by": stats.rejected_by}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("sequence", type=Path)
    p.add_argument("--set", dest="sets", action="append", default=[], help="loop.KEY=VALUE (repeatable)")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per verified candidate")
    args = p.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.sets)}
    after = replay(args.run, args.sequence, overrides, args.verbose)
    before = json.loads((args.run / "loops.json").read_text())["groundtruth"]
    print("| | accepted | wrong | wrong edges | revisit queries found | recall |")
    print("|---|---:|---:|---|---:|---:|")
    for name, r in (("recorded (loops.json)", before), ("replayed (this code)", after)):
        print(
            f"| {name} | {r['accepted']} | {r['wrong']} | {r['wrong_edges']} | "
            f"{r['revisit_queries_found']} / {r['revisit_queries']} | {r['recall']:.3f} |"
        )
    print(f"replayed rejected_by: {after['rejected_by']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
