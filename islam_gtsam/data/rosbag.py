"""ROS bag reader (ROS1 `.bag`, ROS2 folder with `metadata.yaml`) with `rosbags` (pure Python, no ROS).

EuRoC and TUM-VI are distributed as bags too (both use /cam0/image_raw, /cam1/image_raw, /imu0). The bag gives the streams; the calibration comes
from ASL sensor yamls (a bag carries none): `data.calibration` names a folder with
`cam0/sensor.yaml`, `cam1/sensor.yaml` (and optionally `imu0/sensor.yaml`, and the T_BS of the
ground-truth sensor in `vicon0/`, `leica0/` or `state_groundtruth_estimate0/sensor.yaml`);
without it, the bag's own folder (or its `mav0/`) is searched. The result is the same `Sequence`
the EuRoC ASL reader gives: both cameras undistorted and rectified, body = IMU.

Topics (EuRoC ASL bag layout by default; `data.rosbag_topics` / `--topics` overrides, e.g.
`cam0=/left/image_raw,cam1=/right/image_raw,imu=/imu,groundtruth=/vicon/pose`):
    cam0, cam1     sensor.msg.Image (mono8, or 8/16-bit grey / rgb8 / bgr8, converted to grey)
    imu            sensor_msgs/Imu (angular_velocity rad/s, linear_acceleration m/s^2)
    groundtruth    optional: geometry_msgs TransformStamped / PoseStamped / PoseWithCovarianceStamped,
                   nav_msgs/Odometry (a position-only PointStamped, as EuRoC's /leica/position, is skipped)
Stamps are the messages' header stamps (the recording time of the data, as in the ASL csv files).
Frames are read lazily: the bag stays open, and frame k is read by its timestamp through the index.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from islam_gtsam.data.euroc import (
    _matrix_4x4,
    _stereo_loader,
    match_stereo,
    read_asl_yaml,
    read_camera_yaml,
    rectify_stereo,
)
from islam_gtsam.data.sequence import GroundTruth, ImuSamples, Sequence, check_imu, check_increasing
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3, quat_xyzw_to_rotmat

log = logging.getLogger(__name__)

DEFAULT_TOPICS = {"cam0": "/cam0/image_raw", "cam1": "/cam1/image_raw", "imu": "/imu0", "groundtruth": ""}
# ground-truth topics tried in order when none is given
# (EuRoC V*: vicon; TUM-VI: vrpn; generic names)
GROUNDTRUTH_CANDIDATES = (
    "/vicon/firefly_sbx/firefly_sbx",
    "/vrpn_client/raw_transform",
    "/groundtruth",
    "/ground_truth",
    "/gt",
    "/leica/position",
)
GROUNDTRUTH_SENSORS = ("state_groundtruth_estimate0", "vicon0", "leica0")
POSE_TYPES = (
    "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "nav_msgs/msg/Odometry",
)


def is_rosbag(path: str | Path) -> bool:
    """A ROS1 .bag file, or a ROS2 bag folder (metadata.yaml beside .db3 / .mcap files)."""
    path = Path(path)
    if path.is_file():
        return path.suffix == ".bag"
    return (
        path.is_dir() and (path / "metadata.yaml").is_file() and (any(path.glob("*.db3")) or any(path.glob("*.mcap")))
    )


def parse_topics(text: str | None) -> dict[str, str]:
    """'cam0=/a,imu=/b' -> the default topics with those replaced; IslamError naming a bad entry."""
    topics = dict(DEFAULT_TOPICS)
    for item in filter(None, (part.strip() for part in (text or "").split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in DEFAULT_TOPICS or not value.strip().startswith("/"):
            raise IslamError(
                f"--topics entry '{item}' must be NAME=/topic with NAME one of "
                f"{', '.join(DEFAULT_TOPICS)} (e.g. cam0=/left/image_raw)"
            )
        topics[key] = value.strip()
    return topics


def _stamp_ns(msg, fallback_ns: int) -> int:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return int(fallback_ns)
    if getattr(stamp, "sec", None) is not None:
        sec, nsec = stamp.sec, getattr(stamp, "nanosec", 0)
    else:  # ROS1 Time as rosbags models it
        sec, nsec = getattr(stamp, "secs", 0), getattr(stamp, "nsecs", 0)
    value = int(sec) * 1_000_000_000 + int(nsec)
    return value if value > 0 else int(fallback_ns)


def image_to_gray(msg, source: str) -> np.ndarray:
    """A sensor_msgs/Image as a grayscale uint8 [H, W] (mono8, mono16, rgb8, bgr8, rgba8, bgra8)."""
    h, w, enc, step = int(msg.height), int(msg.width), str(msg.encoding).lower(), int(msg.step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(), np.uint8)
    channels = {"mono8": 1, "8uc1": 1, "mono16": 2, "16uc1": 2, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
    if enc not in channels:
        raise IslamError(f"{source}: image encoding '{msg.encoding}' is not supported (mono8, mono16, rgb8, bgr8)")
    if data.size < h * step or step < w * channels[enc]:
        raise IslamError(f"{source}: image message holds {data.size} bytes, expected {h} rows of {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * channels[enc]]
    if enc in ("mono8", "8uc1"):
        return np.ascontiguousarray(rows)
    if enc in ("mono16", "16uc1"):
        big = bool(getattr(msg, "is_bigendian", 0))
        img16 = rows.copy().view(">u2" if big else "<u2").reshape(h, w).astype(np.float32)
        return np.clip(np.round(img16 * (255.0 / 65535.0)), 0, 255).astype(np.uint8)
    img = rows.reshape(h, w, channels[enc])
    code = {
        "rgb8": cv2.COLOR_RGB2GRAY,
        "bgr8": cv2.COLOR_BGR2GRAY,
        "rgba8": cv2.COLOR_RGBA2GRAY,
        "bgra8": cv2.COLOR_BGRA2GRAY,
    }[enc]
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def _pose_of(msg, msgtype: str) -> np.ndarray | None:
    """T_world_sensor [4, 4] of a pose-like message, or None for a position-only one."""
    if msgtype.endswith("TransformStamped"):
        t, q = msg.transform.translation, msg.transform.rotation
    elif msgtype.endswith("PoseWithCovarianceStamped") or msgtype.endswith("Odometry"):
        t, q = msg.pose.pose.position, msg.pose.pose.orientation
    elif msgtype.endswith("PoseStamped"):
        t, q = msg.pose.position, msg.pose.orientation
    else:
        return None
    R = quat_xyzw_to_rotmat(np.array([[q.x, q.y, q.z, q.w]], dtype=np.float64))[0]
    return make_se3(R, np.array([t.x, t.y, t.z], dtype=np.float64))


@dataclass
class _Stream:
    connections: list
    msgtype: str


def _calibration_dir(bag: Path, configured: str) -> Path:
    candidates = [Path(configured)] if configured else []
    base = bag.parent if bag.is_file() else bag
    candidates += [] if configured else [base, base / "mav0", base.parent, base.parent / "mav0"]
    for folder in candidates:
        if (folder / "cam0" / "sensor.yaml").is_file() and (folder / "cam1" / "sensor.yaml").is_file():
            return folder
    where = configured or f"{base} (or its mav0/)"
    raise IslamError(
        f"{bag}: a bag holds no calibration and {where} has no cam0/sensor.yaml and cam1/sensor.yaml; "
        "give data.calibration=FOLDER (EuRoC ASL sensor yamls, e.g. an ASL sequence's mav0/)"
    )


def _image_stamps(reader, s: _Stream) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps [N], bag receive times [N]) of an image stream, in bag order."""
    t_head, t_bag = [], []
    for conn, t_ns, raw in reader.messages(connections=s.connections):
        msg = reader.deserialize(raw, conn.msgtype)
        t_head.append(_stamp_ns(msg, t_ns))
        t_bag.append(t_ns)
    return np.asarray(t_head, dtype=np.int64), np.asarray(t_bag, dtype=np.int64)


