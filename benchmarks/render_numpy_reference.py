"""Today's renderer (numpy, one box at a time), frozen for side-by-side comparison with
islam_gtsam.sim.render in benchmarks/simulator.py. Not used by the package.

Copied verbatim from islam_gtsam/sim/render.py and the numpy trilinear lookup of
islam_gtsam/sim/textures.py as they were before the compiled ray caster (issue 16); the output
type and the ray grid are imported, since the new caster shares them unchanged.
"""

from __future__ import annotations

import numpy as np

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.sim.render import RenderOutput, pixel_rays  # shared, unchanged by the new caster
from islam_gtsam.sim.textures import MipTexture
from islam_gtsam.sim.world import Box, World

NEAR_M = 0.05
FAR_M = 300.0


def _box_corners_world(box: Box) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    return box.centre_world + (signs * box.half_extent_m) @ box.R_world_box.T


def _pixel_rect(box: Box, T_cam_world: np.ndarray, camera: PinholeCamera) -> tuple[int, int, int, int] | None:
    """Projected bounding rectangle (x0, x1, y0, y1) of a box, None if fully behind; whole image if straddling."""
    W, H = camera.width_px, camera.height_px
    if box.inside:
        return 0, W, 0, H
    pc = _box_corners_world(box) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    if np.all(z <= NEAR_M):
        return None
    if np.any(z <= NEAR_M):
        return 0, W, 0, H
    u = camera.fx * pc[:, 0] / z + camera.cx
    v = camera.fy * pc[:, 1] / z + camera.cy
    x0, x1 = int(max(0, np.floor(u.min()))), int(min(W, np.ceil(u.max()) + 1))
    y0, y1 = int(max(0, np.floor(v.min()))), int(min(H, np.ceil(v.max()) + 1))
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def _slab(o_local: np.ndarray, d_local: np.ndarray, half: np.ndarray, inside: bool) -> np.ndarray:
    """Ray parameter of the visible face of a box (inf where missed). o_local [3], d_local [3, ...].

    Works on rows (one per axis) with elementwise min/max: numpy reductions over a length-3
    axis are several times slower. fmin/fmax ignore the NaN of 0 * inf (ray on a slab plane).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_local
        shape = (3,) + (1,) * (d_local.ndim - 1)
        t1 = (-half - o_local).reshape(shape) * inv
        t2 = (half - o_local).reshape(shape) * inv
    lo = np.fmin(t1, t2)
    hi = np.fmax(t1, t2)
    t_exit = np.fmin(np.fmin(hi[0], hi[1]), hi[2])
    if inside:
        return np.where(t_exit > NEAR_M, t_exit, np.inf)
    t_enter = np.fmax(np.fmax(lo[0], lo[1]), lo[2])
    return np.where((t_enter <= t_exit) & (t_enter > NEAR_M), t_enter, np.inf)


def _face_of_hits(hit_local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis (0..2) and side (+axis face?) of hit points [P, 3] on a box's surface."""
    axis = np.argmax(np.abs(hit_local) / half, axis=1)
    positive = hit_local[np.arange(len(axis)), axis] > 0
    return axis, positive


def _visible_boxes(world: World, T_world_cam: np.ndarray, far_m: float) -> list[int]:
    centre_cam = T_world_cam[:3, 3]
    keep = []
    for i, b in enumerate(world.boxes):
        radius = float(np.linalg.norm(b.half_extent_m))
        if b.inside or np.linalg.norm(b.centre_world - centre_cam) - radius < far_m:
            keep.append(i)
    return keep


def render(
    world: World,
    textures: dict[str, MipTexture],
    camera: PinholeCamera,
    T_world_cam: np.ndarray,
    rays_cam: np.ndarray | None = None,
    far_m: float = FAR_M,
) -> RenderOutput:
    """Render intensity and z-depth of `world` seen from T_world_cam [4, 4]."""
    H, W = camera.height_px, camera.width_px
    rays_cam = pixel_rays(camera) if rays_cam is None else rays_cam
    R_wc, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    T_cam_world = np.linalg.inv(T_world_cam)
    d_world = rays_cam @ R_wc.T  # [P, 3]
    # Intersections in float32 on [3, H, W] rows: a box's pixel rectangle is then a view (no
    # gather), and float32 halves the memory traffic (depth error ~1e-7 relative).
    d_img = np.ascontiguousarray(d_world.T.reshape(3, H, W), dtype=np.float32)
    best_t = np.full((H, W), np.inf, np.float32)
    best_box = np.full((H, W), -1, np.int64)
    for i in _visible_boxes(world, T_world_cam, far_m):
        box = world.boxes[i]
        rect = _pixel_rect(box, T_cam_world, camera)
        if rect is None:
            continue
        x0, x1, y0, y1 = rect
        R_bw = box.R_world_box.T.astype(np.float32)
        d_rect = d_img[:, y0:y1, x0:x1]
        d_local = np.einsum("ij,jhw->ihw", R_bw, d_rect, optimize=False)
        o_local = (box.R_world_box.T @ (o - box.centre_world)).astype(np.float32)
        t = _slab(o_local, d_local, box.half_extent_m.astype(np.float32), box.inside)
        best_rect = best_t[y0:y1, x0:x1]
        closer = t < best_rect
        best_rect[closer] = t[closer]
        best_box[y0:y1, x0:x1][closer] = i
    best_t = best_t.reshape(-1).astype(np.float64)
    best_box = best_box.reshape(-1)
    hit = np.isfinite(best_t) & (best_t < far_m)
    depth = np.where(hit, best_t, 0.0)
    intensity = _sky(d_world) if world.sky else np.full(H * W, 0.05, np.float32)
    order = np.argsort(best_box, kind="stable")
    bounds = np.searchsorted(best_box[order], np.arange(len(world.boxes) + 1))
    for i in range(len(world.boxes)):
        idx = order[bounds[i] : bounds[i + 1]]
        idx = idx[hit[idx]]
        if len(idx):
            intensity[idx] = _shade(world, world.boxes[i], textures, o, d_world[idx], best_t[idx], camera)
    return RenderOutput(intensity.reshape(H, W).astype(np.float32), depth.reshape(H, W).astype(np.float32))


