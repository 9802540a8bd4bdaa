"""The vectorized preintegration (cumulative sums, a log-depth scan of the orientations, the covariance as a sum
of per-segment noise maps) against the per-segment loop it replaced (kept verbatim in
_preintegration_reference.py) on the real EuRoC V1_02 IMU, both schemes, with per-sample PSDs, biases and
integration covariance; one camera interval at a time (the online run) against the batch; gradients. The
comparison with gtsam's PreintegratedImuMeasurements stays in test_preintegration.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.frontend import preintegration as PI
from tests.frontend import _preintegration_reference as REF
from tests.frontend.test_preintegration import _euroc_v102


def _both(monkeypatch, *args, **kw):
    new = PI.preintegrate(*args, **kw)
    with monkeypatch.context() as m:
        m.setattr(PI, "_integrate", REF._integrate)
        ref = PI.preintegrate(*args, **kw)
    return new, ref


def _close(a, b, rel):
    """|a - b| <= rel x the largest |b| of each interval (entries of one quantity share one scale)."""
    scale = b.abs().flatten(1).amax(1).clamp_min(1e-300).reshape(-1, *([1] * (b.ndim - 1)))
    return bool(((a - b).abs() <= rel * scale).all())


@pytest.mark.parametrize("scheme", ["euler", "midpoint"])
def test_vectorized_preintegration_equals_the_loop_on_real_euroc(real_data, monkeypatch, scheme):
    t_ns, gyro, acc, gt = _euroc_v102(real_data)
    n = 4000  # 20 s at 200 Hz
    t_ns, gyro, acc = t_ns[:n], torch.tensor(gyro[:n]), torch.tensor(acc[:n])
    t_cam = np.arange(t_ns[0] + 3_000_000, t_ns[-1] - 10**8, 50_000_000, dtype=np.int64)
    rng = np.random.default_rng(0)
    gpsd = torch.tensor(1.6968e-4**2 * np.exp(rng.uniform(-1, 1, (n, 3))))
    apsd = torch.tensor(2.0e-3**2 * np.exp(rng.uniform(-1, 1, (n, 3))))
    kw = dict(scheme=scheme, max_gap_s=0.5, integration_var=1e-8)
    new, ref = _both(monkeypatch, t_ns, gyro, acc, t_cam, gt[0, 11:14], gt[0, 14:17], gpsd, apsd, **kw)
    assert new.dR.shape == ref.dR.shape == (len(t_cam) - 1, 3, 3)
    assert torch.allclose(new.dR, ref.dR, rtol=0, atol=1e-14)
    assert _close(new.dp, ref.dp, 1e-12) and _close(new.dv, ref.dv, 1e-12)
    assert _close(new.cov, ref.cov, 1e-10)
    assert _close(new.bias_jac, ref.bias_jac, 1e-12)
    assert torch.equal(new.valid, ref.valid)


def test_one_interval_at_a_time_equals_the_batch(real_data):
    """The online run preintegrates each camera interval alone (online.imu_pair): the same numbers."""
    t_ns, gyro, acc, _ = _euroc_v102(real_data)
    t_ns, gyro, acc = t_ns[:800], torch.tensor(gyro[:800]), torch.tensor(acc[:800])
    t_cam = np.arange(t_ns[0] + 7_000_000, t_ns[-1] - 10**8, 50_000_000, dtype=np.int64)
    batch = PI.preintegrate(t_ns, gyro, acc, t_cam, None, None, 1e-7, 4e-6, max_gap_s=0.5)
    for k in range(len(t_cam) - 1):
        one = PI.preintegrate(t_ns, gyro, acc, t_cam[k : k + 2], None, None, 1e-7, 4e-6, max_gap_s=0.5)
        for f in ("dR", "dp", "dv", "cov", "bias_jac"):
            a, b = getattr(one, f), getattr(batch, f)[k : k + 1]
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-18), f


def test_gradients_equal_the_loop(real_data, monkeypatch):
    """Learning differentiates the deltas and covariances in the denoiser's corrections and PSDs, the
    covariance and bias Jacobians with respect to the gyro included (finite on padding since
    torch_lie's series branches take a safe angle; tests/frontend/test_torch_lie.py)."""
    t_ns, gyro, acc, _ = _euroc_v102(real_data)
    t_ns = t_ns[:120]
    t_cam = t_ns[[3, 40, 77, 110]] + 1_000_000
    grads = []
    for integrate in (PI._integrate, REF._integrate):
        g = torch.tensor(gyro[:120]).requires_grad_()
        a = torch.tensor(acc[:120]).requires_grad_()
        q = torch.full((120, 3), 1e-7, dtype=torch.float64).requires_grad_()
        with monkeypatch.context() as m:
            m.setattr(PI, "_integrate", integrate)
            pre = PI.preintegrate(t_ns, g, a, t_cam, None, None, q, 4e-6, scheme="midpoint", max_gap_s=0.5)
        motion = pre.dp.sum() + pre.dv.square().sum() + pre.dR.sum()
        d_g, d_a = torch.autograd.grad(motion, (g, a), retain_graph=True)
        d_q, d_a_cov, d_g_cov = torch.autograd.grad(1e6 * pre.cov.sum() + pre.bias_jac.sum(), (q, a, g))
        grads.append((d_g, d_a, d_q, d_a_cov, d_g_cov))
    for x, y in zip(*grads):
        assert torch.isfinite(y).all() and _close(x[None], y[None], 1e-9)
