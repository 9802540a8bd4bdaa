"""The front-end's working size: as asked when it shrinks, never an upsample (issue 10, item 5)."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.data.sequence import PinholeCamera, Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.frontend.vo import build_vo, working_size_for


@pytest.mark.parametrize(
    "native, requested, expected",
    [
        ((752, 480), (640, 448), (640, 448)),  # EuRoC: a shrink (non-uniform, as the paper's input), kept as asked
        ((1241, 376), (640, 448), (640, 192)),  # KITTI asked at 640x448 would stretch its height: aspect kept instead
        ((1226, 370), (640, 448), (640, 192)),  # KITTI 06's size
        ((1241, 376), (640, 192), (640, 192)),  # the kitti preset
        ((640, 192), (640, 448), (640, 192)),  # a KITTI-like render at its own size
        ((320, 224), (640, 448), (320, 224)),  # a small render is never enlarged
        ((322, 226), (640, 448), (320, 224)),  # ... only rounded down to the pose net's grid
        ((640, 480), (640, 448), (640, 448)),
        ((1280, 720), (640, 448), (640, 448)),
    ],
)
def test_working_size_table(native, requested, expected):
    assert working_size_for(native, requested) == expected


def test_working_size_never_upsamples_and_keeps_aspect_when_it_refuses():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        native = tuple(int(x) for x in rng.integers(16, 2000, 2))
        requested = tuple(int(x) for x in rng.integers(4, 500, 2) * 4)
        W, H = working_size_for(native, requested)
        assert W % 4 == 0 and H % 4 == 0
        assert max(native[0], 4) >= W and max(native[1], 4) >= H
        assert requested[0] >= W and requested[1] >= H
        if requested[0] > native[0] or requested[1] > native[1]:
            s = min(requested[0] / native[0], requested[1] / native[1], 1.0)
            # uniform scale, each side rounded down to the 4-px grid
            assert native[0] * s - 4 < W <= native[0] * s + 1e-6 or W == 4
            assert native[1] * s - 4 < H <= native[1] * s + 1e-6 or H == 4
    with pytest.raises(IslamError):
        working_size_for((0, 10), (640, 448))


def test_kitti_preset_working_size():
    data = load_config("kitti").data
    assert (data.image_width_px, data.image_height_px) == (640, 192)


def _small_sequence(w=160, h=112):
    rng = np.random.default_rng(1)
    frames = [
        (rng.integers(0, 255, (h, w), dtype=np.uint8), rng.integers(0, 255, (h, w), dtype=np.uint8)) for _ in range(2)
    ]
    cam = PinholeCamera(120.0, 120.0, w / 2 - 0.5, h / 2 - 0.5, w, h)
    return Sequence(
        name="small",
        format="euroc",
        root="",
        t_ns=np.array([0, 50_000_000], np.int64),
        camera=cam,
        baseline_m=0.1,
        T_body_cam0=np.eye(4),
        load_stereo=lambda k: frames[k],
    ), frames


def test_build_vo_keeps_a_small_sequence_at_its_own_size(caplog):
    seq, frames = _small_sequence()
    with caplog.at_level("INFO", logger="islam_gtsam.frontend.vo"):
        vo = build_vo(load_config("euroc"), seq, PoseNet())  # asks for 640 x 448
    assert vo.working_size == (160, 112)
    assert any("never upsampled" in r.getMessage() for r in caplog.records)
    assert vo.camera_work.fx == pytest.approx(seq.camera.fx) and vo.camera_work.cy == pytest.approx(seq.camera.cy)
    inputs = vo.pair_inputs(frames[0][0], frames[1][0], frames[0][1])
    assert tuple(inputs.flow.shape) == (1, 2, 28, 40)
    vo.close()


def test_allow_upsample_restores_the_requested_size():
    seq, _ = _small_sequence()
    vo = build_vo(load_config("euroc", {"data.allow_upsample": True}), seq, PoseNet())
    assert vo.working_size == (640, 448)
    vo.close()
