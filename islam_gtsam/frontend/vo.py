"""Stereo VO module: flow -> pose network -> scale corrector -> body-frame motion, with validity flags.

Per frame pair k, k+1 of a rectified stereo sequence:
1. Both left images (and the right image of k) are resized to the working size (640 x 448 by
   default), each frame once (a frame's images are kept for the next pair). Flow (left k -> left
   k+1), disparity (left k vs right k) and the Canny edges of left k are computed on the working
   images shrunk by `flow_scale`, `disparity_scale`, `edge_scale` (1 = the working size), flow in
   one thread while disparity and edges run in another (`threads` = 2; OpenCV releases the GIL).
2. Flow, disparity and the edge mask are brought to 1/4 resolution (`factor`): flow average-pooled,
   disparity a block median, edges max-pooled, values in 1/4-grid pixels; depth is fx * b / d there.
3. The pose network sees the 1/4 flow and the intrinsics layer, and predicts the camera
   motion T_cam0k_cam0k+1 as (omega, unit t).
4. The scale corrector fits s* with (R, tau) of the inverse motion T_cam0k+1_cam0k (the map of
   points of camera k into camera k+1, eq. 4), over edge pixels with disparity >= the threshold.
5. T_cam0k_cam0k+1 = (R, s* t) is conjugated into the body frame with T_body_cam0.

Numbers are checked before they leave: finite, translation below `max_speed_m_s` * dt, rotation
below `max_rotation_rad`; a pair failing any check (or the scale fit) gets vo_valid False and
the identity motion, so the back-end uses an IMU-only edge for it.

`StereoVO.timer` accumulates wall and thread-CPU seconds per stage (resize, flow, disparity,
edges, pose net, scale); `iter_batches` overlaps the pose network of one batch with the flow and
disparity of the next.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, cast

import cv2
import numpy as np
import torch

from islam_gtsam.config import ScaleConfig, StereoConfig, VOConfig
from islam_gtsam.data.sequence import PinholeCamera, Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.disparity import (
    DisparityEstimator,
    disparity_to_depth,
    downsample_disparity,
    make_disparity_estimator,
)
from islam_gtsam.frontend.flow import (
    DISFlow,
    FlowEstimator,
    SeededFlowEstimator,
    make_flow_estimator,
    pool_flow,
    shrink,
)
from islam_gtsam.frontend.posenet import (
    PoseNet,
    camera_to_body_motion,
    intrinsics_layer,
    invert_motion,
    motion_matrix,
)
from islam_gtsam.frontend.scale import edge_mask, scale_mask, solve_scale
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
        return PairInputs(
            *(torch.cat([getattr(i, f) for i in items], 0) for f in ("flow", "disparity", "depth", "edges", "K"))
        )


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


STAGES = ("resize", "flow", "disparity", "edges", "pose net", "scale")
"""Stages timed by StereoVO.timer (resize: working-size and shrunk images, once per frame)."""


@dataclass
class StageClock:
    """Accumulated wall and CPU seconds of one stage over `calls` calls covering `items` pairs.

    cpu_s is the CPU time of the thread that ran the stage (time.thread_time), so stages running
    concurrently in different threads are each charged their own work only.
    """

    wall_s: float = 0.0
    cpu_s: float = 0.0
    calls: int = 0
    items: int = 0


@dataclass
class StageTimer:
    """Thread-safe per-stage clocks: `with timer("flow"): ...`."""

    clocks: dict[str, StageClock] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @contextmanager
    def __call__(self, stage: str, items: int = 1):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
            with self._lock:
                clock = self.clocks.setdefault(stage, StageClock())
                clock.wall_s += wall
                clock.cpu_s += cpu
                clock.calls += 1
                clock.items += items

    def reset(self) -> None:
        with self._lock:
            self.clocks.clear()

    def per_pair_ms(self, pairs: int) -> dict[str, dict[str, float]]:
        """stage -> {'wall_ms', 'cpu_ms'} per frame pair (over `pairs` pairs)."""
        with self._lock:
            return {
                name: {"wall_ms": 1e3 * c.wall_s / max(pairs, 1), "cpu_ms": 1e3 * c.cpu_s / max(pairs, 1)}
                for name, c in self.clocks.items()
            }


class _FrameImages:
    """One frame's left image at the working size and shrunk by each scale used, made once.

    Matched by content (a private copy of the native image), so a caller that refills one buffer
    in place never gets another frame's images.
    """

    def __init__(self, native: np.ndarray, working: np.ndarray):
        self.native = np.array(native, copy=True)
        self.images = {1: working}

    def matches(self, native: np.ndarray) -> bool:
        return self.native.shape == native.shape and np.array_equal(self.native, native)

    def prepare(self, scales: Iterable[int]) -> None:
        for scale in scales:
            if scale not in self.images:
                self.images[scale] = shrink(self.images[1], scale)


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
        vo, stereo, scale: the `frontend.vo`, `frontend.stereo` and `frontend.scale` sections of the
            config (islam_gtsam/config.py holds their defaults and help; None = the defaults), e.g.
            `StereoVO(..., scale=ScaleConfig(min_pixels=10))`. Used here:
            scale.min_disparity_px, the disparity threshold of the scale mask in working pixels;
            scale.canny_low / canny_high, the edge mask; scale.min_pixels, the fewest kept pixels of a
            valid scale; vo.max_speed_m_s / max_rotation_rad, the plausibility bounds;
            scale.refine_iterations, robust Gauss-Newton steps of the scale fit after the closed form
            (0 = the paper's closed form alone); scale.robust / robust_px, their kernel and its width
            in working pixels. On real KITTI 06 (frames 12 -> 13, ground-truth direction) the plain
            closed form is 15 % short (large-flow outliers dominate G), Cauchy 0.5-0.7 %
            (tests/frontend/test_scale.py).
            vo.flow_compute_scale, stereo.compute_scale, scale.edge_compute_scale: the flow, disparity
            and edge estimators see the working images shrunk by these factors (`flow_scale`,
            `disparity_scale`, `edge_scale`; each divides `factor`; 1 = the working size; 0 = auto from
            the working width, `auto_compute_scale`). The disparity estimator's result is then in the
            pixels of its input.
        vo.threads: 2 computes flow in the calling thread while disparity and edges run in a worker
            (and `iter_batches` runs the pose network of one batch beside the next); 1 = sequential.
            The numbers do not depend on it. One caller at a time: the instance keeps the last
            two frames' images and its worker threads to itself.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        baseline_m: float,
        T_body_cam0: np.ndarray,
        flow: FlowEstimator,
        disparity: DisparityEstimator,
        posenet: PoseNet,
        working_size: tuple[int, int] = (640, 448),
        factor: int = 4,
        vo: VOConfig | None = None,
        stereo: StereoConfig | None = None,
        scale: ScaleConfig | None = None,
    ):
        vo, stereo, scale = vo or VOConfig(), stereo or StereoConfig(), scale or ScaleConfig()
        W, H = working_size
        if W % factor or H % factor:
            raise IslamError(
                f"working size {W}x{H} must be divisible by {factor}; change data.image_width_px/height_px"
            )
        flow_scale = auto_compute_scale(vo.flow_compute_scale, W)
        edge_scale = auto_compute_scale(scale.edge_compute_scale, W)
        for name, value in (
            ("vo.flow_compute_scale", flow_scale),
            ("stereo.compute_scale", stereo.compute_scale),
            ("scale.edge_compute_scale", edge_scale),
        ):
            if value < 1 or factor % value:
                raise IslamError(f"frontend.{name} {value} must divide the pose-net factor {factor} (use 1, 2 or 4)")
        if vo.threads < 1:
            raise IslamError(f"frontend.vo.threads must be >= 1, got {vo.threads}")
        if baseline_m <= 0:
            raise IslamError(f"stereo baseline must be positive, got {baseline_m} m; check the calibration")
        self.camera_native = camera
        self.camera_work = camera.resized(W, H)
        self.camera_q = camera.resized(W // factor, H // factor)
        self.baseline_m = float(baseline_m)
        self.T_body_cam0 = np.asarray(T_body_cam0, dtype=np.float64)
        self.flow, self.disparity, self.posenet = flow, disparity, posenet
        self.working_size, self.factor = (W, H), factor
        self.min_disparity_px = float(scale.min_disparity_px)
        self.canny = (scale.canny_low, scale.canny_high)
        self.min_pixels = scale.min_pixels
        self.max_speed_m_s, self.max_rotation_rad = vo.max_speed_m_s, vo.max_rotation_rad
        self.refine_iterations = scale.refine_iterations
        self.robust, self.robust_px_q = scale.robust, float(scale.robust_px) / factor
        self.flow_scale, self.edge_scale = int(flow_scale), int(edge_scale)
        self.disparity_scale = int(stereo.compute_scale)
        self.threads = int(vo.threads)
        self.temporal_flow = bool(vo.flow_temporal_init) and bool(getattr(flow, "accepts_initial", False))
        self._last_flow: tuple[_FrameImages, torch.Tensor] | None = None  # (left k+1, flow k -> k+1) of the last pair
        self.timer = StageTimer()
        self._frames: list[_FrameImages] = []  # the last two frames seen (left k+1 of one pair is left k of the next)
        self._workers: ThreadPoolExecutor | None = None

    # ------------------------------------------------------------------ threads
    def _pool(self) -> ThreadPoolExecutor:
        """Two workers: the disparity + edges of a pair, and the pose network of a batch (iter_batches)."""
        if self._workers is None:
            self._workers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="stereo-vo")
            weakref.finalize(self, self._workers.shutdown, wait=False)
        return self._workers

    def close(self) -> None:
        """Stop the worker threads (a later call starts them again)."""
        if self._workers is not None:
            self._workers.shutdown(wait=True)
            self._workers = None

    # ------------------------------------------------------------------ inputs
    def _frame(self, native: np.ndarray) -> _FrameImages:
        for frame in self._frames:
            if frame.matches(native):
                return frame
        W, H = self.working_size
        with self.timer("resize", 0):
            frame = _FrameImages(native, resize_to(native, W, H))
        self._frames = (self._frames + [frame])[-2:]
        return frame

    def pair_inputs(self, left_k: np.ndarray, left_k1: np.ndarray, right_k: np.ndarray) -> PairInputs:
        """Flow, disparity, depth, edges of one pair at 1/4 resolution (batch of 1).

        Images are native-size rectified uint8 [H, W]; a frame passed again (left k+1 of the
        previous pair) reuses its resized images.
        """
        native = (self.camera_native.height_px, self.camera_native.width_px)
        for name, img in (("left k", left_k), ("left k+1", left_k1), ("right k", right_k)):
            if np.shape(img)[:2] != native:
                raise IslamError(
                    f"{name} image is {np.shape(img)[1]}x{np.shape(img)[0]} but the calibration is for "
                    f"{native[1]}x{native[0]}; give rectified frames at the calibrated size"
                )
        W, H = self.working_size
        frame_k, frame_k1 = self._frame(np.asarray(left_k)), self._frame(np.asarray(left_k1))
        with self.timer("resize"):
            frame_k.prepare({self.flow_scale, self.disparity_scale, self.edge_scale})
            frame_k1.prepare({self.flow_scale})
            right = shrink(resize_to(np.asarray(right_k), W, H), self.disparity_scale)
        stereo_job = lambda: self._stereo_part(frame_k, right)
        if self.threads > 1:
            stereo: Future = self._pool().submit(stereo_job)
            flow_q = self._flow_part(frame_k, frame_k1)
            disp_q, edges = stereo.result()
        else:
            flow_q = self._flow_part(frame_k, frame_k1)
            disp_q, edges = stereo_job()
        depth_q, _ = disparity_to_depth(disp_q, self.camera_q.fx, self.baseline_m)
        K = torch.as_tensor(self.camera_q.K, dtype=torch.float32)[None]
        return PairInputs(flow_q, disp_q, depth_q, edges, K)

    def _flow_part(self, frame_k: _FrameImages, frame_k1: _FrameImages) -> torch.Tensor:
        """[1, 2, h, w] flow on the 1/4 grid, in its pixels (the chain of flow.flow_on_grid)."""
        s = self.flow_scale
        with self.timer("flow"):
            if self.temporal_flow:
                flow = self._temporal_flow(frame_k, frame_k1, s)[None]
            else:
                flow = self.flow.estimate(frame_k.images[s], frame_k1.images[s]).float()[None]
            return pool_flow(flow, self.factor // s)

    def _temporal_flow(self, frame_k: _FrameImages, frame_k1: _FrameImages, s: int) -> torch.Tensor:
        """[2, H, W] flow k -> k+1 at compute scale s, seeded by the flow of k-1 -> k at the same pixels.

        DIS takes the seed as its temporal candidate (flow.DISFlow.estimate): a driving camera's flow
        field changes little from one pair to the next, and a highway's 2.5 m per frame moves the road
        by more than DIS's pyramid finds from zero (KITTI 01 render, frames 250-290: the stereo scale of
        13 of 40 pairs came out < 0.85 of the true step from zero, 1 of 40 seeded; docs/frontend.md).
        The first pair, and a pair whose first frame is not the last pair's second, start from zero.
        """
        a, b = frame_k.images[s], frame_k1.images[s]
        last = self._last_flow
        seed = last[1] if last is not None and last[0] is frame_k else None
        estimator = cast(SeededFlowEstimator, self.flow)  # temporal_flow is on only where accepts_initial
        flow = estimator.estimate(a, b, initial=seed).float()
        self._last_flow = (frame_k1, flow)
        return flow

    def _stereo_part(self, frame_k: _FrameImages, right: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """([1, h, w] disparity in 1/4-grid px, NaN invalid; [1, h, w] bool edges)."""
        W, H = self.working_size
        h, w = H // self.factor, W // self.factor
        with self.timer("disparity"):
            disp = self.disparity.estimate(frame_k.images[self.disparity_scale], right).float()
            disp_q = downsample_disparity(disp, self.factor // self.disparity_scale)[None]
        with self.timer("edges"):
            edges = torch.from_numpy(edge_mask(frame_k.images[self.edge_scale], (h, w), *self.canny))[None]
        return disp_q, edges

    # ------------------------------------------------------------------ differentiable core
    def forward(self, inputs: PairInputs, dt_s: torch.Tensor | None = None) -> VOOutput:
        """Pose net + scale corrector + body-frame conjugation on a batch (keeps gradients)."""
        B, _, h, w = inputs.flow.shape
        with self.timer("pose net", B):
            # --device: the network's (a module without parameters runs where its inputs are); the rest stays on the CPU
            dev = next((p.device for p in self.posenet.parameters()), inputs.flow.device)
            omega, t_unit = self.posenet(inputs.flow.to(dev), intrinsics_layer(inputs.K, h, w).to(dev))
            omega, t_unit = omega.to(inputs.flow.device), t_unit.to(inputs.flow.device)
        with self.timer("scale", B):
            return self._scaled_motion(inputs, omega, t_unit, dt_s)

    def _scaled_motion(
        self, inputs: PairInputs, omega: torch.Tensor, t_unit: torch.Tensor, dt_s: torch.Tensor | None
    ) -> VOOutput:
        T_unit = motion_matrix(omega, t_unit)  # T_cam0k_cam0k+1 with |t| = 1
        T_inv = invert_motion(T_unit)  # T_cam0k+1_cam0k: X_k+1 = R X_k + tau (eq. 4)
        # the threshold is in working pixels; the disparity here is at 1/factor of that
        mask = scale_mask(inputs.edges, inputs.disparity, self.min_disparity_px / self.factor)
        res = solve_scale(
            inputs.flow,
            inputs.depth,
            mask,
            inputs.K,
            T_inv[:, :3, :3],
            T_inv[:, :3, 3],
            min_pixels=self.min_pixels,
            fallback=0.0,
            refine_iterations=self.refine_iterations,
            robust=self.robust,
            robust_scale_px=self.robust_px_q,
            allow_negative=True,
        )
        # a negative s* says the camera moved along -t_unit: flow alone cannot tell the sign of a
        # small translation, the stereo depth can
        T_cam = motion_matrix(omega, res.s[:, None] * t_unit)
        sign = torch.where(res.s < 0, -torch.ones_like(res.s), torch.ones_like(res.s))
        t_unit, scale = sign[:, None] * t_unit, sign * res.s
        T_body = camera_to_body_motion(T_cam, torch.as_tensor(self.T_body_cam0, dtype=T_cam.dtype))
        valid = res.valid & self._plausible(omega, scale, T_body, dt_s)
        return VOOutput(T_cam, T_body, omega, t_unit, scale, valid, res.num_pixels, res.rms_px)

    def _plausible(self, omega, s, T_body, dt_s) -> torch.Tensor:
        with torch.no_grad():
            ok = torch.isfinite(T_body).flatten(1).all(1) & torch.isfinite(omega).all(1)
            ok &= so3_log(T_body[:, :3, :3]).norm(dim=-1) <= self.max_rotation_rad
            if dt_s is not None:
                ok &= s <= self.max_speed_m_s * dt_s.to(s)
            return ok

    # ------------------------------------------------------------------ whole sequence
    def measure(
        self,
        sequence: Sequence,
        batch_size: int = 16,
        progress: Callable[[Iterable], Iterable] | None = None,
        keep_inputs: Any = None,
        on_frame: Callable[[int], None] | None = None,
    ) -> VOMeasurements:
        """VO of every consecutive pair of `sequence`, frames read lazily (one pair in memory
        plus a batch of 1/4-resolution inputs, read ahead in a thread: `Sequence.frames`).

        progress: a tqdm-like wrapper over the pair indices; on_frame(n): called after the n-th frame
        is read; keep_inputs: an object with .append(PairInputs) (a PairInputCache) that receives
        every batch's network inputs (imperative learning reuses them).
        """
        N = len(sequence)
        if N < 2:
            raise IslamError(f"sequence {sequence.name} has {N} frame(s); VO needs at least 2")
        dt_all = np.diff(sequence.t_ns).astype(np.float64) * 1e-9
        self.posenet.eval()
        frames: Iterator = ((left, right) for _, left, right in sequence.frames(prefetch=2, last_right=False))
        if progress is not None:
            frames = _with_progress(frames, progress, N)
        if on_frame is not None:
            frames = _counted(frames, on_frame)
        chunks = []
        for _, batch, out in self.iter_batches(frames, dt_all, batch_size):
            chunks.append(out)
            if keep_inputs is not None:
                keep_inputs.append(batch)
        merged = {
            f: torch.cat([getattr(c, f) for c in chunks], 0)
            for f in ("T_body", "valid", "scale", "num_pixels", "rms_px")
        }
        T_vo = merged["T_body"].double().numpy()
        valid = merged["valid"].numpy().astype(bool)
        T_vo[~valid] = np.eye(4)  # never pass an unusable motion on, even with its flag
        if not valid.all():
            log.warning("VO: %d of %d pairs flagged as unusable", int((~valid).sum()), len(valid))
        return VOMeasurements(
            dt_all,
            T_vo,
            valid,
            merged["scale"].double().numpy(),
            merged["num_pixels"].numpy(),
            merged["rms_px"].double().numpy(),
        )

    def iter_batches(
        self, frames: Iterable[tuple[np.ndarray, np.ndarray | None]], dt_s: np.ndarray, batch_size: int = 16
    ) -> Iterator[tuple[int, PairInputs, VOOutput]]:
        """(k0, inputs [B, ...], outputs) per batch of consecutive pairs k0 .. k0 + B - 1, in order.

        frames: (left, right) of frames 0 .. N-1 (the last right image is not used and may be None);
        dt_s: [N - 1] frame intervals. The outputs carry no autograd graph (inference mode). With
        threads > 1 the pose network and scale fit of one batch run in a worker thread while the
        flow and disparity of the next batch are computed, so neither core idles on the network.
        """
        frames = iter(frames)
        try:
            prev_left, prev_right = next(frames)
        except StopIteration:
            return
        pending: list[PairInputs] = []
        running: tuple[int, PairInputs, Future] | None = None
        k = -1
        for k, (left, right) in enumerate(frames):
            if prev_right is None:
                raise IslamError(f"frame {k} has no right image (only the last frame may lack one)")
            pending.append(self.pair_inputs(prev_left, left, prev_right))
            prev_left, prev_right = left, right
            if len(pending) < batch_size:
                continue
            if running is not None:
                yield running[0], running[1], running[2].result()
            running = self._submit_network(k + 1 - len(pending), PairInputs.stack(pending), dt_s)
            pending = []
        if running is not None:
            yield running[0], running[1], running[2].result()
        if pending:
            k0 = k + 1 - len(pending)
            batch = PairInputs.stack(pending)
            yield k0, batch, self._network(batch, dt_s[k0 : k0 + len(pending)])

    def _network(self, batch: PairInputs, dt_s: np.ndarray) -> VOOutput:
        with torch.inference_mode():  # thread-local: entered in the thread that runs it
            return self.forward(batch, torch.as_tensor(dt_s))

    def _submit_network(self, k0: int, batch: PairInputs, dt_s: np.ndarray) -> tuple[int, PairInputs, Future]:
        dt = dt_s[k0 : k0 + batch.flow.shape[0]]
        if self.threads > 1:
            return k0, batch, self._pool().submit(self._network, batch, dt)
        done: Future = Future()
        done.set_result(self._network(batch, dt))
        return k0, batch, done


def _counted(items: Iterable, on_item: Callable[[int], None]) -> Iterator:
    """Yield items, calling on_item(number of items so far) after each."""
    for n, item in enumerate(items, start=1):
        yield item
        on_item(n)


def _with_progress(frames: Iterator, progress: Callable[[Iterable], Iterable], n_frames: int) -> Iterator:
    """Frames, advancing `progress` (a tqdm-like wrapper over the pair indices) once per pair."""
    ticks = iter(progress(range(n_frames - 1)))
    for i, frame in enumerate(frames):
        if i > 0:
            next(ticks, None)
        yield frame
    next(ticks, None)  # let a tqdm-like wrapper close


AUTO_SHRINK_MIN_WIDTH_PX = 480


def auto_compute_scale(scale: int, working_width_px: int) -> int:
    """A configured compute scale, with 0 (auto) resolved: shrink by 2 only from a working width of
    480 px; smaller images lose too many edge pixels and too much flow detail (measured: at 160 x 64
    half of a smoke sequence's pairs fell below the scale fit's 50 edge pixels)."""
    if scale:
        return int(scale)
    return 2 if working_width_px >= AUTO_SHRINK_MIN_WIDTH_PX else 1


def working_size_for(native_wh: tuple[int, int], requested_wh: tuple[int, int], factor: int = 4) -> tuple[int, int]:
    """The (width, height) the front-end resizes a sequence's frames to. Never upsamples.

    The requested size (data.image_width_px x image_height_px) when it enlarges the native frames in
    neither direction: a shrink, also a non-uniform one as asked (EuRoC's 752 x 480 to 640 x 448, the
    paper's input). When it would enlarge either side (a 640 x 192 render, or KITTI's 1241 x 376 asked
    at 640 x 448), the native frames are shrunk uniformly instead, aspect kept, by the largest factor
    s <= 1 that fits them inside the requested box: s = min(W_req / W, H_req / H, 1); each side is
    rounded down to a multiple of `factor` (the pose net's grid), so KITTI becomes 640 x 192 and a
    small render keeps its own size.
    """
    (W, H), (Wr, Hr) = (int(native_wh[0]), int(native_wh[1])), (int(requested_wh[0]), int(requested_wh[1]))
    if min(W, H, Wr, Hr) <= 0:
        raise IslamError(
            f"image sizes must be positive: frames {W}x{H}, working size {Wr}x{Hr}; "
            "check data.image_width_px/height_px and the calibration"
        )
    if Wr <= W and Hr <= H:
        return Wr, Hr
    s = min(Wr / W, Hr / H, 1.0)
    # 1e-9: Wr / W * W can land just below Wr in floating point
    out = tuple(max(factor, int(math.floor(n * s + 1e-9)) // factor * factor) for n in (W, H))
    return out[0], out[1]


def build_vo(
    cfg,
    sequence: Sequence,
    posenet: PoseNet,
    flow: FlowEstimator | None = None,
    disparity: DisparityEstimator | None = None,
) -> StereoVO:
    """A StereoVO for `sequence` from a resolved `Config` (data.image_*_px and the frontend section)."""
    fe = cfg.frontend
    if flow is None:
        flow = DISFlow(fe.vo.dis_preset) if fe.vo.flow == "dis" else make_flow_estimator(fe.vo.flow)
    if disparity is None:
        # the VO shrinks the images itself (stereo.compute_scale): SGBM matches what it is given
        st = fe.stereo
        options = (
            {
                "max_disparity_px": max(16, st.sgbm_max_disparity_px // st.compute_scale),
                "mode": st.sgbm_mode,
                "downscale": 1,
            }
            if st.disparity == "sgbm"
            else {}
        )
        disparity = make_disparity_estimator(st.disparity, **options)
    factor = 4
    native = (sequence.camera.width_px, sequence.camera.height_px)
    requested = (cfg.data.image_width_px, cfg.data.image_height_px)
    working = requested if getattr(cfg.data, "allow_upsample", False) else working_size_for(native, requested, factor)
    if working != requested:
        log.info(
            "frames are %dx%d: working size %dx%d instead of the requested %dx%d (never upsampled, aspect kept)",
            *native,
            *working,
            *requested,
        )
    return StereoVO(
        sequence.camera,
        sequence.baseline_m,
        sequence.T_body_cam0,
        flow,
        disparity,
        posenet,
        working_size=working,
        factor=factor,
        vo=fe.vo,
        stereo=fe.stereo,
        scale=fe.scale,
    )
