"""The front-end over cached inputs, as imperative learning drives it.

The image part of the VO (flow, disparity, depth, edges at 1/4 resolution) does not depend on the
learned parameters, so it is computed once, in the first pass, and kept in a `PairInputCache`:
in memory (float32 chunks as the first pass produced them) or on disk (one raw file per field,
read back by range with plain reads, so neither the file nor its page cache counts in the
process's resident memory). Only the pose network + scale corrector and the IMU denoiser +
preintegration are re-run per imperative iteration.

`PipelineFrontend` gives the trainer two operations:
- `forward(train)`: `Measurements` of every pair (gradients kept for the networks in `train`;
  memory then grows with the sequence: the all-at-once route, used by the unrolled gradient);
- `backward(problem, grad, train)`: the one-step vector-Jacobian product
  dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta), with dU/dz given per pair (`MeasurementGradient`),
  recomputing the pose network batch by batch so that at most one batch's activations are alive.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.measurements import (
    MeasurementGradient,
    Measurements,
    imu_tangent_pairs,
    sanitize_imu,
    vo_tangent_pairs,
)
from islam_gtsam.frontend.vo import PairInputs

log = logging.getLogger(__name__)

FIELDS = ("flow", "disparity", "depth", "edges", "K")


class PairInputCache:
    """PairInputs of K pairs, appended batch by batch in pair order, read back by range.

    Args:
        directory: None keeps the inputs in memory; a folder keeps them on disk in a private
            temporary sub-folder there (removed by `close()` or when the cache is collected).
    """

    def __init__(self, directory: str | Path | None = None):
        self._chunks: list[PairInputs] = []
        self._starts: list[int] = []
        self._len = 0
        self._dir: Path | None = None
        self._meta: dict[str, tuple[tuple[int, ...], torch.dtype, np.dtype]] = {}
        if directory is not None:
            Path(directory).mkdir(parents=True, exist_ok=True)
            self._dir = Path(tempfile.mkdtemp(prefix="pair_inputs_", dir=directory))
            self._finalizer = weakref.finalize(self, shutil.rmtree, str(self._dir), True)

    @property
    def on_disk(self) -> bool:
        return self._dir is not None

    def __len__(self) -> int:
        return self._len

    @property
    def nbytes(self) -> int:
        """Bytes of the cached inputs (in memory or on disk)."""
        if self._dir is not None:
            return sum((self._dir / f"{f}.bin").stat().st_size for f in self._meta)
        return sum(getattr(c, f).numel() * getattr(c, f).element_size() for c in self._chunks for f in FIELDS)

    def append(self, inputs: PairInputs) -> None:
        B = int(inputs.flow.shape[0])
        if self._dir is None:
            self._chunks.append(inputs)
            self._starts.append(self._len)
        else:
            for f in FIELDS:
                x = getattr(inputs, f).detach().cpu().contiguous()
                meta = (tuple(x.shape[1:]), x.dtype, x.numpy().dtype)
                if self._meta.setdefault(f, meta) != meta:
                    raise ValueError(f"PairInputCache: field {f} changed shape or dtype ({meta} vs {self._meta[f]})")
                with open(self._dir / f"{f}.bin", "ab") as handle:
                    handle.write(x.numpy().tobytes())
        self._len += B

    def get(self, k0: int, k1: int) -> PairInputs:
        """PairInputs of pairs k0 .. k1 - 1 (float32 / bool, as appended)."""
        if not 0 <= k0 < k1 <= self._len:
            raise IndexError(f"pairs {k0}..{k1} outside 0..{self._len}")
        if self._dir is None:
            return self._get_memory(k0, k1)
        out = []
        for f in FIELDS:
            row_shape, _, np_dtype = self._meta[f]
            buf = np.empty((k1 - k0, *row_shape), dtype=np_dtype)
            with open(self._dir / f"{f}.bin", "rb") as handle:
                handle.seek(k0 * buf[0].nbytes)
                if handle.readinto(memoryview(buf).cast("B")) != buf.nbytes:
                    raise IslamError(f"the cached front-end inputs in {self._dir} are truncated; rerun")
            out.append(torch.from_numpy(buf))
        return PairInputs(*out)

    def _get_memory(self, k0: int, k1: int) -> PairInputs:
        i = int(np.searchsorted(self._starts, k0, side="right")) - 1
        parts = []
        k = k0
        while k < k1:
            chunk, start = self._chunks[i], self._starts[i]
            n = int(chunk.flow.shape[0])
            hi = min(k1, start + n)
            parts.append(PairInputs(*(getattr(chunk, f)[k - start : hi - start] for f in FIELDS)))
            k, i = hi, i + 1
        return parts[0] if len(parts) == 1 else PairInputs.stack(parts)

    def close(self) -> None:
        self._chunks, self._starts = [], []
        if self._dir is not None:
            self._finalizer()

    @staticmethod
    def of(inputs: PairInputs) -> PairInputCache:
        """A memory cache holding `inputs` (all pairs at once)."""
        cache = PairInputCache()
        cache.append(inputs)
        return cache


def learning_input_cache(
    mode: str,
    memory_limit_mb: float,
    num_pairs: int,
    working_size: tuple[int, int],
    factor: int,
    folder: str | Path | None,
) -> PairInputCache:
    """An empty PairInputCache for imperative learning's inputs: in memory, or on disk in `folder`
    (learning.input_cache; 'auto' goes to disk above learning.input_cache_memory_mb).

    working_size: the VO's (W, H); factor: its 1/factor input grid; folder None = the temp folder.
    """
    w, h = (n // factor for n in working_size)
    # flow (2) + disparity + depth float32, edges bool, K 3 x 3 float32 per pair
    mb = num_pairs * (h * w * (4 * 4 + 1) + 36) / 2**20
    if mode == "auto":
        mode = "disk" if mb > memory_limit_mb else "memory"
    log.info("learning inputs: %.0f MB cached in %s", mb, mode)
    if mode == "disk":
        return PairInputCache(folder if folder is not None else tempfile.gettempdir())
    return PairInputCache()


def cache_pair_inputs(
    vo, sequence, progress: Callable | None = None, directory: str | Path | None = None, batch_size: int = 16
) -> PairInputCache:
    """Flow, disparity, depth and edges of every consecutive pair, computed once (frames read lazily
    with read-ahead, `Sequence.frames`). The first pass of the pipeline fills the same cache as it
    runs the VO (StereoVO.measure(keep_inputs=...)); this is for a front-end without that pass."""
    N = len(sequence)
    if N < 2:
        raise IslamError(f"sequence {sequence.name} has {N} frame(s); imperative learning needs at least 2")
    cache = PairInputCache(directory)
    frames = ((left, right) for _, left, right in sequence.frames(prefetch=2))
    prev_left, prev_right = next(frames)
    pending = []
    ks = iter(progress(range(N - 1)) if progress else range(N - 1))
    for left, right in frames:
        next(ks, None)
        pending.append(vo.pair_inputs(prev_left, left, prev_right))
        prev_left, prev_right = left, right
        if len(pending) == batch_size:
            cache.append(PairInputs.stack(pending))
            pending = []
    if pending:
        cache.append(PairInputs.stack(pending))
    next(ks, None)
    return cache


class PipelineFrontend:
    """The real front-end (StereoVO + ImuFrontend) over cached per-pair inputs.

    Args:
        vo: a StereoVO (pose net + scale corrector + body conjugation); its `forward` is used.
        inputs: a PairInputCache (or PairInputs) of all K pairs.
        imu_frontend: an ImuFrontend; its denoiser (if any) is trained, else the raw IMU is used.
        imu: the sequence's ImuSamples; t_cam_ns: [N] frame timestamps.
        batch_size: pairs per pose-net batch (of the forward and of the batchwise backward).
        imu_window_chunk: denoiser windows per chunk of the batchwise backward.
    """

    def __init__(
        self,
        vo,
        inputs: PairInputCache | PairInputs,
        imu_frontend,
        imu,
        t_cam_ns: np.ndarray,
        batch_size: int = 16,
        imu_window_chunk: int = 32,
    ):
        if imu_frontend is None or imu is None:
            raise IslamError("imperative learning through the PVGO needs the IMU: give an ImuFrontend and the IMU log")
        self.vo, self.imu_frontend, self.imu = vo, imu_frontend, imu
        self.inputs = inputs if isinstance(inputs, PairInputCache) else PairInputCache.of(inputs)
        self.t_cam_ns = np.asarray(t_cam_ns, dtype=np.int64)
        self.dt_s = np.diff(self.t_cam_ns).astype(np.float64) * 1e-9
        self.batch_size, self.imu_window_chunk = int(batch_size), int(imu_window_chunk)
        if self.batch_size < 1 or self.imu_window_chunk < 1:
            raise IslamError(f"batch sizes must be >= 1, got {batch_size} pairs, {imu_window_chunk} IMU windows")
        if len(self.inputs) != len(self.t_cam_ns) - 1:
            raise IslamError(
                f"{len(self.inputs)} cached VO pairs for {len(self.t_cam_ns)} frames; re-cache the front-end inputs"
            )

    def modules(self) -> dict[str, nn.Module]:
        mods = {"vo": self.vo.posenet}
        if self.imu_frontend.denoiser is not None:
            mods["imu"] = self.imu_frontend.denoiser
        return mods

    def _batches(self):
        K = len(self.dt_s)
        for k0 in range(0, K, self.batch_size):
            k1 = min(K, k0 + self.batch_size)
            yield slice(k0, k1), self.inputs.get(k0, k1)

    def forward(self, train: frozenset[str] = frozenset()) -> Measurements:
        """Measurements of every pair (unsanitized: `to_problem` sanitizes); gradients are kept for
        the networks in `train`, so with 'vo' there the activations of ALL batches stay alive."""
        T_body, valid = [], []
        with torch.set_grad_enabled("vo" in train):
            for sl, batch in self._batches():
                out = self.vo.forward(batch, torch.as_tensor(self.dt_s[sl]))
                T_body.append(out.T_body)
                valid.append(out.valid)
        with torch.set_grad_enabled("imu" in train):
            imu = self.imu_frontend.measure(self.imu, self.t_cam_ns)
        return Measurements.combine(self.dt_s, torch.cat(T_body), torch.cat(valid).cpu().numpy().astype(bool), imu)

    def backward(self, problem: Any, grad: MeasurementGradient, train: frozenset[str]) -> None:
        """Accumulate dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta) into the .grad of the networks in `train`.

        problem: the solved PVGOProblem (T_vo, vo_valid, dR_imu are read; its measurements are this
        front-end's sanitized values at the
        current parameters, e.g. `to_problem(self.forward())`); grad: dU/dz per pair. The pose
        network is re-run batch by batch with gradients and each batch's vector-Jacobian product
        is taken at once, so memory does not grow with the sequence. The IMU denoiser is re-run in
        chunks of windows the same way (`_backward_imu`); its preintegration (small per-sample
        tensors, no network) is pulled back in one piece.
        """
        valid = np.ones(len(self.dt_s), bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
        T0 = np.asarray(problem.T_vo)
        if "vo" in train:
            with torch.enable_grad():
                for sl, batch in self._batches():
                    if not valid[sl].any():
                        continue
                    out = self.vo.forward(batch, torch.as_tensor(self.dt_s[sl]))
                    pairs = vo_tangent_pairs(out.T_body, T0[sl], grad.xi_vo[sl], valid[sl])
                    if pairs:
                        torch.autograd.backward([p[0] for p in pairs], [p[1] for p in pairs])
        if "imu" in train and self.imu_frontend.denoiser is not None:
            self._backward_imu(problem, grad)

    def _backward_imu(self, problem: Any, grad: MeasurementGradient) -> None:
        """The IMU half of `backward`, split at the denoiser's per-window outputs (lam, eta, psd):
        (1) the network over every window without a tape; (2) the bias filter + preintegration from
        those outputs as leaves, pulled back from dU/dz (small per-sample tensors); (3) the network
        re-run `imu_window_chunk` windows at a time, each chunk's vector-Jacobian product at once."""
        fe, model = self.imu_frontend, self.imu_frontend.denoiser
        windows, mask = fe.evidence_windows(self.imu)  # with the VO's rest veto, as `measure` uses
        chunks = [
            slice(w0, min(len(windows), w0 + self.imu_window_chunk))
            for w0 in range(0, len(windows), self.imu_window_chunk)
        ]
        with torch.no_grad():
            outs = [model.evidence(windows[c], mask[c]) for c in chunks]
        leaves = [torch.cat([o[i] for o in outs]).requires_grad_(True) for i in (0, 1, 3)]  # lam, eta, psd
        with torch.enable_grad():
            imu = fe.measure(self.imu, self.t_cam_ns, evidence=tuple(leaves))
            dR, dp, dv, _, _, _ = sanitize_imu(imu.dR, imu.dp, imu.dv, imu.cov, imu.valid)
            pairs = imu_tangent_pairs(dR, dp, dv, np.asarray(problem.dR_imu), grad)
            if not pairs:
                return
            torch.autograd.backward([p[0] for p in pairs], [p[1] for p in pairs])
            del imu, dR, dp, dv, pairs
            for c in chunks:
                lam, eta, _, psd = model.evidence(windows[c], mask[c])
                outs_grads = [(x, leaf.grad[c]) for x, leaf in zip((lam, eta, psd), leaves) if leaf.grad is not None]
                if outs_grads:
                    torch.autograd.backward([x for x, _ in outs_grads], [g for _, g in outs_grads])
