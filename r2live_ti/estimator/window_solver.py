"""Normal equations, Schur complement and Levenberg-Marquardt for the sliding window (R2LIVE Sec. V).

Variables: K keyframes (15 each, [dr_GI, dp_GI, dv_G, db_g, db_a]), the globals (7, [dr_IC,
dp_IC, dt_d]) and N landmarks (3 each). The "state" part x_s has S = 15 K + 7 entries (keyframe k
at 15 k, the globals at 15 K); the landmarks are eliminated. With every factor whitened, the
Gauss-Newton normal equations of the cost sum |r|^2 are

    [ A    B ] [dx_s]     [g_s]        A (S, S), B (S, N, 3), C block-diagonal (N, 3, 3),
    [ B^T  C ] [dx_l] = - [g_l]        g = J^T r (the cost is r^T r, its gradient 2 g)

Levenberg-Marquardt adds lambda * diag (Marquardt scaling) to A and C, then eliminates the
landmarks (Schur complement, 3x3 inverses vectorised):

    (A - B C^-1 B^T) dx_s = -(g_s - B C^-1 g_l)      (reduced camera system, Cholesky)
    dx_l = -C^-1 (g_l + B^T dx_s)

A step is accepted when the actual decrease of the robust cost is positive, with the gain ratio
rho = actual / predicted (predicted = -(2 g^T dx + dx^T H dx) of the IRLS-weighted quadratic model)
driving lambda (Nielsen's rule). Variables that are held fixed (LiDAR poses, t_d, extrinsic when
not estimated) are dropped from the reduced system (`active`).

Accumulation of per-observation blocks: per keyframe by one GEMM over its (contiguous)
observations, per landmark by a fixed 0/1 CSR matrix product (deterministic order, no threads).
Speed (NumPy overhead on small matrices dominates): the index structures of the reprojection
factors (per-keyframe observation ranges, the per-landmark summation matrix, flat scatter indices
into A and B, the constant dt_d Jacobian column, a reused [J | r] buffer) are built once per solve
(`_ReproPlan`) and reused by every LM iteration; rotations by one GEMM per keyframe; J^T J, J^T r
and |r|^2 of a keyframe, of the pose priors, the IMU edges and the linear priors by one product of
[J | r]; B's pose rows by one flat scatter of the per-observation blocks; the state-landmark block
B is kept compact (only its non-zero rows: keyframe poses and globals, `System.Bc`; `System.B`
expands it on demand); the SO(3) maps of the small batches (K keyframes, E edges) by
geometry.so3's lean batched forms (`exp_so3_batch`, ...) and of single rotations by geometry.so3's
single-element forms; the IMU Jacobians from a per-solve template of their constant blocks;
flat-index scatter-adds instead of np.ix_; a Cholesky solve without index gathers when every
variable moves; covariances by potrf + potri. Same maths as before to round-off (1e-10 relative,
same LM iterations: benchmarks/bench_window.py --ref).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse

from ..geometry.so3 import (exp_so3_batch, exp_so3_single, jr_inv_batch, log_so3_batch, normalize_rotation,
                            normalize_rotation_near)
from .preintegration import KeyframeState
from .window_factors import (ImuEdges, LinearPrior, huber_cost, huber_weights, imu_edges_jacobian, inv3_batch,
                             reprojection_sorted)

log = logging.getLogger(__name__)

__all__ = ["Variables", "Observations", "Factors", "Selection", "System", "LmInfo", "assemble", "solve_step",
           "dense_normal_equations", "covariances", "levenberg_marquardt", "KF_DIM", "G_DIM"]

KF_DIM = 15
G_DIM = 7
_LAMBDA0 = 1e-6
_LAMBDA_MAX = 1e12
_LAMBDA_MIN = 1e-12
_DIAG_MIN = 1e-9


@dataclass
class Variables:
    """Current values: keyframes R (K, 3, 3), p, v, bg, ba (K, 3); globals R_IC, p_IC, td_s;
    landmarks P (N, 3). Immutable by convention (boxplus returns a new object)."""

    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    bg: np.ndarray
    ba: np.ndarray
    R_IC: np.ndarray
    p_IC: np.ndarray
    td_s: float
    P: np.ndarray

    @property
    def K(self) -> int:  # noqa: N802
        return int(self.R.shape[0])

    def boxplus(self, dxs: np.ndarray, dP: np.ndarray) -> "Variables":
        """x (+) dx: R Exp(dr) on rotations, additive elsewhere."""
        K = self.K
        d = dxs[:KF_DIM * K].reshape(K, KF_DIM)
        gl = dxs[KF_DIM * K:]
        R = self.R.copy()
        moved = np.any(d[:, 0:3] != 0.0, axis=1)               # held variables stay bit-identical
        if moved.all():
            R = _normalize_rotations(self.R @ exp_so3_batch(d[:, 0:3]))
        elif moved.any():
            R[moved] = _normalize_rotations(self.R[moved] @ exp_so3_batch(d[moved, 0:3]))
        R_IC = (normalize_rotation_near(self.R_IC @ exp_so3_single(gl[0:3])) if np.any(gl[0:3] != 0.0)
                else self.R_IC)
        return Variables(R, self.p + d[:, 3:6], self.v + d[:, 6:9], self.bg + d[:, 9:12],
                         self.ba + d[:, 12:15], R_IC, self.p_IC + gl[3:6], float(self.td_s + gl[6]),
                         self.P + dP)

    def keyframe(self, k: int, t_s: float) -> KeyframeState:
        return KeyframeState(t_s, self.R[k], self.p[k], self.v[k], self.bg[k], self.ba[k])

    def globals_blocks(self) -> list:
        return [self.R_IC, self.p_IC, np.array([self.td_s])]

    def keyframe_blocks(self, k: int) -> list:
        return [self.R[k], self.p[k], self.v[k], self.bg[k], self.ba[k]]


def _normalize_rotations(R: np.ndarray) -> np.ndarray:
    """Nearest rotations of (K, 3, 3) matrices that are orthonormal to within 1e-8: one Newton step
    of the polar decomposition, R (I - E / 2) with E = R^T R - I (geometry.so3.normalize_rotation_near,
    batched; O(|E|^2) from the SVD projection); the SVD projection otherwise."""
    E = np.matmul(np.transpose(R, (0, 2, 1)), R)
    E.reshape(-1, 9)[:, 0::4] -= 1.0
    if float(np.abs(E).max()) < 1e-8 and np.all(np.linalg.det(R) > 0.0):
        return R - 0.5 * np.matmul(R, E)
    return normalize_rotation(R)


@dataclass
class Observations:
    """n reprojection observations, sorted by keyframe: kf (n,), lm (n,) landmark row, xy (n, 2),
    vel (n, 2) 1/s, S (n, 2, 2) whitening, td_used (n,) s; active (n,) = used in this solve."""

    kf: np.ndarray
    lm: np.ndarray
    xy: np.ndarray
    vel: np.ndarray
    S: np.ndarray
    td_used: np.ndarray
    active: np.ndarray

    def __len__(self) -> int:
        return int(self.kf.size)

    def take(self, idx: np.ndarray) -> "Observations":
        """The observations `idx` (in that order)."""
        return Observations(self.kf[idx], self.lm[idx], self.xy[idx], self.vel[idx], self.S[idx],
                            self.td_used[idx], self.active[idx])


@dataclass
class Factors:
    """Everything but the observations. Per keyframe k: pose_priors[k] (PosePrior | None),
    vb_priors[k] (LinearPrior on [v, bg, ba] | None), imu[k] ((Preintegration, L (15, 15)) for
    the edge k-1 -> k | None), t_s[k]. Landmarks: P0 (N, 3), L_P (N, 3, 3) sqrt information of
    the (weighted) front-end prior. globals_prior on [R_IC, p_IC, td]; marginal on [keyframe 0,
    globals] (22). g_G gravity (m/s^2), huber_k (sigmas), min_depth_m."""

    pose_priors: list
    vb_priors: list
    imu: list
    t_s: list
    P0: np.ndarray
    L_P: np.ndarray
    globals_prior: LinearPrior | None
    marginal: LinearPrior | None
    g_G: np.ndarray
    huber_k: float | None
    min_depth_m: float
    _imu_cache: tuple | None = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, init=False, repr=False)    # per-solve constants (pose priors, ...)

    def imu_batch(self) -> tuple:
        """(ImuEdges of the present edges, their later keyframe indices js) or (None, None)."""
        if self._imu_cache is None:
            js = np.array([j for j, e in enumerate(self.imu) if e is not None and j > 0], np.int64)
            self._imu_cache = (ImuEdges.stack([self.imu[j] for j in js]) if js.size else None, js)
        return self._imu_cache


@dataclass
class Selection:
    """Subset of the factors to assemble (None = all): obs indices, keyframes whose pose/vb priors
    count, IMU edges (by the index of their later keyframe), landmark priors, globals/marginal."""

    obs: np.ndarray | None = None
    kf_priors: tuple | None = None
    imu_edges: tuple | None = None
    lm_priors: np.ndarray | None = None
    globals_prior: bool = True
    marginal: bool = True


@dataclass
class System:
    """Normal equations at one linearisation point (module docstring); cost = robust sum."""

    A: np.ndarray
    g_s: np.ndarray
    Bc: np.ndarray                    # (6 K + 7, N, 3): the rows of B that can be non-zero (_b_rows)
    C: np.ndarray
    g_l: np.ndarray
    cost: float
    valid: bool = True
    n_obs: int = 0
    weights: np.ndarray | None = field(default=None, repr=False)

    @property
    def S(self) -> int:  # noqa: N802
        return int(self.A.shape[0])

    @property
    def B(self) -> np.ndarray:  # noqa: N802
        """The dense (S, N, 3) state-landmark block (zero rows for v, b_g, b_a)."""
        B = np.zeros((self.S,) + self.Bc.shape[1:])
        B[_b_rows(self.S)] = self.Bc
        return B


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------

def _flat(a: np.ndarray) -> np.ndarray:
    """The flat view of a C-contiguous array, for scatter-adds by flat index (never a copy)."""
    if not a.flags.c_contiguous:
        raise ValueError("window solver: expected a C-contiguous array for a flat-index update")
    return a.reshape(-1)


def _add_block(A: np.ndarray, g: np.ndarray, cols: np.ndarray, r: np.ndarray, J: np.ndarray) -> float:
    """Dense factor: A[cols, cols] += J^T J, g[cols] += J^T r; returns |r|^2."""
    A[np.ix_(cols, cols)] += J.T @ J
    g[cols] += J.T @ r
    return float(r @ r)


@dataclass
class _ReproPlan:
    """Index structures of the reprojection factors of observations `idx` (sorted by keyframe),
    fixed during a solve: the gathered observations, keyframe ranges, the per-landmark summation
    matrix and the flat scatter indices into A."""

    idx: np.ndarray
    obs: Observations                 # obs[idx], sorted by keyframe
    bounds: np.ndarray                # (K + 1,) observation range of each keyframe
    kfs: np.ndarray                   # keyframes with observations
    lm_sum: scipy.sparse.csr_matrix   # (N, n) 0/1: per-landmark sums of per-observation rows
    a_pose: np.ndarray                # (k, 6, 13) flat indices into A of keyframe rows x [pose, globals]
    a_gp: np.ndarray                  # (k, 7, 6) flat indices into A of globals rows x pose
    b_pose: np.ndarray                # (n, 6, 3) flat indices into Bc of each observation's pose block
    J_td: np.ndarray                  # (n, 2) the reprojection Jacobian's dt_d column, -S vel (constant)
    J: np.ndarray = field(repr=False, default=None)   # (n, 2, 17) scratch [J | r], reused by every assembly


def _repro_plan(obs: Observations, idx: np.ndarray, K: int, N: int) -> _ReproPlan:
    idx = np.asarray(idx, np.int64)
    kf = obs.kf[idx]
    if kf.size > 1 and np.any(np.diff(kf) < 0):
        order = np.argsort(kf, kind="stable")
        idx, kf = idx[order], kf[order]
    sub = obs.take(idx)
    lm = sub.lm
    bounds = np.searchsorted(kf, np.arange(K + 1))
    kfs = np.flatnonzero(np.diff(bounds) > 0)
    by_lm = np.argsort(lm, kind="stable")                        # row n: its observations in order
    lm_sum = scipy.sparse.csr_matrix((np.ones(lm.size), by_lm, np.r_[0, np.cumsum(np.bincount(lm, minlength=N))]),
                                     shape=(N, lm.size))
    S_dim, o = KF_DIM * K + G_DIM, KF_DIM * K
    rows = KF_DIM * kfs[:, None] + np.arange(6)[None, :]                           # (k, 6)
    cols = np.concatenate([rows, np.broadcast_to(o + np.arange(G_DIM), (kfs.size, G_DIM))], axis=1)
    a_pose = rows[:, :, None] * S_dim + cols[:, None, :]
    a_gp = (o + np.arange(G_DIM))[None, :, None] * S_dim + rows[:, None, :]
    b_pose = ((6 * sub.kf[:, None, None] + np.arange(6)[None, :, None]) * N + lm[:, None, None]) * 3 \
        + np.arange(3)[None, None, :]
    J_td = -(sub.S[:, :, 0] * sub.vel[:, 0:1] + sub.S[:, :, 1] * sub.vel[:, 1:2])
    return _ReproPlan(idx, sub, bounds, kfs, lm_sum, a_pose, a_gp, b_pose, J_td, np.empty((lm.size, 2, 17)))


def _reprojection(x: Variables, fac: Factors, plan: _ReproPlan, sysm: System, trial: bool) -> None:
    """Reprojection factors of the plan's observations (window_factors docstring).

    IRLS: rows scaled by sqrt(w); keyframe blocks of A (and g_s) by one GEMM of [J | r] per
    keyframe, B's pose rows by one (6 x 3) block per observation (one observation per
    keyframe-landmark pair), the landmark sums (B's globals rows, C, g_l) by one CSR product."""
    n = plan.idx.size
    if n == 0:
        return
    J = plan.J                                                     # [J (16) | r]: one GEMM gives J^T J and J^T r
    ob = plan.obs
    r, depth, _ = reprojection_sorted(x.P[ob.lm], x.R, x.p, plan.bounds, x.R_IC, x.p_IC, ob.xy, ob.vel,
                                      x.td_s - ob.td_used, ob.S, out=J, J_td=plan.J_td)
    if trial and np.any(depth <= fac.min_depth_m):              # a step moved a point behind a camera
        sysm.valid = False
        return
    s = np.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1])
    w = huber_weights(s, fac.huber_k)
    sysm.cost += float(np.sum(huber_cost(s, fac.huber_k)))
    sysm.weights, sysm.n_obs = w, int(n)
    J[:, :, 16] = r
    down = np.flatnonzero(w < 1.0)
    if down.size:
        J[down] *= np.sqrt(w[down])[:, None, None]                  # IRLS: rows scaled by sqrt(w)
    K, N = x.K, x.P.shape[0]
    o = KF_DIM * K
    # 1. state blocks per keyframe: one GEMM each, [J_pose | J_glob]^T [J | r] (13 x 17; the landmark
    #    columns' rows are not needed here)
    M = np.empty((plan.kfs.size, 13, 17))
    bounds = plan.bounds
    for m, k in enumerate(plan.kfs):
        Jk = J[bounds[k]:bounds[k + 1]].reshape(-1, 17)
        np.matmul(Jk[:, :13].T, Jk, out=M[m])
    Af = _flat(sysm.A)
    Af[plan.a_pose] += M[:, :6, :13]
    Af[plan.a_gp] += M[:, 6:13, :6]
    sysm.A[o:, o:] += M[:, 6:13, 6:13].sum(axis=0)
    g_pose = sysm.g_s[:o].reshape(K, KF_DIM)
    g_pose[plan.kfs, :6] += M[:, :6, 16]
    sysm.g_s[o:] += M[:, 6:13, 16].sum(axis=0)
    # 2. state-landmark blocks and landmark blocks from [J | r]^T J_P per observation (n, 17, 3)
    prod = np.matmul(np.transpose(J, (0, 2, 1)), J[:, :, 13:16])
    _flat(sysm.Bc)[plan.b_pose] = prod[:, :6, :]             # pose rows: one block per (keyframe, landmark)
    tot = plan.lm_sum @ prod.reshape(n, 51)[:, 18:]                # (N, 33) globals, C, g_l; deterministic CSR order
    sysm.Bc[6 * K:, :, :] += np.transpose(tot[:, :21].reshape(N, G_DIM, 3), (1, 0, 2))
    sysm.C += tot[:, 21:30].reshape(N, 3, 3)
    sysm.g_l += tot[:, 30:33]


