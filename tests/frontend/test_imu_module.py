"""IMU module: real EuRoC log -> PVGOProblem arrays, plausibility flags."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from islam_gtsam.backend.problem import PVGOProblem
from islam_gtsam.config import load_config
from islam_gtsam.data.sequence import ImuSamples
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.imu import ImuFrontend, build_imu_frontend, dead_reckon_rotations
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser


@pytest.mark.data
def test_real_euroc_log_gives_problem_arrays(real_data):
    root = real_data("euroc/V1_02_medium_40s/mav0")
    raw = np.loadtxt(root / "imu0" / "data.csv", delimiter=",", comments="#")
    imu = ImuSamples(raw[:, 0].astype(np.int64), raw[:, 1:4], raw[:, 4:7])
    t_cam = np.arange(imu.t_ns[0] + 1_000_000, imu.t_ns[-1], 50_000_000, dtype=np.int64)[:200]
    front = build_imu_frontend(load_config(), ImuDenoiser())
    meas = front.measure(imu, t_cam)
    arrays = meas.to_problem_arrays()
    K = len(t_cam) - 1
    assert arrays["dR_imu"].shape == (K, 3, 3) and arrays["cov_imu"].shape == (K, 9, 9)
    assert arrays["dR_imu"].dtype == np.float64 and arrays["imu_valid"].all()
    # an untrained denoiser is the identity: same as no denoiser at all
    plain = ImuFrontend(None, front.config).measure(imu, t_cam)
    assert np.allclose(arrays["dv_imu"], plain.dv.numpy(), atol=1e-6)
    assert np.allclose(arrays["cov_imu"], plain.cov.numpy(), rtol=1e-4, atol=1e-15)
    fields = {f.name for f in dataclasses.fields(PVGOProblem)}
    problem = PVGOProblem(
        T_vo=np.tile(np.eye(4), (K, 1, 1)),
        R_world_body_dr=dead_reckon_rotations(arrays["dR_imu"], np.eye(3)),
        **{k: v for k, v in arrays.items() if k in fields},
    )
    assert problem.num_frames == len(t_cam)
    assert np.allclose(problem.dt_s, np.diff(t_cam) * 1e-9)
    # the body holds gravity in hover: |dv| ~ 9.81 m/s^2 * dt
    speed = np.linalg.norm(arrays["dv_imu"], axis=1) / arrays["dt_s"]
    assert 8.0 < np.median(speed) < 11.5


def test_implausible_intervals_are_flagged():
    t = np.arange(0, 1_000_000_000, 5_000_000, dtype=np.int64)
    gyro = np.zeros((len(t), 3))
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    gyro[60:70] = [0.0, 0.0, 500.0]  # a corrupt burst: 500 rad/s
    acc[120:125] = [1e4, 0.0, 0.0]
    meas = ImuFrontend().measure(ImuSamples(t, gyro, acc), t[::20])
    valid = meas.valid.numpy()
    assert not valid[3] and not valid[6]
    assert valid[[0, 1, 2, 4, 5, 7, 8]].all()
    arrays = meas.to_problem_arrays()
    assert np.array_equal(arrays["imu_valid"], valid)
    assert np.allclose(arrays["dR_imu"][3], np.eye(3)) and np.allclose(arrays["dv_imu"][6], 0.0)
    assert arrays["cov_imu"][3, 0, 0] >= 1e6 and np.isfinite(arrays["cov_imu"]).all()


def test_non_finite_samples_are_flagged_and_never_leave_as_nan():
    t = np.arange(0, 500_000_000, 5_000_000, dtype=np.int64)
    gyro = np.zeros((len(t), 3))
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    acc[45] = np.nan
    meas = ImuFrontend().measure(ImuSamples(t, gyro, acc), t[::20])
    arrays = meas.to_problem_arrays()
    assert arrays["imu_valid"].tolist() == [True, True, False, True]
    assert all(np.isfinite(v).all() for v in arrays.values() if v is not None)


def test_build_from_config():
    cfg = load_config()
    model = ImuDenoiser()
    assert build_imu_frontend(cfg, model).denoiser is model
    with pytest.raises(TypeError):  # the earlier (cfg, imu_rate_hz, denoiser) form is gone
        build_imu_frontend(cfg, 200.0, model)
    front = build_imu_frontend(cfg)
    assert front.denoiser is None and front.gyro_psd == pytest.approx(cfg.frontend.imu.gyro_noise_density**2)


def test_missing_imu_is_a_user_error():
    with pytest.raises(IslamError, match="no IMU"):
        ImuFrontend().measure(None, np.array([0, 1]))


@pytest.mark.data
@pytest.mark.parametrize("vo_veto", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_imu_only_stays_put_on_the_real_static_euroc_excerpt(real_data, vo_veto):
    """Real EuRoC V1_01, the first 4.7 s: the drone stands still with its rotors on (gyro and accel
    noise 5-25x the datasheet's). With the shipped denoiser and the pipeline's static levelling, IMU
    dead reckoning from rest drifts less than 0.2 m and 0.5 deg (raw: about 12 m and 22 deg, the gyro
    bias; before the denoiser's consistency gate saw vibration, it never engaged on this log).
    vo_veto: as the pipeline runs it, the real VO of the excerpt (shipped pose net) vetoes rests where it
    moves (ImuFrontend.set_vo_motion): it must not veto this standstill."""
    from pathlib import Path

    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.imu import standstill_duration_s
    from islam_gtsam.geometry.lie import so3_log
    from islam_gtsam.learning.checkpoint import load_checkpoint
    from islam_gtsam.pipeline import gravity_aligned_rotation, imu_dead_reckoning

    seq = open_sequence(real_data("euroc/V1_01_easy_micro"))
    cfg = load_config("euroc")
    payload = load_checkpoint(
        Path(__file__).resolve().parents[2] / "islam_gtsam/checkpoints/imu_denoiser.pt", "imu_denoiser"
    )
    denoiser = ImuDenoiser(**payload["model_config"])
    denoiser.load_state_dict(payload["state_dict"])
    t0 = int(seq.t_ns[0])
    imu = seq.imu.between(t0 - 500_000_000, int(seq.t_ns[-1]) + 500_000_000)
    still_s = standstill_duration_s(seq.imu, t0)
    assert still_s >= 1.0  # the whole excerpt is a standstill; the vibration must not end it at once
    T0 = np.eye(4)
    T0[:3, :3] = gravity_aligned_rotation(seq.imu, t0, seq.gravity_world, window_s=still_s)

    front = build_imu_frontend(cfg, denoiser)
    if vo_veto:
        from islam_gtsam.frontend.posenet import PoseNet
        from islam_gtsam.frontend.vo import build_vo
        from islam_gtsam.learning.checkpoint import load_model, posenet_kwargs

        posenet, _ = load_model("posenet", "", lambda c: PoseNet(**posenet_kwargs(c)))
        vo = build_vo(cfg, seq, posenet)
        meas = vo.measure(seq)
        vo.close()
        speed = np.linalg.norm(meas.T_vo[:, :3, 3], axis=1) / meas.dt_s
        front.set_vo_motion(seq.t_ns, meas.T_vo, meas.vo_valid)
        allowed = front.rest_sample_mask(imu).numpy()
        assert allowed.mean() > 0.9, (allowed.mean(), np.percentile(speed, [50, 90, 100]))

    def drift(denoise):
        import torch

        with torch.no_grad():
            arrays = (front if denoise else build_imu_frontend(cfg, None)).measure(imu, seq.t_ns).to_problem_arrays()
        K = len(seq.t_ns) - 1
        problem = PVGOProblem(
            dt_s=arrays["dt_s"],
            T_vo=np.tile(np.eye(4), (K, 1, 1)),
            dR_imu=arrays["dR_imu"],
            dp_imu=arrays["dp_imu"],
            dv_imu=arrays["dv_imu"],
            gravity_world=seq.gravity_world,
            T_world_body0=T0,
            v_world0=np.zeros(3),
        )
        T = imu_dead_reckoning(problem, cfg)
        pos = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1).max()
        ang = max(np.degrees(np.linalg.norm(so3_log(T[0, :3, :3].T @ R))) for R in T[:, :3, :3])
        return pos, ang

    pos, ang = drift(True)
    assert pos < 0.2 and ang < 0.5, (pos, ang)
    raw_pos, raw_ang = drift(False)
    assert raw_pos > 5.0 and raw_ang > 15.0  # the bias is there to remove


def test_standstill_ends_where_the_motion_starts_even_on_a_vibrating_imu():
    from islam_gtsam.frontend.imu import standstill_duration_s

    rng = np.random.default_rng(3)
    M = 1200  # 6 s at 200 Hz: 3 s still, then a gentle turn of 0.05 rad/s and a 0.2 m/s^2 push
    t_ns = np.arange(M, dtype=np.int64) * 5_000_000
    for noise in ((2.4e-3, 0.028), (0.05, 0.6)):  # datasheet-quiet, and rotors on (20x)
        gyro = rng.normal(0, noise[0], (M, 3)) + [0.01, -0.02, 0.05]
        acc = rng.normal(0, noise[1], (M, 3)) + [0.0, 0.0, 9.81]
        gyro[600:, 2] += 0.05 * np.minimum(1.0, (np.arange(M - 600) + 1) / 20.0)
        acc[600:, 0] += 0.2 * np.minimum(1.0, (np.arange(M - 600) + 1) / 20.0)
        d = standstill_duration_s(ImuSamples(t_ns, gyro, acc), 0)
        assert 2.8 <= d <= 3.3, (noise, d)
        # all still: the whole log (up to max_s)
        d_all = standstill_duration_s(ImuSamples(t_ns, gyro[:600], acc[:600]), 0)
        assert d_all >= 2.9, (noise, d_all)


def _shipped_denoiser():
    from pathlib import Path

    from islam_gtsam.learning.checkpoint import load_checkpoint

    path = Path(__file__).resolve().parents[2] / "islam_gtsam/checkpoints/imu_denoiser.pt"
    if not path.exists():
        pytest.skip("no shipped imu_denoiser.pt")
    payload = load_checkpoint(path, "imu_denoiser")
    denoiser = ImuDenoiser(**payload["model_config"])
    denoiser.load_state_dict(payload["state_dict"])
    return denoiser.eval()


def _straight_drive(seconds: float = 12.0, speed_m_s: float = 20.0, seed: int = 5):
    """A level car driving straight at a constant speed: to its IMU (datasheet noise, a gyro bias) the
    same log as a standstill. Returns (ImuSamples, t_cam_ns at 10 Hz, T_vo [K, 4, 4] of that drive, gyro bias)."""
    rng = np.random.default_rng(seed)
    rate = 200
    M = int(seconds * rate)
    t_ns = np.arange(M, dtype=np.int64) * (1_000_000_000 // rate)
    bias = np.array([0.004, -0.003, 0.006])
    gyro = rng.normal(0, 1.7e-4 * np.sqrt(rate), (M, 3)) + bias
    acc = rng.normal(0, 2e-3 * np.sqrt(rate), (M, 3)) + [0.0, 0.0, 9.81]
    t_cam = t_ns[20:-20:20]
    T_vo = np.tile(np.eye(4), (len(t_cam) - 1, 1, 1))
    T_vo[:, 0, 3] = speed_m_s * np.diff(t_cam) * 1e-9
    return ImuSamples(t_ns, gyro, acc), t_cam, T_vo, bias


def test_a_straight_constant_speed_drive_gives_no_rest_when_the_vo_sees_the_motion():
    """The denoiser alone takes a straight drive at constant speed for a standstill (its gyro bias is
    estimated from it); with the VO's motions (20 m/s) it takes no rest evidence: the correction is
    the prior mean, zero. A standstill the VO confirms in the middle of the drive is used."""
    denoiser = _shipped_denoiser()
    imu, t_cam, T_vo, bias = _straight_drive()
    cfg = load_config("kitti")
    import torch

    with torch.no_grad():
        alone = build_imu_frontend(cfg, denoiser).measure(imu, t_cam)
        # the IMU alone sees a rest: the bias it removes is the gyro's (within 30 %)
        g_alone = alone.bias_hat[:, 3:].mean(0)
        assert np.linalg.norm(g_alone - bias) < 0.3 * np.linalg.norm(bias), g_alone
        front = build_imu_frontend(cfg, denoiser)
        assert front.set_vo_motion(t_cam, T_vo, np.ones(len(T_vo), bool)) == len(T_vo)
        vetoed = front.measure(imu, t_cam)
        windows, mask = front.evidence_windows(imu)
        assert not mask.any()
        assert np.abs(vetoed.bias_hat).max() < 1e-5  # zero up to the float32 network's round-off
        # the car stops for 5 s in the middle: the VO says so, and the rest evidence there counts
        stop = T_vo.copy()
        k = np.arange(len(stop))
        stop[(k >= 35) & (k < 85), 0, 3] = 0.002  # VO noise at rest: 2 mm per pair
        front.set_vo_motion(t_cam, stop, np.ones(len(T_vo), bool))
        _, mask = front.evidence_windows(imu)
        allowed = front.rest_sample_mask(imu).numpy()
        t_rel = (imu.t_ns - t_cam[0]) * 1e-9
        assert allowed[(t_rel > 3.7) & (t_rel < 8.3)].all() and not allowed[(t_rel < 3.3) | (t_rel > 8.7)].any()
        stopped = front.measure(imu, t_cam)
        assert np.linalg.norm(stopped.bias_hat[:, 3:].mean(0) - bias) < 0.3 * np.linalg.norm(bias)
    # a flagged VO pair vetoes nothing; the VO's speed check is configurable
    from islam_gtsam.config import ImuConfig

    with pytest.raises(IslamError, match="imu.rest_max_vo_speed_m_s"):
        ImuFrontend(config=ImuConfig(rest_max_vo_speed_m_s=0.0))
    assert ImuFrontend().set_vo_motion(t_cam, T_vo, np.zeros(len(T_vo), bool)) == 0
