"""Loop closure: precision / recall and speed on a rendered revisiting sequence, the real EuRoC
loop pairs against ground truth, and the PVGO's ATE with and without the detected loops.

    .venv/bin/python benchmarks/loop.py [--laps 2 --rate 5 --words 100,200,500]
    .venv/bin/python benchmarks/loop.py --runs RUN_DIR [RUN_DIR ...]
    .venv/bin/python benchmarks/loop.py --gnc [--gnc-frames 2000 --gnc-loops 60 --gnc-outliers 0.3]
    .venv/bin/python benchmarks/loop.py --cpu SEQUENCE [--cpu-frames 120]

--cpu: thread CPU milliseconds of each part of the loop stage per keyframe (read + rectify, ORB,
stereo points, bag-of-words vector, one verification) and of the vocabulary training, on the
first frames of a sequence at the config's keyframe stride: CPU time, so the figures hold on a
loaded machine where wall time does not.

--runs: one row per finished `islam-gtsam run --loops` folder (this version's loops.json, or the
edges-only loops.json of earlier versions): proposed / verified / accepted / wrong edges, the
largest error of an accepted edge, revisit recall (definitions: islam_gtsam/loop/evaluate.py and
docs/loop.md), the loop stage's time and the PVGO's ATE.

Prints one table per part (docs/loop.md shows one run). Timings are wall clock on whatever
machine runs it; on a shared 2-core machine they are noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time

import numpy as np

from islam_gtsam.config import BackendConfig, LoopConfig
from islam_gtsam.geometry.lie import invert_se3, se3_exp
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.detector import LoopStats, extract_features, retrieve
from islam_gtsam.loop.verify import verify_pair
from islam_gtsam.loop.vocabulary import train_vocabulary
from islam_gtsam.testing.revisit import RevisitSequence, revisit_sequence, rotation_error_deg


def synthetic_rows(rs: RevisitSequence, cfg: LoopConfig, words: list[int]) -> list[dict]:
    """Per vocabulary size: retrieval recall@1 / @k, then detection precision / recall and timings."""
    gap = cfg.min_frame_gap
    loose = {tuple(p) for p in rs.true_revisits(gap, radius_m=1.0, angle_deg=40.0)}
    strict = rs.true_revisits(gap, radius_m=0.5, angle_deg=25.0)
    strict_queries = {int(q) for _, q in strict}
    ids = np.arange(len(rs.sequence))
    feats = extract_features(rs.sequence, ids, cfg, LoopStats())  # features shared by the rows (timed below)
    rows = []
    for k in words:
        c = dataclasses.replace(cfg, vocabulary_words=k)
        vocab = train_vocabulary(
            [f.descriptors for f in feats], k, c.vocabulary_iterations, c.vocabulary_samples, np.random.default_rng(0)
        )
        bows = np.stack([vocab.transform(f.descriptors) for f in feats])
        hit1 = hitk = 0
        for q in sorted(strict_queries):
            cands = [m for m, _ in retrieve(q, ids, bows, c)]
            hit1 += bool(cands) and (cands[0], q) in loose
            hitk += any((m, q) in loose for m in cands)
        det = detect_loops(rs.sequence, c)
        good = [e for e in det.edges if (e.i, e.j) in loose]
        accurate = [e for e in det.edges if _pose_ok(rs, e)]
        found = {e.j for e in det.edges} & strict_queries
        rot = [rotation_error_deg(rs.relative_pose(e.i, e.j), e.T_bi_bj) for e in det.edges]
        trans = [np.linalg.norm(rs.relative_pose(e.i, e.j)[:3, 3] - e.T_bi_bj[:3, 3]) for e in det.edges]
        rows.append(
            dict(
                words=k,
                recall1=hit1 / max(1, len(strict_queries)),
                recallk=hitk / max(1, len(strict_queries)),
                edges=len(det.edges),
                precision=len(good) / max(1, len(det.edges)),
                accurate=len(accurate) / max(1, len(det.edges)),
                recall=len(found) / max(1, len(strict_queries)),
                rot_med=float(np.median(rot)) if rot else np.nan,
                trans_med_cm=100 * float(np.median(trans)) if trans else np.nan,
                ms_frame=det.stats.ms_features_per_frame,
                ms_vocab=det.stats.ms_vocabulary,
                ms_query=det.stats.ms_per_query,
                ms_retrieval=det.stats.ms_retrieval_per_query,
                queries=det.stats.queries,
                cpu_s=det.stats.cpu_s,
                det=det,
            )
        )
    return rows


def _pose_ok(rs: RevisitSequence, e) -> bool:
    T = rs.relative_pose(e.i, e.j)
    return rotation_error_deg(T, e.T_bi_bj) < 1.0 and np.linalg.norm(T[:3, 3] - e.T_bi_bj[:3, 3]) < 0.06


def real_pair_rows(cfg: LoopConfig) -> list[dict]:
    """The two real EuRoC loop pairs and the non-loop combinations, against both ground truths."""
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.data.trajectory_io import read_euroc_csv
    from islam_gtsam.loop.pairs import read_loop_pairs
    from islam_gtsam.paths import data_root

    folder = data_root() / "euroc" / "V1_01_easy_loop_pairs"
    if not folder.is_dir():
        return []
    lp = read_loop_pairs(folder)
    feats = extract_features(lp.sequence, np.arange(len(lp.sequence)), cfg, LoopStats())
    vicon = interpolate_groundtruth(
        read_euroc_csv(data_root() / "euroc/groundtruth/V1_01_easy.csv"), lp.sequence.t_ns
    ).T_world_body
    rows = []
    for m, q in [(0, 1), (2, 3), (0, 2), (0, 3), (1, 2), (1, 3)]:
        t0 = time.perf_counter()
        v = verify_pair(m, q, feats[m], feats[q], lp.sequence.camera.K, lp.sequence.T_body_cam0, cfg)
        ms = 1e3 * (time.perf_counter() - t0)
        row = dict(
            pair=f"{m}-{q}",
            loop=(m, q) in {(0, 1), (2, 3)},
            accepted=v.accepted,
            inliers=v.inliers,
            matches=v.matches,
            rms=v.rms_px,
            ms=ms,
            code=v.code or "accepted",
        )
        for name, T in (("yaml", lp.T_world_body), ("vicon2gt", vicon)):
            if v.accepted:
                T_true = invert_se3(T[m]) @ T[q]
                row[f"rot_{name}"] = rotation_error_deg(T_true, v.T_bm_bq)
                row[f"trans_{name}_cm"] = 100 * float(np.linalg.norm(T_true[:3, 3] - v.T_bm_bq[:3, 3]))
        if v.accepted:
            row["sigma_rot_deg"] = float(np.degrees(np.sqrt(np.trace(v.covariance[:3, :3]))))
            row["sigma_trans_cm"] = 100 * float(np.sqrt(np.trace(v.covariance[3:, 3:])))
        rows.append(row)
    return rows


def ate_rows(rs: RevisitSequence, edges, drift_deg: float = 1.0) -> list[dict]:
    """PVGO on the synthetic truth with a drifting VO, without and with the detected loop edges."""
    from islam_gtsam.backend import solve
    from islam_gtsam.data.sequence import GroundTruth
    from islam_gtsam.evaluation.metrics import ate
    from islam_gtsam.testing.problems import SyntheticNoise, make_problem_from_groundtruth

    truth = GroundTruth(rs.sequence.t_ns, rs.T_world_body, rs.v_world)
    noise = SyntheticNoise(vo_rot_rad=0.01, vo_trans_m=0.02, imu_rot_rad=0.01, imu_dp_m=0.02, imu_dv_m_s=0.05)
    problem, _ = make_problem_from_groundtruth(truth, noise=noise, seed=0)
    bias = se3_exp(np.array([0.0, 0.0, np.radians(drift_deg), 0.0, 0.0, 0.0]))
    problem = dataclasses.replace(problem, T_vo=problem.T_vo @ bias)
    rows = []
    for name, loops in (("without loops", []), (f"with {len(edges)} loop edges", edges)):
        r = solve(dataclasses.replace(problem, loops=loops), BackendConfig())
        rows.append(
            dict(
                name=name, ate=ate(rs.T_world_body, r.T_world_body)[0]["rmse"], converged=r.converged, ms=1e3 * r.time_s
            )
        )
    return rows


def run_row(run_dir: str) -> dict:
    """Loop figures of one run folder against its sequence's ground truth."""
    import json
    from pathlib import Path

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.loop.evaluate import edge_error, thresholds, true_revisits

    run = Path(run_dir)
    info = json.loads((run / "run.json").read_text())
    loops = json.loads((run / "loops.json").read_text())
    cfg = load_config(str(run / "config.yaml"))
    seq = open_sequence(info["sequence"], cfg.data)
    gt = seq.groundtruth_at_frames()
    T = np.asarray(gt.T_world_body)
    th = thresholds(cfg.loop, float(seq.baseline_m))
    stats = loops.get("stats", {})
    cands = loops.get("candidates")
    if cands is not None:  # this version: every candidate, the back-end's switch-offs included
        accepted = [(c["i"], c["j"], np.array(c["T_bi_bj"])) for c in cands if c["accepted"]]
        proposed, verified = len(cands), stats.get("verified", 0)
    else:  # earlier versions wrote only the accepted edges
        accepted = [(e["i"], e["j"], np.array(e["T_bi_bj"])) for e in loops["edges"]]
        proposed, verified = None, stats.get("accepted", len(accepted))
    errs = [edge_error(T, i, j, Z) for i, j, Z in accepted]
    wrong = [e for e in errs if e[0] > th["max_rot_deg"] or e[1] > th["max_trans_m"]]
    ids = (
        np.asarray(loops["keyframes"])
        if loops.get("keyframes")
        else np.arange(0, len(seq), max(1, cfg.loop.keyframe_stride))
    )
    revisit_q = {
        int(q)
        for q in true_revisits(
            T, seq.T_body_cam0, ids, cfg.loop.min_frame_gap, th["revisit_radius_m"], th["revisit_angle_deg"]
        )[:, 1]
    }
    found = {j for (i, j, _), e in zip(accepted, errs) if e[0] <= th["max_rot_deg"] and e[1] <= th["max_trans_m"]}
    timing = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    return dict(
        run=run.name,
        frames=len(seq),
        proposed=proposed,
        verified=verified,
        accepted=len(accepted),
        wrong=len(wrong),
        max_rot=max((e[0] for e in errs), default=float("nan")),
        max_trans=max((e[1] for e in errs), default=float("nan")),
        revisits=len(revisit_q),
        recall=len(found & revisit_q) / len(revisit_q) if revisit_q else float("nan"),
        loop_s=_stage_seconds(run),
        ate=info.get("ate_m", {}),
        th=th,
        metrics=timing,
    )


