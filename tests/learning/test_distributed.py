"""Data-parallel pretraining (learning/distributed.py): 2 gloo ranks on this machine against 1 process.

One module fixture starts the 2 ranks once (torch.multiprocessing.spawn, the environment torchrun
sets: RANK, WORLD_SIZE, MASTER_ADDR/PORT); each rank computes everything the tests compare and saves
it; the references are computed here, in one plain process, by today's single-process code.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from islam_gtsam.learning import distributed
from islam_gtsam.pretraining import data as pdata
from islam_gtsam.pretraining import imu as pretrain_imu
from islam_gtsam.pretraining import posenet as pretrain_posenet
from islam_gtsam.pretraining.run import PretrainSettings, run_pretrain

WORLD = 2


def tiny_posenet() -> pretrain_posenet.PoseNetSettings:
    return pretrain_posenet.PoseNetSettings(channels=(4, 8), hidden=8, steps=4, batch_size=5, refine_iterations=0)


def tiny_denoiser() -> pretrain_imu.DenoiserSettings:
    return pretrain_imu.DenoiserSettings(
        sequences=2,
        duration_s=4.0,
        eval_sequences=1,
        window=40,
        context=10,
        segment=10,
        hidden=8,
        steps=3,
        batch_size=5,
    )


def synthetic_pairs(seed: int = 0) -> list[pdata.PairSample]:
    """Random pairs of two sizes (two buckets); a few with |t| too small for a direction."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(14):
        h, w = (12, 16) if i % 3 else (8, 20)
        K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], np.float32)
        t = rng.normal(0, 0.1, 3) * (0.0 if i % 5 == 0 else 1.0)
        out.append(
            pdata.PairSample(
                rng.normal(0, 2, (2, h, w)).astype(np.float32),
                K,
                rng.normal(0, 0.02, 3).astype(np.float32),
                t.astype(np.float32),
                "gt",
            )
        )
    return out


def posenet_batch() -> dict[str, torch.Tensor]:
    """One global batch of 5 same-size pairs (shards of 2 and 3), one with t = 0."""
    pairs = [p for p in synthetic_pairs() if p.flow.shape[1:] == (12, 16)][:5]
    return pdata.stack_pairs(pairs)


def denoiser_batch() -> pretrain_imu.Batch:
    s = tiny_denoiser()
    logs = pretrain_imu.simulate(np.random.default_rng(3), s.sequences, s)
    return pretrain_imu._batch(np.random.default_rng(4), logs, s)


def sequence_trainer(i: int, out_dir: Path | None = None, iterations: int = 1):
    """Imperative learning on 'sequence' i: a 20-frame synthetic EuRoC problem of its own (real ground
    truth, seeded noise), through the stand-in front-end of the learning tests (no files written)."""
    from islam_gtsam.config import BackendConfig, LearningConfig
    from islam_gtsam.learning.measurements import ProblemExtras
    from islam_gtsam.learning.trainer import ImperativeTrainer
    from islam_gtsam.testing.problems import make_synthetic_problem
    from tests.learning._standin import miscalibrated_frontend

    synth = make_synthetic_problem("euroc", 20, num_loops=0, seed=11 + i, start_index=600 + 400 * i)
    cfg = LearningConfig(iterations=iterations, schedule="both", lr_vo=1e-2, lr_imu=1e-2, gradient="one_step")
    return ImperativeTrainer(
        miscalibrated_frontend(synth.problem),
        ProblemExtras.from_problem(synth.problem),
        BackendConfig(use_covariances=True),
        cfg,
        out_dir,
    )


def trainer_gradient(trainer) -> dict[str, list[torch.Tensor]]:
    """The one-step gradient of U at the trainer's parameters, as step() computes it (synced across ranks)."""
    from islam_gtsam.learning.one_step import measurement_gradient

    problem, result, _ = trainer._evaluate()
    grad, _ = measurement_gradient(problem, result, trainer.backend_cfg, method=trainer.cfg.one_step_method)
    trainer._pull_back(problem, grad, frozenset({"vo", "imu"}))
    return {n: _grads(m) for n, m in trainer.modules.items()}


def _grads(model: torch.nn.Module) -> list[torch.Tensor]:
    return [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in model.parameters()]


