"""Optical-flow estimators behind one interface, with OpenCV DIS as the fast CPU default.

Every estimator maps two grayscale images of the same size to the flow of the first to the
second: `estimate(img0, img1) -> flow [2, H, W]` (float32 torch, px; channel 0 = du, 1 = dv), so
img0(u, v) ~ img1(u + du, v + dv). Images are uint8 numpy [H, W] or float torch [H, W] / [1, H, W]
in [0, 1]. A learned estimator (any torch module taking [B, 2, H, W] normalized images and
returning [B, 2, H, W] flow) plugs in through `TorchFlowEstimator`, so the VO module never
needs to know which one it runs.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from islam_gtsam.errors import IslamError


@runtime_checkable
class FlowEstimator(Protocol):
    """estimate(img0, img1) -> flow [2, H, W] float32 px (img0 -> img1)."""

    name: str

    def estimate(self, img0: np.ndarray | torch.Tensor, img1: np.ndarray | torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class SeededFlowEstimator(Protocol):
    """A FlowEstimator that also takes an initial flow [2, H, W] (DISFlow; StereoVO's temporal flow)."""

    name: str
    accepts_initial: bool

    def estimate(
        self,
        img0: np.ndarray | torch.Tensor,
        img1: np.ndarray | torch.Tensor,
        initial: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor: ...


def to_gray_u8(img: np.ndarray | torch.Tensor) -> np.ndarray:
    """A grayscale image as contiguous uint8 [H, W] (torch floats are taken in [0, 1])."""
    if torch.is_tensor(img):
        t = img.detach().cpu()
        if t.ndim == 3 and t.shape[0] == 1:
            t = t[0]
        if t.is_floating_point():
            t = (t.clamp(0, 1) * 255.0).round()
        img = t.to(torch.uint8).numpy()
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise IslamError(f"expected a grayscale image [H, W], got shape {img.shape}")
    if img.dtype != np.uint8:
        raise IslamError(f"expected a uint8 image, got {img.dtype}; scale float images to [0, 1] torch tensors")
    return np.ascontiguousarray(img)


def to_gray_float(img: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A grayscale image as float32 torch [1, H, W] in [0, 1]."""
    if torch.is_tensor(img) and img.is_floating_point():
        t = img.float()
        return t[None] if t.ndim == 2 else t
    return torch.from_numpy(to_gray_u8(img).astype(np.float32) / 255.0)[None]


def _check_pair(img0: np.ndarray, img1: np.ndarray) -> None:
    if img0.shape != img1.shape:
        raise IslamError(f"the two images differ in size: {img0.shape} vs {img1.shape}")


class DISFlow:
    """OpenCV Dense Inverse Search (Kroeger et al. 2016): a fast CPU dense flow.

    Args:
        preset: 'ultrafast' | 'fast' | 'medium' (OpenCV's presets: accuracy vs speed).
        variational_iterations: refinement iterations (None = the preset's).
        finest_scale: finest pyramid level DIS computes (0 = the input size; None = the preset's:
            'medium' stops at 1/2 of its input, 'fast' / 'ultrafast' at 1/4) before upsampling the
            flow to the input size. On images shrunk to 1/2 of the working size, 'medium' therefore
            finishes on the 1/4 grid the pose network sees (`flow_on_grid`, frontend.vo.flow_compute_scale).
    """

    accepts_initial = True  # estimate(..., initial=): StereoVO passes the previous pair's flow

    _PRESETS = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }

    def __init__(
        self, preset: str = "medium", variational_iterations: int | None = None, finest_scale: int | None = None
    ):
        if preset not in self._PRESETS:
            raise IslamError(f"unknown DIS preset '{preset}'; choose one of {', '.join(self._PRESETS)}")
        if finest_scale is not None and finest_scale < 0:
            raise IslamError(f"DIS finest_scale must be >= 0, got {finest_scale}")
        self.name = f"dis-{preset}"
        self._settings = (self._PRESETS[preset], variational_iterations, finest_scale)
        self._dis = self._make()
        self._dis_seeded = None  # the instance of seeded calls, made on the first (estimate)

    def _make(self):
        preset, variational_iterations, finest_scale = self._settings
        dis = cv2.DISOpticalFlow_create(preset)
        if variational_iterations is not None:
            dis.setVariationalRefinementIterations(int(variational_iterations))
        if finest_scale is not None:
            dis.setFinestScale(int(finest_scale))
        return dis

    def estimate(self, img0, img1, initial: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Flow [2, H, W] of img0 -> img1; `initial` [2, H, W] (px, e.g. the previous frame pair's flow)
        is DIS's temporal candidate: at every pyramid level each patch starts from whichever of it and
        the coarser level's flow matches better (SSD), so a good guess extends DIS's reach to the large
        displacements of fast forward motion (and a bad one can mislead it: `StereoVO._temporal_flow`).

        Seeded calls run on a second DIS instance: OpenCV's DIS keeps the temporal candidates of its last
        seeded call, and even a zero seed is not neutral (a zero candidate at every level pulls
        ambiguous patches to zero), so the instance for unseeded calls is never given one."""
        a, b = to_gray_u8(img0), to_gray_u8(img1)
        _check_pair(a, b)
        if initial is None:
            flow = self._dis.calc(a, b, None)  # [H, W, 2] float32
            return torch.from_numpy(np.ascontiguousarray(flow.transpose(2, 0, 1)))
        init = np.asarray(initial.detach().cpu().numpy() if torch.is_tensor(initial) else initial, np.float32)
        if init.shape != (2,) + a.shape:
            raise IslamError(f"initial flow must be [2, {a.shape[0]}, {a.shape[1]}], got {tuple(init.shape)}")
        init = np.ascontiguousarray(np.nan_to_num(init, nan=0.0, posinf=0.0, neginf=0.0).transpose(1, 2, 0))
        if self._dis_seeded is None:
            self._dis_seeded = self._make()
        flow = self._dis_seeded.calc(a, b, init)  # [H, W, 2] float32, written into init
        return torch.from_numpy(np.ascontiguousarray(flow.transpose(2, 0, 1)))


def shrink(image_u8: np.ndarray, scale: int) -> np.ndarray:
    """A uint8 image [H, W] shrunk by an integer factor -> [H / scale, W / scale] (block means, INTER_AREA)."""
    if scale == 1:
        return image_u8
    H, W = image_u8.shape[:2]
    if scale < 1 or H % scale or W % scale:
        raise IslamError(f"image {W}x{H} cannot be shrunk by {scale}; use a working size divisible by it")
    return cv2.resize(image_u8, (W // scale, H // scale), interpolation=cv2.INTER_AREA)


def pool_flow(flow_px: torch.Tensor, pool: int) -> torch.Tensor:
    """Flow [B, 2, H, W] (px) average-pooled by `pool` and rescaled to the pixels of the coarse grid."""
    return flow_px if pool == 1 else F.avg_pool2d(flow_px, pool) / pool


def flow_on_grid(
    estimator: FlowEstimator, img0: np.ndarray, img1: np.ndarray, factor: int = 4, compute_scale: int = 1
) -> torch.Tensor:
    """Flow of two working-size images on the 1/factor grid: [1, 2, H / factor, W / factor], px of that grid.

    The estimator runs on the images shrunk by `compute_scale` (which must divide `factor`); its
    flow is average-pooled to the grid. This is the chain of `StereoVO.pair_inputs` (which caches
    the shrunk images per frame); a pose network trained on flow made elsewhere should use it.
    """
    if factor % compute_scale:
        raise IslamError(f"flow compute scale {compute_scale} must divide the pose-net factor {factor}")
    a, b = (shrink(to_gray_u8(x), compute_scale) for x in (img0, img1))
    return pool_flow(estimator.estimate(a, b).float()[None], factor // compute_scale)


def run_pair_module(
    module: nn.Module, img0, img1, device: torch.device, differentiable: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run a learned two-image module on ([1, H, W] img0, img1) stacked as [1, 2, H, W] in [0, 1].

    Returns (img0 as [1, H, W] float, the module's output); no autograd graph unless differentiable.
    """
    a, b = to_gray_float(img0), to_gray_float(img1)
    if a.shape != b.shape:
        raise IslamError(f"the two images differ in size: {tuple(a.shape)} vs {tuple(b.shape)}")
    x = torch.cat([a, b], 0)[None].to(device)
    with torch.enable_grad() if differentiable else torch.inference_mode():
        return a, module(x)


class TorchFlowEstimator:
    """Adapter for a learned flow network: module([B, 2, H, W] images in [0, 1]) -> [B, 2, H, W] px.

    The module runs under `torch.inference_mode` unless `differentiable` is True.
    """

    def __init__(
        self, module: nn.Module, name: str = "learned", device: str | torch.device = "cpu", differentiable: bool = False
    ):
        from islam_gtsam.devices import resolve_device

        self.device = resolve_device(device)
        self.module = module.to(self.device)
        self.name = name
        self.differentiable = differentiable

    def estimate(self, img0, img1) -> torch.Tensor:
        a, flow = run_pair_module(self.module, img0, img1, self.device, self.differentiable)
        if flow.shape != (1, 2) + tuple(a.shape[-2:]):
            raise ValueError(f"flow module returned {tuple(flow.shape)}, expected [1, 2, {a.shape[-2]}, {a.shape[-1]}]")
        return flow[0].float().cpu()  # the rest of the front-end is on the CPU


def make_flow_estimator(name: str) -> FlowEstimator:
    """The estimator named by frontend.vo.flow ('dis'; 'learned' needs a module: use TorchFlowEstimator)."""
    if name == "dis":
        return DISFlow()
    if name == "learned":
        raise IslamError("frontend.vo.flow 'learned' needs a flow network; none is shipped yet, use 'dis'")
    raise IslamError(f"unknown flow estimator '{name}'; use 'dis'")
