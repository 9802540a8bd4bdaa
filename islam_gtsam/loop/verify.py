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

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp
from islam_gtsam.loop.features import FrameFeatures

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


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float, max_hamming: int) -> np.ndarray:
    """Ratio-test matches of query [N, 32] to train [M, 32] descriptors -> [P, 2] (query index, train index)."""
    if query.shape[0] == 0 or train.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    used: dict[int, tuple[int, float]] = {}
    for best, second in (m for m in matcher.knnMatch(query, train, k=2) if len(m) == 2):
        if best.distance <= max_hamming and best.distance < ratio * second.distance:
            # One query feature per train feature: keep the closer one (ambiguous repeats drop out).
            prev = used.get(best.trainIdx)
            if prev is None or best.distance < prev[1]:
                used[best.trainIdx] = (best.queryIdx, best.distance)
    pairs = [(q, t) for t, (q, _) in used.items()]
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)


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


def point_covariances(K: np.ndarray, points_cm: np.ndarray, octaves_m: np.ndarray, baseline_m: float | None,
                      pixel_sigma_px: float, disparity_sigma_px: float) -> np.ndarray:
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
        dX_dd = -points_cm * (z / (K[0, 0] * baseline_m))[:, None]     # -X / d with d = fx b / z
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


def _stacked_residuals(K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray,
                       observations: list[_Observations]) -> np.ndarray:
    T_cq_cm = camera_relative_pose(T_bm_bq, T_body_cam0)
    T_cm_cq = invert_se3(T_cq_cm)
    return np.concatenate([project(K, T_cq_cm if o.forward else T_cm_cq, o.points) - o.uv for o in observations])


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
    with C = T_body_cam0, T = T_bm_bq (tests/loop/test_verify.py checks them against central differences)."""
    C_inv = invert_se3(T_body_cam0)
    T_inv = invert_se3(T_bm_bq)
    R_Ct = C_inv[:3, :3]
    rs, Js = [], []
    eye = np.eye(3)
    for o in observations:
        X = o.points
        if o.forward:
            A = T_inv @ T_body_cam0
            y = X @ A[:3, :3].T + A[:3, 3]
            d = np.concatenate([_skew(y), np.broadcast_to(-eye, y.shape[:1] + (3, 3))], axis=2)
            dp = R_Ct @ d
            B = C_inv @ A
        else:
            z = X @ T_body_cam0[:3, :3].T + T_body_cam0[:3, 3]
            d = np.concatenate([-_skew(z), np.broadcast_to(eye, z.shape[:1] + (3, 3))], axis=2)
            dp = (R_Ct @ T_bm_bq[:3, :3]) @ d
            B = C_inv @ T_bm_bq @ T_body_cam0
        p = X @ B[:3, :3].T + B[:3, 3]
        uv, J = _project_with_jacobian(K, p, dp)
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
        J[:, :, a] = (_stacked_residuals(K, T_bm_bq @ plus, T_body_cam0, observations)
                      - _stacked_residuals(K, T_bm_bq @ minus, T_body_cam0, observations)) / (2 * _STEP)
    return r, J


def refine_weighted(K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations: list[_Observations],
                    iterations: int = 5) -> np.ndarray:
    """Gauss-Newton on T_bm_bq over all observations, each residual weighted by its inverse covariance."""
    W = np.linalg.inv(np.concatenate([o.cov for o in observations]))
    for _ in range(iterations):
        r, J = _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations)
        H = np.einsum("nia,nij,njb->ab", J, W, J)
        g = np.einsum("nia,nij,nj->a", J, W, r)
        delta = -np.linalg.solve(H, g)
        T_bm_bq = T_bm_bq @ se3_exp(delta)
        if np.linalg.norm(delta) < 1e-9:  # converged (PnP already refined it; typically 2 steps)
            break
    return T_bm_bq


def pose_covariance(K: np.ndarray, T_bm_bq: np.ndarray, T_body_cam0: np.ndarray, observations: list[_Observations],
                    scale: float) -> tuple[np.ndarray, float]:
    """Covariance [6, 6] (gtsam order, right perturbation of T_bm_bq) and the variance factor used.

    Sigma = f (J^T W J)^-1 with W the inverse predicted covariance of each residual and the
    a-posteriori variance factor f = max(1, chi^2 / (2n - 6)): residuals larger than predicted
    inflate the covariance, smaller ones never shrink it.
    """
    W = np.linalg.inv(np.concatenate([o.cov for o in observations]))
    r, J = _residuals_and_jacobian(K, T_bm_bq, T_body_cam0, observations)
    info = np.einsum("nia,nij,njb->ab", J, W, J)
    chi2 = float(np.einsum("ni,nij,nj->", r, W, r))
    factor = max(1.0, chi2 / max(1, 2 * r.shape[0] - 6))
    cov = factor * float(scale) * np.linalg.inv(info)
    return 0.5 * (cov + cov.T), factor


def _residual_covariances(K: np.ndarray, T_cq_cm: np.ndarray, points_cm: np.ndarray, octaves_m: np.ndarray,
                          octaves_q: np.ndarray, baseline_m: float | None, cfg: LoopConfig) -> np.ndarray:
    """Predicted covariance [n, 2, 2] of each query reprojection residual: the query keypoint's own
    noise plus the match point's covariance pushed through the projection."""
    cov_X = point_covariances(K, points_cm, octaves_m, baseline_m, cfg.pixel_sigma_px, cfg.disparity_sigma_px)
    J_X = _projection_jacobian_wrt_point(K, T_cq_cm, points_cm)
    sig_q = cfg.pixel_sigma_px * 1.2 ** octaves_q.astype(np.float64)
    return J_X @ cov_X @ np.swapaxes(J_X, 1, 2) + sig_q[:, None, None] ** 2 * np.eye(2)


