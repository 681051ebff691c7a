"""Host side of the camera's tiled ray casting (NumPy): tile order, tile cones, per-frame quads.

The camera kernel (kernels/raycast.py, section "Camera") visits a ray table in tiles of
`TILE_RAYS` rays, `SUPER_TILES` tiles to a super-tile. For an image the tiles are 16 x 16 pixel
blocks and the super-tiles 4 x 4 tiles (64 x 64 pixels); any other ray table is cut into
consecutive chunks. Padding slots (partial tiles at the image border, empty tiles of a partial
super-tile) hold ray index -1 and are skipped.

Each (super-)tile gets a cone that contains all of its unit rays: the axis is their normalised
mean, the half-angle the largest angle to the axis plus `CONE_MARGIN_RAD` (which absorbs rounding
in the f32 table, the rotation to G and the normalisation in the kernel). Cones wider than
`MAX_CONE_DEG` (the sphere-cone test needs < 90 deg) are flagged "wide": such tiles use the grid
walk, such super-tiles keep every quad.

Per frame, `frame_quads` packs, for camera centre o, the quads sorted by their exact distance
from o (a lower bound of any hit distance) with the constants of the per-pixel rectangle test.
Column layout: kernels/raycast.py QS_* (normal, axis_u, axis_v, size_u, size_v,
n . (corner - o), (o - corner) . u, (o - corner) . v, distance bound, quad id, bounding sphere).

`cull_reference` is the NumPy reference of the two culling kernels (parity-tested); the tiled
render itself is checked against the grid walk and the brute-force `raycast.render_reference`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TILE_SHIFT = 8  # must equal kernels/raycast.TILE_SHIFT (checked by RayCaster)
SUPER_SHIFT = 4  # must equal kernels/raycast.SUPER_SHIFT
TILE_RAYS = 1 << TILE_SHIFT
SUPER_TILES = 1 << SUPER_SHIFT
TILE_SIDE_PX = 16  # image tiles are TILE_SIDE_PX x TILE_SIDE_PX (TILE_SIDE_PX^2 = TILE_RAYS)
SUPER_SIDE = 4  # super-tiles are SUPER_SIDE x SUPER_SIDE tiles (SUPER_SIDE^2 = SUPER_TILES)
CONE_MARGIN_RAD = 1e-5
MAX_CONE_DEG = 80.0
SPHERE_PAD_M = 1e-6  # > the kernel's 1e-7 m edge tolerance
CONE_COLS = 7  # axis xyz, cos, sin, 1/sin of the half-angle, wide flag (1.0) / empty (-1.0)
QS_COLS = 20


@dataclass(frozen=True)
class Tiling:
    """order (S * SUPER_TILES * TILE_RAYS,) i32 ray indices in tile order (-1 = padding);
    cones (S * SUPER_TILES, 7) and super_cones (S, 7) f64 in C."""

    order: np.ndarray
    cones: np.ndarray
    super_cones: np.ndarray

    @property
    def num_tiles(self) -> int:
        return int(self.cones.shape[0])


def tile_order(num_rays: int, image_size: tuple | None = None) -> np.ndarray:
    """Ray indices in tile order, padded with -1 to whole super-tiles.

    image_size = (width, height): rays are row-major pixels; tiles are 16 x 16 blocks, grouped
    4 x 4 into super-tiles (super-tiles in raster order, tiles and pixels in raster order inside).
    """
    if image_size is None or int(image_size[0]) * int(image_size[1]) != num_rays:
        per_super = SUPER_TILES * TILE_RAYS
        n_super = max(1, -(-num_rays // per_super))
        order = np.full(n_super * per_super, -1, np.int32)
        order[:num_rays] = np.arange(num_rays, dtype=np.int32)
        return order
    w, h = int(image_size[0]), int(image_size[1])
    side = TILE_SIDE_PX * SUPER_SIDE
    sx, sy = -(-w // side), -(-h // side)
    # slot coordinates: super (sy, sx), tile inside (ty, tx), pixel inside (py, px)
    s_y, s_x, t_y, t_x, p_y, p_x = np.meshgrid(np.arange(sy), np.arange(sx), np.arange(SUPER_SIDE),
                                               np.arange(SUPER_SIDE), np.arange(TILE_SIDE_PX),
                                               np.arange(TILE_SIDE_PX), indexing="ij")
    u = (s_x * SUPER_SIDE + t_x) * TILE_SIDE_PX + p_x
    v = (s_y * SUPER_SIDE + t_y) * TILE_SIDE_PX + p_y
    inside = (u < w) & (v < h)
    return np.where(inside, v * w + u, -1).astype(np.int32).reshape(-1)


def _cones(rays: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Cones (G, 7) of groups (G, K) of ray indices (-1 = none) into unit rays (P, 3) f64."""
    valid = groups >= 0
    r = np.where(valid[..., None], rays[np.maximum(groups, 0)], 0.0)
    axis = r.sum(axis=1)
    norm = np.linalg.norm(axis, axis=1)
    empty = ~valid.any(axis=1)
    axis = axis / np.where(norm > 0, norm, 1.0)[:, None]
    cos_min = np.where(valid, np.einsum("gkc,gc->gk", r, axis), 1.0).min(axis=1)
    theta = np.arccos(np.clip(cos_min, -1.0, 1.0)) + CONE_MARGIN_RAD
    wide = (theta >= np.deg2rad(MAX_CONE_DEG)) | (norm <= 1e-9 * np.maximum(valid.sum(axis=1), 1))
    theta = np.minimum(theta, np.deg2rad(MAX_CONE_DEG))
    out = np.column_stack([axis, np.cos(theta), np.sin(theta), 1.0 / np.sin(theta),
                           np.where(wide & ~empty, 1.0, 0.0)])
    out[empty, :3], out[empty, 6] = (0.0, 0.0, 1.0), -1.0
    return np.ascontiguousarray(out, np.float64)


