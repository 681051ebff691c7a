"""Simulated LiDARs: Livox Avia-like rosette, Velodyne HDL-32E-like and Ouster OS1-64-like spinners.

Frames: the LiDAR frame L has x forward, y left, z up (Livox/Velodyne convention). A beam with
azimuth a (from x towards y) and elevation e points along (cos e cos a, cos e sin a, sin e).

Motion distortion is real: every point is measured at its own time t0 + time_offset, from the
pose `pose_fn(times)` returns for that time (evaluated per point, not per slice).

Scan patterns (`scan_pattern`):
- avia: 6 laser channels, 240 000 points/s (24 000 per 0.1 s scan), point j of the scan fires at
  j / 240 000 s, channel j % 6. Each channel traces a rosette in the angular plane,
      z(tau) = 0.5 (exp(i 2 pi f1 tau) + exp(-i 2 pi f2 tau)) * exp(i (2 pi k / 6 + 0.37 k)),
  f1 = 93.7 Hz, f2 = 82.74 Hz (ratio irrational to float precision), azimuth = 35.2 deg * Re z,
  elevation = 38.6 deg * Im z, i.e. an elliptical 70.4 x 77.2 deg field of view. |z| swings from
  0 to 1 at f1 + f2 = 176 Hz, so each channel draws ~17.6 petals per scan (~106 for the six), and
  the petal pattern precesses at (f1 - f2) / 2 = 5.5 rev/s, so the petals of successive scans
  fall in new places and coverage grows with integration time (non-repetitive, denser at the
  centre, like the real sensor). `tau` is absolute time, so consecutive scans continue the curve.
- velodyne32: 32 lasers at -30.67 + 1.333 i degrees (i = ring, 0 = lowest, as in the Velodyne
  driver), 1 800 firings per revolution at 10 Hz (0.2 deg), lasers of a firing 1.152 us apart,
  spinning clockwise seen from above starting behind the sensor (azimuth pi).
- ouster64: 64 beams evenly from +16.6 to -16.6 degrees (ring 0 = top, as in the Ouster driver),
  1 024 columns per revolution at 10 Hz, all beams of a column at once, clockwise from behind.

Returns are kept when the range lies in [min_range_m, max_range_m], the incidence is not too
grazing (|cos| >= min_cos_incidence), a random dropout does not hit (dropout_prob) and the return
signal albedo * |cos| * (60 m / r)^2 is above min_signal (dark, oblique, far surfaces vanish).
Range noise is Gaussian along the beam (range_noise_m); intensity is a Livox-style reflectivity
0..255: 255 * albedo * (0.3 + 0.7 |cos|) + Gaussian noise (intensity_noise).
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import numpy as np

from ..errors import ConfigError
from .raycast import RayCaster

log = logging.getLogger(__name__)

LIDAR_MODELS = ("avia", "velodyne32", "ouster64")
PoseFn = Callable[[np.ndarray], tuple]


@dataclass(frozen=True)
class LidarSpec:
    """Sensor parameters (SI units; angles in degrees where named _deg)."""

    model: str = "avia"
    scan_period_s: float = 0.1
    min_range_m: float = 0.1
    max_range_m: float = 100.0
    range_noise_m: float = 0.02
    dropout_prob: float = 0.005
    min_cos_incidence: float = 0.02
    min_signal: float = 0.01
    intensity_noise: float = 2.0
    # avia
    avia_rate_hz: float = 240_000.0
    avia_channels: int = 6
    avia_fov_deg: tuple = (70.4, 77.2)
    avia_f1_hz: float = 93.7
    avia_f2_hz: float = 82.74
    # spinning
    columns: int = 1800
    firing_dt_s: float = 1.152e-6

    def __post_init__(self):
        if self.model not in LIDAR_MODELS:
            raise ConfigError(f"unknown LiDAR model {self.model!r}; choose one of {', '.join(LIDAR_MODELS)}")
        if not (0 <= self.min_range_m < self.max_range_m) or self.scan_period_s <= 0:
            raise ConfigError(f"LiDAR {self.model}: need 0 <= min_range_m < max_range_m and scan_period_s > 0, "
                              f"got {self.min_range_m}, {self.max_range_m}, {self.scan_period_s}")

    @property
    def points_per_scan(self) -> int:
        """Beams fired per scan (returns are fewer)."""
        if self.model == "avia":
            return int(round(self.avia_rate_hz * self.scan_period_s))
        return self.columns * (32 if self.model == "velodyne32" else 64)

    def noiseless(self) -> "LidarSpec":
        """The same sensor with no range/intensity noise and no random dropouts."""
        return replace(self, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)

    def to_calibration(self) -> dict:
        """The "lidar" entry of the shared calibration dict."""
        return {"model": self.model, "range_noise_m": self.range_noise_m, "scan_period_s": self.scan_period_s,
                "min_range_m": self.min_range_m, "max_range_m": self.max_range_m}


def lidar_spec(model: str = "avia", **overrides) -> LidarSpec:
    """Default parameters of a model, with overrides (e.g. range_noise_m=0.0)."""
    base = {"avia": {}, "velodyne32": {"columns": 1800}, "ouster64": {"columns": 1024, "firing_dt_s": 0.0}}
    if model not in base:
        raise ConfigError(f"unknown LiDAR model {model!r}; choose one of {', '.join(LIDAR_MODELS)}")
    return LidarSpec(model=model, **{**base[model], **overrides})


class ScanResult(NamedTuple):
    """One simulated sweep in the LiDAR frame (time order)."""

    points_L: np.ndarray  # (N, 3) f32 metres
    time_offset_s: np.ndarray  # (N,) f32 seconds after t0_s
    intensity: np.ndarray  # (N,) f32 reflectivity 0..255
    ring: np.ndarray | None  # (N,) uint16 laser line / channel


class ScanTruth(NamedTuple):
    """Noise-free facts behind a ScanResult (tests, debugging)."""

    surface_id: np.ndarray  # (N,) i32 quad hit
    range_true_m: np.ndarray  # (N,) f64
    times_s: np.ndarray  # (N,) f64 absolute measurement times
    R_GL: np.ndarray  # (N, 3, 3) pose of each point's measurement
    p_GL: np.ndarray  # (N, 3)


def _dirs(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)


@functools.lru_cache(maxsize=8)
def _avia_phases(spec: LidarSpec) -> tuple:
    """Scan-independent part of the rosette: offsets, ring, cos/sin of the per-point phases
    b1 = 2 pi f1 offset + rot, b2 = -2 pi f2 offset + rot (read-only, cached per spec)."""
    j = np.arange(spec.points_per_scan)
    offs = (j / spec.avia_rate_hz).astype(np.float32)
    k = (j % spec.avia_channels).astype(np.float64)
    rot = 2.0 * np.pi * k / spec.avia_channels + 0.37 * k
    b1 = 2.0 * np.pi * spec.avia_f1_hz * offs.astype(np.float64) + rot
    b2 = -2.0 * np.pi * spec.avia_f2_hz * offs.astype(np.float64) + rot
    out = (offs, (j % spec.avia_channels).astype(np.uint16), np.cos(b1), np.sin(b1), np.cos(b2), np.sin(b2))
    for a in out:
        a.setflags(write=False)
    return out


def _avia_pattern(spec: LidarSpec, t0_s: float):
    # z = 0.5 (exp(i a1) + exp(i a2)), a1 = 2 pi f1 (t0 + offset) + rot = A1 + b1 (angle addition,
    # so only the scan's start phases A1, A2 need trigonometry per scan)
    offs, ring, cb1, sb1, cb2, sb2 = _avia_phases(spec)
    A1, A2 = 2.0 * np.pi * spec.avia_f1_hz * float(t0_s), -2.0 * np.pi * spec.avia_f2_hz * float(t0_s)
    c1, s1, c2, s2 = math.cos(A1), math.sin(A1), math.cos(A2), math.sin(A2)
    re = 0.5 * ((c1 * cb1 - s1 * sb1) + (c2 * cb2 - s2 * sb2))
    im = 0.5 * ((s1 * cb1 + c1 * sb1) + (s2 * cb2 + c2 * sb2))
    half_az, half_el = np.deg2rad(spec.avia_fov_deg[0] / 2), np.deg2rad(spec.avia_fov_deg[1] / 2)
    return _dirs(half_az * re, half_el * im), offs.copy(), ring.copy()


def _spinning_pattern(spec: LidarSpec):
    if spec.model == "velodyne32":
        elev_deg = -30.67 + (41.34 / 31.0) * np.arange(32)  # ring 0 = lowest
    else:
        elev_deg = np.linspace(16.6, -16.6, 64)  # ring 0 = top
    n_rings, n_cols = elev_deg.shape[0], spec.columns
    col_dt = spec.scan_period_s / n_cols
    col = np.repeat(np.arange(n_cols), n_rings)
    ring = np.tile(np.arange(n_rings), n_cols)
    offs = (col * col_dt + ring * spec.firing_dt_s).astype(np.float32)
    az = np.pi - 2.0 * np.pi * offs.astype(np.float64) / spec.scan_period_s  # clockwise from behind
    return _dirs(az, np.deg2rad(elev_deg)[ring]), offs, ring.astype(np.uint16)


def scan_pattern(spec: LidarSpec, t0_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Beam directions (M, 3) f64 unit in L, time offsets (M,) f32 s, ring (M,) uint16."""
    if spec.model == "avia":
        return _avia_pattern(spec, t0_s)
    return _spinning_pattern(spec)


