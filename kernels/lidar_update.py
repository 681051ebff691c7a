"""Fused LiDAR point-to-plane pass: transform, kNN, plane fit, residual, Jacobian, weight, reduction.

One kernel launch per ESIKF iteration (`lidar_pass`). Per point p_I (IMU frame, f32):
1. p_G = R_GI p_I + p_GI (f64);
2. K nearest map points over the point's voxel and its neighbours (voxel_hash.knn_topk; with 7
   voxels the neighbourhood's pool indices are resolved once per run of points in the same voxel,
   knn7_cached, same result); reject when fewer than K are found within max_knn_dist_m;
3. plane fit in closed form: centroid c and covariance (1/K) sum (q - c)(q - c)^T, the smallest
   eigenvalue by Halley's iteration on the characteristic polynomial (no acos/cos: ~10 % of the
   pass), the other two from the deflated quadratic, and the smallest eigenvector from cross
   products of the rows of (C - lambda_min I), all f64 (no ti.sym_eig, which returned a wrong
   vector on a near-collinear patch); reject collinear (lambda_mid < min_eig_ratio lambda_max)
   and non-planar patches (lambda_min > max_eig_ratio lambda_mid, or a neighbour farther than
   plane_max_dist_m);
4. residual eq. (12): e = n^T (p_G - c), i.e. e = n . p_G + d with d = -n . c; the normal is
   oriented towards p_GI; reject |e| > max_residual_m;
5. weight w = 1/sigma^2, eq. (15): sigma^2 = F_p Sigma_n F_p^T with F_p = n^T R_GI and
   Sigma_n = s_r^2 b b^T + (rho s_b)^2 (I - b b^T) (b unit beam from the LiDAR origin o_I, rho the
   range), i.e. sigma^2 = s_r^2 cos^2 + (rho s_b)^2 sin^2 of the incidence angle, floored;
   with a Cauchy scale c > 0 the weight is w / (1 + e^2 w / c^2) (IRLS weight of the Cauchy
   loss at the current iterate: down-weights wrong associations, c in units of sigma);
6. Jacobian row (Appendix D, right perturbation): H = [-n^T R_GI [p_I]x, n^T] = [p_I x R^T n, n];
7. reduction: per chunk of points (one thread each) f64 partial sums of w H^T H (21 unique),
   w H^T e, count, w e^2 and rejection counts; then a parallel-over-entries, ordered sum over the
   chunks. The result (NSLOT f64) is written into the caller's io array, which also carries the
   parameters in (and the debug rows out): one device round trip, few launch arguments.

The chunking depends only on the number of points, so results are bitwise repeatable.
Taichi types a bare float literal as the default f32: every inexact literal here is ti.f64(...).
"""
import taichi as ti

from .voxel_hash import (OFFSETS_7, box_gap2, find_voxel, knn_topk, merge_pool_voxel, nd_f32_2, nd_f32_3,
                         nd_f64_1, nd_f64_2, nd_i32_1, nd_i32_2, nd_pool, pool_row)

# layout of the parameter array prm (f64)
P_R, P_T, P_O = 0, 9, 12            # R_GI row-major (9), p_GI (3), LiDAR origin in I (3)
P_VOXEL, P_MAXD2, P_PLANE = 15, 16, 17
P_MINRATIO, P_MAXRATIO = 18, 19
P_SR2, P_SB2, P_MAXRES, P_SIGFLOOR = 20, 21, 22, 23
P_ROBUST = 24                       # Cauchy scale c (in sigmas; 0 = plain least squares)
PRM_LEN = 25

# layout of the result array (f64)
R_A = 0          # 21 upper-triangular entries of A, row-major (i <= j)
R_B = 21         # 6 entries of b
R_COUNT = 27     # inliers
R_SQ = 28        # sum w e^2
R_REJ = 29       # 4 rejection counts: few_neighbours, degenerate, not_planar, gated
NSLOT = 33
DBG_LEN = 8      # debug row: reason, e, n (3), d, w, 0

# layout of the pass's one f64 in/out array io (one array argument instead of three: each costs
# Taichi's launch ~5-30 us of Python): prm (PRM_LEN) | result (NSLOT) | debug rows (M, DBG_LEN)
IO_RES = PRM_LEN
IO_DBG = PRM_LEN + NSLOT

TRI = tuple((i, j) for i in range(6) for j in range(i, 6))
HALLEY_MAX_IT = 64   # bound of the smallest-eigenvalue iteration (sym3_smallest_eig)
HALLEY_TOL = 1e-6    # its relative step tolerance (cubic convergence: ~1e-18 left)


