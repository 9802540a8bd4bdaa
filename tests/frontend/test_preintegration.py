"""Preintegration against gtsam's PreintegratedImuMeasurements on real EuRoC V1_02 and KITTI IMU,
1 s predictions against EuRoC ground truth, gradients, segment tiling."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.preintegration import build_segments, covariance_to_navstate, preintegrate
from islam_gtsam.frontend.torch_lie import so3_right_jacobian
from islam_gtsam.geometry.lie import quat_wxyz_to_rotmat, so3_log

gtsam = pytest.importorskip("gtsam")

GYRO_DENSITY, ACC_DENSITY = 1.6968e-4, 2.0e-3  # EuRoC ADIS16448 datasheet (imu0/sensor.yaml)


def _euroc_v102(real_data):
    root = real_data("euroc/V1_02_medium_40s/mav0")
    imu = np.loadtxt(root / "imu0" / "data.csv", delimiter=",", comments="#")
    gt = np.loadtxt(root / "gt0" / "data.csv", delimiter=",", comments="#")
    return imu[:, 0].astype(np.int64), imu[:, 1:4], imu[:, 4:7], gt


def _kitti_gtsam_imu():
    """gtsam's real KITTI 00 IMU (100 Hz) through the project's reader."""
    from islam_gtsam.data.kitti import read_gtsam_kitti_imu

    imu = read_gtsam_kitti_imu()
    return imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2


def _gtsam_intervals(grid, gyro, acc, bias_gyro, bias_acc):
    """gtsam's PreintegratedImuMeasurements on exactly the same segments (zero-order hold)."""
    params = gtsam.PreintegrationParams.MakeSharedU(0.0)  # no gravity: the back-end adds it
    params.setGyroscopeCovariance(GYRO_DENSITY**2 * np.eye(3))
    params.setAccelerometerCovariance(ACC_DENSITY**2 * np.eye(3))
    params.setIntegrationCovariance(np.zeros((3, 3)))
    bias = gtsam.imuBias.ConstantBias(bias_acc, bias_gyro)
    out = []
    for k in range(grid.dt_s.shape[0]):
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for j in np.flatnonzero(grid.dt_s[k] > 0):
            i = grid.idx0[k, j]
            pim.integrateMeasurement(acc[i], gyro[i], grid.dt_s[k, j])
        # gtsam's (tangent) covariance is on theta = Log dR with p, v additive in frame i; map its
        # rotation block to the right perturbation phi = Jr(theta) delta_theta of our convention
        J = np.eye(9)
        J[:3, :3] = so3_right_jacobian(torch.tensor(pim.preintegrated()[:3])).numpy()
        out.append((pim.deltaRij().matrix(), pim.deltaPij(), pim.deltaVij(), J @ pim.preintMeasCov() @ J.T))
    return out


def _sigma(cov):
    return np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))


def _compare(t_ns, gyro, acc, t_cam, bias_gyro, bias_acc):
    var_g, var_a = GYRO_DENSITY**2, ACC_DENSITY**2  # PSDs: gtsam's covariance parameters
    res = {}
    for scheme in ("euler", "midpoint"):
        res[scheme] = preintegrate(
            t_ns,
            torch.tensor(gyro),
            torch.tensor(acc),
            t_cam,
            bias_gyro,
            bias_acc,
            var_g,
            var_a,
            scheme=scheme,
            max_gap_s=0.5,
        )
    ref = _gtsam_intervals(build_segments(t_ns, t_cam, 0.5), gyro, acc, bias_gyro, bias_acc)
    R_ref = np.stack([r[0] for r in ref])
    p_ref = np.stack([r[1] for r in ref])
    v_ref = np.stack([r[2] for r in ref])
    C_ref = np.stack([r[3] for r in ref])
    err = {}
    for scheme, out in res.items():
        dR = out.dR.numpy()
        err[scheme] = np.stack(
            [
                np.linalg.norm(so3_log(np.swapaxes(R_ref, 1, 2) @ dR), axis=-1),
                np.linalg.norm(out.dp.numpy() - p_ref, axis=-1),
                np.linalg.norm(out.dv.numpy() - v_ref, axis=-1),
            ],
            1,
        )  # [K, 3]: rad, m, m/s
    sigma = _sigma(C_ref)  # [K, 9] gtsam's own propagated white-noise sigmas
    sig3 = np.stack([sigma[:, 0:3].min(1), sigma[:, 3:6].min(1), sigma[:, 6:9].min(1)], 1)
    return res, err, sig3, C_ref


