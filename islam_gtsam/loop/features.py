"""ORB features of a rectified stereo frame and their 3-D points from the right image.

Per frame: ORB keypoints and 256-bit descriptors of the left (cam0) image, and for each left
keypoint a 3-D point in cam0 where a right-image ORB keypoint on the same row (rectified pair,
within `stereo_max_row_px` times the octave scale) matches it. Stereo matching follows ORB-SLAM's
scheme: candidate right keypoints on the band, best Hamming distance with a ratio test, then a
sub-pixel disparity from a parabola through the SAD of a patch slid along the row. Depth is
z = fx * baseline / disparity.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from islam_gtsam.config import LoopConfig

log = logging.getLogger(__name__)

_PATCH_HALF_PX = 5
_SEARCH_HALF_PX = 5


@dataclass(frozen=True)
class FrameFeatures:
    """ORB features of one frame.

    Attributes:
        keypoints_px: [N, 2] float64 left-image pixel coordinates (u, v).
        octaves: [N] int pyramid level of each keypoint.
        descriptors: [N, 32] uint8 ORB descriptors.
        points_cam0: [N, 3] float64 points in the rectified left camera; NaN where no stereo match.
        reason: why the frame has no (or no 3-D) features, '' when it has them.
    """

    keypoints_px: np.ndarray
    octaves: np.ndarray
    descriptors: np.ndarray
    points_cam0: np.ndarray
    reason: str = ""

    def __len__(self) -> int:
        return int(self.keypoints_px.shape[0])

    @property
    def has_depth(self) -> np.ndarray:
        """[N] bool: keypoints with a stereo 3-D point."""
        return np.isfinite(self.points_cam0[:, 2])

    @staticmethod
    def empty(reason: str) -> "FrameFeatures":
        return FrameFeatures(
            np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 32), np.uint8), np.zeros((0, 3)), reason
        )


def make_orb(cfg: LoopConfig) -> cv2.ORB:
    """The ORB detector: 8 levels at scale 1.2 (ORB-SLAM's settings), FAST threshold 10."""
    return cv2.ORB_create(
        nfeatures=int(cfg.orb_features), scaleFactor=1.2, nlevels=8, edgeThreshold=19, patchSize=31, fastThreshold=10
    )


def detect_orb(orb: cv2.ORB, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORB on a uint8 [H, W] image -> (keypoints_px [N, 2], octaves [N], descriptors [N, 32])."""
    keypoints, descriptors = orb.detectAndCompute(image, None)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    uv = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    octaves = np.array([kp.octave for kp in keypoints], dtype=np.int64)
    return uv, octaves, descriptors


def hamming_knn(query: np.ndarray, train: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest train descriptors [M, 32] uint8 of each query descriptor [N, 32] uint8 under the Hamming
    distance, brute force (cv2.batchDistance): (distances [N, k] int32 ascending, indices [N, k] int64; -1 and
    a distance above 256 where M < k), the lowest index on ties. (faiss-cpu's IndexBinaryFlat was 4.5x
    faster on its own, but in the whole system its import cost ~14 s more process CPU on a 30 s render,
    docs/loop.md, so it is not used.)"""
    query = np.ascontiguousarray(query, np.uint8)
    train = np.ascontiguousarray(train, np.uint8)
    n = query.shape[0]
    if n == 0 or train.shape[0] == 0:
        return np.full((n, k), 1 << 20, np.int32), np.full((n, k), -1, np.int64)
    dist, idx = cv2.batchDistance(query, train, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=k)
    idx = idx.astype(np.int64)
    if idx.shape[1] < k:  # fewer train rows than k
        pad = k - idx.shape[1]
        idx = np.pad(idx, ((0, 0), (0, pad)), constant_values=-1)
        dist = np.pad(dist, ((0, 0), (0, pad)))
    return np.where(idx < 0, 1 << 20, dist).astype(np.int32), idx


def hamming_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances of paired descriptor rows a [P, 32], b [P, 32] uint8 -> [P] int32."""
    x = np.bitwise_xor(np.ascontiguousarray(a).view(np.uint64), np.ascontiguousarray(b).view(np.uint64))
    return np.bitwise_count(x).sum(axis=1, dtype=np.int32)


def _band_pairs(v_left: np.ndarray, v_right: np.ndarray, half_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (left [P], right [P]) with |v_left - v_right| <= half_px of the left keypoint."""
    order = np.argsort(v_right, kind="stable")
    v_sorted = v_right[order]
    lo = np.searchsorted(v_sorted, v_left - half_px, side="left")
    hi = np.searchsorted(v_sorted, v_left + half_px, side="right")
    counts = hi - lo
    left = np.repeat(np.arange(v_left.shape[0]), counts)
    offsets = np.arange(left.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    return left, order[np.repeat(lo, counts) + offsets]


def stereo_points(
    left: np.ndarray,
    right: np.ndarray,
    uv_left: np.ndarray,
    octaves: np.ndarray,
    desc_left: np.ndarray,
    uv_right: np.ndarray,
    octaves_right: np.ndarray,
    desc_right: np.ndarray,
    fx: float,
    cx: float,
    cy: float,
    fy: float,
    baseline_m: float,
    cfg: LoopConfig,
) -> np.ndarray:
    """3-D points in cam0 [N, 3] (NaN where unmatched) of the left keypoints, from right-image ORB matches."""
    n = uv_left.shape[0]
    points = np.full((n, 3), np.nan)
    if n == 0 or uv_right.shape[0] == 0:
        return points
    scale = 1.2 ** octaves.astype(np.float64)
    li, ri = _band_pairs(uv_left[:, 1], uv_right[:, 1], cfg.stereo_max_row_px * scale)
    d = uv_left[li, 0] - uv_right[ri, 0]
    max_disparity_px = fx * baseline_m / 0.1  # nothing nearer than 0.1 m
    ok = (d >= cfg.stereo_min_disparity_px - 1.0) & (d <= max_disparity_px)
    ok &= np.abs(octaves[li] - octaves_right[ri]) <= 1
    li, ri = li[ok], ri[ok]
    if li.size == 0:
        return points
    h = hamming_rows(desc_left[li], desc_right[ri])
    # Best and second-best distance per left keypoint: sort by (left, distance).
    order = np.lexsort((h, li))
    li, ri, h = li[order], ri[order], h[order]
    first = np.flatnonzero(np.r_[True, li[1:] != li[:-1]])
    has_second = np.r_[first[1:], li.size] - first > 1
    second_h = np.where(has_second, h[np.minimum(first + 1, li.size - 1)], 10_000)
    good = (h[first] <= cfg.max_hamming) & (h[first] < cfg.ratio_test * second_h)
    keep_l, keep_r = li[first[good]], ri[first[good]]
    disparity = _refine_disparities(left, right, uv_left[keep_l], uv_right[keep_r, 0])
    valid = np.isfinite(disparity) & (disparity >= cfg.stereo_min_disparity_px)
    keep_l, disparity = keep_l[valid], disparity[valid]
    z = fx * baseline_m / disparity
    u, v = uv_left[keep_l, 0], uv_left[keep_l, 1]
    points[keep_l] = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    return points


def _refine_disparities(left: np.ndarray, right: np.ndarray, uv: np.ndarray, u_right: np.ndarray) -> np.ndarray:
    """Sub-pixel disparities [G] (NaN = rejected): zero-mean SAD of an 11x11 patch slid +-5 px along
    the row of the right image around the ORB match, parabola through the minimum (ORB-SLAM's scheme).

    The disparity belongs to the surface around the integer patch centre; the 3-D point is then
    placed at the keypoint's own sub-pixel position with it.
    """
    out = np.full(uv.shape[0], np.nan)
    h, w = left.shape
    r, s = _PATCH_HALF_PX, _SEARCH_HALF_PX
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ur = np.rint(u_right).astype(np.int64)
    inside = (v - r >= 0) & (v + r < h) & (u - r >= 0) & (u + r < w) & (ur - r - s >= 0) & (ur + r + s < w)
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return out
    dy = np.arange(-r, r + 1)
    rows = (v[idx, None] + dy)[:, :, None]  # [G, 11, 1]
    patch = left[rows, (u[idx, None] + dy)[:, None, :]].astype(np.float32)  # [G, 11, 11]
    strip = right[rows, (ur[idx, None] + np.arange(-r - s, r + s + 1))[:, None, :]].astype(np.float32)
    # Zero-mean patches, so an exposure difference between the cameras does not bias the SAD. One shift
    # at a time on contiguous [G, 121] blocks (a [G, 11, 11 shifts, 11] strided view reduces ~10x slower).
    n_px = (2 * r + 1) ** 2
    patch = patch.reshape(-1, n_px)
    patch = patch - patch.mean(axis=1, keepdims=True)
    costs = np.empty((idx.size, 2 * s + 1), np.float32)  # [G, 11 shifts]
    for shift in range(2 * s + 1):
        window = np.ascontiguousarray(strip[:, :, shift : shift + 2 * r + 1]).reshape(-1, n_px)
        window -= window.mean(axis=1, keepdims=True)
        window -= patch
        np.abs(window, out=window)
        costs[:, shift] = window.sum(axis=1)
    best = np.argmin(costs, axis=1)
    interior = (best > 0) & (best < costs.shape[1] - 1)
    b = np.clip(best, 1, costs.shape[1] - 2)
    g = np.arange(idx.size)
    c0, c1, c2 = costs[g, b - 1], costs[g, b], costs[g, b + 1]
    denom = 2.0 * (c0 + c2 - 2.0 * c1)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(denom > 0, (c0 - c2) / denom, 0.0)
    ok = interior & (np.abs(delta) <= 1.0)
    u_right_refined = ur[idx] + (best - s) + delta
    out[idx[ok]] = (u[idx] - u_right_refined)[ok]
    return out


def extract_frame(
    orb: cv2.ORB, left: np.ndarray, right: np.ndarray | None, camera, baseline_m: float, cfg: LoopConfig
) -> FrameFeatures:
    """Left ORB features with stereo 3-D points (right may be None: no points, reason recorded)."""
    uv, octaves, desc = detect_orb(orb, left)
    if uv.shape[0] == 0:
        return FrameFeatures.empty("no ORB features in the left image")
    points = np.full((uv.shape[0], 3), np.nan)
    reason = ""
    if right is None:
        reason = "no right image: no 3-D points"
    elif right.shape != left.shape:
        reason = (
            f"right image is {right.shape[1]}x{right.shape[0]}, left {left.shape[1]}x{left.shape[0]}: no 3-D points"
        )
    elif not baseline_m > 0:
        reason = f"stereo baseline {baseline_m} m is not positive: no 3-D points"
    else:
        uv_r, oct_r, desc_r = detect_orb(orb, right)
        points = stereo_points(
            left,
            right,
            uv,
            octaves,
            desc,
            uv_r,
            oct_r,
            desc_r,
            camera.fx,
            camera.cx,
            camera.cy,
            camera.fy,
            baseline_m,
            cfg,
        )
        if not np.isfinite(points[:, 2]).any():
            reason = "no left-right ORB match: no 3-D points"
    return FrameFeatures(uv, octaves, desc, points, reason)
