"""Where the PVGO weights come from, and what they do: statistics and re-solves of saved problems.

    .venv/bin/python benchmarks/fusion_weights.py RUN_DIR [RUN_DIR ...] [--weights euroc_paper,euroc]

Each RUN_DIR is a folder of benchmarks/fusion.py (it holds problem.npz from fusion_capture.py and
names its render in config.yaml / run.json). For each it prints

1. the per-frame-pair error statistics of every constraint at the ground truth (what a weight
   1/sigma should match if the errors were white): VO rotation / translation, C_IMU^R, C_txv, C_dv;
2. the PVGO ATE (and KITTI drift) re-solved with each weight set, without loops, with only the
   loop edges that are right against the ground truth, and with all detected edges.

A weight set is a preset / YAML file (its backend.* keys) or `name:w_vo,w_dv,w_imu_rot,w_tv[,w_vo_rot,w_vo_trans]`.

    --derive PRESET RUN...   the preset's weights from the runs' residuals at the ground truth (docs/fusion.md)
    --cost-at-gt             model or solver: the graph's cost per constraint at the truth and at LM's solution
    --preintegration midpoint|euler   recompute each capture's IMU terms from its render's raw IMU with that
                             scheme (the run's IMU front-end otherwise), for --derive and the re-solves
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

from fusion import WRONG_EDGE, loop_edge_errors
from fusion_capture import load_problem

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
    out = {
        "vo_rot": _so3_log(E[:, :3, :3]),
        "vo_trans": problem.T_vo[:, :3, 3] - T_rel[:, :3, 3],
        "imu_rot": _so3_log(np.swapaxes(problem.dR_imu, 1, 2) @ T_rel[:, :3, :3]),
    }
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
        out[name] = {
            "rms": float(np.sqrt(np.mean(e**2))),
            "mean_norm": float(np.linalg.norm(e.mean(0))),
            "n": int(e.shape[0]),
        }
    return out


WEIGHT_KEYS = ("w_vo", "w_dv", "w_imu_rot", "w_tv", "w_vo_rot", "w_vo_trans")


def weight_set(spec: str):
    """(label, {w_vo, w_dv, w_imu_rot, w_tv, w_vo_rot, w_vo_trans, use_covariances}) from a preset / YAML,
    or inline `label:w_vo,w_dv,w_imu_rot,w_tv[,w_vo_rot,w_vo_trans]` (an isotropic C_VO without the last two)."""
    if ":" in spec:
        label, nums = spec.split(":", 1)
        w = [float(x) for x in nums.split(",")]
        if len(w) not in (4, 6):
            raise SystemExit(f"weight set '{spec}': give 4 or 6 numbers ({', '.join(WEIGHT_KEYS)})")
        out = dict(zip(WEIGHT_KEYS, w))
        out.setdefault("w_vo_rot", None)
        out.setdefault("w_vo_trans", None)
        return label, out
    from islam_gtsam.config import load_config

    cfg = load_config(spec)
    b = cfg.backend
    return Path(spec).stem, {k: getattr(b, k) for k in (*WEIGHT_KEYS, "use_covariances")}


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


ROBUST = "kernel"  # --robust: how re-solves with loop edges treat them (loop.robust of the pipeline)


def resolve(problem, backend_changes: dict, base_preset: str, robust: str | None = None):
    """Solve `problem` with the preset's back-end and `backend_changes`; loop edges as loop.robust `robust`
    (default --robust: 'kernel', the backend.loop_robust M-estimator alone; 'dcs' / 'gnc' reweight them as
    a run does, the presets' loop.robust being dcs)."""
    from islam_gtsam.backend import solve
    from islam_gtsam.config import load_config

    full = load_config(base_preset)
    cfg = dataclasses.replace(full.backend, **backend_changes)
    loop_cfg = dataclasses.replace(full.loop, robust=robust or ROBUST)
    return solve(problem, cfg, loop_cfg=loop_cfg)


def study(run_dir: Path, weight_specs: list[str], extra: dict, loop_modes=("none", "right", "all")) -> list[dict]:
    from islam_gtsam.data.detect import open_sequence

    render, preset = run_info(run_dir)
    seq = open_sequence(render)
    gt = seq.groundtruth_at_frames()
    problem_all = load_run_problem(run_dir)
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
            rows.append(
                {**row, "converged": res.converged, **evaluate(seq.t_ns, T_gt, res.T_world_body, preset == "kitti")}
            )
            log.info("%s %s %s: %s", run_dir.name, label, mode, rows[-1])
    return rows


def run_imu_biases(run_dir: Path, problem) -> np.ndarray:
    """The biases b_hat [K, 6] ([acc, gyro], per frame pair) the run's preintegration removed: the IMU
    front-end of the run (its config.yaml, the shipped / configured denoiser) recomputed on its render
    (ImuMeasurements.bias_hat, the denoiser's correction time-averaged over each interval).

    For captures made before PVGOProblem.bias_hat existed. Checks that the recomputed rotations are the
    run's (problem.dR_imu)."""
    import torch

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.imu import build_imu_frontend, imu_window
    from islam_gtsam.learning.checkpoint import load_models

    cfg = load_config(run_dir / "config.yaml")
    render, _ = run_info(run_dir)
    seq = open_sequence(render)
    models = load_models(cfg, seq.imu is not None, [])
    frontend = build_imu_frontend(cfg, models.denoiser)
    with torch.no_grad():
        meas = frontend.measure(imu_window(seq), np.asarray(seq.t_ns, dtype=np.int64))
    mismatch = float(np.abs(meas.dR.double().numpy() - problem.dR_imu).max())
    if mismatch > 1e-6:
        log.warning(
            "%s: the recomputed IMU rotations differ from the run's by %.2g (another denoiser or "
            "preintegration?): b_hat is approximate",
            run_dir.name,
            mismatch,
        )
    if meas.bias_hat is None:
        return np.zeros((problem.num_frames - 1, 6))
    return meas.bias_hat


BIAS_HAT = "auto"  # --bias-hat: 'auto' recomputes a capture's missing bias_hat, 'none' drops it
SCHEME = "run"  # --preintegration: 'run' keeps the capture's IMU terms, 'euler' / 'midpoint' recompute them


def run_imu_terms(run_dir: Path, problem, scheme: str):
    """The problem with its IMU terms (dR, dp, dv, covariances, validity, bias Jacobians and b_hat)
    recomputed from the render's raw IMU by the run's IMU front-end with
    frontend.imu.preintegration_scheme `scheme` (the run's config.yaml, or the preset's where that no
    longer loads); VO, loop edges and the rest as captured."""
    import torch

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.errors import IslamError
    from islam_gtsam.frontend.imu import build_imu_frontend, imu_window
    from islam_gtsam.learning.checkpoint import load_models

    render, preset = run_info(run_dir)
    try:
        cfg = load_config(run_dir / "config.yaml")
    except IslamError:
        log.warning("%s: config.yaml does not load here; the %s preset's IMU front-end", run_dir.name, preset)
        cfg = load_config(preset)
    cfg = dataclasses.replace(
        cfg,
        frontend=dataclasses.replace(
            cfg.frontend, imu=dataclasses.replace(cfg.frontend.imu, preintegration_scheme=scheme)
        ),
    )
    seq = open_sequence(render)
    models = load_models(cfg, seq.imu is not None, [])
    frontend = build_imu_frontend(cfg, models.denoiser)
    with torch.no_grad():
        meas = frontend.measure(imu_window(seq), np.asarray(seq.t_ns, dtype=np.int64))
    arr = meas.to_problem_arrays()
    if arr["bias_hat"] is None:
        arr["bias_hat"] = np.zeros((problem.num_frames - 1, 6))
    keep = {k: arr[k] for k in ("dR_imu", "dp_imu", "dv_imu", "imu_valid", "bias_jac", "bias_hat")}
    if problem.cov_imu is not None:
        keep["cov_imu"] = arr["cov_imu"]
    return dataclasses.replace(problem, **keep)


def load_run_problem(run_dir: Path, with_loops: bool = True):
    """A run's problem.npz; with bias states but without bias_hat (a capture older than it) the biases
    the front-end removed are recomputed (run_imu_biases) unless --bias-hat none, which also drops a
    stored one (the random walk relative to them, as before PVGOProblem.bias_hat)."""
    problem = load_problem(run_dir / "problem.npz", with_loops=with_loops)
    if SCHEME != "run":
        problem = run_imu_terms(run_dir, problem, SCHEME)
    if BIAS_HAT == "none":
        return dataclasses.replace(problem, bias_hat=None)
    if problem.bias_hat is None and problem.bias_jac is not None:
        problem = dataclasses.replace(problem, bias_hat=run_imu_biases(run_dir, problem))
    return problem


def cost_breakdown(problem, cfg, T: np.ndarray, v: np.ndarray, bias: np.ndarray | None) -> dict[str, float]:
    """Per constraint kind, the sum of squared whitened residuals of the graph build_graph(problem, cfg)
    makes, at states T [N, 4, 4], v [N, 3] and (with bias states) bias [N, 6] ([acc, gyro], relative to
    the preintegration's); the values add up to the total cost L = 2 graph.error()."""
    import gtsam

    from islam_gtsam.backend import graph as G
    from islam_gtsam.backend.solvers import _residual_sums

    graph, _, index = G.build_graph(problem, cfg, validate=False)
    values = gtsam.Values()
    G.insert_states(
        values, T, v, bias=(np.zeros((problem.num_frames, 6)) if bias is None else bias) if index.has_bias else None
    )
    return _residual_sums(graph, index, problem, cfg, values)


def fit_biases(problem, cfg, T: np.ndarray, v: np.ndarray) -> np.ndarray | None:
    """The bias states [N, 6] that minimize the graph's cost with poses and velocities held at T, v
    (tight priors hold them; LM over all states), or None without bias states: the best the graph can
    do at the ground truth when the true relative bias is unknown."""
    import gtsam

    from islam_gtsam.backend import graph as G
    from islam_gtsam.backend.batched import PVGOObjective
    from islam_gtsam.backend.solvers import LMParams, levenberg_marquardt

    graph, _, index = G.build_graph(problem, cfg, validate=False)
    if not index.has_bias:
        return None
    values = gtsam.Values()
    G.insert_states(values, T, v, bias=np.zeros((problem.num_frames, 6)))
    pin_pose = gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)
    pin_vel = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)
    from factors.pvgo import V, X

    for k in range(problem.num_frames):
        graph.add(gtsam.PriorFactorPose3(X(k), values.atPose3(X(k)), pin_pose))
        graph.add(gtsam.PriorFactorPoint3(V(k), values.atPoint3(V(k)), pin_vel))
        index.append("prior", k, k, 0, pin_pose)
        index.append("prior", k, k, 1, pin_vel)
    objective = PVGOObjective(
        graph, index, problem, cfg.imu_frame, G.imu_constants(problem), np.arange(problem.num_frames)
    )
    solved, _ = levenberg_marquardt(graph, values, LMParams(max_iterations=20), check=False, objective=objective)
    return G.extract_biases(solved, range(problem.num_frames))


