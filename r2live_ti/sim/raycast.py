"""Ray caster facade: owns the Taichi data of one world and runs kernels/raycast.py.

`RayCaster(world)` builds a uniform grid over the world's quads (NumPy, once), copies the quads,
textures and the grid into Taichi ndarrays it owns (allocated once; camera ray tables are cached
per camera model), and offers

- `cast(origins, directions, max_range_m)` -> `RayHits` (t, surface id, albedo RGB, intensity,
  |cos incidence|) for any rays (the LiDAR uses it), and
- `render(table, R_GC, p_GC, shading, seed, colour)` -> uint8 pixels, the fused camera pass
  (tiled: per 16 x 16 pixel tile a frustum-culled, depth-ordered list of candidate quads replaces
  the grid walk; `method="grid"` forces the grid walk, the same pixels; see sim/tiles.py).

`cast_reference` / `render_reference` are the NumPy references (brute force over all quads, no
grid), used by the parity tests and usable as a slow fallback on a few thousand rays.

This is the only simulator module that imports r2live_ti.kernels.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError, RuntimeBackendError
from . import textures as tx
from . import tiles
from .world import World

log = logging.getLogger(__name__)

GRID_PAD_M = 0.5
AABB_PAD_M = 1e-4  # quads enter every cell their box (grown by this) touches; > kernel edge eps
EDGE_EPS_M = 1e-7
DEFAULT_CELL_M = (1.5, 1.5, 1.5)  # measured best of 0.5-2 m on the building world (benchmarks/bench_sim_raycast.py)


@dataclass(frozen=True, eq=False)
class RayHits:
    """Per-ray results. Misses have t_m = inf, surface_id = -1, zero colour."""

    t_m: np.ndarray  # (N,) f64 metres along the unit direction
    surface_id: np.ndarray  # (N,) i32 quad index
    rgb: np.ndarray  # (N, 3) f32 surface albedo in [0, 1]
    intensity: np.ndarray  # (N,) f32 albedo luminance in [0, 1]
    cos_incidence: np.ndarray  # (N,) f32 |n . d|

    @property
    def hit(self) -> np.ndarray:
        return self.surface_id >= 0


@dataclass(frozen=True)
class Shading:
    """Camera photometry (see kernels/raycast.render_pinhole). Light is a fixed world direction."""

    pixel_angle_rad: float = 1.0 / 430.0  # footprint of one pixel (texture anti-aliasing)
    light_dir_G: tuple = (0.36, 0.48, 0.80)
    ambient: float = 0.55
    sky_rgb: tuple = (0.62, 0.74, 0.92)
    exposure: float = 1.0
    read_sigma_dn: float = 1.5
    shot_gain: float = 0.05  # variance per DN (photon noise)
    vignette: float = 0.25  # fraction of the cos^4 fall-off applied

    def as_array(self) -> np.ndarray:
        light = np.asarray(self.light_dir_G, np.float64)
        light = light / np.linalg.norm(light)
        return np.array([self.pixel_angle_rad, *light, self.ambient, *self.sky_rgb, self.exposure,
                         self.read_sigma_dn, self.shot_gain, self.vignette], np.float32)


@dataclass(frozen=True)
class Grid:
    """Uniform grid: origin lo (3,) m, cell sizes cell_m (3,) m, dims (nx, ny, nz); CSR cell lists."""

    lo: np.ndarray
    cell_m: np.ndarray
    dims: tuple
    cell_start: np.ndarray  # (C + 1,) i32
    items: np.ndarray  # (E,) i32
    skip: np.ndarray  # (C,) i32 Chebyshev distance (cells) to the nearest non-empty cell

    @property
    def num_cells(self) -> int:
        return int(np.prod(self.dims))


def build_grid(world: World, cell_m=1.0, max_cells: int = 4_000_000) -> Grid:
    """Bin every quad into the cells its (padded) bounding box touches and its plane crosses.

    `cell_m` is one size or (hx, hy, hz) metres; it grows when the grid would exceed max_cells.
    """
    lo_w, hi_w = world.bounds
    lo = np.floor(lo_w - GRID_PAD_M)
    span = hi_w + GRID_PAD_M - lo
    h = np.broadcast_to(np.asarray(cell_m, np.float64), (3,)).copy()
    while np.prod(np.ceil(span / h)) > max_cells:
        h *= 1.25
    dims = tuple(int(x) for x in np.maximum(np.ceil(span / h), 1))
    corners = world.quad_corners()
    cells_all, quads_all = [], []
    for q in range(world.num_surfaces):
        qlo, qhi = corners[q].min(axis=0) - AABB_PAD_M, corners[q].max(axis=0) + AABB_PAD_M
        i0 = np.clip(np.floor((qlo - lo) / h).astype(int), 0, np.array(dims) - 1)
        i1 = np.clip(np.floor((qhi - lo) / h).astype(int), 0, np.array(dims) - 1)
        ix, iy, iz = np.meshgrid(*[np.arange(i0[k], i1[k] + 1) for k in range(3)], indexing="ij")
        ix, iy, iz = ix.ravel(), iy.ravel(), iz.ravel()
        n = world.normal[q]
        if np.count_nonzero(np.abs(n) > 1e-9) > 1:  # oblique quad: keep cells its plane crosses
            centre = lo + (np.stack([ix, iy, iz], 1) + 0.5) * h
            dist = np.abs((centre - world.corner[q]) @ n)
            keep = dist <= 0.5 * (h * np.abs(n)).sum() + AABB_PAD_M
            ix, iy, iz = ix[keep], iy[keep], iz[keep]
        cells_all.append((ix * dims[1] + iy) * dims[2] + iz)
        quads_all.append(np.full(ix.shape[0], q))
    cells = np.concatenate(cells_all) if cells_all else np.zeros(0, int)
    quads = np.concatenate(quads_all) if quads_all else np.zeros(0, int)
    order = np.lexsort((quads, cells))
    cells, quads = cells[order], quads[order]
    counts = np.bincount(cells, minlength=int(np.prod(dims)))
    cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    items = quads.astype(np.int32) if quads.size else np.zeros(1, np.int32)
    skip = _empty_distance(counts.reshape(dims) > 0)
    return Grid(lo=lo.astype(np.float64), cell_m=h, dims=dims, cell_start=cell_start, items=items,
                skip=skip.reshape(-1))


def _empty_distance(occupied: np.ndarray, cap: int = 1000) -> np.ndarray:
    """Chebyshev distance (cells) from every cell to the nearest occupied cell, capped."""
    from scipy import ndimage  # noqa: PLC0415

    if not occupied.any():
        return np.full(occupied.shape, cap, np.int32)
    dist = ndimage.distance_transform_cdt(~occupied, metric="chessboard")
    return np.minimum(dist, cap).astype(np.int32)


def _packed_world(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    offset = np.einsum("qk,qk->q", world.normal, world.corner)[:, None]
    geo = np.concatenate([world.corner, world.axis_u, world.axis_v, world.normal, world.size, offset], axis=1)
    texf = np.concatenate([world.tex_scale[:, None], world.tex_params, world.colour_a, world.colour_b], axis=1)
    texi = np.stack([world.tex_kind, world.tex_seed], axis=1)
    return (np.ascontiguousarray(geo, np.float64), np.ascontiguousarray(texf, np.float32),
            np.ascontiguousarray(texi, np.int32))


def _unit_rows(d: np.ndarray) -> np.ndarray:
    d = np.ascontiguousarray(d, np.float64).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.ascontiguousarray(d / np.where(n > 0, n, 1.0))


TILE_LIST_CAP = 192  # candidates per tile kept (a tile with more uses the grid walk)
SUPER_LIST_CAP = 4096  # candidates per super-tile kept (more: its tiles use the grid walk)


@dataclass(eq=False)
class RayTable:
    """Device copy of a camera's unit rays (P, 3) f32 in C with their tiling and scratch lists."""

    rays: object  # ti.ndarray (P, 3) f32
    order: object  # ti.ndarray, tiles.Tiling.order
    cones: object
    super_cones: object
    lists: object  # (T, TILE_LIST_CAP) i32 rows of the frame's quad table
    keys: object  # (T, TILE_LIST_CAP) f64 hit-distance bounds
    counts: object  # (T,) i32
    grid_counts: object  # (T,) i32 all "overflowing": forces the grid walk
    super_lists: object
    super_counts: object
    num_rays: int

    @property
    def shape(self) -> tuple:
        return (self.num_rays, 3)


