"""Stereo VO module: flow -> pose network -> scale corrector -> body-frame motion, with validity flags.

Per frame pair k, k+1 of a rectified stereo sequence:
1. Both left images (and the right image of k) are resized to the working size (640 x 448 by
   default); flow (left k -> left k+1) and disparity (left k vs right k) are estimated there.
2. Flow, disparity and the Canny edge mask are brought to 1/4 resolution (`factor`); depth is
   fx * b / d at that resolution.
3. The pose network sees the 1/4 flow and the intrinsics layer, and predicts the camera
   motion T_cam0k_cam0k+1 as (omega, unit t).
4. The scale corrector fits s* with (R, tau) of the inverse motion T_cam0k+1_cam0k (the map of
   points of camera k into camera k+1, eq. 5), over edge pixels with disparity >= the threshold.
5. T_cam0k_cam0k+1 = (R, s* t) is conjugated into the body frame with T_body_cam0.

Numbers are checked before they leave: finite, translation below `max_speed_m_s` * dt, rotation
below `max_rotation_rad`; a pair failing any check (or the scale fit) gets vo_valid False and
the identity motion, so the back-end uses an IMU-only edge for it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Iterable

import cv2
import numpy as np
import torch

from islam_gtsam.data.sequence import PinholeCamera, Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.disparity import DisparityEstimator, disparity_to_depth, downsample_disparity
from islam_gtsam.frontend.flow import FlowEstimator
from islam_gtsam.frontend.posenet import PoseNet, camera_to_body_motion, intrinsics_layer, invert_motion, motion_matrix
from islam_gtsam.frontend.scale import downsample_flow, edge_mask, scale_mask, solve_scale
from islam_gtsam.frontend.torch_lie import so3_log

log = logging.getLogger(__name__)


@dataclass
class PairInputs:
    """Network inputs of a batch of B pairs at 1/4 resolution (float32).

    flow [B, 2, h, w] px; disparity [B, h, w] px (NaN invalid); depth [B, h, w] m (NaN invalid);
    edges [B, h, w] bool; K [B, 3, 3].
    """

    flow: torch.Tensor
    disparity: torch.Tensor
    depth: torch.Tensor
    edges: torch.Tensor
    K: torch.Tensor

    @staticmethod
    def stack(items: list["PairInputs"]) -> "PairInputs":
        return PairInputs(*(torch.cat([getattr(i, f) for i in items], 0)
                            for f in ("flow", "disparity", "depth", "edges", "K")))


@dataclass
class VOOutput:
    """Differentiable VO outputs of B pairs (torch).

    T_cam [B, 4, 4] T_cam0k_cam0k+1 (scaled); T_body [B, 4, 4] T_bk_bk+1; omega [B, 3]; t_unit [B, 3];
    scale [B]; valid [B] bool; num_pixels [B]; rms_px [B] reprojection RMS of the scale fit.
    """

    T_cam: torch.Tensor
    T_body: torch.Tensor
    omega: torch.Tensor
    t_unit: torch.Tensor
    scale: torch.Tensor
    valid: torch.Tensor
    num_pixels: torch.Tensor
    rms_px: torch.Tensor


@dataclass
class VOMeasurements:
    """float64 numpy arrays of K = N - 1 pairs for PVGOProblem: dt_s [K], T_vo [K, 4, 4]
    (T_bk_bk+1), vo_valid [K], and diagnostics scale [K], num_pixels [K], rms_px [K]."""

    dt_s: np.ndarray
    T_vo: np.ndarray
    vo_valid: np.ndarray
    scale: np.ndarray
    num_pixels: np.ndarray
    rms_px: np.ndarray


def resize_to(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize a grayscale image to width x height (area filter when shrinking)."""
    if image.shape[:2] == (height, width):
        return image
    shrink = image.shape[1] > width or image.shape[0] > height
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class StereoVO:
    """Glue of flow, disparity, pose network and scale corrector.

    Args:
        camera: intrinsics of the rectified pair at the sequence's native size.
        baseline_m: stereo baseline.
        T_body_cam0: [4, 4] extrinsics.
        flow, disparity: estimators (see flow.py, disparity.py).
        posenet: the pose network (eval mode is set by `measure`).
        working_size: (width, height) the images are resized to; both divisible by `factor`.
        factor: resolution divisor of flow, disparity and pose (TartanVO: 4).
        min_disparity_px: disparity threshold of the scale mask, in working-resolution pixels.
        canny: (low, high) thresholds of the edge mask.
        min_pixels: fewest kept pixels for a valid scale.
        max_speed_m_s, max_rotation_rad: plausibility bounds.
        refine_iterations: robust Gauss-Newton steps of the scale fit after the closed form
            (0 = the paper's closed form alone).
        robust, robust_px: robust kernel of those steps and its width in working pixels.
            On real KITTI 06 (frames 12 -> 13, ground-truth direction) the plain closed form is
            15 % short (large-flow outliers dominate G), Cauchy 0.5-0.7 % (tests/frontend/test_scale.py).
    """

    def __init__(self, camera: PinholeCamera, baseline_m: float, T_body_cam0: np.ndarray,
                 flow: FlowEstimator, disparity: DisparityEstimator, posenet: PoseNet,
                 working_size: tuple[int, int] = (640, 448), factor: int = 4,
                 min_disparity_px: float = 1.0, canny: tuple[int, int] = (50, 150),
                 min_pixels: int = 50, max_speed_m_s: float = 50.0, max_rotation_rad: float = 1.0,
                 refine_iterations: int = 8, robust: str = "cauchy", robust_px: float = 1.0):
        W, H = working_size
        if W % factor or H % factor:
            raise IslamError(f"working size {W}x{H} must be divisible by {factor}; change data.image_width_px/height_px")
        if baseline_m <= 0:
            raise IslamError(f"stereo baseline must be positive, got {baseline_m} m; check the calibration")
        self.camera_native = camera
        self.camera_work = camera.resized(W, H)
        self.camera_q = camera.resized(W // factor, H // factor)
        self.baseline_m = float(baseline_m)
        self.T_body_cam0 = np.asarray(T_body_cam0, dtype=np.float64)
        self.flow, self.disparity, self.posenet = flow, disparity, posenet
        self.working_size, self.factor = (W, H), factor
        self.min_disparity_px = float(min_disparity_px)
        self.canny = canny
        self.min_pixels = min_pixels
        self.max_speed_m_s, self.max_rotation_rad = max_speed_m_s, max_rotation_rad
        self.refine_iterations = refine_iterations
        self.robust, self.robust_px_q = robust, float(robust_px) / factor

    # ------------------------------------------------------------------ inputs
    def pair_inputs(self, left_k: np.ndarray, left_k1: np.ndarray, right_k: np.ndarray) -> PairInputs:
        """Flow, disparity, depth, edges of one pair at 1/4 resolution (batch of 1)."""
        W, H = self.working_size
        native = (self.camera_native.height_px, self.camera_native.width_px)
        for name, img in (("left k", left_k), ("left k+1", left_k1), ("right k", right_k)):
            if np.shape(img)[:2] != native:
                raise IslamError(f"{name} image is {np.shape(img)[1]}x{np.shape(img)[0]} but the calibration is for "
                                 f"{native[1]}x{native[0]}; give rectified frames at the calibrated size")
        a, b, r = (resize_to(np.asarray(x), W, H) for x in (left_k, left_k1, right_k))
        flow = self.flow.estimate(a, b).float()[None]  # [1, 2, H, W]
        disp = self.disparity.estimate(a, r).float()  # [H, W]
        h, w = H // self.factor, W // self.factor
        flow_q = downsample_flow(flow, self.factor)
        disp_q = downsample_disparity(disp, self.factor)[None]
        depth_q, _ = disparity_to_depth(disp_q, self.camera_q.fx, self.baseline_m)
        edges = torch.from_numpy(edge_mask(a, (h, w), *self.canny))[None]
        K = torch.as_tensor(self.camera_q.K, dtype=torch.float32)[None]
        return PairInputs(flow_q, disp_q, depth_q, edges, K)

    # ------------------------------------------------------------------ differentiable core
    def forward(self, inputs: PairInputs, dt_s: torch.Tensor | None = None) -> VOOutput:
        """Pose net + scale corrector + body-frame conjugation on a batch (keeps gradients)."""
        B, _, h, w = inputs.flow.shape
        omega, t_unit = self.posenet(inputs.flow, intrinsics_layer(inputs.K, h, w))
        T_unit = motion_matrix(omega, t_unit)  # T_cam0k_cam0k+1 with |t| = 1
        T_inv = invert_motion(T_unit)  # T_cam0k+1_cam0k: X_k+1 = R X_k + tau (eq. 5)
        # the threshold is in working pixels; the disparity here is at 1/factor of that
        mask = scale_mask(inputs.edges, inputs.disparity, self.min_disparity_px / self.factor)
        res = solve_scale(inputs.flow, inputs.depth, mask, inputs.K, T_inv[:, :3, :3], T_inv[:, :3, 3],
                          min_pixels=self.min_pixels, fallback=0.0, refine_iterations=self.refine_iterations,
                          robust=self.robust, robust_scale_px=self.robust_px_q)
        T_cam = motion_matrix(omega, res.s[:, None] * t_unit)
        T_body = camera_to_body_motion(T_cam, torch.as_tensor(self.T_body_cam0, dtype=T_cam.dtype))
        valid = res.valid & self._plausible(omega, res.s, T_body, dt_s)
        return VOOutput(T_cam, T_body, omega, t_unit, res.s, valid, res.num_pixels, res.rms_px)

    def _plausible(self, omega, s, T_body, dt_s) -> torch.Tensor:
        with torch.no_grad():
            ok = torch.isfinite(T_body).flatten(1).all(1) & torch.isfinite(omega).all(1)
            ok &= so3_log(T_body[:, :3, :3]).norm(dim=-1) <= self.max_rotation_rad
            if dt_s is not None:
                ok &= s <= self.max_speed_m_s * dt_s.to(s)
            return ok

    # ------------------------------------------------------------------ whole sequence
    def measure(self, sequence: Sequence, batch_size: int = 16,
                progress: Callable[[Iterable], Iterable] | None = None) -> VOMeasurements:
        """VO of every consecutive pair of `sequence`, frames read lazily (one pair in memory
        plus a batch of 1/4-resolution inputs)."""
        N = len(sequence)
        if N < 2:
            raise IslamError(f"sequence {sequence.name} has {N} frame(s); VO needs at least 2")
        dt_all = np.diff(sequence.t_ns).astype(np.float64) * 1e-9
        self.posenet.eval()
        chunks: list[VOOutput] = []
        pending: list[PairInputs] = []
        ks = range(N - 1)
        prev_left, prev_right = sequence.stereo(0)
        for k in (progress(ks) if progress else ks):
            left, right = sequence.stereo(k + 1)
            pending.append(self.pair_inputs(prev_left, left, prev_right))
            prev_left, prev_right = left, right
            if len(pending) == batch_size or k == N - 2:
                k0 = k + 1 - len(pending)
                with torch.inference_mode():
                    chunks.append(self.forward(PairInputs.stack(pending), torch.as_tensor(dt_all[k0:k + 1])))
                pending = []
        out = {f: torch.cat([getattr(c, f) for c in chunks], 0) for f in ("T_body", "valid", "scale", "num_pixels", "rms_px")}
        T_vo = out["T_body"].double().numpy()
        valid = out["valid"].numpy().astype(bool)
        T_vo[~valid] = np.eye(4)  # never pass an unusable motion on, even with its flag
        if not valid.all():
            log.warning("VO: %d of %d pairs flagged as unusable", int((~valid).sum()), len(valid))
        return VOMeasurements(dt_all, T_vo, valid, out["scale"].double().numpy(),
                              out["num_pixels"].numpy(), out["rms_px"].double().numpy())


def build_vo(cfg, sequence: Sequence, posenet: PoseNet, flow: FlowEstimator | None = None,
             disparity: DisparityEstimator | None = None) -> StereoVO:
    """A StereoVO for `sequence` from a resolved `Config` (data.image_*_px and the frontend section)."""
    from islam_gtsam.frontend.disparity import make_disparity_estimator
    from islam_gtsam.frontend.flow import DISFlow, make_flow_estimator

    fe = cfg.frontend
    if flow is None:
        flow = DISFlow(fe.flow_dis_preset) if fe.flow == "dis" else make_flow_estimator(fe.flow)
    disparity = disparity or make_disparity_estimator(fe.disparity)
    factor = 4
    return StereoVO(sequence.camera, sequence.baseline_m, sequence.T_body_cam0, flow, disparity, posenet,
                    working_size=(cfg.data.image_width_px, cfg.data.image_height_px), factor=factor,
                    min_disparity_px=fe.scale_min_disparity_px, canny=(fe.scale_canny_low, fe.scale_canny_high),
                    min_pixels=fe.scale_min_pixels, max_speed_m_s=fe.vo_max_speed_m_s,
                    max_rotation_rad=fe.vo_max_rotation_rad, refine_iterations=fe.scale_refine_iterations,
                    robust=fe.scale_robust, robust_px=fe.scale_robust_px)
