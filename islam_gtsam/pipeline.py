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

Networks: frontend.pose_checkpoint / denoiser_checkpoint when given, else the shipped
islam_gtsam/checkpoints/posenet.pt and imu_denoiser.pt (or the only *.pt there of that kind),
else an untrained model, with a logged warning and a note in report.md.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from islam_gtsam.config import Config, write_config
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import compose_chain
from islam_gtsam.io_utils import provenance, write_json_atomic, write_text_atomic

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, int], None]
"""progress(stage, done, total): called as a stage advances (the CLI draws one bar per stage)."""

STAGES = ("read", "vo", "imu", "loops", "backend", "learning", "eval")
ESTIMATES = ("VO", "IMU", "PVGO")
TRAJECTORY_FILES = {"VO": "vo.tum", "IMU": "imu.tum", "PVGO": "pvgo.tum"}
RUN_FILE = "run.json"
REPORT_FILE = "report.md"
LOOPS_FILE = "loops.json"
CHECKPOINT_DIR = "checkpoints"
LEARNING_DIR = "learning"
SHIPPED_CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
# IMU samples kept beyond the frame span: the denoiser's warm-up context and the interpolation at
# the interval ends need a few samples outside [t_first, t_last]
IMU_MARGIN_S = 0.25
VO_BATCH = 16  # frame pairs per pose-network batch
VO_PREFETCH = 2  # frames read ahead of the VO
LEVEL_WINDOW_S = 0.5  # accelerometer averaging window that levels the first pose without ground truth


# ---------------------------------------------------------------------------------------------- types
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


@dataclass
class _Models:
    """The front-end networks and where their weights came from."""

    posenet: Any
    denoiser: Any
    posenet_source: str
    denoiser_source: str


class _RunState:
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


# ---------------------------------------------------------------------------------------------- entry
def run_sequence(sequence_path: str | Path, cfg: Config, out_dir: str | Path,
                 progress: ProgressCallback | None = None) -> RunResult:
    """Run front-end, back-end, imperative learning and evaluation on one sequence folder.

    Args:
        sequence_path: a sequence folder (EuRoC ASL / synthetic, KITTI odometry or raw, TartanAir).
        cfg: the resolved config.
        out_dir: output folder (created; files of an earlier run there are replaced).
        progress: optional progress(stage, done, total) callback.
    Returns:
        RunResult. Ctrl-C (KeyboardInterrupt) marks run.json 'interrupted' and re-raises; any
        other error marks it 'failed' with the message and re-raises.
    """
    sequence_path, out_dir = Path(sequence_path), Path(out_dir)
    if cfg.learning.iterations < 0:
        raise IslamError(f"learning.iterations must be >= 0 (0 = no imperative learning), got {cfg.learning.iterations}")
    _prepare_out_dir(out_dir)
    fingerprint = run_fingerprint(sequence_path, cfg)
    _check_resumable(out_dir, fingerprint)
    state = _RunState(out_dir, sequence_path, cfg)
    state.info["fingerprint"] = fingerprint
    try:
        result = _run(sequence_path, cfg, out_dir, state, progress or _no_progress)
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


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise IslamError(f"output path {out_dir} is a file; give a folder for --out")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IslamError(f"cannot create the output folder {out_dir} ({exc.strerror}); choose another --out") from None


def run_fingerprint(sequence_path: Path, cfg: Config) -> str:
    """Hash of what determines a run's results except the number of imperative iterations (so a
    rerun may extend the learning of an earlier one in the same folder)."""
    import hashlib

    from islam_gtsam.config import to_yaml

    key = to_yaml(dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, iterations=0)))
    return hashlib.sha256(f"{Path(sequence_path).resolve()}\n{key}".encode()).hexdigest()[:16]


def _check_resumable(out_dir: Path, fingerprint: str) -> None:
    """Refuse to mix runs: trainer state of a run with other settings must not be resumed."""
    import json

    if not (out_dir / LEARNING_DIR).exists():
        return
    try:
        previous = json.loads((out_dir / RUN_FILE).read_text()).get("fingerprint")
    except (OSError, ValueError):
        previous = None
    if previous != fingerprint:
        raise IslamError(f"{out_dir} holds the learning state of a run with other settings (or sequence); "
                         "choose another --out or delete that folder")


@dataclass
class _Ctx:
    """What every stage of one run shares: config, output folder, bookkeeping."""

    cfg: Config
    out_dir: Path
    state: _RunState
    progress: ProgressCallback
    timings: dict[str, StageTiming] = field(default_factory=dict)
    cpu_ms_per_pair: dict[str, float] = field(default_factory=dict)  # timing name -> thread CPU ms per frame pair
    notes: list[str] = field(default_factory=list)
    loops: Any = None  # _LoopRecord of the loop stage, when it ran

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


def _run(sequence_path: Path, cfg: Config, out_dir: Path, state: _RunState, progress: ProgressCallback) -> RunResult:
    import torch

    torch.manual_seed(cfg.seed)
    ctx = _Ctx(cfg, out_dir, state, progress)
    state.add_file("config", write_config(cfg, out_dir))
    sequence, T0, v0, models = _read_stage(ctx, sequence_path)
    learn = cfg.learning.iterations > 0 and sequence.imu is not None and cfg.backend.enabled
    est = _estimate(ctx, sequence, models, T0, v0, keep_inputs=learn)
    files = _write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix="")
    gt = _frame_groundtruth(ctx, sequence)

    before, report_before = est, None
    learning: dict[str, Any] = {"iterations": 0, "status": "not requested"}
    if cfg.learning.iterations > 0 and not learn:
        learning["status"] = "skipped: imperative learning needs the IMU and the back-end"
        ctx.note(f"imperative learning: {learning['status']}")
    if learn:
        # the before-learning figures first: their alignment (se3, or none where an estimate is
        # degenerate for it) is the one the trainer's per-iteration ATE columns can use
        state.stage("eval")
        report_before = _evaluate(ctx, gt, sequence.t_ns, before.trajectories, None, "eval_before")
        learning, est = _learning_stage(ctx, sequence, est, T0, gt, report_before)
        files.update(_write_trajectories(out_dir, sequence.t_ns, before.trajectories, state, suffix="_before"))
        files.update(_write_trajectories(out_dir, sequence.t_ns, est.trajectories, state, suffix=""))
    for kind, module, source in (("posenet", models.posenet, models.posenet_source),
                                 ("imu_denoiser", models.denoiser, models.denoiser_source)):
        if module is not None:
            state.add_file(f"checkpoint_{kind}", _save_model(out_dir, kind, module, source, learning))

    state.stage("eval")
    report = _evaluate(ctx, gt, sequence.t_ns, est.trajectories, out_dir, "eval",
                       alignment=report_before["alignment"] if report_before else None)
    if report_before is None:
        report_before = report
    elif report and report["alignment"] != report_before["alignment"]:  # one table, one alignment
        report_before = _evaluate(ctx, gt, sequence.t_ns, before.trajectories, None, "eval_before",
                                  alignment=report["alignment"])
    return _finish(ctx, sequence, models, est, learning, report, report_before, files)


