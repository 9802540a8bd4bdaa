"""KITTI t_rel / r_rel: a transcription of the devkit's loops, known synthetic drift, ORB-SLAM2's figures."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.data.trajectory_io import read_kitti_poses
from islam_gtsam.evaluation.kitti_drift import kitti_drift, segment_errors, trajectory_distances
from islam_gtsam.geometry.lie import make_se3, so3_exp


def devkit_reference(T_gt, T_est, lengths, step):
    """evaluate_odometry.cpp's calcSequenceErrors, loop for loop (mean over all segments)."""
    dist = [0.0]
    for i in range(1, len(T_gt)):
        dist.append(dist[-1] + float(np.linalg.norm(T_gt[i, :3, 3] - T_gt[i - 1, :3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(T_gt), step):
        for length in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(T_gt[first]) @ T_gt[last]
            delta_est = np.linalg.inv(T_est[first]) @ T_est[last]
            E = np.linalg.inv(delta_est) @ delta_gt
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r_errs.append(np.arccos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(np.linalg.norm(E[:3, 3]) / length)
    return 100.0 * np.mean(t_errs), np.degrees(np.mean(r_errs)) * 100.0, len(t_errs)


def driving_trajectory(n: int, rng: np.random.Generator, step_m: float = 1.0) -> np.ndarray:
    """A car-like path: heading wanders, moves forward along its own x axis."""
    yaw = np.cumsum(rng.normal(scale=0.02, size=n))
    R = so3_exp(np.stack([np.zeros(n), np.zeros(n), yaw], 1))
    forward = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], 1) * step_m
    return make_se3(R, np.cumsum(forward, 0))


def test_vectorized_segments_equal_the_devkit_loops(rng):
    T_gt = driving_trajectory(700, rng, step_m=1.3)
    noise = make_se3(so3_exp(rng.normal(scale=2e-3, size=(700, 3))), rng.normal(scale=0.02, size=(700, 3)))
    T_est = T_gt @ noise
    for lengths, step in (((100, 200, 300, 400, 500, 600, 700, 800), 10), ((5, 10, 40), 1)):
        result = kitti_drift(T_gt, T_est, lengths, step)
        t_ref, r_ref, count = devkit_reference(T_gt, T_est, lengths, step)
        assert result["num_segments"] == count > 0
        assert result["t_rel_percent"] == pytest.approx(t_ref, rel=1e-10)
        assert result["r_rel_deg_per_100m"] == pytest.approx(r_ref, rel=1e-10)


def test_constant_scale_drift_gives_that_percentage(rng):
    # Straight line at 0.1 m per frame; the estimate overshoots every step by 2 %.
    n = 9001
    T_gt = make_se3(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n)], 1))
    T_est = T_gt.copy()
    T_est[:, :3, 3] *= 1.02
    result = kitti_drift(T_gt, T_est)
    seg = segment_errors(T_gt, T_est)
    # Devkit segments end at the first frame *beyond* L, so the travelled length is up to one
    # step (0.1 m) longer than L; the exact expectation uses it.
    travelled = trajectory_distances(T_gt)[seg.last] - trajectory_distances(T_gt)[seg.first]
    assert result["t_rel_percent"] == pytest.approx(100 * np.mean(0.02 * travelled / seg.length_m), rel=1e-9)
    assert result["t_rel_percent"] == pytest.approx(2.0, rel=2e-3)
    assert result["r_rel_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    assert set(result["per_length"]) == {"100", "200", "300", "400", "500", "600", "700", "800"}


def test_constant_heading_drift_gives_that_rate():
    # The estimate's heading turns 0.5 deg per 100 m travelled while its positions are exact.
    n = 9001
    s = np.arange(n) * 0.1
    T_gt = make_se3(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([s, np.zeros(n), np.zeros(n)], 1))
    rate_rad_per_m = np.radians(0.5) / 100.0
    T_est = make_se3(so3_exp(np.stack([np.zeros(n), np.zeros(n), rate_rad_per_m * s], 1)), T_gt[:, :3, 3])
    result = kitti_drift(T_gt, T_est)
    assert result["r_rel_deg_per_100m"] == pytest.approx(0.5, rel=2e-3)
    for per_length in result["per_length"].values():
        assert per_length["r_rel_deg_per_100m"] == pytest.approx(0.5, rel=2e-3)


def test_short_trajectory_has_no_segments(rng):
    T = driving_trajectory(50, rng)
    result = kitti_drift(T, T)
    assert result["num_segments"] == 0 and result["t_rel_percent"] is None and result["per_length"] == {}


def test_rigid_motion_of_the_estimate_does_not_change_drift(rng):
    T_gt = driving_trajectory(400, rng, step_m=2.0)
    T_est = T_gt @ make_se3(so3_exp(rng.normal(scale=1e-3, size=(400, 3))), rng.normal(scale=0.05, size=(400, 3)))
    moved = make_se3(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([5.0, 6.0, 7.0])) @ T_est
    a, b = kitti_drift(T_gt, T_est), kitti_drift(T_gt, moved)
    assert a["t_rel_percent"] == pytest.approx(b["t_rel_percent"], rel=1e-9)
    assert a["r_rel_deg_per_100m"] == pytest.approx(b["r_rel_deg_per_100m"], rel=1e-9)


@pytest.mark.data
def test_orb_slam2_on_kitti_00_gives_its_published_drift(real_data):
    # ORB-SLAM2 (Mur-Artal and Tardos, T-RO 2017), Table II, stereo KITTI 00: t_rel 0.70 %, r_rel 0.25 deg/100 m.
    folder = real_data("peers/kitti")
    result = kitti_drift(read_kitti_poses(folder / "KITTI_00_gt.txt"), read_kitti_poses(folder / "KITTI_00_ORB.txt"))
    assert round(result["t_rel_percent"], 2) == 0.70
    assert round(result["r_rel_deg_per_100m"], 2) == 0.25