class RayCaster:
    """Taichi ray caster of one world (requires `r2live_ti.runtime.init` first)."""

    def __init__(self, world: World, *, cell_m=DEFAULT_CELL_M):
        from .. import runtime  # noqa: PLC0415

        if runtime.current_arch() is None:
            raise RuntimeBackendError("Taichi is not initialised; call r2live_ti.runtime.init(arch) "
                                      "before creating a RayCaster")
        if world.num_surfaces == 0:
            raise ConfigError(f"world {world.name!r} has no surfaces to ray cast")
        import taichi as ti  # noqa: PLC0415

        from r2live_ti.kernels import raycast as k  # noqa: PLC0415

        self._k, self._ti, self.world = k, ti, world
        self.grid = build_grid(world, cell_m)
        geo, texf, texi = _packed_world(world)
        gridf = np.array([*self.grid.lo, *self.grid.cell_m], np.float64)
        gridi = np.array(self.grid.dims, np.int32)
        self._data = tuple(self._to_device(a) for a in (geo, texf, texi, self.grid.cell_start,
                                                        self.grid.items, self.grid.skip, gridf, gridi))
        if (k.TILE_SHIFT, k.SUPER_SHIFT, k.QS_COLS) != (tiles.TILE_SHIFT, tiles.SUPER_SHIFT, tiles.QS_COLS):
            raise RuntimeBackendError("kernels/raycast.py and sim/tiles.py disagree on the camera tiling")
        self._quads = tiles.quad_table(world)
        self._qs = self._to_device(np.zeros((world.num_surfaces, tiles.QS_COLS), np.float64))
        self._tables: dict = {}
        log.debug("ray caster: %d quads, grid %s x %s m, %d entries", world.num_surfaces,
                  self.grid.dims, self.grid.cell_m, self.grid.items.shape[0])

    def _to_device(self, a: np.ndarray):
        ti = self._ti
        dt = {np.dtype(np.float64): ti.f64, np.dtype(np.float32): ti.f32, np.dtype(np.int32): ti.i32}[a.dtype]
        nd = ti.ndarray(dt, shape=a.shape)
        nd.from_numpy(np.ascontiguousarray(a))
        return nd

    def cast(self, origins, directions, max_range_m: float = 100.0, *, min_range_m: float = 1e-6,
             footprint_rad: float = 0.0) -> RayHits:
        """Nearest hits of rays origins + t * unit(directions), t in (min_range_m, max_range_m)."""
        d = _unit_rows(directions)
        o = np.array(np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), d.shape))
        bad = ~(np.isfinite(o).all(axis=1) & np.isfinite(d).all(axis=1) & (np.abs(d).sum(axis=1) > 0))
        if bad.any():  # non-finite or zero rays: cast harmlessly from far above, report as misses
            o[bad], d[bad] = (0.0, 0.0, 1e12), (0.0, 0.0, 1.0)
        n = d.shape[0]
        t = np.empty(n, np.float64)
        sid = np.empty(n, np.int32)
        rgb = np.empty((n, 3), np.float32)
        cos = np.empty(n, np.float32)
        if n:
            self._k.cast_rays(*self._data, o, d, float(min_range_m), float(max_range_m),
                              float(footprint_rad), t, sid, rgb, cos)
        sid[bad] = -1
        rgb[bad] = 0.0
        cos[bad] = 0.0
        t[sid < 0] = np.inf
        return RayHits(t, sid, rgb, tx.luminance(rgb), cos)

    def ray_table(self, key, make_rays, *, image_size: tuple | None = None, tiling=None) -> RayTable:
        """Device copy of a camera's per-pixel unit rays (P, 3) f32, cached under `key`.

        `make_rays()` is called only the first time a key is seen (the table and its scratch are
        allocated once). image_size = (width, height) when the rays are row-major pixels of an
        image: tiles are then 16 x 16 pixel blocks (else consecutive chunks of the table).
        `tiling`: a precomputed tiles.Tiling of exactly these rays (or a callable giving it).
        """
        if key not in self._tables:
            rays = np.ascontiguousarray(np.asarray(make_rays() if callable(make_rays) else make_rays,
                                                   np.float32).reshape(-1, 3))
            tl = tiling() if callable(tiling) else tiling
            self._tables[key] = self._new_table(rays, tl if tl is not None else tiles.build_tiling(rays, image_size))
        return self._tables[key]

    def _new_table(self, rays: np.ndarray, tl: "tiles.Tiling") -> RayTable:
        n_tiles, n_super = tl.num_tiles, tl.super_cones.shape[0]
        super_cap = max(1, min(self.world.num_surfaces, SUPER_LIST_CAP))
        return RayTable(rays=self._to_device(rays), order=self._to_device(tl.order),
                        cones=self._to_device(tl.cones), super_cones=self._to_device(tl.super_cones),
                        lists=self._to_device(np.zeros((n_tiles, TILE_LIST_CAP), np.int32)),
                        keys=self._to_device(np.zeros((n_tiles, TILE_LIST_CAP), np.float64)),
                        counts=self._to_device(np.zeros(n_tiles, np.int32)),
                        grid_counts=self._to_device(np.full(n_tiles, TILE_LIST_CAP + 1, np.int32)),
                        super_lists=self._to_device(np.zeros((n_super, super_cap), np.int32)),
                        super_counts=self._to_device(np.zeros(n_super, np.int32)), num_rays=rays.shape[0])

    def render(self, table: RayTable, R_GC, p_GC, shading: Shading, seed: int, *, colour: bool = False,
               max_range_m: float = 200.0, method: str = "tiles") -> np.ndarray:
        """Fused camera pass: uint8 (P,) mono or (P * 3,) BGR for the rays of `table`.

        method "tiles" (default) culls the quads per tile; "grid" walks the uniform grid for every
        ray (the same nearest quads; kept for checks and benchmarks).
        """
        pose = np.concatenate([np.asarray(R_GC, np.float64).reshape(9), np.asarray(p_GC, np.float64).reshape(3)])
        if not np.all(np.isfinite(pose)):
            raise ConfigError(f"camera pose must be finite, got R_GC={np.asarray(R_GC).tolist()}, "
                              f"p_GC={np.asarray(p_GC).tolist()}")
        if method not in ("tiles", "grid"):
            raise ConfigError(f"render method must be 'tiles' or 'grid', got {method!r}")
        counts = table.grid_counts
        if method == "tiles":
            self._qs.from_numpy(tiles.frame_quads(self._quads, pose[9:]))
            self._k.cull_super(self._qs, table.super_cones, pose, float(max_range_m), table.super_lists,
                               table.super_counts)
            self._k.cull_tiles(self._qs, table.cones, pose, float(max_range_m), table.super_lists,
                               table.super_counts, table.lists, table.keys, table.counts)
            counts = table.counts
        out = np.empty(table.num_rays * (3 if colour else 1), np.uint8)
        self._k.render_tiled(*self._data, self._qs, table.lists, table.keys, counts, table.order, table.rays,
                             pose, shading.as_array(), float(max_range_m), int(np.int64(seed) & 0x7FFFFFFF),
                             bool(colour), out)
        return out


