"""SO(3) / SE(3) in numpy float64, batched over leading axes where noted.

Tangent order here follows gtsam: se(3) vectors are [omega, v] (rotation first).
Quaternions are unit and sign-normalized to a non-negative scalar part on output.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def hat(omega: np.ndarray) -> np.ndarray:
    """Skew matrix of omega. [..., 3] -> [..., 3, 3]."""
    omega = np.asarray(omega, dtype=np.float64)
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], -1),
            np.stack([z, zero, -x], -1),
            np.stack([-y, x, zero], -1),
        ],
        -2,
    )


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues' formula. omega [..., 3] (rad) -> R [..., 3, 3]."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = hat(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Inverse of so3_exp, stable near 0 and pi. R [..., 3, 3] -> omega [..., 3].

    Vectorized over the batch (the simulator's spline fit calls it on tens of thousands of
    rotations); each element takes the same branch _so3_log_single would take.
    """
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    cos_theta = np.clip((np.trace(flat, axis1=1, axis2=2) - 1.0) * 0.5, -1.0, 1.0)
    vee = np.stack(
        [flat[:, 2, 1] - flat[:, 1, 2], flat[:, 0, 2] - flat[:, 2, 0], flat[:, 1, 0] - flat[:, 0, 1]], axis=-1
    )
    # atan2 keeps theta accurate at both ends, where arccos loses half the digits
    theta = np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), cos_theta)
    near_zero = cos_theta > 1.0 - 1e-10
    near_pi = ~near_zero & (theta >= np.pi - 1e-4)
    scale = np.full_like(theta, 0.5)  # first order near identity
    regular = ~near_zero & ~near_pi
    scale[regular] = theta[regular] / (2.0 * np.sin(theta[regular]))
    out = scale[:, None] * vee
    for i in np.flatnonzero(near_pi):  # rare: the axis comes from the symmetric part
        out[i] = _so3_log_single(flat[i])
    return out.reshape(R.shape[:-2] + (3,))


def _so3_log_single(R: np.ndarray) -> np.ndarray:
    """Reference for one rotation; so3_log uses it only near pi."""
    cos_theta = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if cos_theta > 1.0 - 1e-10:
        return 0.5 * vee  # first order near identity
    theta = np.arctan2(0.5 * np.linalg.norm(vee), cos_theta)
    if theta < np.pi - 1e-4:
        return theta / (2.0 * np.sin(theta)) * vee
    # Near pi: axis from the symmetric part, sign from the skew part.
    B = 0.5 * (R + R.T) - cos_theta * np.eye(3)
    axis = B[np.argmax(np.diag(B))]
    axis = axis / max(np.linalg.norm(axis), _EPS)
    if axis @ vee < 0:
        axis = -axis
    return theta * axis


def _so3_left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(omega)
    K = hat(omega)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * (K @ K)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of an se(3) vector in gtsam order [omega, v]. [6] -> T [4, 4]."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[:3])
    T[:3, 3] = _so3_left_jacobian(xi[:3]) @ xi[3:]
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Logarithm of T [4, 4] as an se(3) vector in gtsam order [omega, v]."""
    T = np.asarray(T, dtype=np.float64)
    omega = _so3_log_single(T[:3, :3])
    v = np.linalg.solve(_so3_left_jacobian(omega), T[:3, 3])
    return np.concatenate([omega, v])


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous matrices from R [..., 3, 3] and t [..., 3] -> [..., 4, 4]."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def compose_chain(M0: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Chain relative motions: out[0] = M0, out[k+1] = out[k] @ deltas[k].

    M0 [d, d], deltas [K, d, d] -> [K + 1, d, d]; serves poses (d = 4) and rotations (d = 3).
    """
    deltas = np.asarray(deltas, dtype=np.float64)
    out = np.empty((deltas.shape[0] + 1,) + np.shape(M0))
    out[0] = M0
    for k in range(deltas.shape[0]):
        out[k + 1] = out[k] @ deltas[k]
    return out


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms T [..., 4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_se3(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def quat_wxyz_to_rotmat(quat_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) [..., 4] (w, x, y, z) -> R [..., 3, 3]; normalizes the input."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_xyzw_to_rotmat(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) [..., 4] (x, y, z, w) -> R [..., 3, 3]."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return quat_wxyz_to_rotmat(np.concatenate([q[..., 3:], q[..., :3]], -1))


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """R [..., 3, 3] -> unit quaternion(s) [..., 4] (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
        q /= np.linalg.norm(q)
        out[i] = -q if q[0] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """R [..., 3, 3] -> unit quaternion(s) [..., 4] (x, y, z, w) with w >= 0."""
    q = rotmat_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)