def _read_stage(ctx: _Ctx, sequence_path: Path):
    """(sequence, T_world_body0 [4, 4], v_world0 [3] or None, models)."""
    t0 = time.perf_counter()
    ctx.progress("read", 0, 1)
    sequence = _open(sequence_path, ctx.cfg)
    ctx.progress("read", 1, 1)
    ctx.timed("read", len(sequence), t0)
    log.info("%s (%s): %d frames, %.1f s, IMU %s, ground truth %s", sequence.name, sequence.format, len(sequence),
             sequence.duration_s, "yes" if sequence.imu is not None else "no",
             "yes" if sequence.groundtruth is not None else "no")
    T0, v0 = _first_state(sequence)
    return sequence, T0, v0, _load_models(ctx.cfg, sequence, ctx.notes)


def _estimate(ctx: _Ctx, sequence, models: "_Models", T0: np.ndarray, v0: np.ndarray | None,
              keep_inputs: bool) -> _Estimates:
    """Stages vo, imu, backend: the VO, IMU and PVGO trajectories of the current models."""
    N, cfg = len(sequence), ctx.cfg
    ctx.state.stage("vo")
    t0 = time.perf_counter()
    vo = _build_vo(cfg, sequence, models.posenet)
    vo_meas, vo_inputs, vo_ms = _run_vo(vo, sequence, ctx.progress,
                                        keep_inputs=_input_cache(cfg, sequence, vo, ctx.out_dir) if keep_inputs else None)
    ctx.timed("vo", N - 1, t0)
    # the VO stage's parts, wall time per pair summed over threads (they overlap: flow beside disparity,
    # the pose net beside the next batch), so the parts may add up to more than the stage
    for part, ms in vo_ms.items():
        ctx.timings[f"vo: {part}"] = StageTiming(ms["wall_ms"] * 1e-3 * (N - 1), N - 1)
        ctx.cpu_ms_per_pair[f"vo: {part}"] = ms["cpu_ms"]
    if not vo_meas.vo_valid.all():
        ctx.notes.append(f"VO: {int((~vo_meas.vo_valid).sum())} of {N - 1} frame pairs flagged unusable "
                         "(identity motion in vo.tum; IMU-only edges in the graph)")
    est = _Estimates({"VO": chain_motions(T0, vo_meas.T_vo)}, vo_meas.vo_valid, vo=vo, vo_inputs=vo_inputs)
    if sequence.imu is None:
        ctx.note("no IMU log: VO only (the IMU stage, the back-end and imperative learning are skipped)")
        return est

    ctx.state.stage("imu")
    t0 = time.perf_counter()
    ctx.progress("imu", 0, 1)
    est.imu, est.imu_frontend, imu_meas = _run_imu(cfg, sequence, models.denoiser, ctx.notes)
    ctx.progress("imu", 1, 1)
    ctx.timed("imu", N - 1, t0)
    est.problem = build_problem(vo_meas, imu_meas, sequence.gravity_world, T0, v0, cfg.backend.use_covariances)
    est.trajectories["IMU"] = imu_dead_reckoning(est.problem, cfg)
    if not cfg.backend.enabled:
        ctx.note("front-end only (backend.enabled false): the back-end and imperative learning are skipped")
        return est

    if cfg.loop.enabled:
        est.problem = _loop_stage(ctx, sequence, est.problem)
    ctx.state.stage("backend")
    t0 = time.perf_counter()
    ctx.progress("backend", 0, 1)
    solved = _solve(est.problem, cfg, ctx.notes)
    ctx.progress("backend", 1, 1)
    ctx.timed("backend", N, t0)
    if ctx.loops is not None:
        est.problem = ctx.loops.after_solve(ctx, est.problem, solved)
    est.trajectories["PVGO"] = solved.T_world_body
    est.backend = _backend_summary(solved)
    return est


class _NoRunState:
    """Run bookkeeping of a first pass that writes no run folder (learning_setup)."""

    def stage(self, name: str) -> None:
        return None

    def add_file(self, kind: str, path: Path) -> None:
        return None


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
    models: "_Models"

    def trainer(self, out_dir: str | Path | None = None, learning=None):
        """An ImperativeTrainer over this setup (learning: a LearningConfig replacing cfg.learning)."""
        cfg = self.cfg if learning is None else dataclasses.replace(self.cfg, learning=learning)
        return make_trainer(cfg, self.frontend, self.problem, self.groundtruth, self.sequence.t_ns,
                            None if out_dir is None else Path(out_dir))