# --------------------------------------------------------------------------------------------
# NumPy references
# --------------------------------------------------------------------------------------------

def _trace_reference(world: World, o: np.ndarray, d: np.ndarray, tmin: float, tmax: float,
                     chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    n = d.shape[0]
    best = np.full(n, np.inf)
    sid = np.full(n, -1, np.int32)
    nc = np.einsum("qk,qk->q", world.normal, world.corner)
    for s in range(0, n, chunk):
        oo, dd = o[s:s + chunk], d[s:s + chunk]
        den = dd @ world.normal.T
        ok = np.abs(den) > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (nc[None, :] - oo @ world.normal.T) / np.where(ok, den, 1.0)
        rel = oo[:, None, :] + dd[:, None, :] * t[..., None] - world.corner[None]
        a = np.einsum("nqk,qk->nq", rel, world.axis_u)
        b = np.einsum("nqk,qk->nq", rel, world.axis_v)
        ok &= (t > tmin) & (t < tmax)
        ok &= (a >= -EDGE_EPS_M) & (a <= world.size[None, :, 0] + EDGE_EPS_M)
        ok &= (b >= -EDGE_EPS_M) & (b <= world.size[None, :, 1] + EDGE_EPS_M)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(t.shape[0]), j]
        best[s:s + chunk] = tj
        sid[s:s + chunk] = np.where(np.isfinite(tj), j, -1)
    return best, sid


