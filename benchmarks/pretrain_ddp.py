"""Data-parallel pretraining throughput: training samples per wall second at 1 and N torchrun ranks.

    torchrun --standalone --nproc-per-node 1 benchmarks/pretrain_ddp.py --part posenet --steps 60
    torchrun --standalone --nproc-per-node 2 benchmarks/pretrain_ddp.py --part posenet --steps 60

The training loops of `islam-gtsam pretrain` (pretraining/posenet.train, pretraining/imu.train)
with the full-size models and batches, on random inputs of the real shapes (the data generation is
not what is timed: every rank repeats it, see docs/scale.md). Rank 0 prints one table row: ranks,
steps, global batch, samples, wall time of the training loop, samples per second, last loss (the
same at any rank count, to float rounding: the ranks split each global batch).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from islam_gtsam.learning import distributed
from islam_gtsam.pretraining import data as pdata
from islam_gtsam.pretraining import imu as pretrain_imu
from islam_gtsam.pretraining import posenet as pretrain_posenet


def random_pairs(n: int, size: tuple[int, int], seed: int = 0) -> list[pdata.PairSample]:
    rng = np.random.default_rng(seed)
    w, h = size
    K = np.array([[w * 0.7, 0, w / 2], [0, w * 0.7, h / 2], [0, 0, 1]], np.float32)
    return [
        pdata.PairSample(
            rng.normal(0, 2, (2, h, w)).astype(np.float32),
            K,
            rng.normal(0, 0.02, 3).astype(np.float32),
            rng.normal(0, 0.1, 3).astype(np.float32),
            "gt",
        )
        for _ in range(n)
    ]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("posenet", "denoiser"), default="posenet")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--batch", type=int, default=32, help="global batch (split over the ranks)")
    p.add_argument("--size", default="80x56", help="posenet: flow grid WxH (a DIS pair size of pretraining)")
    args = p.parse_args()
    torch.set_num_threads(1)
    ctx = distributed.init_from_env("cpu")
    if args.part == "posenet":
        s = dataclasses.replace(pretrain_posenet.PoseNetSettings(), steps=args.steps, batch_size=args.batch)
        data = random_pairs(4 * args.batch, tuple(int(x) for x in args.size.split("x")))
        t0 = time.perf_counter()
        _, history = pretrain_posenet.train(data, s, seed=0)
    else:
        s = dataclasses.replace(
            pretrain_imu.DenoiserSettings(), steps=args.steps, batch_size=args.batch, sequences=2, duration_s=30.0
        )
        data = pretrain_imu.simulate(np.random.default_rng(0), s.sequences, s)
        t0 = time.perf_counter()
        _, history = pretrain_imu.train(data, s, seed=0)
    wall = time.perf_counter() - t0
    wall = max(distributed.broadcast_object(wall, ctx), wall)
    if ctx.is_main:
        samples = args.steps * args.batch
        print("| part | ranks | steps | global batch | samples | train wall [s] | samples/s | last loss |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        print(
            f"| {args.part} | {ctx.world_size} | {args.steps} | {args.batch} | {samples} | {wall:.1f} | "
            f"{samples / wall:.1f} | {history[-1]['loss']:.6f} |"
        )
    distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
