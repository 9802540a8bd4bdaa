"""report.md as a new user reads it: no empty alignment heading without ground truth, no
before/after table without learning, the system row names its stages, 'vo:' rows say they overlap."""

from __future__ import annotations

from types import SimpleNamespace

from islam_gtsam.config import load_config
from islam_gtsam.evaluation.run_report import format_report
from islam_gtsam.run_state import StageTiming


def _result(**kw):
    timings = {
        "read": StageTiming(1.0, 10),
        "vo": StageTiming(2.0, 9),
        "vo: flow": StageTiming(1.5, 9),
        "vo: pose net": StageTiming(1.2, 9),
        "imu": StageTiming(0.5, 9),
        "backend": StageTiming(0.5, 10),
    }
    base = dict(
        sequence_name="seq",
        sequence_format="euroc",
        num_frames=10,
        learning={"iterations": 0},
        ate_m={"VO": 0.01, "PVGO": 0.008},
        ate_before_m={"VO": 0.01, "PVGO": 0.008},
        ate_alignment="se3",
        backend=None,
        timings=timings,
        fps_system=2.5,
        files={"trajectories": "/x/trajectories.png"},
        loops=None,
        notes=[],
    )
    base.update(kw)
    return SimpleNamespace(**base)


MODELS = SimpleNamespace(posenet_source="shipped", denoiser_source="shipped")


def test_without_learning_one_ate_column():
    text = format_report(_result(), load_config("smoke"), MODELS, 1)
    assert "| estimate | ATE [m] |" in text and "ATE before" not in text
    assert "| PVGO | 0.008000 |" in text and "Plots: `trajectories.png`" in text


def test_with_learning_the_before_after_table():
    text = format_report(
        _result(learning={"iterations": 3}, ate_before_m={"VO": 0.02, "PVGO": 0.01}), load_config("smoke"), MODELS, 1
    )
    assert "| estimate | ATE before [m] | ATE after [m] | change |" in text and "-50.0 %" in text


def test_without_ground_truth_no_empty_alignment_heading():
    text = format_report(_result(ate_m={}, ate_before_m={}, ate_alignment=""), load_config("smoke"), MODELS, 1)
    assert "( alignment)" not in text and "alignment)" not in text
    assert "## Accuracy\n\nNo ground truth" in text and "-g FILE" in text


def test_speed_rows_say_what_they_add_up_to():
    result = _result()
    text = format_report(result, load_config("smoke"), MODELS, 1)
    assert "| **system** (read + vo + imu + backend) |" in text
    assert "| vo: flow (overlapping) |" in text and "add up to more than the vo row" in text
    result.timings["loops"] = StageTiming(3.0, 10)
    assert "(read + vo + imu + loops + backend)" in format_report(result, load_config("smoke"), MODELS, 1)
