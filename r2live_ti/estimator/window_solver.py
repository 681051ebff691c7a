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

Accumulation of per-observation blocks uses sorted reduceat sums (deterministic, no threads).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from ..geometry.so3 import exp_so3, jr_inv, log_so3, normalize_rotation
from .preintegration import KeyframeState
from .window_factors import (ImuEdges, LinearPrior, huber_cost, huber_weights, imu_edges_linearize,
                             inv3_batch, reprojection_factor)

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
        if moved.any():
            R[moved] = normalize_rotation(self.R[moved] @ exp_so3(d[moved, 0:3]))
        R_IC = normalize_rotation(self.R_IC @ exp_so3(gl[0:3])) if np.any(gl[0:3] != 0.0) else self.R_IC
        return Variables(R, self.p + d[:, 3:6], self.v + d[:, 6:9], self.bg + d[:, 9:12],
                         self.ba + d[:, 12:15], R_IC, self.p_IC + gl[3:6], float(self.td_s + gl[6]),
                         self.P + dP)

    def keyframe(self, k: int, t_s: float) -> KeyframeState:
        return KeyframeState(t_s, self.R[k], self.p[k], self.v[k], self.bg[k], self.ba[k])

    def globals_blocks(self) -> list:
        return [self.R_IC, self.p_IC, np.array([self.td_s])]

    def keyframe_blocks(self, k: int) -> list:
        return [self.R[k], self.p[k], self.v[k], self.bg[k], self.ba[k]]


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
    B: np.ndarray
    C: np.ndarray
    g_l: np.ndarray
    cost: float
    valid: bool = True
    n_obs: int = 0
    weights: np.ndarray | None = field(default=None, repr=False)

    @property
    def S(self) -> int:  # noqa: N802
        return int(self.A.shape[0])


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------

def _group_sum(keys: np.ndarray, vals: np.ndarray, n_groups: int) -> np.ndarray:
    """Sum of vals (n, ...) per key in [0, n_groups) by a stable sort and reduceat."""
    out = np.zeros((n_groups,) + vals.shape[1:])
    if keys.size == 0:
        return out
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    out[ks[starts]] = np.add.reduceat(vals[order], starts, axis=0)
    return out


def _add_block(A: np.ndarray, g: np.ndarray, cols: np.ndarray, r: np.ndarray, J: np.ndarray) -> float:
    """Dense factor: A[cols, cols] += J^T J, g[cols] += J^T r; returns |r|^2."""
    A[np.ix_(cols, cols)] += J.T @ J
    g[cols] += J.T @ r
    return float(r @ r)


def _reprojection(x: Variables, obs: Observations, fac: Factors, idx: np.ndarray, sysm: System,
                  trial: bool) -> None:
    """Reprojection factors of observations `idx` (sorted by keyframe; window_factors docstring).

    IRLS: rows scaled by sqrt(w); keyframe blocks of A by one GEMM per keyframe, B's pose rows by
    one (13 x 3) block per observation (one observation per keyframe-landmark pair), the landmark
    sums (B's globals rows, C, g_l) by one sorted reduction."""
    if idx.size == 0:
        return
    kf, lm = obs.kf[idx], obs.lm[idx]
    t = reprojection_factor(x.P[lm], x.R[kf], x.p[kf], x.R_IC, x.p_IC, obs.xy[idx], obs.vel[idx],
                            x.td_s - obs.td_used[idx], obs.S[idx])
    if trial and np.any(t.depth <= fac.min_depth_m):             # a step moved a point behind a camera
        sysm.valid = False
        return
    s = np.sqrt(np.einsum("ni,ni->n", t.r, t.r))
    w = huber_weights(s, fac.huber_k)
    sysm.cost += float(np.sum(huber_cost(s, fac.huber_k)))
    sysm.weights, sysm.n_obs = w, int(idx.size)
    sw = np.sqrt(w)
    rw = t.r * sw[:, None]
    Js = np.concatenate([t.J_pose, t.J_glob], axis=2) * sw[:, None, None]   # (n, 2, 13)
    JP = t.J_P * sw[:, None, None]
    K, N = x.K, x.P.shape[0]
    o = KF_DIM * K
    # 1. state blocks per keyframe (contiguous slices)
    bounds = np.searchsorted(kf, np.arange(K + 1))
    for k in range(K):
        a, b = bounds[k], bounds[k + 1]
        if b <= a:
            continue
        Jk, rk = Js[a:b].reshape(-1, 13), rw[a:b].reshape(-1)
        M, gk = Jk.T @ Jk, Jk.T @ rk
        c = KF_DIM * k
        sysm.A[c:c + 6, c:c + 6] += M[:6, :6]
        sysm.A[c:c + 6, o:o + G_DIM] += M[:6, 6:]
        sysm.A[o:o + G_DIM, c:c + 6] += M[6:, :6]
        sysm.A[o:, o:] += M[6:, 6:]
        sysm.g_s[c:c + 6] += gk[:6]
        sysm.g_s[o:] += gk[6:]
    # 2. state-landmark blocks and landmark blocks
    JsT = np.transpose(Js, (0, 2, 1))
    sl = np.matmul(JsT, JP)                                        # (n, 13, 3)
    rows = KF_DIM * kf[:, None] + np.arange(6)[None, :]
    sysm.B[rows, lm[:, None], :] += sl[:, :6, :]
    JPT = np.transpose(JP, (0, 2, 1))
    packed = np.concatenate([sl[:, 6:, :].reshape(-1, 21), np.matmul(JPT, JP).reshape(-1, 9),
                             np.matmul(JPT, rw[:, :, None]).reshape(-1, 3)], axis=1)
    tot = _group_sum(lm, packed, N)
    sysm.B[o:, :, :] += np.transpose(tot[:, :21].reshape(N, G_DIM, 3), (1, 0, 2))
    sysm.C += tot[:, 21:30].reshape(N, 3, 3)
    sysm.g_l += tot[:, 30:33]


