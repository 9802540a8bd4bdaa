"""Learning-rate sweep of imperative learning with the real pose network and IMU denoiser.

    .venv/bin/islam-gtsam synth /tmp/islam_lr_seq --profile room --duration-s 3 --width 320 --height 224 --seed 1
    .venv/bin/python benchmarks/learning_rate.py /tmp/islam_lr_seq [--iterations 12] [--lrs 3e-6 3e-5 3e-4 3e-3]

For every learning rate, fresh networks (same seed) are adapted for N imperative iterations on the
synthesized sequence (cached DIS flow / SGBM inputs, schedule 'alternate', one-step gradient, GTSAM
LM), and U and the VO / IMU / PVGO ATE before and after are printed as a markdown table. The
networks are whatever `--posenet` / `--denoiser` checkpoints give (default: freshly initialized).
"""

from __future__ import annotations

import argparse
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence")
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--lrs", type=float, nargs="+", default=[3e-6, 3e-5, 3e-4, 3e-3])
    ap.add_argument("--frames", type=int, default=0, help="use the first N frames (0 = all)")
    ap.add_argument("--posenet", default="", help="pose-net checkpoint (default: fresh, seeded)")
    ap.add_argument("--denoiser", default="", help="denoiser checkpoint (default: fresh, seeded)")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=224)
    args = ap.parse_args()
    torch.set_num_threads(1)

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import read_sequence
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import load_into
    from islam_gtsam.pipeline import learning_setup

    seq = read_sequence(args.sequence)
    if args.frames:
        seq = seq.subset(0, args.frames)
    print(
        f"# imperative learning-rate sweep: {seq.name}, {len(seq)} frames, {args.iterations} iterations, "
        f"schedule alternate, 1 thread CPU"
    )
    print("| lr | U first | U last | U min | ATE VO first -> last (m) | ATE IMU (m) | ATE PVGO (m) | s / it |")
    print("|---|---|---|---|---|---|---|---|")
    trainer = None
    for lr in args.lrs:
        cfg = load_config(
            "synthetic",
            {
                "data.image_width_px": args.width,
                "data.image_height_px": args.height,
                "learning.lr_vo": lr,
                "learning.lr_imu": lr,
                "learning.iterations": args.iterations,
            },
        )
        torch.manual_seed(0)
        posenet, denoiser = PoseNet(), ImuDenoiser()
        if args.posenet:
            load_into(posenet, args.posenet, "posenet")
        if args.denoiser:
            load_into(denoiser, args.denoiser, "imu_denoiser")
        if trainer is None:
            trainer = learning_setup(seq, cfg, posenet, denoiser).trainer()
            frontend = trainer.frontend
        else:  # reuse the cached inputs; fresh networks, optimizers and rows
            frontend.vo.posenet = posenet
            frontend.imu_frontend.denoiser = denoiser
            from islam_gtsam.learning.trainer import ImperativeTrainer

            trainer = ImperativeTrainer(
                frontend, trainer.extras, cfg.backend, cfg.learning, None, trainer.groundtruth, cfg.eval.ate_alignment
            )
        t0 = time.perf_counter()
        rows = trainer.run()
        per_it = (time.perf_counter() - t0) / max(1, len(rows))
        a, b = rows[0], rows[-1]

        def ate(key: str) -> str:
            return "n/a" if a[key] is None else f"{a[key]:.3f} -> {b[key]:.3f}"

        print(
            f"| {lr:g} | {a['U']:.4g} | {b['U']:.4g} | {min(r['U'] for r in rows):.4g} | {ate('ate_vo_m')} | "
            f"{ate('ate_imu_m')} | {ate('ate_pvgo_m')} | {per_it:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
