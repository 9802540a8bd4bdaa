"""Pose network (shapes, unit translation, intrinsics layer, identity prior) and the
camera-to-body conjugation against gtsam's Pose3 algebra on real EuRoC ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.posenet import (
    PoseNet,
    camera_to_body_motion,
    intrinsics_layer,
    invert_motion,
    motion_matrix,
)
from islam_gtsam.frontend.torch_lie import so3_exp, so3_log, so3_right_jacobian
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp
from islam_gtsam.geometry.lie import so3_exp as np_so3_exp


def test_intrinsics_layer_is_normalized_pixel_coordinates():
    K = torch.tensor([[[100.0, 0, 79.5], [0, 90.0, 55.5], [0, 0, 1]], [[50.0, 0, 10.0], [0, 50.0, 20.0], [0, 0, 1]]])
    layer = intrinsics_layer(K, 112, 160)
    assert layer.shape == (2, 2, 112, 160)
    v, u = 37, 121
    assert layer[0, 0, v, u] == pytest.approx((u - 79.5) / 100.0)
    assert layer[0, 1, v, u] == pytest.approx((v - 55.5) / 90.0)
    assert layer[1, 0, v, u] == pytest.approx((u - 10.0) / 50.0)
    # the same ray gives the same value whatever the camera: that is what lets one model serve all
    ray = torch.linalg.inv(K) @ torch.tensor([u, v, 1.0])
    assert torch.allclose(layer[:, :, v, u], ray[:, :2], atol=1e-6)


def test_untrained_net_outputs_identity_rotation_and_unit_forward_translation():
    torch.manual_seed(0)
    net = PoseNet().eval()
    flow = torch.randn(3, 2, 112, 160) * 4
    K = torch.tensor([[80.0, 0, 80], [0, 80, 56], [0, 0, 1]]).expand(3, 3, 3)
    with torch.no_grad():
        omega, t = net(flow, intrinsics_layer(K, 112, 160))
    assert omega.shape == (3, 3) and t.shape == (3, 3)
    assert torch.allclose(omega, torch.zeros_like(omega))
    assert torch.allclose(t.norm(dim=-1), torch.ones(3), atol=1e-6)
    assert (t[:, 2] > 0.99).all()


def test_translation_is_unit_and_gradients_reach_all_parameters():
    torch.manual_seed(1)
    net = PoseNet()
    with torch.no_grad():
        net.rot.weight.normal_(0, 0.01)
        net.trans.weight.normal_(0, 0.1)
    flow = torch.randn(2, 2, 56, 80)
    K = torch.tensor([[40.0, 0, 40], [0, 40, 28], [0, 0, 1]]).expand(2, 3, 3)
    omega, t = net(flow, intrinsics_layer(K, 56, 80))
    assert torch.allclose(t.norm(dim=-1), torch.ones(2), atol=1e-6)
    (omega.square().sum() + (t * torch.tensor([0.3, -0.2, 0.5])).sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_input_shapes_are_checked():
    net = PoseNet()
    with pytest.raises(ValueError, match="flow"):
        net(torch.zeros(1, 3, 8, 8), torch.zeros(1, 2, 8, 8))
    with pytest.raises(ValueError, match="intrinsics"):
        net(torch.zeros(1, 2, 8, 8), torch.zeros(1, 2, 8, 4))


def test_torch_so3_matches_numpy_and_its_right_jacobian_numerically():
    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.7, (20, 3))
    w[0] = 0.0
    w[1] = 1e-7
    Rt = so3_exp(torch.tensor(w))
    assert np.allclose(Rt.numpy(), np_so3_exp(w), atol=1e-12)
    assert np.allclose(so3_log(Rt).numpy(), w, atol=1e-10)
    # Exp(w + dw) = Exp(w) Exp(Jr(w) dw)
    dw = 1e-6 * rng.normal(size=3)
    for wi in w[2:6]:
        lhs = np_so3_exp(wi + dw)
        rhs = np_so3_exp(wi) @ np_so3_exp(so3_right_jacobian(torch.tensor(wi)).numpy() @ dw)
        assert np.allclose(lhs, rhs, atol=1e-11)


def test_motion_helpers_invert_and_compose():
    rng = np.random.default_rng(1)
    omega, t = torch.tensor(rng.normal(0, 0.3, (4, 3))), torch.tensor(rng.normal(0, 1, (4, 3)))
    T = motion_matrix(omega, t)
    assert torch.allclose(invert_motion(T) @ T, torch.eye(4, dtype=T.dtype).expand(4, 4, 4), atol=1e-12)


def test_body_motion_conjugation_on_real_euroc_groundtruth(real_data):
    """T_bk_bk+1 from conjugating the camera motion equals the ground-truth body motion, and
    gtsam's Pose3 algebra (an independent implementation) gives the same matrix."""
    gtsam = pytest.importorskip("gtsam")
    root = real_data("euroc/groundtruth")
    gt = np.loadtxt(root / "V1_02_medium.txt")[::50][:40]  # TUM: t x y z qx qy qz qw
    from islam_gtsam.geometry.lie import quat_xyzw_to_rotmat

    T_world_body = make_se3(quat_xyzw_to_rotmat(gt[:, 4:8]), gt[:, 1:4])
    # EuRoC's cam0 extrinsics, T_BS of the real cam0/sensor.yaml
    text = (real_data("euroc/V1_01_easy_micro/mav0/cam0") / "sensor.yaml").read_text()
    block = text[text.index("T_BS") :]
    numbers = block[block.index("[") + 1 : block.index("]")]
    T_body_cam0 = np.array([float(x) for x in numbers.split(",")]).reshape(4, 4)
    T_world_cam = T_world_body @ T_body_cam0
    T_c = invert_se3(T_world_cam[:-1]) @ T_world_cam[1:]
    T_b = camera_to_body_motion(torch.tensor(T_c), T_body_cam0).numpy()
    truth = invert_se3(T_world_body[:-1]) @ T_world_body[1:]
    assert np.allclose(T_b, truth, atol=1e-9)
    X = gtsam.Pose3(T_body_cam0)
    for k in range(0, len(T_c), 7):
        ref = X.compose(gtsam.Pose3(T_c[k])).compose(X.inverse()).matrix()
        assert np.allclose(T_b[k], ref, atol=1e-12)
    # float32 path (the front-end's precision) stays within float32 rounding
    T_b32 = camera_to_body_motion(torch.tensor(T_c, dtype=torch.float32), T_body_cam0).numpy()
    assert np.allclose(T_b32, truth, atol=1e-5)


