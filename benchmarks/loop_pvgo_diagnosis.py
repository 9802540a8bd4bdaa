"""Why does the PVGO get worse with loop edges? Re-solves of a captured run with its loop edges changed.

    python benchmarks/loop_pvgo_diagnosis.py RUN [RUN ...] [--robust dcs] [--scales 10,1000]

RUN is a run folder with problem.npz (benchmarks/fusion_capture.py, `--loops`). Per run:
1. the loop edges against the ground truth: error, and the NEES e^T C^-1 e of each edge under its own
   covariance (chi-square, 6 dof, if the covariance is right: median 5.35, 99 % 16.8);
2. the PVGO re-solved (the run's preset back-end, loop edges as `--robust`, the pipeline's `dcs` by default)
   - without loop edges;
   - with the run's loop edges;
   - with the same edges and covariances but the ground truth's relative pose as the measurement
     ("gt meas"): if this is worse than no loops, the edges are not at fault, the rest of the graph is;
   - with each covariance scaled by `--scales`, and with C_VO's weights (no covariance, as network edges);
   and for each: ATE with SE(3) alignment (the table's figure), with a position + yaw alignment (the four
   directions a visual-inertial estimate cannot observe), without alignment (the estimate starts at the
   true first pose), the SE(3) ATE of the frames no loop edge touches (after the last edge's frame j)
   aligned on their own, the rotation error at the last frame, the error of the mean estimated gyro and accelerometer biases
   (renders of `islam-gtsam synth`, whose true biases are in state_groundtruth_estimate0), and the costs (imu_rot, dv, loop).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fusion_weights as fw

from islam_gtsam.geometry.lie import invert_se3, se3_log, so3_log

log = logging.getLogger("loop_pvgo_diagnosis")


def edge_nees(loops, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per edge (NEES under its covariance, rotation error rad, translation error m) against T_gt [N, 4, 4];
    NEES is NaN for an edge without covariance."""
    nees, rot, trans = [], [], []
    for e in loops:
        d = se3_log(invert_se3(np.asarray(e.T_bi_bj)) @ invert_se3(T_gt[e.i]) @ T_gt[e.j])  # gtsam order
        nees.append(np.nan if e.covariance is None else float(d @ np.linalg.solve(np.asarray(e.covariance), d)))
        rot.append(float(np.linalg.norm(d[:3])))
        trans.append(float(np.linalg.norm(d[3:])))
    return np.array(nees), np.array(rot), np.array(trans)