def _pose_priors(ks: list, x: Variables, fac: Factors, sysm: System) -> None:
    """PosePrior factors of keyframes `ks`, evaluated in one batch (window_factors.PosePrior)."""
    if not ks:
        return
    pr = [fac.pose_priors[k] for k in ks]
    R0, p0, L = np.stack([q.R_0 for q in pr]), np.stack([q.p_0 for q in pr]), np.stack([q.L for q in pr])
    ki = np.asarray(ks)
    dr = log_so3(np.transpose(R0, (0, 2, 1)) @ x.R[ki])
    d = np.concatenate([dr, x.p[ki] - p0], axis=1)
    r = np.einsum("mij,mj->mi", L, d)
    J = L.copy()
    J[:, :, 0:3] = L[:, :, 0:3] @ jr_inv(dr)
    JT = np.transpose(J, (0, 2, 1))
    H, g = JT @ J, np.einsum("mij,mj->mi", JT, r)
    sysm.cost += float(np.sum(r * r))
    for m, k in enumerate(ks):
        c = KF_DIM * k
        sysm.A[c:c + 6, c:c + 6] += H[m]
        sysm.g_s[c:c + 6] += g[m]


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
    lms = np.arange(x.P.shape[0]) if sel.lm_priors is None else sel.lm_priors
    if lms.size:
        rP = np.einsum("nij,nj->ni", fac.L_P[lms], x.P[lms] - fac.P0[lms])
        sysm.cost += float(np.sum(rP * rP))
        sysm.C[lms] += np.einsum("nki,nkj->nij", fac.L_P[lms], fac.L_P[lms])
        sysm.g_l[lms] += np.einsum("nki,nk->ni", fac.L_P[lms], rP)
    o = KF_DIM * K
    gcols = np.arange(o, o + G_DIM)
    if sel.globals_prior and fac.globals_prior is not None:
        r, J = fac.globals_prior.evaluate(x.globals_blocks())
        sysm.cost += _add_block(sysm.A, sysm.g_s, gcols, r, J)
    if sel.marginal and fac.marginal is not None:
        r, J = fac.marginal.evaluate(x.keyframe_blocks(0) + x.globals_blocks())
        sysm.cost += _add_block(sysm.A, sysm.g_s, np.r_[np.arange(KF_DIM), gcols], r, J)


def _imu(x: Variables, fac: Factors, sel: Selection, sysm: System) -> None:
    """IMU preintegration factors between consecutive keyframes (W1's Preintegration, evaluated
    for all edges at once by window_factors.imu_edges_linearize)."""
    E, js = fac.imu_batch()
    if E is None:
        return
    if sel.imu_edges is not None:
        keep = np.isin(js, np.asarray(sel.imu_edges, np.int64))
        if not keep.any():
            return
        E, js = E.subset(keep), js[keep]
    i = js - 1
    r, Ji, Jj = imu_edges_linearize(E, x.R[i], x.p[i], x.v[i], x.bg[i], x.ba[i],
                                    x.R[js], x.p[js], x.v[js], x.bg[js], x.ba[js], fac.g_G)
    rw = np.matmul(E.L, r[:, :, None])[:, :, 0]
    J = np.matmul(E.L, np.concatenate([Ji, Jj], axis=2))              # (E, 15, 30)
    JT = np.transpose(J, (0, 2, 1))
    H, g = JT @ J, np.matmul(JT, rw[:, :, None])[:, :, 0]
    sysm.cost += float(np.sum(rw * rw))
    for m, j in enumerate(js):
        c = KF_DIM * (int(j) - 1)
        sysm.A[c:c + 30, c:c + 30] += H[m]
        sysm.g_s[c:c + 30] += g[m]


