"""Which stage of the stereo VO fails, per frame pair, against a render's ground truth.

For every pair k -> k+1 of a frame range the front-end runs as `islam-gtsam run` runs it (the preset,
`build_vo`, the shipped pose net), and the table gives, per block of pairs (and, with --per-pair, per
pair):

- gt |t|: the true step length (m) and rotation (deg);
- flow: the VO's flow on the 1/4 grid against the flow that the TRUE motion induces on the pixels the
  scale fit keeps (edges with a disparity over the threshold), through the VO's own stereo depth:
  median end-point error and the share over 1 px (1/4-grid px), and the same on the pixels whose
  induced flow is large (over --large-px 1/4-grid px); a flow error that the induced flow does not
  explain better photometrically is the depth's, not the flow's, so beside it the photometric
  residual (mean |I_k(p) - I_k+1(p + F)|, grey levels, working images) of the VO's flow and of the
  induced flow on the same pixels;
- pose net: rotation error (deg) and direction error (deg) of the network's (R, t_unit);
- scale: s / |t| with the network's (R, t_unit) (the VO's output) and with the true (R, t_unit)
  (the scale corrector alone on the VO's flow and depth), and with the true (R, t_unit) on the
  induced flow restricted to the same pixels (1.0 up to the depth's own error: the depth's share);
- valid: pairs the VO passes on.

Usage:
    python benchmarks/vo_stages.py RENDER [-c kitti] [--start 150] [--frames 100] [--block 10]
        [-s frontend.vo.flow_compute_scale=1 ...] [--per-pair] [--json out.json]

RENDER is a render of `islam-gtsam synth` (its ground truth in mav0/state_groundtruth_estimate0).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch

from islam_gtsam.config import load_config


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of img [H, W] at (x, y) (pixel centres at integers) and an inside flag."""
    H, W = img.shape
    inside = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x, y = np.clip(x, 0, W - 1.001), np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    f = img.astype(np.float64)
    v = (
        f[y0, x0] * (1 - fx) * (1 - fy)
        + f[y0, x0 + 1] * fx * (1 - fy)
        + f[y0 + 1, x0] * (1 - fx) * fy
        + f[y0 + 1, x0 + 1] * fx * fy
    )
    return v, inside


