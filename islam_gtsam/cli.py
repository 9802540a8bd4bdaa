"""`islam-gtsam` subcommands: thin wrappers over the library.

Errors a user can cause raise `IslamError`; `main()` prints its one line and exits 1, with no
traceback. Heavy imports (torch, gtsam) happen inside the commands so `--help` is instant.
"""

from __future__ import annotations

import errno
import logging
import sys
from pathlib import Path
from typing import Any

import typer

from islam_gtsam.errors import IslamError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="iSLAM stereo-inertial SLAM with a GTSAM back-end.",
)

TopicsOption = typer.Option(
    None,
    "--topics",
    help="ROS bag topics, e.g. cam0=/left/image_raw,cam1=/right/image_raw,"
    "imu=/imu,groundtruth=/vicon/pose (data.rosbag_topics; default: the EuRoC bag layout).",
)
SetOption = typer.Option(None, "--set", "-s", help="Override a config key: --set backend.solver=isam2 (repeatable).")
ConfigOption = typer.Option(
    None, "--config", "-c", help="Preset (euroc, kitti, tartanair, synthetic, smoke) or YAML file."
)


def parse_overrides(pairs: list[str] | None) -> dict[str, str]:
    """['a.b=1', ...] -> {'a.b': '1'}; a pair without '=' is an IslamError."""
    out: dict[str, str] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise IslamError(f"--set expects KEY=VALUE (e.g. backend.solver=isam2), got '{pair}'")
        out[key.strip()] = value.strip()
    return out


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


@app.command("config")
def config_cmd(
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
    fields: bool = typer.Option(False, "--fields", help="List every key with its default and help."),
) -> None:
    """Print the resolved config (defaults < preset < --set) as YAML."""
    from islam_gtsam.config import field_help, load_config, to_yaml

    if fields:
        rows = field_help()
        width = max(len(key) for key, _, _ in rows)
        for key, default, help_text in rows:
            typer.echo(f"{key:{width}s} {default:12s} {help_text}")
        return
    typer.echo(to_yaml(load_config(config, parse_overrides(set_))), nl=False)


# ---- the other subcommands, each a thin wrapper over one library call ----


