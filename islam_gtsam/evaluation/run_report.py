"""What a run folder reports: the evaluation of its estimates, metrics.json and report.md.

`evaluate_estimates` evaluates the VO / IMU / PVGO trajectories of one pass against the ground
truth (falling back to unaligned ATE where an estimate is degenerate for the configured alignment),
`metrics_json` gathers evaluation, solve summary, learning and stage speeds, `format_report`
writes report.md from a pipeline RunResult (read by attribute; this layer does not import the
pipeline).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation.report import evaluate_with_config, format_loop_section, significant
from islam_gtsam.io_utils import provenance

ESTIMATES = ("VO", "IMU", "PVGO")
SYSTEM_STAGES = ("read", "vo", "imu", "loops", "backend")  # of the system frames/s (stages.outputs)


def evaluate_estimates(
    gt: Any,
    t_ns: np.ndarray,
    trajectories: Mapping[str, np.ndarray],
    eval_cfg: Any,
    out_dir: Any,
    note: Callable[[str], None],
    title: str | None = None,
    up_axis: int | None = None,
) -> dict[str, Any]:
    """The evaluation report of the estimates (name -> T_world_body [N, 4, 4] at t_ns); the plots
    titled `title` (the sequence's name), drawn in the plane orthogonal to up_axis (gravity's).

    An estimate the configured alignment cannot handle (an untrained VO standing still is
    degenerate for Umeyama) makes the whole table unaligned, noted: every estimate starts at the
    first ground-truth pose, so unaligned ATE still compares them like with like.
    """
    estimates = {name: (t_ns, T) for name, T in trajectories.items()}
    try:
        return evaluate_with_config(gt, estimates, eval_cfg, out_dir, title=title, up_axis=up_axis)
    except IslamError as exc:
        if eval_cfg.ate_alignment == "none":
            raise
        note(f"evaluation with {eval_cfg.ate_alignment} alignment failed ({exc}); ATE figures are unaligned")
        return evaluate_with_config(
            gt, estimates, dataclasses.replace(eval_cfg, ate_alignment="none"), out_dir, title=title, up_axis=up_axis
        )


def ate_rmse(report: dict[str, Any] | None) -> dict[str, float]:
    """name -> ATE RMSE (m) of an evaluation report ({} without one)."""
    if not report:
        return {}
    return {name: float(m["ate_m"]["rmse"]) for name, m in report["estimates"].items()}


def metrics_json(report, report_before, backend_summary, speed, fps_system, learning, sequence, notes) -> dict:
    """metrics.json of a run: the evaluation (after learning), before/after ATE, solve, learning, speeds."""
    out: dict[str, Any] = dict(report) if report else {"estimates": {}, "note": "no ground truth: nothing evaluated"}
    out.pop("files", None)
    out["ate_rmse_m"] = ate_rmse(report)
    out["ate_rmse_before_learning_m"] = ate_rmse(report_before)
    out["sequence"] = {
        "name": sequence.name,
        "format": sequence.format,
        "root": sequence.root,
        "num_frames": len(sequence),
        "duration_s": sequence.duration_s,
    }
    out["backend"] = backend_summary
    out["learning"] = learning
    out["speed"] = {"stages": speed, "system_fps": fps_system}
    out["notes"] = list(notes)
    out["provenance"] = provenance()
    return out


def format_ate_table(ate_before_m: dict[str, float], ate_after_m: dict[str, float], learned: bool = True) -> str:
    """Markdown before/after table of the ATE RMSE of each estimate (4 significant digits: a
    sub-millimetre ATE keeps its digits); without learning (learned False) one column, as there is
    no before and after."""
    if not learned:
        lines = ["| estimate | ATE [m] |", "|---|---:|"]
        lines += [f"| {name} | {significant(ate_after_m[name])} |" for name in ESTIMATES if name in ate_after_m]
        return "\n".join(lines)
    lines = ["| estimate | ATE before [m] | ATE after [m] | change |", "|---|---:|---:|---:|"]
    for name in ESTIMATES:
        if name not in ate_after_m:
            continue
        before, after = ate_before_m.get(name, float("nan")), ate_after_m[name]
        change = f"{100.0 * (after - before) / before:+.1f} %" if before > 0 else "-"
        lines.append(f"| {name} | {significant(before)} | {significant(after)} | {change} |")
    return "\n".join(lines)


def format_report(
    result: Any,
    cfg: Any,
    models: Any,
    torch_threads: int,
    learning_dir: str = "learning",
    loops_file: str = "loops.json",
) -> str:
    """report.md: what ran, the before/after table, frames/s of each stage, provenance.

    result: a pipeline RunResult; models: its learning.checkpoint.Models (the weights' sources).
    """
    lines = _header_lines(result, cfg, models) + _accuracy_lines(result)
    if result.backend:
        b = result.backend
        lines += [
            f"Back-end `{b['solver']}`: cost {b['cost_initial']:.4g} -> {b['cost']:.4g} in "
            f"{b['iterations']} iterations, converged: {b['converged']}.",
            "",
        ]
    lines += _speed_lines(result, torch_threads)
    if result.learning.get("files"):
        lines += _learning_lines(result.learning, learning_dir)
    if result.loops is not None:
        lines += format_loop_section(result.loops, loops_file)
    if result.notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in result.notes] + [""]
    return "\n".join(lines)


def _header_lines(result: Any, cfg: Any, models: Any) -> list[str]:
    """report.md's title and what ran: sequence, preset, solver, networks, provenance."""
    prov = provenance()
    return [
        f"# islam-gtsam run: {result.sequence_name}",
        "",
        f"- sequence: `{result.sequence_name}` ({result.sequence_format}), {result.num_frames} frames",
        f"- preset: `{cfg.preset}`; backend {cfg.backend.backend} / solver {cfg.backend.solver}; "
        f"imperative iterations: {result.learning.get('iterations', 0)} ({result.learning.get('status', '')})",
        f"- pose network: {models.posenet_source}; IMU denoiser: {models.denoiser_source}",
        f"- package {prov['package_version']}, git {prov['git_revision']}",
        "",
    ]


def _accuracy_lines(result: Any) -> list[str]:
    """The ATE RMSE table before / after learning (or why there is none) and the plots written."""
    learned = int(result.learning.get("iterations", 0) or 0) > 0
    if result.ate_m:
        lines = [
            f"## Accuracy (ATE RMSE, {result.ate_alignment} alignment)",
            "",
            format_ate_table(result.ate_before_m, result.ate_m, learned),
            "",
        ]
    else:
        lines = ["## Accuracy", "", "No ground truth: nothing evaluated (give one with `-g FILE`).", ""]
    plots = [
        f"`{name}`"
        for name in ("trajectories.png", "trajectories_3d.png", "ate_over_time.png")
        if any(Path(p).name == name for p in (result.files or {}).values())
    ]
    if plots:
        lines += [f"Plots: {', '.join(plots)}.", ""]
    return lines


def _speed_lines(result: Any, torch_threads: int) -> list[str]:
    """The frames/s table: one row per stage and part, and the system's (SYSTEM_STAGES)."""
    lines = ["## Speed", "", "| stage | frames | seconds | frames/s |", "|---|---:|---:|---:|"]
    for name, t in result.timings.items():
        label = f"{name} (overlapping)" if name.startswith("vo: ") else name
        lines.append(f"| {label} | {t.frames} | {t.seconds:.3f} | {t.fps:.1f} |")
    system = " + ".join(s for s in SYSTEM_STAGES if s in result.timings)
    return lines + [
        f"| **system** ({system}) | {result.num_frames} | "
        f"{result.num_frames / result.fps_system:.3f} | {result.fps_system:.1f} |",
        "",
        f"Timings are wall-clock on this machine (torch threads: {torch_threads}); shared machines make them noisy. "
        "The learning row counts frames x imperative iterations. The 'vo:' rows are parts of the vo stage "
        "that run at the same time in its threads (flow beside disparity, the pose net beside the next "
        "batch), so they add up to more than the vo row.",
        "",
    ]


def _learning_lines(learning: dict[str, Any], learning_dir: str) -> list[str]:
    """The imperative learning summary: iterations, U first -> last, where the curves are."""
    return [
        "## Imperative learning",
        "",
        f"{learning['iterations']} iterations ({learning.get('resumed_from', 0)} resumed); "
        f"U {_fmt(learning.get('U_first'))} -> {_fmt(learning.get('U_last'))} (first and last iteration); "
        f"per-iteration figures in `{learning_dir}/metrics.csv`, curves in `{learning_dir}/learning.png`.",
        "",
    ]


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"
