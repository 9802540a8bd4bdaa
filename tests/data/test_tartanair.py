"""TartanAir reader on small folders with known NED poses and IMU logs.

The frame conversions are checked by physical facts, not by re-running the reader's formula:
a level camera looking north looks along world +x, its 'down' is world -z, NED altitude is
world +z, and a static body's specific force cancels gravity in the world frame.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from islam_gtsam.data.tartanair import read_tartanair
from islam_gtsam.errors import IslamError
from tests.data.builders import texture

G = 9.81


def write_tartanair(root: Path, rng: np.random.Generator, pose_ned: np.ndarray) -> Path:
    """image_left/NNNNNN_left.png, image_right/NNNNNN_right.png and pose_left.txt (NED, t + quat_xyzw)."""
    for side in ("left", "right"):
        (root / f"image_{side}").mkdir(parents=True)
        for i in range(len(pose_ned)):
            cv2.imwrite(str(root / f"image_{side}" / f"{i:06d}_{side}.png"), texture(rng, 48, 64))
    np.savetxt(root / "pose_left.txt", pose_ned)
    return root


def ned_rows(positions_ned: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Rows 'tx ty tz qx qy qz qw' of a level camera body (x fwd, y right, z down) yawed about NED down."""
    quat_xyzw = Rotation.from_euler("z", np.asarray(yaw_rad)[:, None]).as_quat()
    return np.hstack([positions_ned, quat_xyzw])


def test_frames_poses_and_calibration(tmp_path, rng):
    pose = ned_rows(
        np.array([[0.0, 0, -5], [1.0, 0, -5], [2.0, 0.5, -5], [3.0, 1, -6]]), np.array([0, 0, 0, np.pi / 2])
    )
    seq = read_tartanair(write_tartanair(tmp_path / "P000", rng, pose))
    assert seq.format == "tartanair" and len(seq) == 4
    np.testing.assert_array_equal(seq.t_ns, [0, 100_000_000, 200_000_000, 300_000_000])
    cam = seq.camera  # 90 deg horizontal FoV at the written 64x48
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width_px, cam.height_px) == (32, 32, 32, 24, 64, 48)
    assert seq.baseline_m == 0.25 and seq.imu is None
    T = seq.groundtruth.T_world_body
    # altitude 5 m (NED z = -5) is world z = +5; north stays +x; east is world -y
    np.testing.assert_allclose(T[:, :3, 3], [[0, 0, 5], [1, 0, 5], [2, -0.5, 5], [3, -1, 6]], atol=1e-12)
    R0 = T[0, :3, :3]
    np.testing.assert_allclose(R0[:, 2], [1, 0, 0], atol=1e-12)  # optical z (forward) looks north
    np.testing.assert_allclose(R0[:, 1], [0, 0, -1], atol=1e-12)  # optical y (image down) is world down
    np.testing.assert_allclose(R0[:, 0], [0, -1, 0], atol=1e-12)  # optical x (image right) is east = -y
    np.testing.assert_allclose(T[3, :3, 2], [0, -1, 0], atol=1e-12)  # yawed 90 deg: looks east
    assert np.linalg.det(T[:, :3, :3]).min() == pytest.approx(1.0)
    left, right = seq.stereo(0)
    assert left.shape == (48, 64) and right.dtype == np.uint8


