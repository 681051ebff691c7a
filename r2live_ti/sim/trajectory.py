"""Smooth ground-truth trajectories for the simulator, with exact analytic derivatives.

A trajectory is the sum of three uniform quintic B-splines (C4, so acceleration and angular rate are
smooth and the IMU sees no steps), all functions of the recording time t (seconds, t = 0 at the
first message):

* `pos`  (3-D, knot spacing 0.1 s): the walked path. Its control points are samples, at the
  Greville abscissae, of a time law s(t) (arc length) along a *filleted* version of the waypoint
  polyline (straight segments joined by circular arcs, radius <= `corner_radius_m`, reduced where
  the arc would come closer than `min_clearance_m` to a wall when a clearance function is given).
  The speed along the path is `speed_m_s`, limited on arcs by `max_lateral_accel_m_s2` (v^2 / r) and
  ramped with `max_accel_m_s2` from rest and to rest.
* `yaw`  (1-D, 0.2 s): the heading of the path tangent, unwrapped (the spline smooths it).
* `osc`  (6-D, 0.025 s): [dx, dy, dz] (world frame, m) and [dyaw, pitch, roll] (rad): head bob and
  sway phase-locked to the distance walked (one step per `step_length_m`), slow "looking around",
  a fixed seeded tilt, and for `shake=True` handheld shaking (sums of 1.5–3 Hz sinusoids with
  seeded phases, peak angular rate ~300 deg/s like the paper's Experiment 1).

Orientation is R_GI = Rz(yaw) Ry(pitch) Rx(roll) (ZYX / yaw-pitch-roll; body frame I: x forward,
y left, z up). The body angular rate follows exactly from the Euler-angle rates:
    omega_I = [roll' - sin(pitch) yaw',
               cos(roll) pitch' + sin(roll) cos(pitch) yaw',
               -sin(roll) pitch' + cos(roll) cos(pitch) yaw']
Pitch stays far from +-90 deg (|pitch| < 40 deg even when shaking), so the map is regular.

Because every spline is exactly constant where its control points are, the recording starts with
`rest_s` seconds of exact rest (zero velocity, zero rate) unless `start_moving=True`, in which case
t = 0 is already at cruise speed (the time law is extrapolated backwards along the first segment).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ConfigError

log = logging.getLogger(__name__)

DEGREE = 5


# --------------------------------------------------------------------------------------------
# Uniform B-spline with exact derivatives
# --------------------------------------------------------------------------------------------

def _cardinal_pieces(d: int) -> np.ndarray:
    """Polynomial pieces of the cardinal B-spline N_d on [m, m+1], m = 0..d.

    Returns P (d+1, d+1): N_d(m + u) = sum_p P[m, p] u^p for u in [0, 1). Uses
    N_d(x) = 1/d! sum_i (-1)^i C(d+1, i) (x - i)_+^d.
    """
    P = np.zeros((d + 1, d + 1))
    for m in range(d + 1):
        poly = np.zeros(d + 1)
        for i in range(m + 1):
            # (m - i + u)^d expanded in u
            a = m - i
            for p in range(d + 1):
                poly[p] += (-1) ** i * math.comb(d + 1, i) * math.comb(d, p) * a ** (d - p)
        P[m] = poly / math.factorial(d)
    return P


_PIECES = {DEGREE: _cardinal_pieces(DEGREE)}


class UniformBSpline:
    """Vector-valued uniform B-spline of degree `degree` with exact derivatives.

    Control point j has the basis N_d((t - t0)/dt - j + d); the curve is defined on
    [t0, t0 + (n - d) dt]. Queries outside the domain are clamped to it (the callers make the
    curve constant at both ends, so clamping is exact there).
    """

    def __init__(self, t0_s: float, dt_s: float, ctrl: np.ndarray, degree: int = DEGREE):
        ctrl = np.asarray(ctrl, np.float64)
        if ctrl.ndim == 1:
            ctrl = ctrl[:, None]
        if ctrl.shape[0] <= degree:
            raise ValueError(f"need more than {degree} control points, got {ctrl.shape[0]}")
        if degree not in _PIECES:
            _PIECES[degree] = _cardinal_pieces(degree)
        self.t0_s, self.dt_s, self.degree = float(t0_s), float(dt_s), int(degree)
        self.ctrl = ctrl
        # weight of control point s + r at local parameter u is piece (d - r) of N_d; per segment
        # the curve is the polynomial sum_p poly[s, p] u^p, poly[s, p] = sum_r P[d - r, p] c[s + r]
        W0 = _PIECES[degree][::-1].T  # (powers, r)
        n_seg = ctrl.shape[0] - degree
        win = np.stack([ctrl[r:r + n_seg] for r in range(degree + 1)], axis=1)  # (n_seg, r, D)
        self._poly = np.einsum("pr,srk->spk", W0, win)  # (n_seg, powers, D)

    @classmethod
    def from_function(cls, f: Callable[[np.ndarray], np.ndarray], t_begin_s: float, t_end_s: float,
                      dt_s: float, degree: int = DEGREE) -> "UniformBSpline":
        """Control points = f at the Greville abscissae; domain covers [t_begin_s, t_end_s].

        This reproduces f exactly where f is affine in t over the support (e.g. constant at rest).
        """
        n_seg = max(1, int(math.ceil((t_end_s - t_begin_s) / dt_s - 1e-9)))
        n = n_seg + degree
        greville = t_begin_s + (np.arange(n) - (degree - 1) / 2.0) * dt_s
        return cls(t_begin_s, dt_s, np.asarray(f(greville), np.float64), degree)

    @property
    def t_min_s(self) -> float:
        return self.t0_s

    @property
    def t_max_s(self) -> float:
        return self.t0_s + (self.ctrl.shape[0] - self.degree) * self.dt_s

    def __call__(self, t_s, nu: int = 0) -> np.ndarray:
        """Value (nu = 0) or nu-th time derivative (units per s^nu) at times t_s: (M, D)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        d, n = self.degree, self.ctrl.shape[0]
        x = np.clip((t - self.t0_s) / self.dt_s, 0.0, n - d)
        seg = np.minimum(np.floor(x).astype(np.int64), n - d - 1)
        u = (x - seg)[:, None]
        if nu > d:
            return np.zeros((t.size, self.ctrl.shape[1]))
        scale = [math.perm(p, nu) / self.dt_s ** nu for p in range(d + 1)]
        if t.size > 64 and np.all(seg[1:] >= seg[:-1]):
            return self._eval_runs(seg, u, nu, scale)  # sorted times (a LiDAR sweep): few segments
        C = np.take(self._poly, seg, axis=0)  # (M, powers, D)
        out = C[:, d] * scale[d]  # Horner over the powers of u
        for p in range(d - 1, nu - 1, -1):
            out *= u
            out += C[:, p] * scale[p]
        return out

    def _eval_runs(self, seg, u, nu, scale) -> np.ndarray:
        """Horner per run of equal segment index (no per-point gather of coefficients)."""
        d = self.degree
        starts = np.r_[0, np.flatnonzero(seg[1:] != seg[:-1]) + 1, seg.size]
        out = np.empty((seg.size, self.ctrl.shape[1]))
        for a, b in zip(starts[:-1], starts[1:]):
            c = self._poly[seg[a]]
            o = np.broadcast_to(c[d] * scale[d], (b - a, c.shape[1])).copy()
            ua = u[a:b]
            for p in range(d - 1, nu - 1, -1):
                o *= ua
                o += c[p] * scale[p]
            out[a:b] = o
        return out