# ------------------------------------------------------------------ what each rank does
def _rank_main(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    ctx = distributed.init_from_env("cpu")
    assert ctx == distributed.DistContext(rank, world, rank)
    res: dict = {}
    # the gradient of one global batch, from this rank's shard, summed over the ranks
    s = tiny_posenet()
    torch.manual_seed(0)
    model = pretrain_posenet.PoseNet(tuple(s.channels), s.hidden, s.refine_iterations, s.refine_stride)
    loss, parts = pretrain_posenet._shard_loss(model, posenet_batch(), s, ctx)
    loss.backward()
    distributed.sum_gradients(model.parameters(), ctx)
    res["posenet_grad"], res["posenet_parts"] = _grads(model), parts
    d = tiny_denoiser()
    torch.manual_seed(0)
    den = pretrain_imu.make_model(d)
    loss, parts = pretrain_imu._shard_loss(den, denoiser_batch(), d, 0.5, ctx)
    loss.backward()
    distributed.sum_gradients(den.parameters(), ctx)
    res["denoiser_grad"], res["denoiser_parts"] = _grads(den), parts
    # multi-sequence imperative learning: this rank's sequence, gradients averaged over the ranks
    res["trainer_grad"] = trainer_gradient(sequence_trainer(rank))
    tr = sequence_trainer(rank)
    res["trainer_row"] = tr.step()  # with the safe step: decided on the sum of the ranks' U*
    res["trainer_state"] = {n: m.state_dict() for n, m in tr.modules.items()}
    # checkpoints: both ranks step twice, then rank 1 "dies" having lost its last checkpoint; resumed
    # trainers continue from rank 0's networks and iteration on every rank
    folder = Path(out) / f"trainer{rank}"
    tr = sequence_trainer(rank, folder, iterations=2)
    tr.run(plot=False)
    if rank == 1:
        (folder / "trainer.pt").unlink()
    resumed = sequence_trainer(rank, folder, iterations=2)
    res["resumed"] = {
        "iteration": resumed.iteration,
        "rows": len(resumed.rows),
        "state": {n: m.state_dict() for n, m in resumed.modules.items()},
        "optim": {n: o.state_dict()["state"] for n, o in resumed.optimizers.items()},
    }
    # whole training runs
    trained, history = pretrain_posenet.train(synthetic_pairs(), s, seed=7)
    res["posenet_state"], res["posenet_history"] = trained.state_dict(), history

    # run_pretrain: rank 0 writes, a rerun on all ranks resumes. The held-out evaluation is not what
    # is tested here and costs ~30 s of preintegration: a stand-in that only records who ran it
    def stub(rank_: float) -> dict:
        span = {
            "denoised": {"rotation_deg": rank_, "velocity_m_s": 0.0},
            "raw": {"rotation_deg": 0.0, "velocity_m_s": 0.0},
        }
        return {"stub": {"interval_1s": span}}

    pretrain_imu.evaluate_regimes = lambda model, logs, settings: stub(float(rank))
    folder = Path(out) / "pretrained"
    settings = PretrainSettings(denoiser=dataclasses.replace(d, eval_sequences=1))
    res["report1"] = run_pretrain(folder, "denoiser", seed=1, settings=settings)
    res["report2"] = run_pretrain(folder, "denoiser", seed=1, settings=settings)
    torch.save(res, Path(out) / f"rank{rank}.pt")
    distributed.shutdown()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def ranks(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("ranks")
    torch.multiprocessing.spawn(_rank_main, args=(WORLD, _free_port(), str(out)), nprocs=WORLD, join=True)
    return [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(WORLD)] + [{"out": out}]


# ------------------------------------------------------------------ the tests
def test_shards_cover_the_batch_once():
    for n in (0, 1, 5, 32):
        parts = [distributed.shard(n, distributed.DistContext(r, 3)) for r in range(3)]
        assert functools.reduce(operator.iadd, (list(range(n))[p] for p in parts), []) == list(range(n))
    assert not distributed.DistContext().enabled and distributed.init_from_env() == distributed.SINGLE


@pytest.mark.slow  # spawns 2 ranks that import torch and train tiny models: ~20 s on 2 shared cores
def test_two_ranks_sum_to_the_single_process_gradient_of_the_global_batch(ranks):
    s = tiny_posenet()
    torch.manual_seed(0)
    model = pretrain_posenet.PoseNet(tuple(s.channels), s.hidden, s.refine_iterations, s.refine_stride)
    b = posenet_batch()
    h, w = b["flow"].shape[-2:]
    omega_hat, t_hat = model.regress(b["flow"], pretrain_posenet.intrinsics_layer(b["K"], h, w))
    loss, parts = pretrain_posenet.pose_loss(omega_hat, t_hat, b["omega"], b["t"], s.w_rot)  # today's code
    loss.backward()
    ref = _grads(model)
    for r in ranks[:WORLD]:
        for g, g_ref in zip(r["posenet_grad"], ref):
            torch.testing.assert_close(g, g_ref, rtol=1e-5, atol=1e-7)
        assert r["posenet_parts"] == pytest.approx(parts, rel=1e-5)
    d = tiny_denoiser()
    torch.manual_seed(0)
    den = pretrain_imu.make_model(d)
    loss, parts = pretrain_imu.denoiser_loss(den, denoiser_batch(), d, bias_weight=0.5)
    loss.backward()
    ref = _grads(den)
    assert any(g.abs().sum() > 0 for g in ref)
    for r in ranks[:WORLD]:
        for g, g_ref in zip(r["denoiser_grad"], ref):
            torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-7)
        assert r["denoiser_parts"]["loss"] == pytest.approx(loss.item(), rel=1e-5)
        assert {k: r["denoiser_parts"][k] for k in parts} == pytest.approx(parts, rel=1e-4)


@pytest.mark.slow
def test_two_rank_training_is_the_single_process_training_and_the_ranks_agree(ranks):
    model, history = pretrain_posenet.train(synthetic_pairs(), tiny_posenet(), seed=7)  # one process, today's path
    r0, r1 = ranks[0], ranks[1]
    for k, v in model.state_dict().items():
        assert torch.equal(r0["posenet_state"][k], r1["posenet_state"][k])  # same optimizer steps everywhere
        torch.testing.assert_close(r0["posenet_state"][k], v, rtol=1e-4, atol=1e-6)
    assert [h["loss"] for h in r0["posenet_history"]] == pytest.approx([h["loss"] for h in history], rel=1e-5)


@pytest.mark.slow
def test_rank_zero_writes_the_checkpoint_and_every_rank_resumes_it(ranks):
    out = ranks[-1]["out"] / "pretrained"
    assert sorted(p.name for p in out.iterdir()) == ["imu_denoiser.pt", "pretrain_report.json"]
    for r in ranks[:WORLD]:
        assert r["report1"]["world_size"] == WORLD and not r["report1"]["denoiser"].get("resumed")
        assert r["report2"]["denoiser"]["resumed"] is True
        assert r["report2"]["denoiser"]["fingerprint"] == r["report1"]["denoiser"]["fingerprint"]
    # rank 0 alone evaluated; the others carry its report
    assert ranks[1]["report1"]["denoiser"]["heldout"]["stub"]["interval_1s"]["denoised"]["rotation_deg"] == 0.0


@pytest.mark.slow
def test_imperative_learning_with_one_sequence_per_rank_averages_their_gradients(ranks):
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    single = [trainer_gradient(sequence_trainer(i)) for i in range(WORLD)]  # one process, each sequence alone
    for name in ("vo", "imu"):
        mean = [sum(g[name][k] for g in single) / WORLD for k in range(len(single[0][name]))]
        assert any(float(m.abs().sum()) > 0 for m in mean)
        assert not all(torch.allclose(a, b) for a, b in zip(single[0][name], single[1][name]))  # sequences differ
        for r in ranks[:WORLD]:
            for g, ref in zip(r["trainer_grad"][name], mean):
                torch.testing.assert_close(g, ref, rtol=1e-6, atol=1e-9)
    for name, state in ranks[0]["trainer_state"].items():  # one step taken alike: the models stay identical
        for k, v in state.items():
            assert torch.equal(v, ranks[1]["trainer_state"][name][k])
    assert ranks[0]["trainer_row"]["step_fraction"] == ranks[1]["trainer_row"]["step_fraction"]


@pytest.mark.slow
def test_resumed_imperative_learning_continues_from_rank_zeros_checkpoint_on_every_rank(ranks):
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    r0, r1 = ranks[0]["resumed"], ranks[1]["resumed"]
    assert r0["iteration"] == r1["iteration"] == 2  # rank 1 lost its checkpoint, yet continues at 2
    assert r0["rows"] == 2 and r1["rows"] == 0  # its own rows went with its checkpoint
    for name, state in r0["state"].items():
        for k, v in state.items():
            assert torch.equal(v, r1["state"][name][k])
    for name, st in r0["optim"].items():  # Adam's moments too
        for idx, entry in st.items():
            for k, v in entry.items():
                assert torch.equal(torch.as_tensor(v), torch.as_tensor(r1["optim"][name][idx][k]))
