"""`islam-gtsam run --online`: the streaming system, one iSAM2 update per frame.

Frame by frame: read (prefetched in a thread), flow + stereo of the pair (k-1, k) (StereoVO.pair_inputs)
and the pose network's regression (with frontend.vo.threads > 1 in a worker thread, beside the rest of the
pair before), the pose net's epipolar refinement + the scale fit (batch of one), the IMU front-end over the pair's samples (the streaming denoiser,
frontend.imu.StreamingDenoiser: each window of the log evaluated once; the pair's preintegration alone),
the pair's measurements sanitized exactly as the batch run does (learning.measurements.to_problem), then one update of the native iSAM2 (backend/native.py:
GTSAM's own factors, no Python in the solver). The current pose of frame k is known when its
update returns (`OnlineFrame`, handed to an optional callback, e.g. the viewer).

After the last frame the iSAM2 estimate settles (NativeIsam2.finish) and the run writes what the
batch run writes (config.yaml, run.json, vo/imu/pvgo TUM trajectories, metrics.json, report.md,
evaluation), plus `pvgo_causal.tum` (each frame's pose as it was known right after its own update)
and `online_latency.json` (per-frame latency by part; median, p99, max; real-time factor).

What the batch run does that this one does not (stated in the report's notes):
- imperative learning (it needs the whole sequence's converged graph): learning.iterations is ignored;
- loop closure: loop.enabled is ignored (the loop stage trains its vocabulary on the sequence);
- the IMU denoiser's bias filter is causal (the batch run smooths over the whole log) and the window
  still being recorded gets the last complete window's bias (StreamingDenoiser's doc).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from islam_gtsam.config import Config
from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import write_json_atomic

log = logging.getLogger(__name__)

CAUSAL_FILE = "pvgo_causal.tum"
LATENCY_FILE = "online_latency.json"


@dataclass
class OnlineFrame:
    """What is known right after frame k's update.

    Attributes: k; t_ns; T_world_body [4, 4] (iSAM2's current estimate); T_vo [4, 4] the pair's VO
    motion (identity at k = 0); left image (uint8, as read); inputs: the pair's PairInputs (flow,
    disparity, depth on the 1/4 grid) or None at k = 0; latency_s of the frame.
    """

    k: int
    t_ns: int
    T_world_body: np.ndarray
    T_vo: np.ndarray
    left: np.ndarray
    inputs: object
    latency_s: float


def imu_pair(frontend, imu, t_prev_ns: int, t_now_ns: int, stream=None):
    """ImuMeasurements of one camera interval [t_prev, t_now] of the IMU log `imu` (the run's imu_window):
    the samples that reach into the interval (the one held at t_prev, two before it for the integrator's
    neighbours, one after t_now), corrected by the streaming denoiser `stream` (frontend.imu.StreamingDenoiser:
    each window of the log evaluated once, when complete; None without a denoiser: raw samples, the
    datasheet PSDs), then preintegrated alone (frontend.preintegration: the same numbers as that interval of
    a batch preintegration, tests/frontend/test_preintegration_fast.py)."""
    from islam_gtsam.data.sequence import ImuSamples
    from islam_gtsam.frontend.imu import ImuMeasurements
    from islam_gtsam.frontend.preintegration import preintegrate

    t_cam = np.array([t_prev_ns, t_now_ns], dtype=np.int64)
    i0 = max(int(np.searchsorted(imu.t_ns, t_prev_ns, side="right")) - 3, 0)
    i1 = min(int(np.searchsorted(imu.t_ns, t_now_ns, side="left")) + 2, len(imu))
    samples = ImuSamples(imu.t_ns[i0:i1], imu.gyro_rad_s[i0:i1], imu.accel_m_s2[i0:i1])
    if stream is not None:
        gyro, acc, psd = stream.corrected(i0, i1)
        gyro_psd, acc_psd = psd[:, :3], psd[:, 3:]
    else:
        if frontend.denoiser is not None:
            raise IslamError("imu_pair: a front-end with a denoiser needs its StreamingDenoiser")
        gyro, acc = frontend.raw_tensors(samples)
        gyro_psd, acc_psd = frontend.gyro_psd, frontend.acc_psd
    pre = preintegrate(
        samples.t_ns,
        gyro,
        acc,
        t_cam,
        None,
        None,
        gyro_psd,
        acc_psd,
        scheme=frontend.scheme,
        max_gap_s=frontend.max_gap_s,
    )
    valid = pre.valid & frontend._plausible(pre) & frontend._samples_ok(samples, t_cam)
    return ImuMeasurements(pre.dt_s, pre.dR, pre.dp, pre.dv, pre.cov, valid, pre.bias_jac)


def _regress(vo, inputs):
    """The pose network's regression of a pair (the first half of StereoVO.forward): (intrinsics layer,
    omega [1, 3], t_unit [1, 3]) on the network's device."""
    from islam_gtsam.frontend.posenet import intrinsics_layer

    _, _, h, w = inputs.flow.shape
    dev = next((p.device for p in vo.posenet.parameters()), inputs.flow.device)
    flow, intr = inputs.flow.to(dev), intrinsics_layer(inputs.K, h, w).to(dev)
    return (flow, intr, *vo.posenet.regress(flow, intr))