def _stage_seconds(run) -> float:
    """The loops row of report.md's speed table (seconds); NaN without report.md (a failed run)."""
    if not (run / "report.md").is_file():
        return float("nan")
    for line in (run / "report.md").read_text().splitlines():
        if line.startswith("| loops |"):
            return float(line.split("|")[3])
    return float("nan")


def runs_table(run_dirs: list[str]) -> None:
    print(
        "| run | frames | proposed | verified | accepted | wrong | max err deg / m | revisit queries | recall "
        "| loop stage s | VO ATE m | PVGO ATE m |"
    )
    print("|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for d in run_dirs:
        r = run_row(d)
        print(
            f"| {r['run']} | {r['frames']} | {'-' if r['proposed'] is None else r['proposed']} | {r['verified']} | "
            f"{r['accepted']} | {r['wrong']} | {r['max_rot']:.2f} / {r['max_trans']:.2f} | {r['revisits']} | "
            f"{r['recall']:.2f} | {r['loop_s']:.1f} | {r['ate'].get('VO', float('nan')):.3f} | "
            f"{r['ate'].get('PVGO', float('nan')):.3f} |"
        )
    print(
        "\nwrong: an accepted edge off by more than loop.eval_max_rot_deg / eval_max_trans_m (auto 0.2 m, "
        "0.5 m for a baseline > 0.3 m); revisit: cameras within 10 baselines and 30 deg (docs/loop.md). "
        "'proposed' is '-' for runs of versions that did not record candidates; their 'verified' is the "
        "edges they accepted."
    )


def gnc_table(source: str, frames: int, loops: int, outliers: float, seed: int = 0) -> None:
    """Loop edges with a share replaced by wrong poses (testing.problems on real ground truth): ATE
    against the truth and against the oracle (only the correct edges), time, edges switched off."""
    from islam_gtsam.backend.solvers import solve
    from islam_gtsam.testing.problems import make_synthetic_problem

    sp = make_synthetic_problem(source, frames, num_loops=loops, loop_outlier_fraction=outliers, seed=seed)
    cfg = BackendConfig(use_covariances=True)
    bad = set(np.flatnonzero(sp.loop_outlier).tolist())
    oracle_problem = dataclasses.replace(sp.problem, loops=[e for n, e in enumerate(sp.problem.loops) if n not in bad])

    def ate(T):
        return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - sp.T_world_body[:, :3, 3]) ** 2, axis=1))))

    print(
        f"{source}: {frames} frames, {len(sp.problem.loops)} loop edges, {len(bad)} wrong (random poses); "
        f"VO/IMU noise of testing.problems; covariances; batch LM"
    )
    print("| loop handling | ATE m | ATE vs oracle m | wrong switched off | right switched off | rounds | solve s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    t0 = time.perf_counter()
    oracle = solve(oracle_problem, dataclasses.replace(cfg, loop_robust="none"))
    rows = [("oracle (correct edges only)", oracle, time.perf_counter() - t0)]
    for name, bc, lc in [
        ("huber kernel", cfg, None),
        ("cauchy kernel", dataclasses.replace(cfg, loop_robust="cauchy"), None),
        ("gnc (TLS)", cfg, LoopConfig(robust="gnc")),
        ("gnc, mu step 2", cfg, LoopConfig(robust="gnc", gnc_mu_step=2.0)),
        ("dcs", cfg, LoopConfig(robust="dcs")),
    ]:
        t0 = time.perf_counter()
        rows.append((name, solve(sp.problem, bc, lc), time.perf_counter() - t0))
    for name, r, sec in rows:
        info = r.info.get("robust_loops")
        off = set(info["switched_off"]) if info else set()
        print(
            f"| {name} | {ate(r.T_world_body):.3f} | "
            f"{float(np.sqrt(np.mean(np.sum((r.T_world_body[:, :3, 3] - oracle.T_world_body[:, :3, 3]) ** 2, 1)))):.3f} | "
            f"{len(off & bad) if info else '-'} | {len(off - bad) if info else '-'} | "
            f"{len(info['rounds']) if info else '-'} | {sec:.1f} |"
        )


def cpu_table(sequence_path: str, frames: int) -> None:
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.loop.detector import keyframe_stride
    from islam_gtsam.loop.features import detect_orb, extract_frame, make_orb

    cfg = load_config("synthetic", {}).loop
    seq = open_sequence(sequence_path)
    stride = keyframe_stride(seq, cfg)
    ids = np.arange(0, min(frames, len(seq)), stride)
    clock = time.thread_time
    t = clock()
    images = [seq.stereo(int(k)) for k in ids]
    read_ms = 1e3 * (clock() - t) / ids.size
    orb = make_orb(cfg)
    t = clock()
    for left, _ in images:
        detect_orb(orb, left)
    orb_ms = 1e3 * (clock() - t) / ids.size
    t = clock()
    feats = [extract_frame(orb, left, right, seq.camera, seq.baseline_m, cfg) for left, right in images]
    feat_ms = 1e3 * (clock() - t) / ids.size
    t = clock()
    vocab = train_vocabulary(
        [f.descriptors for f in feats],
        cfg.vocabulary_words,
        cfg.vocabulary_iterations,
        cfg.vocabulary_samples,
        np.random.default_rng(0),
    )
    vocab_s = clock() - t
    t = clock()
    for f in feats:
        vocab.transform(f.descriptors)
    bow_ms = 1e3 * (clock() - t) / ids.size
    n, t = 0, clock()
    for q in range(ids.size):
        for m in range(0, max(0, q - 3), 5):
            verify_pair(
                int(ids[m]), int(ids[q]), feats[m], feats[q], seq.camera.K, seq.T_body_cam0, cfg, seq.baseline_m
            )
            n += 1
    verify_ms = 1e3 * (clock() - t) / max(1, n)
    rate = 1e9 / float(np.median(np.diff(seq.t_ns)))
    per_kf = read_ms + feat_ms + bow_ms + cfg.top_k * verify_ms
    print(
        f"{seq.name}: {seq.camera.width_px}x{seq.camera.height_px}, {rate:.0f} Hz, keyframe stride {stride}, "
        f"{ids.size} keyframes, {n} verifications; thread CPU ms"
    )
    print(
        "| read + rectify | ORB left | features (ORB L+R + stereo) | BoW vector | one verification "
        "| per keyframe (top_k verifications) | per sequence frame | vocabulary s |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(
        f"| {read_ms:.1f} | {orb_ms:.1f} | {feat_ms:.1f} | {bow_ms:.1f} | {verify_ms:.1f} | {per_kf:.0f} | "
        f"{per_kf / stride:.0f} | {vocab_s:.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", help="Only tabulate these finished run folders (see above).")
    parser.add_argument("--gnc", action="store_true", help="Only the robust back-end table (see above).")
    parser.add_argument("--cpu", help="Only the CPU cost per part of the loop stage on this sequence (see above).")
    parser.add_argument("--cpu-frames", type=int, default=120)
    parser.add_argument("--gnc-source", default="kitti", choices=["kitti", "euroc"])
    parser.add_argument("--gnc-frames", type=int, default=2000)
    parser.add_argument("--gnc-loops", type=int, default=60)
    parser.add_argument("--gnc-outliers", type=float, default=0.3)
    parser.add_argument("--laps", type=float, default=2.0)
    parser.add_argument("--period", type=float, default=8.0, help="Seconds per lap.")
    parser.add_argument("--rate", type=float, default=5.0, help="Camera rate (Hz) of the rendered sequence.")
    parser.add_argument("--width", type=int, default=376)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--words", default="100,200,500", help="Vocabulary sizes to compare.")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.runs:
        runs_table(args.runs)
        return
    if args.gnc:
        gnc_table(args.gnc_source, args.gnc_frames, args.gnc_loops, args.gnc_outliers)
        return
    if args.cpu:
        cpu_table(args.cpu, args.cpu_frames)
        return
    import torch

    torch.set_num_threads(1)
    words = [int(w) for w in args.words.split(",")]
    rs = revisit_sequence(
        laps=args.laps, period_s=args.period, rate_hz=args.rate, width_px=args.width, height_px=args.height
    )
    gap = int(round(args.period * args.rate / 2))
    cfg = LoopConfig(min_frame_gap=gap)
    t0 = time.perf_counter()
    for k in range(len(rs.sequence)):
        rs.sequence.stereo(k)
    render_s = time.perf_counter() - t0
    print(
        f"synthetic: {len(rs.sequence)} frames {args.width}x{args.height}, {args.laps:g} laps of {args.period:g} s "
        f"at {args.rate:g} Hz (rendered in {render_s:.0f} s), min_frame_gap {gap}; "
        f"revisit truth: cameras within 0.5 m / 25 deg (recall), 1 m / 40 deg (precision); accurate: pose within 1 deg / 6 cm"
    )
    rows = synthetic_rows(rs, cfg, words)
    print(
        f"| words | retrieval recall@1 | recall@{cfg.top_k} | edges | precision | recall | accurate | median rot err deg "
        f"| median trans err cm | ms/frame features | ms vocabulary | ms/query (retrieval) | CPU s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['words']} | {r['recall1']:.2f} | {r['recallk']:.2f} | {r['edges']} | {r['precision']:.2f} | "
            f"{r['recall']:.2f} | {r['accurate']:.2f} | {r['rot_med']:.2f} | {r['trans_med_cm']:.2f} | {r['ms_frame']:.0f} | "
            f"{r['ms_vocab']:.0f} | {r['ms_query']:.1f} ({r['ms_retrieval']:.2f}) | {r['cpu_s']:.1f} |"
        )
    print()
    pairs = real_pair_rows(LoopConfig())
    if pairs:
        print("real EuRoC V1_01 loop pairs (752x480), errors against groundtruth.yaml | OpenVINS vicon2gt:")
        print(
            "| pair | loop | result | matches | inliers | RMS px | rot err deg | trans err cm | sigma rot deg "
            "| sigma trans cm | ms |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in pairs:
            errs = (
                f"{r['rot_yaml']:.2f} / {r['rot_vicon2gt']:.2f} | {r['trans_yaml_cm']:.2f} / "
                f"{r['trans_vicon2gt_cm']:.2f} | {r['sigma_rot_deg']:.3f} | {r['sigma_trans_cm']:.2f}"
                if r["accepted"]
                else "- | - | - | -"
            )
            print(
                f"| {r['pair']} | {'yes' if r['loop'] else 'no'} | {r['code']} | {r['matches']} | {r['inliers']} | "
                f"{r['rms']:.2f} | {errs} | {r['ms']:.0f} |"
            )
        print()
    best = max(rows, key=lambda r: (r["precision"], r["accurate"], r["recall"]))
    print(f"PVGO on the synthetic truth, VO drifting 1 deg of yaw per frame pair (edges of {best['words']} words):")
    print("| graph | ATE RMSE m | converged | solve ms |")
    print("|---|---|---|---|")
    for r in ate_rows(rs, best["det"].edges):
        print(f"| {r['name']} | {r['ate']:.3f} | {r['converged']} | {r['ms']:.0f} |")


if __name__ == "__main__":
    main()