def _shade_reference(world: World, o, d, t, sid, footprint_rad) -> tuple[np.ndarray, np.ndarray]:
    hit = sid >= 0
    q = sid[hit]
    rel = o[hit] + d[hit] * t[hit, None] - world.corner[q]
    u = np.einsum("nk,nk->n", rel, world.axis_u[q]).astype(np.float32)
    v = np.einsum("nk,nk->n", rel, world.axis_v[q]).astype(np.float32)
    cosi = np.abs(np.einsum("nk,nk->n", world.normal[q], d[hit])).astype(np.float32)
    fw = np.float32(footprint_rad) * t[hit].astype(np.float32) / np.maximum(cosi, np.float32(0.25))
    val = tx.texture_value(world.tex_kind[q], world.tex_seed[q], u, v, world.tex_scale[q],
                           world.tex_params[q], fw)
    rgb = np.zeros((sid.shape[0], 3), np.float32)
    cos = np.zeros(sid.shape[0], np.float32)
    rgb[hit] = tx.albedo_rgb(val, world.colour_a[q], world.colour_b[q])
    cos[hit] = cosi
    return rgb, cos


def cast_reference(world: World, origins, directions, max_range_m: float = 100.0, *,
                   min_range_m: float = 1e-6, footprint_rad: float = 0.0) -> RayHits:
    """NumPy reference of RayCaster.cast (brute force over all quads; a few thousand rays)."""
    d = _unit_rows(directions)
    o = np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), d.shape)
    t, sid = _trace_reference(world, o, d, min_range_m, max_range_m)
    rgb, cos = _shade_reference(world, o, d, t, sid, footprint_rad)
    return RayHits(t, sid, rgb, tx.luminance(rgb), cos)