@ti.func
def cubic_smallest_root(a: ti.f64, b: ti.f64, c: ti.f64) -> ti.f64:
    """Smallest root of x^3 - a x^2 + b x - c with real roots >= 0: Halley's iteration from 0
    (see sym3_smallest_eig)."""
    x = ti.f64(0.0)
    for _ in range(HALLEY_MAX_IT):
        px = ((x - a) * x + b) * x - c
        dp = (3.0 * x - 2.0 * a) * x + b
        if dp <= 0.0:
            break
        dx = 2.0 * px * dp / (2.0 * dp * dp - px * (6.0 * x - 2.0 * a))
        x -= dx
        if ti.abs(dx) <= ti.f64(HALLEY_TOL) * ti.abs(x):
            break
    return x


@ti.func
def sym3_smallest_eig(c00: ti.f64, c01: ti.f64, c02: ti.f64, c11: ti.f64, c12: ti.f64, c22: ti.f64):
    """Eigenvalues (ascending) of a symmetric positive semi-definite 3x3 matrix (a patch
    covariance) and the unit eigenvector of the smallest, f64, without trigonometric functions.

    1. The characteristic polynomial p(x) = x^3 - a x^2 + b x - c (a = trace, b = sum of the
       principal 2x2 minors, c = det) has the real roots lam0 <= lam1 <= lam2, all >= 0. On
       [0, lam0) p < 0, p' > 0 and p'' < 0 (lam0 <= a/3, the inflection point), so Halley's
       iteration from x = 0 climbs to lam0; it converges cubically for a simple root: 2-4 steps
       on planar patches (lam0 << lam1). It stops when a step is below HALLEY_TOL * x (the error
       left is then ~HALLEY_TOL^3 relative) or when p' <= 0 (a zero matrix, or a multiple
       smallest root, which the caller rejects as degenerate or not planar); HALLEY_MAX_IT bounds
       the linear convergence to a triple root.
    2. lam1, lam2 are the roots of the deflated quadratic x^2 - s x + r with s = a - lam0 and
       r = b - lam0 s (lam2 from the stable sign, lam1 = r / lam2).
    3. The eigenvector is the largest of the cross products of two rows of (C - lam0 I).

    ok = 0 when no eigenvector can be formed (all cross products zero: a zero matrix, exactly
    collinear points). Accuracy against np.linalg.eigh: ~1e-15 of lam2 for simple roots
    (17k real and 16k synthetic accepted patches; tests/test_lidar_update_kernel.py); a multiple
    root is as accurate as the polynomial allows: ~sqrt(eps) for lam1 = lam2 (a disc),
    ~cbrt(eps) for a triple root (an isotropic patch, rejected as not planar)."""
    a = c00 + c11 + c22
    b = c00 * c11 - c01 * c01 + c00 * c22 - c02 * c02 + c11 * c22 - c12 * c12
    c = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    lam0 = cubic_smallest_root(a, b, c)                               # 1. lam0
    s = a - lam0                                                      # 2. lam1, lam2
    r = b - lam0 * s
    lam2 = 0.5 * (s + ti.sqrt(ti.max(s * s - 4.0 * r, 0.0)))
    lam2 = ti.max(lam2, lam0)       # clamps keep the order where a triple root's rounding does not
    lam1 = lam0
    if lam2 > 0.0:
        lam1 = ti.min(ti.max(r / lam2, lam0), lam2)
    r0 = ti.Vector([c00 - lam0, c01, c02], ti.f64)                    # 3. eigenvector
    r1 = ti.Vector([c01, c11 - lam0, c12], ti.f64)
    r2 = ti.Vector([c02, c12, c22 - lam0], ti.f64)
    v01, v02, v12 = r0.cross(r1), r0.cross(r2), r1.cross(r2)
    n01, n02, n12 = v01.dot(v01), v02.dot(v02), v12.dot(v12)
    v, nv = v01, n01
    if n02 > nv:
        v, nv = v02, n02
    if n12 > nv:
        v, nv = v12, n12
    n = ti.Vector([0.0, 0.0, 1.0], ti.f64)
    ok = 0
    if nv > 0.0:
        n = v / ti.sqrt(nv)
        ok = 1
    return lam0, lam1, lam2, n, ok


