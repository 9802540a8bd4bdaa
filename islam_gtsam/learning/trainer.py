"""The imperative trainer: self-supervised learning of the pose network and the IMU denoiser through
the PVGO (paper section III-A, Fig. 2 and 4).

One imperative iteration:
    forward over the whole trajectory (cached front-end inputs, no autograd) -> measurements
    z = f_theta(x) -> sanitize + the detached PVGOProblem (frontend/measurements.py, the same rule
    as the first pass) -> back-end solve (GTSAM, or PyPose when backend.backend = 'pypose')
    -> dU/dz per frame pair at P* (learning/one_step.py) -> the front-end's batchwise
    vector-Jacobian product dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta), re-running the networks batch
    by batch, so memory does not grow with the sequence (DESIGN.md section 8)
    -> optimizer step (Adam, or SGD: learning.optimizer) of the parameters of the network(s) this
       iteration trains (all, or the pose net's head alone: learning.vo_trainable).
The unrolled baseline (learning.gradient = 'unrolled') differentiates through the solver and so
keeps the whole trajectory's activations: it is for short sequences.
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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from islam_gtsam.config import BackendConfig, LearningConfig
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.measurements import MeasurementGradient, Measurements, backward_measurements
from islam_gtsam.geometry.lie import compose_chain
from islam_gtsam.io_utils import write_text_atomic
from islam_gtsam.learning import distributed
from islam_gtsam.learning.checkpoint import load_checkpoint, save_checkpoint
from islam_gtsam.learning.measurements import ProblemExtras, to_problem

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "trainer.pt"
METRICS_NAME = "metrics.csv"
PLOT_NAME = "learning.png"
MODEL_KINDS = {"vo": ("posenet", "posenet.pt"), "imu": ("imu_denoiser", "imu_denoiser.pt")}
FACTOR_TYPES = ("vo", "imu_rot", "tv", "dv", "loop", "prior")
CSV_COLUMNS = (
    "iteration",
    "epoch",
    "trained",
    "U",
    *(f"U_{k}" for k in FACTOR_TYPES),
    "solver_iterations",
    "converged",
    "grad_norm_vo",
    "grad_norm_imu",
    "forward_time_s",
    "solve_time_s",
    "backward_time_s",
    "iteration_time_s",
    "ate_vo_m",
    "ate_imu_m",
    "ate_pvgo_m",
    "step_fraction",
    "U_after_step",
    "U_val",
    "U_val_after_step",
    "grad_top5_share",
    "pairs_clipped_vo",
    "pairs_clipped_imu",
    "U_upper",
    "vo_kernel_weight_min",
    "vo_kernel_downweighted",
    "bias_gyro_norm",
    "vo_valid_pairs",
)


class Frontend(Protocol):
    """What the trainer needs of a front-end over cached inputs."""

    def modules(self) -> dict[str, nn.Module]:
        """'vo' -> pose network, 'imu' -> IMU denoiser (either may be absent)."""

    def forward(self, train: frozenset[str]) -> Measurements:
        """Measurements of every frame pair; gradients are kept for the modules named in `train`."""

    # optional: backward(problem, grad: MeasurementGradient, train) -> None, the batchwise
    # vector-Jacobian product of the one-step gradient (frontend/cached.py: PipelineFrontend).
    # A front-end without it is pulled back all at once (forward(train) + backward_measurements).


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


def vo_valid_count(problem) -> int:
    """The frame pairs whose VO edge is in the graph (PVGOProblem.vo_valid; all when None)."""
    valid = problem.vo_valid
    return problem.num_frames - 1 if valid is None else int(np.asarray(valid, bool).sum())


def ate_or_nan(gt: GroundTruthPoses, T_est: np.ndarray, alignment: str = "se3") -> float:
    """ate_rmse, or NaN (logged) where the estimate cannot be aligned (e.g. a network that learning drove
    to a degenerate, standing-still trajectory): the ATE columns are diagnostics and must not stop a run."""
    try:
        value = ate_rmse(gt, T_est, alignment)
    except (IslamError, ValueError, np.linalg.LinAlgError) as exc:
        log.warning("ATE not computed (%s); recorded as NaN", str(exc).splitlines()[0] if str(exc) else exc)
        return float("nan")
    return value if math.isfinite(value) else float("nan")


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
    return {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.as_tensor(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
        "numpy_gauss": [int(np_state[3]), float(np_state[4])],
        "python": list(random.getstate()[1]),
        "python_version": int(random.getstate()[0]),
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(
        (
            "MT19937",
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_gauss"][0],
            state["numpy_gauss"][1],
        )
    )
    random.setstate((state["python_version"], tuple(state["python"]), None))


def _grad_norm(params: list[nn.Parameter]) -> float:
    grads = [p.grad.detach().reshape(-1) for p in params if p.grad is not None]
    return float(torch.cat(grads).norm()) if grads else 0.0


HEAD_MODULES = ("head", "rot", "trans")  # PoseNet's layers after the encoder


def attach_confidence_head(module: nn.Module) -> nn.Module:
    """The pose net's per-pixel confidence head of the epipolar refinement (frontend/posenet.py,
    ConfidenceHead), attached fresh where the checkpoint has none. Its output layer starts at zero, so
    the refined pose is exactly the unweighted one until learning moves it; the exported checkpoint
    records weight_head, so an adapted network loads with its head."""
    from islam_gtsam.frontend.posenet import ConfidenceHead

    if not hasattr(module, "weight_head") or not hasattr(module, "config"):
        raise IslamError(
            "learning.vo_trainable confidence needs the pose network of frontend/posenet.py; "
            "use learning.vo_trainable=all"
        )
    if getattr(module, "refine_iterations", 0) == 0:
        raise IslamError(
            "learning.vo_trainable confidence weights the epipolar refinement, which is off "
            "(frontend.pose_refine_iterations=0); use learning.vo_trainable=all or head"
        )
    if module.weight_head is None:
        ref = next(module.parameters())
        module.weight_head = ConfidenceHead().to(device=ref.device, dtype=ref.dtype)
        module.config["weight_head"] = True
        log.info("attached a fresh confidence head to the pose network (weights exactly 1 until it learns)")
    return module.weight_head


def trainable_parameters(name: str, module: nn.Module, vo_trainable: str = "all") -> list[nn.Parameter]:
    """The parameters of network `name` ('vo' | 'imu') that learning moves (learning.vo_trainable:
    'all'; 'head' = the pose net's MLP head and its rotation / translation outputs; 'confidence' =
    the per-pixel weights of its epipolar refinement alone, attached fresh where the checkpoint has
    none). The others are frozen (requires_grad False), so the batchwise backward stops early."""
    if vo_trainable not in ("all", "head", "confidence"):
        raise IslamError(f"unknown learning.vo_trainable '{vo_trainable}'; choose all, head or confidence")
    if name != "vo" or vo_trainable == "all":
        return [p for p in module.parameters()]
    if vo_trainable == "confidence":
        keep = {id(p) for p in attach_confidence_head(module).parameters()}
        for p in module.parameters():
            p.requires_grad_(id(p) in keep)
        return [p for p in module.parameters() if id(p) in keep]
    parts = [getattr(module, m, None) for m in HEAD_MODULES]
    if any(not isinstance(m, nn.Module) for m in parts):
        raise IslamError(
            "learning.vo_trainable head needs a pose network with head / rot / trans layers; "
            "use learning.vo_trainable=all"
        )
    keep = {id(p) for m in parts for p in m.parameters()}
    for p in module.parameters():
        p.requires_grad_(id(p) in keep)
    return [p for p in module.parameters() if id(p) in keep]


def make_optimizer(kind: str, params: list[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """learning.optimizer: 'adam' (the paper's) or 'sgd' (plain gradient steps, no momentum)."""
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr)
    if kind == "sgd":
        return torch.optim.SGD(params, lr=lr)
    raise IslamError(f"unknown learning.optimizer '{kind}'; choose adam or sgd")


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

    def __init__(
        self,
        frontend: Frontend,
        extras: ProblemExtras,
        backend_cfg: BackendConfig,
        learning_cfg: LearningConfig,
        out_dir: str | Path | None = None,
        groundtruth: GroundTruthPoses | None = None,
        ate_alignment: str = "se3",
        resume: bool = True,
    ):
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
            raise IslamError(
                f"learning.schedule '{learning_cfg.schedule}' trains no network of this front-end "
                f"(it has {', '.join(sorted(self.modules))}); choose another schedule"
            )
        self.params = {
            name: trainable_parameters(name, m, learning_cfg.vo_trainable) for name, m in self.modules.items()
        }
        self.optimizers = {
            name: make_optimizer(learning_cfg.optimizer, self.params[name], lrs[name]) for name in self.modules
        }
        self.iteration = 0  # iterations completed
        self._evaluated = None  # (problem, result) at the current parameters, from the safe step's check
        self._hold = None  # [3 or 6, P] Jacobian of the mean VO motion (learning.vo_hold_mean)
        self._bias_fixed = None  # [N, 6] the bias states held in the learning solves (learning.bias fixed)
        self._kernel_c = None  # the upper-level kernel's width (learning.upper_kernel), fixed at the first solve
        if learning_cfg.bias not in ("free", "prior", "fixed"):
            raise IslamError(f"unknown learning.bias '{learning_cfg.bias}'; choose free, prior or fixed")
        if learning_cfg.upper_kernel not in ("none", "cauchy", "huber"):
            raise IslamError(
                f"unknown learning.upper_kernel '{learning_cfg.upper_kernel}'; choose none, cauchy or huber"
            )
        self.rows: list[dict[str, Any]] = []
        if resume and self.checkpoint_path is not None and self.checkpoint_path.is_file():
            self.load(self.checkpoint_path)
        self._resume_from_rank0()

    def _resume_from_rank0(self) -> None:
        """Under torchrun (one sequence per rank, learning/distributed.py): rank 0's networks, optimizer
        states and iteration count, whatever this rank's own checkpoint held, so all ranks continue
        alike even when a rank died before writing its last checkpoint. This rank keeps its own rows
        up to that iteration. A no-op alone."""
        ctx = distributed.context()
        if not ctx.enabled:
            return
        state = distributed.broadcast_object(
            {**self.state(), "iteration": self.iteration} if ctx.is_main else None, ctx
        )
        if ctx.is_main:
            return
        for name, module in self.modules.items():
            module.load_state_dict(state["models"][name], strict=True)
            self.optimizers[name].load_state_dict(state["optimizers"][name])
        if state["iteration"] != self.iteration:
            log.warning(
                "rank %d: own checkpoint at iteration %d, rank 0's at %d: continuing from rank 0's",
                ctx.rank,
                self.iteration,
                state["iteration"],
            )
        self.iteration = int(state["iteration"])
        self.rows = [r for r in self.rows if int(r["iteration"]) < self.iteration]
        self._evaluated = None

    # ------------------------------------------------------------------ persistence
    @property
    def checkpoint_path(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / CHECKPOINT_NAME

    def state(self) -> dict[str, Any]:
        return {
            "models": {n: m.state_dict() for n, m in self.modules.items()},
            "optimizers": {n: o.state_dict() for n, o in self.optimizers.items()},
        }

    def save(self, path: str | Path) -> Path:
        """Atomic checkpoint of everything a resume needs."""
        st = self.state()
        return save_checkpoint(
            path,
            "trainer",
            st["models"],
            meta={
                "iteration": self.iteration,
                "rows": self.rows,
                "rng": _rng_state(),
                "learning": {
                    k: getattr(self.cfg, k)
                    for k in (
                        "schedule",
                        "lr_vo",
                        "lr_imu",
                        "gradient",
                        "epoch_iterations",
                        "vo_trainable",
                        "optimizer",
                        "safe_step",
                        "validation_fraction",
                        "validation_block",
                        "pair_grad_clip",
                        "vo_hold_mean",
                        "bias",
                        "bias_prior_sigma_gyro",
                        "bias_prior_sigma_acc",
                        "upper_kernel",
                        "upper_kernel_width",
                    )
                },
                "bias_fixed": None if self._bias_fixed is None else self._bias_fixed.tolist(),
                "kernel_c": self._kernel_c,
            },
            optimizer=st["optimizers"],
        )

    def load(self, path: str | Path) -> None:
        payload = load_checkpoint(path, "trainer")
        models, optimizers = payload["state_dict"], payload.get("optimizer", {})
        if set(models) != set(self.modules):
            raise IslamError(
                f"checkpoint {path} holds networks {sorted(models)}, this run trains "
                f"{sorted(self.modules)}; use another --out folder"
            )
        try:
            for name, module in self.modules.items():
                module.load_state_dict(models[name], strict=True)
                self.optimizers[name].load_state_dict(optimizers[name])
        except (RuntimeError, KeyError, ValueError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise IslamError(
                f"checkpoint {path} does not fit these networks ({first}); use another --out folder"
            ) from None
        meta = payload["meta"]
        self._evaluated = None
        self.iteration = int(meta["iteration"])
        self.rows = list(meta.get("rows", []))
        self._bias_fixed = None if meta.get("bias_fixed") is None else np.asarray(meta["bias_fixed"], np.float64)
        self._kernel_c = meta.get("kernel_c")
        _set_rng_state(meta["rng"])
        log.info("resumed imperative learning from %s after %d iterations", path, self.iteration)

    def export_models(self) -> dict[str, Path]:
        """The adapted networks as ordinary model checkpoints (posenet.pt, imu_denoiser.pt)."""
        if self.out_dir is None:
            return {}
        out = {}
        for name, module in self.modules.items():
            kind, filename = MODEL_KINDS[name]
            out[name] = save_checkpoint(
                self.out_dir / filename,
                kind,
                module.state_dict(),
                model_config=getattr(module, "config", {}),
                meta={"imperative_iterations": self.iteration},
            )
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
        return {
            "ate_vo_m": ate_or_nan(self.groundtruth, T_vo, self.ate_alignment),
            "ate_imu_m": ate_or_nan(self.groundtruth, T_imu, self.ate_alignment),
            "ate_pvgo_m": ate_or_nan(self.groundtruth, result_T, self.ate_alignment),
        }

    def step(self) -> dict[str, Any]:
        """One imperative iteration; returns its metrics row (U etc. at the parameters before the step)."""
        t0 = time.perf_counter()
        it = self.iteration
        self._hold = None
        train = trained_modules(self.cfg.schedule, it, self.cfg.epoch_iterations, set(self.modules))
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        use_cov = self.backend_cfg.use_covariances
        if self.cfg.gradient == "unrolled":
            from islam_gtsam.learning.unrolled import unrolled_objective

            live = self.frontend.forward(train)
            problem = to_problem(live, self.extras, use_cov)
            t1 = time.perf_counter()
            out = unrolled_objective(
                problem, self.backend_cfg, self.cfg.unrolled_iterations, live=live, damping=self.cfg.unrolled_damping
            )
            t2 = time.perf_counter()
            out.objective.U.backward()
            self._sync_gradients(train)
            parts = {"U": float(out.objective.U.detach()), **out.objective.parts_float()}
            T_star, solver_its, converged = out.T_world_body, self.cfg.unrolled_iterations, None
            shaped = {}
        elif self.cfg.gradient == "one_step":
            from islam_gtsam.learning.one_step import measurement_gradient

            if self._evaluated is not None:  # the safe step's check already solved these parameters
                problem, result = self._evaluated
                t1 = t2 = time.perf_counter()
            else:
                problem, result, t1 = self._evaluate(solve_too=False)
                result = self._solve(problem)
                t2 = time.perf_counter()
            grad, parts = measurement_gradient(problem, result, self.lower_cfg, method=self.cfg.one_step_method)
            shaped = self._shape_gradient(problem, result, grad)
            self._hold = self._mean_rotation_jacobian(problem, train)
            self._pull_back(problem, grad, train)
            T_star, solver_its, converged = result.T_world_body, result.iterations, bool(result.converged)
        else:
            raise IslamError(f"unknown learning.gradient '{self.cfg.gradient}'; choose one_step or unrolled")
        t3 = time.perf_counter()
        norms = {name: _grad_norm(self.params[name]) if name in train else None for name in ("vo", "imu")}
        self._evaluated = None
        if self.cfg.safe_step and self.cfg.gradient == "one_step" and train:
            safe = self._safe_step(
                train, norms, self._upper_cost(problem, result), shaped.get("U_val"), vo_valid_count(problem)
            )
        else:
            self._optimizer_step(train, norms)
            safe = {"step_fraction": None, "U_after_step": None, "U_val_after_step": None}
        row = {
            "iteration": it,
            "epoch": it // self.cfg.epoch_iterations,
            "trained": "+".join(sorted(train)),
            "U": parts["U"],
            **{f"U_{k}": parts.get(k, 0.0) for k in FACTOR_TYPES},
            "solver_iterations": solver_its,
            "converged": converged,
            "grad_norm_vo": norms["vo"],
            "grad_norm_imu": norms["imu"],
            "forward_time_s": t1 - t0,
            "solve_time_s": t2 - t1,
            "backward_time_s": t3 - t2,
        }
        row.update(self._ate_columns(problem, T_star))
        row.update(shaped)
        row.update(safe)
        row["iteration_time_s"] = time.perf_counter() - t0
        self.iteration += 1
        self.rows.append(row)
        if self.out_dir is not None:
            # checkpoint first: metrics.csv is always rewritten from the checkpoint's rows
            self.save(self.checkpoint_path)
            self._write_metrics()
        return row

    def _evaluate(self, solve_too: bool = True):
        """(problem, result or None, time after the forward) at the current parameters, without a tape."""
        with torch.no_grad():
            problem = to_problem(self.frontend.forward(frozenset()), self.extras, self.backend_cfg.use_covariances)
        t = time.perf_counter()
        return problem, (self._solve(problem) if solve_too else None), t

    @property
    def lower_cfg(self) -> BackendConfig:
        """The back-end config of the learning's lower-level problem (and of U): the run's, with
        learning.bias prior's sigmas on the first bias state."""
        if self.cfg.bias == "prior":
            from dataclasses import replace

            return replace(
                self.backend_cfg,
                bias_prior_sigma_gyro=self.cfg.bias_prior_sigma_gyro,
                bias_prior_sigma_acc=self.cfg.bias_prior_sigma_acc,
            )
        return self.backend_cfg

    def _solve(self, problem):
        """A learning solve, P* of the lower-level problem learning.bias chooses. 'fixed': the first solve
        is the back-end's own (the pre-learning estimate); its bias states are then held in every later
        solve (backend.imu_bias 'none' on the deltas corrected at them, fixed_bias_problem), and the
        result carries them, so U and its gradient are those of the bias-state graph at the held biases."""
        from dataclasses import replace

        from islam_gtsam.backend import solve
        from islam_gtsam.backend.graph import bias_enabled
        from islam_gtsam.backend.problem import frame_bias_hat
        from islam_gtsam.learning.measurements import zero_tangents
        from islam_gtsam.learning.one_step import fixed_bias_problem, one_step_objective

        cfg = self.lower_cfg
        if self.cfg.bias != "fixed" or not bias_enabled(problem, cfg):
            return solve(problem, cfg)
        if self._bias_fixed is None:
            result = solve(problem, cfg)
            if result.bias is not None:
                self._bias_fixed = np.asarray(result.bias, np.float64).copy()
                log.info(
                    "learning.bias fixed: holding the bias states at the first solve's (gyro mean %s rad/s)",
                    np.array2string(self._bias_fixed[:, 3:].mean(0), precision=5),
                )
            return result
        result = solve(fixed_bias_problem(problem, self._bias_fixed), replace(cfg, imu_bias="none"))
        result.bias = self._bias_fixed.copy()
        result.bias_hat = frame_bias_hat(problem)
        # the cost of the bias-state graph at (P*, the held biases): the solve's plus the (constant) random
        # walk and prior of the held biases, so it compares with the first, free solve's
        with torch.no_grad():
            obj = one_step_objective(
                problem, result.T_world_body, result.v_world, cfg, tangents=zero_tangents(problem), bias=result.bias
            )
        result.cost = float(obj.U)
        return result

    def _upper_cost(self, problem, result) -> float:
        """U* as the safe step compares it: the solve's cost, with the VO terms under learning.upper_kernel."""
        if self.cfg.upper_kernel == "none" or self._kernel_c is None:
            return float(result.cost)
        from islam_gtsam.learning.one_step import robust_upper_cost, vo_pair_squares

        squares = vo_pair_squares(problem, result, self.lower_cfg)
        return robust_upper_cost(result.cost, squares, self.cfg.upper_kernel, self._kernel_c)

    def held_out(self, K: int) -> np.ndarray:
        """[K] bool: the frame pairs learning.validation_fraction holds out from the gradient."""
        from islam_gtsam.learning.one_step import validation_pairs

        return validation_pairs(K, self.cfg.validation_fraction, self.cfg.validation_block)

    def _shape_gradient(self, problem, result, grad) -> dict[str, Any]:
        """The upper level's dU/dz before the pull-back: the held-out pairs' rows zeroed
        (learning.validation_fraction; their U is returned as U_val, the safe step's validation),
        then each pair clipped (learning.pair_grad_clip). Also how concentrated dU/dz is
        (grad_top5_share: the largest 5 % of the pairs' share of |dU/dz|^2, before any change)."""
        from islam_gtsam.learning.one_step import clip_pair_gradients, hold_out, pair_costs, top_pair_share

        out: dict[str, Any] = {"grad_top5_share": top_pair_share(grad), "U_val": None}
        out["vo_valid_pairs"] = vo_valid_count(problem)
        b = getattr(result, "bias", None)
        out["bias_gyro_norm"] = None if b is None else float(np.linalg.norm(np.asarray(b)[:, 3:].mean(0)))
        if self.cfg.upper_kernel != "none":
            from islam_gtsam.learning.one_step import reweight_vo, vo_pair_squares

            squares = vo_pair_squares(problem, result, self.lower_cfg)
            if self._kernel_c is None:
                valid = np.ones(squares.size, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
                median = float(np.median(np.sqrt(squares[valid]))) if valid.any() else 0.0
                self._kernel_c = self.cfg.upper_kernel_width * max(median, 1e-12)
            w = reweight_vo(grad, squares, self.cfg.upper_kernel, self._kernel_c)
            out["U_upper"] = self._upper_cost(problem, result)
            out["vo_kernel_weight_min"] = float(w.min()) if w.size else None
            out["vo_kernel_downweighted"] = float(np.mean(w < 0.5)) if w.size else None
        held = self.held_out(problem.num_frames - 1)
        if held.any():
            out["U_val"] = float(pair_costs(problem, result, self.lower_cfg)[held].sum())
            hold_out(grad, held)
        _, clipped = clip_pair_gradients(grad, self.cfg.pair_grad_clip)
        out["pairs_clipped_vo"], out["pairs_clipped_imu"] = clipped.get("vo"), clipped.get("imu")
        return out

    def _safe_step(
        self,
        train: frozenset[str],
        norms: dict[str, float | None],
        U_before: float,
        U_val_before: float | None = None,
        valid_before: int | None = None,
    ) -> dict[str, Any]:
        """The optimizer's step, kept only if U* (L at the re-solved optimum) does not rise; otherwise
        the step is halved up to safe_step_backtracks times, then rejected (parameters and optimizer
        states restored). The learning rate follows the step that worked (a trust region in
        parameter space, capped at the configured rate). The accepted evaluation is reused by the
        next iteration, so an accepted full step costs no extra solve.

        With held-out pairs (learning.validation_fraction, U_val_before given), U* splits into the
        training pairs' part (U* - U_val, loops and priors included) and the held-out pairs' U_val:
        the step must raise neither (validation in U, no ground truth).

        A step must also keep every VO edge the graph had (valid_before, the valid VO pairs before the
        step): a pair the front-end flags leaves the graph and takes its VO terms out of U, so U* over
        fewer constraints is no comparison (measured: plain SGD steps lowered U 16x on a KITTI render
        by making the pose net's output unusable on every pair, docs/imperative.md)."""
        import copy

        from islam_gtsam.learning.one_step import pair_costs

        params = {n: [p.detach().clone() for p in self.params[n]] for n in train}
        opt_states = {n: copy.deepcopy(self.optimizers[n].state_dict()) for n in train}
        self._optimizer_step(train, norms)
        stepped = {n: [p.detach().clone() for p in self.params[n]] for n in train}
        fraction = 1.0
        for attempt in range(self.cfg.safe_step_backtracks + 1):
            problem, result, _ = self._evaluate()
            # under torchrun: the step must lower the sum of the ranks' U*, and all ranks decide alike
            ctx = distributed.context()
            val = None
            if U_val_before is None:
                cost = distributed.sum_scalar(self._upper_cost(problem, result), ctx)
                before = distributed.sum_scalar(U_before, ctx)
                ok = math.isfinite(cost) and cost <= before
            else:
                val = float(pair_costs(problem, result, self.lower_cfg)[self.held_out(problem.num_frames - 1)].sum())
                cost = distributed.sum_scalar(self._upper_cost(problem, result) - val, ctx)
                before = distributed.sum_scalar(U_before - U_val_before, ctx)
                val_sum, val_before = distributed.sum_scalar(val, ctx), distributed.sum_scalar(U_val_before, ctx)
                ok = math.isfinite(cost) and math.isfinite(val_sum) and cost <= before and val_sum <= val_before
            if ok and valid_before is not None:
                ok = distributed.sum_scalar(vo_valid_count(problem), ctx) >= distributed.sum_scalar(valid_before, ctx)
            if ok:
                self._evaluated = (problem, result)
                # a trust region on the learning rate: shrink it to the step that worked, grow it back
                # (at most to the configured rate) after a full step
                self._scale_lr(train, fraction if fraction < 1 else 2.0)
                return {
                    "step_fraction": fraction,
                    "U_after_step": self._upper_cost(problem, result),
                    "U_val_after_step": val,
                }
            fraction *= 0.5
            with torch.no_grad():
                for n in train:
                    for p, p0, p1 in zip(self.params[n], params[n], stepped[n]):
                        p.copy_(p0 + fraction * (p1 - p0) if attempt < self.cfg.safe_step_backtracks else p0)
        for n in train:
            self.optimizers[n].load_state_dict(opt_states[n])
        self._scale_lr(train, fraction)
        log.info("iteration %d: no step of the %s update lowered U*; rejected", self.iteration, "+".join(sorted(train)))
        return {"step_fraction": 0.0, "U_after_step": None, "U_val_after_step": None}

    def _scale_lr(self, train: frozenset[str], factor: float) -> None:
        """Learning rates of the networks in `train` times factor, capped at the configured rates
        (kept in the optimizer states, so a resumed run continues with them)."""
        caps = {"vo": self.cfg.lr_vo, "imu": self.cfg.lr_imu}
        for n in train:
            for group in self.optimizers[n].param_groups:
                group["lr"] = min(caps[n], group["lr"] * factor)

    def _pull_back(self, problem, grad, train: frozenset[str]) -> None:
        """dU/dz -> the trained networks' .grad: batchwise when the front-end can, else all at once."""
        if not train:
            return
        backward = getattr(self.frontend, "backward", None)
        if backward is not None:
            backward(problem, grad, train)
        elif not backward_measurements(self.frontend.forward(train), problem, grad):
            raise IslamError("no live measurement requires a gradient; enable gradients of the network being trained")
        self._sync_gradients(train)

    def _sync_gradients(self, train: frozenset[str]) -> None:
        """Under torchrun, one sequence per rank (learning/distributed.py): every trained network's
        gradient becomes the mean over the ranks, so all ranks take the same step. A no-op alone."""
        ctx = distributed.context()
        if ctx.enabled:
            for name in sorted(train):
                distributed.average_gradients(self.modules[name].parameters(), ctx)

    def _mean_rotation_jacobian(self, problem, train: frozenset[str]) -> torch.Tensor | None:
        """[3 or 6, P] d(mean over the valid pairs of the VO rotation tangent, and with 'motion' of the
        translation tangent)/d(trainable pose-net parameters), by one pull-back per component of a
        unit dU/dz on every valid pair (the same batchwise route as U's gradient); None unless
        learning.vo_hold_mean is set and the pose net trains."""
        hold = self.cfg.vo_hold_mean
        if hold not in ("rotation", "motion"):
            if hold != "none":
                raise IslamError(f"unknown learning.vo_hold_mean '{hold}'; choose none, rotation or motion")
            return None
        if "vo" not in train:
            return None
        K = problem.num_frames - 1
        valid = np.ones(K, bool) if problem.vo_valid is None else np.asarray(problem.vo_valid, bool)
        if not valid.any():
            return None
        rows = []
        # PYPOSE order [tau, phi]: columns 3..5 rotation, 0..2 translation
        for col in (3, 4, 5) if hold == "rotation" else (3, 4, 5, 0, 1, 2):
            unit = MeasurementGradient.zeros(K)
            unit.xi_vo[valid, col] = 1.0 / valid.sum()
            self.optimizers["vo"].zero_grad(set_to_none=True)
            self._pull_back(problem, unit, frozenset({"vo"}))
            rows.append(
                torch.cat(
                    [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in self.params["vo"]]
                ).to(torch.float64)
            )
        self.optimizers["vo"].zero_grad(set_to_none=True)
        return torch.stack(rows)

    def _project_step(self, name: str, before: list[torch.Tensor]) -> None:
        """The pose net's step minus its component along the rows of the mean-motion Jacobian:
        delta <- delta - J^T (J J^T)^-1 J delta, so the step leaves the mean VO rotation (and
        translation) unchanged to first order (learning.vo_hold_mean)."""
        J = self._hold
        if name != "vo" or J is None:
            return
        with torch.no_grad():
            delta = torch.cat([(p.detach() - p0).reshape(-1) for p, p0 in zip(self.params[name], before)]).to(
                torch.float64
            )
            gram = J @ J.T
            gram = gram + 1e-12 * torch.trace(gram) * torch.eye(J.shape[0], dtype=gram.dtype)
            delta = delta - J.T @ torch.linalg.solve(gram, J @ delta)
            i = 0
            for p, p0 in zip(self.params[name], before):
                n = p.numel()
                p.copy_(p0 + delta[i : i + n].reshape(p.shape).to(p.dtype))
                i += n

    def _optimizer_step(self, train: frozenset[str], norms: dict[str, float | None]) -> None:
        for name in train:
            norm = norms[name]
            if norm is None or not math.isfinite(norm):
                # a non-finite gradient would poison Adam's moments: skip this network's step
                log.warning("iteration %d: %s gradient is not finite; step skipped", self.iteration, name)
                continue
            if self.cfg.max_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(self.params[name], self.cfg.max_grad_norm)
            before = (
                [p.detach().clone() for p in self.params[name]] if (name == "vo" and self._hold is not None) else None
            )
            self.optimizers[name].step()
            if before is not None:
                self._project_step(name, before)

    # ------------------------------------------------------------------ the loop
    def run(
        self, iterations: int | None = None, callback: Callable[[dict[str, Any]], None] | None = None, plot: bool = True
    ) -> list[dict[str, Any]]:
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
                plot_learning_curves(
                    self.out_dir / PLOT_NAME,
                    self.rows,
                    title=f"imperative learning: {self.out_dir.resolve().parent.name}",
                )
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


def plot_learning_curves(path: str | Path, rows: list[dict[str, Any]], title: str = "imperative learning") -> Path:
    """The paper's Fig. 4: ATE of VO, IMU and PVGO (left) and U (right) over imperative iterations,
    under `title` (the run's name)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from islam_gtsam.io_utils import atomic_open

    it = np.array([r["iteration"] for r in rows])
    fig = Figure(figsize=(9.0, 3.4), dpi=120)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.15, top=0.82, wspace=0.28)
    if title:
        fig.suptitle(title)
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
