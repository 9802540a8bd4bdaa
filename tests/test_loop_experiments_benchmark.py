"""benchmarks/loop_experiments.py and its figures: a run folder read into a table row (wrong edges against
the ground truth, edge measurements, U share), the catalogue's tiers, and the aliased-pair search."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.geometry.lie import make_se3, se3_exp, so3_exp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks import aliasing_figure, loop_experiments  # noqa: E402


def _poses(n: int) -> np.ndarray:
    """Body poses along a circle of radius 10 m (yaw following), one per frame."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(
            make_se3(so3_exp(np.array([0.0, 0.0, a + np.pi / 2])), np.array([10 * np.cos(a), 10 * np.sin(a), 0.0]))
        )
    return np.array(out)


def _run_folder(tmp_path: Path, T: np.ndarray) -> Path:
    run = tmp_path / "network_learn"
    run.mkdir()
    good = (np.linalg.inv(T[2]) @ T[40]).tolist()
    bad = (np.linalg.inv(T[5]) @ T[45] @ se3_exp(np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0]))).tolist()  # 0.3 m off
    edges = [
        {"i": 2, "j": 40, "T_bi_bj": good, "measured_by": "network"},
        {"i": 5, "j": 45, "T_bi_bj": bad, "measured_by": "pnp-fallback"},
    ]
    loops = {
        "edges": edges,
        "groundtruth": {"proposed": 30, "verified": 12, "verified_wrong": 4},
        "stage_seconds": 4.5,
        "edge_measurements": {"counts": {"network": 1, "pnp-fallback": 1, "dropped": 3}},
        "candidates": [{"i": 5, "j": 45, "rejected_by": "dcs"}, {"i": 2, "j": 40, "rejected_by": None}],
    }
    (run / "loops.json").write_text(json.dumps(loops))
    metrics = {
        "estimates": {"VO": {"ate_m": {"rmse": 0.5}}, "PVGO": {"ate_m": {"rmse": 0.2}}},
        "ate_rmse_before_learning_m": {"VO": 0.6, "PVGO": 0.25},
        "backend": {"residuals": {"vo": 6.0, "imu": 3.0, "loop": 1.0}},
    }
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "bench.json").write_text(json.dumps({"returncode": 0}))
    return run


def test_read_cell_counts_wrong_edges_and_measurements(tmp_path, monkeypatch):
    T = _poses(50)
    run = _run_folder(tmp_path, T)
    monkeypatch.setattr(loop_experiments, "frame_groundtruth", lambda render_dir: T)
    spec = next(s for s, _, tier in loop_experiments.CATALOGUE if s.name == "euroc_V1_01_30s")
    row = loop_experiments.read_cell(spec, tmp_path, run, "network", True)
    assert row["status"] == "ok"
    assert (row["vo_before"], row["vo"], row["pvgo_before"], row["pvgo"]) == (0.6, 0.5, 0.25, 0.2)
    assert (row["proposed"], row["verified"], row["accepted"]) == (30, 12, 2)
    assert row["wrong"] == 1  # 0.3 m > 0.2 m (EuRoC-like threshold); the other edge is exact
    assert row["wrong_on"] == 0  # the back-end's DCS switched it off
    assert row["how"] == "1/1/3"
    assert row["U_loop_share"] == pytest.approx(0.1)
    kitti = next(s for s, _, tier in loop_experiments.CATALOGUE if s.preset == "kitti")
    assert loop_experiments.read_cell(kitti, tmp_path, run, "network", True)["wrong"] == 0  # 0.5 m for KITTI
    line = loop_experiments.format_table([row]).splitlines()[-1]
    assert "| 30 / 12 (4) / 2 / 1 (0) |" in line and "| 1/1/3 |" in line


def test_a_missing_run_is_a_row_marked_not_run(tmp_path):
    spec = loop_experiments.CATALOGUE[0][0]
    row = loop_experiments.read_cell(spec, tmp_path, tmp_path / "absent", "pnp", False)
    assert row["status"] == "not run" and row["accepted"] is None


def test_catalogue_tiers():
    names = {s.name for s, _ in loop_experiments.specs({"aliasing"})}
    assert names == {"euroc_MH_01_t30-60s_alias2m", "euroc_MH_01_t90-120s_alias2m", "kitti_00_f2330-3430_alias24m"}
    assert "kitti_00_f0-2000" not in {s.name for s, _ in loop_experiments.specs({"quick", "aliasing"})}


def test_find_pair_finds_the_lattice_offset_in_a_room():
    # a camera moving 1.5 m along x at constant orientation, then back 2.05 m further on in y
    n = 300
    T = np.repeat(np.eye(4)[None], n, 0)
    T[:150, 0, 3] = np.linspace(0, 1.5, 150)
    T[150:, 0, 3] = np.linspace(1.5, 0, 150)
    T[150:, 1, 3] = 2.05
    i, j, res = aliasing_figure.find_pair(T, 2.0, "room", min_gap=50, step=1)
    assert i >= 0 and j - i >= 50
    d = T[j, :3, 3] - T[i, :3, 3]
    assert d[1] == pytest.approx(2.05) and abs(d[0]) < 0.1 and res < 0.15
    # no pair at a period that the motion never spans
    assert aliasing_figure.find_pair(T, 7.0, "room", min_gap=50, step=3)[0] == -1