def _refine_and_scale(vo, inputs, regressed, dt_s: np.ndarray):
    """The rest of StereoVO.forward on a regressed pair: the epipolar refinement and the scale fit, the
    same numbers as vo._network(inputs, dt_s) (tests/test_online.py)."""
    import torch

    flow, intr, omega, t_unit = regressed
    with vo.timer("pose net"):
        omega, t_unit = vo.posenet.refine(flow, intr, omega, t_unit)
        omega, t_unit = omega.to(inputs.flow.device), t_unit.to(inputs.flow.device)
    with vo.timer("scale"):
        return vo._scaled_motion(inputs, omega, t_unit, torch.as_tensor(dt_s))


class _Deferred:
    """A job run when its result is asked for (the sequential online run's stand-in for a Future)."""

    def __init__(self, fn):
        self._fn = fn

    def result(self):
        return self._fn()


def _latency_summary(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"median_ms": None, "p99_ms": None, "max_ms": None, "mean_ms": None}
    return {
        "median_ms": 1e3 * float(np.median(x)),
        "p99_ms": 1e3 * float(np.percentile(x, 99)),
        "max_ms": 1e3 * float(x.max()),
        "mean_ms": 1e3 * float(x.mean()),
    }


class _PairProblem:
    """The sequence's PVGOProblem, allocated for all N frames and filled pair by pair."""

    def __init__(self, N: int, t_ns: np.ndarray, gravity: np.ndarray, T0: np.ndarray, v0, cfg: Config):
        from islam_gtsam.backend.problem import PVGOProblem

        K = N - 1
        R_dr = np.zeros((N, 3, 3))
        R_dr[0] = np.asarray(T0, dtype=np.float64)[:3, :3]
        self.problem = PVGOProblem(
            dt_s=np.diff(np.asarray(t_ns, dtype=np.int64)).astype(np.float64) * 1e-9,
            T_vo=np.tile(np.eye(4), (K, 1, 1)),
            dR_imu=np.tile(np.eye(3), (K, 1, 1)),
            dp_imu=np.zeros((K, 3)),
            dv_imu=np.zeros((K, 3)),
            gravity_world=np.asarray(gravity, dtype=np.float64),
            T_world_body0=np.asarray(T0, dtype=np.float64),
            v_world0=None if v0 is None else np.asarray(v0, float),
            R_world_body_dr=R_dr,
            cov_imu=np.tile(np.eye(9), (K, 1, 1)) if cfg.backend.use_covariances else None,
            vo_valid=np.ones(K, dtype=bool),
            imu_valid=np.ones(K, dtype=bool),
            bias_jac=np.zeros((K, 9, 6)) if cfg.backend.imu_bias == "estimate" else None,
        )

    def fill(self, k: int, pair) -> None:
        """Row k (pair k -> k+1) from a one-pair problem `pair` (pipeline.build_problem)."""
        p = self.problem
        p.dt_s[k] = pair.dt_s[0]
        p.T_vo[k], p.vo_valid[k] = pair.T_vo[0], pair.vo_valid[0]
        p.dR_imu[k], p.dp_imu[k], p.dv_imu[k] = pair.dR_imu[0], pair.dp_imu[0], pair.dv_imu[0]
        p.imu_valid[k] = True if pair.imu_valid is None else bool(pair.imu_valid[0])
        p.R_world_body_dr[k + 1] = p.R_world_body_dr[k] @ pair.dR_imu[0]  # as to_problem chains it
        if p.cov_imu is not None:
            if pair.cov_imu is None:
                raise IslamError("backend.use_covariances needs the IMU front-end's covariances")
            p.cov_imu[k] = pair.cov_imu[0]
        if p.bias_jac is not None:
            if pair.bias_jac is None:
                raise IslamError(
                    "backend.imu_bias 'estimate' needs the preintegration's bias Jacobians; set backend.imu_bias none"
                )
            p.bias_jac[k] = pair.bias_jac[0]


