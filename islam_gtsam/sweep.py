"""Sweeps: one task per sequence or split, run locally on N workers or on a Ray cluster.

A benchmark suite (fusion, adaptation, half split, back-end) is a list of independent tasks, each
writing into its own output folder. `run_sweep` runs them

- on Ray (`backend='ray'`, or 'auto' when `ray` is importable and more than one worker or a cluster
  is asked for): started in this process with `workers` CPUs, or attached to an existing cluster
  with `address='ray://HOST:PORT'` (or the RAY_ADDRESS environment variable);
- without Ray (`backend='process'`): a local pool of `workers` child processes, one fresh process per
  task (spawned, so a task that crashes its interpreter takes nothing else down);
- in this process, one after another (`backend='inline'`: for debugging; a task that kills the
  interpreter kills the sweep).

Every backend produces the same folders and the same results: the task body (`execute_task`) is one
function that all of them call.

Rules (DESIGN.md section 8):
- a task runs `fn(out_dir, *args, **kwargs)` with `out_dir = out_root / task.name` and returns a
  JSON-serializable result; it writes its own files atomically (islam_gtsam.io_utils);
- when it returns, the runner writes `out_dir/<sweep name>.task.json` (atomically): the task's key,
  its result, attempts and wall time. That file is the task's "finished" mark: a rerun of the sweep
  skips the task and returns the recorded result. A folder whose mark carries another key (other
  arguments) is never overwritten: the task is reported as failed with a one-line reason;
- a task that raises or whose worker dies is retried once (`retries=1`), then reported as failed;
  the sweep goes on with the others. Failed tasks have no mark, so the next rerun tries them again;
- `out_root/<sweep name>.json` summarises the last sweep (status, attempts, error of every task).

On a cluster `out_root` must be a folder every node sees at the same path (NFS or similar), and the
code (this package, the benchmark scripts) must be importable there at the same paths: the runner
passes this process's `sys.path` to the Ray workers as PYTHONPATH.

The API, for a benchmark script (benchmarks/fusion.py is one):

    from islam_gtsam.sweep import Task, run_sweep, add_sweep_arguments, sweep_options

    def one_sequence(out_dir: Path, spec: Spec, ...) -> dict:   # a top-level (picklable) function
        ...                                                     # writes into out_dir, atomically
        return {"ate_m": 0.12}                                  # JSON-serializable

    add_sweep_arguments(parser)                                 # --workers, --address, --backend
    tasks = [Task(spec.name, one_sequence, (spec, ...)) for spec in specs]
    report = run_sweep(tasks, out_root, name="fusion", **sweep_options(args))
    for r in report.results:  # in the order of `tasks`
        r.status  # 'done' | 'skipped' (finished by an earlier run) | 'failed'
        r.result, r.error, r.attempts, r.wall_s, r.out_dir
    report.failed  # the failed ones
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait as mp_wait
from pathlib import Path
from typing import Any, Literal

from islam_gtsam.errors import IslamError
from islam_gtsam.io_utils import _json_default as _io_json_default
from islam_gtsam.io_utils import write_json_atomic

log = logging.getLogger(__name__)

Backend = Literal["auto", "ray", "process", "inline"]
BACKENDS = ("auto", "ray", "process", "inline")
SUMMARY_SUFFIX = ".json"
MARK_SUFFIX = ".task.json"


@dataclass(frozen=True)
class Task:
    """One unit of a sweep.

    name: folder name of the task under out_root (unique in the sweep; letters, digits, ._-).
    fn: a module-level function fn(out_dir: Path, *args, **kwargs) -> JSON-serializable result.
    key: what makes two runs of the task the same (default: a hash of fn's name and the arguments);
        a finished folder with another key is not overwritten.
    """

    name: str
    fn: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    key: str | None = None

    def resolved_key(self) -> str:
        if self.key is not None:
            return self.key
        blob = json.dumps(
            {"fn": f"{self.fn.__module__}.{self.fn.__qualname__}", "args": self.args, "kwargs": self.kwargs},
            sort_keys=True,
            default=_key_default,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _key_default(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {type(obj).__qualname__: dataclasses.asdict(obj)}
    return str(obj)


@dataclass
class TaskResult:
    """What became of one task."""

    name: str
    status: Literal["done", "skipped", "failed"]
    out_dir: Path
    result: Any = None
    error: str = ""
    attempts: int = 0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status in ("done", "skipped")


@dataclass
class SweepReport:
    """The results in the order of the tasks, the backend that ran them and the sweep's wall time."""

    results: list[TaskResult]
    backend: str
    workers: int
    wall_s: float

    @property
    def failed(self) -> list[TaskResult]:
        return [r for r in self.results if not r.ok]

    def by_name(self) -> dict[str, TaskResult]:
        return {r.name: r for r in self.results}


# ------------------------------------------------------------------------------------------ the task body


def mark_path(out_dir: Path, sweep_name: str) -> Path:
    return Path(out_dir) / f"{sweep_name}{MARK_SUFFIX}"


def read_mark(out_dir: Path, sweep_name: str) -> dict | None:
    """The finished mark of a task folder, or None (absent or unreadable: the task runs again)."""
    path = mark_path(out_dir, sweep_name)
    if not path.is_file():
        return None
    try:
        mark = json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("%s is unreadable; the task runs again", path)
        return None
    return mark if isinstance(mark, dict) and mark.get("status") == "done" else None


def execute_task(
    fn: Callable[..., Any], args: tuple, kwargs: dict, out_dir: str, sweep_name: str, key: str, attempt: int
) -> dict:
    """Run one task in this process and write its finished mark; returns the mark.

    Every backend calls this, in whatever process runs the task. A log file of the task's attempt is
    kept in out_dir/<sweep name>.task.log (appended).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / f"{sweep_name}.task.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    t0 = time.perf_counter()
    try:
        log.info("task %s: attempt %d on %s (pid %d)", out.name, attempt, socket.gethostname(), os.getpid())
        result = fn(out, *args, **kwargs)
        mark = {
            "status": "done",
            "name": out.name,
            "key": key,
            "result": result,
            "attempts": attempt,
            "wall_s": time.perf_counter() - t0,
            "host": socket.gethostname(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        # JSON-serializable or it fails here, as a task error, before the mark exists
        mark = json.loads(json.dumps(mark, default=_json_default))
        write_json_atomic(mark_path(out, sweep_name), mark)
        return mark
    finally:
        root.removeHandler(handler)
        handler.close()


def _json_default(obj: Any) -> Any:
    try:
        return _io_json_default(obj)
    except TypeError:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return dataclasses.asdict(obj)
        raise


# ------------------------------------------------------------------------------------------ backends


@dataclass
class _Job:
    index: int
    task: Task
    out_dir: Path
    key: str
    attempt: int = 0
    errors: list[str] = field(default_factory=list)


def _error_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:500]


def _run_inline(jobs: list[_Job], name: str, workers: int, retries: int, finish: Callable) -> None:
    for job in jobs:
        while True:
            job.attempt += 1
            try:
                mark = execute_task(
                    job.task.fn, job.task.args, job.task.kwargs, str(job.out_dir), name, job.key, job.attempt
                )
            except Exception as exc:
                job.errors.append(_error_line(exc))
                log.debug("%s", traceback.format_exc())
                if job.attempt <= retries:
                    log.warning("task %s failed (%s); retrying", job.task.name, job.errors[-1])
                    continue
                finish(job, None)
            else:
                finish(job, mark)
            break


def _child_main(conn, fn, args, kwargs, out_dir, name, key, attempt) -> None:
    """Entry point of a process-pool child: run the task, send ('ok', mark) or ('error', line)."""
    try:
        mark = execute_task(fn, args, kwargs, out_dir, name, key, attempt)
        conn.send(("ok", mark))
    except BaseException as exc:
        conn.send(("error", _error_line(exc), traceback.format_exc()))
    finally:
        conn.close()


def _run_processes(jobs: list[_Job], name: str, workers: int, retries: int, finish: Callable) -> None:
    ctx = multiprocessing.get_context("spawn")
    queue = list(jobs)
    running: dict[Any, tuple[_Job, Any, Any]] = {}  # sentinel -> (job, process, parent end of the pipe)
    messages: dict[int, tuple] = {}

    def start(job: _Job) -> None:
        job.attempt += 1
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_child_main,
            name=f"sweep-{job.task.name}",
            daemon=False,
            args=(child, job.task.fn, job.task.args, job.task.kwargs, str(job.out_dir), name, job.key, job.attempt),
        )
        proc.start()
        child.close()
        running[proc.sentinel] = (job, proc, parent)

    try:
        while queue or running:
            while queue and len(running) < workers:
                start(queue.pop(0))
            conns: dict[Any, tuple[_Job, Any]] = {entry[2]: (entry[0], entry[2]) for entry in running.values()}
            ready = mp_wait(list(running) + list(conns))
            for obj in ready:
                if obj in conns:  # read the message first: a large one would block the child's exit
                    job, pipe = conns[obj]
                    try:
                        messages[job.index] = pipe.recv()
                    except (EOFError, OSError):
                        pass
            for obj in ready:
                if obj not in running:
                    continue
                job, proc, conn = running.pop(obj)
                if not _settle_process(job, proc, conn, messages, retries, finish):
                    queue.insert(0, job)
    finally:
        for _, proc, conn in running.values():  # interrupted: stop the children of this sweep
            proc.terminate()
            proc.join(5)
            conn.close()


def _settle_process(
    job: _Job, proc: Any, conn: Any, messages: dict[int, tuple], retries: int, finish: Callable
) -> bool:
    """A task's process has exited: finish the job with its mark (or None once its retries are spent),
    recording the error; returns False where the job is to be retried."""
    proc.join()
    if job.index not in messages and conn.poll():
        try:
            messages[job.index] = conn.recv()
        except (EOFError, OSError):
            pass
    conn.close()
    msg = messages.pop(job.index, None)
    if msg is not None and msg[0] == "ok":
        finish(job, msg[1])
        return True
    if msg is not None:
        job.errors.append(msg[1])
        log.debug("task %s: %s", job.task.name, msg[2])
    else:
        job.errors.append(f"worker died (exit code {proc.exitcode})")
    if job.attempt <= retries:
        log.warning("task %s failed (%s); retrying", job.task.name, job.errors[-1])
        return False
    finish(job, None)
    return True


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _ray_pythonpath() -> str:
    paths = [p for p in sys.path if p and os.path.isdir(p)]
    if os.environ.get("PYTHONPATH"):
        paths = os.environ["PYTHONPATH"].split(os.pathsep) + paths
    return os.pathsep.join(dict.fromkeys(paths))


def _init_ray(ray: Any, workers: int, address: str | None) -> None:
    """ray.init on the cluster at address, or a local one of `workers` CPUs, with this process's
    PYTHONPATH and data / thread variables in the workers' environment."""
    runtime_env = {
        "env_vars": {
            "PYTHONPATH": _ray_pythonpath(),
            **{
                k: os.environ[k]
                for k in ("ISLAM_DATA", "ISLAM_RENDERS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
                if k in os.environ
            },
        }
    }
    kwargs: dict[str, Any] = {"runtime_env": runtime_env, "log_to_driver": False, "include_dashboard": False}
    if address:
        kwargs["address"] = address
    else:
        kwargs.update(num_cpus=workers, address="local")
    log.info("starting ray (%s)", address or f"local, {workers} CPUs")
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise IslamError(
            f"cannot reach the Ray cluster at {address}: {_error_line(exc)}; "
            "check --address / RAY_ADDRESS or run without it"
        ) from None


def _run_ray(jobs: list[_Job], name: str, workers: int, retries: int, finish: Callable, address: str | None) -> None:
    try:
        import ray
    except ImportError:
        raise IslamError(
            "backend 'ray' needs Ray: pip install 'islam-gtsam[cluster]' (or use --backend process)"
        ) from None
    started = not ray.is_initialized()
    if started:
        _init_ray(ray, workers, address)
    remote = ray.remote(num_cpus=1, max_retries=0)(execute_task)
    pending: dict[Any, _Job] = {}

    def submit(job: _Job) -> None:
        job.attempt += 1
        ref = remote.remote(job.task.fn, job.task.args, job.task.kwargs, str(job.out_dir), name, job.key, job.attempt)
        pending[ref] = job

    try:
        for job in jobs:
            submit(job)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    mark = ray.get(ref)
                except Exception as exc:
                    cause = getattr(exc, "cause", None)
                    job.errors.append(
                        _error_line(cause)
                        if isinstance(cause, BaseException)
                        else f"worker died ({type(exc).__name__})"
                    )
                    if job.attempt <= retries:
                        log.warning("task %s failed (%s); retrying", job.task.name, job.errors[-1])
                        submit(job)
                    else:
                        finish(job, None)
                else:
                    finish(job, mark)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------------------ the runner


def resolve_backend(backend: str, workers: int, address: str | None) -> str:
    """'auto' -> 'ray' when Ray is importable and a cluster or more than one worker is asked for, else
    'process' (one worker needs no Ray: a child process per task gives the same outputs)."""
    if backend not in BACKENDS:
        raise IslamError(f"--backend must be one of {', '.join(BACKENDS)}, got '{backend}'")
    if backend != "auto":
        if address and backend != "ray":
            raise IslamError(f"--address needs the ray backend, not '{backend}'")
        return backend
    if address:
        return "ray"
    return "ray" if workers > 1 and ray_available() else "process"


def run_sweep(
    tasks: Sequence[Task],
    out_root: str | os.PathLike,
    name: str = "sweep",
    workers: int = 1,
    backend: Backend = "auto",
    address: str | None = None,
    retries: int = 1,
) -> SweepReport:
    """Run `tasks`, skipping those finished by an earlier run; returns every task's result in order.

    Args:
        tasks: the tasks (unique names).
        out_root: task folders are out_root/<task name>; the summary is out_root/<name>.json.
        name: the sweep's name: its marks are <name>.task.json, so two sweeps (e.g. 'render' and
            'run') can share task folders.
        workers: tasks at a time (local backends and a local Ray); >= 1.
        backend: 'auto' | 'ray' | 'process' | 'inline' (module docstring).
        address: a Ray cluster ('ray://HOST:PORT', 'auto', 'HOST:PORT'); default $RAY_ADDRESS.
        retries: extra attempts of a failed task (1: retried once).
    """
    _check_tasks(tasks, workers, retries)
    address = address or os.environ.get("RAY_ADDRESS") or None
    chosen = resolve_backend(backend, workers, address)
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results, jobs = _plan(tasks, out_root, name)
    skipped = sum(r is not None and r.status == "skipped" for r in results)
    log.info(
        "sweep %s: %d tasks, %d finished earlier, %d to run on %s (%d workers)",
        name,
        len(tasks),
        skipped,
        len(jobs),
        chosen,
        workers,
    )
    finish = _finisher(results)
    try:
        if jobs:
            if chosen == "ray":
                _run_ray(jobs, name, workers, retries, finish, address)
            elif chosen == "process":
                _run_processes(jobs, name, min(workers, len(jobs)), retries, finish)
            else:
                _run_inline(jobs, name, workers, retries, finish)
    finally:
        _write_summary(out_root, name, chosen, workers, address, time.perf_counter() - t0, results)
    report = SweepReport([r for r in results if r is not None], chosen, workers, time.perf_counter() - t0)
    for r in report.failed:
        log.error("sweep %s: task %s failed: %s", name, r.name, r.error)
    return report


def _check_tasks(tasks: Sequence[Task], workers: int, retries: int) -> None:
    """Errors for a bad worker / retry count and for task names that are not unique plain folder names."""
    if workers < 1:
        raise IslamError(f"--workers must be >= 1, got {workers}")
    if retries < 0:
        raise IslamError(f"retries must be >= 0, got {retries}")
    names = [t.name for t in tasks]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"task names must be unique: {', '.join(dupes)}")
    bad = [n for n in names if not n or n in (".", "..") or os.sep in n or (os.altsep and os.altsep in n)]
    if bad:
        raise ValueError(f"task names must be plain folder names: {bad}")


def _plan(tasks: Sequence[Task], out_root: Path, name: str) -> tuple[list[TaskResult | None], list[_Job]]:
    """Per task: 'skipped' when its folder's mark has the same key, 'failed' when it holds a task with
    other arguments, else a job to run (results[i] None until it finishes)."""
    results: list[TaskResult | None] = [None] * len(tasks)
    jobs: list[_Job] = []
    for i, task in enumerate(tasks):
        out_dir = out_root / task.name
        key = task.resolved_key()
        mark = read_mark(out_dir, name)
        if mark is not None and mark.get("key") == key:
            results[i] = TaskResult(
                task.name, "skipped", out_dir, mark.get("result"), attempts=0, wall_s=float(mark.get("wall_s", 0.0))
            )
        elif mark is not None:
            results[i] = TaskResult(
                task.name,
                "failed",
                out_dir,
                error=(
                    f"{mark_path(out_dir, name)} holds a task with other arguments (key {mark.get('key')}, this one "
                    f"{key}); remove that folder or choose another output folder"
                ),
            )
        else:
            jobs.append(_Job(i, task, out_dir, key))
    return results, jobs


def _finisher(results: list[TaskResult | None]) -> Callable[[_Job, dict | None], None]:
    """The callback the backends call once per job: its mark (None = failed after its retries) becomes
    results[job.index]."""

    def finish(job: _Job, mark: dict | None) -> None:
        if mark is None:
            results[job.index] = TaskResult(
                job.task.name, "failed", job.out_dir, error="; ".join(job.errors), attempts=job.attempt
            )
            log.error("task %s failed after %d attempts: %s", job.task.name, job.attempt, job.errors[-1])
        else:
            done = TaskResult(
                job.task.name,
                "done",
                job.out_dir,
                mark.get("result"),
                attempts=job.attempt,
                wall_s=float(mark.get("wall_s", 0.0)),
            )
            results[job.index] = done
            log.info("task %s done in %.1f s", job.task.name, done.wall_s)

    return finish


def _write_summary(
    out_root: Path,
    name: str,
    chosen: str,
    workers: int,
    address: str | None,
    wall_s: float,
    results: list[TaskResult | None],
) -> None:
    """out_root/<name>.json: the sweep's backend and every finished task's status (written also when
    the sweep is interrupted)."""
    done = [r for r in results if r is not None]
    write_json_atomic(
        out_root / f"{name}{SUMMARY_SUFFIX}",
        {
            "sweep": name,
            "backend": chosen,
            "workers": workers,
            "address": address,
            "wall_s": wall_s,
            "complete": len(done) == len(results),
            "tasks": [
                {"name": r.name, "status": r.status, "attempts": r.attempts, "wall_s": r.wall_s, "error": r.error}
                for r in done
            ],
        },
    )


# ------------------------------------------------------------------------------------------ CLI helpers


def add_sweep_arguments(parser: argparse.ArgumentParser, default_workers: int = 1) -> None:
    """--workers, --address, --backend on a benchmark script's parser."""
    g = parser.add_argument_group("sweep (islam_gtsam/sweep.py, docs/scale.md)")
    g.add_argument(
        "--workers",
        type=int,
        default=default_workers,
        help="tasks (sequences, splits) at a time on this machine (Ray when installed, else processes)",
    )
    g.add_argument(
        "--address",
        default=None,
        help="run on an existing Ray cluster: ray://HOST:PORT (default: $RAY_ADDRESS, else local)",
    )
    g.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="auto: ray when installed and --workers > 1 or --address; process: a local process pool; "
        "inline: in this process, one after another",
    )


def sweep_options(args: argparse.Namespace) -> dict[str, Any]:
    """The run_sweep keyword arguments from add_sweep_arguments' options."""
    return {"workers": args.workers, "address": args.address, "backend": args.backend}
