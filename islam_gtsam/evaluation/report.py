"""`evaluate`: every metric of several estimates against one ground truth; table, JSON, plots.

The pipeline calls `evaluate(gt, {"VO": ..., "IMU": ..., "PVGO": ...}, alignment)`; the CLI's
`islam-gtsam eval` calls it on files. Each estimate is associated with the ground truth on its
own (so estimates of different lengths or rates can be compared), aligned with the requested
method, and measured with ATE (evo APE), RPE (evo RPE), KITTI drift and TartanAir RME.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.data.trajectory_io import Trajectory, read_trajectory
from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation.kitti_drift import KITTI_LENGTHS_M, KITTI_STEP_FRAMES, kitti_drift
from islam_gtsam.evaluation.metrics import (
    ALIGNMENTS,
    Alignment,
    AssociatedPair,
    align,
    as_trajectory,
    associate,
    ate,
    ate_rotation_deg,
    path_length_m,
    rpe,
)
from islam_gtsam.evaluation.plots import plot_errors_over_time, plot_trajectories, plot_trajectories_3d
from islam_gtsam.evaluation.rme import relative_motion_error
from islam_gtsam.io_utils import provenance, write_json_atomic

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.json"
TRAJECTORY_PLOT = "trajectories.png"
TRAJECTORY_3D_PLOT = "trajectories_3d.png"
ATE_PLOT = "ate_over_time.png"
EVAL_OUTPUTS = (METRICS_FILE, TRAJECTORY_PLOT, TRAJECTORY_3D_PLOT, ATE_PLOT)  # what `eval -o` may write


@dataclass(frozen=True)
class EstimateResult:
    """One estimate's evaluation: the matched poses, the aligned estimate and its metrics."""

    name: str
    pair: AssociatedPair
    T_est_aligned: np.ndarray
    alignment: Alignment
    ate_errors_m: np.ndarray
    metrics: dict[str, Any]


def evaluate_estimate(
    gt: Trajectory,
    est: Trajectory,
    alignment: str = "se3",
    *,
    max_diff_s: float = 0.01,
    offset_s: float = 0.0,
    rpe_delta_frames: int = 1,
    kitti_lengths_m=KITTI_LENGTHS_M,
    kitti_step_frames: int = KITTI_STEP_FRAMES,
    rme_scale_align: bool = True,
) -> EstimateResult:
    """Associate, align and measure one estimate against the ground truth."""
    pair = associate(gt, est, max_diff_s=max_diff_s, offset_s=offset_s)
    T_aligned, transform = align(pair, alignment)
    ate_stats, ate_errors = ate(pair.T_gt, T_aligned)
    metrics: dict[str, Any] = {
        "num_poses": pair.num_est,
        "num_matched": len(pair),
        "association": pair.method,
        "path_length_m": path_length_m(T_aligned),
        "alignment": transform.to_dict(),
        "ate_m": ate_stats,
        "ate_rotation_deg": ate_rotation_deg(pair.T_gt, T_aligned),
        "rpe": rpe(pair.T_gt, T_aligned, rpe_delta_frames) if len(pair) > rpe_delta_frames else None,
        "kitti_drift": kitti_drift(pair.T_gt, T_aligned, kitti_lengths_m, kitti_step_frames),
        "rme": relative_motion_error(pair.T_gt, T_aligned, scale_align=rme_scale_align),
    }
    if len(pair) < pair.num_est:
        log.info("%s: %d of %d poses matched the ground truth", est.name, len(pair), pair.num_est)
    return EstimateResult(est.name, pair, T_aligned, transform, ate_errors, metrics)


