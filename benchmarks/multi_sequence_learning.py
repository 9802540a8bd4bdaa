"""Multi-sequence imperative learning, data-parallel: one sequence per torchrun rank, one shared model.

    torchrun --standalone --nproc-per-node 2 benchmarks/multi_sequence_learning.py SEQ_A SEQ_B \\
        --out runs/multi -c euroc -n 6 [--set learning.schedule=vo]

Rank r runs `run_sequence` (front-end, back-end, imperative learning, evaluation) on the r-th
sequence into OUT/<sequence name>. In every imperative iteration each rank solves its own PVGO and
computes its one-step gradient; the networks' gradients are averaged over the ranks and the safe
step is decided on the sum of their U* (learning/trainer.py, learning/distributed.py), so every rank
steps the same shared networks. A rerun resumes every rank from rank 0's checkpoint. Rank 0 prints
one row per sequence: U first / last and the VO / PVGO ATE before and after learning.
Without torchrun it runs the sequences one after another, each learning on its own (no sharing).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from islam_gtsam.config import load_config
from islam_gtsam.learning import distributed


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequences", nargs="+", type=Path, help="one sequence folder per rank")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("-c", "--config", default=None, help="preset (default: from each sequence's format)")
    p.add_argument("-n", "--iterations", type=int, default=4)
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--device", default="cpu", help="auto | cpu | cuda (nccl on CUDA, gloo on the CPU)")
    args = p.parse_args()
    import torch

    from islam_gtsam.data.detect import default_preset
    from islam_gtsam.pipeline import run_sequence

    torch.set_num_threads(1)
    ctx = distributed.init_from_env(args.device)
    if ctx.enabled and len(args.sequences) != ctx.world_size:
        raise SystemExit(f"give one sequence per rank: {len(args.sequences)} sequences, {ctx.world_size} ranks")
    mine = [args.sequences[ctx.rank]] if ctx.enabled else args.sequences
    overrides = dict(s.split("=", 1) for s in args.sets)
    overrides.update({"learning.iterations": str(args.iterations), "frontend.device": args.device})
    rows = []
    for seq in mine:
        cfg = load_config(args.config or default_preset(seq), overrides)
        res = run_sequence(seq, cfg, args.out / seq.resolve().name)
        m = json.loads((res.out_dir / "metrics.json").read_text())
        rows.append(
            {
                "sequence": seq.resolve().name,
                "learning": m.get("learning", {}),
                "ate_before": res.ate_before_m,
                "ate_after": res.ate_m,
            }
        )
    gathered = [rows]
    if ctx.enabled:
        import torch.distributed as dist

        gathered = [None] * ctx.world_size
        dist.all_gather_object(gathered, rows)
    if ctx.is_main:
        print("| sequence | iterations | U first | U last | VO ATE before / after [m] | PVGO ATE before / after [m] |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in (r for part in gathered for r in part):
            lr, b, a = r["learning"], r["ate_before"] or {}, r["ate_after"] or {}
            f = lambda d, k: f"{d[k]:.3f}" if isinstance(d.get(k), (int, float)) else "-"
            print(
                f"| {r['sequence']} | {lr.get('iterations', '-')} | {lr.get('U_first') or 0:.4g} | "
                f"{lr.get('U_last') or 0:.4g} | {f(b, 'VO')} / {f(a, 'VO')} | {f(b, 'PVGO')} / {f(a, 'PVGO')} |"
            )
    distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
