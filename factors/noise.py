"""Noise models of the PVGO factors (numpy + gtsam only).

A config weight w is an isotropic model with sigma = 1/w, so a factor's error is
0.5 * |w r|^2 and graph.error() = L / 2 with L = sum_type sum_k |w_type r_k|^2: the weight
multiplies the residual, as the authors' PyPose code does (`torch.cat([w1 * r_vo, ...])`).
A covariance C gives the Gaussian model with information C^-1 (whitened residual = chol(C^-1)^T r).
"""

from __future__ import annotations

import gtsam
import numpy as np

from factors.errors import IslamError

ROBUST_KINDS = ("none", "huber", "cauchy")


def isotropic(weight: float, dim: int) -> gtsam.noiseModel.Isotropic:
    """sigma = 1/weight on all `dim` components; weight must be finite and > 0."""
    if not np.isfinite(weight) or weight <= 0.0:
        raise IslamError(
            f"factor weight must be a positive finite number, got {weight!r}; zero weights drop the factor"
        )
    return gtsam.noiseModel.Isotropic.Sigma(dim, 1.0 / float(weight))


def pose_diagonal(w_rot: float, w_trans: float) -> gtsam.noiseModel.Base:
    """A 6-D Pose3 model [omega, v] with sigma 1/w_rot on the rotation rows and 1/w_trans on the
    translation rows; the isotropic model (the same object kind the paper's weights give) when equal."""
    for what, w in (("rotation", w_rot), ("translation", w_trans)):
        if not np.isfinite(w) or w <= 0.0:
            raise IslamError(f"pose {what} weight must be a positive finite number, got {w!r}")
    if float(w_rot) == float(w_trans):
        return isotropic(w_rot, 6)
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0 / w_rot] * 3 + [1.0 / w_trans] * 3))


def check_covariance(cov: np.ndarray, what: str) -> np.ndarray:
    """A symmetric positive-definite float64 copy of `cov`, or an IslamError naming `what`.

    Args:
        cov: [d, d] covariance.
        what: 'frame 12 factor vo' style label for the message.
    """
    cov = np.asarray(cov, dtype=np.float64)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1]:
        raise IslamError(f"{what}: covariance must be square, got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise IslamError(f"{what}: covariance has NaN or infinite entries; fix the measurement source")
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if np.max(np.abs(cov - cov.T)) > 1e-9 * scale:
        raise IslamError(f"{what}: covariance is not symmetric; pass (C + C^T) / 2")
    # Cholesky is the PD test; eigenvalues would be slower and no more informative.
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        eig = float(np.linalg.eigvalsh(cov).min())
        raise IslamError(f"{what}: covariance is not positive definite (smallest eigenvalue {eig:.3g})") from None
    return 0.5 * (cov + cov.T)


def gaussian(cov: np.ndarray, what: str) -> gtsam.noiseModel.Gaussian:
    """Full Gaussian model from a checked [d, d] covariance."""
    return gtsam.noiseModel.Gaussian.Covariance(check_covariance(cov, what))


def rotation_only_pose3(
    rot_noise_weight: float | None = None, rot_cov: np.ndarray | None = None, what: str = "imu_rot"
) -> gtsam.noiseModel.Base:
    """A 6-D Pose3 noise model that whitens the rotation block [omega] and zeroes the translation rows.

    With it a BetweenFactorPose3 computes exactly Log(dR^-1 R_k^-1 R_k+1) (the rotation block of the
    Pose3 log depends only on the rotations) and its translation rows are exactly zero: this is
    C_IMU^R without a custom callback. Give either an isotropic weight or a [3, 3] covariance.
    """
    if rot_cov is None:
        if rot_noise_weight is None or not np.isfinite(rot_noise_weight) or rot_noise_weight <= 0:
            raise IslamError(f"{what}: weight must be a positive finite number, got {rot_noise_weight!r}")
        w2 = float(rot_noise_weight) ** 2
        return gtsam.noiseModel.Diagonal.Precisions(np.array([w2, w2, w2, 0.0, 0.0, 0.0]))
    cov = check_covariance(rot_cov, what)
    if cov.shape != (3, 3):
        raise IslamError(f"{what}: rotation covariance must be 3x3, got {cov.shape}")
    sqrt_info = np.zeros((6, 6))
    # Upper-triangular R with R^T R = C^-1, as gtsam's Gaussian model stores it.
    sqrt_info[:3, :3] = np.linalg.cholesky(np.linalg.inv(cov)).T
    return gtsam.noiseModel.Gaussian.SqrtInformation(sqrt_info, False)


def robust(base: gtsam.noiseModel.Base, kind: str, k: float) -> gtsam.noiseModel.Base:
    """Wrap `base` in a Huber or Cauchy kernel with parameter k (whitened units); 'none' returns base."""
    if kind == "none":
        return base
    if not np.isfinite(k) or k <= 0:
        raise IslamError(f"robust kernel parameter must be positive, got {k!r}")
    m_est: gtsam.noiseModel.mEstimator.Base
    if kind == "huber":
        m_est = gtsam.noiseModel.mEstimator.Huber.Create(float(k))
    elif kind == "cauchy":
        m_est = gtsam.noiseModel.mEstimator.Cauchy.Create(float(k))
    else:
        raise IslamError(f"unknown robust kernel '{kind}'; choose one of {', '.join(ROBUST_KINDS)}")
    return gtsam.noiseModel.Robust.Create(m_est, base)


def sqrt_information(model: gtsam.noiseModel.Base, dim: int) -> np.ndarray:
    """The [dim, dim] matrix W with whitened = W @ r for a (non-robust) model."""
    return np.asarray(model.Whiten(np.eye(dim)), dtype=np.float64)
