"""The simulator's domain gap (islam_gtsam/sim/gap.py): each effect does what it says, determinism,
and renders without a gap unchanged byte for byte."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from islam_gtsam.cli import main
from islam_gtsam.config import GapConfig, SimConfig, load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp
from islam_gtsam.sim import gap as G
from islam_gtsam.sim.imu_sim import ImuNoise, ideal_imu, synthesize_imu
from islam_gtsam.sim.synth import fingerprint, make_plan, render_frame, synthesize

TINY = SimConfig(width_px=96, height_px=64, duration_s=0.5, clutter=10)
CAM = PinholeCamera(100.0, 100.0, 47.5, 31.5, 96, 64)


def _mav0_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted((root / "mav0").rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


# ---- no gap: the renders of before ------------------------------------------------------------

# sha256 of every file under mav0/ and the fingerprint, made by the code before the gap existed
# (main 5c8ddf4) with the same venv (numpy, numba, OpenCV): the gap must not change these renders.
NO_GAP_RENDERS = [
    (
        SimConfig(
            width_px=96,
            height_px=64,
            duration_s=0.5,
            depth=True,
            flow=True,
            clutter=10,
            image_noise_dn=1.5,
            exposure_change=0.2,
        ),
        "3e7d5bc550be0c3e374c91d8e92daaa97f190921fae8fdd80cdb016a169362fe",
        "021ddcc8cee56b40",
    ),
    (
        SimConfig(
            profile="street",
            camera="kitti",
            width_px=128,
            height_px=40,
            duration_s=0.6,
            depth=True,
            supersample=3,
            motion_blur_samples=3,
        ),
        "579e4d819cf84b91c78e1bc40e4faf0ae3514ded4391ebdedd9c750c567a4a52",
        "6c417079ca8bff55",
    ),
]


@pytest.mark.parametrize("sim,digest,fp", NO_GAP_RENDERS)
def test_no_gap_renders_are_byte_identical_to_those_before_the_gap(tmp_path, sim, digest, fp):
    out = synthesize(tmp_path / "r", sim, seed=3)
    assert _mav0_hash(out) == digest
    assert fingerprint(sim, 3) == fp
    assert "gap" not in json.loads((out / "metadata.json").read_text())
    # a preset named but with nothing in it is no gap either
    named = dataclasses.replace(sim, gap=GapConfig(name="none"))
    assert make_plan(named, 3).gap is None and fingerprint(named, 3) == fp


# ---- presets and options ----------------------------------------------------------------------


def test_presets_resolve_and_single_keys_override_them():
    cfg = load_config(None, {**G.preset_overrides("strong"), "sim.gap.vignetting": "0.1"})
    assert cfg.sim.gap.name == "strong" and cfg.sim.gap.vignetting == 0.1
    assert cfg.sim.gap.gamma == G.GAP_PRESETS["strong"]["gamma"]
    assert G.is_default(G.gap_preset("none")) and not G.is_default(G.gap_preset("euroc_real"))
    assert G.with_gap(TINY, "kitti_real", gamma=1.5).gap.gamma == 1.5
    with pytest.raises(IslamError, match="unknown gap preset"):
        G.gap_preset("nope")
    for name in G.GAP_PRESETS:  # every preset passes validation and plans
        G.validate(G.gap_preset(name), TINY)


@pytest.mark.parametrize(
    "changes,message",
    [
        (dict(flow=True, gap=GapConfig(distortion_k1=0.01)), "--flow"),
        (dict(motion_blur_samples=3, gap=GapConfig(blur_exposure_s=0.01)), "not both"),
        (dict(gap=GapConfig(response_s_curve=1.5)), "monotone"),
        (dict(gap=GapConfig(vignetting=1.0)), "vignetting"),
    ],
)
def test_settings_outside_the_model_are_user_errors(changes, message):
    with pytest.raises(IslamError, match=message):
        make_plan(dataclasses.replace(TINY, **changes), 0)


def test_cli_gap_preset_with_a_single_key_override(tmp_path, capsys):
    out = tmp_path / "g"
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "synth",
                str(out),
                "--profile",
                "room",
                "--duration-s",
                "0.3",
                "--width",
                "64",
                "--height",
                "48",
                "--gap",
                "kitti_real",
                "--set",
                "sim.gap.vignetting=0.1",
                "--set",
                "sim.clutter=5",
            ]
        )
    assert exc.value.code == 0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["gap"]["preset"] == "kitti_real"
    assert meta["gap"]["settings"]["vignetting"] == 0.1
    assert meta["gap"]["settings"]["gamma"] == G.GAP_PRESETS["kitti_real"]["gamma"]
    assert "M_gyro" in meta["gap"]["imu"]
    # sensor.yaml declares the ideal camera (the one the reader uses), not the true one
    seq = open_sequence(out)
    assert seq.camera.fx == pytest.approx(meta["gap"]["declared_camera"]["fx"])
    assert seq.camera.fx != pytest.approx(meta["gap"]["true_camera"]["fx"])
    with pytest.raises(SystemExit) as exc:
        main(["synth", str(tmp_path / "h"), "--profile", "room", "--gap", "weird"])
    assert exc.value.code == 1 and "unknown gap preset" in capsys.readouterr().err


# ---- photometric ------------------------------------------------------------------------------


def _gap_plan(n=4, **fields) -> G.GapPlan:
    return G.make_gap_plan(GapConfig(**fields), CAM, n, 20.0, np.random.default_rng(0))


def test_vignetting_falls_off_radially_to_its_corner_value():
    V = G.vignette_map(CAM, 0.3, np.zeros(2))
    v, u = np.mgrid[0:64, 0:96]
    r = np.hypot(u - CAM.cx, v - CAM.cy)
    order = np.argsort(r.ravel())
    assert np.all(np.diff(V.ravel()[order]) <= 1e-6)  # monotone in the radius
    assert V.max() == pytest.approx(1.0, abs=1e-3)
    assert V.min() == pytest.approx(0.7, abs=1e-6)  # the farthest corner
    # in an image: flat irradiance, vignetting only (gain 1 at frame 0 with no exposure process)
    gp = _gap_plan(vignetting=0.3)
    img = G.sensor_image(gp, np.full((64, 96), 0.8, np.float32), 0, 0, seed=0)
    np.testing.assert_allclose(img, np.round(0.8 * 255 * V), atol=1)


@pytest.mark.parametrize("level", [0.1, 0.4])
def test_noise_variance_matches_shot_plus_read_model(level):
    shot, read = 3.0, 2.0
    gp = _gap_plan(shot_noise_dn=shot, read_noise_dn=read)
    a = gp.analog_gain[1]
    assert a == pytest.approx(1.0)  # no exposure process: unit gain
    big = np.full((400, 400), level, np.float32)
    gp = dataclasses.replace(gp, vignette=None, prnu=None)
    img = G.sensor_image(gp, big, 1, 0, seed=5).astype(np.float64)
    dn = 255 * level
    expected = shot**2 * dn / 128.0 + read**2 + 1.0 / 12.0  # + uniform quantization
    assert img.mean() == pytest.approx(dn, abs=0.1)
    assert img.var() == pytest.approx(expected, rel=0.04)


def test_noise_grows_with_the_analog_gain():
    gp = _gap_plan(n=2, read_noise_dn=2.0)
    gp = dataclasses.replace(gp, analog_gain=np.array([1.0, 2.0]), log_gain=np.zeros((2, 2)))
    irr = np.full((300, 300), 0.4, np.float32)
    s1 = G.sensor_image(gp, irr, 0, 0, 1).std()
    s2 = G.sensor_image(gp, irr, 1, 0, 1).std()
    assert s2 / s1 == pytest.approx(2.0, rel=0.06)


def test_response_curve_and_black_level():
    gp = _gap_plan(gamma=2.2, black_level_dn=0.0)
    x = np.linspace(0, 1, 96 * 64, dtype=np.float32).reshape(64, 96)
    img = G.sensor_image(gp, x, 0, 0, 0)
    np.testing.assert_allclose(img, np.round(255 * x ** (1 / 2.2)), atol=1)
    gp = _gap_plan(response_s_curve=0.5, black_level_dn=4.0)
    img = G.sensor_image(gp, x, 0, 0, 0).astype(float)
    y = np.clip(x * 255 + 4, 0, 255) / 255
    np.testing.assert_allclose(img, np.round(255 * (y - 0.5 / (2 * np.pi) * np.sin(2 * np.pi * y))), atol=1)
    assert np.all(np.diff(img.ravel()) >= 0)  # monotone


def test_exposure_process_statistics_lag_and_stereo_mismatch():
    g = GapConfig(exposure_walk=0.3, exposure_walk_tau_s=1.0)
    x = G.exposure_process(200_000, 20.0, g, np.random.default_rng(1))
    assert x.std() == pytest.approx(0.3, rel=0.05)
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert lag1 == pytest.approx(math.exp(-0.05), abs=0.01)
    lagged = G.exposure_process(200_000, 20.0, dataclasses.replace(g, exposure_lag_s=0.5), np.random.default_rng(1))
    assert np.abs(np.diff(lagged)).mean() < 0.5 * np.abs(np.diff(x)).mean()  # smoother
    jumps = G.exposure_process(
        20_000, 20.0, GapConfig(exposure_jump_hz=0.5, exposure_jump_sigma=2.0), np.random.default_rng(2)
    )
    assert np.abs(jumps).max() <= math.log(4) + 1e-12  # kept in [1/4, 4]
    assert 0.2 < np.mean(np.diff(jumps) != 0) * 20 < 0.9  # steps at about 0.5 per second
    gp = _gap_plan(n=50, exposure_walk=0.2, stereo_gain_mismatch=0.07)
    np.testing.assert_allclose(np.exp(gp.log_gain[:, 1] - gp.log_gain[:, 0]), 1.07)


def test_prnu_is_a_fixed_pattern_per_camera():
    gp = _gap_plan(prnu=0.02)
    assert gp.prnu.std() == pytest.approx(0.02, rel=0.05)
    assert not np.allclose(gp.prnu[0], gp.prnu[1])
    irr = np.full((64, 96), 0.5, np.float32)
    a, b = G.sensor_image(gp, irr, 0, 0, 0), G.sensor_image(gp, irr, 3, 0, 0)
    np.testing.assert_array_equal(a, b)  # no temporal noise: the same pattern in every frame


def test_motion_blur_is_exact_at_zero_motion_and_spreads_an_edge_by_the_motion():
    rng = np.random.default_rng(0)
    img = rng.random((64, 96)).astype(np.float32)
    depth = np.full((64, 96), 2.0, np.float32)
    still = np.tile(np.eye(4), (25, 1, 1))
    np.testing.assert_array_equal(G.motion_blur(img, depth, CAM, still, 12), img)
    # sideways translation of 4 cm over the exposure at 2 m depth: 100 * 0.04 / 2 = 2 px of path
    edge = np.zeros((64, 96), np.float32)
    edge[:, 48:] = 1.0
    T = np.stack([make_se3(np.eye(3), np.array([s * 0.04, 0.0, 0.0])) for s in np.linspace(-0.5, 0.5, 25)])
    out = G.motion_blur(edge, depth, CAM, T, 12)
    row = out[32]
    assert row[:44].max() == 0.0 and row[52:].min() == 1.0
    ramp = row[44:52]
    assert np.all(np.diff(ramp) >= -1e-6) and 0.0 < ramp.mean() < 1.0
    # the ramp's width: the box blur of a 2 px path: pixels 47 and 48 partly covered, their mean 0.5
    assert row[47] + row[48] == pytest.approx(1.0, abs=0.05)
    assert 0.1 < row[47] < 0.5 and row[46] < row[47]
    # a pure rotation blurs far points (sky, depth 0) too
    R = np.stack([make_se3(so3_exp(np.array([0.0, s * 0.02, 0.0])), np.zeros(3)) for s in np.linspace(-0.5, 0.5, 25)])
    sky = G.motion_blur(edge, np.zeros_like(depth), CAM, R, 12)
    assert 0.0 < sky[32, 47] < 1.0


def test_blur_in_a_render_is_zero_without_motion_and_grows_with_exposure():
    sim = dataclasses.replace(TINY, gap=GapConfig(blur_exposure_s=0.03))
    plan = make_plan(sim, 1)
    ref = make_plan(TINY, 1)
    k = 5
    a, b = render_frame(ref, k).left.astype(float), render_frame(plan, k).left.astype(float)
    # the room flight moves: blurred differs, with less high-frequency energy
    assert np.abs(a - b).mean() > 0.3
    assert np.abs(np.diff(b, axis=1)).mean() < np.abs(np.diff(a, axis=1)).mean()
    # frozen camera (the whole exposure at one pose): identical to the sharp render
    plan0 = dataclasses.replace(plan, gap=dataclasses.replace(plan.gap, exposure_s=np.zeros_like(plan.gap.exposure_s)))
    np.testing.assert_array_equal(render_frame(plan0, k).left, render_frame(ref, k).left)


# ---- optics -----------------------------------------------------------------------------------


def test_residual_distortion_map_follows_the_radtan_model():
    k = dict(distortion_k1=0.02, distortion_k2=-0.01, distortion_p1=0.002, distortion_p2=-0.001)
    gp = _gap_plan(**k)
    c = gp.camera  # padded ideal camera
    v, u = 5, 90
    xn, yn = (u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy
    r2 = xn * xn + yn * yn
    rad = 1 + 0.02 * r2 - 0.01 * r2 * r2
    xd = xn * rad + 2 * 0.002 * xn * yn + -0.001 * (r2 + 2 * xn * xn)
    yd = yn * rad + 0.002 * (r2 + 2 * yn * yn) + 2 * -0.001 * xn * yn
    np.testing.assert_allclose(gp.map_xy[v, u], [xd * c.fx + c.cx, yd * c.fy + c.cy], atol=1e-3)
    # every output pixel's source lies inside the padded render
    assert gp.map_xy[..., 0].min() >= 0 and gp.map_xy[..., 0].max() <= c.width_px - 1
    assert gp.map_xy[..., 1].min() >= 0 and gp.map_xy[..., 1].max() <= c.height_px - 1


def test_calibration_gap_renders_the_true_camera_and_declares_the_ideal_one(tmp_path):
    gap = GapConfig(focal_error=0.02, principal_point_error_px=3.0, distortion_k1=0.01, rectification_error_deg=0.2)
    sim = dataclasses.replace(TINY, gap=gap, depth=True)
    plan = make_plan(sim, 2)
    assert plan.gap.camera.fx == pytest.approx(plan.camera.fx * 1.02)
    true = plan.gap.realized["true_camera"]
    assert math.hypot(true["cx"] - plan.camera.cx, true["cy"] - plan.camera.cy) == pytest.approx(3.0)
    R = plan.T_cam0_cam1_rendered[:3, :3]
    assert math.degrees(np.arccos((np.trace(R) - 1) / 2)) == pytest.approx(0.2, rel=1e-6)
    np.testing.assert_allclose(plan.T_cam0_cam1_rendered[:3, 3], plan.T_cam0_cam1[:3, 3])
    frame = render_frame(plan, 3)
    assert frame.left.shape == (64, 96) and frame.depth0.shape == (64, 96)
    # the depth at the output pixels is the remapped depth of the true camera: still metric, the
    # centre pixel (near the principal point, almost no distortion) as the undistorted render's
    plain = make_plan(dataclasses.replace(sim, gap=GapConfig(focal_error=0.02, principal_point_error_px=3.0)), 2)
    d_plain = render_frame(plain, 3).depth0
    assert frame.depth0[32, 48] == pytest.approx(d_plain[32, 48], rel=0.05)


# ---- world ------------------------------------------------------------------------------------


@pytest.mark.parametrize("beta", [1.0, 2.5])
def test_spectral_noise_has_its_power_law(beta):
    img = G.spectral_noise(np.random.default_rng(0), 256, beta).astype(np.float64)
    # the percentile scaling clips 2 % of the pixels; the slope is that of the unclipped field
    P = np.abs(np.fft.rfft2(img - img.mean())) ** 2
    fy = np.fft.fftfreq(256)[:, None]
    fx = np.fft.rfftfreq(256)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    bins = np.geomspace(4 / 256, 0.3, 10)
    pw = [P[(f >= lo) & (f < hi)].mean() for lo, hi in itertools.pairwise(bins)]
    centres = np.sqrt(bins[:-1] * bins[1:])
    slope = np.polyfit(np.log(centres), np.log(pw), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.3)


def test_gap_textures_mix_contrast_and_scale():
    from islam_gtsam.sim.textures import make_material_textures

    src = make_material_textures(np.random.default_rng(0), ("plaster", "brick"), size=128)
    out = G.gap_textures(src, GapConfig(texture_contrast=0.5, texture_scale=2.0), np.random.default_rng(1))
    for name in src:
        a, b = src[name].levels[0], out[name].levels[0]
        assert b.mean() == pytest.approx(a.mean(), abs=0.02)
        assert b.std() == pytest.approx(0.5 * a.std(), rel=0.05)
        assert out[name].metres_per_tile == 2.0 * src[name].metres_per_tile
    mixed = G.gap_textures(src, GapConfig(texture_mix=1.0), np.random.default_rng(1))
    for name in src:
        a, b = src[name].levels[0], mixed[name].levels[0]
        assert b.std() == pytest.approx(a.std(), rel=0.15)  # same contrast, other pattern
        assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.2


def test_light_tilt_and_ambient():
    from islam_gtsam.sim.world import World

    w = G.gap_world(
        World("room", (), light_dir_world=(0.0, 0.0, 1.0)),
        GapConfig(light_tilt_deg=30.0, light_ambient=0.3),
        np.random.default_rng(0),
    )
    assert math.degrees(math.acos(w.light_dir_world[2])) == pytest.approx(30.0)
    assert w.shade_ambient == 0.3 and w.shade_diffuse == pytest.approx(0.7)


# ---- IMU --------------------------------------------------------------------------------------


def test_imu_scale_factor_misalignment_and_clock_offset_show_in_the_measurements():
    sim = dataclasses.replace(
        TINY,
        duration_s=2.0,
        imu_noise_scale=0.0,
        bias0_gyro_sigma=0.0,
        bias0_acc_sigma=0.0,
        gap=GapConfig(
            gyro_scale_sigma=0.02,
            acc_scale_sigma=0.03,
            gyro_misalignment_rad=0.01,
            acc_misalignment_rad=0.01,
            imu_time_offset_s=0.01,
        ),
    )
    plan = make_plan(sim, 4)
    info = plan.metadata["gap"]["imu"]
    M_g, M_a = np.array(info["M_gyro"]), np.array(info["M_acc"])
    assert np.abs(np.diag(M_g) - 1).max() > 1e-3 and np.abs(M_g - np.diag(np.diag(M_g))).max() > 1e-4
    t_s = plan.seconds(plan.imu.t_ns)
    gyro, acc = ideal_imu(plan.spline, t_s + 0.01)
    np.testing.assert_allclose(plan.imu.gyro_rad_s, gyro @ M_g.T, atol=1e-9)
    np.testing.assert_allclose(plan.imu.accel_m_s2, acc @ M_a.T, atol=1e-9)
    # at rest the accelerometer reads M_acc g: the scale factor shows in the gravity magnitude
    plain = make_plan(dataclasses.replace(sim, gap=GapConfig()), 4)
    gyro0, _ = ideal_imu(plain.spline, plain.seconds(plain.imu.t_ns))
    np.testing.assert_allclose(plain.imu.gyro_rad_s, gyro0, atol=1e-12)


def test_imu_bias_gap_is_larger_than_declared():
    sim = dataclasses.replace(TINY, duration_s=20.0, gap=GapConfig(imu_bias0_scale=5.0, imu_bias_walk_scale=3.0))
    plan = make_plan(dataclasses.replace(sim, camera_rate_hz=1.0), 7)
    ref = make_plan(dataclasses.replace(sim, camera_rate_hz=1.0, gap=GapConfig()), 7)
    np.testing.assert_allclose(plan.gt_bias_gyro[0], 5.0 * ref.gt_bias_gyro[0])  # same draws, scaled
    dt = 1.0 / 200.0
    steps = np.diff(plan.gt_bias_acc, axis=0)
    assert steps.std() == pytest.approx(3.0 * ImuNoise().accel_random_walk * math.sqrt(dt), rel=0.05)
    assert plan.noise == ref.noise == ImuNoise()  # imu0/sensor.yaml declares the datasheet values


def test_synthesize_imu_sensor_matrix_unit():
    from islam_gtsam.sim.spline import fit_spline

    t = np.linspace(0, 3, 61)
    T = np.stack(
        [make_se3(so3_exp(np.array([0.1 * s, 0.2 * np.sin(s), 0.0])), np.array([s, 0.5 * s * s, 0.0])) for s in t]
    )
    spline = fit_spline(t, T, 0.1, 0.0)
    t_ns = np.arange(int(0.5e9), int(2.5e9), 5_000_000, dtype=np.int64)
    M = np.diag([1.01, 0.99, 1.0])
    syn = synthesize_imu(
        spline, t_ns, 0, ImuNoise().scaled(0.0), np.random.default_rng(0), np.zeros(3), np.zeros(3), M_gyro=M
    )
    gyro, _ = ideal_imu(spline, t_ns * 1e-9)
    np.testing.assert_allclose(syn.samples.gyro_rad_s, gyro * [1.01, 0.99, 1.0], atol=1e-12)


# ---- determinism ------------------------------------------------------------------------------


@pytest.mark.slow
def test_gap_renders_are_deterministic_and_seeded():
    sim = G.with_gap(TINY, "strong")
    a, b = make_plan(sim, 11), make_plan(sim, 11)
    fa = [render_frame(a, k) for k in (0, 6)]
    fb = [render_frame(b, k) for k in (6, 0)][::-1]  # frames in any order: the same bytes
    for x, y in zip(fa, fb):
        np.testing.assert_array_equal(x.left, y.left)
        np.testing.assert_array_equal(x.right, y.right)
    np.testing.assert_array_equal(a.imu.gyro_rad_s, b.imu.gyro_rad_s)
    c = make_plan(sim, 12)
    assert not np.array_equal(render_frame(c, 0).left, fa[0].left)
    # parts draw from their own streams: other textures leave the exposure and the IMU errors as they were
    e = make_plan(dataclasses.replace(sim, gap=dataclasses.replace(sim.gap, texture_mix=0.3)), 11)
    np.testing.assert_array_equal(e.gap.log_gain, a.gap.log_gain)
    assert e.metadata["gap"]["imu"]["M_gyro"] == a.metadata["gap"]["imu"]["M_gyro"]
    # the pretraining-domain parts (trajectory, world geometry) are those of the render without the gap
    ref = make_plan(TINY, 11)
    np.testing.assert_array_equal(ref.frame_t_ns, a.frame_t_ns)
    assert [bx.centre_world.tolist() for bx in ref.world.boxes] == [bx.centre_world.tolist() for bx in a.world.boxes]


def test_voronoi_cells_are_the_nearest_seed_on_the_torus():
    from scipy.spatial import cKDTree

    size, n = 128, 30
    labels = G.voronoi_cells(np.random.default_rng(3), size, n)
    pts = np.minimum((np.random.default_rng(3).random((n, 2)) * size).astype(np.int64), size - 1).astype(float)
    shifts = np.array([[dx, dy] for dx in (-size, 0, size) for dy in (-size, 0, size)], float)
    v, u = np.mgrid[0:size, 0:size]
    q = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    tiled = (pts[None] + shifts[:, None]).reshape(-1, 2)
    d_near, idx = cKDTree(tiled).query(q)
    assert np.mean((idx % n).reshape(size, size) == labels) > 0.95  # all but pixels near a boundary
    # where the label is not the exact nearest seed, that seed is within a pixel of being as near
    d_all = np.linalg.norm(q[:, None, :] - tiled[None, :, :], axis=2).reshape(len(q), 9, n).min(axis=1)
    d_label = d_all[np.arange(len(q)), labels.ravel()]
    assert np.max(d_label - d_near) < 1.0
    assert labels.min() >= 0 and labels.max() < n  # (two seeds on one pixel share it)