def _flat_block_index(S: int, starts: np.ndarray, size: int) -> np.ndarray:
    """(m, size, size) flat indices into an (S, S) matrix of the diagonal blocks at `starts`."""
    a = np.asarray(starts, np.int64)[:, None] + np.arange(size)[None, :]
    return a[:, :, None] * S + a[:, None, :]


def _pose_priors(ks: list, x: Variables, fac: Factors, sysm: System) -> None:
    """PosePrior factors of keyframes `ks`, evaluated in one batch (window_factors.PosePrior);
    J^T J, J^T r and |r|^2 from one batched product of [J | r]."""
    if not ks:
        return
    key = ("pose_priors", tuple(ks))
    if key not in fac._cache:                                      # stacked once per solve
        pr = [fac.pose_priors[k] for k in ks]
        ki = np.asarray(ks, np.int64)
        fac._cache[key] = (np.transpose(np.stack([q.R_0 for q in pr]), (0, 2, 1)), np.stack([q.p_0 for q in pr]),
                           np.stack([q.L for q in pr]), ki, _flat_block_index(sysm.S, KF_DIM * ki, 6),
                           KF_DIM * ki[:, None] + np.arange(6)[None, :])
    R0T, p0, L, ki, a_flat, g_idx = fac._cache[key]
    dr = log_so3_batch(R0T @ x.R[ki])
    d = np.concatenate([dr, x.p[ki] - p0], axis=1)
    W = np.empty((ki.size, 6, 7))                                  # [J | r]
    W[:, :, 6] = np.matmul(L, d[:, :, None])[:, :, 0]
    W[:, :, 0:3] = L[:, :, 0:3] @ jr_inv_batch(dr)
    W[:, :, 3:6] = L[:, :, 3:6]
    M = np.matmul(np.transpose(W, (0, 2, 1)), W)                   # (m, 7, 7)
    sysm.cost += float(np.sum(M[:, 6, 6]))
    _flat(sysm.A)[a_flat] += M[:, :6, :6]                     # distinct keyframes: no duplicates
    sysm.g_s[g_idx] += M[:, :6, 6]


