"""Taichi ray casting for the simulator: rays against textured quads through a uniform grid.

Data layout (all Taichi ndarrays owned by r2live_ti.sim.raycast.RayCaster, built once per world):
- geo   (Q, 15) f64: corner xyz, axis_u xyz, axis_v xyz, normal xyz, size_u, size_v (metres),
  plane offset normal . corner
- texf  (Q, 11) f32: scale_m, params[4], colour_a rgb, colour_b rgb
- texi  (Q, 2)  i32: texture kind, texture seed
- cell_start (C + 1,) i32 and items (E,) i32: CSR list of the quads overlapping each grid cell,
  cell index = (ix * ny + iy) * nz + iz
- skip (C,) i32: Chebyshev distance (in cells) from each cell to the nearest non-empty cell
- gridf (6,) f64: grid origin xyz and cell sizes hx, hy, hz; gridi (3,) i32: nx, ny, nz

Traversal is Amanatides-Woo 3-D DDA: the ray is clipped to the grid box, then visits cells in
order; the nearest hit in (tmin, tmax) is kept and the walk stops as soon as that hit lies before
the current cell's exit distance (a quad spanning several cells is tested in each, harmless).
Empty-space skipping: in an empty cell whose nearest non-empty cell is k >= 2 cells away
(Chebyshev), every point within (k - 1) * min(h) of the cell entry point is in empty cells, so the
walk jumps that far along the ray and restarts the DDA there (sky and open-air rays).
Quads are two-sided. Geometry is f64 (LiDAR points must lie on surfaces to < 1e-4 m at 100 m
ranges; the camera keeps f64 too, so its tiled pass and the grid walk agree pixel for pixel, and
f32 would not be faster on a scalar CPU path); textures are f32. Texture kinds and formulas mirror r2live_ti/sim/textures.py exactly
(the NumPy reference; the parity test compares them).

Kernels: `cast_rays` (generic: origins + directions, used by the LiDAR) and the camera pass
`cull_super` -> `cull_tiles` -> `render_tiled` (per-pixel ray table in tiles, frustum-culled
depth-ordered candidate lists per tile, shade, vignetting, sensor noise, uint8; see the section
"Camera" below).
"""
import taichi as ti

UNIFORM, CHECKER, BRICK, BLOBS, RECTS, NOISE, TILES, DOT = range(8)
GEO_STRIDE, TEXF_STRIDE, TEXI_STRIDE = 15, 11, 2
EDGE_EPS_M = 1e-7  # hit tolerance at quad edges so adjoining faces leave no cracks

vec3d = ti.types.vector(3, ti.f64)
vec3f = ti.types.vector(3, ti.f32)
vec2d = ti.types.vector(2, ti.f64)
BIG_T = 1e30  # "no boundary" distance (representable in f32 literals too)


# --------------------------------------------------------------------------------------------
# Hash and textures (f32), mirror of textures.py
# --------------------------------------------------------------------------------------------

@ti.func
def _mix32(h: ti.u32) -> ti.u32:
    h ^= h >> 16
    h *= ti.u32(0x7FEB352D)
    h ^= h >> 15
    h *= ti.u32(0x846CA68B)
    h ^= h >> 16
    return h


@ti.func
def _hash01(ix: ti.i32, iy: ti.i32, seed: ti.i32, k: ti.i32) -> ti.f32:
    h = ((ti.cast(ix, ti.u32) * ti.u32(0x8DA6B343)) ^ (ti.cast(iy, ti.u32) * ti.u32(0xD8163841))
         ^ (ti.cast(seed, ti.u32) * ti.u32(0xCB1AB31F)) ^ (ti.cast(k, ti.u32) * ti.u32(0x165667B1)))
    h = _mix32(h)
    return ti.cast(h >> 8, ti.f32) / 16777216.0


@ti.func
def _edge(d: ti.f32, w: ti.f32) -> ti.f32:
    return ti.min(ti.max(0.5 + d / w, 0.0), 1.0)


@ti.func
def _tri(f: ti.f32) -> ti.f32:
    """Distance from a cell fraction f in [0, 1) to the nearest cell boundary."""
    return 0.5 - ti.abs(f - 0.5)


