"""The forward/backward (bidirectional) loop check on the rendered revisit sequence of
tests/loop/test_detect_synthetic.py (same sequence and LoopConfig), with the check on and off:
edges, their errors against the truth, revisit recall, the check's rejections and cost, and the
PVGO's ATE with the edges (the VO drifting 1 deg of yaw per frame pair, as in the test).

    PYTHONPATH=. .venv/bin/python benchmarks/loop_bidirectional.py

Times are wall clock (ms per forward verification / per check) and process CPU (whole detection);
on a shared machine they are noisy.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from islam_gtsam.backend import solve
    from islam_gtsam.config import BackendConfig
    from islam_gtsam.data.sequence import GroundTruth
    from islam_gtsam.evaluation.metrics import ate
    from islam_gtsam.geometry.lie import se3_exp
    from islam_gtsam.loop import detect_loops
    from islam_gtsam.testing.problems import (
        SyntheticNoise,
        make_problem_from_groundtruth,
    )
    from islam_gtsam.testing.revisit import revisit_sequence, rotation_error_deg
    from tests.loop.test_detect_synthetic import CFG, GAP

    rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
    truth = GroundTruth(rs.sequence.t_ns, rs.T_world_body, rs.v_world)
    noise = SyntheticNoise(vo_rot_rad=0.01, vo_trans_m=0.02, imu_rot_rad=0.01, imu_dp_m=0.02, imu_dv_m_s=0.05)
    problem, _ = make_problem_from_groundtruth(truth, noise=noise, seed=0)
    problem = dataclasses.replace(problem, T_vo=problem.T_vo @ se3_exp(np.array([0, 0, np.radians(1.0), 0, 0, 0])))
    bcfg = BackendConfig()
    ate_none = ate(rs.T_world_body, solve(problem, bcfg).T_world_body)[0]["rmse"]
    strict = {int(q) for _, q in rs.true_revisits(GAP, radius_m=0.5, angle_deg=25.0)}
    print(f"PVGO ATE without loops: {ate_none:.3f} m")
    print(
        "| check | edges | median err deg / cm | worst edge: err deg / cm | recall | rejected (bidirectional) "
        "| ms / verification | ms / check | detection CPU s | PVGO ATE m |"
    )
    print("|---|---:|---|---|---:|---:|---:|---:|---:|---:|")
    for on in (True, False):
        det = detect_loops(rs.sequence, dataclasses.replace(CFG, bidirectional_check=on))
        rot = np.array([rotation_error_deg(rs.relative_pose(e.i, e.j), e.T_bi_bj) for e in det.edges])
        trans = np.array([np.linalg.norm(rs.relative_pose(e.i, e.j)[:3, 3] - e.T_bi_bj[:3, 3]) for e in det.edges])
        k = int(np.argmax(rot))
        recall = len({e.j for e in det.edges} & strict) / len(strict)
        rejected = [
            f"({c.match}, {c.query}): {c.bidirectional.rot_deg:.2f} deg, d2 {c.bidirectional.d2:.0f}"
            for c in det.candidates
            if c.rejected_by == "bidirectional"
        ]
        ate_loops = ate(rs.T_world_body, solve(dataclasses.replace(problem, loops=det.edges), bcfg).T_world_body)[0]
        st = det.stats
        print(
            f"| {'on' if on else 'off'} | {len(det.edges)} | {np.median(rot):.2f} / {100 * np.median(trans):.1f} | "
            f"({det.edges[k].i}, {det.edges[k].j}): {rot[k]:.2f} / {100 * trans[k]:.1f} | {recall:.2f} | "
            f"{len(rejected)} {'; '.join(rejected)} | {st.ms_verify_per_candidate:.1f} | "
            f"{st.ms_bidirectional_per_check:.1f} ({st.bidirectional_checked} checks) | {st.cpu_s:.1f} | "
            f"{ate_loops['rmse']:.3f} |"
        )


if __name__ == "__main__":
    main()
