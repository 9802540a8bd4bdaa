"""How honest is the loop checks' odometry drift model, and what does its gate make of a run's candidates?

    python benchmarks/loop_odometry_nees.py RUN [RUN ...] [--set loop.KEY=VALUE ...] [-v]

RUN is a run folder of `benchmarks/fusion.py` (config.yaml, problem.npz, groundtruth.tum, loops.json).
Per run, with this checkout's odometry (loop/odometry.py loop_odometry: the VO, or the gyro's rotation
with loop.odometry_rotation gyro):
- the NEES of the odometry's own error against the ground truth, r^T Sigma_O^-1 r with
  r = Log(T_true^-1 O), over 3000 random segments of 50 frames or more (p50, p99; chi^2_6 has p50 5.3
  and the gate's p99 16.8): a model whose NEES is far above that rejects true revisits;
- the gate's verdict (d^2 > 16.8) on the run's recorded candidates that reached the odometry check
  (their T_bi_bj in loops.json, right and wrong against the truth, an edge covariance of 0.3 deg /
  3 cm), next to the accepted ones of the run. It is the odometry gate alone: the temporal, per-query
  and PCM checks that follow are not re-run here (benchmarks/loop_resolve.py runs the whole stage).
-v lists each accepted wrong edge with the odometry's own drift there and d^2 now / as recorded.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from islam_gtsam.config import load_config
from islam_gtsam.geometry.lie import invert_se3, quat_xyzw_to_rotmat, so3_log
from islam_gtsam.loop.consistency import _mahalanobis2, _residual, chi2_quantile, odometry_distances
from islam_gtsam.loop.odometry import loop_odometry


def read_tum(path: Path) -> np.ndarray:
    a = np.loadtxt(path)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_rotmat(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4]
    return T


def one(run: Path, overrides: dict, verbose: bool) -> str:
    cfg = load_config(run / "config.yaml", overrides)
    p = np.load(run / "problem.npz")
    gt = read_tum(run / "groundtruth.tum")
    imu = p["dR_imu"] if "dR_imu" in p.files else None
    odo = loop_odometry(
        p["T_vo"], p["vo_valid"], cfg.loop, p["dt_s"], imu, p["imu_valid"], cfg.frontend.imu.gyro_noise_density
    )
    gate = chi2_quantile(cfg.loop.consistency_probability)
    n = len(odo)
    rng = np.random.default_rng(0)
    a = rng.integers(0, max(1, n - 60), 3000)
    b = np.minimum(n - 1, a + rng.integers(50, max(51, n), 3000))
    keep = b - a >= 50
    a, b = a[keep], b[keep]
    seg = odo.segment(a, b)
    nees = _mahalanobis2(_residual(invert_se3(invert_se3(gt[a]) @ gt[b]) @ seg.T_a_b), seg.cov)
    rec = json.loads((run / "loops.json").read_text())
    thr = 0.5 if "kitti" in run.name else 0.2
    C = [c for c in rec["candidates"] if c["T_bi_bj"] is not None and c["odometry_d2"] is not None]
    out = f"| {run.name} | {np.median(nees):.2f} | {np.percentile(nees, 99):.1f} |"
    if not C:
        return out + " - | - |"
    i = np.array([c["i"] for c in C])
    j = np.array([c["j"] for c in C])
    Z = np.stack([np.asarray(c["T_bi_bj"]).reshape(4, 4) for c in C])
    E = invert_se3(invert_se3(gt[i]) @ gt[j]) @ Z
    wrong = (np.degrees(np.linalg.norm(so3_log(E[:, :3, :3]), axis=1)) > 2) | (
        np.linalg.norm(E[:, :3, 3], axis=1) > thr
    )
    acc = np.array([c["rejected_by"] in ("", "dcs", "gnc") for c in C])
    cov = np.tile(np.diag([np.radians(0.3) ** 2] * 3 + [0.03**2] * 3), (len(C), 1, 1))
    d2 = odometry_distances(i, j, Z, cov, odo)
    ra, wa = ~wrong & acc, wrong & acc
    out += (
        f" {np.sum(ra & (d2 > gate))} of {ra.sum()} | {np.sum(wa & (d2 > gate))} of {wa.sum()} |"
        f" {np.sum(wrong & (d2 > gate))} of {wrong.sum()} |"
    )
    if verbose:
        segs = odo.segment(i, j)
        D = invert_se3(invert_se3(gt[i]) @ gt[j]) @ segs.T_a_b
        for k in np.flatnonzero(wa):
            out += (
                f"\n    wrong accepted ({i[k]}, {j[k]}): odometry drift there "
                f"{np.degrees(np.linalg.norm(so3_log(D[k, :3, :3]))):.1f} deg / {np.linalg.norm(D[k, :3, 3]):.2f} m, "
                f"d2 {d2[k]:.1f} (recorded {C[k]['odometry_d2']:.1f})"
            )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--set", dest="sets", action="append", default=[], help="KEY=VALUE (repeatable)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in args.sets)}
    print(
        "| run | odometry NEES p50 | p99 | right accepted edges the gate rejects | wrong accepted it rejects | "
        "wrong candidates it rejects |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for run in args.runs:
        print(one(run, overrides, args.verbose), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
