"""A tiny differentiable stand-in front-end for the learning tests: z = f_theta(truth-ish inputs).

theta perturbs the measurements of a synthetic problem (real EuRoC ground truth, seeded noise):
- VO: per-axis translation gain exp(a) and a rotation offset Exp(b) on every pair's motion;
- IMU: a gyro-like rotation offset Exp(c) on every dR, an additive body-frame bias d on dv and e on dp.
Each is a few parameters of an nn.Module, so the trainer sees a pose-net-like and a denoiser-like
module with the same interface as the real ones.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from islam_gtsam.frontend.measurements import Measurements
from islam_gtsam.frontend.torch_lie import so3_exp


class StandInVO(nn.Module):
    """T_vo(theta) [K, 4, 4] = (R Exp(b), diag(exp(a)) t) of the given raw motions."""

    def __init__(self, init_scale: float = 0.0):
        super().__init__()
        self.log_gain = nn.Parameter(torch.full((3,), float(init_scale), dtype=torch.float64))
        self.rot_offset = nn.Parameter(torch.zeros(3, dtype=torch.float64))

    def forward(self, T_raw: torch.Tensor) -> torch.Tensor:
        T = T_raw.clone()
        T[:, :3, :3] = T_raw[:, :3, :3] @ so3_exp(self.rot_offset)[None]
        T[:, :3, 3] = T_raw[:, :3, 3] * torch.exp(self.log_gain)[None]
        return T


class StandInIMU(nn.Module):
    """dR Exp(c), dp + e dt^2, dv + d dt: constant gyro / accel bias corrections."""

    def __init__(self):
        super().__init__()
        self.gyro_corr = nn.Parameter(torch.zeros(3, dtype=torch.float64))
        self.acc_corr = nn.Parameter(torch.zeros(3, dtype=torch.float64))

    def forward(self, dR, dp, dv, dt):
        dt = dt[:, None]
        dR_out = dR @ so3_exp(self.gyro_corr[None] * dt)
        return dR_out, dp + 0.5 * self.acc_corr[None] * dt * dt, dv + self.acc_corr[None] * dt


class StandInFrontend:
    """The trainer's front-end protocol over fixed raw measurements ("cached inputs")."""

    def __init__(self, problem, vo: StandInVO | None = None, imu: StandInIMU | None = None):
        self.problem = problem
        self.vo = vo or StandInVO()
        self.imu = imu or StandInIMU()
        self.T_raw = torch.as_tensor(np.asarray(problem.T_vo), dtype=torch.float64)
        self.dR = torch.as_tensor(np.asarray(problem.dR_imu), dtype=torch.float64)
        self.dp = torch.as_tensor(np.asarray(problem.dp_imu), dtype=torch.float64)
        self.dv = torch.as_tensor(np.asarray(problem.dv_imu), dtype=torch.float64)
        self.dt = torch.as_tensor(np.asarray(problem.dt_s), dtype=torch.float64)

    def modules(self) -> dict[str, nn.Module]:
        return {"vo": self.vo, "imu": self.imu}

    def forward(self, train: set[str] | frozenset = frozenset({"vo", "imu"})) -> Measurements:
        with torch.set_grad_enabled("vo" in train):
            T_vo = self.vo(self.T_raw)
        with torch.set_grad_enabled("imu" in train):
            dR, dp, dv = self.imu(self.dR, self.dp, self.dv, self.dt)
        valid = np.ones(T_vo.shape[0], bool) if self.problem.vo_valid is None else self.problem.vo_valid
        cov = None if self.problem.cov_imu is None else torch.as_tensor(self.problem.cov_imu)
        return Measurements(self.dt, T_vo, valid, dR, dp, dv, None, cov)


def miscalibrated_frontend(problem) -> StandInFrontend:
    """A stand-in whose parameters start away from the calibration the truth implies (theta* = 0)."""
    fe = StandInFrontend(problem)
    with torch.no_grad():
        fe.vo.log_gain.copy_(torch.tensor([0.2, -0.15, 0.15], dtype=torch.float64))
        fe.vo.rot_offset.copy_(torch.tensor([0.02, -0.015, 0.01], dtype=torch.float64))
        fe.imu.gyro_corr.copy_(torch.tensor([0.05, -0.04, 0.03], dtype=torch.float64))
        fe.imu.acc_corr.copy_(torch.tensor([0.3, 0.2, -0.25], dtype=torch.float64))
    return fe


def make_trainer(
    out_dir,
    iterations: int,
    schedule: str = "alternate",
    gradient: str = "one_step",
    backend: dict | None = None,
    **learning,
):
    """A seeded ImperativeTrainer on a 25-frame synthetic EuRoC problem (identical in every process)."""
    from islam_gtsam.config import BackendConfig, LearningConfig
    from islam_gtsam.learning.measurements import ProblemExtras
    from islam_gtsam.learning.trainer import GroundTruthPoses, ImperativeTrainer
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("euroc", 25, num_loops=0, seed=11, start_index=600)
    fe = miscalibrated_frontend(synth.problem)
    cfg = LearningConfig(
        **{
            "iterations": iterations,
            "schedule": schedule,
            "lr_vo": 1e-2,
            "lr_imu": 1e-2,
            "gradient": gradient,
            **learning,
        }
    )
    return ImperativeTrainer(
        fe,
        ProblemExtras.from_problem(synth.problem),
        BackendConfig(use_covariances=True, **(backend or {})),
        cfg,
        out_dir,
        GroundTruthPoses(synth.t_ns, synth.T_world_body),
    )
