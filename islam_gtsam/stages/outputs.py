"""Stage eval and what a run leaves in its folder beside the trajectories: the networks of the run,
the evaluation before / after learning in one alignment, metrics.json, report.md, and the RunResult."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from islam_gtsam.config import Config
from islam_gtsam.evaluation.report import plot_estimates
from islam_gtsam.evaluation.run_report import SYSTEM_STAGES, ate_rmse, evaluate_estimates, metrics_json
from islam_gtsam.evaluation.run_report import format_report as _format_report
from islam_gtsam.io_utils import write_json_atomic, write_text_atomic
from islam_gtsam.learning.checkpoint import Models, save_model
from islam_gtsam.run_state import (
    CHECKPOINT_DIR,
    LEARNING_DIR,
    LOOPS_FILE,
    METRICS_FILE,
    REPORT_FILE,
    RunResult,
    StageTiming,
)
from islam_gtsam.stages.context import Estimates, RunContext


def evaluate(
    ctx: RunContext,
    gt,
    t_ns: np.ndarray,
    trajectories: dict[str, np.ndarray],
    out_dir: Path | None,
    stage: str,
    alignment: Literal["se3", "sim3", "none"] | None = None,
) -> dict[str, Any] | None:
    """The evaluation report of the estimates (evaluation/run_report.py), timed; None without ground truth."""
    if gt is None:
        return None
    t0 = time.perf_counter()
    ctx.progress("eval", 0, 1)
    eval_cfg = dataclasses.replace(ctx.cfg.eval, ate_alignment=alignment or ctx.cfg.eval.ate_alignment)
    report = evaluate_estimates(gt, t_ns, trajectories, eval_cfg, out_dir, ctx.note, **ctx.plot)
    ctx.progress("eval", 1, 1)
    ctx.timed(stage, len(t_ns), t0)
    return report


def final_evaluation(
    ctx: RunContext,
    gt,
    t_ns: np.ndarray,
    est: Estimates,
    before: Estimates,
    report_before: dict[str, Any] | None,
    files: dict[str, str],
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """Stage eval of the final estimates, with the plots (of the estimates alone without ground truth),
    and the before-learning report in the same alignment (one table, one alignment).
    Returns (report, report_before); both None without ground truth."""
    ctx.state.stage("eval")
    out_dir = ctx.run_dir
    alignment = report_before["alignment"] if report_before else None
    report = evaluate(ctx, gt, t_ns, est.trajectories, out_dir, "eval", alignment=alignment)
    if report is None and ctx.cfg.eval.plots:  # no ground truth: the estimates alone
        report_files = plot_estimates(out_dir, est.trajectories, **ctx.plot)
        for kind, path in report_files.items():
            ctx.state.add_file(kind, Path(path))
        files.update(report_files)
    if report_before is None:
        report_before = report
    elif report and report["alignment"] != report_before["alignment"]:  # one table, one alignment
        report_before = evaluate(ctx, gt, t_ns, before.trajectories, None, "eval_before", alignment=report["alignment"])
    return report, report_before


def save_models(ctx: RunContext, models: Models, learning: dict[str, Any]) -> None:
    """checkpoints/posenet.pt and imu_denoiser.pt: the networks of this run (adapted when learning ran)."""
    for kind, module, source in (
        ("posenet", models.posenet, models.posenet_source),
        ("imu_denoiser", models.denoiser, models.denoiser_source),
    ):
        if module is not None:
            path = save_model(ctx.run_dir / CHECKPOINT_DIR, kind, module, source, learning)
            ctx.state.add_file(f"checkpoint_{kind}", path)


def finish(
    ctx: RunContext, sequence, models: Models, est: Estimates, learning, report, report_before, files
) -> RunResult:
    """metrics.json and report.md; the RunResult."""
    N, out_dir = len(sequence), ctx.run_dir
    fps_system = system_fps(ctx.timings, N)
    metrics = metrics_json(report, report_before, est.backend, _speed(ctx), fps_system, learning, sequence, ctx.notes)
    metrics["frontend"] = {"pairs": int(est.vo_valid.size), "vo_valid_pairs": int(est.vo_valid.sum())}
    files["metrics"] = str(write_json_atomic(out_dir / METRICS_FILE, metrics))
    ctx.state.add_file("metrics", out_dir / METRICS_FILE)
    for kind in ("trajectories", "trajectories_3d", "ate_over_time"):
        if report and kind in report.get("files", {}):
            files[kind] = report["files"][kind]
            ctx.state.add_file(kind, Path(report["files"][kind]))
    result = RunResult(
        out_dir=out_dir,
        status="complete",
        sequence_name=sequence.name,
        sequence_format=sequence.format,
        num_frames=N,
        t_ns=sequence.t_ns,
        trajectories=est.trajectories,
        ate_m=ate_rmse(report),
        ate_before_m=ate_rmse(report_before),
        timings=ctx.timings,
        fps_system=fps_system,
        backend=est.backend,
        learning=learning,
        notes=ctx.notes,
        files=files,
        ate_alignment=report["alignment"] if report else "",
        loops=ctx.loops.summary() if ctx.loops is not None else None,
    )
    result.files["report"] = str(write_text_atomic(out_dir / REPORT_FILE, format_report(result, ctx.cfg, models)))
    ctx.state.add_file("report", out_dir / REPORT_FILE)
    return result


def _speed(ctx: RunContext) -> dict[str, dict[str, float]]:
    """Stage name -> seconds, frames, frames/s (and thread CPU ms per frame pair where measured)."""
    speed = {name: {"seconds": t.seconds, "frames": t.frames, "fps": t.fps} for name, t in ctx.timings.items()}
    for name, cpu_ms in ctx.cpu_ms_per_pair.items():
        speed[name]["cpu_ms_per_pair"] = cpu_ms
    return speed


def system_fps(timings: dict[str, StageTiming], num_frames: int) -> float:
    """Frames per second of the system stages (evaluation.run_report.SYSTEM_STAGES) together."""
    seconds = sum(timings[s].seconds for s in SYSTEM_STAGES if s in timings)
    return num_frames / seconds if seconds > 0 else float("inf")


def format_report(result: RunResult, cfg: Config, models: Models) -> str:
    """report.md of a run (evaluation/run_report.py)."""
    return _format_report(result, cfg, models, torch.get_num_threads(), LEARNING_DIR, LOOPS_FILE)
