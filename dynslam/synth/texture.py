"""Procedural surface texture for the synthetic room: a colour for every surface point.

The colour is a pure function of the point in the object's own frame, so a surface looks the
same from every view (brightness constancy holds up to the sensor model) and a moving object's
texture moves with it. The ingredients are chosen for the two trackers that read the images:
- multi-octave value noise ("fBm", Perlin, SIGGRAPH 1985 / Ebert et al., *Texturing and
  Modeling*, ch. 2) gives smooth gradients at every scale for photometric (direct) tracking;
- thresholded noise patches and rectangular "posters" give sharp corners for ORB/FAST;
- floor tiles with a per-tile colour give straight edges, like real floors.
Octaves finer than about two pixels at the current viewing distance are faded out (frequency
clamping, the procedural analogue of mip-mapping) so distant surfaces do not shimmer.

``repeated=True`` makes the texture periodic (period ``REPEAT_PERIOD`` metres) and identical on
every object: a scene built to make place recognition find false loops.
"""

from __future__ import annotations

import numpy as np

REPEAT_PERIOD = 1.0  # metres; all lattice frequencies below are multiples of 1/REPEAT_PERIOD

_M1 = np.uint32(0x85EBCA6B)
_M2 = np.uint32(0xC2B2AE35)
_P1 = np.uint32(0x27D4EB2D)
_P2 = np.uint32(0x165667B1)


def _mix(h: np.ndarray) -> np.ndarray:
    """murmur3's 32-bit finaliser (avalanche): every input bit affects every output bit."""
    h ^= h >> np.uint32(16)
    h *= _M1
    h ^= h >> np.uint32(13)
    h *= _M2
    h ^= h >> np.uint32(16)
    return h


def _u32(a) -> np.ndarray:
    """Integer array (any sign) -> uint32 bits (two's complement wrap-around)."""
    a = np.asarray(a)
    if a.dtype == np.uint32:
        return a
    return a.astype(np.int64).astype(np.uint32) if a.dtype != np.int32 else a.view(np.uint32)


def hash_u32(ix, iy, seed) -> np.ndarray:
    """Integer lattice hash -> uint32 (linear mix of the coordinates, then murmur3's finaliser)."""
    with np.errstate(over="ignore"):
        h = (_u32(ix) * _P1) ^ (_u32(iy) * _P2) ^ (_u32(seed) * _M1)
        return _mix(h)


