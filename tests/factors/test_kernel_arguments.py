"""factors/kernels.py: a kernel given the bias Jacobians refuses to run without the bias delta."""

from __future__ import annotations

import numpy as np
import pytest

from factors import kernels


def _batch(m: int = 2):
    rng = np.random.default_rng(0)
    R = kernels.so3_exp(rng.normal(scale=0.1, size=(m, 3)))
    vec = rng.normal(size=(m, 3))
    return R, vec, rng.normal(scale=0.01, size=(m, 9, 6))


def test_bias_jacobians_without_db_is_one_clear_error():
    R, vec, bias_jac = _batch()
    dt, g = np.full(2, 0.05), np.array([0.0, 0.0, -9.81])
    calls = {
        "imu_rot": lambda: kernels.imu_rot(R, R, R, bias_jac=bias_jac),
        "tv": lambda: kernels.tv(R, vec, R, vec, vec, dt, vec, g, bias_jac=bias_jac),
        "dv": lambda: kernels.dv(R, vec, vec, dt, vec, g, bias_jac=bias_jac),
    }
    for name, call in calls.items():
        with pytest.raises(ValueError, match="bias_jac given without db"):
            call()
            pytest.fail(f"kernels.{name} ran without db")


def test_zero_db_is_the_kernel_without_bias():
    """db = 0 with bias Jacobians gives the residual of the kernel without them (J @ 0 = 0)."""
    R, vec, bias_jac = _batch()
    R2 = R @ kernels.so3_exp(np.full((2, 3), 0.02))
    zero = np.zeros((2, 6))
    np.testing.assert_allclose(
        kernels.imu_rot(R, R2, R, bias_jac=bias_jac, db=zero), kernels.imu_rot(R, R2, R), atol=1e-12
    )