# --------------------------------------------------------------------------------------------
# Geometric path: polyline with circular fillets
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PathSamples:
    """Dense samples of the filleted path: arc length s (m), points, unit tangents, curvature."""

    s_m: np.ndarray
    p: np.ndarray
    tangent: np.ndarray
    curvature_1_m: np.ndarray
    arc_vertex: np.ndarray  # index of the waypoint whose fillet a sample lies on, -1 on lines

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])


def _clean_waypoints(waypoints) -> np.ndarray:
    w = np.asarray(waypoints, np.float64)
    if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
        raise ConfigError(f"waypoints must be a finite (K>=2, 3) array, got shape {w.shape}")
    keep = np.r_[True, np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-6]
    w = w[keep]
    if w.shape[0] < 2:
        raise ConfigError("waypoints must contain at least two distinct points")
    return w


def _line(a, b, ds):
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / ds)))
    f = np.arange(n)[:, None] / n
    d = (b - a) / np.linalg.norm(b - a)
    return a + f * (b - a), np.repeat(d[None], n, 0), np.zeros(n)


def _arc(p, d_in, d_out, tan_len, ds):
    """Fillet at vertex p from p - d_in L to p + d_out L (tangent to both segments)."""
    cos_t = float(np.clip(d_in @ d_out, -1.0, 1.0))
    theta = math.acos(cos_t)
    m = d_out - cos_t * d_in
    m /= np.linalg.norm(m)
    r = tan_len / math.tan(theta / 2)
    a = p - d_in * tan_len
    c = a + r * m
    n = max(2, int(math.ceil(r * theta / ds)))
    phi = np.arange(n)[:, None] * (theta / n)
    pts = c + r * (-m * np.cos(phi) + d_in * np.sin(phi))
    tang = d_in * np.cos(phi) + m * np.sin(phi)
    return pts, tang, np.full(n, 1.0 / r)


