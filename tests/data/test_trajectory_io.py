"""Trajectory files: round trips, exact timestamps, real files, and one-line errors for bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.data.trajectory_io import (
    detect_format,
    ns_to_seconds_text,
    read_euroc_csv,
    read_kitti_poses,
    read_kitti_times,
    read_trajectory,
    read_tum,
    seconds_text_to_ns,
    write_kitti_poses,
    write_tum,
)
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp


def random_poses(rng: np.random.Generator, n: int, scale_m: float = 500.0) -> np.ndarray:
    R = so3_exp(rng.normal(size=(n, 3)) * 2.0)
    return make_se3(R, rng.normal(size=(n, 3)) * scale_m)


def test_tum_round_trip_is_exact_in_time_and_1e9_in_pose(tmp_path, rng):
    n = 300
    # Nanosecond stamps at a real clock's magnitude: a float64 of seconds cannot hold them exactly.
    t_ns = np.int64(1403715273262142976) + np.cumsum(rng.integers(1, 10**8, size=n)).astype(np.int64)
    T = random_poses(rng, n)
    path = write_tum(tmp_path / "traj.txt", t_ns, T)
    t_back, T_back = read_tum(path)
    assert t_back.dtype == np.int64
    np.testing.assert_array_equal(t_back, t_ns)
    np.testing.assert_allclose(T_back, T, atol=1e-9, rtol=0)
    # The writer leaves no temporary files behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.txt"]


def test_tum_timestamps_keep_nine_decimals(tmp_path):
    path = write_tum(tmp_path / "t.txt", np.array([5, 10**9, 1403715273262142976]), np.tile(np.eye(4), (3, 1, 1)))
    stamps = [line.split()[0] for line in path.read_text().splitlines() if not line.startswith("#")]
    assert stamps == ["0.000000005", "1.000000000", "1403715273.262142976"]


def test_seconds_text_round_trip_and_rounding():
    assert seconds_text_to_ns("1403715273.262142976") == 1403715273262142976
    assert seconds_text_to_ns("1.5e-3") == 1_500_000
    assert seconds_text_to_ns("0.0000000015") == 2  # half-to-even at the nanosecond
    assert ns_to_seconds_text(-1) == "-0.000000001"
    for t in (0, 1, -123456789012, 10**18 + 7):
        assert seconds_text_to_ns(ns_to_seconds_text(t)) == t


def test_tum_reads_commas_comments_and_unnormalized_quaternions(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("# header\n\n1.0, 1, 2, 3, 0, 0, 0, 2\n  # indented comment\n2.5,4,5,6,0,0,1,1\n")
    t_ns, T = read_tum(path)
    np.testing.assert_array_equal(t_ns, [10**9, 2_500_000_000])
    np.testing.assert_allclose(T[0], make_se3(np.eye(3), np.array([1.0, 2, 3])))
    # qz = qw: a rotation of 90 degrees about z.
    np.testing.assert_allclose(T[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_kitti_round_trip(tmp_path, rng):
    T = random_poses(rng, 200)
    path = write_kitti_poses(tmp_path / "k.txt", T)
    np.testing.assert_allclose(read_kitti_poses(path), T, atol=1e-9, rtol=0)
    assert detect_format(path) == "kitti"
    traj = read_trajectory(path)
    assert traj.fmt == "kitti" and traj.t_ns is None and len(traj) == 200


@pytest.mark.data
def test_real_kitti_files_read(real_data):
    gt = read_kitti_poses(real_data("peers/kitti") / "KITTI_00_gt.txt")
    orb = read_kitti_poses(real_data("peers/kitti") / "KITTI_00_ORB.txt")
    assert gt.shape == orb.shape == (4541, 4, 4)
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-9)
    times = read_kitti_times(real_data("kitti/poses") / "00_times.txt")
    assert times.shape == (4541,) and times[0] == 0
    traj = read_trajectory(real_data("kitti/poses") / "00.txt", times_path=real_data("kitti/poses") / "00_times.txt")
    assert traj.t_ns is not None and len(traj) == 4541


@pytest.mark.data
def test_real_euroc_tum_and_csv_agree(real_data):
    folder = real_data("euroc/groundtruth")
    t_tum, T_tum = read_tum(folder / "V1_01_easy.txt")
    gt = read_euroc_csv(folder / "V1_01_easy.csv")
    assert len(gt) == t_tum.shape[0] == 2895
    assert gt.v_world.shape == gt.bias_gyro.shape == gt.bias_acc.shape == (2895, 3)
    # The TUM file prints stamps to 10 microseconds and 6 digits of position: the same data.
    assert np.abs(gt.t_ns - t_tum).max() < 10_000
    np.testing.assert_allclose(gt.T_world_body, T_tum, atol=1e-5)
    assert gt.t_ns[0] == 1403715273262142976  # exact nanoseconds from the csv
    assert detect_format(folder / "V1_01_easy.csv") == "euroc"
    assert detect_format(folder / "V1_01_easy.txt") == "tum"


@pytest.mark.data
def test_real_euroc_asl_groundtruth_csv(real_data):
    gt = read_euroc_csv(real_data("euroc/V1_02_medium_40s/mav0/gt0") / "data.csv")
    assert len(gt) > 1000 and gt.bias_acc is not None
    R = gt.T_world_body[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_eight_column_euroc_csv_is_detected(tmp_path):
    path = tmp_path / "pose_only.csv"
    path.write_text(
        "#t_ns,px,py,pz,qw,qx,qy,qz\n1403715273262142976,1,2,3,1,0,0,0\n1403715273312143104,1,2,3,1,0,0,0\n"
    )
    assert detect_format(path) == "euroc"
    traj = read_trajectory(path)
    assert traj.t_ns[1] == 1403715273312143104 and traj.fmt == "euroc"


@pytest.mark.parametrize(
    "content, reader, fragment",
    [
        ("1 2 3\n", read_tum, ":1: a TUM line has 8 values"),
        ("# c\n1 0 0 0 0 0 0 1\n2 0 0 zero 0 0 0 1\n", read_tum, ":3: expected numbers"),
        ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", read_tum, ":2: timestamp 1.000000000 s is not after"),
        ("1 0 0 0 0 0 0 0\n", read_tum, ":1: quaternion has zero length"),
        ("1 0 0 nan 0 0 0 1\n", read_tum, ":1: non-finite value"),
        ("# only a comment\n", read_tum, "holds no poses"),
        ("1 0 0 0 0 1 0 0 0 0 1\n", read_kitti_poses, ":1: a KITTI pose line has 12 values"),
        ("5 0 0 0 0 5 0 0 0 0 5 0\n", read_kitti_poses, ":1: the 3x3 block is not a rotation"),
        ("1,2,3\n", read_euroc_csv, ":1: an EuRoC csv line has 8, 11 or 17 values"),
        ("1 2 3 4 5\n", detect_format, "cannot tell the format from 5 values"),
    ],
)
def test_bad_files_name_file_and_line(tmp_path, content, reader, fragment):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(IslamError) as info:
        reader(path)
    message = str(info.value)
    assert str(path) in message and fragment in message
    assert "\n" not in message


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(IslamError, match="does not exist"):
        read_tum(tmp_path / "nope.txt")
    with pytest.raises(IslamError, match="unknown trajectory format 'g2o'"):
        read_trajectory(tmp_path / "nope.txt", fmt="g2o")
    with pytest.raises(IslamError, match="is a folder"):
        read_kitti_poses(tmp_path)


def test_kitti_times_must_match_pose_count(tmp_path):
    write_kitti_poses(tmp_path / "k.txt", np.tile(np.eye(4), (3, 1, 1)))
    (tmp_path / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(IslamError, match="has 2 times but"):
        read_trajectory(tmp_path / "k.txt", times_path=tmp_path / "times.txt")


def test_writers_refuse_non_finite_poses(tmp_path):
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_kitti_poses(tmp_path / "k.txt", T)
    with pytest.raises(ValueError, match="integer nanoseconds"):
        write_tum(tmp_path / "t.txt", np.array([0.0, 1.0]), np.tile(np.eye(4), (2, 1, 1)))
    assert not any(Path(tmp_path).iterdir())
