"""Flow and disparity estimators: known synthetic shifts, depth conversion, downsampling,
the learned-estimator adapters and user errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.disparity import (
    DisparityEstimator,
    SGBMDisparity,
    TorchDisparityEstimator,
    disparity_to_depth,
    downsample_disparity,
    make_disparity_estimator,
)
from islam_gtsam.frontend.flow import DISFlow, FlowEstimator, TorchFlowEstimator, make_flow_estimator
from islam_gtsam.frontend.scale import downsample_flow, edge_mask


def _texture(h=448, w=640, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def _shift(img, du, dv):
    """img1(u + du, v + dv) = img0(u, v)."""
    M = np.float32([[1, 0, du], [0, 1, dv]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_dis_recovers_a_known_subpixel_shift():
    img0 = _texture()
    img1 = _shift(img0, 3.4, -1.7)
    est = DISFlow("medium")
    assert isinstance(est, FlowEstimator)
    flow = est.estimate(img0, img1)
    assert flow.shape == (2, 448, 640) and flow.dtype == torch.float32
    inner = flow[:, 40:-40, 40:-40]
    assert float(inner[0].median()) == pytest.approx(3.4, abs=0.05)
    assert float(inner[1].median()) == pytest.approx(-1.7, abs=0.05)
    # at 1/4 resolution the same motion is 1/4 of the pixels
    q = downsample_flow(flow[None], 4)[0]
    assert q.shape == (2, 112, 160)
    assert float(q[0, 10:-10, 10:-10].median()) == pytest.approx(3.4 / 4, abs=0.02)


def test_sgbm_recovers_a_known_disparity_and_depth():
    left = _texture(seed=1)
    d_true = 12.25
    right = _shift(left, -d_true, 0.0)  # right(u - d) = left(u)
    est = SGBMDisparity()
    assert isinstance(est, DisparityEstimator)
    disp = est.estimate(left, right)
    assert disp.shape == (448, 640)
    inner = disp[20:-20, 140:-20]
    assert torch.isfinite(inner).float().mean() > 0.95
    # SGBM interpolates sub-pixel disparities with a known pixel-locking bias of a few 0.1 px
    assert float(inner[torch.isfinite(inner)].median()) == pytest.approx(d_true, abs=0.25)
    # the columns with u < max disparity cannot be matched: marked invalid, not zero
    assert torch.isnan(disp[:, :100]).float().mean() > 0.9
    depth, valid = disparity_to_depth(disp, fx_px=400.0, baseline_m=0.11)
    assert torch.isnan(depth[~valid]).all()
    med = float(depth[20:-20, 140:-20][valid[20:-20, 140:-20]].median())
    assert med == pytest.approx(400.0 * 0.11 / d_true, rel=0.025)


def test_disparity_to_depth_marks_invalid_and_rejects_bad_calibration():
    d = torch.tensor([[10.0, 0.0, -3.0, float("nan")]])
    depth, valid = disparity_to_depth(d, 500.0, 0.2)
    assert valid.tolist() == [[True, False, False, False]]
    assert depth[0, 0] == pytest.approx(10.0) and torch.isnan(depth[0, 1:]).all()
    with pytest.raises(IslamError, match="baseline"):
        disparity_to_depth(d, 500.0, 0.0)


def test_downsample_disparity_is_a_valid_median_per_block():
    d = torch.full((8, 8), float("nan"))
    d[:4, :4] = torch.tensor([[8.0, 8.0, 8.0, 40.0]] * 4)  # a depth edge inside a block
    d[:4, 4:] = 12.0
    d[4:, :4][:1] = 20.0  # only 4 of 16 valid: dropped
    q = downsample_disparity(d, 4)
    assert q.shape == (2, 2)
    assert q[0, 0] == pytest.approx(8.0 / 4)  # one of the surfaces, not the mean 16
    assert q[0, 1] == pytest.approx(3.0)
    assert torch.isnan(q[1]).all()
    with pytest.raises(IslamError, match="multiple"):
        downsample_disparity(torch.zeros(6, 8), 4)


def test_edge_mask_pools_canny_edges():
    img = np.zeros((448, 640), np.uint8)
    img[:, 320:] = 200  # one vertical edge
    m = edge_mask(img, (112, 160))
    assert m.shape == (112, 160) and m.dtype == bool
    cols = np.flatnonzero(m.any(0))
    assert set(cols) <= {79, 80} and m[:, cols].all(0).all()


class _ShiftNet(nn.Module):
    """A stand-in learned flow network: a constant flow field."""

    def forward(self, x):
        B, _, H, W = x.shape
        out = torch.zeros(B, 2, H, W)
        out[:, 0] = 1.5
        return out


class _StereoNet(nn.Module):
    def forward(self, x):
        out = torch.full((x.shape[0], 1) + x.shape[2:], 7.0)
        out[..., :3] = 0.0  # no match
        return out


def test_learned_estimators_plug_into_the_same_interface():
    img = _texture(64, 96)
    flow_est = TorchFlowEstimator(_ShiftNet())
    disp_est = TorchDisparityEstimator(_StereoNet())
    assert isinstance(flow_est, FlowEstimator) and isinstance(disp_est, DisparityEstimator)
    flow = flow_est.estimate(img, img)
    assert flow.shape == (2, 64, 96) and float(flow[0].mean()) == 1.5
    disp = disp_est.estimate(torch.from_numpy(img).float() / 255, torch.from_numpy(img).float() / 255)
    assert disp.shape == (64, 96) and torch.isnan(disp[:, :3]).all() and (disp[:, 3:] == 7.0).all()


def test_user_errors_are_one_line_islam_errors():
    with pytest.raises(IslamError, match="differ in size"):
        DISFlow().estimate(_texture(64, 96), _texture(64, 80))
    with pytest.raises(IslamError, match="uint8"):
        DISFlow().estimate(np.zeros((8, 8), np.float64), np.zeros((8, 8), np.float64))
    with pytest.raises(IslamError, match="preset"):
        DISFlow("slowest")
    with pytest.raises(IslamError, match="learned"):
        make_flow_estimator("learned")
    with pytest.raises(IslamError, match="unknown"):
        make_disparity_estimator("bm")
    with pytest.raises(IslamError, match="odd"):
        SGBMDisparity(block_size=4)


# ---------------------------------------------------------------- reduced-resolution chain (issue 6, section 4)
def test_shrink_is_a_block_mean_and_rejects_indivisible_sizes():
    from islam_gtsam.frontend.flow import shrink

    img = _texture(64, 96, seed=3)
    small = shrink(img, 2)
    ref = img.reshape(32, 2, 48, 2).astype(np.float64).mean(axis=(1, 3))
    assert small.shape == (32, 48) and small.dtype == np.uint8
    assert np.abs(small.astype(np.float64) - ref).max() <= 0.5 + 1e-9  # rounding of the exact mean only
    assert shrink(img, 1) is img
    with pytest.raises(IslamError, match="cannot be shrunk"):
        shrink(_texture(63, 96), 2)


@pytest.mark.parametrize("compute_scale", [1, 2, 4])
def test_flow_on_grid_recovers_a_known_shift_in_quarter_pixels(compute_scale):
    """DIS on the working images shrunk by 1, 2 or 4, pooled to the 1/4 grid: the same motion in 1/4 px."""
    from islam_gtsam.frontend.flow import flow_on_grid

    img0 = _texture(seed=4)
    img1 = _shift(img0, 6.0, -2.8)
    q = flow_on_grid(DISFlow("medium"), img0, img1, factor=4, compute_scale=compute_scale)
    assert q.shape == (1, 2, 112, 160) and q.dtype == torch.float32
    inner = q[0, :, 12:-12, 12:-12]
    assert float(inner[0].median()) == pytest.approx(6.0 / 4, abs=0.03)
    assert float(inner[1].median()) == pytest.approx(-2.8 / 4, abs=0.03)
    with pytest.raises(IslamError, match="divide"):
        flow_on_grid(DISFlow("medium"), img0, img1, factor=4, compute_scale=3)


def test_dis_finest_scale_is_applied_and_checked():
    img0 = _texture(seed=5)
    img1 = _shift(img0, 2.5, 1.0)
    full = DISFlow("medium", finest_scale=0).estimate(img0, img1)
    coarse = DISFlow("medium", finest_scale=3).estimate(img0, img1)
    assert full.shape == coarse.shape == (2, 448, 640)
    # both find the motion; stopping at 1/8 of the input gives a visibly different (coarser) field
    for flow in (full, coarse):
        assert float(flow[0, 40:-40, 40:-40].median()) == pytest.approx(2.5, abs=0.1)
    assert float((full - coarse).abs().mean()) > 1e-3
    with pytest.raises(IslamError, match="finest_scale"):
        DISFlow("medium", finest_scale=-1)


def test_sgbm_on_shrunk_images_reproduces_the_old_half_size_matching_exactly():
    """The VO now shrinks the images itself (frontend.stereo.compute_scale = 2) and SGBM matches what it is
    given; the old path (SGBMDisparity(downscale=2) on the working images, upsampled, pooled by 4)
    gives the very same 1/4-grid disparity."""
    from islam_gtsam.frontend.flow import shrink

    left = _texture(seed=6)
    right = _shift(left, -18.5, 0.0)
    old = downsample_disparity(SGBMDisparity(max_disparity_px=128, downscale=2).estimate(left, right), 4)
    new_px = SGBMDisparity(max_disparity_px=64, downscale=1).estimate(shrink(left, 2), shrink(right, 2))
    new = downsample_disparity(new_px, 2)
    assert new.shape == old.shape == (112, 160)
    assert torch.equal(torch.isnan(old), torch.isnan(new))
    assert torch.allclose(old[~torch.isnan(old)], new[~torch.isnan(new)])
    assert float(new[10:-10, 50:-10].nanmedian()) == pytest.approx(18.5 / 4, abs=0.1)
    assert downsample_disparity(new, 1) is new  # a factor of 1 is the grid itself


def test_sgbm_3way_at_half_size_recovers_a_known_disparity():
    from islam_gtsam.frontend.flow import shrink

    left = _texture(seed=7)
    right = _shift(left, -22.0, 0.0)
    est = make_disparity_estimator("sgbm", max_disparity_px=64, mode="3way", downscale=1)
    q = downsample_disparity(est.estimate(shrink(left, 2), shrink(right, 2)), 2)
    inner = q[10:-10, 50:-10]
    assert torch.isfinite(inner).float().mean() > 0.95
    assert float(inner.nanmedian()) == pytest.approx(22.0 / 4, abs=0.06)
