"""Preview figure of a synthesized sequence: a stereo pair and the trajectory (top view).

    python -m islam_gtsam.sim.figures SEQUENCE_DIR OUT.png [--frame K]

Used for the pictures in docs/simulator.md; reads the sequence back with the project's reader,
so the figure shows what a user of the sequence gets.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def preview_figure(sequence_dir: str | Path, out_png: str | Path, frame: int | None = None,
                   title: str | None = None) -> Path:
    """Write a PNG with left | right images of one frame and the x-y ground-truth path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.io_utils import atomic_open

    seq = open_sequence(sequence_dir)
    k = len(seq) // 2 if frame is None else frame
    left, right = seq.stereo(k)
    gt = seq.groundtruth
    frames_gt = seq.groundtruth_at_frames()
    if frames_gt is not None and len(frames_gt) != len(seq):
        frames_gt = None  # the marker of frame k needs the ground truth at every frame
    cam_xy = None if frames_gt is None else (frames_gt.T_world_body @ seq.T_body_cam0)[:, :2, 3]
    aspect = left.shape[1] / left.shape[0]
    wide = aspect > 2.0  # KITTI-like: images stacked, trajectory beside them
    h = 1.6 if wide else 2.4
    fig = plt.figure(figsize=((h * aspect + 3.0) if wide else (2 * h * aspect + 3.0), (2 * h + 0.7) if wide else (h + 0.8)))
    grid = fig.add_gridspec(2 if wide else 1, 2 if wide else 3,
                            width_ratios=[aspect, 1.2] if wide else [aspect, aspect, 1.2])
    image_axes = [fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])] if wide else \
        [fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])]
    axes = image_axes + [fig.add_subplot(grid[:, 1] if wide else grid[0, 2])]
    for ax, img, name in ((axes[0], left, "cam0 (left)"), (axes[1], right, "cam1 (right)")):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="antialiased")
        ax.set_title(f"{name}, frame {k}", fontsize=8)
        ax.axis("off")
    if gt is None:  # nothing to draw but the fact
        axes[2].text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=axes[2].transAxes, fontsize=8)
    else:
        xy = gt.T_world_body[:, :2, 3]
        axes[2].plot(xy[:, 0], xy[:, 1], lw=1.0, color="tab:blue", label="body (ground truth)")
    if gt is not None and cam_xy is not None:
        axes[2].plot(cam_xy[k, 0], cam_xy[k, 1], "o", color="tab:red", ms=4, label=f"cam0 at frame {k}")
        heading = (frames_gt.T_world_body[k] @ seq.T_body_cam0)[:2, 2]
        size = max(float(np.ptp(xy, 0).max()), 1e-3)
        axes[2].arrow(cam_xy[k, 0], cam_xy[k, 1], *(0.08 * size * heading / max(np.linalg.norm(heading), 1e-9)),
                      color="tab:red", width=0.004 * size)
    axes[2].set_aspect("equal", "datalim")
    axes[2].set_xlabel("x [m]", fontsize=8)
    axes[2].set_ylabel("y [m]", fontsize=8)
    axes[2].tick_params(labelsize=7)
    if gt is not None:
        axes[2].legend(fontsize=6, loc="best")
    axes[2].set_title("trajectory (top view)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    with atomic_open(out_png, "wb") as handle:
        fig.savefig(handle, format="png", dpi=90)
    plt.close(fig)
    return out_png


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence")
    parser.add_argument("out_png")
    parser.add_argument("--frame", type=int, default=None)
    parser.add_argument("--title", default=None)
    args = parser.parse_args()
    from islam_gtsam.errors import IslamError

    try:
        preview_figure(args.sequence, args.out_png, args.frame, args.title)
    except IslamError as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    _main()