def hash_unit(ix, iy, seed) -> np.ndarray:
    """Lattice hash -> float32 in [0, 1)."""
    return (hash_u32(ix, iy, seed) >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


_INV24 = np.float32(1.0 / (1 << 24))


def value_noise(x: np.ndarray, y: np.ndarray, seed, period: int = 0) -> np.ndarray:
    """2-D value noise in [0, 1] at lattice coordinates (x, y), quintic interpolation.

    period > 0 wraps the lattice (the noise repeats every ``period`` lattice cells).
    """
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    fx = np.floor(x)
    fy = np.floor(y)
    tx = x - fx
    ty = y - fy
    ix = fx.astype(np.int32)
    iy = fy.astype(np.int32)
    if period > 0:
        ix1, iy1 = (ix + 1) % period, (iy + 1) % period
        ix, iy = ix % period, iy % period
    else:
        ix1, iy1 = ix + 1, iy + 1
    with np.errstate(over="ignore"):
        # Each corner's hash shares the coordinate products: hx(ix) ^ hy(iy) ^ hs.
        hs = _u32(seed) * _M1
        hx0, hx1 = ix.view(np.uint32) * _P1, ix1.view(np.uint32) * _P1
        hy0, hy1 = (iy.view(np.uint32) * _P2) ^ hs, (iy1.view(np.uint32) * _P2) ^ hs
        a = (_mix(hx0 ^ hy0) >> np.uint32(8)).astype(np.float32) * _INV24
        b = (_mix(hx1 ^ hy0) >> np.uint32(8)).astype(np.float32) * _INV24
        c = (_mix(hx0 ^ hy1) >> np.uint32(8)).astype(np.float32) * _INV24
        d = (_mix(hx1 ^ hy1) >> np.uint32(8)).astype(np.float32) * _INV24
    # Quintic fade 6t^5 - 15t^4 + 10t^3 (Perlin 2002): C2-continuous, no grid creases.
    sx = tx * tx * tx * (tx * (tx * 6 - 15) + 10)
    sy = ty * ty * ty * (ty * (ty * 6 - 15) + 10)
    top = a + (b - a) * sx
    bottom = c + (d - c) * sx
    return top + (bottom - top) * sy


def _band_weight(freq: float, footprint: np.ndarray) -> np.ndarray:
    """1 while a period spans >= 4 pixels, 0 at <= 2 pixels (linear in between)."""
    return np.clip(2.0 - 4.0 * freq * footprint, 0.0, 1.0).astype(np.float32)


def fbm(u: np.ndarray, v: np.ndarray, seed, freqs, footprint: np.ndarray, repeated: bool,
        decay: float = 0.9) -> np.ndarray:
    """Sum of value-noise octaves at the given frequencies (cycles/m), octave k weighted
    (1 + k)^-decay, in [0, 1].

    Faded octaves are replaced by their mean (0.5) so the average brightness does not change
    with distance.
    """
    total = np.zeros(u.shape, np.float32)
    weight_sum = 0.0
    for k, f in enumerate(freqs):
        amp = 1.0 / (1.0 + k) ** decay
        period = int(round(f * REPEAT_PERIOD)) if repeated else 0
        # Each octave is offset (by a non-lattice amount) so octave lattices do not line up.
        n = value_noise(u * f + 0.37 * k, v * f + 0.71 * k, np.uint32(seed) + np.uint32(101 * k), period)
        w = _band_weight(f, footprint)
        total += amp * (w * n + (1.0 - w) * 0.5)
        weight_sum += amp
    return total / np.float32(weight_sum)


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV (all in [0, 1]) -> (N, 3) float32 RGB in [0, 1].

    f(n) = v - v s max(0, min(k, 4 - k, 1)), k = (n + 6 h) mod 6, for n = 5, 3, 1 (R, G, B).
    """
    h6 = (h % np.float32(1.0)) * np.float32(6.0)
    out = np.empty(h.shape + (3,), np.float32)
    vs = v * s
    for c, n in enumerate((5.0, 3.0, 1.0)):
        k = (h6 + np.float32(n)) % np.float32(6.0)
        out[:, c] = v - vs * np.clip(np.minimum(k, np.float32(4.0) - k), 0.0, 1.0)
    return out


def surface_rgb(points: np.ndarray, normals: np.ndarray, seeds: np.ndarray, kinds: np.ndarray,
                footprint: np.ndarray, repeated: bool = False) -> np.ndarray:
    """Albedo (N, 3) float32 in [0, 1] of surface points given in their object's frame.

    points, normals: (N, 3) in the object frame (normals need not be unit).
    seeds: (N,) uint32 per-object texture seed. kinds: (N,) int, 0 = plain surface, 1 = floor
        (tiles), 2 = wall (posters). footprint: (N,) metres covered by one pixel at that point.
    """
    n = points.shape[0]
    if n == 0:
        return np.zeros((0, 3), np.float32)
    axis = np.argmax(np.abs(normals), axis=1)
    sign = (np.take_along_axis(normals, axis[:, None], 1)[:, 0] > 0).astype(np.uint32)
    # Planar coordinates: the two coordinates across the dominant normal axis.
    pts = points.astype(np.float32)
    u = np.where(axis == 0, pts[:, 1], pts[:, 0])
    v = np.where(axis == 2, pts[:, 1], pts[:, 2])
    if repeated:
        face_seed = np.full(n, 7, np.uint32)
    else:
        # Every face of every object gets its own texture (no two faces alike).
        with np.errstate(over="ignore"):
            face_seed = seeds.astype(np.uint32) * np.uint32(2654435761) + axis.astype(np.uint32) * np.uint32(97) \
                + sign * np.uint32(31)
    fp = footprint.astype(np.float32)

    # Base colour of the face: hue / saturation / value from the face seed, drifting slowly
    # over the surface (low-frequency noise) so large surfaces are not uniform.
    h0 = hash_unit(face_seed, np.zeros(n, np.uint32), 11)
    s0 = 0.25 + 0.45 * hash_unit(face_seed, np.ones(n, np.uint32), 12)
    fd = 1.0 / REPEAT_PERIOD if repeated else 0.5
    drift = value_noise(u * fd, v * fd, face_seed + np.uint32(5), 1 if repeated else 0)
    hue = h0 + 0.12 * (drift - 0.5)

    # Luminance: fBm from 1 cycle per 0.5 m down to 1.6 cm (octaves faded by pixel footprint),
    # amplitudes falling slowly (~f^-0.5) so fine detail keeps contrast at close range.
    lum = fbm(u, v, face_seed + np.uint32(17), (2.0, 4.0, 8.0, 16.0, 32.0, 64.0), fp, repeated, decay=0.5)
    lum = 0.5 + 1.6 * (lum - 0.5)
    # Sharp-edged patches (thresholded noise) at two scales: corners for ORB/FAST, in a second
    # colour (large patches, ~30 cm) and darker or lighter spots (small, ~6 cm).
    pf = 3.0
    patch = value_noise(u * pf + 0.5, v * pf + 0.5, face_seed + np.uint32(29), int(pf * REPEAT_PERIOD) if repeated else 0)
    in_patch = patch > 0.64
    sf = 16.0
    spot = value_noise(u * sf + 0.25, v * sf + 0.75, face_seed + np.uint32(37), int(sf * REPEAT_PERIOD) if repeated else 0)
    spot_w = _band_weight(sf, fp)
    dark_spot = (spot > 0.72) & (spot_w > 0.5)
    light_spot = (spot < 0.26) & (spot_w > 0.5)
    h1 = h0 + 0.33 + 0.3 * hash_unit(face_seed, np.full(n, 2, np.uint32), 13)
    hue = np.where(in_patch, h1, hue)
    val = np.clip(lum * np.where(in_patch, 0.6, 1.0) * np.where(dark_spot, 0.45, 1.0) + np.where(light_spot, 0.3, 0.0),
                  0.03, 1.0)
    sat = np.where(in_patch, np.minimum(s0 + 0.25, 0.9), s0)

    # Floor tiles (0.5 m): per-tile brightness and hue shift, grout lines 1.2 cm wide.
    floor = kinds == 1
    if np.any(floor):
        tile = 0.5
        tu, tv = np.floor(u / tile), np.floor(v / tile)
        tper = int(REPEAT_PERIOD / tile) if repeated else 0
        tix, tiy = tu.astype(np.int64), tv.astype(np.int64)
        if tper:
            tix, tiy = tix % tper, tiy % tper
        r = hash_unit(tix, tiy, face_seed + np.uint32(41))
        du = np.minimum(u - tu * tile, (tu + 1) * tile - u)
        dv = np.minimum(v - tv * tile, (tv + 1) * tile - v)
        grout = (np.minimum(du, dv) < 0.006) & (fp < 0.006)
        val = np.where(floor, val * (0.75 + 0.5 * r), val)
        hue = np.where(floor, hue + 0.06 * (r - 0.5), hue)
        val = np.where(floor & grout, 0.12, val)

    # Posters on walls: in each 1 m cell, with probability 0.45, a rectangle with its own colour
    # and a stripe or checker pattern. Their corners are strong, well-spread ORB features.
    wall = kinds == 2
    if np.any(wall):
        cell = 1.0
        cu, cv = np.floor(u / cell), np.floor(v / cell)
        cper = int(REPEAT_PERIOD / cell) if repeated else 0
        cix, ciy = cu.astype(np.int64), cv.astype(np.int64)
        if cper:
            cix, ciy = cix % cper, ciy % cper
        hs = face_seed + np.uint32(53)
        present = hash_unit(cix, ciy, hs) < 0.45
        x0 = 0.05 + 0.35 * hash_unit(cix, ciy, hs + np.uint32(1))
        y0 = 0.05 + 0.35 * hash_unit(cix, ciy, hs + np.uint32(2))
        x1 = x0 + 0.25 + 0.3 * hash_unit(cix, ciy, hs + np.uint32(3))
        y1 = y0 + 0.25 + 0.3 * hash_unit(cix, ciy, hs + np.uint32(4))
        lu, lv = u - cu * cell, v - cv * cell
        inside = wall & present & (lu > x0) & (lu < x1) & (lv > y0) & (lv < y1)
        style = hash_unit(cix, ciy, hs + np.uint32(5))
        freq = 6.0 + np.floor(10.0 * hash_unit(cix, ciy, hs + np.uint32(6)))
        stripes = np.floor(lu * freq) % 2
        checker = (np.floor(lu * freq) + np.floor(lv * freq)) % 2
        pattern = np.where(style < 0.5, stripes, checker)
        # Pattern edges finer than ~2 pixels are averaged out instead of aliasing.
        pattern = np.where(fp * freq > 0.25, 0.5, pattern)
        pv = 0.25 + 0.7 * pattern * (0.6 + 0.4 * hash_unit(cix, ciy, hs + np.uint32(7)))
        ph = hash_unit(cix, ciy, hs + np.uint32(8))
        val = np.where(inside, pv * (0.8 + 0.4 * lum), val)
        hue = np.where(inside, ph, hue)
        sat = np.where(inside, 0.6, sat)
    return _hsv_to_rgb(hue.astype(np.float32), np.clip(sat, 0, 1).astype(np.float32),
                       np.clip(val, 0, 1).astype(np.float32))