@app.command("pretrain-weight-head")
def pretrain_weight_head_cmd(
    source: Path | None = typer.Option(
        None, "--from", help="PoseNet checkpoint to add the head to (default: the shipped posenet.pt)."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Where to write the PoseNet checkpoint with its trained weight head (.pt)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic data and the training (as `pretrain --seed`)."),
    steps: int = typer.Option(200, "--steps", help="Training steps of the head (batch 8, through the refinement)."),
) -> None:
    """Train per-pixel confidence weights for the pose net's epipolar refinement, the regression frozen (docs/pretraining.md)."""
    from islam_gtsam.io_utils import ensure_writable_dir
    from islam_gtsam.pretraining.posenet import WeightHeadSettings, pretrain_weight_head

    src = source if source is not None else Path(__file__).resolve().parent / "checkpoints" / "posenet.pt"
    if out.is_dir():
        raise IslamError(f"--out {out} is a folder; give the checkpoint file to write (.pt)")
    ensure_writable_dir(out.parent)
    progress = _StageBars(width=18)
    try:
        report = pretrain_weight_head(src, out, seed, WeightHeadSettings(steps=steps), progress)
    finally:
        progress.close()
    b, a = report["heldout_before"]["model"], report["heldout"]["model"]
    typer.echo(
        f"held-out rotation {b['rotation_deg']['mean']:.3f} -> {a['rotation_deg']['mean']:.3f} deg, "
        f"direction {b['direction_deg']['mean']:.2f} -> {a['direction_deg']['mean']:.2f} deg (means)"
    )
    typer.echo(f"wrote {out} ({report['wall_s']:.0f} s)")


@app.command("loops")
def loops_cmd(
    sequence: Path = typer.Argument(
        ..., help="Sequence folder (EuRoC, KITTI, TartanAir, synthetic), or a loop-pair folder."
    ),
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Folder for loops.json (edges, verifications, stats); a path ending in .json names the file itself.",
    ),
) -> None:
    """Detect loop closures (ORB bag of words + stereo PnP) and print the verified edges (docs/loop.md)."""
    import dataclasses

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.io_utils import ensure_writable_dir, write_json_atomic
    from islam_gtsam.loop import detect_loops
    from islam_gtsam.loop.detector import detection_to_dict, keyframe_stride
    from islam_gtsam.loop.pairs import read_loop_pairs
    from islam_gtsam.run_state import claim_outputs

    cfg = load_config(config, parse_overrides(set_))
    out_file = None
    if out is not None:  # checked before the work, which takes a while
        out_file = out if out.suffix == ".json" and not out.is_dir() else out / "loops.json"
        ensure_writable_dir(out_file.parent)
        claim_outputs(out_file.parent, [out_file.name])
    is_pairs = (sequence / "groundtruth.yaml").is_file() and (sequence / "left_img_0.png").is_file()
    seq = read_loop_pairs(sequence).sequence if is_pairs else open_sequence(sequence, cfg.data)
    loop_cfg = _isolated_pairs_config(cfg.loop) if is_pairs else cfg.loop
    # a bar over the keyframes' feature extraction (each keyframe is read once)
    from tqdm import tqdm

    total = len(range(0, len(seq), keyframe_stride(seq, loop_cfg)))
    bar = tqdm(total=total, desc="loops: features", unit="frame")
    parent_loader = seq.load_stereo

    def counted(k: int):
        frame = parent_loader(k)
        bar.update(1)
        return frame

    seq = dataclasses.replace(seq, load_stereo=counted)
    try:
        # no odometry here: the odometry and PCM checks need a run's VO (`islam-gtsam run --loops`)
        det = detect_loops(seq, loop_cfg, seed=cfg.seed)
    finally:
        bar.close()
    _echo_loops(det)
    if out_file is not None:
        write_json_atomic(out_file, detection_to_dict(det))
        typer.echo(f"wrote {out_file}")


def _isolated_pairs_config(loop_cfg):
    """The loop config for a loop-pair folder: isolated pairs (0, 1), (2, 3), ... have no neighbouring
    frames for the temporal check, and a pair's frames are 1 apart (the changes are printed)."""
    import dataclasses

    changes: dict[str, Any] = {}
    if loop_cfg.temporal_min_support:
        changes["temporal_min_support"] = 0
    if loop_cfg.min_frame_gap > 1:
        changes["min_frame_gap"] = 1
    if not changes:
        return loop_cfg
    typer.echo("loop-pair folder: " + ", ".join(f"loop.{k}={v}" for k, v in changes.items()) + " (isolated pairs)")
    return dataclasses.replace(loop_cfg, **changes)


def _echo_loops(det) -> None:
    """One line per accepted loop edge (frames, |t| m, PnP inliers, RMS px), then the detection's stats."""
    for e in det.edges:
        v = next(v for v in det.verifications if (v.match, v.query) == (e.i, e.j))
        typer.echo(
            f"{e.i:6d} -> {e.j:6d}  |t| {float((e.T_bi_bj[:3, 3] ** 2).sum() ** 0.5):6.3f} m  "
            f"{v.inliers:4d} inliers  {v.rms_px:.2f} px"
        )
    s = det.stats
    typer.echo(
        f"{len(det.edges)} loop edges from {s.queries} queries of {s.frames} frames; "
        f"{s.ms_features_per_frame:.0f} ms/frame features, {s.ms_per_query:.0f} ms/query; "
        f"rejected by: {s.rejected_by or 'none'}"
    )


