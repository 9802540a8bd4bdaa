"""The pipeline's loop stage on a rendered sequence that revisits its start (islam_gtsam.testing.revisit).

Two runs of the same render, with and without `loop.enabled`: the verified edges land in loops.json,
match the true relative poses, reach the graph, and the PVGO with them is closer to the truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from islam_gtsam.config import SimConfig, load_config
from islam_gtsam.pipeline import LOOPS_FILE, run_sequence

pytestmark = pytest.mark.slow

GAP = 16  # half a lap at 4 Hz
RUN = {
    "data.image_width_px": 376,
    "data.image_height_px": 240,
    "learning.iterations": 0,
    "eval.plots": False,
    "loop.min_frame_gap": GAP,
    "loop.vocabulary_words": 200,
    "loop.vocabulary_samples": 8000,
    # this 4 Hz, 376x240 render's VO errs by 0.35 deg and up to 8 cm (27 % of the 0.29 m step) per frame
    # pair, far worse than the loop checks' default drift model (0.2 deg / 1 cm white): the per-pair sigmas
    # set to what it does (docs/loop.md, Limits: a VO much worse needs larger loop.odometry_* values)
    "loop.odometry_sigma_rot_deg": 0.5,
    "loop.odometry_sigma_trans_m": 0.08,
}


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    """A 1.45-lap circle in a room, 4 Hz stereo + 200 Hz IMU, as an EuRoC folder (47 frames)."""
    import torch

    from islam_gtsam.data.trajectory_io import write_tum
    from islam_gtsam.sim.profiles import camera_preset
    from islam_gtsam.sim.synth import synthesize
    from islam_gtsam.testing.revisit import circle_trajectory

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("loop_circle")
    t_s, T = circle_trajectory(1.45, 8.0, camera_preset("euroc").T_body_cam0)
    write_tum(tmp / "circle.txt", 1_000_000_000_000 + np.round(t_s * 1e9).astype(np.int64), T)
    sim = SimConfig(
        trajectory=str(tmp / "circle.txt"),
        world="room",
        width_px=376,
        height_px=240,
        camera_rate_hz=4.0,
        duration_s=1.45 * 8.0,
        clutter=25,
    )
    return synthesize(tmp / "circle", sim, seed=0)


@pytest.fixture(scope="module")
def runs(circle, tmp_path_factory):
    out = {}
    for enabled in (False, True):
        cfg = load_config("synthetic", {**RUN, "loop.enabled": enabled})
        out[enabled] = run_sequence(circle, cfg, tmp_path_factory.mktemp(f"loops_{enabled}"))
    return out


def test_loop_edges_are_written_and_match_the_truth(runs, circle):
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.geometry.lie import invert_se3
    from islam_gtsam.testing.revisit import rotation_error_deg

    result = runs[True]
    payload = json.loads((result.out_dir / LOOPS_FILE).read_text())
    edges = payload["edges"]
    assert len(edges) >= 8 and payload["stats"]["accepted"] == len(edges)
    truth = open_sequence(circle).groundtruth_at_frames().T_world_body
    for e in edges:
        assert e["j"] - e["i"] >= GAP
        T_true = invert_se3(truth[e["i"]]) @ truth[e["j"]]
        T_est = np.asarray(e["T_bi_bj"])
        assert rotation_error_deg(T_true, T_est) < 2.0, (e["i"], e["j"])
        assert np.linalg.norm(T_true[:3, 3] - T_est[:3, 3]) < 0.12, (e["i"], e["j"])
    assert any("loop closure:" in n for n in result.notes)
    assert "loops" in result.timings and "loops" not in runs[False].timings


def test_loop_edges_reach_the_graph_and_lower_the_pvgo_error(runs):
    with_loops, without = runs[True], runs[False]
    assert with_loops.backend["residuals"]["loop"] > 0.0
    assert without.backend["residuals"]["loop"] == 0.0
    # the front-end is deterministic: the same VO in both runs, only the loop edges differ
    np.testing.assert_allclose(with_loops.trajectories["VO"], without.trajectories["VO"], atol=1e-9)
    assert with_loops.ate_m["PVGO"] < without.ate_m["PVGO"], (with_loops.ate_m, without.ate_m)


def test_loops_json_and_report_list_every_candidate_with_its_check_and_error(runs):
    result = runs[True]
    payload = json.loads((result.out_dir / LOOPS_FILE).read_text())
    cands = payload["candidates"]
    accepted = [c for c in cands if c["accepted"]]
    assert len(accepted) == len(payload["edges"])
    assert all(c["rejected_by"] == "" for c in accepted) and all(c["rejected_by"] for c in cands if not c["accepted"])
    checks = {c["rejected_by"].split(":")[0] for c in cands if not c["accepted"]}
    assert checks <= {
        "bow_score",
        "verification",
        "bidirectional",
        "accuracy",
        "odometry",
        "temporal",
        "per_query",
        "pcm",
        "gnc",
        "dcs",
    }
    # every verified candidate got its error against the ground truth; no accepted edge is wrong
    gt = payload["groundtruth"]
    assert gt["wrong"] == 0 and gt["accepted"] == len(accepted)
    assert all("trans_err_m" in c for c in cands if c["inliers"] is not None and c["T_bi_bj"] is not None)
    assert gt["revisit_queries"] >= 8 and gt["recall"] >= 0.5, gt
    assert all(c["odometry_d2"] is not None for c in accepted)
    report = (result.out_dir / "report.md").read_text()
    assert "## Loop closure" in report and f"**{len(accepted)} accepted**" in report
