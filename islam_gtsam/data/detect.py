"""Format detection and the one entry point that opens any supported sequence folder.

`open_sequence(path, data_cfg)` detects (or takes) the format, reads the folder lazily, replaces
the ground truth by `data_cfg.groundtruth` when given (a TUM file, `t_s x y z qx qy qz qw` of the
body, or an EuRoC-column CSV with velocities and biases) and applies start_frame / max_frames /
stride.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from islam_gtsam.config import DataConfig
from islam_gtsam.data import trajectory_io
from islam_gtsam.data.euroc import read_euroc
from islam_gtsam.data.kitti import (
    is_kitti_frames_excerpt,
    read_kitti_odometry,
    read_kitti_raw,
)
from islam_gtsam.data.rosbag import is_rosbag, read_rosbag
from islam_gtsam.data.sequence import GroundTruth, Sequence, check_calibration, check_imu
from islam_gtsam.data.tartanair import read_tartanair
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

FORMATS = ("euroc", "kitti", "kitti_raw", "tartanair", "rosbag")

_LAYOUTS = (
    "EuRoC ASL (mav0/cam0, mav0/cam1)",
    "KITTI odometry (image_0, image_1, calib.txt, times.txt)",
    "KITTI raw (image_00, image_01, oxts)",
    "TartanAir (image_left, image_right, pose_left.txt)",
    "ROS bag (a ROS1 .bag file, or a ROS2 bag folder with metadata.yaml)",
)


def detect_format(path: str | Path) -> str:
    """'euroc' | 'kitti' | 'kitti_raw' | 'tartanair' from the folder layout; IslamError otherwise."""
    root = Path(path)
    if not root.exists():
        raise IslamError(f"{root}: folder not found")
    if is_rosbag(root):
        return "rosbag"
    if not root.is_dir():
        raise IslamError(f"{root}: is a file; give the sequence folder")
    if (root / "mav0" / "cam0").is_dir() or ((root / "cam0").is_dir() and (root / "cam1").is_dir()):
        return "euroc"
    if (root / "image_00" / "data").is_dir() or ((root / "image_00").is_dir() and (root / "oxts").is_dir()):
        return "kitti_raw"
    if (root / "image_0").is_dir() and (root / "image_1").is_dir():
        return "kitti"
    if is_kitti_frames_excerpt(root):
        return "kitti"
    if (root / "image_left").is_dir() and (root / "image_right").is_dir():
        return "tartanair"
    if (root / "sequences").is_dir():
        raise IslamError(f"{root}: a KITTI dataset root; give one sequence, e.g. {root / 'sequences' / '00'}")
    raise IslamError(f"{root}: unknown sequence format; expected one of: {'; '.join(_LAYOUTS)}")


def read_sequence(
    path: str | Path, fmt: str = "auto", max_imu_gap_s: float = 0.05, rosbag_topics: str = "", calibration: str = ""
) -> Sequence:
    """Read the whole sequence folder in the given (or detected) format; its calibration checked.
    rosbag_topics, calibration: of a ROS bag (islam_gtsam.data.rosbag)."""
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "rosbag":
        sequence = read_rosbag(path, rosbag_topics, calibration, max_imu_gap_s)
    else:
        sequence = _read(path, fmt, max_imu_gap_s)
    check_calibration(sequence)
    return sequence


def _read(path: str | Path, fmt: str, max_imu_gap_s: float) -> Sequence:
    if fmt == "euroc":
        return read_euroc(path, max_imu_gap_s)
    if fmt == "kitti":
        return read_kitti_odometry(path)
    if fmt == "kitti_raw":
        return read_kitti_raw(path, max_imu_gap_s)
    if fmt == "tartanair":
        return read_tartanair(path, max_imu_gap_s)
    raise IslamError(f"data.format '{fmt}' is unknown; use auto or one of {', '.join(FORMATS)}")


def read_groundtruth_file(path: str | Path) -> GroundTruth:
    """A ground-truth file of the body: TUM (t_s x y z qx qy qz qw) or EuRoC-column CSV (with v, biases)."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: ground-truth file not found")
    fmt = trajectory_io.detect_format(path)
    if fmt == "euroc":
        return trajectory_io.read_euroc_csv(path)
    if fmt == "tum":
        t_ns, T_world_body = trajectory_io.read_tum(path)
        return GroundTruth(t_ns, T_world_body)
    raise IslamError(f"{path}: a {fmt} file has no timestamps; give ground truth as TUM or EuRoC csv")


