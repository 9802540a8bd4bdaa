"""Adaptation benchmark: the paper's imperative-learning protocol across a domain gap, in one command.

    .venv/bin/python benchmarks/adaptation.py --quick        # 1 EuRoC + 2 KITTI renders of 10 s, reduced size
    .venv/bin/python benchmarks/adaptation.py                # full: 4 EuRoC 30 s (640x448) + 3 KITTI 60 s (640x192)
        [--gap NAME] [--modes epipolar,regression] [--variants adam,safe,head] [--parts a,b,c]
        [--epochs-euroc 17] [--epochs-kitti 13] [--lr 3e-6] [--only NAMES] [--renders DIR] [--out DIR]

Target-domain sequences are rendered (cached under $ISLAM_RENDERS like benchmarks/fusion.py, whose
helpers this reuses) along the shared EuRoC and KITTI ground truths with a domain gap the networks
were not pretrained on: `--gap NAME` is one of GAPS below (made from `synth` options that exist
today), or any preset name that `islam-gtsam synth --gap` accepts, which is then passed through.
Every render uses its own world seed (100 + its index), never a pretraining or fusion seed.

Then, each run `islam-gtsam run` in its own folder (cached: a finished run is read back, an
interrupted one resumes from its learning checkpoint; bench.json records the command, wall time
and the child's peak RSS):

(a) test-time adaptation on the sequence itself, as the authors' public scripts do: train_portion 1,
    only the pose network and the IMU denoiser learn (flow and stereo are fixed: they are not
    learned here at all), Adam at lr 3e-6, one step per pass over the sequence, VO and IMU epochs
    alternating, 17 epochs on EuRoC-like and 13 on KITTI-like sequences; the per-iteration ATE
    curve (the paper's Fig. 4) comes from the run's learning/metrics.csv;
(b) the half split (Table V): within each dataset, adapt on one half of the sequences (one after
    the other, each from the previous one's networks; the first is (a)'s run), then run the other
    half without learning with the adapted networks, against the shipped ones ((a)'s "before");
(c) IMU adaptation under the IMU gap: schedule imu only, the denoiser alone learns.

Each of (a) and (b) runs for both pose-net modes (with the epipolar layer, the default, and the
regression alone: frontend.vo.pose_refine_iterations=0) and for each step variant (VARIANTS: the
authors' plain Adam, the safe step, the safe step on the pose net's head alone, ...), so the step
choices are measured side by side. It prints before / after ATE of VO, IMU and PVGO per sequence
(every sequence, also those that got worse), the curves, time and peak memory, and the targets of
issue 11 met or not; docs/imperative.md shows runs of it.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))
import fusion  # sibling benchmark: render cache, flight start, run bookkeeping

log = logging.getLogger("adaptation")

ESTIMATES = ("VO", "IMU", "PVGO")
PAPER = {"VO": -22.0, "IMU": -4.0, "PVGO": -10.0}  # iSLAM's mean same-sequence changes (EuRoC)
TARGETS = {"VO": -20.0, "IMU": -4.0, "PVGO": -10.0}  # issue 11, (a)
HALF_SPLIT_TARGET, WORST_ALLOWED = -10.0, 3.0  # issue 11, (b) and item 4 (%)

# Domain gaps made from the synth options of today (sim.*); each value is a list of `--set` overrides.
# Pretraining (learning/pretrain_data.py, pretrain_imu.py) saw clean renders at constant exposure, no
# sensor noise, no blur, and IMU turn-on biases of the simulator's default spread.
PHOTOMETRIC = {
    "sim.exposure_change": 0.3,  # log-gain random walk per sqrt(s): auto-exposure drift
    "sim.image_noise_dn": 3.0,  # read + shot noise of a real CMOS at 8 bit
    "sim.motion_blur_samples": 3,  # renders averaged over the exposure
    "sim.exposure_time_s": 0.01,
}
IMU_GAP = {
    "sim.bias0_gyro_sigma": 0.02,  # 4x the default turn-on gyro bias spread (rad/s)
    "sim.bias0_acc_sigma": 0.2,  # 4x the default accelerometer bias spread (m/s^2)
    "sim.imu_noise_scale": 2.0,
}  # twice the datasheet white noise and random walk
GAPS: dict[str, dict[str, float]] = {
    "local-photo": PHOTOMETRIC,
    "local-imu": IMU_GAP,
    "local-photo-imu": {**PHOTOMETRIC, **IMU_GAP},
}
# 'real': each dataset's own synth preset (simulator.md): euroc_real on the EuRoC-like renders,
# kitti_real on the KITTI-like ones; any other synth --gap preset name applies to every render.
REAL_GAP = {"euroc": "euroc_real", "kitti": "kitti_real"}
DEFAULT_GAP = "real"

MODES = {"epipolar": {}, "regression": {"frontend.vo.pose_refine_iterations": 0}}
VARIANTS: dict[str, dict] = {
    "adam": {"learning.safe_step": False},  # the authors': plain Adam
    "safe": {"learning.safe_step": True},  # accept a step only if U* falls
    "head": {"learning.safe_step": True, "learning.vo_trainable": "head"},  # ... on the pose head alone
    "sgd": {"learning.safe_step": True, "learning.optimizer": "sgd"},  # plain gradient steps (--sgd-lr)
    # validation in U: a quarter of the pairs (blocks of 10) teach nothing; a step must not raise
    # their U* (nor the training pairs')
    "val": {"learning.safe_step": True, "learning.validation_fraction": 0.25},
    "headval": {"learning.safe_step": True, "learning.vo_trainable": "head", "learning.validation_fraction": 0.25},
    # the epipolar refinement's per-pixel weights alone (3.3 k parameters, attached at zero)
    "conf": {"learning.safe_step": True, "learning.vo_trainable": "confidence"},
    "confval": {
        "learning.safe_step": True,
        "learning.vo_trainable": "confidence",
        "learning.validation_fraction": 0.25,
    },
    # pose-net steps that leave the mean VO rotation unchanged (U cannot see it with gyro bias states)
    "hold": {"learning.safe_step": True, "learning.vo_hold_mean": "rotation"},
    "holdm": {"learning.safe_step": True, "learning.vo_hold_mean": "motion"},  # ... and the mean translation
    # a robust upper level: each pair's dU/dz clipped to 3x the median pair's
    "clip": {"learning.safe_step": True, "learning.pair_grad_clip": 3.0},
    "clipval": {"learning.safe_step": True, "learning.pair_grad_clip": 3.0, "learning.validation_fraction": 0.25},
    # the bias states of the learning's lower level: a prior of the sensor spec's turn-on sigma on B(0)
    # (learning.bias_prior_sigma_*: 5e-3 rad/s, 5e-2 m/s^2), or held at the pre-learning estimate
    "prior": {"learning.safe_step": True, "learning.bias": "prior"},
    "fixed": {"learning.safe_step": True, "learning.bias": "fixed"},
    # a robust upper level: each pair's VO dU/dz weighted by the Cauchy kernel's rho' (width 2x the median)
    "cauchy": {"learning.safe_step": True, "learning.upper_kernel": "cauchy"},
    "priorcauchy": {"learning.safe_step": True, "learning.bias": "prior", "learning.upper_kernel": "cauchy"},
    # plain gradient steps (--sgd-lr) with the options above: Adam's first steps move every weight by about
    # its rate whatever the gradient, so a reweighted or re-posed dU/dz changes its step little
    "sgdprior": {"learning.safe_step": True, "learning.optimizer": "sgd", "learning.bias": "prior"},
    "sgdcauchy": {"learning.safe_step": True, "learning.optimizer": "sgd", "learning.upper_kernel": "cauchy"},
    "sgdpc": {
        "learning.safe_step": True,
        "learning.optimizer": "sgd",
        "learning.bias": "prior",
        "learning.upper_kernel": "cauchy",
    },
    # the authors' protocol as their scripts run it: plain Adam at 3e-6 (whatever --lr), the pose head alone
    "paper": {"learning.safe_step": False, "learning.vo_trainable": "head"},
}
VARIANT_LR = {"paper": 3e-6}  # variants with a rate of their own (sgd: --sgd-lr)
DEFAULT_VARIANTS = "adam,safe,head"
EPOCHS = {"euroc": 17, "kitti": 13}  # the authors' scripts


# ---------------------------------------------------------------------------------------------
# the sequences


@dataclasses.dataclass(frozen=True)
class GapSpec(fusion.Spec):
    """A fusion.Spec rendered with a domain gap: extra synth arguments after the spec's own."""

    gap: str = DEFAULT_GAP
    gap_args: tuple[str, ...] = ()

    def synth_args(self) -> list[str]:
        return super().synth_args() + list(self.gap_args)


