"""ImperativeTrainer: learning lowers U and the ATE, schedules alternate, checkpoints and metrics are
consistent, and a SIGKILLed run resumes where it stopped with the same final state."""

from __future__ import annotations

import csv
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.learning.checkpoint import load_checkpoint
from islam_gtsam.learning.trainer import CSV_COLUMNS, trained_modules
from islam_gtsam.paths import data_root, repo_root

pytestmark = pytest.mark.skipif(
    not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file(),
    reason="real EuRoC ground truth absent (set ISLAM_DATA)",
)


def _make(*args, **kwargs):
    from tests.learning._standin import make_trainer

    return make_trainer(*args, **kwargs)


def _states(trainer) -> dict[str, torch.Tensor]:
    return {f"{n}.{k}": v.clone() for n, m in trainer.modules.items() for k, v in m.state_dict().items()}


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_schedule():
    both = {"vo", "imu"}
    assert [sorted(trained_modules("alternate", i, 2, both)) for i in range(5)] == [
        ["vo"],
        ["vo"],
        ["imu"],
        ["imu"],
        ["vo"],
    ]
    assert trained_modules("both", 3, 1, both) == frozenset(both)
    assert trained_modules("alternate", 1, 1, {"vo"}) == frozenset({"vo"})  # no denoiser: VO every epoch
    with pytest.raises(IslamError, match="schedule"):
        trained_modules("sometimes", 0, 1, both)