def _two_view_observations(K: np.ndarray, T_cq_cm: np.ndarray, feats_m: FrameFeatures, feats_q: FrameFeatures,
                           idx_m: np.ndarray, idx_q: np.ndarray, baseline_m: float | None,
                           cfg: LoopConfig) -> list[_Observations]:
    """The PnP inliers (match points in the query image) and, where the query keypoint has a stereo
    point too, that point in the match image: both frames' stereo errors then average out."""
    X_m = feats_m.points_cam0[idx_m]
    obs = [_Observations(X_m, feats_q.keypoints_px[idx_q],
                         _residual_covariances(K, T_cq_cm, X_m, feats_m.octaves[idx_m], feats_q.octaves[idx_q],
                                               baseline_m, cfg), True)]
    both = np.isfinite(feats_q.points_cam0[idx_q, 2])
    if both.any():
        jq, jm = idx_q[both], idx_m[both]
        X_q = feats_q.points_cam0[jq]
        T_cm_cq = invert_se3(T_cq_cm)
        uv_m = feats_m.keypoints_px[jm]
        cov = _residual_covariances(K, T_cm_cq, X_q, feats_q.octaves[jq], feats_m.octaves[jm], baseline_m, cfg)
        # Keep the backward residuals that agree with the PnP pose (a wrong query disparity would not).
        r = project(K, T_cm_cq, X_q) - uv_m
        chi2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(cov), r)
        keep = chi2 < CHI2_GATE_2DOF
        if keep.any():
            obs.append(_Observations(X_q[keep], uv_m[keep], cov[keep], False))
    return obs


