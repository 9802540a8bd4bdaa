"""Imperative learning as a stage of a run: the trainer of the first pass, and its iterations.

`make_trainer` builds the ImperativeTrainer from the first pass's problem (its extras: first state,
gravity, loops, stay fixed) and the frame ground truth; `learn` runs cfg.learning.iterations
imperative iterations (resuming learning_dir/trainer.pt when there) and returns the summary that
metrics.json and report.md carry.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.config import Config
from islam_gtsam.learning.measurements import ProblemExtras
from islam_gtsam.learning.trainer import (
    CHECKPOINT_NAME,
    METRICS_NAME,
    PLOT_NAME,
    GroundTruthPoses,
    ImperativeTrainer,
)


def make_trainer(
    cfg: Config, frontend, problem, gt, t_ns: np.ndarray, learning_dir: Path | None, ate_alignment: str | None = None
) -> ImperativeTrainer:
    """The ImperativeTrainer of a run: the first pass's problem gives the fixed extras (first state,
    gravity, loops); the ATE columns use the frame ground truth `gt` when it covers every frame."""
    gt_poses = None
    if gt is not None and len(gt) == len(t_ns) and np.array_equal(gt.t_ns, t_ns):
        gt_poses = GroundTruthPoses(np.asarray(t_ns, dtype=np.int64), gt.T_world_body)
    return ImperativeTrainer(
        frontend,
        ProblemExtras.from_problem(problem),
        cfg.backend,
        cfg.learning,
        out_dir=learning_dir,
        groundtruth=gt_poses,
        ate_alignment=ate_alignment or cfg.eval.ate_alignment,
    )


def learn(
    cfg: Config,
    frontend,
    problem,
    gt,
    t_ns: np.ndarray,
    learning_dir: Path,
    progress: Callable[[str, int, int], None],
    ate_alignment: str,
) -> dict[str, Any]:
    """cfg.learning.iterations imperative iterations (resuming learning_dir/trainer.pt when there);
    the summary: iterations, where it resumed, U first / last, the files written."""
    trainer = make_trainer(cfg, frontend, problem, gt, t_ns, learning_dir, ate_alignment)
    total, start = cfg.learning.iterations, trainer.iteration
    progress("learning", min(start, total), total)
    rows = trainer.run(
        total, callback=lambda row: progress("learning", row["iteration"] + 1, total), plot=cfg.eval.plots
    )
    files = {
        "trainer_checkpoint": learning_dir / CHECKPOINT_NAME,
        "learning_metrics": learning_dir / METRICS_NAME,
        "learning_plot": learning_dir / PLOT_NAME,
    }
    return {
        "iterations": trainer.iteration,
        "requested": total,
        "resumed_from": start,
        "iterations_this_run": max(0, trainer.iteration - start),
        "status": f"complete ({cfg.learning.gradient}, schedule {cfg.learning.schedule})",
        "U_first": rows[0]["U"] if rows else None,
        "U_last": rows[-1]["U"] if rows else None,
        "files": {k: str(p) for k, p in files.items() if p.is_file()},
    }
