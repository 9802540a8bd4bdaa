"""Atomic file output and run-folder provenance.

Every output (trajectory, checkpoint, metrics, report) is written to a temporary file in the
same folder and renamed into place, so an interrupted run never leaves a truncated file that
looks complete.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from islam_gtsam import __version__
from islam_gtsam.errors import IslamError

# errno values that mean "this place cannot take the file" rather than a bug
_NO_SPACE = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}
_NO_PERMISSION = {errno.EACCES, errno.EPERM, errno.EROFS}


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary sibling of `path` for writing; rename it onto `path` on success.

    On an exception the temporary file is removed and `path` is left as it was. An OS error of the
    file system (disk full, no permission, read-only), also when it surfaces wrapped by a writer
    such as torch.save's RuntimeError, becomes one IslamError line naming the path and the reason.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        # mkstemp creates 0600; give the file the mode an ordinary open() would (0666 & ~umask)
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        os_error = None if isinstance(exc, (IslamError, KeyboardInterrupt)) else _os_error_in_chain(exc)
        if os_error is not None:
            raise write_error(path, os_error) from None
        raise


def _os_error_in_chain(exc: BaseException | None) -> OSError | None:
    """The file-system OSError behind `exc` (itself, or its __cause__ / __context__ chain), if any."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno is not None:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def write_error(path: str | os.PathLike, exc: OSError, option: str = "--out") -> IslamError:
    """One line for an OSError met while writing `path`: what happened and what to do."""
    path = Path(path)
    reason = exc.strerror or type(exc).__name__
    if exc.errno in _NO_SPACE:
        return IslamError(
            f"cannot write {path}: {reason} (disk full?); free space on that disk or choose "
            f"another {option}; files written before are complete, a rerun resumes"
        )
    if exc.errno in _NO_PERMISSION:
        return IslamError(f"cannot write {path}: {reason}; choose a writable {option} folder")
    return IslamError(f"cannot write {path}: {reason}")


def ensure_writable_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """Create folder `path` (with parents) and check a file can be created in it, before any work.

    A path that is a file, a folder that cannot be created, or one that cannot take a file
    (read-only, no permission, disk full) is an IslamError naming the path, the reason and `option`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise IslamError(f"output path {path} is a file; give a folder for {option}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".islam-gtsam-write-test.", suffix=".tmp", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise write_error(path, exc, option) from None
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` atomically and return the path."""
    with atomic_open(path, "w") as handle:
        handle.write(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, data: Any) -> Path:
    """Write `data` as indented JSON (numpy scalars and arrays converted) atomically."""
    return write_text_atomic(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def git_revision(repo_dir: str | os.PathLike | None = None) -> str:
    """The git revision of the package checkout (with '-dirty'), or 'unknown' outside git."""
    repo_dir = Path(repo_dir) if repo_dir else Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(repo_dir), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        return rev or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict[str, str]:
    """Package version and git revision, recorded in every run folder."""
    return {"package_version": __version__, "git_revision": git_revision()}
