"""Lie-group helpers (numpy) and the one module converting gtsam <-> numpy <-> torch/pypose.

Conventions (DESIGN.md section 4): `T_a_b` maps points of frame b into frame a; gtsam Pose3
tangents are [omega, v] (rotation first), pypose se3 are [tau, phi] (translation first);
quaternion order is in the name (`quat_wxyz`, `quat_xyzw`).
"""

from islam_gtsam.geometry.lie import (
    compose_chain,
    hat,
    invert_se3,
    make_se3,
    quat_wxyz_to_rotmat,
    quat_xyzw_to_rotmat,
    rotmat_to_quat_wxyz,
    rotmat_to_quat_xyzw,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
)

__all__ = [
    "compose_chain",
    "hat",
    "invert_se3",
    "make_se3",
    "quat_wxyz_to_rotmat",
    "quat_xyzw_to_rotmat",
    "rotmat_to_quat_wxyz",
    "rotmat_to_quat_xyzw",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
]
