"""Procedural 3-D worlds made of oriented boxes: a room (walls, floor, ceiling, clutter) and a
street (road tiles, building facades, parked cars), fitted around a trajectory.

Every surface is a face of an oriented box; the room itself is a box seen from inside. Boxes
are kept clear of the camera path (a clearance in metres), so the camera never enters one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import so3_exp

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Box:
    """An oriented box: centre_world [3], R_world_box [3, 3], half_extent_m [3], and a material.

    inside=True renders its faces from inside (room walls). uv_offset_m shifts the texture so
    equal materials do not look identical.
    """

    centre_world: np.ndarray
    R_world_box: np.ndarray
    half_extent_m: np.ndarray
    material: str
    inside: bool = False
    uv_offset_m: tuple[float, float] = (0.0, 0.0)
    materials_per_face: tuple[str, ...] | None = None  # (-x, +x, -y, +y, -z, +z) overrides

    def face_material(self, axis: int, positive: bool) -> str:
        if self.materials_per_face is None:
            return self.material
        return self.materials_per_face[2 * axis + int(positive)]


@dataclass(frozen=True)
class World:
    """The boxes of a scene and its lighting."""

    kind: str
    boxes: tuple[Box, ...]
    light_dir_world: tuple[float, float, float] = (0.0, 0.0, 1.0)
    sky: bool = False
    shade_ambient: float = 0.55  # shading = ambient + diffuse * max(0, n . light)
    shade_diffuse: float = 0.45

    @property
    def materials(self) -> tuple[str, ...]:
        names = set()
        for b in self.boxes:
            names.add(b.material)
            names.update(b.materials_per_face or ())
        return tuple(sorted(names))


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    n = float(np.sqrt(x * x + y * y + z * z))
    return (x / n, y / n, z / n)


def _yaw(angle: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, angle]))


def _clear_of_path(centre: np.ndarray, R: np.ndarray, half: np.ndarray, path: np.ndarray, clearance: float) -> bool:
    """True when every path point [K, 3] lies outside the box grown by `clearance`."""
    local = (path - centre) @ R
    inside = np.all(np.abs(local) < half + clearance, axis=1)
    return not bool(inside.any())


def room_world(
    path_world: np.ndarray,
    rng: np.random.Generator,
    clearance_m: float = 0.6,
    n_clutter: int = 40,
    margin_m: float = 1.5,
    period_m: float = 0.0,
) -> World:
    """A room around path_world [K, 3]: walls/floor/ceiling at a margin, clutter off the path.

    period_m > 0 builds the perceptual-aliasing room instead (`_aliasing_room`): the clutter and wall
    panels of one period_m x period_m cell repeated on a lattice (the textures are made periodic too,
    `textures.make_material_textures(period_m=...)`).
    """
    lo = path_world.min(0) - margin_m
    hi = path_world.max(0) + margin_m
    lo[2] = min(lo[2], path_world[:, 2].min() - 1.0)
    hi[2] = max(hi[2], path_world[:, 2].max() + 1.0)
    size = np.maximum(hi - lo, [6.0, 6.0, 3.0])
    centre = 0.5 * (lo + hi)
    lo, hi = centre - size / 2, centre + size / 2
    room = Box(
        centre,
        np.eye(3),
        size / 2,
        "plaster",
        inside=True,
        materials_per_face=("plaster", "poster", "plaster", "wood", "floor_tiles", "ceiling"),
    )
    boxes = [room]
    if period_m > 0:
        return _aliasing_room(room, lo, hi, path_world, rng, clearance_m, n_clutter, period_m)
    tries = 0
    while len(boxes) < n_clutter + 1 and tries < 50 * n_clutter:
        tries += 1
        half = rng.uniform([0.15, 0.15, 0.15], [0.8, 0.8, 0.9])
        on_wall = rng.random() < 0.3
        c = rng.uniform(lo + half, hi - half)
        if on_wall:  # posters / shelves flat against a wall
            axis = int(rng.integers(0, 2))
            half[axis] = rng.uniform(0.03, 0.15)
            c[axis] = lo[axis] + half[axis] if rng.random() < 0.5 else hi[axis] - half[axis]
        else:
            c[2] = lo[2] + half[2]  # furniture and crates stand on the floor
        R = np.eye(3) if on_wall else _yaw(float(rng.uniform(-np.pi, np.pi)))
        if not _clear_of_path(c, R, half, path_world, clearance_m):
            continue
        mat = str(rng.choice(["poster", "wood", "car"]))
        boxes.append(Box(c, R, half, mat, uv_offset_m=tuple(rng.uniform(0, 10, 2))))
    log.debug("room %s m with %d clutter boxes", np.round(size, 2), len(boxes) - 1)
    return World("room", tuple(boxes), light_dir_world=_unit(0.3, 0.2, 0.93))


def _aliasing_room(
    room: Box,
    lo: np.ndarray,
    hi: np.ndarray,
    path_world: np.ndarray,
    rng: np.random.Generator,
    clearance_m: float,
    n_clutter: int,
    period_m: float,
) -> World:
    """The room with its clutter on a lattice of period period_m (perceptual aliasing).

    One cell's contents are drawn: crates and furniture on the floor (as many as n_clutter gives for a
    cell's area, at least two; at most 0.9 m tall, so they stay under a flight) and one poster panel on
    each of the four walls. Every floor box is repeated at every lattice offset (k P, l P) that keeps it
    inside the room, a panel along its wall. All copies share size, yaw, material and texture offset, so
    they look the same; copies within clearance_m of the path are dropped (with the room's corners the
    only breaks in the pattern).
    """
    P = float(period_m)
    size = hi - lo
    n_floor = max(2, int(round(n_clutter * P * P / float(size[0] * size[1]))))
    template = []
    for _ in range(n_floor):
        half = rng.uniform([0.15, 0.15, 0.15], [0.8, 0.8, 0.45])
        half[:2] = np.minimum(half[:2], 0.3 * P)  # a box fits in its cell, so copies do not overlap
        c = lo + np.array([rng.uniform(0.0, P), rng.uniform(0.0, P), half[2]])
        yaw = float(rng.uniform(-np.pi, np.pi))
        template.append((c, half, -1, yaw, str(rng.choice(["poster", "wood", "car"])), tuple(rng.uniform(0, 10, 2))))
    for axis in (0, 1):  # a poster panel on each wall, once per period along the wall
        for high_side in (False, True):
            half = np.array([rng.uniform(0.2, 0.45 * P), rng.uniform(0.2, 0.45 * P), rng.uniform(0.25, 0.6)])
            half[axis] = rng.uniform(0.03, 0.1)
            c = lo + np.array([rng.uniform(0.0, P), rng.uniform(0.0, P), 0.0])
            c[axis] = hi[axis] - half[axis] if high_side else lo[axis] + half[axis]
            c[2] = rng.uniform(lo[2] + 0.3 * size[2], hi[2] - 0.3 * size[2])
            template.append((c, half, axis, 0.0, "poster", tuple(rng.uniform(0, 10, 2))))
    boxes = [room]
    nx, ny = (int(np.ceil(size[i] / P)) + 1 for i in range(2))
    for c0, half, wall_axis, yaw, mat, uv in template:
        R = _yaw(yaw)
        ext = np.abs(R[:2, :2]) @ half[:2]  # the box's half extent along x, y
        for kx in range(nx):
            for ky in range(ny):
                if wall_axis >= 0 and (kx, ky)[wall_axis] != 0:
                    continue  # a panel stays on its wall
                c = c0 + np.array([kx * P, ky * P, 0.0])
                if np.any(c[:2] - ext < lo[:2] - 1e-9) or np.any(c[:2] + ext > hi[:2] + 1e-9):
                    continue
                if _clear_of_path(c, R, half, path_world, clearance_m):
                    boxes.append(Box(c, R, half, mat, uv_offset_m=(float(uv[0]), float(uv[1]))))
    log.debug("aliasing room %s m, period %.2f m: %d boxes", np.round(size, 2), P, len(boxes) - 1)
    return World("room", tuple(boxes), light_dir_world=_unit(0.3, 0.2, 0.93))


def _path_frames(path_world: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every step_m along the path [K, 3] and their horizontal headings (rad)."""
    seg = np.linalg.norm(np.diff(path_world[:, :2], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] < 0.5:
        raise IslamError("the street trajectory moves less than 0.5 m; use the room world (sim.world=room)")
    s = np.arange(0.0, arc[-1], step_m)
    pts = np.stack([np.interp(s, arc, path_world[:, i]) for i in range(3)], 1)
    ahead = np.stack([np.interp(np.minimum(s + step_m, arc[-1]), arc, path_world[:, i]) for i in range(2)], 1)
    d = ahead - pts[:, :2]
    d[np.linalg.norm(d, axis=1) < 1e-6] = [1.0, 0.0]
    return pts, np.arctan2(d[:, 1], d[:, 0])


def _extend_path(path_world: np.ndarray, ahead_m: float, behind_m: float) -> np.ndarray:
    """Straight continuations of a path [K, 3] beyond both ends, along its end directions."""

    def direction(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = b - a
        d[2] = 0.0
        n = np.linalg.norm(d)
        return d / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])

    k = max(1, len(path_world) // 20)
    d_end = direction(path_world[-1 - k], path_world[-1])
    d_start = direction(path_world[k], path_world[0])
    ahead = path_world[-1] + np.linspace(1.0, ahead_m, 40)[:, None] * d_end
    behind = path_world[0] + np.linspace(behind_m, 1.0, 10)[:, None] * d_start
    return np.concatenate([behind, path_world, ahead])


def street_world(
    path_world: np.ndarray,
    rng: np.random.Generator,
    body_height_m: float,
    clearance_m: float = 2.5,
    road_half_width_m: float = 7.0,
    period_m: float = 0.0,
) -> World:
    """Road tiles under path_world [K, 3] (at body_height_m below it), facades and parked cars beside it.

    period_m > 0: the facades and cars of one block of round(period_m / 8 m) road tiles (at least one)
    repeat along the road (perceptual aliasing; `_aliasing_street_items`).
    """
    tile_len = 8.0
    path_world = _extend_path(path_world, ahead_m=120.0, behind_m=30.0)  # the camera sees past the ends
    pts, heading = _path_frames(path_world, tile_len)
    boxes: list[Box] = []
    for p, h in zip(pts, heading):
        R = _yaw(float(h))
        c = p + R @ np.array([tile_len / 2, 0.0, 0.0])
        c[2] = p[2] - body_height_m - 0.25
        half = np.array([tile_len / 2 + 0.6, road_half_width_m + 14.0, 0.25])
        # Offset v so the texture's lane mark (at half a tile) falls on the path's centre line.
        tile_m = 12.0
        boxes.append(Box(c, R, half, "asphalt", uv_offset_m=(0.0, float((tile_m / 2 - half[1]) % tile_m))))
    # Sidewalk strips, facades and cars on both sides, rejected where they would block the path.
    path_xy = path_world[:: max(1, len(path_world) // 4000)]
    if period_m > 0:
        boxes += _aliasing_street_items(
            pts, heading, rng, body_height_m, clearance_m, road_half_width_m, tile_len, period_m, path_xy
        )
        log.debug("aliasing street, period %.0f m, with %d boxes", period_m, len(boxes))
        return World("street", tuple(boxes), light_dir_world=_unit(0.4, -0.3, 0.87), sky=True)
    along = 0.0
    for p, h in zip(pts, heading):
        R = _yaw(float(h))
        ground = p[2] - body_height_m
        for side in (-1.0, 1.0):
            if rng.random() < 0.85:
                length = rng.uniform(5.0, 14.0)
                depth = rng.uniform(6.0, 12.0)
                height = rng.uniform(6.0, 22.0)
                offset = road_half_width_m + rng.uniform(2.0, 5.0) + depth / 2
                c = p + R @ np.array([rng.uniform(0, tile_len), side * offset, 0.0])
                c[2] = ground + height / 2
                half = np.array([length / 2, depth / 2, height / 2])
                if _clear_of_path(c, R, half, path_xy, clearance_m + 2.0):
                    boxes.append(Box(c, R, half, "brick", uv_offset_m=tuple(rng.uniform(0, 12, 2))))
            if rng.random() < 0.45:
                half = np.array([rng.uniform(1.9, 2.4), rng.uniform(0.85, 1.0), rng.uniform(0.7, 0.8)])
                offset = road_half_width_m - rng.uniform(0.8, 1.6)
                c = p + R @ np.array([rng.uniform(0, tile_len), side * offset, 0.0])
                c[2] = ground + half[2]
                Rc = R @ _yaw(float(rng.normal(0, 0.05)))
                if _clear_of_path(c, Rc, half, path_xy, clearance_m):
                    boxes.append(Box(c, Rc, half, "car", uv_offset_m=tuple(rng.uniform(0, 4, 2))))
        along += tile_len
    log.debug("street of %.0f m with %d boxes", along, len(boxes))
    return World("street", tuple(boxes), light_dir_world=_unit(0.4, -0.3, 0.87), sky=True)


def _aliasing_street_items(
    pts: np.ndarray,
    heading: np.ndarray,
    rng: np.random.Generator,
    body_height_m: float,
    clearance_m: float,
    road_half_width_m: float,
    tile_len: float,
    period_m: float,
    path_xy: np.ndarray,
) -> list[Box]:
    """Facades and parked cars of one block of n = max(1, round(period_m / tile_len)) road tiles, drawn
    once (the same distributions as the street's) and placed again at every n-th tile: the same sizes,
    offsets from the road and texture offsets, so the street repeats every n tiles where it is straight.
    A copy that would block the path (clearance) is dropped, as a facade of the street is."""
    n = max(1, int(round(period_m / tile_len)))
    block = []
    for _ in range(n):
        items = []
        for side in (-1.0, 1.0):
            if rng.random() < 0.85:
                length, depth, height = rng.uniform(5.0, 14.0), rng.uniform(6.0, 12.0), rng.uniform(6.0, 22.0)
                offset = road_half_width_m + rng.uniform(2.0, 5.0) + depth / 2
                local = np.array([rng.uniform(0, tile_len), side * offset, height / 2])
                half = np.array([length / 2, depth / 2, height / 2])
                items.append(
                    ("brick", local, half, 0.0, tuple(float(x) for x in rng.uniform(0, 12, 2)), clearance_m + 2.0)
                )
            if rng.random() < 0.45:
                half = np.array([rng.uniform(1.9, 2.4), rng.uniform(0.85, 1.0), rng.uniform(0.7, 0.8)])
                offset = road_half_width_m - rng.uniform(0.8, 1.6)
                local = np.array([rng.uniform(0, tile_len), side * offset, half[2]])
                yaw = float(rng.normal(0, 0.05))
                items.append(("car", local, half, yaw, tuple(float(x) for x in rng.uniform(0, 4, 2)), clearance_m))
        block.append(items)
    boxes = []
    for t, (p, h) in enumerate(zip(pts, heading)):
        R = _yaw(float(h))
        ground = p[2] - body_height_m
        for mat, local, half, yaw, uv, clear in block[t % n]:
            c = p + R @ np.array([local[0], local[1], 0.0])
            c[2] = ground + local[2]
            Rb = R @ _yaw(yaw) if yaw else R
            if _clear_of_path(c, Rb, half, path_xy, clear):
                boxes.append(Box(c, Rb, half, mat, uv_offset_m=(float(uv[0]), float(uv[1]))))
    return boxes
