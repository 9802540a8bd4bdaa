"""Synthetic PVGO problems built from a REAL ground-truth trajectory, for tests and benchmarks.

The trajectory is real (EuRoC V1_01 vicon ground truth with velocities, or KITTI 00 poses); only
the measurements are synthesized: the true per-frame-pair quantities of the PVGO (DESIGN.md
section 2) plus seeded Gaussian noise.

For frames k, k+1 (R_k, p_k, v_k of the body in the world, g = gravity_world, dt = t_k+1 - t_k):
- VO:  T_bk_bk+1 = T_world_bk^-1 T_world_bk+1, perturbed on the right by Exp(n), n ~ N(0, diag(s_rot², s_trans²))
  in gtsam order [omega, v], so `cov_vo` is exactly the noise covariance in gtsam's tangent.
- IMU: dR = R_k^T R_k+1, dv = R_k^T (v_k+1 - v_k - g dt), dp = R_k^T (p_k+1 - p_k - v_k dt - ½ g dt²),
  i.e. preintegration from a zero state without gravity (backend/problem.py), plus noise
  (dR on the right by Exp(n_R)); `cov_imu` is the [dR, dp, dv] noise covariance.
- R_world_body_dr: the true first rotation chained with the NOISY dR (the IMU's own dead reckoning).
- Loops: pairs (i, j) with ||p_i - p_j|| < radius and j - i >= min_gap, drawn without replacement,
  with the noisy true relative pose; a chosen fraction replaced by random (outlier) poses.

The real trajectories and their resampling are read by islam_gtsam/data/groundtruth.py (KITTI's
body = cam0 turned to x forward, y left, z up).

Everything is deterministic for a given seed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem
from islam_gtsam.data.groundtruth import (  # noqa: F401 (re-exported: tests and benchmarks read them here)
    KITTI_TIMES_FILE,
    R_CAM_FLU,
    SOURCE_FILES,
    Source,
    load_source_groundtruth,
    read_euroc_groundtruth_csv,
    read_kitti_groundtruth,
    sample_frames,
)
from islam_gtsam.data.sequence import GRAVITY_M_S2, GroundTruth
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import (
    compose_chain,
    invert_se3,
    make_se3,
    quat_wxyz_to_rotmat,
    se3_exp,
    so3_exp,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SyntheticNoise:
    """Standard deviations of the synthesized measurement noise (per frame pair / loop edge)."""

    vo_rot_rad: float = 0.005
    vo_trans_m: float = 0.01
    imu_rot_rad: float = 5e-4
    imu_dp_m: float = 5e-4
    imu_dv_m_s: float = 2e-3
    loop_rot_rad: float = 0.01
    loop_trans_m: float = 0.05


# EuRoC moves ~5 cm per 50 ms frame indoors, KITTI ~1 m per 100 ms frame: VO noise scales with it.
DEFAULT_NOISE: dict[str, SyntheticNoise] = {
    "euroc": SyntheticNoise(),
    "kitti": SyntheticNoise(vo_rot_rad=0.002, vo_trans_m=0.03, loop_rot_rad=0.01, loop_trans_m=0.2),
}
DEFAULT_LOOP_RADIUS_M: dict[str, float] = {"euroc": 0.5, "kitti": 5.0}
DEFAULT_LOOP_MIN_GAP: dict[str, int] = {"euroc": 100, "kitti": 100}


@dataclass
class SyntheticProblem:
    """A PVGO problem with the truth it was synthesized from.

    Attributes:
        problem: the measurements.
        t_ns: [N] int64 frame timestamps.
        T_world_body: [N, 4, 4] true poses.
        v_world: [N, 3] true velocities.
        source: 'euroc' | 'kitti' | 'groundtruth'.
        rate_hz: camera rate of the frames.
        loop_outlier: [M] bool, which loop edges are outliers.
        metadata: seed, noise, file, stride / interpolation, loop settings.
    """

    problem: PVGOProblem
    t_ns: np.ndarray
    T_world_body: np.ndarray
    v_world: np.ndarray
    source: str
    rate_hz: float
    loop_outlier: np.ndarray
    metadata: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.t_ns.shape[0])


# ---------------------------------------------------------------- measurements
def true_measurements(
    T_world_body: np.ndarray, v_world: np.ndarray, dt_s: np.ndarray, gravity_world: np.ndarray
) -> dict[str, np.ndarray]:
    """Noise-free PVGO measurements of a trajectory.

    Args: T_world_body [N, 4, 4], v_world [N, 3], dt_s [N-1], gravity_world [3].
    Returns: T_vo [N-1, 4, 4], dR [N-1, 3, 3], dp [N-1, 3], dv [N-1, 3] (body frame k, no gravity).
    """
    R, p = T_world_body[:, :3, :3], T_world_body[:, :3, 3]
    Rk_T = np.swapaxes(R[:-1], -1, -2)
    dt = dt_s[:, None]
    g = np.asarray(gravity_world, dtype=np.float64)[None]
    T_vo = invert_se3(T_world_body[:-1]) @ T_world_body[1:]
    dR = Rk_T @ R[1:]
    dv = (Rk_T @ (v_world[1:] - v_world[:-1] - g * dt)[..., None])[..., 0]
    dp = (Rk_T @ (p[1:] - p[:-1] - v_world[:-1] * dt - 0.5 * g * dt**2)[..., None])[..., 0]
    return {"T_vo": T_vo, "dR": dR, "dp": dp, "dv": dv}


def _perturb_poses(T: np.ndarray, sigma_rot: float, sigma_trans: float, rng: np.random.Generator) -> np.ndarray:
    """T [K, 4, 4] @ Exp(n), n in gtsam order [omega, v]."""
    n = np.concatenate([rng.normal(0, sigma_rot, (T.shape[0], 3)), rng.normal(0, sigma_trans, (T.shape[0], 3))], 1)
    return np.stack([Ti @ se3_exp(ni) for Ti, ni in zip(T, n)]) if T.shape[0] else T.copy()


# Covariances use at least this sigma, so noise-free measurements still have invertible ones.
SIGMA_FLOOR = 1e-6


def _var(sigma: float) -> float:
    return max(float(sigma), SIGMA_FLOOR) ** 2


def _pose_cov(sigma_rot: float, sigma_trans: float, count: int) -> np.ndarray:
    """[count, 6, 6] diagonal covariance in gtsam order [omega, v]."""
    return np.tile(np.diag([_var(sigma_rot)] * 3 + [_var(sigma_trans)] * 3), (count, 1, 1))


def select_loop_pairs(
    positions: np.ndarray,
    num_loops: int,
    radius_m: float,
    min_gap: int,
    rng: np.random.Generator,
    max_gap: int | None = None,
) -> np.ndarray:
    """Up to `num_loops` pairs (i < j) with ||p_i - p_j|| < radius and min_gap <= j - i (<= max_gap
    when given: short loops, as a hovering camera revisits). [M, 2] int."""
    if num_loops <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    from scipy.spatial import cKDTree

    pairs = cKDTree(positions).query_pairs(r=radius_m, output_type="ndarray")
    pairs = np.sort(pairs, axis=1) if pairs.size else np.zeros((0, 2), dtype=np.int64)
    gap = pairs[:, 1] - pairs[:, 0]
    pairs = pairs[(gap >= min_gap) & (gap <= (max_gap if max_gap is not None else np.inf))]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # canonical order before sampling: determinism
    if pairs.shape[0] < num_loops:
        log.info(
            "only %d loop candidates within %.2f m and >= %d frames apart (%d asked)",
            pairs.shape[0],
            radius_m,
            min_gap,
            num_loops,
        )
        return pairs.astype(np.int64)
    chosen = rng.choice(pairs.shape[0], size=num_loops, replace=False)
    return pairs[np.sort(chosen)].astype(np.int64)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_wxyz_to_rotmat(q / np.linalg.norm(q))


def make_problem_from_groundtruth(
    frames: GroundTruth,
    *,
    noise: SyntheticNoise = SyntheticNoise(),
    num_loops: int = 0,
    loop_radius_m: float = 0.5,
    loop_min_gap: int = 100,
    loop_outlier_fraction: float = 0.0,
    gravity_world: np.ndarray | None = None,
    seed: int = 0,
    loop_max_gap: int | None = None,
) -> tuple[PVGOProblem, np.ndarray]:
    """Noisy PVGO measurements of the frames `frames` (already at camera rate).

    Loops join frames closer than loop_radius_m, from loop_min_gap (to loop_max_gap, None = any) apart.

    Returns (problem, loop_outlier [M] bool).
    """
    if not 0.0 <= loop_outlier_fraction <= 1.0:
        raise IslamError(f"loop_outlier_fraction must be in [0, 1], got {loop_outlier_fraction}")
    rng = np.random.default_rng(seed)
    g = np.array([0.0, 0.0, -GRAVITY_M_S2]) if gravity_world is None else np.asarray(gravity_world, float)
    T, v = np.asarray(frames.T_world_body, float), np.asarray(frames.v_world, float)
    dt_s = np.diff(frames.t_ns).astype(np.float64) * 1e-9
    true = true_measurements(T, v, dt_s, g)
    M = dt_s.shape[0]

    T_vo = _perturb_poses(true["T_vo"], noise.vo_rot_rad, noise.vo_trans_m, rng)
    dR = true["dR"] @ so3_exp(rng.normal(0, noise.imu_rot_rad, (M, 3)))
    dp = true["dp"] + rng.normal(0, noise.imu_dp_m, (M, 3))
    dv = true["dv"] + rng.normal(0, noise.imu_dv_m_s, (M, 3))

    R_dr = compose_chain(T[0, :3, :3], dR)

    cov_imu = np.tile(
        np.diag([_var(noise.imu_rot_rad)] * 3 + [_var(noise.imu_dp_m)] * 3 + [_var(noise.imu_dv_m_s)] * 3), (M, 1, 1)
    )
    loops, outlier = _make_loops(
        T, num_loops, loop_radius_m, loop_min_gap, loop_outlier_fraction, noise, rng, loop_max_gap
    )
    problem = PVGOProblem(
        dt_s=dt_s,
        T_vo=T_vo,
        dR_imu=dR,
        dp_imu=dp,
        dv_imu=dv,
        gravity_world=g,
        T_world_body0=T[0].copy(),
        v_world0=v[0].copy(),
        R_world_body_dr=R_dr,
        cov_vo=_pose_cov(noise.vo_rot_rad, noise.vo_trans_m, M),
        cov_imu=cov_imu,
        vo_valid=np.ones(M, dtype=bool),
        loops=loops,
    )
    return problem, outlier


def _make_loops(
    T: np.ndarray,
    num_loops: int,
    radius_m: float,
    min_gap: int,
    outlier_fraction: float,
    noise: SyntheticNoise,
    rng: np.random.Generator,
    max_gap: int | None = None,
) -> tuple[list[LoopEdge], np.ndarray]:
    pairs = select_loop_pairs(T[:, :3, 3], num_loops, radius_m, min_gap, rng, max_gap)
    if pairs.shape[0] == 0:
        return [], np.zeros(0, dtype=bool)
    T_rel = invert_se3(T[pairs[:, 0]]) @ T[pairs[:, 1]]
    T_rel = _perturb_poses(T_rel, noise.loop_rot_rad, noise.loop_trans_m, rng)
    outlier = np.zeros(pairs.shape[0], dtype=bool)
    n_out = int(round(outlier_fraction * pairs.shape[0]))
    if n_out:
        outlier[rng.choice(pairs.shape[0], size=n_out, replace=False)] = True
        for m in np.flatnonzero(outlier):  # a wrong place match: random rotation, offset within the radius
            T_rel[m] = make_se3(_random_rotation(rng), rng.uniform(-radius_m, radius_m, 3))
    cov = _pose_cov(noise.loop_rot_rad, noise.loop_trans_m, 1)[0]
    loops = [LoopEdge(int(i), int(j), T_rel[m], cov.copy()) for m, (i, j) in enumerate(pairs)]
    return loops, outlier


def make_synthetic_problem(
    source: Source,
    num_frames: int,
    *,
    num_loops: int = 0,
    rate_hz: float | None = None,
    start_index: int = 0,
    noise: SyntheticNoise | None = None,
    loop_radius_m: float | None = None,
    loop_min_gap: int | None = None,
    loop_outlier_fraction: float = 0.0,
    seed: int = 0,
    root: Path | None = None,
) -> SyntheticProblem:
    """An N-frame PVGO problem from the real EuRoC V1_01 or KITTI 00 ground truth.

    Args:
        source: 'euroc' (V1_01, 20 Hz camera, 2895 frames) or 'kitti' (00, 9.65 Hz, 4541 frames).
        num_frames: N; the first N frames from `start_index` at `rate_hz`.
        num_loops: loop edges wanted (fewer when the trajectory has fewer revisits; logged).
        rate_hz: camera rate; None = every ground-truth sample (the files are at camera rate:
            EuRoC 20 Hz, KITTI 9.65 Hz with its real timestamps). EuRoC V1_01 spans 145 s, so
            N > 2895 needs a higher rate (e.g. 30 Hz), which interpolates the ground truth.
        noise, loop_radius_m, loop_min_gap: defaults per source (DEFAULT_NOISE, ...).
        loop_outlier_fraction: share of loop edges replaced by random relative poses.
        seed: the one seed of all noise and loop sampling.
    """
    gt = load_source_groundtruth(source, root)
    frames, how = sample_frames(gt, num_frames, rate_hz, start_index)
    assert frames.v_world is not None  # both sources carry (or derive) velocities
    rate = 1e9 / float(np.median(np.diff(frames.t_ns)))
    noise = DEFAULT_NOISE[source] if noise is None else noise
    radius = DEFAULT_LOOP_RADIUS_M[source] if loop_radius_m is None else loop_radius_m
    gap = DEFAULT_LOOP_MIN_GAP[source] if loop_min_gap is None else loop_min_gap
    problem, outlier = make_problem_from_groundtruth(
        frames,
        noise=noise,
        num_loops=num_loops,
        loop_radius_m=radius,
        loop_min_gap=gap,
        loop_outlier_fraction=loop_outlier_fraction,
        seed=seed,
    )
    meta = dict(
        how,
        file=SOURCE_FILES[source],
        seed=seed,
        noise=noise.__dict__,
        loops_asked=num_loops,
        loops=len(problem.loops),
        loop_radius_m=radius,
        loop_min_gap=gap,
        loop_outlier_fraction=loop_outlier_fraction,
    )
    return SyntheticProblem(problem, frames.t_ns, frames.T_world_body, frames.v_world, source, rate, outlier, meta)


def without_loops(synth: SyntheticProblem) -> SyntheticProblem:
    """The same problem and truth with the loop edges removed."""
    return replace(
        synth,
        problem=replace(synth.problem, loops=[]),
        loop_outlier=np.zeros(0, dtype=bool),
        metadata=dict(synth.metadata, loops=0),
    )