def build_tiling(rays_f32: np.ndarray, image_size: tuple | None = None) -> Tiling:
    """Tile order and cones of a ray table (the f32 rays the kernel reads)."""
    r = np.asarray(rays_f32, np.float32).reshape(-1, 3).astype(np.float64)
    n = np.linalg.norm(r, axis=1, keepdims=True)
    r = r / np.where(n > 0, n, 1.0)
    order = tile_order(r.shape[0], image_size)
    cones = _cones(r, order.reshape(-1, TILE_RAYS))
    super_cones = _cones(r, order.reshape(-1, SUPER_TILES * TILE_RAYS))
    return Tiling(order, cones, super_cones)


@dataclass(frozen=True)
class QuadTable:
    """Frame-independent columns of the per-frame quad table of a world."""

    static: np.ndarray  # (Q, QS_COLS) f64 with the per-frame columns left zero
    corner: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    size: np.ndarray


def quad_table(world) -> QuadTable:
    """Bounding spheres and the fixed columns of `frame_quads` for a World."""
    size = np.asarray(world.size, np.float64)
    centre = world.corner + 0.5 * size[:, :1] * world.axis_u + 0.5 * size[:, 1:] * world.axis_v
    radius = 0.5 * np.linalg.norm(size, axis=1) * (1.0 + 1e-9) + SPHERE_PAD_M
    static = np.zeros((world.num_surfaces, QS_COLS), np.float64)
    static[:, 0:3], static[:, 3:6], static[:, 6:9] = world.normal, world.axis_u, world.axis_v
    static[:, 9:11] = size
    static[:, 15] = np.arange(world.num_surfaces)
    static[:, 16:19], static[:, 19] = centre, radius
    return QuadTable(static, np.asarray(world.corner, np.float64), np.asarray(world.axis_u, np.float64),
                     np.asarray(world.axis_v, np.float64), np.asarray(world.normal, np.float64), size)


