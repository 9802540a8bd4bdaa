"""Pretraining (`islam-gtsam pretrain`) and the shipped checkpoints.

References are independent of the code under test where one exists: the simulator's own
flow_from_depth for the geometric flow, re-rendering a mirrored camera for the augmentation,
preintegration of the clean IMU against the poses it came from, and trivial baselines
(zero / mean motion, the raw IMU) for the trained models.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.flow import DISFlow
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.frontend.preintegration import preintegrate
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp, so3_log
from islam_gtsam.learning.checkpoint import (
    CHECKPOINT_VERSION,
    load_checkpoint,
    load_into,
)
from islam_gtsam.pretraining import data as pdata
from islam_gtsam.pretraining import imu as pretrain_imu
from islam_gtsam.pretraining import posenet as pretrain_posenet
from islam_gtsam.pretraining.run import PretrainSettings, default_settings, run_pretrain
from islam_gtsam.sim.synth import flow_from_depth

SHIPPED = Path(__file__).resolve().parents[2] / "islam_gtsam" / "checkpoints"
HELD_OUT_SEED = 424242  # never a training seed: the shipped models were made with --seed 0


def _posenet_from(payload: dict) -> PoseNet:
    cfg = dict(payload["model_config"])
    # the whole model_config, as the pipeline builds it (refinement, weight head)
    return PoseNet(**{**cfg, "channels": tuple(cfg["channels"])})


def _tiny_settings() -> PretrainSettings:
    quick = default_settings(quick=True)
    return PretrainSettings(
        posenet=pretrain_posenet.PoseNetSettings(
            scenes=2,
            gt_pairs=8,
            dis_pairs=1,
            eval_scenes=1,
            eval_pairs=1,
            eval_q_size=(64, 48),
            dis_q_sizes=((64, 48),),
            steps=3,
            batch_size=4,
        ),
        denoiser=quick.denoiser,
    )


# ------------------------------------------------------------------------------------------ data
def test_geometric_flow_matches_simulator_flow_and_sky_is_rotation_only():
    rng = np.random.default_rng(0)
    cam = PinholeCamera(90.0, 120.0, 70.3, 50.2, 140, 100)
    depth = rng.uniform(1.0, 5.0, (100, 140)).astype(np.float32)
    depth[:20] = 0.0  # sky
    T_b_a = make_se3(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.05, -0.02, 0.1]))
    flow = pdata.geometric_flow(cam, depth, T_b_a)
    ref, valid = flow_from_depth(cam, depth, T_b_a)
    np.testing.assert_allclose(flow[:, valid], ref.transpose(2, 0, 1)[:, valid], atol=1e-4)
    # a point at infinity moves with the rotation alone: the same flow as with t = 0 at any depth
    T_rot = T_b_a.copy()
    T_rot[:3, 3] = 0.0
    rot_only, _ = flow_from_depth(cam, np.full_like(depth, 3.0), T_rot)
    np.testing.assert_allclose(flow[:, :20], rot_only.transpose(2, 0, 1)[:, :20], atol=1e-4)


@pytest.mark.parametrize("horizontal, vertical", [(True, False), (False, True), (True, True)])
def test_mirror_augmentation_equals_flow_of_the_mirrored_world(horizontal, vertical):
    rng = np.random.default_rng(1)
    cam = PinholeCamera(90.0, 120.0, 70.3, 50.2, 140, 100)
    depth = rng.uniform(1.0, 5.0, (100, 140)).astype(np.float32)
    omega, t = rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3)
    flow = pdata.geometric_flow(cam, depth, invert_se3(make_se3(so3_exp(omega), t)))
    batch = {
        "flow": torch.from_numpy(flow)[None],
        "K": torch.from_numpy(cam.K).float()[None],
        "omega": torch.tensor(omega).float()[None],
        "t": torch.tensor(t).float()[None],
    }
    m = pretrain_posenet.mirror(batch, torch.tensor([horizontal]), torch.tensor([vertical]))
    K = m["K"][0].double().numpy()
    cam_m = PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 140, 100)
    depth_m = depth[:, ::-1] if horizontal else depth
    depth_m = np.ascontiguousarray(depth_m[::-1] if vertical else depth_m)
    T_m = make_se3(so3_exp(m["omega"][0].double().numpy()), m["t"][0].double().numpy())
    expected = pdata.geometric_flow(cam_m, depth_m, invert_se3(T_m))
    np.testing.assert_allclose(m["flow"][0].numpy(), expected, atol=1e-4)


def test_dis_pair_flow_is_close_to_the_geometric_flow():
    """The DIS chain (render at working size, DIS, pool by 4) against the truth of the same views."""
    rng = np.random.default_rng(3)
    scene = pdata.make_scene(rng, "room", pdata.make_textures(rng))
    state = rng.bit_generator.state
    pair = pdata.sample_dis_pair(rng, scene, (64, 48), DISFlow("medium"))
    rng.bit_generator.state = state  # replay the same camera and poses
    cam = pdata.random_camera_q(rng, (64, 48))
    T_a, T_b = pdata.sample_poses(rng, scene)
    from islam_gtsam.sim.render import pixel_rays, render

    depth = render(scene.world, scene.textures, cam, T_a, pixel_rays(cam)).depth_m
    truth = pdata.geometric_flow(cam, depth, invert_se3(T_b) @ T_a)
    err = np.linalg.norm(pair.flow - truth, axis=0)
    assert np.median(err) < 0.2, np.median(err)
    omega, t = pdata.motion_label(T_a, T_b)
    np.testing.assert_allclose(pair.omega, omega)
    np.testing.assert_allclose(pair.t, t)


def test_clean_imu_integrates_back_to_its_poses():
    """gyro/accel from the poses, preintegrated (Euler), reproduce the relative poses with gravity."""
    rng = np.random.default_rng(4)
    settings = pretrain_imu.DenoiserSettings(duration_s=6.0)
    dt = 1.0 / pretrain_imu.IMU_RATE_HZ
    n = int(settings.duration_s / dt) + 2
    s = pretrain_imu.rest_speed_profile(rng, n, dt, 0.25)
    T = pretrain_imu.room_poses(rng, np.concatenate([[0.0], np.cumsum(s[:-1])]) * dt)
    gyro, accel = pretrain_imu.clean_imu(T, dt)
    t_ns = np.arange(len(gyro), dtype=np.int64) * int(round(dt * 1e9))
    k = 200  # 1 s
    pre = preintegrate(t_ns, torch.from_numpy(gyro), torch.from_numpy(accel), t_ns[[0, k]], scheme="euler")
    R0, R1 = T[0, :3, :3], T[k, :3, :3]
    # the velocity the Euler recursion p1 = p0 + v0 dt + a0 dt^2 / 2 starts from
    a0 = (T[2, :3, 3] - 2 * T[1, :3, 3] + T[0, :3, 3]) / dt**2
    v0 = (T[1, :3, 3] - T[0, :3, 3]) / dt - 0.5 * a0 * dt
    g = pretrain_imu.GRAVITY_WORLD
    rot_err = np.linalg.norm(so3_log((R0.T @ R1).T @ pre.dR[0].numpy()))
    assert rot_err < 1e-9
    dp_true = R0.T @ (T[k, :3, 3] - T[0, :3, 3] - v0 * 1.0 - 0.5 * g * 1.0)
    # Euler's truncation (~ jerk dt T^2 / 4, 0.3 mm here) stays far below the white-noise floor
    # of the ADIS16448 over 1 s (~2 mm): the clean signal is clean for training purposes
    np.testing.assert_allclose(pre.dp[0].numpy(), dp_true, atol=1e-3)


def test_rest_periods_are_truly_static():
    rng = np.random.default_rng(5)
    lg = pretrain_imu.simulate_sequence(rng, "street", pretrain_imu.DenoiserSettings(duration_s=40.0))
    still = np.linalg.norm(lg.gyro_clean, axis=1) < 1e-9
    rest = still[2:-2] & still[:-4] & still[4:]  # away from the ends of a rest (second differences straddle them)
    rest = np.concatenate([[False, False], rest, [False, False]])
    assert rest.mean() > 0.05
    np.testing.assert_allclose(np.linalg.norm(lg.accel_clean[rest], axis=1), 9.81, atol=1e-6)


# ------------------------------------------------------------------------------------------ runs
@pytest.mark.slow
def test_quick_pretrain_writes_loadable_checkpoints_and_report(tmp_path):
    report = run_pretrain(tmp_path, "both", seed=0, quick=True)
    for name, kind, build in (
        ("posenet.pt", "posenet", _posenet_from),
        ("imu_denoiser.pt", "imu_denoiser", lambda p: ImuDenoiser(**p["model_config"])),
    ):
        payload = load_checkpoint(tmp_path / name, kind)
        assert payload["version"] == CHECKPOINT_VERSION and payload["kind"] == kind
        module = build(payload)
        load_into(module, tmp_path / name, kind)
        assert payload["meta"]["fingerprint"] == report["posenet" if kind == "posenet" else "denoiser"]["fingerprint"]
    assert json.loads((tmp_path / "pretrain_report.json").read_text())["seed"] == 0
    assert not list(tmp_path.glob(".*.tmp")) and not list(tmp_path.glob("*.tmp"))
    # the same command again finds both models done and trains nothing
    again = run_pretrain(tmp_path, "both", seed=0, quick=True)
    assert again["posenet"]["resumed"] and again["denoiser"]["resumed"]
    assert again["wall_s"] < report["wall_s"]


@pytest.mark.slow
def test_pretrain_is_deterministic_given_the_seed(tmp_path):
    settings = _tiny_settings()
    a = run_pretrain(tmp_path / "a", "both", seed=3, settings=settings)
    b = run_pretrain(tmp_path / "b", "both", seed=3, settings=settings)
    run_pretrain(tmp_path / "c", "denoiser", seed=4, settings=settings)
    for name, kind in (("posenet.pt", "posenet"), ("imu_denoiser.pt", "imu_denoiser")):
        sa = load_checkpoint(tmp_path / "a" / name, kind)["state_dict"]
        sb = load_checkpoint(tmp_path / "b" / name, kind)["state_dict"]
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a["posenet"]["heldout"] == b["posenet"]["heldout"]
    sc = load_checkpoint(tmp_path / "c" / "imu_denoiser.pt", "imu_denoiser")["state_dict"]
    sa = load_checkpoint(tmp_path / "a" / "imu_denoiser.pt", "imu_denoiser")["state_dict"]
    assert any(not torch.equal(sa[k], sc[k]) for k in sa), "another seed must give another model"
    assert not (tmp_path / "c" / "posenet.pt").exists()


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    from islam_gtsam.cli import main

    with pytest.raises(IslamError, match="--what"):
        run_pretrain(tmp_path, "everything")
    (tmp_path / "file").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["pretrain", "--quick", "--out", str(tmp_path / "file")])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "is a file" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_pretraining_one_part_keeps_the_other_parts_report_entry(tmp_path):
    """--what denoiser must not drop the pose network's entry of pretrain_report.json (and vice versa)."""
    posenet_entry = {
        "fingerprint": "0123456789abcdef",
        "wall_s": 321.0,
        "heldout": {"model": {"rotation_deg": {"mean": 0.9}}},
    }
    (tmp_path / "pretrain_report.json").write_text(json.dumps({"seed": 0, "what": "both", "posenet": posenet_entry}))
    report = run_pretrain(tmp_path, "denoiser", seed=0, settings=_tiny_settings())
    written = json.loads((tmp_path / "pretrain_report.json").read_text())
    assert written["posenet"] == posenet_entry
    assert written["denoiser"]["fingerprint"] == report["denoiser"]["fingerprint"]
    assert written["what"] == "denoiser" and written["runs"]["denoiser"]["what"] == "denoiser"
    # a report that is not JSON is replaced, not a crash
    (tmp_path / "pretrain_report.json").write_text("{half")
    run_pretrain(tmp_path, "denoiser", seed=0, settings=_tiny_settings())
    assert "posenet" not in json.loads((tmp_path / "pretrain_report.json").read_text())


