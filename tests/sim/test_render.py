"""The ray caster: exact depth, stereo reprojection, flow = warp of depth and motion, texture filtering."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp
from islam_gtsam.sim.profiles import R_HEADING_CAM
from islam_gtsam.sim.render import render
from islam_gtsam.sim.synth import flow_from_depth
from islam_gtsam.sim.textures import build_mip, fractal_noise, make_material_textures, sample_trilinear
from islam_gtsam.sim.world import Box, World, room_world

CAM = PinholeCamera(120.0, 120.0, 79.5, 55.5, 160, 112)


def _camera_at(position, yaw=0.0, pitch=0.0) -> np.ndarray:
    """T_world_cam looking along world x (rotated by yaw about z, pitch about y)."""
    R = so3_exp(np.array([0.0, 0.0, yaw])) @ so3_exp(np.array([0.0, pitch, 0.0])) @ R_HEADING_CAM
    return make_se3(R, np.asarray(position, float))


@pytest.fixture(scope="module")
def room():
    rng = np.random.default_rng(5)
    path = np.array([[-1.0, 0.0, 1.2], [1.0, 0.3, 1.4]])
    world = room_world(path, rng, n_clutter=15)
    return world, make_material_textures(rng, world.materials)


def test_depth_of_a_fronto_parallel_wall_is_exact():
    wall = Box(np.array([5.0, 0.0, 0.0]), np.eye(3), np.array([0.5, 50.0, 50.0]), "plaster")
    world = World("test", (wall,))
    tex = make_material_textures(np.random.default_rng(0), world.materials)
    out = render(world, tex, CAM, _camera_at([0.0, 0.3, -0.2]))
    np.testing.assert_allclose(out.depth_m, 4.5, atol=1e-5)  # front face at x = 4.5
    # tilted camera: z-depth of pixel (u, v) on the plane x = 4.5 follows from the ray geometry
    T = _camera_at([0.0, 0.0, 0.0], yaw=0.3, pitch=0.1)
    out = render(world, tex, CAM, T)
    v, u = np.mgrid[0:CAM.height_px, 0:CAM.width_px]
    d_cam = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones(u.shape)], -1)
    d_world_x = d_cam @ T[0, :3]  # x component of R_world_cam @ d
    np.testing.assert_allclose(out.depth_m, 4.5 / d_world_x, rtol=1e-5)


def test_room_has_texture_and_full_depth(room):
    world, tex = room
    out = render(world, tex, CAM, _camera_at([-1.0, 0.0, 1.2], yaw=0.5))
    assert (out.depth_m > 0).all()  # closed room: every ray hits a surface
    assert out.intensity.std() > 0.05
    # enough high-frequency detail for optical flow: strong gradients on many pixels
    gx = np.abs(np.diff(out.intensity, axis=1))
    assert np.mean(gx > 0.01) > 0.3


def test_stereo_reprojection_is_consistent(room):
    """Left depth -> right image position x_r = x_l - f b / z lands on the same surface in the right render."""
    world, tex = room
    baseline = 0.11
    T_left = _camera_at([-1.0, 0.1, 1.3], yaw=0.4, pitch=-0.1)
    T_right = T_left @ make_se3(np.eye(3), np.array([baseline, 0.0, 0.0]))
    left = render(world, tex, CAM, T_left)
    right = render(world, tex, CAM, T_right)
    v, u = np.mgrid[0:CAM.height_px, 0:CAM.width_px].astype(np.float64)
    z = left.depth_m.astype(np.float64)
    u_r = u - CAM.fx * baseline / z
    inside = (u_r >= 0) & (u_r <= CAM.width_px - 1)
    z_r = cv2.remap(right.depth_m, u_r.astype(np.float32), v.astype(np.float32), cv2.INTER_NEAREST)
    rel = np.abs(z_r - z) / z
    visible = inside & (rel < 0.01)
    assert visible.sum() / inside.sum() > 0.9  # the rest is occluded in the right view or on edges
    assert np.median(rel[inside]) < 1e-3
    # photometric consistency where visible (bilinear sampling of the right image)
    i_r = cv2.remap(right.intensity, u_r.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)
    err = np.abs(i_r - left.intensity)[visible]
    shifted = np.abs(right.intensity - left.intensity)[visible]  # no disparity: what a wrong geometry gives
    assert np.median(err) < 0.02
    assert np.median(err) < 0.3 * np.median(shifted)


def test_flow_equals_the_warp_of_depth_and_motion(room):
    world, tex = room
    T_a = _camera_at([-1.0, 0.0, 1.2], yaw=0.4)
    T_b = _camera_at([-0.95, 0.03, 1.21], yaw=0.43, pitch=0.01)
    a = render(world, tex, CAM, T_a)
    T_b_a = invert_se3(T_b) @ T_a
    flow, valid = flow_from_depth(CAM, a.depth_m, T_b_a)
    assert valid.all()
    # independent reference: OpenCV's projectPoints of the back-projected depth
    v, u = np.mgrid[0:CAM.height_px, 0:CAM.width_px].astype(np.float64)
    z = a.depth_m.astype(np.float64)
    X = np.stack([(u - CAM.cx) / CAM.fx * z, (v - CAM.cy) / CAM.fy * z, z], -1).reshape(-1, 3)
    rvec, _ = cv2.Rodrigues(T_b_a[:3, :3])
    proj, _ = cv2.projectPoints(X, rvec, T_b_a[:3, 3], CAM.K, None)
    expected = proj.reshape(CAM.height_px, CAM.width_px, 2) - np.stack([u, v], -1)
    np.testing.assert_allclose(flow, expected, atol=1e-3)
    # photometric and geometric consistency where the point stays visible in b
    b = render(world, tex, CAM, T_b)
    map_u = (u + flow[..., 0]).astype(np.float32)
    map_v = (v + flow[..., 1]).astype(np.float32)
    X_b = X @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    z_b = cv2.remap(b.depth_m, map_u, map_v, cv2.INTER_NEAREST).reshape(-1)
    inside = ((map_u >= 0) & (map_u <= CAM.width_px - 1) & (map_v >= 0) & (map_v <= CAM.height_px - 1)).reshape(-1)
    visible = inside & (np.abs(z_b - X_b[:, 2]) < 0.01 * X_b[:, 2])
    assert visible.sum() > 0.8 * inside.sum()
    warped = cv2.remap(b.intensity, map_u, map_v, cv2.INTER_LINEAR).reshape(-1)
    err = np.abs(warped - a.intensity.reshape(-1))[visible]
    zero_flow = np.abs(b.intensity - a.intensity).reshape(-1)[visible]
    assert np.median(err) < 0.02
    assert np.median(err) < 0.3 * np.median(zero_flow)


def test_flow_of_a_pure_rotation_is_independent_of_depth():
    depth_near = np.full((CAM.height_px, CAM.width_px), 1.0, np.float32)
    depth_far = np.full_like(depth_near, 50.0)
    T = make_se3(so3_exp(np.array([0.0, 0.05, 0.0])), np.zeros(3))
    f1, _ = flow_from_depth(CAM, depth_near, T)
    f2, _ = flow_from_depth(CAM, depth_far, T)
    np.testing.assert_allclose(f1, f2, atol=1e-4)
    assert np.abs(f1[..., 0]).min() > 5.0  # a 0.05 rad yaw moves every pixel


def test_mip_lookup_filters_to_the_mean_when_far():
    rng = np.random.default_rng(1)
    img = fractal_noise(rng, 64, 4, 5)
    tex = build_mip(img, metres_per_tile=1.0)
    u = rng.uniform(0, 10, 1000)
    v = rng.uniform(0, 10, 1000)
    far = sample_trilinear(tex, u, v, np.full(1000, 100.0))   # footprint >> tile: the 1x1 level
    np.testing.assert_allclose(far, img.mean(), atol=1e-5)
    # at texel scale it reproduces texels (centres at (i + 0.5) / 64 m)
    i, j = rng.integers(0, 64, 2, endpoint=False)
    near = sample_trilinear(tex, np.array([(j + 0.5) / 64]), np.array([(i + 0.5) / 64]), np.array([1e-4]))
    assert near[0] == pytest.approx(img[i, j], abs=1e-6)
    # seamless tiling: wrap addressing equals a shifted lookup by one tile
    a = sample_trilinear(tex, u, v, np.full(1000, 0.02))
    b = sample_trilinear(tex, u + 1.0, v - 2.0, np.full(1000, 0.02))
    np.testing.assert_allclose(a, b, atol=1e-5)
