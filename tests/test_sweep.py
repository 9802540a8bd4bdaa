"""islam_gtsam/sweep.py: the local process pool always; Ray where it is installed.

The task functions live at module level so that spawned children (and Ray workers) import them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import write_json_atomic
from islam_gtsam.sweep import Task, mark_path, resolve_backend, run_sweep


# ------------------------------------------------------------------ tasks (module level: picklable)
def _count_attempt(out_dir: Path) -> int:
    """How many times the task body has started in out_dir (a file the task keeps itself)."""
    f = out_dir / "attempts.txt"
    n = int(f.read_text()) + 1 if f.is_file() else 1
    f.write_text(str(n))
    return n


def numbers_task(out_dir: Path, seed: int, n: int) -> dict:
    _count_attempt(out_dir)
    x = np.random.default_rng(seed).normal(size=n)
    write_json_atomic(out_dir / "numbers.json", {"x": x.tolist()})
    return {"sum": float(x.sum()), "pid": None}


def flaky_task(out_dir: Path) -> str:
    if _count_attempt(out_dir) == 1:
        raise RuntimeError("first attempt fails")
    return "second attempt"


def failing_task(out_dir: Path) -> None:
    _count_attempt(out_dir)
    raise ValueError("always fails")


def dies_once_task(out_dir: Path) -> str:
    if _count_attempt(out_dir) == 1:
        os._exit(3)  # the worker process dies without a word
    return "survived"


def _folder_contents(root: Path) -> dict[str, object]:
    """Every file under root except logs and the marks' timing/host fields, for comparing backends."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.name.endswith(".log"):
            continue
        rel = str(p.relative_to(root))
        if p.name.endswith(".json"):
            d = json.loads(p.read_text())
            if isinstance(d, dict):
                for k in ("wall_s", "host", "finished_at", "backend", "workers", "address"):
                    d.pop(k, None)
                for t in d.get("tasks", []):
                    t.pop("wall_s", None)
            out[rel] = d
        else:
            out[rel] = p.read_bytes()
    return out


# ------------------------------------------------------------------ the process pool
def test_process_pool_runs_every_task_in_its_folder_and_a_rerun_skips_them(tmp_path):
    tasks = [Task(f"seq{i}", numbers_task, (i, 5)) for i in range(3)]
    rep = run_sweep(tasks, tmp_path, name="t", workers=2, backend="process")
    assert rep.backend == "process" and [r.name for r in rep.results] == ["seq0", "seq1", "seq2"]
    assert [r.status for r in rep.results] == ["done"] * 3 and all(r.attempts == 1 for r in rep.results)
    for i, r in enumerate(rep.results):
        x = np.random.default_rng(i).normal(size=5)  # the reference: computed here, not by the worker
        assert r.result["sum"] == pytest.approx(float(x.sum()), abs=1e-12)
        assert json.loads((tmp_path / f"seq{i}" / "numbers.json").read_text())["x"] == pytest.approx(x.tolist())
        assert mark_path(tmp_path / f"seq{i}", "t").is_file()
    again = run_sweep(tasks, tmp_path, name="t", workers=2, backend="process")
    assert [r.status for r in again.results] == ["skipped"] * 3
    assert [r.result for r in again.results] == [r.result for r in rep.results]
    assert all((tmp_path / f"seq{i}" / "attempts.txt").read_text() == "1" for i in range(3))  # not run again
    summary = json.loads((tmp_path / "t.json").read_text())
    assert summary["complete"] and [t["status"] for t in summary["tasks"]] == ["skipped"] * 3


@pytest.mark.slow  # 7 spawned interpreters: ~10 s on the shared machine
def test_a_failing_task_is_retried_once_then_reported_and_the_sweep_goes_on(tmp_path):
    tasks = [Task("flaky", flaky_task), Task("bad", failing_task), Task("good", numbers_task, (0, 3))]
    rep = run_sweep(tasks, tmp_path, name="t", workers=2, backend="process")
    got = rep.by_name()
    assert got["flaky"].status == "done" and got["flaky"].attempts == 2 and got["flaky"].result == "second attempt"
    assert got["bad"].status == "failed" and got["bad"].attempts == 2
    assert "ValueError: always fails" in got["bad"].error
    assert (tmp_path / "bad" / "attempts.txt").read_text() == "2"  # once, then once more: not a third time
    assert got["good"].status == "done"
    assert [r.name for r in rep.failed] == ["bad"] and not mark_path(tmp_path / "bad", "t").exists()
    summary = json.loads((tmp_path / "t.json").read_text())
    assert {t["name"]: t["status"] for t in summary["tasks"]} == {"flaky": "done", "bad": "failed", "good": "done"}
    # the rerun skips the finished ones and tries the failed one again
    rep2 = run_sweep(tasks, tmp_path, name="t", workers=1, backend="process")
    assert [r.status for r in rep2.results] == ["skipped", "failed", "skipped"]
    assert (tmp_path / "bad" / "attempts.txt").read_text() == "4"


