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
    v, u = np.mgrid[0 : CAM.height_px, 0 : CAM.width_px]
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
    v, u = np.mgrid[0 : CAM.height_px, 0 : CAM.width_px].astype(np.float64)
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
    v, u = np.mgrid[0 : CAM.height_px, 0 : CAM.width_px].astype(np.float64)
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
    far = sample_trilinear(tex, u, v, np.full(1000, 100.0))  # footprint >> tile: the 1x1 level
    np.testing.assert_allclose(far, img.mean(), atol=1e-5)
    # at texel scale it reproduces texels (centres at (i + 0.5) / 64 m)
    i, j = rng.integers(0, 64, 2, endpoint=False)
    near = sample_trilinear(tex, np.array([(j + 0.5) / 64]), np.array([(i + 0.5) / 64]), np.array([1e-4]))
    assert near[0] == pytest.approx(img[i, j], abs=1e-6)
    # seamless tiling: wrap addressing equals a shifted lookup by one tile
    a = sample_trilinear(tex, u, v, np.full(1000, 0.02))
    b = sample_trilinear(tex, u + 1.0, v - 2.0, np.full(1000, 0.02))
    np.testing.assert_allclose(a, b, atol=1e-5)


def _brute_force_depth(world: World, camera: PinholeCamera, T_world_cam: np.ndarray, far_m: float) -> np.ndarray:
    """Independent reference: every pixel's ray against every box (slab method, float64), no culling."""
    from islam_gtsam.sim.render import NEAR_M, pixel_rays

    d_world = pixel_rays(camera) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    best = np.full(len(d_world), np.inf)
    for b in world.boxes:
        if not b.inside and np.linalg.norm(b.centre_world - o) - np.linalg.norm(b.half_extent_m) >= far_m:
            continue  # the renderer's far culling (bounding sphere beyond far_m)
        d = d_world @ b.R_world_box
        ol = (o - b.centre_world) @ b.R_world_box
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-b.half_extent_m - ol) / d
            t2 = (b.half_extent_m - ol) / d
        t_enter = np.nanmax(np.minimum(t1, t2), axis=1)
        t_exit = np.nanmin(np.maximum(t1, t2), axis=1)
        if b.inside:
            t = np.where(t_exit > NEAR_M, t_exit, np.inf)
        else:
            t = np.where((t_enter <= t_exit) & (t_enter > NEAR_M), t_enter, np.inf)
        best = np.minimum(best, t)
    depth = np.where(best < far_m, best, 0.0)
    return depth.reshape(camera.height_px, camera.width_px)


def test_culling_gives_the_depth_of_casting_every_ray_at_every_box():
    """Boxes around, behind, straddling the near plane and beyond far: the culled caster = brute force."""
    rng = np.random.default_rng(11)
    boxes = []
    for _ in range(40):
        centre = rng.uniform([-15, -15, -3], [15, 15, 3])
        if np.linalg.norm(centre) < 2.0:
            continue
        boxes.append(Box(centre, so3_exp(rng.normal(0, 1.0, 3)), rng.uniform(0.1, 1.5, 3), "plaster"))
    # a floor slab under the camera reaching behind it (straddles the near plane), and far boxes
    boxes.append(Box(np.array([0.0, 0.0, -1.5]), np.eye(3), np.array([30.0, 30.0, 0.2]), "plaster"))
    boxes.append(Box(np.array([60.0, 5.0, 0.0]), np.eye(3), np.array([2.0, 2.0, 2.0]), "plaster"))
    world = World("test", tuple(boxes))
    tex = make_material_textures(np.random.default_rng(0), world.materials)
    hit_fraction = []
    for yaw, pitch in ((0.0, 0.0), (1.3, -0.4), (-2.5, 0.3)):
        T = _camera_at([0.0, 0.0, 0.0], yaw=yaw, pitch=pitch)
        out = render(world, tex, CAM, T, far_m=50.0)
        ref = _brute_force_depth(world, CAM, T, far_m=50.0)
        np.testing.assert_array_equal(out.depth_m > 0, ref > 0)
        np.testing.assert_allclose(out.depth_m, ref, rtol=1e-6)
        hit_fraction.append(np.mean(ref > 0))
    assert 0.3 < np.mean(hit_fraction) < 0.95  # a mix of surfaces and background


