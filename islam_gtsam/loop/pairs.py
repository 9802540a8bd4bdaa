"""Reader of a loop-pair folder (Kimera-VIO's test layout) as a Sequence with its ground truth.

Layout: left_img_K.png / right_img_K.png (raw, distorted), sensorLeft.yaml / sensorRight.yaml
(ASL sensor yamls with T_BS, intrinsics, radial-tangential distortion) and groundtruth.yaml with
`pairs: [{match, query}]` and `frames: {K: {timestamp_ns, p_world_body, quat_wxyz_world_body}}`.
The pair is rectified exactly as the EuRoC reader does it (data/euroc.py: stereoRectify,
zero disparity, alpha 0), so T_body_cam0 is the rectified left camera in the body.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from islam_gtsam.data.euroc import read_camera_yaml, rectify_stereo
from islam_gtsam.data.sequence import GroundTruth, Sequence, read_gray
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, quat_wxyz_to_rotmat


@dataclass(frozen=True)
class LoopPairs:
    """sequence: the frames in file order; pairs: [P, 2] (match, query) frame indices;
    T_world_body: [F, 4, 4] ground truth of each frame."""

    sequence: Sequence
    pairs: np.ndarray
    T_world_body: np.ndarray


def read_loop_pairs(folder: str | Path) -> LoopPairs:
    """Read a loop-pair folder (see the module docstring)."""
    folder = Path(folder)
    gt_path = folder / "groundtruth.yaml"
    if not gt_path.is_file():
        raise IslamError(f"{gt_path}: file not found; give a loop-pair folder")
    try:
        gt = yaml.safe_load(gt_path.read_text())
        frames = {int(k): v for k, v in gt["frames"].items()}
        pairs = np.array([[int(p["match"]), int(p["query"])] for p in gt["pairs"]], np.int64).reshape(-1, 2)
        ids = sorted(frames)
        t_ns = np.array([int(frames[k]["timestamp_ns"]) for k in ids], np.int64)
        T = np.stack(
            [
                make_se3(
                    quat_wxyz_to_rotmat(np.asarray(frames[k]["quat_wxyz_world_body"], float)),
                    np.asarray(frames[k]["p_world_body"], float),
                )
                for k in ids
            ]
        )
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise IslamError(
            f"{gt_path}: expected 'pairs' and 'frames' with timestamp_ns, p_world_body, quat_wxyz_world_body ({exc})"
        ) from None
    if ids != list(range(len(ids))):
        raise IslamError(f"{gt_path}: frames must be numbered 0..{len(ids) - 1}")
    cam0 = read_camera_yaml(folder / "sensorLeft.yaml")
    rect = rectify_stereo(cam0, read_camera_yaml(folder / "sensorRight.yaml"))

    def rectified(path: Path, side: int) -> np.ndarray:
        image = read_gray(str(path))
        return image if rect.maps is None else cv2.remap(image, *rect.maps[side], cv2.INTER_LINEAR)

    def load_stereo(k: int) -> tuple[np.ndarray, np.ndarray]:
        return rectified(folder / f"left_img_{k}.png", 0), rectified(folder / f"right_img_{k}.png", 1)

    sequence = Sequence(
        name=folder.name,
        format="euroc",
        root=str(folder),
        t_ns=t_ns,
        camera=rect.camera,
        baseline_m=rect.baseline_m,
        T_body_cam0=cam0.T_body_cam @ rect.T_cam0_rect0,
        load_stereo=load_stereo,
        load_left=lambda k: rectified(folder / f"left_img_{k}.png", 0),
        groundtruth=GroundTruth(t_ns, T),
        metadata={"source": "loop pairs", "pairs": pairs},
    )
    return LoopPairs(sequence, pairs, T)