@app.command("pretrain")
def pretrain_cmd(
    out: Path = typer.Option(
        Path("pretrained"), "--out", "-o", help="Folder for posenet.pt, imu_denoiser.pt and pretrain_report.json."
    ),
    quick: bool = typer.Option(False, "--quick", help="Tiny smoke run (well under a minute; models are not useful)."),
    seed: int = typer.Option(0, "--seed", help="Seed of all data generation and training (deterministic)."),
    what: str = typer.Option("both", "--what", help="posenet | denoiser | both."),
) -> None:
    """Pretrain the pose network and the IMU denoiser on procedural synthetic data (docs/pretraining.md)."""
    import os

    from islam_gtsam.io_utils import ensure_writable_dir
    from islam_gtsam.pretraining.run import run_pretrain
    from islam_gtsam.run_state import claim_outputs

    ensure_writable_dir(out)  # before minutes of training
    claim_outputs(out, ["posenet.pt", "imu_denoiser.pt", "pretrain_report.json"])  # every rank: same manifest
    progress = _StageBars(width=18)
    try:
        report = run_pretrain(out, what, seed, quick, progress)
    finally:
        progress.close()
    if os.environ.get("RANK", "0") != "0":  # under torchrun (docs/scale.md): rank 0 reports
        return
    for part in ("posenet", "denoiser"):
        if part in report:
            typer.echo(
                f"{part}: {out / ('posenet.pt' if part == 'posenet' else 'imu_denoiser.pt')} "
                f"({report[part]['wall_s']:.0f} s)"
            )
    typer.echo(f"report: {out / 'pretrain_report.json'} (total {report['wall_s']:.0f} s)")


@app.command("factor-costs")
def factor_costs_cmd(
    factors: int = typer.Option(2000, "--factors", "-n", help="Factors of each type (on an N-frame Values)."),
    repeats: int = typer.Option(3, "--repeats", help="Timing repeats (best is shown)."),
) -> None:
    """Per-call cost of each PVGO factor (graph.linearize / graph.error over N factors, divided by N)."""
    from factors.timing import factor_costs, format_costs
    from islam_gtsam.backend.batched import batched_costs

    if factors < 1 or repeats < 1:
        raise IslamError("--factors and --repeats must be >= 1")
    costs = factor_costs(factors, repeats)
    costs.update(batched_costs(factors, repeats))
    typer.echo(format_costs(costs))


class _StageBars:
    """One tqdm bar per pipeline stage, fed by the library's progress(stage, done, total) callback."""

    def __init__(self, width: int = 8) -> None:
        self.bars: dict = {}
        self.width = width  # of the stage name in each bar's description

    def __call__(self, stage: str, done: int, total: int) -> None:
        from tqdm import tqdm

        bar = self.bars.get(stage)
        if bar is None or bar.total != total:
            if bar is not None:
                bar.close()
            unit = {"vo": "pair", "learning": "it", "synth": "frame", "online": "frame"}.get(stage, "step")
            bar = self.bars[stage] = tqdm(total=total, desc=f"{stage:{self.width}s}", unit=unit)
        bar.update(max(0, done - bar.n))
        if done >= total:  # a stage may run again (eval before and after learning): next call opens a new bar
            self.bars.pop(stage).close()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


ThreadsOption = typer.Option(
    1,
    "--threads",
    "-j",
    min=0,
    help="Torch and OpenCV threads (0 = their defaults). "
    "1 is fastest on 2 shared cores: frames are prefetched in another thread, and "
    "oversubscribed torch threads slow the pose net down several-fold.",
)


DeviceOption = typer.Option(
    None,
    "--device",
    help="Torch device of the networks and the PyPose back-end: "
    "auto | cpu | cuda (auto = CUDA when torch sees it); GTSAM stays on the CPU. "
    "Sets frontend.device and backend.pypose_device (docs/scale.md).",
)


def _device_overrides(device: str | None) -> dict[str, str]:
    """--device -> the two config keys it sets (checked here: a clear line when CUDA is absent)."""
    if device is None:
        return {}
    from islam_gtsam.devices import resolve_device

    resolve_device(device)
    return {"frontend.device": device, "backend.pypose_device": device}