@pytest.mark.data
def test_matches_gtsam_on_real_euroc_v102(real_data):
    t_ns, gyro, acc, gt = _euroc_v102(real_data)
    # 20 Hz camera times offset from the IMU clock, as in real EuRoC (partial segments at both ends)
    t_cam = np.arange(t_ns[0] + 3_000_000, t_ns[-1] - 10**8, 50_000_000, dtype=np.int64)
    bias_gyro, bias_acc = gt[0, 11:14], gt[0, 14:17]
    res, err, sig3, C_ref = _compare(t_ns, gyro, acc, t_cam, bias_gyro, bias_acc)
    ratio = err["euler"] / sig3
    logging.getLogger(__name__).info(
        "euler vs gtsam: max |dR| %.2e rad, |dp| %.2e m, |dv| %.2e m/s; max ratio to sigma %s",
        *err["euler"].max(0),
        ratio.max(0),
    )
    # Same scheme as gtsam; what is left is gtsam's tangent-space rotation update
    # (theta += H(theta)^-1 w dt, second order in w dt) against our R Exp(w dt): < 1e-6 rad per
    # 50 ms, below 1 % of the white-noise sigma of every component.
    assert err["euler"][:, 0].max() < 1e-6
    assert err["euler"][:, 1].max() < 1e-8 and err["euler"][:, 2].max() < 1e-6
    assert ratio.max() < 0.01
    # the covariance equals gtsam's first-order propagation, every entry relative to its scale
    _assert_cov_close(res["euler"].cov.numpy(), C_ref, 1e-5)
    # while the NavState-local convention differs visibly: the check can tell conventions apart
    navstate = covariance_to_navstate(res["euler"].cov, res["euler"].dR).numpy()
    assert _cov_distance(navstate, C_ref) > 1e-5
    # midpoint differs from gtsam's zero-order hold by about a half-sample (2.5 ms) shift of the
    # signal: on this vibrating MAV that is well above the white-noise sigma (a modelling choice,
    # not an error), but still small in absolute terms
    assert err["midpoint"][:, 0].max() < 5e-3 and err["midpoint"][:, 2].max() < 3e-2


def _cov_distance(C, C_ref):
    """Largest |C - C_ref| entry normalized by sqrt(C_ii C_jj) (a correlation-scale error)."""
    d = np.sqrt(np.diagonal(C_ref, axis1=1, axis2=2))
    return float(np.abs((C - C_ref) / (d[:, :, None] * d[:, None, :])).max())


def _assert_cov_close(C, C_ref, tol):
    assert _cov_distance(C, C_ref) < tol


def test_matches_gtsam_on_real_kitti_imu():
    t_ns, gyro, acc = _kitti_gtsam_imu()
    t_ns, gyro, acc = t_ns[:6000], gyro[:6000], acc[:6000]  # 60 s at 100 Hz
    t_cam = np.arange(t_ns[0] + 1_234_567, t_ns[-1] - 10**8, 100_000_000, dtype=np.int64)  # 10 Hz
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.05, -0.02, 0.1])
    res, err, sig3, C_ref = _compare(t_ns, gyro, acc, t_cam, bg, ba)
    assert err["euler"][:, 0].max() < 1e-6 and err["euler"][:, 2].max() < 1e-6
    assert (err["euler"] / sig3).max() < 0.01
    _assert_cov_close(res["euler"].cov.numpy(), C_ref, 1e-5)
    # the midpoint scheme's half-sample shift matters at 100 Hz on a vibrating car, too
    assert err["midpoint"][:, 0].max() < 5e-3 and err["midpoint"][:, 2].max() < 3e-2


