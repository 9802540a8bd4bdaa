"""The pipeline glue (islam_gtsam.pipeline): outputs of a whole run, their sanity, status on Ctrl-C.

A tiny clean synthetic sequence (a car on a street, 3 s at 10 Hz, 160 x 64 px, noise-free IMU with
zero bias) is rendered once per session by the project's own simulator; runs use the smoke preset
(12 frames). Forward motion suits the untrained pose network's prior, so most VO edges are valid
and the graph really fuses VO and IMU.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.data.trajectory_io import read_tum
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3
from islam_gtsam.pipeline import (
    build_problem,
    chain_motions,
    default_preset,
    format_table,
    imu_dead_reckoning,
    run_sequence,
)
from islam_gtsam.run_state import TRAJECTORY_FILES

CLEAN_SIM = {
    "sim.profile": "street",
    "sim.camera": "kitti",
    "sim.duration_s": 3.0,
    "sim.width_px": 160,
    "sim.height_px": 64,
    "sim.imu_noise_scale": 0.0,
    "sim.bias0_gyro_sigma": 0.0,
    "sim.bias0_acc_sigma": 0.0,
}
SMALL = {"data.image_width_px": 160, "data.image_height_px": 64}
SMOKE = {"data.format": "auto", **SMALL}


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory) -> Path:
    """A clean synthetic stereo-inertial sequence in EuRoC layout (31 frames), with ground truth."""
    import cv2
    import torch

    from islam_gtsam.sim.synth import synthesize

    torch.set_num_threads(1)  # what the CLI does (--threads 1): oversubscribed threads crawl on 2 cores
    cv2.setNumThreads(1)
    cfg = load_config("synthetic", CLEAN_SIM)
    return synthesize(tmp_path_factory.mktemp("pipeline") / "room_clean", cfg.sim, seed=3)


@pytest.fixture(scope="session")
def smoke_run(tiny_sequence, tmp_path_factory):
    """One complete smoke run (12 frames), shared by the output checks."""
    cfg = load_config("smoke", SMOKE)
    out = tmp_path_factory.mktemp("smoke_run")
    seen: list[tuple[str, int, int]] = []
    result = run_sequence(tiny_sequence, cfg, out, progress=lambda *a: seen.append(a))
    return result, out, seen


# ------------------------------------------------------------------------------- fast units
def test_chain_motions_composes_in_order():
    rng = np.random.default_rng(0)
    from islam_gtsam.geometry.lie import so3_exp

    T = np.stack([make_se3(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3)) for _ in range(4)])
    T0 = make_se3(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    chained = chain_motions(T0, T)
    assert chained.shape == (5, 4, 4)
    np.testing.assert_allclose(chained[0], T0)
    np.testing.assert_allclose(chained[-1], T0 @ T[0] @ T[1] @ T[2] @ T[3], atol=1e-12)
    # relative motions are recovered exactly: the body-frame convention T_bk_bk+1
    np.testing.assert_allclose(invert_se3(chained[2]) @ chained[3], T[2], atol=1e-12)


def test_format_table_reports_relative_change():
    table = format_table({"VO": 2.0, "IMU": 1.0, "PVGO": 0.5}, {"VO": 1.5, "IMU": 1.0, "PVGO": 0.55})
    lines = table.splitlines()
    assert lines[0].startswith("| estimate")
    assert "| VO | 2.000 | 1.500 | -25.0 % |" in lines
    assert "| PVGO | 0.5000 | 0.5500 | +10.0 % |" in lines
    small = format_table({"VO": 0.000812}, {"VO": 0.000740}).splitlines()
    assert "| VO | 0.0008120 | 0.0007400 | -8.9 % |" in small  # 4 significant digits, not 0.0008


def test_default_preset_by_layout(tmp_path):
    (tmp_path / "kitti" / "image_0").mkdir(parents=True)
    (tmp_path / "kitti" / "image_1").mkdir()
    assert default_preset(tmp_path / "kitti") == "kitti"
    (tmp_path / "asl" / "mav0" / "cam0").mkdir(parents=True)
    assert default_preset(tmp_path / "asl") == "euroc"
    (tmp_path / "asl" / "metadata.json").write_text(json.dumps({"generator": "islam-gtsam synth"}))
    assert default_preset(tmp_path / "asl") == "synthetic"
    with pytest.raises(IslamError, match="unknown sequence format"):
        default_preset(tmp_path)


def test_out_dir_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(IslamError, match="is a file"):
        run_sequence(tmp_path, load_config("smoke"), tmp_path / "file")


# ------------------------------------------------------------------------------- whole runs
@pytest.mark.slow
def test_smoke_run_writes_every_output(smoke_run, tiny_sequence):
    result, out, seen = smoke_run
    N = 12
    assert result.status == "complete" and result.num_frames == N
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete"
    for kind in (
        "config",
        "trajectory_VO",
        "trajectory_IMU",
        "trajectory_PVGO",
        "checkpoint_posenet",
        "checkpoint_imu_denoiser",
        "metrics",
        "trajectories",
        "trajectories_3d",
        "ate_over_time",
        "groundtruth",
        "report",
    ):
        assert (out / run["files"][kind]).is_file(), kind
    assert not list(out.rglob("*.tmp")), "a temporary file was left behind"
    # the ground truth at the frames, beside the estimates, for evo_ape tum groundtruth.tum pvgo.tum
    t_gt, T_gt = read_tum(out / "groundtruth.tum")
    assert len(t_gt) == N

    # trajectories: N poses at the frame stamps, first pose the ground truth's
    seq = open_sequence(tiny_sequence, load_config("smoke", SMOKE).data)
    gt = seq.groundtruth_at_frames()
    for filename in TRAJECTORY_FILES.values():
        t_ns, T = read_tum(out / filename)
        np.testing.assert_array_equal(t_ns, seq.t_ns)
        assert T.shape == (N, 4, 4) and np.isfinite(T).all()
        np.testing.assert_allclose(T[0], gt.T_world_body[0], atol=1e-6)

    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["estimates"]) == {"VO", "IMU", "PVGO"}
    for name in ("VO", "IMU", "PVGO"):
        ate = metrics["estimates"][name]["ate_m"]["rmse"]
        assert np.isfinite(ate) and ate >= 0
        assert metrics["estimates"][name]["num_matched"] == N
        assert metrics["ate_rmse_m"][name] == pytest.approx(ate)
    assert metrics["backend"]["converged"] and metrics["backend"]["cost"] <= metrics["backend"]["cost_initial"]
    assert {"read", "vo", "imu", "backend", "eval"} <= set(metrics["speed"]["stages"])
    assert metrics["speed"]["system_fps"] > 0
    assert metrics["provenance"]["git_revision"]

    cfg_back = load_config(out / "config.yaml")
    assert cfg_back.data.max_frames == N and cfg_back.data.image_width_px == 160

    report = (out / "report.md").read_text()
    assert "| PVGO |" in report and "frames/s" in report and "git" in report
    # one progress stream per stage, each ending complete
    stages = {s for s, _, _ in seen}
    assert {"read", "vo", "imu", "backend", "eval"} <= stages
    vo_ticks = [(d, t) for s, d, t in seen if s == "vo"]
    assert vo_ticks[-1] == (N - 1, N - 1)


@pytest.mark.slow
def test_checkpoints_load_back_into_the_models(smoke_run):
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import load_checkpoint, load_into

    _, out, _ = smoke_run
    payload = load_checkpoint(out / "checkpoints" / "posenet.pt", "posenet")
    load_into(
        PoseNet(**{**payload["model_config"], "channels": tuple(payload["model_config"]["channels"])}),
        out / "checkpoints" / "posenet.pt",
        "posenet",
    )
    payload = load_checkpoint(out / "checkpoints" / "imu_denoiser.pt", "imu_denoiser")
    load_into(ImuDenoiser(**payload["model_config"]), out / "checkpoints" / "imu_denoiser.pt", "imu_denoiser")
    assert payload["meta"]["imperative_iterations"] == 2  # the smoke preset's imperative iterations


@pytest.mark.slow
def test_smoke_run_learns_and_keeps_the_before_state(smoke_run, tiny_sequence):
    """The smoke preset runs 2 imperative iterations: trainer outputs, before/after trajectories and table."""
    import csv

    result, out, seen = smoke_run
    assert result.learning["iterations"] == 2 and result.learning["iterations_this_run"] == 2
    run = json.loads((out / "run.json").read_text())
    for kind in ("trainer_checkpoint", "learning_metrics", "trajectory_VO_before", "trajectory_PVGO_before"):
        assert (out / run["files"][kind]).is_file(), kind
    rows = list(csv.DictReader((out / run["files"]["learning_metrics"]).open()))
    assert [int(r["iteration"]) for r in rows] == [0, 1]
    assert all(np.isfinite(float(r["U"])) for r in rows)
    # the alternating schedule trained the pose network, then the denoiser, with real gradients
    assert [r["trained"] for r in rows] == ["vo", "imu"]
    assert float(rows[0]["grad_norm_vo"]) > 0
    assert [d for s, d, t in seen if s == "learning"][-1] == 2
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["ate_rmse_before_learning_m"]) == {"VO", "IMU", "PVGO"}
    assert metrics["learning"]["iterations"] == 2 and "before_learning" in metrics["backend"]
    # the before figures are those of the *_before.tum files, recomputed here from the files
    from islam_gtsam.evaluation import evaluate

    gt = open_sequence(tiny_sequence, load_config("smoke", SMOKE).data).groundtruth_at_frames()
    before = {name: read_tum(out / TRAJECTORY_FILES[name].replace(".tum", "_before.tum")) for name in TRAJECTORY_FILES}
    again = evaluate(gt, before, metrics["alignment"])
    for name in TRAJECTORY_FILES:
        assert again["estimates"][name]["ate_m"]["rmse"] == pytest.approx(metrics["ate_rmse_before_learning_m"][name])
    assert "ATE before" in (out / "report.md").read_text()


@pytest.mark.slow
def test_clean_imu_dead_reckoning_follows_ground_truth(smoke_run, tiny_sequence):
    """Noise-free, bias-free IMU from the true first state: the IMU trajectory is the truth (glue of
    first state, gravity, IMU window and preintegration intervals)."""
    result, _, _ = smoke_run
    seq = open_sequence(tiny_sequence, load_config("smoke", SMOKE).data)
    gt = seq.groundtruth_at_frames().T_world_body
    err_m = np.linalg.norm(result.trajectories["IMU"][:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err_m.max() < 5e-3, err_m
    assert result.ate_m["IMU"] < 5e-3


@pytest.mark.slow
def test_pvgo_not_worse_than_the_worse_input(smoke_run):
    result, out, _ = smoke_run
    # the graph really fuses both: most pairs keep their VO edge
    frontend = json.loads((out / "metrics.json").read_text())["frontend"]
    assert frontend["pairs"] == 11 and frontend["vo_valid_pairs"] >= 8, frontend
    ate = result.ate_m
    assert ate["PVGO"] <= max(ate["VO"], ate["IMU"]) + 1e-9, ate


@pytest.mark.slow
def test_build_problem_with_true_vo_is_solved_to_the_truth(tiny_sequence):
    """The problem the glue builds, fed true VO motions, solves to the ground truth (frames, gravity
    and the conventions of PVGOProblem agree end to end)."""
    from islam_gtsam.backend import solve
    from islam_gtsam.frontend.vo import VOMeasurements
    from islam_gtsam.stages.first_pass import run_imu

    cfg = load_config("smoke", SMOKE)
    seq = open_sequence(tiny_sequence, cfg.data)
    gt = seq.groundtruth_at_frames()
    T = gt.T_world_body
    T_rel = np.stack([invert_se3(T[k]) @ T[k + 1] for k in range(len(T) - 1)])
    K = len(T_rel)
    vo = VOMeasurements(np.diff(seq.t_ns) * 1e-9, T_rel, np.ones(K, bool), np.ones(K), np.ones(K), np.zeros(K))
    _, _, imu_arrays = run_imu(cfg, seq, None, [])
    problem = build_problem(vo, imu_arrays, seq.gravity_world, T[0], gt.v_world[0], False)
    np.testing.assert_allclose(imu_dead_reckoning(problem, cfg)[:, :3, 3], T[:, :3, 3], atol=5e-3)
    solved = solve(problem, cfg.backend)
    assert solved.converged
    np.testing.assert_allclose(solved.T_world_body[:, :3, 3], T[:, :3, 3], atol=2e-3)


@pytest.mark.slow
def test_interrupt_marks_the_folder_and_keeps_complete_files(tiny_sequence, tmp_path):
    cfg = load_config("smoke", SMOKE)

    def interrupt_at_eval(stage: str, done: int, total: int) -> None:
        if stage == "eval":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sequence(tiny_sequence, cfg, tmp_path, progress=interrupt_at_eval)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["status"] == "interrupted" and run["stage"] == "eval"
    assert not (tmp_path / "report.md").exists()  # not listed, not written
    for kind in ("trajectory_VO", "trajectory_IMU", "trajectory_PVGO"):
        t_ns, T = read_tum(tmp_path / run["files"][kind])  # complete and parseable
        assert T.shape == (12, 4, 4)
    assert not list(tmp_path.rglob("*.tmp"))


def test_interrupt_during_vo(real_data, tmp_path):
    cfg = load_config("smoke")
    euroc = real_data("euroc/V1_01_easy_micro")

    def interrupt_in_vo(stage: str, done: int, total: int) -> None:
        if stage == "vo" and done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sequence(euroc, cfg, tmp_path, progress=interrupt_in_vo)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["status"] == "interrupted" and run["stage"] == "vo"
    assert set(run["files"]) == {"config"}
    assert not (tmp_path / "vo.tum").exists()


def test_a_failure_is_recorded(real_data, tmp_path):
    cfg = load_config("smoke", {"data.max_frames": 1})
    with pytest.raises(IslamError, match="at least 2"):
        run_sequence(real_data("euroc/V1_01_easy_micro"), cfg, tmp_path)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["status"] == "failed" and "at least 2" in run["error"]


@pytest.mark.slow
def test_sequence_without_imu_runs_vo_only(tiny_sequence, tmp_path):
    """A KITTI-odometry layout (no IMU) made from the synthetic frames: VO only, back-end skipped."""
    kitti = _as_kitti_odometry(tiny_sequence, tmp_path / "kitti_like", n_frames=6)
    cfg = load_config("kitti", {**SMALL, "learning.iterations": 3})  # learning needs the IMU: skipped, noted
    result = run_sequence(kitti, cfg, tmp_path / "out")
    assert set(result.trajectories) == {"VO"} and result.backend is None
    assert any("no IMU log" in n for n in result.notes)
    assert result.learning["iterations"] == 0 and "skipped" in result.learning["status"]
    assert (tmp_path / "out" / "vo.tum").is_file()
    assert not (tmp_path / "out" / "pvgo.tum").exists() and not (tmp_path / "out" / "imu.tum").exists()
    assert np.isfinite(result.ate_m["VO"])
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["backend"] is None and set(metrics["estimates"]) == {"VO"}


def _as_kitti_odometry(euroc_dir: Path, out: Path, n_frames: int) -> Path:
    """Copy the first frames of a synthetic EuRoC sequence into KITTI odometry layout with poses."""
    import cv2

    seq = open_sequence(euroc_dir)
    for side in ("image_0", "image_1"):
        (out / side).mkdir(parents=True)
    cam = seq.camera
    for k in range(n_frames):
        for side, image in zip(("image_0", "image_1"), seq.stereo(k)):
            cv2.imwrite(str(out / side / f"{k:06d}.png"), image)
    fx, fy, cx, cy, b = cam.fx, cam.fy, cam.cx, cam.cy, seq.baseline_m
    P0 = f"{fx} 0 {cx} 0 0 {fy} {cy} 0 0 0 1 0"
    P1 = f"{fx} 0 {cx} {-fx * b} 0 {fy} {cy} 0 0 0 1 0"
    (out / "calib.txt").write_text(f"P0: {P0}\nP1: {P1}\nP2: {P0}\nP3: {P1}\n")
    t_s = (seq.t_ns[:n_frames] - seq.t_ns[0]) * 1e-9
    (out / "times.txt").write_text("".join(f"{t:.6e}\n" for t in t_s))
    # KITTI poses: cam0 in the first cam0 frame
    T_w_c = seq.groundtruth_at_frames().T_world_body[:n_frames] @ seq.T_body_cam0
    T_c0_c = invert_se3(T_w_c[0]) @ T_w_c
    (out / "poses.txt").write_text("".join(" ".join(f"{v:.9e}" for v in T[:3].ravel()) + "\n" for T in T_c0_c))
    return out


@pytest.mark.slow
def test_real_euroc_without_groundtruth(real_data, tmp_path):
    """The real EuRoC excerpt (stereo + IMU, no ground truth): front-end, back-end, no evaluation."""
    result = run_sequence(
        real_data("euroc/V1_01_easy_micro"), load_config("smoke", {"learning.iterations": 0}), tmp_path
    )
    assert set(result.trajectories) == {"VO", "IMU", "PVGO"} and result.ate_m == {}
    assert result.backend is not None and np.isfinite(result.backend["cost"])
    for _name, filename in TRAJECTORY_FILES.items():
        t_ns, T = read_tum(tmp_path / filename)
        assert T.shape == (12, 4, 4) and np.isfinite(T).all()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["estimates"] == {} and "no ground truth" in metrics["note"]
    report = (tmp_path / "report.md").read_text()
    assert "No ground truth" in report and "( alignment)" not in report
    # without ground truth the estimates are still drawn, and no groundtruth.tum is made up
    assert (tmp_path / "trajectories.png").is_file() and (tmp_path / "trajectories_3d.png").is_file()
    assert not (tmp_path / "groundtruth.tum").exists()
    # no ground truth: the first pose is the origin, levelled by the accelerometer (the first
    # PVGO pose is held there by the prior)
    T0 = result.trajectories["PVGO"][0]
    np.testing.assert_allclose(T0[:3, 3], 0.0, atol=1e-2)
    seq = open_sequence(real_data("euroc/V1_01_easy_micro"))
    f_body = seq.imu.between(int(seq.t_ns[0]), int(seq.t_ns[0]) + int(0.5e9)).accel_m_s2.mean(0)
    up = T0[:3, :3] @ f_body / np.linalg.norm(f_body)
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-2)


def test_gravity_aligned_rotation_levels_a_tilted_body():
    from islam_gtsam.data.sequence import ImuSamples
    from islam_gtsam.geometry.lie import so3_exp
    from islam_gtsam.pipeline import gravity_aligned_rotation

    g = np.array([0.0, 0.0, -9.81])
    for omega in ([0.3, -0.5, 1.0], [np.pi, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.1, 0.0]):
        R_true = so3_exp(np.array(omega))
        f_body = R_true.T @ -g  # specific force of a body at rest
        t = np.arange(100, dtype=np.int64) * 5_000_000
        imu = ImuSamples(t, np.zeros((100, 3)), np.tile(f_body, (100, 1)))
        R = gravity_aligned_rotation(imu, 0, g)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R @ f_body, -g, atol=1e-9)
        # only the unobservable yaw may differ from the truth: roll and pitch agree
        np.testing.assert_allclose(R[2], R_true[2], atol=1e-9)


@pytest.mark.slow
def test_interrupted_learning_resumes_on_rerun(tiny_sequence, tmp_path):
    """Ctrl-C after the first imperative iteration; the same command again continues from the trainer's
    checkpoint instead of starting over, and completes the folder."""
    cfg = load_config("smoke", {**SMOKE, "data.max_frames": 8})

    def interrupt_after_first_iteration(stage: str, done: int, total: int) -> None:
        if stage == "learning" and done == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sequence(tiny_sequence, cfg, tmp_path, progress=interrupt_after_first_iteration)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["status"] == "interrupted" and run["stage"] == "learning"
    assert (tmp_path / "learning" / "trainer.pt").is_file()
    # the learning state of other settings is never resumed
    with pytest.raises(IslamError, match="other settings"):
        run_sequence(tiny_sequence, load_config("smoke", {**SMOKE, "data.max_frames": 9}), tmp_path)

    result = run_sequence(tiny_sequence, cfg, tmp_path)
    assert result.learning["resumed_from"] == 1 and result.learning["iterations"] == 2
    assert result.learning["iterations_this_run"] == 1
    assert json.loads((tmp_path / "run.json").read_text())["status"] == "complete"


@pytest.mark.slow
@pytest.mark.parametrize(
    "backend, solver, name", [("gtsam", "isam2", "isam2"), ("gtsam", "window", "window"), ("pypose", "lm", "pypose-lm")]
)
def test_other_solvers_agree_with_batch_lm(tiny_sequence, tmp_path, backend, solver, name):
    """--backend / --solver reach the back-end; on the same measurements every solver lands on the
    same PVGO trajectory as batch LM."""
    base = {**SMOKE, "data.max_frames": 8, "learning.iterations": 0, "eval.plots": False}
    ref = run_sequence(tiny_sequence, load_config("smoke", base), tmp_path / "lm")
    other = run_sequence(
        tiny_sequence,
        load_config("smoke", {**base, "backend.backend": backend, "backend.solver": solver}),
        tmp_path / name,
    )
    assert other.backend["solver"] == name
    np.testing.assert_allclose(other.trajectories["VO"], ref.trajectories["VO"], atol=1e-9)
    np.testing.assert_allclose(other.trajectories["PVGO"][:, :3, 3], ref.trajectories["PVGO"][:, :3, 3], atol=2e-3)


@pytest.mark.slow
def test_real_kitti_pair_vo_only(real_data, tmp_path):
    """Real KITTI 06 frames 12 -> 13 (no IMU; frame 13 has no right image, which no pair needs):
    VO only, and the stereo scale makes the step as long as the ground truth's."""
    cfg = load_config(
        "kitti",
        {
            "data.start_frame": 1,
            "data.max_frames": 2,
            "data.image_width_px": 640,
            "data.image_height_px": 192,
            "learning.iterations": 0,
        },
    )
    result = run_sequence(real_data("kitti/06_frames"), cfg, tmp_path)
    assert set(result.trajectories) == {"VO"} and result.backend is None
    seq = open_sequence(real_data("kitti/06_frames"), cfg.data)
    T_gt = seq.groundtruth_at_frames().T_world_body
    step_gt = np.linalg.norm(T_gt[1, :3, 3] - T_gt[0, :3, 3])
    step_vo = np.linalg.norm(result.trajectories["VO"][1, :3, 3] - result.trajectories["VO"][0, :3, 3])
    # The scale corrector alone, fed the true rotation and direction, is within 0.5 %
    # (tests/frontend/test_kitti_real_pairs.py); the kitti preset computes the flow at the full
    # working size, where the shipped pose net (with its epipolar refinement) gives -0.6 %.
    rel_err = abs(step_vo - step_gt) / step_gt
    assert rel_err < 0.03, (
        f"VO step {step_vo:.3f} m vs ground truth {step_gt:.3f} m ({100 * (step_vo / step_gt - 1):+.1f} %)"
    )
    # a KITTI run also writes KITTI pose files (cam0 = body), for the devkit and evo_ape kitti
    from islam_gtsam.data.trajectory_io import read_kitti_poses

    np.testing.assert_allclose(read_kitti_poses(tmp_path / "vo.kitti"), result.trajectories["VO"], atol=1e-12)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "groundtruth.kitti"), T_gt, atol=1e-12)


