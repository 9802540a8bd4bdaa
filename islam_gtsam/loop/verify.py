"""Geometric verification of a loop candidate: ORB matches, PnP RANSAC, refinement, covariance.

The match frame m (earlier, i of the edge) gives 3-D points in its rectified left camera from
its stereo pair; the query frame q (later, j of the edge) gives pixels. cv2.solvePnPRansac
finds T_cq_cm (p_cq = T_cq_cm p_cm), cv2.solvePnPRefineLM polishes it on the inliers, and the
edge is the body-frame relative pose

    T_bm_bq = T_body_cam0 @ T_cq_cm^-1 @ T_body_cam0^-1          (i = m < j = q)

Covariance (gtsam order [omega, v], right perturbation T_bm_bq Exp(delta), the tangent of
BetweenFactorPose3): Sigma = f (J^T W J)^-1, J the Jacobian of the inliers' reprojection
residuals with respect to delta (analytic, checked against central differences), W the
inverse of each residual's predicted 2x2 covariance: the query keypoint's noise
(loop.pixel_sigma_px * 1.2^octave) plus the match point's stereo covariance (its keypoint noise
and loop.disparity_sigma_px) pushed through the projection. f = max(1, chi^2 / dof) inflates it
when the residuals exceed the prediction; loop.covariance_scale multiplies the result.
docs/loop.md compares it with the measured errors.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

from islam_gtsam.backend.robust import chi2_quantile
from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp, se3_log
from islam_gtsam.loop.features import FrameFeatures, hamming_knn

log = logging.getLogger(__name__)

CHI2_GATE_2DOF = 9.21  # 99 % of a chi-square with 2 degrees of freedom


@dataclass(frozen=True)
class Verification:
    """Outcome of verifying one candidate pair (match m < query q).

    accepted: whether it became a loop edge; reason: why not ('' when accepted); code: the
    reason's category (no_features, no_points, few_matches, pnp_failed, few_inliers,
    low_inlier_ratio, high_rms, translation, degenerate; '' when accepted);
    matches / inliers: descriptor matches and PnP inliers; rms_px: inlier reprojection RMS;
    T_bm_bq: [4, 4] body-frame relative pose (None when rejected); covariance [6, 6] gtsam order.
    """

    match: int
    query: int
    accepted: bool
    reason: str
    matches: int = 0
    inliers: int = 0
    rms_px: float = float("nan")
    code: str = ""
    T_bm_bq: np.ndarray | None = None
    covariance: np.ndarray | None = None
    observations: tuple | None = None  # the refinement's residuals (_Observations), when accepted


@dataclass(frozen=True)
class Bidirectional:
    """Outcome of the forward/backward (stereo-consistency) check of an accepted Verification.

    accepted: the two directions agree; reason: why not ('' when accepted or skipped); skipped: the
    query frame has too few 3-D points for the backward verification (the edge stands unchecked);
    rot_deg / trans_m: rotation angle and translation norm of the disagreement
    delta = Log(T_forward^-1 T_backward) (body frame); d2: its squared Mahalanobis distance under
    the covariance of the difference (check_bidirectional); gate: the chi-square quantile it is
    compared with; backward_inliers: PnP inliers of the backward verification; T_bm_bq /
    covariance: the joint estimate from both directions' residuals (None when rejected or skipped).
    """

    accepted: bool
    reason: str = ""
    skipped: bool = False
    rot_deg: float = float("nan")
    trans_m: float = float("nan")
    d2: float = float("nan")
    gate: float = float("nan")
    backward_inliers: int = 0
    T_bm_bq: np.ndarray | None = None
    covariance: np.ndarray | None = None


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float, max_hamming: int) -> np.ndarray:
    """Ratio-test matches of query [N, 32] to train [M, 32] descriptors -> [P, 2] (query index, train index),
    sorted by query index.

    The two nearest train descriptors of every query one (features.hamming_knn, brute force Hamming, the
    same neighbours as BFMatcher.knnMatch(k=2)); a match passes max_hamming and best < ratio * second,
    and each train feature keeps only its closest query feature (ties: the lower query index), so
    ambiguous repeats drop out.
    """
    if query.shape[0] == 0 or train.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    dist, nidx = hamming_knn(query, train, 2)
    best, second, t = dist[:, 0], dist[:, 1], nidx[:, 0]
    q = np.flatnonzero((best <= max_hamming) & (best < ratio * second) & (t >= 0))
    if q.size == 0:
        return np.zeros((0, 2), np.int64)
    # One query feature per train feature: the closest (then the lowest query index).
    order = np.lexsort((q, best[q], t[q]))
    q, t_q = q[order], t[q][order]
    first = np.r_[True, t_q[1:] != t_q[:-1]]
    pairs = np.stack([q[first], t_q[first]], 1)
    return pairs[np.argsort(pairs[:, 0], kind="stable")]


def project(K: np.ndarray, T_cq_cm: np.ndarray, points_cm: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] of points_cm [N, 3] seen by the query camera (z <= 0 gives inf)."""
    p = points_cm @ T_cq_cm[:3, :3].T + T_cq_cm[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], 1)
    uv[z <= 1e-9] = np.inf
    return uv


