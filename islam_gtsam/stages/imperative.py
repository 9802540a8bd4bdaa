"""Stage learning: cfg.learning.iterations imperative iterations (learning/run.py), then the adapted
networks once more through the front-end (the first pass's cached inputs) and the back-end."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from islam_gtsam.config import Config
from islam_gtsam.frontend.cached import PipelineFrontend
from islam_gtsam.learning.measurements import ProblemExtras, to_problem
from islam_gtsam.learning.run import learn
from islam_gtsam.loop import network_edges
from islam_gtsam.run_state import LEARNING_DIR
from islam_gtsam.stages import first_pass
from islam_gtsam.stages.context import VO_BATCH, Estimates, RunContext


def learning_stage(
    ctx: RunContext, sequence, est: Estimates, T0: np.ndarray, gt, report_before: dict[str, Any] | None
) -> tuple[dict[str, Any], Estimates]:
    """Imperative iterations, then the adapted models once more through the front-end (cached
    inputs) and the back-end. Returns (learning summary, estimates after learning)."""
    ctx.state.stage("learning")
    t0 = time.perf_counter()
    frontend = learning_frontend(est, sequence.t_ns)
    alignment = report_before["alignment"] if report_before else ctx.cfg.eval.ate_alignment
    learning = learn(
        ctx.cfg, frontend, est.problem, gt, sequence.t_ns, ctx.run_dir / LEARNING_DIR, ctx.progress, alignment
    )
    # frames column of the learning stage: frames x iterations
    ctx.timed("learning", len(sequence) * max(1, learning["iterations_this_run"]), t0)
    for kind in ("trainer_checkpoint", "learning_metrics", "learning_plot"):
        if learning["files"].get(kind):
            ctx.state.add_file(kind, Path(learning["files"][kind]))
    problem_after, solved_after = after_learning(frontend, est.problem, ctx.cfg, ctx.notes)
    frontend.inputs.close()  # the cached inputs (a disk cache's files) are not needed any more
    after = Estimates(
        {
            "VO": first_pass.chain_motions(T0, problem_after.T_vo),
            "IMU": first_pass.imu_dead_reckoning(problem_after, ctx.cfg),
            "PVGO": solved_after.T_world_body,
        },
        np.asarray(problem_after.vo_valid, bool),
        problem_after,
        {**solved_after.summary(), "before_learning": est.backend},
    )
    return learning, after


def learning_frontend(est: Estimates, t_ns: np.ndarray) -> PipelineFrontend:
    """The trainer's view of the front-end: the networks over the cached per-pair inputs."""
    base = PipelineFrontend(est.vo, est.vo_inputs, est.imu_frontend, est.imu, t_ns, batch_size=VO_BATCH)
    return network_edges.learning_frontend(base, est.vo, est.problem, est.loop_inputs)


def after_learning(frontend, problem, cfg: Config, notes: list[str]):
    """(PVGOProblem, PVGOResult) of the adapted networks on the same cached inputs (the same
    sanitize + assembly as the first pass and every learning solve)."""
    with torch.no_grad():
        meas = frontend.forward(frozenset())
    # a front-end without bias Jacobians keeps the first pass's (ProblemExtras.bias_jac)
    problem_after = to_problem(meas, ProblemExtras.from_problem(problem), cfg.backend.use_covariances)
    # through first_pass's attribute: a wrapper of first_pass.solve sees this solve too
    return problem_after, first_pass.solve(problem_after, cfg, notes)