@ti.func
def fit_patch(ppts: ti.template(), bi, K: ti.template()):
    """Centroid c, covariance (1/K) sum (q - c)(q - c)^T and the centred neighbours (K, 3) of the
    K neighbours (pool rows bi), f64."""
    dq = ti.Matrix.zero(ti.f64, K, 3)
    for r in ti.static(range(K)):
        q = pool_row(ppts, bi[r])
        for a in ti.static(range(3)):
            dq[r, a] = ti.f64(q[a])
    c = ti.Vector([0.0, 0.0, 0.0], ti.f64)
    for r in ti.static(range(K)):
        c += ti.Vector([dq[r, 0], dq[r, 1], dq[r, 2]])
    c /= K
    cov = ti.Matrix.zero(ti.f64, 3, 3)
    for r in ti.static(range(K)):
        d = ti.Vector([dq[r, 0], dq[r, 1], dq[r, 2]]) - c
        for a in ti.static(range(3)):
            dq[r, a] = d[a]
        cov += d.outer_product(d)
    cov /= K
    return c, cov, dq


@ti.func
def plane_max_dist(dq, n, K: ti.template()) -> ti.f64:
    """Largest |n . (q - c)| over the centred neighbours dq (K, 3)."""
    dmax = ti.f64(0.0)
    for r in ti.static(range(K)):
        dmax = ti.max(dmax, ti.abs(n[0] * dq[r, 0] + n[1] * dq[r, 1] + n[2] * dq[r, 2]))
    return dmax


@ti.func
def point_weight(pI, o, R, n, prm: ti.template()) -> ti.f64:
    """w = 1/sigma^2 of eq. (15) with the range + bearing point covariance (see module doc)."""
    ray = pI - o
    rho2 = ray.dot(ray)
    cos2 = ti.f64(1.0)
    if rho2 > ti.f64(1e-18):
        cs = n.dot(R @ ray)
        cos2 = ti.min(cs * cs / rho2, 1.0)
    sig2 = prm[P_SR2] * cos2 + rho2 * prm[P_SB2] * (1.0 - cos2)
    return 1.0 / ti.max(sig2, prm[P_SIGFLOOR])


@ti.func
def resolve7(tab: ti.template(), tmask: ti.i32, kx: ti.i32, ky: ti.i32, kz: ti.i32):
    """Pool indices (7,) of voxel k and its face neighbours in OFFSETS_7 order (-1 = absent)."""
    pk = ti.Vector([-1] * 7, ti.i32)
    for o in ti.static(range(7)):
        pk[o] = find_voxel(tab, tmask, kx + OFFSETS_7[o][0], ky + OFFSETS_7[o][1], kz + OFFSETS_7[o][2])
    return pk


@ti.func
def knn7_cached(pcount: ti.template(), ppts: ti.template(), pk, n_slots: ti.i32, voxel_size_m: ti.f64,
                qx: ti.f64, qy: ti.f64, qz: ti.f64, kx: ti.i32, ky: ti.i32, kz: ti.i32,
                max_d2: ti.f64, K: ti.template()):
    """voxel_hash.knn_topk(NB=7) over already resolved pool indices pk: the same candidates in the
    same order with the same box-gap pruning, hence the same result (checked by the parity tests).
    Consecutive points of the voxel-sorted scan mostly share their voxel, so the 7 hash lookups
    are done once per run of points instead of once per point."""
    bd = ti.Vector([3e38] * K, ti.f32)
    bi = ti.Vector([-1] * K, ti.i32)
    fx, fy, fz = ti.f32(qx), ti.f32(qy), ti.f32(qz)
    for o in ti.static(range(7)):
        lim = ti.min(ti.f64(bd[K - 1]), max_d2)
        pi = pk[o]
        if pi >= 0 and box_gap2(qx, qy, qz, kx, ky, kz, voxel_size_m,
                                OFFSETS_7[o][0], OFFSETS_7[o][1], OFFSETS_7[o][2]) <= lim:
            bd, bi = merge_pool_voxel(pcount, ppts, pi, n_slots, fx, fy, fz, bd, bi, K)
    return bd, bi


