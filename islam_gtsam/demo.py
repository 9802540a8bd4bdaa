"""`islam-gtsam demo`: synthesize a short stereo-inertial sequence, run the whole pipeline on it.

OUT/sequence/   the synthetic sequence (EuRoC ASL layout, with ground truth); rendered once and
                reused by later demos with the same settings (an interrupted render resumes)
OUT/            the run's outputs (see islam_gtsam.pipeline): trajectories, metrics, plots, report.md

The settings are the `synthetic` preset with the overrides of `DEMO_OVERRIDES`: a 5 s drone-like
flight in a procedural room, rendered at the front-end's default working size (640 x 448, the
paper's), so the front-end runs on it exactly as on any sequence, with nothing resized, and with a
domain gap (`DEMO_GAP`: sensor noise, exposure drift, motion blur, larger IMU biases) that the
networks' pretraining never saw, which is what imperative learning adapts across. The table's
"before" is the first pass of the shipped networks and its "after" the same sequence, the same size
and the same settings after the imperative iterations: like with like. `--config` / `--set`
override them like any run.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from islam_gtsam.config import Config, DataConfig, load_config, to_yaml
from islam_gtsam.errors import IslamError
from islam_gtsam.pipeline import ProgressCallback, RunResult, run_sequence
from islam_gtsam.sim.synth import fingerprint, synthesize

log = logging.getLogger(__name__)

SEQUENCE_DIR = "sequence"
DEMO_PRESET = "synthetic"
_WORKING = DataConfig()
# A domain gap the shipped networks were not pretrained on (their pretraining renders are clean, at
# constant exposure, with the simulator's default IMU biases): what a real camera and IMU add, the
# same settings as benchmarks/adaptation.py's default gap 'local-photo-imu'.
DEMO_GAP: dict[str, Any] = {
    "sim.exposure_change": 0.3,  # auto-exposure drift: log-gain random walk per sqrt(s)
    "sim.image_noise_dn": 3.0,  # sensor noise, 8-bit grey levels
    "sim.motion_blur_samples": 3,  # renders averaged over the exposure time
    "sim.exposure_time_s": 0.01,
    "sim.bias0_gyro_sigma": 0.02,  # 4x the default turn-on gyro bias spread (rad/s)
    "sim.bias0_acc_sigma": 0.2,  # 4x the default accelerometer bias spread (m/s^2)
    "sim.imu_noise_scale": 2.0,  # twice the datasheet IMU noise
}
DEMO_OVERRIDES: dict[str, Any] = {
    "sim.profile": "room",
    "sim.duration_s": 5.0,
    # rendered at the default working size: the front-end sees the sequence as any run would
    "sim.width_px": _WORKING.image_width_px,
    "sim.height_px": _WORKING.image_height_px,
    **DEMO_GAP,
    # The shipped networks are small starting models, not the paper's TartanVO: the paper's 3e-6
    # barely moves them (docs/imperative.md: < 0.5 % in 17 epochs); 3e-4 is the rate at which
    # benchmarks/adaptation.py measured the gains across this gap.
    "learning.iterations": 6,
    "learning.lr_vo": 3e-4,
    "learning.lr_imu": 3e-4,
}


def demo_config(config: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """The demo's config: `config` (default: the synthetic preset) < DEMO_OVERRIDES < overrides."""
    cfg = load_config(config or DEMO_PRESET, {**DEMO_OVERRIDES, **dict(overrides or {})})
    return cfg


def ensure_sequence(sequence_dir: Path, cfg: Config, progress: ProgressCallback | None = None) -> Path:
    """Render the demo sequence into sequence_dir unless a complete render with the same settings is there."""
    wanted = fingerprint(cfg.sim, cfg.seed)
    meta_path = sequence_dir / "metadata.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            meta = {}
        if meta.get("complete") and meta.get("fingerprint") == wanted:
            log.info("reusing the synthetic sequence in %s", sequence_dir)
            return sequence_dir
        raise IslamError(
            f"{sequence_dir} holds a sequence rendered with other settings; delete it or choose another --out"
        )

    def synth_progress(done: int, total: int) -> None:
        if progress is not None:
            progress("synth", done, total)

    return synthesize(sequence_dir, cfg.sim, cfg.seed, progress=synth_progress, config_yaml=to_yaml(cfg))


def run_demo(out_dir: str | Path, cfg: Config | None = None, progress: ProgressCallback | None = None) -> RunResult:
    """Synthesize (if needed) and run the pipeline; returns the pipeline's RunResult."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise IslamError(f"output path {out_dir} is a file; give a folder for --out")
    cfg = cfg or demo_config()
    sequence = ensure_sequence(out_dir / SEQUENCE_DIR, cfg, progress)
    return run_sequence(sequence, cfg, out_dir, progress)


__all__ = ["DEMO_GAP", "DEMO_OVERRIDES", "demo_config", "ensure_sequence", "run_demo"]
