"""benchmarks/backend.py: one table, GTSAM solvers and PyPose side by side (a script, not a CLI command:
the product does not run benchmarks/)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import backend as backend_benchmark


@pytest.mark.slow
def test_compare_backends_prints_one_table_with_matching_costs(real_data, capsys):
    real_data("euroc/groundtruth/V1_01_easy.csv")
    assert backend_benchmark.main(["--sizes", "12", "--loops", "2", "--sources", "euroc", "--no-pose-graphs"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| euroc N=12")]  # progress: stderr
    assert len(rows) == 8  # 4 solvers, without and with loops (12 frames have no revisit: 0 loops)
    costs = {}
    for line in rows[:4]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        costs[cells[2]] = float(cells[3])
        assert re.match(r"^\d+\.\d+$", cells[4]) and float(cells[5]) > 0  # ATE and time present
    assert set(costs) == {"lm", "isam2", "window", "pypose-lm"}
    assert costs["pypose-lm"] == pytest.approx(costs["lm"], rel=1e-5)  # the table prints 6 digits


def test_the_cli_runs_no_benchmark_script():
    cli = (Path(__file__).resolve().parents[2] / "islam_gtsam" / "cli.py").read_text()
    assert "benchmarks" not in cli and "spec_from_file_location" not in cli
