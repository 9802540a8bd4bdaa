"""The ONE module that converts between gtsam, numpy and torch / pypose.

Tangent orders (DESIGN.md section 4), stated at every crossing:
- gtsam Pose3 local coordinates: [omega(3), v(3)]  (rotation first)
- pypose se3 / LieTensor SE3 tangents: [tau(3), phi(3)] (translation first)
- gtsam NavState: [dR(3), dp(3), dv(3)]
- gtsam imuBias.ConstantBias vector: [acc(3), gyro(3)]
- pypose SE3 LieTensor data: [tx, ty, tz, qx, qy, qz, qw] (quat_xyzw)
Both libraries use the same SE(3) exponential; only the order of the 6 components differs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from islam_gtsam.geometry.lie import make_se3, quat_xyzw_to_rotmat, rotmat_to_quat_xyzw

if TYPE_CHECKING:  # torch and gtsam are imported lazily so numpy-only users stay light
    import gtsam
    import torch

# Permutation between the 6-D tangent orders: x_pypose = x_gtsam[GTSAM_TO_PYPOSE].
GTSAM_TO_PYPOSE = np.array([3, 4, 5, 0, 1, 2])
PYPOSE_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])  # the permutation is its own inverse


# ---------------------------------------------------------------- gtsam <-> numpy
def pose3_from_matrix(T: np.ndarray) -> "gtsam.Pose3":
    """numpy [4, 4] -> gtsam.Pose3 (rotation re-orthonormalized by gtsam's Rot3 constructor)."""
    import gtsam

    T = np.asarray(T, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy())


def matrix_from_pose3(pose: "gtsam.Pose3") -> np.ndarray:
    """gtsam.Pose3 -> numpy [4, 4]."""
    return np.asarray(pose.matrix(), dtype=np.float64)


def rot3_from_matrix(R: np.ndarray) -> "gtsam.Rot3":
    """numpy [3, 3] -> gtsam.Rot3."""
    import gtsam

    return gtsam.Rot3(np.asarray(R, dtype=np.float64))


def matrix_from_rot3(rot: "gtsam.Rot3") -> np.ndarray:
    """gtsam.Rot3 -> numpy [3, 3]."""
    return np.asarray(rot.matrix(), dtype=np.float64)


def rot3_from_quat_wxyz(quat_wxyz: np.ndarray) -> "gtsam.Rot3":
    """(w, x, y, z) -> gtsam.Rot3 (gtsam.Rot3.Quaternion takes w first)."""
    import gtsam

    w, x, y, z = (float(c) for c in np.asarray(quat_wxyz, dtype=np.float64))
    return gtsam.Rot3.Quaternion(w, x, y, z)


def quat_wxyz_from_rot3(rot: "gtsam.Rot3") -> np.ndarray:
    """gtsam.Rot3 -> (w, x, y, z) with w >= 0."""
    quat: Any = rot.toQuaternion()  # gtsam's stubs do not declare Eigen's Quaternion
    q = np.asarray(quat.coeffs(), dtype=np.float64)  # Eigen coeffs are xyzw
    q = np.concatenate([q[3:], q[:3]])
    return -q if q[0] < 0 else q


def navstate_from_numpy(T_world_body: np.ndarray, v_world: np.ndarray) -> "gtsam.NavState":
    """Pose [4, 4] and world velocity [3] -> gtsam.NavState (tangent [dR, dp, dv])."""
    import gtsam

    return gtsam.NavState(pose3_from_matrix(T_world_body), np.asarray(v_world, dtype=np.float64))


def numpy_from_navstate(state: "gtsam.NavState") -> tuple[np.ndarray, np.ndarray]:
    """gtsam.NavState -> (T_world_body [4, 4], v_world [3])."""
    return matrix_from_pose3(state.pose()), np.asarray(state.velocity(), dtype=np.float64)


def imu_bias_from_numpy(b_acc: np.ndarray, b_gyro: np.ndarray) -> "gtsam.imuBias.ConstantBias":
    """Accelerometer and gyro biases [3] each -> ConstantBias (its vector is [acc, gyro])."""
    import gtsam

    return gtsam.imuBias.ConstantBias(np.asarray(b_acc, float), np.asarray(b_gyro, float))


# ---------------------------------------------------------------- tangent orders
def tangent_gtsam_to_pypose(xi_gtsam: np.ndarray) -> np.ndarray:
    """[..., 6] [omega, v] -> [..., 6] [tau, phi]."""
    return np.asarray(xi_gtsam)[..., GTSAM_TO_PYPOSE]


def tangent_pypose_to_gtsam(xi_pypose: np.ndarray) -> np.ndarray:
    """[..., 6] [tau, phi] -> [..., 6] [omega, v]."""
    return np.asarray(xi_pypose)[..., PYPOSE_TO_GTSAM]


def information_gtsam_to_pypose(info_gtsam: np.ndarray) -> np.ndarray:
    """6x6 information (or covariance) in gtsam order -> pypose order: P @ I @ P^T."""
    info = np.asarray(info_gtsam)
    return info[..., GTSAM_TO_PYPOSE, :][..., :, GTSAM_TO_PYPOSE]


def information_pypose_to_gtsam(info_pypose: np.ndarray) -> np.ndarray:
    """6x6 information (or covariance) in pypose order -> gtsam order."""
    info = np.asarray(info_pypose)
    return info[..., PYPOSE_TO_GTSAM, :][..., :, PYPOSE_TO_GTSAM]


# ---------------------------------------------------------------- numpy <-> torch / pypose
def se3_lietensor_from_matrix(
    T: np.ndarray, dtype: "torch.dtype | None" = None, device: "torch.device | str" = "cpu"
) -> "torch.Tensor":
    """numpy [..., 4, 4] -> pypose SE3 LieTensor [..., 7] ([t, quat_xyzw])."""
    import pypose as pp
    import torch

    T = np.asarray(T, dtype=np.float64)
    data = np.concatenate([T[..., :3, 3], rotmat_to_quat_xyzw(T[..., :3, :3])], -1)
    return pp.SE3(torch.as_tensor(data, dtype=dtype or torch.float64, device=device))


def matrix_from_se3_lietensor(X: "torch.Tensor") -> np.ndarray:
    """pypose SE3 LieTensor [..., 7] -> numpy float64 [..., 4, 4] (detached)."""
    data = X.detach().cpu().double().numpy()
    data = np.asarray(data)
    return make_se3(quat_xyzw_to_rotmat(data[..., 3:]), data[..., :3])


def so3_lietensor_from_matrix(
    R: np.ndarray, dtype: "torch.dtype | None" = None, device: "torch.device | str" = "cpu"
) -> "torch.Tensor":
    """numpy [..., 3, 3] -> pypose SO3 LieTensor [..., 4] (quat_xyzw)."""
    import pypose as pp
    import torch

    q = rotmat_to_quat_xyzw(np.asarray(R, dtype=np.float64))
    return pp.SO3(torch.as_tensor(q, dtype=dtype or torch.float64, device=device))


def matrix_from_so3_lietensor(X: "torch.Tensor") -> np.ndarray:
    """pypose SO3 LieTensor [..., 4] -> numpy float64 [..., 3, 3] (detached)."""
    return quat_xyzw_to_rotmat(np.asarray(X.detach().cpu().double().numpy()))


def pose3_from_se3_lietensor(X: "torch.Tensor") -> "gtsam.Pose3":
    """A single pypose SE3 LieTensor [7] -> gtsam.Pose3."""
    return pose3_from_matrix(matrix_from_se3_lietensor(X))


def se3_lietensor_from_pose3(pose: "gtsam.Pose3", dtype: "torch.dtype | None" = None) -> "torch.Tensor":
    """gtsam.Pose3 -> pypose SE3 LieTensor [7]."""
    return se3_lietensor_from_matrix(matrix_from_pose3(pose), dtype=dtype)


def poses_to_pose3_list(T: np.ndarray) -> list["gtsam.Pose3"]:
    """numpy [N, 4, 4] -> list of gtsam.Pose3."""
    return [pose3_from_matrix(Ti) for Ti in np.asarray(T)]


def pose3_list_to_poses(poses: "list[gtsam.Pose3]") -> np.ndarray:
    """list of gtsam.Pose3 -> numpy [N, 4, 4]."""
    return np.stack([matrix_from_pose3(p) for p in poses]) if poses else np.zeros((0, 4, 4))
