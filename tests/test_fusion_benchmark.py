"""benchmarks/fusion.py's own logic: flight start, render cache, loop-edge errors, table, targets;
and the two presets that keep the authors' weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.geometry.lie import se3_exp, so3_exp
from islam_gtsam.paths import data_root

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import fusion  # noqa: E402


# ------------------------------------------------------------------ flight start
def test_flight_start_after_rest_and_short_shakes():
    t = np.arange(0.0, 20.0, 0.005)
    p = np.zeros((len(t), 3))
    shake = (t > 2.0) & (t < 2.4)  # a 0.4 s shake at rest (IMU initialization) is not the flight
    p[shake, 2] = 0.05 * np.sin((t[shake] - 2.0) * 2 * np.pi / 0.4)
    moving = t >= 6.0
    p[moving, 0] = 0.8 * (t[moving] - 6.0)  # 0.8 m/s from 6 s on
    p += np.random.default_rng(0).normal(0, 2e-4, p.shape)  # motion-capture jitter
    assert fusion.flight_start_s(t, p) == pytest.approx(6.0, abs=0.15)


def test_flight_start_zero_when_moving_from_the_first_pose():
    t = np.arange(0.0, 5.0, 0.01)
    p = np.stack([t, np.zeros_like(t), np.zeros_like(t)], 1)
    assert fusion.flight_start_s(t, p) == pytest.approx(0.0, abs=0.11)


@pytest.mark.slow  # reads 20 k ground-truth rows: ~3 s idle, more on a loaded machine
def test_flight_start_on_real_euroc_against_its_recorded_velocity():
    csv = data_root() / "euroc" / "groundtruth" / "V1_03_difficult.csv"
    if not csv.is_file():
        pytest.skip(f"{csv} absent (set ISLAM_DATA)")
    from islam_gtsam.data.trajectory_io import read_euroc_csv

    gt = read_euroc_csv(csv)
    t = (gt.t_ns - gt.t_ns[0]) * 1e-9
    start = fusion.trajectory_flight_start_s(csv)  # from positions only
    speed = np.linalg.norm(gt.v_world, axis=1)  # the file's own velocity: an independent reference
    assert np.median(speed[t < start - 0.5]) < 0.1
    assert np.all(speed[(t > start + 0.2) & (t < start + 1.0)] > 0.1)


# ------------------------------------------------------------------ render cache
def test_render_reuses_a_complete_render_and_resumes_a_partial_one(tmp_path, monkeypatch):
    calls = []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        if "--help" in cmd:  # the probe for synth --jobs
            return type("P", (), {"returncode": 0, "stdout": ""})()
        out = Path(cmd[cmd.index("synth") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "metadata.json").write_text("{}")
        return type("P", (), {"returncode": 0, "stdout": ""})()

    monkeypatch.setattr(fusion.subprocess, "run", fake_run)
    spec = fusion.Spec("tiny", tmp_path / "traj.txt", "euroc", 1.0)
    (tmp_path / "renders" / "done").mkdir(parents=True)
    (tmp_path / "renders" / "done" / "metadata.json").write_text("{}")
    done = fusion.Spec("done", tmp_path / "traj.txt", "euroc", 1.0)
    got = fusion.render_all([spec, done], tmp_path / "renders", sys.executable, jobs=2)
    synth_calls = [c for c in calls if "--help" not in c]
    assert len(synth_calls) == 1 and str(tmp_path / "renders" / "tiny") in synth_calls[0]
    assert got == {"tiny": tmp_path / "renders" / "tiny", "done": tmp_path / "renders" / "done"}
    calls.clear()
    fusion.render_all([spec, done], tmp_path / "renders", sys.executable, jobs=2)
    assert [c for c in calls if "--help" not in c] == []  # both cached now


def test_failed_render_is_reported_not_raised(tmp_path, monkeypatch):
    monkeypatch.setattr(fusion.subprocess, "run", lambda cmd, **kw: type("P", (), {"returncode": 1, "stdout": ""})())
    spec = fusion.Spec("broken", tmp_path / "traj.txt", "euroc", 1.0)
    got = fusion.render_all([spec], tmp_path / "renders", sys.executable, jobs=1)
    assert isinstance(got["broken"], Exception)


# ------------------------------------------------------------------ loop edges
def test_loop_edge_errors_against_ground_truth():
    rng = np.random.default_rng(1)
    T = np.stack([se3_exp(rng.normal(0, 1, 6)) for _ in range(4)])
    T_true = np.linalg.inv(T[0]) @ T[3]
    wrong = T_true.copy()
    wrong[:3, :3] = T_true[:3, :3] @ so3_exp(np.radians([0.0, 3.0, 0.0]))
    wrong[:3, 3] += [0.3, 0.0, 0.4]
    errs = fusion.loop_edge_errors(
        [{"i": 0, "j": 3, "T_bi_bj": T_true.tolist()}, {"i": 0, "j": 3, "T_bi_bj": wrong.tolist()}], T
    )
    assert errs[0] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert errs[1] == pytest.approx((3.0, 0.5), abs=1e-6)


# ------------------------------------------------------------------ table and targets
def _fake_run(folder: Path, vo: float, pvgo: float, kitti: bool = False, returncode: int = 0):
    folder.mkdir(parents=True)
    est = {
        name: {"ate_m": {"rmse": v}, "kitti_drift": {"t_rel_percent": 10 * v, "r_rel_deg_per_100m": v} if kitti else {}}
        for name, v in (("VO", vo), ("IMU", 9.0), ("PVGO", pvgo))
    }
    (folder / "metrics.json").write_text(
        json.dumps({"estimates": est, "sequence": {"num_frames": 7}, "backend": {"converged": True}})
    )
    (folder / "bench.json").write_text(json.dumps({"returncode": returncode, "wall_s": 12.0, "peak_rss_mib": 300.0}))


def test_table_reports_every_sequence_the_means_and_the_targets(tmp_path):
    specs = [
        fusion.Spec("a", Path("a"), "euroc", 1.0),
        fusion.Spec("b", Path("b"), "euroc", 1.0),
        fusion.Spec("k", Path("k"), "kitti", 1.0),
    ]
    _fake_run(tmp_path / "a", vo=0.20, pvgo=0.10)
    _fake_run(tmp_path / "b", vo=0.10, pvgo=0.12)  # worse: must be listed, not hidden
    _fake_run(tmp_path / "k", vo=1.0, pvgo=0.5, kitti=True)
    rows = [fusion.read_row(s, tmp_path / "no-render", tmp_path / s.name) for s in specs]
    assert [r["pvgo"] for r in rows] == [0.10, 0.12, 0.5]
    assert rows[2]["t_rel"] == 5.0 and rows[2]["t_rel_vo"] == 10.0
    table = fusion.format_table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + 3 + 3  # header, 3 sequences, mean + mean per preset
    assert "| b | 7 | 0.100 | 9 | 0.120 | 1.20 |" in table
    mean = next(ln for ln in lines if ln.startswith("| **mean** (3)"))
    assert f"| {np.mean([0.5, 1.2, 0.5]):.2f} |" in mean  # mean of the per-sequence ratios
    verdict = "\n".join(fusion.verdict(rows))
    assert "PVGO below VO on every sequence: no (b)" in verdict
    assert "KITTI PVGO t_rel <= 2.0 %: no (5.00 %)" in verdict
    assert "EuRoC PVGO ATE <= 0.10 m on average: no (0.110 m)" in verdict


def test_failed_run_is_a_row_with_its_reason(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "bench.json").write_text(
        json.dumps({"returncode": 1, "error": "error: boom", "wall_s": 3.0, "peak_rss_mib": 10.0})
    )
    row = fusion.read_row(fusion.Spec("x", Path("x"), "euroc", 1.0), tmp_path, tmp_path / "x")
    assert row["status"] == "failed: error: boom"
    assert "no run stopped with an error: no (x)" in fusion.verdict([row])


# ------------------------------------------------------------------ the authors' weights
@pytest.mark.parametrize(
    "preset, weights", [("euroc_paper", (4.0, 0.1, 2.0, 0.1)), ("kitti_paper", (1.0, 0.1, 10.0, 0.1))]
)
def test_paper_presets_keep_the_authors_weights_and_differ_from_their_preset_only_there(preset, weights):
    paper = load_config(preset)
    b = paper.backend
    assert (b.w_vo, b.w_dv, b.w_imu_rot, b.w_tv) == weights  # DESIGN.md section 2
    assert b.vo_robust == "none"  # the paper's Gaussian C_VO (the euroc preset adds a kernel)
    default = load_config(preset.removesuffix("_paper"))
    keys = (
        "w_vo",
        "w_dv",
        "w_imu_rot",
        "w_tv",
        "w_vo_rot",
        "w_vo_trans",
        "use_covariances",
        "vo_robust",
        "vo_robust_k",
    )
    strip = lambda c: {
        **c.__dict__,
        "preset": None,
        "backend": {k: v for k, v in c.backend.__dict__.items() if k not in keys},
    }
    assert strip(paper) == strip(default)


# ------------------------------------------------------------------ derived weights
def test_white_equivalent_sigmas_match_white_noise_and_an_accumulated_constant_bias():
    import fusion_weights as fw

    dt, T = 0.05, 30.0
    white = fw.white_equivalent_sigmas(
        dt, gyro_density=2e-4, accel_density=3e-3, bias_gyro=0.0, bias_acc=0.0, horizon_s=T
    )
    assert white["imu_rot"] == pytest.approx(2e-4 * np.sqrt(dt))
    assert white["dv"] == pytest.approx(3e-3 * np.sqrt(dt))
    # position increment of white acceleration noise over one interval, by simulation
    rng = np.random.default_rng(0)
    sub = 200
    a = rng.normal(0, 3e-3 / np.sqrt(dt / sub), (20000, sub))
    v = np.cumsum(a, 1) * (dt / sub)
    p = v.sum(1) * (dt / sub)
    assert white["tv"] == pytest.approx(p.std(), rel=0.03)
    # bias only: n intervals of white noise with that sigma add up to the variance of n * b * dt
    bias = fw.white_equivalent_sigmas(dt, 0.0, 0.0, bias_gyro=0.01, bias_acc=0.1, horizon_s=T)
    n = T / dt
    assert np.sqrt(n) * bias["imu_rot"] == pytest.approx(n * 0.01 * dt)
    assert np.sqrt(n) * bias["dv"] == pytest.approx(n * 0.1 * dt)


def test_white_systematic_sigma_pools_runs_and_accumulates_the_mean_over_the_horizon():
    import fusion_weights as fw

    alt = np.tile([[1.0, -1.0], [-1.0, 1.0]], (50, 1))  # zero mean, unit RMS, [100, 2]
    runs = [alt + 0.1, alt - 0.3]
    s = fw.white_systematic_sigma(runs, dt_s=0.1, horizon_s=30.0)
    assert s["white"] == pytest.approx(np.sqrt(np.mean(np.concatenate(runs) ** 2)))
    assert s["systematic"] == pytest.approx(np.sqrt((0.1**2 + 0.3**2) / 2))
    assert s["sigma"] == pytest.approx(np.sqrt(s["white"] ** 2 + 300 * s["systematic"] ** 2))
    assert fw.white_systematic_sigma(runs, 0.1, 0.0)["sigma"] == pytest.approx(s["white"])


def test_inline_weight_sets_with_and_without_a_diagonal_vo():
    import fusion_weights as fw

    label, w = fw.weight_set("paper:1,0.1,10,0.1")
    assert label == "paper" and w["w_vo"] == 1.0 and w["w_vo_rot"] is None and w["w_vo_trans"] is None
    _, w = fw.weight_set("split:42.9,11.5,115,231,735,30.4")
    assert (w["w_vo_rot"], w["w_vo_trans"], w["w_tv"]) == (735.0, 30.4, 231.0)
    with pytest.raises(SystemExit):
        fw.weight_set("bad:1,2,3")


# ------------------------------------------------------------------ the sweep (islam_gtsam/sweep.py)
FAKE_PYTHON = '''#!{python}
"""Stands in for the interpreter the fusion benchmark launches: synth writes a render's metadata.json
(the render named 'flaky' fails once), run writes metrics.json whose ATE depends on the sequence."""
import json, sys
from pathlib import Path
a = sys.argv[1:]
if "--help" in a:
    print("--jobs"); sys.exit(0)
if "synth" in a:
    out = Path(a[a.index("synth") + 1])
    flag = out.parent / (out.name + ".failed_once")
    if out.name == "flaky" and not flag.exists():
        flag.write_text("1"); sys.exit(2)
    out.mkdir(parents=True, exist_ok=True); (out / "metadata.json").write_text("{{}}"); sys.exit(0)
rdir, out = Path(a[a.index("run") + 1]), Path(a[a.index("-o") + 1])
k = len(rdir.name)
est = {{n: {{"ate_m": {{"rmse": v}}, "kitti_drift": {{}}}} for n, v in (("VO", 0.1 * k), ("IMU", 2.0), ("PVGO", 0.05 * k))}}
(out / "metrics.json").write_text(json.dumps({{"estimates": est, "sequence": {{"num_frames": k}}, "backend": {{"converged": True}}}}))
'''


def _table_without_timing(rows):
    """The printed table with the measured columns (wall time, peak memory) blanked."""
    return fusion.format_table([{**r, "wall_s": float("nan"), "peak_mib": float("nan")} for r in rows])


@pytest.mark.slow  # 2 sweeps of 3 sequences, each task a spawned interpreter launching fake renders and runs: ~15 s
def test_sweep_on_1_and_2_workers_gives_the_same_table_and_a_rerun_skips(tmp_path):
    fake = tmp_path / "python"
    fake.write_text(FAKE_PYTHON.format(python=sys.executable))
    fake.chmod(0o755)
    specs = [fusion.Spec(n, tmp_path / "traj.txt", "euroc", 1.0) for n in ("a", "flaky", "ccc")]
    tables = []
    for workers in (1, 2):
        renders, out = tmp_path / f"renders{workers}", tmp_path / f"out{workers}"
        rep = fusion.run_sequences(
            specs, out, renders, str(fake), fusion.REPO, [], False, 2, workers=workers, backend="process"
        )
        assert [r.status for r in rep.results] == ["done"] * 3
        assert rep.by_name()["flaky"].attempts == 2  # its render failed once: retried
        rows = fusion.collect_rows(specs, rep, renders, out)
        assert [r["pvgo"] for r in rows] == pytest.approx([0.05, 0.25, 0.15])
        tables.append(_table_without_timing(rows))
        again = fusion.run_sequences(
            specs, out, renders, str(fake), fusion.REPO, [], False, 2, workers=workers, backend="process"
        )
        assert [r.status for r in again.results] == ["skipped"] * 3
    assert tables[0] == tables[1] and "| flaky | 5 | 0.500 |" in tables[0]


def test_bias_error_is_against_the_absolute_bias(tmp_path):
    """The bias column compares b_hat + B with the true bias: the run's bias_abs_mean, or its bias_mean plus
    the capture's mean bias_hat (frame k: pair k's, the last frame the last pair's)."""
    truth = (np.array([0.1, 0.0, -0.1]), np.array([0.01, 0.0, 0.0]))
    abs_est = {"bias_mean": [0.0] * 6, "bias_abs_mean": [0.1, 0.0, -0.1, 0.01, 0.0, 0.003]}
    acc, gyro = fusion.bias_errors(abs_est, truth)
    assert acc == pytest.approx(0.0) and gyro == pytest.approx(0.003)
    rel = {"bias_mean": [0.05, 0.0, -0.05, 0.005, 0.0, 0.0]}
    b_hat = np.tile([0.05, 0.0, -0.05, 0.005, 0.0, 0.0], (4, 1))
    b_hat[-1] = [0.05, 0.0, -0.05, 0.009, 0.0, 0.0]  # counted twice: frames 3 and 4
    np.savez(tmp_path / "problem.npz", bias_hat=b_hat)
    mean = fusion.problem_bias_hat_mean(tmp_path)
    assert mean[3] == pytest.approx((3 * 0.005 + 2 * 0.009) / 5)
    acc, gyro = fusion.bias_errors(rel, truth, mean)
    assert acc == pytest.approx(0.0, abs=1e-12) and gyro == pytest.approx(abs(0.005 + mean[3] - 0.01))
    acc, _ = fusion.bias_errors(rel, truth)  # no b_hat known: the states alone
    assert acc == pytest.approx(np.linalg.norm([0.05, 0.0, -0.05]))
    assert fusion.problem_bias_hat_mean(tmp_path / "none") is None


def test_edges_the_back_end_switched_off_are_counted_apart():
    """loops.json lists every edge the graph held; one whose candidate the back-end's DCS / GNC rejected
    pulls nothing and is not an accepted edge (KITTI 03 full on d696a50: its one wrong edge at weight 1.5e-9)."""
    T = np.eye(4).tolist()
    loops = {
        "edges": [{"i": 1, "j": 50, "T_bi_bj": T}, {"i": 2, "j": 60, "T_bi_bj": T}],
        "candidates": [
            {"i": 1, "j": 50, "accepted": True},
            {"i": 2, "j": 60, "accepted": False, "rejected_by": "dcs"},
            {"i": 3, "j": 70, "accepted": False, "rejected_by": "pcm"},
        ],
    }
    kept, off = fusion.split_switched_off(loops)
    assert [(e["i"], e["j"]) for e in kept] == [(1, 50)] and [(e["i"], e["j"]) for e in off] == [(2, 60)]
    kept, off = fusion.split_switched_off({"edges": loops["edges"]})  # no candidates: every edge counts
    assert len(kept) == 2 and not off
