"""IMU bias estimation on a render with a biased IMU: backend.imu_bias none vs estimate, side by side.

Runs the pipeline's front-end once on a sequence (cached: the PVGO problem is saved to
--cache), then solves the same problem with imu_bias none / estimate (and, with --covariances,
with the preintegration's covariances instead of the weights), and prints per variant: ATE RMSE of
PVGO (SE(3)-aligned, as `islam-gtsam run`), the IMU-only ATE (with imu_bias estimate: of the IMU deltas
corrected by the estimated biases), the estimated bias (denoiser's
correction + the back-end's bias state, mean over the sequence) against the render's true bias.

    python benchmarks/imu_bias.py /work/cache/renders/euroc_MH_01_30s --cache /tmp/mh01_problem.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np


def _problem(seq_path: Path, cache: Path):
    from islam_gtsam import pipeline
    from islam_gtsam.backend.problem import PVGOProblem
    from islam_gtsam.config import load_config
    from islam_gtsam.stages import first_pass

    fields = [f.name for f in dataclasses.fields(PVGOProblem) if f.name != "loops"]
    if cache.is_file():
        z = np.load(cache, allow_pickle=False)
        return PVGOProblem(**{k: (z[k] if k in z.files else None) for k in fields}), z["t_ns"]
    captured = {}
    original = first_pass.solve

    def capture(problem, cfg, notes):
        captured.setdefault("problem", problem)
        return original(problem, cfg, notes)

    first_pass.solve = capture
    try:
        cfg = load_config(None, {"learning.iterations": 0, "eval.plots": False, "backend.use_covariances": True})
        result = pipeline.run_sequence(seq_path, cfg, cache.with_suffix(".run"))
    finally:
        first_pass.solve = original
    problem = captured["problem"]
    arrays = {k: getattr(problem, k) for k in fields if getattr(problem, k) is not None}
    np.savez(cache, t_ns=result.t_ns, **arrays)
    return problem, result.t_ns


def _denoiser_bias(seq_path: Path) -> np.ndarray:
    """[6] mean correction ([acc, gyro]) the shipped denoiser subtracts over the run's IMU window."""
    import torch

    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence
    from islam_gtsam.learning.checkpoint import load_checkpoint

    seq = open_sequence(seq_path)
    imu = seq.imu.between(int(seq.t_ns[0]) - 500_000_000, int(seq.t_ns[-1]) + 500_000_000)
    p = load_checkpoint(Path(__file__).resolve().parents[1] / "islam_gtsam/checkpoints/imu_denoiser.pt", "imu_denoiser")
    model = ImuDenoiser(**p["model_config"])
    model.load_state_dict(p["state_dict"])
    with torch.no_grad():
        g, a, _ = denoise_sequence(
            model,
            torch.as_tensor(imu.gyro_rad_s, dtype=torch.float32),
            torch.as_tensor(imu.accel_m_s2, dtype=torch.float32),
            200,
            20,
            smooth=True,
        )
    return np.r_[(imu.accel_m_s2 - a.double().numpy()).mean(0), (imu.gyro_rad_s - g.double().numpy()).mean(0)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--cache", type=Path, required=True, help="npz of the PVGO problem (written on the first run)")
    ap.add_argument("--covariances", action="store_true", help="also solve with the preintegration covariances")
    ap.add_argument("--solvers", default="lm", help="comma-separated: lm,isam2,window")
    ap.add_argument("--weights", default="", help="w_vo,w_dv,w_imu_rot,w_tv instead of the preset's")
    ap.add_argument("--prior", default="", help="bias_prior_sigma_gyro,bias_prior_sigma_acc instead of the defaults")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from islam_gtsam.backend.solvers import solve
    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.errors import IslamError
    from islam_gtsam.pipeline import imu_dead_reckoning

    problem, t_ns = _problem(args.sequence, args.cache)
    seq = open_sequence(args.sequence)
    gt = seq.groundtruth_at_frames()
    raw = np.loadtxt(args.sequence / "mav0/state_groundtruth_estimate0/data.csv", delimiter=",", comments="#")
    true_bias = np.r_[raw[:, 14:17].mean(0), raw[:, 11:14].mean(0)]
    den = _denoiser_bias(args.sequence)
    overrides = {}
    if args.weights:
        overrides.update(
            zip(
                ("backend.w_vo", "backend.w_dv", "backend.w_imu_rot", "backend.w_tv"),
                map(float, args.weights.split(",")),
            )
        )
    if args.prior:
        overrides.update(
            zip(("backend.bias_prior_sigma_gyro", "backend.bias_prior_sigma_acc"), map(float, args.prior.split(",")))
        )
    cfg = load_config(None, overrides)
    rows = []
    imu_T = imu_dead_reckoning(problem, cfg)
    variants = [("weights", False)] + ([("covariances", True)] if args.covariances else [])
    for solver in args.solvers.split(","):
        for label, use_cov in variants:
            for mode in ("none", "estimate"):
                bcfg = dataclasses.replace(cfg.backend, imu_bias=mode, solver=solver, use_covariances=use_cov)
                p = problem if use_cov else dataclasses.replace(problem, cov_imu=None)
                try:
                    res = solve(p, bcfg)
                except IslamError as exc:  # reported, not fatal: the table shows which variant failed
                    rows.append(
                        (solver, label, mode, float("nan"), np.full(6, np.nan), f"error: {exc}"[:60], 0.0, float("nan"))
                    )
                    continue
                est = den + (res.bias.mean(0) if res.bias is not None else 0.0)
                imu_ate = (
                    _ate(gt, t_ns, imu_dead_reckoning(_corrected(problem, res.bias), cfg))
                    if res.bias is not None
                    else _ate(gt, t_ns, imu_T)
                )
                rows.append(
                    (solver, label, mode, _ate(gt, t_ns, res.T_world_body), est, res.converged, res.time_s, imu_ate)
                )
    print(f"true bias (render mean) [acc m/s^2 | gyro rad/s]: {np.array2string(true_bias, precision=4)}")
    print(f"denoiser correction alone:                       {np.array2string(den, precision=4)}")
    print(f"IMU-only ATE {_ate(gt, t_ns, imu_T):.3f} m")
    print(
        f"{'solver':7s} {'noise':12s} {'imu_bias':9s} {'PVGO ATE m':>10s} {'IMU ATE m':>10s} {'|b_g err| rad/s':>15s}"
        f" {'|b_a err| m/s^2':>15s}  estimated bias [acc | gyro]{'':14s} conv  time s"
    )
    for solver, label, mode, a, est, conv, t, imu_ate in rows:
        err = est - true_bias
        print(
            f"{solver:7s} {label:12s} {mode:9s} {a:10.4f} {imu_ate:10.3f} {np.linalg.norm(err[3:]):15.5f}"
            f" {np.linalg.norm(err[:3]):15.4f}  {np.array2string(est, precision=4, suppress_small=True):40s}"
            f" {conv!s:5s} {t:6.2f}"
        )


def _corrected(problem, bias: np.ndarray):
    """The problem's IMU deltas corrected to first order by the estimated biases [N, 6] (kernels' model):
    its IMU-only dead reckoning shows what the bias estimate is worth to the IMU alone."""
    from factors import kernels

    corr = np.einsum("kab,kb->ka", problem.bias_jac, bias[:-1])
    dR = problem.dR_imu @ kernels.so3_exp(corr[:, 0:3])
    return dataclasses.replace(
        problem,
        dR_imu=dR,
        dp_imu=problem.dp_imu + corr[:, 3:6],
        dv_imu=problem.dv_imu + corr[:, 6:9],
        R_world_body_dr=None,
    )


def _ate(gt, t_ns, T) -> float:
    """ATE RMSE (m) after SE(3) alignment, as `islam-gtsam run` reports it."""
    from islam_gtsam.evaluation.report import evaluate

    report = evaluate(gt, {"est": (np.asarray(t_ns, dtype=np.int64), T)}, "se3", plots=False)
    return float(report["estimates"]["est"]["ate_m"]["rmse"])


if __name__ == "__main__":
    main()
