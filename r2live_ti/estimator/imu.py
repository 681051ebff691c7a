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
from ..errors import InitializationError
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
    """

    def __init__(self, cfg: ImuConfig, g_G: np.ndarray | None = None):
        self.cfg = cfg
        self.g_G = gravity_vector(cfg.gravity_m_s2) if g_G is None else np.asarray(g_G, np.float64)
        self.counters = ImuCounters()
        self._q_density2 = np.repeat([cfg.gyro_noise_density ** 2, cfg.accel_noise_density ** 2,
                                      cfg.gyro_random_walk ** 2, cfg.accel_random_walk ** 2], 3)
        self._u: tuple[np.ndarray, np.ndarray] | None = None
        self._gap_flag = False

    def reset(self, gyro_rad_s, accel_m_s2) -> None:
        """Set the input at the state's current time (after initialisation)."""
        self._u = (np.asarray(gyro_rad_s, np.float64).copy(), np.asarray(accel_m_s2, np.float64).copy())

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

    def propagate_to(self, fs: FilterState, t_s: float, gyro, accel) -> list[ImuStep]:
        """Propagate `fs` from its time to `t_s` where the input is (gyro, accel)."""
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


__all__ = ["gravity_vector", "propagate_mean", "error_jacobians", "noise_covariance", "ImuStep",
           "ImuCounters", "ImuPropagator", "StaticInit", "StaticInitializer", "rotation_from_gravity",
           "NOISE_DIM"]
