"""The run folder of `islam_gtsam.pipeline.run_sequence`: its layout, run.json, and the rules that
keep it honest.

    run.json          status 'running' -> 'complete' | 'interrupted' | 'failed' (| 'killed', set by the
                      next start when the owner died), stage, files so far, owner pid and host
                      (`RunState`, rewritten atomically at every change)
    .islam-gtsam-files.json   the manifest: every path the project writes here (MANIFEST_FILE)
    vo.tum imu.tum pvgo.tum (+ *_before.tum)   trajectories (`write_trajectories`); groundtruth.tum,
                      KITTI pose files of a KITTI run (`write_reference_trajectories`)
    learning/         the trainer's state: a rerun in the same folder resumes it, but only when the
                      run's fingerprint (`run_fingerprint`: the sequence and every setting except the
                      number of imperative iterations) matches the earlier run's

`prepare_run_folder(out_dir, fingerprint, cfg)`, called before the sequence is read, in this order

1. creates the folder and checks that it takes a file (read-only, no permission, disk full: one
   IslamError line, before the VO runs);
2. looks at an earlier run.json: 'running' with a live owner on this machine is refused (two runs
   in one folder); 'running' with a dead owner (SIGKILL, power loss) is marked 'killed', and the
   temporary files (`.NAME.XXXXXXXX.tmp`) such a kill leaves behind are removed;
3. refuses to overwrite a file the project did not write: every path a run may write is listed in
   the manifest before it is written, and an existing path the manifest does not list is the user's;
4. checks that the folder's results match this run: a folder of a run with other settings, or one
   whose learning went further than `learning.iterations` asks, is refused with one line (a rerun
   never silently returns a stale result); `overwrite=True` removes the project's files listed in
   the manifest (and only those) and starts afresh;
5. reads the trainer's resume state (learning/trainer.pt) when there is one, so a corrupt one is
   reported before the front-end runs, with advice that fits resume state.

`claim_outputs` is the manifest part alone, used by the commands that write into a user-named
folder (`eval -o`, `loops -o`, `pretrain -o`, `solve-g2o -o`).

The pipeline owns what goes into the folder; this module owns how it is kept, and `RunResult`,
what a run hands back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from islam_gtsam.config import Config, to_dict, to_yaml
from islam_gtsam.data.trajectory_io import write_kitti_poses, write_tum
from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import ensure_writable_dir, provenance, write_json_atomic

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
REPORT_FILE = "report.md"
METRICS_FILE = "metrics.json"
LOOPS_FILE = "loops.json"
CHECKPOINT_DIR = "checkpoints"
LEARNING_DIR = "learning"
INPUT_CACHE_DIR = "input_cache"
TRAJECTORY_FILES = {"VO": "vo.tum", "IMU": "imu.tum", "PVGO": "pvgo.tum"}
MANIFEST_FILE = ".islam-gtsam-files.json"
TRAINER_FILE = "learning/trainer.pt"
# what `run` may write into its folder (a trailing '/' is a folder the project owns as a whole)
RUN_OUTPUTS = (
    RUN_FILE,
    "config.yaml",
    METRICS_FILE,
    REPORT_FILE,
    LOOPS_FILE,
    "vo.tum",
    "imu.tum",
    "pvgo.tum",
    "vo_before.tum",
    "imu_before.tum",
    "pvgo_before.tum",
    "groundtruth.tum",
    "vo.kitti",
    "imu.kitti",
    "pvgo.kitti",
    "groundtruth.kitti",
    "trajectories.png",
    "trajectories_3d.png",
    "ate_over_time.png",
    "map.ply",
    CHECKPOINT_DIR + "/",
    LEARNING_DIR + "/",
    INPUT_CACHE_DIR + "/",
)
# JSON records (with a 'provenance' entry) by which older versions' folders are recognized, and
# the files those versions wrote beside them
LEGACY_RECORDS = {
    "pretrain_report.json": ("posenet.pt", "imu_denoiser.pt"),
    "metrics.json": ("trajectories.png", "ate_over_time.png"),
}
# the names atomic_open gives its temporary files: .NAME.<8 mkstemp characters>.tmp
_TMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp$")


@dataclass
class StageTiming:
    """Wall time of one stage over `frames` frames (frame pairs for vo / imu)."""

    seconds: float
    frames: int

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


@dataclass
class RunResult:
    """What one run produced.

    Attributes:
        out_dir: the output folder.
        status: 'complete' (interrupted and failed runs raise; their run.json says so).
        sequence_name, sequence_format, num_frames: what was run.
        t_ns: [N] frame timestamps; trajectories: name ('VO' | 'IMU' | 'PVGO') -> T_world_body [N, 4, 4].
        ate_m: name -> ATE RMSE (m) after learning, where ground truth exists; ate_before_m likewise
            before learning (equal to ate_m when no iteration ran); ate_alignment: the alignment used.
        timings: stage -> StageTiming; fps_system: frames per second of vo + imu + backend.
        backend: the PVGOResult summary dict, or None when skipped.
        learning: what imperative learning did (iterations run, or why it was skipped).
        notes: logged facts a reader of report.md needs (skipped stages, flagged frames).
        files: kind -> path of every output written.
    """

    out_dir: Path
    status: str
    sequence_name: str
    sequence_format: str
    num_frames: int
    t_ns: np.ndarray
    trajectories: dict[str, np.ndarray]
    ate_m: dict[str, float]
    ate_before_m: dict[str, float]
    timings: dict[str, StageTiming]
    fps_system: float
    backend: dict[str, Any] | None
    learning: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    ate_alignment: str = ""
    loops: dict[str, Any] | None = None  # the loop stage's summary (loops.json), when it ran


class RunState:
    """run.json bookkeeping: the current stage and the files written so far, rewritten atomically."""

    def __init__(self, out_dir: Path, sequence_path: Path, cfg: Config, extra: dict[str, Any] | None = None):
        self.out_dir = out_dir
        self.path = out_dir / RUN_FILE
        self.started = time.time()
        self.info: dict[str, Any] = {
            "status": "running",
            "stage": "read",
            "sequence": str(sequence_path),
            "preset": cfg.preset,
            "files": {},
            "provenance": provenance(),
            "started_unix_s": self.started,
            **owner_record(),
            **(extra or {}),
        }
        self.write()

    def stage(self, name: str) -> None:
        self.info["stage"] = name
        self.write()

    def add_file(self, kind: str, path: Path) -> None:
        self.info["files"][kind] = str(path.relative_to(self.out_dir) if path.is_relative_to(self.out_dir) else path)
        self.write()

    def finish(self, status: str, **extra: Any) -> None:
        self.info.update(status=status, elapsed_s=time.time() - self.started, **extra)
        try:
            self.write()
        except IslamError as exc:  # e.g. the disk filled up: the error that ended the run is what matters
            log.warning("could not record status '%s' in %s: %s", status, self.path, exc)

    def write(self) -> None:
        write_json_atomic(self.path, self.info)


class NoRunState:
    """Run bookkeeping of a first pass that writes no run folder (pipeline.learning_setup)."""

    def stage(self, name: str) -> None:
        return None

    def add_file(self, kind: str, path: Path) -> None:
        return None


def run_fingerprint(sequence_path: Path, cfg: Config) -> str:
    """Hash of what determines a run's results except the number of imperative iterations (so a
    rerun may extend the learning of an earlier one in the same folder)."""
    key = to_yaml(dataclasses.replace(cfg, learning=dataclasses.replace(cfg.learning, iterations=0)))
    return hashlib.sha256(f"{Path(sequence_path).resolve()}\n{key}".encode()).hexdigest()[:16]


def write_trajectories(
    out_dir: Path, t_ns: np.ndarray, trajectories: dict[str, np.ndarray], state: RunState, suffix: str
) -> dict[str, str]:
    """vo{suffix}.tum, imu{suffix}.tum, pvgo{suffix}.tum of the estimates given; kind -> path."""
    files = {}
    for name, T in trajectories.items():
        path = out_dir / TRAJECTORY_FILES[name].replace(".tum", f"{suffix}.tum")
        write_tum(path, np.asarray(t_ns, dtype=np.int64), T)
        files[f"trajectory_{name}"] = str(path)
        state.add_file(f"trajectory_{name}{suffix}", path)
    return files


@dataclass
class FolderState:
    """What prepare_run_folder found: the earlier run.json (or {}), what it did about it, and
    the owner record the new run.json carries."""

    previous: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    owner: dict[str, Any] = field(default_factory=dict)
    trainer_iteration: int | None = None


# ---------------------------------------------------------------------------------------------- manifest
def read_manifest(out_dir: Path) -> set[str]:
    """Relative paths the project wrote (or will write) in out_dir. A folder of an older version
    without a manifest: its run.json's file list, when run.json is a project run record."""
    path = out_dir / MANIFEST_FILE
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            return {str(p) for p in data.get("files", [])}
        except (OSError, ValueError, AttributeError):
            raise IslamError(
                f"{path} is unreadable; delete it only if every file in {out_dir} may be "
                "overwritten, or choose another --out"
            ) from None
    names: set[str] = set()
    # the records of older versions, which wrote no manifest: a pretrain or eval folder...
    for record, owned in LEGACY_RECORDS.items():
        if _has_provenance(out_dir / record):
            names |= {record, *owned}
    run = _read_run_json(out_dir)
    if run.get("provenance") and isinstance(run.get("files"), dict):  # ... or a run folder
        names |= {RUN_FILE, "config.yaml"}
        for value in run["files"].values():
            rel = Path(value)
            if not rel.is_absolute():
                names.add(rel.as_posix())
                if rel.parts and rel.parts[0] in ("learning", "checkpoints", "input_cache"):
                    names.add(rel.parts[0] + "/")
    return names


