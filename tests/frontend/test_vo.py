"""VO module glue on real KITTI 06 frames (with an oracle pose module standing in for a trained
network), validity flags, PVGOProblem arrays."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from islam_gtsam.config import ScaleConfig, StereoConfig, VOConfig, load_config
from islam_gtsam.data.sequence import PinholeCamera, Sequence
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.disparity import SGBMDisparity
from islam_gtsam.frontend.flow import DISFlow
from islam_gtsam.frontend.posenet import PoseNet
from islam_gtsam.frontend.vo import StereoVO, build_vo
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp, so3_log

KITTI_CAM = PinholeCamera(707.0912, 707.0912, 601.8873, 183.1104, 1226, 370)
KITTI_BASELINE_M = 0.537150
# a non-trivial body frame (x forward, z up, camera 1.2 m ahead) so the conjugation matters
T_BODY_CAM0 = make_se3(
    np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]) @ so3_exp([0.01, -0.02, 0.03]),
    np.array([1.2, 0.1, -0.3]),
)


class OraclePose(nn.Module):
    """Returns a fixed camera motion T_cam0k_cam0k+1 as (omega, unit t): a perfectly trained net."""

    def __init__(self, T_c: np.ndarray):
        super().__init__()
        self.omega = torch.tensor(so3_log(T_c[:, :3, :3]), dtype=torch.float32)
        t = T_c[:, :3, 3]
        self.t_unit = torch.tensor(t / np.linalg.norm(t, axis=1, keepdims=True), dtype=torch.float32)
        self.calls = 0

    def forward(self, flow, intrinsics):
        B = flow.shape[0]
        out = self.omega[self.calls : self.calls + B], self.t_unit[self.calls : self.calls + B]
        self.calls += B
        return out


def _kitti(real_data):
    root = real_data("kitti/06_frames")
    poses = np.loadtxt(root / "06_poses.txt").reshape(-1, 3, 4)
    T_world_cam0 = np.tile(np.eye(4), (len(poses), 1, 1))
    T_world_cam0[:, :3] = poses
    img = {name: cv2.imread(str(root / f"kitti06-{name}.png"), cv2.IMREAD_GRAYSCALE) for name in ("12", "13", "12-R")}
    return T_world_cam0, img


def _sequence(frames, t_ns):
    return Sequence(
        name="kitti06-excerpt",
        format="kitti",
        root="",
        t_ns=np.asarray(t_ns, np.int64),
        camera=KITTI_CAM,
        baseline_m=KITTI_BASELINE_M,
        T_body_cam0=T_BODY_CAM0,
        load_stereo=lambda k: frames[k],
    )


@pytest.mark.data
def test_stereo_vo_on_real_kitti06_pair(real_data):
    T_wc, img = _kitti(real_data)
    T_c = invert_se3(T_wc[12]) @ T_wc[13]  # camera motion 12 -> 13 (1.19 m)
    # frame 13's right image is not needed for the pair 12 -> 13 (stereo of frame k only)
    seq = _sequence([(img["12"], img["12-R"]), (img["13"], img["13"])], [0, 103_000_000])
    # the kitti preset (working size 640x192: KITTI is never stretched to 640x448; flow and edges at
    # 640x192, stereo at 320x96, two threads); measured -1.3 % on this pair
    vo = build_vo(load_config("kitti"), seq, OraclePose(T_c[None]))
    assert vo.working_size == (640, 192)
    meas = vo.measure(seq)
    assert meas.T_vo.shape == (1, 4, 4) and meas.T_vo.dtype == np.float64
    assert meas.vo_valid.all()
    truth_body = T_BODY_CAM0 @ T_c @ invert_se3(T_BODY_CAM0)
    assert np.allclose(meas.T_vo[0, :3, :3], truth_body[:3, :3], atol=1e-5)
    true_len = np.linalg.norm(T_c[:3, 3])
    assert abs(meas.scale[0] - true_len) / true_len < 0.04
    # the body-frame translation is the conjugated camera translation at the stereo scale
    assert np.linalg.norm(meas.T_vo[0, :3, 3] - truth_body[:3, 3]) < 0.05 * true_len + 0.05 * np.linalg.norm(
        T_BODY_CAM0[:3, 3]
    )
    assert meas.num_pixels[0] > 1000 and 0 < meas.rms_px[0] < 5


def test_textureless_pair_is_flagged_with_identity_motion():
    flat = np.full((370, 1226), 128, np.uint8)
    seq = _sequence([(flat, flat)] * 3, [0, 100_000_000, 200_000_000])
    vo = StereoVO(KITTI_CAM, KITTI_BASELINE_M, T_BODY_CAM0, DISFlow("ultrafast"), SGBMDisparity(), PoseNet())
    meas = vo.measure(seq, batch_size=1)
    assert meas.vo_valid.tolist() == [False, False]
    assert np.allclose(meas.T_vo, np.eye(4)) and np.isfinite(meas.T_vo).all()


def test_implausible_motion_is_flagged():
    """A scale of 10 m in 0.1 s (100 m/s) from the corrector is rejected by the speed bound."""
    from tests.frontend._synthetic import scene

    depth, flow, K, R, t = scene(B=1, h=28, w=40, dtype=torch.float32)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[0].numpy(), t[0].numpy() * 10 / float(t.norm())  # a 10 m step
    T_c = invert_se3(T)  # the pose net predicts T_cam0k_cam0k+1
    vo = StereoVO(
        PinholeCamera(36.0, 36.0, 19.5, 13.5, 40, 28),
        0.5,
        np.eye(4),
        DISFlow(),
        SGBMDisparity(),
        OraclePose(T_c[None]),
        working_size=(40, 28),
        factor=1,
        stereo=StereoConfig(compute_scale=1),
        scale=ScaleConfig(min_pixels=10),
    )
    from islam_gtsam.frontend.vo import PairInputs

    depth_scaled = depth * 10 / float(t.norm())  # consistent scene at the larger scale
    disparity = torch.full_like(depth, 5.0)  # above the mask threshold everywhere
    inputs = PairInputs(flow, disparity, depth_scaled, torch.ones_like(depth, dtype=torch.bool), K)
    out = vo.forward(inputs, torch.tensor([0.1]))
    assert float(out.scale) == pytest.approx(10.0, rel=1e-3)
    assert not out.valid.any()
    vo.posenet.calls = 0
    assert vo.forward(inputs, torch.tensor([1.0])).valid.all()  # 10 m/s is plausible


def test_bad_working_size_is_a_user_error():
    with pytest.raises(IslamError, match="divisible"):
        StereoVO(KITTI_CAM, KITTI_BASELINE_M, np.eye(4), DISFlow(), SGBMDisparity(), PoseNet(), working_size=(642, 448))


def test_vo_forward_is_differentiable_into_the_pose_network():
    """Gradients of the body-frame motion reach every pose-network parameter through the scale fit."""
    from islam_gtsam.frontend.vo import PairInputs
    from tests.frontend._synthetic import scene

    torch.manual_seed(0)
    depth, flow, K, R, t = scene(B=2, h=28, w=40, dtype=torch.float32)
    net = PoseNet(channels=(8, 16, 16, 16, 16), hidden=16)
    with torch.no_grad():
        net.rot.weight.normal_(0, 1e-2)
    vo = StereoVO(
        PinholeCamera(36.0, 36.0, 19.5, 13.5, 40, 28),
        0.5,
        T_BODY_CAM0,
        DISFlow(),
        SGBMDisparity(),
        net,
        working_size=(40, 28),
        factor=1,
        stereo=StereoConfig(compute_scale=1),
        scale=ScaleConfig(min_pixels=10),
    )
    inputs = PairInputs(flow, torch.full_like(depth, 5.0), depth, torch.ones_like(depth, dtype=torch.bool), K)
    out = vo.forward(inputs)
    assert out.T_body.shape == (2, 4, 4) and torch.isfinite(out.T_body).all()
    out.T_body[:, :3, :].sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_images_of_another_size_than_the_calibration_are_a_user_error():
    vo = StereoVO(KITTI_CAM, KITTI_BASELINE_M, np.eye(4), DISFlow(), SGBMDisparity(), PoseNet())
    small = np.zeros((100, 200), np.uint8)
    with pytest.raises(IslamError, match="calibrated size"):
        vo.pair_inputs(small, small, small)


@pytest.mark.slow
def test_frontend_never_imports_gtsam():
    import subprocess
    import sys

    code = (
        "import sys, islam_gtsam.frontend.vo, islam_gtsam.frontend.imu, islam_gtsam.frontend.scale; "
        "sys.exit(1 if 'gtsam' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# ---------------------------------------------------------------- reduced resolution, threads, frame reuse
OLD_FRONTEND = {
    "frontend.vo.flow_compute_scale": 1,
    "frontend.stereo.compute_scale": 2,
    "frontend.stereo.sgbm_mode": "sgbm",
    "frontend.scale.edge_compute_scale": 1,
    "frontend.vo.threads": 1,
}


@pytest.mark.data
def test_full_resolution_path_stays_selectable_and_accurate(real_data):
    """The pre-issue-6 front-end (flow at 640x448, SGBM at 320x224, Canny at 640x448, sequential) through
    config overrides: on the real pair 12 -> 13 its stereo scale is within 1 % (measured -0.5 %)."""
    T_wc, img = _kitti(real_data)
    T_c = invert_se3(T_wc[12]) @ T_wc[13]
    seq = _sequence([(img["12"], img["12-R"]), (img["13"], img["13"])], [0, 103_000_000])
    vo = build_vo(load_config(None, OLD_FRONTEND), seq, OraclePose(T_c[None]))
    assert (vo.flow_scale, vo.disparity_scale, vo.edge_scale, vo.threads) == (1, 2, 1, 1)
    meas = vo.measure(seq)
    true_len = np.linalg.norm(T_c[:3, 3])
    assert meas.vo_valid.all() and abs(meas.scale[0] - true_len) / true_len < 0.01


def _textured_sequence(n=5, h=370, w=1226, step_px=3.0, disparity_px=20.0):
    """n frames of a random texture translating left by step_px per frame, with a constant disparity."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.random((h, w + 200)).astype(np.float32), (0, 0), 2.0)
    base = ((base - base.min()) / (base.max() - base.min()) * 255).astype(np.uint8)

    def at(offset):
        M = np.float32([[1, 0, -offset], [0, 1, 0]])
        return cv2.warpAffine(base, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    frames = [(at(50 + k * step_px), at(50 + k * step_px + disparity_px)) for k in range(n)]
    return _sequence(frames, np.arange(n) * 100_000_000)


def test_threads_and_pipelined_batches_give_the_same_numbers_as_sequential():
    """frontend.vo.threads 2 (flow beside disparity + edges, pose net beside the next batch) is a schedule,
    not an approximation: identical measurements to the sequential run, batches of 2 over 5 frames
    (two full batches and a remainder)."""
    seq = _textured_sequence()
    results, ticks = [], []

    def progress(pairs):  # a tqdm-like wrapper: measure advances it once per pair
        for i in pairs:
            ticks.append(i)
            yield i

    torch.manual_seed(0)
    net = PoseNet()  # one network for both schedules (a fresh one would have other random weights)
    for threads in (1, 2):
        cfg = load_config(None, {"frontend.vo.threads": threads})
        vo = build_vo(cfg, seq, net)
        results.append(vo.measure(seq, batch_size=2, progress=progress if threads == 2 else None))
        vo.close()
    assert ticks == [0, 1, 2, 3]
    a, b = results
    assert a.T_vo.shape == (4, 4, 4)
    for field in ("T_vo", "vo_valid", "scale", "num_pixels", "rms_px"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


def test_each_frame_is_resized_once_and_a_refilled_buffer_is_not_mistaken(monkeypatch):
    import islam_gtsam.frontend.vo as vo_module

    calls = []
    real = vo_module.resize_to
    monkeypatch.setattr(vo_module, "resize_to", lambda img, w, h: calls.append(img.shape) or real(img, w, h))
    seq = _textured_sequence(n=4)
    vo = build_vo(load_config(), seq, PoseNet())
    vo.measure(seq, batch_size=16)
    assert len(calls) == 4 + 3  # every left image once, the right image of each pair's first frame once
    # a reader that refills one buffer in place: left k of each pair arrives in the same array object,
    # so a cache keyed by identity would hand pair 1 the images of frame 0; content decides instead
    frames = [seq.stereo(k) for k in range(3)]
    fresh = [vo.pair_inputs(frames[k][0], frames[k + 1][0], frames[k][1]) for k in range(2)]
    buf = np.empty_like(frames[0][0])
    for k in range(2):
        buf[...] = frames[k][0]
        refilled = vo.pair_inputs(buf, frames[k + 1][0].copy(), frames[k][1])
        assert torch.equal(refilled.flow, fresh[k].flow) and torch.equal(refilled.edges, fresh[k].edges)
    vo.close()


def test_reduced_resolution_inputs_are_on_the_quarter_grid_in_its_pixels():
    """Default chain on a pure image translation of 3 px per frame and a 20 px disparity (working px
    of the 1226x370 native frames; 640x448 asked, so 640x192, aspect kept, never an upsampled height):
    flow and disparity on the 160x48 grid in its pixels."""
    seq = _textured_sequence(n=2)
    vo = build_vo(load_config(), seq, PoseNet())
    (left0, right0), (left1, _) = seq.stereo(0), seq.stereo(1)
    inputs = vo.pair_inputs(left0, left1, right0)
    sx = 640 / 1226 / 4  # native px -> 1/4-grid px
    assert inputs.flow.shape == (1, 2, 48, 160) and inputs.disparity.shape == (1, 48, 160)
    inner = (slice(10, -10), slice(20, -10))
    assert float(inputs.flow[0, 0][inner].median()) == pytest.approx(-3.0 * sx, abs=0.03)
    assert float(inputs.flow[0, 1][inner].median()) == pytest.approx(0.0, abs=0.03)
    assert float(inputs.disparity[0][inner].nanmedian()) == pytest.approx(20.0 * sx, abs=0.08)
    stages = vo.timer.per_pair_ms(1)
    assert {"resize", "flow", "disparity", "edges"} <= set(stages)
    assert all(v["wall_ms"] >= 0 and v["cpu_ms"] >= 0 for v in stages.values())
    vo.close()


def test_compute_scales_that_do_not_divide_the_grid_are_user_errors():
    with pytest.raises(IslamError, match="divide"):
        StereoVO(
            KITTI_CAM,
            KITTI_BASELINE_M,
            np.eye(4),
            DISFlow(),
            SGBMDisparity(),
            PoseNet(),
            vo=VOConfig(flow_compute_scale=3),
        )
    with pytest.raises(IslamError, match="threads"):
        StereoVO(KITTI_CAM, KITTI_BASELINE_M, np.eye(4), DISFlow(), SGBMDisparity(), PoseNet(), vo=VOConfig(threads=0))


def _dis_texture(h=192, w=640, seed=7):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)


def _moved(img, du):
    M = np.float32([[1, 0, du], [0, 1, 0]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_temporal_flow_reaches_displacements_dis_misses():
    """DIS from zero loses a 90 px shift on 640x192 (its coarsest level is 1/16); seeded by the previous
    pair's flow (the same motion before) it finds it; a pair that does not follow the last one starts
    from zero. A wrong seed is the method's known weakness: a reversal of 20 px after 90 px is found from
    zero but not from the seed (docs/frontend.md: sharp turns at low speed on KITTI 00)."""
    cam = PinholeCamera(370.0, 370.0, 319.5, 95.5, 640, 192)
    seeded_cfg, plain_cfg = (VOConfig(flow_compute_scale=1, flow_temporal_init=on) for on in (True, False))
    vo = StereoVO(cam, 0.54, np.eye(4), DISFlow("medium"), SGBMDisparity(), PoseNet(), (640, 192), vo=seeded_cfg)
    plain = StereoVO(cam, 0.54, np.eye(4), DISFlow("medium"), SGBMDisparity(), PoseNet(), (640, 192), vo=plain_cfg)
    inner = (slice(10, -10), slice(30, -30))  # 1/4 grid, away from the borders the shift uncovers
    frames = [_dis_texture()]
    for du in (60.0, 90.0, 90.0, -20.0):
        frames.append(_moved(frames[-1], du))

    def flow_px(v, k0, k1):
        return float(v._flow_part(v._frame(frames[k0]), v._frame(frames[k1]))[0, 0][inner].median()) * 4

    got = [flow_px(vo, k, k + 1) for k in range(3)]
    assert abs(flow_px(plain, 1, 2) - 90.0) > 10.0  # from zero, DIS misses it
    assert got[0] == pytest.approx(60.0, abs=0.5)  # from zero: within DIS's reach
    assert got[1] == pytest.approx(90.0, abs=0.5) and got[2] == pytest.approx(90.0, abs=0.5)
    assert flow_px(plain, 3, 4) == pytest.approx(-20.0, abs=0.5)
    assert abs(flow_px(vo, 3, 4) + 20.0) > 5.0  # misled by the +90 seed
    # not a continuation: from zero again (frames 1 -> 2 after 3 -> 4)
    assert abs(flow_px(vo, 1, 2) - 90.0) > 10.0
