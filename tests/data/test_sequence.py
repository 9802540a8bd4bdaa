"""Sequence building blocks added for the readers: prefetching iteration, left-only reads,
per-frame metadata under subset, and the shared validation helpers."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from islam_gtsam.data import euroc
from islam_gtsam.data.euroc import read_euroc
from islam_gtsam.data.sequence import ImuSamples, PinholeCamera, Sequence, check_imu, check_increasing, read_gray
from islam_gtsam.errors import IslamError
from tests.data.builders import write_euroc


def counting_sequence(n: int, fail_at: int = -1):
    started: list[int] = []
    lock = threading.Lock()

    def load(k: int):
        with lock:
            started.append(k)
        if k == fail_at:
            raise IslamError(f"frame {k}: cannot read the image")
        return np.full((2, 3), k, np.uint8), np.full((2, 3), 100 + k, np.uint8)

    seq = Sequence(
        "s",
        "euroc",
        "/x",
        np.arange(n, dtype=np.int64) * 50_000_000,
        PinholeCamera(1, 1, 1, 1, 3, 2),
        0.1,
        np.eye(4),
        load,
        metadata={"frame_index": np.arange(n) * 10, "note": "kept"},
    )
    return seq, started


@pytest.mark.parametrize("prefetch", [0, 1, 3])
def test_frames_order_and_bounded_readahead(prefetch):
    seq, started = counting_sequence(7)
    for k, left, right in seq.frames(prefetch=prefetch):
        assert left[0, 0] == k and right[0, 0] == 100 + k
        assert max(started) <= k + prefetch  # never more than `prefetch` pairs ahead
    assert sorted(started) == list(range(7))


def test_frames_propagates_reader_errors_and_stops_early():
    seq, started = counting_sequence(6, fail_at=2)
    seen = []
    with pytest.raises(IslamError, match="frame 2"):
        for k, _, _ in seq.frames(prefetch=2):
            seen.append(k)
    assert seen == [0, 1]
    seq, started = counting_sequence(50)
    for k, _, _ in seq.frames(prefetch=2):
        if k == 3:
            break
    assert max(started) <= 5


def test_subset_slices_per_frame_metadata():
    seq, _ = counting_sequence(10)
    sub = seq.subset(start=1, count=3, stride=3)
    np.testing.assert_array_equal(sub.metadata["frame_index"], [10, 40, 70])
    assert sub.metadata["note"] == "kept"
    assert sub.left(2)[0, 0] == 7


def test_left_reads_only_the_left_image(tmp_path, rng, monkeypatch):
    written = write_euroc(tmp_path / "sim", rng)
    calls = []
    original = euroc.read_gray
    monkeypatch.setattr(euroc, "read_gray", lambda path: calls.append(path) or original(path))
    seq = read_euroc(tmp_path / "sim")
    np.testing.assert_array_equal(seq.left(1), written["images"]["cam0"][1])
    assert len(calls) == 1 and "cam0" in str(calls[0])


def test_check_helpers():
    check_increasing(np.array([1, 2, 3]), "f.csv")
    with pytest.raises(IslamError, match=r"f.csv: timestamps are not strictly increasing at sample 2"):
        check_increasing(np.array([1, 2, 2]), "f.csv")
    t = np.arange(10, dtype=np.int64) * 5_000_000
    good = ImuSamples(t, np.zeros((10, 3)), np.zeros((10, 3)))
    check_imu(good, 0.05, "imu.csv")
    bad = ImuSamples(t, np.zeros((10, 3)), np.where(np.arange(10)[:, None] == 4, np.nan, 0.0) * np.ones((10, 3)))
    with pytest.raises(IslamError, match=r"imu.csv: IMU sample 4 .* is not finite"):
        check_imu(bad, 0.05, "imu.csv")
    with pytest.raises(IslamError, match="holds no samples"):
        check_imu(ImuSamples(t[:0], np.zeros((0, 3)), np.zeros((0, 3))), 0.05, "imu.csv")


def test_read_gray_converts_colour_and_16_bit(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 1] = 200
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    np.testing.assert_array_equal(read_gray(tmp_path / "c.png"), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    deep = np.full((4, 5), 65535, np.uint16)
    deep[0, 0] = 0
    cv2.imwrite(str(tmp_path / "d.png"), deep)
    image = read_gray(tmp_path / "d.png")
    assert image.dtype == np.uint8 and image[0, 0] == 0 and image[1, 1] == 255
    with pytest.raises(IslamError, match="absent.png: cannot read the image"):
        read_gray(tmp_path / "absent.png")
