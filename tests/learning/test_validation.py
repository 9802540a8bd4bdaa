"""Per frame pair: U's share (pair_costs), the held-out portion (validation in U), the per-pair clip."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from islam_gtsam.backend import solve
from islam_gtsam.config import BackendConfig, LearningConfig
from islam_gtsam.frontend.measurements import MeasurementGradient
from islam_gtsam.learning.one_step import (
    clip_pair_gradients,
    hold_out,
    measurement_gradient,
    pair_costs,
    top_pair_share,
    validation_pairs,
)
from islam_gtsam.paths import data_root

needs_gt = pytest.mark.skipif(
    not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file(),
    reason="real EuRoC ground truth absent (set ISLAM_DATA)",
)


@needs_gt
@pytest.mark.parametrize(
    "cfg",
    [BackendConfig(), BackendConfig(use_covariances=True), BackendConfig(imu_bias="estimate")],
    ids=["weights", "covariances", "bias_states"],
)
def test_pair_costs_add_up_to_U_without_loops_and_priors(cfg):
    from islam_gtsam.testing.problems import make_synthetic_problem

    synth = make_synthetic_problem("euroc", 120, num_loops=3, seed=5)
    res = solve(synth.problem, cfg)
    _, parts = measurement_gradient(synth.problem, res, cfg)
    costs = pair_costs(synth.problem, res, cfg)
    assert costs.shape == (synth.problem.num_frames - 1,) and np.all(costs >= 0)
    assert costs.sum() == pytest.approx(parts["U"] - parts.get("loop", 0.0) - parts.get("prior", 0.0), rel=1e-9)
    # and per pair: the VO share of pair k is its VO factor alone (the residual of that one edge)
    assert parts["vo"] <= costs.sum() * (1 + 1e-12)


def test_validation_pairs_are_blocks_spread_over_the_sequence():
    held = validation_pairs(100, 0.25, 10)
    assert held.sum() == 20 and held[30:40].all() and held[70:80].all() and not held[:30].any()
    half = validation_pairs(100, 0.5, 10)
    assert half.sum() == 50 and half[10:20].all() and not half[:10].any()
    assert not validation_pairs(100, 0.0, 10).any()
    assert not validation_pairs(15, 0.25, 10).any()  # fewer than two blocks: nothing held out
    ragged = validation_pairs(95, 0.25, 10)
    assert ragged.sum() == 20 and ragged.size == 95


def _grad(K: int, rng) -> MeasurementGradient:
    return MeasurementGradient(
        rng.normal(size=(K, 6)), rng.normal(size=(K, 3)), rng.normal(size=(K, 3)), rng.normal(size=(K, 3))
    )


def test_hold_out_zeroes_exactly_the_held_rows():
    rng = np.random.default_rng(0)
    g = _grad(40, rng)
    ref = _grad(40, np.random.default_rng(0))
    held = validation_pairs(40, 0.25, 10)
    hold_out(g, held)
    for a, b in ((g.xi_vo, ref.xi_vo), (g.w_rot, ref.w_rot), (g.dp, ref.dp), (g.dv, ref.dv)):
        assert np.all(a[held] == 0) and np.array_equal(a[~held], b[~held])


def test_clip_caps_each_pair_at_a_multiple_of_the_median_and_keeps_directions():
    rng = np.random.default_rng(1)
    g = _grad(50, rng)
    g.xi_vo[7] *= 100.0
    g.dv[3] *= 100.0
    ref = _grad(50, np.random.default_rng(1))
    ref.xi_vo[7] *= 100.0
    ref.dv[3] *= 100.0
    vo_norm = np.linalg.norm(ref.xi_vo, axis=1)
    imu_norm = np.sqrt(sum(np.square(a).sum(-1) for a in (ref.w_rot, ref.dp, ref.dv)))
    g, info = clip_pair_gradients(g, 3.0)
    assert np.linalg.norm(g.xi_vo[7]) == pytest.approx(3.0 * np.median(vo_norm))
    np.testing.assert_allclose(g.xi_vo[7] / np.linalg.norm(g.xi_vo[7]), ref.xi_vo[7] / vo_norm[7])
    imu3 = np.sqrt(sum(np.square(a[3]).sum() for a in (g.w_rot, g.dp, g.dv)))
    assert imu3 == pytest.approx(3.0 * np.median(imu_norm))
    small = vo_norm <= 3.0 * np.median(vo_norm)
    np.testing.assert_array_equal(g.xi_vo[small], ref.xi_vo[small])
    assert 0 < info["vo"] < 0.2 and 0 < info["imu"] < 0.2
    # factor 0: untouched
    h = _grad(50, np.random.default_rng(1))
    clip_pair_gradients(h, 0.0)
    np.testing.assert_array_equal(h.xi_vo, _grad(50, np.random.default_rng(1)).xi_vo)


def test_top_pair_share_tells_a_few_dominating_pairs_from_even_ones():
    K = 100
    even = MeasurementGradient(np.ones((K, 6)), np.ones((K, 3)), np.ones((K, 3)), np.ones((K, 3)))
    assert top_pair_share(even) == pytest.approx(0.05)
    even.xi_vo[4] *= 1000.0
    assert top_pair_share(even) > 0.99


def test_validation_fraction_is_a_checked_config_field():
    from islam_gtsam.config import load_config
    from islam_gtsam.errors import IslamError

    cfg = load_config(None, {"learning.validation_fraction": "0.25", "learning.pair_grad_clip": "3"})
    assert cfg.learning.validation_fraction == 0.25 and cfg.learning.pair_grad_clip == 3.0
    with pytest.raises(IslamError, match="validation_fraction"):
        load_config(None, {"learning.validation_fraction": "0.9"})


@needs_gt
def test_validation_in_U_never_lets_the_held_out_or_the_training_part_rise(tmp_path):
    """With a far too large rate, the safe step with held-out pairs accepts a step only where neither
    the held-out pairs' U* nor the training pairs' U* rises, and the held-out pairs feed no gradient."""
    from tests.learning._standin import make_trainer

    torch.set_num_threads(1)
    trainer = make_trainer(
        None, 6, schedule="both", lr_vo=0.5, lr_imu=0.5, safe_step=True, validation_fraction=0.25, validation_block=4
    )
    held = trainer.held_out(24)
    assert held.sum() == 4
    rows = trainer.run()
    assert all(r["U_val"] is not None for r in rows)
    for a, b in itertools.pairwise(rows):
        assert b["U_val"] <= a["U_val"] * (1 + 1e-9)
        assert b["U"] - b["U_val"] <= (a["U"] - a["U_val"]) * (1 + 1e-9)
        if a["step_fraction"] > 0:
            assert b["U_val"] == pytest.approx(a["U_val_after_step"], rel=1e-9)
    assert rows[-1]["U"] < rows[0]["U"]


@needs_gt
def test_held_out_pairs_do_not_reach_the_networks():
    """The pulled-back gradient with held-out pairs equals the one of a dU/dz whose held rows are 0."""
    from islam_gtsam.learning.measurements import to_problem
    from tests.learning._standin import make_trainer

    torch.set_num_threads(1)
    trainer = make_trainer(None, 1, schedule="both", validation_fraction=0.25, validation_block=4)
    problem = to_problem(trainer.frontend.forward(frozenset()), trainer.extras, True)
    result = solve(problem, trainer.backend_cfg)
    grad, _ = measurement_gradient(problem, result, trainer.backend_cfg)
    held = trainer.held_out(problem.num_frames - 1)

    def pulled(g):
        for opt in trainer.optimizers.values():
            opt.zero_grad(set_to_none=True)
        trainer._pull_back(problem, g, frozenset({"vo", "imu"}))
        return torch.cat([p.grad.reshape(-1).clone() for n in ("vo", "imu") for p in trainer.params[n]])

    manual = MeasurementGradient(*(a.copy() for a in (grad.xi_vo, grad.w_rot, grad.dp, grad.dv)))
    for a in (manual.xi_vo, manual.w_rot, manual.dp, manual.dv):
        a[held] = 0.0
    want = pulled(manual)
    info = trainer._shape_gradient(problem, result, grad)
    got = pulled(grad)
    torch.testing.assert_close(got, want)
    full = pulled(measurement_gradient(problem, result, trainer.backend_cfg)[0])
    assert not torch.allclose(full, want)
    assert info["U_val"] == pytest.approx(pair_costs(problem, result, trainer.backend_cfg)[held].sum())
    assert LearningConfig().validation_fraction == 0.0  # off by default


def test_confidence_subset_starts_at_the_unweighted_refinement_and_trains_only_the_head():
    from islam_gtsam.errors import IslamError
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.trainer import trainable_parameters

    torch.manual_seed(0)
    net = PoseNet(channels=(8, 8), hidden=16, refine_iterations=3, refine_stride=2)
    flow = torch.randn(2, 2, 12, 16) * 3.0
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 12), torch.linspace(-1, 1, 16), indexing="ij")
    intr = torch.stack([xx, yy])[None].expand(2, -1, -1, -1).contiguous()
    before = [t.detach().clone() for t in net(flow, intr)]
    params = trainable_parameters("vo", net, "confidence")
    assert net.weight_head is not None and net.config["weight_head"] is True
    assert {id(p) for p in params} == {id(p) for p in net.weight_head.parameters()}
    assert all(not p.requires_grad for n, p in net.named_parameters() if not n.startswith("weight_head"))
    after = net(flow, intr)
    for a, b in zip(after, before):
        torch.testing.assert_close(a.detach(), b, rtol=0, atol=1e-12)
    (after[0].square().sum() + after[1][:, 0].sum()).backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in params)  # reaches the head
    # the exported config rebuilds the head
    again = PoseNet(**{**net.config, "channels": tuple(net.config["channels"])})
    again.load_state_dict(net.state_dict())
    net.refine_iterations = 0
    with pytest.raises(IslamError, match="refinement"):
        trainable_parameters("vo", PoseNet(channels=(8, 8), hidden=16, refine_iterations=0), "confidence")


@needs_gt
@pytest.mark.parametrize("safe", [False, True])
def test_holding_the_mean_rotation_removes_exactly_the_constant_rotation_offset_from_the_step(safe):
    """The stand-in pose net's rot_offset is a constant right-rotation of every pair: the direction
    learning.vo_hold_mean takes out of the step. Its translation gains still learn."""
    from tests.learning._standin import make_trainer

    torch.set_num_threads(1)
    moved = {}
    for hold in (False, True):
        trainer = make_trainer(
            None, 1, schedule="vo", safe_step=safe, vo_hold_mean="rotation" if hold else "none", lr_vo=1e-2
        )
        vo = trainer.modules["vo"]
        r0, g0 = vo.rot_offset.detach().clone(), vo.log_gain.detach().clone()
        row = trainer.run()[0]
        assert row["step_fraction"] is None or row["step_fraction"] > 0
        moved[hold] = (float((vo.rot_offset.detach() - r0).norm()), float((vo.log_gain.detach() - g0).norm()))
    assert moved[False][0] > 1e-3  # without the hold the offset moves by about the learning rate
    assert moved[True][0] < 1e-6 * max(1.0, moved[False][0]) + 1e-8
    assert moved[True][1] > 1e-3  # the observable parameters still learn


@needs_gt
def test_holding_the_mean_motion_also_holds_the_mean_translation():
    """With 'motion' the three translation gains of the stand-in (which only scale the mean
    translation) are held as well: its six parameters meet six constraints, so nothing moves."""
    from tests.learning._standin import make_trainer

    torch.set_num_threads(1)
    trainer = make_trainer(None, 1, schedule="vo", safe_step=False, vo_hold_mean="motion", lr_vo=1e-2)
    vo = trainer.modules["vo"]
    before = torch.cat([p.detach().clone().reshape(-1) for p in vo.parameters()])
    trainer.run()
    after = torch.cat([p.detach().reshape(-1) for p in vo.parameters()])
    assert float((after - before).norm()) < 1e-6