@ti.func
def point_row(ppts: ti.template(), prm: ti.template(), pI, pG, bd, bi, R, t, o, K: ti.template()):
    """(reason, H (6,), e, w, n, d) of a point given its kNN (bd, bi); reason 0 = inlier, else
    1..4 (see R_REJ)."""
    max_d2 = prm[P_MAXD2]
    reason = 0
    e, w, d = ti.f64(ti.math.nan), ti.f64(0.0), ti.f64(0.0)
    n = ti.Vector([0.0, 0.0, 0.0], ti.f64)
    H = ti.Vector.zero(ti.f64, 6)
    if bi[K - 1] < 0 or ti.f64(bd[K - 1]) > max_d2:
        reason = 1
    else:
        c, cov, dq = fit_patch(ppts, bi, K)                             # 3. plane fit
        lam0, lam1, lam2, nn, ok = sym3_smallest_eig(cov[0, 0], cov[0, 1], cov[0, 2],
                                                     cov[1, 1], cov[1, 2], cov[2, 2])
        if lam2 <= ti.f64(1e-12) or lam1 < prm[P_MINRATIO] * lam2:
            reason = 2
        elif lam0 > prm[P_MAXRATIO] * lam1 or ok == 0:
            reason = 3
        elif plane_max_dist(dq, nn, K) > prm[P_PLANE]:
            reason = 3
        else:
            if nn.dot(t - c) < 0.0:                                     # orient towards p_GI
                nn = -nn
            n = nn
            d = -n.dot(c)
            e = n.dot(pG) + d                                           # 4. eq. (12)
            if ti.abs(e) > prm[P_MAXRES]:
                reason = 4
            else:
                w = point_weight(pI, o, R, n, prm)                      # 5. eq. (15)
                if prm[P_ROBUST] > 0.0:                                 # Cauchy IRLS weight
                    w = w / (1.0 + e * e * w / (prm[P_ROBUST] * prm[P_ROBUST]))
                hr = pI.cross(R.transpose() @ n)                        # 6. Appendix D
                H = ti.Vector([hr[0], hr[1], hr[2], n[0], n[1], n[2]], ti.f64)
    return reason, H, e, w, n, d


@ti.func
def load_pose(prm: ti.template()):
    R = ti.Matrix([[prm[P_R + 0], prm[P_R + 1], prm[P_R + 2]],
                   [prm[P_R + 3], prm[P_R + 4], prm[P_R + 5]],
                   [prm[P_R + 6], prm[P_R + 7], prm[P_R + 8]]], ti.f64)
    t = ti.Vector([prm[P_T], prm[P_T + 1], prm[P_T + 2]], ti.f64)
    o = ti.Vector([prm[P_O], prm[P_O + 1], prm[P_O + 2]], ti.f64)
    return R, t, o


@ti.func
def reduce_partials(partial: ti.template(), out: ti.template(), off: ti.template(), n_chunks: ti.i32):
    for s in range(NSLOT):  # ordered sum over chunks: deterministic; result s -> out[off + s]
        tot = ti.f64(0.0)
        for c in range(n_chunks):
            tot += partial[c, s]
        out[off + s] = tot


@ti.kernel
def lidar_pass(tab: nd_i32_2, pcount: nd_i32_1, ppts: nd_pool,
               points: nd_f32_2, io: nd_f64_1, partial: nd_f64_2,
               tmask: ti.i32, n_slots: ti.i32, n_chunks: ti.i32, chunk: ti.i32,
               K: ti.template(), NB: ti.template(), DEBUG: ti.template()):
    """The fused pass over points (M, 3) at the pose in io[:PRM_LEN]; sums into io[IO_RES:IO_DBG]
    and, with DEBUG, one row per point into io[IO_DBG:] (io layout above)."""
    m = points.shape[0]
    R, t, o = load_pose(io)
    vox = io[P_VOXEL]
    ti.loop_config(block_dim=1)
    for c in range(n_chunks):
        acc = ti.Vector.zero(ti.f64, NSLOT)
        pk = ti.Vector([-1] * 7, ti.i32)        # pool indices of the cached voxel's 7-set
        ck = ti.Vector([0, 0, 0], ti.i32)
        have = 0
        for i in range(c * chunk, ti.min(m, (c + 1) * chunk)):
            pI = ti.Vector([ti.f64(points[i, 0]), ti.f64(points[i, 1]), ti.f64(points[i, 2])])
            pG = R @ pI + t                                                 # 1. transform
            bd = ti.Vector([3e38] * K, ti.f32)
            bi = ti.Vector([-1] * K, ti.i32)
            if ti.static(NB == 7):                                          # 2. kNN
                kx = ti.cast(ti.floor(pG[0] / vox), ti.i32)
                ky = ti.cast(ti.floor(pG[1] / vox), ti.i32)
                kz = ti.cast(ti.floor(pG[2] / vox), ti.i32)
                if have == 0 or kx != ck[0] or ky != ck[1] or kz != ck[2]:
                    pk = resolve7(tab, tmask, kx, ky, kz)
                    ck = ti.Vector([kx, ky, kz], ti.i32)
                    have = 1
                bd, bi = knn7_cached(pcount, ppts, pk, n_slots, vox, pG[0], pG[1], pG[2], kx, ky, kz,
                                     io[P_MAXD2], K)
            else:
                bd, bi = knn_topk(tab, pcount, ppts, tmask, n_slots, vox, pG[0], pG[1], pG[2],
                                  io[P_MAXD2], K, NB)
            reason, H, e, w, n, d = point_row(ppts, io, pI, pG, bd, bi, R, t, o, K)
            if reason == 0:
                for s in ti.static(range(21)):                          # 7. reduction
                    acc[R_A + s] += w * H[TRI[s][0]] * H[TRI[s][1]]
                for a in ti.static(range(6)):
                    acc[R_B + a] += w * H[a] * e
                acc[R_COUNT] += 1.0
                acc[R_SQ] += w * e * e
            else:
                for r in ti.static(range(1, 5)):
                    if reason == r:
                        acc[R_REJ + r - 1] += 1.0
            if ti.static(DEBUG):
                r0 = IO_DBG + i * DBG_LEN
                io[r0], io[r0 + 1], io[r0 + 5], io[r0 + 6] = ti.f64(reason), e, d, w
                io[r0 + 2], io[r0 + 3], io[r0 + 4] = n[0], n[1], n[2]
        for s in ti.static(range(R_B)):  # (two static loops: Taichi warns above 32 unrolled)
            partial[c, s] = acc[s]
        for s in ti.static(range(R_B, NSLOT)):
            partial[c, s] = acc[s]
    reduce_partials(partial, io, IO_RES, n_chunks)