def test_models_come_from_config_then_shipped_then_untrained(tmp_path, monkeypatch):
    """frontend.vo.pose_checkpoint wins; else a shipped checkpoint of the right kind is picked up (by
    name or by its header); else an untrained model. The weights really are the checkpoint's."""
    import torch

    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning import checkpoint
    from islam_gtsam.learning.checkpoint import save_checkpoint

    def posenet_factory(c):
        return PoseNet(**checkpoint.posenet_kwargs(c))

    shipped = tmp_path / "shipped"
    shipped.mkdir()
    monkeypatch.setattr(checkpoint, "SHIPPED_CHECKPOINTS", shipped)
    module, source = checkpoint.load_model("posenet", "", posenet_factory)
    assert source.startswith("untrained")

    torch.manual_seed(1)
    small = PoseNet(channels=(8, 8, 16, 16, 16), hidden=16)
    (shipped / "broken.pt").write_bytes(b"not a checkpoint")  # ignored, with a warning
    save_checkpoint(shipped / "posenet_2026.pt", "posenet", small.state_dict(), small.config)
    module, source = checkpoint.load_model("posenet", "", posenet_factory)
    assert source.endswith("posenet_2026.pt") and module.config["channels"] == [8, 8, 16, 16, 16]
    for name, tensor in small.state_dict().items():
        torch.testing.assert_close(module.state_dict()[name], tensor)

    other = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8)
    given = save_checkpoint(tmp_path / "mine.pt", "posenet", other.state_dict(), other.config)
    module, source = checkpoint.load_model("posenet", str(given), posenet_factory)
    assert source == str(given) and module.config["hidden"] == 8

    wrong_kind = save_checkpoint(tmp_path / "denoiser.pt", "imu_denoiser", {}, {})
    with pytest.raises(IslamError, match="expected 'posenet'"):
        checkpoint.load_model("posenet", str(wrong_kind), posenet_factory)
    with pytest.raises(IslamError, match="does not exist"):
        checkpoint.load_model("posenet", str(tmp_path / "missing.pt"), posenet_factory)


