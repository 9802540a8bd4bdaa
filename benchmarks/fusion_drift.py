"""Scale or heading? Where a PVGO loses to its VO along a path: re-solves of a run's problem.npz.

    PYTHONPATH=. python benchmarks/fusion_drift.py RUN_DIR [RUN_DIR ...] [--preintegration midpoint] \
        [--set backend.w_dv=1587 ...] [--vo-kernel huber] [--drop-vo-rot-deg 0.2] [--loops]

Each RUN_DIR is a folder of benchmarks/fusion.py (problem.npz, run.json naming the render). The problem is
re-solved without its loop edges (--loops keeps them) with the run's own back-end settings and --set, and
printed against the render's ground truth:

- ATE, KITTI t_rel / r_rel of the VO chain and of the PVGO;
- scale: path length of VO and PVGO over the ground truth's, over the whole run and per 100 frames;
- heading: the yaw error (deg) at 25 / 50 / 75 / 100 % of the run and the mean body rotation-rate error
  (rad/s) of each, and the gyro bias the graph estimated (b_hat + B, mean) against the render's true one;
- the VO's rotation outliers: pairs off by more than 0.2 / 0.5 deg against the ground truth, how much of
  the VO's accumulated yaw error they carry, and the mean yaw error per pair by speed.

What-ifs (not back-end options): --vo-kernel KIND puts the M-estimator KIND (huber | cauchy, parameter
--vo-kernel-k) on every C_VO edge; --drop-vo-rot-deg X drops the VO edges whose rotation is more than X deg
off the ground truth (an oracle: the bound an outlier rejection can reach).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))

import fusion_weights
from fusion_weights import _chain, evaluate, load_run_problem, run_info

log = logging.getLogger("fusion_drift")


def _rotvec(R: np.ndarray) -> np.ndarray:
    from islam_gtsam.geometry.lie import so3_log

    return so3_log(R)


def relative(T: np.ndarray) -> np.ndarray:
    """[N-1, 4, 4] T_k^-1 T_k+1."""
    return np.linalg.inv(T[:-1]) @ T[1:]


def yaw_deg(T: np.ndarray) -> np.ndarray:
    """[N] heading of the body x axis in the world's xy plane (deg, unwrapped)."""
    return np.degrees(np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0])))


def vo_rotation_outliers(problem, T_gt: np.ndarray) -> dict:
    """The VO pairs' rotation errors against the truth: counts and yaw contributions of the outliers."""
    rel = relative(T_gt)
    err = _rotvec(np.swapaxes(rel[:, :3, :3], 1, 2) @ problem.T_vo[:, :3, :3])  # VO minus truth, body frame k
    deg = np.degrees(np.linalg.norm(err, axis=1))
    speed = np.linalg.norm(rel[:, :3, 3], axis=1) / problem.dt_s
    out = {"yaw_sum_deg": float(np.degrees(err[:, 2].sum()))}
    for th in (0.2, 0.5):
        m = deg > th
        out[f">{th}deg"] = (int(m.sum()), float(np.degrees(err[m, 2].sum())))
    ok = deg <= 0.2
    out["speed_bins"] = []
    for lo, hi in ((0, 3), (3, 6), (6, 9), (9, 100)):
        m = (speed >= lo) & (speed < hi)
        if m.any():
            inl = m & ok
            mean = float(err[inl, 2].mean()) if inl.any() else float("nan")
            out["speed_bins"].append((lo, hi, int(m.sum()), int((m & ~ok).sum()), mean))
    return out, deg


def imu_residuals_at_truth(problem, gt) -> dict[str, float]:
    """RMS per component of the bias-aware IMU residuals (rad, m, m/s) at the ground-truth poses and
    velocities with the bias states at the render's true bias (relative to the preintegration's b_hat):
    what is left is the preintegration's own error and the sensor's white noise."""
    from fusion_weights import bias_aware_errors

    if problem.bias_jac is None or gt.bias_gyro is None or gt.bias_acc is None:
        return {}
    b_true = np.concatenate([gt.bias_acc, gt.bias_gyro], 1)
    if problem.bias_hat is not None:
        b_hat = np.asarray(problem.bias_hat)
        b_true = b_true - np.concatenate([b_hat, b_hat[-1:]])
    e = bias_aware_errors(problem, gt.T_world_body, gt.v_world, b_true)
    return {k: float(np.sqrt(np.mean(v**2))) for k, v in e.items()}


