"""benchmarks/loop_pvgo_diagnosis.py: the edge NEES, the three alignments and the edge variants it re-solves."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp, so3_exp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import loop_pvgo_diagnosis as diag  # noqa: E402


def _trajectory(n: int = 60) -> np.ndarray:
    """A helix with changing yaw, roll and pitch (positions not on a plane, so every alignment is defined)."""
    out = []
    for k in range(n):
        a = 0.1 * k
        R = so3_exp(np.array([0.05 * np.sin(a), 0.03 * np.cos(a), a]))
        out.append(make_se3(R, np.array([3 * np.cos(a), 3 * np.sin(a), 0.05 * k])))
    return np.array(out)


def test_edge_nees_is_the_mahalanobis_distance_of_the_edge_error():
    T = _trajectory()
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-3, 2e-3, 4e-3])
    d = np.array([0.01, -0.02, 0.005, 0.03, 0.0, -0.05])  # gtsam order [omega, v]
    true = invert_se3(T[3]) @ T[40]
    edges = [
        LoopEdge(3, 40, true, C),  # exact
        LoopEdge(3, 40, true @ se3_exp(-d), C),  # measured = true Exp(-d): the error Log(meas^-1 true) is d
        LoopEdge(3, 40, true @ se3_exp(-d), None),
    ]
    nees, rot, trans = diag.edge_nees(edges, T)
    assert nees[0] == pytest.approx(0.0, abs=1e-18)
    assert nees[1] == pytest.approx(float(d @ np.linalg.solve(C, d)), rel=1e-6)
    assert np.isnan(nees[2])
    assert rot[1] == pytest.approx(np.linalg.norm(d[:3]), rel=1e-6)
    assert trans[1] == pytest.approx(np.linalg.norm(d[3:]), rel=1e-2)  # V(omega) d_v, close to d_v


def test_alignments_remove_exactly_the_motions_they_allow():
    T = _trajectory()
    yaw = make_se3(so3_exp(np.array([0.0, 0.0, 0.4])), np.array([1.0, -2.0, 0.5]))
    tilt = make_se3(so3_exp(np.array([0.3, 0.0, 0.0])), np.array([1.0, -2.0, 0.5]))
    e = diag.position_errors(T, T)
    assert max(e.values()) == pytest.approx(0.0, abs=1e-9)
    e_yaw = diag.position_errors(yaw @ T, T)
    assert e_yaw["se3"] == pytest.approx(0.0, abs=1e-9) and e_yaw["posyaw"] == pytest.approx(0.0, abs=1e-9)
    assert e_yaw["none"] > 0.5
    e_tilt = diag.position_errors(tilt @ T, T)
    assert e_tilt["se3"] == pytest.approx(0.0, abs=1e-9)
    assert e_tilt["posyaw"] > 0.05  # a roll is not a yaw: the position + yaw alignment keeps it
    assert diag.rotation_error_deg(yaw @ T, T) == pytest.approx(np.full(len(T), np.degrees(0.4)), rel=1e-9)


def test_variants_keep_the_edges_and_replace_what_they_say():
    T = _trajectory()
    C = np.eye(6) * 1e-4
    meas = invert_se3(T[2]) @ T[50] @ se3_exp(np.full(6, 0.01))
    problem = type("P", (), {"loops": [LoopEdge(2, 50, meas, C)]})()
    v = diag.variants(problem, T, [10.0])
    assert v["no loops"] == []
    assert v["loops as measured"][0] is problem.loops[0]
    np.testing.assert_allclose(v["gt meas, same cov"][0].T_bi_bj, invert_se3(T[2]) @ T[50], atol=1e-12)
    np.testing.assert_allclose(v["gt meas, same cov"][0].covariance, C)
    np.testing.assert_allclose(v["cov x10"][0].covariance, 10 * C)
    assert v["C_VO weights"][0].covariance is None and v["gt meas, C_VO weights"][0].covariance is None