def test_bias_priors_draw_what_they_say():
    rng = np.random.default_rng(0)
    wide = pretrain_imu.BiasPrior("log_uniform", (1e-3, 1e-1), (3e-3, 0.3), zero_fraction=0.25)
    b = wide.draw(rng, 4000)
    nonzero = np.abs(b).sum(1) > 0
    assert abs(nonzero.mean() - 0.75) < 0.03
    g = np.abs(b[nonzero, :3])
    assert g.min() >= 1e-3 and g.max() <= 1e-1
    # log-uniform: each decade holds half of the magnitudes
    assert abs((g < 1e-2).mean() - 0.5) < 0.03 and abs(np.sign(b[nonzero]).mean()) < 0.05
    gauss = pretrain_imu.BiasPrior("gaussian", (0.0, 5e-3), (0.0, 5e-2)).draw(rng, 20000)
    np.testing.assert_allclose(gauss.std(0), [5e-3] * 3 + [5e-2] * 3, rtol=0.03)


def test_a_corrupt_checkpoint_in_out_is_retrained_not_trusted(tmp_path):
    (tmp_path / "imu_denoiser.pt").write_bytes(b"half a checkpoint")
    settings = _tiny_settings()
    report = run_pretrain(tmp_path, "denoiser", seed=0, settings=settings)
    assert not report["denoiser"].get("resumed")
    load_checkpoint(tmp_path / "imu_denoiser.pt", "imu_denoiser")


