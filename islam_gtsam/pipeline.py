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

Where the parts live: the run folder and its resume rule in run_state.py; the first state and
the IMU window in frontend/imu.py; the VO pass in StereoVO.measure; the one problem assembly in
learning/measurements.py; the trainer of a run in learning/run.py; loops.json in loop/record.py;
metrics.json and report.md in evaluation/run_report.py; preset detection in data/detect.py.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from islam_gtsam.backend import graph, solvers
from islam_gtsam.config import Config, validate, write_config
from islam_gtsam.data.detect import default_preset, open_sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation.plots import up_axis_of_gravity
from islam_gtsam.evaluation.report import plot_estimates
from islam_gtsam.evaluation.run_report import (
    SYSTEM_STAGES,
    ate_rmse,
    evaluate_estimates,
    format_ate_table,
    metrics_json,
)
from islam_gtsam.evaluation.run_report import format_report as _format_report
from islam_gtsam.frontend.cached import PipelineFrontend, learning_input_cache
from islam_gtsam.frontend.imu import (
    build_imu_frontend,
    first_state,
    gravity_aligned_rotation,
    imu_window,
)
from islam_gtsam.frontend.measurements import Measurements
from islam_gtsam.frontend.vo import build_vo
from islam_gtsam.geometry.lie import compose_chain
from islam_gtsam.io_utils import write_json_atomic, write_text_atomic
from islam_gtsam.learning.checkpoint import Models, load_models, save_model
from islam_gtsam.learning.measurements import ProblemExtras, to_problem
from islam_gtsam.learning.run import learn, make_trainer
from islam_gtsam.loop import detect_loops, network_edges
from islam_gtsam.loop.detector import start_proposals
from islam_gtsam.loop.odometry import loop_odometry
from islam_gtsam.loop.record import LoopRecord, frame_truth
from islam_gtsam.run_state import (
    CHECKPOINT_DIR,
    INPUT_CACHE_DIR,
    LEARNING_DIR,
    LOOPS_FILE,
    METRICS_FILE,
    REPORT_FILE,
    NoRunState,
    RunResult,
    RunState,
    StageTiming,
    prepare_run_folder,
    run_fingerprint,
    write_reference_trajectories,
    write_trajectories,
)

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, int], None]
"""progress(stage, done, total): called as a stage advances (the CLI draws one bar per stage)."""

STAGES = ("read", "vo", "imu", "loops", "backend", "learning", "eval")
VO_BATCH = 16  # frame pairs per pose-network batch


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
        result = _run(sequence_path, cfg, out_dir, state, progress or _no_progress, folder.notes)
    except KeyboardInterrupt:
        state.finish("interrupted")
        log.warning("interrupted during stage '%s'; %s lists the complete outputs", state.info["stage"], state.path)
        raise
    except BaseException as exc:
        state.finish("failed", error=f"{type(exc).__name__}: {exc}")
        raise
    state.finish("complete", ate_m=result.ate_m, fps_system=result.fps_system)
    return result


def _no_progress(stage: str, done: int, total: int) -> None:
    return None


@dataclass
class _Ctx:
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


@dataclass
class _Estimates:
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


