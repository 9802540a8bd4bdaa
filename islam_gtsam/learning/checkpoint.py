"""Checkpoints: atomic save, validated load (`torch.load(weights_only=True)`: a checkpoint is data).

File layout (a plain dict of tensors and primitives):
    {"format": "islam-gtsam-checkpoint", "version": 1, "kind": "posenet" | "imu_denoiser" | "trainer",
     "model_config": {...}, "state_dict": {...}, "meta": {...}, optional "optimizer": {...}}

The front-end networks of a run (`load_models`): frontend.vo.pose_checkpoint / denoiser_checkpoint
when given, else the shipped islam_gtsam/checkpoints/posenet.pt and imu_denoiser.pt (or the only
*.pt there of that kind, `shipped_checkpoint`), else an untrained model, with a logged warning and
a note; `save_model` writes a run's (possibly adapted) networks with their provenance.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from islam_gtsam.config import Config
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.io_utils import atomic_open, provenance

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "islam-gtsam-checkpoint"
CHECKPOINT_VERSION = 1
SHIPPED_CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def save_checkpoint(
    path: str | os.PathLike,
    kind: str,
    state_dict: dict[str, Any],
    model_config: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
    **extra: Any,
) -> Path:
    """Write a checkpoint atomically (temporary sibling, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "model_config": dict(model_config or {}),
        "state_dict": state_dict,
        "meta": dict(meta or {}),
        **extra,
    }
    with atomic_open(path, "wb") as handle:
        torch.save(payload, handle)
    return path


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """Read and validate a checkpoint; any problem is one IslamError line naming the file."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"checkpoint {path} does not exist; give an existing .pt file or run `islam-gtsam pretrain`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt, truncated or not a torch file
        raise IslamError(
            f"checkpoint {path} is corrupt or not an islam-gtsam checkpoint "
            f"({type(exc).__name__}); re-create it with `islam-gtsam pretrain`"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise IslamError(f"checkpoint {path} is not an islam-gtsam checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise IslamError(
            f"checkpoint {path} has format version {payload.get('version')}, this islam-gtsam reads "
            f"version {CHECKPOINT_VERSION}; re-create it with this version's `islam-gtsam pretrain`"
        )
    if kind is not None and payload.get("kind") != kind:
        raise IslamError(f"checkpoint {path} holds a '{payload.get('kind')}' model, expected '{kind}'")
    if not isinstance(payload.get("state_dict"), dict):
        raise IslamError(f"checkpoint {path} has no state_dict")
    return payload


def load_into(module: torch.nn.Module, path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Load a checkpoint's weights into `module` (strict), turning shape mismatches into IslamError."""
    payload = load_checkpoint(path, kind)
    try:
        module.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0] if str(exc) else "state mismatch"
        raise IslamError(
            f"checkpoint {path} does not fit this {kind} model ({first}); was it made with another model_config?"
        ) from None
    return payload