def _linear_prior(pr: LinearPrior, blocks: list, cols: np.ndarray, sysm: System) -> None:
    """A LinearPrior (globals or marginalisation prior) on the state entries `cols`: J^T J, J^T r
    and |r|^2 from one GEMM of [J | r]."""
    r, J = pr.evaluate(blocks)
    m, d = J.shape
    W = np.empty((m, d + 1))
    W[:, :d], W[:, d] = J, r
    M = W.T @ W
    _flat(sysm.A)[cols[:, None] * sysm.S + cols[None, :]] += M[:d, :d]
    sysm.g_s[cols] += M[:d, d]
    sysm.cost += float(M[d, d])


def _priors(x: Variables, fac: Factors, sel: Selection, sysm: System) -> None:
    """Pose priors, velocity/bias priors, landmark priors, globals and marginalisation priors."""
    K = x.K
    kfs = range(K) if sel.kf_priors is None else sel.kf_priors
    _pose_priors([k for k in kfs if fac.pose_priors[k] is not None], x, fac, sysm)
    for k in kfs:
        c = KF_DIM * k
        if fac.vb_priors[k] is not None:
            r, J = fac.vb_priors[k].evaluate([x.v[k], x.bg[k], x.ba[k]])
            sysm.cost += _add_block(sysm.A, sysm.g_s, np.arange(c + 6, c + 15), r, J)
    _landmark_priors(x, fac, sel, sysm)
    o = KF_DIM * K
    g_cols, m_cols = _PRIOR_COLS.get(o) or _PRIOR_COLS.setdefault(
        o, (np.arange(o, o + G_DIM), np.r_[np.arange(KF_DIM), np.arange(o, o + G_DIM)]))
    if sel.globals_prior and fac.globals_prior is not None:
        _linear_prior(fac.globals_prior, x.globals_blocks(), g_cols, sysm)
    if sel.marginal and fac.marginal is not None:
        _linear_prior(fac.marginal, x.keyframe_blocks(0) + x.globals_blocks(), m_cols, sysm)