def _pose_from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_se3(cv2.Rodrigues(rvec)[0], tvec.ravel())


def body_relative_pose(T_cq_cm: np.ndarray, T_body_cam0: np.ndarray) -> np.ndarray:
    """T_bm_bq [4, 4] of the camera motion T_cq_cm, through the camera mounting T_body_cam0."""
    return T_body_cam0 @ invert_se3(T_cq_cm) @ invert_se3(T_body_cam0)


def camera_relative_pose(T_bm_bq: np.ndarray, T_body_cam0: np.ndarray) -> np.ndarray:
    """The inverse of body_relative_pose: T_cq_cm [4, 4]."""
    return invert_se3(invert_se3(T_body_cam0) @ T_bm_bq @ T_body_cam0)


def _projection_jacobian_wrt_point(K: np.ndarray, T_cq_cm: np.ndarray, points_cm: np.ndarray) -> np.ndarray:
    """d pixel / d point_cm [n, 2, 3] of the query projection."""
    R = T_cq_cm[:3, :3]
    p = points_cm @ R.T + T_cq_cm[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    J_pi = np.zeros((p.shape[0], 2, 3))
    J_pi[:, 0, 0] = K[0, 0] / z
    J_pi[:, 0, 2] = -K[0, 0] * x / z**2
    J_pi[:, 1, 1] = K[1, 1] / z
    J_pi[:, 1, 2] = -K[1, 1] * y / z**2
    return J_pi @ R


def point_covariances(
    K: np.ndarray,
    points_cm: np.ndarray,
    octaves_m: np.ndarray,
    baseline_m: float | None,
    pixel_sigma_px: float,
    disparity_sigma_px: float,
) -> np.ndarray:
    """Covariance [n, 3, 3] of stereo points X = (b / d) (u - cx, (v - cy) fx / fy, fx) of the match camera.

    From the left keypoint's localization noise (sigma_px * 1.2^octave in u and v) and the
    disparity noise (X depends on d as -X / d). With baseline_m None only the pixel term is used.
    """
    z = points_cm[:, 2]
    sig_px = pixel_sigma_px * 1.2 ** octaves_m.astype(np.float64)
    cov = np.zeros((points_cm.shape[0], 3, 3))
    cov[:, 0, 0] = (sig_px * z / K[0, 0]) ** 2
    cov[:, 1, 1] = (sig_px * z / K[1, 1]) ** 2
    if baseline_m is not None and baseline_m > 0 and disparity_sigma_px > 0:
        dX_dd = -points_cm * (z / (K[0, 0] * baseline_m))[:, None]  # -X / d with d = fx b / z
        cov += disparity_sigma_px**2 * dX_dd[:, :, None] * dX_dd[:, None, :]
    return cov


@dataclass(frozen=True)
class _Observations:
    """Points of one camera [n, 3] seen as pixels [n, 2] by the other, with residual covariances [n, 2, 2].

    forward=True: match points in the query image (T_cq_cm); False: query points in the match image.
    """

    points: np.ndarray
    uv: np.ndarray
    cov: np.ndarray
    forward: bool
    keys: np.ndarray | None = None  # [n, 2] (match feature, query feature) of each correspondence


def _stacked_residuals(
    K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations: list[_Observations]
) -> np.ndarray:
    T_cq_cm = camera_relative_pose(T_bm_bq, T_body_cam0)
    T_cm_cq = invert_se3(T_cq_cm)
    return np.concatenate([project(K, T_cq_cm if o.forward else T_cm_cq, o.points) - o.uv for o in observations])


def _inv2(cov: np.ndarray) -> np.ndarray:
    """Inverses [n, 2, 2] of symmetric 2x2 matrices cov [n, 2, 2] (closed form; LinAlgError if singular)."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * c - b * b
    if not np.all(det > 0):
        raise np.linalg.LinAlgError("a residual covariance is not positive definite")
    out = np.empty_like(cov)
    out[:, 0, 0], out[:, 1, 1] = c / det, a / det
    out[:, 0, 1] = out[:, 1, 0] = -b / det
    return out


def _normal_equations(J: np.ndarray, W: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """H = sum J_n^T W_n J_n [6, 6], g = sum J_n^T W_n r_n [6] and chi^2 = sum r_n^T W_n r_n of residuals r [n, 2],
    Jacobians J [n, 2, 6] and symmetric weights W [n, 2, 2]."""
    WJ = (W @ J).reshape(-1, 6)
    Wr = (W @ r[:, :, None]).reshape(-1)
    return J.reshape(-1, 6).T @ WJ, WJ.T @ r.reshape(-1), float(r.reshape(-1) @ Wr)


def _chi2_rows(r: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """r_n^T cov_n^-1 r_n [n] of residuals r [n, 2] with 2x2 covariances cov [n, 2, 2] (NaN where r is not
    finite: a point behind the camera, which no gate then keeps)."""
    with np.errstate(invalid="ignore"):
        return np.einsum("ni,ni->n", r, (_inv2(cov) @ r[:, :, None])[:, :, 0])


def _skew(v: np.ndarray) -> np.ndarray:
    """[n, 3] -> [n, 3, 3] cross-product matrices."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def _project_with_jacobian(K: np.ndarray, p: np.ndarray, dp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [n, 2] of camera points p [n, 3] and d pixel / d delta [n, 2, 6] from dp [n, 3, 6]."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]], 1)
        J_pi = np.zeros((p.shape[0], 2, 3))
        J_pi[:, 0, 0] = K[0, 0] / z
        J_pi[:, 0, 2] = -K[0, 0] * x / z**2
        J_pi[:, 1, 1] = K[1, 1] / z
        J_pi[:, 1, 2] = -K[1, 1] * y / z**2
    uv[z <= 1e-9] = np.inf
    return uv, J_pi @ dp


