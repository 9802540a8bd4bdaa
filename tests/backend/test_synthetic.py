"""Synthetic PVGO problems from the real EuRoC V1_01 and KITTI 00 ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, se3_log, so3_log
from islam_gtsam.testing.problems import SyntheticNoise, make_synthetic_problem, true_measurements, without_loops

EUROC = "euroc/groundtruth/V1_01_easy.csv"
KITTI = "kitti/poses/00.txt"


def test_euroc_frames_are_the_real_samples_at_20hz(real_data):
    path = real_data(EUROC)
    s = make_synthetic_problem("euroc", 50)
    t_file = np.loadtxt(path, delimiter=",", usecols=0, dtype=np.int64)
    np.testing.assert_array_equal(s.t_ns, t_file[:50])  # stride 1: the file's own stamps, exactly
    assert s.rate_hz == pytest.approx(20.0, rel=1e-3)
    assert s.problem.num_frames == 50 and s.problem.T_vo.shape == (49, 4, 4)
    np.testing.assert_allclose(s.problem.T_world_body0, s.T_world_body[0])


def test_kitti_has_4541_frames_body_z_up(real_data):
    real_data(KITTI)
    s = make_synthetic_problem("kitti", 4541)
    assert s.num_frames == 4541
    np.testing.assert_allclose(s.T_world_body[0], np.eye(4), atol=1e-6)
    R = s.T_world_body[:, :3, :3]  # the file's 7-digit rotations are projected onto SO(3)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.all(np.linalg.det(R) > 0)
    # Body x forward: the car drives along its own +x; z up: it stays near the ground plane.
    fwd = (invert_se3(s.T_world_body[:-1]) @ s.T_world_body[1:])[:, :3, 3]
    moving = np.linalg.norm(fwd, axis=1) > 0.5
    assert np.mean(fwd[moving, 0] > 0.9 * np.linalg.norm(fwd[moving], axis=1)) > 0.95
    assert np.ptp(s.T_world_body[:, 2, 3]) < 0.1 * np.ptp(s.T_world_body[:, 0, 3])


@pytest.mark.parametrize("source", ["euroc", "kitti"])
def test_imu_deltas_are_physical(real_data, source):
    """Specific force dv/dt from the true deltas: ~g pointing up in the world (hover / level road)."""
    real_data(EUROC if source == "euroc" else KITTI)
    s = make_synthetic_problem(source, 400, noise=SyntheticNoise(0, 0, 0, 0, 0, 0, 0))
    p = s.problem
    f_world = np.einsum("kij,kj->ki", s.T_world_body[:-1, :3, :3], p.dv_imu) / p.dt_s[:, None]
    mean = f_world.mean(0)
    assert mean[2] == pytest.approx(9.81, abs=0.3)
    assert np.linalg.norm(mean[:2]) < 0.5


def test_noise_free_measurements_integrate_back_to_the_truth(real_data):
    real_data(EUROC)
    s = make_synthetic_problem("euroc", 60, noise=SyntheticNoise(0, 0, 0, 0, 0, 0, 0))
    p, T, v = s.problem, s.T_world_body, s.v_world
    g = p.gravity_world
    for k in range(59):
        R, dt = T[k, :3, :3], p.dt_s[k]
        np.testing.assert_allclose(T[k] @ p.T_vo[k], T[k + 1], atol=1e-12)
        np.testing.assert_allclose(
            T[k, :3, 3] + v[k] * dt + R @ p.dp_imu[k] + 0.5 * g * dt**2, T[k + 1, :3, 3], atol=1e-12
        )
        np.testing.assert_allclose(v[k] + R @ p.dv_imu[k] + g * dt, v[k + 1], atol=1e-12)
    np.testing.assert_allclose(p.R_world_body_dr, T[:, :3, :3], atol=1e-9)


def test_noise_has_the_stated_sigmas_in_gtsam_order(real_data):
    real_data(EUROC)
    noise = SyntheticNoise(vo_rot_rad=0.01, vo_trans_m=0.05, imu_rot_rad=0.002, imu_dp_m=0.003, imu_dv_m_s=0.004)
    s = make_synthetic_problem("euroc", 2000, noise=noise, seed=1)
    p = s.problem
    true = true_measurements(s.T_world_body, s.v_world, p.dt_s, p.gravity_world)
    xi = np.stack([se3_log(invert_se3(a) @ b) for a, b in zip(true["T_vo"], p.T_vo)])  # [omega, v]
    np.testing.assert_allclose(xi[:, :3].std(0), 0.01, rtol=0.06)
    np.testing.assert_allclose(xi[:, 3:].std(0), 0.05, rtol=0.06)
    rot = so3_log(np.swapaxes(true["dR"], 1, 2) @ p.dR_imu)
    np.testing.assert_allclose(rot.std(0), 0.002, rtol=0.06)
    np.testing.assert_allclose((p.dp_imu - true["dp"]).std(0), 0.003, rtol=0.06)
    np.testing.assert_allclose((p.dv_imu - true["dv"]).std(0), 0.004, rtol=0.06)
    np.testing.assert_allclose(p.cov_vo[0], np.diag([1e-4] * 3 + [2.5e-3] * 3))
    # Dead reckoning chains the NOISY dR from the true first rotation, so it drifts from the truth.
    np.testing.assert_allclose(p.R_world_body_dr[0], s.T_world_body[0, :3, :3])
    np.testing.assert_allclose(p.R_world_body_dr[1:], p.R_world_body_dr[:-1] @ p.dR_imu, atol=1e-12)
    drift = np.linalg.norm(so3_log(np.swapaxes(p.R_world_body_dr, 1, 2) @ s.T_world_body[:, :3, :3]), axis=1)
    assert drift[-1] > 0.005


def test_loops_are_close_in_space_far_in_time_and_seeded(real_data):
    real_data(EUROC)
    a = make_synthetic_problem("euroc", 1000, num_loops=50, seed=7, loop_outlier_fraction=0.1)
    b = make_synthetic_problem("euroc", 1000, num_loops=50, seed=7, loop_outlier_fraction=0.1)
    c = make_synthetic_problem("euroc", 1000, num_loops=50, seed=8)
    assert len(a.problem.loops) == 50 and a.loop_outlier.sum() == 5
    pairs = [(e.i, e.j) for e in a.problem.loops]
    assert pairs == [(e.i, e.j) for e in b.problem.loops] and pairs != [(e.i, e.j) for e in c.problem.loops]
    np.testing.assert_array_equal(a.problem.T_vo, b.problem.T_vo)
    for e, out in zip(a.problem.loops, a.loop_outlier):
        assert e.j - e.i >= 100
        p = a.T_world_body[:, :3, 3]
        assert np.linalg.norm(p[e.i] - p[e.j]) < 0.5
        err = np.linalg.norm(se3_log(invert_se3(e.T_bi_bj) @ invert_se3(a.T_world_body[e.i]) @ a.T_world_body[e.j]))
        assert (err > 0.3) if out else (err < 0.3)
    assert without_loops(a).problem.loops == [] and len(a.problem.loops) == 50


def test_more_frames_than_the_trajectory_needs_a_higher_rate(real_data):
    real_data(EUROC)
    with pytest.raises(IslamError, match="only 2895 frames"):
        make_synthetic_problem("euroc", 4000)
    s = make_synthetic_problem("euroc", 4000, rate_hz=30.0)
    assert s.num_frames == 4000 and "interpolated" in s.metadata["resampling"]
    np.testing.assert_allclose(np.diff(s.t_ns) * 1e-9, 1 / 30.0, atol=1e-9)


def test_bad_arguments_are_islam_errors(real_data, tmp_path):
    real_data(EUROC)
    with pytest.raises(IslamError, match="unknown synthetic source"):
        make_synthetic_problem("tartanair", 10)
    with pytest.raises(IslamError, match="at least 2 frames"):
        make_synthetic_problem("euroc", 1)
    with pytest.raises(IslamError, match="absent"):
        make_synthetic_problem("euroc", 10, root=tmp_path)