_PRIOR_COLS: dict = {}                # 15 K -> (globals columns, [keyframe 0, globals] columns)


def _landmark_priors(x: Variables, fac: Factors, sel: Selection, sysm: System) -> None:
    """Front-end landmark priors r = L_P (P - P0) (all landmarks, or sel.lm_priors)."""
    if sel.lm_priors is None:
        if not x.P.shape[0]:
            return
        key = ("lm_priors", None)
        if key not in fac._cache:                                  # L_P^T L_P: constant during a solve
            fac._cache[key] = (np.einsum("nki,nkj->nij", fac.L_P, fac.L_P),
                               np.ascontiguousarray(np.transpose(fac.L_P, (0, 2, 1))))
        H, LT = fac._cache[key]
        rP = np.matmul(fac.L_P, (x.P - fac.P0)[:, :, None])
        sysm.cost += float(np.sum(rP * rP))
        sysm.C += H
        sysm.g_l += np.matmul(LT, rP)[:, :, 0]
        return
    lms = sel.lm_priors
    if lms.size:
        key = ("lm_priors", lms.tobytes())
        if key not in fac._cache:
            fac._cache[key] = np.einsum("nki,nkj->nij", fac.L_P[lms], fac.L_P[lms])
        rP = np.einsum("nij,nj->ni", fac.L_P[lms], x.P[lms] - fac.P0[lms])
        sysm.cost += float(np.sum(rP * rP))
        sysm.C[lms] += fac._cache[key]
        sysm.g_l[lms] += np.einsum("nki,nk->ni", fac.L_P[lms], rP)