def _read_imu(reader, s: _Stream, max_imu_gap_s: float, source: str) -> ImuSamples | None:
    """The IMU stream's samples (None when it holds no messages), checked for order and gaps."""
    rows = []
    for conn, t_ns, raw in reader.messages(connections=s.connections):
        m = reader.deserialize(raw, conn.msgtype)
        w, a = m.angular_velocity, m.linear_acceleration
        rows.append((_stamp_ns(m, t_ns), w.x, w.y, w.z, a.x, a.y, a.z))
    if not rows:
        return None
    arr = np.asarray([r[1:] for r in rows], dtype=np.float64)
    imu = ImuSamples(np.asarray([r[0] for r in rows], dtype=np.int64), arr[:, :3].copy(), arr[:, 3:].copy())
    check_imu(imu, max_imu_gap_s, source)
    return imu


def read_rosbag(
    path: str | Path, topics: str | dict | None = None, calibration: str = "", max_imu_gap_s: float = 0.05
) -> Sequence:
    """Read a ROS1 / ROS2 bag of a stereo-inertial recording -> rectified Sequence (module docstring)."""
    bag = Path(path)
    if not bag.exists():
        raise IslamError(f"{bag}: file not found")
    names = parse_topics(topics) if not isinstance(topics, dict) else {**DEFAULT_TOPICS, **topics}
    calib = _calibration_dir(bag, calibration)
    cam0, cam1, T_B_imu = _read_calibration(calib)
    reader = _open_bag(bag)
    by_topic: dict[str, list] = {}
    for conn in reader.connections:
        by_topic.setdefault(conn.topic, []).append(conn)

    s0 = _stream(reader, by_topic, names, "cam0", bag)
    s1 = _stream(reader, by_topic, names, "cam1", bag)
    s_imu = _stream(reader, by_topic, names, "imu", bag, required=False)
    assert s0 is not None and s1 is not None  # a missing required stream raised

    t0_ns, bag0_ns, t1_ns, bag1_ns = _stereo_stamps(reader, s0, s1, names, bag)
    period_ns = int(np.median(np.diff(t0_ns))) if len(t0_ns) > 1 else 10**8
    i0, i1 = match_stereo(t0_ns, t1_ns, min(2_000_000, period_ns // 4), str(bag))

    imu = None if s_imu is None else _read_imu(reader, s_imu, max_imu_gap_s, f"{bag}:{names['imu']}")
    if imu is None:
        log.warning("%s: no IMU messages on %s; the sequence has no IMU", bag, names["imu"])

    groundtruth = _read_groundtruth(reader, by_topic, names, calib, T_B_imu, bag)
    rect = rectify_stereo(cam0, cam1)
    size = (rect.camera.height_px, rect.camera.width_px)
    read_image = _image_reader(reader)
    files0 = [_BagImage(lambda t=int(bag0_ns[i]): read_image(s0, t, f"{bag}:{names['cam0']}"), size) for i in i0]
    files1 = [_BagImage(lambda t=int(bag1_ns[j]): read_image(s1, t, f"{bag}:{names['cam1']}"), size) for j in i1]
    load_stereo, load_left = _stereo_loader(files0, files1, rect, read=_BagImage.read)
    T_imu_B = invert_se3(T_B_imu)
    name = bag.stem if bag.is_file() else bag.name
    return Sequence(
        name=name,
        format="euroc",
        root=str(bag),
        t_ns=t0_ns[i0],
        camera=rect.camera,
        baseline_m=rect.baseline_m,
        T_body_cam0=T_imu_B @ cam0.T_body_cam @ rect.T_cam0_rect0,
        load_stereo=load_stereo,
        load_left=load_left,
        imu=imu,
        groundtruth=groundtruth,
        metadata={
            "source": "ROS bag",
            "calibration": str(calib),
            "topics": names,
            "resampled": rect.maps is not None,
            "imu_source": f"{bag}:{names['imu']}",
        },
    )


def _stream(reader, by_topic: dict[str, list], names: dict, role: str, bag: Path, required: bool = True):
    """The _Stream of a role's topic (cam0, cam1, imu); None for a missing optional one, one IslamError
    line (the reader closed) for a missing required one."""
    topic = names[role]
    if topic not in by_topic:
        if required:
            reader.close()
            raise IslamError(
                f"{bag}: no topic {topic} for {role} (topics: {', '.join(sorted(by_topic))}); "
                f"give --topics {role}=/your/topic"
            )
        return None
    return _Stream(by_topic[topic], by_topic[topic][0].msgtype)


def _image_reader(reader):
    """read_image(stream, bag_t_ns, source) -> grayscale uint8 [H, W] of the message at that bag time;
    the VO's prefetch thread and the caller share the open reader, under one lock."""
    lock = threading.Lock()

    def read_image(s: _Stream, bag_t_ns: int, source: str) -> np.ndarray:
        with lock:
            for conn, _, raw in reader.messages(connections=s.connections, start=int(bag_t_ns), stop=int(bag_t_ns) + 1):
                return image_to_gray(reader.deserialize(raw, conn.msgtype), source)
        raise IslamError(f"{source}: the image at bag time {bag_t_ns} ns cannot be read back")

    return read_image


def _read_calibration(calib: Path):
    """(cam0, cam1 CameraYaml, T_body_imu [4, 4]) of an ASL calibration folder (identity without imu0)."""
    cam0 = read_camera_yaml(calib / "cam0" / "sensor.yaml")
    cam1 = read_camera_yaml(calib / "cam1" / "sensor.yaml")
    T_B_imu = np.eye(4)
    if (calib / "imu0" / "sensor.yaml").is_file():
        T_B_imu = _matrix_4x4(read_asl_yaml(calib / "imu0" / "sensor.yaml"), "T_BS", calib / "imu0" / "sensor.yaml")
    return cam0, cam1, T_B_imu


def _open_bag(bag: Path):
    """An open rosbags AnyReader of the bag; an unreadable bag is one IslamError line."""
    from rosbags.highlevel import AnyReader  # lazy: rosbags takes ~1.8 s to import, and most runs read no bag

    try:
        reader = AnyReader([bag])
        reader.open()
    except Exception as exc:  # rosbags raises its own error types for unreadable bags
        raise IslamError(
            f"{bag}: not a readable ROS bag ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    return reader


def _stereo_stamps(reader, s0: _Stream, s1: _Stream, names: dict, bag: Path):
    """(t0_ns, bag0_ns, t1_ns, bag1_ns): the header and bag stamps of both image streams, checked
    non-empty and increasing (the reader is closed on failure)."""
    t0_ns, bag0_ns = _image_stamps(reader, s0)
    t1_ns, bag1_ns = _image_stamps(reader, s1)
    if len(t0_ns) == 0 or len(t1_ns) == 0:
        reader.close()
        raise IslamError(f"{bag}: the image topics {names['cam0']} / {names['cam1']} hold no messages")
    check_increasing(t0_ns, f"{bag}:{names['cam0']}")
    check_increasing(t1_ns, f"{bag}:{names['cam1']}")
    return t0_ns, bag0_ns, t1_ns, bag1_ns


class _BagImage:
    """A frame in the bag, standing in for an image path in the ASL reader's loaders."""

    def __init__(self, load, size):
        self.load, self.size, self.name = load, size, "bag image"

    @staticmethod
    def read(item: "_BagImage") -> np.ndarray:
        return item.load()

    def __str__(self) -> str:
        return self.name


def _read_groundtruth(reader, by_topic, names, calib: Path, T_B_imu: np.ndarray, bag: Path) -> GroundTruth | None:
    topic = names["groundtruth"]
    if topic and topic not in by_topic:
        raise IslamError(f"{bag}: no topic {topic} for groundtruth (topics: {', '.join(sorted(by_topic))})")
    candidates = [topic] if topic else [t for t in GROUNDTRUTH_CANDIDATES if t in by_topic]
    for cand in candidates:
        conns = by_topic[cand]
        if conns[0].msgtype not in POSE_TYPES:
            log.warning(
                "%s: ground-truth topic %s is %s, which has no orientation; skipped", bag, cand, conns[0].msgtype
            )
            continue
        t_list, T_list = [], []
        for conn, t_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            T = _pose_of(msg, conn.msgtype)
            if T is not None:
                t_list.append(_stamp_ns(msg, t_ns))
                T_list.append(T)
        if not t_list:
            continue
        order = np.argsort(np.asarray(t_list, dtype=np.int64), kind="stable")
        t_gt = np.asarray(t_list, dtype=np.int64)[order]
        keep = np.concatenate([[True], np.diff(t_gt) > 0])
        T_world_sensor = np.stack(T_list)[order][keep]
        T_B_sensor = np.eye(4)
        for sensor in GROUNDTRUTH_SENSORS:
            yaml_path = calib / sensor / "sensor.yaml"
            if yaml_path.is_file():
                T_B_sensor = _matrix_4x4(read_asl_yaml(yaml_path), "T_BS", yaml_path)
                break
        # T_world_body = T_world_sensor T_sensor_body, with the body = the IMU
        T_sensor_imu = invert_se3(T_B_sensor) @ T_B_imu
        log.info("%s: ground truth from %s (%d poses)", bag, cand, len(t_gt))
        return GroundTruth(t_gt[keep], T_world_sensor @ T_sensor_imu)
    return None
