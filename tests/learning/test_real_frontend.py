"""The trainer with the REAL pose network and IMU denoiser on a real EuRoC excerpt (cached DIS flow,
SGBM disparity): gradients reach both networks, the 'gtsam' and 'torch' one-step paths agree on
the networks' parameters, and an imperative iteration changes exactly the network it trains."""

from __future__ import annotations

import pytest
import torch

from islam_gtsam.config import load_config
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.frontend.measurements import to_problem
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
    cfg = load_config("euroc", {"data.image_width_px": 320, "data.image_height_px": 224,
                                "learning.lr_vo": 1e-4, "learning.lr_imu": 1e-4})
    torch.manual_seed(0)
    return cfg, seq, PoseNet(), ImuDenoiser()


def test_real_networks_get_the_one_step_gradient(micro_trainer_parts):
    cfg, seq, posenet, denoiser = micro_trainer_parts
    trainer = learning_setup(seq, cfg, posenet, denoiser).trainer()
    from islam_gtsam.backend import solve

    grads = {}
    for method in ("torch", "gtsam"):
        for m in trainer.modules.values():
            m.zero_grad(set_to_none=True)
        live = trainer.frontend.forward(frozenset({"vo", "imu"}))
        problem = to_problem(live, trainer.extras)
        one_step_backward(problem, solve(problem, cfg.backend), cfg.backend, live, method=method)
        grads[method] = {n: torch.cat([p.grad.reshape(-1) for p in m.parameters() if p.grad is not None])
                         for n, m in trainer.modules.items()}
    for name in ("vo", "imu"):
        g = grads["torch"][name]
        assert torch.isfinite(g).all() and g.norm() > 0, name
        torch.testing.assert_close(grads["gtsam"][name], g, rtol=1e-4, atol=1e-6 * float(g.abs().max()))


def test_real_iteration_updates_only_the_trained_network(micro_trainer_parts, tmp_path):
    cfg, seq, posenet, denoiser = micro_trainer_parts
    trainer = learning_setup(seq, cfg, posenet, denoiser).trainer(tmp_path)
    before = {n: [p.detach().clone() for p in m.parameters()] for n, m in trainer.modules.items()}
    row = trainer.step()  # iteration 0 of 'alternate': VO
    assert row["trained"] == "vo" and row["U"] > 0
    assert (row["ate_pvgo_m"] is None) == (seq.groundtruth_at_frames() is None)
    changed = {n: any(not torch.equal(a, b) for a, b in zip(before[n], m.parameters()))
               for n, m in trainer.modules.items()}
    assert changed == {"vo": True, "imu": False}
    assert (tmp_path / "trainer.pt").is_file() and (tmp_path / "metrics.csv").is_file()
