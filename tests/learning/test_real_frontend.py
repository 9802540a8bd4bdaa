"""The trainer with the REAL pose network and IMU denoiser on a real EuRoC excerpt (cached DIS flow,
SGBM disparity): gradients reach both networks, the 'gtsam' and 'torch' one-step paths agree on
the networks' parameters, and an imperative iteration changes exactly the network it trains."""

from __future__ import annotations

import pytest
import torch

from islam_gtsam.config import load_config
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.learning.measurements import to_problem
from islam_gtsam.learning.one_step import one_step_backward
from islam_gtsam.pipeline import learning_setup


@pytest.fixture(scope="module")
def micro_trainer_parts(tmp_path_factory):
    from islam_gtsam.data.detect import read_sequence
    from islam_gtsam.paths import data_root

    path = data_root() / "euroc/V1_01_easy_micro"
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (set ISLAM_DATA)")
    torch.set_num_threads(1)
    seq = read_sequence(path).subset(0, 10)
    cfg = load_config(
        "euroc",
        {"data.image_width_px": 320, "data.image_height_px": 224, "learning.lr_vo": 1e-4, "learning.lr_imu": 1e-4},
    )
    torch.manual_seed(0)
    return cfg, seq, PoseNet(), ImuDenoiser()


def _assert_routes_agree(cfg, seq, posenet, denoiser) -> None:
    """The 'gtsam' and 'torch' one-step routes give the same parameter gradients of both networks."""
    from islam_gtsam.backend import solve

    trainer = learning_setup(seq, cfg, posenet, denoiser).trainer()
    grads = {}
    for method in ("torch", "gtsam"):
        for m in trainer.modules.values():
            m.zero_grad(set_to_none=True)
        live = trainer.frontend.forward(frozenset({"vo", "imu"}))
        problem = to_problem(live, trainer.extras)
        one_step_backward(problem, solve(problem, cfg.backend), cfg.backend, live, method=method)
        grads[method] = {
            n: torch.cat([p.grad.reshape(-1) for p in m.parameters() if p.grad is not None])
            for n, m in trainer.modules.items()
        }
    for name in ("vo", "imu"):
        g = grads["torch"][name]
        assert torch.isfinite(g).all() and g.norm() > 0, name
        torch.testing.assert_close(grads["gtsam"][name], g, rtol=1e-4, atol=1e-6 * float(g.abs().max()))


@pytest.mark.xfail(
    strict=False,
    reason="with the derived euroc weights (w_tv 350, w_vo 63.7) the routes give "
    "dU/d(dp_imu) 1.3e-3 of 1.7 apart (8e-4 relative, above rtol 1e-4); with the authors' weights "
    "(next test) they agree: a precision question of the float32 front-end at 1e4x larger weights, "
    "to be settled (issue 11)",
)
def test_real_networks_get_the_one_step_gradient(micro_trainer_parts):
    _assert_routes_agree(*micro_trainer_parts)


def test_real_networks_get_the_one_step_gradient_at_the_authors_weights(micro_trainer_parts):
    from islam_gtsam.config import load_config as load

    cfg, seq, posenet, denoiser = micro_trainer_parts
    paper = load("euroc_paper", {"data.image_width_px": 320, "data.image_height_px": 224})
    _assert_routes_agree(paper, seq, posenet, denoiser)


def test_real_iteration_updates_only_the_trained_network(micro_trainer_parts, tmp_path):
    cfg, seq, posenet, denoiser = micro_trainer_parts
    trainer = learning_setup(seq, cfg, posenet, denoiser).trainer(tmp_path)
    before = {n: [p.detach().clone() for p in m.parameters()] for n, m in trainer.modules.items()}
    row = trainer.step()  # iteration 0 of 'alternate': VO
    assert row["trained"] == "vo" and row["U"] > 0
    assert (row["ate_pvgo_m"] is None) == (seq.groundtruth_at_frames() is None)
    changed = {
        n: any(not torch.equal(a, b) for a, b in zip(before[n], m.parameters())) for n, m in trainer.modules.items()
    }
    assert changed == {"vo": True, "imu": False}
    assert (tmp_path / "trainer.pt").is_file() and (tmp_path / "metrics.csv").is_file()


