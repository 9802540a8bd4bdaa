"""One-step versus unrolled bilevel gradients: agreement, wall time and peak memory, side by side.

    .venv/bin/python benchmarks/bilevel.py [--frames 15] [--ks 5 10 20] [--repeats 3] [--frontend tiny|real]

Every method runs in its own fresh subprocess (so peak RSS is its own), on the same problem:
- one-step/gtsam: GTSAM LM solve of P*, then U at fixed P* in torch and one backward;
- one-step/torch-K: the same torch Gauss-Newton as the unrolled runs, K steps without a tape,
  then the one-step backward (the paper's comparison: same solver, with and without unrolling);
- unrolled-K: K damped Gauss-Newton steps on the autograd tape, backward through all of them.
Front-ends: 'tiny' = a small MLP correcting the VO motion and the IMU deltas of a synthetic PVGO
built on the real EuRoC V1_01 ground truth (frames from 30 s in, seeded noise, mis-calibrated
start); 'real' = the pose network + IMU denoiser on cached DIS flow / SGBM inputs of the real
EuRoC V1_01 excerpt (euroc/V1_01_easy_micro).
Reported: cosine similarity and relative difference |g - g_ref| / |g_ref| of each gradient
against one-step/gtsam, the median wall time of (front-end forward + solve + backward), the
peak RSS of the worker process (each warmed up by one one-step/gtsam pass first, so the
libraries' own memory is the same in every row) and the bytes the autograd tape saves.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3  # kB on Linux


# ---------------------------------------------------------------- front-ends
def tiny_frontend(frames: int, seed: int):
    """A small differentiable front-end over a synthetic PVGO (MLP corrections of VO and IMU)."""
    import torch
    from torch import nn

    from islam_gtsam.frontend.measurements import Measurements
    from islam_gtsam.frontend.torch_lie import so3_exp
    from islam_gtsam.learning.measurements import ProblemExtras
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("euroc", frames, num_loops=0, seed=seed, start_index=600)
    pb = synth.problem

    class Tiny(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            torch.manual_seed(seed)
            self.vo = nn.Sequential(nn.Linear(6, 32), nn.Tanh(), nn.Linear(32, 6)).double()
            self.imu = nn.Sequential(nn.Linear(9, 32), nn.Tanh(), nn.Linear(32, 6)).double()
            for net in (self.vo, self.imu):  # a visibly mis-calibrated start
                nn.init.normal_(net[2].weight, std=0.02)
                nn.init.normal_(net[2].bias, std=0.02)

    model = Tiny()
    T_raw = torch.as_tensor(pb.T_vo)
    dR, dp, dv = (torch.as_tensor(x) for x in (pb.dR_imu, pb.dp_imu, pb.dv_imu))
    dt = torch.as_tensor(pb.dt_s)
    feats_vo = torch.cat([T_raw[:, :3, 3], T_raw[:, :3, :3].reshape(-1, 9)[:, [1, 2, 5]]], 1)
    feats_imu = torch.cat([dp, dv, dR.reshape(-1, 9)[:, [1, 2, 5]]], 1)

    def forward():
        c_vo = 0.1 * model.vo(feats_vo / 0.05)
        T = T_raw.clone()
        T[:, :3, :3] = T_raw[:, :3, :3] @ so3_exp(0.1 * c_vo[:, 3:])
        T[:, :3, 3] = T_raw[:, :3, 3] * torch.exp(c_vo[:, :3])
        c_imu = model.imu(feats_imu / 0.05)
        R = dR @ so3_exp(0.05 * c_imu[:, :3] * dt[:, None])
        return Measurements(
            dt,
            T,
            np.ones(frames - 1, bool),
            R,
            dp + 0.1 * c_imu[:, 3:] * dt[:, None] ** 2,
            dv + 0.2 * c_imu[:, 3:] * dt[:, None],
            cov_imu=torch.as_tensor(pb.cov_imu),
        )

    return forward, list(model.parameters()), ProblemExtras.from_problem(pb)


def real_frontend(frames: int, seed: int):
    """Pose net + denoiser (fresh, seeded) on cached inputs of the real EuRoC excerpt."""
    import torch

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import read_sequence
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.paths import data_root
    from islam_gtsam.pipeline import learning_setup

    seq = read_sequence(data_root() / "euroc/V1_01_easy_micro").subset(0, frames)
    cfg = load_config("euroc", {"data.image_width_px": 320, "data.image_height_px": 224})
    torch.manual_seed(seed)
    trainer = learning_setup(seq, cfg, PoseNet(), ImuDenoiser()).trainer()
    params = [p for m in trainer.modules.values() for p in m.parameters()]
    return (lambda: trainer.frontend.forward(frozenset({"vo", "imu"}))), params, trainer.extras


# ---------------------------------------------------------------- one method, in this process
def run_method(method: str, frontend: str, frames: int, repeats: int, seed: int) -> dict:
    import torch

    torch.set_num_threads(1)
    from islam_gtsam.backend import solve
    from islam_gtsam.config import BackendConfig
    from islam_gtsam.learning.measurements import to_problem
    from islam_gtsam.learning.one_step import one_step_objective
    from islam_gtsam.learning.unrolled import unrolled_objective

    forward, params, extras = (tiny_frontend if frontend == "tiny" else real_frontend)(frames, seed)
    cfg = BackendConfig(use_covariances=True, relative_tolerance=1e-12, max_iterations=100)
    kind, _, k = method.partition("-")
    K = int(k) if k else 0
    tape = {"bytes": 0}

    def pack(t):
        tape["bytes"] += t.numel() * t.element_size()
        return t

    def once() -> tuple[float, np.ndarray]:
        nonlocal kind
        for p in params:
            p.grad = None
        tape["bytes"] = 0
        t0 = time.perf_counter()
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            live = forward()
            problem = to_problem(live, extras)
            if kind == "onestep_gtsam":
                res = solve(problem, cfg)
                U = one_step_objective(problem, res.T_world_body, res.v_world, cfg, live).U
            elif kind == "onestep_torch":
                with torch.no_grad():
                    out = unrolled_objective(problem, cfg, K, live=live, differentiable=False)
                U = one_step_objective(problem, out.T_world_body, out.v_world, cfg, live).U
            else:
                U = unrolled_objective(problem, cfg, K, live=live).objective.U
        U.backward()
        elapsed = time.perf_counter() - t0
        return elapsed, torch.cat([p.grad.reshape(-1) for p in params if p.grad is not None]).numpy().copy()

    # warm-up with the cheapest method (lazy imports, first-call allocations), same in every worker
    saved = kind
    kind = "onestep_gtsam"
    once()
    kind = saved
    rss0 = _rss_mb()
    first_time, grad = once()
    peak = _peak_rss_mb()
    tape_mb = tape["bytes"] / 1e6
    times = [first_time] + [once()[0] for _ in range(repeats - 1)]
    return {
        "method": method,
        "grad": grad.tolist(),
        "time_s": statistics.median(times),
        "peak_rss_mb": peak,
        "rss_after_warmup_mb": rss0,
        "tape_mb": tape_mb,
    }


# ---------------------------------------------------------------- the table
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frontend", choices=["tiny", "real"], default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(run_method(args.worker, args.frontend, args.frames, args.repeats, args.seed)))
        return
    methods = ["onestep_gtsam"] + [f"onestep_torch-{k}" for k in args.ks] + [f"unrolled-{k}" for k in args.ks]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    results = {}
    for m in methods:
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            m,
            "--frames",
            str(args.frames),
            "--repeats",
            str(args.repeats),
            "--frontend",
            args.frontend,
            "--seed",
            str(args.seed),
        ]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if out.returncode != 0:
            sys.exit(f"{m} failed:\n{out.stderr[-3000:]}")
        results[m] = json.loads(out.stdout.strip().splitlines()[-1])
    ref = np.asarray(results["onestep_gtsam"]["grad"])
    print(
        f"# bilevel gradients: front-end '{args.frontend}', {args.frames} frames, median of {args.repeats}, "
        f"1 thread, CPU"
    )
    print("| method | cos vs one-step | rel. diff | time (s) | time / one-step | peak RSS (MB) | tape (MB) |")
    print("|---|---|---|---|---|---|---|")
    t_ref = results["onestep_gtsam"]["time_s"]
    for m in methods:
        r = results[m]
        g = np.asarray(r["grad"])
        cos = float(g @ ref / (np.linalg.norm(g) * np.linalg.norm(ref)))
        rel = float(np.linalg.norm(g - ref) / np.linalg.norm(ref))
        print(
            f"| {m} | {cos:.9f} | {rel:.2e} | {r['time_s']:.3f} | {r['time_s'] / t_ref:.1f}x | "
            f"{r['peak_rss_mb']:.0f} | {r['tape_mb']:.2f} |"
        )
    for k in args.ks:
        a, b = results[f"onestep_torch-{k}"], results[f"unrolled-{k}"]
        print(
            f"K={k}: unrolled / one-step (same torch solver) time {b['time_s'] / a['time_s']:.2f}x, "
            f"tape {b['tape_mb'] / max(a['tape_mb'], 1e-9):.0f}x"
        )


if __name__ == "__main__":
    main()