def _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations):
    """Residuals r [n, 2] and Jacobian J [n, 2, 6] with respect to delta (T_bm_bq Exp(delta), gtsam
    order [omega, v]), analytic:
    - forward (match point X seen by the query): p = C^-1 Exp(-delta) y, y = T^-1 C X, so
      dp/d delta = R_C^T [y^, -I];
    - backward (query point X seen by the match): p = C^-1 T Exp(delta) z, z = C X, so
      dp/d delta = R_C^T R_T [-z^, I];
    with C = T_body_cam0, T = T_bm_bq (tests/loop/test_verify.py checks them against central differences).
    Each pixel row a^T of d pixel / d p times the rotation M in front of the bracket gives the row
    [a^T M y^, -a^T M] = [(M^T a) x y, -M^T a] (forward), likewise backward, so no [n, 3, 6] block is formed."""
    C_inv = invert_se3(T_body_cam0)
    T_inv = invert_se3(T_bm_bq)
    R_Ct = C_inv[:3, :3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rs, Js = [], []
    for o in observations:
        X = o.points
        if o.forward:
            A = T_inv @ T_body_cam0
            lever = X @ A[:3, :3].T + A[:3, 3]  # y
            M = R_Ct
            B = C_inv @ A
            sign = 1.0
        else:
            lever = X @ T_body_cam0[:3, :3].T + T_body_cam0[:3, 3]  # z
            M = R_Ct @ T_bm_bq[:3, :3]
            B = C_inv @ T_bm_bq @ T_body_cam0
            sign = -1.0
        p = X @ B[:3, :3].T + B[:3, 3]
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = 1.0 / z
            uv = np.stack([fx * x * iz + cx, fy * y * iz + cy], 1)
            # rows of d pixel / d p: fx iz [1, 0, -x iz], fy iz [0, 1, -y iz]; times M: a = M^T row
            a_u = (fx * iz)[:, None] * (M[0] - (x * iz)[:, None] * M[2])
            a_v = (fy * iz)[:, None] * (M[1] - (y * iz)[:, None] * M[2])
        uv[z <= 1e-9] = np.inf
        J = np.empty((X.shape[0], 2, 6))
        lx, ly, lz = lever[:, 0], lever[:, 1], lever[:, 2]
        for row, a in ((0, a_u), (1, a_v)):  # sign * (a x lever), written out (np.cross costs ~10x here)
            ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
            J[:, row, 0] = sign * (ay * lz - az * ly)
            J[:, row, 1] = sign * (az * lx - ax * lz)
            J[:, row, 2] = sign * (ax * ly - ay * lx)
            J[:, row, 3:] = -sign * a
        rs.append(uv - o.uv)
        Js.append(J)
    return np.concatenate(rs), np.concatenate(Js)


_STEP = 1e-6
# Exp(+-h e_a) of the central differences: constants, computed once.
_PERTURBATIONS = [(se3_exp(_STEP * np.eye(6)[a]), se3_exp(-_STEP * np.eye(6)[a])) for a in range(6)]


def _numerical_jacobian(K, T_bm_bq, T_body_cam0, observations):
    """Central differences of the stacked residuals (the reference of the analytic Jacobian)."""
    r = _stacked_residuals(K, T_bm_bq, T_body_cam0, observations)
    J = np.empty(r.shape + (6,))
    for a, (plus, minus) in enumerate(_PERTURBATIONS):
        J[:, :, a] = (
            _stacked_residuals(K, T_bm_bq @ plus, T_body_cam0, observations)
            - _stacked_residuals(K, T_bm_bq @ minus, T_body_cam0, observations)
        ) / (2 * _STEP)
    return r, J


def refine_weighted(
    K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations: list[_Observations], iterations: int = 5
) -> np.ndarray:
    """Gauss-Newton on T_bm_bq over all observations, each residual weighted by its inverse covariance."""
    W = _inv2(np.concatenate([o.cov for o in observations]))
    for _ in range(iterations):
        r, J = _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations)
        H, g, _ = _normal_equations(J, W, r)
        delta = -np.linalg.solve(H, g)
        T_bm_bq = T_bm_bq @ se3_exp(delta)
        if np.linalg.norm(delta) < 1e-7:  # converged: a step below 0.1 urad / 0.1 um (typically after 2-3 steps)
            break
    return T_bm_bq