def synth_has_gap_option(python: str) -> bool:
    out = subprocess.run(
        [python, "-m", "islam_gtsam.cli", "synth", "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=fusion._env(),
        check=False,
    )
    return "--gap" in out.stdout


def gap_args(name: str, python: str) -> dict[str, tuple[str, tuple[str, ...]]]:
    """Per dataset ('euroc', 'kitti'): (the gap's name in render folders, synth arguments) of gap
    `name`: a local GAPS entry, 'none', 'real' (each dataset's own synth preset, REAL_GAP), or any
    other `synth --gap` preset, passed through to every render."""
    if name in GAPS:
        a = tuple(x for k, v in GAPS[name].items() for x in ("--set", f"{k}={v}"))
        return {d: (name, a) for d in EPOCHS}
    if name == "none":
        return {d: (name, ()) for d in EPOCHS}
    if not synth_has_gap_option(python):
        raise SystemExit(
            f"unknown gap '{name}': choose one of {', '.join([*GAPS, 'none'])} "
            "(synth has no --gap presets in this checkout)"
        )
    if name == "real":
        return {d: (REAL_GAP[d], ("--gap", REAL_GAP[d])) for d in EPOCHS}
    return {d: (name, ("--gap", name)) for d in EPOCHS}


def _spec(
    name: str,
    trajectory: Path,
    preset: str,
    seconds: float,
    start,
    width: int,
    height: int,
    seed: int,
    gap: str,
    args: tuple[str, ...],
) -> GapSpec:
    tag = f"adapt_{name}_{seconds:g}s_{width}x{height}_seed{seed}_{gap}"
    return GapSpec(
        tag, trajectory, preset, seconds, start, width=width, height=height, seed=seed, gap=gap, gap_args=args
    )


def specs_for(tier: str, gaps: dict[str, tuple[str, tuple[str, ...]]]) -> list[GapSpec]:
    """The tier's sequences; gaps = gap_args(...): per dataset, (gap name, synth arguments)."""
    root = fusion.data_root()
    euroc_gt = {
        "MH_01": "MH_01_easy.txt",
        "MH_03": "MH_03_medium.txt",
        "V1_01": "V1_01_easy.txt",
        "V1_03": "V1_03_difficult.txt",
    }
    if tier == "quick":
        # small enough for one session on 2 shared cores: one EuRoC-like (the costlier kind) and two
        # KITTI-like sequences, so the half split (the paper's Table V is KITTI) has a pair to swap
        euroc, kitti, e_s, k_s, e_size, k_size = ["MH_01"], ["00", "02"], 10.0, 10.0, (320, 224), (512, 160)
    else:
        euroc, kitti, e_s, k_s, e_size, k_size = (
            ["MH_01", "MH_03", "V1_01", "V1_03"],
            ["00", "02", "03"],
            30.0,
            60.0,
            (640, 448),
            (640, 192),
        )
    # where the render starts: the detected flight start, except MH_01, whose flight begins with an
    # initialization shake and then rests from 20 s to 45 s (a 10 s render there would hardly move)
    start = {"MH_01": 50.0}
    out, seed = [], 100
    for n in euroc:
        out.append(
            _spec(
                f"euroc_{n}",
                root / "euroc" / "groundtruth" / euroc_gt[n],
                "euroc",
                e_s,
                start.get(n, "flight"),
                *e_size,
                seed,
                *gaps["euroc"],
            )
        )
        seed += 1
    for n in kitti:
        out.append(
            _spec(f"kitti_{n}", root / "kitti" / "poses" / f"{n}.txt", "kitti", k_s, 0.0, *k_size, seed, *gaps["kitti"])
        )
        seed += 1
    return out


def label(spec: GapSpec) -> str:
    """'adapt_euroc_MH_01_...' -> 'MH_01', 'adapt_kitti_00_...' -> 'kitti_00'."""
    parts = spec.name.split("_")
    return "_".join(parts[2:4]) if parts[1] == "euroc" else "_".join(parts[1:3])


# ---------------------------------------------------------------------------------------------
# runs


def run_cli(render_dir: Path, out_dir: Path, preset: str, overrides: dict, python: str, code: Path) -> dict:
    """`islam-gtsam run RENDER -c PRESET -o OUT --set k=v ...` in its own folder; read back when done
    (metrics.json + bench.json), resumed when interrupted (the trainer's checkpoint). Returns bench.json."""
    record_path = out_dir / fusion.BENCH_FILE
    if (out_dir / fusion.RUN_DONE).is_file() and record_path.is_file():
        rec = json.loads(record_path.read_text())
        if rec.get("returncode") == 0:
            return rec
    out_dir.mkdir(parents=True, exist_ok=True)
    sets = [x for k, v in overrides.items() for x in ("--set", f"{k}={v}")]
    cmd = [python, "-m", "islam_gtsam.cli", "run", str(render_dir), "-c", preset, "-o", str(out_dir), *sets]
    env = fusion._env()
    env["PYTHONPATH"] = str(code)
    log.info("running %s", " ".join(cmd))
    t0 = time.perf_counter()
    with open(out_dir / "run.log", "a") as fh:
        proc = subprocess.Popen(["nice", "-n", "5", *cmd], stdout=fh, stderr=subprocess.STDOUT, cwd=code, env=env)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak RSS
        rc = os.waitstatus_to_exitcode(status)
    record = {
        "command": " ".join(cmd),
        "code": str(code),
        "git": fusion._git_rev(code),
        "returncode": rc,
        "wall_s": time.perf_counter() - t0,
        "peak_rss_mib": usage.ru_maxrss / 1024.0,
    }
    if rc != 0:
        record["error"] = fusion._last_error_line(out_dir / "run.log")
        log.error("%s: run failed (exit %d): %s", out_dir, rc, record["error"])
    from islam_gtsam.io_utils import write_json_atomic

    write_json_atomic(record_path, record)
    return record


def read_run(out_dir: Path) -> dict:
    """ATE before / after of VO, IMU, PVGO, the per-iteration curve, steps accepted, wall, peak."""
    nan = float("nan")
    row = {
        "before": {e: nan for e in ESTIMATES},
        "after": {e: nan for e in ESTIMATES},
        "curve": [],
        "wall_s": nan,
        "peak_mib": nan,
        "status": "not run",
        "steps": "",
        "U": (nan, nan),
    }
    rec_path = out_dir / fusion.BENCH_FILE
    rec = json.loads(rec_path.read_text()) if rec_path.is_file() else {}
    row["wall_s"], row["peak_mib"] = rec.get("wall_s", nan), rec.get("peak_rss_mib", nan)
    if rec.get("returncode", 0) != 0:
        row["status"] = f"failed: {rec.get('error', '')}"
    if not (out_dir / fusion.RUN_DONE).is_file():
        return row
    m = json.loads((out_dir / fusion.RUN_DONE).read_text())
    row["status"] = "ok" if rec.get("returncode", 0) == 0 else row["status"]
    for e in ESTIMATES:
        row["after"][e] = (m.get("ate_rmse_m") or {}).get(e, nan)
        row["before"][e] = (m.get("ate_rmse_before_learning_m") or {}).get(e, nan)
    curve_file = out_dir / "learning" / "metrics.csv"
    if curve_file.is_file():
        with open(curve_file) as fh:
            rows = list(csv.DictReader(fh))
        row["curve"] = [
            {
                "trained": r["trained"],
                "U": _num(r["U"]),
                "VO": _num(r["ate_vo_m"]),
                "IMU": _num(r["ate_imu_m"]),
                "PVGO": _num(r["ate_pvgo_m"]),
                "step": _num(r.get("step_fraction", "")),
                "U_val": _num(r.get("U_val", "")),
                "top5": _num(r.get("grad_top5_share", "")),
            }
            for r in rows
        ]
        if rows:
            fractions = [c["step"] for c in row["curve"] if np.isfinite(c["step"])]
            if fractions:
                row["steps"] = (
                    f"{sum(f == 1.0 for f in fractions)} full, {sum(0 < f < 1 for f in fractions)} "
                    f"part, {sum(f == 0 for f in fractions)} rejected"
                )
            row["U"] = (row["curve"][0]["U"], row["curve"][-1]["U"])
    return row


def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def pct(before: float, after: float) -> float:
    if not (np.isfinite(before) and np.isfinite(after)) or before <= 0:
        return float("nan")
    return 100.0 * (after - before) / before


def _f(x, fmt=".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def step_label(r: dict) -> str:
    return f"{r['variant']}, lr {r['lr']:g}" if "lr" in r else r["variant"]


def _p(x) -> str:
    return "-" if not math.isfinite(x) else f"{x:+.1f} %"


def base_overrides(spec: GapSpec, iterations: int, lr: float, mode: str, variant: str, sgd_lr: float) -> dict:
    o = {
        "data.image_width_px": spec.width,
        "data.image_height_px": spec.height,
        "eval.plots": "false",
        "learning.iterations": iterations,
        "learning.schedule": "alternate",
        "learning.lr_vo": lr,
        "learning.lr_imu": lr,
        **MODES[mode],
        **VARIANTS[variant],
    }
    if VARIANTS[variant].get("learning.optimizer") == "sgd":
        o["learning.lr_vo"] = o["learning.lr_imu"] = sgd_lr
    elif variant in VARIANT_LR:
        o["learning.lr_vo"] = o["learning.lr_imu"] = VARIANT_LR[variant]
    return o


def variant_lr(variant: str, args) -> float:
    """The learning rate a variant runs at: --sgd-lr for the sgd ones, its own for VARIANT_LR, else --lr."""
    if VARIANTS[variant].get("learning.optimizer") == "sgd":
        return args.sgd_lr
    return VARIANT_LR.get(variant, args.lr)


# ---------------------------------------------------------------------------------------------
# the three parts


def run_tag(mode: str, variant: str, args) -> str:
    """A run folder's name: pose-net mode (or 'imu'), step variant, learning rate, epochs."""
    lr = variant_lr(variant, args)
    return f"{mode}_{variant}_lr{lr:g}_ep{args.epochs['euroc']}-{args.epochs['kitti']}"


def part_a(specs, renders, args, out: Path) -> list[dict]:
    rows = []
    for spec in specs:
        for mode in args.modes:
            for variant in args.variants:
                d = out / "a" / spec.name / run_tag(mode, variant, args)
                o = base_overrides(spec, args.epochs[spec.preset], args.lr, mode, variant, args.sgd_lr)
                if not isinstance(renders[spec.name], Exception):
                    run_cli(renders[spec.name], d, spec.preset, o, args.python, args.code)
                rows.append(
                    {
                        "sequence": label(spec),
                        "preset": spec.preset,
                        "mode": mode,
                        "variant": variant,
                        "lr": variant_lr(variant, args),
                        "dir": str(d),
                        **read_run(d),
                    }
                )
    return rows


def halves(names: list[str]) -> list[tuple[list[str], list[str]]]:
    """The two half splits of a dataset's sequences: first half -> rest, and rest -> first half."""
    h = len(names) // 2
    if h == 0:
        return []
    a, b = names[:h], names[h:]
    return [(a, b), (b, a)]


def part_b(specs, renders, args, out: Path, rows_a: list[dict]) -> list[dict]:
    by_name = {s.name: s for s in specs}
    a_dir = {(r["sequence"], r["mode"], r["variant"]): Path(r["dir"]) for r in rows_a}
    rows = []
    for preset in ("euroc", "kitti"):
        names = [s.name for s in specs if s.preset == preset]
        for train, test in halves(names):
            for mode in args.modes:
                for variant in args.variants:
                    first = by_name[train[0]]
                    adapted = a_dir[(label(first), mode, variant)]
                    chain = [train[0]]
                    for name in train[1:]:  # each further training sequence from the previous networks
                        spec = by_name[name]
                        chain.append(name)
                        d = (
                            out
                            / "b"
                            / ("adapt_" + "+".join(label(by_name[c]) for c in chain))
                            / run_tag(mode, variant, args)
                        )
                        o = {
                            **base_overrides(spec, args.epochs[preset], args.lr, mode, variant, args.sgd_lr),
                            **_checkpoints(adapted),
                        }
                        run_cli(renders[name], d, preset, o, args.python, args.code)
                        adapted = d
                    tag = "+".join(label(by_name[c]) for c in chain)
                    for name in test:
                        spec = by_name[name]
                        d = out / "b" / f"test_{label(spec)}_after_{tag}" / run_tag(mode, variant, args)
                        o = {**base_overrides(spec, 0, args.lr, mode, variant, args.sgd_lr), **_checkpoints(adapted)}
                        if (adapted / fusion.RUN_DONE).is_file() and not isinstance(renders[name], Exception):
                            run_cli(renders[name], d, preset, o, args.python, args.code)
                        shipped = read_run(a_dir[(label(spec), mode, variant)])
                        got = read_run(d)
                        rows.append(
                            {
                                "train": tag,
                                "sequence": label(spec),
                                "preset": preset,
                                "mode": mode,
                                "variant": variant,
                                "lr": variant_lr(variant, args),
                                "before": shipped["before"],
                                "after": got["after"],
                                "wall_s": got["wall_s"],
                                "peak_mib": got["peak_mib"],
                                "status": got["status"],
                            }
                        )
    return rows


def _checkpoints(run_dir: Path) -> dict:
    ck = run_dir / "checkpoints"
    return {
        "frontend.vo.pose_checkpoint": str(ck / "posenet.pt"),
        "frontend.imu.denoiser_checkpoint": str(ck / "imu_denoiser.pt"),
    }


def part_c(specs, renders, args, out: Path) -> list[dict]:
    rows = []
    for spec in specs:
        for variant in [v for v in args.variants if v != "head"] or ["adam"]:  # 'head' is a pose-net subset
            d = out / "c" / spec.name / run_tag("imu", variant, args)
            o = {
                **base_overrides(spec, args.epochs[spec.preset], args.lr, "epipolar", variant, args.sgd_lr),
                "learning.schedule": "imu",
            }
            if not isinstance(renders[spec.name], Exception):
                run_cli(renders[spec.name], d, spec.preset, o, args.python, args.code)
            rows.append(
                {
                    "sequence": label(spec),
                    "preset": spec.preset,
                    "mode": "epipolar",
                    "variant": variant,
                    "lr": variant_lr(variant, args),
                    **read_run(d),
                }
            )
    return rows


# ---------------------------------------------------------------------------------------------
# tables


def table_a(rows: list[dict], title: str) -> str:
    head = [
        "sequence",
        "pose net",
        "step",
        *(f"{e} before / after [m]" for e in ESTIMATES),
        *(f"{e} change" for e in ESTIMATES),
        "U first / last",
        "safe steps",
        "wall [s]",
        "peak [MiB]",
        "status",
    ]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        b, a = r["before"], r["after"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["sequence"],
                    r["mode"],
                    step_label(r),
                    *(f"{_f(b[e])} / {_f(a[e])}" for e in ESTIMATES),
                    *(_p(pct(b[e], a[e])) for e in ESTIMATES),
                    f"{_f(r['U'][0], '.4g')} / {_f(r['U'][1], '.4g')}",
                    r["steps"] or "-",
                    _f(r["wall_s"], ".0f"),
                    _f(r["peak_mib"], ".0f"),
                    r["status"],
                ]
            )
            + " |"
        )
    lines += ["", summary_table(rows)]
    return "\n".join(lines)


