"""The converged linearization with respect to the MEASUREMENTS, for the one-step gradient.

At the solution P* the learning side needs, per factor, the whitened residual r_w [d] and its
Jacobian J_z = d r_w / d z [d, m] with respect to that factor's measurement z, so that
dL/dz = 2 * rho_weight * J_z^T r_w (rho_weight = 1 without a robust kernel; for a robust
kernel rho(|r_w|) it is rho'(e) / e), and then dL/dtheta = sum dL/dz . dz/dtheta.

Measurements and their perturbations (state is held fixed at P*):
- vo, loop: z = T_bi_bj (Pose3), right perturbation z Exp(delta), delta [6] = [omega, v]; m = 6.
- imu_rot: z = dR (Rot3), right perturbation dR Exp(delta), delta [3]; m = 3.
- tv: z = dp_imu (body frame k, additive) [3]; m = 3.
- dv: z = dv_imu (body frame k, additive) [3]; m = 3.
Residual signs follow DESIGN.md section 2 for every kind (for imu_frame 'dead_reckoning' the
BetweenFactorPoint3 used for C_dv computes the negative; it is flipped here).
For imu_rot the residual is the 3-D rotation block (the factor's zero translation rows dropped).
With bias states (backend.imu_bias 'estimate') the residuals are the bias-aware ones of
factors/kernels.py at the given biases; the measurements and their perturbations stay the same
(dR Exp(delta), dp + delta, dv + delta); the random walk and bias prior have no measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from islam_gtsam.backend import graph as G
from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.config import BackendConfig


@dataclass
class KindLinearization:
    """All factors of one kind.

    Attributes:
        measurement: [M] index of each factor's measurement (pair k, or loop number).
        frames: [M, 2] frames (i, j) the factor links.
        residual: [M, d] whitened residual r_w (section-2 sign).
        jacobian: [M, d, m] d r_w / d z.
        robust_weight: [M] rho'(e)/e of the factor's kernel at e = |r_w| (1 without kernel).
    """

    measurement: np.ndarray
    frames: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    robust_weight: np.ndarray

    def gradient(self) -> np.ndarray:
        """dL/dz [M, m] with L = 2 * graph.error() (the weighted cost of eq. 19)."""
        return 2.0 * self.robust_weight[:, None] * np.einsum("kdm,kd->km", self.jacobian, self.residual)


@dataclass
class MeasurementLinearization:
    """Per kind ('vo', 'imu_rot', 'tv', 'dv', 'loop') the linearization w.r.t. measurements."""

    kinds: dict[str, KindLinearization]

    def __getitem__(self, kind: str) -> KindLinearization:
        return self.kinds[kind]


def _noise_parts(model: gtsam.noiseModel.Base, dim: int) -> tuple[np.ndarray, gtsam.noiseModel.Base | None]:
    """(sqrt-information W [dim, dim], robust m-estimator or None) of a factor's model."""
    robust = None
    base = model
    if isinstance(model, gtsam.noiseModel.Robust):
        robust, base = model.robust(), model.noise()
    return np.asarray(base.Whiten(np.eye(dim)), dtype=np.float64), robust