def fillet_path(waypoints, radius_m, *, ds_m: float = 0.05) -> PathSamples:
    """Polyline through `waypoints` with each corner replaced by a circular arc.

    `radius_m` is a scalar or one radius per waypoint (interior ones used). The tangent length of
    a fillet is capped at 45 % of each adjacent segment so consecutive fillets never overlap.
    """
    w = _clean_waypoints(waypoints)
    K = w.shape[0]
    radius = np.broadcast_to(np.asarray(radius_m, np.float64), (K,))
    seg = np.diff(w, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    dirs = seg / seg_len[:, None]
    tan_len = np.zeros(K)
    for i in range(1, K - 1):
        theta = math.acos(float(np.clip(dirs[i - 1] @ dirs[i], -1.0, 1.0)))
        if theta > 1e-3:
            cap = 0.45 * min(seg_len[i - 1], seg_len[i])
            tan_len[i] = min(radius[i] * math.tan(min(theta, math.pi - 1e-3) / 2), cap)
    parts_p, parts_t, parts_k, parts_v = [], [], [], []
    for i in range(K - 1):
        a = w[i] + dirs[i] * tan_len[i]
        b = w[i + 1] - dirs[i] * tan_len[i + 1]
        if np.linalg.norm(b - a) > 1e-9:
            p, t, k = _line(a, b, ds_m)
            parts_p.append(p), parts_t.append(t), parts_k.append(k), parts_v.append(np.full(len(k), -1))
        if i + 1 < K - 1 and tan_len[i + 1] > 0:
            p, t, k = _arc(w[i + 1], dirs[i], dirs[i + 1], tan_len[i + 1], ds_m)
            parts_p.append(p), parts_t.append(t), parts_k.append(k), parts_v.append(np.full(len(k), i + 1))
    parts_p.append(w[-1:]), parts_t.append(dirs[-1:]), parts_k.append(np.zeros(1)), parts_v.append(np.array([-1]))
    p = np.concatenate(parts_p)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    return PathSamples(s, p, np.concatenate(parts_t), np.concatenate(parts_k), np.concatenate(parts_v))


def fit_path(waypoints, corner_radius_m: float, clearance_fn=None, min_clearance_m: float = 0.5,
             *, ds_m: float = 0.05, max_rounds: int = 6) -> PathSamples:
    """`fillet_path`, shrinking the radius of fillets that come closer than `min_clearance_m`
    to a surface (per `clearance_fn(points (N,3)) -> distances (N,)`, e.g. World.min_distance).
    The clearance of the waypoint polyline itself is the world builder's responsibility."""
    w = _clean_waypoints(waypoints)
    radius = np.full(w.shape[0], float(corner_radius_m))
    path = fillet_path(w, radius, ds_m=ds_m)
    if clearance_fn is None:
        return path
    for _ in range(max_rounds):
        on_arc = path.arc_vertex >= 0
        if not on_arc.any():
            break
        dist = np.asarray(clearance_fn(path.p[on_arc]), np.float64)
        bad = np.unique(path.arc_vertex[on_arc][dist < min_clearance_m])
        if bad.size == 0:
            break
        radius[bad] *= 0.5
        path = fillet_path(w, radius, ds_m=ds_m)
    return path


# --------------------------------------------------------------------------------------------
# Time law along the path
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TimeLaw:
    """Arc length s (m) and speed v (m/s) at times tau (s from the start of motion)."""

    tau_s: np.ndarray
    s_m: np.ndarray
    v_m_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.tau_s[-1])