def _has_provenance(path: Path) -> bool:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("provenance"), dict)


def _listed(name: str, manifest: set[str]) -> bool:
    if name in manifest:
        return True
    parts = name.rstrip("/").split("/")
    return any("/".join(parts[:i]) + "/" in manifest for i in range(1, len(parts)))


def claim_outputs(out_dir: str | os.PathLike, names: Iterable[str], option: str = "--out") -> Path:
    """Check that none of `names` (paths relative to out_dir) is a file the project did not write,
    then record them in the folder's manifest. Returns the manifest's path."""
    out_dir = Path(out_dir)
    manifest = read_manifest(out_dir)
    names = list(names)
    for name in names:
        path = out_dir / name.rstrip("/")
        if (path.exists() or path.is_symlink()) and not _listed(name, manifest):
            raise IslamError(
                f"{path} was not written by islam-gtsam (not in {MANIFEST_FILE}); "
                f"move it away or choose another {option} folder"
            )
    if not set(names) <= manifest:
        write_json_atomic(
            out_dir / MANIFEST_FILE,
            {
                "about": "paths islam-gtsam writes in this folder; it never overwrites a path missing here",
                "files": sorted(manifest | set(names)),
            },
        )
    return out_dir / MANIFEST_FILE


def remove_outputs(out_dir: Path) -> list[str]:
    """Delete what the manifest lists (files and project folders), nothing else; the manifest stays."""
    removed = []
    for name in sorted(read_manifest(out_dir)):
        path = out_dir / name.rstrip("/")
        if path.is_dir() and name.endswith("/"):
            shutil.rmtree(path)
        elif path.is_file() or path.is_symlink():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed


# ---------------------------------------------------------------------------------------------- owner
def owner_record() -> dict[str, Any]:
    """Who runs in the folder: pid and host (a later start tells a killed run from a live one)."""
    return {"pid": os.getpid(), "host": socket.gethostname()}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


def _owner_alive(run: dict[str, Any]) -> bool | None:
    """True / False for an owner on this host; None when unknown (another host, or no record)."""
    pid, host = run.get("pid"), run.get("host")
    if not isinstance(pid, int) or host != socket.gethostname():
        return None
    if pid == os.getpid():
        return False  # this very process (a library caller running twice in one folder)
    return _pid_alive(pid)


def remove_stale_temporaries(out_dir: Path, depth: int = 2) -> list[Path]:
    """Remove the temporary files of interrupted atomic writes (.NAME.XXXXXXXX.tmp) under out_dir."""
    removed = []
    folders = [out_dir]
    for _ in range(depth):
        nxt = []
        for folder in folders:
            try:
                entries = list(folder.iterdir())
            except OSError:
                continue
            for entry in entries:
                if entry.is_dir() and not entry.is_symlink():
                    nxt.append(entry)
                elif _TMP_NAME.match(entry.name) and entry.is_file():
                    try:
                        entry.unlink()
                        removed.append(entry)
                    except OSError as exc:
                        log.warning("cannot remove the stale temporary file %s (%s)", entry, exc.strerror)
        folders = nxt
    if removed:
        log.info("removed %d stale temporary file(s) of an interrupted write in %s", len(removed), out_dir)
    return removed


