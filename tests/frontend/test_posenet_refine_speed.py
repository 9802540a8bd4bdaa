"""The vectorized epipolar refinement (frontend/posenet.py: one product per Gauss-Newton step for residuals,
Sampson lines and Jacobians, and one for the normal equations; fewer torch calls for the SO(3) algebra and a
Cholesky solve) against the implementation it replaced, kept verbatim in _posenet_reference.py: the same
refined motions on fixed inputs (float64, noisy flow, weights, a batch, every stride) to 1e-9, the same
gradients, and the helpers against torch_lie."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.frontend import posenet as PN
from islam_gtsam.frontend.torch_lie import hat, so3_exp, so3_log
from tests.frontend import _posenet_reference as REF
from tests.frontend.test_posenet import _exact_pair


def _batch(seed: int = 0, noise_px: float = 0.4):
    """Four noisy pairs (forward, backward, sideways, nearly pure rotation) with initial values ~1 deg and
    ~10 deg off, float64, and random positive per-pixel weights."""
    motions = [([0.05, -0.02, 0.9], [0.01, -0.02, 0.005]), ([-0.3, 0.05, -0.4], [-0.01, 0.015, 0.0])]
    motions += [([0.6, 0.02, 0.05], [0.0, 0.02, -0.01]), ([1e-3, 0.0, 1e-3], [0.02, -0.01, 0.01])]
    flows, intrs, om0, t0 = [], [], [], []
    rng = np.random.default_rng(seed)
    for i, (t_m, omega) in enumerate(motions):
        flow, intr = _exact_pair(seed + i, np.asarray(t_m), np.asarray(omega))
        g = torch.Generator().manual_seed(seed + i)
        flows.append(flow.double() + noise_px * torch.randn(flow.shape, generator=g, dtype=torch.float64))
        intrs.append(intr.double())
        om0.append(np.asarray(omega) + np.deg2rad(rng.uniform(-0.7, 0.7, 3)))
        t = np.asarray(t_m) / np.linalg.norm(t_m) + rng.uniform(-0.1, 0.1, 3)
        t0.append(t / np.linalg.norm(t))
    weights = 0.3 + torch.rand((len(motions), 1, *flows[0].shape[-2:]), generator=torch.Generator().manual_seed(9))
    return torch.cat(flows), torch.cat(intrs), torch.tensor(np.array(om0)), torch.tensor(np.array(t0)), weights.double()


@pytest.mark.parametrize(
    "stride, multi_start, weighted", [(1, True, False), (2, True, True), (2, False, False), (3, True, True)]
)
def test_refinement_equals_the_previous_implementation(stride, multi_start, weighted):
    flow, intr, om0, t0, weights = _batch()
    kw = dict(stride=stride, multi_start=multi_start, weights=weights if weighted else None)
    new = PN.epipolar_refine(flow, intr, om0, t0, 8, **kw)
    ref = REF.epipolar_refine(flow, intr, om0, t0, 8, **kw)
    assert torch.allclose(new[0], ref[0], rtol=0, atol=1e-9) and torch.allclose(new[1], ref[1], rtol=0, atol=1e-9)
    # one pair at a time (the online run's batch of one) gives the batch's numbers
    for b in range(flow.shape[0]):
        one = PN.epipolar_refine(
            flow[b : b + 1],
            intr[b : b + 1],
            om0[b : b + 1],
            t0[b : b + 1],
            8,
            stride=stride,
            multi_start=multi_start,
            weights=weights[b : b + 1] if weighted else None,
        )
        assert torch.allclose(one[0], new[0][b : b + 1], rtol=0, atol=1e-12)
        assert torch.allclose(one[1], new[1][b : b + 1], rtol=0, atol=1e-12)


def test_refinement_gradients_equal_the_previous_implementation():
    """d(refined pose)/d(initial value, weights): learning reaches the network through both."""
    flow, intr, om0, t0, weights = _batch(seed=3)
    grads = []
    for fn in (PN.epipolar_refine, REF.epipolar_refine):
        o = om0.clone().requires_grad_()
        t = t0.clone().requires_grad_()
        w = weights.clone().requires_grad_()
        om, tu = fn(flow, intr, o, t, 4, stride=2, weights=w)
        (om.square().sum() + (tu * torch.tensor([0.3, -0.2, 1.0], dtype=tu.dtype)).sum()).backward()
        grads.append((o.grad, t.grad, w.grad))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-7, atol=1e-10)


def test_small_so3_helpers_equal_torch_lie():
    rng = np.random.default_rng(0)
    omega = torch.tensor(np.concatenate([rng.normal(0, 0.5, (50, 3)), rng.normal(0, 1e-6, (10, 3)), np.zeros((1, 3))]))
    assert torch.equal(PN._hat(omega), hat(omega))
    assert torch.allclose(PN._exp(omega), so3_exp(omega), rtol=0, atol=1e-15)
    R = so3_exp(omega)
    assert torch.allclose(PN._log(R), so3_log(R), rtol=0, atol=1e-15)


def test_residual_maps_give_the_sampson_error_of_its_definition():
    """G = P @ maps against the direct formulas: e = x_b^T E x_a, lines x_a E^T and x_b E scaled by 1/f."""
    flow, intr, om0, t0, _ = _batch()
    x_a, x_b, P, inv_f = PN._points(flow, intr, 2)
    E = so3_exp(om0).transpose(1, 2) @ hat(t0)
    r, grad = PN._sampson_px(P, x_a, x_b, inv_f, E)
    r_ref, grad_ref = REF._sampson_px(P, x_a, x_b, inv_f, E)
    assert torch.allclose(r, r_ref, rtol=1e-12, atol=1e-12) and torch.allclose(grad, grad_ref, rtol=1e-12, atol=0)