def speed_profile(path: PathSamples, speed_m_s: float, max_accel_m_s2: float,
                  max_lateral_accel_m_s2: float, *, start_speed_m_s: float = 0.0) -> TimeLaw:
    """Curvature-limited speed (v^2 kappa <= a_lat), acceleration-limited forward and backward,
    ending at rest. Time from ds / mean speed per sample interval."""
    k = np.maximum(path.curvature_1_m, 1e-9)
    vmax = np.minimum(speed_m_s, np.sqrt(max_lateral_accel_m_s2 / k))
    ds = np.diff(path.s_m)
    v = vmax.copy()
    v[0] = min(start_speed_m_s, vmax[0])
    for i in range(len(ds)):  # forward: v_{i+1}^2 <= v_i^2 + 2 a ds
        v[i + 1] = min(v[i + 1], math.sqrt(v[i] ** 2 + 2 * max_accel_m_s2 * ds[i]))
    v[-1] = 0.0
    for i in range(len(ds) - 1, -1, -1):  # backward
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * max_accel_m_s2 * ds[i]))
    dt = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-9)
    return TimeLaw(np.r_[0.0, np.cumsum(dt)], path.s_m.copy(), v)


# --------------------------------------------------------------------------------------------
# Motion profile and the trajectory
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MotionProfile:
    """How the platform moves along the waypoints (walking by default)."""

    speed_m_s: float = 1.25
    max_accel_m_s2: float = 0.6
    max_lateral_accel_m_s2: float = 0.9
    corner_radius_m: float = 0.8
    min_clearance_m: float = 0.5
    rest_s: float = 2.0
    end_rest_s: float = 1.0
    start_moving: bool = False
    step_length_m: float = 0.7            # one step per 0.7 m: ~1.8 Hz at 1.25 m/s
    bob_z_m: float = 0.012                # vertical bob amplitude (step frequency)
    sway_m: float = 0.008                 # lateral sway amplitude (stride frequency)
    roll_osc_rad: float = math.radians(1.5)
    pitch_osc_rad: float = math.radians(1.0)
    look_yaw_rad: float = math.radians(6.0)
    look_pitch_rad: float = math.radians(3.0)
    tilt_max_rad: float = math.radians(1.5)  # fixed seeded roll/pitch of the handheld rig
    shake: bool = False
    shake_rate_scale: float = 1.0         # 1.0 gives ~300 deg/s peaks
    shake_pos_m: float = 0.03

    def __post_init__(self):
        for name in ("speed_m_s", "max_accel_m_s2", "max_lateral_accel_m_s2", "corner_radius_m",
                     "step_length_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"MotionProfile.{name} must be > 0, got {getattr(self, name)!r}")
        if self.rest_s < 0 or self.end_rest_s < 0:
            raise ConfigError("MotionProfile.rest_s and end_rest_s must be >= 0")


@dataclass(frozen=True)
class TrajectoryState:
    """Ground truth at times t_s: pose of I in G, velocity and acceleration in G, rate in I."""

    t_s: np.ndarray        # (M,) s
    p_GI: np.ndarray       # (M, 3) m
    v_G: np.ndarray        # (M, 3) m/s
    a_G: np.ndarray        # (M, 3) m/s^2 (kinematic, gravity not included)
    R_GI: np.ndarray       # (M, 3, 3)
    omega_I: np.ndarray    # (M, 3) rad/s, body frame


def euler_zyx_to_rot(yaw, pitch, roll) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), vectorised: (M,) -> (M, 3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty(np.shape(yaw) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def euler_zyx_rates_to_omega(pitch, roll, dyaw, dpitch, droll) -> np.ndarray:
    """Body angular rate of R = Rz Ry Rx from the Euler angles and their rates: (M, 3) rad/s."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    return np.stack([droll - sp * dyaw,
                     cr * dpitch + sr * cp * dyaw,
                     -sr * dpitch + cr * cp * dyaw], axis=-1)


class Trajectory:
    """Sum of the `pos`, `yaw` and `osc` splines (see the module docstring). Times in seconds of
    recording time; `duration_s` is when the platform has come to rest at the end."""

    def __init__(self, pos: UniformBSpline, yaw: UniformBSpline, osc: UniformBSpline,
                 duration_s: float, path_length_m: float, info: dict | None = None):
        self.pos, self.yaw, self.osc = pos, yaw, osc
        self.duration_s = float(duration_s)
        self.path_length_m = float(path_length_m)
        self.info = dict(info or {})

    def evaluate(self, t_s) -> TrajectoryState:
        """Exact state at times t_s (any shape (M,)): all derivatives are analytic."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        o0, o1, o2 = self.osc(t, 0), self.osc(t, 1), self.osc(t, 2)
        p = self.pos(t, 0) + o0[:, :3]
        v = self.pos(t, 1) + o1[:, :3]
        a = self.pos(t, 2) + o2[:, :3]
        yaw = self.yaw(t, 0)[:, 0] + o0[:, 3]
        dyaw = self.yaw(t, 1)[:, 0] + o1[:, 3]
        pitch, roll, dpitch, droll = o0[:, 4], o0[:, 5], o1[:, 4], o1[:, 5]
        R = euler_zyx_to_rot(yaw, pitch, roll)
        w = euler_zyx_rates_to_omega(pitch, roll, dyaw, dpitch, droll)
        return TrajectoryState(t, p, v, a, R, w)

    def pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """(R_GI (M,3,3), p_GI (M,3)) only: cheaper than `evaluate` (used per LiDAR point)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        o0 = self.osc(t, 0)
        yaw = self.yaw(t, 0)[:, 0] + o0[:, 3]
        return euler_zyx_to_rot(yaw, o0[:, 4], o0[:, 5]), self.pos(t, 0) + o0[:, :3]

    def sensor_pose_fn(self, R_IS: np.ndarray, p_IS: np.ndarray):
        """pose_fn(times_s) -> (R_GS, p_GS) of a sensor rigidly mounted at (R_IS, p_IS)."""
        R_IS = np.asarray(R_IS, np.float64)
        p_IS = np.asarray(p_IS, np.float64)

        def pose_fn(times_s):
            R_GI, p_GI = self.pose(times_s)
            m = R_GI.shape[0]
            flat = R_GI.reshape(3 * m, 3)  # one GEMM instead of m tiny products
            return (flat @ R_IS).reshape(m, 3, 3), p_GI + (flat @ p_IS).reshape(m, 3)

        return pose_fn


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class _Motion:
    """Time law and heading as functions of recording time (sampled into spline controls)."""

    def __init__(self, path: PathSamples, law: TimeLaw, t_move_s: float, start_speed: float,
                 speed_nom: float):
        self.path, self.law, self.t_move, self.v0, self.v_nom = path, law, t_move_s, start_speed, speed_nom
        h = np.unwrap(np.arctan2(path.tangent[:, 1], path.tangent[:, 0]))
        self.heading = h

    def s(self, t):
        tau = t - self.t_move
        s = np.interp(tau, self.law.tau_s, self.law.s_m)
        return np.where(tau < 0, self.v0 * tau, s)  # negative = extrapolated before the start

    def speed(self, t):
        tau = t - self.t_move
        v = np.interp(tau, self.law.tau_s, self.law.v_m_s)
        return np.where(tau < 0, self.v0, v)

    def position(self, t):
        s = self.s(t)
        P = self.path
        p = np.stack([np.interp(s, P.s_m, P.p[:, i]) for i in range(3)], axis=-1)
        return np.where((s < 0)[:, None], P.p[0] + s[:, None] * P.tangent[0], p)

    def heading_at(self, t):
        return np.interp(np.maximum(self.s(t), 0.0), self.path.s_m, self.heading)


def _osc_controls(m: _Motion, prof: MotionProfile, rng: np.random.Generator, t: np.ndarray,
                  t_end_motion: float) -> np.ndarray:
    """[dx, dy, dz, dyaw, pitch, roll] at times t: bob, sway, look-around, tilt, shaking."""
    w = np.clip(m.speed(t) / m.v_nom, 0.0, 1.0)            # 0 at rest, 1 at cruise
    phase = 2 * math.pi * np.maximum(m.s(t), 0.0) / prof.step_length_m
    head = m.heading_at(t)
    lat = np.stack([-np.sin(head), np.cos(head), np.zeros_like(head)], -1)
    ph = rng.uniform(0, 2 * math.pi, 16)
    f_look = rng.uniform(0.08, 0.35, 4)
    tilt = rng.uniform(-prof.tilt_max_rad, prof.tilt_max_rad, 2)
    out = np.zeros((t.size, 6))
    out[:, 2] = prof.bob_z_m * w * np.cos(phase)
    out[:, :3] += (prof.sway_m * w * np.sin(0.5 * phase + ph[0]))[:, None] * lat
    out[:, 3] = prof.look_yaw_rad * w * (0.7 * np.sin(2 * math.pi * f_look[0] * t + ph[1])
                                         + 0.3 * np.sin(2 * math.pi * f_look[1] * t + ph[2]))
    out[:, 4] = tilt[0] + prof.pitch_osc_rad * w * np.cos(phase + ph[3]) + prof.look_pitch_rad * w * (
        0.7 * np.sin(2 * math.pi * f_look[2] * t + ph[4]) + 0.3 * np.sin(2 * math.pi * f_look[3] * t + ph[5]))
    out[:, 5] = tilt[1] + prof.roll_osc_rad * w * np.sin(0.5 * phase + ph[6])
    if prof.shake:
        out += _shake(m, prof, rng, t, t_end_motion)
    return out


def _shake(m: _Motion, prof: MotionProfile, rng, t, t_end_motion) -> np.ndarray:
    """Handheld shaking: per axis two sinusoids (1.5–3 Hz), amplitudes chosen so the peak body
    rate is ~300 deg/s (x shake_rate_scale); faded in over 1 s after the rest and out at the end."""
    env = _smoothstep((t - m.t_move) / 1.0) * _smoothstep((t_end_motion - t) / 1.0)
    out = np.zeros((t.size, 6))
    # (axis, peak rate of the first/second sinusoid in rad/s); yaw, pitch, roll
    rates = {3: (3.2, 1.2), 4: (2.6, 1.0), 5: (4.0, 1.4)}
    for axis, (r1, r2) in rates.items():
        f = rng.uniform(1.5, 3.0, 2)
        ph = rng.uniform(0, 2 * math.pi, 2)
        for fi, ri, phi in zip(f, (r1, r2), ph):
            amp = prof.shake_rate_scale * ri / (2 * math.pi * fi)
            out[:, axis] += env * amp * np.sin(2 * math.pi * fi * t + phi)
    for axis in range(3):
        f, phi = rng.uniform(1.5, 3.0), rng.uniform(0, 2 * math.pi)
        out[:, axis] += env * prof.shake_pos_m * np.sin(2 * math.pi * f * t + phi)
    return out


def build_trajectory(waypoints, profile: MotionProfile | None = None, *, seed: int = 0,
                     clearance_fn=None) -> Trajectory:
    """Walking trajectory through `waypoints` ((K,3) m) per `profile`; deterministic in `seed`.

    1. filleted path (radii shrunk where `clearance_fn` says a fillet passes too close to a wall);
    2. curvature/acceleration-limited speed profile -> time law s(tau);
    3. splines: pos (0.1 s knots), yaw (0.2 s), osc (0.025 s) sampled at their Greville abscissae.
    """
    prof = profile or MotionProfile()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A1]))
    path = fit_path(waypoints, prof.corner_radius_m, clearance_fn, prof.min_clearance_m)
    v0 = prof.speed_m_s if prof.start_moving else 0.0
    law = speed_profile(path, prof.speed_m_s, prof.max_accel_m_s2, prof.max_lateral_accel_m_s2,
                        start_speed_m_s=v0)
    t_move = 0.0 if prof.start_moving else prof.rest_s
    m = _Motion(path, law, t_move, float(law.v_m_s[0]), prof.speed_m_s)
    t_end_motion = t_move + law.duration_s
    duration = t_end_motion + prof.end_rest_s
    t_begin = -1.0  # the domain starts before t = 0 so start_moving has a proper past
    pos = UniformBSpline.from_function(m.position, t_begin, duration + 1.0, 0.1)
    yaw = UniformBSpline.from_function(m.heading_at, t_begin, duration + 1.0, 0.2)
    osc = UniformBSpline.from_function(lambda t: _osc_controls(m, prof, rng, t, t_end_motion),
                                       t_begin, duration + 1.0, 0.025)
    info = {"path_length_m": path.length_m, "motion_s": law.duration_s, "t_move_s": t_move,
            "max_speed_m_s": float(law.v_m_s.max())}
    log.info("trajectory: %.1f m path, %.1f s (%.1f s moving)", path.length_m, duration, law.duration_s)
    return Trajectory(pos, yaw, osc, duration, path.length_m, info)


__all__ = ["UniformBSpline", "PathSamples", "fillet_path", "fit_path", "TimeLaw", "speed_profile",
           "MotionProfile", "TrajectoryState", "Trajectory", "build_trajectory",
           "euler_zyx_to_rot", "euler_zyx_rates_to_omega"]
