"""`islam-gtsam compare-backends`: one table, GTSAM solvers and PyPose side by side."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from islam_gtsam.cli import app


@pytest.mark.slow
def test_compare_backends_prints_one_table_with_matching_costs(real_data):
    real_data("euroc/groundtruth/V1_01_easy.csv")
    result = CliRunner().invoke(app, ["compare-backends", "--sizes", "12", "--loops", "2", "--source", "euroc"])
    assert result.exit_code == 0, result.output
    rows = [line for line in result.stdout.splitlines() if line.startswith("| euroc N=12")]  # progress: stderr
    assert len(rows) == 8  # 4 solvers, without and with loops (12 frames have no revisit: 0 loops)
    costs = {}
    for line in rows[:4]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        costs[cells[2]] = float(cells[3])
        assert re.match(r"^\d+\.\d+$", cells[4]) and float(cells[5]) > 0  # ATE and time present
    assert set(costs) == {"lm", "isam2", "window", "pypose-lm"}
    assert costs["pypose-lm"] == pytest.approx(costs["lm"], rel=1e-5)  # the table prints 6 digits


@pytest.mark.parametrize("args, message", [
    (["--sizes", "a,b"], "comma-separated integers"),
    (["--sizes", "1"], ">= 2 frames"),
    (["--source", "tum"], "euroc or kitti"),
    (["--loops", "-1"], "--loops >= 0"),
])
def test_compare_backends_rejects_bad_options(capsys, args, message):
    """One 'error:' line and exit code 1 through the console entry point, no traceback."""
    from islam_gtsam.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["compare-backends", *args])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err