def assemble(x: Variables, obs: Observations, fac: Factors, sel: Selection | None = None,
             trial: bool = False) -> System:
    """Normal equations and robust cost of the selected factors at x. With `trial`, a step that
    puts an active observation behind its camera gives an invalid system (rejected step)."""
    sel = sel or Selection()
    S, N = KF_DIM * x.K + G_DIM, x.P.shape[0]
    sysm = System(np.zeros((S, S)), np.zeros(S), np.zeros((S, N, 3)), np.zeros((N, 3, 3)),
                  np.zeros((N, 3)), 0.0)
    idx = np.flatnonzero(obs.active) if sel.obs is None else np.asarray(sel.obs, np.int64)
    # 1. reprojection, 2. priors, 3. IMU
    _reprojection(x, obs, fac, idx, sysm, trial)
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
    A = sysm.A + lam * np.diag(dA)
    C = sysm.C.copy()
    dC = np.maximum(np.diagonal(sysm.C, axis1=1, axis2=2), _DIAG_MIN)
    C[:, [0, 1, 2], [0, 1, 2]] += lam * dC
    return A, C


def _b_rows(S: int) -> np.ndarray:
    """Rows of B that can be non-zero: the keyframe poses and the globals (not v, b_g, b_a)."""
    K = (S - G_DIM) // KF_DIM
    return np.r_[(KF_DIM * np.arange(K)[:, None] + np.arange(6)[None, :]).reshape(-1), np.arange(KF_DIM * K, S)]


def _reduced(A, C, B, g_s, g_l):
    """Schur complement over the landmarks: (A - B C^-1 B^T, g_s - B C^-1 g_l, C^-1), computed
    on the rows of B that can be non-zero."""
    S, N = B.shape[0], B.shape[1]
    Ci = inv3_batch(C) if N else C
    rows = _b_rows(S)
    Bn = B[rows]                                                   # (R, N, 3)
    BCi = np.transpose(np.matmul(np.transpose(Bn, (1, 0, 2)), Ci), (1, 0, 2))   # B C^-1
    Bf, BCf = Bn.reshape(rows.size, 3 * N), BCi.reshape(rows.size, 3 * N)
    Ar = A.copy()
    Ar[np.ix_(rows, rows)] -= BCf @ Bf.T
    gr = g_s.copy()
    gr[rows] -= BCf @ g_l.reshape(-1)
    return Ar, gr, Ci


def _cho_solve_pd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for a symmetric positive definite M by Cholesky (raises LinAlgError otherwise).

    Note: these matrices are small (<= 15 K + 7); with OpenBLAS's default threads on a loaded
    2-core machine every BLAS/LAPACK call here became 10-100x slower (threads spin-waiting);
    run with OPENBLAS_NUM_THREADS=1 (benchmarks/bench_window.py does)."""
    try:
        cf = scipy.linalg.cho_factor(M, lower=True, check_finite=False)
    except scipy.linalg.LinAlgError as exc:
        raise np.linalg.LinAlgError(str(exc)) from exc
    return scipy.linalg.cho_solve(cf, b, check_finite=False)


def solve_step(sysm: System, active: np.ndarray, lam: float):
    """LM step (dx_s (S,), dP (N, 3), predicted decrease) or None when the reduced system is not
    positive definite. `active` (S,) bool: variables that move."""
    A, C = _damped(sysm, lam)
    Ar, gr, Ci = _reduced(A, C, sysm.B, sysm.g_s, sysm.g_l)
    if not (np.all(np.isfinite(Ar)) and np.all(np.isfinite(Ci))):
        return None                                                # a singular landmark block
    act = np.flatnonzero(active)
    dxs = np.zeros(sysm.S)
    if act.size:
        try:
            dxs[act] = -_cho_solve_pd(Ar[np.ix_(act, act)], gr[act])
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(dxs)):
            return None
    rhs = sysm.g_l + np.einsum("sni,s->ni", sysm.B, dxs)
    dP = -np.einsum("nij,nj->ni", Ci, rhs)
    # predicted decrease of the undamped quadratic model: -(2 g^T dx + dx^T H dx)
    BdP = np.einsum("sni,ni->s", sysm.B, dP)
    quad = dxs @ sysm.A @ dxs + 2.0 * dxs @ BdP + np.einsum("ni,nij,nj->", dP, sysm.C, dP)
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
    Ar, _, Ci = _reduced(sysm.A, sysm.C, sysm.B, sysm.g_s, sysm.g_l)
    act = np.flatnonzero(active)
    cov_s = np.zeros((sysm.S, sysm.S))
    if act.size:
        M = Ar[np.ix_(act, act)]
        try:
            cov_s[np.ix_(act, act)] = _cho_solve_pd(M, np.eye(act.size))
        except np.linalg.LinAlgError:
            cov_s[np.ix_(act, act)] = np.linalg.pinv(M)
    rows = _b_rows(sysm.S)
    N = sysm.C.shape[0]
    BCi = np.transpose(np.matmul(np.transpose(sysm.B[rows], (1, 0, 2)), Ci), (1, 0, 2))   # (R, N, 3)
    T = (cov_s[np.ix_(rows, rows)] @ BCi.reshape(rows.size, 3 * N)).reshape(rows.size, N, 3)
    cov_P = Ci + np.matmul(np.transpose(BCi, (1, 2, 0)), np.transpose(T, (1, 0, 2)))
    return 0.5 * (cov_s + cov_s.T), 0.5 * (cov_P + np.transpose(cov_P, (0, 2, 1)))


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
    sysm = assemble(x, obs, fac)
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
        sys_new = assemble(x_new, obs, fac, trial=True)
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

