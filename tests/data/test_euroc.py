"""EuRoC ASL reader: the real V1_01 excerpt (rectification checked with tracked features), the
real V1_02 IMU + gt0 excerpt (checked against each other), and simulator-style folders."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from islam_gtsam.data import euroc
from islam_gtsam.data.euroc import read_camera_yaml, read_euroc, read_groundtruth_folder, read_imu_csv, rectify_stereo
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, so3_log
from tests.data.builders import write_csv, write_euroc

V1_01 = "euroc/V1_01_easy_micro"


def vertical_offsets_px(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel left->right feature matches (Shi-Tomasi + pyramidal LK, forward-backward checked)
    -> (dy [M] = y_left - y_right, dx [M] = x_left - x_right)."""
    p = cv2.goodFeaturesToTrack(left, 500, 0.01, 8)
    q, st, _ = cv2.calcOpticalFlowPyrLK(left, right, p, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(right, left, q, None, winSize=(21, 21), maxLevel=3)
    ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - p, axis=2)[:, 0] < 0.5)
    d = (p - q)[ok, 0]
    return d[:, 1], d[:, 0]


@pytest.fixture(scope="module")
def v1_01(request):
    from islam_gtsam.paths import data_root
    from tests.conftest import _require

    return read_euroc(_require(data_root() / V1_01))


@pytest.mark.data
def test_real_v1_01_frames_rates_and_skipped_rows(real_data, caplog):
    with caplog.at_level(logging.WARNING, logger="islam_gtsam.data.euroc"):
        seq = read_euroc(real_data(V1_01))
    assert len(seq) == 95
    assert "4 rows without an image skipped" in caplog.text and "cam1/data.csv" in caplog.text
    assert seq.t_ns.dtype == np.int64 and seq.t_ns[0] == 1403715273262142976
    assert seq.frame_rate_hz == pytest.approx(20.0, abs=0.01)
    assert seq.imu.rate_hz == pytest.approx(200.0, abs=0.1) and len(seq.imu) == 29120
    assert seq.groundtruth is None  # the excerpt carries no state_groundtruth_estimate0/data.csv
    np.testing.assert_array_equal(seq.gravity_world, [0.0, 0.0, -9.81])


@pytest.mark.data
def test_real_v1_01_rectified_rows_agree_and_baseline(v1_01):
    seq = v1_01
    assert seq.baseline_m == pytest.approx(0.110, abs=0.001)
    assert seq.camera.fx == seq.camera.fy and (seq.camera.width_px, seq.camera.height_px) == (752, 480)
    mav = Path(seq.root)
    for k in (0, 94):
        left, right = seq.stereo(k)
        assert left.shape == (480, 752) and left.dtype == np.uint8
        dy, dx = vertical_offsets_px(left, right)
        assert len(dy) > 100
        assert np.median(np.abs(dy)) < 0.5 and np.percentile(np.abs(dy), 90) < 1.0
        assert np.median(dx) > 0  # points appear further left in the right image
        # The same check on the raw images fails by >5 px: the test can tell rectified from raw.
        raw = [cv2.imread(str(sorted((mav / cam / "data").glob("*.png"))[k]), 0) for cam in ("cam0", "cam1")]
        raw_dy, _ = vertical_offsets_px(*raw)
        assert np.median(np.abs(raw_dy)) > 5.0


@pytest.mark.data
def test_real_v1_01_T_body_cam0_is_the_rectified_left_camera(v1_01, real_data):
    mav = real_data(V1_01) / "mav0"
    T_B_c1 = read_camera_yaml(mav / "cam1" / "sensor.yaml").T_body_cam
    T_B_c0 = read_camera_yaml(mav / "cam0" / "sensor.yaml").T_body_cam
    # The raw right optical centre, seen from the rectified left camera, lies on its +x axis at the baseline.
    c1_in_rect0 = (invert_se3(v1_01.T_body_cam0) @ T_B_c1)[:3, 3]
    np.testing.assert_allclose(c1_in_rect0, [v1_01.baseline_m, 0.0, 0.0], atol=1e-9)
    # Rectification only rotates: same optical centre as the raw cam0, a small rotation away from it.
    np.testing.assert_allclose(v1_01.T_body_cam0[:3, 3], T_B_c0[:3, 3], atol=1e-12)
    angle = np.linalg.norm(so3_log(T_B_c0[:3, :3].T @ v1_01.T_body_cam0[:3, :3]))
    assert 1e-4 < angle < np.deg2rad(3)


@pytest.mark.data
def test_real_v1_01_frames_are_read_lazily(real_data, monkeypatch):
    calls = []
    original = euroc.read_gray
    monkeypatch.setattr(euroc, "read_gray", lambda path: calls.append(path) or original(path))
    seq = read_euroc(real_data(V1_01))
    assert calls == []
    seq.stereo(3)
    assert len(calls) == 2 and "cam0" in str(calls[0]) and "cam1" in str(calls[1])


