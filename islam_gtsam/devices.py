"""Which torch device the networks and the PyPose back-end run on: `--device auto|cpu|cuda`.

- 'cpu' (the default): everything on the CPU;
- 'cuda' or 'cuda:N': the networks (pose net, IMU denoiser, learned flow / disparity) and the PyPose
  solve on that GPU; an IslamError when torch sees no CUDA device;
- 'auto': CUDA when torch sees it, else the CPU.

The GTSAM back-end, the scale corrector, preintegration and everything numpy stay on the CPU: a
network's outputs are brought back to the CPU where they leave it (frontend/vo.py, frontend/imu.py),
so the rest of the pipeline never sees a GPU tensor.
"""

from __future__ import annotations

import torch

from islam_gtsam.errors import IslamError

DEVICE_CHOICES = ("auto", "cpu", "cuda")


def resolve_device(name: str | torch.device | None) -> torch.device:
    """'auto' | 'cpu' | 'cuda' | 'cuda:N' (or a torch.device) -> a device torch can use here."""
    if isinstance(name, torch.device):
        name = str(name)
    name = (name or "cpu").strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise IslamError(
                f"device '{name}': torch {torch.__version__} sees no CUDA device here; use --device cpu (or auto)"
            )
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise IslamError(
                f"device '{name}': torch sees {torch.cuda.device_count()} CUDA device(s); "
                f"use cuda:0 .. cuda:{torch.cuda.device_count() - 1}"
            )
        return dev
    raise IslamError(f"unknown device '{name}'; use auto, cpu, cuda or cuda:N")


def describe(device: torch.device) -> str:
    """'cpu' or 'cuda:0 (NVIDIA H100 80GB HBM3)'."""
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index} ({torch.cuda.get_device_name(index)})"
    return str(device)