def evaluate(
    gt: Any,
    est_dict: Mapping[str, Any],
    alignment: str = "se3",
    *,
    out_dir: str | os.PathLike | None = None,
    plots: bool = True,
    plot_plane: str = "auto",
    max_diff_s: float = 0.01,
    offset_s: float = 0.0,
    rpe_delta_frames: int = 1,
    rme_scale_align: bool = True,
    title: str | None = None,
    up_axis: int | None = None,
) -> dict[str, Any]:
    """Evaluate several estimates against one ground truth.

    Args:
        gt: Trajectory, GroundTruth, (t_ns, T) or poses [N, 4, 4].
        est_dict: name -> estimate of the same kinds.
        alignment: 'se3' (default), 'sim3' or 'none'.
        out_dir: when given, metrics.json and the PNG plots are written there (atomically).
        title: what the plots are of (e.g. the sequence name; default the ground truth's name).
        up_axis: the world axis along gravity, when known: the top view is the plane orthogonal to it.
    Returns:
        The metrics as a JSON-ready dict: {'alignment', 'ground_truth', 'estimates': {name: ...}}.
    """
    if alignment not in ALIGNMENTS:
        raise IslamError(f"unknown alignment '{alignment}'; use one of {', '.join(ALIGNMENTS)}")
    if not est_dict:
        raise IslamError("nothing to evaluate: give at least one estimated trajectory")
    gt_traj = as_trajectory(gt, "ground truth")
    results = {
        name: evaluate_estimate(
            gt_traj,
            as_trajectory(est, name),
            alignment,
            max_diff_s=max_diff_s,
            offset_s=offset_s,
            rpe_delta_frames=rpe_delta_frames,
            rme_scale_align=rme_scale_align,
        )
        for name, est in est_dict.items()
    }
    report: dict[str, Any] = {
        "alignment": alignment,
        "max_diff_s": max_diff_s,
        "ground_truth": {
            "name": gt_traj.name,
            "num_poses": len(gt_traj),
            "has_timestamps": gt_traj.t_ns is not None,
            "path_length_m": path_length_m(gt_traj.T_world_body),
        },
        "estimates": {name: result.metrics for name, result in results.items()},
    }
    if out_dir is not None:
        report["files"] = write_outputs(
            out_dir, report, gt_traj, results, plots=plots, plot_plane=plot_plane, title=title, up_axis=up_axis
        )
    return report


def write_outputs(
    out_dir: str | os.PathLike,
    report: dict[str, Any],
    gt: Trajectory,
    results: Mapping[str, EstimateResult],
    plots: bool = True,
    plot_plane: str = "auto",
    title: str | None = None,
    up_axis: int | None = None,
) -> dict[str, str]:
    """Write metrics.json (with provenance) and, if asked, the three plots into out_dir."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise IslamError(f"output path {out_dir} exists and is not a folder; give a folder for --out")
    files: dict[str, str] = {}
    if plots:
        title = f"{title or gt.name} ({report['alignment']} alignment)"
        xyz_est = {name: r.T_est_aligned[:, :3, 3] for name, r in results.items()}
        xyz_gt = gt.T_world_body[:, :3, 3]
        files["trajectories"] = str(
            plot_trajectories(
                out_dir / TRAJECTORY_PLOT, xyz_gt, xyz_est, plane=plot_plane, title=title, up_axis=up_axis
            )
        )
        files["trajectories_3d"] = str(plot_trajectories_3d(out_dir / TRAJECTORY_3D_PLOT, xyz_gt, xyz_est, title=title))
        series = {name: (r.pair.t_ns, r.ate_errors_m) for name, r in results.items()}
        files["ate_over_time"] = str(plot_errors_over_time(out_dir / ATE_PLOT, series, title=f"ATE: {title}"))
    files["metrics"] = str(out_dir / METRICS_FILE)
    write_json_atomic(out_dir / METRICS_FILE, {**report, "files": files, "provenance": provenance()})
    return files


def _cell(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _metres(value: Any) -> str:
    """A length with 4 significant digits (0.000878 m stays 0.000878, not 0.001)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return significant(float(value))


