"""`synthesize` end to end: EuRoC layout read back by the project's reader, determinism, resume,
real IMU, KITTI trajectories, the CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.cli import main
from islam_gtsam.config import SimConfig
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.data.euroc import read_asl_yaml
from islam_gtsam.data.trajectory_io import read_euroc_csv, read_kitti_poses
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, so3_log
from islam_gtsam.sim.profiles import camera_preset
from islam_gtsam.sim.synth import make_plan, render_frame, synthesize
from islam_gtsam.sim.writer import read_depth_png, read_flow_png

SMALL = SimConfig(width_px=96, height_px=64, duration_s=0.5, depth=True, flow=True, clutter=10)


@pytest.fixture(scope="module")
def room_seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "room"
    return synthesize(out, SMALL, seed=3)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "metadata.json"
    }


def test_output_reads_back_as_a_euroc_sequence(room_seq):
    seq = open_sequence(room_seq)
    plan = make_plan(SMALL, 3)
    assert len(seq) == len(plan.frame_t_ns) == 11
    np.testing.assert_array_equal(seq.t_ns, plan.frame_t_ns)
    assert seq.metadata.get("resampled") is False  # rectified, distortion-free: used as written
    assert seq.camera.width_px == 96 and seq.camera.height_px == 64
    assert seq.camera.fx == pytest.approx(plan.camera.fx, rel=1e-6)
    assert seq.baseline_m == pytest.approx(0.11, abs=1e-9)
    np.testing.assert_allclose(seq.T_body_cam0, camera_preset("euroc").T_body_cam0, atol=1e-9)
    assert seq.imu.rate_hz == pytest.approx(200.0)
    assert seq.imu.t_ns[0] <= seq.t_ns[0] and seq.imu.t_ns[-1] >= seq.t_ns[-1]
    # ground truth at the frames is the spline's pose
    gt = seq.groundtruth_at_frames()
    spline_T = plan.spline.sample(plan.seconds(seq.t_ns)).T_world_body
    np.testing.assert_allclose(gt.T_world_body, spline_T, atol=1e-6)
    left, right = seq.stereo(4)
    frame = render_frame(plan, 4)
    np.testing.assert_array_equal(left, frame.left)
    np.testing.assert_array_equal(right, frame.right)


def test_depth_and_flow_files(room_seq):
    mav0 = room_seq / "mav0"
    t = sorted((mav0 / "cam0" / "data").iterdir())[2].stem
    plan = make_plan(SMALL, 3)
    frame = render_frame(plan, 2)
    depth = read_depth_png(mav0 / "depth0" / "data" / f"{t}.png")
    np.testing.assert_allclose(depth, frame.depth0, atol=0.5 / 256 + 1e-6)
    flow, valid = read_flow_png(mav0 / "flow0" / "data" / f"{t}.png")
    assert valid.all() and np.abs(flow).max() > 0.1
    assert len(list((mav0 / "flow0" / "data").iterdir())) == len(plan.frame_t_ns) - 1


def test_sensor_yamls_and_metadata(room_seq):
    cam = read_asl_yaml(room_seq / "mav0" / "cam0" / "sensor.yaml")
    assert cam["distortion_model"] == "radial-tangential"
    assert cam["distortion_coefficients"] == [0.0, 0.0, 0.0, 0.0]
    assert cam["resolution"] == [96, 64]
    imu = read_asl_yaml(room_seq / "mav0" / "imu0" / "sensor.yaml")
    assert imu["gyroscope_noise_density"] == pytest.approx(1.6968e-4)
    header = (room_seq / "mav0" / "imu0" / "data.csv").read_text().splitlines()[0]
    assert header.startswith("#timestamp [ns],w_RS_S_x") and "a_RS_S_z" in header
    meta = json.loads((room_seq / "metadata.json").read_text())
    assert meta["complete"] and meta["seed"] == 3 and meta["profile"] == "room"
    assert meta["real"] == [] and "imu" in meta["synthetic"] and "trajectory" in meta["synthetic"]
    assert meta["versions"]["package_version"]
    assert not room_seq.with_name("room.partial").exists()


def test_euroc_preset_matches_the_real_calibration(real_data):
    yaml_path = real_data("euroc/V1_01_easy_micro/mav0/cam0/sensor.yaml")
    T_BS = np.array(read_asl_yaml(yaml_path)["T_BS"]["data"]).reshape(4, 4)
    np.testing.assert_allclose(camera_preset("euroc").T_body_cam0, T_BS, atol=1e-6)


def test_same_seed_same_bytes_other_seed_differs(tmp_path, room_seq):
    again = synthesize(tmp_path / "again", SMALL, seed=3)
    assert _files(again) == _files(room_seq)
    other = synthesize(tmp_path / "other", dataclasses.replace(SMALL, depth=False, flow=False), seed=4)
    a = (room_seq / "mav0" / "imu0" / "data.csv").read_bytes()
    assert a != (other / "mav0" / "imu0" / "data.csv").read_bytes()


def test_interrupted_render_resumes_to_identical_output(tmp_path, room_seq):
    out = tmp_path / "seq"

    def interrupt(done: int, total: int) -> None:
        if done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        synthesize(out, SMALL, seed=3, progress=interrupt)
    partial = tmp_path / "seq.partial"
    assert not out.exists() and partial.is_dir()  # nothing that looks complete
    assert len(list((partial / "mav0" / "cam0" / "data").iterdir())) == 4
    with pytest.raises(IslamError, match="other settings"):
        synthesize(out, dataclasses.replace(SMALL, clutter=3), seed=3)
    rendered = []
    synthesize(out, SMALL, seed=3, progress=lambda done, total: rendered.append(done))
    assert _files(out) == _files(room_seq)
    assert not partial.exists()
    with pytest.raises(IslamError, match="not empty"):
        synthesize(out, SMALL, seed=3)


def test_parallel_render_gives_the_same_bytes_and_resumes(tmp_path, room_seq):
    """--jobs 2 (forked workers on Linux): the bytes of --jobs 1, also across an interruption."""
    out = tmp_path / "par"

    def interrupt(done: int, total: int) -> None:
        if done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        synthesize(out, SMALL, seed=3, progress=interrupt, jobs=2)
    partial = tmp_path / "par.partial"
    assert not out.exists()
    kept = len(list((partial / "mav0" / "cam0" / "data").iterdir()))
    assert 4 <= kept < 11  # the frames in flight finished, the rest were cancelled
    assert not list(partial.rglob(".*.tmp"))
    calls = []
    synthesize(out, SMALL, seed=3, progress=lambda done, total: calls.append(done), jobs=2)
    assert calls[0] == kept and calls[-1] == 11  # kept frames counted once, then one call per frame
    assert _files(out) == _files(room_seq)
    with pytest.raises(IslamError, match="jobs"):
        synthesize(tmp_path / "bad", SMALL, seed=3, jobs=0)


@pytest.mark.slow
def test_parallel_render_with_spawned_workers(tmp_path, room_seq, monkeypatch):
    """The start method used where fork is not (macOS, Windows): fresh interpreters, the plan pickled."""
    import multiprocessing

    import islam_gtsam.sim.synth as synth_module

    monkeypatch.setattr(synth_module, "_worker_context", lambda: multiprocessing.get_context("spawn"))
    out = synthesize(tmp_path / "spawned", SMALL, seed=3, jobs=2)
    assert _files(out) == _files(room_seq)


def test_real_imu_is_the_recording_time_aligned(tmp_path, real_data):
    src = real_data("euroc/V1_02_medium_40s")
    sim = SimConfig(trajectory=str(src), real_imu=True, width_px=64, height_px=48, duration_s=0.5, start_s=2.0)
    out = synthesize(tmp_path / "real", sim, seed=0)
    seq = open_sequence(out)
    real = np.loadtxt(src / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    real_t = np.loadtxt(src / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    i0 = np.searchsorted(real_t, seq.imu.t_ns[0])
    np.testing.assert_array_equal(seq.imu.t_ns, real_t[i0 : i0 + len(seq.imu)])
    np.testing.assert_allclose(seq.imu.gyro_rad_s, real[i0 : i0 + len(seq.imu), 1:4], rtol=1e-12)
    assert np.isin(seq.t_ns, real_t).all()  # frames on IMU ticks
    # the ground truth follows the real one (same clock)
    real_gt = read_euroc_csv(src / "mav0" / "gt0" / "data.csv")
    gt = seq.groundtruth
    j = np.searchsorted(real_gt.t_ns, gt.t_ns[0])
    k = np.searchsorted(gt.t_ns, real_gt.t_ns[j])
    assert np.linalg.norm(gt.T_world_body[k, :3, 3] - real_gt.T_world_body[j, :3, 3]) < 2e-3
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["real"] == ["trajectory", "imu"] and "images" in meta["synthetic"]
    assert "real" in meta["imu"]


def test_real_imu_without_a_log_is_a_user_error(tmp_path, real_data):
    sim = SimConfig(trajectory=str(real_data("euroc/groundtruth/V1_01_easy.txt")), real_imu=True)
    with pytest.raises(IslamError, match="recorded with an IMU"):
        synthesize(tmp_path / "x", sim)
    assert not (tmp_path / "x.partial").exists()


def test_kitti_trajectory_gives_the_kitti_camera_motion(tmp_path, real_data):
    poses = real_data("kitti/poses/00.txt")
    sim = SimConfig(trajectory=str(poses), camera="kitti", width_px=124, height_px=38, duration_s=1.0, start_s=5.0)
    plan = make_plan(sim, 0)
    assert plan.world.kind == "street"
    T_kitti = read_kitti_poses(poses)
    times = np.round(np.loadtxt(poses.with_name("00_times.txt")) * 1e9).astype(np.int64)
    idx = np.nonzero((times >= plan.frame_t_ns[0]) & (times <= plan.frame_t_ns[-1]))[0]
    T_cam = plan.T_world_cam0(times[idx])
    rel_sim = invert_se3(T_cam[0]) @ T_cam[-1]
    rel_kitti = invert_se3(T_kitti[idx[0]]) @ T_kitti[idx[-1]]
    assert np.linalg.norm(rel_sim[:3, 3] - rel_kitti[:3, 3]) < 0.01
    assert np.linalg.norm(so3_log(rel_sim[:3, :3].T @ rel_kitti[:3, :3])) < 1e-3
    # gravity along -z: the KITTI car's accelerometer reads about +9.81 up
    assert np.median(plan.imu.accel_m_s2[:, 2]) == pytest.approx(9.81, abs=0.3)
    frame = render_frame(plan, 0)
    assert (frame.depth0 > 0).mean() > 0.4 and frame.left.std() > 10


@pytest.mark.parametrize(
    "argv, message",
    [
        (["synth", "{out}"], "exactly one of"),
        (["synth", "{out}", "--profile", "room", "--trajectory", "x.txt"], "exactly one of"),
        (["synth", "{out}", "--trajectory", "/nonexistent/traj.txt"], "does not exist"),
        (["synth", "{out}", "--profile", "room", "--width", "4"], "too small"),
        (["synth", "{out}", "--profile", "room", "--set", "sim.camera=fisheye"], "must be one of"),
        (["synth", "{out}", "--profile", "room", "--jobs", "-2"], "--jobs must be >= 1"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main([a.format(out=tmp_path / "o") for a in argv])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


def test_cli_renders_a_profile(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "synth",
                str(tmp_path / "street"),
                "--profile",
                "street",
                "--duration-s",
                "0.3",
                "--camera",
                "kitti",
                "--width",
                "124",
                "--height",
                "38",
                "--seed",
                "2",
            ]
        )
    assert exc.value.code == 0
    seq = open_sequence(tmp_path / "street")
    assert len(seq) == 4 and seq.baseline_m == pytest.approx(0.54)
    meta = json.loads((tmp_path / "street" / "metadata.json").read_text())
    assert meta["world"]["kind"] == "street" and meta["seed"] == 2
    assert (tmp_path / "street" / "config.yaml").is_file()


def test_tum_trajectory_is_followed_in_a_room(real_data):
    from islam_gtsam.data.trajectory_io import read_tum

    path = real_data("euroc/groundtruth/V1_01_easy.txt")
    plan = make_plan(SimConfig(trajectory=str(path), width_px=48, height_px=32, duration_s=1.0, start_s=10.0), 0)
    assert plan.world.kind == "room"
    t_ns, T = read_tum(path)
    assert plan.frame_t_ns[0] >= t_ns[0] + 10_000_000_000  # start_s counts from the file's first pose
    inside = (t_ns >= plan.frame_t_ns[0]) & (t_ns <= plan.frame_t_ns[-1])
    T_spline = plan.spline.sample(plan.seconds(t_ns[inside])).T_world_body
    assert np.abs(T_spline[:, :3, 3] - T[inside][:, :3, 3]).max() < 1e-3
    # the room encloses the flight: every rendered pixel sees a surface
    assert (render_frame(plan, 0).depth0 > 0).all()


def test_hard_effects_change_the_images_deterministically():
    base = SimConfig(width_px=64, height_px=48, duration_s=2.0, clutter=5)
    clean = make_plan(base, 1)
    exposure = make_plan(dataclasses.replace(base, exposure_change=0.5), 1)
    gains = exposure.exposure_gain
    assert gains[0] == 1.0 and np.ptp(gains) > 0.05 and gains.min() >= 0.5 and gains.max() <= 2.0
    k = int(np.argmax(np.abs(np.log(gains))))
    ratio = render_frame(exposure, k).left.astype(float).mean() / render_frame(clean, k).left.astype(float).mean()
    assert ratio == pytest.approx(gains[k], rel=0.05)  # exposure is a gain on the radiance (up to clipping)
    noisy = make_plan(dataclasses.replace(base, image_noise_dn=3.0), 1)
    diff = render_frame(noisy, 2).left.astype(float) - render_frame(clean, 2).left.astype(float)
    assert np.std(diff) == pytest.approx(3.0, rel=0.2)
    np.testing.assert_array_equal(render_frame(noisy, 2).left, render_frame(noisy, 2).left)
    blurred = make_plan(dataclasses.replace(base, motion_blur_samples=5, exposure_time_s=0.05), 1)
    sharp_grad = np.abs(np.diff(render_frame(clean, 10).left.astype(float), axis=1)).mean()
    blur_grad = np.abs(np.diff(render_frame(blurred, 10).left.astype(float), axis=1)).mean()
    assert blur_grad < sharp_grad


def test_supersampling_keeps_depth_exact_and_smooths_edges():
    base = SimConfig(width_px=64, height_px=48, duration_s=0.5, clutter=8)
    plain = render_frame(make_plan(base, 2), 3)
    fine = render_frame(make_plan(dataclasses.replace(base, supersample=3), 2), 3)
    np.testing.assert_array_equal(fine.depth0, plain.depth0)  # centre sub-pixel = pixel centre ray
    diff = np.abs(fine.left.astype(float) - plain.left.astype(float))
    assert 0 < np.median(diff) < 10 and diff.max() > 10  # alike on surfaces, different on edges
    with pytest.raises(IslamError, match="odd"):
        make_plan(dataclasses.replace(base, supersample=2), 0)