def _imu(x: Variables, fac: Factors, sel: Selection, sysm: System) -> None:
    """IMU preintegration factors between consecutive keyframes (W1's Preintegration, evaluated
    for all edges at once by window_factors.imu_edges_jacobian); the whitened [J | r] of every
    edge gives J^T J, J^T r and |r|^2 in one batched product, scattered into A in two passes
    (edges of even and odd index: the blocks of one pass do not overlap)."""
    E, js = fac.imu_batch()
    if E is None:
        return
    if sel.imu_edges is not None:
        keep = np.isin(js, np.asarray(sel.imu_edges, np.int64))
        if not keep.any():
            return
        E, js = E.subset(keep), js[keep]
    i = js - 1
    a, b = (slice(int(i[0]), int(js[-1])), slice(int(js[0]), int(js[-1]) + 1)) \
        if js[-1] - js[0] == js.size - 1 else (i, js)               # consecutive edges: views, no gathers
    Jr = np.empty((js.size, 15, 31))
    r, _ = imu_edges_jacobian(E, x.R[a], x.p[a], x.v[a], x.bg[a], x.ba[a],
                              x.R[b], x.p[b], x.v[b], x.bg[b], x.ba[b], fac.g_G, out=Jr)
    Jr[:, :, 30] = r
    W = np.matmul(E.L, Jr)                                          # whitened [J | r] (E, 15, 31)
    M = np.matmul(np.transpose(W, (0, 2, 1)), W)                    # (E, 31, 31)
    sysm.cost += float(np.sum(M[:, 30, 30]))
    key = ("imu_index", js.tobytes(), sysm.S)
    if key not in fac._cache:
        c = KF_DIM * i
        fac._cache[key] = [(m, _flat_block_index(sysm.S, c[m], 30), c[m][:, None] + np.arange(30)[None, :])
                           for m in (np.flatnonzero(js % 2 == 0), np.flatnonzero(js % 2 == 1)) if m.size]
    Af = _flat(sysm.A)
    for m, a_flat, g_idx in fac._cache[key]:
        Af[a_flat] += M[m, :30, :30]
        sysm.g_s[g_idx] += M[m, :30, 30]


