"""Two aliased places of an aliasing-world render (sim.aliasing_period_m), side by side (docs/simulator.md).

    PYTHONPATH=. .venv/bin/python benchmarks/aliasing_figure.py RENDER_DIR OUT.png [--pair I,J] [--min-gap 100]

Without --pair the pair of frames is found from the ground truth: the camera orientations within 2 deg
(--max-rot-deg),
and the camera moved by a whole number (not 0) of periods: on the lattice in world x-y (room), or along
its viewing axis (street), within 0.15 m / 0.6 m, the frames at least --min-gap frames apart; of the 300
with the smallest residual, the pair whose images differ least. The left images of both frames are shown with the true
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


def lattice_pairs(
    T_wc: np.ndarray,
    period_m: float,
    kind: str,
    min_gap: int,
    step: int = 2,
    max_rot_deg: float = 2.0,
    tol_m: float = 0.0,
) -> list[tuple[int, int, float]]:
    """(i, j, residual m) of the aliased pairs of cam0 poses T_wc [N, 4, 4] (see the module doc), best first."""
    idx = np.arange(0, len(T_wc), step)
    out = []
    for a in idx:
        for b in idx[idx >= a + min_gap]:
            R = T_wc[a, :3, :3].T @ T_wc[b, :3, :3]
            if _rot_deg(R) > max_rot_deg:
                continue
            d = T_wc[b, :3, 3] - T_wc[a, :3, 3]
            if kind == "room":
                k = np.round(d[:2] / period_m)
                if not k.any():
                    continue
                res = float(np.hypot(*(d[:2] - k * period_m)) + abs(d[2]))
                tol = tol_m or 0.15
            else:
                local = T_wc[a, :3, :3].T @ d  # camera axes: z forward
                k = np.round(local[2] / period_m)
                if k == 0:
                    continue
                res = float(np.hypot(local[0], local[1]) + abs(local[2] - k * period_m))
                tol = tol_m or 0.6
            if res < tol:
                out.append((int(a), int(b), res))
    return sorted(out, key=lambda x: x[2])


def find_pair(
    T_wc: np.ndarray, period_m: float, kind: str, min_gap: int, step: int = 2, **kw
) -> tuple[int, int, float]:
    """The best aliased pair by pose alone (`lattice_pairs`), or (-1, -1, inf)."""
    pairs = lattice_pairs(T_wc, period_m, kind, min_gap, step, **kw)
    return pairs[0] if pairs else (-1, -1, float("inf"))


def most_alike(seq, pairs: list[tuple[int, int, float]], n: int = 300) -> tuple[int, int, float]:
    """Of the first n pairs, the one whose left images differ least (mean absolute difference at a
    quarter size): a lattice offset toward a wall or out of the street changes the view, one along
    the lattice in view does not."""
    import cv2

    def small(k):
        im = seq.left(k).astype(np.float32)
        return cv2.resize(im, (im.shape[1] // 4, im.shape[0] // 4), interpolation=cv2.INTER_AREA)

    cache: dict[int, np.ndarray] = {}
    best, best_d = pairs[0], np.inf
    for i, j, res in pairs[:n]:
        a = cache.setdefault(i, small(i))
        b = cache.setdefault(j, small(j))
        d = float(np.abs(a - b).mean())
        if d < best_d:
            best, best_d = (i, j, res), d
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("render", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--pair", default="", help="I,J: the frames to show (default: found from the ground truth)")
    p.add_argument("--min-gap", type=int, default=100, help="least frame distance of a found pair")
    p.add_argument("--max-rot-deg", type=float, default=2.0, help="largest rotation between a found pair's cameras")
    p.add_argument(
        "--tol-m", type=float, default=0.0, help="largest residual to the lattice (0: 0.15 m room, 0.6 m street)"
    )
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
        pairs = lattice_pairs(
            T_wc,
            float(alias["period_m"]),
            meta["world"]["kind"],
            args.min_gap,
            step=1 if meta["world"]["kind"] == "street" else 2,  # a car moves ~1 m a frame
            max_rot_deg=args.max_rot_deg,
            tol_m=args.tol_m,
        )
        if not pairs:
            raise SystemExit("no aliased pair found; give --pair or a smaller --min-gap")
        i, j, res = most_alike(seq, pairs)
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
