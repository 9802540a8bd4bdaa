"""Time and peak memory of imperative learning against the sequence length N.

Each N runs in its own process: the pipeline's first pass (`pipeline.learning_setup`: VO with the
inputs cached, IMU, PVGO solve), then `--iterations` imperative iterations (schedule 'alternate':
iteration 0 trains the pose network, 1 the IMU denoiser, ...). Peak resident memory is read from
/proc/self/status: VmHWM is reset after the first pass (`echo 5 > /proc/self/clear_refs`), so
'learning peak' is the peak of the learning iterations alone; 'process peak' is ru_maxrss.

Routes:
- batchwise (default): the one-step gradient as a vector-Jacobian product batch by batch
  (PipelineFrontend.backward);
- all_at_once: the earlier route, one forward with gradients over the whole sequence and one
  backward (the trainer's fallback for front-ends without `backward`).

    python benchmarks/learning_memory.py /work/cache/renders/SEQ --frames 100 200 400 800 \
        --width 640 --height 448 --iterations 2 [--route all_at_once] [--input-cache disk]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def worker(args) -> dict:
    import torch

    torch.set_num_threads(1)
    from islam_gtsam import pipeline
    from islam_gtsam.config import load_config

    overrides = {
        "data.image_width_px": args.width,
        "data.image_height_px": args.height,
        "data.max_frames": args.frames[0],
        "learning.iterations": args.iterations,
        "learning.input_cache": args.input_cache,
    }
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = value
    cfg = load_config(args.preset, overrides)
    t0 = time.perf_counter()
    setup = pipeline.learning_setup(Path(args.sequence), cfg)
    first_pass_s = time.perf_counter() - t0
    rss_first = _status_mb("VmRSS")
    peak_first = _status_mb("VmHWM")
    reset = _reset_peak()
    trainer = setup.trainer()
    if args.route == "all_at_once":
        setup.frontend.backward = None  # the trainer falls back to forward(train) + one backward
    times = []
    for _ in range(args.iterations):
        t, c = time.perf_counter(), time.process_time()
        row = trainer.step()
        times.append(
            {"trained": row["trained"], "s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "U": row["U"]}
        )
    return {
        "frames": len(setup.sequence),
        "route": args.route,
        "first_pass_s": first_pass_s,
        "rss_after_first_pass_mb": rss_first,
        "peak_first_pass_mb": peak_first,
        "learning_peak_mb": _status_mb("VmHWM") if reset else float("nan"),
        "process_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "cache_mb": setup.frontend.inputs.nbytes / 2**20,
        "cache_on_disk": setup.frontend.inputs.on_disk,
        "iterations": times,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence")
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 200, 400, 800])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=448)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--preset", default="synthetic")
    ap.add_argument("--route", choices=["batchwise", "all_at_once"], default="batchwise")
    ap.add_argument("--input-cache", choices=["auto", "memory", "disk"], default="auto")
    ap.add_argument("--set", action="append", default=[], help="extra config override key=value")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print("RESULT " + json.dumps(worker(args)), flush=True)
        return
    print(
        f"# imperative learning: time and memory against N ({args.sequence}, {args.width}x{args.height}, "
        f"route {args.route}, input cache {args.input_cache}, {args.iterations} iterations, 1 torch thread)"
    )
    print(
        "| N frames | first pass s | s / VO iteration (CPU s) | s / IMU iteration (CPU s) | RSS after first pass MB | "
        "learning peak RSS MB | process peak RSS MB | cached inputs MB |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.frames:
        cmd = [
            sys.executable,
            __file__,
            args.sequence,
            "--worker",
            "--frames",
            str(n),
            "--width",
            str(args.width),
            "--height",
            str(args.height),
            "--iterations",
            str(args.iterations),
            "--preset",
            args.preset,
            "--route",
            args.route,
            "--input-cache",
            args.input_cache,
        ] + [f"--set={s}" for s in args.set]
        proc = subprocess.run(
            cmd, capture_output=True, text=True, check=False, env={**os.environ, "OMP_NUM_THREADS": "1"}
        )
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["?"]
            print(f"| {n} | failed (rc {proc.returncode}: {tail[0][:120]}) | | | | | | |", flush=True)
            continue
        r = json.loads(lines[0][len("RESULT ") :])

        def per(kind: str, r: dict = r) -> str:
            its = [it for it in r["iterations"] if it["trained"] == kind]
            if not its:
                return "-"
            return f"{sum(it['s'] for it in its) / len(its):.1f} ({sum(it['cpu_s'] for it in its) / len(its):.1f})"

        disk = " (disk)" if r["cache_on_disk"] else ""
        print(
            f"| {r['frames']} | {r['first_pass_s']:.1f} | {per('vo')} | {per('imu')} | "
            f"{r['rss_after_first_pass_mb']:.0f} | {r['learning_peak_mb']:.0f} | {r['process_peak_mb']:.0f} | "
            f"{r['cache_mb']:.0f}{disk} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