# ------------------------------------------------------------------------------------------ shipped
def _shipped(name: str) -> Path:
    path = SHIPPED / name
    assert path.is_file(), f"the shipped checkpoint {path} is missing: see islam_gtsam/checkpoints/README.md"
    return path


def test_shipped_checkpoints_load_into_the_frontend_modules():
    for name, kind in (("posenet.pt", "posenet"), ("imu_denoiser.pt", "imu_denoiser")):
        path = _shipped(name)
        assert path.stat().st_size < 5 * 2**20
        payload = load_checkpoint(path, kind)
        assert payload["version"] == CHECKPOINT_VERSION
        assert "procedural" in payload["meta"]["trained_on"] or "simulated" in payload["meta"]["trained_on"]
        module = _posenet_from(payload) if kind == "posenet" else ImuDenoiser(**payload["model_config"])
        load_into(module, path, kind)
        assert all(torch.isfinite(p).all() for p in module.parameters())


def test_shipped_checkpoint_corrupt_or_mismatched_is_an_islam_error(tmp_path):
    data = _shipped("posenet.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 3])
    with pytest.raises(IslamError, match="corrupt") as exc:
        load_checkpoint(truncated, "posenet")
    assert "\n" not in str(exc.value)
    with pytest.raises(IslamError, match="expected 'imu_denoiser'"):
        load_checkpoint(_shipped("posenet.pt"), "imu_denoiser")
    with pytest.raises(IslamError, match="does not fit"):
        load_into(PoseNet((8, 8, 8, 8, 8), 16), _shipped("posenet.pt"), "posenet")
    with pytest.raises(IslamError, match="does not fit"):
        load_into(ImuDenoiser(hidden=16), _shipped("imu_denoiser.pt"), "imu_denoiser")


@pytest.mark.slow
def test_shipped_posenet_beats_trivial_baselines_on_held_out_dis_pairs():
    payload = load_checkpoint(_shipped("posenet.pt"), "posenet")
    model = _posenet_from(payload)
    model.load_state_dict(payload["state_dict"])
    report = payload["meta"]["report"]
    rng = np.random.default_rng(HELD_OUT_SEED)
    textures = pdata.make_textures(rng)
    scenes = [pdata.make_scene(rng, kind, textures) for kind in ("room", "street", "room")]
    dis = DISFlow("medium")
    # 448 x 320 working size (112 x 80 at 1/4): another camera than the default, held-out scenes
    pairs = [pdata.sample_dis_pair(rng, scenes[i % 3], (112, 80), dis) for i in range(9)]
    m = pretrain_posenet.evaluate(
        model, pairs, np.asarray(report["train_mean_omega"]), np.asarray(report["train_mean_direction"])
    )
    for metric in ("rotation_deg", "direction_deg"):
        for baseline in ("zero_motion", "mean_motion"):
            assert m["model"][metric]["mean"] < 0.7 * m[baseline][metric]["mean"], (metric, baseline, m)


@pytest.mark.slow
def test_shipped_denoiser_beats_the_raw_imu_on_held_out_logs_of_both_bias_regimes():
    """Held-out simulated logs (a seed never used in training) in the simulator's bias regime and a wide
    one: no preintegration error worse than the raw IMU's (1 % slack), the rotation clearly better."""
    payload = load_checkpoint(_shipped("imu_denoiser.pt"), "imu_denoiser")
    # the configuration it was trained and evaluated with is explicit, never the model's (changeable) defaults
    assert {"gyro_scale", "accel_scale", "rest_threshold", "correct_accel"} <= set(payload["model_config"])
    model = ImuDenoiser(**payload["model_config"])
    model.load_state_dict(payload["state_dict"])
    settings = pretrain_imu.DenoiserSettings(duration_s=25.0, eval_sequences=2)
    m = pretrain_imu.evaluate_regimes(model, pretrain_imu.heldout_logs(HELD_OUT_SEED, settings), settings)
    for regime, spans in m.items():
        for span, names in spans.items():
            for q in ("rotation_deg", "velocity_m_s", "position_m"):
                assert names["denoised"][q] <= 1.01 * names["raw"][q], (regime, span, q, names)
    for span in ("interval_50ms", "interval_1s"):
        assert m["wide_bias"][span]["denoised"]["rotation_deg"] < 0.6 * m["wide_bias"][span]["raw"]["rotation_deg"]
        assert m["wide_bias"][span]["oracle"]["rotation_deg"] < m["wide_bias"][span]["raw"]["rotation_deg"]
    report = payload["meta"]["report"]["heldout"]
    assert set(report) == {"sim_bias", "wide_bias", "unbiased_moving"}
    with torch.no_grad():
        lg = pretrain_imu.heldout_logs(HELD_OUT_SEED, settings)["sim_bias"][0]
        raw = torch.from_numpy(np.concatenate([lg.gyro_raw, lg.accel_raw], 1)[None, :220]).float()
        _, psd = model(raw)
    assert torch.isfinite(psd).all() and (psd > 0).all()
