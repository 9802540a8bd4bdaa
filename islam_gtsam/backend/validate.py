"""Checks that run before anything reaches GTSAM (issue 4 section 5).

Bad measurements (NaN / inf, non-rotations, non-PD covariances) are IslamErrors naming the
frame and the factor; a graph whose variables are not all tied to a prior (no prior, a node
without factors, a disconnected piece) is an IslamError before GTSAM's elimination would throw
an IndeterminantLinearSystem deep inside C++.
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.noise import check_covariance
from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.errors import IslamError

_ROT_TOL = 1e-6


def _shape(name: str, a: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if a is None:
        raise IslamError(f"PVGOProblem.{name} is missing; it must have shape {shape}")
    a = np.asarray(a)
    if a.shape != shape:
        raise IslamError(f"PVGOProblem.{name} has shape {a.shape}, expected {shape}")
    return a


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_finite(name: str, a: np.ndarray, factor: str, skip: np.ndarray | None = None) -> None:
    """Per leading index k, all entries finite (k where skip[k] is True is not checked)."""
    bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    if skip is not None:
        bad &= ~skip
    if bad.any():
        k = _first_bad(bad)
        raise IslamError(
            f"frame {k} factor {factor}: {name} has NaN or infinite entries; "
            "flag the frame (vo_valid=False) or fix the measurement"
        )


def _check_rotations(name: str, R: np.ndarray, factor: str, skip: np.ndarray | None = None) -> None:
    """R [M, 3, 3] orthonormal with det +1."""
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = (err > _ROT_TOL) | (np.linalg.det(R) < 0)
    if skip is not None:
        bad &= ~skip
    if bad.any():
        k = _first_bad(bad)
        raise IslamError(
            f"frame {k} factor {factor}: {name} is not a rotation (|R^T R - I| = {err[k]:.2g}); re-orthonormalize it"
        )


def _check_covariances(name: str, C: np.ndarray, factor: str) -> None:
    """Every C[k] symmetric positive definite; the batched Cholesky is tried first (fast path)."""
    _check_finite(name, C, factor)
    try:
        np.linalg.cholesky(C)
        sym = np.abs(C - np.swapaxes(C, -1, -2)).max(axis=(1, 2)) <= 1e-9 * np.abs(C).max(axis=(1, 2)).clip(1e-300)
        if sym.all():
            return
    except np.linalg.LinAlgError:
        pass
    for k in range(C.shape[0]):
        check_covariance(C[k], f"frame {k} factor {factor}")


def validate_problem(problem: PVGOProblem) -> None:
    """Raise IslamError for the first malformed or non-finite input, naming frame and factor."""
    dt = np.asarray(problem.dt_s, dtype=np.float64)
    if dt.ndim != 1 or dt.shape[0] < 1:
        raise IslamError(f"PVGOProblem.dt_s must be a 1-D array of N-1 >= 1 intervals, got shape {dt.shape}")
    m = dt.shape[0]
    n = m + 1
    bad = ~np.isfinite(dt) | (dt <= 0)
    if bad.any():
        k = _first_bad(bad)
        raise IslamError(f"frame {k} factor tv: dt_s[{k}] = {dt[k]!r} must be finite and > 0; check the timestamps")
    valid = None
    if problem.vo_valid is not None:
        valid = _shape("vo_valid", problem.vo_valid, (m,)).astype(bool)
    skip = None if valid is None else ~valid
    if problem.imu_valid is not None:
        _shape("imu_valid", problem.imu_valid, (m,))
    T_vo = _shape("T_vo", problem.T_vo, (m, 4, 4))
    _check_finite("the VO motion T_vo", T_vo, "vo", skip)
    _check_rotations("the VO rotation", np.nan_to_num(T_vo[:, :3, :3]), "vo", skip)
    dR = _shape("dR_imu", problem.dR_imu, (m, 3, 3))
    _check_finite("the IMU rotation dR_imu", dR, "imu_rot")
    _check_rotations("the IMU rotation dR_imu", dR, "imu_rot")
    _check_finite("the IMU position delta dp_imu", _shape("dp_imu", problem.dp_imu, (m, 3)), "tv")
    _check_finite("the IMU velocity delta dv_imu", _shape("dv_imu", problem.dv_imu, (m, 3)), "dv")
    g = _shape("gravity_world", problem.gravity_world, (3,))
    if not np.isfinite(g).all():
        raise IslamError("PVGOProblem.gravity_world has NaN or infinite entries")
    T0 = _shape("T_world_body0", problem.T_world_body0, (4, 4))
    _check_finite("the first-pose prior T_world_body0", T0[None], "prior")
    _check_rotations("the first-pose prior rotation", T0[None, :3, :3], "prior")
    if problem.v_world0 is not None:
        _check_finite("the first-velocity prior v_world0", _shape("v_world0", problem.v_world0, (3,))[None], "prior")
    if problem.R_world_body_dr is not None:
        R = _shape("R_world_body_dr", problem.R_world_body_dr, (n, 3, 3))
        _check_finite("the dead-reckoned orientation R_world_body_dr", R, "imu_rot")
        _check_rotations("the dead-reckoned orientation R_world_body_dr", R, "imu_rot")
    if problem.cov_vo is not None:
        _check_covariances("the VO covariance cov_vo", _shape("cov_vo", problem.cov_vo, (m, 6, 6)), "vo")
    if problem.cov_imu is not None:
        _check_covariances("the IMU covariance cov_imu", _shape("cov_imu", problem.cov_imu, (m, 9, 9)), "imu")
    if problem.bias_jac is not None:
        _check_finite("the bias Jacobians bias_jac", _shape("bias_jac", problem.bias_jac, (m, 9, 6)), "imu")
    if problem.bias_hat is not None:
        _check_finite("the front-end's biases bias_hat", _shape("bias_hat", problem.bias_hat, (m, 6)), "bias")
    for idx, edge in enumerate(problem.loops):
        what = f"loop {idx} (frames {edge.i}-{edge.j}) factor loop"
        if not (0 <= edge.i < n and 0 <= edge.j < n) or edge.i == edge.j:
            raise IslamError(f"{what}: frame indices must be distinct and in [0, {n - 1}]")
        T = np.asarray(edge.T_bi_bj, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise IslamError(f"{what}: T_bi_bj must be a finite 4x4 matrix")
        if np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > _ROT_TOL or np.linalg.det(T[:3, :3]) < 0:
            raise IslamError(f"{what}: T_bi_bj rotation is not a rotation; re-orthonormalize it")
        if edge.covariance is not None:
            cov = check_covariance(edge.covariance, what)
            if cov.shape != (6, 6):
                raise IslamError(f"{what}: covariance must be 6x6, got {cov.shape}")


def _key_name(key: int) -> str:
    return str(gtsam.Symbol(key).string()) if gtsam.Symbol(key).chr() else str(key)


def check_graph(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
    """Every variable has a factor, every factor's keys have values, every connected piece has a prior.

    A 'prior' here is any unary factor; without one in a piece, that piece's gauge is free and
    elimination fails. Raises IslamError naming the first offending variable.
    """
    value_keys = list(values.keys())
    parent = {k: k for k in value_keys}

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    anchored: set[int] = set()
    used: set[int] = set()
    for slot in range(graph.size()):
        factor = graph.at(slot)
        if factor is None:
            continue
        keys = list(factor.keys())
        for key in keys:
            if key not in parent:
                raise IslamError(f"factor {slot} refers to variable {_key_name(key)}, which has no initial value")
        used.update(keys)
        if len(keys) == 1:
            anchored.add(keys[0])
        for a in keys[1:]:
            ra, rb = find(keys[0]), find(a)
            if ra != rb:
                parent[ra] = rb
    for key in value_keys:
        if key not in used:
            raise IslamError(
                f"variable {_key_name(key)} is not constrained by any factor (check the weights and vo_valid flags)"
            )
    anchored_roots = {find(k) for k in anchored}
    if not anchored_roots:
        raise IslamError("the graph has no prior: add a prior on the first pose to fix the gauge")
    for key in value_keys:
        if find(key) not in anchored_roots:
            raise IslamError(
                f"variable {_key_name(key)} is not connected to any prior "
                "(the graph falls apart into pieces; add the missing edge or a prior)"
            )
