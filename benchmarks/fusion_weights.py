"""Where the PVGO weights come from, and what they do: statistics and re-solves of saved problems.

    .venv/bin/python benchmarks/fusion_weights.py RUN_DIR [RUN_DIR ...] [--weights euroc_paper,euroc]

Each RUN_DIR is a folder of benchmarks/fusion.py (it holds problem.npz from fusion_capture.py and
names its render in config.yaml / run.json). For each it prints

1. the per-frame-pair error statistics of every constraint at the ground truth (what a weight
   1/sigma should match if the errors were white): VO rotation / translation, C_IMU^R, C_txv, C_dv;
2. the PVGO ATE (and KITTI drift) re-solved with each weight set, without loops, with only the
   loop edges that are right against the ground truth, and with all detected edges.

A weight set is a preset / YAML file (its backend.* keys) or `name:w_vo,w_dv,w_imu_rot,w_tv`.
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
if str(REPO) not in sys.path:  # after PYTHONPATH: PYTHONPATH=OTHER_CHECKOUT re-solves with that checkout's back-end
    sys.path.append(str(REPO))

from fusion import WRONG_EDGE, loop_edge_errors  # noqa: E402
from fusion_capture import load_problem  # noqa: E402

log = logging.getLogger("fusion_weights")


def _so3_log(R: np.ndarray) -> np.ndarray:
    from islam_gtsam.geometry.lie import so3_log

    return so3_log(R)


def constraint_errors(problem, T_gt: np.ndarray, v_gt: np.ndarray | None) -> dict[str, np.ndarray]:
    """Per pair k, each constraint's residual at the ground truth (section 2 of DESIGN.md).

    Returns name -> [K, d]: vo_rot (rad), vo_trans (m, body frame k), imu_rot (rad), and with
    the true velocities tv (m) and dv (m/s), world frame, imu_frame 'graph'.
    """
    Ti, Tj = T_gt[:-1], T_gt[1:]
    T_rel = np.linalg.inv(Ti) @ Tj
    E = np.linalg.inv(problem.T_vo) @ T_rel
    out = {"vo_rot": _so3_log(E[:, :3, :3]), "vo_trans": problem.T_vo[:, :3, 3] - T_rel[:, :3, 3],
           "imu_rot": _so3_log(np.swapaxes(problem.dR_imu, 1, 2) @ T_rel[:, :3, :3])}
    if problem.vo_valid is not None:
        ok = np.asarray(problem.vo_valid, bool)
        out["vo_rot"], out["vo_trans"] = out["vo_rot"][ok], out["vo_trans"][ok]
    if v_gt is not None:
        dt = problem.dt_s[:, None]
        g = np.asarray(problem.gravity_world)[None]
        R = Ti[:, :3, :3]
        dp_w = np.einsum("kij,kj->ki", R, problem.dp_imu) + 0.5 * dt**2 * g
        dv_w = np.einsum("kij,kj->ki", R, problem.dv_imu) + dt * g
        out["tv"] = (Tj[:, :3, 3] - Ti[:, :3, 3]) - (v_gt[:-1] * dt + dp_w)
        out["dv"] = dv_w - (v_gt[1:] - v_gt[:-1])
    return out


def error_stats(errors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """RMS per component and the mean (the systematic part) of each constraint's residual."""
    out = {}
    for name, e in errors.items():
        out[name] = {"rms": float(np.sqrt(np.mean(e**2))), "mean_norm": float(np.linalg.norm(e.mean(0))),
                     "n": int(e.shape[0])}
    return out


def weight_set(spec: str):
    """(label, {w_vo, w_dv, w_imu_rot, w_tv, and any other backend.* key}) from a preset/YAML or inline."""
    if ":" in spec:
        label, nums = spec.split(":", 1)
        w = [float(x) for x in nums.split(",")]
        return label, dict(zip(("w_vo", "w_dv", "w_imu_rot", "w_tv"), w))
    from islam_gtsam.config import load_config

    cfg = load_config(spec)
    b = cfg.backend
    return Path(spec).stem, {k: getattr(b, k) for k in ("w_vo", "w_dv", "w_imu_rot", "w_tv", "use_covariances")}


