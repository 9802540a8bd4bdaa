"""What every stage of one run shares (`RunContext`) and what one pass hands on (`Estimates`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.config import Config
from islam_gtsam.loop.record import LoopRecord
from islam_gtsam.run_state import NoRunState, RunState, StageTiming

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, int], None]
"""progress(stage, done, total): called as a stage advances (the CLI draws one bar per stage)."""

STAGES = ("read", "vo", "imu", "loops", "backend", "learning", "eval")
VO_BATCH = 16  # frame pairs per pose-network batch


def no_progress(stage: str, done: int, total: int) -> None:
    return None


@dataclass
class RunContext:
    """What every stage of one run shares: config, output folder, bookkeeping."""

    cfg: Config
    out_dir: Path | None
    state: RunState | NoRunState
    progress: ProgressCallback
    timings: dict[str, StageTiming] = field(default_factory=dict)
    cpu_ms_per_pair: dict[str, float] = field(default_factory=dict)  # timing name -> thread CPU ms per frame pair
    notes: list[str] = field(default_factory=list)
    loops: LoopRecord | None = None  # of the loop stage, when it ran
    plot: dict[str, Any] = field(default_factory=dict)  # title and up_axis of the run's plots

    def note(self, text: str) -> None:
        log.warning(text)
        self.notes.append(text)

    def timed(self, stage: str, frames: int, t0: float) -> None:
        self.timings[stage] = StageTiming(time.perf_counter() - t0, frames)

    @property
    def run_dir(self) -> Path:
        """The run folder; only the stages that write one ask (learning_setup's first pass has none)."""
        if self.out_dir is None:
            raise RuntimeError("this pass writes no run folder (out_dir None)")
        return self.out_dir


@dataclass
class Estimates:
    """The front-end and back-end results of one pass: trajectories [N, 4, 4] by name, the problem,
    the solve summary, and what imperative learning reuses (VO module, cached inputs, IMU front-end)."""

    trajectories: dict[str, np.ndarray]
    vo_valid: np.ndarray
    problem: Any = None
    backend: dict[str, Any] | None = None
    vo: Any = None
    vo_inputs: Any = None
    imu: Any = None
    imu_frontend: Any = None
    loop_inputs: Any = None  # loop.measurement network: the network's PairInputs of the loop pairs, by (i, j)


def frame_groundtruth(ctx: RunContext, sequence):
    """Ground truth at the frame stamps, or None (absent, or covering fewer than 2 frames)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is not None and len(gt) < 2:
        ctx.notes.append("ground truth covers fewer than 2 frames: no evaluation")
        return None
    return gt
