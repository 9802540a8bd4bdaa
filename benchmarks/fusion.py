"""Fusion benchmark: does PVGO beat its parts on renders along real trajectories?

    .venv/bin/python benchmarks/fusion.py --quick [--jobs 2] [--out runs/fusion]
    .venv/bin/python benchmarks/fusion.py            # the full tier (hours on 2 cores)
    .venv/bin/python benchmarks/fusion.py --quick --workers 2             # 2 sequences at a time
    .venv/bin/python benchmarks/fusion.py --address ray://head:10001       # on a Ray cluster

Renders stereo-inertial sequences along every shared ground truth (cached under
$ISLAM_RENDERS, default /work/cache/renders, reused when complete and resumed when partial),
runs `islam-gtsam run --loops` on each with its preset's defaults (euroc for the EuRoC-like,
kitti for the KITTI-like renders), each in its own output folder (skipped when done), and prints
one row per sequence: VO / IMU / PVGO ATE, KITTI drift, loop edges accepted and wrong, bias error,
wall time and peak memory of the run, then the mean row. docs/fusion.md shows runs of it.

Each sequence (render, then run) is one task of a sweep (islam_gtsam/sweep.py, docs/scale.md):
`--workers N` runs N at a time (Ray when installed, else local processes), `--address` on a Ray
cluster; a finished sequence is skipped on a rerun, a task that dies is retried once. The table is
the same whatever runs the tasks.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

log = logging.getLogger("fusion")


REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere (after PYTHONPATH)
    sys.path.append(str(REPO))
DEFAULT_RENDERS = Path(os.environ.get("ISLAM_RENDERS", "/work/cache/renders"))

from islam_gtsam.sweep import add_sweep_arguments, sweep_options


def data_root() -> Path:
    return Path(os.environ.get("ISLAM_DATA", REPO.parent / "shared" / "data"))


# ---------------------------------------------------------------------------------------------
# where the flight begins


def flight_start_s(
    t_s: np.ndarray,
    positions_xyz: np.ndarray,
    speed_mps: float = 0.2,
    hold_s: float = 1.0,
    window_s: float = 0.2,
    step_s: float = 0.05,
) -> float:
    """First time (s since the first sample) from which the speed stays above `speed_mps` for `hold_s`.

    The speed is the central difference of the positions, resampled every `step_s`, over `window_s`:
    it ignores motion-capture jitter and the short shakes of an IMU initialization at rest.
    Returns 0.0 when the trajectory never rests that long (it starts in motion).

    Args:
        t_s: [N] increasing times (s).
        positions_xyz: [N, 3] positions (m).
    """
    t_s = np.asarray(t_s, float) - float(t_s[0])
    positions_xyz = np.asarray(positions_xyz, float)
    if t_s.shape[0] != positions_xyz.shape[0] or positions_xyz.shape[1:] != (3,):
        raise ValueError("t_s [N] and positions_xyz [N, 3] must match")
    grid = np.arange(0.0, t_s[-1], step_s)
    p = np.stack([np.interp(grid, t_s, positions_xyz[:, i]) for i in range(3)], axis=1)
    h = max(1, int(round(window_s / step_s / 2)))
    speed = np.zeros(len(grid))
    speed[h:-h] = np.linalg.norm(p[2 * h :] - p[: -2 * h], axis=1) / (2 * h * step_s)
    n = max(1, int(round(hold_s / step_s)))
    fast = speed > speed_mps
    run = np.convolve(fast.astype(int), np.ones(n, int), mode="valid")  # run[i] = fast samples in [i, i+n)
    hits = np.flatnonzero(run == n)
    return float(grid[hits[0]]) if hits.size else 0.0


def trajectory_flight_start_s(path: Path) -> float:
    from islam_gtsam.data.trajectory_io import read_trajectory

    tr = read_trajectory(path)
    return round(flight_start_s((tr.t_ns - tr.t_ns[0]) * 1e-9, tr.T_world_body[:, :3, 3]), 2)


# ---------------------------------------------------------------------------------------------
# the sequences


@dataclasses.dataclass(frozen=True)
class Spec:
    """One benchmark sequence: how to render it and which preset runs it."""

    name: str
    trajectory: Path
    preset: str  # euroc | kitti
    duration_s: float  # 0 = to the end of the file (or of the real IMU log)
    start: str | float = 0.0  # seconds from the file's first pose, or 'flight' (detected)
    real_imu: bool = False
    width: int = 640
    height: int = 448
    seed: int = 0

    def start_s(self) -> float:
        if self.start == "flight":
            return trajectory_flight_start_s(self.gt_file())
        return float(self.start)

    def gt_file(self) -> Path:
        t = self.trajectory
        return t / "mav0" / "gt0" / "data.csv" if t.is_dir() else t

    def synth_args(self) -> list[str]:
        args = [
            "--trajectory",
            str(self.trajectory),
            "--camera",
            self.preset,
            "--width",
            str(self.width),
            "--height",
            str(self.height),
            "--seed",
            str(self.seed),
            "--set",
            f"sim.start_s={self.start_s()}",
        ]
        if self.duration_s:
            args += ["--duration-s", str(self.duration_s)]
        if self.real_imu:
            args += ["--real-imu"]
        return args


def _euroc(name: str, gt: str, seconds: float, **kw) -> Spec:
    return Spec(name, data_root() / "euroc" / "groundtruth" / gt, "euroc", seconds, "flight", **kw)


def _kitti_span_s(seq: str, frames: int | None) -> float:
    """Seconds spanned by KITTI frames 0..frames (its times.txt where there is one, else 10 Hz)."""
    if frames is None:
        return 0.0
    times = data_root() / "kitti" / "poses" / f"{seq}_times.txt"
    if times.is_file():
        t = np.loadtxt(times)
        return round(float(t[min(frames, len(t) - 1)] - t[0]), 3)
    return frames / 10.0


def _kitti(seq: str, frames: int | None = None) -> Spec:
    tag = f"kitti_{seq}_f0-{frames}" if frames else f"kitti_{seq}_full"
    return Spec(
        tag,
        data_root() / "kitti" / "poses" / f"{seq}.txt",
        "kitti",
        _kitti_span_s(seq, frames),
        0.0,
        width=640,
        height=192,
    )


def v102_real(seconds: float, name: str) -> Spec:
    return Spec(name, data_root() / "euroc" / "V1_02_medium_40s", "euroc", seconds, "flight", real_imu=True)


def quick_specs() -> list[Spec]:
    return [
        _euroc("euroc_MH_01_30s", "MH_01_easy.txt", 30.0),
        v102_real(30.0, "euroc_V1_02_realimu_30s"),
        _euroc("euroc_V1_03_30s", "V1_03_difficult.txt", 30.0),
        _kitti("00", 2000),
    ]


def heldout_specs() -> list[Spec]:
    """Sequences no weight was derived on (docs/fusion.md): 30 s of V1_01 and the whole of KITTI 04."""
    return [_kitti("04"), _euroc("euroc_V1_01_30s", "V1_01_easy.txt", 30.0)]


def full_specs() -> list[Spec]:
    euroc = [
        ("MH_01", "MH_01_easy.txt"),
        ("MH_02", "MH_02_easy.txt"),
        ("MH_03", "MH_03_medium.txt"),
        ("MH_04", "MH_04_difficult.txt"),
        ("MH_05", "MH_05_difficult.txt"),
        ("V1_01", "V1_01_easy.txt"),
        ("V1_03", "V1_03_difficult.txt"),
    ]
    specs = [_euroc(f"euroc_{n}_60s", f, 60.0) for n, f in euroc]
    specs.insert(6, v102_real(0.0, "euroc_V1_02_realimu_full"))  # the real 40 s IMU log, from the flight on
    return specs + [_kitti(s) for s in ("00", "01", "02", "03", "04")]


# ---------------------------------------------------------------------------------------------
# renders


def render_done(folder: Path) -> bool:
    return (folder / "metadata.json").is_file()


def synth_supports_jobs(python: str) -> bool:
    out = subprocess.run(
        [python, "-m", "islam_gtsam.cli", "synth", "--help"], capture_output=True, text=True, cwd=REPO, env=_env()
    )
    return "--jobs" in out.stdout


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault("ISLAM_DATA", str(data_root()))
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MKL_NUM_THREADS", "1")
    return env


def render(spec: Spec, renders: Path, python: str, synth_jobs: int = 0) -> Path:
    """Render `spec` into renders/<name> unless complete there; a partial render resumes."""
    out = renders / spec.name
    if render_done(out):
        return out
    renders.mkdir(parents=True, exist_ok=True)
    cmd = ["nice", "-n", "5", python, "-m", "islam_gtsam.cli", "synth", str(out), *spec.synth_args()]
    if synth_jobs:
        cmd += ["--jobs", str(synth_jobs)]
    logfile = renders / f"{spec.name}.log"
    log.info("rendering %s: %s (log %s)", spec.name, " ".join(cmd), logfile)
    with open(logfile, "a") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=_env()).returncode
    if rc != 0 or not render_done(out):
        raise RuntimeError(f"render of {spec.name} failed (exit {rc}); see {logfile}")
    return out


def render_all(specs: list[Spec], renders: Path, python: str, jobs: int) -> dict[str, Path | Exception]:
    """Render every spec, `jobs` at a time (separate synth processes)."""
    todo = [s for s in specs if not render_done(renders / s.name)]
    done: dict[str, Path | Exception] = {s.name: renders / s.name for s in specs if s not in todo}
    if not todo:
        return done
    inner = 0
    if synth_supports_jobs(python):  # the fast renderer parallelizes one render itself
        inner, jobs = max(1, jobs), 1
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = {s.name: pool.submit(render, s, renders, python, inner) for s in todo}
        for name, f in futures.items():
            try:
                done[name] = f.result()
            except Exception as e:  # one failed render must not stop the others
                log.error("%s", e)
                done[name] = e
    return done


# ---------------------------------------------------------------------------------------------
# runs


RUN_DONE = "metrics.json"
BENCH_FILE = "bench.json"  # this benchmark's record of the run: command, wall time, peak memory


CAPTURE = Path(__file__).resolve().with_name("fusion_capture.py")


def run_command(
    spec: Spec, render_dir: Path, out_dir: Path, python: str, extra: list[str], capture: bool = True
) -> list[str]:
    """`islam-gtsam run SEQ -c PRESET --loops -o OUT`; with `capture`, through fusion_capture.py,
    which runs the same CLI and also saves the back-end's input (problem.npz) for re-solving."""
    entry = [str(CAPTURE)] if capture else ["-m", "islam_gtsam.cli"]
    return [python, *entry, "run", str(render_dir), "-c", spec.preset, "--loops", "-o", str(out_dir), *extra]


