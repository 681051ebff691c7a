"""Procedural surface textures for the simulator (NumPy reference of the kernel's texture code).

Every surface (quad) of a `World` carries a texture: a kind, an integer seed, a scale (metres per
pattern cell) and up to four parameters, plus two RGB colours `colour_a` (background / mortar /
grout) and `colour_b` (pattern). A texture maps quad coordinates (u, v) in metres to a value in
[0, 1]; the albedo is `colour_a + value * (colour_b - colour_a)` (RGB in [0, 1]). Nothing is stored
as an image: the ray-casting kernel (kernels/raycast.py) evaluates the same formulas per hit, and
this module is their NumPy reference (float32, bit-for-bit the same integer hash).

The patterns are chosen to be rich in corners and high-contrast edges so that a visual front end
(FAST / Shi-Tomasi + KLT) finds features: checkerboards, bricks with random shades, random disks,
random rectangles, tiles and thresholded value noise.

Anti-aliasing: a camera pixel covers a footprint on the surface (`footprint_m`, metres). Every edge
is a linear ramp `clamp(0.5 + d / w, 0, 1)` over a width w equal to the footprint in texture units,
and noise octaves finer than the footprint fade out, which approximates a box-filtered texture
(no aliasing shimmer that would create fake corners). `footprint_m = 0` gives sharp edges (LiDAR).

Kinds (the integer ids are shared with kernels/raycast.py; parity is tested):
- UNIFORM  value = params[0]
- CHECKER  cells of `scale` metres alternating 0/1
- BRICK    rows `scale` high, bricks `params[0]` x `scale` long (default 2), mortar `params[1]`
           (fraction of a row, default 0.08); each brick has its own random shade
- BLOBS    one random disk per cell (probability `params[0]`), random radius/shade
- RECTS    one random axis-aligned rectangle per cell (probability `params[0]`), random shade
- NOISE    three-octave value noise with contrast gain `params[0]` (default 3) -> patches
- TILES    square tiles of `scale` metres, grout width `params[0]` (fraction), random tile shades
- DOT      a single disk of radius `params[2]` metres centred at (params[0], params[1]) metres
           (marker for tests); scale unused
"""
from __future__ import annotations

import numpy as np

UNIFORM, CHECKER, BRICK, BLOBS, RECTS, NOISE, TILES, DOT = range(8)
KIND_NAMES = ("uniform", "checker", "brick", "blobs", "rects", "noise", "tiles", "dot")

_P_X = np.uint32(0x8DA6B343)
_P_Y = np.uint32(0xD8163841)
_P_S = np.uint32(0xCB1AB31F)
_P_K = np.uint32(0x165667B1)
_MIN_W = np.float32(1e-6)

# A small palette of material colours (RGB in [0, 1]); builders pick pairs from it.
PALETTE = {
    "plaster": (0.86, 0.84, 0.78), "charcoal": (0.12, 0.12, 0.14), "brick": (0.62, 0.27, 0.18),
    "mortar": (0.78, 0.76, 0.70), "concrete": (0.58, 0.58, 0.56), "asphalt": (0.22, 0.22, 0.24),
    "wood": (0.55, 0.38, 0.22), "navy": (0.12, 0.18, 0.42), "mustard": (0.86, 0.68, 0.18),
    "teal": (0.10, 0.50, 0.50), "red": (0.75, 0.14, 0.12), "green": (0.22, 0.55, 0.25),
    "white": (0.95, 0.95, 0.95), "black": (0.04, 0.04, 0.04), "sand": (0.80, 0.72, 0.55),
    "slate": (0.30, 0.34, 0.40), "grass": (0.28, 0.45, 0.18), "cream": (0.93, 0.89, 0.76),
}


def _u32(x) -> np.ndarray:
    return np.asarray(x).astype(np.int64).astype(np.uint32)


def mix32(h: np.ndarray) -> np.ndarray:
    """lowbias32 integer finaliser on uint32 (wrap-around arithmetic, same as the kernel)."""
    h = np.array(h, dtype=np.uint32, copy=True)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h


def hash_u32(ix, iy, seed, k) -> np.ndarray:
    """Hash of two cell indices, a seed and a stream index k -> uint32."""
    h = (_u32(ix) * _P_X) ^ (_u32(iy) * _P_Y) ^ (_u32(seed) * _P_S) ^ (_u32(k) * _P_K)
    return mix32(h)


