"""DESIGN.md section 3's import rules, enforced on the source (ast, so lazy imports count too).

geometry <- data <- sim, frontend, backend, evaluation <- learning, loop <- stages <- pipeline <- cli
factors:  gtsam + numpy only (never torch, never islam_gtsam)
frontend: never gtsam; only geometry converts between gtsam, numpy and torch
testing:  fixtures for tests and benchmarks; no product unit imports them
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Rank of each top-level unit: a unit may import only units of a strictly lower rank, or itself.
RANK = {
    "errors": 0,
    "paths": 0,
    "__init__": 1,
    "io_utils": 2,
    "devices": 2,
    "config": 3,
    "sweep": 3,
    "geometry": 3,
    "data": 4,
    "sim": 6,
    "frontend": 6,
    "backend": 6,
    "evaluation": 6,
    "learning": 7,
    "loop": 7,
    "pretraining": 8,
    "testing": 8,
    "run_state": 8,
    "viewer": 8,
    "stages": 9,
    "pipeline": 10,
    "demo": 11,
    "online": 11,
    "cli": 12,
}
THIRD_PARTY = ("torch", "gtsam", "pypose")


def _unit(path: Path) -> str:
    rel = path.relative_to(ROOT / "islam_gtsam").with_suffix("").parts
    return rel[0]


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                found.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
            elif node.module:
                found.append((node.lineno, node.module))
    return found


def _target(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "islam_gtsam":
        return parts[1] if len(parts) > 1 else "__init__"
    if parts[0] in THIRD_PARTY + ("factors", "benchmarks", "tests"):
        return parts[0]
    return None


def _package_files() -> list[Path]:
    return sorted((ROOT / "islam_gtsam").rglob("*.py"))


def test_every_unit_has_a_rank() -> None:
    units = {_unit(p) for p in _package_files()}
    assert units <= set(RANK), f"add to RANK (and DESIGN.md): {sorted(units - set(RANK))}"


@pytest.mark.parametrize("path", _package_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_upward_or_sideways_import(path: Path) -> None:
    src = _unit(path)
    bad = []
    for line, module in _imports(path):
        dst = _target(module)
        if dst is None or dst == src or dst in THIRD_PARTY or dst == "factors":
            continue
        if dst in ("benchmarks", "tests") or RANK[dst] >= RANK[src]:
            bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not bad, "\n".join(bad)


def test_factors_need_only_gtsam_and_numpy() -> None:
    bad = [
        f"{p.relative_to(ROOT)}:{line} imports {m}"
        for p in sorted((ROOT / "factors").glob("*.py"))
        for line, m in _imports(p)
        if m.split(".")[0] in ("islam_gtsam", "torch", "pypose")
    ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("unit", ["frontend", "sim"])
def test_torch_side_never_imports_gtsam(unit: str) -> None:
    bad = [
        f"{p.relative_to(ROOT)}:{line} imports {m}"
        for p in sorted((ROOT / "islam_gtsam" / unit).rglob("*.py"))
        for line, m in _imports(p)
        if m.split(".")[0] == "gtsam"
    ]
    assert not bad, "\n".join(bad)


def test_no_product_unit_imports_the_test_fixtures() -> None:
    bad = [
        f"{p.relative_to(ROOT)}:{line} imports {m}"
        for p in _package_files()
        if _unit(p) != "testing"
        for line, m in _imports(p)
        if _target(m) == "testing"
    ]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    """The rules are live: a planted upward import is reported by the same parser."""
    f = tmp_path / "x.py"
    f.write_text("def late():\n    from islam_gtsam.pipeline import run_sequence\n")
    assert [_target(m) for _, m in _imports(f)] == ["pipeline"]