def _set_threads(threads: int) -> None:
    if threads > 0:
        import cv2
        import torch

        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


def _echo_run(result) -> None:
    from islam_gtsam.pipeline import format_table

    if result.ate_m:
        typer.echo(format_table(result.ate_before_m, result.ate_m, int(result.learning.get("iterations", 0) or 0) > 0))
    typer.echo(
        f"system: {result.fps_system:.1f} frames/s ({result.num_frames} frames); wrote {result.out_dir} (report.md)"
    )


@app.command("run")
def run_cmd(
    sequence: Path = typer.Argument(
        ..., help="Sequence folder (EuRoC ASL / synthetic, KITTI odometry / raw, TartanAir) or ROS bag."
    ),
    out: Path | None = typer.Option(None, "--out", "-o", help="Output folder (default: runs/<sequence name>)."),
    iterations: int | None = typer.Option(
        None, "--iterations", "-n", help="Imperative learning iterations (learning.iterations)."
    ),
    backend: str | None = typer.Option(None, "--backend", help="Back-end library: gtsam | pypose."),
    solver: str | None = typer.Option(None, "--solver", help="GTSAM solver: lm | isam2 | window."),
    max_frames: int | None = typer.Option(None, "--max-frames", help="Use only the first N frames (data.max_frames)."),
    frontend_only: bool = typer.Option(
        False, "--frontend-only", help="Only the front-end: VO and IMU trajectories, no back-end, no learning."
    ),
    loops: bool = typer.Option(False, "--loops", help="Detect loop closures and add them to the graph (loop.enabled)."),
    online: bool = typer.Option(
        False,
        "--online",
        help="Stream the sequence: one iSAM2 update per frame, the pose "
        "after every frame, per-frame latency printed and written (islam_gtsam/online.py).",
    ),
    viewer: bool = typer.Option(
        False,
        "--viewer",
        help="With --online: show the run live in rerun (needs a display "
        "and the 'viewer' extra; without a display it only records, OUT/viewer.rrd).",
    ),
    save_rrd: Path | None = typer.Option(
        None, "--save-rrd", help="With --online: write a rerun recording here (open it later with `rerun FILE`)."
    ),
    groundtruth: Path | None = typer.Option(
        None,
        "--groundtruth",
        "-g",
        help="Ground truth (TUM or EuRoC csv) to use instead of the sequence's own (data.groundtruth).",
    ),
    topics: str | None = TopicsOption,
    start_s: float | None = typer.Option(
        None, "--start-s", help="Skip the first seconds of the sequence (data.start_s)."
    ),
    duration_s: float | None = typer.Option(
        None, "--duration-s", help="Use only this many seconds from there (data.duration_s)."
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Replace the results of an earlier run in --out (only "
        "files islam-gtsam wrote) instead of resuming or refusing.",
    ),
    save_ply: bool = typer.Option(
        False,
        "--save-ply",
        help="Also write map.ply: a point cloud from the keyframes' stereo depth, placed by the final trajectory.",
    ),
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
    threads: int = ThreadsOption,
    device: str | None = DeviceOption,
) -> None:
    """Run front-end, back-end, imperative learning and evaluation on a sequence (preset: from its format)."""
    from islam_gtsam.config import load_config
    from islam_gtsam.pipeline import default_preset, run_sequence

    _set_threads(threads)

    flags = {
        "learning.iterations": iterations,
        "backend.backend": backend,
        "backend.solver": solver,
        "data.max_frames": max_frames,
        "data.groundtruth": str(groundtruth) if groundtruth else None,
        "data.start_s": start_s,
        "data.duration_s": duration_s,
        "data.rosbag_topics": topics,
        **({"backend.enabled": False, "learning.iterations": 0} if frontend_only else {}),
        **({"loop.enabled": True} if loops else {}),
    }
    overrides = {
        **parse_overrides(set_),
        **{k: v for k, v in flags.items() if v is not None},
        **_device_overrides(device),
    }
    cfg = load_config(config or default_preset(sequence), overrides)
    if (viewer or save_rrd is not None) and not online:
        raise IslamError("--viewer and --save-rrd show the streaming run: add --online")
    out_dir = out or Path("runs") / (sequence.resolve().stem if sequence.is_file() else sequence.resolve().name)
    bars = _StageBars()
    try:
        if online:
            from islam_gtsam.online import format_online, run_online

            result = run_online(
                sequence, cfg, out_dir, progress=bars, rrd_path=save_rrd, spawn_viewer=viewer, overwrite=overwrite
            )
        else:
            result = run_sequence(sequence, cfg, out_dir, progress=bars, overwrite=overwrite)
    finally:
        bars.close()
    _echo_run(result)
    if online:
        typer.echo(format_online(result))
    if save_ply:
        from islam_gtsam.evaluation.map_export import export_run_map

        typer.echo(f"wrote {export_run_map(sequence, cfg, result)}")


@app.command("demo")
def demo_cmd(
    out: Path = typer.Option(
        Path("runs/demo"), "--out", "-o", help="Output folder; the sequence goes to OUT/sequence."
    ),
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
    threads: int = ThreadsOption,
    device: str | None = DeviceOption,
) -> None:
    """Synthesize a short stereo-inertial sequence and run the whole system on it; prints before/after ATE."""
    from islam_gtsam.demo import demo_config, run_demo

    _set_threads(threads)

    cfg = demo_config(config, {**parse_overrides(set_), **_device_overrides(device)})
    bars = _StageBars()
    try:
        result = run_demo(out, cfg, progress=bars)
    finally:
        bars.close()
    _echo_run(result)


@app.command("synth")
def synth_cmd(
    out: Path = typer.Argument(..., help="Output folder (absent or empty); EuRoC ASL layout."),
    trajectory: Path | None = typer.Option(
        None, "--trajectory", "-t", help="Ground truth to follow: TUM, EuRoC csv / ASL folder, KITTI poses."
    ),
    profile: str | None = typer.Option(None, "--profile", "-p", help="Procedural trajectory: room | street."),
    duration_s: float | None = typer.Option(None, "--duration-s", help="Sequence length (s)."),
    camera: str | None = typer.Option(None, "--camera", help="Camera preset: euroc | kitti."),
    width: int | None = typer.Option(None, "--width", help="Image width (px); intrinsics scale."),
    height: int | None = typer.Option(None, "--height", help="Image height (px)."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of every random choice (default: config seed)."),
    real_imu: bool = typer.Option(False, "--real-imu", help="Use the IMU log recorded with the trajectory."),
    depth: bool = typer.Option(False, "--depth", help="Write ground-truth depth (depth0/, depth1/)."),
    flow: bool = typer.Option(False, "--flow", help="Write ground-truth optical flow (flow0/)."),
    jobs: int = typer.Option(
        1, "--jobs", "-j", help="Render frames in this many processes (same bytes as 1; 0 = one per CPU)."
    ),
    gap: str | None = typer.Option(
        None,
        "--gap",
        help="Domain-gap preset: none | euroc_real | kitti_real | strong (single keys: --set sim.gap.KEY=VALUE).",
    ),
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
) -> None:
    """Render a synthetic stereo-inertial sequence with ground truth (resumes an interrupted render)."""
    import os

    from islam_gtsam.config import load_config
    from islam_gtsam.sim.gap import preset_overrides

    if (trajectory is None) == (profile is None):
        raise IslamError("give exactly one of --trajectory FILE or --profile room|street")
    flags = {
        "sim.trajectory": str(trajectory) if trajectory else None,
        "sim.profile": profile,
        "sim.duration_s": duration_s,
        "sim.camera": camera,
        "sim.width_px": width,
        "sim.height_px": height,
        "sim.real_imu": real_imu or None,
        "sim.depth": depth or None,
        "sim.flow": flow or None,
        "seed": seed,
    }
    # a --gap preset first, then --set sim.gap.KEY=VALUE overrides single keys of it
    overrides = {
        **(preset_overrides(gap) if gap else {}),
        **parse_overrides(set_),
        **{k: v for k, v in flags.items() if v is not None},
    }
    cfg = load_config(config, overrides)
    typer.echo(f"wrote {_render(out, cfg, jobs if jobs != 0 else (os.cpu_count() or 1))}")


def _render(out: Path, cfg, jobs: int) -> Path:
    """synthesize(out, cfg.sim) with a progress bar over the frames; the folder written."""
    from tqdm import tqdm

    from islam_gtsam.config import to_yaml
    from islam_gtsam.io_utils import ensure_writable_dir, write_error
    from islam_gtsam.sim.synth import synthesize

    bars: list = []  # the bar opens with the first frame, after the plan (and its errors)

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, unit="frame", desc="synth"))
        bars[0].update(done - bars[0].n)

    # OUT.partial/ is made beside OUT, then renamed onto it: the parent must take files
    ensure_writable_dir(out.resolve().parent)
    try:
        return synthesize(out, cfg.sim, cfg.seed, progress=progress, config_yaml=to_yaml(cfg), jobs=jobs)
    except OSError as exc:  # e.g. a folder that cannot be made: the render so far is resumable
        raise write_error(exc.filename or out, exc) from None
    finally:
        for bar in bars:
            bar.close()


