"""Per-call cost of each PVGO factor: graph.linearize / graph.error on N factors, divided by N.

The factors sit on a Values of a whole N-frame PVGO (so the cost of a callback that grows with
the Values shows). Timings are process CPU time (time.process_time, robust to other processes
on a shared machine), best of `repeats`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import gtsam
import numpy as np

from factors import noise, pvgo
from factors.pvgo import B, V, X

G = np.array([0.0, 0.0, -9.81])


def _values(n: int, rng: np.random.Generator) -> gtsam.Values:
    values = gtsam.Values()
    for k in range(n + 1):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 5, 3)))
        values.insert(V(k), rng.normal(0, 1, 3))
        values.insert(B(k), gtsam.imuBias.ConstantBias(rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3)))
    return values


def factor_makers() -> dict[str, Callable[[int], gtsam.NonlinearFactor]]:
    """name -> (pair k -> factor of pair k), every factor the PVGO graph uses."""
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.0]
    dR = np.eye(3)
    d3 = np.array([0.1, 0.2, 0.3])
    iso6, iso3, rot = noise.isotropic(4.0, 6), noise.isotropic(0.1, 3), noise.rotation_only_pose3(2.0)
    J = np.eye(9, 6) * -0.1  # bias Jacobians [9, 6]
    walk = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
    return {
        "vo BetweenFactorPose3 (built-in)": lambda k: pvgo.vo_factor(k, k + 1, T, iso6),
        "imu_rot BetweenFactorPose3 rotation-only (built-in)": lambda k: pvgo.imu_rot_factor(k, dR, rot),
        "dv dead_reckoning BetweenFactorPoint3 (built-in)": lambda k: pvgo.dv_dead_reckoning_factor(k, d3, iso3),
        "tv dead_reckoning (CustomFactor)": lambda k: pvgo.tv_dead_reckoning_factor(k, 0.1, d3, iso3),
        "tv graph (CustomFactor)": lambda k: pvgo.tv_graph_factor(k, 0.1, d3, G, iso3),
        "dv graph (CustomFactor)": lambda k: pvgo.dv_graph_factor(k, 0.1, d3, G, iso3),
        "imu_rot + bias (CustomFactor)": lambda k: pvgo.imu_rot_bias_factor(k, dR, J, iso3),
        "tv graph + bias (CustomFactor)": lambda k: pvgo.tv_factor(k, 0.1, d3, G, iso3, None, J),
        "dv graph + bias (CustomFactor)": lambda k: pvgo.dv_factor(k, 0.1, d3, G, iso3, None, J),
        "bias random walk BetweenFactorConstantBias (built-in)": lambda k: pvgo.bias_between_factor(k, walk),
    }


def _best(fn: Callable[[], object], repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def factor_costs(num_factors: int = 2000, repeats: int = 3, seed: int = 0) -> dict[str, tuple[float, float]]:
    """name -> (linearize us per factor, error us per factor)."""
    values = _values(num_factors, np.random.default_rng(seed))
    out = {}
    for name, make in factor_makers().items():
        graph = gtsam.NonlinearFactorGraph()
        for k in range(num_factors):
            graph.add(make(k))
        graph.linearize(values)  # warm up
        lin = _best(lambda: graph.linearize(values), repeats)
        err = _best(lambda: graph.error(values), repeats)
        out[name] = (1e6 * lin / num_factors, 1e6 * err / num_factors)
    return out


def format_costs(costs: dict[str, tuple[float, float]]) -> str:
    """A plain-text table of factor_costs()."""
    lines = [f"{'factor':55s} {'linearize us':>13s} {'error us':>10s}"]
    lines += [f"{name:55s} {lin:13.2f} {err:10.2f}" for name, (lin, err) in costs.items()]
    return "\n".join(lines)
