"""The run folder of `islam_gtsam.pipeline.run_sequence`: its layout, run.json, and the resume rule.

    run.json          status 'running' -> 'complete' | 'interrupted' | 'failed', stage, files so far
                      (`RunState`, rewritten atomically at every change)
    vo.tum imu.tum pvgo.tum (+ *_before.tum)   trajectories (`write_trajectories`)
    learning/         the trainer's state: a rerun in the same folder resumes it, but only when the
                      run's fingerprint (`run_fingerprint`: the sequence and every setting except the
                      number of imperative iterations) matches the earlier run's (`check_resumable`)

The pipeline owns what goes into the folder; this module owns how it is kept, and `RunResult`,
what a run hands back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.config import Config, to_yaml
from islam_gtsam.data.trajectory_io import write_tum
from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import provenance, write_json_atomic

RUN_FILE = "run.json"
REPORT_FILE = "report.md"
METRICS_FILE = "metrics.json"
LOOPS_FILE = "loops.json"
CHECKPOINT_DIR = "checkpoints"
LEARNING_DIR = "learning"
INPUT_CACHE_DIR = "input_cache"
TRAJECTORY_FILES = {"VO": "vo.tum", "IMU": "imu.tum", "PVGO": "pvgo.tum"}


@dataclass
class StageTiming:
    """Wall time of one stage over `frames` frames (frame pairs for vo / imu)."""

    seconds: float
    frames: int

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class RunResult:
    """What one run produced.

    Attributes:
        out_dir: the output folder.
        status: 'complete' (interrupted and failed runs raise; their run.json says so).
        sequence_name, sequence_format, num_frames: what was run.
        t_ns: [N] frame timestamps; trajectories: name ('VO' | 'IMU' | 'PVGO') -> T_world_body [N, 4, 4].
        ate_m: name -> ATE RMSE (m) after learning, where ground truth exists; ate_before_m likewise
            before learning (equal to ate_m when no iteration ran); ate_alignment: the alignment used.
        timings: stage -> StageTiming; fps_system: frames per second of vo + imu + backend.
        backend: the PVGOResult summary dict, or None when skipped.
        learning: what imperative learning did (iterations run, or why it was skipped).
        notes: logged facts a reader of report.md needs (skipped stages, flagged frames).
        files: kind -> path of every output written.
    """

    out_dir: Path
    status: str
    sequence_name: str
    sequence_format: str
    num_frames: int
    t_ns: np.ndarray
    trajectories: dict[str, np.ndarray]
    ate_m: dict[str, float]
    ate_before_m: dict[str, float]
    timings: dict[str, StageTiming]
    fps_system: float
    backend: dict[str, Any] | None
    learning: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    ate_alignment: str = ""
    loops: dict[str, Any] | None = None  # the loop stage's summary (loops.json), when it ran


class RunState:
    """run.json bookkeeping: the current stage and the files written so far, rewritten atomically."""

    def __init__(self, out_dir: Path, sequence_path: Path, cfg: Config):
        self.out_dir = out_dir
        self.path = out_dir / RUN_FILE
        self.started = time.time()
        self.info: dict[str, Any] = {"status": "running", "stage": "read", "sequence": str(sequence_path),
                                     "preset": cfg.preset, "files": {}, "provenance": provenance(),
                                     "started_unix_s": self.started}
        self.write()

    def stage(self, name: str) -> None:
        self.info["stage"] = name
        self.write()

    def add_file(self, kind: str, path: Path) -> None:
        self.info["files"][kind] = str(path.relative_to(self.out_dir) if path.is_relative_to(self.out_dir) else path)
        self.write()

    def finish(self, status: str, **extra: Any) -> None:
        self.info.update(status=status, elapsed_s=time.time() - self.started, **extra)
        self.write()

    def write(self) -> None:
        write_json_atomic(self.path, self.info)


class NoRunState:
    """Run bookkeeping of a first pass that writes no run folder (pipeline.learning_setup)."""

    def stage(self, name: str) -> None:
        return None

    def add_file(self, kind: str, path: Path) -> None:
        return None


def prepare_out_dir(out_dir: Path) -> None:
    """Create the output folder, or an IslamError saying what to do."""
    if out_dir.exists() and not out_dir.is_dir():
        raise IslamError(f"output path {out_dir} is a file; give a folder for --out")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IslamError(f"cannot create the output folder {out_dir} ({exc.strerror}); choose another --out") from None


def run_fingerprint(sequence_path: Path, cfg: Config) -> str:
    """Hash of what determines a run's results except the number of imperative iterations (so a
    rerun may extend the learning of an earlier one in the same folder)."""
    key = to_yaml(dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, iterations=0)))
    return hashlib.sha256(f"{Path(sequence_path).resolve()}\n{key}".encode()).hexdigest()[:16]


def check_resumable(out_dir: Path, fingerprint: str) -> None:
    """Refuse to mix runs: trainer state of a run with other settings must not be resumed."""
    if not (out_dir / LEARNING_DIR).exists():
        return
    try:
        previous = json.loads((out_dir / RUN_FILE).read_text()).get("fingerprint")
    except (OSError, ValueError):
        previous = None
    if previous != fingerprint:
        raise IslamError(f"{out_dir} holds the learning state of a run with other settings (or sequence); "
                         "choose another --out or delete that folder")


def write_trajectories(out_dir: Path, t_ns: np.ndarray, trajectories: dict[str, np.ndarray], state: RunState,
                       suffix: str) -> dict[str, str]:
    """vo{suffix}.tum, imu{suffix}.tum, pvgo{suffix}.tum of the estimates given; kind -> path."""
    files = {}
    for name, T in trajectories.items():
        path = out_dir / TRAJECTORY_FILES[name].replace(".tum", f"{suffix}.tum")
        write_tum(path, np.asarray(t_ns, dtype=np.int64), T)
        files[f"trajectory_{name}"] = str(path)
        state.add_file(f"trajectory_{name}{suffix}", path)
    return files