def hash01(ix, iy, seed, k) -> np.ndarray:
    """Hash -> float32 uniform in [0, 1) with 24 significant bits."""
    return (hash_u32(ix, iy, seed, k) >> np.uint32(8)).astype(np.float32) / np.float32(16777216.0)


def _edge(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Anti-aliased step: 0 outside, 1 inside, linear ramp of width w across d = 0."""
    return np.clip(np.float32(0.5) + d / w, np.float32(0.0), np.float32(1.0)).astype(np.float32)


def _cell(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fl = np.floor(x).astype(np.float32)
    return fl.astype(np.int32), (x - fl).astype(np.float32)


def _checker(x, y, w):
    ix, fx = _cell(x)
    iy, fy = _cell(y)
    dx = np.float32(0.5) - np.abs(fx - np.float32(0.5))
    dy = np.float32(0.5) - np.abs(fy - np.float32(0.5))
    ax = np.minimum(np.float32(2.0) * dx / w, np.float32(1.0))
    ay = np.minimum(np.float32(2.0) * dy / w, np.float32(1.0))
    sx = np.float32(1.0) - np.float32(2.0) * (ix & 1).astype(np.float32)
    sy = np.float32(1.0) - np.float32(2.0) * (iy & 1).astype(np.float32)
    return np.float32(0.5) + np.float32(0.5) * (sx * ax) * (sy * ay)


def _brick(x, y, w, seed, p0, p1):
    aspect = np.where(p0 > 0, p0, np.float32(2.0)).astype(np.float32)
    mortar = np.where(p1 > 0, p1, np.float32(0.08)).astype(np.float32)
    row, fy = _cell(y)
    xo = (x + np.float32(0.5) * aspect * (row & 1).astype(np.float32)) / aspect
    col, fxx = _cell(xo)
    dxm = (np.float32(0.5) - np.abs(fxx - np.float32(0.5))) * aspect
    dym = np.float32(0.5) - np.abs(fy - np.float32(0.5))
    d = np.minimum(dxm, dym) - np.float32(0.5) * mortar
    shade = np.float32(0.55) + np.float32(0.45) * hash01(col, row, seed, 0)
    return _edge(d, w) * shade


def _blobs(x, y, w, seed, p0):
    prob = np.where(p0 > 0, p0, np.float32(0.75)).astype(np.float32)
    ix, fx = _cell(x)
    iy, fy = _cell(y)
    r = np.float32(0.15) + np.float32(0.2) * hash01(ix, iy, seed, 0)
    span = np.float32(1.0) - np.float32(2.0) * r
    cx = r + span * hash01(ix, iy, seed, 1)
    cy = r + span * hash01(ix, iy, seed, 2)
    present = (hash01(ix, iy, seed, 3) < prob).astype(np.float32)
    shade = np.float32(0.4) + np.float32(0.6) * hash01(ix, iy, seed, 4)
    dist = np.sqrt((fx - cx) * (fx - cx) + (fy - cy) * (fy - cy))
    return present * _edge(r - dist, w) * shade


def _rects(x, y, w, seed, p0):
    prob = np.where(p0 > 0, p0, np.float32(0.85)).astype(np.float32)
    ix, fx = _cell(x)
    iy, fy = _cell(y)
    x0 = np.float32(0.06) + np.float32(0.4) * hash01(ix, iy, seed, 0)
    x1 = x0 + np.float32(0.15) + (np.float32(0.79) - x0) * hash01(ix, iy, seed, 1)
    y0 = np.float32(0.06) + np.float32(0.4) * hash01(ix, iy, seed, 2)
    y1 = y0 + np.float32(0.15) + (np.float32(0.79) - y0) * hash01(ix, iy, seed, 3)
    present = (hash01(ix, iy, seed, 4) < prob).astype(np.float32)
    shade = np.float32(0.35) + np.float32(0.65) * hash01(ix, iy, seed, 5)
    d = np.minimum(np.minimum(fx - x0, x1 - fx), np.minimum(fy - y0, y1 - fy))
    return present * _edge(d, w) * shade


def _value_noise(x, y, seed, k):
    ix, fx = _cell(x)
    iy, fy = _cell(y)
    sx = fx * fx * (np.float32(3.0) - np.float32(2.0) * fx)
    sy = fy * fy * (np.float32(3.0) - np.float32(2.0) * fy)
    n00 = hash01(ix, iy, seed, k)
    n10 = hash01(ix + 1, iy, seed, k)
    n01 = hash01(ix, iy + 1, seed, k)
    n11 = hash01(ix + 1, iy + 1, seed, k)
    a = n00 + (n10 - n00) * sx
    b = n01 + (n11 - n01) * sx
    return a + (b - a) * sy


def _noise(x, y, w, seed, p0):
    gain = np.where(p0 > 0, p0, np.float32(3.0)).astype(np.float32)
    acc = np.zeros_like(x, dtype=np.float32)
    freq, amp = np.float32(1.0), (np.float32(0.5), np.float32(0.3), np.float32(0.2))
    for k in range(3):
        att = np.clip(np.float32(1.0) - w * freq, np.float32(0.0), np.float32(1.0))
        acc = acc + amp[k] * att * (_value_noise(x * freq, y * freq, seed, k) - np.float32(0.5))
        freq = freq * np.float32(2.0)
    return np.clip(np.float32(0.5) + gain * acc, np.float32(0.0), np.float32(1.0))


def _tiles(x, y, w, seed, p0):
    grout = np.where(p0 > 0, p0, np.float32(0.05)).astype(np.float32)
    ix, fx = _cell(x)
    iy, fy = _cell(y)
    dx = np.float32(0.5) - np.abs(fx - np.float32(0.5))
    dy = np.float32(0.5) - np.abs(fy - np.float32(0.5))
    d = np.minimum(dx, dy) - np.float32(0.5) * grout
    shade = np.float32(0.45) + np.float32(0.55) * hash01(ix, iy, seed, 0)
    return _edge(d, w) * shade


def texture_value(kind, seed, u_m, v_m, scale_m, params, footprint_m) -> np.ndarray:
    """Pattern value in [0, 1] (float32) at quad coordinates (u_m, v_m) metres.

    All arguments broadcast per sample: kind (int), seed (int), scale_m (float), params (..., 4),
    footprint_m (float, metres covered by one camera pixel; 0 = sharp).
    """
    kind = np.asarray(kind, np.int32).reshape(-1)
    n = kind.shape[0]
    seed = np.broadcast_to(np.asarray(seed, np.int32), (n,))
    u = np.broadcast_to(np.asarray(u_m, np.float32), (n,))
    v = np.broadcast_to(np.asarray(v_m, np.float32), (n,))
    scale = np.broadcast_to(np.asarray(scale_m, np.float32), (n,))
    prm = np.broadcast_to(np.asarray(params, np.float32), (n, 4))
    fw = np.broadcast_to(np.asarray(footprint_m, np.float32), (n,))
    out = np.zeros(n, np.float32)
    for kd in np.unique(kind):
        m = kind == kd
        out[m] = _value_of_kind(int(kd), seed[m], u[m], v[m], scale[m], prm[m], fw[m])
    return out


def _value_of_kind(kd, seed, u, v, scale, prm, fw):
    safe = np.maximum(scale, np.float32(1e-6))
    x, y = (u / safe).astype(np.float32), (v / safe).astype(np.float32)
    w = np.maximum(fw / safe, _MIN_W).astype(np.float32)
    if kd == CHECKER:
        return _checker(x, y, w)
    if kd == BRICK:
        return _brick(x, y, w, seed, prm[:, 0], prm[:, 1])
    if kd == BLOBS:
        return _blobs(x, y, w, seed, prm[:, 0])
    if kd == RECTS:
        return _rects(x, y, w, seed, prm[:, 0])
    if kd == NOISE:
        return _noise(x, y, w, seed, prm[:, 0])
    if kd == TILES:
        return _tiles(x, y, w, seed, prm[:, 0])
    if kd == DOT:
        du, dv = u - prm[:, 0], v - prm[:, 1]
        d = prm[:, 2] - np.sqrt(du * du + dv * dv)
        return _edge(d.astype(np.float32), np.maximum(fw, _MIN_W))
    return prm[:, 0].astype(np.float32)  # UNIFORM (and unknown kinds)


def albedo_rgb(value: np.ndarray, colour_a: np.ndarray, colour_b: np.ndarray) -> np.ndarray:
    """RGB albedo (N, 3) float32 from pattern values and the two texture colours."""
    val = np.asarray(value, np.float32)[:, None]
    a = np.asarray(colour_a, np.float32)
    b = np.asarray(colour_b, np.float32)
    return (a + val * (b - a)).astype(np.float32)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma of RGB values (float32), the mono intensity of a surface."""
    rgb = np.asarray(rgb, np.float32)
    return (np.float32(0.299) * rgb[..., 0] + np.float32(0.587) * rgb[..., 1]
            + np.float32(0.114) * rgb[..., 2]).astype(np.float32)
