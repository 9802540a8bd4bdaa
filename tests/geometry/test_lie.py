"""geometry.lie: the batched SO(3) log against gtsam's Rot3.Logmap in every branch."""

import gtsam
import numpy as np

from islam_gtsam.geometry.lie import so3_exp, so3_log


def _rotations_in_every_branch(rng: np.random.Generator) -> np.ndarray:
    generic = rng.normal(size=(200, 3))
    tiny = rng.normal(size=(50, 3)) * 1e-9  # first-order branch
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    near_pi = axis * (np.pi - rng.uniform(0.0, 5e-5, (50, 1)))  # symmetric-part branch
    return so3_exp(np.concatenate([generic, tiny, near_pi]))


def test_batched_log_equals_gtsam_logmap() -> None:
    R = _rotations_in_every_branch(np.random.default_rng(0))
    omega = so3_log(R)
    expected = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(r)) for r in R])
    # near pi the sign of the axis is ambiguous to within the skew part's rounding: compare rotations there
    np.testing.assert_allclose(omega[:250], expected[:250], atol=1e-9)
    np.testing.assert_allclose(so3_exp(omega[250:]), R[250:], atol=1e-9)
    assert np.all(np.linalg.norm(omega[250:], axis=1) > np.pi - 1e-4)


def test_log_keeps_batch_shape() -> None:
    R = so3_exp(np.random.default_rng(1).normal(size=(4, 5, 3)))
    assert so3_log(R).shape == (4, 5, 3)
    assert so3_log(np.eye(3)).shape == (3,)