def summary_table(rows: list[dict]) -> str:
    """Per pose-net mode and step variant: mean and worst change of each estimate over the sequences."""
    head = [
        "pose net",
        "step",
        "sequences",
        *(f"{e} mean change" for e in ESTIMATES),
        *(f"{e} worst" for e in ("VO", "PVGO")),
        f"any worse than +{WORST_ALLOWED:g} %",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = sorted(
        {(r["mode"], r["variant"]) for r in rows}, key=lambda k: (list(MODES).index(k[0]), list(VARIANTS).index(k[1]))
    )
    for mode, variant in keys:
        group = [r for r in rows if (r["mode"], r["variant"]) == (mode, variant)]
        ch = {e: [pct(r["before"][e], r["after"][e]) for r in group] for e in ESTIMATES}
        ch = {e: [c for c in v if math.isfinite(c)] for e, v in ch.items()}
        worse = [
            r["sequence"]
            for r in group
            if any(pct(r["before"][e], r["after"][e]) > WORST_ALLOWED for e in ("VO", "PVGO"))
        ]
        lines.append(
            "| "
            + " | ".join(
                [
                    mode,
                    step_label(group[0]),
                    str(len(ch["VO"])),
                    *(_p(float(np.mean(ch[e]))) if ch[e] else "-" for e in ESTIMATES),
                    *(_p(max(ch[e])) if ch[e] else "-" for e in ("VO", "PVGO")),
                    "no" if not worse else "yes: " + ", ".join(worse),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def table_curves(rows: list[dict]) -> str:
    """The per-iteration ATE (m) at the parameters each iteration starts from, then after the last
    step (metrics.json): the paper's Fig. 4 as numbers (learning/learning.png in each run draws it)."""
    lines = [
        (
            "### Per-iteration curves (ATE in m at the start of each iteration, then after the last; "
            "V = a VO epoch, I = an IMU epoch)"
        ),
        "",
    ]
    for r in rows:
        if not r["curve"]:
            continue
        marks = "".join("V" if c["trained"] == "vo" else "I" if c["trained"] == "imu" else "-" for c in r["curve"])
        lines.append(f"- {r['sequence']} {r['mode']} {step_label(r)} ({marks}):")
        for e in ESTIMATES:
            vals = [c[e] for c in r["curve"]] + [r["after"][e]]
            lines.append(f"  {e}: " + " ".join(_f(v) for v in vals))
        lines.append("  U: " + " ".join(_f(c["U"], ".4g") for c in r["curve"]))
        if any(math.isfinite(c.get("U_val", float("nan"))) for c in r["curve"]):
            lines.append("  U of the held-out pairs: " + " ".join(_f(c["U_val"], ".4g") for c in r["curve"]))
        if any(math.isfinite(c.get("top5", float("nan"))) for c in r["curve"]):
            lines.append(
                "  share of |dU/dz|^2 in the top 5 % of pairs: " + " ".join(_f(c["top5"], ".2f") for c in r["curve"])
            )
    return "\n".join(lines)


def table_b(rows: list[dict]) -> str:
    head = [
        "trained on",
        "tested on",
        "pose net",
        "step",
        "VO shipped / adapted [m]",
        "VO change",
        "PVGO shipped / adapted [m]",
        "PVGO change",
        "IMU change",
        "status",
    ]
    lines = [
        "### (b) Half split: adapted on one half, run without learning on the other",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        b, a = r["before"], r["after"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["train"],
                    r["sequence"],
                    r["mode"],
                    step_label(r),
                    f"{_f(b['VO'])} / {_f(a['VO'])}",
                    _p(pct(b["VO"], a["VO"])),
                    f"{_f(b['PVGO'])} / {_f(a['PVGO'])}",
                    _p(pct(b["PVGO"], a["PVGO"])),
                    _p(pct(b["IMU"], a["IMU"])),
                    r["status"],
                ]
            )
            + " |"
        )
    lines += ["", summary_table(rows)]
    return "\n".join(lines)


def table_c(rows: list[dict]) -> str:
    head = [
        "sequence",
        "step",
        "IMU before / after [m]",
        "IMU change",
        "PVGO before / after [m]",
        "PVGO change",
        "wall [s]",
        "peak [MiB]",
        "status",
    ]
    lines = [
        "### (c) IMU adaptation (schedule imu: the denoiser alone learns)",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        b, a = r["before"], r["after"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["sequence"],
                    step_label(r),
                    f"{_f(b['IMU'])} / {_f(a['IMU'])}",
                    _p(pct(b["IMU"], a["IMU"])),
                    f"{_f(b['PVGO'])} / {_f(a['PVGO'])}",
                    _p(pct(b["PVGO"], a["PVGO"])),
                    _f(r["wall_s"], ".0f"),
                    _f(r["peak_mib"], ".0f"),
                    r["status"],
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def verdict(rows_a: list[dict], rows_b: list[dict], rows_c: list[dict]) -> list[str]:
    """Issue 11's targets per pose-net mode and step variant, each met or not."""
    out = []
    for mode, variant in sorted({(r["mode"], r["variant"]) for r in rows_a + rows_b}):
        ga = [r for r in rows_a if (r["mode"], r["variant"]) == (mode, variant)]
        gb = [r for r in rows_b if (r["mode"], r["variant"]) == (mode, variant)]
        parts = []
        for e in ESTIMATES:
            ch = [c for c in (pct(r["before"][e], r["after"][e]) for r in ga) if math.isfinite(c)]
            if ch:
                m = float(np.mean(ch))
                parts.append(
                    f"(a) {e} {m:+.1f} % (target {TARGETS[e]:+.0f} %: {'met' if m <= TARGETS[e] else 'not met'})"
                )
        chb = [c for c in (pct(r["before"]["VO"], r["after"]["VO"]) for r in gb) if math.isfinite(c)]
        if chb:
            m = float(np.mean(chb))
            parts.append(
                f"(b) held-out VO {m:+.1f} % (target {HALF_SPLIT_TARGET:+.0f} %: "
                f"{'met' if m <= HALF_SPLIT_TARGET else 'not met'}), worst {max(chb):+.1f} % "
                f"(at most +{WORST_ALLOWED:g} %: {'met' if max(chb) <= WORST_ALLOWED else 'not met'})"
            )
        worst = [
            c for c in (pct(r["before"][e], r["after"][e]) for r in ga for e in ("VO", "PVGO")) if math.isfinite(c)
        ]
        if worst:
            parts.append(
                f"(a) worst VO/PVGO {max(worst):+.1f} % (at most +{WORST_ALLOWED:g} %: "
                f"{'met' if max(worst) <= WORST_ALLOWED else 'not met'})"
            )
        out.append(f"{mode} / {step_label((ga or gb)[0])}: " + "; ".join(parts))
    chc = [c for c in (pct(r["before"]["IMU"], r["after"]["IMU"]) for r in rows_c) if math.isfinite(c)]
    if chc:
        out.append(f"(c) IMU mean {float(np.mean(chc)):+.1f} % (target {TARGETS['IMU']:+.0f} %)")
    return out


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="MH_01 (320x224) and KITTI 00, 02 (512x160), 10 s each")
    p.add_argument("--gap", default=DEFAULT_GAP, help=f"domain gap: {', '.join(GAPS)}, none, or a synth --gap preset")
    p.add_argument("--modes", default="epipolar,regression", help="pose-net modes: epipolar, regression")
    p.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"step variants: {', '.join(VARIANTS)}")
    p.add_argument("--parts", default="a,b,c", help="which of (a) same sequence, (b) half split, (c) IMU")
    p.add_argument("--epochs-euroc", type=int, default=EPOCHS["euroc"])
    p.add_argument("--epochs-kitti", type=int, default=EPOCHS["kitti"])
    p.add_argument("--lr", type=float, default=3e-6, help="Adam rate of both networks (the authors' 3e-6)")
    p.add_argument("--sgd-lr", type=float, default=1e-3, help="rate of the sgd variant")
    p.add_argument("--only", default="", help="comma-separated sequence labels (MH_01, V1_01, 00, ...)")
    p.add_argument("--jobs", type=int, default=2, help="render processes (synth --jobs)")
    p.add_argument("--renders", type=Path, default=fusion.DEFAULT_RENDERS, help="render cache (env ISLAM_RENDERS)")
    p.add_argument("--out", type=Path, default=None, help="run folders (default runs/adaptation/<tier>_<gap>)")
    p.add_argument("--code", type=Path, default=REPO, help="checkout whose islam_gtsam runs")
    p.add_argument("--render-only", action="store_true")
    p.add_argument("--python", default=sys.executable)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    args.modes = [m for m in args.modes.split(",") if m]
    args.variants = [v for v in args.variants.split(",") if v]
    parts = set(args.parts.split(","))
    for m in args.modes:
        if m not in MODES:
            p.error(f"unknown mode {m}; choose from {', '.join(MODES)}")
    for v in args.variants:
        if v not in VARIANTS:
            p.error(f"unknown variant {v}; choose from {', '.join(VARIANTS)}")
    args.epochs = {"euroc": args.epochs_euroc, "kitti": args.epochs_kitti}
    tier = "quick" if args.quick else "full"
    specs = specs_for(tier, gap_args(args.gap, args.python))
    if args.only:
        keep = set(args.only.split(","))
        specs = [s for s in specs if label(s) in keep]
        if not specs:
            p.error(f"--only {args.only}: no sequence of the {tier} tier")
    args.renders, args.code = args.renders.resolve(), args.code.resolve()
    renders = fusion.render_all(specs, args.renders, args.python, args.jobs)
    if args.render_only:
        return 0 if all(isinstance(v, Path) for v in renders.values()) else 1
    out = (args.out or REPO / "runs" / "adaptation" / f"{tier}_{args.gap}").resolve()
    t0 = time.perf_counter()
    rows_a = part_a(specs, renders, args, out) if parts & {"a", "b"} else []
    rows_b = part_b(specs, renders, args, out, rows_a) if "b" in parts else []
    rows_c = part_c(specs, renders, args, out) if "c" in parts else []
    sizes = sorted({f"{s.preset} {s.width}x{s.height} {s.duration_s:g} s" for s in specs})
    text = [
        f"# adaptation benchmark, {tier} tier, gap {args.gap}, code {args.code} (git {fusion._git_rev(args.code)})",
        "",
        (
            f"- renders: {', '.join(sizes)}; world seeds 100+; gap synth args: {'; '.join(sorted({' '.join(s.gap_args) or '(none)' for s in specs}))}"
        ),
        (
            f"- epochs: EuRoC {args.epochs['euroc']}, KITTI {args.epochs['kitti']}; lr {args.lr:g} "
            f"(sgd variant {args.sgd_lr:g}); schedule alternate (VO epoch first)"
        ),
        "- variants: " + "; ".join(f"{v} = {VARIANTS[v]}" for v in args.variants),
        (
            f"- change = (after - before) / before, negative = better; this table took "
            f"{time.perf_counter() - t0:.0f} s (cached runs are read back)"
        ),
        "",
    ]
    if rows_a:
        text += [table_a(rows_a, "(a) Test-time adaptation on the sequence itself"), "", table_curves(rows_a), ""]
    if rows_b:
        text += [table_b(rows_b), ""]
    if rows_c:
        text += [table_c(rows_c), "", table_curves(rows_c), ""]
    text += ["### Targets (issue 11)", ""] + [f"- {v}" for v in verdict(rows_a, rows_b, rows_c)]
    text = "\n".join(text) + "\n"
    print(text)
    from islam_gtsam.io_utils import write_json_atomic, write_text_atomic

    write_text_atomic(out / "adaptation.md", text)
    write_json_atomic(out / "adaptation.json", {"a": rows_a, "b": rows_b, "c": rows_c})
    return 0


if __name__ == "__main__":
    sys.exit(main())
