"""What an installed package carries: the presets (read without the source checkout), py.typed, the fixtures."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from islam_gtsam.config import PRESETS, load_config, presets_dir

ROOT = Path(__file__).resolve().parents[1]


def test_presets_are_read_from_the_package_and_are_the_top_level_files():
    assert presets_dir() == ROOT / "islam_gtsam" / "configs"
    top = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
    assert top == sorted(p.name for p in presets_dir().glob("*.yaml"))
    for name in top:
        assert (presets_dir() / name).read_bytes() == (ROOT / "configs" / name).read_bytes(), name
    for preset in PRESETS:
        assert load_config(preset).preset == preset


@pytest.mark.slow
def test_the_wheel_ships_the_presets_and_py_typed(tmp_path):
    pytest.importorskip("setuptools", reason="building the wheel offline needs setuptools in this environment")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("islam_gtsam", "factors", "configs"):
        shutil.copytree(ROOT / name, src / name, symlinks=True, ignore=ignore)
    out = tmp_path / "wheel"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)],
        check=True,
        cwd=tmp_path,
        capture_output=True,
    )
    (wheel,) = out.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    with zipfile.ZipFile(wheel) as z:
        for yaml in (ROOT / "configs").glob("*.yaml"):
            assert z.read(f"islam_gtsam/configs/{yaml.name}") == yaml.read_bytes(), yaml.name
    assert "islam_gtsam/py.typed" in names
    assert "islam_gtsam/checkpoints/posenet.pt" in names