def _run(
    sequence_path: Path,
    cfg: Config,
    out_dir: Path,
    state: RunState,
    progress: ProgressCallback,
    notes: list[str] | None = None,
) -> RunResult:
    torch.manual_seed(cfg.seed)
    ctx = _Ctx(cfg, out_dir, state, progress, notes=list(notes or []))
    state.add_file("config", write_config(cfg, out_dir))
    sequence, T0, v0, models = _read_stage(ctx, sequence_path)
    ctx.plot = {"title": sequence.name, "up_axis": up_axis_of_gravity(sequence.gravity_world)}
    learn_here = cfg.learning.iterations > 0 and sequence.imu is not None and cfg.backend.enabled
    est = _estimate(ctx, sequence, models, T0, v0, keep_inputs=learn_here)
    files = write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix="")
    gt = _frame_groundtruth(ctx, sequence)

    before, report_before = est, None
    learning: dict[str, Any] = {"iterations": 0, "status": "not requested"}
    if cfg.learning.iterations > 0 and not learn_here:
        learning["status"] = "skipped: imperative learning needs the IMU and the back-end"
        ctx.note(f"imperative learning: {learning['status']}")
    if learn_here:
        # the before-learning figures first: their alignment (se3, or none where an estimate is
        # degenerate for it) is the one the trainer's per-iteration ATE columns can use
        state.stage("eval")
        report_before = _evaluate(ctx, gt, sequence.t_ns, before.trajectories, None, "eval_before")
        learning, est = _learning_stage(ctx, sequence, est, T0, gt, report_before)
        files.update(write_trajectories(out_dir, sequence.t_ns, before.trajectories, state, suffix="_before"))
        files.update(write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix=""))
    for kind, module, source in (
        ("posenet", models.posenet, models.posenet_source),
        ("imu_denoiser", models.denoiser, models.denoiser_source),
    ):
        if module is not None:
            state.add_file(f"checkpoint_{kind}", save_model(out_dir / CHECKPOINT_DIR, kind, module, source, learning))

    files.update(write_reference_trajectories(out_dir, sequence, est.trajectories, gt, state.add_file))
    state.stage("eval")
    report = _evaluate(
        ctx,
        gt,
        sequence.t_ns,
        est.trajectories,
        out_dir,
        "eval",
        alignment=report_before["alignment"] if report_before else None,
    )
    if report is None and cfg.eval.plots:  # no ground truth: the estimates alone
        report_files = plot_estimates(out_dir, est.trajectories, **ctx.plot)
        for kind, path in report_files.items():
            state.add_file(kind, Path(path))
        files.update(report_files)
    if report_before is None:
        report_before = report
    elif report and report["alignment"] != report_before["alignment"]:  # one table, one alignment
        report_before = _evaluate(
            ctx, gt, sequence.t_ns, before.trajectories, None, "eval_before", alignment=report["alignment"]
        )
    return _finish(ctx, sequence, models, est, learning, report, report_before, files)


def _read_stage(ctx: _Ctx, sequence_path: Path):
    """(sequence, T_world_body0 [4, 4], v_world0 [3] or None, models)."""
    t0 = time.perf_counter()
    ctx.progress("read", 0, 1)
    sequence = _open(sequence_path, ctx.cfg)
    ctx.progress("read", 1, 1)
    ctx.timed("read", len(sequence), t0)
    log.info(
        "%s (%s): %d frames, %.1f s, IMU %s, ground truth %s",
        sequence.name,
        sequence.format,
        len(sequence),
        sequence.duration_s,
        "yes" if sequence.imu is not None else "no",
        "yes" if sequence.groundtruth is not None else "no",
    )
    T0, v0 = first_state(sequence)
    return sequence, T0, v0, load_models(ctx.cfg, sequence.imu is not None, ctx.notes)