def cost_at_groundtruth(run_dir: Path, backend_changes: dict, base_preset: str, true_bias: bool = True) -> dict:
    """Model or solver? The graph's cost (no loops) at the ground truth against its cost at LM's solution.

    Rows per constraint kind; columns: at the initial values, at LM's solution, at the ground truth
    (GT poses and velocities) with the bias states at the true relative bias (b_true - b_hat, from the
    render's ground truth and run_imu_biases), and with the bias states fitted (fit_biases). If the cost
    at the ground truth is below the solution's, the solver fails. If above, compare with p (the state
    dimensions: a correct Gaussian model's optimum lies about p below the truth, chi^2 with p degrees of
    freedom): the per-kind columns say which constraints the solution bought cheaper than the truth.
    """
    from islam_gtsam.backend.graph import bias_enabled, initial_states
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence

    render, _ = run_info(run_dir)
    gt = open_sequence(render).groundtruth_at_frames()
    problem = load_run_problem(run_dir, with_loops=False)
    cfg = dataclasses.replace(load_config(base_preset).backend, **backend_changes)
    cols: dict[str, dict[str, float]] = {}
    T0, v0 = initial_states(problem, cfg)
    cols["initial"] = cost_breakdown(problem, cfg, T0, v0, None)
    res = resolve(problem, backend_changes, base_preset)
    cols["LM solution"] = cost_breakdown(problem, cfg, res.T_world_body, res.v_world, res.bias)
    has_bias = bias_enabled(problem, cfg)
    T_gt, v_gt = gt.T_world_body, gt.v_world
    out = {
        "converged": res.converged,
        "iterations": res.iterations,
        "bias_true": None,
        "state_dims": problem.num_frames * (15 if has_bias else 9),
    }
    if has_bias and true_bias and gt.bias_gyro is not None and gt.bias_acc is not None:
        b_hat = problem.bias_hat if problem.bias_hat is not None else run_imu_biases(run_dir, problem)
        b_true = np.concatenate([gt.bias_acc, gt.bias_gyro], 1)
        rel = b_true.copy()
        rel[:-1] -= b_hat
        rel[-1] -= b_hat[-1]
        cols["GT, true bias"] = cost_breakdown(problem, cfg, T_gt, v_gt, rel)
        out["bias_true"] = {
            "b_hat_mean": b_hat.mean(0).tolist(),
            "b_true_mean": b_true.mean(0).tolist(),
            "relative_rms": np.sqrt(np.mean(rel**2, 0)).tolist(),
        }
    if has_bias:
        fitted = fit_biases(problem, cfg, T_gt, v_gt)
        cols["GT, fitted bias"] = cost_breakdown(problem, cfg, T_gt, v_gt, fitted)
        if res.bias is not None:
            out["bias_solution_mean"] = res.bias.mean(0).tolist()
            out["bias_fitted_mean"] = fitted.mean(0).tolist()
    else:
        cols["GT"] = cost_breakdown(problem, cfg, T_gt, v_gt, None)
    out["columns"] = cols
    return out


