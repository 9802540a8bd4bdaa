"""PVGO back-end: graph building, GTSAM solvers (LM / iSAM2 / window), the PyPose back-end.

Public entry points (imported lazily so `import islam_gtsam.backend.problem` stays light):
- `solve(problem, backend_cfg) -> PVGOResult`, dispatching on backend_cfg.backend / .solver;
- `build_graph(problem, backend_cfg) -> (NonlinearFactorGraph, Values initial, FactorIndex)`;
- `levenberg_marquardt(graph, values, LMParams)`: the Python-driven LM for any graph;
- `measurement_linearization(problem, backend_cfg, T_world_body, v_world)`: per-factor whitened
  residuals and their Jacobians with respect to each measurement (for the one-step gradient).
"""

from __future__ import annotations

from typing import Any

from islam_gtsam.backend.problem import LoopEdge, PVGOProblem, PVGOResult

_LAZY = {
    "solve": "islam_gtsam.backend.solvers",
    "solve_lm": "islam_gtsam.backend.solvers",
    "solve_isam2": "islam_gtsam.backend.solvers",
    "solve_window": "islam_gtsam.backend.solvers",
    "levenberg_marquardt": "islam_gtsam.backend.solvers",
    "LMParams": "islam_gtsam.backend.solvers",
    "build_graph": "islam_gtsam.backend.graph",
    "FactorIndex": "islam_gtsam.backend.graph",
    "validate_problem": "islam_gtsam.backend.validate",
    "check_graph": "islam_gtsam.backend.validate",
    "measurement_linearization": "islam_gtsam.backend.linearization",
    "MeasurementLinearization": "islam_gtsam.backend.linearization",
}

__all__ = ["LoopEdge", "PVGOProblem", "PVGOResult", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'islam_gtsam.backend' has no attribute {name!r}")