@ti.func
def _checker(x: ti.f32, y: ti.f32, w: ti.f32) -> ti.f32:
    flx, fly = ti.floor(x), ti.floor(y)
    ix, iy = ti.cast(flx, ti.i32), ti.cast(fly, ti.i32)
    ax = ti.min(2.0 * _tri(x - flx) / w, 1.0)
    ay = ti.min(2.0 * _tri(y - fly) / w, 1.0)
    sx = 1.0 - 2.0 * ti.cast(ix & 1, ti.f32)
    sy = 1.0 - 2.0 * ti.cast(iy & 1, ti.f32)
    return 0.5 + 0.5 * (sx * ax) * (sy * ay)


@ti.func
def _brick(x: ti.f32, y: ti.f32, w: ti.f32, seed: ti.i32, p0: ti.f32, p1: ti.f32) -> ti.f32:
    aspect = p0 if p0 > 0 else 2.0
    mortar = p1 if p1 > 0 else 0.08
    fly = ti.floor(y)
    row = ti.cast(fly, ti.i32)
    xo = (x + 0.5 * aspect * ti.cast(row & 1, ti.f32)) / aspect
    flx = ti.floor(xo)
    col = ti.cast(flx, ti.i32)
    dxm = _tri(xo - flx) * aspect
    dym = _tri(y - fly)
    d = ti.min(dxm, dym) - 0.5 * mortar
    shade = 0.55 + 0.45 * _hash01(col, row, seed, 0)
    return _edge(d, w) * shade


@ti.func
def _blobs(x: ti.f32, y: ti.f32, w: ti.f32, seed: ti.i32, p0: ti.f32) -> ti.f32:
    prob = p0 if p0 > 0 else 0.75
    flx, fly = ti.floor(x), ti.floor(y)
    ix, iy = ti.cast(flx, ti.i32), ti.cast(fly, ti.i32)
    fx, fy = x - flx, y - fly
    r = 0.15 + 0.2 * _hash01(ix, iy, seed, 0)
    span = 1.0 - 2.0 * r
    cx = r + span * _hash01(ix, iy, seed, 1)
    cy = r + span * _hash01(ix, iy, seed, 2)
    present = 1.0 if _hash01(ix, iy, seed, 3) < prob else 0.0
    shade = 0.4 + 0.6 * _hash01(ix, iy, seed, 4)
    dist = ti.sqrt((fx - cx) * (fx - cx) + (fy - cy) * (fy - cy))
    return present * _edge(r - dist, w) * shade


@ti.func
def _rects(x: ti.f32, y: ti.f32, w: ti.f32, seed: ti.i32, p0: ti.f32) -> ti.f32:
    prob = p0 if p0 > 0 else 0.85
    flx, fly = ti.floor(x), ti.floor(y)
    ix, iy = ti.cast(flx, ti.i32), ti.cast(fly, ti.i32)
    fx, fy = x - flx, y - fly
    x0 = 0.06 + 0.4 * _hash01(ix, iy, seed, 0)
    x1 = x0 + 0.15 + (0.79 - x0) * _hash01(ix, iy, seed, 1)
    y0 = 0.06 + 0.4 * _hash01(ix, iy, seed, 2)
    y1 = y0 + 0.15 + (0.79 - y0) * _hash01(ix, iy, seed, 3)
    present = 1.0 if _hash01(ix, iy, seed, 4) < prob else 0.0
    shade = 0.35 + 0.65 * _hash01(ix, iy, seed, 5)
    d = ti.min(ti.min(fx - x0, x1 - fx), ti.min(fy - y0, y1 - fy))
    return present * _edge(d, w) * shade


@ti.func
def _value_noise(x: ti.f32, y: ti.f32, seed: ti.i32, k: ti.i32) -> ti.f32:
    flx, fly = ti.floor(x), ti.floor(y)
    ix, iy = ti.cast(flx, ti.i32), ti.cast(fly, ti.i32)
    fx, fy = x - flx, y - fly
    sx = fx * fx * (3.0 - 2.0 * fx)
    sy = fy * fy * (3.0 - 2.0 * fy)
    n00 = _hash01(ix, iy, seed, k)
    n10 = _hash01(ix + 1, iy, seed, k)
    n01 = _hash01(ix, iy + 1, seed, k)
    n11 = _hash01(ix + 1, iy + 1, seed, k)
    a = n00 + (n10 - n00) * sx
    b = n01 + (n11 - n01) * sx
    return a + (b - a) * sy


