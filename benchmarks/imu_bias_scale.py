"""Batch-solver time with and without IMU bias states on a long synthetic flight (KITTI length by default).

    python benchmarks/imu_bias_scale.py --seconds 227 --solvers lm

The flight, its biased IMU and noisy VO come from tests/backend/test_bias_backend.py (biased_flight);
the paper's weights (no covariances), init 'vo'. Prints wall time, iterations, convergence per variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=227.0, help="flight length; 20 frames/s (227 s = 4541 frames)")
    ap.add_argument("--solvers", default="lm", help="comma-separated: lm,isam2,window")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from islam_gtsam.backend.solvers import solve
    from islam_gtsam.config import BackendConfig
    from tests.backend.test_bias_backend import biased_flight

    problem, _ = biased_flight(seconds=args.seconds, vo_noise=1e-3)
    problem = dataclasses.replace(problem, cov_imu=None, cov_vo=None)
    print(f"{problem.num_frames} frames")
    print(f"{'solver':7s} {'imu_bias':9s} {'wall s':>8s} {'iterations':>10s} converged")
    for solver in args.solvers.split(","):
        for mode in ("none", "estimate"):
            t = time.perf_counter()
            res = solve(problem, BackendConfig(init="vo", solver=solver, imu_bias=mode))
            print(f"{solver:7s} {mode:9s} {time.perf_counter() - t:8.2f} {res.iterations:10d} {res.converged}")


if __name__ == "__main__":
    main()
