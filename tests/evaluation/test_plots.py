"""Plots a new user can read: the view plane, the zoom when one estimate is far off, no GT, 3-D."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.evaluation.plots import (
    choose_plane,
    plot_errors_over_time,
    plot_trajectories,
    plot_trajectories_3d,
    up_axis_of_gravity,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path):
    import struct

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    return struct.unpack(">II", data[16:24])  # IHDR width, height


def _circle(n=200):
    t = np.linspace(0, 2 * np.pi, n)
    return np.stack([np.cos(t), np.sin(t), 0.05 * t], axis=1)


def test_static_reference_is_drawn_top_down():
    rng = np.random.default_rng(0)
    still = rng.normal(0, [0.002, 0.003, 0.01], (300, 3))  # a hovering body: z jitters most
    assert choose_plane(still) == (0, 1)
    climbing = still + np.linspace(0, 1, 300)[:, None] * np.array([0.0, 0.0, 1.0])
    assert choose_plane(climbing) == (1, 2)  # it moves: the extents decide (x moved least)


def test_gravity_picks_the_plane_orthogonal_to_it():
    assert up_axis_of_gravity(np.array([0.0, 0.0, -9.81])) == 2
    assert up_axis_of_gravity(np.array([0.0, 9.81, 0.0])) == 1  # KITTI odometry's cam0 world: y down
    assert up_axis_of_gravity(np.array([5.0, 5.0, 0.0])) is None
    assert choose_plane(None, up_axis=1) == (0, 2)


def test_an_estimate_far_off_gets_a_second_full_extent_panel(tmp_path):
    gt = _circle()
    near = {"VO": gt + 0.01, "PVGO": gt}
    w1, _ = _png_size(plot_trajectories(tmp_path / "a.png", gt, near, title="near"))
    far = {**near, "IMU": gt + np.linspace(0, 2000, len(gt))[:, None] * [1, 0, 0]}
    w2, _ = _png_size(plot_trajectories(tmp_path / "b.png", gt, far, title="far"))
    assert w2 > 1.5 * w1  # two panels: the zoomed one keeps the ground truth readable


def test_plots_without_ground_truth_and_in_3d(tmp_path):
    est = {"VO": _circle(), "PVGO": _circle() * 1.01}
    assert _png_size(plot_trajectories(tmp_path / "t.png", None, est, title="no gt"))[0] > 500
    assert _png_size(plot_trajectories_3d(tmp_path / "t3.png", _circle(), est, title="3d"))[0] > 500
    errs = {"VO": (None, np.full(50, 0.01)), "IMU": (None, np.full(50, 900.0))}
    assert _png_size(plot_errors_over_time(tmp_path / "e.png", errs, title="log"))[0] > 500


@pytest.mark.parametrize("names", [["VO", "PVGO"], ["VO", "IMU", "PVGO", "other"]])
def test_coinciding_estimates_get_different_widths(names):
    from islam_gtsam.evaluation.plots import _styles

    styles = _styles(names)
    widths = [styles[n]["linewidth"] for n in names]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == len(widths)
    assert [styles[n]["zorder"] for n in names] == sorted(styles[n]["zorder"] for n in names)
