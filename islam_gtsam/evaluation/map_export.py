"""A map of a run: a PLY point cloud from the keyframes' stereo depth, placed by the final trajectory.

`islam-gtsam run --save-ply` writes OUT/map.ply. Keyframes are spread evenly over the sequence
(at most `max_keyframes`); each one's rectified pair is matched with OpenCV SGBM (left-right
checked), pixels on a grid of `step` px with a disparity of at least `min_disparity_px` and a depth
within `max_depth_baselines` stereo baselines (farther, stereo depth is too coarse to draw) are
back-projected in the rectified left camera and moved to the world by T_world_body @ T_body_cam0
of the trajectory (PVGO where the back-end ran, else VO). Colours are the grey levels. The file
is binary little-endian PLY (x, y, z float32; red, green, blue uint8), which MeshLab, CloudCompare
and Open3D read.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from islam_gtsam.data.detect import open_sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import atomic_open, write_json_atomic

log = logging.getLogger(__name__)

MAP_FILE = "map.ply"


def keyframe_indices(num_frames: int, max_keyframes: int) -> np.ndarray:
    """At most max_keyframes frame indices spread evenly over 0..num_frames-1 (first and last included)."""
    if num_frames < 1 or max_keyframes < 1:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, num_frames - 1, min(num_frames, max_keyframes))).astype(np.int64))


def stereo_points(
    left: np.ndarray,
    right: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    baseline_m: float,
    step: int = 4,
    min_disparity_px: float = 1.0,
    max_depth_m: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """(points in the rectified left camera [P, 3], grey levels [P] uint8) of one rectified pair."""
    h, w = left.shape
    num_disp = int(min(256, max(16, 16 * int(np.ceil(w / 8 / 16)))))
    sgbm = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=5,
        P1=8 * 25,
        P2=32 * 25,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp = sgbm.compute(left, right).astype(np.float32) / 16.0
    v, u = np.mgrid[0:h:step, 0:w:step]
    d = disp[v, u]
    ok = d >= min_disparity_px
    z = np.where(ok, fx * baseline_m / np.maximum(d, 1e-6), np.inf)
    ok &= z <= max_depth_m
    u, v, z = u[ok].astype(np.float64), v[ok].astype(np.float64), z[ok]
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    return pts, left[v.astype(int), u.astype(int)]


def stereo_map(
    sequence,
    T_world_body: np.ndarray,
    max_keyframes: int = 40,
    step: int = 4,
    max_depth_baselines: float = 40.0,
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """(world points [P, 3] float64, grey [P] uint8) of the keyframes of `sequence` placed by T_world_body [N, 4, 4]."""
    T_world_body = np.asarray(T_world_body, dtype=np.float64)
    if len(T_world_body) != len(sequence):
        raise IslamError(f"the trajectory has {len(T_world_body)} poses, the sequence {len(sequence)} frames")
    c = sequence.camera
    max_depth = max_depth_baselines * float(sequence.baseline_m)
    keys = keyframe_indices(len(sequence), max_keyframes)
    xyz, grey = [], []
    for n, k in enumerate(keys):
        left, right = sequence.stereo(int(k))
        pts, g = stereo_points(
            left, right, c.fx, c.fy, c.cx, c.cy, float(sequence.baseline_m), step=step, max_depth_m=max_depth
        )
        T = T_world_body[k] @ sequence.T_body_cam0
        xyz.append(pts @ T[:3, :3].T + T[:3, 3])
        grey.append(g)
        if progress is not None:
            progress("map", n + 1, len(keys))
    if not xyz:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.uint8)
    return np.concatenate(xyz), np.concatenate(grey).astype(np.uint8)


def write_ply(path: str | Path, xyz: np.ndarray, grey: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY of points [P, 3] with grey colours [P] (written atomically)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    grey = np.full(len(xyz), 200, np.uint8) if grey is None else np.asarray(grey, dtype=np.uint8).reshape(-1)
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["r"] = rec["g"] = rec["b"] = grey
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment islam-gtsam map: keyframe stereo depth\n"
        f"element vertex {len(rec)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    path = Path(path)
    with atomic_open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(rec.tobytes())
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [P, 3] float32, grey [P] uint8) of a PLY written by write_ply."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int(
        next(line.split()[2] for line in data[:end].decode("ascii").splitlines() if line.startswith("element vertex"))
    )
    rec = np.frombuffer(
        data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")], count=count
    )
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1), rec["r"].copy()


def export_run_map(sequence_path: str | Path, cfg, result, max_keyframes: int = 40) -> Path:
    """OUT/map.ply of a finished run: its sequence read again with the run's frame selection."""
    name = "PVGO" if "PVGO" in result.trajectories else "VO"
    sequence = open_sequence(sequence_path, cfg.data)
    xyz, grey = stereo_map(sequence, result.trajectories[name], max_keyframes=max_keyframes)
    log.info(
        "map: %d points from %d keyframes placed by the %s trajectory",
        len(xyz),
        len(keyframe_indices(len(sequence), max_keyframes)),
        name,
    )
    path = write_ply(Path(result.out_dir) / MAP_FILE, xyz, grey)
    _record_in_run_json(Path(result.out_dir), path)
    return path


def _record_in_run_json(out_dir: Path, path: Path) -> None:
    """List map.ply among the run's files in run.json (written after the run finished)."""
    try:
        run = json.loads((out_dir / "run.json").read_text())
    except (OSError, ValueError):
        return
    if isinstance(run, dict) and isinstance(run.get("files"), dict):
        run["files"]["map"] = path.name
        write_json_atomic(out_dir / "run.json", run)