@ti.kernel
def plane_fit_batch(nbrs: nd_f32_3, out: nd_f64_2):
    """Closed-form plane fit of patches (M, K, 3): out (M, 10) = centroid, eigenvalues (ascending),
    unit normal (smallest eigenvector), ok. Benchmark and parity-test entry point."""
    for i in range(nbrs.shape[0]):
        k = nbrs.shape[1]
        c = ti.Vector([0.0, 0.0, 0.0], ti.f64)
        for r in range(k):
            c += ti.Vector([ti.f64(nbrs[i, r, 0]), ti.f64(nbrs[i, r, 1]), ti.f64(nbrs[i, r, 2])])
        c /= k
        cov = ti.Matrix.zero(ti.f64, 3, 3)
        for r in range(k):
            d = ti.Vector([ti.f64(nbrs[i, r, 0]), ti.f64(nbrs[i, r, 1]), ti.f64(nbrs[i, r, 2])]) - c
            cov += d.outer_product(d)
        cov /= k
        lam0, lam1, lam2, n, ok = sym3_smallest_eig(cov[0, 0], cov[0, 1], cov[0, 2],
                                                    cov[1, 1], cov[1, 2], cov[2, 2])
        for a in ti.static(range(3)):
            out[i, a] = c[a]
            out[i, 6 + a] = n[a]
        out[i, 3], out[i, 4], out[i, 5], out[i, 9] = lam0, lam1, lam2, ti.f64(ok)


@ti.kernel
def reduce_rows(H: nd_f64_2, e: nd_f64_1, w: nd_f64_1, partial: nd_f64_2, result: nd_f64_1,
                n_chunks: ti.i32, chunk: ti.i32):
    """A = sum w H^T H (upper 21), b = sum w H^T e, count, sum w e^2 from given rows (M, 6).
    The stand-alone form of step 7 (benchmark and parity tests); same chunked layout."""
    m = H.shape[0]
    ti.loop_config(block_dim=1)
    for c in range(n_chunks):
        acc = ti.Vector.zero(ti.f64, NSLOT)
        for i in range(c * chunk, ti.min(m, (c + 1) * chunk)):
            wi, ei = w[i], e[i]
            for s in ti.static(range(21)):
                acc[R_A + s] += wi * H[i, TRI[s][0]] * H[i, TRI[s][1]]
            for a in ti.static(range(6)):
                acc[R_B + a] += wi * H[i, a] * ei
            acc[R_COUNT] += 1.0
            acc[R_SQ] += wi * ei * ei
        for s in ti.static(range(R_B)):  # (two static loops: Taichi warns above 32 unrolled)
            partial[c, s] = acc[s]
        for s in ti.static(range(R_B, NSLOT)):
            partial[c, s] = acc[s]
    reduce_partials(partial, result, 0, n_chunks)
