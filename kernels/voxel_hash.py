"""Voxel hash map kernels: open addressing (fixed-stride probing) over dense arrays, plus a voxel pool.

Storage (allocated once by its owner, r2live_ti.map.voxel_map.TaichiVoxelMap, as ti.ndarray):
- table, T slots (a power of two >= 2 x capacity): tab (T, 4) i32 = voxel key (3) and value: the
  voxel's pool index when live, EMPTY (-1) or TOMB (-2); one 16-byte row per probe. hash_key
  gives each block of 4 x 4 x 4 voxels 64 consecutive slots (1 KB), the voxel's offset in the
  block picking the slot, so a voxel's face neighbours mostly share its cache lines (the fused
  pass resolves 7 voxels per run of points: its CPU -14 % on a synthetic room, -3 % on a real
  Avia scan, against a hash of the whole key with probing by 1).
  Collisions probe in steps of PROBE_STEP = 65 slots (odd: every slot is visited), i.e. to the
  next block's range: a colliding block moves as a whole instead of piling onto its
  neighbours' slots as linear probing by 1 would (measured at load 0.5, surfaces and filled
  blobs: 1.5 probes per insert, as the whole-key hash; a lattice of every 4th voxel, which uses
  one slot in 64 of each block, 17);
- pool, C = capacity voxels: pcount (C,) i32, ppts the points, (C * N, 3) f32 or (C * N,) f32
  3-vectors (nd_pool: either layout; voxel p owns rows p * N .. p * N + pcount[p] - 1, in slot
  order), pkey (C, 3) i32, palive (C,) i32, pmark (C,) i32 (eviction scratch), pfree (C,) i32
  stack of free indices;
- ctr (numpy i32, CTR_LEN): the counters below, carried between calls by the owner.

Determinism: the only order-dependent steps (claiming table slots and pool indices, returning
evicted pool indices to the free stack) run in serialized loops, in a fixed order (batch voxels in
ascending key order; pool indices ascending), so the layout, and not only the content, is a
deterministic function of the calls. Filling points runs in parallel over voxels, each voxel's
points in input order by one thread.

Tombstones: eviction marks a table slot TOMB (lookups probe past it; a later claim of an absent
key reuses the first tombstone of its probe chain). The owner calls `rebuild_table` (re-hash the
live pool voxels in pool order) when live + tombstones grow past its threshold.
"""
import taichi as ti

EMPTY = -1
TOMB = -2
BLK = 2            # hash blocks of 2^BLK voxels per axis (see the module doc)
PROBE_STEP = 65    # probe stride: one block (2^(3 BLK) slots) + 1

# counters in ctr (i32 array)
C_LIVE = 0        # live voxels
C_FREE_TOP = 1    # number of entries on the free stack
C_TOMB = 2        # tombstones in the table
C_INSERTED = 3    # points stored by the last insert
C_DROPPED = 4     # points of the last insert dropped because no voxel could be claimed
C_NEW = 5         # voxels created by the last insert
C_EVICTED = 6     # voxels evicted by the last evict call
CTR_LEN = 8

nd_i32_1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
nd_i32_2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
nd_f32_2 = ti.types.ndarray(dtype=ti.f32, ndim=2)
nd_f32_3 = ti.types.ndarray(dtype=ti.f32, ndim=3)
nd_f64_1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
nd_f64_2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
# The point pool, either layout: (C * N, 3) f32 or (C * N,) f32 3-vectors (ti.Vector.ndarray(3, ti.f32,
# (C * N,))). The kernels specialise on it; with 3-vectors a row is one index computation and the
# kNN candidate loop takes two rows per iteration (fused pass CPU -4 to -5 %, same results).
nd_pool = ti.types.ndarray()

