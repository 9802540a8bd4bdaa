"""The imperative trainer: self-supervised learning of the pose network and the IMU denoiser through
the PVGO (paper section III-A, Fig. 2 and 4).

One imperative iteration:
    forward over the whole trajectory (cached front-end inputs) -> live measurements z = f_theta(x)
    -> detached PVGOProblem -> back-end solve (GTSAM, or PyPose when backend.backend = 'pypose')
    -> one-step U at P* (learning/one_step.py; or the unrolled U, learning.gradient = 'unrolled')
    -> backward -> Adam step of the network(s) this iteration trains.
VO and IMU epochs alternate (LearningConfig.schedule, epoch_iterations).

Outputs in `out_dir` (every write atomic; see DESIGN.md section 8):
- trainer.pt: models, optimizer states, iteration, RNG states and the metrics so far, written
  after EVERY iteration; a run whose process dies resumes from it where it stopped;
- metrics.csv: one row per iteration (U, each factor type's share, times, ATE of VO, IMU, PVGO
  when ground truth is given), rewritten from the checkpoint's rows so it never disagrees with it;
- learning.png: ATE and U over iterations (the paper's Fig. 4);
- posenet.pt / imu_denoiser.pt: the adapted models as ordinary model checkpoints.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import nn

from islam_gtsam.config import BackendConfig, LearningConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import write_text_atomic
from islam_gtsam.geometry.lie import compose_chain
from islam_gtsam.learning.checkpoint import load_checkpoint, save_checkpoint
from islam_gtsam.learning.measurements import LiveMeasurements, ProblemExtras, to_problem

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "trainer.pt"
METRICS_NAME = "metrics.csv"
PLOT_NAME = "learning.png"
MODEL_KINDS = {"vo": ("posenet", "posenet.pt"), "imu": ("imu_denoiser", "imu_denoiser.pt")}
FACTOR_TYPES = ("vo", "imu_rot", "tv", "dv", "loop", "prior")
CSV_COLUMNS = ("iteration", "epoch", "trained", "U", *(f"U_{k}" for k in FACTOR_TYPES), "solver_iterations",
               "converged", "grad_norm_vo", "grad_norm_imu", "forward_time_s", "solve_time_s", "backward_time_s",
               "iteration_time_s", "ate_vo_m", "ate_imu_m", "ate_pvgo_m")


class Frontend(Protocol):
    """What the trainer needs of a front-end over cached inputs."""

    def modules(self) -> dict[str, nn.Module]:
        """'vo' -> pose network, 'imu' -> IMU denoiser (either may be absent)."""

    def forward(self, train: frozenset[str]) -> LiveMeasurements:
        """Measurements of every frame pair; gradients are kept for the modules named in `train`."""


class PipelineFrontend:
    """The real front-end (StereoVO + ImuFrontend) over cached per-pair inputs.

    Args:
        vo: a StereoVO (pose net + scale corrector + body conjugation); its `forward` is used.
        vo_inputs: PairInputs of all K pairs (flow, disparity, depth, edges, K at 1/4 resolution).
        imu_frontend: an ImuFrontend; its denoiser (if any) is trained, else the raw IMU is used.
        imu: the sequence's ImuSamples; t_cam_ns: [N] frame timestamps.
        batch_size: pairs per pose-net batch.
    """

    def __init__(self, vo, vo_inputs, imu_frontend, imu, t_cam_ns: np.ndarray, batch_size: int = 16):
        self.vo, self.vo_inputs, self.imu_frontend, self.imu = vo, vo_inputs, imu_frontend, imu
        self.t_cam_ns = np.asarray(t_cam_ns, dtype=np.int64)
        self.dt_s = np.diff(self.t_cam_ns).astype(np.float64) * 1e-9
        self.batch_size = int(batch_size)
        if imu_frontend is None or imu is None:
            raise IslamError("imperative learning through the PVGO needs the IMU: give an ImuFrontend and the IMU log")
        K = int(vo_inputs.flow.shape[0])
        if K != len(self.t_cam_ns) - 1:
            raise IslamError(f"{K} cached VO pairs for {len(self.t_cam_ns)} frames; re-cache the front-end inputs")

    def modules(self) -> dict[str, nn.Module]:
        mods = {"vo": self.vo.posenet}
        if self.imu_frontend.denoiser is not None:
            mods["imu"] = self.imu_frontend.denoiser
        return mods

    def forward(self, train: frozenset[str]) -> LiveMeasurements:
        from islam_gtsam.frontend.vo import PairInputs

        T_body, valid = [], []
        K = len(self.dt_s)
        with torch.set_grad_enabled("vo" in train):
            for k0 in range(0, K, self.batch_size):
                sl = slice(k0, min(K, k0 + self.batch_size))
                batch = PairInputs(*(getattr(self.vo_inputs, f)[sl] for f in ("flow", "disparity", "depth", "edges", "K")))
                out = self.vo.forward(batch, torch.as_tensor(self.dt_s[sl]))
                T_body.append(out.T_body)
                valid.append(out.valid)
        with torch.set_grad_enabled("imu" in train):
            imu = self.imu_frontend.measure(self.imu, self.t_cam_ns)
        return LiveMeasurements(self.dt_s, torch.cat(T_body), torch.cat(valid).cpu().numpy().astype(bool),
                                imu.dR, imu.dp, imu.dv, imu.cov)


@dataclass(frozen=True)
class GroundTruthPoses:
    """Ground truth of the frames for the ATE columns: t_ns [N] int64, T_world_body [N, 4, 4]."""

    t_ns: np.ndarray
    T_world_body: np.ndarray


def chain_vo(T_world_body0: np.ndarray, T_vo: np.ndarray, vo_valid: np.ndarray) -> np.ndarray:
    """VO-only trajectory [N, 4, 4]: T_vo [K, 4, 4] chained from the first pose (unusable pairs: identity)."""
    T_used = np.where(np.asarray(vo_valid, dtype=bool)[:, None, None], T_vo, np.eye(4))
    return compose_chain(T_world_body0, T_used)


def ate_rmse(gt: GroundTruthPoses, T_est: np.ndarray, alignment: str = "se3") -> float:
    """ATE RMSE (m) of T_est [N, 4, 4] (same frames as gt) through islam_gtsam.evaluation."""
    from islam_gtsam.evaluation.metrics import align, as_trajectory, associate, ate

    pair = associate(as_trajectory((gt.t_ns, gt.T_world_body), "gt"), as_trajectory((gt.t_ns, T_est), "est"))
    T_aligned, _ = align(pair, alignment)
    return float(ate(pair.T_gt, T_aligned)[0]["rmse"])


def trained_modules(schedule: str, iteration: int, epoch_iterations: int, available: set[str]) -> frozenset[str]:
    """Which networks iteration `iteration` (0-based) trains: 'alternate' = VO on even epochs, IMU on odd."""
    if epoch_iterations < 1:
        raise IslamError(f"learning.epoch_iterations must be >= 1, got {epoch_iterations}")
    if schedule == "both":
        wanted = {"vo", "imu"}
    elif schedule in ("vo", "imu"):
        wanted = {schedule}
    elif schedule == "alternate":
        wanted = {"vo" if (iteration // epoch_iterations) % 2 == 0 else "imu"}
        if not wanted & available:  # only one network exists: it trains every epoch
            wanted = set(available)
    else:
        raise IslamError(f"unknown learning.schedule '{schedule}'; choose alternate, vo, imu or both")
    return frozenset(wanted & available)


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy_keys": torch.as_tensor(np_state[1].astype(np.int64)),
            "numpy_pos": int(np_state[2]), "numpy_gauss": [int(np_state[3]), float(np_state[4])],
            "python": list(random.getstate()[1]), "python_version": int(random.getstate()[0])}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_gauss"][0], state["numpy_gauss"][1]))
    random.setstate((state["python_version"], tuple(state["python"]), None))


def _grad_norm(module: nn.Module) -> float:
    grads = [p.grad.detach().reshape(-1) for p in module.parameters() if p.grad is not None]
    return float(torch.cat(grads).norm()) if grads else 0.0


class ImperativeTrainer:
    """Alternating imperative learning of the front-end's networks through the PVGO.

    Args:
        frontend: cached-input front-end (Frontend protocol; PipelineFrontend for the real modules).
        extras: priors, gravity and loop edges of the problem (fixed).
        backend_cfg: the solve (and U's weights).
        learning_cfg: iterations, schedule, learning rates, gradient kind.
        out_dir: where the checkpoint, metrics.csv and the plot go (None: nothing is written, no resume).
        groundtruth: frame poses for the ATE columns (None: no ATE).
        ate_alignment: 'se3' | 'sim3' | 'none'.
        resume: continue from out_dir/trainer.pt when it exists.
    """

    def __init__(self, frontend: Frontend, extras: ProblemExtras, backend_cfg: BackendConfig,
                 learning_cfg: LearningConfig, out_dir: str | Path | None = None,
                 groundtruth: GroundTruthPoses | None = None, ate_alignment: str = "se3", resume: bool = True):
        self.frontend, self.extras = frontend, extras
        self.backend_cfg, self.cfg = backend_cfg, learning_cfg
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.groundtruth, self.ate_alignment = groundtruth, ate_alignment
        self.modules = frontend.modules()
        if not self.modules:
            raise IslamError("nothing to train: the front-end has neither a pose network nor an IMU denoiser")
        lrs = {"vo": learning_cfg.lr_vo, "imu": learning_cfg.lr_imu}
        for name, lr in lrs.items():
            if not (math.isfinite(lr) and lr > 0):
                raise IslamError(f"learning.lr_{name} must be a positive number, got {lr}")
        if not trained_modules(learning_cfg.schedule, 0, learning_cfg.epoch_iterations, set(self.modules)):
            raise IslamError(f"learning.schedule '{learning_cfg.schedule}' trains no network of this front-end "
                             f"(it has {', '.join(sorted(self.modules))}); choose another schedule")
        self.optimizers = {name: torch.optim.Adam(m.parameters(), lr=lrs[name]) for name, m in self.modules.items()}
        self.iteration = 0  # iterations completed
        self.rows: list[dict[str, Any]] = []
        if resume and self.checkpoint_path is not None and self.checkpoint_path.is_file():
            self.load(self.checkpoint_path)

    # ------------------------------------------------------------------ persistence
    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / CHECKPOINT_NAME

    def state(self) -> dict[str, Any]:
        return {"models": {n: m.state_dict() for n, m in self.modules.items()},
                "optimizers": {n: o.state_dict() for n, o in self.optimizers.items()}}

    def save(self, path: str | Path) -> Path:
        """Atomic checkpoint of everything a resume needs."""
        st = self.state()
        return save_checkpoint(path, "trainer", st["models"], meta={
            "iteration": self.iteration, "rows": self.rows, "rng": _rng_state(),
            "learning": {k: getattr(self.cfg, k) for k in ("schedule", "lr_vo", "lr_imu", "gradient",
                                                             "epoch_iterations")}},
            optimizer=st["optimizers"])

    def load(self, path: str | Path) -> None:
        payload = load_checkpoint(path, "trainer")
        models, optimizers = payload["state_dict"], payload.get("optimizer", {})
        if set(models) != set(self.modules):
            raise IslamError(f"checkpoint {path} holds networks {sorted(models)}, this run trains "
                             f"{sorted(self.modules)}; use another --out folder")
        try:
            for name, module in self.modules.items():
                module.load_state_dict(models[name], strict=True)
                self.optimizers[name].load_state_dict(optimizers[name])
        except (RuntimeError, KeyError, ValueError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise IslamError(f"checkpoint {path} does not fit these networks ({first}); use another --out folder") from None
        meta = payload["meta"]
        self.iteration = int(meta["iteration"])
        self.rows = list(meta.get("rows", []))
        _set_rng_state(meta["rng"])
        log.info("resumed imperative learning from %s after %d iterations", path, self.iteration)

    def export_models(self) -> dict[str, Path]:
        """The adapted networks as ordinary model checkpoints (posenet.pt, imu_denoiser.pt)."""
        if self.out_dir is None:
            return {}
        out = {}
        for name, module in self.modules.items():
            kind, filename = MODEL_KINDS[name]
            out[name] = save_checkpoint(self.out_dir / filename, kind, module.state_dict(),
                                        model_config=getattr(module, "config", {}),
                                        meta={"imperative_iterations": self.iteration})
        return out

    def _write_metrics(self) -> None:
        if self.out_dir is None:
            return
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, restval="", extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
        write_text_atomic(self.out_dir / METRICS_NAME, buf.getvalue())

    # ------------------------------------------------------------------ one iteration
    def _ate_columns(self, problem, result_T: np.ndarray) -> dict[str, float | None]:
        if self.groundtruth is None:
            return {"ate_vo_m": None, "ate_imu_m": None, "ate_pvgo_m": None}
        from dataclasses import replace

        from islam_gtsam.backend.graph import initial_states

        T_vo = chain_vo(problem.T_world_body0, problem.T_vo, problem.vo_valid)
        T_imu, _ = initial_states(problem, replace(self.backend_cfg, init="imu"))
        return {"ate_vo_m": ate_rmse(self.groundtruth, T_vo, self.ate_alignment),
                "ate_imu_m": ate_rmse(self.groundtruth, T_imu, self.ate_alignment),
                "ate_pvgo_m": ate_rmse(self.groundtruth, result_T, self.ate_alignment)}

    def step(self) -> dict[str, Any]:
        """One imperative iteration; returns its metrics row (U etc. at the parameters before the step)."""
        from islam_gtsam.backend import solve

        t0 = time.perf_counter()
        it = self.iteration
        train = trained_modules(self.cfg.schedule, it, self.cfg.epoch_iterations, set(self.modules))
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        live = self.frontend.forward(train)
        problem = to_problem(live, self.extras)
        t1 = time.perf_counter()
        if self.cfg.gradient == "unrolled":
            from islam_gtsam.learning.unrolled import unrolled_objective

            out = unrolled_objective(problem, self.backend_cfg, self.cfg.unrolled_iterations, live=live,
                                     damping=self.cfg.unrolled_damping)
            t2 = time.perf_counter()
            out.objective.U.backward()
            parts = {"U": float(out.objective.U.detach()), **out.objective.parts_float()}
            T_star, solver_its, converged = out.T_world_body, self.cfg.unrolled_iterations, None
        elif self.cfg.gradient == "one_step":
            from islam_gtsam.learning.one_step import one_step_backward

            result = solve(problem, self.backend_cfg)
            t2 = time.perf_counter()
            parts = one_step_backward(problem, result, self.backend_cfg, live, method=self.cfg.one_step_method)
            T_star, solver_its, converged = result.T_world_body, result.iterations, bool(result.converged)
        else:
            raise IslamError(f"unknown learning.gradient '{self.cfg.gradient}'; choose one_step or unrolled")
        t3 = time.perf_counter()
        norms = {name: _grad_norm(self.modules[name]) if name in train else None for name in ("vo", "imu")}
        self._optimizer_step(train, norms)
        row = {"iteration": it, "epoch": it // self.cfg.epoch_iterations, "trained": "+".join(sorted(train)),
               "U": parts["U"], **{f"U_{k}": parts.get(k, 0.0) for k in FACTOR_TYPES},
               "solver_iterations": solver_its, "converged": converged,
               "grad_norm_vo": norms["vo"], "grad_norm_imu": norms["imu"],
               "forward_time_s": t1 - t0, "solve_time_s": t2 - t1, "backward_time_s": t3 - t2}
        row.update(self._ate_columns(problem, T_star))
        row["iteration_time_s"] = time.perf_counter() - t0
        self.iteration += 1
        self.rows.append(row)
        if self.out_dir is not None:
            # checkpoint first: metrics.csv is always rewritten from the checkpoint's rows
            self.save(self.checkpoint_path)
            self._write_metrics()
        return row

    def _optimizer_step(self, train: frozenset[str], norms: dict[str, float | None]) -> None:
        for name in train:
            norm = norms[name]
            if norm is None or not math.isfinite(norm):
                # a non-finite gradient would poison Adam's moments: skip this network's step
                log.warning("iteration %d: %s gradient is not finite; step skipped", self.iteration, name)
                continue
            if self.cfg.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self.modules[name].parameters(), self.cfg.max_grad_norm)
            self.optimizers[name].step()

    # ------------------------------------------------------------------ the loop
    def run(self, iterations: int | None = None, callback: Callable[[dict[str, Any]], None] | None = None,
            plot: bool = True) -> list[dict[str, Any]]:
        """Iterate until `iterations` (default learning.iterations) are done in total (resumed ones count).

        `callback(row)` is called after every iteration (e.g. a tqdm bar, see `progress_callback`).
        Returns all rows of the run, resumed ones included.
        """
        total = self.cfg.iterations if iterations is None else int(iterations)
        if total < 0:
            raise IslamError(f"learning.iterations must be >= 0, got {total}")
        if self.iteration > total:
            log.warning("checkpoint is at iteration %d, beyond the %d asked for; nothing to do", self.iteration, total)
        while self.iteration < total:
            row = self.step()
            log.debug("imperative iteration %d: U=%.6g", row["iteration"], row["U"])
            if callback is not None:
                callback(row)
        if self.out_dir is not None:
            self.export_models()
            if plot and self.rows:
                plot_learning_curves(self.out_dir / PLOT_NAME, self.rows)
        return list(self.rows)


def progress_callback(total: int, initial: int = 0, desc: str = "imperative learning"):
    """A tqdm progress bar as a trainer callback (the top layer owns the bar). Returns (callback, bar)."""
    from tqdm import tqdm

    bar = tqdm(total=total, initial=initial, desc=desc, unit="it")

    def callback(row: dict[str, Any]) -> None:
        post = {"U": f"{row['U']:.4g}"}
        if row.get("ate_pvgo_m") is not None:
            post["ATE_pvgo"] = f"{row['ate_pvgo_m']:.3f}"
        bar.set_postfix(post)
        bar.update(1)

    return callback, bar


def plot_learning_curves(path: str | Path, rows: list[dict[str, Any]]) -> Path:
    """The paper's Fig. 4: ATE of VO, IMU and PVGO (left) and U (right) over imperative iterations."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from islam_gtsam.io_utils import atomic_open

    it = np.array([r["iteration"] for r in rows])
    fig = Figure(figsize=(9.0, 3.4), dpi=120)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.15, top=0.9, wspace=0.28)
    ax_ate, ax_u = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    has_ate = False
    for key, label in (("ate_vo_m", "VO"), ("ate_imu_m", "IMU"), ("ate_pvgo_m", "PVGO")):
        vals = [r.get(key) for r in rows]
        if all(v is not None and v != "" for v in vals):
            ax_ate.plot(it, np.asarray(vals, float), label=label)
            has_ate = True
    ax_ate.set_title("ATE (m)" if has_ate else "ATE (no ground truth)")
    ax_ate.set_xlabel("imperative iteration")
    if has_ate:
        ax_ate.legend()
    ax_u.plot(it, [r["U"] for r in rows], color="k")
    ax_u.set_yscale("log")
    ax_u.set_title("upper-level cost U")
    ax_u.set_xlabel("imperative iteration")
    path = Path(path)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png")
    return path


