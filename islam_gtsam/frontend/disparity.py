"""Stereo disparity estimators behind one interface, with OpenCV SGBM as the CPU default.

`estimate(left, right) -> disparity [H, W]` float32 torch (px, left image; NaN where invalid) of a
rectified pair (cam1 at +x of cam0, so a point at column u in the left image is at u - d in the
right one). `disparity_to_depth` turns it into depth = fx * b / d with invalid pixels marked.
A learned estimator plugs in through `TorchDisparityEstimator`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import cv2
import numpy as np
import torch
from torch import nn

from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.flow import run_pair_module, to_gray_u8


@runtime_checkable
class DisparityEstimator(Protocol):
    """estimate(left, right) -> disparity [H, W] float32 px (NaN = invalid)."""

    name: str

    def estimate(self, left: np.ndarray | torch.Tensor, right: np.ndarray | torch.Tensor) -> torch.Tensor: ...


class SGBMDisparity:
    """OpenCV semi-global block matching (Hirschmueller 2008).

    Args:
        max_disparity_px: search range in input pixels (rounded up to a multiple of 16 at the
            matching resolution).
        block_size: matching window (odd).
        mode: 'sgbm' (5 directions) | 'hh' (8 directions, slower) | '3way' (fastest).
        downscale: match at 1/downscale of the input and upsample the result (nearest, values
            x downscale). The front-end only needs disparity at 1/4 of the working size, and
            matching 640x448 at full size costs ~8x more (0.3-0.5 s vs 0.06 s per pair on 2 cores).
    """

    _MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}

    def __init__(self, max_disparity_px: int = 128, block_size: int = 5, mode: str = "sgbm", downscale: int = 2):
        if mode not in self._MODES:
            raise IslamError(f"unknown SGBM mode '{mode}'; choose one of {', '.join(self._MODES)}")
        if block_size < 1 or block_size % 2 == 0:
            raise IslamError(f"SGBM block_size must be odd and positive, got {block_size}")
        if downscale < 1:
            raise IslamError(f"SGBM downscale must be >= 1, got {downscale}")
        self.downscale = int(downscale)
        num = int(np.ceil(max(16, max_disparity_px / downscale) / 16.0)) * 16
        self.name = f"sgbm-{mode}"
        self._sgbm = cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=num,
            blockSize=block_size,
            P1=8 * block_size**2,
            P2=32 * block_size**2,
            disp12MaxDiff=1,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            mode=self._MODES[mode],
        )

    def estimate(self, left, right) -> torch.Tensor:
        a, b = to_gray_u8(left), to_gray_u8(right)
        if a.shape != b.shape:
            raise IslamError(f"left and right images differ in size: {a.shape} vs {b.shape}")
        f = self.downscale
        H, W = a.shape
        if f > 1:
            if H % f or W % f:
                raise IslamError(f"image {W}x{H} is not divisible by the SGBM downscale {f}; resize it first")
            a = cv2.resize(a, (W // f, H // f), interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, (W // f, H // f), interpolation=cv2.INTER_AREA)
        raw = self._sgbm.compute(a, b)  # int16, 4 fractional bits; invalid < 0
        disp = raw.astype(np.float32) * (f / 16.0)
        disp[raw <= 0] = np.nan
        if f > 1:
            disp = np.repeat(np.repeat(disp, f, axis=0), f, axis=1)
        return torch.from_numpy(disp)


class TorchDisparityEstimator:
    """Adapter for a learned stereo network: module([B, 2, H, W] left/right in [0, 1]) -> [B, 1, H, W] px."""

    def __init__(
        self, module: nn.Module, name: str = "learned", device: str | torch.device = "cpu", differentiable: bool = False
    ):
        from islam_gtsam.devices import resolve_device

        self.device = resolve_device(device)
        self.module = module.to(self.device)
        self.name = name
        self.differentiable = differentiable

    def estimate(self, left, right) -> torch.Tensor:
        a, disp = run_pair_module(self.module, left, right, self.device, self.differentiable)
        if disp.shape != (1, 1) + tuple(a.shape[-2:]):
            raise ValueError(f"disparity module returned {tuple(disp.shape)}, expected [1, 1, H, W]")
        disp = disp[0, 0].float().cpu()  # the rest of the front-end is on the CPU
        return torch.where(disp > 0, disp, torch.full_like(disp, float("nan")))


def disparity_to_depth(
    disparity_px: torch.Tensor, fx_px: float, baseline_m: float, min_disparity_px: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """depth = fx * b / d for disparity [..., H, W] -> (depth_m, valid); invalid depth is NaN.

    Disparity and fx must be in the pixels of the same resolution.
    """
    if fx_px <= 0 or baseline_m <= 0:
        raise IslamError(f"fx ({fx_px}) and baseline ({baseline_m} m) must be positive; check the calibration")
    valid = torch.isfinite(disparity_px) & (disparity_px > min_disparity_px)
    safe = torch.where(valid, disparity_px, torch.ones_like(disparity_px))
    depth = torch.where(valid, fx_px * baseline_m / safe, torch.full_like(disparity_px, float("nan")))
    return depth, valid


def downsample_disparity(disparity_px: torch.Tensor, factor: int, min_valid_fraction: float = 0.5) -> torch.Tensor:
    """Median of the valid disparities of each factor x factor block, rescaled to coarse pixels.

    [H, W] or [B, H, W] -> [h, w] / [B, h, w]. The median (not the mean) keeps a block on a depth
    edge at one of the two surfaces instead of a depth between them, which matters because the
    scale fit uses exactly the edge pixels. A block with fewer than min_valid_fraction valid
    pixels is NaN.
    """
    if factor == 1:  # a block of one pixel: its own value (NaN stays NaN)
        return disparity_px
    x = disparity_px[None] if disparity_px.ndim == 2 else disparity_px
    B, H, W = x.shape
    if H % factor or W % factor:
        raise IslamError(f"disparity {W}x{H} is not a multiple of {factor}; resize the images to the working size")
    blocks = x.reshape(B, H // factor, factor, W // factor, factor).permute(0, 1, 3, 2, 4)
    blocks = blocks.reshape(B, H // factor, W // factor, factor * factor)
    frac = torch.isfinite(blocks).to(x.dtype).mean(-1)
    med = torch.nanmedian(blocks, dim=-1).values / factor
    out = torch.where(frac >= min_valid_fraction, med, torch.full_like(med, float("nan")))
    return out[0] if disparity_px.ndim == 2 else out


def make_disparity_estimator(name: str, **sgbm_options) -> DisparityEstimator:
    """The estimator named by frontend.stereo.disparity ('sgbm', with SGBMDisparity's keyword
    arguments; 'learned' needs a module)."""
    if name == "sgbm":
        return SGBMDisparity(**sgbm_options)
    if name == "learned":
        raise IslamError("frontend.stereo.disparity 'learned' needs a stereo network; none is shipped yet, use 'sgbm'")
    raise IslamError(f"unknown disparity estimator '{name}'; use 'sgbm'")
