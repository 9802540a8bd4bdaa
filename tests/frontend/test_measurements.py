"""The measurement seam (islam_gtsam/frontend/measurements.py): one sanitize rule, one to_problem."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.measurements import INVALID_SIGMA, Measurements
from islam_gtsam.geometry.lie import compose_chain, make_se3, so3_exp
from islam_gtsam.learning.measurements import ProblemExtras, to_problem


def _meas(K: int = 5, torch_fields: bool = False, seed: int = 0) -> Measurements:
    rng = np.random.default_rng(seed)
    T = np.stack([make_se3(so3_exp(0.1 * rng.normal(size=3)), rng.normal(size=3)) for _ in range(K)])
    dR = np.stack([so3_exp(0.05 * rng.normal(size=3)) for _ in range(K)])
    dp, dv = rng.normal(size=(K, 3)), rng.normal(size=(K, 3))
    cov = np.tile(np.eye(9) * 1e-4, (K, 1, 1))
    if torch_fields:
        T, dR, dp, dv = (torch.tensor(x, requires_grad=True) for x in (T, dR, dp, dv))
    return Measurements(np.full(K, 0.05), T, np.ones(K, bool), dR, dp, dv, np.ones(K, bool), cov)


def test_flagged_and_non_finite_pairs_get_neutral_numbers():
    m = _meas()
    m.vo_valid[1] = False
    m.imu_valid[2] = False
    m.dp[3, 0] = np.nan  # not flagged by the front-end, but not finite: flagged here
    s = m.sanitize()
    assert s.vo_valid.tolist() == [True, False, True, True, True]
    assert s.imu_valid.tolist() == [True, True, False, False, True]
    np.testing.assert_array_equal(s.T_vo[1], np.eye(4))
    for k in (2, 3):
        np.testing.assert_array_equal(s.dR[k], np.eye(3))
        assert not s.dp[k].any() and not s.dv[k].any()
        np.testing.assert_array_equal(s.cov_imu[k], np.eye(9) * INVALID_SIGMA**2)
    keep = [0, 4]
    np.testing.assert_array_equal(s.dR[keep], m.dR[keep])
    np.testing.assert_array_equal(s.T_vo[[0, 2, 3, 4]], m.T_vo[[0, 2, 3, 4]])
    again = s.sanitize()  # idempotent
    for f in ("T_vo", "dR", "dp", "dv", "cov_imu"):
        np.testing.assert_array_equal(getattr(again, f), getattr(s, f))


def test_a_flagged_pair_feeds_no_gradient_and_the_others_keep_theirs():
    m = _meas(torch_fields=True)
    m.imu_valid[2] = False
    m.vo_valid[0] = False
    s = m.sanitize()
    (s.dR.sum() + s.dp.sum() + s.dv.sum() + s.T_vo.sum()).backward()
    for x in (m.dR, m.dp, m.dv):
        assert not x.grad[2].any() and x.grad[[0, 1, 3, 4]].ne(0).any(dim=-1).all()
    assert not m.T_vo.grad[0].any() and m.T_vo.grad[1:].ne(0).any()


def test_to_problem_is_the_sanitized_float64_problem():
    m = _meas()
    m.imu_valid[1] = False
    T0 = make_se3(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    extras = ProblemExtras(T0, np.array([0.5, 0.0, 0.0]))
    p = to_problem(m, extras)
    s = m.sanitize()
    np.testing.assert_array_equal(p.dR_imu, s.dR)
    np.testing.assert_array_equal(p.cov_imu, s.cov_imu)
    np.testing.assert_allclose(p.R_world_body_dr, compose_chain(T0[:3, :3], s.dR))
    assert p.vo_valid.dtype == bool and p.num_frames == 6
    assert to_problem(m, extras, use_covariances=False).cov_imu is None
    # torch measurements give the same problem as their numpy values
    mt = Measurements(
        m.dt_s,
        *(torch.as_tensor(getattr(m, f)) for f in ("T_vo",)),
        m.vo_valid,
        *(torch.as_tensor(getattr(m, f)) for f in ("dR", "dp", "dv")),
        m.imu_valid,
        torch.as_tensor(m.cov_imu),
    )
    pt = to_problem(mt, extras)
    for f in ("T_vo", "dR_imu", "dp_imu", "dv_imu", "cov_imu", "R_world_body_dr"):
        np.testing.assert_array_equal(getattr(pt, f), getattr(p, f))


def test_shapes_are_checked():
    m = _meas()
    with pytest.raises(ValueError, match="dR"):
        Measurements(m.dt_s, m.T_vo, m.vo_valid, m.dR[:-1], m.dp, m.dv)
    with pytest.raises(ValueError, match="imu_valid"):
        Measurements(m.dt_s, m.T_vo, m.vo_valid, m.dR, m.dp, m.dv, np.ones(2, bool))


def test_the_measurement_module_does_not_import_gtsam():
    code = (
        "import sys, islam_gtsam.frontend.measurements, islam_gtsam.frontend.cached; "
        "sys.exit(1 if 'gtsam' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