def learning_setup(sequence, cfg: Config, posenet=None, denoiser=None, out_dir: str | Path | None = None,
                   progress: ProgressCallback | None = None) -> LearningSetup:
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
        models = _load_models(cfg, sequence, notes)
    else:
        models = _Models(posenet, denoiser, "given", "given")
    if posenet is not None:
        models.posenet, models.posenet_source = posenet, "given"
    if denoiser is not None:
        models.denoiser, models.denoiser_source = denoiser, "given"
    T0, v0 = _first_state(sequence)
    ctx = _Ctx(cfg, None if out_dir is None else Path(out_dir), _NoRunState(), progress or _no_progress)
    est = _estimate(ctx, sequence, models, T0, v0, keep_inputs=True)
    frontend = _learning_frontend(est.vo, est.vo_inputs, est.imu_frontend, est.imu, sequence.t_ns)
    return LearningSetup(cfg, sequence, frontend, est.problem, _frame_groundtruth(ctx, sequence), est.backend,
                         models)


def _loop_stage(ctx: _Ctx, sequence, problem):
    """Stage loops: detect, verify and check loop closures against the run's VO (loop/consistency.py);
    the problem with their edges; loops.json written (every candidate, the check that decided it and,
    with ground truth, its error and the revisit precision / recall)."""
    from islam_gtsam.loop import detect_loops
    from islam_gtsam.loop.odometry import Odometry

    ctx.state.stage("loops")
    t0 = time.perf_counter()
    ctx.progress("loops", 0, 1)
    odometry = Odometry(problem.T_vo, problem.vo_valid, ctx.cfg.loop)
    detection = detect_loops(sequence, ctx.cfg.loop, seed=ctx.cfg.seed, odometry=odometry)
    ctx.progress("loops", 1, 1)
    ctx.timed("loops", len(sequence), t0)
    ctx.loops = _LoopRecord(detection, _loop_truth(sequence), sequence.T_body_cam0, float(sequence.baseline_m),
                            len(problem.loops))
    ctx.loops.write(ctx)
    st = detection.stats
    ctx.note(f"loop closure: {len(detection.edges)} loop edges accepted of {len(detection.candidates)} proposed, "
             f"{st.verified} verified (rejected by: {st.rejected_by or 'none'}) over {st.frames} frames ({LOOPS_FILE})")
    return dataclasses.replace(problem, loops=list(problem.loops) + list(detection.edges))


def _loop_truth(sequence) -> np.ndarray | None:
    """Ground truth T_world_body [N, 4, 4] at every frame, or None (absent or not covering every frame)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is None or len(gt) != len(sequence) or not np.array_equal(gt.t_ns, sequence.t_ns):
        return None
    return np.asarray(gt.T_world_body, dtype=np.float64)


@dataclass
class _LoopRecord:
    """What loops.json reports: the detection, the truth for its evaluation, and (after the solve)
    which edges the back-end switched off. offset: loop edges the problem had before this stage."""

    detection: Any
    truth: np.ndarray | None
    T_body_cam0: np.ndarray
    baseline_m: float
    offset: int = 0
    evaluation: dict | None = None
    record: dict | None = None

    def write(self, ctx: "_Ctx") -> None:
        from islam_gtsam.loop.detector import detection_to_dict
        from islam_gtsam.loop.evaluate import evaluate_candidates

        record = detection_to_dict(self.detection)
        if self.truth is not None and self.detection.keyframes is not None:
            ids = self.detection.keyframes
            ev = evaluate_candidates(self.detection.candidates, self.truth, self.T_body_cam0, ids, ctx.cfg.loop,
                                     self.baseline_m)
            for entry, err in zip(record["candidates"], ev.pop("errors")):
                if err is not None:
                    entry.update(err)
            self.evaluation = ev
            record["groundtruth"] = ev
        record["stage_seconds"] = ctx.timings["loops"].seconds if "loops" in ctx.timings else None
        if ctx.out_dir is not None:  # learning_setup runs the first pass without a run folder
            ctx.state.add_file("loops", write_json_atomic(ctx.out_dir / LOOPS_FILE, record))
        self.record = record

    def summary(self) -> dict:
        """loops.json's record, for report.md."""
        return self.record

    def after_solve(self, ctx: "_Ctx", problem, solved):
        """Mark the edges the back-end switched off (gnc / dcs) and their weights, rewrite loops.json,
        and return the problem without them (so learning and later solves never see them)."""
        info = (solved.info or {}).get("robust_loops") if solved is not None else None
        if not info:
            return problem
        accepted = [c for c in self.detection.candidates if c.accepted]
        weights = info["weights"][self.offset:self.offset + len(accepted)]
        off = {k - self.offset for k in info["switched_off"]}
        for n, (c, w) in enumerate(zip(accepted, weights)):
            c.weight = float(w)
            if n in off:
                c.reject(info["method"], f"switched off by the back-end ({info['method']} weight {w:.3g})")
        self.detection.stats.accepted = sum(c.accepted for c in self.detection.candidates)
        self.detection.stats.rejected_by[info["method"]] = len(off)
        self.write(ctx)
        if off:
            ctx.note(f"loop closure: the back-end ({info['method']}) switched off {len(off)} of {len(accepted)} "
                     f"loop edges ({LOOPS_FILE})")
        keep = set(range(len(problem.loops))) - set(info["switched_off"])
        return dataclasses.replace(problem, loops=[e for n, e in enumerate(problem.loops) if n in keep])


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
    frontend = _learning_frontend(est.vo, est.vo_inputs, est.imu_frontend, est.imu, sequence.t_ns)
    alignment = report_before["alignment"] if report_before else ctx.cfg.eval.ate_alignment
    learning = _learn(ctx.cfg, frontend, est.problem, gt, sequence.t_ns, ctx.out_dir / LEARNING_DIR, ctx.progress,
                      alignment)
    # frames column of the learning stage: frames x iterations
    ctx.timed("learning", len(sequence) * max(1, learning["iterations_this_run"]), t0)
    for kind in ("trainer_checkpoint", "learning_metrics", "learning_plot"):
        if learning["files"].get(kind):
            ctx.state.add_file(kind, Path(learning["files"][kind]))
    problem_after, solved_after = _after_learning(frontend, est.problem, ctx.cfg, ctx.notes)
    frontend.inputs.close()  # the cached inputs (a disk cache's files) are not needed any more
    after = _Estimates({"VO": chain_motions(T0, problem_after.T_vo), "IMU": imu_dead_reckoning(problem_after, ctx.cfg),
                        "PVGO": solved_after.T_world_body}, np.asarray(problem_after.vo_valid, bool), problem_after,
                       {**_backend_summary(solved_after), "before_learning": est.backend})
    return learning, after