@pytest.mark.data
@pytest.mark.parametrize("scheme", ["euler", "midpoint"])
def test_one_second_predictions_land_within_centimetres_on_v102(real_data, scheme):
    t_ns, gyro, acc, gt = _euroc_v102(real_data)
    tg = gt[:, 0].astype(np.int64)
    P, R, V, BG, BA = gt[:, 1:4], quat_wxyz_to_rotmat(gt[:, 4:8]), gt[:, 8:11], gt[:, 11:14], gt[:, 14:17]
    g = np.array([0.0, 0.0, -9.81])
    end = np.searchsorted(tg, t_ns[-1]) - 1
    pos_err, rot_err, const_vel_err = [], [], []
    for offset in range(0, 40, 10):  # ground truth at 40 Hz: windows of exactly 1 s, 4 phases
        idx = np.arange(offset, end, 40)
        # one batched call: consecutive 1 s intervals, each from its own ground-truth state
        out = preintegrate(
            t_ns,
            torch.tensor(gyro),
            torch.tensor(acc),
            tg[idx],
            scheme=scheme,
            bias_gyro=_bias_at(t_ns, tg[idx], BG[idx]),
            bias_acc=_bias_at(t_ns, tg[idx], BA[idx]),
        )
        assert out.valid.all()
        i0, i1 = idx[:-1], idx[1:]
        dt = ((tg[i1] - tg[i0]) * 1e-9)[:, None]
        p1 = P[i0] + V[i0] * dt + 0.5 * g * dt**2 + (R[i0] @ out.dp.numpy()[..., None])[..., 0]
        R1 = R[i0] @ out.dR.numpy()
        pos_err.append(np.linalg.norm(p1 - P[i1], axis=1))
        rot_err.append(np.linalg.norm(so3_log(np.swapaxes(R1, 1, 2) @ R[i1]), axis=1))
        const_vel_err.append(np.linalg.norm(P[i0] + V[i0] * dt - P[i1], axis=1))
    pos_err, rot_err, const_vel_err = (np.concatenate(x) for x in (pos_err, rot_err, const_vel_err))
    assert len(pos_err) > 100
    # limited by the ground truth's own velocity (its finite differences disagree with it by up to 3 cm/s)
    assert np.median(pos_err) < 0.04 and np.percentile(pos_err, 90) < 0.06 and pos_err.max() < 0.10
    assert np.median(rot_err) < np.deg2rad(0.5)
    assert np.median(pos_err) < 0.2 * np.median(const_vel_err)  # the IMU carries the information


def _bias_at(t_ns, t_start, bias_start):
    """Per-sample bias: the ground-truth bias at the start of the interval each sample falls in."""
    k = np.clip(np.searchsorted(t_start, t_ns, side="right") - 1, 0, len(t_start) - 1)
    return bias_start[k]


def test_segments_tile_every_interval_exactly():
    t_imu = np.arange(0, 1_000_000_000, 5_000_000, dtype=np.int64) + 1_000
    t_cam = np.array([2_000_000, 51_000_000, 100_000_000, 100_500_000, 400_000_000], dtype=np.int64)
    grid = build_segments(t_imu, t_cam)
    assert np.allclose(grid.dt_s.sum(1), np.diff(t_cam) * 1e-9, atol=1e-15)
    assert (grid.dt_s >= 0).all() and grid.coverage_ok.all()
    # the held sample starts at or before its segment
    starts = t_cam[:-1, None] + np.concatenate([np.zeros((4, 1)), np.cumsum(grid.dt_s, 1)[:, :-1] * 1e9], 1)
    assert (t_imu[grid.idx0] <= np.round(starts) + 1).all()


def test_uncovered_and_gappy_intervals_are_flagged():
    t_imu = np.concatenate([np.arange(0, 500, 5), np.arange(700, 1000, 5)]).astype(np.int64) * 1_000_000
    t_cam = np.array([10, 100, 400, 800, 1200], dtype=np.int64) * 1_000_000
    out = preintegrate(t_imu, torch.zeros(len(t_imu), 3), torch.zeros(len(t_imu), 3), t_cam, scheme="midpoint")
    # [400, 800] ms spans the 500-700 ms gap; [800, 1200] ms runs past the log's end
    assert out.valid.tolist() == [True, True, False, False]
    assert torch.isfinite(out.dp).all()


