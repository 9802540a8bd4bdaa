"""Format detection, open_sequence (frame selection, ground-truth override) and the EuRoC
ground-truth files (TUM .txt and .csv of the same runs must agree)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from islam_gtsam.config import DataConfig
from islam_gtsam.data.detect import detect_format, open_sequence, read_groundtruth_file
from islam_gtsam.errors import IslamError
from tests.data.builders import texture, write_euroc
from tests.data.test_kitti import write_kitti_raw
from tests.data.test_tartanair import ned_rows, write_tartanair

V1_01 = "euroc/V1_01_easy_micro"


@pytest.mark.data
def test_detect_each_layout(tmp_path, rng, real_data):
    assert detect_format(real_data(V1_01)) == "euroc"
    assert detect_format(real_data(V1_01) / "mav0") == "euroc"
    assert detect_format(real_data("kitti/06_frames")) == "kitti"
    write_euroc(tmp_path / "sim", rng)
    assert detect_format(tmp_path / "sim") == "euroc"
    raw = write_kitti_raw(tmp_path / "2011_09_26", rng)
    assert detect_format(raw["drive"]) == "kitti_raw"
    write_tartanair(tmp_path / "P000", rng, ned_rows(np.zeros((2, 3)), np.zeros(2)))
    assert detect_format(tmp_path / "P000") == "tartanair"
    for cam in ("image_0", "image_1"):
        (tmp_path / "odo" / cam).mkdir(parents=True)
    assert detect_format(tmp_path / "odo") == "kitti"


def test_detect_bad_paths(tmp_path):
    with pytest.raises(IslamError, match="folder not found"):
        detect_format(tmp_path / "absent")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(IslamError, match="is a file; give the sequence folder"):
        detect_format(tmp_path / "file.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(IslamError, match="unknown sequence format; expected one of: EuRoC ASL"):
        detect_format(tmp_path / "empty")
    (tmp_path / "dataset" / "sequences" / "00").mkdir(parents=True)
    with pytest.raises(IslamError, match="a KITTI dataset root; give one sequence"):
        detect_format(tmp_path / "dataset")


@pytest.mark.data
def test_open_sequence_frame_selection(real_data):
    full = open_sequence(real_data(V1_01))
    sub = open_sequence(real_data(V1_01), DataConfig(start_frame=10, max_frames=5, stride=2))
    np.testing.assert_array_equal(sub.t_ns, full.t_ns[10:20:2])
    np.testing.assert_array_equal(sub.stereo(1)[0], full.stereo(12)[0])
    assert sub.metadata["subset"] == dict(start=10, count=5, stride=2)
    assert len(open_sequence(real_data(V1_01), DataConfig(start_frame=90))) == 5
    with pytest.raises(IslamError, match="data.start_frame=95 but .* has only 95 frames"):
        open_sequence(real_data(V1_01), DataConfig(start_frame=95))
    with pytest.raises(IslamError, match="data.stride"):
        open_sequence(real_data(V1_01), DataConfig(stride=0))


@pytest.mark.data
def test_open_sequence_format_override(tmp_path, rng, real_data):
    with pytest.raises(IslamError, match="not an EuRoC ASL folder"):
        open_sequence(real_data("kitti/06_frames"), DataConfig(format="euroc"))


@pytest.mark.data
def test_groundtruth_override_tum_and_csv_agree(real_data):
    gt_dir = real_data("euroc/groundtruth")
    tum = open_sequence(real_data(V1_01), DataConfig(groundtruth=str(gt_dir / "V1_01_easy.txt")))
    csv = open_sequence(real_data(V1_01), DataConfig(groundtruth=str(gt_dir / "V1_01_easy.csv")))
    assert tum.metadata["groundtruth_file"].endswith("V1_01_easy.txt")
    a, b = tum.groundtruth_at_frames(), csv.groundtruth_at_frames()
    assert len(a) == len(b) == 95
    # TUM keeps 5 decimals of seconds and 6 of metres: the two files agree to that precision
    np.testing.assert_allclose(a.T_world_body[:, :3, 3], b.T_world_body[:, :3, 3], atol=1e-4)
    np.testing.assert_allclose(a.T_world_body[:, :3, :3], b.T_world_body[:, :3, :3], atol=1e-4)
    assert a.v_world is None and b.v_world is not None and b.bias_acc is not None
    # the vehicle is still in this excerpt
    assert np.abs(b.v_world).max() < 0.05
    assert np.ptp(b.T_world_body[:, :3, 3], axis=0).max() < 0.02


@pytest.mark.parametrize("name", ["MH_01_easy", "MH_04_difficult", "V1_02_medium", "V1_03_difficult"])
@pytest.mark.data
def test_euroc_groundtruth_files(real_data, name):
    gt_dir = real_data("euroc/groundtruth")
    tum = read_groundtruth_file(gt_dir / f"{name}.txt")
    assert tum.t_ns.dtype == np.int64 and len(tum) > 1000
    assert np.all(np.diff(tum.t_ns) > 0)
    R = tum.T_world_body[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    csv_path = gt_dir / f"{name}.csv"
    if csv_path.is_file():
        csv = read_groundtruth_file(csv_path)
        assert len(csv) == len(tum)
        np.testing.assert_allclose(csv.t_ns, tum.t_ns, atol=10_000)  # TUM stamps rounded to 10 us
        np.testing.assert_allclose(csv.T_world_body[:, :3, 3], tum.T_world_body[:, :3, 3], atol=1e-5)
        # velocities agree with differentiated positions (median: vicon2gt files hold a few jumps)
        dt = np.diff(csv.t_ns) * 1e-9
        v_fd = np.diff(csv.T_world_body[:, :3, 3], axis=0) / dt[:, None]
        error = np.linalg.norm(v_fd - 0.5 * (csv.v_world[1:] + csv.v_world[:-1]), axis=1)
        assert np.median(error) < 0.01 < np.median(np.linalg.norm(v_fd, axis=1))


@pytest.mark.data
def test_groundtruth_override_of_another_sequence_is_refused(real_data):
    other = real_data("euroc/groundtruth") / "MH_01_easy.txt"
    with pytest.raises(IslamError, match="does not overlap the frames"):
        open_sequence(real_data(V1_01), DataConfig(groundtruth=str(other)))
    with pytest.raises(IslamError, match="ground-truth file not found"):
        open_sequence(real_data(V1_01), DataConfig(groundtruth="/nonexistent/gt.txt"))


def test_synthetic_sequence_round_trip_through_open_sequence(tmp_path, rng):
    written = write_euroc(tmp_path / "sim", rng, n_frames=6)
    seq = open_sequence(tmp_path / "sim", DataConfig(stride=2))
    np.testing.assert_array_equal(seq.t_ns, written["t_ns"][::2])
    np.testing.assert_array_equal(seq.stereo(2)[1], written["images"]["cam1"][4])
    cv2.imwrite(str(tmp_path / "unused.png"), texture(rng, 4, 4))  # unrelated files do not confuse detection
    assert detect_format(tmp_path / "sim") == "euroc"