def run_online(
    sequence_path: str | Path,
    cfg: Config,
    out_dir: str | Path,
    progress=None,
    on_frame: Callable[[OnlineFrame], None] | None = None,
    rrd_path: str | Path | None = None,
    spawn_viewer: bool = False,
    overwrite: bool = False,
):
    """Stream a sequence through the front-end and iSAM2, one update per frame (module doc).

    on_frame: called with each OnlineFrame right after its update. rrd_path / spawn_viewer: record the
    run with the rerun viewer (islam_gtsam/viewer.py) into that file / also show it live where a
    display is (spawn_viewer without rrd_path records into the run folder, viewer.rrd); its cost is
    the 'callback' part of the per-frame latency.
    Returns the pipeline's RunResult (backend summary with the online latencies)."""
    import torch

    from islam_gtsam import pipeline as P
    from islam_gtsam import run_state as RS
    from islam_gtsam.backend.native import NativeIsam2, native_unsupported
    from islam_gtsam.config import validate, write_config
    from islam_gtsam.frontend.imu import build_imu_frontend
    from islam_gtsam.frontend.vo import VOMeasurements

    sequence_path, out_dir = Path(sequence_path), Path(out_dir)
    if not cfg.backend.enabled or cfg.backend.backend != "gtsam":
        raise IslamError("run --online needs the GTSAM back-end (backend.enabled true, backend.backend gtsam)")
    cfg = dataclasses.replace(cfg, backend=dataclasses.replace(cfg.backend, solver="isam2"))
    why = native_unsupported(cfg.backend)
    if why is not None:
        raise IslamError(f"run --online runs the native iSAM2, which is not available: {why}")
    progress = progress or P._no_progress
    validate(cfg)
    fingerprint = RS.run_fingerprint(sequence_path, cfg)
    folder = RS.prepare_run_folder(out_dir, fingerprint, cfg, overwrite=overwrite)
    extra = [CAUSAL_FILE, LATENCY_FILE] + (["viewer.rrd"] if spawn_viewer and rrd_path is None else [])
    RS.claim_outputs(out_dir, extra)
    state = RS.RunState(out_dir, sequence_path, cfg, {"fingerprint": fingerprint, "mode": "online"})
    ctx = P._Ctx(cfg, out_dir, state, progress)
    ctx.notes.extend(folder.notes)
    try:
        torch.manual_seed(cfg.seed)
        state.add_file("config", write_config(cfg, out_dir))
        sequence, T0, v0, models = P._read_stage(ctx, sequence_path)
        if sequence.imu is None:
            raise IslamError(f"{sequence_path}: run --online needs an IMU log (the PVGO fuses VO and IMU)")
        if cfg.learning.iterations > 0:
            ctx.note("online: imperative learning is not run (batch mode only); learning.iterations ignored")
        if cfg.loop.enabled:
            ctx.note("online: loop closure is not run online yet; loop.enabled ignored")
        viewer = None
        if rrd_path is not None or spawn_viewer:
            from islam_gtsam.viewer import RerunViewer

            gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
            rrd = Path(rrd_path) if rrd_path is not None else out_dir / "viewer.rrd"
            viewer = RerunViewer(
                rrd,
                spawn=spawn_viewer,
                groundtruth=None if gt is None else gt.T_world_body,
                T_body_cam0=sequence.T_body_cam0,
            )
            viewer.set_vo_origin(T0)
            user = on_frame

            def on_frame(frame, _user=user, _viewer=viewer):
                _viewer.on_frame(frame)
                if _user is not None:
                    _user(frame)

        try:
            result = _stream(
                ctx, sequence, models, T0, v0, on_frame, P, NativeIsam2, build_imu_frontend, VOMeasurements
            )
        finally:
            if viewer is not None:
                viewer.close()
        if viewer is not None:
            state.add_file("viewer_recording", Path(viewer.rrd_path))
    except KeyboardInterrupt:
        state.finish("interrupted")
        raise
    except BaseException as exc:
        state.finish("failed", error=f"{type(exc).__name__}: {exc}")
        raise
    state.finish("complete", ate_m=result.ate_m, fps_system=result.fps_system)
    return result


