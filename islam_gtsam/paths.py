"""Where the real third-party data lives: `ISLAM_DATA`, defaulting to ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """The folder of real data (read in place, never copied into the project)."""
    env = os.environ.get("ISLAM_DATA")
    if env:
        return Path(env).expanduser()
    return _REPO_ROOT.parent / "shared" / "data"


def repo_root() -> Path:
    """The checkout this package runs from (holds configs/ and benchmarks/)."""
    return _REPO_ROOT