def _pose_meas_jacobian(Z: gtsam.Pose3, E: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
    """r = Log(Z^-1 E) [6] and d r / d delta for Z Exp(delta): -Jr^-1(r) Ad(A^-1), A = Z^-1 E."""
    A = Z.between(E)
    H_log = np.zeros((6, 6), order="F")
    r = gtsam.Pose3.Logmap(A, H_log)
    return r, -H_log @ A.inverse().AdjointMap()


def _rot_meas_jacobian(Z: gtsam.Rot3, E: gtsam.Rot3) -> tuple[np.ndarray, np.ndarray]:
    """r = Log(Z^-1 E) [3] and d r / d delta for Z Exp(delta): -Jr^-1(r) A^T."""
    A = Z.between(E)
    H_log = np.zeros((3, 3), order="F")
    r = gtsam.Rot3.Logmap(A, H_log)
    return r, -H_log @ A.matrix().T


def measurement_linearization(
    problem: PVGOProblem,
    cfg: BackendConfig,
    T_world_body: np.ndarray,
    v_world: np.ndarray,
    bias: np.ndarray | None = None,
) -> MeasurementLinearization:
    """Linearize every factor of build_graph(problem, cfg) at the state (T_world_body [N, 4, 4],
    v_world [N, 3], bias [N, 6] = PVGOResult.bias when the graph has bias states, else ignored; None
    there means zero biases) with respect to its measurement; see the module docstring for conventions."""
    from factors import kernels

    graph, _, index = G.build_graph(problem, cfg, validate=False)
    b = None
    if index.has_bias:
        b = np.zeros((problem.num_frames, 6)) if bias is None else np.asarray(bias, dtype=np.float64)
        corr = np.einsum("kab,kb->ka", problem.bias_jac, b[:-1])  # [N-1, 9]: [dphi, dp, dv] of the biases
    consts = G.imu_constants(problem)
    T = np.asarray(T_world_body, dtype=np.float64)
    v = np.asarray(v_world, dtype=np.float64)
    poses = [gtsam.Pose3(gtsam.Rot3(Tk[:3, :3]), Tk[:3, 3].copy()) for Tk in T]
    rows: dict[str, list] = {k: [] for k in ("vo", "imu_rot", "tv", "dv", "loop")}
    for slot, kind in enumerate(index.kinds):
        if kind in ("prior", "bias"):
            continue
        i, j = index.frames[slot]
        m = index.measurement[slot]
        model = index.models[slot]
        if kind in ("vo", "loop"):
            Zm = problem.T_vo[m] if kind == "vo" else problem.loops[m].T_bi_bj
            Z = gtsam.Pose3(gtsam.Rot3(Zm[:3, :3]), Zm[:3, 3].copy())
            r, J = _pose_meas_jacobian(Z, poses[i].between(poses[j]))
            W, robust = _noise_parts(model, 6)
        elif kind == "imu_rot" and b is not None:
            # Z = dR E, E = Exp(J db); dR Exp(delta) E = Z Exp(E^T delta)
            E = kernels.so3_exp(corr[m : m + 1, 0:3])[0]
            r, J = _rot_meas_jacobian(
                gtsam.Rot3(problem.dR_imu[m] @ E), poses[i].rotation().between(poses[j].rotation())
            )
            J = J @ E.T
            W, robust = _noise_parts(model, 3)
        elif kind == "imu_rot":
            r, J = _rot_meas_jacobian(gtsam.Rot3(problem.dR_imu[m]), poses[i].rotation().between(poses[j].rotation()))
            W6, robust = _noise_parts(model, 6)
            W = W6[:3, :3]
        else:
            R_ref = T[i, :3, :3] if cfg.imu_frame == "graph" else consts.R_world_body_dr[i]
            dt = float(problem.dt_s[m])
            g = np.asarray(problem.gravity_world, dtype=np.float64)
            dp = problem.dp_imu[m] + (corr[m, 3:6] if b is not None else 0.0)
            dv = problem.dv_imu[m] + (corr[m, 6:9] if b is not None else 0.0)
            if kind == "tv":
                r = (T[j, :3, 3] - T[i, :3, 3]) - (v[i] * dt + R_ref @ dp + 0.5 * g * dt * dt)
                J = -R_ref
            else:
                r = R_ref @ dv + g * dt - (v[j] - v[i])
                J = R_ref
            W, robust = _noise_parts(model, 3)
        rw = W @ r
        weight = 1.0 if robust is None else float(robust.weight(float(np.linalg.norm(rw))))
        rows[kind].append((m, (i, j), rw, W @ J, weight))
    out = {}
    for kind, items in rows.items():
        if not items:
            continue
        out[kind] = KindLinearization(
            measurement=np.array([it[0] for it in items], dtype=np.int64),
            frames=np.array([it[1] for it in items], dtype=np.int64),
            residual=np.stack([it[2] for it in items]),
            jacobian=np.stack([it[3] for it in items]),
            robust_weight=np.array([it[4] for it in items]),
        )
    return MeasurementLinearization(out)
