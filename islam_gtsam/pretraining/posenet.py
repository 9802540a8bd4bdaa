"""Supervised pretraining of the pose network on procedural synthetic pairs (pretrain_data.py).

Loss (TartanVO's up-to-scale loss): w_rot * |omega_hat - omega| + |t_hat - t / |t||, the
rotation vector in rad and the unit translation direction; scale is not learned (the stereo
scale corrector supplies it). Pairs whose translation is under `MIN_TRANSLATION_M` carry no
direction and only train the rotation.

Augmentation at no render cost: horizontal and vertical mirroring of the flow field with the
matching change of intrinsics and motion (x -> -x: omega -> (wx, -wy, -wz), t -> (-tx, ty, tz)).

Only the regression (`PoseNet.regress`) is trained; the model is saved with its epipolar
refinement switched on (`refine_iterations`, `refine_stride` in its model_config), which has no
weights and polishes the regressed motion against the flow at run time (frontend/posenet.py).

The per-pixel weight head of the refinement (`PoseNet(weight_head=True)`) is trained afterwards and
alone, through the refinement, from a trained checkpoint (`train_weight_head`, `pretrain_weight_head`,
`islam-gtsam pretrain-weight-head`); `refinement_sensitivity` measures how strongly the refined pose
depends on the network's output, the weights and the parameters.

Evaluation (`evaluate`): rotation error = angle of R_hat^T R (deg), direction error = angle
between t_hat and t (deg), of the model as it runs and of its regression alone, against two
trivial baselines that need no flow: zero motion (identity rotation; its direction is undefined,
so the untrained prior's +z is used) and the mean motion of the training set (mean rotation
vector, mean unit direction).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.posenet import PoseNet, epipolar_refine, intrinsics_layer
from islam_gtsam.frontend.torch_lie import so3_exp
from islam_gtsam.io_utils import provenance
from islam_gtsam.learning import distributed
from islam_gtsam.learning.checkpoint import load_checkpoint, plain, save_checkpoint
from islam_gtsam.pretraining import data as pdata
from islam_gtsam.pretraining.steps import train_steps, warmup_cosine

log = logging.getLogger(__name__)

MIN_TRANSLATION_M = 2e-3
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class PoseNetSettings:
    """How much synthetic data, which model, how long to train (docs/pretraining.md says why)."""

    scenes: int = 60  # procedural scenes (room flights / street drives)
    street_fraction: float = 0.5
    gt_pairs: int = 8000  # degraded geometric-flow pairs (cheap: ~25 ms each)
    dis_pairs: int = 320  # DIS pairs at reduced working sizes (two renders each: ~0.3 s)
    dis_q_sizes: tuple[tuple[int, int], ...] = ((80, 56), (96, 64), (160, 48))
    eval_scenes: int = 8
    eval_pairs: int = 24  # held-out DIS pairs at the working resolution
    eval_q_size: tuple[int, int] = (160, 112)
    eval_gt_pairs: int = 48  # held-out degraded geometric pairs (the analytic-vs-DIS gap)
    channels: tuple[int, ...] = (16, 32, 64, 96, 128)
    hidden: int = 96
    steps: int = 1200
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    w_rot: float = 10.0
    refine_iterations: int = 8  # PoseNet's epipolar refinement at run time (not trained through)
    refine_stride: int = 2


@dataclass(frozen=True)
class WeightHeadSettings:
    """Pretraining of the confidence head alone, THROUGH the refinement, from a trained PoseNet
    (`train_weight_head`; docs/pretraining.md): a short run on a small cached set of pairs."""

    scenes: int = 16
    gt_pairs: int = 384  # degraded geometric pairs (cheap; drawn first from the data stream)
    dis_pairs: int = 96  # DIS pairs at the reduced sizes of PoseNetSettings.dis_q_sizes
    sources: tuple[str, ...] = ("dis",)  # which pairs train the head: with the geometric ones too, the
    # held-out DIS result got worse (docs/pretraining.md)
    steps: int = 200
    batch_size: int = 8
    lr: float = 3e-3
    rot_scale_rad: float = 1e-3  # `refined_pose_loss` widths: errors far above them weigh little
    dir_scale: float = 5e-2


# ---------------------------------------------------------------------------------------- data
def _scene_kinds(rng: np.random.Generator, n: int, street_fraction: float) -> list[str]:
    n_street = int(round(n * street_fraction))
    kinds = ["street"] * n_street + ["room"] * (n - n_street)
    rng.shuffle(kinds)
    return kinds


def make_scenes(
    rng: np.random.Generator, n: int, street_fraction: float, scenes_per_texture: int = 8
) -> list[pdata.Scene]:
    """n procedural scenes; one texture bank is shared by `scenes_per_texture` scenes (textures cost ~1 s)."""
    scenes, textures = [], None
    for i, kind in enumerate(_scene_kinds(rng, n, street_fraction)):
        if i % scenes_per_texture == 0:
            textures = pdata.make_textures(rng)
        assert textures is not None  # made at i = 0
        scenes.append(pdata.make_scene(rng, kind, textures))
    return scenes


def generate_pairs(
    rng: np.random.Generator,
    scenes: list[pdata.Scene],
    n_gt: int,
    n_dis: int,
    dis_q_sizes: tuple[tuple[int, int], ...],
    progress: Progress | None = None,
    stage: str = "posenet data",
) -> list[pdata.PairSample]:
    """n_gt degraded-geometric-flow pairs (random 1/4 sizes) and n_dis DIS pairs, over the scenes round-robin."""
    dis = pdata.configured_flow() if n_dis else None
    out: list[pdata.PairSample] = []
    total = n_gt + n_dis
    for i in range(total):
        scene = scenes[i % len(scenes)]
        if i < n_gt:
            size = pdata.Q_SIZES[int(rng.choice(len(pdata.Q_SIZES), p=pdata.Q_SIZE_WEIGHTS))]
            out.append(pdata.sample_gt_pair(rng, scene, size))
        else:
            size = dis_q_sizes[int(rng.integers(0, len(dis_q_sizes)))]
            assert dis is not None  # n_dis > 0 here
            out.append(pdata.sample_dis_pair(rng, scene, size, dis))
        if progress is not None:
            progress(stage, i + 1, total)
    return out


def generate_eval_pairs(
    rng: np.random.Generator, settings: PoseNetSettings, progress: Progress | None = None
) -> list[pdata.PairSample]:
    """Held-out pairs from scenes of their own seed stream: DIS pairs at the working resolution
    (the headline metrics), then degraded geometric pairs of the same scenes (the domain gap)."""
    scenes = make_scenes(rng, settings.eval_scenes, 0.5)
    pairs = generate_pairs(rng, scenes, 0, settings.eval_pairs, (settings.eval_q_size,), progress, "posenet eval data")
    for i in range(settings.eval_gt_pairs):
        pairs.append(pdata.sample_gt_pair(rng, scenes[i % len(scenes)], settings.eval_q_size))
    return pairs


def _buckets(pairs: list[pdata.PairSample]) -> dict[tuple[int, int], list[int]]:
    out: dict[tuple[int, int], list[int]] = {}
    for i, p in enumerate(pairs):
        out.setdefault(p.flow.shape[1:], []).append(i)
    return out


def mirror(batch: dict[str, torch.Tensor], horizontal: torch.Tensor, vertical: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mirror the selected samples of a batch (bool masks [B]) horizontally / vertically.

    Mirroring x -> -x flips the flow field left-right and negates du; cx -> w - 1 - cx; the
    motion is conjugated by diag(-1, 1, 1): omega -> (wx, -wy, -wz), t -> (-tx, ty, tz). Same for y.
    """
    flow, K, omega, t = (batch[k].clone() for k in ("flow", "K", "omega", "t"))
    h, w = flow.shape[-2:]
    for axis, mask in ((0, horizontal), (1, vertical)):
        if not bool(mask.any()):
            continue
        dim = 3 if axis == 0 else 2
        flow[mask] = flow[mask].flip(dim)
        flow[mask, axis] = -flow[mask, axis]
        size = w if axis == 0 else h
        K[mask, axis, 2] = size - 1 - K[mask, axis, 2]
        sign = torch.ones(3)
        sign[[a for a in range(3) if a != axis]] = -1.0
        omega[mask] = omega[mask] * sign
        t[mask, axis] = -t[mask, axis]
    return {"flow": flow, "K": K, "omega": omega, "t": t}


