"""Gravity direction in the map frame from the LiDAR-corrected velocities (our addition to R2LIVE).

Why: the static initialiser (imu.StaticInitializer) levels G with the mean specific force, so the
horizontal part of the accelerometer bias b_a tilts G by theta ~ |b_a,h| / g (0.12 deg for
0.02 m/s^2), and the first scan builds the map in that tilted frame. R2LIVE has no gravity state:
afterwards the LiDAR holds R_GI to the (tilted) map, the propagation subtracts g = [0, 0, -|g|]
in a frame where true gravity is g_M = g + dg, and the mismatch dg (world-fixed, |dg| ~ g theta)
leaks into velocity, position and the bias estimate (which fits it only while the heading stays
as at rest).

What: each LiDAR update corrects the propagated velocity; over a scan interval of dt_k seconds
with rotation R_k and the bias b_k the propagation used,

    v_post,k - v_prior,k = (dg - R_k (b_true - b_k)) dt_k + noise            (velocity innovation)

which is linear in the unknowns [dg_x, dg_y, b_true] (5; the vertical dg is |g|'s, known),
summed over chunks of a few seconds (the filter spreads a correction over several scans). Once
the heading has turned by `min_yaw_span_rad` (b_true and dg separate only when R_k varies) and
`window_s` has passed, the weighted least squares gives dg and b_true; the caller then propagates
with g_M = |g| (g + dg) / |g + dg| and restarts the bias from b_true. The map frame stays the map
frame (the trajectory is not re-levelled; its tilt is reported).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GravityAlignment:
    """Result: gravity in the map frame g_M (m/s^2), the accelerometer bias (m/s^2), the tilt of
    the map frame against gravity (rad), the scans used and the heading span (rad)."""

    g_M: np.ndarray
    accel_bias: np.ndarray
    tilt_rad: float
    n_scans: int
    yaw_span_rad: float
    cond: float


class GravityAligner:
    """Accumulates the normal equations of the velocity innovations; see the module docstring."""

    def __init__(self, g_G: np.ndarray, window_s: float = 20.0, min_yaw_span_rad: float = 1.5,
                 max_tilt_rad: float = 0.05, max_dt_s: float = 0.5, chunk_s: float = 2.0):
        self.g_G = np.asarray(g_G, np.float64)
        self.window_s = float(window_s)
        self.min_yaw_span_rad = float(min_yaw_span_rad)
        self.max_tilt_rad = float(max_tilt_rad)
        self.max_dt_s = float(max_dt_s)
        self.chunk_s = float(chunk_s)
        self._cJ, self._cy, self._ct = np.zeros((3, 5)), np.zeros(3), 0.0
        self.N = np.zeros((5, 5))
        self.r = np.zeros(5)
        self.n = 0
        self._t0: float | None = None
        self._yaw0: float | None = None
        self._yaw_lo = self._yaw_hi = 0.0
        self.done = False

    def add(self, t_s: float, dt_s: float, v_prior: np.ndarray, v_post: np.ndarray, R_GI: np.ndarray,
            b_used: np.ndarray) -> None:
        """One LiDAR update: its time (s), the interval since the last one (s), the velocity
        before and after it (m/s, G), the rotation and the bias the propagation used."""
        if self.done or not (0.0 < dt_s <= self.max_dt_s):
            return
        if self._t0 is None:
            self._t0 = float(t_s)
        yaw = math.atan2(R_GI[1, 0], R_GI[0, 0])
        if self._yaw0 is None:
            self._yaw0 = yaw
        rel = math.remainder(yaw - self._yaw0, 2.0 * math.pi)
        self._yaw_lo, self._yaw_hi = min(self._yaw_lo, rel), max(self._yaw_hi, rel)
        J = np.zeros((3, 5))
        J[0, 0] = J[1, 1] = dt_s                 # dg_x, dg_y
        J[:, 2:] = -R_GI * dt_s                  # b_true
        y = np.asarray(v_post, np.float64) - np.asarray(v_prior, np.float64) - R_GI @ np.asarray(b_used) * dt_s
        # sum over chunks of chunk_s: the filter corrects v with a lag (its gain spreads one
        # interval's error over the next scans); a chunk's summed corrections equal its whole
        # velocity error up to the (small, LiDAR-held) velocity errors at its two ends
        self._cJ += J
        self._cy += y
        self._ct += dt_s
        self.n += 1
        if self._ct >= self.chunk_s:
            self.N += self._cJ.T @ self._cJ
            self.r += self._cJ.T @ self._cy
            self._cJ, self._cy, self._ct = np.zeros((3, 5)), np.zeros(3), 0.0

    @property
    def yaw_span_rad(self) -> float:
        return self._yaw_hi - self._yaw_lo

    def ready(self, t_s: float) -> bool:
        return (not self.done and self._t0 is not None and t_s - self._t0 >= self.window_s
                and self.yaw_span_rad >= self.min_yaw_span_rad)

    def solve(self) -> GravityAlignment | None:
        """The alignment, or None when it is ill-conditioned or implausible (tilt > max_tilt_rad)."""
        self.done = True
        ev = np.linalg.eigvalsh(self.N)
        cond = float(ev[-1] / max(ev[0], 1e-300))
        if ev[0] <= 0.0 or cond > 1e6:
            log.info("gravity alignment skipped: ill-conditioned (condition %.3g, heading span %.2f rad)",
                     cond, self.yaw_span_rad)
            return None
        x = np.linalg.solve(self.N, self.r)
        g = self.g_G + np.array([x[0], x[1], 0.0])
        g_M = g * (np.linalg.norm(self.g_G) / np.linalg.norm(g))
        tilt = float(math.acos(np.clip(g_M @ self.g_G / (np.linalg.norm(g_M) * np.linalg.norm(self.g_G)), -1, 1)))
        if tilt > self.max_tilt_rad:
            log.warning("gravity alignment rejected: tilt %.3f deg exceeds %.3f deg", math.degrees(tilt),
                        math.degrees(self.max_tilt_rad))
            return None
        return GravityAlignment(g_M, x[2:].copy(), tilt, self.n, self.yaw_span_rad, cond)


__all__ = ["GravityAligner", "GravityAlignment"]
