"""Data-parallel training on torch.distributed: `torchrun` ranks that split every batch.

    torchrun --standalone --nproc-per-node 2 -m islam_gtsam.cli pretrain --out pretrained   # one machine
    torchrun --nnodes 2 --node-rank R --rdzv-backend c10d --rdzv-endpoint HEAD:29500 \\
        --nproc-per-node 1 -m islam_gtsam.cli pretrain --out /shared/pretrained            # two machines

The scheme (docs/scale.md):
- every rank draws the SAME global batch from the same seeded generator and computes the loss on its
  own contiguous shard of it (`shard`); the loss of a shard is normalized by the global batch's
  counts (`weight_of_shard`), so the SUM of the ranks' gradients (`sum_gradients`, one all_reduce of
  a flat buffer) is exactly the gradient of the global batch: up to float rounding, an N-rank run is
  the 1-rank run, and every rank steps its optimizer with the same gradient, so the models stay
  identical (checked at the end with `assert_in_sync`);
- gloo on the CPU, nccl when the device is CUDA (`init_from_env`);
- checkpoints are written by rank 0 only (`is_main`); whether a model is resumed is decided on rank
  0 and broadcast (`broadcast_object`), so all ranks skip or train it together.

Without torchrun (no WORLD_SIZE in the environment) everything here is a no-op on one process and the
training code takes exactly its single-process path.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import torch

from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job: rank in [0, world_size), and the rank on its machine."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE = DistContext()


def context() -> DistContext:
    """The current job: from the initialized process group, else a single process."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    return SINGLE


def launched_by_torchrun() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init_from_env(device: str | torch.device = "cpu") -> DistContext:
    """Join the job torchrun started (RANK, WORLD_SIZE, MASTER_ADDR in the environment); a single
    process when there is none. gloo for the CPU, nccl for CUDA. Idempotent."""
    import torch.distributed as dist

    if not launched_by_torchrun():
        return SINGLE
    if dist.is_initialized():
        return context()
    device = torch.device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl" and not torch.cuda.is_available():
        raise IslamError("--device cuda under torchrun needs CUDA, which torch does not see here; use --device cpu")
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group(backend=backend)
    ctx = context()
    log.info("torch.distributed: rank %d of %d (%s)", ctx.rank, ctx.world_size, backend)
    return ctx


def shutdown() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def shard(n: int, ctx: DistContext) -> slice:
    """This rank's contiguous part of a global batch of n samples (sizes differ by at most one; a rank
    may get none when n < world_size)."""
    return slice(ctx.rank * n // ctx.world_size, (ctx.rank + 1) * n // ctx.world_size)


def weight_of_shard(n_shard: int, n_global: int) -> float:
    """Factor that turns a shard's mean loss into its share of the global batch's mean loss."""
    return n_shard / max(1, n_global)


def _params_with_grads(params: Iterable[torch.nn.Parameter]) -> list[torch.nn.Parameter]:
    return [p for p in params if p.requires_grad]


def sum_gradients(params: Iterable[torch.nn.Parameter], ctx: DistContext) -> None:
    """Replace every parameter's .grad by the sum over the ranks (one all_reduce of a flat buffer).

    A parameter without a gradient on a rank counts as zeros there (so all ranks agree on the set).
    """
    if not ctx.enabled:
        return
    import torch.distributed as dist

    ps = _params_with_grads(params)
    if not ps:
        return
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in ps])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    for p in ps:
        n = p.numel()
        g = flat[offset : offset + n].view_as(p)
        if p.grad is None:
            p.grad = g.clone()
        else:
            p.grad.copy_(g)
        offset += n


def average_gradients(params: Iterable[torch.nn.Parameter], ctx: DistContext) -> None:
    """Mean of the ranks' gradients (for losses each rank normalizes over its own data)."""
    if not ctx.enabled:
        return
    ps = _params_with_grads(params)
    sum_gradients(ps, ctx)
    for p in ps:
        if p.grad is not None:
            p.grad.div_(ctx.world_size)


def sum_scalar(x: float, ctx: DistContext) -> float:
    """Sum of a float over the ranks (e.g. the global batch's loss from the shards' shares)."""
    if not ctx.enabled:
        return float(x)
    import torch.distributed as dist

    t = torch.tensor([float(x)], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t.item())


def broadcast_object(obj: Any, ctx: DistContext, src: int = 0) -> Any:
    """Rank src's object on every rank (a decision, a report)."""
    if not ctx.enabled:
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        import torch.distributed as dist

        dist.barrier()


def assert_in_sync(module: torch.nn.Module, ctx: DistContext) -> None:
    """Raise when the ranks' copies of module have drifted apart (max and min of a checksum differ)."""
    if not ctx.enabled:
        return
    import torch.distributed as dist

    with torch.no_grad():
        s = torch.stack([p.detach().double().sum() for p in module.parameters()]).sum().reshape(1)
    hi, lo = s.clone(), s.clone()
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    if not torch.equal(hi, lo):
        raise RuntimeError(
            f"rank {ctx.rank}: the ranks' models differ after training (checksums {lo.item()} .. {hi.item()})"
        )
