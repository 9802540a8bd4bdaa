"""ORB stereo points against the renderer's exact depth; Hamming distances and the bag of words
against plain numpy references."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.config import LoopConfig
from islam_gtsam.loop.features import extract_frame, hamming_rows, make_orb
from islam_gtsam.loop.vocabulary import bow_vector, similarity, train_vocabulary


def _hamming_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.bitwise_xor(a, b), axis=1).sum(axis=1)


def test_hamming_rows_matches_bit_counting(rng):
    a = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    assert np.array_equal(hamming_rows(a, b), _hamming_reference(a, b))
    assert np.array_equal(hamming_rows(a, a), np.zeros(300))


@pytest.fixture(scope="module")
def rendered_frame():
    from islam_gtsam.sim.synth import render_frame
    from islam_gtsam.testing.revisit import revisit_sequence

    rs = revisit_sequence(laps=0.2)
    return rs, render_frame(rs.plan, 0)


@pytest.mark.slow
def test_stereo_points_match_rendered_depth(rendered_frame):
    rs, frame = rendered_frame
    seq = rs.sequence
    feats = extract_frame(make_orb(LoopConfig()), frame.left, frame.right, seq.camera, seq.baseline_m, LoopConfig())
    ok = feats.has_depth
    assert ok.sum() >= 150, ok.sum()
    u = np.rint(feats.keypoints_px[ok, 0]).astype(int)
    v = np.rint(feats.keypoints_px[ok, 1]).astype(int)
    depth = frame.depth0
    # Compare where the true depth is smooth (ORB corners sit on occlusion edges too).
    win = np.stack(
        [
            depth[np.clip(v + dv, 0, depth.shape[0] - 1), np.clip(u + du, 0, depth.shape[1] - 1)]
            for dv in (-2, 0, 2)
            for du in (-2, 0, 2)
        ]
    )
    smooth = (win.max(0) - win.min(0)) < 0.03 * win.mean(0)
    z_true = depth[v, u][smooth]
    rel = np.abs(feats.points_cam0[ok, 2][smooth] - z_true) / z_true
    assert smooth.sum() >= 100
    assert np.median(rel) < 0.012, np.median(rel)  # measured 0.0086 (0.07 px of disparity)
    assert np.quantile(rel, 0.9) < 0.035, np.quantile(rel, 0.9)  # measured 0.024
    # x, y follow from the pinhole model at the keypoint.
    p = feats.points_cam0[ok]
    assert np.allclose(p[:, 0] / p[:, 2] * seq.camera.fx + seq.camera.cx, feats.keypoints_px[ok, 0])


def test_no_right_image_gives_features_without_points(rendered_frame):
    rs, frame = rendered_frame
    feats = extract_frame(
        make_orb(LoopConfig()), frame.left, None, rs.sequence.camera, rs.sequence.baseline_m, LoopConfig()
    )
    assert len(feats) > 100 and not feats.has_depth.any() and "no right image" in feats.reason


def test_blank_image_has_no_features():
    blank = np.full((240, 376), 128, np.uint8)
    from islam_gtsam.data.sequence import PinholeCamera

    feats = extract_frame(
        make_orb(LoopConfig()), blank, blank, PinholeCamera(200, 200, 188, 120, 376, 240), 0.11, LoopConfig()
    )
    assert len(feats) == 0 and feats.reason


def test_bow_similarity_is_the_dbow2_l1_score(rng):
    idf = rng.uniform(0.1, 2.0, 50)
    a = bow_vector(rng.integers(0, 50, 200), idf)
    b = bow_vector(rng.integers(0, 50, 200), idf)
    assert np.isclose(a.sum(), 1.0) and np.isclose(b.sum(), 1.0)
    s = similarity(a, np.stack([a, b]))
    assert np.isclose(s[0], 1.0, atol=1e-6)
    assert np.isclose(s[1], 1.0 - 0.5 * np.abs(a - b).sum(), atol=1e-6)
    disjoint = bow_vector(np.array([0, 1]), idf), bow_vector(np.array([2, 3]), idf)
    assert similarity(disjoint[0], disjoint[1][None])[0] == 0.0


def test_vocabulary_separates_descriptor_clusters(rng):
    centres = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    bits = np.unpackbits(centres, axis=1)

    def noisy(labels):  # 5 % of the bits flipped: far closer to their centre than to any other
        return np.packbits(bits[labels] ^ (rng.random((labels.size, 256)) < 0.05), axis=1)

    frames = [noisy(rng.integers(0, 20, 300)) for _ in range(10)]
    vocab = train_vocabulary(frames, 20, 10, 3000, np.random.default_rng(0))
    labels = np.repeat(np.arange(20), 30)
    words = vocab.assign(noisy(labels))
    # Each cluster maps to one word (purity) for most clusters; k-majority can merge a few.
    purity = np.mean([np.mean(words[labels == c] == np.bincount(words[labels == c]).argmax()) for c in range(20)])
    assert purity > 0.95, purity
    assert len(np.unique(words)) >= 17
    assert np.all(vocab.idf >= 0)