def plain(x: Any) -> Any:
    """JSON-able copy for checkpoint meta and reports (dict keys -> str, tuples -> lists, numpy
    scalars -> Python numbers): a checkpoint's meta must load with torch.load(weights_only=True)."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


# ---------------------------------------------------------------------------------------------- a run's models
@dataclass
class Models:
    """The front-end networks of a run and where their weights came from."""

    posenet: Any
    denoiser: Any
    posenet_source: str
    denoiser_source: str


def shipped_checkpoint(kind: str) -> Path | None:
    """islam_gtsam/checkpoints/<kind>.pt, else the only *.pt there whose header says `kind`."""
    named = SHIPPED_CHECKPOINTS / f"{kind}.pt"
    if named.is_file():
        return named
    if not SHIPPED_CHECKPOINTS.is_dir():
        return None
    matches = []
    for path in sorted(SHIPPED_CHECKPOINTS.glob("*.pt")):
        try:
            if load_checkpoint(path).get("kind") == kind:
                matches.append(path)
        except IslamError:
            log.warning("ignoring the unreadable shipped checkpoint %s", path)
    if len(matches) > 1:
        log.warning(
            "several shipped %s checkpoints (%s); using %s", kind, ", ".join(p.name for p in matches), matches[0].name
        )
    return matches[0] if matches else None


def load_model(kind: str, configured: str, factory: Callable[[dict[str, Any]], Any]) -> tuple[Any, str]:
    """(module, source): the configured checkpoint, the shipped one, or an untrained model (warned)."""
    path = Path(configured) if configured else shipped_checkpoint(kind)
    if path is None:
        log.warning(
            "no %s checkpoint given or shipped (islam_gtsam/checkpoints/%s.pt): using an untrained model", kind, kind
        )
        return factory({}), "untrained (no checkpoint)"
    payload = load_checkpoint(path, kind)
    try:
        module = factory(dict(payload.get("model_config") or {}))
        module.load_state_dict(payload["state_dict"], strict=True)
    except (TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise IslamError(
            f"checkpoint {path} does not fit the {kind} model ({first}); was it made with another version?"
        ) from None
    log.info("%s: weights from %s", kind, path)
    return module, str(path)


def load_models(cfg: Config, has_imu: bool, notes: list[str]) -> Models:
    """The pose network and (with an IMU) the IMU denoiser of a run; an untrained one is noted."""
    posenet, posenet_src = load_model(
        "posenet", cfg.frontend.vo.pose_checkpoint, lambda c: PoseNet(**posenet_kwargs(c))
    )
    if cfg.frontend.vo.pose_refine_iterations >= 0:
        posenet.refine_iterations = int(cfg.frontend.vo.pose_refine_iterations)
    denoiser_src = "none (no IMU)"
    denoiser = None
    if has_imu:
        prior = denoiser_prior(cfg)
        denoiser, denoiser_src = load_model(
            "imu_denoiser", cfg.frontend.imu.denoiser_checkpoint, lambda c: ImuDenoiser(**{**prior, **c})
        )
    from islam_gtsam.devices import describe, resolve_device

    device = resolve_device(cfg.frontend.device)  # --device: the networks only; GTSAM stays on the CPU
    posenet = posenet.to(device)
    denoiser = denoiser.to(device) if denoiser is not None else None
    if device.type != "cpu":
        log.info("networks on %s", describe(device))
    for name, src in (("pose network", posenet_src), ("IMU denoiser", denoiser_src)):
        if src.startswith("untrained"):
            notes.append(f"{name}: untrained (no checkpoint shipped or given): its output is the model's prior")
    return Models(posenet, denoiser, posenet_src, denoiser_src)


def posenet_kwargs(model_config: dict[str, Any]) -> dict[str, Any]:
    """PoseNet keyword arguments of a checkpoint's model_config (channels as a tuple)."""
    kwargs = dict(model_config)
    if "channels" in kwargs:
        kwargs["channels"] = tuple(kwargs["channels"])
    return kwargs


def denoiser_prior(cfg: Config) -> dict[str, float]:
    """Prior noise PSDs of an untrained denoiser: the configured datasheet densities, squared."""
    return {"gyro_psd": cfg.frontend.imu.gyro_noise_density**2, "acc_psd": cfg.frontend.imu.accel_noise_density**2}


def save_model(folder: Path, kind: str, module, source: str, learning: dict[str, Any]) -> Path:
    """folder/<kind>.pt: the module's weights, its model_config and where it came from."""
    path = folder / f"{kind}.pt"
    meta = {"source": source, "imperative_iterations": int(learning.get("iterations", 0)), **provenance()}
    model_config = dict(getattr(module, "config", {}))
    if "refine_iterations" in model_config:  # what this run used (frontend.vo.pose_refine_iterations)
        model_config["refine_iterations"] = int(module.refine_iterations)
    return save_checkpoint(path, kind, module.state_dict(), model_config, meta)
