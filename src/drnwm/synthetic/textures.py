"""Procedural, view-consistent textures: colour as a function of the surface point only.

Hand-written (no library offers seeded, vectorised, band-limited solid textures on numpy arrays):
- `ValueNoise`: 2-D lattice value noise from a seeded permutation table, summed over octaves (fBm).
- `shade_surfaces`: one material model for every surface (ground, walls, obstacles): low-frequency
  colour patches, a grid of bricks/tiles/stripes with mortar and per-cell colour, blob "spots" and
  multi-octave detail. Material parameters are gathered per pixel, so all surfaces are shaded in
  one vectorised pass.
- `shade_sky`: a vertical gradient plus clouds, a function of the ray direction only (at infinity).

The colour of a surface point never depends on the viewpoint except through anti-aliasing: octaves
finer than the pixel footprint fade out (a mip-map in spirit), which keeps 64 x 64 images free of
shimmering noise while 224 x 224 images keep the fine detail SIFT needs.
Texture maths runs in float32 (geometry stays float64 in the renderer).
"""

from __future__ import annotations

import colorsys

import numpy as np

F32 = np.float32


def _smooth(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    return _smooth(np.clip((x - lo) / (hi - lo), 0.0, 1.0))


class ValueNoise:
    """Seeded 2-D value noise. Lattice values in [0, 1); period `size` cells per axis."""

    def __init__(self, rng: np.random.Generator, size: int = 1024):
        self.mask = size - 1
        self.perm = rng.permutation(size).astype(np.int64)
        self.values = rng.random(size).astype(F32)

    def hash(self, ix: np.ndarray, iy: np.ndarray, salt: int = 0) -> np.ndarray:
        """Integer lattice coords (int64, any sign) -> uniform float32 in [0, 1)."""
        m = self.mask
        return self.values[self.perm[(self.perm[(ix + salt * 7919) & m] + iy) & m]]

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth noise in [0, 1) at float32 coords (same shape)."""
        xf, yf = np.floor(x), np.floor(y)
        ix, iy = xf.astype(np.int64), yf.astype(np.int64)
        fx, fy = _smooth(x - xf), _smooth(y - yf)
        m, p, v = self.mask, self.perm, self.values
        px0, px1 = p[ix & m], p[(ix + 1) & m]
        v00, v01 = v[p[(px0 + iy) & m]], v[p[(px0 + iy + 1) & m]]
        v10, v11 = v[p[(px1 + iy) & m]], v[p[(px1 + iy + 1) & m]]
        a = v00 + fx * (v10 - v00)
        b = v01 + fx * (v11 - v01)
        return a + fy * (b - a)

    def fbm(self, x: np.ndarray, y: np.ndarray, freq: float, octaves: int,
            footprint: np.ndarray | None = None, gain: float = 0.55) -> np.ndarray:
        """Fractal sum of `octaves` octaves starting at `freq` cycles/metre, normalised to ~[0, 1].

        footprint (same shape, metres per pixel) fades octaves with fewer than ~4 pixels per cycle
        to their mean (0.5), so distant or small renders do not alias.
        """
        total = np.zeros_like(x)
        norm = 0.0
        amp = 1.0
        c, s = np.cos(0.6), np.sin(0.6)  # rotate each octave: hides the lattice axes
        xr, yr = x, y
        for i in range(octaves):
            n = self.value(xr * F32(freq) + F32(13.7 * i), yr * F32(freq) + F32(5.3 * i)) - F32(0.5)
            if footprint is not None:
                n = n * np.clip(F32(2.0) - F32(4.0 * freq) * footprint, 0.0, 1.0)
            total += F32(amp) * n
            norm += amp
            amp *= gain
            freq *= 2.0
            xr, yr = F32(c) * xr - F32(s) * yr, F32(s) * xr + F32(c) * yr
        return F32(0.5) + total / F32(norm) * F32(1.6)


# Material table: one row per material, gathered per pixel. Colours are linear RGB in [0, 1].
MATERIAL_FIELDS = (
    "c0", "c1", "c2", "mortar",  # (3,) each: patch colours, accent colour, mortar/grout colour
    "cell_w", "cell_h", "row_shift", "mortar_w",  # grid: cell size (m), brick row shift (0 or 0.5), line width
    "patch_freq", "detail_freq", "detail_amp", "spot_size", "spot_density",
    "offset_s", "offset_t",  # decorrelate objects that share coordinates
)


def random_material(rng: np.random.Generator, kind: str) -> dict:
    """A material of a kind ('ground', 'wall', 'box', 'cylinder') with random palette and pattern."""

    def colour(sat_lo=0.25, sat_hi=0.75, val_lo=0.35, val_hi=0.9):
        return list(colorsys.hsv_to_rgb(rng.random(), rng.uniform(sat_lo, sat_hi), rng.uniform(val_lo, val_hi)))

    pattern = {
        "ground": ["tiles", "tiles", "stripes", "none"],
        "wall": ["bricks", "bricks", "tiles", "stripes"],
        "box": ["bricks", "tiles", "stripes", "checker"],
        "cylinder": ["stripes", "tiles", "bricks", "checker"],
    }[kind][rng.integers(4)]
    size = {"ground": (0.4, 1.0), "wall": (0.25, 0.6), "box": (0.15, 0.45), "cylinder": (0.1, 0.3)}[kind]
    cw = float(rng.uniform(*size))
    ch = {"bricks": cw * rng.uniform(0.3, 0.5), "tiles": cw * rng.uniform(0.7, 1.3),
          "stripes": 1e6, "checker": cw, "none": 1e6}[pattern]
    return {
        "c0": colour(), "c1": colour(), "c2": colour(0.5, 1.0, 0.6, 1.0),
        "mortar": colour(0.0, 0.2, 0.15, 0.85),
        "cell_w": cw if pattern != "none" else 1e6, "cell_h": float(ch),
        "row_shift": 0.5 if pattern == "bricks" else 0.0,
        "mortar_w": 0.0 if pattern in ("none", "checker") else float(rng.uniform(0.012, 0.03)),
        "patch_freq": float(rng.uniform(0.25, 0.7)), "detail_freq": float(rng.uniform(3.0, 6.0)),
        "detail_amp": float(rng.uniform(0.5, 0.8)), "spot_size": float(rng.uniform(0.15, 0.3)),
        "spot_density": float(rng.uniform(0.3, 0.5)),
        "offset_s": float(rng.uniform(0, 500)), "offset_t": float(rng.uniform(0, 500)),
        "checker": pattern == "checker",
    }


def material_table(materials: list[dict]) -> dict[str, np.ndarray]:
    """List of material dicts -> dict of float32 arrays with a leading material axis."""
    table = {k: np.asarray([m[k] for m in materials], dtype=F32) for k in MATERIAL_FIELDS}
    table["checker"] = np.asarray([bool(m.get("checker", False)) for m in materials])
    return table


def shade_surfaces(noise: ValueNoise, table: dict[str, np.ndarray], mat: np.ndarray, s: np.ndarray,
                   t: np.ndarray, footprint: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Colour of surface points.

    mat (P,) int material ids; s, t (P,) float32 surface coordinates in metres (e.g. x, y on the
    ground; along-wall position and height on walls); footprint (P,) metres per pixel; light (P,)
    shading factor (normal-dependent, view-independent) -> rgb (P, 3) float32 in [0, 1].
    """
    g = {k: v[mat] for k, v in table.items()}
    s = s + g["offset_s"]
    t = t + g["offset_t"]

    # Low-frequency colour patches between two palette colours.
    patch = _smoothstep(0.35, 0.65, noise.fbm(s * g["patch_freq"], t * g["patch_freq"], 1.0, 3))
    rgb = g["c0"] * (1 - patch[:, None]) + g["c1"] * patch[:, None]

    # Grid (bricks, tiles, stripes, checker): per-cell brightness and occasional accent cells.
    row = np.floor(t / g["cell_h"])
    shifted = s / g["cell_w"] + g["row_shift"] * np.mod(row, 2)
    col = np.floor(shifted)
    fu, fv = shifted - col, t / g["cell_h"] - row
    irow, icol = row.astype(np.int64), col.astype(np.int64)
    h1 = noise.hash(icol, irow, 1)
    h2 = noise.hash(icol, irow, 2)
    rgb = rgb * (F32(0.65) + F32(0.7) * h1)[:, None]
    accent = (h2 > 0.82)[:, None]
    rgb = np.where(accent, g["c2"] * (F32(0.7) + F32(0.3) * h1[:, None]), rgb)
    checker = g["checker"] & ((irow + icol) % 2 == 0)
    rgb = np.where(checker[:, None], rgb * F32(0.45), rgb)

    # Spots (blobs SIFT locks onto): one jittered disc per cell, present with probability
    # spot_density, at two scales; dark or accent-coloured.
    for scale, salt in ((1.0, 3), (0.4, 9)):
        ss = g["spot_size"] * F32(scale)
        sx, sy = s / ss + F32(0.37 * salt), t / ss + F32(0.71 * salt)
        ix, iy = np.floor(sx).astype(np.int64), np.floor(sy).astype(np.int64)
        jx, jy, hp = noise.hash(ix, iy, salt), noise.hash(ix, iy, salt + 1), noise.hash(ix, iy, salt + 2)
        d2 = (sx - ix - (F32(0.25) + F32(0.5) * jx)) ** 2 + (sy - iy - (F32(0.25) + F32(0.5) * jy)) ** 2
        radius = F32(0.12) + F32(0.12) * noise.hash(ix, iy, salt + 3)
        spot = (d2 < radius * radius) & (hp < g["spot_density"])
        spot_colour = np.where((hp < g["spot_density"] * 0.5)[:, None], F32(0.06), g["c2"])
        rgb = np.where(spot[:, None], spot_colour, rgb)

    # Speckles: thresholded noise makes irregular high-contrast flecks (corners and blobs at
    # scales of a few centimetres); faded out where the pixel footprint cannot resolve them.
    for freq, salt in ((9.0, 41.0), (21.0, 57.0)):
        f = g["detail_freq"] * F32(freq / 4.5)
        fleck = _smoothstep(0.6, 0.68, noise.value(s * f + F32(salt), t * f + F32(salt * 0.5)))
        fade = np.clip(F32(2.0) - F32(4.0) * f * footprint, 0.0, 1.0)
        rgb = rgb * (F32(1.0) - F32(0.6) * fleck * fade)[:, None]

    # Mortar lines.
    if np.any(g["mortar_w"] > 0):
        edge = np.minimum(np.minimum(fu, 1 - fu) * g["cell_w"], np.minimum(fv, 1 - fv) * g["cell_h"])
        mortar = (edge < g["mortar_w"])[:, None]
        rgb = np.where(mortar, g["mortar"], rgb)

    # Multi-octave detail, faded below the pixel footprint.
    df = g["detail_freq"]
    detail = np.zeros_like(s)
    norm = 0.0
    amp = 1.0
    freq = 1.0
    for i in range(5):
        f = df * F32(freq)
        weight = np.clip(F32(2.0) - F32(4.0) * f * footprint, 0.0, 1.0)
        sel = weight > 0
        n_sel = int(sel.sum())
        if n_sel == sel.size:
            n = noise.value(s * f + F32(3.1 * i + 31.0), t * f + F32(7.7 * i + 17.0)) - F32(0.5)
            detail += F32(amp) * n * weight
        elif n_sel:  # only the points where this octave is still resolved (saves most of the time)
            fs = f[sel]
            n = noise.value(s[sel] * fs + F32(3.1 * i + 31.0), t[sel] * fs + F32(7.7 * i + 17.0)) - F32(0.5)
            detail[sel] += F32(amp) * n * weight[sel]
        norm += amp
        amp *= 0.6
        freq *= 2.0
    detail = detail / F32(norm)
    rgb = rgb * (F32(1.0) + F32(2.2) * g["detail_amp"] * detail)[:, None]
    return np.clip(rgb * light[:, None], 0.0, 1.0)


def shade_sky(noise: ValueNoise, dirs: np.ndarray, horizon: np.ndarray, zenith: np.ndarray) -> np.ndarray:
    """dirs (P, 3) world ray directions (any length, z up) -> rgb (P, 3) float32: gradient + clouds."""
    d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    elev = np.clip(d[:, 2], 0.0, 1.0).astype(F32)
    rgb = horizon * (1 - elev[:, None]) + zenith * elev[:, None]
    # Clouds on a plane at height 1: coordinates d_xy / d_z (a function of direction only).
    dz = np.maximum(d[:, 2], 0.05)
    cx, cy = (d[:, 0] / dz).astype(F32), (d[:, 1] / dz).astype(F32)
    cloud = _smoothstep(0.45, 0.75, noise.fbm(cx * F32(0.8) + F32(101.0), cy * F32(0.8) + F32(37.0), 1.0, 5))
    cloud = cloud * _smoothstep(0.02, 0.15, elev)
    return (rgb * (1 - cloud[:, None]) + F32(0.95) * cloud[:, None]).astype(F32)
