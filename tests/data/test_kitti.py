"""KITTI readers: the real 06 excerpt, an odometry folder with the real 06 calibration, a raw drive
with known OXTS / calibration numbers, and gtsam's real KITTI IMU log."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from islam_gtsam.data.kitti import (
    read_gtsam_kitti_imu,
    read_gtsam_kitti_imu_metadata,
    read_kitti_odometry,
    read_kitti_raw,
)
from islam_gtsam.errors import IslamError
from tests.data.builders import texture
from tests.data.test_euroc import vertical_offsets_px

KITTI_06_CALIB = """P0: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 0.000000000000e+00 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 -3.798145000000e+02 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 4.688783000000e+01 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 1.178601000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 6.203223000000e-03
P3: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 -3.334597000000e+02 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 1.930130000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.318498000000e-03
Tr: -1.857739385241e-03 -9.999659513510e-01 -8.039975204516e-03 -4.784029760483e-03 -6.481465826011e-03 8.051860151134e-03 -9.999466081774e-01 -7.337429464231e-02 9.999773098287e-01 -1.805528627661e-03 -6.496203536139e-03 -3.339968064433e-01
"""


# ------------------------------------------------------------------ the real 06 excerpt
@pytest.mark.data
def test_real_06_frames(real_data):
    folder = real_data("kitti/06_frames")
    seq = read_kitti_odometry(folder)
    assert seq.format == "kitti" and len(seq) == 5 and seq.imu is None
    np.testing.assert_array_equal(seq.metadata["frame_index"], [1, 12, 13, 435, 436])
    assert seq.baseline_m == pytest.approx(0.537, abs=0.001)
    assert seq.baseline_m == pytest.approx(379.8145 / 707.0912, abs=1e-6)
    assert (seq.camera.width_px, seq.camera.height_px, seq.camera.fx) == (1226, 370, 707.0912)
    np.testing.assert_array_equal(seq.T_body_cam0, np.eye(4))
    times_s = np.loadtxt(folder / "06_times.txt")
    np.testing.assert_allclose(seq.t_ns * 1e-9, times_s[[1, 12, 13, 435, 436]], atol=1e-9)
    poses = np.loadtxt(folder / "06_poses.txt").reshape(-1, 3, 4)
    at_frames = seq.groundtruth_at_frames()
    assert len(at_frames) == 5
    # atol 1e-6: the file's rotations have 7 digits and interpolation re-orthonormalizes them
    np.testing.assert_allclose(at_frames.T_world_body[:, :3, :], poses[[1, 12, 13, 435, 436]], atol=1e-6)
    np.testing.assert_array_equal(
        seq.groundtruth.T_world_body[[1, 12, 13, 435, 436], :3, :], poses[[1, 12, 13, 435, 436]]
    )
    left = seq.left(0)
    assert left.shape == (370, 1226) and left.dtype == np.uint8
    with pytest.raises(IslamError, match="frame 1 has no right image"):
        seq.stereo(0)
    # frame 12 has both images: rectified, so matched rows agree and disparities are positive
    left, right = seq.stereo(1)
    dy, dx = vertical_offsets_px(left, right)
    assert len(dy) > 100 and np.median(np.abs(dy)) < 0.5 and np.percentile(np.abs(dy), 90) < 1.5  # measured 0.33, 0.91
    assert np.median(dx) > 0
    sub = seq.subset(start=2, count=2)
    np.testing.assert_array_equal(sub.metadata["frame_index"], [13, 435])
    assert sub.left(1).shape == (370, 1226)


def write_kitti_odometry(root: Path, rng: np.random.Generator, real_06: Path, n: int = 3) -> Path:
    """dataset/sequences/06 with the real 06 calibration, times and poses of its first n frames."""
    seq = root / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in range(n):
            cv2.imwrite(str(seq / cam / f"{i:06d}.png"), texture(rng, 37, 122))
    (seq / "calib.txt").write_text(KITTI_06_CALIB)
    (seq / "times.txt").write_text("".join((real_06 / "06_times.txt").read_text().splitlines(True)[:n]))
    (root / "poses").mkdir()
    (root / "poses" / "06.txt").write_text("".join((real_06 / "06_poses.txt").read_text().splitlines(True)[:n]))
    return seq


@pytest.mark.data
def test_odometry_layout_with_real_calibration(tmp_path, rng, real_data):
    real_06 = real_data("kitti/06_frames")
    seq_dir = write_kitti_odometry(tmp_path, rng, real_06)
    seq = read_kitti_odometry(seq_dir)
    assert len(seq) == 3 and (seq.camera.width_px, seq.camera.height_px) == (122, 37)
    assert seq.baseline_m == pytest.approx(0.53715, abs=1e-5)
    assert (seq.camera.fx, seq.camera.cx, seq.camera.cy) == (707.0912, 601.8873, 183.1104)
    np.testing.assert_array_equal(seq.t_ns, [0, 104498900, 207793500])
    np.testing.assert_allclose(
        seq.groundtruth.T_world_body[:, :3, :], np.loadtxt(real_06 / "06_poses.txt")[:3].reshape(3, 3, 4), atol=0
    )
    left, right = seq.stereo(2)
    assert left.shape == right.shape == (37, 122)


@pytest.mark.data
def test_odometry_bad_input(tmp_path, rng, real_data):
    seq_dir = write_kitti_odometry(tmp_path, rng, real_data("kitti/06_frames"))
    (seq_dir / "image_1" / "000002.png").unlink()
    with pytest.raises(IslamError, match="stereo count mismatch: image_0 has 3 images, image_1 2"):
        read_kitti_odometry(seq_dir)
    cv2.imwrite(str(seq_dir / "image_1" / "000002.png"), texture(rng, 37, 122))
    (seq_dir / "times.txt").write_text("0.0\n0.2\n0.1\n")
    with pytest.raises(IslamError, match="times.txt:3: timestamp .* is not after"):
        read_kitti_odometry(seq_dir)
    (seq_dir / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (seq_dir / "calib.txt").write_text(KITTI_06_CALIB.replace("P1:", "Q1:"))
    with pytest.raises(IslamError, match="calib.txt: needs 'P1:' with 12 numbers"):
        read_kitti_odometry(seq_dir)


KITTI_00_CALIB = """P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
"""


@pytest.mark.data
@pytest.mark.slow
def test_full_length_sequence_00_opens_lazily(tmp_path, rng, real_data, monkeypatch):
    """All 4541 frames of KITTI 00 (images linked to one tiny PNG) with the real ground truth and stamps."""
    import os

    from islam_gtsam.data import kitti

    poses_dir = real_data("kitti/poses")
    n = 4541
    seq_dir = tmp_path / "sequences" / "00"
    one = tmp_path / "one.png"
    cv2.imwrite(str(one), texture(rng, 8, 8))
    for cam in ("image_0", "image_1"):
        (seq_dir / cam).mkdir(parents=True)
        for i in range(n):
            os.symlink(one, seq_dir / cam / f"{i:06d}.png")
    (seq_dir / "calib.txt").write_text(KITTI_00_CALIB)
    (seq_dir / "times.txt").write_text((poses_dir / "00_times.txt").read_text())
    (tmp_path / "poses").mkdir()
    os.symlink(poses_dir / "00.txt", tmp_path / "poses" / "00.txt")
    reads = []
    original = kitti.read_gray
    monkeypatch.setattr(kitti, "read_gray", lambda path: reads.append(path) or original(path))
    seq = read_kitti_odometry(seq_dir)
    assert len(seq) == n and len(reads) == 1  # only the first image, for its size
    assert seq.baseline_m == pytest.approx(0.5372, abs=1e-4)
    ref = np.loadtxt(poses_dir / "00.txt")
    np.testing.assert_array_equal(seq.groundtruth.T_world_body[[0, -1], :3, :].reshape(2, 12), ref[[0, -1]])
    assert seq.duration_s == pytest.approx(np.loadtxt(poses_dir / "00_times.txt")[-1], abs=1e-9)
    assert seq.frame_rate_hz == pytest.approx(10.0, abs=0.5)
    sub = seq.subset(start=4000, count=3, stride=100)
    assert len(sub) == 3 and sub.left(2).shape == (8, 8)


# ------------------------------------------------------------------ KITTI raw
def _rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _write_R_T(path: Path, T: np.ndarray) -> None:
    path.write_text(
        "calib_time: 25-May-2012 16:47:16\n"
        "R: " + " ".join(f"{v:.12e}" for v in T[:3, :3].reshape(-1)) + "\n"
        "T: " + " ".join(f"{v:.12e}" for v in T[:3, 3]) + "\n"
    )


def _stamp(base_s: int, offset_ns: int) -> str:
    """'2011-09-26 13:02:SS.fffffffff' for 13:02:00 + base_s seconds + offset_ns."""
    total = base_s * 1_000_000_000 + offset_ns
    sec, frac = divmod(total, 1_000_000_000)
    return f"2011-09-26 13:{2 + sec // 60:02d}:{sec % 60:02d}.{frac:09d}"


def _packet(i: int) -> np.ndarray:
    """A known OXTS packet (30 values) for sample i."""
    p = np.zeros(30)
    p[0:6] = [49.0 + 1e-6 * i, 8.4 + 2e-6 * i, 110.0 + 0.01 * i, 0.01 * i, -0.02 * i, 0.5 + 0.03 * i]
    p[6:11] = [1.0 + i, 2.0 + i, 3.0, 4.0, 5.0 + i]  # vn ve vf vl vu
    p[14:17] = [0.1 * i, 0.2, 9.8]  # af al au
    p[20:23] = [0.01, 0.02 * i, 0.03]  # wf wl wu
    p[23:30] = [0.1, 0.1, 4, 10, 5, 5, 6]
    return p


def write_kitti_raw(date_dir: Path, rng: np.random.Generator, n_images: int = 3, extract: bool = False) -> dict:
    drive = date_dir / "2011_09_26_drive_0001_sync"
    t_img = [i * 100_000_000 + 3_389_445 for i in range(n_images)]
    for cam in ("image_00", "image_01"):
        (drive / cam / "data").mkdir(parents=True)
        for i in range(n_images):
            cv2.imwrite(str(drive / cam / "data" / f"{i:010d}.png"), texture(rng, 30, 80))
        (drive / cam / "timestamps.txt").write_text("".join(_stamp(25, t) + "\n" for t in t_img))

    def write_oxts(folder: Path, step_ns: int, count: int) -> None:
        (folder / "data").mkdir(parents=True)
        for i in range(count):
            (folder / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.10g}" for v in _packet(i)) + "\n")
        (folder / "timestamps.txt").write_text("".join(_stamp(25, i * step_ns) + "\n" for i in range(count)))

    write_oxts(drive / "oxts", 100_000_000, n_images)
    if extract:
        write_oxts(date_dir / "2011_09_26_drive_0001_extract" / "oxts", 10_000_000, 10 * n_images)
    T_velo_imu = _rigid([0.01, 0.02, 0.03], [-0.81, 0.32, -0.80])
    T_cam0_velo = _rigid([0.0, 0.0, 0.0], [0.0, -0.07, -0.27])
    T_cam0_velo[:3, :3] = (
        np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        @ Rotation.from_rotvec([0.001, -0.002, 0.003]).as_matrix()
    )
    R_rect = Rotation.from_rotvec([0.004, 0.0, -0.001]).as_matrix()
    _write_R_T(date_dir / "calib_imu_to_velo.txt", T_velo_imu)
    _write_R_T(date_dir / "calib_velo_to_cam.txt", T_cam0_velo)
    fx, cx, cy, b = 721.5377, 40.5, 15.5, 0.5327
    P0 = [fx, 0, cx, 0, 0, fx, cy, 0, 0, 0, 1, 0]
    P1 = [fx, 0, cx, -fx * b, 0, fx, cy, 0, 0, 0, 1, 0]
    (date_dir / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        "S_00: 1.392000e+03 5.120000e+02\n"
        "S_rect_00: 8.000000e+01 3.000000e+01\n"
        "R_rect_00: " + " ".join(f"{v:.12e}" for v in R_rect.reshape(-1)) + "\n"
        "P_rect_00: " + " ".join(f"{v:.12e}" for v in P0) + "\n"
        "P_rect_01: " + " ".join(f"{v:.12e}" for v in P1) + "\n"
    )
    return dict(drive=drive, T_velo_imu=T_velo_imu, T_cam0_velo=T_cam0_velo, R_rect=R_rect, fx=fx, b=b, t_img=t_img)


def test_raw_drive_known_numbers(tmp_path, rng):
    w = write_kitti_raw(tmp_path / "2011_09_26", rng)
    seq = read_kitti_raw(w["drive"], max_imu_gap_s=0.11)  # the synced OXTS is 10 Hz
    assert seq.format == "kitti_raw" and len(seq) == 3
    t0 = int(datetime(2011, 9, 26, 13, 2, 25, tzinfo=UTC).timestamp()) * 1_000_000_000
    np.testing.assert_array_equal(seq.t_ns, np.array(w["t_img"]) + t0)
    assert seq.baseline_m == pytest.approx(w["b"], abs=1e-9) and seq.camera.fx == w["fx"]
    assert (seq.camera.width_px, seq.camera.height_px) == (80, 30)
    # A point given in the IMU frame, carried by hand through imu -> velo -> cam0 -> rectified cam0.
    p_imu = np.array([1.5, -0.4, 0.7])
    p_velo = w["T_velo_imu"][:3, :3] @ p_imu + w["T_velo_imu"][:3, 3]
    p_cam0 = w["T_cam0_velo"][:3, :3] @ p_velo + w["T_cam0_velo"][:3, 3]
    p_rect0 = w["R_rect"] @ p_cam0
    np.testing.assert_allclose(np.linalg.solve(seq.T_body_cam0, np.append(p_imu, 1.0))[:3], p_rect0, atol=1e-9)
    # IMU columns: gyro (wf, wl, wu), accel (af, al, au)
    packets = np.stack([_packet(i) for i in range(3)])
    np.testing.assert_allclose(seq.imu.gyro_rad_s, packets[:, 20:23], rtol=1e-9)
    np.testing.assert_allclose(seq.imu.accel_m_s2, packets[:, 14:17], rtol=1e-9)
    # Ground truth: ENU metric offsets from lat/lon/alt, rotation Rz(yaw) Ry(pitch) Rx(roll), v = (ve, vn, vu).
    gt = seq.groundtruth
    np.testing.assert_allclose(gt.T_world_body[0, :3, 3], 0.0, atol=1e-9)
    lat0 = math.radians(49.0)
    for i in (1, 2):
        north = 6378137.0 * math.radians(1e-6 * i)  # Mercator with scale cos(lat0) is metric near lat0
        east = 6378137.0 * math.cos(lat0) * math.radians(2e-6 * i)
        np.testing.assert_allclose(gt.T_world_body[i, :3, 3], [east, north, 0.01 * i], atol=2e-4)
        R_ref = Rotation.from_euler("ZYX", [0.5 + 0.03 * i, -0.02 * i, 0.01 * i]).as_matrix()
        np.testing.assert_allclose(gt.T_world_body[i, :3, :3], R_ref, atol=1e-12)
    np.testing.assert_allclose(gt.v_world, packets[:, [7, 6, 10]])
    np.testing.assert_array_equal(seq.gravity_world, [0.0, 0.0, -9.81])


def test_raw_prefers_100hz_extract_and_checks_gaps(tmp_path, rng):
    w = write_kitti_raw(tmp_path / "2011_09_26", rng, extract=True)
    seq = read_kitti_raw(w["drive"])
    assert len(seq.imu) == 30 and seq.imu.rate_hz == pytest.approx(100.0)
    assert "_extract" in seq.metadata["oxts"]
    only_sync = write_kitti_raw(tmp_path / "other" / "2011_09_26", rng)
    with pytest.raises(IslamError, match=r"oxts: IMU gap of 0.100 s .* data.max_imu_gap_s=0.05"):
        read_kitti_raw(only_sync["drive"])


def test_raw_without_oxts_has_no_imu_or_groundtruth(tmp_path, rng, caplog):
    import shutil

    w = write_kitti_raw(tmp_path / "2011_09_26", rng)
    shutil.rmtree(w["drive"] / "oxts")
    seq = read_kitti_raw(w["drive"])
    assert seq.imu is None and seq.groundtruth is None and len(seq) == 3
    assert "no oxts/ folder" in caplog.text


def test_raw_bad_input(tmp_path, rng):
    w = write_kitti_raw(tmp_path / "2011_09_26", rng)
    (w["drive"] / "oxts" / "data" / "0000000001.txt").unlink()
    with pytest.raises(IslamError, match="oxts: 2 packets in data/ for 3 timestamps"):
        read_kitti_raw(w["drive"], max_imu_gap_s=1.0)
    (tmp_path / "2011_09_26" / "calib_velo_to_cam.txt").unlink()
    with pytest.raises(IslamError, match="calib_velo_to_cam.txt: file not found"):
        read_kitti_raw(w["drive"], max_imu_gap_s=1.0)
    stamps = w["drive"] / "image_00" / "timestamps.txt"
    stamps.write_text(stamps.read_text().replace("2011-09-26 13:02:25", "26/09/2011 13:02:25", 1))
    with pytest.raises(IslamError, match="timestamps.txt:1: expected 'YYYY-MM-DD HH:MM:SS.fffffffff'"):
        read_kitti_raw(w["drive"], max_imu_gap_s=1.0)


# ------------------------------------------------------------------ gtsam's real KITTI IMU
def test_gtsam_kitti_imu_file():
    import gtsam

    path = gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")
    imu = read_gtsam_kitti_imu()
    raw = np.loadtxt(path, skiprows=1)  # Time dt accelXYZ omegaXYZ
    assert len(imu) == len(raw) - 1 == 46967  # the start-up row (1.9 s before the rest) is dropped
    assert imu.t_ns[0] == 46536397971133 and imu.t_ns.dtype == np.int64  # exact from '46536.397971133'
    np.testing.assert_allclose(imu.t_ns * 1e-9, raw[1:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.diff(imu.t_ns) * 1e-9, raw[2:, 1], atol=1e-8)  # the file's own dt column
    np.testing.assert_allclose(imu.accel_m_s2, raw[1:, 2:5])
    np.testing.assert_allclose(imu.gyro_rad_s, raw[1:, 5:8])
    assert imu.rate_hz == pytest.approx(100.0, abs=0.1)
    assert np.mean(np.linalg.norm(imu.accel_m_s2, axis=1)) == pytest.approx(9.8, abs=0.3)  # specific force
    meta = read_gtsam_kitti_imu_metadata()
    assert meta["AccelerometerSigma"] == 0.01 and meta["GyroscopeSigma"] == 0.000175
    assert meta["AverageDeltaT"] == pytest.approx(np.median(np.diff(imu.t_ns)) * 1e-9, rel=0.01)
