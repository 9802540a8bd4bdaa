"""Procedural, tileable textures with mip pyramids and trilinear lookup.

Each material is a tileable grayscale albedo image (float32 in [0, 1], side a power of two)
made from seeded band-limited noise and patterns (plaster, floor tiles, wood, posters, bricks
with windows, asphalt with lane marks, car paint). Lookups are trilinear over a mip pyramid
whose level follows the pixel footprint on the surface, so distant and grazing surfaces are
filtered instead of aliased. Coordinates are in texels; textures repeat (wrap addressing).
The lookup is compiled with numba (`trilinear_at`), so the renderer runs it per pixel in its own
loop over the whole image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

TEXTURE_SIZE = 512


def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Tileable smooth value noise: a random [cells, cells] grid upsampled cubically with wrap."""
    grid = rng.random((cells, cells)).astype(np.float32)
    pad = np.pad(grid, 2, mode="wrap")
    scale = size / cells
    big = cv2.resize(
        pad, (int(round(pad.shape[1] * scale)), int(round(pad.shape[0] * scale))), interpolation=cv2.INTER_CUBIC
    )
    o = int(round(2 * scale))
    return big[o : o + size, o : o + size]


def fractal_noise(
    rng: np.random.Generator, size: int = TEXTURE_SIZE, base_cells: int = 4, octaves: int = 6, persistence: float = 0.55
) -> np.ndarray:
    """Tileable fBm in [0, 1]: octaves of value noise down to a few texels (detail for flow)."""
    total = np.zeros((size, size), np.float32)
    amp, norm = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        if cells > size // 2:
            break
        total += amp * _noise(rng, size, cells)
        norm += amp
        amp *= persistence
        cells *= 2
    total /= norm
    lo, hi = np.percentile(total, [1, 99])
    return np.clip((total - lo) / max(hi - lo, 1e-6), 0, 1)


def _plaster(rng, s):
    """Stained plaster: broad blotches plus fine grain (the grain is what flow locks on to)."""
    return 0.3 + 0.35 * fractal_noise(rng, s, 4, 4, 0.5) + 0.3 * fractal_noise(rng, s, 32, 4, 0.7)


def _floor_tiles(rng, s):
    n_tiles = 8
    y, x = np.mgrid[0:s, 0:s].astype(np.float32) * n_tiles / s
    grout = (np.minimum(x % 1, 1 - x % 1) < 0.03) | (np.minimum(y % 1, 1 - y % 1) < 0.03)
    tile_shade = rng.uniform(0.35, 0.8, (n_tiles, n_tiles)).astype(np.float32)
    base = tile_shade[y.astype(int) % n_tiles, x.astype(int) % n_tiles]
    img = base * (0.75 + 0.5 * fractal_noise(rng, s, 8, 6, 0.6))
    return np.where(grout, 0.15, img)


def _wood(rng, s):
    y, x = np.mgrid[0:s, 0:s].astype(np.float32) / s
    warp = fractal_noise(rng, s, 4, 4, 0.5)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (12 * y + 3 * warp))
    return 0.3 + 0.35 * rings + 0.3 * fractal_noise(rng, s, 16, 5, 0.6)