def run_info(run_dir: Path) -> tuple[Path, str]:
    """(render folder, preset) of a run folder (the run's own run.json)."""
    info = json.loads((run_dir / "run.json").read_text())
    preset = str(info["preset"]).removesuffix("_paper")
    return Path(info["sequence"]), "kitti" if preset.startswith("kitti") else "euroc"


def evaluate(t_ns: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray, kitti: bool) -> dict[str, float]:
    from islam_gtsam.evaluation.report import evaluate as ev

    rep = ev((t_ns, T_gt), {"est": (t_ns, T_est)}, "se3", plots=False)["estimates"]["est"]
    out = {"ate": rep["ate_m"]["rmse"]}
    if kitti:
        out["t_rel"] = rep["kitti_drift"]["t_rel_percent"]
        out["r_rel"] = rep["kitti_drift"]["r_rel_deg_per_100m"]
    return out


def resolve(problem, backend_changes: dict, base_preset: str):
    from islam_gtsam.backend import solve
    from islam_gtsam.config import load_config

    cfg = load_config(base_preset).backend
    cfg = dataclasses.replace(cfg, **backend_changes)
    return solve(problem, cfg)


def study(run_dir: Path, weight_specs: list[str], extra: dict, loop_modes=("none", "right", "all")) -> list[dict]:
    from islam_gtsam.data.detect import open_sequence

    render, preset = run_info(run_dir)
    seq = open_sequence(render)
    gt = seq.groundtruth_at_frames()
    problem_all = load_problem(run_dir / "problem.npz")
    T_gt = gt.T_world_body
    stats = error_stats(constraint_errors(problem_all, T_gt, gt.v_world))
    print(f"\n## {run_dir.name} ({preset}, {problem_all.num_frames} frames, dt {np.median(problem_all.dt_s):.3f} s)")
    print("| constraint | RMS per component | |mean| | pairs | sigma -> weight 1/RMS |")
    print("|---|---:|---:|---:|---:|")
    for name, s in stats.items():
        print(f"| {name} | {s['rms']:.3g} | {s['mean_norm']:.3g} | {s['n']} | {1 / s['rms']:.3g} |")
    edges = [{"i": e.i, "j": e.j, "T_bi_bj": e.T_bi_bj} for e in problem_all.loops]
    errs = loop_edge_errors(edges, T_gt)
    max_deg, max_m = WRONG_EDGE[preset]
    right = [e for e, (r, t) in zip(problem_all.loops, errs) if r <= max_deg and t <= max_m]
    print(f"loop edges: {len(problem_all.loops)}, right {len(right)}")
    vo = evaluate(seq.t_ns, T_gt, _chain(problem_all), preset == "kitti")
    rows = [{"run": run_dir.name, "weights": "VO alone", "loops": "-", **vo}]
    for spec in weight_specs:
        label, w = weight_set(spec)
        for mode in loop_modes:
            loops = {"none": [], "right": right, "all": list(problem_all.loops)}[mode]
            if mode != "none" and not problem_all.loops:
                continue
            prob = dataclasses.replace(problem_all, loops=loops)
            row = {"run": run_dir.name, "weights": label, "loops": f"{mode} ({len(loops)})"}
            try:
                res = resolve(prob, {**w, **extra}, preset)
            except Exception as exc:  # a solver that fails is a row, not the end of the study
                rows.append({**row, "ate": float("nan"), "converged": f"failed: {str(exc)[:60]}"})
                continue
            rows.append({**row, "converged": res.converged,
                         **evaluate(seq.t_ns, T_gt, res.T_world_body, preset == "kitti")})
            log.info("%s %s %s: %s", run_dir.name, label, mode, rows[-1])
    return rows