def _finish(ctx: _Ctx, sequence, models, est: _Estimates, learning, report, report_before, files) -> RunResult:
    """metrics.json and report.md; the RunResult."""
    N = len(sequence)
    fps_system = _system_fps(ctx.timings, N)
    speed = {name: {"seconds": t.seconds, "frames": t.frames, "fps": t.fps} for name, t in ctx.timings.items()}
    for name, cpu_ms in ctx.cpu_ms_per_pair.items():
        speed[name]["cpu_ms_per_pair"] = cpu_ms
    metrics = _metrics_json(report, report_before, est.backend, speed, fps_system, learning, sequence, ctx.notes)
    metrics["frontend"] = {"pairs": int(est.vo_valid.size), "vo_valid_pairs": int(est.vo_valid.sum())}
    files["metrics"] = str(write_json_atomic(ctx.out_dir / "metrics.json", metrics))
    ctx.state.add_file("metrics", ctx.out_dir / "metrics.json")
    for kind in ("trajectories", "ate_over_time"):
        if report and kind in report.get("files", {}):
            files[kind] = report["files"][kind]
            ctx.state.add_file(kind, Path(report["files"][kind]))
    result = RunResult(out_dir=ctx.out_dir, status="complete", sequence_name=sequence.name,
                       sequence_format=sequence.format, num_frames=N, t_ns=sequence.t_ns,
                       trajectories=est.trajectories, ate_m=_ate_rmse(report), ate_before_m=_ate_rmse(report_before),
                       timings=ctx.timings, fps_system=fps_system, backend=est.backend, learning=learning,
                       notes=ctx.notes, files=files, ate_alignment=report["alignment"] if report else "",
                       loops=ctx.loops.summary() if ctx.loops is not None else None)
    result.files["report"] = str(write_text_atomic(ctx.out_dir / REPORT_FILE, format_report(result, ctx.cfg, models)))
    ctx.state.add_file("report", ctx.out_dir / REPORT_FILE)
    return result


# ---------------------------------------------------------------------------------------------- stages
def _open(sequence_path: Path, cfg: Config):
    from islam_gtsam.data.detect import open_sequence

    sequence = open_sequence(sequence_path, cfg.data)
    if len(sequence) < 2:
        raise IslamError(f"{sequence_path}: {len(sequence)} frame(s) selected; the pipeline needs at least 2 "
                         "(check data.start_frame / data.max_frames)")
    return sequence


