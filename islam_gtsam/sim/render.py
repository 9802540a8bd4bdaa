"""Exact pinhole ray casting of a box world, compiled with numba (one pass over the image).

Rays are r(z) = o + z d with d = R_world_cam [(u - cx)/fx, (v - cy)/fy, 1], so the ray
parameter of a hit IS the z-depth in the camera frame. Pixel (u, v) samples the ray through its
centre (integer coordinates are pixel centres, the convention of PinholeCamera and OpenCV).

Per image:
1. culling (per box): boxes whose bounding sphere lies beyond far_m are dropped; each other box
   is clipped against the near plane z = NEAR_M and the bounding rectangle of the projection of
   what is left gives the pixels its silhouette can cover; the smallest z of the clipped box is a
   lower bound of any hit's depth on it;
2. casting: boxes in increasing order of that bound, each over its rectangle, slab method in the
   box frame in float64; a pixel whose nearest hit so far is nearer than the box's bound skips
   it (one comparison), which is what makes occluded boxes (a street's far facades) cheap;
3. shading (per pixel): the face follows from the hit point, albedo is the trilinear mip lookup
   of that face's material (footprint from depth and incidence), times ambient + Lambert light of
   one directional light.

Coplanar faces of two boxes (e.g. overlapping road tiles) hit at the same depth to within
rounding: depths within a relative TIE_REL are a tie and the box listed first in the world wins,
so such overlaps do not flicker from frame to frame with rounding noise.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numba import njit

from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.sim.textures import MipTexture, TextureAtlas, make_atlas, sample_atlas
from islam_gtsam.sim.world import World

NEAR_M = 0.05
FAR_M = 300.0
TIE_REL = 1e-9
NO_SURFACE_INTENSITY = 0.05  # a ray that hits nothing in a world without sky


@dataclass(frozen=True)
class RenderOutput:
    """intensity [H, W] float32 in [0, 1], depth_m [H, W] float32 (z in cam; 0 = no surface / sky)."""

    intensity: np.ndarray
    depth_m: np.ndarray


def pixel_rays(camera: PinholeCamera) -> np.ndarray:
    """Ray directions in the camera frame with z = 1. [H*W, 3] float64, row-major pixels."""
    v, u = np.mgrid[0 : camera.height_px, 0 : camera.width_px].astype(np.float64)
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    return d.reshape(-1, 3)


# ---- the world and its textures as flat arrays -------------------------------------------------


@dataclass(frozen=True)
class PackedScene:
    """A World and its textures as the arrays the compiled caster reads (N boxes, T textures, L levels)."""

    centre: np.ndarray  # [N, 3] float64
    R_world_box: np.ndarray  # [N, 3, 3] float64
    half: np.ndarray  # [N, 3] float64
    radius: np.ndarray  # [N] float64, |half|
    inside: np.ndarray  # [N] bool
    uv_offset: np.ndarray  # [N, 2] float64
    face_texture: np.ndarray  # [N, 6] int64, texture of face 2 * axis + positive
    face_shade: np.ndarray  # [N, 6] float64, ambient + diffuse max(0, n . light) (World.shade_*)
    atlas: TextureAtlas
    sky: bool


def pack_scene(world: World, textures: dict[str, MipTexture]) -> PackedScene:
    """Flatten `world` and the textures of its materials for the compiled caster."""
    atlas = make_atlas(textures)
    index = {n: i for i, n in enumerate(atlas.names)}
    boxes = world.boxes
    n = len(boxes)
    face_texture = np.empty((n, 6), np.int64)
    face_shade = np.empty((n, 6), np.float64)
    light = np.asarray(world.light_dir_world, np.float64)
    ambient, diffuse = float(world.shade_ambient), float(world.shade_diffuse)
    for i, b in enumerate(boxes):
        for a in range(3):
            for pos in (False, True):
                sign = (1.0 if pos else -1.0) * (-1.0 if b.inside else 1.0)  # room walls face inwards
                face_texture[i, 2 * a + pos] = index[b.face_material(a, pos)]
                face_shade[i, 2 * a + pos] = ambient + diffuse * max(0.0, float(sign * b.R_world_box[:, a] @ light))
    half = np.array([b.half_extent_m for b in boxes], np.float64).reshape(n, 3)
    return PackedScene(
        centre=np.array([b.centre_world for b in boxes], np.float64).reshape(n, 3),
        R_world_box=np.array([b.R_world_box for b in boxes], np.float64).reshape(n, 3, 3),
        half=half,
        radius=np.linalg.norm(half, axis=1),
        inside=np.array([b.inside for b in boxes], bool),
        uv_offset=np.array([b.uv_offset_m for b in boxes], np.float64).reshape(n, 2),
        face_texture=face_texture,
        face_shade=face_shade,
        atlas=atlas,
        sky=bool(world.sky),
    )


_PACKED: OrderedDict[tuple[int, int], tuple[World, dict, PackedScene]] = OrderedDict()
_PACKED_MAX = 4


def _packed(world: World, textures: dict[str, MipTexture]) -> PackedScene:
    """pack_scene, memoized for the last few (world, textures) pairs (a sequence renders one world)."""
    key = (id(world), id(textures))
    hit = _PACKED.get(key)
    if hit is not None and hit[0] is world and hit[1] is textures:
        _PACKED.move_to_end(key)
        return hit[2]
    packed = pack_scene(world, textures)
    _PACKED[key] = (world, textures, packed)  # the references keep the ids valid
    while len(_PACKED) > _PACKED_MAX:
        _PACKED.popitem(last=False)
    return packed


# ---- compiled kernels --------------------------------------------------------------------------

_EDGES = np.array([[a, b] for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1], np.int64)
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


@njit(cache=True, nogil=True, error_model="numpy")
def _box_bounds(centre, R_wb, half, inside, candidates, R_cw, t_cw, fx, fy, cx, cy, W, H, near, rects, zmin):
    """Pixel rectangle [x0, x1) x [y0, y1) and depth lower bound of each candidate box; x0 = x1 = 0 if unseen.

    The box is clipped by the plane z = near (corners in front plus the crossings of its 12 edges);
    the projection of a convex solid is the convex hull of the projections of its vertices.
    """
    pc = np.empty((8, 3))
    for j in range(len(candidates)):
        i = candidates[j]
        if inside[i]:
            rects[j, 0], rects[j, 1], rects[j, 2], rects[j, 3] = 0, W, 0, H
            zmin[j] = 0.0
            continue
        for k in range(8):
            pw0 = centre[i, 0]
            pw1 = centre[i, 1]
            pw2 = centre[i, 2]
            for c in range(3):
                e = _SIGNS[k, c] * half[i, c]
                pw0 += R_wb[i, 0, c] * e
                pw1 += R_wb[i, 1, c] * e
                pw2 += R_wb[i, 2, c] * e
            for r in range(3):
                pc[k, r] = R_cw[r, 0] * pw0 + R_cw[r, 1] * pw1 + R_cw[r, 2] * pw2 + t_cw[r]
        umin = np.inf
        umax = -np.inf
        vmin = np.inf
        vmax = -np.inf
        zlo = np.inf
        seen = False
        for k in range(8):
            z = pc[k, 2]
            if z >= near:
                seen = True
                u = fx * pc[k, 0] / z + cx
                v = fy * pc[k, 1] / z + cy
                umin, umax = min(umin, u), max(umax, u)
                vmin, vmax = min(vmin, v), max(vmax, v)
                zlo = min(zlo, z)
        if not seen:
            rects[j, 0], rects[j, 1], rects[j, 2], rects[j, 3] = 0, 0, 0, 0
            continue
        for e in range(len(_EDGES)):
            a = _EDGES[e, 0]
            b = _EDGES[e, 1]
            za = pc[a, 2]
            zb = pc[b, 2]
            if (za < near) != (zb < near):
                s = (near - za) / (zb - za)
                x = pc[a, 0] + s * (pc[b, 0] - pc[a, 0])
                y = pc[a, 1] + s * (pc[b, 1] - pc[a, 1])
                u = fx * x / near + cx
                v = fy * y / near + cy
                umin, umax = min(umin, u), max(umax, u)
                vmin, vmax = min(vmin, v), max(vmax, v)
                zlo = near
        x0 = int(max(0.0, min(float(W), np.floor(umin))))
        x1 = int(max(0.0, min(float(W), np.ceil(umax) + 1.0)))
        y0 = int(max(0.0, min(float(H), np.floor(vmin))))
        y1 = int(max(0.0, min(float(H), np.ceil(vmax) + 1.0)))
        if x0 >= x1 or y0 >= y1:
            x0 = x1 = y0 = y1 = 0
        rects[j, 0], rects[j, 1], rects[j, 2], rects[j, 3] = x0, x1, y0, y1
        zmin[j] = zlo


@njit(cache=True, nogil=True, error_model="numpy")
def _slab(o0, o1, o2, d0, d1, d2, h0, h1, h2, inside, near):
    """Ray parameter of the visible face of a box centred at 0 with half extents h (inf where missed)."""
    t_enter = -np.inf
    t_exit = np.inf
    for axis in range(3):
        if axis == 0:
            o, d, h = o0, d0, h0
        elif axis == 1:
            o, d, h = o1, d1, h1
        else:
            o, d, h = o2, d2, h2
        if d == 0.0:
            if o < -h or o > h:
                return np.inf  # parallel to this slab and outside it
            continue
        inv = 1.0 / d
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
        if t1 > t2:
            t1, t2 = t2, t1
        t_enter = max(t_enter, t1)
        t_exit = min(t_exit, t2)
    if inside:
        return t_exit if t_exit > near else np.inf
    if t_enter <= t_exit and t_enter > near:
        return t_enter
    return np.inf


@njit(cache=True, nogil=True, error_model="numpy")
def _cast(W, H, fx, fy, cx, cy, near, tie, order, rects, zmin, M, o_local, half, inside, best_t, best_i):
    """Nearest hit per pixel over the boxes in `order`: ray parameter best_t [H, W] (inf) and box best_i (-1)."""
    ax = np.empty(W)
    for u in range(W):
        ax[u] = (u - cx) / fx
    for j in range(len(order)):
        i = order[j]
        x0, x1, y0, y1 = rects[j, 0], rects[j, 1], rects[j, 2], rects[j, 3]
        bound = zmin[j] * (1.0 - tie)
        m00, m01, m02 = M[i, 0, 0], M[i, 0, 1], M[i, 0, 2]
        m10, m11, m12 = M[i, 1, 0], M[i, 1, 1], M[i, 1, 2]
        m20, m21, m22 = M[i, 2, 0], M[i, 2, 1], M[i, 2, 2]
        o0, o1, o2 = o_local[i, 0], o_local[i, 1], o_local[i, 2]
        h0, h1, h2 = half[i, 0], half[i, 1], half[i, 2]
        ins = inside[i]
        for v in range(y0, y1):
            b = (v - cy) / fy
            c0 = m01 * b + m02
            c1 = m11 * b + m12
            c2 = m21 * b + m22
            for u in range(x0, x1):
                bt = best_t[v, u]
                if bt < bound:
                    continue
                a = ax[u]
                t = _slab(o0, o1, o2, m00 * a + c0, m10 * a + c1, m20 * a + c2, h0, h1, h2, ins, near)
                if t < bt * (1.0 - tie) or (t <= bt * (1.0 + tie) and i < best_i[v, u]):
                    best_t[v, u] = t
                    best_i[v, u] = i


@njit(cache=True, nogil=True, error_model="numpy")
def _surface(
    W,
    H,
    fx,
    fy,
    cx,
    cy,
    R_wc,
    far_m,
    best_t,
    best_i,
    M,
    o_local,
    half,
    uv_offset,
    face_texture,
    face_shade,
    sky,
    depth,
    intensity,
    tex,
    u_m,
    v_m,
    footprint,
    gain,
):
    """Per pixel p = v W + u: depth [H, W]; at a hit the texture lookup's arguments tex, u_m, v_m,
    footprint and gain (light) [H W]; elsewhere tex = -1 and the sky's (or no surface's) intensity."""
    inv_half = 1.0 / half
    inv_fx = 1.0 / fx
    ax = np.empty(W)
    for u in range(W):
        ax[u] = (u - cx) / fx
    for v in range(H):
        b = (v - cy) / fy
        for u in range(W):
            p = v * W + u
            a = ax[u]
            t = best_t[v, u]
            i = best_i[v, u]
            if i < 0 or not t < far_m:
                depth[v, u] = 0.0
                tex[p] = -1
                if sky:
                    dz = R_wc[2, 0] * a + R_wc[2, 1] * b + R_wc[2, 2]
                    elev = dz / np.sqrt(a * a + b * b + 1.0)
                    intensity[p] = 0.75 + 0.2 * min(max(elev, 0.0), 1.0)
                else:
                    intensity[p] = NO_SURFACE_INTENSITY
                continue
            depth[v, u] = t
            d0 = M[i, 0, 0] * a + M[i, 0, 1] * b + M[i, 0, 2]
            d1 = M[i, 1, 0] * a + M[i, 1, 1] * b + M[i, 1, 2]
            d2 = M[i, 2, 0] * a + M[i, 2, 1] * b + M[i, 2, 2]
            p0 = o_local[i, 0] + t * d0
            p1 = o_local[i, 1] + t * d1
            p2 = o_local[i, 2] + t * d2
            # face: the axis along which the hit is farthest out relative to the half extent
            axis = 0
            dd = d0
            r = abs(p0) * inv_half[i, 0]
            r1 = abs(p1) * inv_half[i, 1]
            r2 = abs(p2) * inv_half[i, 2]
            if r1 > r:
                axis, dd, r = 1, d1, r1
            if r2 > r:
                axis, dd = 2, d2
            if axis == 0:
                pa, su, sv, hu, hv = p0, p1, p2, half[i, 1], half[i, 2]
            elif axis == 1:
                pa, su, sv, hu, hv = p1, p0, p2, half[i, 0], half[i, 2]
            else:
                pa, su, sv, hu, hv = p2, p0, p1, half[i, 0], half[i, 1]
            face = 2 * axis + (1 if pa > 0 else 0)
            # pixel footprint on the surface: depth / f across, stretched by 1/cos along the slope;
            # the geometric mean of the two is an isotropic compromise between blur and aliasing
            ray_len = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            cos_inc = min(max(abs(dd) / ray_len, 0.05), 1.0)
            footprint[p] = t * inv_fx / np.sqrt(cos_inc)
            tex[p] = face_texture[i, face]
            u_m[p] = su + hu + uv_offset[i, 0]
            v_m[p] = sv + hv + uv_offset[i, 1]
            gain[p] = face_shade[i, face]


# ---- the renderer ------------------------------------------------------------------------------


_SCRATCH = threading.local()


def _scratch(H: int, W: int) -> tuple[np.ndarray, ...]:
    """Working arrays of one image size, kept per thread between calls: allocating ~16 MB afresh
    for every 640x448 image (page faults, zeroing) cost up to a quarter of the render here."""
    key = (H, W)
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None or bufs[0] != key:
        P = H * W
        bufs = (
            key,
            (
                np.empty((H, W)),
                np.empty((H, W), np.int64),
                np.empty(P, np.int64),
                np.empty(P),
                np.empty(P),
                np.empty(P),
                np.empty(P),
            ),
        )
        _SCRATCH.bufs = bufs
    return bufs[1]


def _visible_boxes(scene: PackedScene, camera: PinholeCamera, T_world_cam: np.ndarray, far_m: float):
    """(box indices [K], their image rectangles [K, 4] px, their nearest z [K] m): the boxes within far_m
    (or around the camera) whose screen bounds are not empty."""
    H, W = camera.height_px, camera.width_px
    o = T_world_cam[:3, 3]
    T_cam_world = np.linalg.inv(T_world_cam)
    R_cw, t_cw = np.ascontiguousarray(T_cam_world[:3, :3]), np.ascontiguousarray(T_cam_world[:3, 3])
    near_sphere = np.linalg.norm(scene.centre - o, axis=1) - scene.radius
    candidates = np.nonzero(scene.inside | (near_sphere < far_m))[0].astype(np.int64)
    rects = np.zeros((len(candidates), 4), np.int64)
    zmin = np.zeros(len(candidates))
    _box_bounds(
        scene.centre,
        scene.R_world_box,
        scene.half,
        scene.inside,
        candidates,
        R_cw,
        t_cw,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        W,
        H,
        NEAR_M,
        rects,
        zmin,
    )
    seen = rects[:, 1] > rects[:, 0]
    return candidates[seen], rects[seen], zmin[seen]


def render(
    world: World,
    textures: dict[str, MipTexture],
    camera: PinholeCamera,
    T_world_cam: np.ndarray,
    rays_cam: np.ndarray | None = None,
    far_m: float = FAR_M,
) -> RenderOutput:
    """Render intensity and z-depth of `world` seen from T_world_cam [4, 4].

    rays_cam is accepted for compatibility and must be None or pixel_rays(camera): the caster
    forms the same pixel-centre rays itself.
    """
    H, W = camera.height_px, camera.width_px
    if rays_cam is not None and rays_cam.shape != (H * W, 3):
        raise ValueError(f"rays_cam must be pixel_rays(camera) [{H * W}, 3], got {rays_cam.shape}")
    scene = _packed(world, textures)
    T_world_cam = np.asarray(T_world_cam, np.float64)
    R_wc, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    candidates, rects, zmin = _visible_boxes(scene, camera, T_world_cam, far_m)
    by_depth = np.argsort(zmin, kind="stable")
    R_bw = np.transpose(scene.R_world_box, (0, 2, 1))
    M = np.ascontiguousarray(R_bw @ R_wc)  # [N, 3, 3]: d_local = M d_cam
    o_local = np.ascontiguousarray(np.einsum("nij,nj->ni", R_bw, o - scene.centre))
    intensity = np.empty((H, W), np.float32)
    depth = np.empty((H, W), np.float32)
    order = candidates[by_depth]
    best_t, best_i, tex, u_m, v_m, footprint, gain = _scratch(H, W)
    best_t.fill(np.inf)
    best_i.fill(-1)
    _cast(
        W,
        H,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        NEAR_M,
        TIE_REL,
        order,
        np.ascontiguousarray(rects[by_depth]),
        np.ascontiguousarray(zmin[by_depth]),
        M,
        o_local,
        scene.half,
        scene.inside,
        best_t,
        best_i,
    )
    P = H * W
    _surface(
        W,
        H,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        np.ascontiguousarray(R_wc),
        far_m,
        best_t,
        best_i,
        M,
        o_local,
        scene.half,
        scene.uv_offset,
        scene.face_texture,
        scene.face_shade,
        scene.sky,
        depth,
        intensity.reshape(P),
        tex,
        u_m,
        v_m,
        footprint,
        gain,
    )
    sample_atlas(scene.atlas, tex, u_m, v_m, footprint, gain, intensity.reshape(P))
    return RenderOutput(intensity, depth)