def _estimate(
    ctx: _Ctx, sequence, models: Models, T0: np.ndarray, v0: np.ndarray | None, keep_inputs: bool
) -> _Estimates:
    """Stages vo, imu, backend: the VO, IMU and PVGO trajectories of the current models."""
    N, cfg = len(sequence), ctx.cfg
    loop_proposals = None
    if cfg.loop.enabled and cfg.loop.beside_vo and cfg.backend.enabled and sequence.imu is not None:
        loop_proposals = start_proposals(sequence, cfg.loop, seed=cfg.seed)  # place recognition beside the VO
    ctx.state.stage("vo")
    t0 = time.perf_counter()
    vo = build_vo(cfg, sequence, models.posenet)
    inputs = None
    if keep_inputs:
        folder = ctx.out_dir / INPUT_CACHE_DIR if ctx.out_dir is not None else None
        # a private temporary folder, removed when learning is done (not LEARNING_DIR: its presence
        # marks resumable trainer state)
        inputs = learning_input_cache(
            cfg.learning.input_cache, cfg.learning.input_cache_memory_mb, N - 1, vo.working_size, vo.factor, folder
        )
    vo.timer.reset()
    ctx.progress("vo", 0, N - 1)
    # StereoVO.measure overlaps the pose net of one batch with the flow and disparity of the next
    vo_meas = vo.measure(
        sequence, VO_BATCH, keep_inputs=inputs, on_frame=lambda n: ctx.progress("vo", max(0, n - 2), N - 1)
    )
    ctx.progress("vo", N - 1, N - 1)
    ctx.timed("vo", N - 1, t0)
    # the VO stage's parts, wall time per pair summed over threads (they overlap: flow beside disparity,
    # the pose net beside the next batch), so the parts may add up to more than the stage
    for part, ms in vo.timer.per_pair_ms(N - 1).items():
        ctx.timings[f"vo: {part}"] = StageTiming(ms["wall_ms"] * 1e-3 * (N - 1), N - 1)
        ctx.cpu_ms_per_pair[f"vo: {part}"] = ms["cpu_ms"]
    if not vo_meas.vo_valid.all():
        ctx.notes.append(
            f"VO: {int((~vo_meas.vo_valid).sum())} of {N - 1} frame pairs flagged unusable "
            "(identity motion in vo.tum; IMU-only edges in the graph)"
        )
    est = _Estimates({"VO": chain_motions(T0, vo_meas.T_vo)}, vo_meas.vo_valid, vo=vo, vo_inputs=inputs)
    if sequence.imu is None:
        ctx.note("no IMU log: VO only (the IMU stage, the back-end and imperative learning are skipped)")
        return est

    ctx.state.stage("imu")
    t0 = time.perf_counter()
    ctx.progress("imu", 0, 1)
    est.imu, est.imu_frontend, imu_meas = _run_imu(cfg, sequence, models.denoiser, ctx.notes, vo_meas)
    ctx.progress("imu", 1, 1)
    ctx.timed("imu", N - 1, t0)
    est.problem = build_problem(vo_meas, imu_meas, sequence.gravity_world, T0, v0, cfg.backend.use_covariances)
    est.trajectories["IMU"] = imu_dead_reckoning(est.problem, cfg)
    if not cfg.backend.enabled:
        ctx.note("front-end only (backend.enabled false): the back-end and imperative learning are skipped")
        return est

    if cfg.loop.enabled:
        est.problem, est.loop_inputs = _loop_stage(ctx, sequence, est.problem, loop_proposals, vo)
    ctx.state.stage("backend")
    t0 = time.perf_counter()
    ctx.progress("backend", 0, 1)
    solved = _solve(est.problem, cfg, ctx.notes)
    ctx.progress("backend", 1, 1)
    ctx.timed("backend", N, t0)
    if ctx.loops is not None:
        est.problem = _loops_after_solve(ctx, est.problem, solved)
    est.trajectories["PVGO"] = solved.T_world_body
    est.backend = solved.summary()
    return est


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
        sequence = _open(Path(sequence), cfg)
    if sequence.imu is None or not cfg.backend.enabled:
        raise IslamError(f"sequence {sequence.name}: imperative learning needs the IMU log and the back-end")
    notes: list[str] = []
    if posenet is None or (denoiser is None and sequence.imu is not None):
        models = load_models(cfg, sequence.imu is not None, notes)
    else:
        models = Models(posenet, denoiser, "given", "given")
    if posenet is not None:
        models.posenet, models.posenet_source = posenet, "given"
    if denoiser is not None:
        models.denoiser, models.denoiser_source = denoiser, "given"
    T0, v0 = first_state(sequence)
    ctx = _Ctx(cfg, None if out_dir is None else Path(out_dir), NoRunState(), progress or _no_progress)
    est = _estimate(ctx, sequence, models, T0, v0, keep_inputs=True)
    frontend = _learning_frontend(est, sequence.t_ns)
    return LearningSetup(cfg, sequence, frontend, est.problem, _frame_groundtruth(ctx, sequence), est.backend, models)