def pose_covariance(
    K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations: list[_Observations], scale: float
) -> tuple[np.ndarray, float]:
    """Covariance [6, 6] (gtsam order, right perturbation of T_bm_bq) and the variance factor used.

    Sigma = f (J^T W J)^-1 with W the inverse predicted covariance of each residual and the
    a-posteriori variance factor f = max(1, chi^2 / (2n - 6)): residuals larger than predicted
    inflate the covariance, smaller ones never shrink it.
    """
    W = _inv2(np.concatenate([o.cov for o in observations]))
    r, J = _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations)
    info, _, chi2 = _normal_equations(J, W, r)
    factor = max(1.0, chi2 / max(1, 2 * r.shape[0] - 6))
    cov = factor * float(scale) * np.linalg.inv(info)
    return 0.5 * (cov + cov.T), factor


def _residual_covariances(
    K: np.ndarray,
    T_cq_cm: np.ndarray,
    points_cm: np.ndarray,
    octaves_m: np.ndarray,
    octaves_q: np.ndarray,
    baseline_m: float | None,
    cfg: LoopConfig,
) -> np.ndarray:
    """Predicted covariance [n, 2, 2] of each query reprojection residual: the query keypoint's own
    noise plus the match point's covariance pushed through the projection."""
    cov_X = point_covariances(K, points_cm, octaves_m, baseline_m, cfg.pixel_sigma_px, cfg.disparity_sigma_px)
    J_X = _projection_jacobian_wrt_point(K, T_cq_cm, points_cm)
    sig_q = cfg.pixel_sigma_px * 1.2 ** octaves_q.astype(np.float64)
    return J_X @ cov_X @ np.swapaxes(J_X, 1, 2) + sig_q[:, None, None] ** 2 * np.eye(2)


