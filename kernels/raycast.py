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
ranges); textures are f32. Texture kinds and formulas mirror r2live_ti/sim/textures.py exactly
(the NumPy reference; the parity test compares them).

Kernels: `cast_rays` (generic: origins + directions, used by the LiDAR) and `render_pinhole`
(fused camera pass: per-pixel ray table, pose, trace, shade, vignetting, sensor noise, uint8).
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


@ti.kernel
def render_pinhole(geo: ti.types.ndarray(dtype=ti.f64, ndim=2), texf: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   texi: ti.types.ndarray(dtype=ti.i32, ndim=2), cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1),
                   items: ti.types.ndarray(dtype=ti.i32, ndim=1), skip: ti.types.ndarray(dtype=ti.i32, ndim=1),
              gridf: ti.types.ndarray(dtype=ti.f64, ndim=1),
                   gridi: ti.types.ndarray(dtype=ti.i32, ndim=1), rays_c: ti.types.ndarray(dtype=ti.f32, ndim=2),
                   pose: ti.types.ndarray(dtype=ti.f64, ndim=1), shading: ti.types.ndarray(dtype=ti.f32, ndim=1),
                   max_range: ti.f64, seed: ti.i32, colour: ti.template(),
                   out: ti.types.ndarray(dtype=ti.u8, ndim=1)):
    """Fused camera pass over the pixel ray table (unit rays in C, row-major pixels).

    pose = R_GC row-major (9) + p_GC (3). shading = [pixel_angle_rad, light xyz, ambient, sky rgb,
    exposure, read_sigma_dn, shot_gain, vignette]. Output: mono (P,) or BGR (P*3,) uint8.
    DN = 255 * exposure * vignette(theta) * albedo * (ambient + (1 - ambient) |n . light|) + noise,
    noise ~ N(0, read_sigma^2 + shot_gain * DN).
    """
    o = vec3d(pose[9], pose[10], pose[11])
    light = vec3d(shading[1], shading[2], shading[3])
    for i in range(rays_c.shape[0]):
        dc = vec3d(rays_c[i, 0], rays_c[i, 1], rays_c[i, 2])
        d = vec3d(pose[0] * dc[0] + pose[1] * dc[1] + pose[2] * dc[2],
                  pose[3] * dc[0] + pose[4] * dc[1] + pose[5] * dc[2],
                  pose[6] * dc[0] + pose[7] * dc[1] + pose[8] * dc[2])
        d = d / d.norm()
        t, q = trace(geo, cell_start, items, skip, gridf, gridi, o, d, 1e-6, max_range)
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
                out[i * 3 + c] = _to_dn(dn + sig * _gauss(i, c, seed))
        else:
            dn = (0.299 * rad[0] + 0.587 * rad[1] + 0.114 * rad[2]) * gain
            sig = ti.sqrt(shading[9] * shading[9] + shading[10] * ti.max(dn, 0.0))
            out[i] = _to_dn(dn + sig * _gauss(i, 0, seed))
