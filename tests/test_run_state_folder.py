"""islam_gtsam.run_state: a run never overwrites a user's file, never returns a stale result, marks a
killed run and removes its temporary files, and reads the trainer's resume state before the VO."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.errors import IslamError
from islam_gtsam.run_state import MANIFEST_FILE, claim_outputs, prepare_run_folder
from tests.data.builders import write_euroc


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _run_json(folder, **info):
    folder.mkdir(parents=True, exist_ok=True)
    record = {
        "status": "complete",
        "stage": "eval",
        "files": {},
        "provenance": {"package_version": "x"},
        "fingerprint": "f" * 16,
        **info,
    }
    (folder / "run.json").write_text(json.dumps(record))
    claim_outputs(folder, ["run.json", "config.yaml", "learning/"])


def _trainer_state(folder, iteration: int) -> None:
    import torch

    from islam_gtsam.learning.checkpoint import save_checkpoint

    save_checkpoint(
        folder / "learning" / "trainer.pt",
        "trainer",
        {"vo": {"w": torch.zeros(2)}},
        meta={"iteration": iteration, "rows": [], "rng": {}},
    )


def test_a_users_own_file_is_never_overwritten(tmp_path):
    (tmp_path / "vo.tum").write_text("my own trajectory\n")
    with pytest.raises(IslamError, match=r"vo.tum was not written by islam-gtsam"):
        prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))
    assert (tmp_path / "vo.tum").read_text() == "my own trajectory\n"
    assert not (tmp_path / "run.json").exists()


def test_the_manifest_lists_every_output_before_it_is_written(tmp_path):
    prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))
    files = json.loads((tmp_path / MANIFEST_FILE).read_text())["files"]
    assert {"vo.tum", "pvgo.tum", "report.md", "learning/", "checkpoints/"} <= set(files)
    (tmp_path / "vo.tum").write_text("written by the project\n")
    prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))  # its own file: no refusal


def test_a_finished_run_with_other_settings_is_refused_naming_the_change(tmp_path):
    from islam_gtsam.config import write_config

    cfg = load_config("smoke")
    _run_json(tmp_path, fingerprint="a" * 16)
    write_config(cfg, tmp_path)
    other = load_config("smoke", {"backend.w_vo": "2.5"})
    with pytest.raises(IslamError, match=r"other settings .*backend.w_vo 4.0 -> 2.5.*--overwrite"):
        prepare_run_folder(tmp_path, "b" * 16, other)


def test_a_smaller_iteration_count_than_the_folder_holds_is_refused(tmp_path):
    _run_json(tmp_path)
    _trainer_state(tmp_path, 8)
    with pytest.raises(
        IslamError, match=r"holds 8 imperative iterations, learning.iterations asks for 2: rerun with -n 8"
    ):
        prepare_run_folder(tmp_path, "f" * 16, load_config("smoke", {"learning.iterations": 2}))
    state = prepare_run_folder(tmp_path, "f" * 16, load_config("smoke", {"learning.iterations": 10}))
    assert state.trainer_iteration == 8  # more iterations continue the learning


def test_a_corrupt_trainer_state_gets_resume_advice(tmp_path):
    _run_json(tmp_path)
    (tmp_path / "learning").mkdir()
    (tmp_path / "learning" / "trainer.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(IslamError) as exc:
        prepare_run_folder(tmp_path, "f" * 16, load_config("smoke", {"learning.iterations": 2}))
    text = str(exc.value)
    assert "resume state" in text and "--overwrite" in text and "pretrain" not in text


def test_corrupt_trainer_state_is_reported_before_the_vo(tmp_path, monkeypatch):
    import islam_gtsam.pipeline as pipeline
    from islam_gtsam.pipeline import run_fingerprint, run_sequence

    seq = tmp_path / "seq"
    write_euroc(seq, np.random.default_rng(0))
    cfg = load_config("smoke", {"learning.iterations": 2})
    out = tmp_path / "out"
    _run_json(out, fingerprint=run_fingerprint(seq, cfg), status="interrupted")
    (out / "learning").mkdir()
    (out / "learning" / "trainer.pt").write_bytes(b"garbage")

    def no_vo(*args, **kwargs):
        raise AssertionError("the VO ran before the resume state was checked")

    monkeypatch.setattr(pipeline, "_run", no_vo)
    with pytest.raises(IslamError, match="resume state"):
        run_sequence(seq, cfg, out)


def test_overwrite_removes_only_the_projects_files(tmp_path):
    _run_json(tmp_path, fingerprint="a" * 16)
    _trainer_state(tmp_path, 8)
    (tmp_path / "notes.txt").write_text("mine\n")
    state = prepare_run_folder(tmp_path, "b" * 16, load_config("smoke", {"learning.iterations": 2}), overwrite=True)
    assert not (tmp_path / "learning").exists() and state.previous == {}
    assert (tmp_path / "notes.txt").read_text() == "mine\n"


def test_a_killed_run_is_marked_and_its_temporary_files_removed(tmp_path):
    _run_json(tmp_path, status="running", stage="learning", pid=_dead_pid(), host=socket.gethostname())
    (tmp_path / "learning").mkdir()
    stale = tmp_path / "learning" / ".trainer.pt.k2j4h5g6.tmp"
    stale.write_bytes(b"")
    keep = tmp_path / "learning" / "notes.tmp"  # not an atomic writer's temporary name
    keep.write_text("x")
    state = prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))
    assert not stale.exists() and keep.exists()
    assert json.loads((tmp_path / "run.json").read_text())["status"] == "killed"
    assert "stopped during stage 'learning'" in state.notes[0]


def test_a_folder_in_use_by_a_live_run_is_refused(tmp_path):
    _run_json(tmp_path, status="running", pid=os.getppid(), host=socket.gethostname())
    with pytest.raises(IslamError, match=r"in use by a running islam-gtsam \(pid \d+\)"):
        prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))


def test_an_older_versions_run_folder_is_recognized_without_a_manifest(tmp_path):
    (tmp_path / "run.json").write_text(
        json.dumps(
            {
                "status": "complete",
                "provenance": {"package_version": "0"},
                "fingerprint": "f" * 16,
                "files": {"trajectory_VO": "vo.tum", "report": "report.md"},
            }
        )
    )
    (tmp_path / "vo.tum").write_text("old\n")
    prepare_run_folder(tmp_path, "f" * 16, load_config("smoke"))  # its own files: no refusal
    assert (tmp_path / MANIFEST_FILE).is_file()


def test_user_file_in_an_eval_folder_is_kept(real_data, tmp_path, capsys):
    from islam_gtsam.cli import main

    kitti = real_data("peers/kitti")
    (tmp_path / "metrics.json").write_text("{}")
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(kitti / "KITTI_00_gt.txt"), str(kitti / "KITTI_00_ORB.txt"), "-o", str(tmp_path)])
    assert exc.value.code == 1 and "metrics.json was not written by islam-gtsam" in capsys.readouterr().err
    assert (tmp_path / "metrics.json").read_text() == "{}"


def test_reference_trajectories_for_evo_and_the_kitti_devkit(tmp_path):
    from types import SimpleNamespace

    from islam_gtsam.data.sequence import GroundTruth
    from islam_gtsam.data.trajectory_io import read_kitti_poses, read_tum
    from islam_gtsam.geometry.lie import make_se3, so3_exp
    from islam_gtsam.run_state import write_reference_trajectories

    t = np.arange(5, dtype=np.int64) * 100_000_000 + 10**9
    T = np.stack([make_se3(so3_exp(np.array([0, 0.1 * k, 0])), np.array([k, 0, 0.5 * k])) for k in range(5)])
    gt = GroundTruth(t, T)
    seq = SimpleNamespace(t_ns=t, format="kitti")
    added = {}
    files = write_reference_trajectories(tmp_path, seq, {"VO": T, "PVGO": T}, gt, lambda k, p: added.update({k: p}))
    assert set(files) == {"groundtruth", "kitti_VO", "kitti_PVGO", "kitti_groundtruth"} == set(added)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "vo.kitti"), T, atol=1e-15)
    t_back, T_back = read_tum(tmp_path / "groundtruth.tum")
    np.testing.assert_array_equal(t_back, t)
    np.testing.assert_allclose(T_back, T, atol=1e-12)
    seq.format = "euroc"  # no KITTI files elsewhere; ground truth missing a frame: no groundtruth.tum
    partial = GroundTruth(t[1:], T[1:])
    assert write_reference_trajectories(tmp_path / "e", seq, {"VO": T}, partial) == {}