def _two_view_observations(
    K: np.ndarray,
    T_cq_cm: np.ndarray,
    feats_m: FrameFeatures,
    feats_q: FrameFeatures,
    idx_m: np.ndarray,
    idx_q: np.ndarray,
    baseline_m: float | None,
    cfg: LoopConfig,
) -> list[_Observations]:
    """The PnP inliers (match points in the query image) and, where the query keypoint has a stereo
    point too, that point in the match image: both frames' stereo errors then average out."""
    X_m = feats_m.points_cam0[idx_m]
    obs = [
        _Observations(
            X_m,
            feats_q.keypoints_px[idx_q],
            _residual_covariances(K, T_cq_cm, X_m, feats_m.octaves[idx_m], feats_q.octaves[idx_q], baseline_m, cfg),
            True,
            np.stack([idx_m, idx_q], 1),
        )
    ]
    both = np.isfinite(feats_q.points_cam0[idx_q, 2])
    if both.any():
        jq, jm = idx_q[both], idx_m[both]
        X_q = feats_q.points_cam0[jq]
        T_cm_cq = invert_se3(T_cq_cm)
        uv_m = feats_m.keypoints_px[jm]
        cov = _residual_covariances(K, T_cm_cq, X_q, feats_q.octaves[jq], feats_m.octaves[jm], baseline_m, cfg)
        # Keep the backward residuals that agree with the PnP pose (a wrong query disparity would not).
        r = project(K, T_cm_cq, X_q) - uv_m
        chi2 = _chi2_rows(r, cov)
        keep = chi2 < CHI2_GATE_2DOF
        if keep.any():
            obs.append(_Observations(X_q[keep], uv_m[keep], cov[keep], False, np.stack([jm[keep], jq[keep]], 1)))
    return obs


def _solve_pnp(
    points: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: LoopConfig
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """PnP RANSAC of pixels uv [n, 2] of points [n, 3], LM-refined on its inliers: (T_cam_points, inlier
    indices, inlier RMS px), None when RANSAC finds no pose."""
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        points.astype(np.float64),
        uv.astype(np.float64),
        K,
        None,
        iterationsCount=int(cfg.pnp_iterations),
        reprojectionError=float(cfg.pnp_threshold_px),
        confidence=0.999,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < 6:
        return None
    inliers = inl.ravel()
    # Refine on the inliers, re-select inliers at the refined pose, refine once more.
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(points[inliers], uv[inliers], K, None, rvec, tvec)
        err = np.linalg.norm(project(K, _pose_from_rt(rvec, tvec), points) - uv, axis=1)
        inliers = np.flatnonzero(err < cfg.pnp_threshold_px)
        if inliers.size < 6:
            break
    T = _pose_from_rt(rvec, tvec)
    err = np.linalg.norm(project(K, T, points[inliers]) - uv[inliers], axis=1) if inliers.size else np.zeros(0)
    return T, inliers, (float(np.sqrt(np.mean(err**2))) if inliers.size else float("nan"))


def verify_pair(
    match: int,
    query: int,
    feats_m: FrameFeatures,
    feats_q: FrameFeatures,
    K: np.ndarray,
    T_body_cam0: np.ndarray,
    cfg: LoopConfig,
    baseline_m: float | None = None,
) -> Verification:
    """Verify that query frame q sees the 3-D points of match frame m; build the edge if it does.

    K [3, 3] intrinsics of the rectified left camera (shared by both frames), T_body_cam0 [4, 4];
    baseline_m (of the match frame's stereo pair) adds the disparity noise to the covariance.
    """
    if len(feats_q) == 0:
        return Verification(match, query, False, f"query frame has no features ({feats_q.reason})", code="no_features")
    depth = feats_m.has_depth
    if depth.sum() < cfg.min_inliers:
        why = feats_m.reason or "too few stereo points"
        return Verification(
            match, query, False, f"match frame has {int(depth.sum())} 3-D points ({why})", code="no_points"
        )
    idx_m = np.flatnonzero(depth)
    pairs = match_descriptors(feats_q.descriptors, feats_m.descriptors[idx_m], cfg.ratio_test, cfg.max_hamming)
    if pairs.shape[0] < cfg.min_inliers:
        return Verification(
            match,
            query,
            False,
            f"{pairs.shape[0]} descriptor matches < min_inliers",
            pairs.shape[0],
            code="few_matches",
        )
    points = feats_m.points_cam0[idx_m[pairs[:, 1]]]
    uv = feats_q.keypoints_px[pairs[:, 0]]
    solved = _solve_pnp(points, uv, K, cfg)
    if solved is None:
        return Verification(match, query, False, "PnP RANSAC found no pose", pairs.shape[0], code="pnp_failed")
    T_cq_cm, inliers, rms = solved
    n_in = int(inliers.size)
    base = dict(match=match, query=query, matches=int(pairs.shape[0]), inliers=n_in, rms_px=rms)
    if n_in < cfg.min_inliers:
        return Verification(
            accepted=False, reason=f"{n_in} PnP inliers < min_inliers={cfg.min_inliers}", code="few_inliers", **base
        )
    if n_in < cfg.min_inlier_ratio * pairs.shape[0]:
        return Verification(
            accepted=False,
            reason=f"inlier ratio {n_in / pairs.shape[0]:.2f} < min_inlier_ratio={cfg.min_inlier_ratio}",
            code="low_inlier_ratio",
            **base,
        )
    if not rms <= cfg.max_rms_px:
        return Verification(
            accepted=False, reason=f"inlier RMS {rms:.2f} px > max_rms_px={cfg.max_rms_px}", code="high_rms", **base
        )
    T_bm_bq = body_relative_pose(T_cq_cm, T_body_cam0)
    if cfg.max_translation_m > 0 and np.linalg.norm(T_bm_bq[:3, 3]) > cfg.max_translation_m:
        return Verification(
            accepted=False,
            reason=f"translation {np.linalg.norm(T_bm_bq[:3, 3]):.2f} m > max_translation_m={cfg.max_translation_m}",
            code="translation",
            **base,
        )
    if (
        cfg.max_translation_baselines > 0
        and baseline_m is not None
        and baseline_m > 0
        and np.linalg.norm(T_bm_bq[:3, 3]) > cfg.max_translation_baselines * baseline_m
    ):
        return Verification(
            accepted=False,
            reason=f"translation {np.linalg.norm(T_bm_bq[:3, 3]):.2f} m > "
            f"max_translation_baselines={cfg.max_translation_baselines:g} x "
            f"{baseline_m:.3f} m",
            code="translation",
            **base,
        )
    try:
        observations = _two_view_observations(
            K, T_cq_cm, feats_m, feats_q, idx_m[pairs[inliers, 1]], pairs[inliers, 0], baseline_m, cfg
        )
        T_bm_bq = refine_weighted(K, T_bm_bq, T_body_cam0, observations)
        cov, _ = pose_covariance(K, T_bm_bq, T_body_cam0, observations, cfg.covariance_scale)
    except np.linalg.LinAlgError:
        return Verification(
            accepted=False, reason="degenerate inlier geometry (singular covariance)", code="degenerate", **base
        )
    if not (np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)):
        return Verification(
            accepted=False, reason="degenerate inlier geometry (covariance not positive)", code="degenerate", **base
        )
    return Verification(
        accepted=True, reason="", T_bm_bq=T_bm_bq, covariance=cov, observations=tuple(observations), **base
    )