def test_constant_motion_matches_closed_form():
    """Constant body rate and specific force: R = Exp(w T), v = int R(t) a dt in closed form."""
    rate, T = 200.0, 0.5
    t_imu = np.arange(0, int(T * 1e9) + 1, int(1e9 / rate), dtype=np.int64)
    w = np.array([0.0, 0.0, 0.8])
    a = np.array([1.0, 0.0, 9.81])
    out = preintegrate(
        t_imu,
        torch.tensor(np.tile(w, (len(t_imu), 1))),
        torch.tensor(np.tile(a, (len(t_imu), 1))),
        t_imu[[0, -1]],
        scheme="midpoint",
    )
    wz = w[2]
    v_true = np.array([np.sin(wz * T), 1 - np.cos(wz * T), 0.0]) / wz * a[0] + np.array([0, 0, a[2] * T])
    p_true = np.array([(1 - np.cos(wz * T)) / wz**2, T / wz - np.sin(wz * T) / wz**2, 0.0]) * a[0] + np.array(
        [0, 0, 0.5 * a[2] * T**2]
    )
    assert np.allclose(
        out.dR[0].numpy(), quat_wxyz_to_rotmat(np.array([np.cos(wz * T / 2), 0, 0, np.sin(wz * T / 2)])), atol=1e-12
    )
    assert np.allclose(out.dv[0].numpy(), v_true, atol=1e-5)
    assert np.allclose(out.dp[0].numpy(), p_true, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["euler", "midpoint"])
def test_gradcheck_wrt_measurements_and_biases(scheme):
    rng = np.random.default_rng(2)
    t_imu = np.arange(0, 80_000_000, 10_000_000, dtype=np.int64)
    t_cam = np.array([3_000_000, 32_000_000, 61_000_000], dtype=np.int64)
    gyro = torch.tensor(rng.normal(0, 0.5, (len(t_imu), 3)), requires_grad=True)
    acc = torch.tensor(rng.normal(0, 2.0, (len(t_imu), 3)) + [0, 0, 9.81], requires_grad=True)
    bg = torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64, requires_grad=True)

    def fn(gyro, acc, bg):
        out = preintegrate(t_imu, gyro, acc, t_cam, bias_gyro=bg, gyro_psd=1e-6, acc_psd=1e-4, scheme=scheme)
        return out.dR, out.dp, out.dv, out.cov

    assert torch.autograd.gradcheck(fn, (gyro, acc, bg), eps=1e-6, atol=1e-6, fast_mode=True)


@pytest.mark.slow
def test_covariance_matches_monte_carlo_in_frame_k():
    """Noisy copies of one 0.2 s interval, integrated as one batch: the spread of (phi, dp, dv)
    in frame k matches the propagated covariance."""
    rng = np.random.default_rng(5)
    n_mc, S = 2500, 40
    t_imu = np.arange(0, n_mc * S + 1, dtype=np.int64) * 5_000_000  # 200 Hz
    t_cam = t_imu[::S]
    gyro = np.tile([0.3, -0.5, 1.0], (len(t_imu), 1))
    acc = np.tile([2.0, 1.0, 9.81], (len(t_imu), 1))
    var_g, var_a = 1e-3, 1e-2  # per-sample variances; as PSDs: variance * sample period (5 ms)
    nominal = preintegrate(
        t_imu[: S + 1],
        torch.tensor(gyro[: S + 1]),
        torch.tensor(acc[: S + 1]),
        t_cam[:2],
        gyro_psd=var_g * 5e-3,
        acc_psd=var_a * 5e-3,
        scheme="midpoint",
    )
    C = nominal.cov[0].numpy()
    g = gyro + rng.normal(0, np.sqrt(var_g), gyro.shape)
    a = acc + rng.normal(0, np.sqrt(var_a), acc.shape)
    o = preintegrate(t_imu, torch.tensor(g), torch.tensor(a), t_cam, scheme="midpoint")
    phi = so3_log(nominal.dR[0].numpy().T @ o.dR.numpy())
    samples = np.concatenate([phi, (o.dp - nominal.dp).numpy(), (o.dv - nominal.dv).numpy()], 1)
    C_mc = np.cov(samples.T)
    assert np.allclose(np.sqrt(np.diag(C_mc)), np.sqrt(np.diag(C)), rtol=0.06)
    # cross terms too (the rotation-velocity coupling through [a]x)
    corr = C / np.sqrt(np.outer(np.diag(C), np.diag(C)))
    corr_mc = C_mc / np.sqrt(np.outer(np.diag(C_mc), np.diag(C_mc)))
    assert np.abs(corr - corr_mc).max() < 0.1