@ti.func
def _noise(x: ti.f32, y: ti.f32, w: ti.f32, seed: ti.i32, p0: ti.f32) -> ti.f32:
    gain = p0 if p0 > 0 else 3.0
    acc = ti.f32(0.0)
    freq = ti.f32(1.0)
    for k in ti.static(range(3)):
        amp = ti.static((0.5, 0.3, 0.2)[k])
        att = ti.min(ti.max(1.0 - w * freq, 0.0), 1.0)
        acc = acc + amp * att * (_value_noise(x * freq, y * freq, seed, k) - 0.5)
        freq = freq * 2.0
    return ti.min(ti.max(0.5 + gain * acc, 0.0), 1.0)


@ti.func
def _tiles(x: ti.f32, y: ti.f32, w: ti.f32, seed: ti.i32, p0: ti.f32) -> ti.f32:
    grout = p0 if p0 > 0 else 0.05
    flx, fly = ti.floor(x), ti.floor(y)
    ix, iy = ti.cast(flx, ti.i32), ti.cast(fly, ti.i32)
    d = ti.min(_tri(x - flx), _tri(y - fly)) - 0.5 * grout
    shade = 0.45 + 0.55 * _hash01(ix, iy, seed, 0)
    return _edge(d, w) * shade


@ti.func
def texture_value(kind: ti.i32, seed: ti.i32, u: ti.f32, v: ti.f32, scale: ti.f32, p0: ti.f32,
                  p1: ti.f32, p2: ti.f32, fw: ti.f32) -> ti.f32:
    """Pattern value in [0, 1] at quad coordinates (u, v) metres; fw = footprint (metres)."""
    safe = ti.max(scale, 1e-6)
    x, y = u / safe, v / safe
    w = ti.max(fw / safe, 1e-6)
    val = p0  # UNIFORM and unknown kinds
    if kind == CHECKER:
        val = _checker(x, y, w)
    elif kind == BRICK:
        val = _brick(x, y, w, seed, p0, p1)
    elif kind == BLOBS:
        val = _blobs(x, y, w, seed, p0)
    elif kind == RECTS:
        val = _rects(x, y, w, seed, p0)
    elif kind == NOISE:
        val = _noise(x, y, w, seed, p0)
    elif kind == TILES:
        val = _tiles(x, y, w, seed, p0)
    elif kind == DOT:
        du, dv = u - p0, v - p1
        val = _edge(p2 - ti.sqrt(du * du + dv * dv), ti.max(fw, 1e-6))
    return val


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------

@ti.func
def _row3(a: ti.template(), q: ti.i32, k: ti.template()) -> vec3d:
    return vec3d(a[q, k], a[q, k + 1], a[q, k + 2])


@ti.func
def _slab(o: ti.f64, d: ti.f64, lo: ti.f64, hi: ti.f64, t0: ti.f64, t1: ti.f64) -> vec2d:
    """Clip [t0, t1] to the slab lo <= o + t d <= hi (returns t0 > t1 when empty)."""
    r0, r1 = t0, t1
    if d == 0.0:
        if o < lo or o > hi:
            r0, r1 = 1.0, 0.0
    else:
        ta, tb = (lo - o) / d, (hi - o) / d
        r0 = ti.max(r0, ti.min(ta, tb))
        r1 = ti.min(r1, ti.max(ta, tb))
    return vec2d(r0, r1)


@ti.func
def _axis_init(o: ti.f64, d: ti.f64, lo: ti.f64, h: ti.f64, i: ti.i32):
    """DDA step, distance to the next boundary and boundary spacing along one axis."""
    step = 0
    tnext = ti.cast(BIG_T, ti.f64)
    tdelta = ti.cast(BIG_T, ti.f64)
    if d > 0:
        step, tnext, tdelta = 1, (lo + (i + 1) * h - o) / d, h / d
    elif d < 0:
        step, tnext, tdelta = -1, (lo + i * h - o) / d, -h / d
    return step, tnext, tdelta


@ti.func
def _cell_of(p: vec3d, lo: vec3d, hx: ti.f64, hy: ti.f64, hz: ti.f64, nx: ti.i32, ny: ti.i32, nz: ti.i32):
    ix = ti.min(ti.max(ti.cast(ti.floor((p[0] - lo[0]) / hx), ti.i32), 0), nx - 1)
    iy = ti.min(ti.max(ti.cast(ti.floor((p[1] - lo[1]) / hy), ti.i32), 0), ny - 1)
    iz = ti.min(ti.max(ti.cast(ti.floor((p[2] - lo[2]) / hz), ti.i32), 0), nz - 1)
    return ix, iy, iz