def _umeyama(A: np.ndarray, B: np.ndarray, yaw_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """R, t with B ~ R A + t (least squares); yaw_only: R a rotation about z."""
    ma, mb = A.mean(0), B.mean(0)
    d = 2 if yaw_only else 3
    H = (A - ma)[:, :d].T @ (B - mb)[:, :d]
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(d)
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = np.eye(3)
    R[:d, :d] = Vt.T @ D @ U.T
    return R, mb - R @ ma


def position_errors(T: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """RMS position errors [m] of T [N, 4, 4] against T_gt under three alignments (see the module doc)."""
    p, g = T[:, :3, 3], T_gt[:, :3, 3]
    out = {}
    for name, yaw in (("se3", False), ("posyaw", True)):
        R, t = _umeyama(p, g, yaw)
        out[name] = float(np.sqrt(np.mean(np.sum((p @ R.T + t - g) ** 2, axis=1))))
    out["none"] = float(np.sqrt(np.mean(np.sum((p - g) ** 2, axis=1))))
    return out


def rotation_error_deg(T: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """[N] angle of R_gt^T R per frame (degrees)."""
    return np.degrees(np.linalg.norm(so3_log(np.einsum("nji,njk->nik", T_gt[:, :3, :3], T[:, :3, :3])), axis=-1))


def true_bias(render: Path) -> np.ndarray | None:
    """[6] mean true bias ([acc, gyro]) of a render of `islam-gtsam synth` (state_groundtruth_estimate0), or None."""
    path = Path(render) / "mav0/state_groundtruth_estimate0/data.csv"
    if not path.is_file():
        return None
    raw = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    if raw.shape[1] < 17:
        return None
    return np.r_[raw[:, 14:17].mean(0), raw[:, 11:14].mean(0)]


def variants(problem, T_gt: np.ndarray, scales: list[float]) -> dict[str, list]:
    loops = list(problem.loops)
    out = {"no loops": [], "loops as measured": loops}
    gt = [dataclasses.replace(e, T_bi_bj=invert_se3(T_gt[e.i]) @ T_gt[e.j]) for e in loops]
    out["gt meas, same cov"] = gt
    for s in scales:
        out[f"cov x{s:g}"] = [
            e if e.covariance is None else dataclasses.replace(e, covariance=np.asarray(e.covariance) * s)
            for e in loops
        ]
    out["C_VO weights"] = [dataclasses.replace(e, covariance=None) for e in loops]
    out["gt meas, C_VO weights"] = [dataclasses.replace(e, covariance=None) for e in gt]
    return out


def study(run: Path, robust: str, scales: list[float]) -> None:
    from islam_gtsam.data.detect import open_sequence

    render, preset = fw.run_info(run)
    T_gt = open_sequence(render).groundtruth_at_frames().T_world_body
    b_true = true_bias(render)
    problem = fw.load_run_problem(run)
    n_pnp = sum(e.covariance is not None for e in problem.loops)
    print(
        f"\n## {run} ({preset}, {problem.num_frames} frames, {len(problem.loops)} loop edges, {n_pnp} with a covariance)"
    )
    if not problem.loops:
        print("no loop edges")
        return
    nees, rot, trans = edge_nees(problem.loops, T_gt)
    ok = np.isfinite(nees)
    if ok.any():
        print(
            f"edges with a covariance: NEES median {np.median(nees[ok]):.2f}, mean {nees[ok].mean():.2f}, max "
            f"{nees[ok].max():.1f}, share over 16.8: {np.mean(nees[ok] > 16.8):.2f} (chi2_6: median 5.35)"
        )
    print(
        f"edge errors: rotation median {np.degrees(np.median(rot)):.3f} max {np.degrees(rot.max()):.3f} deg; "
        f"translation median {np.median(trans):.4f} max {trans.max():.4f} m"
    )
    last = max(e.j for e in problem.loops)
    untouched = slice(last + 1, None) if last + 3 < problem.num_frames else None
    print(
        "\n| loop edges | ATE se3 (m) | ATE pos+yaw (m) | unaligned (m) | se3 of frames > last edge (m) | "
        "rot err last frame (deg) | gyro bias err (rad/s) | acc bias err (m/s^2) | imu_rot | dv | loop |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, loops in variants(problem, T_gt, scales).items():
        res = fw.resolve(dataclasses.replace(problem, loops=loops), {}, preset, robust=robust)
        T = res.T_world_body
        e = position_errors(T, T_gt)
        tail = position_errors(T[untouched], T_gt[untouched])["se3"] if untouched is not None else float("nan")
        r = res.residual_norms
        b = res.absolute_bias()
        b_err = (
            np.full(6, np.nan) if b is None or b_true is None else np.asarray(b).mean(0) - b_true
        )  # [acc, gyro], the mean over the frames
        print(
            f"| {name} | {e['se3']:.4f} | {e['posyaw']:.4f} | {e['none']:.4f} | {tail:.4f} | "
            f"{rotation_error_deg(T, T_gt)[-1]:.2f} | {np.linalg.norm(b_err[3:]):.4f} | {np.linalg.norm(b_err[:3]):.3f} | {r.get('imu_rot', 0):.2f} | {r.get('dv', 0):.2f} | "
            f"{r.get('loop', 0):.2f} |",
            flush=True,
        )
    print(f"(frames > last edge: {last + 1}-{problem.num_frames - 1})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--robust", default="dcs", help="loop.robust of the re-solves (dcs, gnc, kernel)")
    p.add_argument("--scales", default="10,1000", help="comma-separated covariance scales to try")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    scales = [float(s) for s in args.scales.split(",") if s]
    for run in args.runs:
        study(run, args.robust, scales)
    return 0


if __name__ == "__main__":
    sys.exit(main())
