"""The pipeline's loop record: edges the back-end switches off are marked in loops.json and leave the problem."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem
from islam_gtsam.config import Config
from islam_gtsam.loop.detector import Candidate, LoopDetection, LoopStats
from islam_gtsam.loop.record import LoopRecord
from islam_gtsam.loop.verify import Verification
from islam_gtsam.run_state import LOOPS_FILE, RunState
from islam_gtsam.stages.context import RunContext
from islam_gtsam.stages.loops import loops_after_solve, write_loops


def test_switched_off_edges_are_marked_and_dropped(tmp_path):
    cfg = Config()
    ctx = RunContext(cfg, tmp_path, RunState(tmp_path, tmp_path / "seq", cfg), lambda *a: None)
    T = np.eye(4)
    cands = [
        Candidate(i, i + 60, i, i + 60, 0.3, Verification(i, i + 60, True, "", 50, 40, 0.8, "", T, np.eye(6)))
        for i in range(3)
    ]
    det = LoopDetection(
        [LoopEdge(c.match, c.query, T, np.eye(6)) for c in cands], [], LoopStats(), cands, keyframes=np.arange(70)
    )
    prior = LoopEdge(0, 5, T, np.eye(6))  # an edge the problem had before the loop stage
    ctx.loops = LoopRecord(det, None, np.eye(4), 0.11, offset=1)
    write_loops(ctx)
    problem = PVGOProblem(
        np.ones(69),
        np.tile(T, (69, 1, 1)),
        np.tile(np.eye(3), (69, 1, 1)),
        np.zeros((69, 3)),
        np.zeros((69, 3)),
        loops=[prior, *det.edges],
    )
    solved = SimpleNamespace(
        info={"robust_loops": {"method": "gnc", "weights": [1.0, 1.0, 0.0, 1.0], "switched_off": [2], "edges": []}}
    )
    out = loops_after_solve(ctx, problem, solved)
    assert [(e.i, e.j) for e in out.loops] == [(0, 5), (0, 60), (2, 62)]
    payload = json.loads((tmp_path / LOOPS_FILE).read_text())
    by = {(c["i"], c["j"]): c for c in payload["candidates"]}
    assert by[(1, 61)]["rejected_by"] == "gnc" and by[(1, 61)]["weight"] == 0.0
    assert by[(0, 60)]["accepted"] and by[(0, 60)]["weight"] == 1.0
    assert payload["stats"]["rejected_by"]["gnc"] == 1 and payload["stats"]["accepted"] == 2
    assert any("switched off 1 of 3" in n for n in ctx.notes)
