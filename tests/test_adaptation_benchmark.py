"""benchmarks/adaptation.py's own logic: gaps, sequences, splits, reading a run folder, the tables."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import adaptation  # noqa: E402 (benchmarks/ is put on the path first)


def test_local_gaps_are_sim_options_that_exist():
    from islam_gtsam.config import load_config

    for name in adaptation.GAPS:
        gaps = adaptation.gap_args(name, sys.executable)
        assert gaps["euroc"] == gaps["kitti"] and gaps["euroc"][0] == name
        args = gaps["euroc"][1]
        overrides = dict(a.split("=", 1) for a in args[1::2])
        cfg = load_config("synthetic", overrides)  # an unknown key would raise
        for key, value in overrides.items():
            assert float(getattr(cfg.sim, key.split(".")[1])) == pytest.approx(float(value))


def test_tiers_cover_both_datasets_with_distinct_world_seeds():
    for tier, (min_n, min_s) in {"quick": (3, 10.0), "full": (6, 30.0)}.items():
        specs = adaptation.specs_for(tier, {d: ("local-photo", ()) for d in ("euroc", "kitti")})
        assert len(specs) >= min_n and {s.preset for s in specs} == {"euroc", "kitti"}
        assert all(s.duration_s >= min_s for s in specs)
        assert len({s.seed for s in specs}) == len(specs) and min(s.seed for s in specs) >= 100
        assert len({s.name for s in specs}) == len(specs)
        assert all("local-photo" in s.name for s in specs)


def test_gap_args_follow_the_spec_arguments():
    spec = adaptation.specs_for("quick", {d: ("x", ("--gap", "x")) for d in ("euroc", "kitti")})[0]
    args = spec.synth_args()
    assert args[-2:] == ["--gap", "x"] and "--trajectory" in args


def test_the_real_gap_gives_each_dataset_its_own_synth_preset():
    from islam_gtsam.sim.gap import GAP_PRESETS

    gaps = adaptation.gap_args("real", sys.executable)
    assert gaps == {"euroc": ("euroc_real", ("--gap", "euroc_real")), "kitti": ("kitti_real", ("--gap", "kitti_real"))}
    assert all(g[0] in GAP_PRESETS for g in gaps.values())
    specs = adaptation.specs_for("quick", gaps)
    for s in specs:
        want = "euroc_real" if s.preset == "euroc" else "kitti_real"
        assert s.synth_args()[-2:] == ["--gap", want] and s.name.endswith(want)
    # a named synth preset goes to every render
    one = adaptation.gap_args("strong", sys.executable)
    assert one["euroc"] == one["kitti"] == ("strong", ("--gap", "strong"))
    assert adaptation.DEFAULT_GAP == "real"


def test_half_splits_swap_the_halves():
    assert adaptation.halves(["a"]) == []
    assert adaptation.halves(["a", "b"]) == [(["a"], ["b"]), (["b"], ["a"])]
    assert adaptation.halves(["a", "b", "c"]) == [(["a"], ["b", "c"]), (["b", "c"], ["a"])]


def _fake_run(d: Path, before: dict, after: dict, curve: list[tuple]) -> None:
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps({"ate_rmse_m": after, "ate_rmse_before_learning_m": before}))
    (d / "bench.json").write_text(json.dumps({"returncode": 0, "wall_s": 12.0, "peak_rss_mib": 900.0}))
    (d / "learning").mkdir()
    lines = ["iteration,trained,U,ate_vo_m,ate_imu_m,ate_pvgo_m,step_fraction"]
    lines += [f"{i},{t},{u},{vo},1.0,{vo},{f}" for i, (t, u, vo, f) in enumerate(curve)]
    (d / "learning" / "metrics.csv").write_text("\n".join(lines) + "\n")


def test_read_run_and_tables(tmp_path):
    d = tmp_path / "run"
    _fake_run(
        d,
        {"VO": 0.2, "IMU": 1.0, "PVGO": 0.2},
        {"VO": 0.1, "IMU": 1.0, "PVGO": 0.25},
        [("vo", 0.5, 0.2, 1.0), ("imu", 0.4, 0.15, 0.0), ("vo", 0.3, 0.12, 0.5)],
    )
    r = adaptation.read_run(d)
    assert r["status"] == "ok" and r["before"]["VO"] == 0.2 and r["after"]["PVGO"] == 0.25
    assert [c["VO"] for c in r["curve"]] == [0.2, 0.15, 0.12] and r["U"] == (0.5, 0.3)
    assert r["steps"] == "1 full, 1 part, 1 rejected"
    row = {"sequence": "MH_01", "preset": "euroc", "mode": "epipolar", "variant": "safe", "lr": 3e-6, **r}
    text = adaptation.table_a([row], "t")
    assert "-50.0 %" in text and "+25.0 %" in text and "yes: MH_01" in text  # PVGO got worse: reported
    assert "0.200 0.150 0.120 0.100" in adaptation.table_curves([row])
    v = adaptation.verdict([row], [], [])
    assert "(a) VO -50.0 % (target -20 %: met)" in v[0] and "worst VO/PVGO +25.0 %" in v[0]


def test_a_missing_run_reads_as_not_run(tmp_path):
    r = adaptation.read_run(tmp_path / "absent")
    assert r["status"] == "not run" and r["curve"] == []


def test_the_demo_renders_with_the_benchmarks_local_gap():
    from islam_gtsam.demo import DEMO_GAP

    assert adaptation.GAPS["local-photo-imu"] == DEMO_GAP


def test_every_variant_sets_the_safe_step_explicitly():
    # the config default changed once (learning.safe_step true): a variant that relied on it measured
    # the safe step under the name adam
    for name, overrides in adaptation.VARIANTS.items():
        assert "learning.safe_step" in overrides, name
    assert adaptation.VARIANTS["adam"]["learning.safe_step"] is False