def _loop_stage(ctx: _Ctx, sequence, problem, proposals=None, vo=None):
    """Stage loops: detect, verify and check loop closures against the run's VO (loop/consistency.py);
    with loop.measurement network, measure the accepted pairs with the VO network (loop/network_edges.py).
    Returns (the problem with the loop edges, the network's pair inputs by (i, j) or None); loops.json
    written (loop/record.py)."""
    ctx.state.stage("loops")
    t0 = time.perf_counter()
    ctx.progress("loops", 0, 1)
    odometry = loop_odometry(
        problem.T_vo,
        problem.vo_valid,
        ctx.cfg.loop,
        problem.dt_s,
        problem.dR_imu if sequence.imu is not None else None,
        problem.imu_valid,
        ctx.cfg.frontend.imu.gyro_noise_density,
    )
    detection = detect_loops(sequence, ctx.cfg.loop, seed=ctx.cfg.seed, odometry=odometry, proposals=proposals)
    network = None
    if ctx.cfg.loop.measurement == "network" and vo is not None:
        network = network_edges.measure_loop_edges(
            vo, sequence, detection.edges, problem.T_vo, problem.vo_valid, ctx.cfg.loop, ctx.cfg.backend
        )
        network_edges.apply_to_detection(detection, network)
    ctx.progress("loops", 1, 1)
    ctx.timed("loops", len(sequence), t0)
    ctx.loops = LoopRecord(
        detection, frame_truth(sequence), sequence.T_body_cam0, float(sequence.baseline_m), len(problem.loops)
    )
    ctx.loops.measurement = ctx.cfg.loop.measurement
    if network is not None:
        ctx.loops.measurements = network.as_dict()
        counts = network.counts()
        ctx.note(
            f"loop edges by the VO network: {counts['network']} network, {counts['pnp-fallback']} PnP fallback, "
            f"{counts['dropped']} dropped (network and PnP disagree)"
        )
    _write_loops(ctx)
    st = detection.stats
    ctx.note(
        f"loop closure: {len(detection.edges)} loop edges accepted of {len(detection.candidates)} proposed, "
        f"{st.verified} verified (rejected by: {st.rejected_by or 'none'}) over {st.frames} frames ({LOOPS_FILE})"
    )
    return (
        dataclasses.replace(problem, loops=list(problem.loops) + list(detection.edges)),
        None if network is None else network.inputs,
    )


def _write_loops(ctx: _Ctx) -> None:
    record = ctx.loops.build(ctx.cfg.loop, ctx.timings["loops"].seconds if "loops" in ctx.timings else None)
    if ctx.out_dir is not None:  # learning_setup runs the first pass without a run folder
        ctx.state.add_file("loops", write_json_atomic(ctx.out_dir / LOOPS_FILE, record))


def _loops_after_solve(ctx: _Ctx, problem, solved):
    """The problem without the loop edges the back-end switched off (gnc / dcs), loops.json rewritten."""
    problem = ctx.loops.after_solve(problem, solved)
    if ctx.loops.switched_off is not None:
        method, off, accepted = ctx.loops.switched_off
        _write_loops(ctx)
        if off:
            ctx.note(
                f"loop closure: the back-end ({method}) switched off {off} of {accepted} loop edges ({LOOPS_FILE})"
            )
    return problem


