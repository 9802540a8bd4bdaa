"""The online run's front-end parts per frame pair, each against the implementation it replaced, in one run.

    PYTHONPATH=. ISLAM_DATA=../shared/data OMP_NUM_THREADS=1 .venv/bin/python benchmarks/online_frontend.py \\
        [--pairs 12] [--repeats 5]

Batch of one pair, as `run --online` runs them; thread CPU time (time.thread_time), the median over
--repeats of the mean per pair, one torch thread. Inputs are real: the EuRoC V1_01 excerpt's frames
(the flow and network inputs of StereoVO at the euroc preset's 640 x 448) and the EuRoC V1_02 IMU log
(200 Hz, 20 Hz camera intervals), with the shipped pose net and IMU denoiser.

Rows:
- epipolar refinement (posenet.epipolar_refine, the checkpoint's 8 steps at stride 2 after the multi-start)
  against the previous implementation (tests/frontend/_posenet_reference.py); max |difference| of the
  refined rotation vector (rad) and direction;
- preintegration of one camera interval (~13 samples) against the per-segment loop it replaced
  (tests/frontend/_preintegration_reference.py);
- the denoiser per pair: the previous online run's (the network over the pair and 1 s of context before it,
  two windows, at every pair) against the streaming one (frontend.imu.StreamingDenoiser: each window once,
  the cost amortized over the pairs; also its worst pair, the one that completes a window).

The machine is 2 shared cores; other jobs run beside this one: compare rows within one run only.
Not a test: it prints a table (markdown).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.data.sequence import ImuSamples
from islam_gtsam.frontend import posenet as PN
from islam_gtsam.frontend import preintegration as PI
from islam_gtsam.frontend.imu import StreamingDenoiser, build_imu_frontend
from islam_gtsam.frontend.imu_denoiser import denoise_sequence
from islam_gtsam.frontend.vo import build_vo
from islam_gtsam.learning.checkpoint import load_models
from tests.frontend import _posenet_reference as REF_PN
from tests.frontend import _preintegration_reference as REF_PI


def _cpu_ms(fn, n_items: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        times.append((time.thread_time() - t0) / n_items)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = Path(os.environ.get("ISLAM_DATA", ROOT.parent / "shared" / "data"))
    cfg = load_config("euroc", {"data.max_frames": args.pairs + 1})
    models = load_models(cfg, True, [])
    rows = []
    with torch.inference_mode():
        seq = open_sequence(data / "euroc" / "V1_01_easy_micro", cfg.data)
        vo = build_vo(cfg, seq, models.posenet)
        net = vo.posenet.eval()
        frames = [(left, right) for _, left, right in seq.frames(prefetch=0)]
        batch = [vo.pair_inputs(frames[k][0], frames[k + 1][0], frames[k][1]) for k in range(args.pairs)]
        _, _, h, w = batch[0].flow.shape
        pairs = []
        for inputs in batch:
            intr = PN.intrinsics_layer(inputs.K, h, w)
            pairs.append((inputs.flow, intr, *net.regress(inputs.flow, intr)))
        kw = dict(iterations=net.refine_iterations, stride=net.refine_stride)
        run = lambda fn: [fn(f, i, o, t, **kw) for f, i, o, t in pairs]
        new, ref = run(PN.epipolar_refine), run(REF_PN.epipolar_refine)
        d_om = max(float((a[0].double() - b[0].double()).abs().max()) for a, b in zip(new, ref))
        d_t = max(float((a[1].double() - b[1].double()).abs().max()) for a, b in zip(new, ref))
        ms_new = _cpu_ms(lambda: run(PN.epipolar_refine), len(pairs), args.repeats)
        ms_ref = _cpu_ms(lambda: run(REF_PN.epipolar_refine), len(pairs), args.repeats)
        rows.append(("epipolar refinement (pose net)", ms_ref, ms_new, f"omega {d_om:.1e} rad, t {d_t:.1e}"))

        raw = np.loadtxt(
            data / "euroc" / "V1_02_medium_40s" / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#"
        )
        imu = ImuSamples(raw[:2400, 0].astype(np.int64), raw[:2400, 1:4], raw[:2400, 4:7])
        t_cam = np.arange(imu.t_ns[0] + 1_050_000_000, imu.t_ns[-1] - 10**8, 50_000_000, dtype=np.int64)
        fe = build_imu_frontend(cfg, models.denoiser)
        g, a = fe.raw_tensors(imu)
        spans = []
        for k in range(len(t_cam) - 1):
            i0 = max(int(np.searchsorted(imu.t_ns, t_cam[k], side="right")) - 3, 0)
            i1 = int(np.searchsorted(imu.t_ns, t_cam[k + 1], side="left")) + 2
            spans.append((i0, i1, t_cam[k : k + 2]))

        def preint(integrate):
            PI_integrate, PI._integrate = PI._integrate, integrate
            try:
                for i0, i1, tc in spans[:40]:
                    PI.preintegrate(imu.t_ns[i0:i1], g[i0:i1], a[i0:i1], tc, None, None, 1e-7, 4e-6)
            finally:
                PI._integrate = PI_integrate

        ms_ref = _cpu_ms(lambda: preint(REF_PI._integrate), 40, args.repeats)
        ms_new = _cpu_ms(lambda: preint(PI._integrate), 40, args.repeats)
        rows.append(("preintegration of one interval", ms_ref, ms_new, "tests/frontend/test_preintegration_fast.py"))

        param = next(fe.denoiser.parameters())

        def context_denoiser():  # the previous online run: 1 s of context + the pair, at every pair
            for _i0, i1, tc in spans[:20]:
                lo = int(np.searchsorted(imu.t_ns, tc[0] - 1_000_000_000, side="left"))
                denoise_sequence(
                    fe.denoiser, g[lo:i1].to(param), a[lo:i1].to(param), fe.window, fe.context, smooth=True
                )

        per_pair = []

        def streaming():
            stream = StreamingDenoiser(fe, imu)
            per_pair.clear()
            for i0, i1, _ in spans:
                t0 = time.thread_time()
                stream.corrected(i0, i1)
                per_pair.append(time.thread_time() - t0)

        ms_ref = _cpu_ms(context_denoiser, 20, args.repeats)
        ms_new = _cpu_ms(streaming, len(spans), args.repeats)
        rows.append(("IMU denoiser per pair", ms_ref, ms_new, f"streaming worst pair {1e3 * max(per_pair):.1f} ms"))
    print("| part (per pair, batch of one) | previous ms CPU | now ms CPU | ratio | equality / note |")
    print("|---|---|---|---|---|")
    for name, before, after, note in rows:
        print(f"| {name} | {before:.2f} | {after:.2f} | {after / before:.2f} | {note} |")


if __name__ == "__main__":
    main()