def test_coplanar_overlap_shows_the_first_box():
    """Two slabs with the same top face overlapping (as road tiles do): the first listed wins at every pose,
    also where the other is nearer to the camera and so cast first, and its frame rounds differently."""
    a = Box(np.array([4.0, 0.0, -1.2]), np.eye(3), np.array([3.0, 5.0, 0.2]), "plaster")
    b = Box(
        np.array([9.0, 0.0, -1.2]), so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.array([5.0, 3.0, 0.2]), "wood"
    )  # top faces both at z = -1.0; overlap x in [6, 7]
    tex = make_material_textures(np.random.default_rng(0), ("plaster", "wood"))
    for dz in (0.0, 1e-4, 3e-4):
        T = _camera_at([11.0, 0.3, 0.4 + dz], yaw=np.pi, pitch=0.3)  # above b, looking back over a
        both = render(World("t", (a, b)), tex, CAM, T)
        only_a = render(World("t", (a,)), tex, CAM, T)
        only_b = render(World("t", (b,)), tex, CAM, T)
        # where both top faces are seen (a's side face at x = 7 lies behind b's top and is not a tie)
        overlap = (only_a.depth_m > 0) & (np.abs(only_a.depth_m - only_b.depth_m) < 1e-5 * only_a.depth_m)
        assert overlap.sum() > 300
        np.testing.assert_array_equal(both.intensity[overlap], only_a.intensity[overlap])
        assert np.mean(only_b.intensity[overlap] != only_a.intensity[overlap]) > 0.9  # the textures differ


def test_trilinear_lookup_equals_an_explicit_blend_of_two_bilinear_levels():
    rng = np.random.default_rng(3)
    tex = build_mip(fractal_noise(rng, 64, 4, 5), metres_per_tile=2.0)
    n = 500
    u, v = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
    footprint = np.exp(rng.uniform(np.log(1e-3), np.log(3.0), n))

    def bilinear(level, x_t, y_t):  # x_t, y_t in level-0 texels; wrap addressing
        img = tex.levels[level]
        s = img.shape[0]
        x, y = x_t / 2**level - 0.5, y_t / 2**level - 0.5
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        g = lambda yy, xx: img[yy % s, xx % s].astype(np.float64)
        return (g(y0, x0) * (1 - fx) + g(y0, x0 + 1) * fx) * (1 - fy) + (
            g(y0 + 1, x0) * (1 - fx) + g(y0 + 1, x0 + 1) * fx
        ) * fy

    top = len(tex.levels) - 1
    lod = np.clip(np.log2(np.maximum(footprint * tex.texels_per_metre, 1.0)), 0, top)
    l0 = np.floor(lod).astype(int)
    frac = lod - l0
    x_t, y_t = u * tex.texels_per_metre, v * tex.texels_per_metre
    expected = np.array(
        [(1 - f) * bilinear(l, x, y) + f * bilinear(min(l + 1, top), x, y) for l, f, x, y in zip(l0, frac, x_t, y_t)]
    )
    np.testing.assert_allclose(sample_trilinear(tex, u, v, footprint), expected, atol=2e-6)


@pytest.fixture(scope="module")
def numpy_renderer():
    """The renderer before the compiled caster (benchmarks/render_numpy_reference.py), for the comparison."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "render_numpy_reference.py"
    if not path.is_file():
        pytest.skip(f"{path} is not in this checkout")
    spec = importlib.util.spec_from_file_location("render_numpy_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("profile, camera", [("room", "euroc"), ("street", "kitti")])
def test_images_equal_those_of_the_numpy_renderer(numpy_renderer, profile, camera):
    from islam_gtsam.config import SimConfig
    from islam_gtsam.sim.render import pixel_rays
    from islam_gtsam.sim.synth import make_plan

    plan = make_plan(
        SimConfig(
            profile=profile, camera=camera, width_px=160, height_px=112 if camera == "euroc" else 48, duration_s=4.0
        ),
        0,
    )
    cam = plan.render_cam
    for k in (0, len(plan.frame_t_ns) // 2, len(plan.frame_t_ns) - 1):
        T = plan.T_world_cam0(plan.frame_t_ns[k])[0]
        new = render(plan.world, plan.textures, cam, T)
        old = numpy_renderer.render(plan.world, plan.textures, cam, T, pixel_rays(cam))
        np.testing.assert_array_equal(new.depth_m > 0, old.depth_m > 0)
        hit = new.depth_m > 0
        np.testing.assert_allclose(new.depth_m[hit], old.depth_m[hit], rtol=1e-5)  # old: float32 slabs
        mse = np.mean((new.intensity.astype(np.float64) - old.intensity) ** 2)
        assert mse < 1e-8  # PSNR > 80 dB (measured 110-125 dB at 640 px; see docs/simulator.md)