def _moving_log(M=400, seed=11):
    rng = np.random.default_rng(seed)
    t_ns = np.cumsum(rng.integers(4_900_000, 5_100_000, M)).astype(np.int64)  # jittered 200 Hz
    t = (t_ns - t_ns[0]) * 1e-9
    gyro = np.column_stack([0.8 * np.sin(1.3 * t + k) for k in range(3)]) + rng.normal(0, 0.01, (M, 3))
    acc = np.column_stack([2.0 * np.cos(0.9 * t + k) for k in range(3)]) + [0.0, 0.0, 9.81]
    t_cam = np.linspace(t_ns[2], t_ns[-3], 9).astype(np.int64)
    return t_ns, gyro, acc, t_cam


@pytest.mark.parametrize("scheme", ["euler", "midpoint"])
def test_bias_jacobians_match_central_differences(scheme):
    """d[phi, dp, dv] / d[b_acc, b_gyro] of every interval against re-preintegrating with perturbed biases."""
    t_ns, gyro, acc, t_cam = _moving_log()
    b_g, b_a = np.array([0.01, -0.02, 0.015]), np.array([0.1, -0.05, 0.2])
    base = preintegrate(t_ns, gyro, acc, t_cam, b_g, b_a, scheme=scheme)
    J = base.bias_jac.numpy()
    h = 1e-6
    for col in range(6):
        e = np.zeros(6)
        e[col] = h
        plus = preintegrate(t_ns, gyro, acc, t_cam, b_g + e[3:], b_a + e[:3], scheme=scheme)
        minus = preintegrate(t_ns, gyro, acc, t_cam, b_g - e[3:], b_a - e[:3], scheme=scheme)
        R0 = base.dR.numpy()
        dphi = np.stack(
            [so3_log(R0[k].T @ plus.dR[k].numpy()) - so3_log(R0[k].T @ minus.dR[k].numpy()) for k in range(len(R0))]
        ) / (2 * h)
        ddp = (plus.dp - minus.dp).numpy() / (2 * h)
        ddv = (plus.dv - minus.dv).numpy() / (2 * h)
        np.testing.assert_allclose(J[:, 0:3, col], dphi, atol=1e-7)
        np.testing.assert_allclose(J[:, 3:6, col], ddp, atol=1e-7)
        np.testing.assert_allclose(J[:, 6:9, col], ddv, atol=1e-7)


def test_bias_corrected_deltas_match_gtsam_predict():
    """gtsam's PreintegratedImuMeasurements corrects its deltas to first order in the bias (its tangent
    H matrices approximate the rotation's effect slightly differently); ours, from the same samples,
    agree to far below the correction itself (~1e-3 m, m/s here)."""
    t_ns, gyro, acc, t_cam = _moving_log()
    ours = preintegrate(t_ns, gyro, acc, t_cam, scheme="euler")
    grid = build_segments(t_ns, t_cam)
    db = np.array([0.05, -0.03, 0.02, 0.004, -0.002, 0.003])  # [acc, gyro]
    params = gtsam.PreintegrationParams.MakeSharedU(0.0)
    for k in range(len(t_cam) - 1):
        pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
        for j in np.flatnonzero(grid.dt_s[k] > 0):
            i = grid.idx0[k, j]
            pim.integrateMeasurement(acc[i], gyro[i], grid.dt_s[k, j])
        pred = pim.predict(gtsam.NavState(), gtsam.imuBias.ConstantBias(db[:3], db[3:]))
        J = ours.bias_jac[k].numpy()
        np.testing.assert_allclose(ours.dp[k].numpy() + J[3:6] @ db, pred.position(), atol=1e-6)
        np.testing.assert_allclose(ours.dv[k].numpy() + J[6:9] @ db, pred.velocity(), atol=1e-6)
        R = ours.dR[k].numpy() @ gtsam.Rot3.Expmap(J[0:3] @ db).matrix()
        assert np.linalg.norm(so3_log(R.T @ pred.attitude().matrix())) < 1e-5  # second order in db
