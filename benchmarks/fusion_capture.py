"""`islam-gtsam run` that also saves the PVGO problem it solves (problem.npz in the run folder).

    python benchmarks/fusion_capture.py run SEQUENCE -c euroc --loops -o OUT   # same flags as the CLI

The run itself is unchanged (same code path, same outputs); the back-end's input is written as
well, so benchmarks/fusion_weights.py can re-solve it with other weights without the front-end.
Where `islam_gtsam.stages.first_pass` has no `solve` hook (a future refactor), it runs without saving and says so.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("fusion_capture")


def problem_arrays(problem) -> dict[str, np.ndarray]:
    """A PVGOProblem as plain arrays (no pickle): loops as i, j, T [L, 4, 4]."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(problem):  # every array field, also ones later branches add (bias Jacobians)
        value = getattr(problem, f.name)
        if f.name != "loops" and value is not None:
            out[f.name] = np.asarray(value)
    loops = list(getattr(problem, "loops", []))
    out["loop_i"] = np.array([e.i for e in loops], dtype=np.int64)
    out["loop_j"] = np.array([e.j for e in loops], dtype=np.int64)
    out["loop_T"] = np.array([np.asarray(e.T_bi_bj) for e in loops], dtype=np.float64).reshape(-1, 4, 4)
    # an edge without a covariance (isotropic w_vo in the graph) is stored as NaNs
    out["loop_cov"] = np.array(
        [np.full((6, 6), np.nan) if e.covariance is None else np.asarray(e.covariance) for e in loops], dtype=np.float64
    ).reshape(-1, 6, 6)
    return out


def load_problem(path: str | Path, with_loops: bool = True):
    """PVGOProblem from a problem.npz written here."""
    import dataclasses

    from islam_gtsam.backend.problem import LoopEdge, PVGOProblem

    z = np.load(path, allow_pickle=False)
    known = {f.name for f in dataclasses.fields(PVGOProblem)}
    kw = {k: z[k] for k in z.files if not k.startswith("loop_") and k in known}
    if "vo_valid" in kw:
        kw["vo_valid"] = kw["vo_valid"].astype(bool)
    covs = z["loop_cov"] if "loop_cov" in z.files else np.full((len(z["loop_i"]), 6, 6), np.nan)
    if "loop_cov" not in z.files and len(covs):
        log.warning("%s has no loop covariances (an older capture): its loop edges get the isotropic w_vo", path)
    loops = (
        [
            LoopEdge(int(i), int(j), T, None if np.isnan(C).any() else C)
            for i, j, T, C in zip(z["loop_i"], z["loop_j"], z["loop_T"], covs)
        ]
        if with_loops
        else []
    )
    return PVGOProblem(**kw, loops=loops)


def _install(out_dir: Path) -> bool:
    from islam_gtsam.stages import first_pass

    original = getattr(first_pass, "solve", None)
    if original is None:
        log.warning("islam_gtsam.stages.first_pass has no solve: running without saving problem.npz")
        return False

    def solve_and_save(problem, cfg, notes, *args, **kwargs):
        from islam_gtsam.io_utils import atomic_open

        with atomic_open(out_dir / "problem.npz", "wb") as fh:
            np.savez_compressed(fh, **problem_arrays(problem))
        return original(problem, cfg, notes, *args, **kwargs)

    first_pass.solve = solve_and_save
    return True


def main(argv: list[str]) -> None:
    out = None
    for flag in ("-o", "--out"):
        if flag in argv:
            out = Path(argv[argv.index(flag) + 1])
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        _install(out)
    from islam_gtsam.cli import main as cli_main

    cli_main(argv)


if __name__ == "__main__":
    main(sys.argv[1:])