# ---------------------------------------------------------------- the real front-end, cached
def cache_pair_inputs(vo, sequence, progress: Callable | None = None):
    """Flow, disparity, depth and edges of every consecutive pair, computed once (frames read lazily).

    The cached PairInputs are the fixed inputs x of the imperative iterations: only the pose net
    (and the scale corrector on top of it) is re-run on them. Returns PairInputs of K = N - 1 pairs.
    """
    from islam_gtsam.frontend.vo import PairInputs

    N = len(sequence)
    if N < 2:
        raise IslamError(f"sequence {sequence.name} has {N} frame(s); imperative learning needs at least 2")
    items = []
    prev_left, prev_right = sequence.stereo(0)
    ks = range(N - 1)
    for k in (progress(ks) if progress else ks):
        left, right = sequence.stereo(k + 1)
        items.append(vo.pair_inputs(prev_left, left, prev_right))
        prev_left, prev_right = left, right
    return PairInputs.stack(items)


def build_pipeline_trainer(cfg, sequence, posenet, denoiser=None, out_dir: str | Path | None = None,
                           progress: Callable | None = None, resume: bool = True) -> ImperativeTrainer:
    """An ImperativeTrainer over a whole sequence with the real modules (resolved `Config`).

    The first pose (and velocity) prior comes from the ground truth when the sequence has one
    (the gauge of every evaluation), else the identity at rest. The ATE columns are filled when
    ground truth exists.
    """
    from islam_gtsam.frontend.imu import build_imu_frontend
    from islam_gtsam.frontend.vo import build_vo

    if sequence.imu is None:
        raise IslamError(f"sequence {sequence.name} has no IMU log; imperative learning through the PVGO needs one")
    vo = build_vo(cfg, sequence, posenet)
    inputs = cache_pair_inputs(vo, sequence, progress)
    imu_fe = build_imu_frontend(cfg, sequence.imu.rate_hz, denoiser)
    frontend = PipelineFrontend(vo, inputs, imu_fe, sequence.imu, sequence.t_ns)
    gt_frames = sequence.groundtruth_at_frames()
    if gt_frames is not None and len(gt_frames) != len(sequence):
        log.warning("ground truth covers %d of %d frames; no ATE columns and no ground-truth prior",
                    len(gt_frames), len(sequence))
        gt_frames = None
    if gt_frames is not None:
        extras = ProblemExtras(np.asarray(gt_frames.T_world_body[0], float),
                               None if gt_frames.v_world is None else np.asarray(gt_frames.v_world[0], float),
                               np.asarray(sequence.gravity_world, float))
        gt = GroundTruthPoses(np.asarray(sequence.t_ns, np.int64), np.asarray(gt_frames.T_world_body, float))
    else:
        extras = ProblemExtras(np.eye(4), np.zeros(3), np.asarray(sequence.gravity_world, float))
        gt = None
    return ImperativeTrainer(frontend, extras, cfg.backend, cfg.learning, out_dir, gt,
                             ate_alignment=cfg.eval.ate_alignment, resume=resume)