def _first_state(sequence) -> tuple[np.ndarray, np.ndarray | None]:
    """(T_world_body0 [4, 4], v_world0 [3] or None): the ground truth at the first frame; without
    it the origin, levelled by the accelerometer where there is an IMU (else the identity)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is not None and len(gt) and int(gt.t_ns[0]) == int(sequence.t_ns[0]):
        v0 = None if gt.v_world is None else np.asarray(gt.v_world[0], dtype=np.float64)
        return np.asarray(gt.T_world_body[0], dtype=np.float64), v0
    T0 = np.eye(4)
    if sequence.imu is not None:
        from islam_gtsam.frontend.imu import standstill_duration_s

        # a static initialization: level over the whole standstill the log starts with, not only its
        # first LEVEL_WINDOW_S (0.5 s of a vibrating drone's accelerometer tilts the start by ~5 mrad)
        still_s = standstill_duration_s(sequence.imu, int(sequence.t_ns[0]), min_s=LEVEL_WINDOW_S)
        T0[:3, :3] = gravity_aligned_rotation(sequence.imu, int(sequence.t_ns[0]), sequence.gravity_world,
                                              window_s=still_s)
        log.info("no ground truth at the first frame: start at the origin, levelled by the accelerometer "
                 "over the first %.2f s (standstill)", still_s)
    else:
        log.info("no ground truth at the first frame: trajectories start at the identity pose")
    return T0, None


def gravity_aligned_rotation(imu, t0_ns: int, gravity_world: np.ndarray, window_s: float = LEVEL_WINDOW_S) -> np.ndarray:
    """R_world_body [3, 3] turning the mean specific force of [t0, t0 + window) onto -gravity (yaw 0).

    The body is assumed not to accelerate much over the window (the mean of a hovering or
    slowly moving body's specific force is -g): the usual static initialization of VIO.
    """
    from islam_gtsam.geometry.lie import so3_exp

    window = imu.between(t0_ns, t0_ns + int(window_s * 1e9))
    if len(window) == 0:
        return np.eye(3)
    f_body = window.accel_m_s2.mean(axis=0)
    up_world = -np.asarray(gravity_world, dtype=np.float64)
    a, b = f_body / np.linalg.norm(f_body), up_world / np.linalg.norm(up_world)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:  # parallel or anti-parallel
        return np.eye(3) if c > 0 else so3_exp(np.pi * _orthogonal_unit(a))
    return so3_exp(axis / s * np.arctan2(s, c))


def _orthogonal_unit(a: np.ndarray) -> np.ndarray:
    v = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(v) < 1e-6:
        v = np.cross(a, [0.0, 1.0, 0.0])
    return v / np.linalg.norm(v)


def _build_vo(cfg: Config, sequence, posenet):
    from islam_gtsam.frontend.vo import build_vo

    return build_vo(cfg, sequence, posenet)


def _run_vo(vo, sequence, progress: ProgressCallback, keep_inputs=None, batch_size: int = VO_BATCH):
    """VO of every consecutive pair, frames read lazily, appending the 1/4-resolution network inputs
    to `keep_inputs` (a PairInputCache) when imperative learning will need them. StereoVO.iter_batches
    overlaps the pose net of one batch with the flow and disparity of the next (frontend.frontend_threads).

    Returns (VOMeasurements with K = N - 1 pairs, the PairInputCache or None,
    StereoVO.timer.per_pair_ms: stage -> {'wall_ms', 'cpu_ms'} per pair).
    """
    from islam_gtsam.frontend.vo import VOMeasurements

    N = len(sequence)
    dt_s = np.diff(sequence.t_ns).astype(np.float64) * 1e-9
    vo.posenet.eval()
    vo.timer.reset()
    outputs = []
    progress("vo", 0, N - 1)
    for k0, batch, out in vo.iter_batches(_counted(_vo_frames(sequence), lambda n: progress("vo", n - 1, N - 1)),
                                          dt_s, batch_size):
        outputs.append((out.T_body.double().numpy(), out.valid.numpy().astype(bool), out.scale.double().numpy(),
                        out.num_pixels.numpy(), out.rms_px.double().numpy()))
        if keep_inputs is not None:
            keep_inputs.append(batch)
    progress("vo", N - 1, N - 1)
    T_vo, valid, scale, num_pixels, rms_px = (np.concatenate(parts) for parts in zip(*outputs))
    T_vo[~valid] = np.eye(4)  # never pass an unusable motion on, even with its flag
    if not valid.all():
        log.warning("VO: %d of %d pairs flagged as unusable", int((~valid).sum()), len(valid))
    meas = VOMeasurements(dt_s, T_vo, valid, scale, num_pixels, rms_px)
    return meas, keep_inputs, vo.timer.per_pair_ms(N - 1)


def _input_cache(cfg: Config, sequence, vo, out_dir: Path | None):
    """An empty PairInputCache for the learning inputs: in memory, or on disk in the run folder
    (learning.input_cache; 'auto' goes to disk above learning.input_cache_memory_mb)."""
    from islam_gtsam.frontend.cached import PairInputCache

    mode = cfg.learning.input_cache
    w, h = (n // vo.factor for n in vo.working_size)
    # flow (2) + disparity + depth float32, edges bool, K 3 x 3 float32 per pair
    mb = (len(sequence) - 1) * (h * w * (4 * 4 + 1) + 36) / 2**20
    if mode == "auto":
        mode = "disk" if mb > cfg.learning.input_cache_memory_mb else "memory"
    log.info("learning inputs: %.0f MB cached in %s", mb, mode)
    if mode == "disk":
        import tempfile

        # a private temporary folder, removed when learning is done (not LEARNING_DIR: its presence
        # marks resumable trainer state)
        return PairInputCache(out_dir / "input_cache" if out_dir is not None else tempfile.gettempdir())
    return PairInputCache()


def _counted(items: Iterable, on_item: Callable[[int], None]) -> Iterator:
    """Yield items, calling on_item(number of items so far) after each (max(0, ...) for the first)."""
    for n, item in enumerate(items, start=1):
        yield item
        on_item(max(0, n - 1))


def _vo_frames(sequence, prefetch: int = VO_PREFETCH,
               timed: Callable[[str], Any] | None = None) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """(left, right) of frames 0..N-1 read ahead in a thread (OpenCV releases the GIL while it
    decodes and rectifies); the last frame is read without its right image, which no pair needs.
    `timed(name)`, e.g. a StereoVO.timer, gives a context manager that times each read."""
    import contextlib
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    N = len(sequence)

    def read(k: int):
        with timed("read + rectify") if timed is not None else contextlib.nullcontext():
            return sequence.stereo(k) if k < N - 1 else (sequence.left(k), None)

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="vo-prefetch") as pool:
        pending: deque = deque(pool.submit(read, k) for k in range(min(N, 1 + prefetch)))
        next_k = len(pending)
        try:
            while pending:
                frame = pending.popleft().result()
                if next_k < N:
                    pending.append(pool.submit(read, next_k))
                    next_k += 1
                yield frame
        finally:  # a consumer that stops early (Ctrl-C) must not leave reads running
            for future in pending:
                future.cancel()


def _imu_window(sequence):
    """The IMU samples around the selected frames (a subset keeps the whole log otherwise)."""
    imu = sequence.imu
    margin_ns = int(IMU_MARGIN_S * 1e9)
    return imu.between(int(sequence.t_ns[0]) - margin_ns, int(sequence.t_ns[-1]) + margin_ns)


def _run_imu(cfg: Config, sequence, denoiser, notes: list[str]):
    """(IMU window, ImuFrontend, its ImuMeasurements without autograd) of the selected frames."""
    import torch

    from islam_gtsam.frontend.imu import build_imu_frontend

    imu = _imu_window(sequence)
    if len(imu) < 2 or imu.t_ns[0] > sequence.t_ns[0] or imu.t_ns[-1] < sequence.t_ns[-1]:
        raise IslamError(f"{sequence.root}: the IMU log does not cover the selected frames "
                         f"({sequence.t_ns[0]}..{sequence.t_ns[-1]} ns); check the IMU file or data.start_frame")
    frontend = build_imu_frontend(cfg, denoiser)
    with torch.no_grad():
        meas = frontend.measure(imu, sequence.t_ns)
    valid = meas.valid.cpu().numpy().astype(bool)
    if not valid.all():
        notes.append(f"IMU: {int((~valid).sum())} of {valid.size} intervals flagged implausible")
    return imu, frontend, meas


def build_problem(vo_meas, imu_meas, gravity_world: np.ndarray, T_world_body0: np.ndarray,
                  v_world0: np.ndarray | None, use_covariances: bool, loops: tuple = ()):
    """PVGOProblem of the first pass: the VO measurements (VOMeasurements) and the IMU measurements
    (ImuMeasurements, or the dict of ImuMeasurements.to_problem_arrays) through
    learning.measurements.to_problem, the same sanitize + assembly every learning solve uses."""
    from islam_gtsam.frontend.measurements import Measurements
    from islam_gtsam.learning.measurements import ProblemExtras, to_problem

    if isinstance(imu_meas, dict):
        imu = (imu_meas["dR_imu"], imu_meas["dp_imu"], imu_meas["dv_imu"], imu_meas.get("imu_valid"),
               imu_meas.get("cov_imu"), imu_meas.get("bias_jac"))
        bias_hat = imu_meas.get("bias_hat")
    else:
        imu = (imu_meas.dR, imu_meas.dp, imu_meas.dv, imu_meas.valid, imu_meas.cov, imu_meas.bias_jac)
        bias_hat = getattr(imu_meas, "bias_hat", None)
    meas = Measurements(np.asarray(vo_meas.dt_s, dtype=np.float64), vo_meas.T_vo, vo_meas.vo_valid, *imu)
    # bias_hat: the biases the IMU front-end removed per interval; the bias random walk is on b_hat + B
    extras = ProblemExtras(np.asarray(T_world_body0, dtype=np.float64),
                           None if v_world0 is None else np.asarray(v_world0, dtype=np.float64),
                           np.asarray(gravity_world, dtype=np.float64), tuple(loops), bias_hat=bias_hat)
    return to_problem(meas, extras, use_covariances)


def chain_motions(T_world_body0: np.ndarray, T_bk_bk1: np.ndarray) -> np.ndarray:
    """Chain relative body motions [K, 4, 4] from T_world_body0 -> T_world_body [K + 1, 4, 4]."""
    return compose_chain(T_world_body0, T_bk_bk1)


def imu_dead_reckoning(problem, cfg: Config) -> np.ndarray:
    """T_world_body [N, 4, 4] of the IMU alone, dead-reckoned with gravity from the first state."""
    from islam_gtsam.backend.graph import initial_states

    imu_only = dataclasses.replace(problem, vo_valid=np.zeros(problem.num_frames - 1, dtype=bool))
    T, _ = initial_states(imu_only, dataclasses.replace(cfg.backend, init="imu"))
    return T


def _solve(problem, cfg: Config, notes: list[str]):
    from islam_gtsam.backend import solve

    result = solve(problem, cfg.backend, loop_cfg=cfg.loop if cfg.loop.enabled else None)
    if not result.converged:
        notes.append(f"back-end ({result.solver}) stopped without converging after {result.iterations} iterations "
                     f"({result.info.get('reason', 'no reason given')})")
        log.warning(notes[-1])
    return result


def _backend_summary(result) -> dict[str, Any]:
    bias = getattr(result, "bias", None)
    extra = {} if bias is None else {
        # estimated IMU biases ([acc, gyro], on top of the denoiser's correction): first and last frame, mean
        "bias_first": bias[0].tolist(), "bias_last": bias[-1].tolist(), "bias_mean": bias.mean(0).tolist()}
    return {**extra, "solver": result.solver, "cost_initial": result.cost_initial, "cost": result.cost,
            "residuals": dict(result.residual_norms), "iterations": result.iterations,
            "converged": result.converged, "time_s": result.time_s,
            "reason": result.info.get("reason", "")}


def _learning_frontend(vo, vo_inputs, imu_frontend, imu, t_ns: np.ndarray):
    """The trainer's view of the front-end: the networks over the cached per-pair inputs."""
    from islam_gtsam.frontend.cached import PipelineFrontend

    return PipelineFrontend(vo, vo_inputs, imu_frontend, imu, t_ns, batch_size=VO_BATCH)


def _learn(cfg: Config, frontend, problem, gt, t_ns: np.ndarray, learning_dir: Path,
           progress: ProgressCallback, ate_alignment: str) -> dict[str, Any]:
    """cfg.learning.iterations imperative iterations (resuming learning_dir/trainer.pt when there)."""
    from islam_gtsam.learning.trainer import CHECKPOINT_NAME, METRICS_NAME, PLOT_NAME

    trainer = make_trainer(cfg, frontend, problem, gt, t_ns, learning_dir, ate_alignment)
    total, start = cfg.learning.iterations, trainer.iteration
    progress("learning", min(start, total), total)
    rows = trainer.run(total, callback=lambda row: progress("learning", row["iteration"] + 1, total),
                       plot=cfg.eval.plots)
    files = {"trainer_checkpoint": learning_dir / CHECKPOINT_NAME, "learning_metrics": learning_dir / METRICS_NAME,
             "learning_plot": learning_dir / PLOT_NAME}
    return {"iterations": trainer.iteration, "requested": total, "resumed_from": start,
            "iterations_this_run": max(0, trainer.iteration - start),
            "status": f"complete ({cfg.learning.gradient}, schedule {cfg.learning.schedule})",
            "U_first": rows[0]["U"] if rows else None, "U_last": rows[-1]["U"] if rows else None,
            "files": {k: str(p) for k, p in files.items() if p.is_file()}}


def make_trainer(cfg: Config, frontend, problem, gt, t_ns: np.ndarray, learning_dir: Path | None,
                 ate_alignment: str | None = None):
    """The ImperativeTrainer of a run: the first pass's problem gives the fixed extras (first state,
    gravity, loops); the ATE columns use the frame ground truth `gt` when it covers every frame."""
    from islam_gtsam.learning.measurements import ProblemExtras
    from islam_gtsam.learning.trainer import GroundTruthPoses, ImperativeTrainer

    gt_poses = None
    if gt is not None and len(gt) == len(t_ns) and np.array_equal(gt.t_ns, t_ns):
        gt_poses = GroundTruthPoses(np.asarray(t_ns, dtype=np.int64), gt.T_world_body)
    return ImperativeTrainer(frontend, ProblemExtras.from_problem(problem), cfg.backend, cfg.learning,
                             out_dir=learning_dir, groundtruth=gt_poses,
                             ate_alignment=ate_alignment or cfg.eval.ate_alignment)


def _after_learning(frontend, problem, cfg: Config, notes: list[str]):
    """(PVGOProblem, PVGOResult) of the adapted networks on the same cached inputs (the same
    sanitize + assembly as the first pass and every learning solve)."""
    import torch

    from islam_gtsam.learning.measurements import ProblemExtras, to_problem

    with torch.no_grad():
        meas = frontend.forward(frozenset())
    # a front-end without bias Jacobians keeps the first pass's (ProblemExtras.bias_jac)
    problem_after = to_problem(meas, ProblemExtras.from_problem(problem), cfg.backend.use_covariances)
    return problem_after, _solve(problem_after, cfg, notes)


def _evaluate(ctx: _Ctx, gt, t_ns: np.ndarray, trajectories: dict[str, np.ndarray], out_dir: Path | None,
              stage: str, alignment: str | None = None) -> dict[str, Any] | None:
    """The evaluation report of the estimates, or None without ground truth.

    An estimate the configured alignment cannot handle (an untrained VO standing still is
    degenerate for Umeyama) makes the whole table unaligned, noted: every estimate starts at the
    first ground-truth pose, so unaligned ATE still compares them like with like.
    """
    if gt is None:
        return None
    from islam_gtsam.evaluation.report import evaluate_with_config

    t0 = time.perf_counter()
    ctx.progress("eval", 0, 1)
    estimates = {name: (t_ns, T) for name, T in trajectories.items()}
    eval_cfg = dataclasses.replace(ctx.cfg.eval, ate_alignment=alignment or ctx.cfg.eval.ate_alignment)
    try:
        report = evaluate_with_config(gt, estimates, eval_cfg, out_dir)
    except IslamError as exc:
        if eval_cfg.ate_alignment == "none":
            raise
        ctx.note(f"evaluation with {eval_cfg.ate_alignment} alignment failed ({exc}); ATE figures are unaligned")
        report = evaluate_with_config(gt, estimates, dataclasses.replace(eval_cfg, ate_alignment="none"), out_dir)
    ctx.progress("eval", 1, 1)
    ctx.timed(stage, len(t_ns), t0)
    return report


def _ate_rmse(report: dict[str, Any] | None) -> dict[str, float]:
    if not report:
        return {}
    return {name: float(m["ate_m"]["rmse"]) for name, m in report["estimates"].items()}


def _system_fps(timings: dict[str, StageTiming], num_frames: int) -> float:
    seconds = sum(timings[s].seconds for s in ("read", "vo", "imu", "loops", "backend") if s in timings)
    return num_frames / seconds if seconds > 0 else float("inf")


# ---------------------------------------------------------------------------------------------- models
def _shipped_checkpoint(kind: str) -> Path | None:
    """islam_gtsam/checkpoints/<kind>.pt, else the only *.pt there whose header says `kind`."""
    named = SHIPPED_CHECKPOINTS / f"{kind}.pt"
    if named.is_file():
        return named
    if not SHIPPED_CHECKPOINTS.is_dir():
        return None
    from islam_gtsam.learning.checkpoint import load_checkpoint

    matches = []
    for path in sorted(SHIPPED_CHECKPOINTS.glob("*.pt")):
        try:
            if load_checkpoint(path).get("kind") == kind:
                matches.append(path)
        except IslamError:
            log.warning("ignoring the unreadable shipped checkpoint %s", path)
    if len(matches) > 1:
        log.warning("several shipped %s checkpoints (%s); using %s", kind, ", ".join(p.name for p in matches),
                    matches[0].name)
    return matches[0] if matches else None


def _load_model(kind: str, configured: str, factory: Callable[[dict[str, Any]], Any]) -> tuple[Any, str]:
    """(module, source): the configured checkpoint, the shipped one, or an untrained model (warned)."""
    from islam_gtsam.learning.checkpoint import load_checkpoint

    path = Path(configured) if configured else _shipped_checkpoint(kind)
    if path is None:
        log.warning("no %s checkpoint given or shipped (islam_gtsam/checkpoints/%s.pt): using an untrained model",
                    kind, kind)
        return factory({}), "untrained (no checkpoint)"
    payload = load_checkpoint(path, kind)
    try:
        module = factory(dict(payload.get("model_config") or {}))
        module.load_state_dict(payload["state_dict"], strict=True)
    except (TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise IslamError(f"checkpoint {path} does not fit the {kind} model ({first}); "
                         "was it made with another version?") from None
    log.info("%s: weights from %s", kind, path)
    return module, str(path)


def _load_models(cfg: Config, sequence, notes: list[str]) -> _Models:
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet

    posenet, posenet_src = _load_model("posenet", cfg.frontend.pose_checkpoint, lambda c: PoseNet(**_posenet_kwargs(c)))
    if cfg.frontend.pose_refine_iterations >= 0:
        posenet.refine_iterations = int(cfg.frontend.pose_refine_iterations)
    denoiser_src = "none (no IMU)"
    denoiser = None
    if sequence.imu is not None:
        prior = _denoiser_prior(cfg)
        denoiser, denoiser_src = _load_model("imu_denoiser", cfg.frontend.denoiser_checkpoint,
                                             lambda c: ImuDenoiser(**{**prior, **c}))
    for name, src in (("pose network", posenet_src), ("IMU denoiser", denoiser_src)):
        if src.startswith("untrained"):
            notes.append(f"{name}: untrained (no checkpoint shipped or given): its output is the model's prior")
    return _Models(posenet, denoiser, posenet_src, denoiser_src)


def _posenet_kwargs(model_config: dict[str, Any]) -> dict[str, Any]:
    kwargs = dict(model_config)
    if "channels" in kwargs:
        kwargs["channels"] = tuple(kwargs["channels"])
    return kwargs


def _denoiser_prior(cfg: Config) -> dict[str, float]:
    """Prior noise PSDs of an untrained denoiser: the configured datasheet densities, squared."""
    return {"gyro_psd": cfg.frontend.gyro_noise_density ** 2, "acc_psd": cfg.frontend.accel_noise_density ** 2}


def _save_model(out_dir: Path, kind: str, module, source: str, learning: dict[str, Any]) -> Path:
    from islam_gtsam.learning.checkpoint import save_checkpoint

    path = out_dir / CHECKPOINT_DIR / f"{kind}.pt"
    meta = {"source": source, "imperative_iterations": int(learning.get("iterations", 0)), **provenance()}
    model_config = dict(getattr(module, "config", {}))
    if "refine_iterations" in model_config:  # what this run used (frontend.pose_refine_iterations)
        model_config["refine_iterations"] = int(module.refine_iterations)
    return save_checkpoint(path, kind, module.state_dict(), model_config, meta)


# ---------------------------------------------------------------------------------------------- outputs
def _write_trajectories(out_dir: Path, t_ns: np.ndarray, trajectories: dict[str, np.ndarray], state: _RunState,
                        suffix: str) -> dict[str, str]:
    from islam_gtsam.data.trajectory_io import write_tum

    files = {}
    for name, T in trajectories.items():
        path = out_dir / TRAJECTORY_FILES[name].replace(".tum", f"{suffix}.tum")
        write_tum(path, np.asarray(t_ns, dtype=np.int64), T)
        files[f"trajectory_{name}"] = str(path)
        state.add_file(f"trajectory_{name}{suffix}", path)
    return files


def _metrics_json(report, report_before, backend_summary, speed, fps_system, learning, sequence, notes) -> dict:
    out: dict[str, Any] = dict(report) if report else {"estimates": {}, "note": "no ground truth: nothing evaluated"}
    out.pop("files", None)
    out["ate_rmse_m"] = _ate_rmse(report)
    out["ate_rmse_before_learning_m"] = _ate_rmse(report_before)
    out["sequence"] = {"name": sequence.name, "format": sequence.format, "root": sequence.root,
                       "num_frames": len(sequence), "duration_s": sequence.duration_s}
    out["backend"] = backend_summary
    out["learning"] = learning
    out["speed"] = {"stages": speed, "system_fps": fps_system}
    out["notes"] = list(notes)
    out["provenance"] = provenance()
    return out


def format_table(ate_before_m: dict[str, float], ate_after_m: dict[str, float]) -> str:
    """Markdown before/after table of the ATE RMSE of each estimate."""
    lines = ["| estimate | ATE before [m] | ATE after [m] | change |", "|---|---:|---:|---:|"]
    for name in ESTIMATES:
        if name not in ate_after_m:
            continue
        before, after = ate_before_m.get(name, float("nan")), ate_after_m[name]
        change = f"{100.0 * (after - before) / before:+.1f} %" if before > 0 else "-"
        lines.append(f"| {name} | {before:.4f} | {after:.4f} | {change} |")
    return "\n".join(lines)


def format_report(result: RunResult, cfg: Config, models: _Models) -> str:
    """report.md: what ran, the before/after table, frames/s of each stage, provenance."""
    prov = provenance()
    lines = [f"# islam-gtsam run: {result.sequence_name}", "",
             f"- sequence: `{result.sequence_name}` ({result.sequence_format}), {result.num_frames} frames",
             f"- preset: `{cfg.preset}`; backend {cfg.backend.backend} / solver {cfg.backend.solver}; "
             f"imperative iterations: {result.learning.get('iterations', 0)} ({result.learning.get('status', '')})",
             f"- pose network: {models.posenet_source}; IMU denoiser: {models.denoiser_source}",
             f"- package {prov['package_version']}, git {prov['git_revision']}", ""]
    lines += [f"## Accuracy (ATE RMSE, {result.ate_alignment} alignment)", ""]
    if result.ate_m:
        lines += [format_table(result.ate_before_m, result.ate_m), ""]
    else:
        lines += ["No ground truth: nothing evaluated.", ""]
    if result.backend:
        b = result.backend
        lines += [f"Back-end `{b['solver']}`: cost {b['cost_initial']:.4g} -> {b['cost']:.4g} in "
                  f"{b['iterations']} iterations, converged: {b['converged']}.", ""]
    lines += ["## Speed", "", "| stage | frames | seconds | frames/s |", "|---|---:|---:|---:|"]
    for name, t in result.timings.items():
        lines.append(f"| {name} | {t.frames} | {t.seconds:.3f} | {t.fps:.1f} |")
    lines += [f"| **system** (read + vo + imu + backend) | {result.num_frames} | "
              f"{result.num_frames / result.fps_system:.3f} | {result.fps_system:.1f} |", "",
              "Timings are wall-clock on this machine (torch threads: %d); shared machines make them noisy. "
              "The learning row counts frames x imperative iterations; 'vo:' rows are parts of the vo stage."
              % _torch_threads(), ""]
    if result.learning.get("files"):
        lines += ["## Imperative learning", "",
                  f"{result.learning['iterations']} iterations ({result.learning.get('resumed_from', 0)} resumed); "
                  f"U {_fmt(result.learning.get('U_first'))} -> {_fmt(result.learning.get('U_last'))} (first and last iteration); "
                  f"per-iteration figures in `{LEARNING_DIR}/metrics.csv`, curves in `{LEARNING_DIR}/learning.png`.", ""]
    if result.loops is not None:
        from islam_gtsam.evaluation.report import format_loop_section

        lines += format_loop_section(result.loops, LOOPS_FILE)
    if result.notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in result.notes] + [""]
    return "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def default_preset(sequence_path: str | Path) -> str:
    """The preset matching a sequence folder: synthetic (islam-gtsam synth), euroc, kitti or tartanair."""
    from islam_gtsam.data.detect import detect_format

    fmt = detect_format(sequence_path)
    preset = _preset_of_format(sequence_path, fmt)
    log.info("%s: %s layout, preset '%s' (give --config to choose another)", sequence_path, fmt, preset)
    return preset


def _preset_of_format(sequence_path: str | Path, fmt: str) -> str:
    import json

    if fmt == "euroc":
        meta = Path(sequence_path) / "metadata.json"
        try:
            generator = json.loads(meta.read_text()).get("generator", "") if meta.is_file() else ""
        except (OSError, ValueError):
            generator = ""
        return "synthetic" if generator == "islam-gtsam synth" else "euroc"
    return {"kitti": "kitti", "kitti_raw": "kitti", "tartanair": "tartanair"}[fmt]


__all__ = ["run_sequence", "RunResult", "StageTiming", "ProgressCallback", "build_problem", "chain_motions",
           "learning_setup", "LearningSetup", "make_trainer",
           "imu_dead_reckoning", "gravity_aligned_rotation", "default_preset", "format_table", "format_report", "STAGES"]
