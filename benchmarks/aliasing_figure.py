"""Two aliased places of an aliasing-world render (sim.aliasing_period_m), side by side (docs/simulator.md).

    PYTHONPATH=. .venv/bin/python benchmarks/aliasing_figure.py RENDER_DIR OUT.png [--pair I,J] [--min-gap 100]

Without --pair the pair of frames is found from the ground truth: the camera orientations within 2 deg,
and the camera moved by a whole number (not 0) of periods: on the lattice in world x-y (room), or along
its viewing axis (street), within 0.15 m / 0.4 m; of those, the pair with the smallest residual whose
frames are at least --min-gap frames apart. The left images of both frames are shown with the true
offset between them: a loop detector that sees only the images cannot tell the two places apart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def find_pair(T_wc: np.ndarray, period_m: float, kind: str, min_gap: int, step: int = 2) -> tuple[int, int, float]:
    """(i, j, residual m) of the best aliased pair of cam0 poses T_wc [N, 4, 4] (see the module doc)."""
    idx = np.arange(0, len(T_wc), step)
    best = (-1, -1, np.inf)
    for a in idx:
        for b in idx[idx >= a + min_gap]:
            R = T_wc[a, :3, :3].T @ T_wc[b, :3, :3]
            if _rot_deg(R) > 2.0:
                continue
            d = T_wc[b, :3, 3] - T_wc[a, :3, 3]
            if kind == "room":
                k = np.round(d[:2] / period_m)
                if not k.any():
                    continue
                res = float(np.hypot(*(d[:2] - k * period_m)) + abs(d[2]))
                tol = 0.15
            else:
                local = T_wc[a, :3, :3].T @ d  # camera axes: z forward
                k = np.round(local[2] / period_m)
                if k == 0:
                    continue
                res = float(np.hypot(local[0], local[1]) + abs(local[2] - k * period_m))
                tol = 0.4
            if res < tol and res < best[2]:
                best = (int(a), int(b), res)
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("render", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--pair", default="", help="I,J: the frames to show (default: found from the ground truth)")
    p.add_argument("--min-gap", type=int, default=100, help="least frame distance of a found pair")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from islam_gtsam.data.detect import open_sequence

    meta = json.loads((args.render / "metadata.json").read_text())
    alias = (meta.get("world") or {}).get("aliasing")
    if not alias:
        raise SystemExit(f"{args.render} is not an aliasing-world render (metadata world.aliasing missing)")
    seq = open_sequence(args.render)
    T_wb = seq.groundtruth_at_frames().T_world_body
    T_bc = np.asarray(meta["camera"]["T_body_cam0"], float)
    T_wc = T_wb @ T_bc
    if args.pair:
        i, j = (int(x) for x in args.pair.split(","))
        res = float("nan")
    else:
        i, j, res = find_pair(T_wc, float(alias["period_m"]), meta["world"]["kind"], args.min_gap)
        if i < 0:
            raise SystemExit("no aliased pair found; give --pair or a smaller --min-gap")
    d = T_wc[j, :3, 3] - T_wc[i, :3, 3]
    rot = _rot_deg(T_wc[i, :3, :3].T @ T_wc[j, :3, :3])
    imgs = [seq.left(k) for k in (i, j)]
    h, w = imgs[0].shape[:2]
    fig, axes = plt.subplots(1, 2, figsize=(2 * 4.0, 4.0 * h / w + 0.5), dpi=100)
    for ax, k, im in zip(axes, (i, j), imgs):
        ax.imshow(im, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"frame {k} (t = {(seq.t_ns[k] - seq.t_ns[0]) * 1e-9:.1f} s)", fontsize=8)
        ax.axis("off")
    fig.suptitle(
        f"{args.render.name}: {np.linalg.norm(d):.2f} m apart, {rot:.2f} deg (period {alias['period_m']:g} m)",
        fontsize=8,
    )
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    print(f"frames {i}, {j}: offset {np.round(d, 3)} m, {rot:.2f} deg, residual {res:.3f} m; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
