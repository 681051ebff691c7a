"""On-manifold IMU preintegration between two keyframes (R2LIVE Section V, FG-OPM; after Forster
et al., "On-Manifold Preintegration for Real-Time Visual-Inertial Odometry", T-RO 2017). Our own
code (NumPy, float64).

Discrete scheme: exactly the filter's (estimator/imu.py, eq. 5 with the mid-interval attitude), so
that `predict` reproduces `ImuPropagator`'s mean to round-off. With the held input of step k,
w = gyro - b_g_bar, a = accel - b_a_bar (the linearisation biases), E = Exp(w dt / 2):

    dR+ = dR Exp(w dt),   dv+ = dv + dR E a dt,   dp+ = dp + dv dt + 1/2 dR E a dt^2

and between keyframes i and j (dt_ij = sum dt, g_G the gravity vector in G):

    R_j = R_i dR,   v_j = v_i + g dt_ij + R_i dv,   p_j = p_i + v_i dt_ij + 1/2 g dt_ij^2 + R_i dp.

Error state of the measurement, order [r_R, r_p, v, bg, ba] (15), in the filter's convention
(true = estimate (+) error, right perturbation on rotation): its one-step transition F and noise
map G are the rows/columns [r, p, v, b_g, b_a] of the filter's eq. (7) Jacobians with R = dR and
no gravity. cov <- F cov F^T + G Q G^T with Q = diag(sigma^2 / dt) (same discretisation as
imu.noise_covariance), so the bias random walks enter the bias rows (Forster's 9x9 A/B extended to
15, as in VINS-Mono). The product of the F's has the bias Jacobians in its bias columns:
dR(b_bar + db) ~= dR Exp(J_R_bg db_g), dv(b_bar + db) ~= dv + J_v_bg db_g + J_v_ba db_a, same for dp.

Residual (Forster eq. 45 with first-order bias correction; db = b_i - b_bar):

    r_R  = Log((dR Exp(J_R_bg db_g))^T R_i^T R_j)
    r_p  = R_i^T (p_j - p_i - v_i dt_ij - 1/2 g dt_ij^2) - (dp + J_p_bg db_g + J_p_ba db_a)
    r_v  = R_i^T (v_j - v_i - g dt_ij) - (dv + J_v_bg db_g + J_v_ba db_a)
    r_bg = b_g_j - b_g_i,  r_ba = b_a_j - b_a_i

Units: s, rad, m, m/s, rad/s, m/s^2.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import EstimatorError
from ..geometry.so3 import exp_and_jr_batch, exp_so3, jr_inv, log_so3, normalize_rotation, skew
from .imu import _exp_jr3, _skew3  # fast single-vector Exp/J_r and [v]x (tested against geometry)

log = logging.getLogger(__name__)

DIM = 15
# error-state / residual layout of one keyframe (issue 8 interface): [dr_GI, dp_GI, dv_G, db_g, db_a]
_R, _P, _V, _BG, _BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
_I3 = np.eye(3)

__all__ = ["DIM", "ImuNoise", "KeyframeState", "Preintegration"]


@dataclass(frozen=True)
class ImuNoise:
    """Continuous IMU noise densities (SI, the names of config.ImuConfig)."""

    gyro_noise_density: float       # rad/s/sqrt(Hz)
    accel_noise_density: float      # m/s^2/sqrt(Hz)
    gyro_random_walk: float         # rad/s^2/sqrt(Hz)
    accel_random_walk: float        # m/s^3/sqrt(Hz)

    @classmethod
    def from_config(cls, imu_cfg) -> "ImuNoise":
        """From a config.ImuConfig (or anything with the four attributes)."""
        return cls(float(imu_cfg.gyro_noise_density), float(imu_cfg.accel_noise_density),
                   float(imu_cfg.gyro_random_walk), float(imu_cfg.accel_random_walk))

    def variances(self) -> np.ndarray:
        """(12,) squared densities of [n_g, n_a, n_bg, n_ba], each repeated per axis."""
        return np.repeat([self.gyro_noise_density ** 2, self.accel_noise_density ** 2,
                          self.gyro_random_walk ** 2, self.accel_random_walk ** 2], 3)


@dataclass
class KeyframeState:
    """State of one keyframe: time (s from the estimator's t0), IMU pose in G, velocity, biases."""

    t_s: float
    R_GI: np.ndarray
    p_GI: np.ndarray
    v_G: np.ndarray
    b_g: np.ndarray
    b_a: np.ndarray

    def __post_init__(self):
        self.t_s = float(self.t_s)
        self.R_GI = np.array(self.R_GI, dtype=np.float64).reshape(3, 3)
        for n in ("p_GI", "v_G", "b_g", "b_a"):
            setattr(self, n, np.array(getattr(self, n), dtype=np.float64).reshape(3))

    @classmethod
    def from_nav(cls, nav) -> "KeyframeState":
        """From an estimator.state.NavState (drops the camera extrinsic)."""
        return cls(nav.t_s, nav.R_GI, nav.p_GI, nav.v_G, nav.b_g, nav.b_a)

    def boxplus(self, dx) -> "KeyframeState":
        """x (+) dx, dx (15,) = [dr, dp, dv, db_g, db_a]: R Exp(dr), additive elsewhere."""
        dx = np.asarray(dx, dtype=np.float64).reshape(DIM)
        return KeyframeState(self.t_s, normalize_rotation(self.R_GI @ exp_so3(dx[_R])),
                             self.p_GI + dx[_P], self.v_G + dx[_V], self.b_g + dx[_BG], self.b_a + dx[_BA])

    def boxminus(self, other: "KeyframeState") -> np.ndarray:
        """self (-) other (15,): [Log(R_o^T R_s), p_s - p_o, v_s - v_o, ...]."""
        out = np.empty(DIM)
        out[_R] = log_so3(other.R_GI.T @ self.R_GI)
        out[_P] = self.p_GI - other.p_GI
        out[_V] = self.v_G - other.v_G
        out[_BG] = self.b_g - other.b_g
        out[_BA] = self.b_a - other.b_a
        return out


def _step_matrices(dR: np.ndarray, w: np.ndarray, a: np.ndarray, dt: np.ndarray, Ew: np.ndarray,
                   Jw: np.ndarray):
    """Per-sample quantities for n steps at the prefix rotations dR (n,3,3), with Exp(w dt) and
    J_r(w dt) given: returns (dR E a dt (n,3), F (n,15,15), G (n,15,12)); F, G are eq. (7) of the
    filter (imu.py) restricted to [r, p, v, b_g, b_a] with R = dR."""
    n = w.shape[0]
    Eh, Jh = exp_and_jr_batch(0.5 * w * dt[:, None])
    RE = dR @ Eh
    dtm = dt[:, None, None]
    Ka = skew(a)
    v_r = -dtm * (RE @ Ka @ np.swapaxes(Eh, -1, -2))   # -dR [E a]x dt
    v_g = (0.5 * dtm * dtm) * (RE @ Ka @ Jh)            # dR E [a]x Jh dt^2 / 2
    v_a = -dtm * RE                                     # -dR E dt
    F = np.zeros((n, DIM, DIM))
    idx = np.arange(DIM)
    F[:, idx, idx] = 1.0
    F[:, _R, _R] = np.swapaxes(Ew, -1, -2)              # Exp(-w dt)
    F[:, _R, _BG] = -Jw * dtm
    F[:, _V, _R], F[:, _V, _BG], F[:, _V, _BA] = v_r, v_g, v_a
    F[:, _P, _V] = dtm * _I3
    F[:, _P, _R], F[:, _P, _BG], F[:, _P, _BA] = 0.5 * dtm * v_r, 0.5 * dtm * v_g, 0.5 * dtm * v_a
    G = np.zeros((n, DIM, 12))
    G[:, :, 0:3] = F[:, :, _BG]
    G[:, :, 3:6] = F[:, :, _BA]
    G[:, _BG, 0:3] = 0.0
    G[:, _BA, 3:6] = 0.0
    G[:, _BG, 6:9] = dtm * _I3
    G[:, _BA, 9:12] = dtm * _I3
    dv_inc = np.einsum("nij,nj->ni", RE, a) * dt[:, None]
    return dv_inc, F, G


def _check_inputs(dt: np.ndarray, g: np.ndarray, a: np.ndarray) -> None:
    if np.any(dt <= 0.0) or not (np.all(np.isfinite(dt)) and np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
        raise EstimatorError("preintegration: every dt_s must be > 0 and all inputs finite "
                             f"(got min dt {dt.min():.3g} s); drop out-of-order or damaged IMU samples first")


def _prefix_products(M: np.ndarray) -> np.ndarray:
    """Inclusive prefix products M_0, M_0 M_1, ..., M_0 ... M_{n-1} of (n,3,3) (Hillis-Steele scan)."""
    out = M.copy()
    off = 1
    while off < out.shape[0]:
        out[off:] = out[:-off] @ out[off:]
        off *= 2
    return out


def _compose_steps(F: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compose n steps x+ = F_k x + w_k, cov(w_k) = Q_k into one (Phi, Q_total), pairwise (tree):
    (F2, Q2) o (F1, Q1) = (F2 F1, F2 Q1 F2^T + Q2) is associative."""
    while F.shape[0] > 1:
        if F.shape[0] % 2:
            F = np.concatenate([F, np.eye(DIM)[None]])
            Q = np.concatenate([Q, np.zeros((1, DIM, DIM))])
        F1, F2 = F[0::2], F[1::2]
        Q = F2 @ Q[0::2] @ np.swapaxes(F2, -1, -2) + Q[1::2]
        F = F2 @ F1
    return F[0], Q[0]


class Preintegration:
    """On-manifold IMU preintegration between two keyframes (Forster et al. 2017 style).

    Inputs of `integrate` are held over the step (zero-order hold, as `ImuPropagator.step`): to
    reproduce the filter, pass the mean of the two samples bounding each interval.
    """

    def __init__(self, b_g, b_a, noise: ImuNoise):
        self.b_g_lin = np.array(b_g, dtype=np.float64).reshape(3)   # linearisation biases
        self.b_a_lin = np.array(b_a, dtype=np.float64).reshape(3)
        self.noise = noise if isinstance(noise, ImuNoise) else ImuNoise.from_config(noise)
        self._q = self.noise.variances()
        self._dt_s = 0.0
        self._n = 0
        self._dR = np.eye(3)
        self._dv = np.zeros(3)
        self._dp = np.zeros(3)
        self._cov = np.zeros((DIM, DIM))
        self._phi = np.zeros((DIM, 6))             # d(error)/d[db_g, db_a] at the linearisation point
        self._phi[_BG, 0:3] = _I3
        self._phi[_BA, 3:6] = _I3
        self._pending: list[tuple[float, np.ndarray, np.ndarray]] = []   # buffered `integrate` steps
        self._samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # integrated inputs, for reintegrate

    # ---- preintegrated measurement (read access flushes the buffered samples) --------------------
    def _flush(self) -> None:
        if self._pending:
            steps, self._pending = self._pending, []
            self._integrate_arrays(np.array([s[0] for s in steps]), np.array([s[1] for s in steps]),
                                   np.array([s[2] for s in steps]))

    def _get(name: str, doc: str):  # property factory, used in the class body only
        def getter(self):
            self._flush()
            v = getattr(self, name)
            return v.copy() if isinstance(v, np.ndarray) else v
        return property(getter, doc=doc)

    dt_s = _get("_dt_s", "integrated time (s)")
    n_samples = _get("_n", "number of integrated steps")
    dR = _get("_dR", "(3,3) preintegrated rotation at the linearisation biases")
    dv = _get("_dv", "(3,) preintegrated velocity change (m/s, frame of keyframe i, no gravity)")
    dp = _get("_dp", "(3,) preintegrated position change (m, frame of keyframe i, no gravity)")
    cov = _get("_cov", "(15,15) covariance of [r_R, r_p, r_v, r_bg, r_ba]")
    _phi_b = _get("_phi", "(15,6) accumulated transition columns of [db_g, db_a]")
    del _get

    # ---- bias Jacobians (blocks of the accumulated transition) -------------------------------
    J_R_bg = property(lambda self: self._phi_b[_R, 0:3].copy())
    J_v_bg = property(lambda self: self._phi_b[_V, 0:3].copy())
    J_v_ba = property(lambda self: self._phi_b[_V, 3:6].copy())
    J_p_bg = property(lambda self: self._phi_b[_P, 0:3].copy())
    J_p_ba = property(lambda self: self._phi_b[_P, 3:6].copy())

    # ---- integration ----------------------------------------------------------------------------
    def integrate(self, dt_s: float, gyro_rad_s, accel_m_s2) -> None:
        """Add one step of dt_s seconds with the held input (rad/s, m/s^2). Buffered: the steps are
        integrated together (as `integrate_many`) when a result is read."""
        dt = float(dt_s)
        g = np.array(gyro_rad_s, np.float64).reshape(3)
        a = np.array(accel_m_s2, np.float64).reshape(3)
        _check_inputs(np.array([dt]), g[None], a[None])
        self._pending.append((dt, g, a))

    def integrate_many(self, dt_s, gyro, accel) -> None:
        """Add n steps: dt_s (n,) s, gyro (n,3) rad/s, accel (n,3) m/s^2 (held over each step).

        Per-sample matrices are built vectorised; the chain products are an associative scan
        (rotations) and a pairwise tree (15x15 transition and noise), so no per-sample Python loop."""
        dt = np.asarray(dt_s, np.float64).reshape(-1)
        n = dt.size
        if n == 0:
            return
        g = np.asarray(gyro, np.float64).reshape(n, 3)
        a = np.asarray(accel, np.float64).reshape(n, 3)
        _check_inputs(dt, g, a)
        self._flush()
        self._integrate_arrays(dt, g, a)

    def reintegrate(self, b_g, b_a) -> "Preintegration":
        """A new Preintegration of the same inputs linearised at biases (b_g, b_a); use it when the
        estimated biases moved far from the linearisation point (first-order correction too coarse)."""
        self._flush()
        out = Preintegration(b_g, b_a, self.noise)
        if self._samples:
            out._integrate_arrays(*(np.concatenate(c) for c in zip(*self._samples)))
        return out

    def _integrate_arrays(self, dt: np.ndarray, g: np.ndarray, a: np.ndarray) -> None:
        n = dt.size
        self._samples.append((dt.copy(), g.copy(), a.copy()))
        w = g - self.b_g_lin
        ab = a - self.b_a_lin
        # 1. rotation chain: prefix rotations dR_k before each step (associative scan)
        Ew, Jw = exp_and_jr_batch(w * dt[:, None])
        dRs = np.empty((n + 1, 3, 3))
        dRs[0] = self._dR
        dRs[1:] = self._dR @ _prefix_products(Ew)
        # 2. per-step transition / noise maps and velocity increments at the prefix rotations
        dv_inc, F, G = _step_matrices(dRs[:n], w, ab, dt, Ew, Jw)
        # 3. velocity / position (exact sums of the recursion)
        dvs = self._dv + np.concatenate([np.zeros((1, 3)), np.cumsum(dv_inc, axis=0)])
        self._dp = self._dp + np.sum(dvs[:n] * dt[:, None] + 0.5 * dv_inc * dt[:, None], axis=0)
        self._dv = dvs[n]
        self._dR = dRs[n]
        # 4. covariance and bias Jacobians: cov <- F cov F^T + G Q G^T, Phi_b <- F Phi_b, composed
        #    over the n steps as one (Phi, Q_n) pair
        Q = (G * (self._q / dt[:, None])[:, None, :]) @ np.swapaxes(G, -1, -2)
        Phi, Qn = _compose_steps(F, Q)
        P = Phi @ self._cov @ Phi.T + Qn
        self._cov = 0.5 * (P + P.T)
        self._phi = Phi @ self._phi
        self._dt_s += float(dt.sum())
        self._n += n

    # ---- bias-corrected measurement ---------------------------------------------------------------
    def corrected(self, b_g, b_a) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dR, dv, dp) corrected to first order for biases (b_g, b_a)."""
        dbg = np.asarray(b_g, np.float64) - self.b_g_lin
        dba = np.asarray(b_a, np.float64) - self.b_a_lin
        Pb = self._phi_b
        dR = self.dR @ _exp_jr3(Pb[_R, 0:3] @ dbg)[0]
        dv = self.dv + Pb[_V, 0:3] @ dbg + Pb[_V, 3:6] @ dba
        dp = self.dp + Pb[_P, 0:3] @ dbg + Pb[_P, 3:6] @ dba
        return dR, dv, dp

    def predict(self, xi: KeyframeState, g_G) -> KeyframeState:
        """State at j from the state at i (biases held constant), first-order bias corrected."""
        g = np.asarray(g_G, np.float64).reshape(3)
        T = self.dt_s
        dR, dv, dp = self.corrected(xi.b_g, xi.b_a)
        return KeyframeState(xi.t_s + T, xi.R_GI @ dR, xi.p_GI + xi.v_G * T + 0.5 * g * T * T + xi.R_GI @ dp,
                             xi.v_G + g * T + xi.R_GI @ dv, xi.b_g, xi.b_a)

    def residual(self, xi: KeyframeState, xj: KeyframeState, g_G) -> np.ndarray:
        """(15,) residual [r_R, r_p, r_v, r_bg, r_ba] (module docstring), zero for the predicted xj."""
        return self.linearize(xi, xj, g_G, jacobians=False)[0]

    def jacobians(self, xi: KeyframeState, xj: KeyframeState, g_G) -> tuple[np.ndarray, np.ndarray]:
        """(d r / d dx_i, d r / d dx_j), each 15x15 (rows residual order, columns state order)."""
        _, Ji, Jj = self.linearize(xi, xj, g_G)
        return Ji, Jj

    def linearize(self, xi: KeyframeState, xj: KeyframeState, g_G, jacobians: bool = True):
        """(r (15,), d r/d dx_i (15,15), d r/d dx_j (15,15)) in one pass (Jacobians None when
        `jacobians` is False). Right perturbations R Exp(dr); derivation in the comments."""
        g = np.asarray(g_G, np.float64).reshape(3)
        T = self.dt_s
        Pb = self._phi_b
        dbg = xi.b_g - self.b_g_lin
        dba = xi.b_a - self.b_a_lin
        phi = Pb[_R, 0:3] @ dbg
        E_phi, Jr_phi = _exp_jr3(phi)
        Rt = xi.R_GI.T
        M = (self.dR @ E_phi).T @ Rt @ xj.R_GI            # Exp(r_R)
        u_p = Rt @ (xj.p_GI - xi.p_GI - xi.v_G * T - 0.5 * g * T * T)
        u_v = Rt @ (xj.v_G - xi.v_G - g * T)
        r = np.empty(DIM)
        r[_R] = e = log_so3(M)
        r[_P] = u_p - (self.dp + Pb[_P, 0:3] @ dbg + Pb[_P, 3:6] @ dba)
        r[_V] = u_v - (self.dv + Pb[_V, 0:3] @ dbg + Pb[_V, 3:6] @ dba)
        r[_BG] = xj.b_g - xi.b_g
        r[_BA] = xj.b_a - xi.b_a
        if not jacobians:
            return r, None, None
        Jinv = jr_inv(e)
        Ji, Jj = np.zeros((DIM, DIM)), np.zeros((DIM, DIM))
        # 1. rotation: Log(Exp(-dR_c^T dr) M) ~ e - J_r^-1(e) M^T dR_c^T dr = e - J_r^-1 R_j^T R_i dr;
        #    dR_c(db + d) ~ dR_c Exp(J_r(phi) J_R_bg d)  ->  - J_r^-1(e) M^T J_r(phi) J_R_bg
        Ji[_R, _R] = -Jinv @ xj.R_GI.T @ xi.R_GI
        Ji[_R, _BG] = -Jinv @ M.T @ Jr_phi @ Pb[_R, 0:3]
        Jj[_R, _R] = Jinv
        # 2. position: R_i^T -> Exp(-dr) R_i^T ~ (I - [dr]x) R_i^T, so d(R_i^T x)/d dr = [R_i^T x]x
        Ji[_P, _R] = _skew3(u_p)
        Ji[_P, _P], Ji[_P, _V] = -Rt, -Rt * T
        Ji[_P, _BG], Ji[_P, _BA] = -Pb[_P, 0:3], -Pb[_P, 3:6]
        Jj[_P, _P] = Rt
        # 3. velocity
        Ji[_V, _R] = _skew3(u_v)
        Ji[_V, _V] = -Rt
        Ji[_V, _BG], Ji[_V, _BA] = -Pb[_V, 0:3], -Pb[_V, 3:6]
        Jj[_V, _V] = Rt
        # 4. bias random walks
        Ji[_BG, _BG], Ji[_BA, _BA] = -_I3, -_I3
        Jj[_BG, _BG], Jj[_BA, _BA] = _I3, _I3
        return r, Ji, Jj