def gauss_reference(i: np.ndarray, c: int, seed: int) -> np.ndarray:
    """Per-pixel noise of the camera kernel: the four bytes of a hash summed (Irwin-Hall with 4
    uniforms), centred and scaled to unit variance (std of one byte = sqrt((256^2 - 1) / 12))."""
    h = tx.mix32((tx._u32(i) * tx._P_X) ^ (tx._u32(c) * tx._P_Y) ^ (tx._u32(seed) * tx._P_S)
                 ^ np.uint32(0x5BD1E995))
    m = np.uint32(255)
    s = (h & m) + ((h >> np.uint32(8)) & m) + ((h >> np.uint32(16)) & m) + (h >> np.uint32(24))
    return ((s.astype(np.float32) - np.float32(510.0)) * np.float32(1.0 / 147.80054)).astype(np.float32)


def render_reference(world: World, rays_C, R_GC, p_GC, shading: Shading, seed: int, *,
                     colour: bool = False, max_range_m: float = 200.0) -> np.ndarray:
    """NumPy reference of RayCaster.render (same pixel order and output layout)."""
    sh = shading.as_array()
    dc = np.asarray(rays_C, np.float32).reshape(-1, 3).astype(np.float64)
    d = _unit_rows(dc @ np.asarray(R_GC, np.float64).T)
    o = np.broadcast_to(np.asarray(p_GC, np.float64), d.shape)
    t, sid = _trace_reference(world, o, d, 1e-6, max_range_m)
    alb, _ = _shade_reference(world, o, d, t, sid, float(sh[0]))
    rad = np.broadcast_to(sh[5:8], alb.shape).copy()
    hit = sid >= 0
    lam = np.abs(world.normal[sid[hit]] @ sh[1:4].astype(np.float64)).astype(np.float32)
    rad[hit] = alb[hit] * (sh[4] + (np.float32(1.0) - sh[4]) * lam)[:, None]
    cz = (dc[:, 2] / np.linalg.norm(dc, axis=1)).astype(np.float32)
    gain = np.float32(255.0) * sh[8] * ((np.float32(1.0) - sh[11]) + sh[11] * cz * cz * cz * cz)
    idx = np.arange(d.shape[0], dtype=np.int64)
    seed = int(np.int64(seed) & 0x7FFFFFFF)

    def dn_of(x, c):
        sig = np.sqrt(sh[9] * sh[9] + sh[10] * np.maximum(x, np.float32(0.0)))
        y = x + sig * gauss_reference(idx, c, seed)
        return np.clip(np.floor(y + np.float32(0.5)), 0, 255).astype(np.uint8)

    if colour:
        return np.stack([dn_of(rad[:, 2 - c] * gain, c) for c in range(3)], axis=1).reshape(-1)
    mono = (np.float32(0.299) * rad[:, 0] + np.float32(0.587) * rad[:, 1] + np.float32(0.114) * rad[:, 2]) * gain
    return dn_of(mono.astype(np.float32), 0)
