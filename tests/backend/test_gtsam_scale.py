"""KITTI-length PVGO (4000 frames, 50 loop edges) from the real KITTI 00 ground truth.

As a test (slow): the batch LM converges and lands near the truth. As a script it prints the
timings quoted in the report:

    .venv/bin/python -m tests.backend.test_gtsam_scale [--frames 4000] [--loops 50] [--solvers lm,isam2,window]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pytest

from islam_gtsam.config import BackendConfig

KITTI_WEIGHTS = dict(w_vo=1.0, w_dv=0.1, w_imu_rot=10.0, w_tv=0.1)  # DESIGN.md section 2, KITTI


def kitti_problem(frames: int, loops: int, seed: int = 0):
    from islam_gtsam.testing.problems import make_synthetic_problem  # the benchmark generator

    return make_synthetic_problem("kitti", frames, num_loops=loops, seed=seed)


def ate_m(T: np.ndarray, T_true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - T_true[:, :3, 3]) ** 2, axis=1))))


@pytest.mark.slow
@pytest.mark.data
def test_kitti_length_pvgo_with_loops_converges(real_data):
    from islam_gtsam.backend import solve

    real_data("kitti/poses/00.txt")
    synth = kitti_problem(4000, 50)
    assert len(synth.problem.loops) == 50
    cfg = BackendConfig(solver="lm", init="vo", **KITTI_WEIGHTS)
    result = solve(synth.problem, cfg)
    assert result.converged
    assert result.cost < 0.01 * result.cost_initial
    init_ate = ate_m(np.asarray(_vo_chain(synth.problem)), synth.T_world_body)
    assert ate_m(result.T_world_body, synth.T_world_body) < 0.5 * init_ate


def _vo_chain(problem):
    T = [problem.T_world_body0]
    for Tk in problem.T_vo:
        T.append(T[-1] @ Tk)
    return T


def main() -> None:
    from islam_gtsam.backend import solve

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--loops", type=int, default=50)
    parser.add_argument("--solvers", default="lm,isam2,window")
    parser.add_argument("--imu-frame", default="graph", choices=["graph", "dead_reckoning"])
    args = parser.parse_args()
    synth = kitti_problem(args.frames, args.loops)
    print(
        f"KITTI 00 ground truth, {args.frames} frames, {len(synth.problem.loops)} loop edges, "
        f"imu_frame={args.imu_frame}"
    )
    print(
        f"{'solver':8s} {'cost0':>10s} {'cost':>12s} {'iters':>6s} {'conv':>5s} {'ATE m':>7s} "
        f"{'wall s':>7s} {'cpu s':>7s}  extra"
    )
    for solver in args.solvers.split(","):
        cfg = BackendConfig(solver=solver, init="vo", imu_frame=args.imu_frame, **KITTI_WEIGHTS)
        cpu = time.process_time()
        r = solve(synth.problem, cfg)
        cpu = time.process_time() - cpu
        extra = ""
        if solver == "isam2":
            lat = r.info["update_latency_s"]
            extra = (
                f"update latency median {1e3 * np.median(lat):.2f} ms, p90 {1e3 * np.percentile(lat, 90):.1f} ms,"
                f" max {1e3 * lat.max():.0f} ms"
            )
        elif solver == "lm":
            extra = (
                f"linearize {r.info['linearize_s']:.2f} s, linear solves {r.info['linear_solve_s']:.2f} s,"
                f" cost evaluations {r.info['error_eval_s']:.2f} s"
            )
        print(
            f"{solver:8s} {r.cost_initial:10.4g} {r.cost:12.6g} {r.iterations:6d} {r.converged!s:>5s} "
            f"{ate_m(r.T_world_body, synth.T_world_body):7.3f} {r.time_s:7.2f} {cpu:7.2f}  {extra}",
            flush=True,
        )


if __name__ == "__main__":
    main()