def _poses(pose_fn: PoseFn, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R, p = pose_fn(times)
    R = np.asarray(R, np.float64)
    p = np.asarray(p, np.float64)
    if R.shape != (times.shape[0], 3, 3) or p.shape != (times.shape[0], 3):
        raise ConfigError(f"pose_fn must return R_GL (M,3,3) and p_GL (M,3) for M={times.shape[0]} times, "
                          f"got {R.shape} and {p.shape}")
    return R, p


def simulate_scan(caster: RayCaster, pose_fn: PoseFn, t0_s: float, rng: np.random.Generator,
                  spec: LidarSpec | str = "avia", *, with_truth: bool = False):
    """Simulate one sweep starting at t0_s (seconds) with per-point poses.

    pose_fn(times_s (M,) f64) -> (R_GL (M,3,3), p_GL (M,3)) gives the LiDAR pose in G. Returns a
    ScanResult (points in L, f32), or (ScanResult, ScanTruth) with `with_truth=True`. The random
    draws have a fixed size per scan, so the output depends only on the inputs and rng state.
    """
    spec = lidar_spec(spec) if isinstance(spec, str) else spec
    # 1. beams and their measurement times/poses
    dirs_L, offs, ring = scan_pattern(spec, t0_s)
    times = float(t0_s) + offs.astype(np.float64)
    R, p = _poses(pose_fn, times)
    dirs_G = np.einsum("nij,nj->ni", R, dirs_L)
    # 2. cast (beams are blocked by anything nearer than min_range, which then drops the return)
    hits = caster.cast(p, dirs_G, spec.max_range_m)
    n = dirs_L.shape[0]
    noise_r = rng.standard_normal(n) * spec.range_noise_m
    noise_i = rng.standard_normal(n).astype(np.float32) * np.float32(spec.intensity_noise)
    drop = rng.random(n) < spec.dropout_prob
    # 3. keep physically plausible returns
    r_true = hits.t_m
    with np.errstate(invalid="ignore"):
        signal = hits.intensity * hits.cos_incidence * (60.0 / np.maximum(r_true, 1e-3)) ** 2
        keep = (hits.hit & (r_true >= spec.min_range_m) & (r_true <= spec.max_range_m)
                & (hits.cos_incidence >= spec.min_cos_incidence) & (signal >= spec.min_signal) & ~drop)
    r_meas = r_true[keep] + noise_r[keep]
    inten = np.float32(255.0) * hits.intensity[keep] * (np.float32(0.3) + np.float32(0.7) * hits.cos_incidence[keep])
    inten = np.clip(inten + noise_i[keep], 0.0, 255.0).astype(np.float32)
    result = ScanResult((dirs_L[keep] * r_meas[:, None]).astype(np.float32), offs[keep], inten, ring[keep])
    if not with_truth:
        return result
    truth = ScanTruth(hits.surface_id[keep], r_true[keep], times[keep], R[keep], p[keep])
    return result, truth