def test_imu_v2_layout_static_cancels_gravity(tmp_path, rng):
    pose = ned_rows(np.zeros((3, 3)), np.array([0.3, 0.3, 0.3]))
    root = write_tartanair(tmp_path / "P001", rng, pose)
    (root / "imu").mkdir()
    m = 30  # 100 Hz, 10 per frame
    acc_frd = np.tile([0.0, 0.0, -G], (m, 1))  # level, static: specific force points up (-down)
    gyro_frd = np.tile([0.0, 0.0, 0.2], (m, 1))  # yaw rate about the down axis
    np.save(root / "imu" / "acc.npy", acc_frd)
    np.save(root / "imu" / "gyro.npy", gyro_frd)
    seq = read_tartanair(root)
    assert len(seq.imu) == m and seq.imu.rate_hz == pytest.approx(100.0)
    R = seq.groundtruth.T_world_body[0, :3, :3]
    np.testing.assert_allclose(R @ seq.imu.accel_m_s2[0] + seq.gravity_world, 0.0, atol=1e-12)
    np.testing.assert_allclose(seq.imu.gyro_rad_s[0], [0.0, 0.2, 0.0], atol=1e-12)  # down = optical +y
    np.save(root / "imu" / "imu_time.npy", np.arange(m) * 0.01 + 0.005)
    np.testing.assert_array_equal(read_tartanair(root).imu.t_ns[:2], [5_000_000, 15_000_000])


def test_imu_islam_layout_restores_gravity(tmp_path, rng):
    pose = ned_rows(np.zeros((3, 3)), np.array([0.0, 0.5, 1.0]))
    root = write_tartanair(tmp_path / "P002", rng, pose)
    (root / "imu").mkdir()
    np.save(root / "imu" / "accel_left.npy", np.zeros((3, 3)))  # static, gravity removed
    np.save(root / "imu" / "gyro_left.npy", np.zeros((3, 3)))
    np.save(root / "imu" / "vel_left.npy", np.array([[1.0, 2.0, 3.0]] * 3))  # optical-convention world
    with pytest.raises(IslamError, match="IMU gap of 0.100 s"):
        read_tartanair(root)  # one sample per frame (10 Hz) exceeds the default 0.05 s
    seq = read_tartanair(root, max_imu_gap_s=0.11)
    for k in range(3):
        R = seq.groundtruth.T_world_body[k, :3, :3]
        np.testing.assert_allclose(R @ seq.imu.accel_m_s2[k] + seq.gravity_world, 0.0, atol=1e-12)
    # optical world (x=east, y=down, z=north) -> z-up world (x north, y west, z up)
    np.testing.assert_allclose(seq.groundtruth.v_world[0], [3.0, -1.0, -2.0], atol=1e-12)


def test_full_size_intrinsics_and_size_check(tmp_path, rng):
    root = tmp_path / "P004"
    for side in ("left", "right"):
        (root / f"image_{side}").mkdir(parents=True)
        for i in range(2):
            cv2.imwrite(str(root / f"image_{side}" / f"{i:06d}_{side}.png"), np.zeros((480, 640), np.uint8))
    seq = read_tartanair(root)
    cam = seq.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width_px, cam.height_px) == (320, 320, 320, 240, 640, 480)
    assert seq.groundtruth is None
    cv2.imwrite(str(root / "image_right" / "000001_right.png"), np.zeros((48, 64), np.uint8))
    seq.stereo(0)
    with pytest.raises(IslamError, match="000001_right.png: image is 64x48, the sequence's first frame is 640x480"):
        seq.stereo(1)


def test_bad_input(tmp_path, rng):
    root = write_tartanair(tmp_path / "P003", rng, ned_rows(np.zeros((3, 3)), np.zeros(3)))
    (root / "image_right" / "000002_right.png").unlink()
    with pytest.raises(IslamError, match="stereo count mismatch: image_left has 3 images, image_right 2"):
        read_tartanair(root)
    cv2.imwrite(str(root / "image_right" / "000002_right.png"), texture(rng, 48, 64))
    np.savetxt(root / "pose_left.txt", ned_rows(np.zeros((2, 3)), np.zeros(2)))
    with pytest.raises(IslamError, match="pose_left.txt: 2 poses for 3 frames"):
        read_tartanair(root)
    (root / "pose_left.txt").write_text("1 2 3\n")
    with pytest.raises(IslamError, match="pose_left.txt: expected 7 numbers per line"):
        read_tartanair(root)