def assemble(x: Variables, obs: Observations, fac: Factors, sel: Selection | None = None,
             trial: bool = False, plan: _ReproPlan | None = None) -> System:
    """Normal equations and robust cost of the selected factors at x. With `trial`, a step that
    puts an active observation behind its camera gives an invalid system (rejected step).
    `plan`: the reprojection index structures of (obs, sel) from an earlier call (LM reuses them)."""
    sel = sel or Selection()
    S, N = KF_DIM * x.K + G_DIM, x.P.shape[0]
    sysm = System(np.zeros((S, S)), np.zeros(S), np.zeros((6 * x.K + G_DIM, N, 3)), np.zeros((N, 3, 3)),
                  np.zeros((N, 3)), 0.0)
    if plan is None:
        idx = np.flatnonzero(obs.active) if sel.obs is None else np.asarray(sel.obs, np.int64)
        plan = _repro_plan(obs, idx, x.K, N)
    # 1. reprojection, 2. priors, 3. IMU
    _reprojection(x, fac, plan, sysm, trial)
    if not sysm.valid:
        sysm.cost = np.inf
        return sysm
    _priors(x, fac, sel, sysm)
    _imu(x, fac, sel, sysm)
    if not np.isfinite(sysm.cost):
        sysm.valid = False
    return sysm


# --------------------------------------------------------------------------------------------
# Linear algebra
# --------------------------------------------------------------------------------------------

def _damped(sysm: System, lam: float):
    dA = np.maximum(np.diagonal(sysm.A), _DIAG_MIN)
    A = sysm.A.copy()
    _flat(A)[::A.shape[0] + 1] += lam * dA
    C = sysm.C.copy()
    dC = np.maximum(np.diagonal(sysm.C, axis1=1, axis2=2), _DIAG_MIN)
    C[:, [0, 1, 2], [0, 1, 2]] += lam * dC
    return A, C


def _b_rows(S: int) -> np.ndarray:
    """Rows of B that can be non-zero: the keyframe poses and the globals (not v, b_g, b_a)."""
    K = (S - G_DIM) // KF_DIM
    return np.r_[(KF_DIM * np.arange(K)[:, None] + np.arange(6)[None, :]).reshape(-1), np.arange(KF_DIM * K, S)]


def _b_rows_cached(S: int) -> np.ndarray:
    r = _B_ROWS.get(S)
    if r is None:
        r = _B_ROWS[S] = _b_rows(S)
    return r


def _b_rows_flat(S: int) -> np.ndarray:
    """Flat indices into an (S, S) matrix of the (rows x rows) block, rows = _b_rows(S)."""
    r = _B_FLAT.get(S)
    if r is None:
        rows = _b_rows_cached(S)
        r = _B_FLAT[S] = rows[:, None] * S + rows[None, :]
    return r


_B_ROWS: dict = {}
_B_FLAT: dict = {}