@pytest.mark.data
def test_real_v1_02_imu_agrees_with_gt0(real_data):
    mav = real_data("euroc/V1_02_medium_40s") / "mav0"
    imu = read_imu_csv(mav / "imu0" / "data.csv", max_gap_s=0.05)
    gt = read_groundtruth_folder(mav, np.eye(4))
    assert len(imu) == 7999 and imu.rate_hz == pytest.approx(200.0, abs=0.01)
    assert len(gt) == 3340 and gt.v_world is not None and gt.bias_acc is not None
    # Velocities agree with differentiated positions.
    dt = np.diff(gt.t_ns) * 1e-9
    v_fd = np.diff(gt.T_world_body[:, :3, 3], axis=0) / dt[:, None]
    v_mid = 0.5 * (gt.v_world[:-1] + gt.v_world[1:])
    assert np.sqrt(np.mean((v_fd - v_mid) ** 2)) < 0.01
    # Bias-corrected gyro = body angular rate from the gt rotations; accel = R^T (a - g), g = -9.81 z.
    R = gt.T_world_body[:, :3, :3]
    t_mid = (gt.t_ns[:-1] + gt.t_ns[1:]) // 2
    inside = (t_mid > imu.t_ns[0]) & (t_mid < imu.t_ns[-1])
    assert inside.sum() > 1000

    def imu_at(values):
        return np.stack([np.interp(t_mid, imu.t_ns, values[:, i]) for i in range(3)], 1)

    omega_gt = so3_log(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt[:, None]
    gyro_err = (imu_at(imu.gyro_rad_s) - 0.5 * (gt.bias_gyro[:-1] + gt.bias_gyro[1:]) - omega_gt)[inside]
    assert np.sqrt(np.mean(gyro_err**2)) < 0.05 < np.sqrt(np.mean(omega_gt[inside] ** 2))
    f_gt = np.einsum("nji,nj->ni", R[:-1], np.diff(gt.v_world, axis=0) / dt[:, None] - [0.0, 0.0, -9.81])
    acc_err = (imu_at(imu.accel_m_s2) - 0.5 * (gt.bias_acc[:-1] + gt.bias_acc[1:]) - f_gt)[inside]
    assert np.all(np.sqrt(np.mean(acc_err**2, axis=0)) < 0.6)


def test_simulator_layout_is_not_resampled(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    seq = read_euroc(tmp_path / "sim")
    K = written["K"]
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    assert seq.baseline_m == pytest.approx(written["baseline_m"], abs=1e-12)
    np.testing.assert_allclose(seq.T_body_cam0, written["T_B_cam0"], atol=1e-12)
    assert seq.metadata["resampled"] is False
    for k in range(len(seq)):
        left, right = seq.stereo(k)
        np.testing.assert_array_equal(left, written["images"]["cam0"][k])
        np.testing.assert_array_equal(right, written["images"]["cam1"][k])
    np.testing.assert_array_equal(seq.t_ns, written["t_ns"])
    np.testing.assert_array_equal(seq.imu.t_ns, written["imu_t_ns"])
    np.testing.assert_allclose(seq.imu.gyro_rad_s, written["gyro"], rtol=0, atol=0)
    np.testing.assert_allclose(seq.groundtruth.T_world_body[:, :3, 3], written["gt_p"], atol=0)
    np.testing.assert_allclose(seq.groundtruth.v_world, written["gt_v"], atol=0)


def test_stereo_rectify_of_a_rectified_pair_returns_it(tmp_path, rng):
    write_euroc(tmp_path / "sim", rng, baseline_m=0.3)
    mav = tmp_path / "sim" / "mav0"
    cam0, cam1 = read_camera_yaml(mav / "cam0" / "sensor.yaml"), read_camera_yaml(mav / "cam1" / "sensor.yaml")
    rect = rectify_stereo(cam0, cam1)
    assert rect.maps is None and rect.baseline_m == pytest.approx(0.3, abs=1e-12)
    np.testing.assert_allclose(rect.camera.K, cam0.K, atol=1e-9)
    np.testing.assert_allclose(rect.T_cam0_rect0, np.eye(4), atol=1e-12)


def test_imu_with_its_own_T_BS_becomes_the_body(tmp_path, rng):
    T_B_imu = np.eye(4)
    T_B_imu[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T_B_imu[:3, 3] = [0.05, -0.02, 0.01]
    written = write_euroc(tmp_path / "sim", rng, T_B_imu=T_B_imu)
    seq = read_euroc(tmp_path / "sim")
    np.testing.assert_allclose(seq.T_body_cam0, invert_se3(T_B_imu) @ written["T_B_cam0"], atol=1e-12)
    # gt0 tracks the Vicon body B: the IMU's pose is T_world_B @ T_B_imu.
    np.testing.assert_allclose(seq.groundtruth.T_world_body[:, :3, 3], written["gt_p"] + T_B_imu[:3, 3], atol=1e-12)


# ------------------------------------------------------------------ bad input
def test_missing_folder_and_files(tmp_path, rng):
    with pytest.raises(IslamError, match="folder not found"):
        read_euroc(tmp_path / "nope")
    write_euroc(tmp_path / "sim", rng)
    (tmp_path / "sim" / "mav0" / "cam1" / "sensor.yaml").unlink()
    with pytest.raises(IslamError, match=r"cam1/sensor.yaml: file not found"):
        read_euroc(tmp_path / "sim")


def test_non_monotonic_camera_stamps(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    csv = tmp_path / "sim" / "mav0" / "cam0" / "data.csv"
    t = written["t_ns"]
    order = [t[0], t[2], t[1], t[3]]
    csv.write_text("#t,f\n" + "".join(f"{x},{x}.png\n" for x in order))
    with pytest.raises(IslamError, match=r"cam0/data.csv: timestamps are not strictly increasing"):
        read_euroc(tmp_path / "sim")


def test_imu_gap(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    t = written["imu_t_ns"].copy()
    keep = np.ones(len(t), bool)
    keep[20:40] = False  # 0.1 s hole in a 200 Hz log
    write_csv(
        tmp_path / "sim" / "mav0" / "imu0" / "data.csv",
        "#t",
        t[keep],
        np.hstack([written["gyro"], written["accel"]])[keep],
    )
    with pytest.raises(IslamError, match=r"imu0/data.csv: IMU gap of 0.105 s .* data.max_imu_gap_s=0.05"):
        read_euroc(tmp_path / "sim")
    assert len(read_euroc(tmp_path / "sim", max_imu_gap_s=0.2).imu) == keep.sum()


def test_unreadable_image_names_the_file(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    bad = tmp_path / "sim" / "mav0" / "cam1" / "data" / f"{written['t_ns'][2]}.png"
    bad.write_bytes(b"\x89PNG not really")
    seq = read_euroc(tmp_path / "sim")  # lazy: reading the folder does not touch the pixels
    seq.stereo(1)
    with pytest.raises(IslamError, match=f"{bad.name}: cannot read the image"):
        seq.stereo(2)


def test_stereo_mismatch(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    cam1 = tmp_path / "sim" / "mav0" / "cam1"
    # an extra right image is dropped with a warning
    extra = int(written["t_ns"][-1] + 50_000_000)
    shutil.copy(cam1 / "data" / f"{written['t_ns'][0]}.png", cam1 / "data" / f"{extra}.png")
    (cam1 / "data.csv").write_text((cam1 / "data.csv").read_text() + f"{extra},{extra}.png\n")
    assert len(read_euroc(tmp_path / "sim")) == len(written["t_ns"])
    # right stamps 10 ms off every left stamp cannot be matched
    lines = [f"{t + 10_000_000},{t}.png" for t in written["t_ns"]]
    (cam1 / "data.csv").write_text("#t,f\n" + "\n".join(lines) + "\n")
    with pytest.raises(IslamError, match="stereo count mismatch that cannot be matched"):
        read_euroc(tmp_path / "sim")


def test_unsupported_distortion_model(tmp_path, rng):
    write_euroc(tmp_path / "sim", rng)
    yaml_path = tmp_path / "sim" / "mav0" / "cam0" / "sensor.yaml"
    yaml_path.write_text(yaml_path.read_text().replace("radial-tangential", "equidistant"))
    with pytest.raises(IslamError, match="distortion_model 'equidistant' is not supported"):
        read_euroc(tmp_path / "sim")


def test_headers_without_hash_and_bad_rows(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng)
    imu_csv = tmp_path / "sim" / "mav0" / "imu0" / "data.csv"
    imu_csv.write_text(imu_csv.read_text().lstrip("#"))
    cam_csv = tmp_path / "sim" / "mav0" / "cam0" / "data.csv"
    cam_csv.write_text(cam_csv.read_text().lstrip("#"))
    seq = read_euroc(tmp_path / "sim")
    assert len(seq) == len(written["t_ns"]) and len(seq.imu) == len(written["imu_t_ns"])
    lines = imu_csv.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0] + ",abc"
    imu_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(IslamError, match=r"imu0/data.csv:6: non-numeric value"):
        read_euroc(tmp_path / "sim")
    imu_csv.write_text("\n".join(lines[:5] + ["1,2,3"]) + "\n")
    with pytest.raises(IslamError, match=r"imu0/data.csv:6: expected 7 comma-separated columns, got 3"):
        read_euroc(tmp_path / "sim")
