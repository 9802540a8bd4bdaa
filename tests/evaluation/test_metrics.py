"""ATE / RPE / association / alignment against evo itself and against numpy references."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.data.trajectory_io import Trajectory, read_kitti_poses, read_trajectory, read_tum
from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation.metrics import (
    STAT_KEYS,
    align,
    associate,
    ate,
    ate_rotation_deg,
    rotation_angle_deg,
    rpe,
)
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp

EVO_APE = Path(sys.executable).with_name("evo_ape")


def run_evo_ape(tmp_path: Path, mode: str, gt: Path, est: Path, *flags: str) -> dict:
    """Run evo's own CLI and read the statistics it saved."""
    result_zip = tmp_path / f"{est.stem}.zip"
    env = dict(os.environ, MPLBACKEND="Agg", HOME=str(tmp_path))  # evo writes settings into ~/.evo
    subprocess.run(
        [str(EVO_APE), mode, str(gt), str(est), *flags, "--save_results", str(result_zip), "--no_warnings"],
        check=True,
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    with zipfile.ZipFile(result_zip) as archive:
        return json.loads(archive.read("stats.json"))


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.parametrize("est_name, published_rmse", [("KITTI_00_ORB.txt", 1.303), ("KITTI_00_SPTAM.txt", 3.738)])
def test_se3_ate_equals_evo_ape_cli_on_kitti_00(tmp_path, real_data, est_name, published_rmse):
    folder = real_data("peers/kitti")
    evo_stats = run_evo_ape(tmp_path, "kitti", folder / "KITTI_00_gt.txt", folder / est_name, "-a")
    pair = associate(read_trajectory(folder / "KITTI_00_gt.txt"), read_trajectory(folder / est_name))
    assert pair.method == "index" and len(pair) == 4541
    T_aligned, alignment = align(pair, "se3")
    stats, errors = ate(pair.T_gt, T_aligned)
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert stats[key] == pytest.approx(evo_stats[key], abs=1e-6)
    assert round(stats["rmse"], 3) == published_rmse
    assert alignment.scale == 1.0 and errors.shape == (4541,)


@pytest.mark.slow
@pytest.mark.data
def test_sim3_ate_equals_evo_ape_cli(tmp_path, real_data):
    folder = real_data("peers/kitti")
    evo_stats = run_evo_ape(tmp_path, "kitti", folder / "KITTI_00_gt.txt", folder / "KITTI_00_ORB.txt", "-as")
    pair = associate(read_trajectory(folder / "KITTI_00_gt.txt"), read_trajectory(folder / "KITTI_00_ORB.txt"))
    stats, _ = ate(pair.T_gt, align(pair, "sim3")[0])
    assert stats["rmse"] == pytest.approx(evo_stats["rmse"], abs=1e-6)


def similarity(T: np.ndarray, scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply x -> scale * R x + t to poses (rotations turned by R)."""
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = scale * T[:, :3, 3] @ R.T + t
    return out


@pytest.mark.data
def test_sim3_recovers_a_scaled_trajectory_and_se3_does_not(real_data):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    R = so3_exp(np.array([0.3, -0.2, 1.1]))
    est = Trajectory(similarity(gt.T_world_body, 0.5, R, np.array([3.0, -1.0, 2.0])), gt.t_ns, name="scaled")
    pair = associate(gt, est)
    assert pair.method == "timestamps" and len(pair) == len(gt)
    T_sim3, a_sim3 = align(pair, "sim3")
    assert a_sim3.scale == pytest.approx(2.0, rel=1e-9)
    np.testing.assert_allclose(a_sim3.R, R.T, atol=1e-9)
    assert ate(pair.T_gt, T_sim3)[0]["rmse"] < 1e-9
    assert ate_rotation_deg(pair.T_gt, T_sim3)["max"] < 1e-6
    # SE(3) cannot undo a factor 2 in scale on a room-sized flight: the error is of its size.
    T_se3, a_se3 = align(pair, "se3")
    assert a_se3.scale == 1.0
    assert ate(pair.T_gt, T_se3)[0]["rmse"] > 0.5


@pytest.mark.data
def test_se3_alignment_removes_a_rigid_transform_exactly(real_data, rng):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    noisy = gt.T_world_body.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.05, size=(len(gt), 3))
    moved = similarity(noisy, 1.0, so3_exp(np.array([0.0, 0.0, 2.0])), np.array([10.0, 5.0, -1.0]))
    base = ate(gt.T_world_body, align(associate(gt, Trajectory(noisy, gt.t_ns)), "se3")[0])[0]
    after = ate(gt.T_world_body, align(associate(gt, Trajectory(moved, gt.t_ns)), "se3")[0])[0]
    assert after["rmse"] == pytest.approx(base["rmse"], rel=1e-9)
    # 'none' is the plain distance of positions.
    none_stats, none_err = ate(gt.T_world_body, align(associate(gt, Trajectory(moved, gt.t_ns)), "none")[0])
    np.testing.assert_allclose(none_err, np.linalg.norm(moved[:, :3, 3] - gt.T_world_body[:, :3, 3], axis=1))


@pytest.mark.data
def test_timestamp_association_matches_evo_associate_trajectories(real_data, rng):
    from evo.core import sync
    from evo.core.trajectory import PoseTrajectory3D

    t_gt, T_gt = read_tum(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    # An estimate at a third of the rate, with stamps jittered by up to +-8 ms (some beyond 5 ms
    # fall nearer to a neighbour, some beyond max_diff=10 ms of every pose once shifted).
    keep = np.arange(0, len(t_gt), 3)
    t_est = t_gt[keep] + rng.integers(-8_000_000, 8_000_000, size=keep.size)
    t_est = np.sort(t_est)
    T_est = T_gt[keep].copy()
    T_est[:, :3, 3] += 0.01
    pair = associate(Trajectory(T_gt, t_gt, name="gt"), Trajectory(T_est, t_est, name="est"), max_diff_s=0.005)

    def evo_traj(t, T):
        return PoseTrajectory3D(poses_se3=list(T), timestamps=(t - t_gt[0]) * 1e-9)

    ref_sync, est_sync = sync.associate_trajectories(evo_traj(t_gt, T_gt), evo_traj(t_est, T_est), max_diff=0.005)
    assert 0 < len(pair) < keep.size
    assert len(pair) == ref_sync.num_poses
    np.testing.assert_allclose(pair.T_gt[:, :3, 3], ref_sync.positions_xyz, atol=1e-12)
    np.testing.assert_allclose(pair.T_est[:, :3, 3], est_sync.positions_xyz, atol=1e-12)
    # The estimate's stamps stay exact int64 nanoseconds.
    assert pair.t_ns.dtype == np.int64 and set(pair.t_ns.tolist()) <= set(t_est.tolist())


@pytest.mark.data
def test_association_errors_are_one_line(real_data):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    shifted = Trajectory(gt.T_world_body, gt.t_ns + 10**12, name="shifted")
    with pytest.raises(IslamError, match="no timestamps of 'shifted' match"):
        associate(gt, shifted)
    with pytest.raises(IslamError, match="paired by index"):
        associate(gt, Trajectory(gt.T_world_body[:10], None, name="short"))
    with pytest.raises(IslamError, match="unknown alignment"):
        align(associate(gt, gt), "scale")


def test_rpe_equals_a_numpy_reference(rng):
    n = 120
    T_gt = make_se3(so3_exp(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), 0)), np.cumsum(rng.normal(size=(n, 3)), 0))
    noise = make_se3(so3_exp(rng.normal(scale=0.01, size=(n, 3))), rng.normal(scale=0.05, size=(n, 3)))
    T_est = T_gt @ noise
    for delta, all_pairs in ((1, False), (7, False), (7, True)):
        result = rpe(T_gt, T_est, delta, all_pairs=all_pairs)
        # evo_rpe's pairs: consecutive (0, d), (d, 2d), ... or, with all_pairs, every (i, i + d).
        i = np.arange(0, n - delta) if all_pairs else np.arange(0, n - delta, delta)
        j = i + delta
        E = invert_se3(invert_se3(T_gt[i]) @ T_gt[j]) @ (invert_se3(T_est[i]) @ T_est[j])
        t_err = np.linalg.norm(E[:, :3, 3], axis=1)
        r_err = rotation_angle_deg(E[:, :3, :3])
        assert result["num_pairs"] == i.size
        assert result["translation_m"]["rmse"] == pytest.approx(np.sqrt(np.mean(t_err**2)), rel=1e-9)
        assert result["translation_m"]["max"] == pytest.approx(t_err.max(), rel=1e-9)
        assert result["rotation_deg"]["mean"] == pytest.approx(r_err.mean(), rel=1e-7)


@pytest.mark.data
def test_rotation_error_matches_evo_ape_rotation_angle(real_data):
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    folder = real_data("peers/kitti")
    T_gt = read_kitti_poses(folder / "KITTI_00_gt.txt")[::10]
    T_est = read_kitti_poses(folder / "KITTI_00_SPTAM.txt")[::10]
    ape = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape.process_data((PosePath3D(poses_se3=list(T_gt)), PosePath3D(poses_se3=list(T_est))))
    ours = ate_rotation_deg(T_gt, T_est)
    for key, value in ours.items():
        # evo re-orthonormalizes KITTI's 7-digit rotations through scipy: ~1e-8 relative.
        assert value == pytest.approx(ape.get_statistic(metrics.StatisticsType(key)), rel=1e-6, abs=1e-9)


def test_rotation_angle_is_accurate_near_zero_and_pi():
    angles = np.array([1e-9, 1e-4, 1.0, np.pi - 1e-6])
    R = so3_exp(angles[:, None] * np.array([[0.0, 0.6, 0.8]]))
    np.testing.assert_allclose(rotation_angle_deg(R), np.degrees(angles), rtol=1e-6)


@pytest.mark.data
def test_rpe_equals_evo_rpe_in_translation_and_rotation(real_data):
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    folder = real_data("peers/kitti")
    T_gt = read_kitti_poses(folder / "KITTI_00_gt.txt")[:1500]
    T_est = read_kitti_poses(folder / "KITTI_00_SPTAM.txt")[:1500]
    ours = rpe(T_gt, T_est, delta_frames=5, all_pairs=True)
    for key, relation in (
        ("translation_m", metrics.PoseRelation.translation_part),
        ("rotation_deg", metrics.PoseRelation.rotation_angle_deg),
    ):
        evo_rpe = metrics.RPE(relation, delta=5, delta_unit=metrics.Unit.frames, all_pairs=True)
        evo_rpe.process_data((PosePath3D(poses_se3=list(T_gt)), PosePath3D(poses_se3=list(T_est))))
        for stat, value in ours[key].items():
            assert value == pytest.approx(evo_rpe.get_statistic(metrics.StatisticsType(stat)), rel=1e-6, abs=1e-9)


def _drifting_estimate(n: int = 300, seed: int = 5):
    """A ground truth (a loop with yaw, pitch and roll motion) and an estimate whose positions drift by
    metres (a growing scale and a bent path) while its orientations drift by a few degrees about a
    fixed axis, then seen in another world frame (a rigid rotation about a tilted axis)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 30.0, n)
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_gt[:, :3, 3] = np.stack([3 * np.cos(0.3 * t), 2 * np.sin(0.3 * t), 0.2 * np.sin(t)], axis=1)
    T_gt[:, :3, :3] = so3_exp(np.stack([0.1 * np.sin(0.5 * t), 0.1 * np.cos(0.4 * t), 0.3 * t], axis=1))
    drift = so3_exp(np.outer(np.linspace(0.0, np.radians(4.0), n), [0.3, 0.2, 0.93]))
    T_est = T_gt.copy()
    T_est[:, :3, :3] = T_gt[:, :3, :3] @ drift
    T_est[:, :3, 3] = T_gt[:, :3, 3] * (1 + 0.05 * t[:, None]) + 0.02 * t[:, None] ** 2 * np.array([1.0, -0.5, 0.3])
    T_est[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    G = make_se3(so3_exp(np.array([[0.4, -1.2, 2.0]]))[0], np.array([5.0, -3.0, 1.0]))
    return t, T_gt, G @ T_est, drift


@pytest.mark.slow
def test_ate_rotation_equals_evo_ape_cli_and_orientation_aligned_is_the_drift(tmp_path):
    """The rotation ATE of metrics.json is evo_ape's `-r angle_deg -a` (same numbers from evo's own CLI on
    TUM files), i.e. orientations after the *position* alignment; for an estimate whose positions drift,
    that alignment's rotation dominates it, while ate_rotation_orientation_aligned_deg gives the
    orientation drift itself (here 0-4 deg by construction, whatever the world frame)."""
    from islam_gtsam.evaluation.metrics import ate_rotation_orientation_aligned_deg
    from islam_gtsam.evaluation.report import evaluate_estimate

    t, T_gt, T_est, drift = _drifting_estimate()

    from islam_gtsam.data.trajectory_io import write_tum

    t_ns = np.round(t * 1e9).astype(np.int64)
    gt_file = write_tum(tmp_path / "gt.tum", t_ns, T_gt)
    est_file = write_tum(tmp_path / "est.tum", t_ns, T_est)
    evo_stats = run_evo_ape(tmp_path, "tum", gt_file, est_file, "-r", "angle_deg", "-a")
    res = evaluate_estimate(Trajectory(T_gt, t_ns, "memory", "gt"), Trajectory(T_est, t_ns, "memory", "est"))
    ours = res.metrics["ate_rotation_deg"]
    for key in STAT_KEYS:
        assert ours[key] == pytest.approx(evo_stats[key], rel=1e-6, abs=1e-6), key
    assert ours["rmse"] > 10.0  # the position fit's rotation, not the orientations' 0-4 deg drift
    own = res.metrics["ate_rotation_orientation_aligned_deg"]
    assert own == ate_rotation_orientation_aligned_deg(T_gt, T_est)
    true_drift = rotation_angle_deg(drift)
    # the best single rotation takes out the ramp's mean: errors below the 0-4 deg drift itself
    assert own["max"] < true_drift.max() and own["rmse"] < 0.7 * np.sqrt(np.mean(true_drift**2))
    # and it is the drift itself where the estimate's orientations are the truth's in another frame
    Tr = T_est.copy()
    Tr[:, :3, :3] = T_est[:, :3, :3] @ np.swapaxes(drift, 1, 2)
    assert ate_rotation_orientation_aligned_deg(T_gt, Tr)["max"] < 1e-6