def _poster(rng, s):
    img = 0.5 * fractal_noise(rng, s, 4, 6, 0.6)
    for _ in range(int(rng.integers(12, 30))):  # blobs, bars and discs of random contrast
        c = tuple(int(v) for v in rng.integers(0, s, 2))
        r = int(rng.integers(s // 40, s // 8))
        val = float(rng.uniform(0, 1))
        if rng.random() < 0.5:
            cv2.circle(img, c, r, val, -1, lineType=cv2.LINE_AA)
        else:
            cv2.rectangle(img, c, (c[0] + 2 * r, c[1] + r), val, -1, lineType=cv2.LINE_AA)
    return 0.15 + 0.8 * np.clip(img, 0, 1)


def _brick(rng, s):
    rows = 32
    y, x = np.mgrid[0:s, 0:s].astype(np.float32) * rows / s
    x = x / 2 + 0.5 * (y.astype(int) % 2)  # bricks twice as long as high, staggered
    mortar = (np.minimum(y % 1, 1 - y % 1) < 0.08) | (np.minimum(x % 1, 1 - x % 1) < 0.04)
    shade = rng.uniform(0.35, 0.7, (rows, rows))
    base = shade[y.astype(int) % rows, x.astype(int) % rows].astype(np.float32)
    img = base * (0.8 + 0.4 * fractal_noise(rng, s, 16, 5, 0.6))
    img = np.where(mortar, 0.75, img)
    # Windows: dark panes with a light frame on a 4x4 grid per tile.
    wy, wx = (np.mgrid[0:s, 0:s].astype(np.float32) * 4 / s) % 1
    window = (wx > 0.25) & (wx < 0.75) & (wy > 0.2) & (wy < 0.7)
    frame = (wx > 0.22) & (wx < 0.78) & (wy > 0.17) & (wy < 0.73) & ~window
    img = np.where(frame, 0.9, img)
    return np.where(window, 0.08 + 0.25 * fractal_noise(rng, s, 8, 4, 0.5), img)


def _asphalt(rng, s):
    img = 0.3 + 0.2 * fractal_noise(rng, s, 32, 5, 0.7) + 0.1 * fractal_noise(rng, s, 4, 3, 0.5)
    # Dashed lane marks along u at v = s/2 (texture u runs along the road tile).
    y, x = np.mgrid[0:s, 0:s].astype(np.float32) / s
    marks = (np.abs(y - 0.5) < 0.006) & ((x * 4) % 1 < 0.5)
    return np.where(marks, 0.9, img)


def _car(rng, s):
    base = float(rng.uniform(0.2, 0.85))
    img = base + 0.08 * fractal_noise(rng, s, 8, 5, 0.6)
    y, x = np.mgrid[0:s, 0:s].astype(np.float32) / s
    window = (y > 0.55) & (y < 0.85) & (np.abs(x - 0.5) < 0.35)
    return np.where(window, 0.1 + 0.1 * fractal_noise(rng, s, 4, 3, 0.5), img)


MATERIALS = {  # name -> (generator, metres per texture tile)
    "plaster": (_plaster, 4.0),
    "floor_tiles": (_floor_tiles, 4.0),
    "wood": (_wood, 2.0),
    "poster": (_poster, 1.5),
    "brick": (_brick, 12.0),
    "asphalt": (_asphalt, 12.0),
    "car": (_car, 4.5),
    "ceiling": (lambda rng, s: 0.7 + 0.2 * fractal_noise(rng, s, 8, 6, 0.6), 4.0),
    "pavement": (lambda rng, s: _floor_tiles(rng, s) * 0.8 + 0.15, 6.0),
}


@dataclass(frozen=True)
class MipTexture:
    """A texture's mip pyramid (levels[0] is full size) and its size in metres per tile.

    `flat` holds all levels back to back (level l starts at offsets[l], side sizes[l]), so one
    vectorized gather serves pixels at any level.
    """

    levels: tuple[np.ndarray, ...]
    metres_per_tile: float
    flat: np.ndarray
    offsets: np.ndarray
    sizes: np.ndarray

    @property
    def texels_per_metre(self) -> float:
        return self.levels[0].shape[0] / self.metres_per_tile


def build_mip(img: np.ndarray, metres_per_tile: float) -> MipTexture:
    """Box-filtered pyramid down to 1x1 (exact 2x2 averages keep the tiling seamless)."""
    if img.ndim != 2 or img.shape[0] != img.shape[1] or img.shape[0] & (img.shape[0] - 1):
        raise ValueError("a texture must be square with a power-of-two side")
    levels = [np.clip(img, 0, 1).astype(np.float32)]
    while levels[-1].shape[0] > 1:
        a = levels[-1]
        levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    sizes = np.array([lv.shape[0] for lv in levels], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes**2)[:-1]]).astype(np.int64)
    flat = np.concatenate([lv.ravel() for lv in levels])
    return MipTexture(tuple(levels), metres_per_tile, flat, offsets, sizes)


def periodic_tile_m(metres_per_tile: float, period_m: float) -> float:
    """The tile size nearest metres_per_tile that divides period_m (period_m / n, n >= 1 whole tiles)."""
    return period_m / max(1, round(period_m / metres_per_tile))


def make_material_textures(
    rng: np.random.Generator, names: tuple[str, ...], size: int = TEXTURE_SIZE, period_m: float = 0.0
) -> dict[str, MipTexture]:
    """One seeded texture per material name.

    period_m > 0 (the aliasing world) scales each material's tile to `periodic_tile_m`, so that a
    surface longer than the period (a room's wall or floor) repeats exactly every period_m; the images
    are the same draws.
    """
    out = {}
    for name in names:
        gen, metres = MATERIALS[name]
        if period_m > 0:
            metres = periodic_tile_m(metres, period_m)
        out[name] = build_mip(gen(rng, size).astype(np.float32), metres)
    return out


_LEVEL_SCALE = 0.5 ** np.arange(40)


@dataclass(frozen=True)
class TextureAtlas:
    """Several MipTextures as the flat arrays compiled lookups read (T textures, at most L levels).

    Texture k's level l is the square tex_flat[offsets[k, l]:][:sizes[k, l]**2] (row-major).
    """

    names: tuple[str, ...]
    flat: np.ndarray  # [sum of all levels] float32
    offsets: np.ndarray  # [T, L] int64
    sizes: np.ndarray  # [T, L] int64 (1 past a texture's last level)
    n_levels: np.ndarray  # [T] int64
    texels_per_metre: np.ndarray  # [T] float64, of level 0


