"""The perceptual-aliasing world (sim.aliasing_period_m): the world repeats at its period, a camera moved
by one period sees the same image, and with the option off every render is as before."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from islam_gtsam.config import SimConfig, load_config
from islam_gtsam.data.sequence import PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, so3_exp
from islam_gtsam.sim.profiles import R_HEADING_CAM
from islam_gtsam.sim.render import render
from islam_gtsam.sim.synth import fingerprint, make_plan, synthesize
from islam_gtsam.sim.textures import MATERIALS, make_material_textures, periodic_tile_m
from islam_gtsam.sim.world import room_world, street_world

CAM = PinholeCamera(80.0, 80.0, 47.5, 31.5, 96, 64)


def _camera_at(position, yaw=0.0, pitch=0.0) -> np.ndarray:
    R = so3_exp(np.array([0.0, 0.0, yaw])) @ so3_exp(np.array([0.0, pitch, 0.0])) @ R_HEADING_CAM
    return make_se3(R, np.asarray(position, float))


def _room(period: float, seed: int = 4):
    rng = np.random.default_rng(seed)
    # a path along one side of a 12 x 12 m room: copies near it are dropped, the rest is a clean lattice
    path = np.array([[-6.0, -6.0, 1.0], [6.0, -6.0, 1.0], [6.0, 6.0, 1.0]])
    world = room_world(path, rng, n_clutter=25, period_m=period)
    return world, make_material_textures(rng, world.materials, period_m=period)


def test_periodic_tile_divides_the_period():
    for name, (_, metres) in MATERIALS.items():
        for period in (2.0, 3.0, 24.0):
            tile = periodic_tile_m(metres, period)
            n = period / tile
            assert abs(n - round(n)) < 1e-9 and round(n) >= 1, name
            # the nearest whole number of tiles: never more than a factor 2 off the material's scale
            assert 0.5 * metres <= tile <= 2.0 * metres or round(n) == 1


def test_room_copies_share_everything_but_their_lattice_offset():
    world, _ = _room(2.0)
    assert len(world.boxes) > 30
    keys = {}
    for b in world.boxes[1:]:
        key = (
            tuple(np.round(b.half_extent_m, 9)),
            b.material,
            b.uv_offset_m,
            tuple(np.round(b.R_world_box.ravel(), 9)),
        )
        keys.setdefault(key, []).append(b.centre_world)
    repeated = 0
    for centres in keys.values():
        c = np.array(centres)
        d = c[:, None, :2] - c[None, :, :2]
        lattice = d / 2.0
        np.testing.assert_allclose(lattice, np.round(lattice), atol=1e-9)  # offsets are whole periods
        np.testing.assert_allclose(c[:, 2], c[0, 2])
        repeated += len(c) > 1
    assert repeated == len(keys) >= 6  # every template box (floor and the four wall panels) has copies


def test_a_camera_moved_by_one_period_sees_the_same_image():
    world, tex = _room(2.0)
    T = _camera_at([-1.0, 1.0, 1.6], yaw=0.7, pitch=1.0)  # looking down at the floor, away from the walls
    T2 = T.copy()
    T2[:3, 3] += [2.0, 2.0, 0.0]
    a, b = render(world, tex, CAM, T), render(world, tex, CAM, T2)
    np.testing.assert_allclose(a.depth_m, b.depth_m, rtol=1e-6)
    assert np.abs(a.intensity - b.intensity).max() < 1e-4
    assert a.intensity.std() > 0.05  # there is something to see
    # half a period off, or the ordinary room: a different image
    T3 = T.copy()
    T3[:3, 3] += [1.0, 0.0, 0.0]
    assert np.abs(render(world, tex, CAM, T3).intensity - a.intensity).mean() > 0.03
    w0, t0 = _room(0.0)
    T4 = T.copy()
    T4[:3, 3] += [2.0, 2.0, 0.0]
    assert np.abs(render(w0, t0, CAM, T4).intensity - render(w0, t0, CAM, T).intensity).mean() > 0.03


def test_street_repeats_every_block_along_a_straight_road():
    path = np.stack([np.linspace(0, 400, 200), np.zeros(200), np.full(200, 1.7)], 1)
    world = street_world(path, np.random.default_rng(2), body_height_m=1.7, period_m=24.0)
    tex = make_material_textures(np.random.default_rng(3), world.materials, period_m=24.0)
    cam = PinholeCamera(60.0, 60.0, 63.5, 19.5, 128, 40)
    T = _camera_at([100.0, 0.0, 1.7], yaw=0.4)  # looking at the facades to the left, ahead
    T2 = T.copy()
    T2[:3, 3] += [24.0, 0.0, 0.0]
    a, b = render(world, tex, cam, T), render(world, tex, cam, T2)
    same = np.abs(a.intensity - b.intensity) < 1e-3
    assert same.mean() > 0.97  # all but the far end of the street, 120 m beyond the path's end
    plain = street_world(path, np.random.default_rng(2), body_height_m=1.7)
    tp = make_material_textures(np.random.default_rng(3), plain.materials)
    c, d = render(plain, tp, cam, T), render(plain, tp, cam, T2)
    assert (np.abs(c.intensity - d.intensity) < 1e-3).mean() < 0.8


def test_option_off_keeps_renders_and_fingerprints(tmp_path):
    """Renders without aliasing are byte-identical to those before the option (the hashes of
    tests/sim/test_gap.py, made by main 5c8ddf4, check the files); here: its settings are invisible."""
    from tests.sim.test_gap import NO_GAP_RENDERS, _mav0_hash

    sim, digest, fp = NO_GAP_RENDERS[0]
    assert dataclasses.replace(sim, aliasing_period_m=0.0) == sim
    assert fingerprint(sim, 3) == fp
    on = dataclasses.replace(sim, aliasing_period_m=2.0)
    assert fingerprint(on, 3) != fp
    out = synthesize(tmp_path / "r", on, seed=3)
    assert _mav0_hash(out) != digest
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["world"]["aliasing"]["period_m"] == 2.0
    assert "aliasing" not in make_plan(sim, 3).metadata["world"]


def test_street_period_is_whole_road_tiles_and_negative_is_an_error():
    plan = make_plan(
        SimConfig(profile="street", camera="kitti", width_px=64, height_px=20, duration_s=0.3, aliasing_period_m=30.0),
        0,
    )
    assert plan.metadata["world"]["aliasing"]["period_m"] == 32.0
    with pytest.raises(IslamError, match="aliasing_period_m"):
        load_config(None, {"sim.aliasing_period_m": "-1"})
