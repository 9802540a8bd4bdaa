"""Pose network (shapes, unit translation, intrinsics layer, identity prior) and the
camera-to-body conjugation against gtsam's Pose3 algebra on real EuRoC ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.frontend.posenet import (PoseNet, camera_to_body_motion, intrinsics_layer, invert_motion,
                                          motion_matrix)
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
    block = text[text.index("T_BS"):]
    numbers = block[block.index("[") + 1:block.index("]")]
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