def _sky(d_world: np.ndarray) -> np.ndarray:
    elev = d_world[:, 2] / np.linalg.norm(d_world, axis=1)
    return (0.75 + 0.2 * np.clip(elev, 0, 1)).astype(np.float32)


def _shade(
    world: World,
    box: Box,
    textures: dict[str, MipTexture],
    o: np.ndarray,
    d_world: np.ndarray,
    t: np.ndarray,
    camera: PinholeCamera,
) -> np.ndarray:
    """Albedo x lighting of the hits of one box. d_world [P, 3] (z = 1 in the camera), t [P]."""
    R = box.R_world_box
    d_local = (d_world @ R).astype(np.float32)
    hit_local = ((o - box.centre_world) @ R).astype(np.float32) + t.astype(np.float32)[:, None] * d_local
    axis, positive = _face_of_hits(hit_local, box.half_extent_m)
    code = axis * 2 + positive
    order = np.argsort(code, kind="stable")
    bounds = np.searchsorted(code[order], np.arange(7))
    ray_len = np.sqrt(np.einsum("ij,ij->i", d_local, d_local))
    out = np.empty(len(t), np.float32)
    light_dir = np.asarray(world.light_dir_world)
    # In-plane texture axes per face axis: x-face -> (y, z), y-face -> (x, z), z-face -> (x, y).
    planes = {0: (1, 2), 1: (0, 2), 2: (0, 1)}
    for face in range(6):
        idx = order[bounds[face] : bounds[face + 1]]
        if not len(idx):
            continue
        a, pos = face // 2, bool(face % 2)
        sign = (1.0 if pos else -1.0) * (-1.0 if box.inside else 1.0)  # room walls face inwards
        normal_world = sign * R[:, a]
        # Pixel footprint on the surface: depth / f across, stretched by 1/cos along the slope;
        # the geometric mean of the two is an isotropic compromise between blur and aliasing.
        cos_inc = np.clip(np.abs(d_local[idx, a]) / ray_len[idx], 0.05, 1.0)
        footprint = t[idx].astype(np.float32) / np.float32(camera.fx) / np.sqrt(cos_inc)
        ua, va = planes[a]
        u = hit_local[idx, ua] + np.float32(box.half_extent_m[ua] + box.uv_offset_m[0])
        v = hit_local[idx, va] + np.float32(box.half_extent_m[va] + box.uv_offset_m[1])
        albedo = sample_trilinear(textures[box.face_material(a, pos)], u, v, footprint)
        shade = 0.55 + 0.45 * max(0.0, float(normal_world @ light_dir))  # one directional light
        out[idx] = albedo * np.float32(shade)
    return out


# ---- the numpy trilinear lookup of textures.py ----


def _bilinear_levels(tex: MipTexture, u_texels: np.ndarray, v_texels: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Bilinear lookups with wrap at per-pixel mip levels [P]; u, v in level-0 texels."""
    s = tex.sizes[level]
    scale = (1.0 / (1 << level)).astype(np.float32)
    x = u_texels * scale - 0.5  # texel centres at integer + 0.5
    y = v_texels * scale - 0.5
    x0f, y0f = np.floor(x), np.floor(y)
    fx, fy = x - x0f, y - y0f
    x0 = x0f.astype(np.int64) % s
    y0 = y0f.astype(np.int64) % s
    x1, y1 = (x0 + 1) % s, (y0 + 1) % s
    base = tex.offsets[level]
    f = tex.flat
    r0, r1 = base + y0 * s, base + y1 * s
    top = f[r0 + x0] * (1 - fx) + f[r0 + x1] * fx
    bot = f[r1 + x0] * (1 - fx) + f[r1 + x1] * fx
    return top * (1 - fy) + bot * fy


def sample_trilinear(tex: MipTexture, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Albedo at surface coordinates (u_m, v_m) [P] in metres, filtered over footprint_m [P] (m/pixel)."""
    tpm = np.float32(tex.texels_per_metre)
    top = len(tex.levels) - 1
    lod = np.minimum(np.log2(np.maximum(footprint_m.astype(np.float32) * tpm, 1.0)), top)
    l0 = np.floor(lod).astype(np.int64)
    frac = (lod - l0).astype(np.float32)
    u = u_m.astype(np.float32) * tpm
    v = v_m.astype(np.float32) * tpm
    a = _bilinear_levels(tex, u, v, l0)
    b = _bilinear_levels(tex, u, v, np.minimum(l0 + 1, top))
    return ((1 - frac) * a + frac * b).astype(np.float32)
