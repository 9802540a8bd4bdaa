"""Trajectory evaluation: ATE and RPE through evo, KITTI drift, TartanAir RME, plots, reports.

    from islam_gtsam.evaluation import evaluate
    report = evaluate(gt, {"VO": vo, "PVGO": pvgo}, alignment="se3", out_dir="runs/x")

Definitions are in the module docstrings (metrics, kitti_drift, rme) and in README.md beside them.
"""

from islam_gtsam.evaluation.kitti_drift import kitti_drift, segment_errors
from islam_gtsam.evaluation.metrics import ALIGNMENTS, align, as_trajectory, associate, ate, rpe
from islam_gtsam.evaluation.report import evaluate, evaluate_estimate, evaluate_with_config, format_table
from islam_gtsam.evaluation.rme import relative_motion_error

__all__ = [
    "ALIGNMENTS",
    "align",
    "as_trajectory",
    "associate",
    "ate",
    "evaluate",
    "evaluate_estimate",
    "evaluate_with_config",
    "format_table",
    "kitti_drift",
    "relative_motion_error",
    "rpe",
    "segment_errors",
]
