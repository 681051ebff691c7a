"""IMU propagation (R2LIVE Section IV-B..D, Appendix A) and static initialisation.

Continuous model (eq. 2; DESIGN.md section 3):

    dR_GI/dt = R_GI [w_m - b_g - n_g]x,  dp_GI/dt = v_G,  dv_G/dt = R_GI (a_m - b_a - n_a) + g,
    db_g/dt = n_bg,  db_a/dt = n_ba,  g = [0, 0, -|g|].

(The paper's eq. (3) prints "- g" and "n_g" in the acceleration row; both are typos: gravity is
added, and the accelerometer noise is n_a.)

Discrete model (eq. 3/5), inputs held constant over dt (zero-order hold; the input of one step is
the mean of the two IMU samples that bound it, see `ImuPropagator`). With w = w_m - b_g and
a = a_m - b_a:

    R+ = R Exp(w dt),  E = Exp(w dt / 2),  a_G = R E a + g,
    p+ = p + v dt + 1/2 a_G dt^2,  v+ = v + a_G dt.

Two deliberate refinements of eq. (3)/(5): the acceleration is rotated with the mid-interval
attitude R E (the paper's R_i is first-order accurate: its error grows like |w| |a| dt per unit
time, ~0.1 m/s over 5 s at 1 rad/s), and p+ keeps the 1/2 a dt^2 term of the supplementary,
Section B. Error-state Jacobians of exactly this map (eq. 7, Appendix A), derived for the right
perturbation and checked against central differences in tests/test_imu_propagation.py, with
J = J_r(w dt), Jh = J_r(w dt / 2), C = R E [a]x Jh dt / 2:

    dr+ = Exp(-w dt) dr - J dt (db_g + n_g)
    dv+ = dv - R [E a]x dt dr + C dt (db_g + n_g) - R E dt (db_a + n_a)
    dp+ = dp + dt dv + dt/2 (the dv+ terms except dv)
    db_g+ = db_g + dt n_bg,  db_a+ = db_a + dt n_ba

(Appendix A prints J_r(w dt)^T and omits the dt of the bias column; the numerical test decides for
J_r(w dt) dt.) The discrete noise w = [n_g, n_a, n_bg, n_ba] is white with covariance
diag(sigma_g^2, sigma_a^2, sigma_bg^2, sigma_ba^2) / dt, sigma_* being the continuous densities of
ImuConfig, so that F_w Q F_w^T grows like density^2 * dt.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..config import ImuConfig
from ..errors import EstimatorError, InitializationError
from ..geometry.so3 import SKEW9
from .state import DIM, LAYOUT, FilterState, NavState

log = logging.getLogger(__name__)

_R, _P, _V, _BG, _BA = (LAYOUT[n] for n in ("r_GI", "p_GI", "v_G", "b_g", "b_a"))
NOISE_DIM = 12  # [n_g, n_a, n_bg, n_ba]


_I3 = np.eye(3)


def _skew3(v) -> np.ndarray:
    """[v]x for one 3-vector (fast path of geometry.skew for the per-sample loop)."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _exp_jr3(r) -> tuple[np.ndarray, np.ndarray]:
    """(Exp(r), J_r(r)) for one rotation vector; equals geometry.exp_so3 / jr (tested), without
    their vectorisation overhead. Taylor series below 1e-4 rad."""
    K = _skew3(r)
    K2 = K @ K
    A, B, C = _so3_series(float(r[0]) ** 2 + float(r[1]) ** 2 + float(r[2]) ** 2)
    return _I3 + A * K + B * K2, _I3 - B * K + C * K2