@app.command("solve-g2o")
def solve_g2o_cmd(
    graph: Path = typer.Argument(
        ..., help="A g2o pose graph: VERTEX_SE2 / EDGE_SE2 or VERTEX_SE3:QUAT / EDGE_SE3:QUAT."
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Folder for the optimized graph, FILE_optimized.g2o "
        "(default: the current folder); a path ending in .g2o names the file itself.",
    ),
    max_iterations: int = typer.Option(100, "--max-iterations", help="Most Levenberg-Marquardt iterations."),
) -> None:
    """Optimize a g2o pose graph with GTSAM (LM, first vertex fixed); prints the cost before and after."""
    from islam_gtsam.backend.solve_g2o import solve_g2o
    from islam_gtsam.io_utils import ensure_writable_dir
    from islam_gtsam.run_state import claim_outputs

    target = (
        out
        if out is not None and out.suffix == ".g2o" and not out.is_dir()
        else (out or Path(".")) / f"{graph.stem}_optimized.g2o"
    )
    if target.resolve() == graph.resolve():
        raise IslamError(f"--out {target} is the input graph; choose another file")
    ensure_writable_dir(target.parent)
    claim_outputs(target.parent, [target.name])
    sol = solve_g2o(graph, target, max_iterations=max_iterations)
    for text in sol.warnings:
        typer.echo(f"warning: {text}", err=True)
    typer.echo(
        f"{graph.name}: {sol.dim}-D, {sol.vertices} vertices, {sol.edges} edges; cost {sol.cost_initial:.6g} -> "
        f"{sol.cost:.6g} in {sol.iterations} LM iterations ({sol.time_s:.2f} s)"
    )
    typer.echo(f"wrote {sol.out_path}")