def white_equivalent_sigmas(dt_s: float, gyro_density: float, accel_density: float, bias_gyro: float,
                            bias_acc: float, horizon_s: float) -> dict[str, float]:
    """Per-pair sigmas of the three IMU constraints for a graph without bias states.

    White noise of density sigma over an interval dt gives sigma*sqrt(dt) in a velocity / rotation
    increment and sigma*dt^1.5/sqrt(3) in a position increment. An unestimated constant bias b adds
    b*dt (b*dt^2/2) to every interval, the same sign every time: over a horizon of n = T/dt intervals
    it accumulates to n*b*dt, which white noise reaches with a per-interval sigma of sqrt(n)*b*dt.
    Returns sigma_imu_rot (rad), sigma_dv (m/s), sigma_tv (m).
    """
    n = max(1.0, horizon_s / dt_s)
    return {"imu_rot": float(np.sqrt(gyro_density**2 * dt_s + n * (bias_gyro * dt_s) ** 2)),
            "dv": float(np.sqrt(accel_density**2 * dt_s + n * (bias_acc * dt_s) ** 2)),
            "tv": float(np.sqrt(accel_density**2 * dt_s**3 / 3.0 + n * (0.5 * bias_acc * dt_s**2) ** 2))}


def derived_weights(sigma_vo: float, **imu) -> dict[str, float]:
    """Weights 1/sigma (backend.w_*) from the VO's per-pair sigma and white_equivalent_sigmas(**imu)."""
    s = white_equivalent_sigmas(**imu)
    return {"w_vo": 1.0 / sigma_vo, "w_dv": 1.0 / s["dv"], "w_imu_rot": 1.0 / s["imu_rot"], "w_tv": 1.0 / s["tv"]}


def _chain(problem) -> np.ndarray:
    from islam_gtsam.geometry.lie import compose_chain

    return compose_chain(problem.T_world_body0, problem.T_vo)


def format_rows(rows: list[dict]) -> str:
    lines = ["| run | weights | loops | ATE [m] | PVGO/VO | t_rel [%] | r_rel [deg/100m] | converged |",
             "|---|---|---|---:|---:|---:|---:|---|"]
    vo = {r["run"]: r["ate"] for r in rows if r["weights"] == "VO alone"}
    for r in rows:
        ratio = r["ate"] / vo[r["run"]] if vo.get(r["run"]) else float("nan")
        lines.append(f"| {r['run']} | {r['weights']} | {r['loops']} | {r['ate']:.3f} | {ratio:.2f} | "
                     f"{r.get('t_rel', float('nan')):.2f} | {r.get('r_rel', float('nan')):.2f} | {r.get('converged', '')} |")
    return "\n".join(lines)


def pooled_vo_sigma(runs: list[Path], horizon_s: float = 0.0) -> dict[str, float]:
    """The isotropic VO sigma from the VO's residuals at the ground truth of `runs`.

    white: sqrt of the mean squared residual over all 6 components of all pairs (the ML estimate of
    one variance for a 6-D isotropic Gaussian); systematic: the RMS over components and runs of each
    run's mean residual (the VO's bias per pair: scale and rotation drift that does not average out);
    sigma: the white-equivalent over the horizon, as for the IMU biases (white_equivalent_sigmas).
    """
    from islam_gtsam.data.detect import open_sequence

    sq, n, means, dts = 0.0, 0, [], []
    for run in runs:
        render, _ = run_info(run)
        gt = open_sequence(render).groundtruth_at_frames()
        problem = load_problem(run / "problem.npz", with_loops=False)
        e = constraint_errors(problem, gt.T_world_body, None)
        both = np.concatenate([e["vo_rot"], e["vo_trans"]], axis=1)
        sq, n = sq + float((both**2).sum()), n + both.size
        means.append(both.mean(0))
        dts.append(float(np.median(problem.dt_s)))
    white = float(np.sqrt(sq / n))
    systematic = float(np.sqrt(np.mean(np.square(means))))
    k = max(1.0, horizon_s / float(np.median(dts))) if horizon_s > 0 else 0.0
    return {"white": white, "systematic": systematic, "sigma": float(np.sqrt(white**2 + k * systematic**2))}