def test_conjugation_checks_shapes():
    with pytest.raises(ValueError, match="T_body_cam0"):
        camera_to_body_motion(torch.eye(4)[None], np.eye(3))
    with pytest.raises(ValueError, match="T_cam0k_cam0k1"):
        camera_to_body_motion(torch.eye(4), np.eye(4))


def test_se3_exp_consistency_with_motion_matrix():
    xi = np.array([0.1, -0.2, 0.05, 0.3, 0.1, -0.4])
    T = se3_exp(xi)
    M = motion_matrix(torch.tensor(xi[None, :3]), torch.tensor(T[None, :3, 3]))[0].numpy()
    assert np.allclose(M, T, atol=1e-12)


# ------------------------------------------------------------------------------------------ epipolar refinement
def _exact_pair(seed: int, t_m: np.ndarray, omega: np.ndarray, size=(80, 56)):
    """Exact flow [1, 2, h, w] of a random depth map under T_cam_a_cam_b = (Exp(omega), t), non-square pixels."""
    from islam_gtsam.data.sequence import PinholeCamera
    from islam_gtsam.pretraining.data import geometric_flow

    rng = np.random.default_rng(seed)
    w, h = size
    cam = PinholeCamera(52.0, 97.0, w / 2 - 1.3, h / 2 + 0.7, w, h)
    depth = np.exp(rng.uniform(np.log(2.0), np.log(30.0), (h // 8 + 1, w // 8 + 1))).astype(np.float32)
    import cv2

    depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
    T_a_b = make_se3(np_so3_exp(omega), t_m)
    flow = torch.from_numpy(geometric_flow(cam, depth, invert_se3(T_a_b)))[None]
    K = torch.tensor(cam.K, dtype=torch.float32)[None]
    return flow, intrinsics_layer(K, h, w)


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double() / a.double().norm(), b.double() / b.double().norm()
    return float(torch.rad2deg(torch.atan2(torch.linalg.cross(a, b).norm(), (a * b).sum())))


def _rot_err_deg(omega_hat: torch.Tensor, omega: np.ndarray) -> float:
    R = so3_exp(omega_hat.double()).T @ torch.tensor(np_so3_exp(omega))
    return float(torch.rad2deg(so3_log(R).norm()))


@pytest.mark.parametrize("seed, t_m", [(0, [0.05, -0.02, 0.9]), (1, [-0.3, 0.05, -0.4]), (2, [0.12, 0.08, 0.02])])
def test_epipolar_refinement_recovers_the_motion_of_exact_flow(seed, t_m):
    """From a regression-sized error (~1 deg, ~10 deg off in direction) to the true motion, forward,
    backward and sideways, on exact flow of a random scene seen by a non-square camera."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega = np.array([0.01, -0.02, 0.005])
    t_m = np.asarray(t_m)
    flow, intr = _exact_pair(seed, t_m, omega)
    omega0 = torch.tensor(omega + np.deg2rad([0.6, -0.7, 0.5]), dtype=torch.float32)[None]
    t0 = torch.tensor(t_m / np.linalg.norm(t_m) + [0.12, -0.1, 0.05], dtype=torch.float32)[None]
    assert _rot_err_deg(omega0[0], omega) > 0.8 and _angle_deg(t0[0], torch.tensor(t_m)) > 5.0
    o, t = epipolar_refine(flow, intr, omega0, t0 / t0.norm())
    assert o.dtype == torch.float32 and torch.allclose(t.norm(dim=-1), torch.ones(1))
    assert _rot_err_deg(o[0], omega) < 0.02
    assert _angle_deg(t[0], torch.tensor(t_m)) < 0.3


def test_epipolar_refinement_fixes_the_sign_of_the_translation():
    """The epipolar error cannot tell t from -t; the cheirality vote can (points in front)."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega, t_m = np.array([0.0, 0.01, 0.0]), np.array([0.1, 0.0, 1.0])
    flow, intr = _exact_pair(3, t_m, omega)
    wrong = -torch.tensor(t_m / np.linalg.norm(t_m), dtype=torch.float32)[None]
    _, t = epipolar_refine(flow, intr, torch.tensor(omega, dtype=torch.float32)[None], wrong)
    assert _angle_deg(t[0], torch.tensor(t_m)) < 0.3


def test_epipolar_refinement_without_parallax_keeps_the_prior_direction_and_finds_the_rotation():
    """A pure rotation leaves the direction unobservable: it stays at the network's, within the prior,
    while the rotation is still recovered from the flow."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega = np.array([0.02, -0.01, 0.01])
    flow, intr = _exact_pair(4, np.zeros(3), omega)
    t0 = torch.tensor([[0.2, 0.0, 1.0]])
    t0 = t0 / t0.norm()
    o, t = epipolar_refine(
        flow, intr, torch.tensor(omega + np.deg2rad([0.5, 0.5, -0.3]), dtype=torch.float32)[None], t0
    )
    assert _rot_err_deg(o[0], omega) < 0.1
    assert _angle_deg(t[0], t0[0]) < 10.0


def test_epipolar_refinement_is_differentiable_in_its_initial_value():
    """Gradients reach the network through the refinement (prior and initial value): gradcheck in float64."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([0.2, 0.0, 1.0])
    flow, intr = _exact_pair(5, t_m, omega, size=(24, 16))
    flow = flow.double() + 0.3 * torch.randn(
        flow.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64
    )
    omega0 = torch.tensor(omega + 0.01, dtype=torch.float64)[None].requires_grad_()
    t0 = torch.tensor(t_m / np.linalg.norm(t_m) + 0.05, dtype=torch.float64)[None].requires_grad_()

    def f(o0, tt0):
        o, t = epipolar_refine(flow, intr.double(), o0, tt0 / tt0.norm(dim=-1, keepdim=True), iterations=3)
        return torch.cat([o, t], -1)

    assert torch.autograd.gradcheck(f, (omega0, t0), eps=1e-6, atol=1e-5)
    o, t = epipolar_refine(flow, intr.double(), omega0, t0 / t0.norm(), iterations=3)
    (o.sum() + t.sum()).backward()
    assert omega0.grad.abs().sum() > 0 and t0.grad.abs().sum() > 0


def test_refinement_is_part_of_the_model_config():
    net = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8, refine_iterations=4, refine_stride=2)
    assert net.config["refine_iterations"] == 4 and net.config["refine_stride"] == 2
    assert PoseNet(**{**net.config, "channels": tuple(net.config["channels"])}).refine_iterations == 4
    with pytest.raises(ValueError, match="refine"):
        PoseNet(refine_iterations=-1)


# ------------------------------------------------------------------------------------------ shipped checkpoint
def test_shipped_checkpoint_beats_zero_motion_on_fresh_held_out_pairs():
    """The SHIPPED posenet.pt, as the pipeline builds it from its model_config, on DIS pairs of
    freshly generated scenes (a seed never used to train) at a reduced working size (384 x 256):
    rotation and direction errors (means) at most half the zero-motion baseline's (identity, +z),
    and a median rotation error only the epipolar refinement reaches."""
    from islam_gtsam.learning.checkpoint import (
        load_checkpoint,
        posenet_kwargs,
        shipped_checkpoint,
    )
    from islam_gtsam.pretraining import data as pdata
    from islam_gtsam.pretraining import posenet as pretrain_posenet

    path = shipped_checkpoint("posenet")
    if path is None:
        pytest.skip("no shipped islam_gtsam/checkpoints/posenet.pt")
    payload = load_checkpoint(path, "posenet")
    model = PoseNet(**posenet_kwargs(payload["model_config"]))
    model.load_state_dict(payload["state_dict"])
    torch.set_num_threads(1)
    rng = np.random.default_rng(777001)  # held out: the shipped model was trained with --seed 0
    textures = pdata.make_textures(rng)
    scenes = [pdata.make_scene(rng, kind, textures, duration_s=8.0) for kind in ("room", "street")]
    flow = pdata.configured_flow()
    pairs = [pdata.sample_dis_pair(rng, scenes[i % 2], (96, 64), flow) for i in range(6)]
    m = pretrain_posenet.evaluate(model, pairs, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    for metric in ("rotation_deg", "direction_deg"):
        assert m["model"][metric]["mean"] < 0.5 * m["zero_motion"][metric]["mean"], (metric, m)
    # the regression alone has a median of ~0.5 deg (docs/pretraining.md): this needs the refinement at work
    assert m["model"]["rotation_deg"]["median"] < 0.2, m


def test_epipolar_refinement_keeps_the_initial_value_of_a_pair_with_unusable_flow():
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega, t_m = np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.1, 1.0])
    flow, intr = _exact_pair(6, t_m, omega)
    flow = torch.cat([flow, flow]).clone()
    flow[1, :, 3:9, 5:20] = float("nan")
    intr = torch.cat([intr, intr])
    omega0 = torch.tensor([[0.012, 0.003, -0.002]] * 2)
    t0 = torch.tensor([[0.0, 0.0, 1.0]] * 2)
    o, t = epipolar_refine(flow, intr, omega0, t0)
    assert torch.isfinite(o).all() and torch.isfinite(t).all()
    assert torch.equal(o[1], omega0[1]) and torch.equal(t[1], t0[1])
    assert _rot_err_deg(o[0], omega) < 0.02  # the other pair of the batch is unaffected


# ------------------------------------------------------------------------------------------ learned per-pixel weights
def _noisy_pair(seed: int, size=(16, 12), noise_px: float = 0.3):
    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([0.2, 0.0, 1.0])
    flow, intr = _exact_pair(seed, t_m, omega, size=size)
    noise = torch.randn(flow.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return flow.double() + noise_px * noise, intr.double(), omega, t_m


@pytest.mark.slow
def test_refined_pose_is_differentiable_in_the_per_pixel_weights():
    """d(refined pose) / d(weights) against central differences (gradcheck, float64)."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    flow, intr, omega, t_m = _noisy_pair(7)
    omega0 = torch.tensor(omega + 0.01, dtype=torch.float64)[None]
    t0 = torch.tensor(t_m / np.linalg.norm(t_m) + 0.05, dtype=torch.float64)[None]
    t0 = t0 / t0.norm()
    rng = torch.Generator().manual_seed(1)
    weights = (0.5 + torch.rand((1, 1, *flow.shape[-2:]), generator=rng, dtype=torch.float64)).requires_grad_()

    def f(wts):
        o, t = epipolar_refine(flow, intr, omega0, t0, iterations=3, weights=wts)
        return torch.cat([o, t], -1)

    # all 192 weights at once in fast mode (central differences along random directions), and every
    # Jacobian entry of a 4 x 4 block in full mode
    assert torch.autograd.gradcheck(f, (weights,), eps=1e-6, atol=1e-6, fast_mode=True)
    block = weights[..., 4:8, 6:10].detach().clone().requires_grad_()

    def f_block(b):
        wts = weights.detach().clone()
        wts[..., 4:8, 6:10] = b
        return f(wts)

    assert torch.autograd.gradcheck(f_block, (block,), eps=1e-6, atol=1e-6)
    f(weights).square().sum().backward()
    assert weights.grad.abs().max() > 1e-6  # the weights really steer the pose


def test_weights_of_one_reproduce_the_unweighted_refinement_exactly():
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([-0.3, 0.05, -0.4])
    flow, intr = _exact_pair(8, t_m, omega)
    flow = flow + 0.4 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(2))
    omega0 = torch.tensor(omega + np.deg2rad([0.6, -0.7, 0.5]), dtype=torch.float32)[None]
    t0 = torch.tensor([[0.1, 0.3, -0.9]])
    t0 = t0 / t0.norm()
    for stride in (1, 2):
        ref = epipolar_refine(flow, intr, omega0, t0, stride=stride)
        ones = epipolar_refine(flow, intr, omega0, t0, stride=stride, weights=torch.ones(1, 1, *flow.shape[-2:]))
        assert torch.equal(ref[0], ones[0]) and torch.equal(ref[1], ones[1])
    with pytest.raises(ValueError, match="weights"):
        epipolar_refine(flow, intr, omega0, t0, weights=torch.ones(1, 2, *flow.shape[-2:]))


def test_zero_weights_on_corrupted_flow_recover_the_clean_result():
    """A block of wrong flow (a moving object) biases the unweighted refinement; weighting it out
    gives the refinement of the clean flow back (robust weights alone do not remove all of it)."""
    from islam_gtsam.frontend.posenet import epipolar_refine

    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([0.3, 0.0, 0.6])
    flow, intr = _exact_pair(9, t_m, omega)
    bad = flow.clone()
    bad[:, 0, 10:40, 5:45] += 1.5  # consistent, plausible-looking wrong motion: not an isolated outlier
    weights = torch.ones(1, 1, *flow.shape[-2:])
    weights[:, :, 10:40, 5:45] = 0.0
    omega0 = torch.tensor(omega + np.deg2rad([0.5, -0.5, 0.3]), dtype=torch.float32)[None]
    t0 = torch.tensor(t_m / np.linalg.norm(t_m) + [0.05, -0.05, 0.0], dtype=torch.float32)[None]
    t0 = t0 / t0.norm()
    o_bad, t_bad = epipolar_refine(bad, intr, omega0, t0)
    o_w, t_w = epipolar_refine(bad, intr, omega0, t0, weights=weights)
    err_bad = _rot_err_deg(o_bad[0], omega) + _angle_deg(t_bad[0], torch.tensor(t_m))
    err_w = _rot_err_deg(o_w[0], omega) + _angle_deg(t_w[0], torch.tensor(t_m))
    assert err_w < 0.3 and err_w < 0.2 * err_bad, (err_w, err_bad)


def test_model_without_a_head_keeps_its_config_and_state_dict():
    """Old checkpoints (no 'weight_head' in model_config) load strictly into the same modules."""
    old = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8, refine_iterations=4, refine_stride=2)
    assert "weight_head" not in old.config and old.weight_head is None
    assert not any(k.startswith("weight_head") for k in old.state_dict())
    again = PoseNet(**{**old.config, "channels": tuple(old.config["channels"])})
    again.load_state_dict(old.state_dict(), strict=True)
    new = PoseNet(**{**old.config, "channels": tuple(old.config["channels"]), "weight_head": True})
    assert new.config["weight_head"] is True
    with pytest.raises(RuntimeError):
        new.load_state_dict(old.state_dict(), strict=True)  # a headed config needs a headed state_dict


def test_untrained_head_gives_exactly_the_model_without_it_and_is_trained_through_the_refinement():
    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([0.2, 0.0, 1.0])
    flow, intr = _exact_pair(10, t_m, omega, size=(48, 32))
    flow = flow + 0.3 * torch.randn(flow.shape, generator=torch.Generator().manual_seed(3))
    torch.manual_seed(0)
    old = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8, refine_iterations=4, refine_stride=2)
    new = PoseNet(**{**old.config, "channels": tuple(old.config["channels"]), "weight_head": True})
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert all(k.startswith("weight_head.") for k in missing) and not unexpected
    with torch.no_grad():
        a, b = old(flow, intr), new(flow, intr)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    conf = new.confidence(flow, intr)
    assert conf.shape == (1, 1, 32, 48) and torch.equal(conf, torch.ones_like(conf))
    o, t = new(flow, intr)
    (o.sum() + t.sum()).backward()
    assert new.weight_head.net[-1].weight.grad.abs().sum() > 0


def test_refinement_sensitivity_reports_both_paths():
    from islam_gtsam.pretraining import data as pdata
    from islam_gtsam.pretraining.posenet import refinement_sensitivity

    omega, t_m = np.array([0.01, -0.02, 0.005]), np.array([0.2, 0.0, 1.0])
    flow, intr = _exact_pair(11, t_m, omega, size=(32, 24))
    # the camera of _exact_pair
    K = np.array([[52.0, 0.0, 32 / 2 - 1.3], [0.0, 97.0, 24 / 2 + 0.7], [0.0, 0.0, 1.0]], dtype=np.float32)
    pair = pdata.PairSample(flow[0].numpy(), K, omega, t_m, "gt")
    torch.manual_seed(0)
    net = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8, refine_iterations=4, refine_stride=1, weight_head=True)
    s = refinement_sensitivity(net, [pair])
    for key in ("d_pose_d_network_output", "d_pose_d_weights", "d_pose_d_regression_params", "d_pose_d_head_params"):
        assert np.isfinite(s[key]["median"]) and s[key]["median"] > 0, (key, s)


@pytest.mark.slow
def test_weight_head_training_moves_only_the_head_and_lowers_the_refined_pose_loss():
    """train_weight_head on corrupted exact-flow pairs: the regression stays bit-identical, the head
    learns to weight out the corruption (the refined pose's loss falls)."""
    from islam_gtsam.pretraining import data as pdata
    from islam_gtsam.pretraining.posenet import (
        WeightHeadSettings,
        refined_pose_loss,
        train_weight_head,
    )

    pairs = []
    K = np.array([[52.0, 0.0, 48 / 2 - 1.3], [0.0, 97.0, 32 / 2 + 0.7], [0.0, 0.0, 1.0]], dtype=np.float32)
    for seed in range(4):
        omega, t_m = np.array([0.01, -0.02, 0.005]) * (seed - 1.5), np.array([0.3, 0.05 * seed, 0.6])
        flow, _ = _exact_pair(20 + seed, t_m, omega, size=(48, 32))
        flow = flow[0].numpy().copy()
        flow[:, 4:20, 10:30] += 8.0  # gross, locally obvious corruption the head can learn to spot
        pairs.append(pdata.PairSample(flow, K, omega, t_m, "gt"))
    torch.manual_seed(0)
    net = PoseNet(channels=(8, 8, 8, 8, 8), hidden=8, refine_iterations=4, refine_stride=1, weight_head=True)
    regression = {k: v.clone() for k, v in net.state_dict().items() if not k.startswith("weight_head.")}
    batch = pdata.stack_pairs(pairs)
    intr = intrinsics_layer(batch["K"], 32, 48)

    settings = WeightHeadSettings(steps=15, batch_size=4, lr=1e-2)

    def loss() -> float:
        with torch.no_grad():
            return float(
                refined_pose_loss(
                    *net(batch["flow"], intr), batch["omega"], batch["t"], settings.rot_scale_rad, settings.dir_scale
                )[0]
            )

    before = loss()
    train_weight_head(net, pairs, settings, seed=0)
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in regression.items())
    assert all(p.requires_grad for p in net.parameters())  # unfrozen again for imperative learning
    assert loss() < before, (loss(), before)
    with torch.no_grad():
        conf = net.confidence(batch["flow"], intr)[:, 0]
    corrupted = torch.zeros(32, 48, dtype=torch.bool)
    corrupted[4:20, 10:30] = True
    inside, outside = conf[:, corrupted].mean(), conf[:, ~corrupted].mean()
    assert inside < 0.9 * outside, (float(inside), float(outside))  # it learned to distrust the corruption