def test_a_worker_that_dies_is_retried_and_does_not_take_the_others_down(tmp_path):
    tasks = [Task("dies", dies_once_task), Task("other", numbers_task, (1, 2))]
    rep = run_sweep(tasks, tmp_path, name="t", workers=2, backend="process")
    got = rep.by_name()
    assert got["dies"].status == "done" and got["dies"].attempts == 2 and got["dies"].result == "survived"
    assert got["other"].status == "done" and got["other"].attempts == 1


def test_a_folder_finished_with_other_arguments_is_not_overwritten(tmp_path):
    run_sweep([Task("a", numbers_task, (0, 3))], tmp_path, name="t", backend="inline")
    before = (tmp_path / "a" / "numbers.json").read_text()
    rep = run_sweep([Task("a", numbers_task, (1, 3))], tmp_path, name="t", backend="inline")
    assert rep.results[0].status == "failed" and "other arguments" in rep.results[0].error
    assert (tmp_path / "a" / "numbers.json").read_text() == before
    # another sweep name has its own marks in the same folders
    assert (
        run_sweep([Task("a", numbers_task, (0, 3))], tmp_path, name="u", backend="inline").results[0].status == "done"
    )


def test_inline_and_process_pool_give_identical_outputs(tmp_path):
    tasks = [Task(f"s{i}", numbers_task, (10 + i, 4)) for i in range(2)]
    a = run_sweep(tasks, tmp_path / "a", name="t", workers=1, backend="inline")
    b = run_sweep(tasks, tmp_path / "b", name="t", workers=2, backend="process")
    assert [r.result for r in a.results] == [r.result for r in b.results]
    assert _folder_contents(tmp_path / "a") == _folder_contents(tmp_path / "b")


def test_backend_choice_and_user_errors(tmp_path, monkeypatch):
    import islam_gtsam.sweep as sweep

    monkeypatch.setattr(sweep, "ray_available", lambda: False)
    assert resolve_backend("auto", 4, None) == "process"
    monkeypatch.setattr(sweep, "ray_available", lambda: True)
    assert resolve_backend("auto", 1, None) == "process"  # one worker: no Ray start needed
    assert resolve_backend("auto", 2, None) == "ray"
    assert resolve_backend("auto", 1, "ray://head:10001") == "ray"
    with pytest.raises(IslamError, match="needs the ray backend"):
        resolve_backend("process", 2, "ray://head:10001")
    with pytest.raises(IslamError, match="--workers"):
        run_sweep([], tmp_path, workers=0)
    with pytest.raises(ValueError, match="unique"):
        run_sweep([Task("x", numbers_task, (0, 1)), Task("x", numbers_task, (1, 1))], tmp_path)


# ------------------------------------------------------------------ Ray
@pytest.mark.slow  # starting a local Ray takes ~10 s on 2 shared cores
def test_ray_backend_gives_the_process_pools_outputs_and_retries(tmp_path):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install .[cluster])")
    tasks = [Task(f"s{i}", numbers_task, (20 + i, 4)) for i in range(2)] + [
        Task("flaky", flaky_task),
        Task("dies", dies_once_task),
    ]
    a = run_sweep(tasks, tmp_path / "proc", name="t", workers=2, backend="process")
    b = run_sweep(tasks, tmp_path / "ray", name="t", workers=2, backend="ray")
    assert b.backend == "ray"
    assert [(r.status, r.result, r.attempts) for r in a.results] == [
        (r.status, r.result, r.attempts) for r in b.results
    ]
    assert _folder_contents(tmp_path / "proc") == _folder_contents(tmp_path / "ray")