def frame_quads(table: QuadTable, origin) -> np.ndarray:
    """The (Q, QS_COLS) f64 quad table for camera centre `origin` (m), rows sorted by distance."""
    o = np.asarray(origin, np.float64).reshape(3)
    rel = o - table.corner
    a0 = np.einsum("qk,qk->q", rel, table.axis_u)
    b0 = np.einsum("qk,qk->q", rel, table.axis_v)
    h = np.einsum("qk,qk->q", rel, table.normal)
    ea = a0 - np.clip(a0, 0.0, table.size[:, 0])
    eb = b0 - np.clip(b0, 0.0, table.size[:, 1])
    lb = np.maximum(np.sqrt(ea * ea + eb * eb + h * h) * (1.0 - 1e-9) - SPHERE_PAD_M, 0.0)
    qs = table.static.copy()
    qs[:, 11], qs[:, 12], qs[:, 13], qs[:, 14] = -h, a0, b0, lb
    return np.ascontiguousarray(qs[np.argsort(lb, kind="stable")])


# --------------------------------------------------------------------------------------------
# NumPy reference of the culling kernels (kernels/raycast.cull_super and cull_tiles)
# --------------------------------------------------------------------------------------------

def _sphere_meets_cone(qs: np.ndarray, o, a, cos_t, sin_t, inv_sin) -> np.ndarray:
    dd = qs[:, 16:19] - o
    r = qs[:, 19]
    dist = np.linalg.norm(dd, axis=1)
    dm = dd + (r * inv_sin)[:, None] * a
    inside = (dm @ a) >= np.linalg.norm(dm, axis=1) * cos_t
    behind = -(dd @ a) >= dist * sin_t
    return (dist <= r) | (inside & ~behind)


def _f32(x: float) -> float:
    """A float literal as the Taichi kernel sees it (literals are f32 there)."""
    return float(np.float32(x))


def _tile_bound(qs: np.ndarray, a, cos_t, sin_t) -> np.ndarray:
    s_pl = qs[:, 11]
    nrm = np.where((s_pl < 0)[:, None], -qs[:, 0:3], qs[:, 0:3])
    h = np.abs(s_pl)
    cphi = np.clip(nrm @ a, -1.0, 1.0)
    sphi = np.sqrt(np.maximum(1.0 - cphi * cphi, 0.0))
    cmax = np.where(cphi < cos_t, cphi * cos_t + sphi * sin_t, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        b = h / cmax
        bound = np.maximum(qs[:, 14], b - b * 2.0 ** -30 - _f32(1e-6))
    key = np.where(cmax <= _f32(1e-12), -1.0, bound)
    return np.where(h > _f32(1e-6), key, qs[:, 14])


def cull_reference(qs: np.ndarray, tiling: Tiling, pose: np.ndarray, max_range_m: float, tile_cap: int,
                   super_cap: int) -> tuple[list, np.ndarray]:
    """Per-tile candidate lists as the kernels build them: ([(rows (n,), keys (n,)) or None when the
    tile uses the grid walk], counts (T,)). Rows index the frame's quad table `qs`."""
    R, o = np.asarray(pose[:9], np.float64).reshape(3, 3), np.asarray(pose[9:12], np.float64)
    in_range = np.flatnonzero(qs[:, 14] < max_range_m)
    supers = []
    for cone in tiling.super_cones:
        a = R @ cone[:3]
        keep = np.ones(in_range.size, bool) if cone[6] > 0 else _sphere_meets_cone(qs[in_range], o, a, *cone[3:6])
        supers.append(in_range[keep])
    lists, counts = [], np.zeros(tiling.num_tiles, np.int64)
    for t, cone in enumerate(tiling.cones):
        cand = supers[t >> SUPER_SHIFT]
        if cone[6] > 0 or cand.size > super_cap:
            lists.append(None)
            counts[t] = tile_cap + 1
            continue
        if cone[6] < 0 or cand.size == 0:
            lists.append((np.zeros(0, np.int64), np.zeros(0)))
            continue
        a = R @ cone[:3]
        cand = cand[_sphere_meets_cone(qs[cand], o, a, *cone[3:6])]
        key = _tile_bound(qs[cand], a, cone[3], cone[4])
        ok = (key >= 0.0) & (key < max_range_m)
        cand, key = cand[ok], key[ok]
        counts[t] = cand.size
        order = np.argsort(key, kind="stable")
        lists.append((cand[order], key[order]) if cand.size <= tile_cap else None)
    return lists, counts


__all__ = ["Tiling", "QuadTable", "build_tiling", "tile_order", "quad_table", "frame_quads", "cull_reference",
           "TILE_RAYS", "SUPER_TILES"]
