"""Checkpoints: atomic save, validated load (`torch.load(weights_only=True)`: a checkpoint is data).

File layout (a plain dict of tensors and primitives):
    {"format": "islam-gtsam-checkpoint", "version": 1, "kind": "posenet" | "imu_denoiser" | "trainer",
     "model_config": {...}, "state_dict": {...}, "meta": {...}, optional "optimizer": {...}}
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import atomic_open

CHECKPOINT_FORMAT = "islam-gtsam-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | os.PathLike, kind: str, state_dict: dict[str, Any],
                    model_config: dict[str, Any] | None = None, meta: dict[str, Any] | None = None,
                    **extra: Any) -> Path:
    """Write a checkpoint atomically (temporary sibling, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": kind,
               "model_config": dict(model_config or {}), "state_dict": state_dict,
               "meta": dict(meta or {}), **extra}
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
        raise IslamError(f"checkpoint {path} is corrupt or not an islam-gtsam checkpoint "
                         f"({type(exc).__name__}); re-create it with `islam-gtsam pretrain`") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise IslamError(f"checkpoint {path} is not an islam-gtsam checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise IslamError(f"checkpoint {path} has format version {payload.get('version')}, this islam-gtsam reads "
                         f"version {CHECKPOINT_VERSION}; re-create it with this version's `islam-gtsam pretrain`")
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
        raise IslamError(f"checkpoint {path} does not fit this {kind} model ({first}); "
                         "was it made with another model_config?") from None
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
