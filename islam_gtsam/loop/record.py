"""What a run's loops.json reports: the loop stage's detection, its evaluation against ground truth,
and (after the solve) which edges the back-end switched off (backend.robust: gnc / dcs)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from islam_gtsam.loop.detector import detection_to_dict
from islam_gtsam.loop.evaluate import evaluate_candidates


def frame_truth(sequence) -> np.ndarray | None:
    """Ground truth T_world_body [N, 4, 4] at every frame, or None (absent or not covering every frame)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is None or len(gt) != len(sequence) or not np.array_equal(gt.t_ns, sequence.t_ns):
        return None
    return np.asarray(gt.T_world_body, dtype=np.float64)


@dataclass
class LoopRecord:
    """The detection, the truth for its evaluation, and (after the solve) which edges the back-end
    switched off. offset: loop edges the problem had before the loop stage.

    After `after_solve`, `switched_off` is (method, edges switched off, accepted edges before) when the
    back-end reweighted the loop edges, else None.
    """

    detection: Any
    truth: np.ndarray | None
    T_body_cam0: np.ndarray
    baseline_m: float
    offset: int = 0
    evaluation: dict | None = None
    record: dict | None = None
    switched_off: tuple[str, int, int] | None = None
    measurement: str = "pnp"  # loop.measurement of the run
    measurements: dict | None = None  # loop.measurement network: NetworkLoops.as_dict() (loop/network_edges.py)

    def build(self, loop_cfg: Any, stage_seconds: float | None) -> dict:
        """loops.json's record (every candidate, the check that decided it and, with ground truth, its
        error and the revisit precision / recall); kept in self.record."""
        record = detection_to_dict(self.detection)
        if self.truth is not None and self.detection.keyframes is not None:
            ids = self.detection.keyframes
            ev = evaluate_candidates(
                self.detection.candidates, self.truth, self.T_body_cam0, ids, loop_cfg, self.baseline_m
            )
            for entry, err in zip(record["candidates"], ev.pop("errors")):
                if err is not None:
                    entry.update(err)
            self.evaluation = ev
            record["groundtruth"] = ev
        record["stage_seconds"] = stage_seconds
        # how each edge was measured: 'pnp', or with loop.measurement network 'network' / 'pnp-fallback'
        # (and the dropped ones under record['edge_measurements'])
        record["measurement"] = self.measurement
        how = {(m["i"], m["j"]): m["how"] for m in (self.measurements or {}).get("edges", [])}
        for entry in record.get("edges", []):
            entry["measured_by"] = how.get((entry["i"], entry["j"]), "pnp")
        if self.measurements is not None:
            record["edge_measurements"] = self.measurements
        self.record = record
        return record

    def summary(self) -> dict | None:
        """loops.json's record, for report.md."""
        return self.record

    def after_solve(self, problem, solved):
        """Mark the edges the back-end switched off (gnc / dcs) and their weights on the candidates, and
        return the problem without them (so learning and later solves never see them). The caller
        rebuilds and rewrites loops.json when `switched_off` is set."""
        self.switched_off = None
        info = (solved.info or {}).get("robust_loops") if solved is not None else None
        if not info:
            return problem
        accepted = [c for c in self.detection.candidates if c.accepted]
        weights = info["weights"][self.offset : self.offset + len(accepted)]
        off = {k - self.offset for k in info["switched_off"]}
        for n, (c, w) in enumerate(zip(accepted, weights)):
            c.weight = float(w)
            if n in off:
                c.reject(info["method"], f"switched off by the back-end ({info['method']} weight {w:.3g})")
        self.detection.stats.accepted = sum(c.accepted for c in self.detection.candidates)
        self.detection.stats.rejected_by[info["method"]] = len(off)
        self.switched_off = (info["method"], len(off), len(accepted))
        keep = set(range(len(problem.loops))) - set(info["switched_off"])
        return dataclasses.replace(problem, loops=[e for n, e in enumerate(problem.loops) if n in keep])