def study(run_dir: Path, sets: dict, loops: bool, kernel: str, kernel_k: float, drop_deg: float) -> None:
    from factors import noise
    from islam_gtsam.backend import graph as G
    from islam_gtsam.backend import solve
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence

    render, preset = run_info(run_dir)
    seq = open_sequence(render)
    gt = seq.groundtruth_at_frames()
    problem = load_run_problem(run_dir, with_loops=loops)
    full = load_config(run_dir / "config.yaml")
    cfg = dataclasses.replace(full.backend, **sets)
    out, deg = vo_rotation_outliers(problem, gt.T_world_body)
    imu_gt = imu_residuals_at_truth(problem, gt)
    if drop_deg > 0:
        valid = np.ones(problem.num_frames - 1, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid)
        problem = dataclasses.replace(problem, vo_valid=valid & (deg <= drop_deg))
    original = G.NoiseModels.vo
    if kernel != "none":
        G.NoiseModels.vo = lambda self, k: noise.robust(original(self, k), kernel, kernel_k)
    try:
        res = solve(problem, cfg, loop_cfg=full.loop)
    finally:
        G.NoiseModels.vo = original
    T_gt, T_vo, T_pv = gt.T_world_body, _chain(problem), res.T_world_body
    kitti = preset == "kitti"
    print(f"\n## {run_dir.name} ({problem.num_frames} frames, {len(problem.loops)} loop edges)")
    print(f"settings: {json.dumps(sets)}, preintegration {fusion_weights.SCHEME}, VO kernel {kernel}, drop {drop_deg}")
    print(
        "| | ATE [m] | t_rel [%] | r_rel [deg/100m] | path / GT | yaw err 25/50/75/100 % [deg] | rot-rate err [rad/s] |"
    )
    print("|---|---:|---:|---:|---:|---|---|")
    steps = lambda T: np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    s_gt = steps(T_gt)
    n = len(s_gt)
    q = [n // 4, n // 2, 3 * n // 4, n]
    dt = float(np.median(problem.dt_s))
    for name, T in (("VO", T_vo), ("PVGO", T_pv)):
        ev = evaluate(seq.t_ns, T_gt, T, kitti)
        yaw = (yaw_deg(T) - yaw_deg(T_gt))[q]
        rate = (_rotvec(relative(T)[:, :3, :3]) - _rotvec(relative(T_gt)[:, :3, :3])).mean(0) / dt
        print(
            f"| {name} | {ev['ate']:.3f} | {ev.get('t_rel', float('nan')):.2f} | {ev.get('r_rel', float('nan')):.2f} "
            f"| {steps(T).sum() / s_gt.sum():.4f} | {' / '.join(f'{y:.2f}' for y in yaw)} "
            f"| {np.array2string(rate, precision=5)} |"
        )
    print(f"PVGO: converged {res.converged} in {res.iterations} iterations, cost {res.cost:.1f}")
    seg = []
    for a in range(0, n, 100):
        b = min(n, a + 100)
        seg.append(
            f"{a}-{b}: {steps(T_vo)[a:b].sum() / s_gt[a:b].sum():.4f}/{steps(T_pv)[a:b].sum() / s_gt[a:b].sum():.4f}"
        )
    print("path / GT per 100 frames (VO/PVGO):", ", ".join(seg))
    ab = res.absolute_bias()
    if ab is not None and gt.bias_gyro is not None:
        print(
            "gyro bias [rad/s] true",
            np.round(gt.bias_gyro.mean(0), 5).tolist(),
            "estimated",
            np.round(ab[:, 3:].mean(0), 5).tolist(),
            "| acc bias [m/s^2] true",
            np.round(gt.bias_acc.mean(0), 4).tolist(),
            "estimated",
            np.round(ab[:, :3].mean(0), 4).tolist(),
        )
    if imu_gt:
        print(
            "IMU residuals at the ground truth with the true bias (RMS per component): "
            + ", ".join(f"{k} {v:.3g}" for k, v in imu_gt.items())
        )
    print(
        f"VO yaw error accumulated {out['yaw_sum_deg']:.2f} deg; pairs > 0.2 deg: {out['>0.2deg'][0]} "
        f"({out['>0.2deg'][1]:.2f} deg of it), > 0.5 deg: {out['>0.5deg'][0]} ({out['>0.5deg'][1]:.2f} deg)"
    )
    print(
        "VO yaw error per pair by speed (m/s: pairs, outliers > 0.2 deg, inlier mean rad):",
        "; ".join(f"{lo}-{hi}: {m}, {o}, {e:.2e}" for lo, hi, m, o, e in out["speed_bins"]),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--set", dest="sets", action="append", default=[], help="backend.KEY=VALUE for the re-solve")
    p.add_argument("--preintegration", choices=("run", "euler", "midpoint"), default="run")
    p.add_argument("--loops", action="store_true", help="keep the run's loop edges")
    p.add_argument("--vo-kernel", choices=("none", "huber", "cauchy"), default="none")
    p.add_argument("--vo-kernel-k", type=float, default=1.345)
    p.add_argument("--drop-vo-rot-deg", type=float, default=0.0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    fusion_weights.SCHEME = args.preintegration
    sets = {}
    for s in args.sets:
        k, v = s.split("=", 1)
        sets[k.removeprefix("backend.")] = json.loads(v) if v[:1].isdigit() or v in ("true", "false") else v
    for run in args.runs:
        study(run, sets, args.loops, args.vo_kernel, args.vo_kernel_k, args.drop_vo_rot_deg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
