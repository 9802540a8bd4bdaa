"""Every tangent and quaternion order of DESIGN.md section 4, checked one by one against the libraries."""

import gtsam
import numpy as np
import pypose as pp
import pytest
import torch

from islam_gtsam.geometry import convert as cv
from islam_gtsam.geometry.lie import (
    invert_se3,
    quat_wxyz_to_rotmat,
    quat_xyzw_to_rotmat,
    rotmat_to_quat_wxyz,
    rotmat_to_quat_xyzw,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
)


def random_pose(rng) -> np.ndarray:
    return se3_exp(np.concatenate([rng.normal(size=3), rng.normal(size=3) * 2]))


def test_so3_exp_matches_gtsam_and_log_inverts(rng):
    for _ in range(20):
        omega = rng.normal(size=3)
        R = so3_exp(omega)
        np.testing.assert_allclose(R, gtsam.Rot3.Expmap(omega).matrix(), atol=1e-12)
        np.testing.assert_allclose(so3_log(R), gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, np.pi - 1e-6, np.pi])
def test_so3_log_edge_angles(angle):
    omega = angle * np.array([0.6, -0.8, 0.0])
    np.testing.assert_allclose(so3_exp(so3_log(so3_exp(omega))), so3_exp(omega), atol=1e-9)


def test_se3_tangent_is_gtsam_order_omega_then_v(rng):
    xi = np.array([0.3, -0.2, 0.5, 1.0, -2.0, 0.7])
    np.testing.assert_allclose(se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
    # a pure rotation tangent must move only the rotation block: rotation comes first
    T = se3_exp(np.array([0.1, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(T[:3, 3], 0, atol=1e-15)
    for _ in range(10):
        T = random_pose(rng)
        np.testing.assert_allclose(se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-9)


def test_pypose_tangent_is_translation_first_and_permutation_is_exact(rng):
    xi_gtsam = np.array([0.3, -0.2, 0.5, 1.0, -2.0, 0.7])
    xi_pp = cv.tangent_gtsam_to_pypose(xi_gtsam)
    np.testing.assert_array_equal(xi_pp, [1.0, -2.0, 0.7, 0.3, -0.2, 0.5])
    T_pp = pp.se3(torch.tensor(xi_pp, dtype=torch.float64)).Exp().matrix().numpy()
    np.testing.assert_allclose(T_pp, gtsam.Pose3.Expmap(xi_gtsam).matrix(), atol=1e-12)
    np.testing.assert_array_equal(cv.tangent_pypose_to_gtsam(xi_pp), xi_gtsam)
    # logs agree too, after the permutation
    T = random_pose(rng)
    log_pp = cv.se3_lietensor_from_matrix(T).Log().numpy()
    np.testing.assert_allclose(cv.tangent_pypose_to_gtsam(log_pp), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-9)


def test_information_permutation_preserves_the_quadratic_form(rng):
    A = rng.normal(size=(6, 6))
    info_gtsam = A @ A.T + np.eye(6)
    e_gtsam = rng.normal(size=6)
    info_pp = cv.information_gtsam_to_pypose(info_gtsam)
    e_pp = cv.tangent_gtsam_to_pypose(e_gtsam)
    assert np.isclose(e_gtsam @ info_gtsam @ e_gtsam, e_pp @ info_pp @ e_pp)
    np.testing.assert_array_equal(cv.information_pypose_to_gtsam(info_pp), info_gtsam)


def test_quaternion_orders_against_gtsam(rng):
    for _ in range(10):
        R = so3_exp(rng.normal(size=3))
        rot = gtsam.Rot3(R)
        q_wxyz = rotmat_to_quat_wxyz(R)
        np.testing.assert_allclose(q_wxyz, cv.quat_wxyz_from_rot3(rot), atol=1e-12)
        # gtsam.Rot3.Quaternion takes w first
        np.testing.assert_allclose(cv.rot3_from_quat_wxyz(q_wxyz).matrix(), R, atol=1e-12)
        np.testing.assert_allclose(quat_wxyz_to_rotmat(q_wxyz), R, atol=1e-12)
        q_xyzw = rotmat_to_quat_xyzw(R)
        np.testing.assert_array_equal(q_xyzw, np.roll(q_wxyz, -1))
        np.testing.assert_allclose(quat_xyzw_to_rotmat(q_xyzw), R, atol=1e-12)
        assert q_wxyz[0] >= 0


def test_pypose_so3_data_is_quat_xyzw(rng):
    R = so3_exp(rng.normal(size=3))
    X = cv.so3_lietensor_from_matrix(R)
    np.testing.assert_allclose(X.matrix().numpy(), R, atol=1e-12)
    np.testing.assert_allclose(X.tensor().numpy(), rotmat_to_quat_xyzw(R), atol=1e-12)
    np.testing.assert_allclose(cv.matrix_from_so3_lietensor(X), R, atol=1e-12)


def test_pose3_numpy_lietensor_roundtrips(rng):
    T = np.stack([random_pose(rng) for _ in range(5)])
    X = cv.se3_lietensor_from_matrix(T)
    assert X.shape == (5, 7)
    np.testing.assert_allclose(X.matrix().numpy(), T, atol=1e-12)
    np.testing.assert_allclose(cv.matrix_from_se3_lietensor(X), T, atol=1e-12)
    np.testing.assert_allclose(X.tensor()[:, :3].numpy(), T[:, :3, 3])  # data = [t, quat_xyzw]
    poses = cv.poses_to_pose3_list(T)
    np.testing.assert_allclose(cv.pose3_list_to_poses(poses), T, atol=1e-12)
    np.testing.assert_allclose(cv.matrix_from_pose3(cv.pose3_from_se3_lietensor(X[0])), T[0], atol=1e-12)
    np.testing.assert_allclose(cv.se3_lietensor_from_pose3(poses[1]).matrix().numpy(), T[1], atol=1e-12)


def test_frame_naming_composes(rng):
    T_world_body, T_body_cam0 = random_pose(rng), random_pose(rng)
    p_cam0 = rng.normal(size=3)
    T_world_cam0 = T_world_body @ T_body_cam0
    p_world = T_world_cam0[:3, :3] @ p_cam0 + T_world_cam0[:3, 3]
    via_body = T_world_body[:3, :3] @ (T_body_cam0[:3, :3] @ p_cam0 + T_body_cam0[:3, 3]) + T_world_body[:3, 3]
    np.testing.assert_allclose(p_world, via_body, atol=1e-12)
    np.testing.assert_allclose(invert_se3(T_world_cam0) @ T_world_cam0, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(
        cv.matrix_from_pose3(gtsam.Pose3(T_world_body).compose(gtsam.Pose3(T_body_cam0))), T_world_cam0, atol=1e-12
    )


def test_navstate_tangent_order_is_rotation_position_velocity(rng):
    T = random_pose(rng)
    v = rng.normal(size=3)
    state = cv.navstate_from_numpy(T, v)
    T_back, v_back = cv.numpy_from_navstate(state)
    np.testing.assert_allclose(T_back, T, atol=1e-12)
    np.testing.assert_allclose(v_back, v, atol=1e-12)
    # moving only the first three tangent entries changes only the rotation
    moved = state.retract(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(moved.position(), state.position(), atol=1e-12)
    np.testing.assert_allclose(moved.velocity(), state.velocity(), atol=1e-12)
    moved = state.retract(np.array([0, 0, 0, 0, 0, 0, 0.0, 0.0, 0.5]))
    np.testing.assert_allclose(moved.position(), state.position(), atol=1e-12)
    assert not np.allclose(moved.velocity(), state.velocity())


def test_imu_bias_vector_is_acc_then_gyro():
    bias = cv.imu_bias_from_numpy(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
    np.testing.assert_array_equal(bias.vector(), [1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(bias.accelerometer(), [1, 2, 3])
    np.testing.assert_array_equal(bias.gyroscope(), [4, 5, 6])


def test_compose_chain_for_poses_and_rotations(rng):
    from islam_gtsam.geometry.lie import compose_chain

    T0, deltas = random_pose(rng), np.stack([random_pose(rng) for _ in range(4)])
    chained = compose_chain(T0, deltas)
    assert chained.shape == (5, 4, 4)
    np.testing.assert_allclose(chained[0], T0)
    np.testing.assert_allclose(chained[-1], T0 @ deltas[0] @ deltas[1] @ deltas[2] @ deltas[3], atol=1e-12)
    R = compose_chain(np.eye(3), deltas[:, :3, :3])
    np.testing.assert_allclose(R[2], deltas[0, :3, :3] @ deltas[1, :3, :3], atol=1e-12)
    assert compose_chain(T0, np.zeros((0, 4, 4))).shape == (1, 4, 4)
