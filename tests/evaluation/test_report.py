"""`evaluate` with several estimates, metrics.json and plots, and the `islam-gtsam eval` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from islam_gtsam.cli import main
from islam_gtsam.data.trajectory_io import Trajectory, read_trajectory, write_tum
from islam_gtsam.errors import IslamError
from islam_gtsam.evaluation import evaluate, format_table
from islam_gtsam.evaluation.metrics import ate
from islam_gtsam.evaluation.plots import choose_plane
from islam_gtsam.evaluation.report import estimate_names
from islam_gtsam.geometry.lie import make_se3, so3_exp

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def perturbed(gt: Trajectory, rng, every: int, noise_m: float, name: str, scale: float = 1.0) -> Trajectory:
    """A lower-rate estimate: every `every`-th pose, positions scaled and jittered."""
    T = gt.T_world_body[::every].copy()
    T[:, :3, 3] = scale * T[:, :3, 3] + rng.normal(scale=noise_m, size=(T.shape[0], 3))
    T[:, :3, :3] = T[:, :3, :3] @ so3_exp(rng.normal(scale=1e-3, size=(T.shape[0], 3)))
    return Trajectory(T, gt.t_ns[::every], name=name)


@pytest.mark.data
def test_evaluate_several_estimates_writes_metrics_and_plots(tmp_path, real_data, rng):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.csv")
    estimates = {
        "VO": perturbed(gt, rng, 2, 0.10, "VO"),
        "IMU": perturbed(gt, rng, 1, 0.30, "IMU"),
        "PVGO": perturbed(gt, rng, 2, 0.02, "PVGO"),
    }
    report = evaluate(gt, estimates, "se3", out_dir=tmp_path / "run")
    m = report["estimates"]
    assert list(m) == ["VO", "IMU", "PVGO"]
    assert m["VO"]["num_matched"] == m["VO"]["num_poses"] == len(estimates["VO"])
    assert m["PVGO"]["ate_m"]["rmse"] < m["VO"]["ate_m"]["rmse"] < m["IMU"]["ate_m"]["rmse"]
    # Isotropic 3-D noise of sigma: the RMSE is about sqrt(3) sigma.
    assert m["VO"]["ate_m"]["rmse"] == pytest.approx(np.sqrt(3) * 0.10, rel=0.1)
    # A 58 m flight has no 100 m KITTI segment, but has TartanAir's 5..40 m ones.
    assert m["VO"]["kitti_drift"]["t_rel_percent"] is None
    assert m["VO"]["rme"]["t_rel_percent"] > 0 and m["VO"]["rpe"]["num_pairs"] > 0

    on_disk = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert on_disk["estimates"]["PVGO"]["ate_m"] == pytest.approx(m["PVGO"]["ate_m"])
    assert on_disk["provenance"]["package_version"] and on_disk["alignment"] == "se3"
    for name in ("trajectories.png", "trajectories_3d.png", "ate_over_time.png"):
        assert (tmp_path / "run" / name).read_bytes()[:8] == PNG_MAGIC
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "ate_over_time.png",
        "metrics.json",
        "trajectories.png",
        "trajectories_3d.png",
    ]
    table = format_table(report)
    assert "PVGO" in table and f"{m['PVGO']['ate_m']['rmse']:.4g}" in table


@pytest.mark.data
def test_evaluate_accepts_arrays_and_groundtruth(real_data, rng):
    gt = read_trajectory(real_data("peers/kitti") / "KITTI_00_gt.txt")
    est = gt.T_world_body.copy()
    est[:, :3, 3] += rng.normal(scale=0.5, size=(len(gt), 3))
    report = evaluate(gt.T_world_body, {"noisy": est}, "none", plots=False)
    assert report["estimates"]["noisy"]["association"] == "index"
    assert report["estimates"]["noisy"]["ate_m"]["rmse"] == pytest.approx(ate(gt.T_world_body, est)[0]["rmse"])
    # The KITTI drift of 0.5 m jitter over 100-800 m segments is a fraction of a percent, not None.
    assert 0 < report["estimates"]["noisy"]["kitti_drift"]["t_rel_percent"] < 1.0


@pytest.mark.data
def test_sim3_report_recovers_scale(real_data, rng):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    est = perturbed(gt, rng, 1, 0.0, "mono", scale=0.4)
    report = evaluate(gt, {"mono": est}, "sim3", plots=False)
    assert report["estimates"]["mono"]["alignment"]["scale"] == pytest.approx(2.5, rel=1e-3)
    assert report["estimates"]["mono"]["ate_m"]["rmse"] < 0.01
    assert report["estimates"]["mono"]["rme"]["scale"] == pytest.approx(1.0, rel=1e-3)


@pytest.mark.data
def test_evaluate_rejects_bad_requests(real_data):
    gt = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt")
    with pytest.raises(IslamError, match="unknown alignment"):
        evaluate(gt, {"x": gt}, "affine")
    with pytest.raises(IslamError, match="at least one estimated"):
        evaluate(gt, {})


@pytest.mark.data
def test_auto_plane_drops_the_axis_of_least_motion(real_data):
    kitti = read_trajectory(real_data("peers/kitti") / "KITTI_00_gt.txt").T_world_body[:, :3, 3]
    euroc = read_trajectory(real_data("euroc/groundtruth") / "V1_01_easy.txt").T_world_body[:, :3, 3]
    assert choose_plane(kitti) == (0, 2)  # KITTI's world is cam0: y points down
    assert choose_plane(euroc) == (0, 1)
    assert choose_plane(kitti, "xy") == (0, 1)
    with pytest.raises(IslamError, match="unknown plot plane"):
        choose_plane(kitti, "top")


def test_estimate_names_are_unique(tmp_path):
    from pathlib import Path

    names = estimate_names([Path("a/est.txt"), Path("b/est.txt"), Path("c.txt"), Path("c.txt")])
    assert names == ["a/est", "b/est", "c", "c#2"]


@pytest.mark.data
def test_cli_eval_prints_the_table_and_writes_outputs(tmp_path, real_data, capsys):
    folder = real_data("peers/kitti")
    with pytest.raises(SystemExit) as info:
        main(
            [
                "eval",
                str(folder / "KITTI_00_gt.txt"),
                str(folder / "KITTI_00_ORB.txt"),
                str(folder / "KITTI_00_SPTAM.txt"),
                "--out",
                str(tmp_path / "out"),
            ]
        )
    assert info.value.code == 0
    out = capsys.readouterr().out
    orb_line = next(line for line in out.splitlines() if line.startswith("KITTI_00_ORB"))
    sptam_line = next(line for line in out.splitlines() if line.startswith("KITTI_00_SPTAM"))
    assert " 1.303 " in orb_line and " 3.738 " in sptam_line
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["estimates"]["KITTI_00_ORB"]["ate_m"]["rmse"] == pytest.approx(1.3034497, abs=1e-6)
    assert (tmp_path / "out" / "trajectories.png").exists()


def test_cli_eval_on_tum_files_with_sim3(tmp_path, rng, capsys):
    n = 400
    t_ns = 1_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_000
    R = so3_exp(np.cumsum(rng.normal(scale=0.02, size=(n, 3)), 0))
    T_gt = make_se3(R, np.cumsum(rng.normal(scale=0.2, size=(n, 3)), 0))
    T_est = T_gt.copy()
    T_est[:, :3, 3] *= 3.0
    write_tum(tmp_path / "gt.txt", t_ns, T_gt)
    write_tum(tmp_path / "est.txt", t_ns[::2] + 2_000_000, T_est[::2])  # 2 ms later, half rate
    with pytest.raises(SystemExit) as info:
        main(
            [
                "eval",
                str(tmp_path / "gt.txt"),
                str(tmp_path / "est.txt"),
                "--align",
                "sim3",
                "--no-plots",
                "--out",
                str(tmp_path / "o"),
            ]
        )
    assert info.value.code == 0
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())["estimates"]["est"]
    assert metrics["num_matched"] == n // 2 and metrics["association"] == "timestamps"
    assert metrics["alignment"]["scale"] == pytest.approx(1 / 3, rel=1e-9)
    assert metrics["ate_m"]["rmse"] < 1e-9
    assert not (tmp_path / "o" / "trajectories.png").exists()


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["missing_gt.txt", "missing_est.txt"], "does not exist"),
        (["{gt}", "{gt}", "--align", "scale"], "unknown alignment 'scale'"),
        (["{gt}", "{gt}", "--format", "g2o"], "unknown trajectory format 'g2o'"),
    ],
)
def test_cli_eval_bad_input_is_one_line_and_exit_1(tmp_path, capsys, args, fragment):
    gt = tmp_path / "gt.txt"
    write_tum(gt, np.arange(5, dtype=np.int64) * 10**8, np.tile(np.eye(4), (5, 1, 1)))
    args = [a.format(gt=gt) for a in args]
    with pytest.raises(SystemExit) as info:
        main(["eval", *args])
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and fragment in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_evaluate_with_config_uses_its_settings(rng):
    from islam_gtsam.config import load_config
    from islam_gtsam.evaluation import evaluate_with_config

    cfg = load_config(None, {"eval.ate_alignment": "sim3", "eval.rpe_delta_frames": "3", "eval.plots": "false"})
    T = make_se3(so3_exp(rng.normal(scale=0.1, size=(60, 3))), np.cumsum(rng.normal(size=(60, 3)), 0))
    est = T.copy()
    est[:, :3, 3] *= 2.0
    report = evaluate_with_config(T, {"x": est}, cfg.eval)
    assert report["alignment"] == "sim3" and report["estimates"]["x"]["rpe"]["delta_frames"] == 3
    assert report["estimates"]["x"]["alignment"]["scale"] == pytest.approx(0.5)


def test_diverged_estimate_is_a_one_line_error(rng):
    T = make_se3(so3_exp(rng.normal(size=(10, 3))), rng.normal(size=(10, 3)))
    bad = T.copy()
    bad[4:, 0, 3] = np.nan
    with pytest.raises(IslamError, match="'VO' has 6 non-finite poses of 10 \\(first at index 4\\)"):
        evaluate(T, {"VO": bad})