@ti.func
def _test_cell(geo: ti.template(), items: ti.template(), k0: ti.i32, k1: ti.i32, o: vec3d, d: vec3d,
               tmin: ti.f64, best: ti.f64, sid: ti.i32):
    """Nearest hit among the quads items[k0:k1] closer than `best` (two-sided rectangles)."""
    for k in range(k0, k1):
        q = items[k]
        nrm = _row3(geo, q, 9)
        den = nrm.dot(d)
        if ti.abs(den) > 1e-12:
            t = (geo[q, 14] - nrm.dot(o)) / den
            if t > tmin and t < best:
                rel = o + d * t - _row3(geo, q, 0)
                a = rel.dot(_row3(geo, q, 3))
                b = rel.dot(_row3(geo, q, 6))
                if (a >= -EDGE_EPS_M and a <= geo[q, 12] + EDGE_EPS_M
                        and b >= -EDGE_EPS_M and b <= geo[q, 13] + EDGE_EPS_M):
                    best, sid = t, q
    return best, sid


@ti.func
def trace(geo: ti.template(), cell_start: ti.template(), items: ti.template(), skip: ti.template(),
          gridf: ti.template(), gridi: ti.template(), o: vec3d, d: vec3d, tmin: ti.f64, tmax: ti.f64):
    """Nearest hit of the ray o + t d (|d| = 1) with t in (tmin, tmax): returns (t, quad id | -1)."""
    lo = vec3d(gridf[0], gridf[1], gridf[2])
    hx, hy, hz = gridf[3], gridf[4], gridf[5]
    nx, ny, nz = gridi[0], gridi[1], gridi[2]
    # 1. clip to the grid box
    s = _slab(o[0], d[0], lo[0], lo[0] + nx * hx, 0.0, tmax)
    s = _slab(o[1], d[1], lo[1], lo[1] + ny * hy, s[0], s[1])
    s = _slab(o[2], d[2], lo[2], lo[2] + nz * hz, s[0], s[1])
    best, sid = tmax, -1
    if s[0] <= s[1]:
        t_end = s[1]
        # 2. entry cell and DDA state
        t_cur = s[0]
        hmin = ti.min(hx, ti.min(hy, hz))
        ix, iy, iz = _cell_of(o + d * t_cur, lo, hx, hy, hz, nx, ny, nz)
        sx, tx, dx = _axis_init(o[0], d[0], lo[0], hx, ix)
        sy, ty, dy = _axis_init(o[1], d[1], lo[1], hy, iy)
        sz, tz, dz = _axis_init(o[2], d[2], lo[2], hz, iz)
        # 3. walk the cells, testing their quads (the step cap only guards against NaN input)
        max_steps = 4 * (nx + ny + nz) + 64
        steps = 0
        while steps < max_steps:
            steps += 1
            cell = (ix * ny + iy) * nz + iz
            k0, k1 = cell_start[cell], cell_start[cell + 1]
            if k0 == k1 and skip[cell] >= 2:
                # 3a. empty-space jump, then restart the DDA from the new point
                t_cur = t_cur + (skip[cell] - 1) * hmin * 0.999
                if t_cur >= t_end:
                    break
                ix, iy, iz = _cell_of(o + d * t_cur, lo, hx, hy, hz, nx, ny, nz)
                sx, tx, dx = _axis_init(o[0], d[0], lo[0], hx, ix)
                sy, ty, dy = _axis_init(o[1], d[1], lo[1], hy, iy)
                sz, tz, dz = _axis_init(o[2], d[2], lo[2], hz, iz)
                continue
            best, sid = _test_cell(geo, items, k0, k1, o, d, tmin, best, sid)
            t_exit = ti.min(tx, ti.min(ty, tz))
            if best <= t_exit or t_exit >= t_end:
                break
            t_cur = t_exit
            if tx <= ty and tx <= tz:
                ix += sx
                tx += dx
                if ix < 0 or ix >= nx:
                    break
            elif ty <= tz:
                iy += sy
                ty += dy
                if iy < 0 or iy >= ny:
                    break
            else:
                iz += sz
                tz += dz
                if iz < 0 or iz >= nz:
                    break
    return best, sid