def test_training_lowers_U_and_ate_and_writes_outputs(tmp_path):
    torch.set_num_threads(1)
    trainer = _make(tmp_path, 12)
    rows = trainer.run()
    assert [r["iteration"] for r in rows] == list(range(12))
    assert [r["trained"] for r in rows[:4]] == ["vo", "imu", "vo", "imu"]
    assert all(r["converged"] for r in rows)
    # the mis-calibration is learned away: U and the PVGO / VO ATE drop clearly
    assert rows[-1]["U"] < 0.5 * rows[0]["U"]
    assert rows[-1]["ate_vo_m"] < rows[0]["ate_vo_m"]
    assert rows[-1]["ate_pvgo_m"] < rows[0]["ate_pvgo_m"]
    # U is the sum of its factor parts
    assert rows[0]["U"] == pytest.approx(sum(rows[0][f"U_{k}"] for k in ("vo", "imu_rot", "tv", "dv", "loop", "prior")))
    # outputs
    table = _read_csv(tmp_path / "metrics.csv")
    assert list(table[0].keys()) == list(CSV_COLUMNS)
    assert [int(r["iteration"]) for r in table] == list(range(12))
    assert float(table[-1]["U"]) == pytest.approx(rows[-1]["U"])
    ckpt = load_checkpoint(tmp_path / "trainer.pt", "trainer")
    assert ckpt["meta"]["iteration"] == 12 and set(ckpt["optimizer"]) == {"vo", "imu"}
    assert (tmp_path / "learning.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for kind, name in (("posenet", "posenet.pt"), ("imu_denoiser", "imu_denoiser.pt")):
        payload = load_checkpoint(tmp_path / name, kind)
        assert payload["meta"]["imperative_iterations"] == 12


def test_resume_in_process_equals_uninterrupted(tmp_path):
    torch.set_num_threads(1)
    full = _make(tmp_path / "full", 6)
    full.run()
    part = _make(tmp_path / "part", 6)
    part.run(iterations=3)
    resumed = _make(tmp_path / "part", 6)
    assert resumed.iteration == 3
    rows = resumed.run()
    assert [r["iteration"] for r in rows] == list(range(6))
    for key, value in _states(full).items():
        torch.testing.assert_close(_states(resumed)[key], value, rtol=0, atol=0)
    assert [r["U"] for r in rows] == [r["U"] for r in full.rows]


def test_checkpoint_of_other_networks_is_islam_error(tmp_path):
    trainer = _make(tmp_path, 1)
    trainer.run()
    del trainer.modules["imu"]
    with pytest.raises(IslamError, match="another --out folder"):
        trainer.load(tmp_path / "trainer.pt")


def test_pypose_backend_gives_the_same_iterations_as_gtsam():
    """backend.backend = pypose solves the same PVGO: the same U and gradients, so the same first steps."""
    torch.set_num_threads(1)
    tight = {"relative_tolerance": 1e-12, "max_iterations": 100}
    rows = {name: _make(None, 2, backend={"backend": name, **tight}).run() for name in ("gtsam", "pypose")}
    for a, b in zip(rows["gtsam"], rows["pypose"]):
        assert b["U"] == pytest.approx(a["U"], rel=1e-6)
        assert b["ate_pvgo_m"] == pytest.approx(a["ate_pvgo_m"], rel=1e-5)
    assert rows["gtsam"][1]["U"] != rows["gtsam"][0]["U"]  # the step changed something


def test_bad_learning_settings_are_islam_errors():
    from islam_gtsam.config import BackendConfig, LearningConfig
    from islam_gtsam.learning.measurements import ProblemExtras
    from islam_gtsam.learning.trainer import ImperativeTrainer
    from tests.learning._standin import StandInFrontend

    class VOOnly(StandInFrontend):
        def modules(self):
            return {"vo": self.vo}

    from islam_gtsam.testing.problems import make_synthetic_problem

    pb = make_synthetic_problem("euroc", 5, seed=0).problem
    with pytest.raises(IslamError, match="trains no network"):
        ImperativeTrainer(VOOnly(pb), ProblemExtras.from_problem(pb), BackendConfig(), LearningConfig(schedule="imu"))
    with pytest.raises(IslamError, match="lr_vo"):
        ImperativeTrainer(VOOnly(pb), ProblemExtras.from_problem(pb), BackendConfig(), LearningConfig(lr_vo=-1.0))


@pytest.mark.slow
def test_unrolled_gradient_option_trains(tmp_path):
    torch.set_num_threads(1)
    rows = _make(None, 2, schedule="both", gradient="unrolled", unrolled_iterations=2).run()
    assert rows[-1]["U"] < rows[0]["U"]


@pytest.mark.slow
def test_sigkill_mid_run_then_resume(tmp_path):
    """A run in a subprocess is SIGKILLed mid-run; the resumed run continues the iteration count and
    ends in the same state as an uninterrupted run."""
    torch.set_num_threads(1)
    total = 8
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(repo_root()), OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.learning._train_script", str(out), str(total), "0.5"],
        cwd=repo_root(),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    ckpt = out / "trainer.pt"
    deadline = time.monotonic() + 120
    done = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if ckpt.is_file():
                done = load_checkpoint(ckpt, "trainer")["meta"]["iteration"]
                if done >= 2:
                    break
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        output = proc.communicate()[0].decode(errors="replace")
    assert proc.returncode == -signal.SIGKILL, (
        f"the run was not killed mid-run (rc {proc.returncode}): {output[-2000:]}"
    )
    stopped_at = load_checkpoint(ckpt, "trainer")["meta"]["iteration"]
    assert 2 <= stopped_at < total
    assert len(_read_csv(out / "metrics.csv")) == stopped_at  # never more rows than the checkpoint holds
    resumed = _make(out, total)
    assert resumed.iteration == stopped_at
    first_new = resumed.step()
    assert first_new["iteration"] == stopped_at
    resumed.run()
    assert [int(r["iteration"]) for r in _read_csv(out / "metrics.csv")] == list(range(total))
    full = _make(tmp_path / "full", total)
    full.run()
    for key, value in _states(full).items():
        torch.testing.assert_close(_states(resumed)[key], value, rtol=0, atol=0)
    np.testing.assert_array_equal([r["U"] for r in resumed.rows], [r["U"] for r in full.rows])


def test_safe_step_never_raises_U_star_where_plain_adam_does(tmp_path):
    """With a far too large learning rate plain Adam raises U* (L at the re-solved optimum); the safe
    step accepts a (halved) step only where U* does not rise, and otherwise restores the parameters."""
    torch.set_num_threads(1)
    plain = _make(None, 6, schedule="both", lr_vo=0.5, lr_imu=0.5, safe_step=False).run()
    assert any(b["U"] > a["U"] for a, b in itertools.pairwise(plain))
    trainer = _make(None, 6, schedule="both", lr_vo=0.5, lr_imu=0.5, safe_step=True, safe_step_backtracks=3)
    rows = trainer.run()
    assert all(b["U"] <= a["U"] * (1 + 1e-9) for a, b in itertools.pairwise(rows))
    for a, b in itertools.pairwise(rows):
        if a["step_fraction"] > 0:  # the accepted step's check is the next iteration's solve
            assert b["U"] == pytest.approx(a["U_after_step"], rel=1e-9)
    assert rows[-1]["U"] < rows[0]["U"]
    assert any(r["step_fraction"] < 1 for r in rows)  # some step had to be halved or rejected