def _stream(ctx, sequence, models, T0, v0, on_frame, P, NativeIsam2, build_imu_frontend, VOMeasurements):
    import torch

    from islam_gtsam import run_state as RS
    from islam_gtsam.data.trajectory_io import write_tum
    from islam_gtsam.frontend.imu import imu_window
    from islam_gtsam.frontend.vo import build_vo

    cfg, N = ctx.cfg, len(sequence)
    t_ns = np.asarray(sequence.t_ns, dtype=np.int64)
    dt_all = np.diff(t_ns).astype(np.float64) * 1e-9
    ctx.state.stage("online")
    vo = build_vo(cfg, sequence, models.posenet)
    vo.posenet.eval()
    imu = imu_window(sequence)
    if len(imu) < 2 or imu.t_ns[0] > t_ns[0] or imu.t_ns[-1] < t_ns[-1]:
        raise IslamError(f"{sequence.root}: the IMU log does not cover the selected frames; check the IMU file")
    imu_frontend = build_imu_frontend(cfg, models.denoiser)
    pp = _PairProblem(N, t_ns, sequence.gravity_world, T0, v0, cfg)
    isam = NativeIsam2(pp.problem, cfg.backend)
    stream = None
    if imu_frontend.denoiser is not None:
        from islam_gtsam.frontend.imu import StreamingDenoiser

        stream = StreamingDenoiser(imu_frontend, imu, need_psd=cfg.backend.use_covariances)
    # frame: from its read to its pose (in a replay faster than the pipeline clears frames this includes
    # waiting behind the frame before); service: its own work, inputs + the rest (what a frame waits for
    # when frames arrive no faster than the pipeline clears them, e.g. a 20 Hz camera on a fast machine)
    names = ("read", "inputs", "vo", "imu", "backend", "callback", "frame", "service")
    parts = {name: np.zeros(N) for name in names}
    causal = np.empty((N, 4, 4))
    # frontend.vo.threads > 1: the flow, disparity and pose-net regression of pair k -> k+1 run in a worker
    # thread (one after the other: two busy threads on two cores) while this thread runs the refinement,
    # scale, IMU and back-end of pair k - 1 -> k, as the batch run overlaps batches; 1: all in this thread
    pipelined = vo.threads > 1
    vo.threads = 1
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="online-inputs") if pipelined else None

    def inputs_job(prev_left, left, prev_right):
        t = time.perf_counter()
        with torch.inference_mode():
            inputs = vo.pair_inputs(prev_left, left, prev_right)
            regressed = _regress(vo, inputs)
        return (inputs, regressed), time.perf_counter() - t

    t_start = time.perf_counter()
    frames = ((left, right) for _, left, right in sequence.frames(prefetch=2, last_right=False))
    arrived = np.zeros(N)  # when frame k was read: its latency runs from there

    def read(k):
        t = time.perf_counter()
        frame = next(frames)
        arrived[k] = time.perf_counter()
        parts["read"][k] = arrived[k] - t
        return frame

    def start(k, prev):
        """Begin pair k - 1 -> k: read frame k and compute the pair's inputs; result() gives (frame k,
        (inputs, regression), seconds). Pipelined: read now, inputs in the worker; else both when asked."""
        if pool is None:
            return _Deferred(lambda: (lambda f: (f, *inputs_job(prev[0], f[0], prev[1])))(read(k)))
        frame = read(k)
        return pool.submit(lambda: (frame, *inputs_job(prev[0], frame[0], prev[1])))

    ctx.progress("online", 0, N)
    try:
        with torch.inference_mode():
            cur = read(0)
            T, _ = isam.add_frame(0)
            t4 = t1 = time.perf_counter()
            pending = start(1, cur) if N > 1 else None
            for k in range(N):
                inputs, T_vo = None, np.eye(4)
                if k > 0:
                    cur, (inputs, regressed), parts["inputs"][k] = pending.result()
                    if k + 1 < N:  # the next pair's flow, disparity and regression beside this pair's rest
                        pending = start(k + 1, cur)
                    t1 = time.perf_counter()
                    out = _refine_and_scale(vo, inputs, regressed, dt_all[k - 1 : k])
                    valid = out.valid.numpy().astype(bool)
                    T_vo = out.T_body.double().numpy()
                    T_vo[~valid] = np.eye(4)  # as the batch run: never pass an unusable motion on
                    vo_meas = VOMeasurements(
                        dt_all[k - 1 : k],
                        T_vo,
                        valid,
                        out.scale.double().numpy(),
                        out.num_pixels.numpy(),
                        out.rms_px.double().numpy(),
                    )
                    T_vo = T_vo[0]
                    t2 = time.perf_counter()
                    if stream is not None:
                        stream.add_vo(int(t_ns[k - 1]), int(t_ns[k]), T_vo, bool(valid[0]))
                    imu_meas = imu_pair(imu_frontend, imu, int(t_ns[k - 1]), int(t_ns[k]), stream)
                    pair = P.build_problem(
                        vo_meas, imu_meas, sequence.gravity_world, T0, v0, cfg.backend.use_covariances
                    )
                    pp.fill(k - 1, pair)
                    t3 = time.perf_counter()
                    T, _ = isam.add_frame(k)
                    t4 = time.perf_counter()
                    parts["vo"][k], parts["imu"][k], parts["backend"][k] = t2 - t1, t3 - t2, t4 - t3
                causal[k] = T
                if on_frame is not None:
                    on_frame(OnlineFrame(k, int(t_ns[k]), T, T_vo, cur[0], inputs, t4 - arrived[k]))
                t5 = time.perf_counter()
                parts["callback"][k] = t5 - t4
                parts["frame"][k] = t5 - arrived[k]
                parts["service"][k] = parts["inputs"][k] + (t5 - t1 if k > 0 else t5 - arrived[k])
                ctx.progress("online", k + 1, N)
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
        vo.close()
    stream_s = time.perf_counter() - t_start
    t = time.perf_counter()
    estimate, info = isam.finish()
    finish_s = time.perf_counter() - t
    from islam_gtsam.backend.native import make_result

    problem = pp.problem
    solved = make_result(
        problem,
        isam.graph,
        isam.index,
        estimate,
        2.0 * isam.graph.error(isam.initial),
        N,
        info.pop("converged"),
        t_start,
        "isam2",
        info,
    )
    if not solved.converged:
        ctx.note(f"back-end (online iSAM2) did not converge ({solved.info.get('reason')})")
    if not problem.vo_valid.all():
        ctx.notes.append(
            f"VO: {int((~problem.vo_valid).sum())} of {N - 1} frame pairs flagged unusable "
            "(IMU-only edges in the graph)"
        )
    for stage in ("read", "inputs", "vo", "imu", "backend"):
        ctx.timings[stage] = RS.StageTiming(float(parts[stage].sum()), N if stage in ("read", "backend") else N - 1)
    ctx.timings["backend"] = RS.StageTiming(float(parts["backend"].sum()) + finish_s, N)
    duration_s = float((t_ns[-1] - t_ns[0]) * 1e-9)
    lat = {name: _latency_summary(parts[name][1:]) for name in parts}  # frame 0 has no pair
    online = {
        "frames": N,
        "stream_s": stream_s,
        "finish_s": finish_s,
        "duration_s": duration_s,
        "fps": N / stream_s,
        "real_time_factor": duration_s / stream_s if stream_s > 0 else float("inf"),
        "latency": lat,
        "isam2_update": _latency_summary(np.asarray(isam.update_s)[1:]),
        "factor_build": _latency_summary(np.asarray(isam.build_s)[1:]),
        "recoveries": len(isam.recoveries),
    }
    write_json_atomic(
        ctx.out_dir / LATENCY_FILE, {**online, "per_frame_s": {name: parts[name].tolist() for name in parts}}
    )
    ctx.state.add_file("online_latency", ctx.out_dir / LATENCY_FILE)
    write_tum(ctx.out_dir / CAUSAL_FILE, t_ns, causal)
    ctx.state.add_file("trajectory_PVGO_causal", ctx.out_dir / CAUSAL_FILE)

    est = P._Estimates({"VO": P.chain_motions(T0, problem.T_vo)}, problem.vo_valid.copy(), problem=problem)
    est.trajectories["IMU"] = P.imu_dead_reckoning(problem, cfg)
    est.trajectories["PVGO"] = solved.T_world_body
    est.backend = {**solved.summary(), "online": online}
    files = RS.write_trajectories(ctx.out_dir, t_ns, est.trajectories, ctx.state, suffix="")
    files["trajectory_PVGO_causal"] = str(ctx.out_dir / CAUSAL_FILE)
    gt = P._frame_groundtruth(ctx, sequence)
    ctx.state.stage("eval")
    report = P._evaluate(ctx, gt, t_ns, est.trajectories, ctx.out_dir, "eval")
    learning = {"iterations": 0, "status": "not run online"}
    result = P._finish(ctx, sequence, models, est, learning, report, report, files)
    result.backend = est.backend
    return result


def format_online(result) -> str:
    """The per-frame latency lines the CLI prints after an online run."""
    o = (result.backend or {}).get("online")
    if not o:
        return ""
    f, u = o["latency"]["frame"], o["isam2_update"]
    s = o["latency"].get("service") or f
    return (
        f"online: {o['frames']} frames in {o['stream_s']:.1f} s ({o['fps']:.1f} frames/s, real-time factor "
        f"{o['real_time_factor']:.2f}); frame latency median {f['median_ms']:.1f} ms, p99 {f['p99_ms']:.1f} ms, "
        f"max {f['max_ms']:.1f} ms (its own work: median {s['median_ms']:.1f}, p99 {s['p99_ms']:.1f} ms); iSAM2 update median {u['median_ms']:.2f} ms, p99 {u['p99_ms']:.2f} ms, "
        f"max {u['max_ms']:.1f} ms; final settle {o['finish_s']:.2f} s"
    )