def _so3_series(t2: float) -> tuple[float, float, float]:
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) for t^2 = |r|^2: Exp(r) = I + A K + B K^2,
    J_r(r) = I - B K + C K^2 with K = [r]x. Taylor series below 1e-4 rad."""
    if t2 < 1e-8:
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    t = math.sqrt(t2)
    s, c = math.sin(t), math.cos(t)
    return s / t, (1.0 - c) / t2, (t - s) / (t2 * t)


_EYE21 = np.eye(DIM)


def _block_flat_index(shape: tuple[int, int], blocks) -> np.ndarray:
    """Flat indices into an array of `shape` of its 3x3 blocks (row slice, column slice), in the
    element order of the blocks stacked as a (3 * len(blocks), 3) array: one `put` fills them all."""
    idx = np.arange(shape[0] * shape[1]).reshape(shape)
    return np.concatenate([idx[r, c] for r, c in blocks]).ravel()


# the non-constant blocks of F_dx and F_w (eq. 7, Appendix A), in the order `step` stacks them
_F_IDX = _block_flat_index((DIM, DIM), ((_R, _R), (_R, _BG), (_V, _R), (_V, _BG), (_V, _BA), (_P, _V),
                                        (_P, _R), (_P, _BG), (_P, _BA)))
_FW_IDX = _block_flat_index((DIM, NOISE_DIM), ((_R, slice(0, 3)), (_V, slice(0, 3)), (_V, slice(3, 6)),
                                               (_P, slice(0, 3)), (_P, slice(3, 6)), (_BG, slice(6, 9)),
                                               (_BA, slice(9, 12))))


def _exp_jr_half_full(r) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Exp(r/2), J_r(r/2), Exp(r), J_r(r)) for one rotation vector; equal to `_exp_jr3` of r/2 and
    r (tested). Each is a I + b K + c K^2 with K = [r]x and K^2 = r r^T - |r|^2 I, so all four come
    from one (4x3) @ (3x9) product. Taylor series below 1e-4 rad as in `_exp_jr3`."""
    x, y, z = float(r[0]), float(r[1]), float(r[2])
    t2 = x * x + y * y + z * z
    coef = []
    for sc, tt2 in ((0.5, 0.25 * t2), (1.0, t2)):
        A, B, C = _so3_series(tt2)
        s2 = sc * sc
        for b, c2 in ((A * sc, B * s2), (-B * sc, C * s2)):   # Exp, then J_r
            coef.append((1.0 - c2 * t2, b, c2))
    basis = np.array([[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      [0.0, -z, y, z, 0.0, -x, -y, x, 0.0],
                      [x * x, x * y, x * z, x * y, y * y, y * z, x * z, y * z, z * z]])
    out = (np.array(coef) @ basis).reshape(4, 3, 3)
    return out[0], out[1], out[2], out[3]


def gravity_vector(gravity_m_s2: float) -> np.ndarray:
    """g in G (z up): [0, 0, -|g|] m/s^2."""
    return np.array([0.0, 0.0, -float(gravity_m_s2)])


# ---- the discrete model and its Jacobians ------------------------------------------------------

def propagate_mean(nav: NavState, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray, dt_s: float,
                   g_G: np.ndarray) -> NavState:
    """eq. (5): x+ = x (+) dt f(x, u, 0) with the held input u = (gyro, accel) over dt_s seconds."""
    w = np.asarray(gyro_rad_s, np.float64) - nav.b_g
    a = np.asarray(accel_m_s2, np.float64) - nav.b_a
    E, _ = _exp_jr3(0.5 * dt_s * w)
    a_G = nav.R_GI @ (E @ a) + g_G
    R = nav.R_GI @ (E @ E)  # Exp(w dt) = Exp(w dt/2)^2
    return NavState._fresh(R, nav.p_GI + nav.v_G * dt_s + 0.5 * a_G * dt_s * dt_s, nav.R_IC, nav.p_IC,
                           nav.v_G + a_G * dt_s, nav.b_g, nav.b_a, nav.t_s + dt_s)


def error_jacobians(nav: NavState, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                    dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """eq. (7), Appendix A: (F_dx (21x21), F_w (21x12)) of the discrete model at `nav`."""
    w = np.asarray(gyro_rad_s, np.float64) - nav.b_g
    a = np.asarray(accel_m_s2, np.float64) - nav.b_a
    R = nav.R_GI
    E, Jh = _exp_jr3(0.5 * dt_s * w)
    Ew, Jw = _exp_jr3(w * dt_s)
    RE = R @ E
    Jr_dt = Jw * dt_s
    v_r = -dt_s * (RE @ _skew3(a) @ E.T)              # -R [E a]x dt = -R E [a]x E^T dt
    v_g = (0.5 * dt_s * dt_s) * (RE @ _skew3(a) @ Jh)  # C dt
    v_a = -dt_s * RE
    F = np.eye(DIM)
    F[_R, _R] = Ew.T                                   # Exp(-w dt)
    F[_R, _BG] = -Jr_dt
    F[_V, _R], F[_V, _BG], F[_V, _BA] = v_r, v_g, v_a
    F[_P, _V] = dt_s * _I3
    F[_P, _R], F[_P, _BG], F[_P, _BA] = 0.5 * dt_s * v_r, 0.5 * dt_s * v_g, 0.5 * dt_s * v_a
    Fw = np.zeros((DIM, NOISE_DIM))
    Fw[_R, 0:3] = -Jr_dt
    Fw[_V, 0:3], Fw[_V, 3:6] = v_g, v_a
    Fw[_P, 0:3], Fw[_P, 3:6] = 0.5 * dt_s * v_g, 0.5 * dt_s * v_a
    Fw[_BG, 6:9] = dt_s * _I3
    Fw[_BA, 9:12] = dt_s * _I3
    return F, Fw


def noise_covariance(cfg: ImuConfig, dt_s: float) -> np.ndarray:
    """Discrete covariance (12x12) of w = [n_g, n_a, n_bg, n_ba] held over dt_s: density^2 / dt."""
    d = np.repeat([cfg.gyro_noise_density ** 2, cfg.accel_noise_density ** 2,
                   cfg.gyro_random_walk ** 2, cfg.accel_random_walk ** 2], 3)
    return np.diag(d / max(dt_s, 1e-9))


@dataclass(frozen=True)
class ImuStep:
    """One propagation interval [t0_s, t0_s + dt_s] with its start pose and the held inputs.

    Used by deskew: inside the interval R(t) = R_GI Exp(w (t - t0)), p(t) = p_GI + v_G (t - t0)
    + 1/2 a_G (t - t0)^2, where w is the bias-corrected body rate (rad/s) and a_G the world
    acceleration including gravity (m/s^2).
    """

    t0_s: float
    dt_s: float
    R_GI: np.ndarray
    p_GI: np.ndarray
    v_G: np.ndarray
    w_I: np.ndarray
    a_G: np.ndarray


@dataclass(frozen=True, eq=False)
class StepBatch:
    """K consecutive propagation intervals as arrays: the batch form of a list of `ImuStep`
    (row k is step k, same meaning and units): t0_s, dt_s (K,) s; R_GI (K,3,3), p_GI (K,3) m,
    v_G (K,3) m/s at each step's start; w_I (K,3) rad/s and a_G (K,3) m/s^2 held over it."""

    t0_s: np.ndarray
    dt_s: np.ndarray
    R_GI: np.ndarray
    p_GI: np.ndarray
    v_G: np.ndarray
    w_I: np.ndarray
    a_G: np.ndarray

    def __len__(self) -> int:
        return int(self.t0_s.shape[0])

    @classmethod
    def from_steps(cls, steps) -> "StepBatch":
        """From a sequence of ImuStep (or a StepBatch, returned as is)."""
        if isinstance(steps, StepBatch):
            return steps
        steps = list(steps)
        if not steps:
            return cls(*(np.zeros((0,) + s) for s in ((), (), (3, 3), (3,), (3,), (3,), (3,))))
        return cls(np.array([s.t0_s for s in steps], np.float64), np.array([s.dt_s for s in steps], np.float64),
                   *(np.stack([getattr(s, n) for s in steps]) for n in ("R_GI", "p_GI", "v_G", "w_I", "a_G")))

    @classmethod
    def concat(cls, batches) -> "StepBatch":
        """The batches one after the other (one batch: returned as is)."""
        batches = list(batches)
        if len(batches) == 1:
            return batches[0]
        return cls(*(np.concatenate([getattr(b, n) for b in batches]) for n in _BATCH_FIELDS))

    def tail(self, n: int) -> "StepBatch":
        """The last n steps (all of them when there are fewer)."""
        if len(self) <= n:
            return self
        return StepBatch(*(getattr(self, f)[len(self) - n:] for f in _BATCH_FIELDS))

    def rebased(self, dR: np.ndarray, p_old: np.ndarray, p_new: np.ndarray) -> "StepBatch":
        """The rigid correction x -> dR (x - p_old) + p_new (in G) applied to every step."""
        return StepBatch(self.t0_s, self.dt_s, np.matmul(dR, self.R_GI), (self.p_GI - p_old) @ dR.T + p_new,
                         self.v_G @ dR.T, self.w_I, self.a_G @ dR.T)

    def steps(self) -> list[ImuStep]:
        """The same steps as ImuStep records."""
        return [ImuStep(float(self.t0_s[k]), float(self.dt_s[k]), self.R_GI[k], self.p_GI[k], self.v_G[k],
                        self.w_I[k], self.a_G[k]) for k in range(len(self))]


_BATCH_FIELDS = ("t0_s", "dt_s", "R_GI", "p_GI", "v_G", "w_I", "a_G")


# ---- batch propagation: `ImuPropagator.step` for K steps at once --------------------------------
#
# Mean (eq. 5): the attitudes R_k = R_0 M_k, M_k the log-depth prefix product of the Exp(w_l dt_l)
# (M_0 = I), then a_G, and v, p by cumulative sums. Covariance (eq. 7): with the rotation error
# taken in the frame of R_0, rho = M_k dr, the step map becomes unit lower-triangular, because
# M_(k+1) Exp(-w dt) = M_k and -R_k [E a]x E^T dt dr = -dt R_0 [f]x rho with f = M_k E a:
#
#     rho+ = rho + Gam (db_g + n_g),                    Gam = -dt M_(k+1) J_r(w dt)
#     dv+  = dv + Lam rho + v_g (db_g + n_g) + v_a (db_a + n_a),          Lam = -dt R_0 [f]x
#     dp+  = dp + dt dv + dt/2 (Lam rho + v_g (db_g + n_g) + v_a (db_a + n_a))
#
# (v_g, v_a the blocks of `step`). The product of the step maps from step m to the end is then
# closed form: rho -> rho, dv += Vrho_m rho, dp += Prho_m rho + tau_m dv with the suffix sums
# Vrho_m = sum_(l>=m) Lam_l, Prho_m = sum_(l>=m) (dt_l/2 + tau_(l+1)) Lam_l, tau_m = sum_(l>=m) dt_l.
# So P_K = Phi P Phi^T + sum_k W_k diag(q_k) W_k^T needs no sequential matrix products; at the
# end dr = M_K^T rho (M_0 = I: no change of coordinates at the start, nor any use of R_0^T R_0 = I).

_Y = np.r_[0:6, 12:15]          # the error-state rows of [dr, dp, dv] (the 9 that F_dx changes)


def _skew_batch(v: np.ndarray) -> np.ndarray:
    """[v_k]x for (K,3) -> (K,3,3)."""
    return (v @ SKEW9).reshape(-1, 3, 3)


def _half_coefficients(t2: float) -> tuple[float, ...]:
    """(I, K, K^2) coefficients of Exp(r/2) then J_r(r/2) for |r|^2 = t2 (`_so3_series` of |r/2|).
    Python floats: for the ~20 steps of a scan cheaper than a dozen NumPy calls on cold caches."""
    A, B, C = _so3_series(0.25 * t2)
    cE, cJ = 0.25 * B, 0.25 * C
    return 1.0 - cE * t2, 0.5 * A, cE, 1.0 - cJ * t2, -0.5 * B, cJ


def _exp_jr_batch(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Exp(r/2), J_r(r/2), Exp(r), J_r(r)), each (K,3,3), for (K,3) rotation vectors: the batch form
    of `_exp_jr_half_full`. The half-angle pair is a I + b K + c K^2 (K = [r]x, K^2 = r r^T - |r|^2 I);
    then Exp(r) = Exp(r/2)^2 and J_r(r) = (I + Exp(-r/2)) J_r(r/2) / 2 (split the integral
    J_r(r) = int_0^1 Exp(-s r) ds at s = 1/2)."""
    n = r.shape[0]
    basis = np.empty((n, 3, 3, 3))                              # [I, K, r r^T] per row
    basis[:, 0] = _I3
    np.matmul(r, SKEW9, out=basis[:, 1].reshape(n, 9))
    np.multiply(r[:, :, None], r[:, None, :], out=basis[:, 2])
    t2 = basis[:, 2].reshape(n, 9)[:, ::4].sum(axis=1)          # trace of r r^T = |r|^2
    coef = np.array([_half_coefficients(x) for x in t2.tolist()]).reshape(n, 2, 3)
    EJ = np.matmul(coef, basis.reshape(n, 3, 9)).reshape(n, 2, 3, 3)
    E, Jh = EJ[:, 0], EJ[:, 1]
    Jw = np.matmul(E.transpose(0, 2, 1), Jh)
    Jw += Jh
    Jw *= 0.5
    return E, Jh, np.matmul(E, E), Jw


def _step_inputs(t: np.ndarray, U: np.ndarray, Ue: np.ndarray, max_gap_s: float, rate_hz: float):
    """Per-step (t0 (K,), dt (K,), [gyro, accel] (K,6)) from the targets t[0..n] (t[0] the state's
    time) with the inputs U (n+1, 6) from which each interval starts and Ue (n, 6) at which it
    ends (U[1:] but where a target's input was replaced): the rule of
    `ImuPropagator.propagate_to`, i.e. one step with the mean of the bounding inputs per interval,
    or, for an interval longer than max_gap_s, ceil(dt rate_hz) sub-steps holding the earlier input."""
    dt = np.diff(t)
    gap = dt > max_gap_s
    um = U[:-1] + Ue
    um *= 0.5
    if not gap.any():
        return t[:-1], dt, um
    n = np.where(gap, np.maximum(1, np.ceil(dt * rate_hz)), 1).astype(np.int64)
    um[gap] = U[:-1][gap]
    sub = np.repeat(dt / n, n)
    j = np.arange(sub.size) - np.repeat(np.cumsum(n) - n, n)       # index within the interval
    return np.repeat(t[:-1], n) + j * sub, sub, np.repeat(um, n, axis=0)


def _rotation_chain(R0: np.ndarray, Ew: np.ndarray) -> np.ndarray:
    """(K+1,3,3) attitudes R_0 = R0, R_(k+1) = R_k Exp(w_k dt_k) (eq. 5), as a log-depth inclusive
    prefix product (Hillis-Steele: ceil(log2(K+1)) batched products instead of K)."""
    R = np.concatenate((R0[None], Ew))
    s = 1
    while s < R.shape[0]:
        R[s:] = np.matmul(R[:-s], R[s:])
        s *= 2
    return R


def _mean_batch(nav: NavState, R: np.ndarray, E: np.ndarray, a: np.ndarray, dt: np.ndarray, g_G: np.ndarray):
    """eq. (5) over K steps given the attitudes R (K+1,3,3): (RE = R_k E_k, a_G (K,3), start
    positions p and velocities v (K+1,3))."""
    K = dt.shape[0]
    RE = np.matmul(R[:K], E)
    a_G = np.matmul(RE, a[:, :, None])[:, :, 0] + g_G     # a_G = R E a + g
    v = np.cumsum(np.concatenate((nav.v_G[None], a_G * dt[:, None])), axis=0)          # v+ = v + a_G dt
    p = np.cumsum(np.concatenate((nav.p_GI[None], v[:K] * dt[:, None] + (0.5 * dt * dt)[:, None] * a_G)), axis=0)
    return RE, a_G, p, v


def _suffix_sum(X: np.ndarray) -> np.ndarray:
    """S[m] = sum_(l >= m) X[l] along axis 0, with one more row S[K] = 0."""
    K = X.shape[0]
    S = np.empty((K + 1,) + X.shape[1:])
    S[K] = 0.0
    np.cumsum(X[::-1], axis=0, out=S[K - 1::-1])
    return S


def _compose_cov(M: np.ndarray, R0: np.ndarray, RE: np.ndarray, E: np.ndarray, Jh: np.ndarray, Jw: np.ndarray,
                 a: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eq. (7), Appendix A composed over K steps (see the section comment): (Phi (21,21), W (21, 12 K))
    with P_K = Phi P_0 Phi^T + W diag(q) W^T, q the (K, 12) noise variances flattened. M (K+1,3,3):
    the attitudes relative to R0; RE = R0 M_k E_k."""
    K = dt.shape[0]
    d3, h3 = dt[:, None, None], 0.5 * dt[:, None, None]
    tau = _suffix_sum(dt)                                        # tau_m = t_K - t_m
    c3 = h3 + tau[1:, None, None]
    # 1. suffix sums [Prho; Vrho] (K+1, 6, 3) of [(dt/2 + tau_(l+1)) Lam_l; Lam_l], Lam = -dt R_0 [f]x
    f = np.matmul(np.matmul(M[:K], E), a[:, :, None])[:, :, 0]
    L = np.empty((K, 6, 3))
    np.multiply(-d3, np.matmul(R0, _skew_batch(f)), out=L[:, 3:])
    np.multiply(c3, L[:, 3:], out=L[:, :3])
    PV = _suffix_sum(L)
    # 2. D_k (K, 9, 6): the effect of [db_g + n_g, db_a + n_a] during step k on [rho, dp, dv] at the end
    Gam = -d3 * np.matmul(M[1:], Jw)                             # -dt M_(k+1) J_r(w dt)
    VV = np.concatenate(((h3 * d3) * np.matmul(np.matmul(RE, _skew_batch(a)), Jh), -d3 * RE), axis=2)  # [v_g, v_a]
    D = np.empty((K, 9, 6))
    D[:, 0:3, 0:3] = Gam
    D[:, 0:3, 3:6] = 0.0
    np.multiply(c3, VV, out=D[:, 3:6])
    D[:, 6:9] = VV
    D[:, 3:9, 0:3] += np.matmul(PV[1:], Gam)
    C = _suffix_sum(D)                                           # of a bias change before step m
    # 3. in rho coordinates, then dr = M_K^T rho at the end: Phi = T_K Phi_rho, W = T_K W_rho
    Phi = np.eye(DIM)
    Phi[_P, _R], Phi[_V, _R] = PV[0, :3], PV[0, 3:]
    Phi[_P, _V] = tau[0] * _I3
    Phi[_Y, 15:21] = C[0]
    W = np.zeros((DIM, K, NOISE_DIM))
    W[_Y, :, 0:6] = D.transpose(1, 0, 2)                         # n_g, n_a
    W[_Y, :, 6:12] = (C[1:] * d3).transpose(1, 0, 2)             # n_bg, n_ba through the biases
    W[_BG, :, 6:9] = W[_BA, :, 9:12] = (d3 * _I3).transpose(1, 0, 2)
    W = W.reshape(DIM, -1)
    MKt = M[K].T
    Phi[_R, :] = MKt @ Phi[_R, :]
    W[_R] = MKt @ W[_R]
    return Phi, W


@dataclass
class ImuCounters:
    """Per-run IMU health counters (reported by the estimator)."""

    samples: int = 0
    out_of_order: int = 0
    gaps: int = 0
    gap_time_s: float = 0.0
    max_dt_s: float = 0.0


class ImuPropagator:
    """Propagates a FilterState through IMU samples (eq. 5 mean, eq. 7 covariance).

    It remembers the input at the state's time. A step to time t with input u_t uses the mean of
    the remembered input and u_t (trapezoidal input over a ZOH step). An interval longer than
    `max_gap_s` is an IMU gap: it is bridged by holding the last input, in sub-steps of at most
    one nominal IMU period, counted in `counters` and flagged by `take_gap_flag()`.

    Two equivalent paths: `propagate_to` applies one target at once (`step` per interval: the
    reference); `push` only queues it and `flush` applies everything queued in one batch
    (`propagate_steps`: the same steps, to float rounding, without a per-sample NumPy loop).
    The estimator pushes every sample and flushes when a scan / image needs the state.
    """

    def __init__(self, cfg: ImuConfig, g_G: np.ndarray | None = None):
        self.cfg = cfg
        self.g_G = gravity_vector(cfg.gravity_m_s2) if g_G is None else np.asarray(g_G, np.float64)
        self.counters = ImuCounters()
        self._q_density2 = np.repeat([cfg.gyro_noise_density ** 2, cfg.accel_noise_density ** 2,
                                      cfg.gyro_random_walk ** 2, cfg.accel_random_walk ** 2], 3)
        self._u: tuple[np.ndarray, np.ndarray] | None = None
        self._gap_flag = False
        # queued targets of the batch path (push / flush): their times, and their inputs as
        # [gyro_0, accel_0, gyro_1, accel_1, ...] with the input at the state's time first
        self._qt: list[float] = []
        self._qu: list[np.ndarray] = []
        self._q_end: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # target -> its input before a replacement

    def reset(self, gyro_rad_s, accel_m_s2) -> None:
        """Set the input at the state's current time (after initialisation); drops queued targets."""
        self._u = (np.asarray(gyro_rad_s, np.float64).copy(), np.asarray(accel_m_s2, np.float64).copy())
        self._qt, self._qu, self._q_end = [], [], {}

    @property
    def last_input(self) -> tuple[np.ndarray, np.ndarray]:
        if self._u is None:
            raise InitializationError("IMU propagator used before initialisation (call reset first)")
        return self._u

    def take_gap_flag(self) -> bool:
        """True when a gap was bridged since the last call (then cleared)."""
        f, self._gap_flag = self._gap_flag, False
        return f

    def step(self, fs: FilterState, gyro, accel, dt_s: float) -> ImuStep:
        """One ZOH step of eq. (5) and eq. (7) with a held input. Same numbers as
        `propagate_mean` + `error_jacobians` + `noise_covariance` (to ~1e-15, tested), with the
        rotation terms computed once per step instead of once per function."""
        nav = fs.nav
        w = np.asarray(gyro, np.float64) - nav.b_g
        a = np.asarray(accel, np.float64) - nav.b_a
        E, Jh, Ew, Jw = _exp_jr_half_full(w * dt_s)
        R = nav.R_GI
        RE = R @ E
        a_G = RE @ a + self.g_G
        RESa = RE @ _skew3(a)
        h = 0.5 * dt_s
        v_r = -dt_s * (RESa @ E.T)           # -R [E a]x dt
        v_g = (h * dt_s) * (RESa @ Jh)       # C dt
        v_a = -dt_s * RE
        mJr_dt, dI = -(Jw * dt_s), dt_s * _I3
        hv_g, hv_a = h * v_g, h * v_a
        # eq. (7), Appendix A (the blocks of error_jacobians; one `put` each for F and F_w instead
        # of 16 slice assignments, the same numbers bit for bit: ~5 % of the step)
        F = _EYE21.copy()
        F.put(_F_IDX, np.concatenate((Ew.T, mJr_dt, v_r, v_g, v_a, dI, h * v_r, hv_g, hv_a)))
        Fw = np.zeros((DIM, NOISE_DIM))
        Fw.put(_FW_IDX, np.concatenate((mJr_dt, v_g, v_a, hv_g, hv_a, dI, dI)))
        q = self._q_density2 / max(dt_s, 1e-9)  # noise_covariance's diagonal
        rec = ImuStep(nav.t_s, dt_s, R, nav.p_GI, nav.v_G, w, a_G)
        fs.set_nav(NavState._fresh(R @ Ew, nav.p_GI + nav.v_G * dt_s + (0.5 * dt_s * dt_s) * a_G, nav.R_IC,
                                   nav.p_IC, nav.v_G + a_G * dt_s, nav.b_g, nav.b_a, nav.t_s + dt_s))
        fs.propagate_cov(F, (Fw * q) @ Fw.T)
        return rec

    # ---- batch path: queue the samples, propagate them all at once when the state is needed ----
    def time_s(self, fs: FilterState) -> float:
        """The filter time (s) once the queued targets are applied: the last queued target's time,
        else fs's own."""
        return self._qt[-1] if self._qt else fs.nav.t_s

    @property
    def pending(self) -> int:
        """Number of queued targets (0: fs is up to date)."""
        return len(self._qt)

    def push(self, fs: FilterState, t_s: float, gyro, accel) -> None:
        """Queue the propagation to `t_s` where the input is (gyro, accel): `propagate_to`
        deferred until `flush` (same steps; gaps are counted and flagged here already)."""
        g1, a1 = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
        t_now = self.time_s(fs)
        dt = float(t_s) - t_now
        qu = self._qu
        if dt <= 0.0:                        # no time elapses: only the input changes
            if self._qt:                     # (the step into the last target keeps its end input)
                self._q_end.setdefault(len(self._qt) - 1, (qu[-2], qu[-1]))
                qu[-2], qu[-1] = g1, a1
            self._u = (g1, a1)
            return
        if not self._qt:
            qu[:] = self.last_input
        qu += (g1, a1)
        self.counters.max_dt_s = max(self.counters.max_dt_s, dt)
        if dt > self.cfg.max_gap_s:
            self.counters.gaps += 1
            self.counters.gap_time_s += dt
            self._gap_flag = True
            log.warning("IMU gap of %.3f s at t=%.3f s bridged by holding the last sample", dt, t_now)
        self._qt.append(float(t_s))
        self._u = (g1, a1)

    def flush(self, fs: FilterState) -> StepBatch | None:
        """Apply the queued targets to `fs` in one batch (eq. 5 mean, eq. 7 covariance; equal to
        calling `propagate_to` per target, to float rounding). Returns the steps (None: none)."""
        if not self._qt:
            return None
        t = np.array([fs.nav.t_s] + self._qt)
        U = np.array(self._qu).reshape(-1, 6)          # rows [gyro, accel], the state's time first
        Ue = U[1:]
        if self._q_end:
            Ue = Ue.copy()
            for i, (g, a) in self._q_end.items():
                Ue[i, :3], Ue[i, 3:] = g, a
        t0, dt, um = _step_inputs(t, U, Ue, self.cfg.max_gap_s, self.cfg.rate_hz)
        self._qt, self._qu, self._q_end = [], [], {}
        return self.propagate_steps(fs, t0, dt, um[:, :3], um[:, 3:], float(t[-1]))

    def propagate_steps(self, fs: FilterState, t0_s: np.ndarray, dt_s: np.ndarray, gyro: np.ndarray,
                        accel: np.ndarray, t_end_s: float) -> StepBatch:
        """K held-input steps (`step` K times) in one batch; fs ends stamped at t_end_s."""
        nav = fs.nav
        w, a = gyro - nav.b_g, accel - nav.b_a
        E, Jh, Ew, Jw = _exp_jr_batch(w * dt_s[:, None])          # Exp / J_r of w dt / 2 and w dt
        M = _rotation_chain(_I3, Ew)                              # 1. mean, eq. (5): R_k = R_0 M_k
        R = np.matmul(nav.R_GI, M)
        RE, a_G, p, v = _mean_batch(nav, R, E, a, dt_s, self.g_G)
        Phi, W = _compose_cov(M, nav.R_GI, RE, E, Jh, Jw, a, dt_s)   # 2. eq. (7)
        q = self._q_density2[None, :] / np.maximum(dt_s, 1e-9)[:, None]  # noise_covariance's diagonal
        fs.propagate_cov_composed(Phi, W, q.ravel())
        K = dt_s.shape[0]
        fs.set_nav(NavState._fresh(R[K], p[K], nav.R_IC, nav.p_IC, v[K], nav.b_g, nav.b_a, t_end_s))
        return StepBatch(t0_s, dt_s, R[:K], p[:K], v[:K], w, a_G)

    # ---- per-sample path (the reference of the batch path) ------------------------------------
    def propagate_to(self, fs: FilterState, t_s: float, gyro, accel) -> list[ImuStep]:
        """Propagate `fs` from its time to `t_s` where the input is (gyro, accel)."""
        if self._qt:
            raise EstimatorError("ImuPropagator.propagate_to with queued targets: call flush(fs) first")
        g0, a0 = self.last_input
        g1, a1 = np.asarray(gyro, np.float64), np.asarray(accel, np.float64)
        dt = float(t_s) - fs.nav.t_s
        if dt <= 0.0:
            self._u = (g1, a1)
            return []
        self.counters.max_dt_s = max(self.counters.max_dt_s, dt)
        steps: list[ImuStep] = []
        if dt > self.cfg.max_gap_s:
            # 1. gap: hold the last input, sub-steps of one nominal period
            self.counters.gaps += 1
            self.counters.gap_time_s += dt
            self._gap_flag = True
            log.warning("IMU gap of %.3f s at t=%.3f s bridged by holding the last sample", dt, fs.nav.t_s)
            n = max(1, int(math.ceil(dt * self.cfg.rate_hz)))
            for _ in range(n):
                steps.append(self.step(fs, g0, a0, dt / n))
        else:
            steps.append(self.step(fs, 0.5 * (g0 + g1), 0.5 * (a0 + a1), dt))
        fs.set_nav(fs.nav.at_time(t_s))  # remove the round-off of t + dt
        self._u = (g1, a1)
        return steps

    def input_at(self, t_s: float, t_now_s: float, t_next_s: float, gyro_next, accel_next):
        """Input at t_s in [t_now_s, t_next_s] by linear interpolation toward the next sample
        (the held last input when that interval is a gap)."""
        g0, a0 = self.last_input
        span = t_next_s - t_now_s
        if span <= 0.0 or span > self.cfg.max_gap_s:
            return g0, a0
        s = min(max((t_s - t_now_s) / span, 0.0), 1.0)
        return g0 + s * (np.asarray(gyro_next) - g0), a0 + s * (np.asarray(accel_next) - a0)


# ---- static initialisation ---------------------------------------------------------------------

@dataclass(frozen=True)
class StaticInit:
    """Result of static initialisation at time `t_s` (the end of the resting window)."""

    t_s: float
    R_GI: np.ndarray          # roll/pitch from gravity, yaw = 0
    gyro_bias: np.ndarray     # mean gyro over the window (rad/s)
    accel_bias: np.ndarray    # component of the mean specific force along gravity beyond |g|
    gyro: np.ndarray          # last sample of the window (the input at t_s)
    accel: np.ndarray
    accel_norm_m_s2: float
    gyro_std: float
    accel_std: float
    n_samples: int


def rotation_from_gravity(accel_mean: np.ndarray) -> np.ndarray:
    """R_GI with yaw = 0 such that R_GI^T [0, 0, 1] = accel_mean / |accel_mean|.

    At rest the accelerometer reads the specific force R_GI^T (a_G - g) = R_GI^T [0, 0, |g|].
    R_GI = Ry(pitch) Rx(roll): R_GI^T e_z = [-sin p, sin r cos p, cos r cos p].
    """
    a = np.asarray(accel_mean, np.float64)
    roll = math.atan2(a[1], a[2])
    pitch = math.atan2(-a[0], math.hypot(a[1], a[2]))
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return Ry @ Rx


@dataclass
class StaticInitializer:
    """Finds the first window of `init_window_s` seconds where the IMU rests and initialises.

    At rest means the per-axis standard deviations stay below `init_max_gyro_std_rad_s` and
    `init_max_accel_std_m_s2`. Raises InitializationError when no such window appears within
    `init_timeout_s` of data, or when the resting accelerometer magnitude differs from gravity by
    more than `init_gravity_tolerance` (wrong units / scale).
    """

    cfg: ImuConfig
    _buf: deque = field(default_factory=deque)
    _t_first: float | None = None
    _best: tuple[float, float] = (math.inf, math.inf)

    def add(self, t_s: float, gyro, accel) -> StaticInit | None:
        """Add one sample (seconds, rad/s, m/s^2); returns the StaticInit once a window rests."""
        if self._t_first is None:
            self._t_first = float(t_s)
        if self._buf and t_s <= self._buf[-1][0]:
            return None  # out of order / duplicate: ignored before initialisation
        self._buf.append((float(t_s), np.asarray(gyro, np.float64), np.asarray(accel, np.float64)))
        while self._buf and t_s - self._buf[0][0] > self.cfg.init_window_s:
            self._buf.popleft()
        span = t_s - self._buf[0][0]
        if span >= self.cfg.init_window_s - 1.5 / self.cfg.rate_hz and len(self._buf) >= 10:
            res = self._try_window()
            if res is not None:
                return res
        if t_s - self._t_first > self.cfg.init_timeout_s:
            self._fail_never_rests()
        return None

    def _try_window(self) -> StaticInit | None:
        t = np.array([b[0] for b in self._buf])
        G = np.stack([b[1] for b in self._buf])
        A = np.stack([b[2] for b in self._buf])
        gstd, astd = float(G.std(0).max()), float(A.std(0).max())
        self._best = (min(self._best[0], gstd), min(self._best[1], astd))
        if gstd > self.cfg.init_max_gyro_std_rad_s or astd > self.cfg.init_max_accel_std_m_s2:
            return None
        a_mean = A.mean(0)
        norm = float(np.linalg.norm(a_mean))
        g = self.cfg.gravity_m_s2
        self._check_magnitude(norm, g)
        b_a = a_mean - g * a_mean / norm  # the along-gravity excess is the only observable bias part
        return StaticInit(float(t[-1]), rotation_from_gravity(a_mean), G.mean(0), b_a, G[-1], A[-1],
                          norm, gstd, astd, len(t))

    def _check_magnitude(self, norm: float, g: float) -> None:
        if abs(norm / g - 1.0) <= self.cfg.init_gravity_tolerance:
            return
        hint = ""
        if abs(norm - 1.0) < 0.15:
            hint = " It reads about 1.0: the accelerometer is in units of g; set io.accel_in_g: g."
        elif abs(norm / (g * g) - 1.0) < 0.15:
            hint = " It reads about |g|^2: the data were multiplied by g twice; set io.accel_in_g: m_s2."
        raise InitializationError(
            f"static initialisation: the resting accelerometer magnitude is {norm:.3f} m/s^2 but gravity "
            f"is {g:.3f} m/s^2 (relative difference {abs(norm / g - 1):.1%} > "
            f"imu.init_gravity_tolerance = {self.cfg.init_gravity_tolerance:.1%}).{hint} "
            "Check the accelerometer units and imu.gravity_m_s2.")

    def _fail_never_rests(self) -> None:
        gbest, abest = self._best
        raise InitializationError(
            f"static initialisation: the platform never rested for imu.init_window_s = "
            f"{self.cfg.init_window_s:g} s within the first imu.init_timeout_s = {self.cfg.init_timeout_s:g} s "
            f"of IMU data (quietest window: gyro std {gbest:.4f} rad/s vs limit "
            f"{self.cfg.init_max_gyro_std_rad_s:g}, accel std {abest:.3f} m/s^2 vs limit "
            f"{self.cfg.init_max_accel_std_m_s2:g}). Start the recording with the sensor at rest, or raise "
            "imu.init_max_gyro_std_rad_s / imu.init_max_accel_std_m_s2 (vibrating platforms).")


__all__ = ["gravity_vector", "propagate_mean", "error_jacobians", "noise_covariance", "ImuStep", "StepBatch",
           "ImuCounters", "ImuPropagator", "StaticInit", "StaticInitializer", "rotation_from_gravity",
           "NOISE_DIM"]