def _frame_groundtruth(ctx: _Ctx, sequence):
    """Ground truth at the frame stamps, or None (absent, or covering fewer than 2 frames)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is not None and len(gt) < 2:
        ctx.notes.append("ground truth covers fewer than 2 frames: no evaluation")
        return None
    return gt


def _learning_stage(ctx: _Ctx, sequence, est: _Estimates, T0: np.ndarray, gt, report_before):
    """Imperative iterations, then the adapted models once more through the front-end (cached
    inputs) and the back-end. Returns (learning summary, estimates after learning)."""
    ctx.state.stage("learning")
    t0 = time.perf_counter()
    frontend = _learning_frontend(est, sequence.t_ns)
    alignment = report_before["alignment"] if report_before else ctx.cfg.eval.ate_alignment
    learning = learn(
        ctx.cfg, frontend, est.problem, gt, sequence.t_ns, ctx.out_dir / LEARNING_DIR, ctx.progress, alignment
    )
    # frames column of the learning stage: frames x iterations
    ctx.timed("learning", len(sequence) * max(1, learning["iterations_this_run"]), t0)
    for kind in ("trainer_checkpoint", "learning_metrics", "learning_plot"):
        if learning["files"].get(kind):
            ctx.state.add_file(kind, Path(learning["files"][kind]))
    problem_after, solved_after = _after_learning(frontend, est.problem, ctx.cfg, ctx.notes)
    frontend.inputs.close()  # the cached inputs (a disk cache's files) are not needed any more
    after = _Estimates(
        {
            "VO": chain_motions(T0, problem_after.T_vo),
            "IMU": imu_dead_reckoning(problem_after, ctx.cfg),
            "PVGO": solved_after.T_world_body,
        },
        np.asarray(problem_after.vo_valid, bool),
        problem_after,
        {**solved_after.summary(), "before_learning": est.backend},
    )
    return learning, after


def _finish(ctx: _Ctx, sequence, models, est: _Estimates, learning, report, report_before, files) -> RunResult:
    """metrics.json and report.md; the RunResult."""
    N = len(sequence)
    fps_system = _system_fps(ctx.timings, N)
    speed = {name: {"seconds": t.seconds, "frames": t.frames, "fps": t.fps} for name, t in ctx.timings.items()}
    for name, cpu_ms in ctx.cpu_ms_per_pair.items():
        speed[name]["cpu_ms_per_pair"] = cpu_ms
    metrics = metrics_json(report, report_before, est.backend, speed, fps_system, learning, sequence, ctx.notes)
    metrics["frontend"] = {"pairs": int(est.vo_valid.size), "vo_valid_pairs": int(est.vo_valid.sum())}
    files["metrics"] = str(write_json_atomic(ctx.out_dir / METRICS_FILE, metrics))
    ctx.state.add_file("metrics", ctx.out_dir / METRICS_FILE)
    for kind in ("trajectories", "trajectories_3d", "ate_over_time"):
        if report and kind in report.get("files", {}):
            files[kind] = report["files"][kind]
            ctx.state.add_file(kind, Path(report["files"][kind]))
    result = RunResult(
        out_dir=ctx.out_dir,
        status="complete",
        sequence_name=sequence.name,
        sequence_format=sequence.format,
        num_frames=N,
        t_ns=sequence.t_ns,
        trajectories=est.trajectories,
        ate_m=ate_rmse(report),
        ate_before_m=ate_rmse(report_before),
        timings=ctx.timings,
        fps_system=fps_system,
        backend=est.backend,
        learning=learning,
        notes=ctx.notes,
        files=files,
        ate_alignment=report["alignment"] if report else "",
        loops=ctx.loops.summary() if ctx.loops is not None else None,
    )
    result.files["report"] = str(write_text_atomic(ctx.out_dir / REPORT_FILE, format_report(result, ctx.cfg, models)))
    ctx.state.add_file("report", ctx.out_dir / REPORT_FILE)
    return result


# ---------------------------------------------------------------------------------------------- stages
def _open(sequence_path: Path, cfg: Config):
    sequence = open_sequence(sequence_path, cfg.data)
    if len(sequence) < 2:
        raise IslamError(
            f"{sequence_path}: {len(sequence)} frame(s) selected; the pipeline needs at least 2 "
            "(check data.start_frame / data.max_frames)"
        )
    if sequence.imu is not None:
        imu_window(sequence)  # before the VO runs: an IMU log that does not cover the frames fails here
    return sequence


def _run_imu(cfg: Config, sequence, denoiser, notes: list[str], vo_meas=None):
    """(IMU window, ImuFrontend, its ImuMeasurements without autograd) of the selected frames; with the
    VO's measurements, the denoiser takes no rest evidence where the VO moves (ImuFrontend.set_vo_motion)."""
    imu = imu_window(sequence)
    frontend = build_imu_frontend(cfg, denoiser)
    if vo_meas is not None and denoiser is not None:
        frontend.set_vo_motion(sequence.t_ns, vo_meas.T_vo, vo_meas.vo_valid)
    with torch.no_grad():
        meas = frontend.measure(imu, sequence.t_ns)
    valid = meas.valid.cpu().numpy().astype(bool)
    if not valid.all():
        notes.append(f"IMU: {int((~valid).sum())} of {valid.size} intervals flagged implausible")
    return imu, frontend, meas


def build_problem(
    vo_meas,
    imu_meas,
    gravity_world: np.ndarray,
    T_world_body0: np.ndarray,
    v_world0: np.ndarray | None,
    use_covariances: bool,
    loops: tuple = (),
):
    """PVGOProblem of the first pass: the VO measurements (VOMeasurements) and the IMU measurements
    (ImuMeasurements, or the dict of ImuMeasurements.to_problem_arrays) through
    learning.measurements.to_problem, the same sanitize + assembly every learning solve uses."""
    if isinstance(imu_meas, dict):
        imu = (
            imu_meas["dR_imu"],
            imu_meas["dp_imu"],
            imu_meas["dv_imu"],
            imu_meas.get("imu_valid"),
            imu_meas.get("cov_imu"),
            imu_meas.get("bias_jac"),
        )
        bias_hat = imu_meas.get("bias_hat")
    else:
        imu = (imu_meas.dR, imu_meas.dp, imu_meas.dv, imu_meas.valid, imu_meas.cov, imu_meas.bias_jac)
        bias_hat = getattr(imu_meas, "bias_hat", None)
    meas = Measurements(np.asarray(vo_meas.dt_s, dtype=np.float64), vo_meas.T_vo, vo_meas.vo_valid, *imu)
    # bias_hat: the biases the IMU front-end removed per interval; the bias random walk is on b_hat + B
    extras = ProblemExtras(
        np.asarray(T_world_body0, dtype=np.float64),
        None if v_world0 is None else np.asarray(v_world0, dtype=np.float64),
        np.asarray(gravity_world, dtype=np.float64),
        tuple(loops),
        bias_hat=bias_hat,
    )
    return to_problem(meas, extras, use_covariances)


