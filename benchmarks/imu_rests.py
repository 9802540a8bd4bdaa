"""Where the IMU denoiser's rest detector gives bias evidence, against a render's ground truth.

Per denoiser window (imu_window samples, 1 s at 200 Hz) of a render with ground truth: the true
speed and angular rate (mean over the window), whether the gyro / accelerometer evidence counts
(its information after the window gates, as an equivalent sigma of that window's bias estimate),
and the bias the filter ends up with against the true bias. A window with evidence where the true
speed is over --moving-m-s is a false rest. With --vo RUN_DIR/vo.tum (a run's VO trajectory) the
rests are also vetoed by the VO (ImuFrontend.set_vo_motion), as the pipeline does.

Usage:
    python benchmarks/imu_rests.py RENDER [-c kitti] [--moving-m-s 0.5] [--vo vo.tum] [--rows 40]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from islam_gtsam.config import load_config


def load_tum(path: str) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    d = np.loadtxt(path)
    T = np.tile(np.eye(4), (len(d), 1, 1))
    T[:, :3, 3] = d[:, 1:4]
    T[:, :3, :3] = Rotation.from_quat(d[:, 4:8]).as_matrix()
    return np.round(d[:, 0] * 1e9).astype(np.int64), T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("render")
    ap.add_argument("-c", "--config", default="kitti")
    ap.add_argument("--moving-m-s", type=float, default=0.5, help="true speed above which a rest is false")
    ap.add_argument("--vo", default="", help="a run's vo.tum: veto rests where the VO moves")
    ap.add_argument("--rows", type=int, default=40, help="windows printed (evenly spaced), 0 = all")
    ap.add_argument("-s", "--set", action="append", default=[])
    args = ap.parse_args()

    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.frontend.imu import build_imu_frontend, imu_window
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.learning.checkpoint import denoiser_prior, load_model

    cfg = load_config(args.config, dict(kv.split("=", 1) for kv in args.set))
    seq = open_sequence(Path(args.render), cfg.data)
    prior = denoiser_prior(cfg)
    denoiser, src = load_model(
        "imu_denoiser", cfg.frontend.imu.denoiser_checkpoint, lambda c: ImuDenoiser(**{**prior, **c})
    )
    denoiser.eval()
    fe = build_imu_frontend(cfg, denoiser)
    imu = imu_window(seq)
    if args.vo:
        t_vo, T_vo = load_tum(args.vo)
        T_rel = np.linalg.inv(T_vo[:-1]) @ T_vo[1:]
        fe.set_vo_motion(t_vo, T_rel, np.ones(len(T_rel), bool))
    gyro, acc = fe.raw_tensors(imu)
    with torch.no_grad():
        windows, mask = fe.evidence_windows(imu)
        lam, eta, logits, _ = denoiser.evidence(windows, mask)
        meas = fe.measure(imu, seq.t_ns)
    gt = interpolate_groundtruth(seq.groundtruth, imu.t_ns)
    W = fe.window
    n_win = lam.shape[0]
    s2g, s2a = denoiser.sample_var
    speed = np.linalg.norm(gt.v_world, axis=1) if gt.v_world is not None else np.full(len(gt.t_ns), np.nan)
    R = gt.T_world_body[:, :3, :3]
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    rate = np.concatenate([ang / np.maximum(np.diff(gt.t_ns) * 1e-9, 1e-9), [0.0]])
    bias_hat = meas.bias_hat  # [K, 6] acc, gyro per camera interval
    gt_cam = interpolate_groundtruth(seq.groundtruth, seq.t_ns)
    true_g = 0.5 * (gt_cam.bias_gyro[:-1] + gt_cam.bias_gyro[1:])
    err_g = np.linalg.norm(bias_hat[:, 3:] - true_g, axis=1) if bias_hat is not None else None
    rows = []
    for w in range(n_win):
        sl = slice(w * W, min((w + 1) * W, len(gt.t_ns)))
        if sl.start >= len(gt.t_ns):
            break
        info_g = float(lam[w, 0, 0, 0])
        info_a = float(torch.trace(lam[w, 1]))
        rows.append(
            (
                w,
                float(imu.t_ns[sl.start] - imu.t_ns[0]) * 1e-9,
                float(np.mean(speed[sl])),
                float(np.mean(rate[sl])),
                float(torch.sigmoid(logits[w, :, 0]).mean()),
                info_g,
                info_a,
            )
        )
    rows = np.array(rows)
    moving = rows[:, 2] > args.moving_m_s
    ev_g, ev_a = rows[:, 5] > 0, rows[:, 6] > 0
    print(f"{Path(args.render).name}: {n_win} windows of {W} samples; denoiser {src}; VO veto: {args.vo or 'none'}")
    print(
        f"gyro evidence in {int(ev_g.sum())} windows ({int((ev_g & moving).sum())} while moving > {args.moving_m_s} m/s, "
        f"{int((ev_g & ~moving).sum())} of {int((~moving).sum())} truly slow); accel evidence in {int(ev_a.sum())} "
        f"({int((ev_a & moving).sum())} while moving)"
    )
    if err_g is not None:
        print(
            f"gyro bias error of the filter (|b_hat - b_true|, rad/s): median {np.median(err_g):.5f}, max {err_g.max():.5f};"
            f" with no correction: median {np.median(np.linalg.norm(true_g, axis=1)):.5f}"
        )
    print(
        "| window | t s | true speed m/s | true rate rad/s | mean p(rest, gyro) | gyro evidence sigma rad/s | accel evidence sigma m/s^2 |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    idx = range(len(rows)) if args.rows <= 0 else np.unique(np.linspace(0, len(rows) - 1, args.rows).astype(int))
    idx = sorted(set(idx) | set(np.nonzero(ev_g | ev_a)[0].tolist()))  # every window with evidence
    for i in idx:
        w, t, v, r, p, ig, ia = rows[i]
        sg = f"{1 / np.sqrt(ig):.2e}" if ig > 0 else "-"
        sa = f"{1 / np.sqrt(ia):.2e}" if ia > 0 else "-"
        print(f"| {int(w)} | {t:.1f} | {v:.2f} | {r:.4f} | {p:.2f} | {sg} | {sa} |")


if __name__ == "__main__":
    main()