def make_atlas(textures: dict[str, MipTexture]) -> TextureAtlas:
    """The textures in sorted name order as one atlas (a single texture's flat array is used as it is)."""
    names = tuple(sorted(textures))
    n_lev = max(len(textures[k].levels) for k in names)
    offsets = np.zeros((len(names), n_lev), np.int64)
    sizes = np.ones((len(names), n_lev), np.int64)
    start = 0
    for t, name in enumerate(names):
        tex = textures[name]
        offsets[t, : len(tex.offsets)] = tex.offsets + start
        sizes[t, : len(tex.sizes)] = tex.sizes
        start += len(tex.flat)
    flats = [textures[k].flat for k in names]
    flat = flats[0] if len(flats) == 1 else np.concatenate(flats)
    return TextureAtlas(
        names,
        np.ascontiguousarray(flat, np.float32),
        offsets,
        sizes,
        np.array([len(textures[k].levels) for k in names], np.int64),
        np.array([textures[k].texels_per_metre for k in names], np.float64),
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _bilinear_at(flat: np.ndarray, base: int, size: int, level: int, u_texels: float, v_texels: float) -> float:
    """Bilinear lookup with wrap in one mip level (starting at flat[base], side `size`); u, v in level-0 texels."""
    scale = _LEVEL_SCALE[level]
    x = u_texels * scale - 0.5  # texel centres at integer + 0.5
    y = v_texels * scale - 0.5
    x0f = math.floor(x)
    y0f = math.floor(y)
    fx = x - x0f
    fy = y - y0f
    mask = size - 1  # sides are powers of two: & is the wrap (also for negative coordinates)
    x0 = x0f & mask
    y0 = y0f & mask
    x1 = (x0 + 1) & mask
    y1 = (y0 + 1) & mask
    r0 = base + y0 * size
    r1 = base + y1 * size
    top = flat[r0 + x0] * (1.0 - fx) + flat[r0 + x1] * fx
    bot = flat[r1 + x0] * (1.0 - fx) + flat[r1 + x1] * fx
    return top * (1.0 - fy) + bot * fy


@njit(cache=True, nogil=True, error_model="numpy")
def _sample_atlas(flat, offsets, sizes, n_levels, tpm, k, u_m, v_m, footprint_m, gain, out):
    """out[i] = gain[i] x albedo of texture k[i] at (u_m[i], v_m[i]) over footprint_m[i], where k[i] >= 0.

    Trilinear: the mip level is log2 of the footprint in level-0 texels (clamped to [0, top]);
    the two levels around it are blended linearly (one lookup where the second's weight is 0).
    """
    for i in range(len(k)):
        t = k[i]
        if t < 0:
            continue
        top = n_levels[t] - 1
        tp = tpm[t]
        texels = footprint_m[i] * tp
        lod = math.log2(texels) if texels > 1.0 else 0.0  # magnified: level 0 (and no log)
        if lod > top:
            lod = float(top)
        l0 = int(math.floor(lod))
        frac = lod - l0
        u = u_m[i] * tp
        v = v_m[i] * tp
        a = _bilinear_at(flat, offsets[t, l0], sizes[t, l0], l0, u, v)
        if frac != 0.0:
            l1 = min(l0 + 1, top)
            a = (1.0 - frac) * a + frac * _bilinear_at(flat, offsets[t, l1], sizes[t, l1], l1, u, v)
        out[i] = gain[i] * a


def sample_atlas(
    atlas: TextureAtlas,
    k: np.ndarray,
    u_m: np.ndarray,
    v_m: np.ndarray,
    footprint_m: np.ndarray,
    gain: np.ndarray,
    out: np.ndarray,
) -> None:
    """Fill out[i] (float32 [P]) with gain[i] x the trilinear albedo of texture k[i] (int64 [P]) where k[i] >= 0.

    u_m, v_m [P] surface coordinates in metres, footprint_m [P] metres per pixel, gain [P]: float64.
    """
    _sample_atlas(
        atlas.flat,
        atlas.offsets,
        atlas.sizes,
        atlas.n_levels,
        atlas.texels_per_metre,
        k,
        u_m,
        v_m,
        footprint_m,
        gain,
        out,
    )


def sample_trilinear(tex: MipTexture, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Albedo at surface coordinates (u_m, v_m) [P] in metres, filtered over footprint_m [P] (m/pixel). float32 [P].

    The compiled lookup the renderer uses (float64 arithmetic on float32 texels).
    """
    shape = np.shape(u_m)
    u, v, fp = (
        np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64), shape)).reshape(-1)
        for a in (u_m, v_m, footprint_m)
    )
    out = np.empty(len(u), np.float32)
    sample_atlas(make_atlas({"": tex}), np.zeros(len(u), np.int64), u, v, fp, np.ones(len(u)), out)
    return out.reshape(shape)