def chain_motions(T_world_body0: np.ndarray, T_bk_bk1: np.ndarray) -> np.ndarray:
    """Chain relative body motions [K, 4, 4] from T_world_body0 -> T_world_body [K + 1, 4, 4]."""
    return compose_chain(T_world_body0, T_bk_bk1)


def imu_dead_reckoning(problem, cfg: Config) -> np.ndarray:
    """T_world_body [N, 4, 4] of the IMU alone, dead-reckoned with gravity from the first state."""
    return graph.imu_dead_reckoning(problem, cfg.backend)


def _solve(problem, cfg: Config, notes: list[str]):
    """Every solve of a run goes through here (benchmarks/imu_bias.py and fusion_capture.py wrap it)."""
    # through the module attribute, so a test that wraps backend.solvers.solve sees every solve of a run
    result = solvers.solve(problem, cfg.backend, loop_cfg=cfg.loop if cfg.loop.enabled else None)
    if not result.converged:
        notes.append(
            f"back-end ({result.solver}) stopped without converging after {result.iterations} iterations "
            f"({result.info.get('reason', 'no reason given')})"
        )
        log.warning(notes[-1])
    return result


def _learning_frontend(est: _Estimates, t_ns: np.ndarray) -> PipelineFrontend:
    """The trainer's view of the front-end: the networks over the cached per-pair inputs."""
    base = PipelineFrontend(est.vo, est.vo_inputs, est.imu_frontend, est.imu, t_ns, batch_size=VO_BATCH)
    return network_edges.learning_frontend(base, est.vo, est.problem, est.loop_inputs)


def _after_learning(frontend, problem, cfg: Config, notes: list[str]):
    """(PVGOProblem, PVGOResult) of the adapted networks on the same cached inputs (the same
    sanitize + assembly as the first pass and every learning solve)."""
    with torch.no_grad():
        meas = frontend.forward(frozenset())
    # a front-end without bias Jacobians keeps the first pass's (ProblemExtras.bias_jac)
    problem_after = to_problem(meas, ProblemExtras.from_problem(problem), cfg.backend.use_covariances)
    return problem_after, _solve(problem_after, cfg, notes)


def _evaluate(
    ctx: _Ctx,
    gt,
    t_ns: np.ndarray,
    trajectories: dict[str, np.ndarray],
    out_dir: Path | None,
    stage: str,
    alignment: str | None = None,
) -> dict[str, Any] | None:
    """The evaluation report of the estimates (evaluation/run_report.py), timed; None without ground truth."""
    if gt is None:
        return None
    t0 = time.perf_counter()
    ctx.progress("eval", 0, 1)
    eval_cfg = dataclasses.replace(ctx.cfg.eval, ate_alignment=alignment or ctx.cfg.eval.ate_alignment)
    report = evaluate_estimates(gt, t_ns, trajectories, eval_cfg, out_dir, ctx.note, **ctx.plot)
    ctx.progress("eval", 1, 1)
    ctx.timed(stage, len(t_ns), t0)
    return report


def _system_fps(timings: dict[str, StageTiming], num_frames: int) -> float:
    seconds = sum(timings[s].seconds for s in SYSTEM_STAGES if s in timings)
    return num_frames / seconds if seconds > 0 else float("inf")


def format_table(ate_before_m: dict[str, float], ate_after_m: dict[str, float], learned: bool = True) -> str:
    """Markdown before/after table of the ATE RMSE of each estimate (one column when nothing was
    learned; evaluation/run_report.py)."""
    return format_ate_table(ate_before_m, ate_after_m, learned)


def format_report(result: RunResult, cfg: Config, models: Models) -> str:
    """report.md of a run (evaluation/run_report.py)."""
    return _format_report(result, cfg, models, torch.get_num_threads(), LEARNING_DIR, LOOPS_FILE)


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