def _b_times_cinv(Bc: np.ndarray, Ci: np.ndarray) -> np.ndarray:
    """B C^-1 on the compact rows: (R, N, 3), contiguous (written through a transposed view)."""
    out = np.empty_like(Bc)
    np.matmul(np.transpose(Bc, (1, 0, 2)), Ci, out=np.transpose(out, (1, 0, 2)))
    return out


def _reduced(A, C, Bc, g_s, g_l, with_g: bool = True):
    """Schur complement over the landmarks: (A - B C^-1 B^T, g_s - B C^-1 g_l (None without
    `with_g`), C^-1, B C^-1 (R, N, 3)), computed on the rows of B that can be non-zero (the compact
    Bc, (R, N, 3))."""
    R, N = Bc.shape[0], Bc.shape[1]
    S = A.shape[0]
    Ci = inv3_batch(C) if N else C
    BCi = _b_times_cinv(Bc, Ci)                                   # B C^-1
    Bf, BCf = Bc.reshape(R, 3 * N), BCi.reshape(R, 3 * N)
    Ar = A.copy()
    _flat(Ar)[_b_rows_flat(S)] -= BCf @ Bf.T
    gr = None
    if with_g:
        gr = g_s.copy()
        gr[_b_rows_cached(S)] -= BCf @ g_l.reshape(-1)
    return Ar, gr, Ci, BCi


def _cho_solve_pd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for a symmetric positive definite M by Cholesky (LAPACK potrf + potrs; raises
    LinAlgError otherwise). M is overwritten.

    Note: these matrices are small (<= 15 K + 7); with OpenBLAS's default threads on a loaded
    2-core machine every BLAS/LAPACK call here became 10-100x slower (threads spin-waiting);
    run with OPENBLAS_NUM_THREADS=1 (benchmarks/bench_window.py does)."""
    L, info = scipy.linalg.lapack.dpotrf(M, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (potrf info {info})")
    x, info = scipy.linalg.lapack.dpotrs(L, b, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"Cholesky solve failed (potrs info {info})")
    return x


def _cho_inverse_pd(M: np.ndarray) -> np.ndarray:
    """M^-1 of a symmetric positive definite M from its Cholesky factor (LAPACK potrf + potri:
    a quarter of the work of solving against the identity); raises LinAlgError otherwise."""
    L, info = scipy.linalg.lapack.dpotrf(M, lower=1, clean=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (potrf info {info})")
    Mi, info = scipy.linalg.lapack.dpotri(L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix inverse failed (potri info {info})")
    out = np.tril(Mi)
    out += np.triu(Mi.T, 1)
    return out                                                     # exactly symmetric


def solve_step(sysm: System, active: np.ndarray, lam: float):
    """LM step (dx_s (S,), dP (N, 3), predicted decrease) or None when the reduced system is not
    positive definite. `active` (S,) bool: variables that move."""
    A, C = _damped(sysm, lam)
    Ar, gr, Ci, _ = _reduced(A, C, sysm.Bc, sysm.g_s, sysm.g_l)
    if not (np.all(np.isfinite(Ar)) and np.all(np.isfinite(Ci))):
        return None                                                # a singular landmark block
    dxs = np.zeros(sysm.S)
    all_active = bool(active.all())
    act = None if all_active else np.flatnonzero(active)
    if all_active or act.size:
        try:
            if all_active:
                dxs = -_cho_solve_pd(Ar, gr)
            else:
                dxs[act] = -_cho_solve_pd(Ar[np.ix_(act, act)], gr[act])
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(dxs)):
            return None
    rows = _b_rows_cached(sysm.S)
    Bf = sysm.Bc.reshape(rows.size, -1)
    rhs = sysm.g_l + (dxs[rows] @ Bf).reshape(-1, 3)
    dP = -np.matmul(Ci, rhs[:, :, None])[:, :, 0]
    # predicted decrease of the undamped quadratic model: -(2 g^T dx + dx^T H dx)
    CdP = np.matmul(sysm.C, dP[:, :, None])[:, :, 0]
    quad = dxs @ sysm.A @ dxs + 2.0 * dxs[rows] @ (Bf @ dP.reshape(-1)) + float(np.sum(dP * CdP))
    pred = -(2.0 * (sysm.g_s @ dxs + np.sum(sysm.g_l * dP)) + quad)
    return dxs, dP, float(pred)


def dense_normal_equations(sysm: System) -> tuple[np.ndarray, np.ndarray]:
    """The full (S + 3N) system [[A, B], [B^T, C]], [g_s, g_l] as dense arrays (tests)."""
    S, N = sysm.S, sysm.C.shape[0]
    H = np.zeros((S + 3 * N, S + 3 * N))
    H[:S, :S] = sysm.A
    Bf = sysm.B.reshape(S, 3 * N)
    H[:S, S:], H[S:, :S] = Bf, Bf.T
    for n in range(N):
        H[S + 3 * n:S + 3 * n + 3, S + 3 * n:S + 3 * n + 3] = sysm.C[n]
    return H, np.concatenate([sysm.g_s, sysm.g_l.reshape(-1)])


def covariances(sysm: System, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marginal covariances from the undamped information: states (S, S) (zero rows for fixed
    variables) and landmarks (N, 3, 3) = C^-1 + C^-1 B^T Sigma_s B C^-1."""
    Ar, _, Ci, BCi = _reduced(sysm.A, sysm.C, sysm.Bc, sysm.g_s, sysm.g_l, with_g=False)
    cov_s = np.zeros((sysm.S, sysm.S))
    if active.all():
        try:
            cov_s = _cho_inverse_pd(Ar)
        except np.linalg.LinAlgError:
            cov_s = np.linalg.pinv(Ar)
            cov_s = 0.5 * (cov_s + cov_s.T)
    else:
        act = np.flatnonzero(active)
        if act.size:
            M = Ar[np.ix_(act, act)]
            try:
                cov_s[np.ix_(act, act)] = _cho_inverse_pd(M)
            except np.linalg.LinAlgError:
                Mi = np.linalg.pinv(M)
                cov_s[np.ix_(act, act)] = 0.5 * (Mi + Mi.T)
    rows = _b_rows_cached(sysm.S)
    R, N = rows.size, sysm.C.shape[0]
    T = (cov_s.reshape(-1)[_b_rows_flat(sysm.S)] @ BCi.reshape(R, 3 * N)).reshape(R, N, 3)
    cov_P = Ci + np.einsum("rni,rnj->nij", BCi, T, optimize=True)     # C^-1 B^T Sigma B C^-1, diagonal blocks
    return cov_s, 0.5 * (cov_P + np.transpose(cov_P, (0, 2, 1)))


