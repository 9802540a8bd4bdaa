"""Trajectory plots as PNG (matplotlib's Agg canvas; no display, no global backend switch).

- `plot_trajectories`: top view of the ground truth (when there is one) and the aligned estimates.
  The view plane is the one orthogonal to gravity when the caller knows it (`up_axis`), else for
  'auto' the two axes of largest extent of the reference, falling back to x-y (z-up worlds: EuRoC,
  TartanAir) when the reference barely moves (a static excerpt's extents are noise). KITTI's
  camera-frame world (y down) is drawn in x-z. The reference is the ground truth, else PVGO or VO.
  An estimate that leaves the reference's extent by far (an IMU dead-reckoned for minutes is
  kilometres off) does not set the axes: the figure gets a second panel with the full extent, and
  the first stays zoomed on the reference. Estimates are drawn widest first, each narrower line
  over a wider one, so one that coincides with another (VO under PVGO) stays visible.
- `plot_trajectories_3d`: the same in 3-D (equal axis scale), zoomed on the reference likewise.
- `plot_errors_over_time`: per-pose ATE (m) of each estimate against time (s from the first
  matched pose) or frame index where there are no timestamps.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import atomic_open

PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
_AXIS_NAMES = "xyz"
STATIC_EXTENT_M = 0.2  # a reference moving less than this in every axis: its extents say nothing
ZOOM_FACTOR = 3.0  # an estimate reaching beyond the reference box grown by this factor gets the full-extent panel
COLORS = {"VO": "tab:blue", "IMU": "tab:orange", "PVGO": "tab:green"}
_CYCLE = ("tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
_STYLES = ("-", "--", "-", "-.", ":")


def choose_plane(xyz_ref: np.ndarray | None, plane: str = "auto", up_axis: int | None = None) -> tuple[int, int]:
    """Axis indices of the top view: PLANES[plane]; for 'auto' the plane orthogonal to up_axis when
    given, else the two axes of largest extent of xyz_ref [N, 3] (x-y for a static reference)."""
    if plane in PLANES:
        return PLANES[plane]
    if plane != "auto":
        raise IslamError(f"unknown plot plane '{plane}'; use auto, {', '.join(PLANES)}")
    if up_axis is not None:
        kept = [i for i in range(3) if i != up_axis]
        return kept[0], kept[1]
    if xyz_ref is None or len(xyz_ref) < 2:
        return PLANES["xy"]
    extent = np.ptp(np.asarray(xyz_ref, dtype=np.float64), axis=0)
    if not np.isfinite(extent).all() or extent.max() < STATIC_EXTENT_M:
        return PLANES["xy"]
    dropped = int(np.argmin(extent))
    kept = [i for i in range(3) if i != dropped]
    return kept[0], kept[1]


def up_axis_of_gravity(gravity_world: np.ndarray | None) -> int | None:
    """The world axis gravity points along (within 10 deg), or None."""
    if gravity_world is None:
        return None
    g = np.abs(np.asarray(gravity_world, dtype=np.float64))
    n = np.linalg.norm(g)
    if not np.isfinite(n) or n == 0:
        return None
    axis = int(np.argmax(g))
    return axis if g[axis] / n > np.cos(np.radians(10.0)) else None


def _new_figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Fixed margins: a layout engine (constrained/tight) costs ~0.6 s a figure on these machines.
    fig = Figure(figsize=(width_in, height_in), dpi=120)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.12, top=0.9)
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: str | os.PathLike) -> Path:
    path = Path(path)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png")
    return path


def _styles(names) -> dict[str, dict]:
    """Line style of each estimate: widest first (drawn first), narrower ones on top."""
    names = list(names)
    widths = np.linspace(3.4, 1.1, max(len(names), 2))[: len(names)] if len(names) > 1 else [1.4]
    out, spare = {}, iter(_CYCLE)
    for n, (name, width) in enumerate(zip(names, widths)):
        color = COLORS.get(name) or next(spare, "tab:gray")
        out[name] = {
            "color": color,
            "linewidth": float(width),
            "linestyle": _STYLES[n % len(_STYLES)],
            "alpha": 0.85 if n == 0 or len(names) == 1 else 0.95,
            "zorder": 2 + n,
        }
    return out


def _reference(xyz_gt: np.ndarray | None, xyz_est: Mapping[str, np.ndarray]) -> tuple[np.ndarray | None, str]:
    """(positions [N, 3] that set the zoomed view, their label): the ground truth, else PVGO or VO."""
    if xyz_gt is not None and len(xyz_gt):
        return np.asarray(xyz_gt, dtype=np.float64), "ground truth"
    for name in ("PVGO", "VO"):
        if name in xyz_est and len(xyz_est[name]):
            return np.asarray(xyz_est[name], dtype=np.float64), name
    if xyz_est:
        return np.concatenate([np.asarray(v, dtype=np.float64) for v in xyz_est.values()]), "all estimates"
    return None, ""


def _box(xyz: np.ndarray, axes, pad: float = 0.12, floor_m: float = 0.1) -> np.ndarray:
    """[[lo, hi] per axis] of xyz on `axes`, padded, at least floor_m wide, square-ish."""
    pts = xyz[:, list(axes)]
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, floor_m / 2)
    half = half * (1 + pad)
    return np.stack([centre - half, centre + half], axis=1)


def _escapes(xyz: np.ndarray, box: np.ndarray, axes) -> bool:
    """Whether xyz reaches beyond box grown ZOOM_FACTOR times about its centre."""
    centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]) / 2 * ZOOM_FACTOR
    pts = xyz[:, list(axes)]
    pts = pts[np.isfinite(pts).all(axis=1)]
    return bool(len(pts)) and bool((np.abs(pts - centre) > half).any())


def plot_trajectories(
    path: str | os.PathLike,
    xyz_gt: np.ndarray | None,
    xyz_est: Mapping[str, np.ndarray],
    plane: str = "auto",
    title: str = "",
    up_axis: int | None = None,
) -> Path:
    """Top view of positions: ground truth xyz_gt [N, 3] (or None) and each estimate's xyz [M, 3]."""
    ref, ref_name = _reference(xyz_gt, xyz_est)
    i, j = choose_plane(ref, plane, up_axis)
    box = _box(ref, (i, j)) if ref is not None else None
    far = [name for name, xyz in xyz_est.items() if box is not None and _escapes(np.asarray(xyz), box, (i, j))]
    panels = 2 if far else 1
    fig = _new_figure(6.4 * panels if panels == 1 else 11.5, 5.6)
    if panels == 2:
        fig.subplots_adjust(left=0.07, right=0.98, wspace=0.22)
    styles = _styles(xyz_est)
    for p in range(panels):
        ax = fig.add_subplot(1, panels, p + 1)
        if xyz_gt is not None:
            ax.plot(
                xyz_gt[:, i],
                xyz_gt[:, j],
                color="black",
                linestyle="--",
                linewidth=1.2,
                label="ground truth",
                zorder=20,
            )
        for name, xyz in xyz_est.items():
            xyz = np.asarray(xyz)
            label = f"{name} (leaves this view)" if p == 0 and name in far else name
            ax.plot(xyz[:, i], xyz[:, j], label=label, **styles[name])
        start = xyz_gt[0] if xyz_gt is not None else (ref[0] if ref is not None else None)
        if start is not None:
            ax.plot(start[i], start[j], marker="o", color="black", linestyle="none", label="start", zorder=21)
        ax.set_xlabel(f"{_AXIS_NAMES[i]} [m]")
        ax.set_ylabel(f"{_AXIS_NAMES[j]} [m]")
        ax.grid(True, alpha=0.3)
        if p == 0 and box is not None and panels == 2:
            ax.set_xlim(*box[0])
            ax.set_ylim(*box[1])
            ax.set_aspect("equal", adjustable="box")
            ax.set_title(f"zoomed on the {ref_name}", fontsize="small")
        else:
            ax.set_aspect("equal", adjustable="datalim")
            if panels == 2:
                ax.set_title("full extent", fontsize="small")
        ax.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return _save_png(fig, path)