def test_pose_refine_iterations_overrides_the_checkpoint(tiny_sequence):
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.learning.checkpoint import (
        SHIPPED_CHECKPOINTS,
        load_checkpoint,
        load_models,
    )

    shipped = load_checkpoint(SHIPPED_CHECKPOINTS / "posenet.pt", "posenet")["model_config"].get("refine_iterations", 0)
    seq = open_sequence(tiny_sequence)
    for value, expected in ((-1, shipped), (0, 0), (3, 3)):
        cfg = load_config("synthetic", {"frontend.vo.pose_refine_iterations": value})
        assert load_models(cfg, seq.imu is not None, []).posenet.refine_iterations == expected


def test_saved_pose_checkpoint_records_the_refinement_the_run_used(tmp_path):
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.learning.checkpoint import load_checkpoint, save_model

    net = PoseNet(refine_iterations=8, refine_stride=2)
    net.refine_iterations = 0  # as frontend.vo.pose_refine_iterations=0 sets it
    path = save_model(tmp_path, "posenet", net, "test", {"iterations": 3})
    payload = load_checkpoint(path, "posenet")
    assert payload["model_config"]["refine_iterations"] == 0
    assert payload["model_config"]["refine_stride"] == 2
    assert (
        PoseNet(**{**payload["model_config"], "channels": tuple(payload["model_config"]["channels"])}).refine_iterations
        == 0
    )