# --------------------------------------------------------------------------------------------
# Levenberg-Marquardt
# --------------------------------------------------------------------------------------------

@dataclass
class LmInfo:
    iterations: int
    cost_initial: float
    cost_final: float
    accepted: int
    converged: bool
    system: System
    lam: float


def levenberg_marquardt(x: Variables, obs: Observations, fac: Factors, active: np.ndarray,
                        max_iterations: int, rel_tol: float = 1e-8, abs_tol: float = 0.0
                        ) -> tuple[Variables, LmInfo]:
    """Minimise the robust cost from x; returns the final variables and the LM record (with the
    normal equations at the final point, for covariances). Converged when a step changes the
    cost by at most max(rel_tol * cost, abs_tol) (the cost is in whitened chi-square units, so
    abs_tol = 0.01 means a step of about 0.1 sigma). Lambda: Marquardt-scaled, starting at 1e-6
    and shrinking up to 10x per good step (the window's information is badly conditioned, IMU
    against landmarks, so relative damping must get small for Gauss-Newton's quadratic tail)."""
    plan = _repro_plan(obs, np.flatnonzero(obs.active), x.K, x.P.shape[0])   # fixed during the solve
    sysm = assemble(x, obs, fac, plan=plan)
    cost0 = sysm.cost
    lam, nu, accepted, converged, it = _LAMBDA0, 2.0, 0, False, 0
    while it < max_iterations:
        it += 1
        step = solve_step(sysm, active, lam)
        if step is None:
            lam, nu = lam * nu, nu * 2.0
            if lam > _LAMBDA_MAX:
                break
            continue
        dxs, dP, pred = step
        x_new = x.boxplus(dxs, dP)
        sys_new = assemble(x_new, obs, fac, trial=True, plan=plan)
        actual = sysm.cost - sys_new.cost
        if sys_new.valid and actual > 0.0 and pred > 0.0:
            rho = actual / pred
            x, sysm, accepted = x_new, sys_new, accepted + 1
            lam, nu = max(lam * max(0.1, 1.0 - (2.0 * rho - 1.0) ** 3), _LAMBDA_MIN), 2.0
            if actual <= max(rel_tol * sysm.cost, abs_tol):
                converged = True
                break
        else:
            if sys_new.valid and abs(actual) <= max(rel_tol * sysm.cost, abs_tol):
                converged = True                                   # at a minimum to round-off
                break
            lam, nu = lam * nu, nu * 2.0
            if lam > _LAMBDA_MAX:
                break
    return x, LmInfo(it, float(cost0), float(sysm.cost), accepted, converged, sysm, lam)