def open_sequence(path: str | Path, data_cfg: DataConfig | None = None) -> Sequence:
    """Open a sequence folder with DataConfig's format, IMU gap limit, ground truth and frame selection."""
    cfg = data_cfg or DataConfig()
    if cfg.start_frame < 0 or cfg.max_frames < 0 or cfg.stride < 1:
        raise IslamError(
            f"data.start_frame ({cfg.start_frame}) and data.max_frames ({cfg.max_frames}) "
            f"must be >= 0 and data.stride ({cfg.stride}) >= 1"
        )
    # the IMU gap check waits for the frame selection: a gap where no selected frame is does not matter
    sequence = read_sequence(path, cfg.format, 0.0, cfg.rosbag_topics, cfg.calibration)
    if cfg.groundtruth:
        sequence.groundtruth = read_groundtruth_file(cfg.groundtruth)
        sequence.metadata["groundtruth_file"] = str(cfg.groundtruth)
        _check_overlap(sequence)
    if cfg.start_frame >= len(sequence):
        raise IslamError(f"data.start_frame={cfg.start_frame} but {path} has only {len(sequence)} frames")
    start, count = cfg.start_frame, cfg.max_frames
    if cfg.start_s > 0 or cfg.duration_s > 0:
        start, count = _time_range(sequence, cfg)
    if start or count or cfg.stride > 1:
        sequence = sequence.subset(start, count, cfg.stride)
    if sequence.imu is not None:
        check_imu(
            sequence.imu,
            cfg.max_imu_gap_s,
            sequence.metadata.get("imu_source", sequence.root),
            span_ns=(int(sequence.t_ns[0]), int(sequence.t_ns[-1])),
        )
    return sequence


def _time_range(sequence: Sequence, cfg: DataConfig) -> tuple[int, int]:
    """(first frame, frame count after the stride) of data.start_s / data.duration_s, counted from
    frame data.start_frame; with data.max_frames the smaller count."""
    t = sequence.t_ns
    base = int(t[cfg.start_frame])
    t_first = base + int(round(cfg.start_s * 1e9))
    start = int(np.searchsorted(t, t_first, side="left"))
    end = (
        len(t)
        if cfg.duration_s <= 0
        else int(np.searchsorted(t, t_first + int(round(cfg.duration_s * 1e9)), side="right"))
    )
    if start >= len(t) or end - start < 1:
        span = (int(t[-1]) - base) * 1e-9
        raise IslamError(
            f"data.start_s={cfg.start_s:g} / data.duration_s={cfg.duration_s:g} select no frame: "
            f"the sequence spans {span:.2f} s from frame {cfg.start_frame}"
        )
    count = -(-(end - start) // cfg.stride)
    if cfg.max_frames:
        count = min(count, cfg.max_frames)
    return start, count


def _check_overlap(sequence: Sequence) -> None:
    gt = sequence.groundtruth
    if gt is not None and len(gt) and (gt.t_ns[-1] < sequence.t_ns[0] or gt.t_ns[0] > sequence.t_ns[-1]):
        raise IslamError(
            f"{sequence.metadata['groundtruth_file']}: its time span does not overlap the frames of "
            f"{sequence.root}; is it the ground truth of another sequence?"
        )


def default_preset(sequence_path: str | Path) -> str:
    """The preset matching a sequence folder: synthetic (islam-gtsam synth), euroc, kitti or tartanair."""
    fmt = detect_format(sequence_path)
    preset = preset_of_format(sequence_path, fmt)
    log.info("%s: %s layout, preset '%s' (give --config to choose another)", sequence_path, fmt, preset)
    return preset


def preset_of_format(sequence_path: str | Path, fmt: str) -> str:
    """The preset of a folder of layout `fmt` (an EuRoC layout written by `islam-gtsam synth` is 'synthetic')."""
    if fmt == "euroc":
        meta = Path(sequence_path) / "metadata.json"
        try:
            generator = json.loads(meta.read_text()).get("generator", "") if meta.is_file() else ""
        except (OSError, ValueError):
            generator = ""
        return "synthetic" if generator == "islam-gtsam synth" else "euroc"
    return {"kitti": "kitti", "kitti_raw": "kitti", "tartanair": "tartanair", "rosbag": "euroc"}[fmt]
