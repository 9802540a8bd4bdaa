"""Stages read, vo, imu and backend (with the loop stage between the last two): the first pass over a
sequence, shared by `pipeline.run_sequence`, `pipeline.learning_setup` and online.py.

`estimate` runs them in order; `build_problem` is the one assembly of the first pass's PVGO problem
from the front-end's measurements (through learning.measurements.to_problem, as every learning solve);
`solve` is the one place every solve of a run goes through (benchmarks/imu_bias.py and
fusion_capture.py wrap it).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from islam_gtsam.backend import graph, solvers
from islam_gtsam.config import Config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.cached import learning_input_cache
from islam_gtsam.frontend.imu import build_imu_frontend, first_state, imu_window
from islam_gtsam.frontend.measurements import Measurements
from islam_gtsam.frontend.vo import build_vo
from islam_gtsam.geometry.lie import compose_chain
from islam_gtsam.learning.checkpoint import Models, load_models
from islam_gtsam.learning.measurements import ProblemExtras, to_problem
from islam_gtsam.loop.detector import start_proposals
from islam_gtsam.run_state import INPUT_CACHE_DIR, StageTiming
from islam_gtsam.stages.context import VO_BATCH, Estimates, RunContext
from islam_gtsam.stages.loops import loop_stage, loops_after_solve

log = logging.getLogger(__name__)


def read_stage(ctx: RunContext, sequence_path: Path):
    """(sequence, T_world_body0 [4, 4], v_world0 [3] or None, models)."""
    t0 = time.perf_counter()
    ctx.progress("read", 0, 1)
    sequence = open_checked(sequence_path, ctx.cfg)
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


def open_checked(sequence_path: Path, cfg: Config):
    """The sequence of cfg.data, lazily read; refused when fewer than 2 frames are selected or the IMU
    log does not cover the frames (before the VO runs)."""
    sequence = open_sequence(sequence_path, cfg.data)
    if len(sequence) < 2:
        raise IslamError(
            f"{sequence_path}: {len(sequence)} frame(s) selected; the pipeline needs at least 2 "
            "(check data.start_frame / data.max_frames)"
        )
    if sequence.imu is not None:
        imu_window(sequence)  # before the VO runs: an IMU log that does not cover the frames fails here
    return sequence


def estimate(
    ctx: RunContext, sequence, models: Models, T0: np.ndarray, v0: np.ndarray | None, keep_inputs: bool
) -> Estimates:
    """Stages vo, imu, (loops,) backend: the VO, IMU and PVGO trajectories of the current models."""
    cfg = ctx.cfg
    loop_proposals = None
    if cfg.loop.enabled and cfg.loop.beside_vo and cfg.backend.enabled and sequence.imu is not None:
        loop_proposals = start_proposals(sequence, cfg.loop, seed=cfg.seed)  # place recognition beside the VO
    est, vo_meas = vo_stage(ctx, sequence, models, T0, keep_inputs)
    if sequence.imu is None:
        ctx.note("no IMU log: VO only (the IMU stage, the back-end and imperative learning are skipped)")
        return est
    imu_stage(ctx, sequence, models, est, vo_meas, T0, v0)
    if not cfg.backend.enabled:
        ctx.note("front-end only (backend.enabled false): the back-end and imperative learning are skipped")
        return est
    if cfg.loop.enabled:
        est.problem, est.loop_inputs = loop_stage(ctx, sequence, est.problem, loop_proposals, est.vo)
    backend_stage(ctx, len(sequence), est)
    return est


def vo_stage(ctx: RunContext, sequence, models: Models, T0: np.ndarray, keep_inputs: bool):
    """Stage vo: (Estimates with the VO trajectory, the VOMeasurements of the N - 1 frame pairs); with
    keep_inputs, the per-pair network inputs are cached for imperative learning (Estimates.vo_inputs)."""
    N, cfg = len(sequence), ctx.cfg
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
    return Estimates({"VO": chain_motions(T0, vo_meas.T_vo)}, vo_meas.vo_valid, vo=vo, vo_inputs=inputs), vo_meas


def imu_stage(
    ctx: RunContext, sequence, models: Models, est: Estimates, vo_meas, T0: np.ndarray, v0: np.ndarray | None
) -> None:
    """Stage imu: the IMU measurements, the first pass's problem and the IMU trajectory, into est."""
    cfg = ctx.cfg
    ctx.state.stage("imu")
    t0 = time.perf_counter()
    ctx.progress("imu", 0, 1)
    est.imu, est.imu_frontend, imu_meas = run_imu(cfg, sequence, models.denoiser, ctx.notes, vo_meas)
    ctx.progress("imu", 1, 1)
    ctx.timed("imu", len(sequence) - 1, t0)
    est.problem = build_problem(vo_meas, imu_meas, sequence.gravity_world, T0, v0, cfg.backend.use_covariances)
    est.trajectories["IMU"] = imu_dead_reckoning(est.problem, cfg)


def backend_stage(ctx: RunContext, num_frames: int, est: Estimates) -> None:
    """Stage backend: the PVGO solve of est.problem; the PVGO trajectory and the solve summary into est
    (and the problem without the loop edges the back-end switched off)."""
    ctx.state.stage("backend")
    t0 = time.perf_counter()
    ctx.progress("backend", 0, 1)
    solved = solve(est.problem, ctx.cfg, ctx.notes)
    ctx.progress("backend", 1, 1)
    ctx.timed("backend", num_frames, t0)
    if ctx.loops is not None:
        est.problem = loops_after_solve(ctx, est.problem, solved)
    est.trajectories["PVGO"] = solved.T_world_body
    est.backend = solved.summary()


def run_imu(cfg: Config, sequence, denoiser, notes: list[str], vo_meas=None):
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


def solve(problem, cfg: Config, notes: list[str]):
    """Every solve of a run goes through here (benchmarks/imu_bias.py and fusion_capture.py wrap it;
    the learning stage calls it through this module's attribute, so one wrapper sees every solve)."""
    # through the module attribute, so a test that wraps backend.solvers.solve sees every solve of a run
    result = solvers.solve(problem, cfg.backend, loop_cfg=cfg.loop if cfg.loop.enabled else None)
    if not result.converged:
        notes.append(
            f"back-end ({result.solver}) stopped without converging after {result.iterations} iterations "
            f"({result.info.get('reason', 'no reason given')})"
        )
        log.warning(notes[-1])
    return result