def bias_per_axis_from_groundtruth(folder: Path) -> tuple[float, float]:
    """(gyro rad/s, accel m/s^2): per-axis RMS of the mean bias of every EuRoC ground-truth csv in
    `folder` (their columns b_w, b_a): the size of the real sensor's bias left unestimated."""
    from islam_gtsam.data.trajectory_io import read_euroc_csv

    bg, ba = [], []
    for f in sorted(Path(folder).glob("*.csv")):
        gt = read_euroc_csv(f)
        if gt.bias_gyro is not None and gt.bias_acc is not None:
            bg.append(np.mean(gt.bias_gyro, 0))
            ba.append(np.mean(gt.bias_acc, 0))
    if not bg:
        raise SystemExit(f"no EuRoC csv with biases in {folder}")
    return float(np.sqrt(np.mean(np.square(bg)))), float(np.sqrt(np.mean(np.square(ba))))


def derive(preset: str, runs: list[Path], horizon_s: float, bias_gyro: float | None, bias_acc: float | None) -> dict:
    """The preset's weights from first principles: VO sigma measured on `runs`, IMU sigmas from the
    preset's noise densities, its camera rate and the expected unestimated bias (per axis)."""
    from islam_gtsam.config import SimConfig, load_config
    from islam_gtsam.sim.profiles import camera_preset

    cfg = load_config(preset)
    sim = SimConfig()
    dt = 1.0 / camera_preset("kitti" if preset.startswith("kitti") else "euroc").rate_hz
    imu = dict(dt_s=dt, gyro_density=cfg.frontend.gyro_noise_density, accel_density=cfg.frontend.accel_noise_density,
               bias_gyro=sim.bias0_gyro_sigma if bias_gyro is None else bias_gyro,
               bias_acc=sim.bias0_acc_sigma if bias_acc is None else bias_acc, horizon_s=horizon_s)
    vo = pooled_vo_sigma(runs, horizon_s)
    sigma_vo = vo["sigma"]
    return {"inputs": {**imu, "vo": vo, "runs": [r.name for r in runs]},
            "sigmas": {"vo": sigma_vo, **white_equivalent_sigmas(**imu)}, "weights": derived_weights(sigma_vo, **imu)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--weights", default="", help="weight sets separated by ; (default: <preset>_paper and <preset>)")
    p.add_argument("--set", dest="sets", action="append", default=[], help="backend.KEY=VALUE for every re-solve")
    p.add_argument("--loops", default="none,right,all")
    p.add_argument("--derive", default="", help="print the derived weights of this preset (euroc | kitti) from RUNS' VO")
    p.add_argument("--horizon-s", type=float, default=30.0, help="--derive: horizon of the bias term (s)")
    p.add_argument("--bias-gyro", type=float, default=None, help="--derive: expected gyro bias per axis (rad/s; default: the simulator's prior)")
    p.add_argument("--bias-acc", type=float, default=None, help="--derive: expected accel bias per axis (m/s^2)")
    p.add_argument("--bias-from", type=Path, default=None, help="--derive: take both from the EuRoC ground-truth csvs here")
    args = p.parse_args(argv)
    if args.bias_from:
        args.bias_gyro, args.bias_acc = bias_per_axis_from_groundtruth(args.bias_from)
    if args.derive:
        d = derive(args.derive, args.runs, args.horizon_s, args.bias_gyro, args.bias_acc)
        print(json.dumps(d, indent=1))
        print("backend:\n" + "".join(f"  {k}: {v:.4g}\n" for k, v in d["weights"].items()))
        return 0
    logging.basicConfig(level=logging.WARNING)
    extra = {}
    for s in args.sets:
        k, v = s.split("=", 1)
        k = k.removeprefix("backend.")
        extra[k] = json.loads(v) if v[:1].isdigit() or v in ("true", "false") else v
    rows = []
    for run in args.runs:
        _, preset = run_info(run)
        specs = args.weights.split(";") if args.weights else [f"configs/{preset}_paper.yaml", preset]
        rows += study(run, [str(REPO / s) if s.startswith("configs/") else s for s in specs], extra,
                      tuple(args.loops.split(",")))
    print()
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
