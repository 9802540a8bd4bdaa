"""Trajectory plots as PNG (matplotlib's Agg canvas; no display, no global backend switch).

- `plot_trajectories`: top view of the ground truth and the aligned estimates. The view plane is
  'xy' for z-up worlds (EuRoC, TartanAir after conversion); 'auto' drops the axis along which
  the ground truth moves least, so KITTI's camera-frame world (y down) is drawn in x-z.
- `plot_errors_over_time`: per-pose ATE (m) of each estimate against time (s from the first
  matched pose) or frame index where there are no timestamps.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import atomic_open

PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
_AXIS_NAMES = "xyz"


def choose_plane(xyz_gt: np.ndarray, plane: str = "auto") -> tuple[int, int]:
    """Axis indices of the top view: PLANES[plane], or for 'auto' the two axes of largest extent."""
    if plane in PLANES:
        return PLANES[plane]
    if plane != "auto":
        raise IslamError(f"unknown plot plane '{plane}'; use auto, {', '.join(PLANES)}")
    extent = np.ptp(np.asarray(xyz_gt), axis=0)
    dropped = int(np.argmin(extent))
    kept = [i for i in range(3) if i != dropped]
    return kept[0], kept[1]


def _new_figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Fixed margins: a layout engine (constrained/tight) costs ~0.6 s a figure on these machines.
    fig = Figure(figsize=(width_in, height_in), dpi=120)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.12, top=0.92)
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: str | os.PathLike) -> Path:
    path = Path(path)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png")
    return path


def plot_trajectories(path: str | os.PathLike, xyz_gt: np.ndarray, xyz_est: Mapping[str, np.ndarray],
                      plane: str = "auto", title: str = "") -> Path:
    """Top view of positions: ground truth xyz_gt [N, 3] and each estimate's xyz [M, 3]."""
    i, j = choose_plane(xyz_gt, plane)
    fig = _new_figure(6.4, 5.6)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(xyz_gt[:, i], xyz_gt[:, j], color="black", linestyle="--", linewidth=1.4, label="ground truth")
    for name, xyz in xyz_est.items():
        ax.plot(xyz[:, i], xyz[:, j], linewidth=1.1, label=name)
    ax.plot(xyz_gt[0, i], xyz_gt[0, j], marker="o", color="black", linestyle="none", label="start")
    ax.set_xlabel(f"{_AXIS_NAMES[i]} [m]")
    ax.set_ylabel(f"{_AXIS_NAMES[j]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path)


def plot_errors_over_time(path: str | os.PathLike, series: Mapping[str, tuple[np.ndarray | None, np.ndarray]],
                          ylabel: str = "ATE [m]", title: str = "") -> Path:
    """Per-pose errors over time: series maps name -> (t_ns [M] or None, error [M])."""
    fig = _new_figure(7.2, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    use_time = all(t is not None for t, _ in series.values())
    origin = min(int(t[0]) for t, _ in series.values()) if use_time and series else 0
    for name, (t_ns, err) in series.items():
        x = (np.asarray(t_ns) - origin) * 1e-9 if use_time else np.arange(len(err))
        ax.plot(x, err, linewidth=1.0, label=name)
    ax.set_xlabel("time [s]" if use_time else "frame")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path)
