"""Bad input gives no loop edges and a logged reason, never a crash; bad settings are one IslamError."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from islam_gtsam.config import LoopConfig
from islam_gtsam.data.sequence import PinholeCamera, Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.pairs import read_loop_pairs

CFG = LoopConfig(min_frame_gap=1, vocabulary_words=100, keyframe_stride=1)  # every frame is examined


@pytest.fixture
def loop_pairs(real_data):
    return read_loop_pairs(real_data("euroc/V1_01_easy_loop_pairs"))


def _blank_sequence(n: int, image: np.ndarray | None = None) -> Sequence:
    image = np.full((240, 376), 128, np.uint8) if image is None else image
    return Sequence(
        "blank",
        "euroc",
        "",
        np.arange(n, dtype=np.int64) * 50_000_000,
        PinholeCamera(200, 200, 188, 120, 376, 240),
        0.11,
        np.eye(4),
        lambda k: (image, image),
    )


def test_missing_right_images_give_no_edges_and_say_why(loop_pairs, caplog):
    seq = loop_pairs.sequence

    def no_right(k: int):
        raise IslamError(f"right_img_{k}.png: cannot read the image (missing, truncated or not an image)")

    broken = dataclasses.replace(seq, load_stereo=no_right)
    with caplog.at_level(logging.WARNING, logger="islam_gtsam.loop"):
        # isolated pairs: no temporal check (it would leave them unverified, none having neighbours)
        det = detect_loops(broken, dataclasses.replace(CFG, temporal_min_support=0))
    assert det.edges == []
    assert det.stats.frame_issues == {"stereo pair unreadable": 4}
    assert "stereo pair unreadable" in caplog.text
    # The left images still give queries; the candidates fail for want of 3-D points.
    assert det.verifications and all(v.code == "no_points" for v in det.verifications)


def test_unreadable_frames_and_blank_images_give_no_edges(caplog):
    def unreadable(k: int):
        raise IslamError(f"frame {k}: cannot read the image")

    seq = dataclasses.replace(_blank_sequence(5), load_stereo=unreadable)
    with caplog.at_level(logging.WARNING, logger="islam_gtsam.loop"):
        det = detect_loops(seq, CFG)
    assert det.edges == [] and "left image unreadable" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="islam_gtsam.loop"):
        det = detect_loops(_blank_sequence(5), CFG)
    assert det.edges == [] and det.stats.frame_issues == {"no ORB features in the left image": 5}
    assert "no loop edges" in caplog.text


def test_too_few_features_give_no_edges(caplog):
    # A few isolated dots: a handful of ORB corners, far fewer than min_inliers.
    image = np.full((240, 376), 128, np.uint8)
    image[100:104, 100:104] = 255
    image[150:154, 250:254] = 0
    with caplog.at_level(logging.INFO, logger="islam_gtsam.loop"):
        det = detect_loops(_blank_sequence(4, image), CFG)
    assert det.edges == []
    assert all(not v.accepted for v in det.verifications)
    assert det.stats.frame_issues == {"no left-right ORB match: no 3-D points": 4}
    assert "no 3-D points" in caplog.text


def test_zero_baseline_and_short_sequences_give_no_edges(loop_pairs, caplog):
    det = detect_loops(dataclasses.replace(loop_pairs.sequence, baseline_m=0.0), CFG)
    assert det.edges == [] and "stereo baseline 0.0 m is not positive: no 3-D points" in det.stats.frame_issues
    with caplog.at_level(logging.INFO, logger="islam_gtsam.loop"):
        det = detect_loops(loop_pairs.sequence, LoopConfig(min_frame_gap=10))
    assert det.edges == [] and "no loop candidates" in caplog.text


@pytest.mark.parametrize(
    "change",
    [dict(min_inliers=3), dict(ratio_test=1.5), dict(top_k=0), dict(covariance_scale=0.0), dict(vocabulary_samples=10)],
)
def test_bad_settings_are_one_islam_error(change):
    with pytest.raises(IslamError, match="loop\\."):
        detect_loops(_blank_sequence(3), dataclasses.replace(CFG, **change))


@pytest.mark.parametrize("frame_ids", [[0, 7], [2, 1]])
def test_bad_frame_ids_are_an_islam_error(frame_ids):
    with pytest.raises(IslamError, match="frame_ids"):
        detect_loops(_blank_sequence(3), CFG, frame_ids=frame_ids)