def _sample_batch(rng: np.random.Generator, buckets: list, weights: np.ndarray, pairs: list, batch_size: int) -> dict:
    """One training batch: a bucket (pairs of one size) drawn by its share, then up to batch_size of its
    pairs, each mirrored left-right and/or up-down at random."""
    bucket = buckets[int(rng.choice(len(buckets), p=weights / weights.sum()))]
    idx = rng.choice(bucket, size=min(batch_size, len(bucket)), replace=False)
    batch = pdata.stack_pairs([pairs[i] for i in idx])
    n = len(idx)
    return mirror(batch, torch.from_numpy(rng.random(n) < 0.5), torch.from_numpy(rng.random(n) < 0.5))


# ---------------------------------------------------------------------------------------- loss, metrics
def unit(t: torch.Tensor) -> torch.Tensor:
    return t / t.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def pose_loss(
    omega_hat: torch.Tensor,
    t_hat: torch.Tensor,
    omega: torch.Tensor,
    t: torch.Tensor,
    w_rot: float,
    norm: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """w_rot |omega_hat - omega| + |t_hat - unit(t)| (mean over the batch; direction only where |t| is usable).

    norm: (samples, samples with a usable |t|) of the global batch when this batch is one rank's
    shard of it (learning/distributed.py): the shards' losses then add up to the global batch's.
    """
    rot = (omega_hat - omega).norm(dim=-1)
    has_t = t.norm(dim=-1) > MIN_TRANSLATION_M
    direction = (t_hat - unit(t)).norm(dim=-1) * has_t
    if norm is not None:
        rot_term, dir_term = rot.sum() / max(1, norm[0]), direction.sum() / max(1, norm[1])
        loss = w_rot * rot_term + dir_term
        return loss, {"rot_rad": rot_term.item(), "dir": dir_term.item()}
    loss = w_rot * rot.mean() + direction.sum() / has_t.sum().clamp_min(1)
    with torch.no_grad():
        parts = {"rot_rad": rot.mean().item(), "dir": (direction.sum() / has_t.sum().clamp_min(1)).item()}
    return loss, parts


def _shard_loss(
    model: PoseNet, batch: dict[str, torch.Tensor], settings: PoseNetSettings, ctx: distributed.DistContext
) -> tuple[torch.Tensor | None, dict[str, float]]:
    """This rank's share of the global batch's pose loss (None when its shard is empty) and the global
    batch's loss parts (summed over the ranks)."""
    n = batch["flow"].shape[0]
    n_t = int((batch["t"].norm(dim=-1) > MIN_TRANSLATION_M).sum())
    local = {k: v[distributed.shard(n, ctx)] for k, v in batch.items()}
    loss, parts = None, {"rot_rad": 0.0, "dir": 0.0}
    if local["flow"].shape[0]:
        h, w = local["flow"].shape[-2:]
        omega_hat, t_hat = model.regress(local["flow"], intrinsics_layer(local["K"], h, w))
        loss, parts = pose_loss(omega_hat, t_hat, local["omega"], local["t"], settings.w_rot, norm=(n, n_t))
    parts = {k: distributed.sum_scalar(v, ctx) for k, v in parts.items()}
    return loss, parts


def refined_pose_loss(
    omega_hat: torch.Tensor,
    t_hat: torch.Tensor,
    omega: torch.Tensor,
    t: torch.Tensor,
    rot_scale_rad: float,
    dir_scale: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """mean of log(1 + |omega_hat - omega| / rot_scale) + log(1 + |t_hat - unit(t)| / dir_scale) (direction only
    where |t| is usable): a robust loss for the refined pose. Its gradient 1 / (scale + error) favours the
    precision of the pairs the refinement gets nearly right; a pair in the wrong basin of the epipolar
    error (tens of degrees off), which per-pixel weights cannot repair, weighs little."""
    rot = (omega_hat - omega).norm(dim=-1)
    has_t = t.norm(dim=-1) > MIN_TRANSLATION_M
    direction = (t_hat - unit(t)).norm(dim=-1)
    loss = torch.log1p(rot / rot_scale_rad).mean() + (
        torch.log1p(direction / dir_scale) * has_t
    ).sum() / has_t.sum().clamp_min(1)
    with torch.no_grad():
        parts = {"rot_rad": rot.mean().item(), "dir": (direction * has_t).sum().item() / max(1, int(has_t.sum()))}
    return loss, parts


def rotation_error_deg(omega_hat: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
    """Angle of R_hat^T R in degrees, [B]."""
    R = so3_exp(omega_hat.double()).transpose(-1, -2) @ so3_exp(omega.double())
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


def direction_error_deg(t_hat: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Angle between two directions in degrees, [B]."""
    cos = (unit(t_hat.double()) * unit(t.double())).sum(-1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


def mean_motion(pairs: list[pdata.PairSample]) -> tuple[np.ndarray, np.ndarray]:
    """Mean rotation vector and mean unit direction of a set of pairs (the 'mean motion' baseline)."""
    omega = np.mean([p.omega for p in pairs], 0)
    dirs = np.array([p.t / np.linalg.norm(p.t) for p in pairs if np.linalg.norm(p.t) > MIN_TRANSLATION_M])
    d = dirs.mean(0)
    return omega, d / max(np.linalg.norm(d), 1e-9)


def _summary(err: torch.Tensor) -> dict[str, float]:
    return {"mean": float(err.mean()), "median": float(err.median())}


def _predict(model: PoseNet, pairs: list[pdata.PairSample]) -> dict[str, torch.Tensor]:
    """Truth and predictions of the model (as it runs) and of its regression alone, in pair order."""
    out = {k: torch.zeros(len(pairs), 3) for k in ("omega", "t", "omega_hat", "t_hat", "omega_reg", "t_reg")}
    for idx in _buckets(pairs).values():
        b = pdata.stack_pairs([pairs[i] for i in idx])
        h, w = b["flow"].shape[-2:]
        intr = intrinsics_layer(b["K"], h, w)
        o_reg, t_reg = model.regress(b["flow"], intr)
        o, t = model(b["flow"], intr)
        for k, v in (
            ("omega", b["omega"]),
            ("t", b["t"]),
            ("omega_hat", o),
            ("t_hat", t),
            ("omega_reg", o_reg),
            ("t_reg", t_reg),
        ):
            out[k][idx] = v.float()
    return out


def _errors(omega_hat, t_hat, omega, t) -> dict[str, dict[str, float]]:
    has_t = t.norm(dim=-1) > MIN_TRANSLATION_M
    return {
        "rotation_deg": _summary(rotation_error_deg(omega_hat, omega)),
        "direction_deg": _summary(direction_error_deg(t_hat[has_t], t[has_t])),
    }


@torch.no_grad()
def evaluate(
    model: PoseNet, pairs: list[pdata.PairSample], mean_omega: np.ndarray, mean_dir: np.ndarray
) -> dict[str, dict[str, dict[str, float]]]:
    """Rotation / direction errors (deg, mean and median) of the model and of the trivial baselines.

    Headline keys ('model': as it runs, with its refinement; 'regression': the network alone;
    'zero_motion', 'mean_motion'; 'large_motion': the model on pairs translating > 0.1 m) are over
    the DIS pairs when there are any (what the pipeline feeds), else over all. 'geometric_flow' holds
    the model and regression on the degraded geometric pairs, if any: the analytic-vs-DIS gap.
    """
    model.eval()
    p = _predict(model, pairs)
    is_dis = torch.tensor([q.source == "dis" for q in pairs])
    head = is_dis if bool(is_dis.any()) else torch.ones(len(pairs), dtype=torch.bool)
    omega, t = p["omega"][head], p["t"][head]
    B = len(omega)
    zero = torch.zeros(B, 3)
    forward = torch.tensor([0.0, 0.0, 1.0]).expand(B, 3)
    mo = torch.as_tensor(mean_omega, dtype=torch.float32).expand(B, 3)
    md = torch.as_tensor(mean_dir, dtype=torch.float32).expand(B, 3)
    out: dict = {}
    for name, (oo, tt) in {
        "model": (p["omega_hat"][head], p["t_hat"][head]),
        "regression": (p["omega_reg"][head], p["t_reg"][head]),
        "zero_motion": (zero, forward),
        "mean_motion": (mo, md),
    }.items():
        out[name] = _errors(oo, tt, omega, t)
    large = t.norm(dim=-1) > 0.1
    if bool(large.any()):
        out["large_motion"] = {
            "count": int(large.sum()),
            **_errors(p["omega_hat"][head][large], p["t_hat"][head][large], omega[large], t[large]),
        }
    out["pairs"] = {
        "count": B,
        "true_rotation_deg": _summary(torch.rad2deg(omega.norm(dim=-1))),
        "true_translation_m": _summary(t.norm(dim=-1)),
    }
    geo = torch.tensor([q.source == "gt" for q in pairs]) & ~head
    if bool(geo.any()):
        out["geometric_flow"] = {
            "count": int(geo.sum()),
            "model": _errors(p["omega_hat"][geo], p["t_hat"][geo], p["omega"][geo], p["t"][geo]),
            "regression": _errors(p["omega_reg"][geo], p["t_reg"][geo], p["omega"][geo], p["t"][geo]),
        }
    return out


# ---------------------------------------------------------------------------------------- training
def train(
    pairs: list[pdata.PairSample], settings: PoseNetSettings, seed: int, progress: Progress | None = None
) -> tuple[PoseNet, list[dict[str, float]]]:
    """Train a fresh PoseNet(settings.channels, settings.hidden, refinement) on `pairs`; deterministic given seed.

    Each step draws one size bucket (with probability proportional to its size) and a batch from it.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = PoseNet(tuple(settings.channels), settings.hidden, settings.refine_iterations, settings.refine_stride)
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(settings.steps))  # linear warm-up, cosine to 5 %
    buckets = list(_buckets(pairs).values())
    weights = np.array([len(b) for b in buckets], dtype=np.float64)
    ctx = distributed.context()  # under torchrun: every rank draws the same batch and trains on its shard

    def step_loss(step: int) -> tuple[torch.Tensor | None, float, dict[str, float]]:
        batch = _sample_batch(rng, buckets, weights, pairs, settings.batch_size)
        if ctx.enabled:
            shard_loss, parts = _shard_loss(model, batch, settings, ctx)
            return shard_loss, settings.w_rot * parts["rot_rad"] + parts["dir"], parts
        h, w = batch["flow"].shape[-2:]
        # the regression is trained; the refinement layer has no weights and would only slow this down
        omega_hat, t_hat = model.regress(batch["flow"], intrinsics_layer(batch["K"], h, w))
        loss, parts = pose_loss(omega_hat, t_hat, batch["omega"], batch["t"], settings.w_rot)
        return loss, loss.item(), parts

    history = train_steps(model, opt, sched, settings.steps, step_loss, "posenet", ctx, progress)
    return model, history


def train_weight_head(
    model: PoseNet,
    pairs: list[pdata.PairSample],
    settings: WeightHeadSettings,
    seed: int,
    progress: Progress | None = None,
) -> tuple[PoseNet, list[dict[str, float]]]:
    """Train `model.weight_head` only (the regression frozen) through the epipolar refinement.

    The loss is `refined_pose_loss` of the REFINED pose, so the head learns which pixels' flow to trust
    for the geometry; the regression's weights are left as they were. Deterministic given seed.
    """
    if model.weight_head is None or not model.refine_iterations:
        raise ValueError("train_weight_head needs a PoseNet with weight_head=True and refine_iterations > 0")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("weight_head."))
    params = list(model.weight_head.parameters())
    opt = torch.optim.Adam(params, lr=settings.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * k / max(1, settings.steps)))
    )
    buckets = list(_buckets(pairs).values())
    weights = np.array([len(b) for b in buckets], dtype=np.float64)
    history: list[dict[str, float]] = []
    model.eval()  # no batch norm / dropout anywhere; eval only documents that the regression is fixed
    t0 = time.perf_counter()
    for step in range(settings.steps):
        batch = _sample_batch(rng, buckets, weights, pairs, settings.batch_size)
        h, w = batch["flow"].shape[-2:]
        omega_hat, t_hat = model(batch["flow"], intrinsics_layer(batch["K"], h, w))
        loss, parts = refined_pose_loss(
            omega_hat, t_hat, batch["omega"], batch["t"], settings.rot_scale_rad, settings.dir_scale
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        if not math.isfinite(loss.item()):
            raise RuntimeError(f"weight-head pretraining diverged at step {step} (loss {float(loss)})")
        history.append({"step": step, "loss": loss.item(), **parts})
        if progress is not None:
            progress("posenet weight head", step + 1, settings.steps)
    for p in model.parameters():
        p.requires_grad_(True)
    log.info(
        "posenet weight head: %d steps in %.0f s, last loss %.4f",
        settings.steps,
        time.perf_counter() - t0,
        float(np.mean([h["loss"] for h in history[-20:]])),
    )
    return model, history


def refinement_sensitivity(model: PoseNet, pairs: list[pdata.PairSample]) -> dict[str, dict[str, float]]:
    """How strongly the refined pose (omega, t_unit) [6] depends on what is learned, per pair (median, max):

    - 'd_pose_d_network_output': Frobenius norm of d(refined) / d(regressed omega, t_unit) [6 x 6];
    - 'd_pose_d_weights': of d(refined) / d(per-pixel weights) [6 x h*w] (needs a refinement);
    - 'd_pose_d_regression_params', 'd_pose_d_head_params': of d(refined) / d(parameters) of the
      regression and of the confidence head (the paths a one-step gradient can take).
    Float64 Jacobians by reverse mode, one pair at a time at its own size.
    """
    out: dict[str, list[float]] = {}
    head = [p for n, p in model.named_parameters() if n.startswith("weight_head.")]
    reg = [p for n, p in model.named_parameters() if not n.startswith("weight_head.")]
    for pair in pairs:
        b = pdata.stack_pairs([pair])
        h, w = b["flow"].shape[-2:]
        flow, intr = b["flow"], intrinsics_layer(b["K"], h, w)
        with torch.no_grad():
            o0, t0 = model.regress(flow, intr)
            conf = model.confidence(flow, intr)
        o0, t0 = o0.double().requires_grad_(), t0.double().requires_grad_()
        wts = (torch.ones(1, 1, h, w, dtype=torch.float64) if conf is None else conf.double()).requires_grad_()
        o, t = epipolar_refine(
            flow.double(), intr.double(), o0, t0, model.refine_iterations, stride=model.refine_stride, weights=wts
        )
        y = torch.cat([o, t], -1)[0]
        o_m, t_m = model(flow, intr)
        y_m = torch.cat([o_m, t_m], -1)[0]
        rows: dict[str, list[float]] = {
            k: []
            for k in (
                "d_pose_d_network_output",
                "d_pose_d_weights",
                "d_pose_d_regression_params",
                "d_pose_d_head_params",
            )
        }
        for i in range(6):
            g_o, g_t, g_w = torch.autograd.grad(y[i], (o0, t0, wts), retain_graph=True)
            rows["d_pose_d_network_output"].append(float(torch.cat([g_o, g_t], -1).square().sum()))
            rows["d_pose_d_weights"].append(float(g_w.square().sum()))
            grads = torch.autograd.grad(y_m[i], reg + head, retain_graph=True, allow_unused=True)
            sq = [0.0 if g is None else float(g.double().square().sum()) for g in grads]
            rows["d_pose_d_regression_params"].append(sum(sq[: len(reg)]))
            rows["d_pose_d_head_params"].append(sum(sq[len(reg) :]))
        for k, v in rows.items():
            out.setdefault(k, []).append(math.sqrt(sum(v)))
    return {k: {"median": float(np.median(v)), "max": float(np.max(v))} for k, v in out.items()}


def _with_fresh_weight_head(payload: dict[str, Any], source: str | Path) -> PoseNet:
    """The checkpoint's PoseNet (its regression weights) with a fresh confidence head."""
    config = dict(payload.get("model_config") or {})
    config["channels"] = tuple(config.get("channels", PoseNet().config["channels"]))
    config["weight_head"] = True
    if not config.get("refine_iterations"):
        raise IslamError(
            f"checkpoint {source} has no epipolar refinement (refine_iterations 0): "
            "a weight head needs one; give a refined posenet.pt"
        )
    model = PoseNet(**config)
    regression = {k: v for k, v in payload["state_dict"].items() if not k.startswith("weight_head.")}
    missing, unexpected = model.load_state_dict(regression, strict=False)
    if unexpected or any(not k.startswith("weight_head.") for k in missing):
        raise IslamError(f"checkpoint {source} does not fit PoseNet({config}); was it made with another version?")
    return model


def pretrain_weight_head(
    source: str | Path,
    out: str | Path,
    seed: int = 0,
    settings: WeightHeadSettings = WeightHeadSettings(),
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Add a confidence head to the PoseNet checkpoint `source`, train it (`train_weight_head`) and save to `out`.

    Data: `settings.scenes` procedural scenes of the seed's 'posenet_data' stream (the stream the
    regression was trained on; never a recorded ground truth); held-out: the 'posenet_eval' pairs of
    `islam-gtsam pretrain` with the same seed, so the before / after metrics compare with its report.
    A head already in `source` is replaced by a fresh one (the run is deterministic). Returns the report,
    also stored in the checkpoint's meta["weight_head"].
    """
    payload = load_checkpoint(source, "posenet")
    model = _with_fresh_weight_head(payload, source)
    t0 = time.perf_counter()
    pairs, eval_pairs = _weight_head_pairs(seed, settings, progress)
    t_data = time.perf_counter() - t0
    train_pairs = [p for p in pairs if p.source in settings.sources]
    if not train_pairs:
        raise IslamError(f"no training pairs of sources {settings.sources}; use 'gt' and/or 'dis' with pairs > 0")
    old_report = dict(payload.get("meta", {}).get("report") or {})
    mean = (
        (np.asarray(old_report["train_mean_omega"]), np.asarray(old_report["train_mean_direction"]))
        if "train_mean_omega" in old_report
        else mean_motion(pairs)
    )
    before = evaluate(model, eval_pairs, *mean)  # the fresh head gives exactly the unweighted refinement
    dis_eval = [p for p in eval_pairs if p.source == "dis"][:8]
    sens_before = refinement_sensitivity(model, dis_eval)
    model, history = train_weight_head(model, train_pairs, settings, seed, progress)
    head = model.weight_head
    assert head is not None
    after = evaluate(model, eval_pairs, *mean)
    report = {
        "seed": seed,
        "source": str(source),
        "wall_s": time.perf_counter() - t0,
        "data_s": t_data,
        "train_pairs": len(train_pairs),
        "heldout_before": before,
        "heldout": after,
        "sensitivity_before": sens_before,
        "sensitivity": refinement_sensitivity(model, dis_eval),
        "head_parameters": sum(p.numel() for p in head.parameters()),
        "first_loss": float(np.mean([h["loss"] for h in history[:20]])),
        "final_loss": float(np.mean([h["loss"] for h in history[-20:]])),
    }
    meta = dict(payload.get("meta") or {})
    meta["report"] = plain({**old_report, "heldout": after})
    meta["weight_head"] = plain({**report, "settings": dataclasses.asdict(settings)})
    meta.update(provenance())
    save_checkpoint(out, "posenet", model.state_dict(), model.config, meta)
    _log_weight_head(out, report, before, after)
    return report


def _weight_head_pairs(seed: int, settings: WeightHeadSettings, progress: Progress | None):
    """(training pairs of the seed's 'posenet_data' stream, held-out pairs of its 'posenet_eval' stream)."""
    seeds = pdata.seeds(seed)
    data_rng = np.random.default_rng(seeds["posenet_data"])
    scenes = make_scenes(data_rng, settings.scenes, 0.5)
    pairs = generate_pairs(
        data_rng,
        scenes,
        settings.gt_pairs,
        settings.dis_pairs,
        PoseNetSettings().dis_q_sizes,
        progress,
        "weight head data",
    )
    eval_pairs = generate_eval_pairs(np.random.default_rng(seeds["posenet_eval"]), PoseNetSettings(), progress)
    return pairs, eval_pairs


def _log_weight_head(out, report: dict[str, Any], before: dict[str, Any], after: dict[str, Any]) -> None:
    log.info(
        "posenet weight head: wrote %s (%.0f s); held-out rotation %.3f -> %.3f deg, direction %.2f -> %.2f deg",
        out,
        report["wall_s"],
        before["model"]["rotation_deg"]["mean"],
        after["model"]["rotation_deg"]["mean"],
        before["model"]["direction_deg"]["mean"],
        after["model"]["direction_deg"]["mean"],
    )


# ---------------------------------------------------------------------------------------- flow-source study
def compare_flow_sources(seed: int, settings: PoseNetSettings, progress: Progress | None = None) -> dict[str, Any]:
    """Which training flow generalizes to held-out DIS flow? Trains one model per variant, same poses:

    - 'gt_clean': geometric flow as is;
    - 'gt_degraded': the same pairs through `degrade_flow`;
    - 'gt_degraded+dis': those plus `settings.dis_pairs` DIS pairs (the shipped recipe).
    All are evaluated on the same held-out DIS pairs at the working resolution (docs/pretraining.md).
    """
    rng = np.random.default_rng(seed)
    scenes = make_scenes(rng, settings.scenes, settings.street_fraction)
    clean, degraded = [], []
    for i in range(settings.gt_pairs):
        size = pdata.Q_SIZES[
            int(np.random.default_rng([seed, i, 0]).choice(len(pdata.Q_SIZES), p=pdata.Q_SIZE_WEIGHTS))
        ]
        scene = scenes[i % len(scenes)]
        clean.append(pdata.sample_gt_pair(np.random.default_rng([seed, i, 1]), scene, size, degrade=False))
        degraded.append(pdata.sample_gt_pair(np.random.default_rng([seed, i, 1]), scene, size, degrade=True))
        if progress is not None:
            progress("gt pairs", i + 1, settings.gt_pairs)
    dis = generate_pairs(rng, scenes, 0, settings.dis_pairs, settings.dis_q_sizes, progress, "dis pairs")
    held_out = generate_eval_pairs(np.random.default_rng([seed, 99]), settings, progress)
    out: dict[str, Any] = {}
    for name, pairs in {"gt_clean": clean, "gt_degraded": degraded, "gt_degraded+dis": degraded + dis}.items():
        model, _ = train(pairs, settings, seed, progress)
        out[name] = evaluate(model, held_out, *mean_motion(pairs))
    return out