@app.command("info")
def info_cmd(
    sequence: Path = typer.Argument(..., help="Sequence folder (EuRoC ASL, KITTI odometry / raw, TartanAir)."),
    groundtruth: Path | None = typer.Option(
        None, "--groundtruth", "-g", help="Ground truth (TUM or EuRoC csv) to use instead of the sequence's own."
    ),
    topics: str | None = TopicsOption,
    config: str | None = ConfigOption,
    set_: list[str] | None = SetOption,
) -> None:
    """Detect the format and print frames, duration, rates, calibration and ground-truth presence."""
    import dataclasses

    from islam_gtsam.config import load_config
    from islam_gtsam.data.describe import describe_sequence
    from islam_gtsam.data.detect import open_sequence

    data_cfg = load_config(config, parse_overrides(set_)).data
    if groundtruth is not None:
        data_cfg = dataclasses.replace(data_cfg, groundtruth=str(groundtruth))
    if topics is not None:
        data_cfg = dataclasses.replace(data_cfg, rosbag_topics=topics)
    typer.echo(describe_sequence(open_sequence(sequence, data_cfg)), nl=False)


@app.command("eval")
def eval_cmd(
    gt: Path = typer.Argument(..., help="Ground-truth trajectory: TUM, KITTI poses or EuRoC csv."),
    est: list[Path] = typer.Argument(..., help="One or more estimated trajectories."),
    align: str = typer.Option("se3", "--align", "-a", help="Alignment before ATE: se3 | sim3 | none."),
    fmt: str = typer.Option("auto", "--format", "-f", help="File format of all files: tum | kitti | euroc | auto."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for metrics.json and the PNG plots."),
    max_diff: float = typer.Option(0.01, "--max-diff", help="Largest time difference (s) of associated poses."),
    delta: int = typer.Option(1, "--delta", help="RPE frame gap."),
    plane: str = typer.Option("auto", "--plane", help="Top-view plane of the plot: auto | xy | xz | yz."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write plots into --out."),
) -> None:
    """Evaluate trajectories against ground truth: ATE, RPE, KITTI drift, TartanAir RME."""
    from islam_gtsam.evaluation.report import EVAL_OUTPUTS, evaluate_files, format_table
    from islam_gtsam.io_utils import ensure_writable_dir
    from islam_gtsam.run_state import claim_outputs

    if delta < 1:
        raise IslamError(f"--delta must be >= 1 frame, got {delta}")
    if out is not None:
        ensure_writable_dir(out)
        claim_outputs(out, EVAL_OUTPUTS)
    report = evaluate_files(
        gt, est, align, fmt, out_dir=out, plots=plots, plot_plane=plane, max_diff_s=max_diff, rpe_delta_frames=delta
    )
    typer.echo(format_table(report))
    for name, m in report["estimates"].items():
        if m.get("rpe") is None:
            typer.echo(
                f"note: {name}: RPE needs more than --delta {delta} matched poses "
                f"({m['num_matched']} matched); its RPE cells are '-'",
                err=True,
            )
    for kind, path in report.get("files", {}).items():
        typer.echo(f"wrote {kind}: {path}")


def _verbose_first(argv: list[str]) -> list[str]:
    """-v / --verbose anywhere (before a '--') moved in front of the subcommand, where click reads it."""
    end = argv.index("--") if "--" in argv else len(argv)
    flags = [a for a in argv[:end] if a in ("-v", "--verbose")]
    return flags + [a for a in argv[:end] if a not in ("-v", "--verbose")] + argv[end:]


def _interrupted(exc: BaseException | None) -> bool:
    """Whether exc is (or was caused by) a KeyboardInterrupt: typer turns Ctrl-C into SystemExit(130)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the app, turning IslamError (and file-system errors) into one line
    and exit code 1, Ctrl-C into one line and exit code 130."""
    args = _verbose_first(list(sys.argv[1:] if argv is None else argv))
    try:
        app(args=args)  # standalone mode: usage errors print click's one-line message, exit 2
    except IslamError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo(INTERRUPTED, err=True)
        sys.exit(130)
    except SystemExit as exc:
        if exc.code == 130 and _interrupted(exc):
            typer.echo(INTERRUPTED, err=True)
        raise
    except OSError as exc:  # a file-system error no command turned into an IslamError
        logging.getLogger(__name__).debug("file-system error", exc_info=True)
        from islam_gtsam.io_utils import write_error

        where = exc.filename or "a file"
        if exc.errno is not None and exc.errno == errno.ENOSPC:
            text = str(write_error(where, exc))
        else:
            text = f"{where}: {exc.strerror or exc}"
        typer.echo(f"error: {text}", err=True)
        sys.exit(1)


INTERRUPTED = "interrupted: the files written so far are complete; rerun the same command to resume"


if __name__ == "__main__":
    main()
