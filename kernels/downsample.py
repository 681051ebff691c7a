"""Per-scan voxel downsampling in one fused kernel (the map-insert set and the update subset).

Rule (identical to the NumPy reference r2live_ti.estimator.deskew.voxel_downsample_indices /
voxel_first_indices, exact integer arithmetic so that both give the same points bit for bit):

- fine voxel of point i: k = clip(floor(x * inv_fine), -2^20, 2^20 - 1) per axis (x f32 -> f64,
  inv_fine = 1 / voxel edge computed once in f64), packed into 21 bits per axis;
- sub-voxel position in integer units of 1/1024 voxel: f = floor((u - floor(u)) * 1024), u = x * inv;
- centroid test without division: with n points and sum S of f in the voxel, the representative
  is the point minimising |n f_i - S|^2 (int64, exact), ties -> the lowest index;
- coarse subset: among the kept points, the lowest index of every coarse voxel (inv_coarse).

Outputs are flags per input point (keep, coarse), so the host returns indices in ascending order.
Determinism: the order-dependent steps (claiming hash-table slots with the per-voxel sums, the
per-voxel minimum) run serialized in input order (cheap compiled loops, no atomics); the per-point
work runs in parallel. Integer arithmetic makes the result independent of rounding modes.

Storage (owned by r2live_ti.map.downsample.VoxelDownsampler, grown geometrically): per-point
scratch (N), per-voxel accumulators indexed by a dense voxel id (<= N; small and cache friendly)
and a hash table key -> id of T = 2^ceil(log2(2N)) slots, all reused between scans. They travel as
two flat arrays (layout: `work_sizes`), and the two output flags as one u8 array: each array
argument costs Taichi's launch ~5-30 us of Python, and the kernel had 15 of them (select on an
Avia scan of 19k points: ~10 % less CPU with the 4 arguments and the u8 flags).
"""
import taichi as ti

from .voxel_hash import nd_f32_2, nd_i32_1

EMPTY = -1
FRAC_BITS = 10
FRAC_SCALE = 1 << FRAC_BITS
KEY_BIAS = 1 << 20
I64_MAX = 9223372036854775807
I32_MAX = 2147483647

nd_i64_1 = ti.types.ndarray(dtype=ti.i64, ndim=1)
nd_i64_2 = ti.types.ndarray(dtype=ti.i64, ndim=2)
nd_u8_2 = ti.types.ndarray(dtype=ti.u8, ndim=2)


def work_sizes(cap: int, t_slots: int) -> tuple[int, int]:
    """Lengths of the i64 and i32 work arrays for `cap` points and a table of `t_slots` slots:
    i64 = [tab (T) | acc (4 cap) | best (cap) | key (cap) | d2 (cap)],
    i32 = [tabv (T) | frac (3 cap) | vid (cap) | first (cap) | ctr (2)]."""
    return t_slots + 7 * cap, t_slots + 5 * cap + 2


@ti.func
def voxel_key(pts: ti.template(), i: ti.i32, inv: ti.f64) -> ti.i64:
    """Packed voxel key (21 bits per axis, biased by 2^20) of point i for a voxel edge 1 / inv."""
    key = ti.i64(0)
    for a in ti.static(range(3)):
        k = ti.floor(ti.cast(pts[i, a], ti.f64) * inv)
        k = ti.min(ti.max(k, -float(KEY_BIAS)), float(KEY_BIAS - 1))
        key = (key << 21) | (ti.cast(k, ti.i64) + KEY_BIAS)
    return key


@ti.func
def slot_hash(key: ti.i64, tmask: ti.i32) -> ti.i32:
    h = ti.cast(key, ti.u64) * ti.u64(0x9E3779B97F4A7C15)
    h ^= h >> ti.u64(29)
    return ti.cast(h & ti.cast(tmask, ti.u64), ti.i32)


@ti.func
def claim(w64: ti.template(), w32: ti.template(), tmask: ti.i32, key: ti.i64, c_ctr: ti.i32) -> ti.i32:
    """Dense id (0, 1, ... in order of first appearance) of `key`; a new key claims a slot of the
    table (w64[0:T] keys, w32[0:T] ids; linear probing) and the next id from the counter
    w32[c_ctr]. Serial use only."""
    s = slot_hash(key, tmask)
    for _ in range(tmask + 1):
        if w64[s] == EMPTY or w64[s] == key:
            break
        s = (s + 1) & tmask
    if w64[s] == EMPTY:
        w64[s] = key
        w32[s] = w32[c_ctr]
        w32[c_ctr] += 1
    return w32[s]


