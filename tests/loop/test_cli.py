"""`islam-gtsam loops` on the real loop pairs: edges printed, JSON written, bad path one line."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from islam_gtsam.cli import app


def test_loops_command_writes_the_edges(real_data, tmp_path):
    """-o is a folder (here an existing one), as for run and eval; on a loop-pair folder the pairs'
    frame gap of 1 is allowed without --set loop.min_frame_gap=1."""
    folder = real_data("euroc/V1_01_easy_loop_pairs")
    out = tmp_path / "existing"
    out.mkdir()
    result = CliRunner().invoke(app, ["loops", str(folder), "--set", "loop.vocabulary_words=100", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "2 loop edges" in result.output and "loop.min_frame_gap=1" in result.output
    record = json.loads((out / "loops.json").read_text())
    assert [(e["i"], e["j"]) for e in record["edges"]] == [(0, 1), (2, 3)]
    assert len(record["edges"][0]["covariance"]) == 6 and record["stats"]["accepted"] == 2


def test_loops_command_bad_path_is_one_line(tmp_path, capsys):
    from islam_gtsam.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["loops", str(tmp_path / "absent")])
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and "folder not found" in err and "Traceback" not in err


def test_loops_output_file_name_still_works(real_data, tmp_path):
    folder = real_data("euroc/V1_01_easy_loop_pairs")
    result = CliRunner().invoke(
        app, ["loops", str(folder), "--set", "loop.vocabulary_words=100", "-o", str(tmp_path / "edges.json")]
    )
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "edges.json").read_text())["stats"]["accepted"] == 2
