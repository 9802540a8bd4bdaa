"""The ROS bag reader against the ASL reader: a bag written here with `rosbags` from the shared
V1_01 excerpt (EuRoC ASL bag layout) reads back as the same Sequence (frames, images, IMU, ground
truth), as ROS1 and as ROS2; topic overrides and missing pieces are one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.config import DataConfig
from islam_gtsam.data.detect import detect_format, open_sequence
from islam_gtsam.errors import IslamError

N_FRAMES = 6
GT_TOPIC = "/vicon/firefly_sbx/firefly_sbx"


def write_euroc_bag(
    mav: Path,
    gt_tum: Path,
    out: Path,
    n_frames: int = N_FRAMES,
    ros2: bool = False,
    topics=("/cam0/image_raw", "/cam1/image_raw", "/imu0"),
) -> Path:
    """A bag of the first n_frames stereo pairs of an ASL folder, its IMU over them (+- 0.3 s) and the
    TUM ground truth as TransformStamped on the vicon topic; header stamps = the ASL stamps."""
    import cv2
    from rosbags.typesys import Stores, get_typestore

    from islam_gtsam.data.euroc import read_camera_csv, read_csv_table
    from islam_gtsam.data.trajectory_io import read_tum
    from islam_gtsam.geometry.lie import rotmat_to_quat_xyzw

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Vec3, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]

    def header(t_ns: int, frame: str):
        stamp = Time(sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))
        return Header(stamp=stamp, frame_id=frame) if ros2 else Header(seq=0, stamp=stamp, frame_id=frame)

    messages = []  # (bag time, topic, msgtype, message)
    t_frames = None
    for cam, topic in (("cam0", topics[0]), ("cam1", topics[1])):
        t_ns, files = read_camera_csv(mav / cam)
        t_frames = t_ns[:n_frames] if cam == "cam0" else t_frames
        for t, f in zip(t_ns, files):
            if t > t_frames[-1]:
                break
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            msg = T["sensor_msgs/msg/Image"](
                header=header(int(t), cam),
                height=img.shape[0],
                width=img.shape[1],
                encoding="mono8",
                is_bigendian=0,
                step=img.shape[1],
                data=np.ascontiguousarray(img).reshape(-1),
            )
            messages.append((int(t) + 3_000_000, topic, "sensor_msgs/msg/Image", msg))  # received 3 ms later
    t_imu, vals = read_csv_table(mav / "imu0" / "data.csv", 7)
    sel = (t_imu >= t_frames[0] - 300_000_000) & (t_imu <= t_frames[-1] + 300_000_000)
    cov = np.zeros(9)
    for t, v in zip(t_imu[sel], vals[sel]):
        msg = T["sensor_msgs/msg/Imu"](
            header=header(int(t), "imu4"),
            orientation=Quat(x=0, y=0, z=0, w=1),
            orientation_covariance=cov,
            angular_velocity=Vec3(x=v[0], y=v[1], z=v[2]),
            angular_velocity_covariance=cov,
            linear_acceleration=Vec3(x=v[3], y=v[4], z=v[5]),
            linear_acceleration_covariance=cov,
        )
        messages.append((int(t) + 1_000_000, topics[2], "sensor_msgs/msg/Imu", msg))
    t_gt, T_gt = read_tum(gt_tum)
    sel = (t_gt >= t_frames[0] - 300_000_000) & (t_gt <= t_frames[-1] + 300_000_000)
    for t, pose in zip(t_gt[sel], T_gt[sel]):
        q = rotmat_to_quat_xyzw(pose[None, :3, :3])[0]
        msg = T["geometry_msgs/msg/TransformStamped"](
            header=header(int(t), "world"),
            child_frame_id="vicon",
            transform=T["geometry_msgs/msg/Transform"](
                translation=Vec3(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                rotation=Quat(x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )
        messages.append((int(t) + 2_000_000, GT_TOPIC, "geometry_msgs/msg/TransformStamped", msg))
    messages.sort(key=lambda m: m[0])
    if ros2:
        from rosbags.rosbag2 import Writer

        writer = Writer(out, version=8)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(out)
    with writer:
        conns = {}
        for t, topic, msgtype, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            raw = ts.serialize_cdr(msg, msgtype) if ros2 else ts.serialize_ros1(msg, msgtype)
            writer.write(conns[topic], t, raw)
    return out


@pytest.fixture(scope="module")
def v101(request):
    from islam_gtsam.paths import data_root

    mav = data_root() / "euroc" / "V1_01_easy_micro" / "mav0"
    gt = data_root() / "euroc" / "groundtruth" / "V1_01_easy.txt"
    if not mav.is_dir() or not gt.is_file():
        pytest.skip("real data V1_01_easy_micro is absent (set ISLAM_DATA)")
    return mav, gt


@pytest.fixture(scope="module")
def ros1_bag(v101, tmp_path_factory):
    mav, gt = v101
    return write_euroc_bag(mav, gt, tmp_path_factory.mktemp("bag") / "V1_01_easy.bag")


def _cfg(mav: Path, **kw) -> DataConfig:
    return DataConfig(calibration=str(mav), **kw)


def test_a_ros1_bag_reads_as_the_asl_folder(v101, ros1_bag):
    mav, gt = v101
    assert detect_format(ros1_bag) == "rosbag"
    bag = open_sequence(ros1_bag, _cfg(mav))
    asl = open_sequence(mav.parent, DataConfig(groundtruth=str(gt), max_frames=N_FRAMES))
    np.testing.assert_array_equal(bag.t_ns, asl.t_ns)
    assert bag.camera == asl.camera and bag.baseline_m == pytest.approx(asl.baseline_m, abs=1e-12)
    np.testing.assert_allclose(bag.T_body_cam0, asl.T_body_cam0, atol=1e-12)
    for k in (0, N_FRAMES - 1):
        left_b, right_b = bag.stereo(k)
        left_a, right_a = asl.stereo(k)
        np.testing.assert_array_equal(left_b, left_a)
        np.testing.assert_array_equal(right_b, right_a)
    span = asl.imu.between(int(bag.imu.t_ns[0]), int(bag.imu.t_ns[-1]) + 1)
    np.testing.assert_array_equal(bag.imu.t_ns, span.t_ns)
    np.testing.assert_allclose(bag.imu.gyro_rad_s, span.gyro_rad_s, rtol=0, atol=1e-15)
    np.testing.assert_allclose(bag.imu.accel_m_s2, span.accel_m_s2, rtol=0, atol=1e-15)
    gt_b, gt_a = bag.groundtruth_at_frames(), asl.groundtruth_at_frames()
    np.testing.assert_array_equal(gt_b.t_ns, gt_a.t_ns)
    np.testing.assert_allclose(gt_b.T_world_body, gt_a.T_world_body, atol=1e-9)


def test_a_ros2_bag_with_other_topics(v101, tmp_path):
    mav, gt = v101
    topics = ("/left/image_raw", "/right/image_raw", "/imu")
    bag = write_euroc_bag(mav, gt, tmp_path / "ros2", n_frames=3, ros2=True, topics=topics)
    assert detect_format(bag) == "rosbag"
    with pytest.raises(IslamError, match=r"no topic /cam0/image_raw for cam0 .*--topics cam0="):
        open_sequence(bag, _cfg(mav))
    seq = open_sequence(bag, _cfg(mav, rosbag_topics="cam0=/left/image_raw,cam1=/right/image_raw,imu=/imu"))
    assert len(seq) == 3 and seq.imu is not None and seq.groundtruth is not None
    assert seq.stereo(2)[0].shape == (480, 752)


def test_bag_errors_are_one_line(v101, ros1_bag, tmp_path):
    from islam_gtsam.data.rosbag import parse_topics

    mav, _ = v101
    with pytest.raises(IslamError, match="holds no calibration"):
        open_sequence(ros1_bag)  # nothing beside the bag
    with pytest.raises(IslamError, match="NAME=/topic"):
        parse_topics("left=/cam0")
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(IslamError, match="not a readable ROS bag"):
        open_sequence(tmp_path / "broken.bag", _cfg(mav))


def test_cli_info_reads_a_bag(v101, ros1_bag, capsys):
    from islam_gtsam.cli import main

    mav, _ = v101
    with pytest.raises(SystemExit) as exc:
        main(["info", str(ros1_bag), "--set", f"data.calibration={mav}"])
    out = capsys.readouterr().out
    assert exc.value.code in (0, None) and f"{N_FRAMES}" in out
