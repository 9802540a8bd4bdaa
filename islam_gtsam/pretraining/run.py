"""`islam-gtsam pretrain`: supervised pretraining of the pose network and the IMU denoiser on synthetic data.

- Pose network (pretrain_posenet.py, pretrain_data.py): procedural room flights and street drives
  (never the EuRoC / KITTI ground truths, which are for evaluation), random cameras; flow inputs
  are degraded geometric flow plus a share of real OpenCV DIS flow on rendered pairs; loss on
  rotation and unit translation direction (TartanVO). Evaluated on DIS flow of rendered pairs of
  held-out scenes at the working resolution, against the zero-motion and mean-motion baselines.
- IMU denoiser (pretrain_imu.py): simulated ADIS16448-grade IMU with log-uniform biases on procedural
  trajectories with rests; its rest detector is trained against the simulator's truth (weighted BCE)
  and its PSDs by a camera-interval NLL. Evaluated by the preintegration error on held-out simulated
  logs of three bias regimes against the raw IMU (and the true-bias oracles).

Outputs in OUT: posenet.pt and imu_denoiser.pt (kinds 'posenet' / 'imu_denoiser', with the
model_config that rebuilds the architecture and the held-out metrics in meta), and
pretrain_report.json (merged: a run of one part keeps the other part's entry). Every file is written atomically. A model whose checkpoint in OUT already
carries the fingerprint of the same settings and seed is not trained again (a rerun after an
interruption resumes at the next model). Deterministic given the seed (single-threaded torch).

Under `torchrun` (learning/distributed.py, docs/scale.md) every rank generates the same data and
trains on its shard of every batch, gradients summed over the ranks (the same model as one process,
to float rounding); rank 0 alone evaluates and writes the checkpoints and the report, and decides
which models are already done (all ranks then skip them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import provenance, write_json_atomic
from islam_gtsam.learning import distributed
from islam_gtsam.learning.checkpoint import load_checkpoint, plain, save_checkpoint
from islam_gtsam.pretraining import imu as pretrain_imu
from islam_gtsam.pretraining import posenet as pretrain_posenet
from islam_gtsam.pretraining.data import seeds as part_seeds

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
What = Literal["posenet", "denoiser", "both"]
CHECKPOINT_FILES = {"posenet": "posenet.pt", "denoiser": "imu_denoiser.pt"}
CHECKPOINT_KINDS = {"posenet": "posenet", "denoiser": "imu_denoiser"}
REPORT_FILE = "pretrain_report.json"


@dataclass(frozen=True)
class PretrainSettings:
    """Everything that determines a pretraining run besides the seed."""

    posenet: pretrain_posenet.PoseNetSettings = field(default_factory=pretrain_posenet.PoseNetSettings)
    denoiser: pretrain_imu.DenoiserSettings = field(default_factory=pretrain_imu.DenoiserSettings)


def default_settings(quick: bool = False) -> PretrainSettings:
    """The full run (~15 min on 2 shared cores) or the --quick smoke run (well under a minute)."""
    if not quick:
        return PretrainSettings()
    return PretrainSettings(
        posenet=pretrain_posenet.PoseNetSettings(
            scenes=3,
            gt_pairs=48,
            dis_pairs=4,
            eval_scenes=2,
            eval_pairs=4,
            eval_q_size=(80, 56),
            steps=12,
            batch_size=8,
        ),
        denoiser=pretrain_imu.DenoiserSettings(sequences=2, duration_s=20.0, eval_sequences=1, steps=10, batch_size=8),
    )


def fingerprint(part: str, settings: Any, seed: int, model_config: dict[str, Any] | None = None) -> str:
    """Hash of one model's settings, the seed, the package version and (if given) its model_config."""
    content = {
        "part": part,
        "settings": dataclasses.asdict(settings),
        "seed": seed,
        "version": provenance().get("package_version"),
    }
    if model_config is not None:  # e.g. the denoiser's fixed input scales, which are not settings
        content["model_config"] = model_config
    blob = json.dumps(content, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _existing(path: Path, kind: str, fp: str) -> dict[str, Any] | None:
    """The checkpoint at path if it is complete and made with the same fingerprint, else None."""
    if not path.is_file():
        return None
    try:
        payload = load_checkpoint(path, kind)
    except IslamError as exc:
        log.warning("%s; training it again", exc)
        return None
    return payload if payload.get("meta", {}).get("fingerprint") == fp else None


def _resumed(path: Path, kind: str, fp: str, ctx: distributed.DistContext) -> dict[str, Any] | None:
    """The report of a model already in path with this fingerprint, or None (train it). Decided on
    rank 0 and broadcast, so all ranks skip or train together."""
    report = None
    if ctx.is_main:
        done = _existing(path, kind, fp)
        if done is not None:
            log.info("%s: %s already holds this run's model (fingerprint %s); not retrained", kind, path, fp)
            report = dict(done["meta"].get("report", {}), resumed=True)
    return distributed.broadcast_object(report, ctx)


def pretrain_posenet_part(
    out_dir: Path, settings: pretrain_posenet.PoseNetSettings, seed: int, progress: Progress | None = None
) -> dict[str, Any]:
    """Generate data, train, evaluate and save posenet.pt; returns the report entry."""
    fp = fingerprint("posenet", settings, seed)
    path = out_dir / CHECKPOINT_FILES["posenet"]
    ctx = distributed.context()
    done = _resumed(path, "posenet", fp, ctx)
    if done is not None:
        return done
    seeds = part_seeds(seed)
    t0 = time.perf_counter()
    pairs, eval_pairs = _posenet_pairs(seeds, settings, progress, held_out=ctx.is_main)
    t_data = time.perf_counter() - t0
    model, history = pretrain_posenet.train(pairs, settings, seeds["posenet_train"], progress)
    if not ctx.is_main:  # rank 0 evaluates and writes; the others take its report
        return distributed.broadcast_object(None, ctx)
    mean_omega, mean_dir = pretrain_posenet.mean_motion(pairs)
    metrics = pretrain_posenet.evaluate(model, eval_pairs, mean_omega, mean_dir)
    wall = time.perf_counter() - t0
    report = {
        "fingerprint": fp,
        "wall_s": wall,
        "data_s": t_data,
        "train_pairs": len(pairs),
        "train_pairs_dis": sum(p.source == "dis" for p in pairs),
        "heldout": metrics,
        "final_loss": float(np.mean([h["loss"] for h in history[-20:]])),
        "parameters": sum(p.numel() for p in model.parameters()),
        # the 'mean motion' baseline, kept so held-out checks can compare against it later
        "train_mean_omega": mean_omega.tolist(),
        "train_mean_direction": mean_dir.tolist(),
    }
    meta = {
        "fingerprint": fp,
        "seed": seed,
        "settings": plain(dataclasses.asdict(settings)),
        "report": plain(report),
        "trained_on": "procedural synthetic pairs (islam_gtsam.pretraining.data)",
        **provenance(),
    }
    save_checkpoint(path, "posenet", model.state_dict(), model.config, meta)
    distributed.broadcast_object(report, ctx)
    log.info(
        "posenet: wrote %s (%.0f s); held-out rotation %.3f deg, direction %.2f deg (zero motion: %.3f / %.2f)",
        path,
        wall,
        metrics["model"]["rotation_deg"]["mean"],
        metrics["model"]["direction_deg"]["mean"],
        metrics["zero_motion"]["rotation_deg"]["mean"],
        metrics["zero_motion"]["direction_deg"]["mean"],
    )
    return report


def _posenet_pairs(seeds: dict[str, int], settings: pretrain_posenet.PoseNetSettings, progress, held_out: bool):
    """(training pairs of the 'posenet_data' stream, held-out pairs of 'posenet_eval', [] unless held_out)."""
    data_rng = np.random.default_rng(seeds["posenet_data"])
    scenes = pretrain_posenet.make_scenes(data_rng, settings.scenes, settings.street_fraction)
    pairs = pretrain_posenet.generate_pairs(
        data_rng, scenes, settings.gt_pairs, settings.dis_pairs, settings.dis_q_sizes, progress
    )
    eval_pairs = (
        pretrain_posenet.generate_eval_pairs(np.random.default_rng(seeds["posenet_eval"]), settings, progress)
        if held_out
        else []
    )
    return pairs, eval_pairs


def pretrain_denoiser_part(
    out_dir: Path, settings: pretrain_imu.DenoiserSettings, seed: int, progress: Progress | None = None
) -> dict[str, Any]:
    """Simulate, train, evaluate and save imu_denoiser.pt; returns the report entry."""
    fp = fingerprint("denoiser", settings, seed, pretrain_imu.make_model(settings).config)
    path = out_dir / CHECKPOINT_FILES["denoiser"]
    ctx = distributed.context()
    done = _resumed(path, "imu_denoiser", fp, ctx)
    if done is not None:
        return done
    seeds = part_seeds(seed)
    t0 = time.perf_counter()
    logs = pretrain_imu.simulate(np.random.default_rng(seeds["imu_data"]), settings.sequences, settings)
    held_out = pretrain_imu.heldout_logs(seeds["imu_eval"], settings) if ctx.is_main else {}
    model, history = pretrain_imu.train(logs, settings, seeds["imu_train"], progress)
    if not ctx.is_main:  # rank 0 evaluates and writes; the others take its report
        return distributed.broadcast_object(None, ctx)
    metrics = pretrain_imu.evaluate_regimes(model, held_out, settings)
    wall = time.perf_counter() - t0
    report = {
        "fingerprint": fp,
        "wall_s": wall,
        "train_samples": int(sum(len(lg.t_ns) for lg in logs)),
        "heldout": metrics,
        "final_loss": float(np.mean([h["loss"] for h in history[-20:]])),
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    meta = {
        "fingerprint": fp,
        "seed": seed,
        "settings": plain(dataclasses.asdict(settings)),
        "report": plain(report),
        "imu_rate_hz": pretrain_imu.IMU_RATE_HZ,
        "window": settings.window,
        "context": settings.context,
        "trained_on": "simulated ADIS16448-grade IMU on procedural trajectories (islam_gtsam.pretraining.imu)",
        **provenance(),
    }
    save_checkpoint(path, "imu_denoiser", model.state_dict(), model.config, meta)
    distributed.broadcast_object(report, ctx)
    for regime, spans in metrics.items():
        m1 = spans["interval_1s"]
        log.info(
            "denoiser: held-out %s, 1 s rotation error %.4f deg (raw %.4f), velocity %.5f m/s (raw %.5f)",
            regime,
            m1["denoised"]["rotation_deg"],
            m1["raw"]["rotation_deg"],
            m1["denoised"]["velocity_m_s"],
            m1["raw"]["velocity_m_s"],
        )
    log.info("denoiser: wrote %s (%.0f s)", path, wall)
    return report


def run_pretrain(
    out_dir: str | Path,
    what: str = "both",
    seed: int = 0,
    quick: bool = False,
    progress: Progress | None = None,
    settings: PretrainSettings | None = None,
) -> dict[str, Any]:
    """Pretrain the models named by `what` into out_dir; returns (and writes) the report.

    progress(stage, done, total) is called as data is generated and steps are taken.
    """
    if what not in ("posenet", "denoiser", "both"):
        raise IslamError(f"--what must be posenet, denoiser or both, got '{what}'")
    if seed < 0:
        raise IslamError(f"--seed must be a non-negative integer, got {seed}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise IslamError(f"--out {out_dir} is a file; give a folder")
    ctx = distributed.init_from_env("cpu")  # under torchrun: join the job (gloo); else one process
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    else:
        progress = None  # one set of progress bars: rank 0's
    settings = settings or default_settings(quick)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # determinism and a fair share of a shared machine
    t0 = time.perf_counter()
    report: dict[str, Any] = {"seed": seed, "quick": quick, "what": what}
    try:
        if what in ("posenet", "both"):
            report["posenet"] = pretrain_posenet_part(out_dir, settings.posenet, seed, progress)
        if what in ("denoiser", "both"):
            report["denoiser"] = pretrain_denoiser_part(out_dir, settings.denoiser, seed, progress)
    finally:
        torch.set_num_threads(threads)
    report["wall_s"] = time.perf_counter() - t0
    report["provenance"] = provenance()
    if ctx.enabled:
        report["world_size"] = ctx.world_size
    if ctx.is_main:
        write_json_atomic(out_dir / REPORT_FILE, plain(_merged_report(out_dir / REPORT_FILE, report)))
    distributed.barrier(ctx)  # the files are in place before any rank returns
    return report


def _merged_report(path: Path, report: dict[str, Any]) -> dict[str, Any]:
    """The report to write: this run's parts replace theirs in the existing report at path; the parts
    this run did not train (e.g. the pose network's entry after --what denoiser) are kept as they are.

    Top-level run fields (seed, what, wall_s, provenance) describe the last run; `runs` keeps them per part.
    """
    old: dict[str, Any] = {}
    if path.is_file():
        try:
            loaded = json.loads(path.read_text())
            old = loaded if isinstance(loaded, dict) else {}
        except (OSError, ValueError):
            log.warning("%s is not valid JSON; writing a fresh report", path)
    merged = dict(old)
    merged.update(report)
    runs = dict(old.get("runs", {})) if isinstance(old.get("runs"), dict) else {}
    for part in ("posenet", "denoiser"):
        if part in report:
            runs[part] = {
                "seed": report["seed"],
                "quick": report["quick"],
                "what": report["what"],
                "provenance": report["provenance"],
            }
    merged["runs"] = runs
    return merged
