"""Frame rate of each front-end module on the CPU (paper-size input, 640x448, 1/4 for pose/scale).

Measures, per frame pair: DIS optical flow and SGBM disparity at the working size, the pose
network at 1/4 resolution (batch 1, and batched as in VO.measure), the scale corrector (closed
form + robust Gauss-Newton refinement), the IMU module (denoiser + preintegration of a real
EuRoC log, per camera interval), and the whole VO pair (flow + disparity + masks + pose + scale).
Inputs are real frames (KITTI 06, resized) and the real EuRoC V1_02 IMU excerpt from ISLAM_DATA.

Usage:
    .venv/bin/python benchmarks/frontend_speed.py [--threads 2] [--repeats 20] [--json out.json]
Timings on a shared machine are noisy: report the command and the machine with them.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch


def _time(fn: Callable[[], object], repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(median wall seconds, median process CPU seconds) of one call.

    On a shared machine the wall time includes waiting for other jobs; the CPU time of this
    process does not (with 1 thread it is close to the wall time of an idle machine; with more
    threads it adds all threads' time, spin-waiting included).
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def _frames(data: Path, W: int, H: int):
    from islam_gtsam.frontend.vo import resize_to

    root = data / "kitti" / "06_frames"
    read = lambda n: resize_to(cv2.imread(str(root / f"kitti06-{n}.png"), cv2.IMREAD_GRAYSCALE), W, H)  # noqa: E731
    return read("12"), read("13"), read("12-R")


def run(threads: int, repeats: int) -> list[dict]:
    from islam_gtsam.data.sequence import ImuSamples, PinholeCamera
    from islam_gtsam.frontend.disparity import SGBMDisparity
    from islam_gtsam.frontend.flow import DISFlow
    from islam_gtsam.frontend.imu import ImuFrontend
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet, count_parameters, intrinsics_layer
    from islam_gtsam.frontend.scale import solve_scale
    from islam_gtsam.frontend.vo import PairInputs, StereoVO
    from islam_gtsam.paths import data_root

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    W, H, f = 640, 448, 4
    h, w = H // f, W // f
    data = data_root()
    left0, left1, right0 = _frames(data, W, H)
    rows: list[dict] = []

    def add(module: str, detail: str, timing: tuple[float, float], per: int = 1) -> None:
        wall, cpu = timing[0] / per, timing[1] / per
        rows.append({"module": module, "detail": detail, "ms_per_frame": 1e3 * wall, "frames_per_s": 1.0 / wall,
                     "cpu_ms_per_frame": 1e3 * cpu, "frames_per_cpu_s": 1.0 / max(cpu, 1e-9)})

    for preset in ("ultrafast", "fast", "medium"):
        dis = DISFlow(preset)
        add("flow", f"DIS {preset}, {W}x{H}", _time(lambda: dis.estimate(left0, left1), repeats))
    sgbm = SGBMDisparity()
    add("disparity", f"SGBM at {W // 2}x{H // 2}, 128 px range", _time(lambda: sgbm.estimate(left0, right0), repeats))

    net = PoseNet().eval()
    K = torch.tensor([[[w * 0.9, 0, w / 2], [0, h * 0.9, h / 2], [0, 0, 1.0]]])
    flow1 = torch.randn(1, 2, h, w)
    with torch.inference_mode():
        add("pose net", f"{count_parameters(net) / 1e6:.2f} M params, {w}x{h}, batch 1",
            _time(lambda: net(flow1, intrinsics_layer(K, h, w)), repeats))
        B = 16
        flowB, KB = torch.randn(B, 2, h, w), K.expand(B, 3, 3)
        add("pose net", f"{w}x{h}, batch {B} (per frame)",
            _time(lambda: net(flowB, intrinsics_layer(KB, h, w)), max(3, repeats // 4)), per=B)

    cam = PinholeCamera(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370)
    vo = StereoVO(cam, 0.53715, np.eye(4), DISFlow("medium"), sgbm, net)
    inputs = vo.pair_inputs(left0, left1, right0)
    R, tau = torch.eye(3)[None], torch.tensor([[0.0, 0.0, -1.0]])
    mask = inputs.edges & torch.isfinite(inputs.depth)
    for iters in (0, 8):
        add("scale", f"{w}x{h}, {int(mask.sum())} px, {iters} robust GN steps",
            _time(lambda: solve_scale(inputs.flow, inputs.depth, mask, inputs.K, R, tau, refine_iterations=iters,
                                      robust="cauchy" if iters else "none", robust_scale_px=0.25), repeats))

    raw = np.loadtxt(data / "euroc" / "V1_02_medium_40s" / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = ImuSamples(raw[:, 0].astype(np.int64), raw[:, 1:4], raw[:, 4:7])
    t_cam = np.arange(imu.t_ns[0] + 1_000_000, imu.t_ns[-1] - 10**8, 50_000_000, dtype=np.int64)  # 20 Hz
    n_pairs = len(t_cam) - 1
    plain = ImuFrontend(None)
    add("IMU", f"preintegration + cov, {n_pairs} intervals of 50 ms (per interval)",
        _time(lambda: plain.measure(imu, t_cam), max(3, repeats // 4)), per=n_pairs)
    learned = ImuFrontend(ImuDenoiser())
    with torch.inference_mode():
        add("IMU", f"denoiser + preintegration + cov, {len(imu)} samples (per interval)",
            _time(lambda: learned.measure(imu, t_cam), max(3, repeats // 4)), per=n_pairs)

    def vo_pair():
        pi = vo.pair_inputs(left0, left1, right0)
        with torch.inference_mode():
            vo.forward(PairInputs.stack([pi]), torch.tensor([0.1]))

    add("VO pair", "flow (DIS medium) + disparity + masks + pose + scale", _time(vo_pair, max(3, repeats // 2)))
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| module | configuration | wall ms / frame | frames / s (wall) | CPU ms / frame | frames / CPU-s |",
             "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r['module']} | {r['detail']} | {r['ms_per_frame']:.2f} | {r['frames_per_s']:.1f} | "
              f"{r['cpu_ms_per_frame']:.2f} | {r['frames_per_cpu_s']:.1f} |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads (default 2 cores)")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per module (median reported)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows (and provenance) here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = run(args.threads, args.repeats)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"front-end speed, {args.threads} threads, {os.cpu_count()} CPUs ({platform.machine()}), "
          f"load average {load:.1f}, torch {torch.__version__}, OpenCV {cv2.__version__}")
    print(format_table(rows))
    if args.json:
        from islam_gtsam.io_utils import provenance, write_json_atomic

        write_json_atomic(args.json, {"threads": args.threads, "rows": rows, "provenance": provenance()})


if __name__ == "__main__":
    main()