def format_cost_table(name: str, study_out: dict) -> str:
    cols = study_out["columns"]
    kinds = [k for k in next(iter(cols.values())) if any(c[k] for c in cols.values())]
    lines = [
        f"cost at the ground truth, {name} (no loops; sum of squared whitened residuals; "
        f"LM converged: {study_out['converged']} in {study_out['iterations']} iterations)",
        "| constraint | " + " | ".join(cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    for k in kinds + ["total"]:
        vals = [sum(c.values()) if k == "total" else c[k] for c in cols.values()]
        lines.append(f"| {k} | " + " | ".join(f"{x:.4g}" for x in vals) + " |")
    sol = sum(cols["LM solution"].values())
    p = study_out.get("state_dims", 0)
    gts = [(n, sum(c.values())) for n, c in cols.items() if n.startswith("GT")]
    for n, c in gts:
        if c < sol:
            verdict = "the solver fails: the truth costs less than LM's solution"
        else:
            verdict = (
                f"not a solver failure; a correct Gaussian model's optimum lies below the truth by about "
                f"p = {p} (+- {np.sqrt(2 * p):.0f}) from fitting the p state dimensions to noise, so the "
                "total alone cannot convict the model: the constraints much cheaper at the solution than "
                "at the truth are what the trajectory was bent for"
            )
        lines.append(f"- {n}: {c:.4g} vs solution {sol:.4g}: {verdict}")
    return "\n".join(lines)


def white_equivalent_sigmas(
    dt_s: float, gyro_density: float, accel_density: float, bias_gyro: float, bias_acc: float, horizon_s: float
) -> dict[str, float]:
    """Per-pair sigmas of the three IMU constraints for a graph without bias states.

    White noise of density sigma over an interval dt gives sigma*sqrt(dt) in a velocity / rotation
    increment and sigma*dt^1.5/sqrt(3) in a position increment. An unestimated constant bias b adds
    b*dt (b*dt^2/2) to every interval, the same sign every time: over a horizon of n = T/dt intervals
    it accumulates to n*b*dt, which white noise reaches with a per-interval sigma of sqrt(n)*b*dt.
    Returns sigma_imu_rot (rad), sigma_dv (m/s), sigma_tv (m).
    """
    n = max(1.0, horizon_s / dt_s)
    return {
        "imu_rot": float(np.sqrt(gyro_density**2 * dt_s + n * (bias_gyro * dt_s) ** 2)),
        "dv": float(np.sqrt(accel_density**2 * dt_s + n * (bias_acc * dt_s) ** 2)),
        "tv": float(np.sqrt(accel_density**2 * dt_s**3 / 3.0 + n * (0.5 * bias_acc * dt_s**2) ** 2)),
    }


def _chain(problem) -> np.ndarray:
    from islam_gtsam.geometry.lie import compose_chain

    return compose_chain(problem.T_world_body0, problem.T_vo)


def format_rows(rows: list[dict]) -> str:
    lines = [
        "| run | weights | loops | ATE [m] | PVGO/VO | t_rel [%] | r_rel [deg/100m] | converged |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    vo = {r["run"]: r["ate"] for r in rows if r["weights"] == "VO alone"}
    for r in rows:
        ratio = r["ate"] / vo[r["run"]] if vo.get(r["run"]) else float("nan")
        lines.append(
            f"| {r['run']} | {r['weights']} | {r['loops']} | {r['ate']:.3f} | {ratio:.2f} | "
            f"{r.get('t_rel', float('nan')):.2f} | {r.get('r_rel', float('nan')):.2f} | {r.get('converged', '')} |"
        )
    return "\n".join(lines)


def white_systematic_sigma(per_run: list[np.ndarray], dt_s: float, horizon_s: float) -> dict[str, float]:
    """The white + systematic rule for one residual block, from its residuals [K, d] at the ground truth
    of each run.

    white: sqrt of the mean squared residual over all components of all pairs (the ML estimate of one
    variance per component of an isotropic Gaussian); systematic: the RMS over components and runs of
    each run's mean residual (the error that does not average out: scale or rotation drift of the VO, a
    bias left unexplained); sigma: the white-equivalent over the horizon of n = T / dt pairs,
    sqrt(white^2 + n systematic^2), as for the IMU biases (white_equivalent_sigmas).
    """
    sq = sum(float((e**2).sum()) for e in per_run)
    n = sum(e.size for e in per_run)
    white = float(np.sqrt(sq / n))
    systematic = float(np.sqrt(np.mean(np.square([e.mean(0) for e in per_run]))))
    k = max(1.0, horizon_s / dt_s) if horizon_s > 0 else 0.0
    return {"white": white, "systematic": systematic, "sigma": float(np.sqrt(white**2 + k * systematic**2))}


def _gt_of_run(run: Path):
    from islam_gtsam.data.detect import open_sequence

    render, _ = run_info(run)
    return open_sequence(render).groundtruth_at_frames()


def pooled_vo_sigma(runs: list[Path], horizon_s: float = 0.0) -> dict[str, dict[str, float] | float]:
    """The VO sigmas from the VO's residuals at the ground truth of `runs` (white_systematic_sigma):
    'rot' (rad) and 'trans' (m) per block, for backend.w_vo_rot / w_vo_trans, and the pooled isotropic one
    over all six components (white, systematic, sigma at the top level: the paper's single w_vo)."""
    rot, trans, both, dts = [], [], [], []
    for run in runs:
        problem = load_problem(run / "problem.npz", with_loops=False)
        gt = _gt_of_run(run)
        e = constraint_errors(problem, gt.T_world_body, None)
        rot.append(e["vo_rot"])
        trans.append(e["vo_trans"])
        both.append(np.concatenate([e["vo_rot"], e["vo_trans"]], axis=1))
        dts.append(float(np.median(problem.dt_s)))
    dt = float(np.median(dts))
    pooled = white_systematic_sigma(both, dt, horizon_s)
    return {
        **pooled,
        "rot": white_systematic_sigma(rot, dt, horizon_s),
        "trans": white_systematic_sigma(trans, dt, horizon_s),
    }


def imu_sigmas_after_bias_states(runs: list[Path], preset: str, horizon_s: float) -> dict[str, dict[str, float]]:
    """The IMU constraints' sigmas for backend.imu_bias 'estimate': the white + systematic rule on their
    residuals at the ground truth of `runs` after the graph's own bias states took what they can
    (fit_biases with the preset's backend, poses and velocities at the truth). What is left is what the
    bias states cannot explain: white noise, and the part of the front-end's bias error that changes
    faster than the sensor's random walk lets a bias state follow."""
    from islam_gtsam.config import load_config

    cfg = dataclasses.replace(load_config(preset).backend, imu_bias="estimate")
    per = {"imu_rot": [], "tv": [], "dv": []}
    dts = []
    for run in runs:
        problem = load_run_problem(run, with_loops=False)
        gt = _gt_of_run(run)
        fitted = fit_biases(problem, cfg, gt.T_world_body, gt.v_world)
        if fitted is None:
            raise SystemExit(f"{run}: the problem has no bias Jacobians; capture it with a bias-estimating back-end")
        e = bias_aware_errors(problem, gt.T_world_body, gt.v_world, fitted)
        for name in per:
            per[name].append(e[name])
        dts.append(float(np.median(problem.dt_s)))
    dt = float(np.median(dts))
    return {name: white_systematic_sigma(e, dt, horizon_s) for name, e in per.items()}


def bias_aware_errors(problem, T: np.ndarray, v: np.ndarray, bias: np.ndarray) -> dict[str, np.ndarray]:
    """The bias-aware IMU residuals [K, 3] (factors/kernels.py, imu_frame 'graph') at states T, v and
    bias states bias [N, 6]: imu_rot (rad), tv (m), dv (m/s), unwhitened."""
    from factors import kernels

    R, t = T[:, :3, :3], T[:, :3, 3]
    J, db, dt, g = problem.bias_jac, bias[:-1], problem.dt_s, np.asarray(problem.gravity_world, dtype=np.float64)
    return {
        "imu_rot": kernels.imu_rot(R[:-1], R[1:], problem.dR_imu, J, db),
        "tv": kernels.tv(R[:-1], t[:-1], R[1:], t[1:], v[:-1], dt, problem.dp_imu, g, None, J, db),
        "dv": kernels.dv(R[:-1], v[:-1], v[1:], dt, problem.dv_imu, g, None, J, db),
    }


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


def derive(
    preset: str,
    runs: list[Path],
    horizon_s: float,
    bias_gyro: float | None,
    bias_acc: float | None,
    imu_bias: str = "estimate",
) -> dict:
    """The preset's weights from first principles.

    VO: rotation and translation sigmas (backend.w_vo_rot, w_vo_trans) and the pooled isotropic one
    (w_vo) measured on `runs` (pooled_vo_sigma). IMU, by the back-end's bias mode:
    - 'none' (no bias states): the preset's noise densities at its camera rate and the expected
      unestimated bias per axis (white_equivalent_sigmas);
    - 'estimate': the residuals at the ground truth of `runs` that the bias states leave
      (imu_sigmas_after_bias_states), under the same white + systematic rule as the VO.
    """
    from islam_gtsam.config import SimConfig, load_config
    from islam_gtsam.sim.profiles import camera_preset

    cfg = load_config(preset)
    sim = SimConfig()
    dt = 1.0 / camera_preset("kitti" if preset.startswith("kitti") else "euroc").rate_hz
    vo = pooled_vo_sigma(runs, horizon_s)
    sig = {"vo": vo["sigma"], "vo_rot": vo["rot"]["sigma"], "vo_trans": vo["trans"]["sigma"]}
    inputs: dict = {"vo": vo, "runs": [r.name for r in runs], "imu_bias": imu_bias, "horizon_s": horizon_s}
    if imu_bias == "none":
        imu = dict(
            dt_s=dt,
            gyro_density=cfg.frontend.imu.gyro_noise_density,
            accel_density=cfg.frontend.imu.accel_noise_density,
            bias_gyro=sim.bias0_gyro_sigma if bias_gyro is None else bias_gyro,
            bias_acc=sim.bias0_acc_sigma if bias_acc is None else bias_acc,
            horizon_s=horizon_s,
        )
        inputs["imu"] = imu
        sig.update(white_equivalent_sigmas(**imu))
    else:
        imu = imu_sigmas_after_bias_states(runs, preset, horizon_s)
        inputs["imu"] = imu
        sig.update({name: s["sigma"] for name, s in imu.items()})
    weights = {
        "w_vo": 1.0 / sig["vo"],
        "w_vo_rot": 1.0 / sig["vo_rot"],
        "w_vo_trans": 1.0 / sig["vo_trans"],
        "w_dv": 1.0 / sig["dv"],
        "w_imu_rot": 1.0 / sig["imu_rot"],
        "w_tv": 1.0 / sig["tv"],
    }
    return {"inputs": inputs, "sigmas": sig, "weights": weights}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--weights", default="", help="weight sets separated by ; (default: <preset>_paper and <preset>)")
    p.add_argument("--set", dest="sets", action="append", default=[], help="backend.KEY=VALUE for every re-solve")
    p.add_argument("--loops", default="none,right,all")
    p.add_argument(
        "--robust",
        choices=("kernel", "dcs", "gnc"),
        default="kernel",
        help="re-solves with loop edges: 'kernel' = the backend.loop_robust M-estimator only (default, as "
        "before); 'dcs' / 'gnc' = switchable edges as a run with the presets' loop.robust does",
    )
    p.add_argument(
        "--derive", default="", help="print the derived weights of this preset (euroc | kitti) from RUNS' VO"
    )
    p.add_argument("--horizon-s", type=float, default=30.0, help="--derive: horizon of the bias term (s)")
    p.add_argument(
        "--bias-gyro",
        type=float,
        default=None,
        help="--derive: expected gyro bias per axis (rad/s; default: the simulator's prior)",
    )
    p.add_argument("--bias-acc", type=float, default=None, help="--derive: expected accel bias per axis (m/s^2)")
    p.add_argument(
        "--bias-from", type=Path, default=None, help="--derive: take both from the EuRoC ground-truth csvs here"
    )
    p.add_argument(
        "--bias-hat",
        choices=("auto", "none"),
        default="auto",
        help="'auto': a capture without PVGOProblem.bias_hat gets the front-end's biases recomputed "
        "(the bias random walk on the absolute bias, as a run of this checkout does); 'none': "
        "drop them (the walk relative to them, as before)",
    )
    p.add_argument(
        "--imu-bias",
        choices=("estimate", "none"),
        default="estimate",
        help="--derive: the back-end's bias mode the weights are for (default: estimate, the presets')",
    )
    p.add_argument(
        "--cost-at-gt",
        action="store_true",
        help="model or solver: per-constraint cost (no loops) at the initial values, LM's solution and "
        "the ground truth, for each weight set",
    )
    p.add_argument(
        "--preintegration",
        choices=("run", "euler", "midpoint"),
        default="run",
        help="'run': the capture's IMU terms; 'euler' / 'midpoint': recompute them from the render's raw IMU "
        "with that frontend.imu.preintegration_scheme (the run's IMU front-end otherwise)",
    )
    args = p.parse_args(argv)
    global BIAS_HAT, ROBUST, SCHEME
    BIAS_HAT, ROBUST, SCHEME = args.bias_hat, args.robust, args.preintegration
    if args.bias_from:
        args.bias_gyro, args.bias_acc = bias_per_axis_from_groundtruth(args.bias_from)
    if args.derive:
        d = derive(args.derive, args.runs, args.horizon_s, args.bias_gyro, args.bias_acc, args.imu_bias)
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
        if args.cost_at_gt:
            for spec in specs:
                label, w = weight_set(str(REPO / spec) if spec.startswith("configs/") else spec)
                out = cost_at_groundtruth(run, {**w, **extra}, preset)
                print()
                print(format_cost_table(f"{run.name}, weights {label}", out))
                if out.get("bias_true"):
                    print(
                        "bias [acc, gyro]:",
                        json.dumps({k: np.round(v, 5).tolist() for k, v in out["bias_true"].items()}),
                    )
                if out.get("bias_solution_mean"):
                    print(
                        "mean relative bias, solution:",
                        np.round(out["bias_solution_mean"], 5).tolist(),
                        "fitted at GT:",
                        np.round(out["bias_fitted_mean"], 5).tolist(),
                    )
            continue
        rows += study(
            run, [str(REPO / s) if s.startswith("configs/") else s for s in specs], extra, tuple(args.loops.split(","))
        )
    if rows:
        print()
        print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