def verify_pair(match: int, query: int, feats_m: FrameFeatures, feats_q: FrameFeatures, K: np.ndarray,
                T_body_cam0: np.ndarray, cfg: LoopConfig, baseline_m: float | None = None) -> Verification:
    """Verify that query frame q sees the 3-D points of match frame m; build the edge if it does.

    K [3, 3] intrinsics of the rectified left camera (shared by both frames), T_body_cam0 [4, 4];
    baseline_m (of the match frame's stereo pair) adds the disparity noise to the covariance.
    """
    if len(feats_q) == 0:
        return Verification(match, query, False, f"query frame has no features ({feats_q.reason})", code="no_features")
    depth = feats_m.has_depth
    if depth.sum() < cfg.min_inliers:
        why = feats_m.reason or "too few stereo points"
        return Verification(match, query, False, f"match frame has {int(depth.sum())} 3-D points ({why})",
                            code="no_points")
    idx_m = np.flatnonzero(depth)
    pairs = match_descriptors(feats_q.descriptors, feats_m.descriptors[idx_m], cfg.ratio_test, cfg.max_hamming)
    if pairs.shape[0] < cfg.min_inliers:
        return Verification(match, query, False, f"{pairs.shape[0]} descriptor matches < min_inliers",
                            pairs.shape[0], code="few_matches")
    points = feats_m.points_cam0[idx_m[pairs[:, 1]]]
    uv = feats_q.keypoints_px[pairs[:, 0]]
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        points.astype(np.float64), uv.astype(np.float64), K, None, iterationsCount=int(cfg.pnp_iterations),
        reprojectionError=float(cfg.pnp_threshold_px), confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        return Verification(match, query, False, "PnP RANSAC found no pose", pairs.shape[0], code="pnp_failed")
    inliers = inl.ravel()
    # Refine on the inliers, re-select inliers at the refined pose, refine once more.
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(points[inliers], uv[inliers], K, None, rvec, tvec)
        err = np.linalg.norm(project(K, _pose_from_rt(rvec, tvec), points) - uv, axis=1)
        inliers = np.flatnonzero(err < cfg.pnp_threshold_px)
        if inliers.size < 6:
            break
    n_in = int(inliers.size)
    T_cq_cm = _pose_from_rt(rvec, tvec)
    err = np.linalg.norm(project(K, T_cq_cm, points[inliers]) - uv[inliers], axis=1) if n_in else np.zeros(0)
    rms = float(np.sqrt(np.mean(err**2))) if n_in else float("nan")
    base = dict(match=match, query=query, matches=int(pairs.shape[0]), inliers=n_in, rms_px=rms)
    if n_in < cfg.min_inliers:
        return Verification(accepted=False, reason=f"{n_in} PnP inliers < min_inliers={cfg.min_inliers}",
                            code="few_inliers", **base)
    if n_in < cfg.min_inlier_ratio * pairs.shape[0]:
        return Verification(accepted=False, reason=f"inlier ratio {n_in / pairs.shape[0]:.2f} < "
                                                   f"min_inlier_ratio={cfg.min_inlier_ratio}", code="low_inlier_ratio", **base)
    if not rms <= cfg.max_rms_px:
        return Verification(accepted=False, reason=f"inlier RMS {rms:.2f} px > max_rms_px={cfg.max_rms_px}",
                            code="high_rms", **base)
    T_bm_bq = body_relative_pose(T_cq_cm, T_body_cam0)
    if cfg.max_translation_m > 0 and np.linalg.norm(T_bm_bq[:3, 3]) > cfg.max_translation_m:
        return Verification(accepted=False, reason=f"translation {np.linalg.norm(T_bm_bq[:3, 3]):.2f} m > "
                                                   f"max_translation_m={cfg.max_translation_m}", code="translation", **base)
    if (cfg.max_translation_baselines > 0 and baseline_m is not None and baseline_m > 0
            and np.linalg.norm(T_bm_bq[:3, 3]) > cfg.max_translation_baselines * baseline_m):
        return Verification(accepted=False, reason=f"translation {np.linalg.norm(T_bm_bq[:3, 3]):.2f} m > "
                                                   f"max_translation_baselines={cfg.max_translation_baselines:g} x "
                                                   f"{baseline_m:.3f} m", code="translation", **base)
    try:
        observations = _two_view_observations(K, T_cq_cm, feats_m, feats_q, idx_m[pairs[inliers, 1]],
                                              pairs[inliers, 0], baseline_m, cfg)
        T_bm_bq = refine_weighted(K, T_bm_bq, T_body_cam0, observations)
        cov, _ = pose_covariance(K, T_bm_bq, T_body_cam0, observations, cfg.covariance_scale)
    except np.linalg.LinAlgError:
        return Verification(accepted=False, reason="degenerate inlier geometry (singular covariance)",
                            code="degenerate", **base)
    if not (np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)):
        return Verification(accepted=False, reason="degenerate inlier geometry (covariance not positive)",
                            code="degenerate", **base)
    return Verification(accepted=True, reason="", T_bm_bq=T_bm_bq, covariance=cov, **base)
