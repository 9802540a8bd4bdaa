"""`islam-gtsam solve-g2o FILE`: optimize a user's g2o pose graph with GTSAM's Levenberg-Marquardt.

2-D (VERTEX_SE2 / EDGE_SE2) and 3-D (VERTEX_SE3:QUAT / EDGE_SE3:QUAT) files are read by
`gtsam.readG2o` (which keeps the file's vertex ids); the first vertex gets a tight prior (the
gauge); the result is the input file with each vertex line replaced by its optimized pose in full
float64 precision (gtsam.writeG2o keeps 6 digits), edges and other lines verbatim. A
3-D file whose edge information is not positive definite (cubicle.g2o as distributed) is named
in a warning: gtsam's noise model then silently differs from the file's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

PRIOR_SIGMA = 1e-6  # of the gauge prior on the first vertex (rad / m): fixes it without measurable cost


@dataclass
class G2oSolution:
    """What a solve did: dimension, sizes, cost 0.5 sum ||r||^2 before and after, LM iterations, time."""

    dim: int
    vertices: int
    edges: int
    cost_initial: float
    cost: float
    iterations: int
    time_s: float
    out_path: Path | None
    warnings: list[str]
    converged: bool = True  # False: LM stopped at max_iterations (the cost may go lower)


def g2o_dimension(path: Path) -> int:
    """2 or 3 from the file's first VERTEX / EDGE tag; IslamError for anything else."""
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            tag = line.split(maxsplit=1)[0] if line.strip() else ""
            if tag in ("VERTEX_SE2", "EDGE_SE2", "VERTEX2", "EDGE2"):
                return 2
            if tag in ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", "VERTEX3", "EDGE3"):
                return 3
    raise IslamError(f"{path}: no VERTEX_SE2 / EDGE_SE2 or VERTEX_SE3:QUAT / EDGE_SE3:QUAT lines; not a g2o pose graph")


def solve_g2o(
    path: str | Path, out_path: str | Path | None = None, max_iterations: int = 100, relative_tolerance: float = 1e-8
) -> G2oSolution:
    """Read, optimize (LM) and (when out_path is given) write a g2o pose graph."""
    import gtsam

    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    if max_iterations < 1:
        raise IslamError(f"--max-iterations must be >= 1, got {max_iterations}")
    dim = g2o_dimension(path)
    warnings: list[str] = []
    if dim == 3:
        from islam_gtsam.data.g2o import non_positive_definite_edges, read_g2o_3d

        try:
            bad = non_positive_definite_edges(read_g2o_3d(path))
        except IslamError:
            bad = np.zeros(0, dtype=np.int64)  # EDGE3 (TORO) files are gtsam's alone to read
        if bad.size:
            warnings.append(
                f"{bad.size} edges have an information matrix that is not positive definite "
                f"(first: edge {int(bad[0])}); gtsam uses a different noise model for them"
            )
    try:
        graph, initial = gtsam.readG2o(str(path), dim == 3)
    except RuntimeError as exc:
        raise IslamError(
            f"{path}: gtsam cannot read it ({str(exc).splitlines()[0] if str(exc) else 'parse error'})"
        ) from None
    if graph.size() == 0 or initial.size() == 0:
        raise IslamError(f"{path}: no edges or no vertices read")
    keys = sorted(int(k) for k in initial.keys())
    first = keys[0]
    prior: gtsam.NonlinearFactor
    if dim == 3:
        prior = gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA))
    else:
        prior = gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA))
    problem = gtsam.NonlinearFactorGraph(graph)
    problem.add(prior)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    params.setRelativeErrorTol(float(relative_tolerance))
    cost_initial = float(problem.error(initial))
    if not np.isfinite(cost_initial):
        raise IslamError(f"{path}: the initial cost is not finite; check the edges' information matrices")
    t0 = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(problem, initial, params)
    result = optimizer.optimize()
    elapsed = time.perf_counter() - t0
    out = None
    if out_path is not None:
        out = write_solution(path, result, Path(out_path), dim)
    iterations = int(optimizer.iterations())
    if iterations >= max_iterations:
        warnings.append(
            f"LM stopped at --max-iterations {max_iterations} before converging; the cost may go lower with more"
        )
    return G2oSolution(
        dim,
        int(initial.size()),
        int(graph.size()),
        cost_initial,
        float(problem.error(result)),
        iterations,
        elapsed,
        out,
        warnings,
        converged=iterations < max_iterations,
    )


def _vertex_line(tag: str, key: int, values, dim: int) -> str:
    """A vertex line of the optimized pose in the file's own vertex format, full float64 precision."""

    def num(x: float) -> str:
        return repr(float(x))

    if dim == 2:
        p = values.atPose2(key)
        return f"{tag} {key} {num(p.x())} {num(p.y())} {num(p.theta())}"
    p = values.atPose3(key)
    t = p.translation()
    if tag == "VERTEX3":  # TORO: x y z roll pitch yaw
        r = p.rotation().rpy()
        return f"VERTEX3 {key} {num(t[0])} {num(t[1])} {num(t[2])} {num(r[0])} {num(r[1])} {num(r[2])}"
    from islam_gtsam.geometry.lie import rotmat_to_quat_xyzw

    q = rotmat_to_quat_xyzw(p.rotation().matrix()[None])[0]
    return f"VERTEX_SE3:QUAT {key} " + " ".join(num(v) for v in (*t, *q))


def write_solution(src: Path, values, out: Path, dim: int) -> Path:
    """The input file with every vertex line replaced by its optimized pose (edges, comments and
    other lines kept verbatim); vertices the file did not list (edge-only files) are appended."""
    from islam_gtsam.io_utils import atomic_open

    vertex_tags = ("VERTEX_SE2", "VERTEX2") if dim == 2 else ("VERTEX_SE3:QUAT", "VERTEX3")
    default_tag = vertex_tags[0]
    written: set[int] = set()
    lines: list[str] = []
    with open(src, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            tokens = line.split()
            if len(tokens) >= 2 and tokens[0] in vertex_tags:
                key = int(tokens[1])
                if values.exists(key):
                    lines.append(_vertex_line(tokens[0], key, values, dim) + "\n")
                    written.add(key)
                    continue
            lines.append(line if line.endswith("\n") else line + "\n")
    missing = sorted(int(k) for k in values.keys() if int(k) not in written)
    lines = [_vertex_line(default_tag, k, values, dim) + "\n" for k in missing] + lines
    with atomic_open(out, "w") as handle:
        handle.writelines(lines)
    return out
