"""map.ply: stereo points of a textured plane at a known depth come back at that depth, moved by the
trajectory's pose, and the binary PLY reads back."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.evaluation.map_export import keyframe_indices, read_ply, stereo_map, write_ply
from islam_gtsam.geometry.lie import make_se3, so3_exp


def _plane_pair(depth_m: float, fx: float, baseline_m: float, size=(240, 320)):
    """A fronto-parallel textured plane: the right image is the left one shifted by d = fx b / Z."""
    import cv2

    h, w = size
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 64)).astype(np.float32), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    d = fx * baseline_m / depth_m
    assert abs(d - round(d)) < 1e-9
    left = tex[:, 32 : 32 + w].copy()
    right = tex[:, 32 + int(round(d)) : 32 + int(round(d)) + w].copy()  # x_r = x_l - d
    return left, right


def test_plane_points_sit_at_their_depth_and_move_with_the_pose(tmp_path):
    fx, b, Z = 200.0, 0.1, 1.0  # disparity 20 px
    left, right = _plane_pair(Z, fx, b)

    class TwoFrames(SimpleNamespace):  # the parts of a Sequence stereo_map uses
        def __len__(self):
            return 2

    seq = TwoFrames(
        camera=PinholeCamera(fx, fx, 159.5, 119.5, 320, 240),
        baseline_m=b,
        T_body_cam0=np.eye(4),
        stereo=lambda k: (left, right),
    )
    T = np.stack([np.eye(4), make_se3(so3_exp(np.array([0.0, 0.3, 0.0])), np.array([1.0, 2.0, 3.0]))])
    xyz, grey = stereo_map(seq, T, max_keyframes=2, step=4)
    half = len(xyz) // 2
    assert half > 500 and grey.dtype == np.uint8
    first = xyz[:half]
    assert np.median(first[:, 2]) == pytest.approx(Z, rel=0.01)
    assert np.percentile(np.abs(first[:, 2] - Z), 90) < 0.03
    # the second keyframe's points: the same camera points through T[1]
    back = (xyz[half:] - T[1][:3, 3]) @ T[1][:3, :3]
    assert np.median(back[:, 2]) == pytest.approx(Z, rel=0.01)
    path = write_ply(tmp_path / "map.ply", xyz, grey)
    pts, g = read_ply(path)
    np.testing.assert_allclose(pts, xyz.astype(np.float32))
    np.testing.assert_array_equal(g, grey)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")


def test_keyframes_are_spread_evenly():
    assert keyframe_indices(100, 5).tolist() == [0, 25, 50, 74, 99]
    assert keyframe_indices(3, 10).tolist() == [0, 1, 2]
    assert keyframe_indices(0, 10).size == 0