def run_one(
    spec: Spec, render_dir: Path, out_dir: Path, python: str, code: Path, extra: list[str], capture: bool = True
) -> dict:
    """`islam-gtsam run --loops` on one render in its own folder; skipped when already done.

    Returns the bench record: command, exit code, wall time (s), peak RSS of the child (MiB).
    """
    record_path = out_dir / BENCH_FILE
    if (out_dir / RUN_DONE).is_file() and record_path.is_file():
        return json.loads(record_path.read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = run_command(spec, render_dir, out_dir, python, extra, capture)
    env = _env()
    env["PYTHONPATH"] = str(code)
    log.info("running %s: %s", spec.name, " ".join(cmd))
    t0 = time.perf_counter()
    with open(out_dir / "run.log", "a") as fh:
        proc = subprocess.Popen(["nice", "-n", "5", *cmd], stdout=fh, stderr=subprocess.STDOUT, cwd=code, env=env)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage (peak RSS), not all children's
        proc.returncode = os.waitstatus_to_exitcode(status)
    record = {
        "command": " ".join(cmd),
        "code": str(code),
        "git": _git_rev(code),
        "returncode": proc.returncode,
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mib": usage.ru_maxrss / 1024.0,
    }
    if proc.returncode != 0:
        record["error"] = _last_error_line(out_dir / "run.log")
        log.error("%s: run failed (exit %d): %s", spec.name, proc.returncode, record["error"])
    from islam_gtsam.io_utils import write_json_atomic

    write_json_atomic(record_path, record)
    return record


def _git_rev(code: Path) -> str:
    out = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip()


def _last_error_line(logfile: Path) -> str:
    lines = [ln.strip() for ln in logfile.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1][:300] if lines else ""


# ---------------------------------------------------------------------------------------------
# the sweep: one task per sequence


def sequence_task(
    out_dir: Path,
    spec: Spec,
    renders: Path,
    python: str,
    code: Path,
    extra: list[str],
    capture: bool,
    synth_jobs: int,
    render_only: bool = False,
) -> dict:
    """One sequence: its render (cached, resumed) and, unless render_only, its run in out_dir.

    A failed render raises (the sweep retries it once); a run that exits non-zero is a row with its
    reason (bench.json), as before the sweep.
    """
    rdir = render(spec, renders, python, synth_jobs)
    if render_only:
        return {"render": str(rdir)}
    rec = run_one(spec, rdir, Path(out_dir), python, code, extra, capture)
    return {"render": str(rdir), "returncode": rec["returncode"]}


def task_key(spec: Spec, code: Path, extra: list[str], capture: bool) -> str:
    """What makes a sequence's run the same run: the render's spec, the code, the overrides, capture.
    (Not --jobs / --workers / the interpreter: they change how fast, not what.)"""
    blob = json.dumps(
        {"spec": dataclasses.asdict(spec), "code": str(code), "extra": extra, "capture": capture},
        sort_keys=True,
        default=str,
    )
    import hashlib

    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_sequences(
    specs: list[Spec],
    out: Path,
    renders: Path,
    python: str,
    code: Path,
    extra: list[str],
    capture: bool,
    jobs: int,
    render_only: bool = False,
    workers: int = 1,
    address: str | None = None,
    backend: str = "auto",
):
    """Render and run every spec as a sweep (islam_gtsam.sweep): `workers` sequences at a time, each
    synth using jobs // workers processes (so --jobs keeps its meaning: the render processes in all)."""
    from islam_gtsam.sweep import Task, run_sweep

    inner = (
        max(1, jobs // max(1, workers))
        if any(not render_done(renders / s.name) for s in specs) and synth_supports_jobs(python)
        else 0
    )
    if not inner and workers == 1:  # an old synth without --jobs: up to `jobs` renders side by side
        render_all(specs, renders, python, jobs)
    tasks = [
        Task(
            s.name,
            sequence_task,
            (s, renders, python, code, extra, capture, inner, render_only),
            key=task_key(s, code, extra, capture),
        )
        for s in specs
    ]
    return run_sweep(
        tasks, out, name="fusion-render" if render_only else "fusion", workers=workers, address=address, backend=backend
    )


def collect_rows(specs: list[Spec], report, renders: Path, out: Path) -> list[dict]:
    """The table's rows, in the order of specs, from the run folders (and the sweep's errors)."""
    rows = []
    for spec, task in zip(specs, report.results):
        rdir = renders / spec.name
        row = read_row(spec, rdir, out / spec.name)
        if not render_done(rdir):
            row["status"] = f"render failed: {_task_error(task.error)}"
        elif not task.ok and row["status"] == "not run":
            row["status"] = f"failed: {_task_error(task.error)}"
        rows.append(row)
    return rows


def _task_error(error: str) -> str:
    """A task's last error without its exception type ('RuntimeError: render of x failed' -> 'render of x failed')."""
    last = error.split("; ")[-1] if error else "unknown error"
    head, sep, rest = last.partition(": ")
    return rest if sep and head.isidentifier() else last


# ---------------------------------------------------------------------------------------------
# reading a run back


def _get(d, *keys, default=None):
    for k in keys:
        if not isinstance(d, dict) or k not in d or d[k] is None:
            return default
        d = d[k]
    return d


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def loop_edge_errors(edges: list[dict], T_world_body: np.ndarray) -> list[tuple[float, float]]:
    """(rotation error deg, translation error m) of each loop edge {i, j, T_bi_bj} against the
    ground-truth body poses T_world_body [N, 4, 4] of the frames."""
    out = []
    for e in edges:
        i, j = int(e["i"]), int(e["j"])
        if max(i, j) >= len(T_world_body):
            out.append((float("nan"), float("nan")))
            continue
        T_true = np.linalg.inv(T_world_body[i]) @ T_world_body[j]
        D = np.linalg.inv(T_true) @ np.asarray(e["T_bi_bj"], float)
        out.append((_rot_deg(D[:3, :3]), float(np.linalg.norm(T_true[:3, 3] - np.asarray(e["T_bi_bj"])[:3, 3]))))
    return out


WRONG_EDGE = {"euroc": (2.0, 0.2), "kitti": (2.0, 0.5)}  # issue 10's targets: deg, m


def frame_groundtruth(render_dir: Path) -> np.ndarray | None:
    from islam_gtsam.data.detect import open_sequence

    seq = open_sequence(render_dir)
    gt = seq.groundtruth_at_frames()
    if gt is None or len(gt) != len(seq):
        return None
    return gt.T_world_body


def true_bias_mean(render_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(accelerometer, gyro) bias of the render's ground truth, mean over the sequence, or None."""
    from islam_gtsam.data.detect import open_sequence

    gt = open_sequence(render_dir).groundtruth
    if gt is None or gt.bias_acc is None or gt.bias_gyro is None:
        return None
    return np.asarray(gt.bias_acc).mean(0), np.asarray(gt.bias_gyro).mean(0)


def problem_bias_hat_mean(run_dir: Path) -> np.ndarray | None:
    """[6] ([acc, gyro]) mean over frames of the biases the run's preintegration removed (problem.npz's
    bias_hat, frame k taking pair k's and the last frame the last pair's, as PVGOResult.bias_hat), or None
    (no capture, or a capture without bias_hat)."""
    path = run_dir / "problem.npz"
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        if "bias_hat" not in z.files:
            return None
        b = np.asarray(z["bias_hat"], dtype=np.float64).reshape(-1, 6)
    return np.concatenate([b, b[-1:]]).mean(0)


def bias_errors(
    backend: dict, truth: tuple[np.ndarray, np.ndarray], bias_hat_mean: np.ndarray | None = None
) -> tuple[float, float]:
    """(|acc error|, |gyro error|) of the mean absolute bias a run estimated against the render's true
    mean bias (truth: (acc [3], gyro [3])).

    The bias states are relative to the biases the preintegration removed (PVGOProblem.bias_hat: the
    denoiser's correction plus any given bias), so the estimate of the sensor's bias is b_hat + B: the
    run's `bias_abs_mean` where it reports one; else its `bias_mean` (the states alone) plus
    `bias_hat_mean` (the capture's, problem_bias_hat_mean) when given, or the states alone (no bias removed)."""
    if backend.get("bias_abs_mean") is not None:
        est = np.asarray(backend["bias_abs_mean"], dtype=np.float64)
    else:
        est = np.asarray(backend["bias_mean"], dtype=np.float64)
        if bias_hat_mean is not None:
            est = est + np.asarray(bias_hat_mean, dtype=np.float64)
    acc, gyro = np.asarray(truth[0], dtype=np.float64), np.asarray(truth[1], dtype=np.float64)
    return float(np.linalg.norm(est[:3] - acc)), float(np.linalg.norm(est[3:] - gyro))


BACKEND_REJECTIONS = ("dcs", "gnc")  # loops.json rejected_by of an edge the back-end switched off


def split_switched_off(loops: dict) -> tuple[list[dict], list[dict]]:
    """(edges in effect, edges the back-end switched off) of a loops.json: its `edges` are every edge the
    graph held; one whose candidate says rejected_by dcs / gnc (weight ~0 after the robust solve) pulls
    nothing and is counted apart."""
    edges = loops.get("edges", loops.get("accepted", []))
    off_pairs = {
        (int(c["i"]), int(c["j"]))
        for c in loops.get("candidates", [])
        if c.get("rejected_by") in BACKEND_REJECTIONS and not c.get("accepted", False)
    }
    kept = [e for e in edges if (int(e["i"]), int(e["j"])) not in off_pairs]
    off = [e for e in edges if (int(e["i"]), int(e["j"])) in off_pairs]
    return kept, off


def _find_bias_error(metrics: dict) -> dict:
    """Bias errors the run reports (the bias branch's keys are not fixed here): every numeric leaf
    whose path names a bias and an error."""
    found: dict[str, float] = {}

    def walk(d, path):
        if isinstance(d, dict):
            for k, v in d.items():
                walk(v, path + [str(k)])
        elif isinstance(d, (int, float)) and not isinstance(d, bool):
            p = ".".join(path).lower()
            if "bias" in p and "err" in p:
                found[".".join(path)] = float(d)

    walk(metrics, [])
    return found


def read_row(spec: Spec, render_dir: Path, out_dir: Path) -> dict:
    """One table row from a run folder (NaN where a figure is absent)."""
    nan = float("nan")
    row = {
        "sequence": spec.name,
        "preset": spec.preset,
        "frames": None,
        "vo": nan,
        "imu": nan,
        "pvgo": nan,
        "t_rel_vo": nan,
        "r_rel_vo": nan,
        "t_rel": nan,
        "r_rel": nan,
        "loops": None,
        "loops_wrong": None,
        "loops_off": 0,
        "loops_off_wrong": None,
        "loop_err_max": "",
        "bias_gyro": nan,
        "bias_acc": nan,
        "wall_s": nan,
        "peak_mib": nan,
        "status": "not run",
    }
    rec = json.loads((out_dir / BENCH_FILE).read_text()) if (out_dir / BENCH_FILE).is_file() else {}
    row["wall_s"], row["peak_mib"] = rec.get("wall_s", nan), rec.get("peak_rss_mib", nan)
    if rec.get("returncode", 0) != 0:
        row["status"] = f"failed: {rec.get('error', '')}"
    if not (out_dir / RUN_DONE).is_file():
        return row
    m = json.loads((out_dir / RUN_DONE).read_text())
    row["status"] = "ok" if rec.get("returncode", 0) == 0 else row["status"]
    row["frames"] = _get(m, "sequence", "num_frames")
    for key, name in (("vo", "VO"), ("imu", "IMU"), ("pvgo", "PVGO")):
        row[key] = _get(m, "estimates", name, "ate_m", "rmse", default=nan)
    if spec.preset == "kitti":
        for suffix, name in (("_vo", "VO"), ("", "PVGO")):
            row["t_rel" + suffix] = _get(m, "estimates", name, "kitti_drift", "t_rel_percent", default=nan)
            row["r_rel" + suffix] = _get(m, "estimates", name, "kitti_drift", "r_rel_deg_per_100m", default=nan)
    if not _get(m, "backend", "converged", default=True):
        row["status"] = "ok, back-end not converged"
    loops_path = out_dir / "loops.json"
    if loops_path.is_file():
        loops = json.loads(loops_path.read_text())
        edges, off = split_switched_off(loops)
        row["loops"], row["loops_off"] = len(edges), len(off)
        T_gt = frame_groundtruth(render_dir)
        if T_gt is not None:
            max_deg, max_m = WRONG_EDGE[spec.preset]
            errs = loop_edge_errors(edges, T_gt)
            row["loops_wrong"] = sum(1 for r, t in errs if not (r <= max_deg and t <= max_m))
            row["loops_off_wrong"] = sum(1 for r, t in loop_edge_errors(off, T_gt) if not (r <= max_deg and t <= max_m))
            if errs:
                row["loop_err_max"] = f"{max(r for r, _ in errs):.1f} deg / {max(t for _, t in errs):.2f} m"
    if _get(m, "backend", "bias_mean") is not None:
        truth = true_bias_mean(render_dir)
        if truth is not None:
            row["bias_acc"], row["bias_gyro"] = bias_errors(m["backend"], truth, problem_bias_hat_mean(out_dir))
    for path, value in _find_bias_error(m).items():
        p = path.lower()
        if "gyro" in p or "_w" in p or "omega" in p:
            row["bias_gyro"] = value if np.isnan(row["bias_gyro"]) else row["bias_gyro"]
        elif "acc" in p:
            row["bias_acc"] = value if np.isnan(row["bias_acc"]) else row["bias_acc"]
    return row


# ---------------------------------------------------------------------------------------------
# the table


def _f(x, fmt: str) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, fmt)


COLUMNS = [
    "sequence",
    "frames",
    "VO ATE [m]",
    "IMU ATE [m]",
    "PVGO ATE [m]",
    "PVGO/VO",
    "VO t_rel [%]",
    "PVGO t_rel [%]",
    "VO r_rel [deg/100m]",
    "PVGO r_rel [deg/100m]",
    "loops (wrong)",
    "worst loop edge",
    "bias err gyro / acc",
    "wall [s]",
    "peak [MiB]",
    "status",
]


def _ratio(row: dict) -> float:
    vo, pv = row["vo"], row["pvgo"]
    return pv / vo if np.isfinite(vo) and np.isfinite(pv) and vo > 0 else float("nan")


def _mean(rows: list[dict], key) -> float:
    vals = [key(r) if callable(key) else r[key] for r in rows]
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def format_table(rows: list[dict]) -> str:
    """Markdown table: one row per sequence (every one, also those that got worse), then the means
    (overall, and per preset where both kinds are present)."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "|".join(["---"] + ["---:"] * (len(COLUMNS) - 2) + ["---"]) + "|"]

    def line(r: dict, label: str | None = None) -> str:
        loops = "-" if r["loops"] is None else f"{r['loops']} ({'?' if r['loops_wrong'] is None else r['loops_wrong']})"
        if r.get("loops_off"):
            wrong_off = r.get("loops_off_wrong")
            loops += f" + {r['loops_off']} off ({'?' if wrong_off is None else wrong_off} wrong)"
        bias = (
            "-"
            if not (np.isfinite(r["bias_gyro"]) or np.isfinite(r["bias_acc"]))
            else f"{_f(r['bias_gyro'], '.2g')} / {_f(r['bias_acc'], '.2g')}"
        )
        cells = [
            label or r["sequence"],
            _f(r["frames"], "d"),
            _f(r["vo"], ".3f"),
            _f(r["imu"], ".3g"),
            _f(r["pvgo"], ".3f"),
            _f(r.get("ratio", _ratio(r)), ".2f"),
            _f(r["t_rel_vo"], ".2f"),
            _f(r["t_rel"], ".2f"),
            _f(r["r_rel_vo"], ".2f"),
            _f(r["r_rel"], ".2f"),
            loops,
            r.get("loop_err_max") or "-",
            bias,
            _f(r["wall_s"], ".0f"),
            _f(r["peak_mib"], ".0f"),
            r["status"],
        ]
        return "| " + " | ".join(cells) + " |"

    lines += [line(r) for r in rows]
    groups = [("mean", rows)]
    presets = sorted({r["preset"] for r in rows})
    if len(presets) > 1:
        groups += [(f"mean {p}", [r for r in rows if r["preset"] == p]) for p in presets]
    for label, group in groups:
        mean = {
            k: _mean(group, k)
            for k in (
                "vo",
                "imu",
                "pvgo",
                "t_rel_vo",
                "t_rel",
                "r_rel_vo",
                "r_rel",
                "bias_gyro",
                "bias_acc",
                "wall_s",
                "peak_mib",
            )
        }
        mean.update(
            frames=None, loops=None, loops_wrong=None, loop_err_max="", status="", ratio=_mean(group, _ratio), preset=""
        )
        lines.append(line(mean, f"**{label}** ({len(group)})"))
    return "\n".join(lines)


def verdict(rows: list[dict]) -> list[str]:
    """Issue 10's targets, each met or not, from the rows."""
    ok = [r for r in rows if np.isfinite(r["pvgo"]) and np.isfinite(r["vo"])]
    out = []
    if ok:
        worse = [r["sequence"] for r in ok if r["pvgo"] >= r["vo"]]
        out.append(f"PVGO below VO on every sequence: {'yes' if not worse else 'no (' + ', '.join(worse) + ')'}")
        m = _mean(ok, _ratio)
        out.append(f"mean PVGO/VO <= 0.7: {'yes' if m <= 0.7 else 'no'} ({m:.2f})")
    kit = [r for r in ok if r["preset"] == "kitti"]
    if kit:
        t, rr = _mean(kit, "t_rel"), _mean(kit, "r_rel")
        out.append(
            f"KITTI PVGO t_rel <= 2.0 %: {'yes' if t <= 2.0 else 'no'} ({t:.2f} %); "
            f"r_rel <= 1.0 deg/100 m: {'yes' if rr <= 1.0 else 'no'} ({rr:.2f})"
        )
    eu = [r for r in ok if r["preset"] == "euroc"]
    if eu:
        a = _mean(eu, "pvgo")
        out.append(f"EuRoC PVGO ATE <= 0.10 m on average: {'yes' if a <= 0.10 else 'no'} ({a:.3f} m)")
    wrong = [r for r in rows if r["loops_wrong"]]
    out.append(
        "no wrong loop edge accepted: "
        + ("yes" if not wrong else "no (" + ", ".join(f"{r['sequence']}: {r['loops_wrong']}" for r in wrong) + ")")
    )
    failed = [r["sequence"] for r in rows if r["status"].startswith("failed")]
    out.append("no run stopped with an error: " + ("yes" if not failed else "no (" + ", ".join(failed) + ")"))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="MH_01, V1_02 (real IMU), V1_03 30 s each + KITTI 00 f0-2000")
    p.add_argument(
        "--heldout", action="store_true", help="V1_01 30 s + KITTI 04: sequences the weights were not derived on"
    )
    p.add_argument("--only", default="", help="comma-separated sequence names (a subset of the tier)")
    p.add_argument("--jobs", type=int, default=2, help="render processes at a time (or synth --jobs where it has it)")
    p.add_argument("--renders", type=Path, default=DEFAULT_RENDERS, help="render cache (env ISLAM_RENDERS)")
    p.add_argument("--out", type=Path, default=None, help="run folders (default runs/fusion/<tier>)")
    p.add_argument("--code", type=Path, default=REPO, help="checkout whose islam_gtsam runs (e.g. /work/main)")
    p.add_argument("--set", dest="sets", action="append", default=[], help="config override passed to every run")
    p.add_argument("--no-capture", action="store_true", help="run the plain CLI (no problem.npz)")
    p.add_argument("--render-only", action="store_true", help="only make the renders")
    p.add_argument("--table", type=Path, default=None, help="markdown file for the table (default <out>/fusion.md)")
    p.add_argument("--python", default=sys.executable)
    add_sweep_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    tier = "quick" if args.quick else "heldout" if args.heldout else "full"
    specs = {"quick": quick_specs, "heldout": heldout_specs, "full": full_specs}[tier]()
    if args.only:
        keep = set(args.only.split(","))
        unknown = keep - {s.name for s in specs}
        if unknown:
            p.error(f"not in the {tier} tier: {', '.join(sorted(unknown))}")
        specs = [s for s in specs if s.name in keep]
    args.renders, args.code = args.renders.resolve(), args.code.resolve()
    out = (args.out or REPO / "runs" / "fusion" / tier).resolve()  # the runs' cwd is --code
    extra = [x for s in args.sets for x in ("--set", s)]
    report = run_sequences(
        specs,
        out,
        args.renders,
        args.python,
        args.code,
        extra,
        not args.no_capture,
        args.jobs,
        args.render_only,
        **sweep_options(args),
    )
    if args.render_only:
        return 0 if not report.failed else 1
    rows = collect_rows(specs, report, args.renders, out)
    table = format_table(rows)
    lines = verdict(rows)
    text = (
        "\n".join(
            [f"fusion benchmark, {tier} tier, code {args.code} (git {_git_rev(args.code)})", "", table, ""]
            + [f"- {v}" for v in lines]
        )
        + "\n"
    )
    print(text)
    from islam_gtsam.io_utils import write_json_atomic, write_text_atomic

    path = write_text_atomic(args.table or out / "fusion.md", text)
    write_json_atomic(out / "fusion.json", rows)
    log.info("table written to %s", path)
    return 0


if __name__ == "__main__":
    # run the module's own copy (importable as `fusion`), so that sweep workers can unpickle its tasks
    import fusion

    sys.exit(fusion.main())