def _point_wrt_measurement(K: np.ndarray, points: np.ndarray, baseline_m: float | None) -> np.ndarray:
    """d X / d (u, v, disparity) [n, 3, 3] of stereo points X = (b / d) (u - cx, (v - cy) fx / fy, fx)
    (the disparity column is zero without a baseline, as in point_covariances)."""
    z = points[:, 2]
    D = np.zeros((points.shape[0], 3, 3))
    D[:, 0, 0] = z / K[0, 0]  # b / d = z / fx
    D[:, 1, 1] = z / K[1, 1]  # (b / d) fx / fy
    if baseline_m is not None and baseline_m > 0:
        D[:, :, 2] = -points * (z / (K[0, 0] * baseline_m))[:, None]
    return D


def pose_sensitivity(
    K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations, baseline_m: float | None
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Linearized dependence of the weighted least-squares pose on the measurements.

    Returns G [n, 6, 6], keys [n, 2] (match feature, query feature) of each residual, chi^2 and its dof:
    the refined pose is T_bm_bq Exp(sum_n G_n e_n) (gtsam order) for small noises e_n = (u_m, v_m,
    disparity_m, u_q, v_q, disparity_q) of residual n's correspondence, i.e. G = -H^-1 J^T W dr/de
    at the optimum (H = J^T W J). A forward residual depends on the match point's pixel and disparity
    and the query keypoint, a backward one on the query point's and the match keypoint.
    """
    W = _inv2(np.concatenate([o.cov for o in observations]))
    r, J = _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations)
    H, _, chi2 = _normal_equations(J, W, r)
    T_cq_cm = camera_relative_pose(T_bm_bq, T_body_cam0)
    blocks = []
    for o in observations:
        T_cam = T_cq_cm if o.forward else invert_se3(T_cq_cm)
        d = np.zeros((o.points.shape[0], 2, 6))
        own, other = (slice(0, 3), slice(3, 5)) if o.forward else (slice(3, 6), slice(0, 2))
        d[:, :, own] = _projection_jacobian_wrt_point(K, T_cam, o.points) @ _point_wrt_measurement(
            K, o.points, baseline_m
        )
        d[:, :, other] = -np.eye(2)
        blocks.append(d)
    n = r.shape[0]
    A = np.transpose(np.swapaxes(J, 1, 2) @ (W @ np.concatenate(blocks)), (1, 0, 2)).reshape(6, -1)  # [6, n * 6]
    G = -np.linalg.solve(H, A).reshape(6, n, 6).transpose(1, 0, 2)
    return G, np.concatenate([o.keys for o in observations]), chi2, 2 * n - 6


def difference_covariance(
    G_f: np.ndarray,
    keys_f: np.ndarray,
    G_b: np.ndarray,
    keys_b: np.ndarray,
    octaves_m: np.ndarray,
    octaves_q: np.ndarray,
    cfg: LoopConfig,
) -> np.ndarray:
    """Covariance [6, 6] of delta_b - delta_f for two pose estimates linearized in the same measurements
    (pose_sensitivity, both in the T_bm_bq tangent): a correspondence used by both estimates enters with
    G_b - G_f, so the noise they share (mostly the keypoints) cancels; each measurement's variance is
    (pixel_sigma_px 1.2^octave)^2 for u and v, disparity_sigma_px^2 for the disparity.
    octaves_m / octaves_q: ORB octave of every feature of the match / query frame."""
    keys = np.concatenate([keys_f, keys_b]).astype(np.int64)
    codes = keys[:, 0] * (int(keys[:, 1].max(initial=0)) + 1) + keys[:, 1]
    _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    union, inverse = keys[first], inverse.ravel()
    G = np.zeros((union.shape[0], 6, 6))
    np.add.at(G, inverse[: keys_f.shape[0]], -G_f)
    np.add.at(G, inverse[keys_f.shape[0] :], G_b)
    s_m = cfg.pixel_sigma_px * 1.2 ** octaves_m[union[:, 0]].astype(np.float64)
    s_q = cfg.pixel_sigma_px * 1.2 ** octaves_q[union[:, 1]].astype(np.float64)
    d2 = np.full(union.shape[0], cfg.disparity_sigma_px**2)
    var = np.column_stack([s_m**2, s_m**2, d2, s_q**2, s_q**2, d2])
    M = np.transpose(G * np.sqrt(var)[:, None, :], (1, 0, 2)).reshape(6, -1)
    cov = M @ M.T
    return 0.5 * (cov + cov.T)


def _swap_roles(o: _Observations) -> _Observations:
    """A residual of the verification q -> m as one of m -> q (same numbers, opposite direction)."""
    return _Observations(o.points, o.uv, o.cov, not o.forward, o.keys[:, ::-1])


def _merge(observations: list[_Observations], extra: list[_Observations]) -> list[_Observations]:
    """observations plus the residuals of extra that are not among them (same correspondence, same direction)."""

    def codes(k: np.ndarray) -> np.ndarray:
        return k[:, 0].astype(np.int64) * (1 << 31) + k[:, 1]

    seen = {
        fw: np.concatenate([codes(o.keys) for o in observations if o.forward == fw] + [np.zeros(0, np.int64)])
        for fw in (True, False)
    }
    out = list(observations)
    for o in extra:
        new = ~np.isin(codes(o.keys), seen[o.forward])
        if new.any():
            out.append(_Observations(o.points[new], o.uv[new], o.cov[new], o.forward, o.keys[new]))
    return out


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint [6, 6] of T in gtsam order [omega, v]: [[R, 0], [t^ R, R]]."""
    out = np.zeros((6, 6))
    out[:3, :3] = out[3:, 3:] = T[:3, :3]
    out[3:, :3] = _skew(T[:3, 3][None])[0] @ T[:3, :3]
    return out


@functools.lru_cache(maxsize=8)
def _chi2_quantile_cached(probability: float) -> float:
    return chi2_quantile(probability, 6)


def check_bidirectional(
    v: Verification,
    feats_m: FrameFeatures,
    feats_q: FrameFeatures,
    K: np.ndarray,
    T_body_cam0: np.ndarray,
    cfg: LoopConfig,
    baseline_m: float | None = None,
) -> Bidirectional:
    """Forward/backward stereo consistency of an accepted verification v (match m < query q).

    The pair is verified the other way round too (verify_pair(q, m): q's stereo points in m's image,
    then its own refinement), giving T_b = (T_bq_bm)^-1 next to v's T_f. A biased stereo frame (e.g.
    a texture along the rows, where the left-right match slides) or correspondences that only one
    direction's RANSAC accepts pull the two apart. Both estimates are linearized in the same
    measurements (pose_sensitivity): the covariance S of their difference counts the shared keypoint
    noise once, so S is not the (much larger) sum of the two covariances; it is scaled by the
    a-posteriori variance factor chi^2 / dof of both refinements' residuals (the noise level the
    inliers show, where the edge covariance only ever inflates the pixel_sigma_px model). The edge is
    rejected when delta = Log(T_f^-1 T_b) has delta^T S^-1 delta above the chi-square quantile
    (6 dof) of loop.bidirectional_probability AND its rotation or translation exceeds the floor
    loop.bidirectional_min_rot_deg / loop.bidirectional_min_trans_m (a smaller disagreement does not
    matter, however significant: the stereo errors are not all random). A backward verification
    that fails (on anything but its inlier RMS, which is not gated) rejects the edge; a query frame with too few 3-D points skips the check. A passing
    edge is re-estimated from both refinements' residuals together (weighted Gauss-Newton).
    """
    if not v.accepted or v.observations is None:
        raise ValueError("check_bidirectional needs an accepted Verification")
    gate = _chi2_quantile_cached(cfg.bidirectional_probability)
    # The backward direction is a check, not the edge: its noise level enters S through its own
    # chi^2 / dof below, so its inlier RMS is not gated by max_rms_px (a backward RMS just above it
    # rejected correct edges whose two directions agreed); its inliers must still reach min_inliers.
    vb = verify_pair(
        v.query,
        v.match,
        feats_q,
        feats_m,
        K,
        T_body_cam0,
        dataclasses.replace(cfg, max_rms_px=float("inf")),
        baseline_m,
    )
    if not vb.accepted:
        if vb.code == "no_points":
            return Bidirectional(True, skipped=True, gate=gate)
        return Bidirectional(
            False, f"backward verification failed: {vb.reason}", gate=gate, backward_inliers=vb.inliers
        )
    X = vb.T_bm_bq  # T_bq_bm
    T_f, T_b = v.T_bm_bq, invert_se3(X)
    D = invert_se3(T_f) @ T_b
    delta = se3_log(D)
    base = dict(
        rot_deg=float(np.degrees(np.linalg.norm(delta[:3]))),
        trans_m=float(np.linalg.norm(D[:3, 3])),
        gate=gate,
        backward_inliers=vb.inliers,
    )
    back = [_swap_roles(o) for o in vb.observations]
    try:
        G_f, keys_f, chi2_f, dof_f = pose_sensitivity(K, T_f, T_body_cam0, list(v.observations), baseline_m)
        G_b, keys_b, chi2_b, dof_b = pose_sensitivity(K, X, T_body_cam0, list(vb.observations), baseline_m)
        # vb's tangent and noise order are q -> m: T_bm_bq = X^-1 Exp(-Ad_X eps), noise (q, m) -> (m, q).
        G_b = -(_adjoint(X) @ G_b)[:, :, [3, 4, 5, 0, 1, 2]]
        S = difference_covariance(G_f, keys_f, G_b, keys_b[:, ::-1], feats_m.octaves, feats_q.octaves, cfg)
        # The noise level the residuals show (a-posteriori variance factor of both refinements), not the
        # pixel_sigma_px model alone: that one is a conservative bound (the edge covariance never shrinks
        # below it), which would make the test blind on clean images.
        S *= (chi2_f + chi2_b) / max(1, dof_f + dof_b)
        d2 = float(delta @ np.linalg.solve(S, delta))
    except np.linalg.LinAlgError:
        return Bidirectional(False, "degenerate inlier geometry (singular difference covariance)", **base)
    base["d2"] = d2
    if d2 > gate and (
        base["rot_deg"] > cfg.bidirectional_min_rot_deg or base["trans_m"] > cfg.bidirectional_min_trans_m
    ):
        return Bidirectional(
            False,
            f"forward and backward verification disagree by {base['rot_deg']:.2f} deg / "
            f"{100 * base['trans_m']:.1f} cm: Mahalanobis^2 {d2:.1f} > {gate:.1f}",
            **base,
        )
    try:
        observations = _merge(list(v.observations), back)
        T_bm_bq = refine_weighted(K, T_f @ se3_exp(0.5 * delta), T_body_cam0, observations)
        cov, _ = pose_covariance(K, T_bm_bq, T_body_cam0, observations, cfg.covariance_scale)
    except np.linalg.LinAlgError:
        return Bidirectional(False, "degenerate inlier geometry (singular covariance)", **base)
    if not (np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)):
        return Bidirectional(False, "degenerate inlier geometry (covariance not positive)", **base)
    return Bidirectional(True, T_bm_bq=T_bm_bq, covariance=cov, **base)