@ti.kernel
def downsample(pts: nd_f32_2, n: ti.i32, inv_fine: ti.f64, inv_coarse: ti.f64, fine: ti.i32, coarse: ti.i32,
               w64: nd_i64_1, w32: nd_i32_1, tmask: ti.i32, cap: ti.i32, flags: nd_u8_2, serial: ti.template()):
    """flags (u8, 0 / 1: the host reads them as bool, whose nonzero scan is ~5x faster than an
    int32 one's) [0, i] = 1 for the fine representatives (every point when `fine` is 0); [1, i] = 1
    for the coarse subset of them (= flags[0] when `coarse` is 0). The work arrays (`work_sizes`)
    hold a table of tmask + 1 >= 2n slots and per-point / per-voxel scratch of cap >= n rows.
    Serial stages visit the points in input order, so "first" means the lowest index and no
    atomics are needed there. `serial` (compile-time) runs the per-point stages serialized too:
    one thread and no task hand-offs, the faster choice on a CPU shared with other work. Same
    result either way."""
    T = tmask + 1
    o_acc, o_best, o_key, o_d2 = T, T + 4 * cap, T + 5 * cap, T + 6 * cap          # in w64
    o_frac, o_vid, o_first, c_ctr = T, T + 3 * cap, T + 4 * cap, T + 5 * cap       # in w32
    ti.loop_config(serialize=serial)
    for s in range(T):  # 0. clear the table
        w64[s] = EMPTY
    ti.loop_config(serialize=serial)
    for i in range(n):  # 1. fine keys and sub-voxel integer positions
        w64[o_key + i] = voxel_key(pts, i, inv_fine)
        for a in ti.static(range(3)):
            u = ti.cast(pts[i, a], ti.f64) * inv_fine
            w32[o_frac + 3 * i + a] = ti.cast(ti.floor((u - ti.floor(u)) * FRAC_SCALE), ti.i32)
    w32[c_ctr] = 0
    ti.loop_config(serialize=True)
    for i in range(n):  # 2. dense voxel ids in input order; integer sums and counts per voxel
        before = w32[c_ctr]
        v = claim(w64, w32, tmask, w64[o_key + i], c_ctr)
        if w32[c_ctr] > before:
            for a in ti.static(range(4)):
                w64[o_acc + 4 * v + a] = 0
            w64[o_best + v] = ti.i64(I64_MAX)
        w32[o_vid + i] = v
        for a in ti.static(range(3)):
            w64[o_acc + 4 * v + a] += ti.cast(w32[o_frac + 3 * i + a], ti.i64)
        w64[o_acc + 4 * v + 3] += 1
    ti.loop_config(serialize=serial)
    for i in range(n):  # 3. n^2 |f - centroid|^2 per point
        v = w32[o_vid + i]
        c = w64[o_acc + 4 * v + 3]
        e = ti.i64(0)
        for a in ti.static(range(3)):
            d = c * ti.cast(w32[o_frac + 3 * i + a], ti.i64) - w64[o_acc + 4 * v + a]
            e += d * d
        w64[o_d2 + i] = e
    ti.loop_config(serialize=True)
    for i in range(n):  # 4. the lowest index reaching the minimum (strict <, ascending i)
        v = w32[o_vid + i]
        if w64[o_d2 + i] < w64[o_best + v]:
            w64[o_best + v] = w64[o_d2 + i]
            w32[o_first + v] = i
    ti.loop_config(serialize=serial)
    for i in range(n):  # 5. fine flags; coarse keys of the kept points
        k = 1 if fine == 0 or w32[o_first + w32[o_vid + i]] == i else 0
        flags[0, i] = ti.cast(k, ti.u8)
        flags[1, i] = ti.cast(k, ti.u8)
        if coarse != 0 and k == 1:
            w64[o_key + i] = voxel_key(pts, i, inv_coarse)
    ti.loop_config(serialize=serial)
    for s in range(T):  # 6. the coarse pass reuses the table
        if coarse != 0:
            w64[s] = EMPTY
    ti.loop_config(serialize=True)
    for i in range(n):  # 7. the kept point that creates a coarse id is its voxel's first one
        if coarse != 0 and flags[0, i] == 1:
            before = w32[c_ctr]
            claim(w64, w32, tmask, w64[o_key + i], c_ctr)
            flags[1, i] = ti.cast(1 if w32[c_ctr] > before else 0, ti.u8)


nd_f64_1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
nd_f64_2 = ti.types.ndarray(dtype=ti.f64, ndim=2)


@ti.kernel
def deskew(pts: nd_f64_2, t: nd_f64_1, n: ti.i32, t0: nd_f64_1, per: nd_f64_2, K: ti.i32, out: nd_f64_2,
           serial: ti.template()):
    """Motion compensation to the scan end (reference: r2live_ti.estimator.deskew.deskew_points).

    Step k of point i: the last t0[k] <= t[i] (clamped to 0..K-1), tau = t[i] - t0[k]; per[k] =
    [M (9, row-major), w (3), c_p (3), c_v (3), c_a (3)] from deskew_table; out = M Exp(w tau) x
    + c_p + c_v tau + c_a tau^2, with Exp applied by Rodrigues on the vector (f64). `serial` as in
    `downsample`."""
    ti.loop_config(serialize=serial)
    for i in range(n):
        lo, hi = 0, K  # first index with t0 > t[i]
        while lo < hi:
            mid = (lo + hi) // 2
            if t0[mid] <= t[i]:
                lo = mid + 1
            else:
                hi = mid
        k = ti.min(ti.max(lo - 1, 0), K - 1)
        tau = t[i] - t0[k]
        r = ti.Vector([per[k, 9], per[k, 10], per[k, 11]]) * tau
        x = ti.Vector([pts[i, 0], pts[i, 1], pts[i, 2]])
        t2 = r.dot(r)
        A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        if t2 >= 1e-4:
            th = ti.sqrt(t2)
            A = ti.sin(th) / th
            B = (1.0 - ti.cos(th)) / t2
        c1 = r.cross(x)
        q = x + A * c1 + B * r.cross(c1)
        for a in ti.static(range(3)):
            out[i, a] = (per[k, 3 * a] * q[0] + per[k, 3 * a + 1] * q[1] + per[k, 3 * a + 2] * q[2]
                         + per[k, 12 + a] + per[k, 15 + a] * tau + per[k, 18 + a] * tau * tau)