def induced_flow(depth: np.ndarray, K: np.ndarray, T_k1_k: np.ndarray) -> np.ndarray:
    """Flow [2, h, w] (px of this grid) of pixels with depth [h, w] under X_k+1 = R X_k + t (T_k1_k)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([u, v, np.ones_like(u)], 0).reshape(3, -1)
    X = (np.linalg.inv(K) @ p) * depth.reshape(1, -1)
    Y = T_k1_k[:3, :3] @ X + T_k1_k[:3, 3:4]
    q = K @ Y
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q[:2] / q[2:3]
    return (q - p[:2]).reshape(2, h, w)


def angle_deg(R: np.ndarray) -> float:
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("render")
    ap.add_argument("-c", "--config", default="kitti")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--block", type=int, default=10, help="pairs per table row")
    ap.add_argument("--large-px", type=float, default=4.0, help="large induced flow, 1/4-grid px")
    ap.add_argument("-s", "--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--per-pair", action="store_true")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.data.interpolate import interpolate_groundtruth
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.frontend.scale import scale_mask, solve_scale
    from islam_gtsam.frontend.vo import build_vo
    from islam_gtsam.learning.checkpoint import load_model, posenet_kwargs

    overrides = dict(kv.split("=", 1) for kv in args.set)
    overrides.update({"data.start_frame": args.start, "data.max_frames": args.frames})
    cfg = load_config(args.config, overrides)
    seq = open_sequence(Path(args.render), cfg.data)
    posenet, _ = load_model("posenet", cfg.frontend.vo.pose_checkpoint, lambda c: PoseNet(**posenet_kwargs(c)))
    posenet.eval()
    vo = build_vo(cfg, seq, posenet)
    gt = interpolate_groundtruth(seq.groundtruth, seq.t_ns)
    T_wc = gt.T_world_body @ seq.T_body_cam0
    N = len(seq)
    dt = np.diff(seq.t_ns) * 1e-9
    K = vo.camera_q.K.astype(np.float64)
    W, H = vo.working_size
    rows = []
    prev_left, prev_right = seq.stereo(0)
    from islam_gtsam.frontend.vo import resize_to

    for k in range(N - 1):
        left, right = seq.stereo(k + 1)
        inp = vo.pair_inputs(prev_left, left, prev_right)
        with torch.inference_mode():
            out = vo.forward(inp, torch.as_tensor(dt[k : k + 1]))
        T_true = np.linalg.inv(T_wc[k]) @ T_wc[k + 1]  # T_cam0k_cam0k+1
        T_k1_k = np.linalg.inv(T_true)
        L = float(np.linalg.norm(T_true[:3, 3]))
        T_net = out.T_cam[0].double().numpy()
        t_net = out.t_unit[0].double().numpy()
        rot_err = angle_deg(T_net[:3, :3].T @ T_true[:3, :3])
        c = float(np.dot(t_net, T_true[:3, 3]) / max(L, 1e-12) / max(np.linalg.norm(t_net), 1e-12))
        dir_err = float(np.degrees(np.arccos(np.clip(c, -1, 1))))
        mask = scale_mask(inp.edges, inp.disparity, vo.min_disparity_px / vo.factor)
        depth = inp.depth[0].double().numpy()
        keep = mask[0].numpy() & np.isfinite(depth) & (depth > 0)
        F_vo = inp.flow[0].double().numpy()
        F_ind = induced_flow(np.where(keep, depth, 1.0), K, T_k1_k)
        epe = np.linalg.norm(F_vo - F_ind, axis=0)[keep]
        mag = np.linalg.norm(F_ind, axis=0)[keep]
        large = mag > args.large_px
        # photometric residual on the working images (1/4-grid pixel centres at 4 u + 1.5)
        v, u = np.nonzero(keep)
        xs, ys = vo.factor * u + (vo.factor - 1) / 2.0, vo.factor * v + (vo.factor - 1) / 2.0
        Ik = resize_to(np.asarray(prev_left), W, H)
        Ik1 = resize_to(np.asarray(left), W, H)
        i0, _ = _bilinear(Ik, xs, ys)
        photo = {}
        for name, Fq in (("vo", F_vo), ("induced", F_ind)):
            i1, ins = _bilinear(Ik1, xs + vo.factor * Fq[0][keep], ys + vo.factor * Fq[1][keep])
            photo[name] = float(np.mean(np.abs(i1 - i0)[ins])) if ins.any() else float("nan")
        # the scale corrector with the true (R, t_unit) on the VO's flow and depth, and on the induced flow
        Tt = torch.as_tensor(T_k1_k, dtype=torch.float32)[None]
        tau = Tt[:, :3, 3] / Tt[:, :3, 3].norm(dim=-1, keepdim=True)
        kw = dict(
            min_pixels=vo.min_pixels,
            refine_iterations=vo.refine_iterations,
            robust=vo.robust,
            robust_scale_px=vo.robust_px_q,
        )
        res_o = solve_scale(inp.flow, inp.depth, mask, inp.K, Tt[:, :3, :3], tau, **kw)
        F_ind_t = torch.as_tensor(np.nan_to_num(F_ind), dtype=torch.float32)[None]
        res_i = solve_scale(F_ind_t, inp.depth, mask, inp.K, Tt[:, :3, :3], tau, **kw)
        rows.append(
            {
                "pair": args.start + k,
                "gt_len_m": L,
                "gt_rot_deg": angle_deg(T_true[:3, :3]),
                "kept": int(keep.sum()),
                "large_share": float(large.mean()) if keep.any() else float("nan"),
                "flow_epe_med": float(np.median(epe)) if keep.any() else float("nan"),
                "flow_gt1": float((epe > 1).mean()) if keep.any() else float("nan"),
                "flow_epe_med_large": float(np.median(epe[large])) if large.any() else float("nan"),
                "flow_gt1_large": float((epe[large] > 1).mean()) if large.any() else float("nan"),
                "photo_vo": photo["vo"],
                "photo_induced": photo["induced"],
                "rot_err_deg": rot_err,
                "dir_err_deg": dir_err,
                "scale_net": float(out.scale[0]) / L,
                "scale_gt_motion": float(res_o.s[0]) / L if bool(res_o.valid[0]) else float("nan"),
                "scale_induced": float(res_i.s[0]) / L if bool(res_i.valid[0]) else float("nan"),
                "valid": bool(out.valid[0]),
            }
        )
        prev_left, prev_right = left, right
    vo.close()

    cols = [
        ("pair", "pairs", "{}"),
        ("gt_len_m", "gt |t| m", "{:.2f}"),
        ("gt_rot_deg", "gt rot deg", "{:.2f}"),
        ("kept", "kept px", "{:.0f}"),
        ("large_share", "large share", "{:.2f}"),
        ("flow_epe_med", "flow EPE med", "{:.3f}"),
        ("flow_gt1", "EPE>1", "{:.2f}"),
        ("flow_epe_med_large", "EPE med (large)", "{:.3f}"),
        ("flow_gt1_large", "EPE>1 (large)", "{:.2f}"),
        ("photo_vo", "photo VO flow", "{:.1f}"),
        ("photo_induced", "photo induced", "{:.1f}"),
        ("rot_err_deg", "net rot err", "{:.3f}"),
        ("dir_err_deg", "net dir err", "{:.2f}"),
        ("scale_net", "s/|t| net", "{:.3f}"),
        ("scale_gt_motion", "s/|t| true (R,t)", "{:.3f}"),
        ("scale_induced", "s/|t| induced flow", "{:.3f}"),
        ("valid", "valid", "{:.2f}"),
    ]

    def table(groups):
        print("| " + " | ".join(c[1] for c in cols) + " |")
        print("|" + "---|" * len(cols))
        for label, g in groups:
            cells = [label]
            for key, _, fmt in cols[1:]:
                vals = np.array([r[key] for r in g], dtype=np.float64)
                vals = vals[np.isfinite(vals)]
                cells.append(fmt.format(np.median(vals) if key != "valid" else vals.mean()) if len(vals) else "-")
            print("| " + " | ".join(cells) + " |")

    print(
        f"{Path(args.render).name}, frames {args.start}..{args.start + N - 1}, preset {args.config}, "
        f"working {W}x{H}, flow scale {vo.flow_scale}, overrides {args.set}; medians per block (valid: share)"
    )
    blocks = [rows[i : i + args.block] for i in range(0, len(rows), args.block)]
    table([(f"{b[0]['pair']}-{b[-1]['pair']}", b) for b in blocks] + [("all", rows)])
    sn = np.array([r["scale_net"] for r in rows])
    so = np.array([r["scale_gt_motion"] for r in rows])
    print(
        f"pairs with s/|t| < 0.85: net {int((sn < 0.85).sum())}/{len(rows)}, true (R,t) "
        f"{int((np.nan_to_num(so, nan=0) < 0.85).sum())}/{len(rows)}; path ratio net {np.mean(sn):.3f}"
    )
    if args.per_pair:
        table([(str(r["pair"]), [r]) for r in rows])
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
