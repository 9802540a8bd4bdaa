"""Why imperative learning helps or hurts a sequence: the self-supervised gradient against ground truth.

    .venv/bin/python benchmarks/imperative_diagnosis.py SEQUENCE_DIR [--preset synthetic] [--width 320 --height 224]
        [--set backend.use_covariances=true ...] [--vo-sigmas 0.005,0.02]

On one sequence with ground truth (a render of benchmarks/imperative.py, for example) it prints three tables:

1. Gradient alignment: the one-step gradient g_U of U at P* with respect to the pose network's
   weights against the supervised gradient g_sup of a ground-truth loss (per pair: 4 (1 - cos angle) of
   the rotation error plus the squared translation error, valid pairs only): cosine, sign agreement
   (what Adam's first step uses), norms.
2. A line search along -g_U (unit-norm steps) and along Adam's first step (-lr sign g_U): U* of the
   re-solved graph, VO and PVGO ATE, and the VO's mean rotation error, direction error and median
   length ratio to the truth. This says whether lowering U lowers the error.
3. The stereo scale corrector fed with each combination of the network's and the true rotation and
   translation direction: the median and mean absolute deviation of length / true length. When the
   network's rotation and direction errors compensate each other in the flow, a better rotation alone
   gives a worse scale.

Only the pose network is examined (the IMU denoiser is held fixed). Ground truth is used here for the
diagnosis only; imperative learning never sees it.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import torch


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = value
    return out


class Setup:
    """The trainer's front-end over cached inputs, its problem extras and the ground truth."""

    def __init__(self, seq_dir: Path, preset: str, overrides: dict, vo_sigmas: tuple[float, float] | None):
        from islam_gtsam import pipeline
        from islam_gtsam.config import load_config

        self.cfg = load_config(preset, overrides)
        setup = pipeline.learning_setup(seq_dir, self.cfg)
        self.sequence = setup.sequence
        trainer = setup.trainer()
        if trainer.groundtruth is None:
            raise SystemExit(f"{seq_dir}: no ground truth at the frames; the diagnosis needs one")
        self.frontend, self.gt, self.extras = trainer.frontend, trainer.groundtruth, trainer.extras
        if vo_sigmas is not None:
            # a constant VO covariance (rotation rad, translation m), used with backend.use_covariances
            K = len(self.sequence) - 1
            cov = np.diag([vo_sigmas[0] ** 2] * 3 + [vo_sigmas[1] ** 2] * 3)
            self.extras = dataclasses.replace(self.extras, cov_vo=np.tile(cov, (K, 1, 1)))
        self.net = self.frontend.vo.posenet
        T = np.asarray(self.gt.T_world_body)
        self.T_rel_gt = torch.as_tensor(np.linalg.inv(T[:-1]) @ T[1:])

    def flat_grad(self) -> torch.Tensor:
        return torch.cat([p.grad.reshape(-1) for p in self.net.parameters()])

    def one_step_gradient(self) -> tuple[torch.Tensor, float]:
        from islam_gtsam.backend import solve
        from islam_gtsam.learning.measurements import to_problem
        from islam_gtsam.learning.one_step import one_step_backward

        self.net.zero_grad()
        live = self.frontend.forward(frozenset({"vo"}))
        problem = to_problem(live, self.extras)
        result = solve(problem, self.cfg.backend)
        parts = one_step_backward(problem, result, self.cfg.backend, live)
        return self.flat_grad().clone(), float(parts["U"])

    def supervised_gradient(self) -> torch.Tensor:
        self.net.zero_grad()
        live = self.frontend.forward(frozenset({"vo"}))
        T = live.T_vo.double()
        R_err = self.T_rel_gt[:, :3, :3].transpose(1, 2) @ T[:, :3, :3]
        cos = ((R_err.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
        per_pair = 4 * (1 - cos) + ((T[:, :3, 3] - self.T_rel_gt[:, :3, 3]) ** 2).sum(-1)
        per_pair[torch.as_tensor(live.vo_valid)].sum().backward()
        return self.flat_grad().clone()

    def evaluate(self) -> dict[str, float]:
        """U* of the re-solved graph, VO / PVGO ATE and the VO's errors against ground truth."""
        from islam_gtsam.backend import solve
        from islam_gtsam.learning.measurements import to_problem
        from islam_gtsam.learning.trainer import ate_rmse, chain_vo

        with torch.no_grad():
            live = self.frontend.forward(frozenset())
        result = solve(to_problem(live, self.extras), self.cfg.backend)
        T_vo = live.T_vo.double().numpy()
        out = {
            "U*": float(result.cost),
            "VO": _safe(lambda: ate_rmse(self.gt, chain_vo(self.extras.T_world_body0, T_vo, live.vo_valid))),
            "PVGO": _safe(lambda: ate_rmse(self.gt, result.T_world_body)),
        }
        out.update(vo_errors(torch.as_tensor(T_vo), self.T_rel_gt, np.asarray(live.vo_valid)))
        return out

    def step(self, direction: torch.Tensor, size: float) -> None:
        with torch.no_grad():
            offset = 0
            for p in self.net.parameters():
                n = p.numel()
                p -= size * direction[offset : offset + n].view_as(p)
                offset += n


def _safe(f) -> float:
    try:
        return float(f())
    except Exception:  # a collapsed trajectory cannot be aligned: report it as nan
        return float("nan")


def vo_errors(T_vo: torch.Tensor, T_gt: torch.Tensor, valid: np.ndarray) -> dict[str, float]:
    """Mean rotation error (deg), mean translation-direction error (deg), median length ratio over valid pairs."""
    v = torch.as_tensor(valid, dtype=torch.bool)
    R_err = T_gt[v, :3, :3].transpose(1, 2) @ T_vo[v, :3, :3]
    rot = torch.arccos(((R_err.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    t, t_gt = T_vo[v, :3, 3], T_gt[v, :3, 3]
    direction = torch.arccos(torch.nn.functional.cosine_similarity(t, t_gt, dim=-1).clamp(-1, 1))
    ratio = t.norm(dim=-1) / t_gt.norm(dim=-1).clamp_min(1e-9)
    return {
        "rot_deg": math.degrees(rot.mean()),
        "dir_deg": math.degrees(direction.mean()),
        "length_ratio": float(ratio.median()),
    }


def scale_table(setup: Setup) -> list[tuple[str, float, float, int]]:
    """(inputs, median length ratio, mean |1 - ratio|, valid pairs) of the scale corrector per R / tau source."""
    from islam_gtsam.frontend.posenet import intrinsics_layer
    from islam_gtsam.frontend.scale import scale_mask, solve_scale
    from islam_gtsam.frontend.vo import invert_motion, motion_matrix

    vo, x = setup.frontend.vo, setup.frontend.vo_inputs
    T_body_cam = torch.as_tensor(vo.T_body_cam0, dtype=torch.float64)
    T_cam_gt = torch.linalg.inv(T_body_cam) @ setup.T_rel_gt @ T_body_cam
    inv_gt = torch.linalg.inv(T_cam_gt).float()  # T_cam_k+1_cam_k, as the scale corrector takes it
    with torch.no_grad():
        _, _, h, w = x.flow.shape
        omega, t_unit = vo.posenet(x.flow, intrinsics_layer(x.K, h, w))
        inv_net = invert_motion(motion_matrix(omega, t_unit))
    mask = scale_mask(x.edges, x.disparity, vo.min_disparity_px / vo.factor)
    true_length = setup.T_rel_gt[:, :3, 3].norm(dim=-1)
    rows = []
    for label, R, tau in (
        ("true R, true direction", inv_gt, inv_gt),
        ("network R, true direction", inv_net, inv_gt),
        ("true R, network direction", inv_gt, inv_net),
        ("network R, network direction", inv_net, inv_net),
    ):
        t = tau[:, :3, 3] / tau[:, :3, 3].norm(dim=-1, keepdim=True)
        res = solve_scale(
            x.flow,
            x.depth,
            mask,
            x.K,
            R[:, :3, :3],
            t,
            min_pixels=vo.min_pixels,
            fallback=0.0,
            refine_iterations=vo.refine_iterations,
            robust=vo.robust,
            robust_scale_px=vo.robust_px_q,
        )
        ratio = (res.s.double() / true_length)[res.valid]
        rows.append((label, float(ratio.median()), float((1 - ratio).abs().mean()), int(res.valid.sum())))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--preset", default="synthetic")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=224)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--vo-sigmas", default="", help="'rot_rad,trans_m': constant VO covariance (with use_covariances)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    overrides = {
        "data.image_width_px": args.width,
        "data.image_height_px": args.height,
        **parse_overrides(args.overrides),
    }
    sigmas = tuple(float(s) for s in args.vo_sigmas.split(",")) if args.vo_sigmas else None
    setup = Setup(args.sequence, args.preset, overrides, sigmas)

    g_u, U = setup.one_step_gradient()
    g_sup = setup.supervised_gradient()
    cosine = float(g_u @ g_sup / (g_u.norm() * g_sup.norm()))
    agree = float((torch.sign(g_u) == torch.sign(g_sup)).float().mean())
    print(
        f"## {args.sequence.name} ({args.width} x {args.height}, preset {args.preset}"
        f"{', ' + ', '.join(args.overrides) if args.overrides else ''}{', VO sigmas ' + args.vo_sigmas if sigmas else ''})\n"
    )
    print("| U at P* | norm g_U | norm g_sup | cosine(g_U, g_sup) | sign agreement |")
    print("|---|---|---|---|---|")
    print(f"| {U:.4g} | {g_u.norm():.3e} | {g_sup.norm():.3e} | {cosine:+.3f} | {agree:.3f} |\n")

    base = copy.deepcopy(setup.net.state_dict())
    print(
        "| step | size | U* re-solved | VO ATE (m) | PVGO ATE (m) | VO rot err (deg) | VO dir err (deg) | VO length ratio |"
    )
    print("|---|---|---|---|---|---|---|---|")
    steps = [("none", None, 0.0)]
    steps += [("-g_U / norm", g_u / g_u.norm(), s) for s in (1e-4, 3e-4, 1e-3, 3e-3)]
    steps += [("-g_sup / norm", g_sup / g_sup.norm(), s) for s in (1e-4, 1e-3)]
    steps += [("Adam step 1: -lr sign g_U", torch.sign(g_u), s) for s in (1e-6, 3e-6, 1e-5, 3e-5, 3e-4)]
    for label, direction, size in steps:
        setup.net.load_state_dict(base)
        if direction is not None:
            setup.step(direction, size)
        e = setup.evaluate()
        print(
            f"| {label} | {size:g} | {e['U*']:.4g} | {e['VO']:.3f} | {e['PVGO']:.3f} | {e['rot_deg']:.3f} | "
            f"{e['dir_deg']:.2f} | {e['length_ratio']:.3f} |"
        )
    setup.net.load_state_dict(base)

    print("\n| scale corrector fed with | median length / true | mean abs(1 - length / true) | valid pairs |")
    print("|---|---|---|---|")
    for label, median, mad, n in scale_table(setup):
        print(f"| {label} | {median:.3f} | {mad:.3f} | {n} |")


if __name__ == "__main__":
    main()
