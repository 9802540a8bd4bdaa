"""Procedural, tileable textures with mip pyramids and trilinear lookup.

Each material is a tileable grayscale albedo image (float32 in [0, 1], side a power of two)
made from seeded band-limited noise and patterns (plaster, floor tiles, wood, posters, bricks
with windows, asphalt with lane marks, car paint). Lookups are trilinear over a mip pyramid
whose level follows the pixel footprint on the surface, so distant and grazing surfaces are
filtered instead of aliased. Coordinates are in texels; textures repeat (wrap addressing).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

TEXTURE_SIZE = 512


def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Tileable smooth value noise: a random [cells, cells] grid upsampled cubically with wrap."""
    grid = rng.random((cells, cells)).astype(np.float32)
    pad = np.pad(grid, 2, mode="wrap")
    scale = size / cells
    big = cv2.resize(pad, (int(round(pad.shape[1] * scale)), int(round(pad.shape[0] * scale))),
                     interpolation=cv2.INTER_CUBIC)
    o = int(round(2 * scale))
    return big[o:o + size, o:o + size]


def fractal_noise(rng: np.random.Generator, size: int = TEXTURE_SIZE, base_cells: int = 4,
                  octaves: int = 6, persistence: float = 0.55) -> np.ndarray:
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
    x = x / 2 + 0.5 * (y.astype(int) % 2)          # bricks twice as long as high, staggered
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


def make_material_textures(rng: np.random.Generator, names: tuple[str, ...],
                           size: int = TEXTURE_SIZE) -> dict[str, MipTexture]:
    """One seeded texture per material name."""
    out = {}
    for name in names:
        gen, metres = MATERIALS[name]
        out[name] = build_mip(gen(rng, size).astype(np.float32), metres)
    return out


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