OFFSETS_7 = ((0, 0, 0), (-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))
OFFSETS_27 = OFFSETS_7 + tuple((i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                               if (i, j, k) not in OFFSETS_7)


@ti.func
def pool_row(ppts: ti.template(), i):
    """Pool row i as an f32 3-vector (either pool layout, see nd_pool)."""
    v = ti.Vector([0.0, 0.0, 0.0], ti.f32)
    if ti.static(len(ppts.element_shape()) == 1):
        v = ppts[i]
    else:
        v = ti.Vector([ppts[i, 0], ppts[i, 1], ppts[i, 2]])
    return v


@ti.func
def pool_set(ppts: ti.template(), i, x: ti.f32, y: ti.f32, z: ti.f32):
    if ti.static(len(ppts.element_shape()) == 1):
        ppts[i] = ti.Vector([x, y, z], ti.f32)
    else:
        ppts[i, 0], ppts[i, 1], ppts[i, 2] = x, y, z


@ti.func
def hash_key(kx: ti.i32, ky: ti.i32, kz: ti.i32, tmask: ti.i32) -> ti.i32:
    """Home slot of a voxel key in a table of tmask + 1 (a power of two, >= 64) slots: the hashed
    block key (kx, ky, kz) >> BLK in the high bits, the voxel's offset in its block in the low."""
    h = (ti.cast(kx >> BLK, ti.u32) * ti.u32(73856093)) ^ (ti.cast(ky >> BLK, ti.u32) * ti.u32(19349669)) \
        ^ (ti.cast(kz >> BLK, ti.u32) * ti.u32(83492791))
    h ^= h >> ti.u32(15)
    m = (1 << BLK) - 1
    local = ti.cast(((kx & m) << (2 * BLK)) | ((ky & m) << BLK) | (kz & m), ti.u32)
    return ti.cast(((h << ti.u32(3 * BLK)) | local) & ti.cast(tmask, ti.u32), ti.i32)


@ti.func
def find_slot(tab: ti.template(), tmask: ti.i32, kx: ti.i32, ky: ti.i32, kz: ti.i32) -> ti.i32:
    """Table slot holding the live voxel (kx, ky, kz), or -1 (probes past tombstones)."""
    s = hash_key(kx, ky, kz, tmask)
    found = -1
    for _ in range(tmask + 1):
        v = tab[s, 3]
        if v == EMPTY:
            break
        if v >= 0 and tab[s, 0] == kx and tab[s, 1] == ky and tab[s, 2] == kz:
            found = s
            break
        s = (s + PROBE_STEP) & tmask
    return found


@ti.func
def find_voxel(tab: ti.template(), tmask: ti.i32, kx: ti.i32, ky: ti.i32, kz: ti.i32) -> ti.i32:
    """Pool index of the live voxel (kx, ky, kz), or -1."""
    s = find_slot(tab, tmask, kx, ky, kz)
    found = -1
    if s >= 0:
        found = tab[s, 3]
    return found


@ti.func
def claim_slot(tab: ti.template(), tmask: ti.i32, kx: ti.i32, ky: ti.i32, kz: ti.i32):
    """(slot, existed, reused_tomb): the key's live slot, or the slot to claim for it (the first
    tombstone of its probe chain, else the empty slot that ends the chain). Serial use only."""
    s = hash_key(kx, ky, kz, tmask)
    first_tomb = -1
    slot = -1
    existed = 0
    for _ in range(tmask + 1):
        v = tab[s, 3]
        if v == EMPTY:
            slot = s
            break
        if v == TOMB:
            if first_tomb < 0:
                first_tomb = s
        elif tab[s, 0] == kx and tab[s, 1] == ky and tab[s, 2] == kz:
            slot = s
            existed = 1
            break
        s = (s + PROBE_STEP) & tmask
    reused = 0
    if existed == 0 and first_tomb >= 0:
        slot = first_tomb
        reused = 1
    return slot, existed, reused


@ti.kernel
def insert_batch(tab: nd_i32_2, pcount: nd_i32_1,
                 ppts: nd_pool, pkey: nd_i32_2, palive: nd_i32_1, pfree: nd_i32_1,
                 bpts: nd_f32_2, bkeys: nd_i32_2, boffs: nd_i32_1, slot_of: nd_i32_1,
                 ctr: nd_i32_1, tmask: ti.i32, n_slots: ti.i32, live_limit: ti.i32, min_d2: ti.f64):
    """Insert points grouped by voxel (bkeys ascending, voxel u owns bpts[boffs[u]:boffs[u+1]]).

    Step 1 (serial, batch order): find or claim each voxel; a new voxel takes the top pool index
    of the free stack; none is created once `live_limit` voxels are live (slot_of = -1).
    Step 2 (parallel over voxels): append each point unless the voxel is full or the point lies
    closer than sqrt(min_d2) to a point stored in the voxel (first come, first kept).
    """
    ctr[C_INSERTED] = 0
    ctr[C_DROPPED] = 0
    ctr[C_NEW] = 0
    ti.loop_config(serialize=True)
    for u in range(bkeys.shape[0]):  # 1. claim voxels
        kx, ky, kz = bkeys[u, 0], bkeys[u, 1], bkeys[u, 2]
        s, existed, reused = claim_slot(tab, tmask, kx, ky, kz)
        if existed == 1:
            slot_of[u] = tab[s, 3]
        elif ctr[C_LIVE] >= live_limit or ctr[C_FREE_TOP] <= 0 or s < 0:
            slot_of[u] = -1
        else:
            ctr[C_FREE_TOP] -= 1
            pi = pfree[ctr[C_FREE_TOP]]
            tab[s, 0], tab[s, 1], tab[s, 2], tab[s, 3] = kx, ky, kz, pi
            pkey[pi, 0], pkey[pi, 1], pkey[pi, 2] = kx, ky, kz
            palive[pi] = 1
            pcount[pi] = 0
            ctr[C_LIVE] += 1
            ctr[C_NEW] += 1
            ctr[C_TOMB] -= reused
            slot_of[u] = pi
    for u in range(bkeys.shape[0]):  # 2. fill points
        pi = slot_of[u]
        lo, hi = boffs[u], boffs[u + 1]
        if pi < 0:
            ti.atomic_add(ctr[C_DROPPED], hi - lo)
        else:
            cnt = pcount[pi]
            base = pi * n_slots
            added = 0
            for i in range(lo, hi):
                if cnt < n_slots:
                    px, py, pz = ti.f64(bpts[i, 0]), ti.f64(bpts[i, 1]), ti.f64(bpts[i, 2])
                    keep = 1
                    for j in range(cnt):
                        q = pool_row(ppts, base + j)
                        dx = ti.f64(q[0]) - px
                        dy = ti.f64(q[1]) - py
                        dz = ti.f64(q[2]) - pz
                        if dx * dx + dy * dy + dz * dz < min_d2:
                            keep = 0
                            break
                    if keep == 1:
                        pool_set(ppts, base + cnt, bpts[i, 0], bpts[i, 1], bpts[i, 2])
                        cnt += 1
                        added += 1
            pcount[pi] = cnt
            ti.atomic_add(ctr[C_INSERTED], added)


@ti.kernel
def mark_far(pkey: nd_i32_2, palive: nd_i32_1, pmark: nd_i32_1, ctr: nd_i32_1,
             voxel_size_m: ti.f64, sx: ti.f64, sy: ti.f64, sz: ti.f64, radius_m: ti.f64):
    """Mark live pool voxels whose centre is farther than radius_m from the sensor (sx, sy, sz)."""
    ctr[C_EVICTED] = 0
    r2 = radius_m * radius_m
    for pi in range(pkey.shape[0]):
        if palive[pi] == 1:
            dx = (ti.f64(pkey[pi, 0]) + 0.5) * voxel_size_m - sx
            dy = (ti.f64(pkey[pi, 1]) + 0.5) * voxel_size_m - sy
            dz = (ti.f64(pkey[pi, 2]) + 0.5) * voxel_size_m - sz
            if dx * dx + dy * dy + dz * dz > r2:
                pmark[pi] = 1
                ti.atomic_add(ctr[C_EVICTED], 1)


@ti.kernel
def mark_keys(tab: nd_i32_2, pmark: nd_i32_1, ctr: nd_i32_1,
              keys: nd_i32_2, tmask: ti.i32):
    """Mark the live voxels listed in keys (M, 3) for eviction (absent keys are ignored)."""
    ctr[C_EVICTED] = 0
    for i in range(keys.shape[0]):
        pi = find_voxel(tab, tmask, keys[i, 0], keys[i, 1], keys[i, 2])
        if pi >= 0:
            if ti.atomic_max(pmark[pi], 1) == 0:
                ti.atomic_add(ctr[C_EVICTED], 1)


@ti.kernel
def evict_marked(tab: nd_i32_2, pcount: nd_i32_1,
                 pkey: nd_i32_2, palive: nd_i32_1, pmark: nd_i32_1, pfree: nd_i32_1,
                 ctr: nd_i32_1, tmask: ti.i32):
    """Evict marked pool voxels: tombstone their table slots (parallel), then push their pool
    indices on the free stack in ascending order (serial) and clear the marks."""
    for pi in range(pkey.shape[0]):
        if pmark[pi] == 1:
            s = find_slot(tab, tmask, pkey[pi, 0], pkey[pi, 1], pkey[pi, 2])
            if s >= 0:
                tab[s, 3] = TOMB
            palive[pi] = 0
            pcount[pi] = 0
    ti.loop_config(serialize=True)
    for pi in range(pkey.shape[0]):
        if pmark[pi] == 1:
            pfree[ctr[C_FREE_TOP]] = pi
            ctr[C_FREE_TOP] += 1
            ctr[C_LIVE] -= 1
            ctr[C_TOMB] += 1
            pmark[pi] = 0


@ti.kernel
def rebuild_table(tab: nd_i32_2, pkey: nd_i32_2,
                  palive: nd_i32_1, ctr: nd_i32_1, tmask: ti.i32):
    """Clear the table and re-hash every live pool voxel, in pool order (drops all tombstones)."""
    for s in range(tmask + 1):
        tab[s, 3] = EMPTY
    ti.loop_config(serialize=True)
    for pi in range(pkey.shape[0]):
        if palive[pi] == 1:
            kx, ky, kz = pkey[pi, 0], pkey[pi, 1], pkey[pi, 2]
            s, existed, reused = claim_slot(tab, tmask, kx, ky, kz)
            tab[s, 0], tab[s, 1], tab[s, 2], tab[s, 3] = kx, ky, kz, pi
    ctr[C_TOMB] = 0


@ti.kernel
def reset_pool(pcount: nd_i32_1, palive: nd_i32_1, pmark: nd_i32_1, pfree: nd_i32_1,
               tab: nd_i32_2, ctr: nd_i32_1):
    """Empty map: every pool index free (pops give 0, 1, 2, ...), every table slot EMPTY."""
    n = pcount.shape[0]
    for pi in range(n):
        pcount[pi] = 0
        palive[pi] = 0
        pmark[pi] = 0
        pfree[pi] = n - 1 - pi
    for s in range(tab.shape[0]):
        tab[s, 3] = EMPTY
    for c in range(ctr.shape[0]):
        ctr[c] = 0
    ctr[C_FREE_TOP] = n


@ti.func
def box_gap2(qx: ti.f64, qy: ti.f64, qz: ti.f64, kx: ti.i32, ky: ti.i32, kz: ti.i32,
             voxel_size_m: ti.f64, ox: ti.i32, oy: ti.i32, oz: ti.i32) -> ti.f64:
    """Squared distance from q (in voxel k) to the neighbour voxel k + o (o in {-1, 0, 1}^3)."""
    g2 = ti.f64(0.0)
    q = ti.Vector([qx, qy, qz])
    k = ti.Vector([kx, ky, kz])
    o = ti.Vector([ox, oy, oz])
    for a in ti.static(range(3)):
        g = ti.f64(0.0)
        if o[a] == -1:
            g = q[a] - ti.f64(k[a]) * voxel_size_m
        elif o[a] == 1:
            g = ti.f64(k[a] + 1) * voxel_size_m - q[a]
        g2 += g * g
    return g2


@ti.func
def insert_topk(d2: ti.f32, idx: ti.i32, bd, bi, K: ti.template()):
    """Insert candidate (d2, idx) into the sorted top-K (bd f32, bi): stable and branchless past
    the one test against the K-th distance (equal distances keep the earlier candidate)."""
    if d2 < bd[K - 1]:
        for r in ti.static(range(K - 1, 0, -1)):
            up = bd[r - 1] > d2
            here = bd[r] > d2
            bd[r] = ti.select(up, bd[r - 1], ti.select(here, d2, bd[r]))
            bi[r] = ti.select(up, bi[r - 1], ti.select(here, idx, bi[r]))
        here0 = bd[0] > d2
        bd[0] = ti.select(here0, d2, bd[0])
        bi[0] = ti.select(here0, idx, bi[0])
    return bd, bi


@ti.func
def merge_pool_voxel(pcount: ti.template(), ppts: ti.template(), pi, n_slots: ti.i32,
                     fx: ti.f32, fy: ti.f32, fz: ti.f32, bd, bi, K: ti.template()):
    """Merge the points of pool voxel `pi` into the sorted top-K (bd f32, bi) of the f32 query
    (fx, fy, fz), in slot order; returns the new pair. With the 3-vector pool two rows per
    iteration (with the (C * N, 3) layout that unrolling measured slower, so it keeps one)."""
    base = pi * n_slots
    cnt = pcount[pi]
    if ti.static(len(ppts.element_shape()) == 1):
        for jj in range(cnt >> 1):
            j = base + 2 * jj
            qa, qb = ppts[j], ppts[j + 1]
            ax, ay, az = qa[0] - fx, qa[1] - fy, qa[2] - fz
            bx, by, bz = qb[0] - fx, qb[1] - fy, qb[2] - fz
            da = ax * ax + ay * ay + az * az
            db = bx * bx + by * by + bz * bz
            bd, bi = insert_topk(da, j, bd, bi, K)
            bd, bi = insert_topk(db, j + 1, bd, bi, K)
        if cnt & 1:
            j = base + cnt - 1
            q = ppts[j]
            dx, dy, dz = q[0] - fx, q[1] - fy, q[2] - fz
            bd, bi = insert_topk(dx * dx + dy * dy + dz * dz, j, bd, bi, K)
    else:
        for j in range(base, base + cnt):
            dx = ppts[j, 0] - fx
            dy = ppts[j, 1] - fy
            dz = ppts[j, 2] - fz
            bd, bi = insert_topk(dx * dx + dy * dy + dz * dz, j, bd, bi, K)
    return bd, bi


@ti.func
def scan_voxel(tab: ti.template(), pcount: ti.template(), ppts: ti.template(), tmask: ti.i32,
               n_slots: ti.i32, voxel_size_m: ti.f64, qx: ti.f64, qy: ti.f64, qz: ti.f64,
               kx: ti.i32, ky: ti.i32, kz: ti.i32, ox: ti.i32, oy: ti.i32, oz: ti.i32,
               max_d2: ti.f64, bd, bi, K: ti.template()):
    """Merge the points of voxel k + o into the sorted top-K (bd f32, bi); returns the new pair.

    Candidate distances are f32 (the stored points are f32; ~20 % faster than f64): d2 of the
    f32 query and point, exactly as the NumPy reference ranks them."""
    lim = ti.min(ti.f64(bd[K - 1]), max_d2)
    if box_gap2(qx, qy, qz, kx, ky, kz, voxel_size_m, ox, oy, oz) <= lim:
        pi = find_voxel(tab, tmask, kx + ox, ky + oy, kz + oz)
        if pi >= 0:
            bd, bi = merge_pool_voxel(pcount, ppts, pi, n_slots, ti.f32(qx), ti.f32(qy), ti.f32(qz), bd, bi, K)
    return bd, bi


@ti.func
def knn_topk(tab: ti.template(), pcount: ti.template(), ppts: ti.template(), tmask: ti.i32,
             n_slots: ti.i32, voxel_size_m: ti.f64, qx: ti.f64, qy: ti.f64, qz: ti.f64,
             max_d2: ti.f64, K: ti.template(), NB: ti.template()):
    """The K nearest stored points to q among its voxel and NB - 1 neighbours (NB = 7 or 27).

    Returns (d2 (K,) f32 ascending, padded with 3e38; idx (K,) i32 = pool row p * N + slot, -1
    padded). Exact over that candidate set: a neighbour voxel is skipped only when its box lies
    farther than the current K-th distance or than max_d2 (its points could not change the
    outcome: the caller rejects a point whose K-th neighbour lies beyond max_d2). Ties keep the
    earlier candidate (own voxel first, then the neighbour order of OFFSETS_7 / OFFSETS_27).
    """
    bd = ti.Vector([3e38] * K, ti.f32)
    bi = ti.Vector([-1] * K, ti.i32)
    kx = ti.cast(ti.floor(qx / voxel_size_m), ti.i32)
    ky = ti.cast(ti.floor(qy / voxel_size_m), ti.i32)
    kz = ti.cast(ti.floor(qz / voxel_size_m), ti.i32)
    if ti.static(NB == 7):
        for o in ti.static(range(7)):
            bd, bi = scan_voxel(tab, pcount, ppts, tmask, n_slots, voxel_size_m, qx, qy, qz, kx, ky, kz,
                                OFFSETS_7[o][0], OFFSETS_7[o][1], OFFSETS_7[o][2], max_d2, bd, bi, K)
    else:
        offsets = ti.Matrix(OFFSETS_27, ti.i32)
        for o in range(27):  # a dynamic loop: unrolling 27 voxels made compiles take minutes
            bd, bi = scan_voxel(tab, pcount, ppts, tmask, n_slots, voxel_size_m, qx, qy, qz, kx, ky, kz,
                                offsets[o, 0], offsets[o, 1], offsets[o, 2], max_d2, bd, bi, K)
    return bd, bi


@ti.kernel
def knn_query(tab: nd_i32_2, pcount: nd_i32_1, ppts: nd_pool,
              queries: nd_f32_2, out_d: nd_f64_2, out_p: nd_f32_3, tmask: ti.i32, n_slots: ti.i32,
              voxel_size_m: ti.f64, K: ti.template(), NB: ti.template()):
    """kNN of each query: out_d (M, K) distances (m, inf padded), out_p (M, K, 3) (nan padded)."""
    for i in range(queries.shape[0]):
        bd, bi = knn_topk(tab, pcount, ppts, tmask, n_slots, voxel_size_m,
                          ti.f64(queries[i, 0]), ti.f64(queries[i, 1]), ti.f64(queries[i, 2]),
                          1e300, K, NB)
        for r in ti.static(range(K)):
            if bi[r] >= 0:
                out_d[i, r] = ti.sqrt(ti.f64(bd[r]))
                q = pool_row(ppts, bi[r])
                for a in ti.static(range(3)):
                    out_p[i, r, a] = q[a]
            else:
                out_d[i, r] = ti.math.inf
                for a in ti.static(range(3)):
                    out_p[i, r, a] = ti.math.nan
