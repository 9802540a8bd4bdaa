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

from islam_gtsam.config import DataConfig
from islam_gtsam.data import trajectory_io
from islam_gtsam.data.euroc import read_euroc
from islam_gtsam.data.kitti import (
    is_kitti_frames_excerpt,
    read_kitti_odometry,
    read_kitti_raw,
)
from islam_gtsam.data.sequence import GroundTruth, Sequence
from islam_gtsam.data.tartanair import read_tartanair
from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)

FORMATS = ("euroc", "kitti", "kitti_raw", "tartanair")

_LAYOUTS = (
    "EuRoC ASL (mav0/cam0, mav0/cam1)",
    "KITTI odometry (image_0, image_1, calib.txt, times.txt)",
    "KITTI raw (image_00, image_01, oxts)",
    "TartanAir (image_left, image_right, pose_left.txt)",
)


def detect_format(path: str | Path) -> str:
    """'euroc' | 'kitti' | 'kitti_raw' | 'tartanair' from the folder layout; IslamError otherwise."""
    root = Path(path)
    if not root.exists():
        raise IslamError(f"{root}: folder not found")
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


def read_sequence(path: str | Path, fmt: str = "auto", max_imu_gap_s: float = 0.05) -> Sequence:
    """Read the whole sequence folder in the given (or detected) format."""
    fmt = detect_format(path) if fmt == "auto" else fmt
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
        raise IslamError(f"data.start_frame ({cfg.start_frame}) and data.max_frames ({cfg.max_frames}) "
                         f"must be >= 0 and data.stride ({cfg.stride}) >= 1")
    sequence = read_sequence(path, cfg.format, cfg.max_imu_gap_s)
    if cfg.groundtruth:
        sequence.groundtruth = read_groundtruth_file(cfg.groundtruth)
        sequence.metadata["groundtruth_file"] = str(cfg.groundtruth)
        _check_overlap(sequence)
    if cfg.start_frame >= len(sequence):
        raise IslamError(f"data.start_frame={cfg.start_frame} but {path} has only {len(sequence)} frames")
    if cfg.start_frame or cfg.max_frames or cfg.stride > 1:
        sequence = sequence.subset(cfg.start_frame, cfg.max_frames, cfg.stride)
    return sequence


def _check_overlap(sequence: Sequence) -> None:
    gt = sequence.groundtruth
    if gt is not None and len(gt) and (gt.t_ns[-1] < sequence.t_ns[0] or gt.t_ns[0] > sequence.t_ns[-1]):
        raise IslamError(f"{sequence.metadata['groundtruth_file']}: its time span does not overlap the frames of "
                         f"{sequence.root}; is it the ground truth of another sequence?")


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
    return {"kitti": "kitti", "kitti_raw": "kitti", "tartanair": "tartanair"}[fmt]
