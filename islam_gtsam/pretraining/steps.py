"""The optimisation loop shared by the pretraining of the pose network and of the IMU denoiser.

`train_steps` runs `steps` steps of: the caller's loss (on the whole batch, or on this rank's shard
under torchrun), zero grad, backward, the gradient sum over the ranks, gradient-norm clipping, the
optimizer and scheduler steps, a divergence check, the history row and the progress tick; then it
checks that the ranks agree and leaves the model in eval mode. `warmup_cosine` is the learning-rate
factor both use: a linear warm-up over the first 5 % of the steps, then a cosine decay to 5 %.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np
import torch

from islam_gtsam.learning import distributed

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]
# step -> (loss to back-propagate, or None when this rank's shard is empty; the global batch's loss; parts)
StepLoss = Callable[[int], tuple["torch.Tensor | None", float, dict[str, float]]]


def warmup_cosine(steps: int) -> Callable[[int], float]:
    """Learning-rate factor of step k: (k + 1) / warmup during the warm-up (steps // 20, at least 1),
    then 0.05 + 0.95 * (1 + cos(pi x)) / 2 with x going from 0 to 1 over the remaining steps."""
    warmup = max(1, steps // 20)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        x = (step - warmup) / max(1, steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * x))

    return factor


def train_steps(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
    steps: int,
    step_loss: StepLoss,
    name: str,
    ctx: distributed.DistContext,
    progress: Progress | None = None,
    progress_label: str = "",
    max_grad_norm: float = 5.0,
) -> list[dict[str, float]]:
    """Run the loop (module doc) and return one history row per step ({"step", "loss", **parts}).

    `name` labels the divergence error and the log line; a non-finite loss raises RuntimeError."""
    history: list[dict[str, float]] = []
    model.train()
    t0 = time.perf_counter()
    for step in range(steps):
        loss, loss_value, parts = step_loss(step)
        opt.zero_grad(set_to_none=True)
        if loss is not None:
            loss.backward()
        if ctx.enabled:
            distributed.sum_gradients(model.parameters(), ctx)  # = the global batch's gradient
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_grad_norm)
        opt.step()
        sched.step()
        if not math.isfinite(loss_value):
            raise RuntimeError(f"{name} pretraining diverged at step {step} (loss {loss_value})")
        history.append({"step": step, "loss": loss_value, **parts})
        if progress is not None:
            progress(progress_label or f"{name} train", step + 1, steps)
    log.info(
        "%s: %d steps in %.0f s, last loss %.4f",
        name,
        steps,
        time.perf_counter() - t0,
        float(np.mean([h["loss"] for h in history[-20:]])),
    )
    distributed.assert_in_sync(model, ctx)
    model.eval()
    return history
