"""`run_sequence(sequence_path, cfg, out_dir)`: the whole iSLAM system on one sequence. Glue only.

Stages, each timed (frames per second in report.md) and reported through `progress(stage, done, total)`:

    read      detect the format, open the sequence lazily (frames are read by the VO stage, prefetched)
    vo        flow + disparity + pose net + scale corrector per frame pair -> T_bk_bk+1 (body frame)
    imu       IMU denoiser + preintegration per camera interval
    backend   PVGO solve (GTSAM lm | isam2 | window, or PyPose)
    learning  cfg.learning.iterations imperative iterations (islam_gtsam.learning.trainer), then the
              adapted networks once more through the front-end (cached inputs) and the back-end
    eval      ATE / RPE / drift against ground truth, when the sequence has it

A sequence without IMU (KITTI odometry) runs VO only: imu, backend and learning are skipped, noted.

Outputs in OUT (every file written atomically, see io_utils):
    run.json          status 'running' -> 'complete' | 'interrupted' | 'failed', stage, files so far
    config.yaml       the resolved config
    vo.tum imu.tum pvgo.tum    trajectories of the body frame (TUM, t_s x y z qx qy qz qw)
    *_before.tum      the same before imperative learning (when it ran)
    checkpoints/posenet.pt, checkpoints/imu_denoiser.pt   the models of this run (adapted when learning ran)
    learning/         the trainer's checkpoint (a rerun resumes it), metrics.csv, learning.png
    input_cache/      learning's cached front-end inputs with learning.input_cache disk (emptied at the end)
    metrics.json      evaluation (islam_gtsam.evaluation), before/after ATE, solve summary, stage speeds
    trajectories.png ate_over_time.png   plots (with ground truth)
    report.md         before/after table, frames/s per stage, provenance

The VO trajectory chains the VO motions from the first state; the IMU trajectory dead-reckons
from it. The first state is the ground truth at frame 0 where the sequence has one (the gauge
every estimate shares, so ATE compares like with like); otherwise the origin, levelled by the
accelerometer (yaw 0) where there is an IMU, else the identity.

Networks: frontend.vo.pose_checkpoint / denoiser_checkpoint when given, else the shipped
islam_gtsam/checkpoints/posenet.pt and imu_denoiser.pt (or the only *.pt there of that kind),
else an untrained model, with a logged warning and a note in report.md (learning/checkpoint.py).

This module orders the stages; each stage lives in islam_gtsam/stages/ (read, vo, imu, backend in
first_pass.py, loops in loops.py, learning in imperative.py, eval and the run's reports in outputs.py).
Where the parts live: the run folder and its resume rule in run_state.py; the first state and
the IMU window in frontend/imu.py; the VO pass in StereoVO.measure; the one problem assembly in
learning/measurements.py; the trainer of a run in learning/run.py; loops.json in loop/record.py;
metrics.json and report.md in evaluation/run_report.py; preset detection in data/detect.py.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from islam_gtsam.config import Config, validate, write_config
from islam_gtsam.data.detect import default_preset
from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation.plots import up_axis_of_gravity
from islam_gtsam.evaluation.run_report import format_ate_table
from islam_gtsam.frontend.imu import first_state, gravity_aligned_rotation
from islam_gtsam.learning.checkpoint import Models, load_models
from islam_gtsam.learning.run import make_trainer
from islam_gtsam.run_state import (
    CHECKPOINT_DIR,
    LOOPS_FILE,
    NoRunState,
    RunResult,
    RunState,
    StageTiming,
    prepare_run_folder,
    run_fingerprint,
    write_reference_trajectories,
    write_trajectories,
)
from islam_gtsam.stages.context import (
    STAGES,
    Estimates,
    ProgressCallback,
    RunContext,
    frame_groundtruth,
    no_progress,
)
from islam_gtsam.stages.first_pass import (
    build_problem,
    chain_motions,
    estimate,
    imu_dead_reckoning,
    open_checked,
    read_stage,
)
from islam_gtsam.stages.imperative import learning_frontend, learning_stage
from islam_gtsam.stages.outputs import evaluate, final_evaluation, finish, format_report, save_models

log = logging.getLogger(__name__)

# online.py (being changed in parallel) reaches these stages by their former private names here;
# they go when it imports islam_gtsam.stages itself (docs/structure.md, "Left")
_Ctx, _Estimates, _no_progress, _read_stage = RunContext, Estimates, no_progress, read_stage
_frame_groundtruth, _evaluate, _finish = frame_groundtruth, evaluate, finish


# ---------------------------------------------------------------------------------------------- entry
def run_sequence(
    sequence_path: str | Path,
    cfg: Config,
    out_dir: str | Path,
    progress: ProgressCallback | None = None,
    overwrite: bool = False,
) -> RunResult:
    """Run front-end, back-end, imperative learning and evaluation on one sequence folder.

    Args:
        sequence_path: a sequence folder (EuRoC ASL / synthetic, KITTI odometry or raw, TartanAir) or ROS bag.
        cfg: the resolved config.
        out_dir: output folder (created). An earlier run of the same settings there is resumed;
            one of other settings, a file the project did not write, or a folder in use is refused
            before any work (run_state.prepare_run_folder).
        progress: optional progress(stage, done, total) callback.
        overwrite: remove the project's earlier outputs in out_dir (only those) and start afresh.
    Returns:
        RunResult. Ctrl-C (KeyboardInterrupt) marks run.json 'interrupted' and re-raises; any
        other error marks it 'failed' with the message and re-raises.
    """
    sequence_path, out_dir = Path(sequence_path), Path(out_dir)
    if cfg.learning.iterations < 0:
        raise IslamError(
            f"learning.iterations must be >= 0 (0 = no imperative learning), got {cfg.learning.iterations}"
        )
    validate(cfg)  # a config built in code (dataclasses.replace) is checked too, before any work
    fingerprint = run_fingerprint(sequence_path, cfg)
    folder = prepare_run_folder(out_dir, fingerprint, cfg, overwrite=overwrite)
    state = RunState(out_dir, sequence_path, cfg, {"fingerprint": fingerprint})
    try:
        result = _run(sequence_path, cfg, out_dir, state, progress or no_progress, folder.notes)
    except KeyboardInterrupt:
        state.finish("interrupted")
        log.warning("interrupted during stage '%s'; %s lists the complete outputs", state.info["stage"], state.path)
        raise
    except BaseException as exc:
        state.finish("failed", error=f"{type(exc).__name__}: {exc}")
        raise
    state.finish("complete", ate_m=result.ate_m, fps_system=result.fps_system)
    return result


def _run(
    sequence_path: Path,
    cfg: Config,
    out_dir: Path,
    state: RunState,
    progress: ProgressCallback,
    notes: list[str] | None = None,
) -> RunResult:
    """The stages in order: read, vo, imu, loops, backend (the first pass), learning, eval; the outputs."""
    torch.manual_seed(cfg.seed)
    ctx = RunContext(cfg, out_dir, state, progress, notes=list(notes or []))
    state.add_file("config", write_config(cfg, out_dir))
    sequence, T0, v0, models = read_stage(ctx, sequence_path)
    ctx.plot = {"title": sequence.name, "up_axis": up_axis_of_gravity(sequence.gravity_world)}
    learn_here = cfg.learning.iterations > 0 and sequence.imu is not None and cfg.backend.enabled
    est = estimate(ctx, sequence, models, T0, v0, keep_inputs=learn_here)
    files = write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix="")
    gt = frame_groundtruth(ctx, sequence)

    before, report_before = est, None
    learning: dict[str, Any] = {"iterations": 0, "status": "not requested"}
    if cfg.learning.iterations > 0 and not learn_here:
        learning["status"] = "skipped: imperative learning needs the IMU and the back-end"
        ctx.note(f"imperative learning: {learning['status']}")
    if learn_here:
        # the before-learning figures first: their alignment (se3, or none where an estimate is
        # degenerate for it) is the one the trainer's per-iteration ATE columns can use
        state.stage("eval")
        report_before = evaluate(ctx, gt, sequence.t_ns, before.trajectories, None, "eval_before")
        learning, est = learning_stage(ctx, sequence, est, T0, gt, report_before)
        files.update(write_trajectories(out_dir, sequence.t_ns, before.trajectories, state, suffix="_before"))
        files.update(write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix=""))
    save_models(ctx, models, learning)
    files.update(write_reference_trajectories(out_dir, sequence, est.trajectories, gt, state.add_file))
    report, report_before = final_evaluation(ctx, gt, sequence.t_ns, est, before, report_before, files)
    return finish(ctx, sequence, models, est, learning, report, report_before, files)


# ---------------------------------------------------------------------------------------------- learning setup
@dataclass
class LearningSetup:
    """What imperative learning on one sequence starts from: the first pass of `run_sequence`.

    Attributes:
        cfg, sequence: the resolved config and the (lazily read) sequence.
        frontend: the PipelineFrontend over the first pass's cached inputs.
        problem: the first pass's PVGOProblem (its extras are fixed during learning).
        groundtruth: ground truth at the frames, or None.
        backend: the first solve's summary.
        models: the networks (frontend.modules() holds the same objects).
    """

    cfg: Config
    sequence: Any
    frontend: Any
    problem: Any
    groundtruth: Any
    backend: dict[str, Any] | None
    models: Models

    def trainer(self, out_dir: str | Path | None = None, learning=None):
        """An ImperativeTrainer over this setup (learning: a LearningConfig replacing cfg.learning)."""
        cfg = self.cfg if learning is None else dataclasses.replace(self.cfg, learning=learning)
        return make_trainer(
            cfg,
            self.frontend,
            self.problem,
            self.groundtruth,
            self.sequence.t_ns,
            None if out_dir is None else Path(out_dir),
        )


def learning_setup(
    sequence,
    cfg: Config,
    posenet=None,
    denoiser=None,
    out_dir: str | Path | None = None,
    progress: ProgressCallback | None = None,
) -> LearningSetup:
    """The first pass of `run_sequence` (VO with its inputs cached, IMU, PVGO solve), with the same
    rules (first state, IMU window, read-ahead, sanitize), without writing a run folder: the start
    of imperative learning for benchmarks and tests.

    Args:
        sequence: a sequence folder, or an opened Sequence (e.g. a subset).
        cfg: the resolved config.
        posenet, denoiser: networks to use instead of the configured / shipped checkpoints.
        out_dir: where a disk input cache goes (learning.input_cache); default the system temp folder.
    """
    if isinstance(sequence, (str, Path)):
        sequence = open_checked(Path(sequence), cfg)
    if sequence.imu is None or not cfg.backend.enabled:
        raise IslamError(f"sequence {sequence.name}: imperative learning needs the IMU log and the back-end")
    models = _given_models(cfg, sequence, posenet, denoiser)
    T0, v0 = first_state(sequence)
    ctx = RunContext(cfg, None if out_dir is None else Path(out_dir), NoRunState(), progress or no_progress)
    est = estimate(ctx, sequence, models, T0, v0, keep_inputs=True)
    frontend = learning_frontend(est, sequence.t_ns)
    return LearningSetup(cfg, sequence, frontend, est.problem, frame_groundtruth(ctx, sequence), est.backend, models)


def _given_models(cfg: Config, sequence, posenet, denoiser) -> Models:
    """The networks given, the configured / shipped checkpoints for those not given."""
    notes: list[str] = []
    if posenet is None or (denoiser is None and sequence.imu is not None):
        models = load_models(cfg, sequence.imu is not None, notes)
    else:
        models = Models(posenet, denoiser, "given", "given")
    if posenet is not None:
        models.posenet, models.posenet_source = posenet, "given"
    if denoiser is not None:
        models.denoiser, models.denoiser_source = denoiser, "given"
    return models


def format_table(ate_before_m: dict[str, float], ate_after_m: dict[str, float], learned: bool = True) -> str:
    """Markdown before/after table of the ATE RMSE of each estimate (one column when nothing was
    learned; evaluation/run_report.py)."""
    return format_ate_table(ate_before_m, ate_after_m, learned)


__all__ = [
    "run_sequence",
    "RunResult",
    "StageTiming",
    "ProgressCallback",
    "build_problem",
    "chain_motions",
    "learning_setup",
    "LearningSetup",
    "make_trainer",
    "imu_dead_reckoning",
    "gravity_aligned_rotation",
    "default_preset",
    "format_table",
    "format_report",
    "STAGES",
    "LOOPS_FILE",
    "CHECKPOINT_DIR",
]