def plot_trajectories_3d(
    path: str | os.PathLike, xyz_gt: np.ndarray | None, xyz_est: Mapping[str, np.ndarray], title: str = ""
) -> Path:
    """3-D view of the ground truth (or None) and the estimates, equal axis scale, zoomed on the
    reference (the parts of an estimate far outside it are left out, said in the legend)."""
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401 - registers the '3d' projection

    ref, _ = _reference(xyz_gt, xyz_est)
    fig = _new_figure(6.8, 6.0)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.03, top=0.92)
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    box = _box(ref, (0, 1, 2)) if ref is not None else None
    if box is not None:  # a cube around the reference: matplotlib's 3-D axes are not equal otherwise
        centre, half = box.mean(axis=1), (box[:, 1] - box[:, 0]).max() / 2
        box = np.stack([centre - half, centre + half], axis=1)
    styles = _styles(xyz_est)

    def clipped(xyz: np.ndarray) -> tuple[np.ndarray, bool]:
        if box is None:
            return xyz, False
        grown = (box - box.mean(axis=1, keepdims=True)) * 1.05 + box.mean(axis=1, keepdims=True)
        outside = ((xyz < grown[:, 0]) | (xyz > grown[:, 1])).any(axis=1)
        out = xyz.astype(np.float64, copy=True)
        out[outside] = np.nan
        return out, bool(outside.any())

    if xyz_gt is not None:
        ax.plot(
            xyz_gt[:, 0], xyz_gt[:, 1], xyz_gt[:, 2], color="black", linestyle="--", linewidth=1.2, label="ground truth"
        )
    for name, xyz in xyz_est.items():
        shown, cut = clipped(np.asarray(xyz))
        ax.plot(
            shown[:, 0],
            shown[:, 1],
            shown[:, 2],
            label=f"{name} (partly outside)" if cut else name,
            **{k: v for k, v in styles[name].items() if k != "zorder"},
        )
    if box is not None:
        ax.set_xlim(*box[0])
        ax.set_ylim(*box[1])
        ax.set_zlim(*box[2])
        ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path)


def plot_errors_over_time(
    path: str | os.PathLike,
    series: Mapping[str, tuple[np.ndarray | None, np.ndarray]],
    ylabel: str = "ATE [m]",
    title: str = "",
) -> Path:
    """Per-pose errors over time: series maps name -> (t_ns [M] or None, error [M])."""
    fig = _new_figure(7.2, 3.6)
    fig.subplots_adjust(top=0.88)
    ax = fig.add_subplot(1, 1, 1)
    use_time = all(t is not None for t, _ in series.values())
    origin = min(int(t[0]) for t, _ in series.values() if t is not None) if use_time and series else 0
    styles = _styles(series)
    for name, (t_ns, err) in series.items():
        x = (np.asarray(t_ns) - origin) * 1e-9 if use_time else np.arange(len(err))
        ax.plot(x, err, label=name, **{**styles[name], "linewidth": min(styles[name]["linewidth"], 2.0)})
    medians = [float(np.nanmedian(err)) for _, err in series.values() if len(err)]
    positive = [m for m in medians if m > 0]
    if len(positive) > 1 and max(positive) / min(positive) > 30:  # km beside cm: a log axis shows both
        ax.set_yscale("log")
    ax.set_xlabel("time [s]" if use_time else "frame")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    return _save_png(fig, path)