def _read_run_json(out_dir: Path) -> dict[str, Any]:
    try:
        data = json.loads((out_dir / RUN_FILE).read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


# ---------------------------------------------------------------------------------------------- run folder
def prepare_run_folder(out_dir: str | os.PathLike, fingerprint: str, cfg: Any, overwrite: bool = False) -> FolderState:
    """Every check a run makes on its folder before any work (module docstring). Returns the FolderState."""
    out_dir = ensure_writable_dir(out_dir)
    state = FolderState(owner=owner_record())
    previous = _read_run_json(out_dir)
    state.previous = previous
    if previous.get("status") == "running":
        alive = _owner_alive(previous)
        if alive:
            raise IslamError(
                f"{out_dir} is in use by a running islam-gtsam (pid {previous['pid']}); "
                "wait for it or choose another --out"
            )
        who = f"pid {previous['pid']}" if "pid" in previous else "an older version"
        text = (
            f"the previous run in this folder ({who}) stopped during stage '{previous.get('stage', '?')}' "
            "without finishing (killed?); its complete outputs are kept"
        )
        log.warning("%s: %s", out_dir, text)
        state.notes.append(text)
        if _listed(RUN_FILE, read_manifest(out_dir)):
            write_json_atomic(out_dir / RUN_FILE, {**previous, "status": "killed"})
            previous["status"] = "killed"
    remove_stale_temporaries(out_dir)
    if overwrite:
        removed = remove_outputs(out_dir)
        if removed:
            log.info("--overwrite: removed %d earlier output(s) of islam-gtsam from %s", len(removed), out_dir)
        state.previous = previous = {}
    claim_outputs(out_dir, RUN_OUTPUTS)
    _check_matches(out_dir, previous, fingerprint, cfg, state)
    return state


def _check_matches(out_dir: Path, previous: dict[str, Any], fingerprint: str, cfg: Any, state: FolderState) -> None:
    """Refuse a folder whose results belong to other settings, or to more learning than asked for."""
    earlier = previous.get("fingerprint")
    has_learning = (out_dir / LEARNING_DIR).exists()
    if (earlier is not None and earlier != fingerprint) or (has_learning and earlier is None):
        changed = _changed_keys(out_dir, cfg)
        what = f"other settings ({changed})" if changed else "other settings or another sequence"
        raise IslamError(
            f"{out_dir} holds the results of a run with {what}; "
            "give --overwrite to replace them, or choose another --out"
        )
    trainer = out_dir / TRAINER_FILE
    if not trainer.is_file():
        return
    iteration = _trainer_iteration(trainer)
    state.trainer_iteration = iteration
    asked = int(cfg.learning.iterations)
    if iteration > asked:
        raise IslamError(
            f"{out_dir} holds {iteration} imperative iterations, learning.iterations asks for {asked}: "
            f"rerun with -n {iteration} (or more, to continue), give --overwrite to start again, "
            "or choose another --out"
        )


def _trainer_iteration(path: Path) -> int:
    """The iteration of the trainer's resume state; a corrupt file is one line saying what to do."""
    # lazy: learning.checkpoint imports torch and the networks; the commands that only claim a folder
    # (eval -o, loops -o, solve-g2o -o) need neither
    from islam_gtsam.learning.checkpoint import load_checkpoint

    try:
        payload = load_checkpoint(path, "trainer")
        return int(payload["meta"]["iteration"])
    except (IslamError, KeyError, TypeError, ValueError) as exc:
        reason = str(exc).split(";")[0] if isinstance(exc, IslamError) else f"{type(exc).__name__}: {exc}"
        raise IslamError(
            f"{path} is the resume state of an earlier run here and cannot be read ({reason}); "
            "give --overwrite to start the learning over, or choose another --out"
        ) from None


def _changed_keys(out_dir: Path, cfg: Any, limit: int = 4) -> str:
    """'learning.iterations 8 -> 2, ...': the keys where the folder's config.yaml differs from cfg."""
    try:
        old = yaml.safe_load((out_dir / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError):
        return ""
    new = to_dict(cfg)
    diffs = [f"{k} {_short(a)} -> {_short(b)}" for k, a, b in _diff(old, new) if k != "preset"]
    more = f", {len(diffs) - limit} more" if len(diffs) > limit else ""
    return ", ".join(diffs[:limit]) + more


def _diff(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            out += _diff(old.get(key), new.get(key), f"{prefix}{key}.")
        return out
    return [] if old == new else [(prefix.rstrip("."), old, new)]


def _short(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 40 else text[:37] + "..."


# ---------------------------------------------------------------------------------------------- outputs
def write_reference_trajectories(
    out_dir: Path, sequence, trajectories: dict[str, np.ndarray], gt, add_file=None
) -> dict[str, str]:
    """What evo / ORB-SLAM3 / DPVO users expect beside vo.tum ...: the ground truth at the frames as
    groundtruth.tum (when it covers every frame), and for a KITTI odometry sequence the trajectories
    (and the ground truth) as KITTI pose files (row-major 3x4 of cam0 = the body, one line per frame).
    add_file(kind, path) records each file (RunState.add_file). Returns kind -> path."""
    out_dir = Path(out_dir)
    t_ns = np.asarray(sequence.t_ns, dtype=np.int64)
    files: dict[str, str] = {}
    full_gt = gt is not None and len(gt) == len(t_ns) and np.array_equal(np.asarray(gt.t_ns), t_ns)
    if full_gt:
        files["groundtruth"] = str(write_tum(out_dir / "groundtruth.tum", t_ns, gt.T_world_body))
    elif gt is not None:
        log.info("ground truth covers %d of %d frames: no groundtruth.tum", len(gt), len(t_ns))
    if sequence.format == "kitti":  # odometry: body = cam0, what the KITTI devkit and evo_ape kitti read
        for name, T in trajectories.items():
            files[f"kitti_{name}"] = str(write_kitti_poses(out_dir / f"{name.lower()}.kitti", T))
        if full_gt:
            files["kitti_groundtruth"] = str(write_kitti_poses(out_dir / "groundtruth.kitti", gt.T_world_body))
    if add_file is not None:
        for kind, path in files.items():
            add_file(kind, Path(path))
    return files