@ti.func
def shade_hit(geo: ti.template(), texf: ti.template(), texi: ti.template(), q: ti.i32, o: vec3d,
              d: vec3d, t: ti.f64, footprint_rad: ti.f32):
    """Albedo RGB (f32) and |cos incidence| of the hit on quad q at distance t."""
    rel = o + d * t - _row3(geo, q, 0)
    u = ti.cast(rel.dot(_row3(geo, q, 3)), ti.f32)
    v = ti.cast(rel.dot(_row3(geo, q, 6)), ti.f32)
    cosi = ti.cast(ti.abs(_row3(geo, q, 9).dot(d)), ti.f32)
    fw = footprint_rad * ti.cast(t, ti.f32) / ti.max(cosi, 0.25)
    val = texture_value(texi[q, 0], texi[q, 1], u, v, texf[q, 0], texf[q, 1], texf[q, 2], texf[q, 3], fw)
    ca = vec3f(texf[q, 5], texf[q, 6], texf[q, 7])
    cb = vec3f(texf[q, 8], texf[q, 9], texf[q, 10])
    return ca + val * (cb - ca), cosi


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------

@ti.kernel
def cast_rays(geo: ti.types.ndarray(dtype=ti.f64, ndim=2), texf: ti.types.ndarray(dtype=ti.f32, ndim=2),
              texi: ti.types.ndarray(dtype=ti.i32, ndim=2), cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
              items: ti.types.ndarray(dtype=ti.i32, ndim=1), skip: ti.types.ndarray(dtype=ti.i32, ndim=1),
              gridf: ti.types.ndarray(dtype=ti.f64, ndim=1),
              gridi: ti.types.ndarray(dtype=ti.i32, ndim=1), origins: ti.types.ndarray(dtype=ti.f64, ndim=2),
              dirs: ti.types.ndarray(dtype=ti.f64, ndim=2), tmin: ti.f64, tmax: ti.f64, footprint_rad: ti.f32,
              out_t: ti.types.ndarray(dtype=ti.f64, ndim=1), out_sid: ti.types.ndarray(dtype=ti.i32, ndim=1),
              out_rgb: ti.types.ndarray(dtype=ti.f32, ndim=2), out_cos: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    """Trace N rays (unit directions): hit distance (-1 = none), quad id (-1), albedo RGB, |cos|."""
    for i in range(origins.shape[0]):
        o = vec3d(origins[i, 0], origins[i, 1], origins[i, 2])
        d = vec3d(dirs[i, 0], dirs[i, 1], dirs[i, 2])
        t, q = trace(geo, cell_start, items, skip, gridf, gridi, o, d, tmin, tmax)
        out_sid[i] = q
        if q >= 0:
            rgb, cosi = shade_hit(geo, texf, texi, q, o, d, t, footprint_rad)
            out_t[i] = t
            out_cos[i] = cosi
            for c in ti.static(range(3)):
                out_rgb[i, c] = rgb[c]
        else:
            out_t[i] = -1.0
            out_cos[i] = 0.0
            for c in ti.static(range(3)):
                out_rgb[i, c] = 0.0


@ti.func
def _gauss(i: ti.i32, c: ti.i32, seed: ti.i32) -> ti.f32:
    """Approximately standard normal noise from the pixel hash: the sum of the hash's four bytes
    (Irwin-Hall, 4 uniforms), centred and scaled to unit variance; same as the NumPy reference."""
    h = _mix32((ti.cast(i, ti.u32) * ti.u32(0x8DA6B343)) ^ (ti.cast(c, ti.u32) * ti.u32(0xD8163841))
               ^ (ti.cast(seed, ti.u32) * ti.u32(0xCB1AB31F)) ^ ti.u32(0x5BD1E995))
    s = (h & ti.u32(255)) + ((h >> 8) & ti.u32(255)) + ((h >> 16) & ti.u32(255)) + (h >> 24)
    return (ti.cast(s, ti.f32) - 510.0) * (1.0 / 147.80054)


@ti.func
def _to_dn(x: ti.f32) -> ti.u8:
    return ti.cast(ti.min(ti.max(ti.floor(x + 0.5), 0.0), 255.0), ti.u8)


# --------------------------------------------------------------------------------------------
# Camera: tiled frustum culling + depth-ordered candidate lists (exact, no grid walk per pixel)
# --------------------------------------------------------------------------------------------
# The pixels of a ray table are grouped into tiles of TILE_RAYS rays (16 x 16 pixel blocks of an
# image), tiles into super-tiles of SUPER_TILES tiles. Every (super-)tile has a cone (axis in C,
# half-angle with a margin) that contains all of its rays. Per frame:
# 1. the host sorts the quads by their distance from the camera centre (`lb`, a lower bound of any
#    hit distance) and packs per-frame constants (QS_* columns below);
# 2. `cull_super` keeps, per super-tile, the quads whose bounding sphere meets its cone;
# 3. `cull_tiles` filters a super-tile's list per tile and sorts it by a per-tile lower bound of
#    the hit distance, max(lb, plane distance / max cos(angle between the tile's rays and the
#    plane normal)); quads whose plane faces away from every ray of the tile are dropped;
# 4. `render_tiled` tests each pixel's ray against its tile's list in that order and stops at the
#    first quad whose bound is beyond the nearest hit so far. Culling is conservative, so the hit
#    is the same nearest quad the grid walk finds. Tiles whose list overflows, or whose cone is too
#    wide for the sphere-cone test, fall back to the grid walk (`trace`).
TILE_SHIFT = 8  # log2 rays per tile (16 x 16)
TILE_RAYS = 1 << TILE_SHIFT
SUPER_SHIFT = 4  # log2 tiles per super-tile (4 x 4 tiles = 64 x 64 pixels)
# per-frame quad table columns (f64), rows sorted by QS_LB
QS_N, QS_U, QS_V, QS_SIZE, QS_PLANE, QS_A0, QS_B0, QS_LB, QS_ID, QS_SPHERE = 0, 3, 6, 9, 11, 12, 13, 14, 15, 16
QS_COLS = 20
# cone table columns (f64): axis in C (3), cos, sin, 1 / sin of the half-angle, wide flag
CONE_COLS = 7


@ti.func
def _rotate(pose: ti.template(), v: vec3d) -> vec3d:
    """R_GC v with R_GC row-major in pose[0:9]."""
    return vec3d(pose[0] * v[0] + pose[1] * v[1] + pose[2] * v[2],
                 pose[3] * v[0] + pose[4] * v[1] + pose[5] * v[2],
                 pose[6] * v[0] + pose[7] * v[1] + pose[8] * v[2])


@ti.func
def _sphere_meets_cone(qs: ti.template(), j: ti.i32, o: vec3d, a: vec3d, cos_t: ti.f64, sin_t: ti.f64,
                       inv_sin: ti.f64) -> ti.i32:
    """Bounding sphere of quad j meets the cone (apex o, unit axis a, half-angle < 90 deg)?
    (Eberly's sphere-cone test: the cone's apex is moved back by r / sin so the sphere centre
    test is exact, then the region behind the apex is resolved by the distance to the apex.)"""
    c = vec3d(qs[j, QS_SPHERE], qs[j, QS_SPHERE + 1], qs[j, QS_SPHERE + 2])
    r = qs[j, QS_SPHERE + 3]
    dd = c - o
    dist = dd.norm()
    keep = 0
    if dist <= r:
        keep = 1
    else:
        dm = dd + (r * inv_sin) * a
        if a.dot(dm) >= dm.norm() * cos_t:
            keep = 1
            if -a.dot(dd) >= dist * sin_t:
                keep = 0  # behind the apex and not containing it (dist > r)
    return keep


@ti.func
def _tile_bound(qs: ti.template(), j: ti.i32, a: vec3d, cos_t: ti.f64, sin_t: ti.f64) -> ti.f64:
    """Lower bound of the hit distance of any ray of the cone on quad j; -1 when no ray of the
    cone can hit the quad's plane from the front of its travel (plane behind every ray)."""
    s_pl = qs[j, QS_PLANE]  # n . (corner - o): signed distance of the plane along n
    nrm = vec3d(qs[j, QS_N], qs[j, QS_N + 1], qs[j, QS_N + 2])
    if s_pl < 0:
        nrm = -nrm
    h = ti.abs(s_pl)
    cphi = ti.min(ti.max(nrm.dot(a), -1.0), 1.0)
    sphi = ti.sqrt(ti.max(1.0 - cphi * cphi, 0.0))
    cmax = ti.cast(1.0, ti.f64)  # max over the cone of cos(ray, nrm) = cos(max(0, phi - theta))
    if cphi < cos_t:
        cmax = cphi * cos_t + sphi * sin_t
    key = qs[j, QS_LB]
    if h > 1e-6:
        if cmax <= 1e-12:
            key = -1.0
        else:
            # margins: relative 2^-30 and 1e-6 m (kernel literals are f32: 2^-30 is exact there)
            bound = h / cmax
            key = ti.max(key, bound - bound * 9.313225746154785e-10 - 1e-6)
    return key


@ti.kernel
def cull_super(qs: ti.types.ndarray(dtype=ti.f64, ndim=2), cones: ti.types.ndarray(dtype=ti.f64, ndim=2),
               pose: ti.types.ndarray(dtype=ti.f64, ndim=1), max_range: ti.f64,
               lists: ti.types.ndarray(dtype=ti.i32, ndim=2), counts: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """Per super-tile: rows j of qs (in qs order) whose bounding sphere meets the cone; a wide
    cone keeps every row. counts > lists.shape[1] means overflow."""
    o = vec3d(pose[9], pose[10], pose[11])
    cap = lists.shape[1]
    for s in range(cones.shape[0]):
        a = _rotate(pose, vec3d(cones[s, 0], cones[s, 1], cones[s, 2]))
        wide = cones[s, 6] > 0
        n = 0
        for j in range(qs.shape[0]):
            if qs[j, QS_LB] >= max_range:
                break
            if wide or _sphere_meets_cone(qs, j, o, a, cones[s, 3], cones[s, 4], cones[s, 5]) == 1:
                if n < cap:
                    lists[s, n] = j
                n += 1
        counts[s] = n


@ti.kernel
def cull_tiles(qs: ti.types.ndarray(dtype=ti.f64, ndim=2), cones: ti.types.ndarray(dtype=ti.f64, ndim=2),
               pose: ti.types.ndarray(dtype=ti.f64, ndim=1), max_range: ti.f64,
               super_lists: ti.types.ndarray(dtype=ti.i32, ndim=2), super_counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
               lists: ti.types.ndarray(dtype=ti.i32, ndim=2), keys: ti.types.ndarray(dtype=ti.f64, ndim=2),
               counts: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """Per tile: the super-tile's candidates that meet the tile's cone, sorted by the tile's hit
    distance bound (insertion sort; ties keep qs order). counts > lists.shape[1] means "use the
    grid walk" (overflow, wide cone or an overflowing super-tile)."""
    o = vec3d(pose[9], pose[10], pose[11])
    cap = lists.shape[1]
    for tile in range(cones.shape[0]):
        s = tile >> SUPER_SHIFT
        n = 0
        if cones[tile, 6] > 0 or super_counts[s] > super_lists.shape[1]:
            n = cap + 1
        elif cones[tile, 6] == 0:  # (< 0: an empty padding tile)
            a = _rotate(pose, vec3d(cones[tile, 0], cones[tile, 1], cones[tile, 2]))
            cos_t, sin_t, inv_sin = cones[tile, 3], cones[tile, 4], cones[tile, 5]
            for k in range(super_counts[s]):
                j = super_lists[s, k]
                if _sphere_meets_cone(qs, j, o, a, cos_t, sin_t, inv_sin) == 1:
                    key = _tile_bound(qs, j, a, cos_t, sin_t)
                    if key >= 0.0 and key < max_range:
                        if n < cap:
                            m = n
                            while m > 0 and keys[tile, m - 1] > key:
                                lists[tile, m] = lists[tile, m - 1]
                                keys[tile, m] = keys[tile, m - 1]
                                m -= 1
                            lists[tile, m] = j
                            keys[tile, m] = key
                        n += 1
        counts[tile] = n


@ti.func
def _nearest_in_list(qs: ti.template(), lists: ti.template(), keys: ti.template(), tile: ti.i32, n: ti.i32,
                     d: vec3d, tmin: ti.f64, tmax: ti.f64):
    """Nearest hit among the tile's candidates (same rectangle test as _test_cell, with the
    per-frame constants: t = plane / (n . d), a = a0 + t (u . d), b = b0 + t (v . d))."""
    best, sid = tmax, -1
    for k in range(n):
        if keys[tile, k] >= best:
            break
        j = lists[tile, k]
        den = qs[j, QS_N] * d[0] + qs[j, QS_N + 1] * d[1] + qs[j, QS_N + 2] * d[2]
        if ti.abs(den) > 1e-12:
            t = qs[j, QS_PLANE] / den
            if t > tmin and t < best:
                a = qs[j, QS_A0] + t * (qs[j, QS_U] * d[0] + qs[j, QS_U + 1] * d[1] + qs[j, QS_U + 2] * d[2])
                b = qs[j, QS_B0] + t * (qs[j, QS_V] * d[0] + qs[j, QS_V + 1] * d[1] + qs[j, QS_V + 2] * d[2])
                if (a >= -EDGE_EPS_M and a <= qs[j, QS_SIZE] + EDGE_EPS_M
                        and b >= -EDGE_EPS_M and b <= qs[j, QS_SIZE + 1] + EDGE_EPS_M):
                    best, sid = t, ti.cast(qs[j, QS_ID], ti.i32)
    return best, sid


@ti.kernel
def render_tiled(geo: ti.types.ndarray(dtype=ti.f64, ndim=2), texf: ti.types.ndarray(dtype=ti.f32, ndim=2),
                 texi: ti.types.ndarray(dtype=ti.i32, ndim=2), cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 items: ti.types.ndarray(dtype=ti.i32, ndim=1), skip: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 gridf: ti.types.ndarray(dtype=ti.f64, ndim=1), gridi: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 qs: ti.types.ndarray(dtype=ti.f64, ndim=2), lists: ti.types.ndarray(dtype=ti.i32, ndim=2),
                 keys: ti.types.ndarray(dtype=ti.f64, ndim=2), counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 order: ti.types.ndarray(dtype=ti.i32, ndim=1), rays_c: ti.types.ndarray(dtype=ti.f32, ndim=2),
                 pose: ti.types.ndarray(dtype=ti.f64, ndim=1), shading: ti.types.ndarray(dtype=ti.f32, ndim=1),
                 max_range: ti.f64, seed: ti.i32, colour: ti.template(),
                 out: ti.types.ndarray(dtype=ti.u8, ndim=1)):
    """Fused camera pass over the ray table (unit rays in C), visited in tile order.

    order[i] = ray (pixel) index of the i-th ray in tile order (tile = i >> TILE_SHIFT).
    pose = R_GC row-major (9) + p_GC (3). shading = [pixel_angle_rad, light xyz, ambient, sky rgb,
    exposure, read_sigma_dn, shot_gain, vignette]. Output: mono (P,) or BGR (P*3,) uint8, indexed
    by ray. DN = 255 * exposure * vignette(theta) * albedo * (ambient + (1 - ambient) |n . light|)
    + noise, noise ~ N(0, read_sigma^2 + shot_gain * DN).
    """
    for i in range(order.shape[0]):
        pix = order[i]
        if pix >= 0:
            _render_ray(geo, texf, texi, cell_start, items, skip, gridf, gridi, qs, lists, keys, counts,
                        rays_c, pose, shading, max_range, seed, colour, out, i >> TILE_SHIFT, pix)


@ti.func
def _render_ray(geo: ti.template(), texf: ti.template(), texi: ti.template(), cell_start: ti.template(),
                items: ti.template(), skip: ti.template(), gridf: ti.template(), gridi: ti.template(),
                qs: ti.template(), lists: ti.template(), keys: ti.template(), counts: ti.template(),
                rays_c: ti.template(), pose: ti.template(), shading: ti.template(), max_range: ti.f64,
                seed: ti.i32, colour: ti.template(), out: ti.template(), tile: ti.i32, pix: ti.i32):
    """One pixel of render_tiled: trace (tile list or grid walk), shade, noise, write."""
    o = vec3d(pose[9], pose[10], pose[11])
    light = vec3d(shading[1], shading[2], shading[3])
    cap = lists.shape[1]
    dc = vec3d(rays_c[pix, 0], rays_c[pix, 1], rays_c[pix, 2])
    d = _rotate(pose, dc)
    d = d / d.norm()
    t, q = max_range, -1
    n = counts[tile]
    if n > cap:
        t, q = trace(geo, cell_start, items, skip, gridf, gridi, o, d, 1e-6, max_range)
    else:
        t, q = _nearest_in_list(qs, lists, keys, tile, n, d, 1e-6, max_range)
    rad = vec3f(shading[5], shading[6], shading[7])
    if q >= 0:
        alb, _cosi = shade_hit(geo, texf, texi, q, o, d, t, shading[0])
        lam = ti.cast(ti.abs(_row3(geo, q, 9).dot(light)), ti.f32)
        rad = alb * (shading[4] + (1.0 - shading[4]) * lam)
    cz = ti.cast(dc[2] / dc.norm(), ti.f32)
    gain = 255.0 * shading[8] * ((1.0 - shading[11]) + shading[11] * cz * cz * cz * cz)
    if ti.static(colour):
        for c in ti.static(range(3)):
            dn = rad[2 - c] * gain  # BGR order
            sig = ti.sqrt(shading[9] * shading[9] + shading[10] * ti.max(dn, 0.0))
            out[pix * 3 + c] = _to_dn(dn + sig * _gauss(pix, c, seed))
    else:
        dn = (0.299 * rad[0] + 0.587 * rad[1] + 0.114 * rad[2]) * gain
        sig = ti.sqrt(shading[9] * shading[9] + shading[10] * ti.max(dn, 0.0))
        out[pix] = _to_dn(dn + sig * _gauss(pix, 0, seed))