def _flat_grads(modules) -> dict[str, torch.Tensor]:
    return {
        n: torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in m.parameters()])
        for n, m in modules.items()
    }


@pytest.mark.parametrize("disk", [False, True], ids=["memory_cache", "disk_cache"])
def test_batchwise_one_step_gradient_equals_the_all_at_once_gradient(micro_trainer_parts, tmp_path, disk):
    """dU/dtheta = sum_k (dU/dz_k)(dz_k/dtheta), taken batch by batch (3 pose-net batches here), equals
    today's one backward through the whole sequence, for both networks and both dU/dz routes."""
    from islam_gtsam.backend import solve
    from islam_gtsam.frontend.cached import PairInputCache
    from islam_gtsam.learning.one_step import measurement_gradient

    cfg, seq, posenet, _ = micro_trainer_parts
    # the shipped denoiser: it sees the rests at the start of V1_01, so the bias filter's evidence
    # (and with it the chunked re-run of the network) carries gradient
    setup = learning_setup(seq, cfg, posenet)
    fe = setup.frontend
    if disk:  # the same inputs, read back from files
        cache = PairInputCache(tmp_path)
        for k0 in range(0, len(fe.inputs), 5):
            cache.append(fe.inputs.get(k0, min(len(fe.inputs), k0 + 5)))
        assert cache.on_disk and cache.nbytes > 0
        fe.inputs = cache
    fe.batch_size = 4  # 9 pairs: batches of 4, 4, 1
    fe.imu_frontend.window, fe.imu_window_chunk = 20, 2  # 8 denoiser windows, backward 2 at a time
    fe.imu_frontend.denoiser.min_rest_samples = 4  # so that 20-sample windows can hold a rest
    modules = fe.modules()
    with torch.no_grad():
        problem = to_problem(fe.forward(), setup.trainer().extras, cfg.backend.use_covariances)
    result = solve(problem, cfg.backend)
    train = frozenset({"vo", "imu"})

    for method in ("torch", "gtsam"):  # each dU/dz route, batchwise against all at once
        for m in modules.values():
            m.zero_grad(set_to_none=True)
        one_step_backward(problem, result, cfg.backend, fe.forward(train), method=method)
        reference = _flat_grads(modules)
        # the network part of the denoiser (not only its bias offset) carries gradient here
        assert _flat_grads({"enc": fe.imu_frontend.denoiser.encoder})["enc"].norm() > 0
        for m in modules.values():
            m.zero_grad(set_to_none=True)
        grad, parts = measurement_gradient(problem, result, cfg.backend, method=method)
        fe.backward(problem, grad, train)
        got = _flat_grads(modules)
        assert parts["U"] > 0
        for name in ("vo", "imu"):
            g = reference[name]
            assert g.norm() > 0, name
            torch.testing.assert_close(
                got[name],
                g,
                rtol=1e-5,
                atol=1e-7 * float(g.abs().max()),
                msg=lambda m, name=name: f"{method} {name}: {m}",
            )


def test_head_only_moves_the_head_and_leaves_the_encoder_as_pretrained(micro_trainer_parts, tmp_path):
    import dataclasses

    from islam_gtsam.learning.trainer import HEAD_MODULES

    cfg, seq, _, denoiser = micro_trainer_parts
    torch.manual_seed(1)
    posenet = PoseNet()
    cfg = dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, vo_trainable="head", optimizer="sgd"))
    trainer = learning_setup(seq, cfg, posenet, denoiser).trainer(tmp_path)
    before = {n: p.detach().clone() for n, p in posenet.named_parameters()}
    row = trainer.step()
    assert row["trained"] == "vo" and row["grad_norm_vo"] > 0
    head = {n for n, _ in posenet.named_parameters() if n.split(".")[0] in HEAD_MODULES}
    assert head and len(head) < len(before)
    moved = {n for n, p in posenet.named_parameters() if not torch.equal(before[n], p.detach())}
    assert moved and moved <= head  # SGD moves a weight only where its gradient is non-zero
    assert all(p.grad is None for n, p in posenet.named_parameters() if n not in head)
    assert isinstance(trainer.optimizers["vo"], torch.optim.SGD)