def significant(value: float, digits: int = 4) -> str:
    """value with `digits` significant digits, trailing zeros kept (0.3740, 0.000878, 1303)."""
    return f"{value:#.{digits}g}".rstrip(".")


def format_table(report: Mapping[str, Any]) -> str:
    """A fixed-width text table of the headline figures of every estimate."""
    header = [
        "estimate",
        "matched",
        "ATE rmse[m]",
        "ATE mean[m]",
        "RPE t[m]",
        "RPE r[deg]",
        "t_rel[%]",
        "r_rel[deg/100m]",
        "RME t[%]",
        "RME r[deg/m]",
        "scale",
    ]
    rows = [header]
    for name, m in report["estimates"].items():
        rpe_m = m.get("rpe") or {}
        rows.append(
            [
                name,
                f"{m['num_matched']}/{m['num_poses']}",
                _metres(m["ate_m"]["rmse"]),
                _metres(m["ate_m"]["mean"]),
                _metres(rpe_m.get("translation_m", {}).get("rmse")),
                _cell(rpe_m.get("rotation_deg", {}).get("rmse"), 4),
                _cell(m["kitti_drift"]["t_rel_percent"]),
                _cell(m["kitti_drift"]["r_rel_deg_per_100m"]),
                _cell(m["rme"]["t_rel_percent"]),
                _cell(m["rme"]["r_rel_deg_per_m"], 4),
                _cell(m["alignment"]["scale"], 4),
            ]
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = [
        "  ".join(cell.ljust(widths[i]) if i == 0 else cell.rjust(widths[i]) for i, cell in enumerate(row))
        for row in rows
    ]
    gt = report["ground_truth"]
    title = (
        f"ground truth: {gt['name']} ({gt['num_poses']} poses, {gt['path_length_m']:.1f} m); "
        f"alignment: {report['alignment']}; RPE over {_rpe_delta(report)} frame(s)"
    )
    return "\n".join([title, *lines])


def _rpe_delta(report: Mapping[str, Any]) -> str:
    for m in report["estimates"].values():
        if m.get("rpe"):
            return str(m["rpe"]["delta_frames"])
    return "-"


def format_loop_section(record: Mapping[str, Any], loops_file: str = "loops.json", max_rows: int = 60) -> list[str]:
    """report.md lines of the loop stage: counts per check, the accepted edges and the rejected ones
    that passed geometric verification (with their error against the ground truth where known), and
    the revisit precision / recall. `record` is loops.json's content."""
    stats = record.get("stats", {})
    cands = record.get("candidates", [])
    gt = record.get("groundtruth")
    by = stats.get("rejected_by", {})
    lines = [
        "## Loop closure",
        "",
        f"{len(cands)} candidates proposed by the bag of words, {stats.get('verified', 0)} passed geometric "
        f"verification, **{sum(c['accepted'] for c in cands)} accepted**; stage time "
        f"{_cell(record.get('stage_seconds'), 1)} s. Rejected by (first failed check): "
        + (", ".join(f"{k} {v}" for k, v in sorted(by.items())) or "none")
        + f". Every candidate: `{loops_file}`.",
        "",
    ]
    if gt:
        th = gt["thresholds"]
        lines += [
            f"Against the ground truth (wrong = off by more than {th['max_rot_deg']:g} deg or "
            f"{th['max_trans_m']:g} m; a true revisit = cameras within {th['revisit_radius_m']:.2f} m and "
            f"{th['revisit_angle_deg']:g} deg, docs/loop.md): **{gt['wrong']} wrong** of {gt['accepted']} accepted "
            f"(precision {_cell(gt['precision'])}); recall {_cell(gt['recall'])} "
            f"({gt['revisit_queries_found']} of {gt['revisit_queries']} revisit queries); "
            f"{gt['verified_wrong']} of {gt['verified']} verified candidates were wrong, "
            f"{gt['rejected_wrong']} of them rejected; {gt['rejected_correct']} correct ones not accepted (per-query duplicates included). "
            f"Largest accepted error {_cell(gt['max_rot_err_deg'], 2)} deg / {_cell(gt['max_trans_err_m'])} m.",
            "",
        ]
    shown = [
        c
        for c in cands
        if c.get("inliers") is not None and (c["accepted"] or not c["rejected_by"].startswith("verification"))
    ]
    if shown:
        lines += [
            "| i | j | result | inliers | BoW | odometry d2 | temporal | PCM | weight | rot err deg | trans err m |",
            "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for c in shown[:max_rows]:
            lines.append(
                f"| {c['i']} | {c['j']} | {'accepted' if c['accepted'] else c['rejected_by']} | {c['inliers']} | "
                f"{_cell(c['bow_score'])} | {_cell(c['odometry_d2'], 1)} | {_cell(c['temporal_support'])} | "
                f"{_cell(c['pcm_consistent'])} | {_cell(c['weight'], 2)} | {_cell(c.get('rot_err_deg'), 2)} | "
                f"{_cell(c.get('trans_err_m'))} |"
            )
        if len(shown) > max_rows:
            lines.append(f"| ... | | {len(shown) - max_rows} more in `{loops_file}` | | | | | | | | |")
        lines.append("")
    return lines


def estimate_names(paths: list[Path]) -> list[str]:
    """Labels for estimate files: their stems, made unique by their parent folders where they clash."""
    stems = [p.stem for p in paths]
    names = [
        f"{p.parent.name}/{stem}" if stems.count(stem) > 1 and p.parent.name else stem for p, stem in zip(paths, stems)
    ]
    seen: dict[str, int] = {}
    unique = []
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        unique.append(name if seen[name] == 1 else f"{name}#{seen[name]}")
    return unique


def evaluate_files(
    gt_path: str | os.PathLike,
    est_paths: Sequence[str | os.PathLike],
    alignment: str = "se3",
    fmt: str = "auto",
    **kwargs: Any,
) -> dict[str, Any]:
    """Read a ground-truth file and estimate files (TUM, KITTI or EuRoC csv) and `evaluate` them."""
    gt = read_trajectory(gt_path, fmt)
    paths = [Path(p) for p in est_paths]
    estimates = {name: read_trajectory(p, fmt, name=name) for name, p in zip(estimate_names(paths), paths)}
    return evaluate(gt, estimates, alignment, **kwargs)


def evaluate_with_config(
    gt: Any,
    est_dict: Mapping[str, Any],
    eval_config: Any,
    out_dir: str | os.PathLike | None = None,
    title: str | None = None,
    up_axis: int | None = None,
) -> dict[str, Any]:
    """`evaluate` with the settings of an `EvalConfig` (the pipeline's entry point)."""
    return evaluate(
        gt,
        est_dict,
        eval_config.ate_alignment,
        out_dir=out_dir,
        plots=eval_config.plots,
        max_diff_s=eval_config.max_time_diff_s,
        rpe_delta_frames=eval_config.rpe_delta_frames,
        rme_scale_align=eval_config.rme_scale_align,
        title=title,
        up_axis=up_axis,
    )


def plot_estimates(
    out_dir: str | os.PathLike, trajectories: Mapping[str, np.ndarray], title: str, up_axis: int | None = None
) -> dict[str, str]:
    """The trajectory plots of a run without ground truth: the estimates T_world_body [N, 4, 4] alone."""
    out_dir = Path(out_dir)
    xyz = {name: np.asarray(T)[:, :3, 3] for name, T in trajectories.items()}
    title = f"{title} (no ground truth)"
    return {
        "trajectories": str(plot_trajectories(out_dir / TRAJECTORY_PLOT, None, xyz, title=title, up_axis=up_axis)),
        "trajectories_3d": str(plot_trajectories_3d(out_dir / TRAJECTORY_3D_PLOT, None, xyz, title=title)),
    }
