"""The LiDAR-inertial(-visual) estimator: records in, state and events out (R2LIVE Section IV).

    est = Estimator(config, calibration, lidar_map)      # lidar_map: r2live_ti.map.VoxelMap
    est.subscribe(callback)                              # FrameProcessed, MapUpdated, Initialized
    for rec in source: est.feed(rec)   # or feed_imu / feed_lidar / feed_image by type
    est.finish()

Ordering contract: feed records in stamp order (sources do). A LiDAR scan is stamped at the
start of its sweep; it is buffered and processed when the first IMU sample stamped at or after
the scan's END (`LidarScan.end_stamp_ns`) arrives: the state is propagated to the scan end (the
input interpolated between the two IMU samples that bound it), the scan is deskewed to that time,
the iterated update runs, the scan is inserted into the map at the updated pose, and only then
does IMU propagation continue. (Consumed IMU samples are queued and propagated in one batch,
imu.ImuPropagator.push / flush, when a scan or image needs the state, when `state` /
`covariance` / `pose_covariance` are read, and at `finish`: the same result as per sample.) `finish()` processes scans still waiting at the end of the data
when the missing IMU span is shorter than imu.max_gap_s (holding the last sample). With a camera
handler registered with `max_delay_s > 0`, IMU samples are consumed only once they are that much
older than the newest sample, so images stamped late can still be fused in order.

Initialisation: IMU samples go to the static initialiser until a resting window is found (see
imu.StaticInitializer); scans before that are dropped (counted). The first scan after
initialisation only builds the map. `initialize(nav, P, stamp_ns=...)` starts the filter from a
given state instead (e.g. a ground-truth initial state; no resting window needed).

Time: stamps are int64 ns at the interface; inside, float64 seconds from `t0_ns` (the first
record fed, unless given). Events carry both.

Camera seam: `set_camera_handler(handler)` plugs a visual update in (e.g. estimator/vio.py):
images are then queued like scans (at their true exposure time), the filter is propagated to
that time and `handler.update(fs, frame, t_s)` runs its models through `esikf.iterated_update`;
FrameProcessed events carry kind="camera". Without a handler `feed_image` only counts frames.
Pending work (scans at their end time, images at their exposure time) is a time-ordered heap.
"""
from __future__ import annotations

import dataclasses
import heapq
import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import Config, ImuConfig
from ..errors import CalibrationError, ConfigError, EstimatorError, InitializationError
from ..types import CameraFrame, ImuSample, LidarScan
from .deskew import cap_indices, deskew_points, deskew_table, downsample_select, transform_points
from .esikf import ObservedSubspaceModel, UpdateResult, iterated_update
from .gravity import GravityAligner
from .imu import ImuPropagator, StaticInit, StaticInitializer, StepBatch
from .models.lidar_plane import LidarPlaneModel
from .state import POSE_NAMES, FilterState, NavState, indices, initial_covariance

log = logging.getLogger(__name__)


# ---- events -------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Initialized:
    stamp_s: float
    stamp_ns: int
    R_GI: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    accel_norm_m_s2: float


@dataclass(frozen=True, eq=False)
class FrameProcessed:
    """One processed scan: pose at the scan end, per-stage timings (ms) and health."""

    stamp_s: float
    stamp_ns: int
    R_GI: np.ndarray
    p_GI: np.ndarray
    v_G: np.ndarray
    timings: dict
    health: dict
    cov_pose: np.ndarray | None = None  # 6x6 [dr_GI, dp_GI] (rad, m)
    kind: str = "lidar"


@dataclass(frozen=True, eq=False)
class MapUpdated:
    stamp_s: float
    points_G: np.ndarray  # (N, 3) float32, the points just inserted
    rgb: np.ndarray | None = None  # (N, 3) uint8 colours from the last camera image
    rgb_mask: np.ndarray | None = None  # (N,) bool: which points the camera saw (valid rgb)
    intensity: np.ndarray | None = None  # (N,) float32 LiDAR intensity of the points


def _rigid(T, name: str) -> tuple[np.ndarray, np.ndarray]:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise CalibrationError(f"calibration {name!r} must be a finite 4x4 matrix, got shape {M.shape}")
    R = M[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
        raise CalibrationError(f"calibration {name!r}: the rotation part is not a rotation matrix "
                               f"(det {np.linalg.det(R):.4f}); fix the extrinsic in the calibration/config")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, M[:3, 3].copy()


_IMU_NOISE_KEYS = ("gyro_noise_density", "accel_noise_density", "gyro_random_walk", "accel_random_walk", "rate_hz")


def _imu_config(cfg, calib_imu) -> "ImuConfig":
    """The recording's IMU noise model (calibration["imu"], SI units) takes precedence over the
    config's defaults; invalid entries raise CalibrationError."""
    if not isinstance(calib_imu, dict):
        return cfg
    changes = {}
    for k in _IMU_NOISE_KEYS:
        if k in calib_imu and calib_imu[k] is not None:
            v = float(calib_imu[k])
            if not np.isfinite(v) or v < 0.0 or (k == "rate_hz" and v <= 0.0):
                raise CalibrationError(f"calibration imu.{k} = {calib_imu[k]!r} is not a valid value; fix the "
                                       "recording's calibration or remove the key to use the config")
            changes[k] = v
    if changes:
        log.info("IMU noise model from the recording's calibration: %s", changes)
    return dataclasses.replace(cfg, **changes)


@dataclass
class _Counters:
    scans_in: int = 0
    scans_processed: int = 0
    scans_before_init: int = 0
    scans_late: int = 0
    scans_empty: int = 0
    scans_dropped_at_end: int = 0
    updates_skipped: int = 0
    degenerate_frames: int = 0
    psd_repairs: int = 0
    images_ignored: int = 0
    images_late: int = 0


class Estimator:
    """LiDAR-inertial ESIKF over a voxel map (R2LIVE Section IV); see the module docstring."""

    def __init__(self, config: Config, calibration: dict | None, lidar_map, *, t0_ns: int | None = None,
                 camera: bool = True, downsampler=None):
        """`camera`: fuse images (Section IV-H) when the calibration has a "camera" entry and
        camera.enabled is set; False gives LiDAR-inertial odometry only. `downsampler`: an object
        with `select(points, fine_m, coarse_m) -> (keep, sub)` (e.g. r2live_ti.map.downsample.
        VoxelDownsampler, the Taichi kernel); None uses the NumPy reference (same indices). When it
        also has `deskew(points_I, t_s, t0_s, table)` the deskew runs there too (same result)."""
        if config.filter.error_state != "so3":
            raise ConfigError(f"filter.error_state {config.filter.error_state!r} (the DRI right-invariant SE_2(3) "
                              "formulation) is not implemented yet; use 'so3'")
        self.cfg = config
        self.map = lidar_map
        self._downsample = downsampler.select if downsampler is not None else downsample_select
        self._deskew_kernel = getattr(downsampler, "deskew", None)  # optional, same result as deskew_points
        calib = dict(calibration or {})
        self.R_IL, self.p_IL = self._extrinsic_IL(calib)
        self.R_IC, self.p_IC = _rigid(calib["T_IC"], "T_IC") if "T_IC" in calib else (np.eye(3), np.zeros(3))
        if "gravity_m_s2" in calib:
            log.info("calibration gravity %.4f m/s^2 (config imu.gravity_m_s2 = %.4f is used)",
                     float(calib["gravity_m_s2"]), config.imu.gravity_m_s2)
        self.imu_cfg = _imu_config(config.imu, calib.get("imu"))
        self.t0_ns = t0_ns
        self.fs: FilterState | None = None
        self.init = StaticInitializer(self.imu_cfg)
        self.prop = ImuPropagator(self.imu_cfg)
        self.counters = _Counters()
        self._pending: list = []  # heap of (process stamp ns, seq, kind, record)
        self._seq = 0
        self._camera = None  # camera handler (see set_camera_handler)
        self._lag_ns = 0
        self._imu_q: deque[ImuSample] = deque()
        self._steps: list[StepBatch] = []   # the propagation steps since the last scan (deskew), in order
        self._steps_max = int(2.0 * self.imu_cfg.rate_hz) + 64   # at most this many are kept
        self._subs: list[Callable] = []
        self._map_built = False
        self._last_imu_ns: int | None = None
        self._prop_ms = 0.0
        self._gap_since_frame = False
        self._map_intensity: np.ndarray | None = None
        self._input_pending = False   # started by initialize(): the IMU input at the start is not known yet
        self.gravity_alignment = None  # gravity.GravityAlignment once the LIO map frame is re-levelled
        self._gravity: GravityAligner | None = None
        self._last_update_t: float | None = None   # filter time of the last LiDAR update (s)
        self._relock_left = 0          # scans left that update unrestricted after a LiDAR gap
        if camera and config.camera.enabled and "camera" in calib:
            self._enable_camera(calib)

    # ---- public API ----------------------------------------------------------------------------
    def subscribe(self, callback: Callable) -> Callable[[], None]:
        """Register `callback(event)`; returns a function that unsubscribes it."""
        self._subs.append(callback)
        return lambda: self._subs.remove(callback) if callback in self._subs else None

    @property
    def initialized(self) -> bool:
        return self.fs is not None

    @property
    def state(self) -> NavState | None:
        """Current navigation state, propagated to the last consumed IMU sample (None before
        initialisation)."""
        return None if self.fs is None else self._flush().nav

    @property
    def covariance(self) -> np.ndarray | None:
        """Copy of the 21x21 error-state covariance (state.LAYOUT order)."""
        return None if self.fs is None else np.array(self._flush().P)

    @property
    def pose_covariance(self) -> np.ndarray | None:
        """6x6 covariance of [dr_GI, dp_GI] (rad, m; right perturbation) for NEES."""
        return None if self.fs is None else self._flush().marginal(POSE_NAMES)

    def initialize(self, nav: NavState, P: np.ndarray | None = None, *, stamp_ns: int | None = None) -> None:
        """Start the filter from a given state instead of the static initialiser.

        nav: the state at the start (R_GI, p_GI, v_G in m/s, biases; its R_IC / p_IC are used as
        given, so pass the calibration's extrinsic); P: its 21x21 error-state covariance (state.LAYOUT
        order, SI units squared), default from the filter.init_*_std parameters (the extrinsic blocks
        zero unless filter.estimate_extrinsic); stamp_ns: the start time (int64 ns, the clock of the
        records; default nav.t_s seconds after the estimator's t0_ns). Call before feeding records
        stamped after the start: IMU samples up to the start only give the input there, scans and
        images before it are skipped as late. Raises InitializationError when already initialised
        or when the state or P is not usable."""
        if self.fs is not None:
            raise InitializationError("the estimator is already initialised; create a new Estimator to restart")
        if stamp_ns is None and self.t0_ns is None:
            raise InitializationError("initialize() needs stamp_ns (or an Estimator constructed with t0_ns)")
        t_s = self._t(stamp_ns) if stamp_ns is not None else float(nav.t_s)
        nav = dataclasses.replace(nav, t_s=t_s)
        if not nav.is_finite():
            raise InitializationError("initialize(): the given state has non-finite entries")
        self.fs = FilterState(nav, self._initial_P(P))
        self.gravity_alignment, self._gravity = None, None     # a given state needs no gravity alignment
        self._input_pending = True
        self._last_imu_ns = int(round(self.t0_ns + t_s * 1e9))
        log.info("initialised at t=%.3f s from a given state", t_s)
        self._emit(Initialized(t_s, self._last_imu_ns, nav.R_GI, nav.b_g, nav.b_a, float("nan")))

    def _initial_P(self, P: np.ndarray | None) -> np.ndarray:
        f = self.cfg.filter
        if P is None:
            P = initial_covariance(f.init_pos_std_m, f.init_rot_std_rad, f.init_vel_std_m_s, f.init_gyro_bias_std,
                                   f.init_accel_bias_std, f.init_ext_rot_std_rad, f.init_ext_pos_std_m)
            if not f.estimate_extrinsic:
                for name in ("r_IC", "p_IC"):
                    P[np.ix_(indices(name), indices(name))] = 0.0
            return P
        P = np.array(P, dtype=np.float64)
        if P.shape != (21, 21) or not np.all(np.isfinite(P)) or np.abs(P - P.T).max() > 1e-9 * max(np.abs(P).max(), 1.0) \
                or np.linalg.eigvalsh(0.5 * (P + P.T))[0] < -1e-12 * max(np.abs(P).max(), 1.0):
            raise InitializationError("initialize(): P must be a finite, symmetric positive semi-definite 21x21 "
                                      "matrix in the state.LAYOUT order")
        return 0.5 * (P + P.T)

    def feed(self, record) -> bool:
        """Dispatch one record by type to feed_imu / feed_lidar / feed_image. Other records (e.g.
        ground-truth poses) are not the estimator's: returns False for them, True otherwise."""
        if isinstance(record, ImuSample):
            self.feed_imu(record)
        elif isinstance(record, LidarScan):
            self.feed_lidar(record)
        elif isinstance(record, CameraFrame):
            self.feed_image(record)
        else:
            return False
        return True

    def feed_imu(self, s: ImuSample) -> None:
        """One IMU sample (rad/s, m/s^2, IMU frame). Out-of-order samples are skipped and counted.

        With a processing lag (set_camera_handler(..., max_delay_s)) samples wait in a short queue
        until they are older than the newest sample by the lag, so late-stamped images can still be
        fused at their exposure time."""
        self._t(s.stamp_ns)
        if self._lag_ns <= 0:
            self._consume_imu(s)
            return
        self._imu_q.append(s)
        while self._imu_q and self._imu_q[0].stamp_ns <= s.stamp_ns - self._lag_ns:
            self._consume_imu(self._imu_q.popleft())

    def _consume_imu(self, s: ImuSample) -> None:
        t = self._t(s.stamp_ns)
        if self.fs is None:
            self._feed_init(s, t)
            return
        if self._input_pending:                 # after initialize(): the input at the start
            self.prop.reset(s.gyro_rad_s, s.accel_m_s2)
            self._input_pending = t <= self.fs.nav.t_s
            if self._input_pending:
                return
        if t <= self.prop.time_s(self.fs):     # the filter time once the queued samples are applied
            self.prop.counters.out_of_order += 1
            return
        self.prop.counters.samples += 1
        while self._pending and self._t(self._pending[0][0]) <= t:
            self._process_pending(t, s)
        if self._camera is not None and hasattr(self._camera, "on_imu"):
            self._camera.on_imu(t, s)    # every consumed sample, after the work stamped before it
        t0 = time.perf_counter()
        # queued only: propagated in one batch when a job or an accessor needs the state (_flush)
        self.prop.push(self.fs, t, s.gyro_rad_s, s.accel_m_s2)
        self._prop_ms += (time.perf_counter() - t0) * 1e3
        self._gap_since_frame |= self.prop.take_gap_flag()
        self._last_imu_ns = s.stamp_ns

    def _flush(self) -> FilterState:
        """Apply the queued IMU samples to the filter (one batch, eq. 5 and 7); keep their steps for
        deskew. Returns the up-to-date FilterState."""
        if self.prop.pending:
            t0 = time.perf_counter()
            batch = self.prop.flush(self.fs)
            self._steps.append(batch)
            if sum(len(b) for b in self._steps) > 2 * self._steps_max:   # e.g. a LiDAR blackout
                self._steps = [StepBatch.concat(self._steps).tail(self._steps_max)]
            self._prop_ms += (time.perf_counter() - t0) * 1e3
        return self.fs

    def feed_lidar(self, scan: LidarScan) -> None:
        """One LiDAR sweep (LiDAR frame, per-point offsets); processed once IMU reaches its end."""
        self._t(scan.stamp_ns)
        self.counters.scans_in += 1
        if self.fs is None:
            self.counters.scans_before_init += 1
            return
        if scan.num_points == 0:
            self.counters.scans_empty += 1
            return
        if self._t(scan.end_stamp_ns) <= self.prop.time_s(self.fs):
            self.counters.scans_late += 1
            log.warning("scan at %d ns ends before the filter time; skipped (feed records in stamp order)",
                        scan.stamp_ns)
            return
        self._push(scan.end_stamp_ns, "lidar", scan)

    def _enable_camera(self, calib: dict) -> None:
        from .vio import CameraUpdateHandler, VisualFrontEnd  # noqa: PLC0415 - OpenCV only when used

        handler = CameraUpdateHandler(VisualFrontEnd(self.cfg, calib), self.cfg, emit=self._emit,
                                      imu_config=self.imu_cfg)   # the recording's IMU noise (preintegration)
        self.set_camera_handler(handler, handler.max_delay_s)

    def set_camera_handler(self, handler, max_delay_s: float = 0.0) -> None:
        """Camera seam. `handler` has `image_stamp_ns(frame) -> int` (true exposure time, ns) and
        `update(fs: FilterState, frame, t_s) -> (timings: dict, health: dict)`, which runs the
        camera measurement models through esikf.iterated_update. Images are then processed in time
        order with the scans, after propagating the filter to their exposure time. `max_delay_s`:
        how much later than its exposure time an image can arrive (camera time offset + jitter);
        IMU propagation then lags the newest IMU sample by that much."""
        self._camera = handler
        self._lag_ns = int(round(max(0.0, float(max_delay_s)) * 1e9))

    def feed_image(self, frame: CameraFrame) -> None:
        """One camera image: queued for the camera handler, or counted and ignored (LIO only)."""
        self._t(frame.stamp_ns)
        if self._camera is None or self.fs is None:
            self.counters.images_ignored += 1
            return
        stamp = int(self._camera.image_stamp_ns(frame))
        if self._t(stamp) <= self.prop.time_s(self.fs):
            self.counters.images_late += 1
            return
        self._push(stamp, "camera", frame)

    def finish(self) -> None:
        """Process scans still waiting for IMU when the data ends (short extrapolation only); then
        the camera handler's `finish(fs)` if it has one (the sliding window drains its worker)."""
        while self._imu_q:
            self._consume_imu(self._imu_q.popleft())
        while self._pending and self.fs is not None:
            stamp = self._pending[0][0]
            if self._t(stamp) - self.prop.time_s(self.fs) > self.imu_cfg.max_gap_s:
                heapq.heappop(self._pending)
                self.counters.scans_dropped_at_end += 1
                continue
            g, a = self.prop.last_input
            self._process_pending(self._t(stamp), ImuSample(stamp, g, a))
        self.counters.scans_dropped_at_end += len(self._pending)
        self._pending.clear()
        if self.fs is not None:
            self._flush()
        if self._camera is not None and hasattr(self._camera, "finish"):
            self._camera.finish(self.fs)   # e.g. drain the sliding-window worker (vio.CameraUpdateHandler)

    def summary(self) -> dict:
        """Run counters for the report."""
        c = dict(vars(self.counters))
        c["imu"] = dict(vars(self.prop.counters))
        c["initialized"] = self.initialized
        c["map"] = {"voxels": int(getattr(self.map, "num_voxels", 0)),
                    "points": int(getattr(self.map, "num_points", 0))}
        return c

    # ---- internals -----------------------------------------------------------------------------
    def _t(self, stamp_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = int(stamp_ns)
        return (int(stamp_ns) - self.t0_ns) * 1e-9

    def _extrinsic_IL(self, calib: dict) -> tuple[np.ndarray, np.ndarray]:
        if "T_IL" in calib:
            return _rigid(calib["T_IL"], "T_IL")
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.cfg.lidar.extrinsic_R_IL, np.float64)
        T[:3, 3] = np.asarray(self.cfg.lidar.extrinsic_p_IL, np.float64)
        return _rigid(T, "lidar.extrinsic_R_IL/extrinsic_p_IL")

    def _emit(self, event) -> None:
        for cb in list(self._subs):
            cb(event)

    def _feed_init(self, s: ImuSample, t: float) -> None:
        res = self.init.add(t, s.gyro_rad_s, s.accel_m_s2)
        if res is not None:
            self._start(res, s.stamp_ns)

    def _start(self, res: StaticInit, stamp_ns: int) -> None:
        f = self.cfg.filter
        nav = NavState(res.R_GI, np.zeros(3), self.R_IC, self.p_IC, np.zeros(3), res.gyro_bias,
                       res.accel_bias, res.t_s)
        P0 = initial_covariance(f.init_pos_std_m, f.init_rot_std_rad, f.init_vel_std_m_s, f.init_gyro_bias_std,
                                f.init_accel_bias_std, f.init_ext_rot_std_rad, f.init_ext_pos_std_m)
        self.fs = FilterState(nav, P0)
        self.gravity_alignment = None
        self._gravity = (GravityAligner(self.prop.g_G, f.gravity_align_window_s, np.radians(f.gravity_align_min_yaw_deg))
                         if f.gravity_align_window_s > 0.0 else None)
        if not f.estimate_extrinsic:
            self.fs.set_block("r_IC", np.zeros((3, 3)))
            self.fs.set_block("p_IC", np.zeros((3, 3)))
        self.prop.reset(res.gyro, res.accel)
        self._last_imu_ns = stamp_ns
        log.info("initialised at t=%.3f s from %d resting samples (|a| = %.3f m/s^2)", res.t_s,
                 res.n_samples, res.accel_norm_m_s2)
        self._emit(Initialized(res.t_s, stamp_ns, res.R_GI, res.gyro_bias, res.accel_bias, res.accel_norm_m_s2))

    def _push(self, stamp_ns: int, kind: str, rec) -> None:
        heapq.heappush(self._pending, (int(stamp_ns), self._seq, kind, rec))
        self._seq += 1

    def _process_pending(self, t_next: float, s_next: ImuSample) -> None:
        """Propagate to the earliest job's time (input interpolated toward s_next) and process it."""
        stamp, _, kind, rec = heapq.heappop(self._pending)
        t_job = self._t(stamp)
        t0 = time.perf_counter()
        g, a = self.prop.input_at(t_job, self.prop.time_s(self.fs), t_next, s_next.gyro_rad_s, s_next.accel_m_s2)
        self.prop.push(self.fs, t_job, g, a)
        self._prop_ms += (time.perf_counter() - t0) * 1e3
        self._flush()                             # the queued samples and the step to t_job, one batch
        self._gap_since_frame |= self.prop.take_gap_flag()
        if kind == "lidar":
            self._process_scan(rec, t_job)
        else:
            self._process_image(rec, t_job, stamp)

    def _process_image(self, frame: CameraFrame, t_img: float, stamp_ns: int) -> None:
        """Camera update through the handler; the IMU steps kept for deskew are re-anchored to the
        corrected pose so the next scan's relative motion stays continuous."""
        before = self.fs.nav
        t0 = time.perf_counter()
        timings, health = self._camera.update(self.fs, frame, t_img)
        tm = {"propagate": self._prop_ms, **dict(timings or {})}
        self._prop_ms = 0.0
        tm["total"] = (time.perf_counter() - t0) * 1e3 + tm["propagate"]
        self._rebase_steps(before, self.fs.nav)
        nav = self.fs.nav
        self._emit(FrameProcessed(t_img, stamp_ns, nav.R_GI, nav.p_GI, nav.v_G, tm, dict(health or {}),
                                  cov_pose=self.fs.marginal(POSE_NAMES), kind="camera"))

    def _rebase_steps(self, old: NavState, new: NavState) -> None:
        """Apply the rigid correction new * old^-1 (in G) to the kept IMU steps."""
        if not self._steps or (new.R_GI is old.R_GI and new.p_GI is old.p_GI):
            return
        dR = new.R_GI @ old.R_GI.T
        self._steps = [b.rebased(dR, old.p_GI, new.p_GI) for b in self._steps]

    # ---- one scan ------------------------------------------------------------------------------
    def _process_scan(self, scan: LidarScan, t_end: float) -> None:
        tm: dict[str, float] = {"propagate": self._prop_ms}
        self._prop_ms = 0.0
        t_start = time.perf_counter()
        # 1. preprocess: stride, finite, LiDAR -> IMU frame, downsample (map set and update subset)
        pts_I, t_pts, upd = self._preprocess(scan)
        t1 = time.perf_counter()
        tm["preprocess"] = (t1 - t_start) * 1e3
        # 2. deskew to the scan end
        nav = self.fs.nav
        steps = StepBatch.concat(self._steps).tail(self._steps_max) if self._steps else StepBatch.from_steps([])
        if self.cfg.lidar.deskew and self._deskew_kernel is not None and len(steps) and pts_I.shape[0]:
            pts_I = self._deskew_kernel(pts_I, t_pts, *deskew_table(steps, nav.R_GI, nav.p_GI))
        elif self.cfg.lidar.deskew:
            pts_I = deskew_points(pts_I, t_pts, steps, nav.R_GI, nav.p_GI)
        self._steps = []
        t2 = time.perf_counter()
        tm["deskew"] = (t2 - t1) * 1e3
        health = {"n_points_raw": scan.num_points, "n_points": int(upd.size), "n_points_map": int(pts_I.shape[0]),
                  "imu_gap": bool(self._gap_since_frame)}
        self._gap_since_frame = False
        # 3. iterated update (the first scan after initialisation only builds the map)
        result = None
        if self._map_built:
            result = self._update(pts_I.take(upd, axis=0), health)
        t3 = time.perf_counter()
        tm["update"] = (t3 - t2) * 1e3
        # 4. map: insert at the updated pose, evict far voxels
        self._map_step(pts_I, t_end, health, result, tm)
        tm["total"] = (time.perf_counter() - t_start) * 1e3 + tm["propagate"]
        self._finish_frame(scan, t_end, tm, health)

    def _preprocess(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (M,3) f64 in I at their own times, their times (s), indices of the update subset).

        The M points are the scan downsampled at lidar.map_insert_voxel_m (inserted into the map);
        the update subset is that set downsampled again at lidar.downsample_voxel_m (first point
        of each coarse voxel: one cheap pass instead of a second centroid pass). Both levels come
        from one `downsampler.select` call (one kernel launch with the Taichi downsampler).
        """
        lc = self.cfg.lidar
        p_L = scan.points_xyz[::lc.point_stride]
        dt = scan.time_offset_s[::lc.point_stride]
        # (one sum per array first: a sum is finite only when every term is, and it needs no (N, 3)
        # bool temporary; a finite scan whose sum overflows only takes the exact per-point test)
        all_ok = bool(np.isfinite(np.add.reduce(p_L, axis=None)) and np.isfinite(np.add.reduce(dt)))
        if not all_ok:
            fin = np.isfinite(p_L)
            ok = fin[:, 0] & fin[:, 1] & fin[:, 2] & np.isfinite(dt)
            p_L, dt = p_L[ok], dt[ok]
        fine = lc.map_insert_voxel_m if 0.0 < lc.map_insert_voxel_m < lc.downsample_voxel_m else lc.downsample_voxel_m
        coarse = lc.downsample_voxel_m if fine != lc.downsample_voxel_m else 0.0
        keep, upd = self._downsample(p_L, fine, coarse)
        p_L, dt = p_L.take(keep, axis=0), dt.take(keep)   # take: ~10x faster than p_L[keep] on (N, 3)
        inten = scan.intensity[::lc.point_stride]
        self._map_intensity = (inten if all_ok else inten[ok])[keep]  # goes with the map points
        p_I = transform_points(self.R_IL, self.p_IL, p_L)
        return p_I, self._t(scan.stamp_ns) + dt.astype(np.float64), upd

    def _update_models(self, pts_I: np.ndarray) -> list:
        """The measurement models of this frame (camera models will join here)."""
        lc, f = self.cfg.lidar, self.cfg.filter
        sel = cap_indices(pts_I.shape[0], lc.max_points_per_update)
        pts = pts_I if len(sel) == pts_I.shape[0] else pts_I.take(sel, axis=0)  # (sel = all, in order)
        lid = LidarPlaneModel(self.map, pts.astype(np.float32), f.min_lidar_inliers, origin_I=self.p_IL,
                              noise_scale=f.lidar_noise_scale, gate_m=self._gate(pts))
        if f.degenerate_min_eig_ratio <= 0.0 or pts.shape[0] == 0:
            return [lid]
        # relative degeneracy of the position information (esikf.restrict_to_observed); not while
        # re-locking after a LiDAR gap (filter.degenerate_relock_scans), and not with a camera,
        # which observes the direction the LiDAR does not (LIVO tunnel 20 s: 0.140 m unrestricted,
        # 0.171 m restricted)
        t_last = self._last_update_t   # None: the first update, nothing to re-lock
        if t_last is not None and self.fs.nav.t_s - t_last > 0.5:
            self._relock_left = f.degenerate_relock_scans
        relock = self._relock_left > 0
        self._relock_left = max(self._relock_left - 1, 0)
        return [ObservedSubspaceModel(lid, f.degenerate_min_eig_ratio,
                                      restrict=f.restrict_degenerate_update and not relock and self._camera is None)]

    def _gate(self, pts_I: np.ndarray) -> float | None:
        """Adaptive residual gate from the prior: k * sqrt(s_r^2 + s_p^2 + (range * s_rot)^2)."""
        f, lc = self.cfg.filter, self.cfg.lidar
        if f.lidar_gate_sigmas <= 0.0 or pts_I.shape[0] == 0:
            return None
        s_p2 = float(np.linalg.eigvalsh(self.fs.block("p_GI"))[-1])
        s_r2 = float(np.linalg.eigvalsh(self.fs.block("r_GI"))[-1])
        x, y, z = pts_I[:, 0], pts_I[:, 1], pts_I[:, 2]   # = norm(axis=1) bit for bit, ~5x faster
        rng = float(np.median(np.sqrt(x * x + y * y + z * z)))
        g = f.lidar_gate_sigmas * np.sqrt(lc.range_noise_m ** 2 + s_p2 + rng * rng * s_r2)
        return float(np.clip(g, f.lidar_gate_min_m, lc.max_residual_m))

    def _update(self, pts_I: np.ndarray, health: dict) -> UpdateResult:
        f = self.cfg.filter
        models = self._update_models(pts_I)
        prior = self.fs.nav
        res = iterated_update(self.fs, models, f.max_iterations, f.convergence_eps)
        if res.updated:
            self._align_gravity(prior, health)
        lid = getattr(models[0], "inner", models[0])
        health.update(iterations=res.iterations, converged=res.converged, dx_max=res.dx_max,
                      updated=res.updated, too_few_correspondences=bool(lid.too_few or not res.updated),
                      n_queried=int(lid.points_I.shape[0]), gate_m=lid.gate_m if lid.gate_m is not None
                      else self.cfg.lidar.max_residual_m)
        raw = lid.last_raw
        health["n_inliers"] = int(raw.n_inliers) if raw is not None else 0
        if not res.updated:
            self.counters.updates_skipped += 1
            return res
        health.update(nis=res.nis, nis_dof=res.nis_dof, nis_per_dof=res.nis / max(res.nis_dof, 1),
                      correction_rot_rad=float(np.linalg.norm(res.correction[0:3])),
                      correction_pos_m=float(np.linalg.norm(res.correction[3:6])))
        self._information_health(res, health, models[0])
        return res

    def _align_gravity(self, prior: NavState, health: dict) -> None:
        """Feed the velocity innovation to the gravity aligner; once it is ready, propagate with
        the map-frame gravity it found and restart the accelerometer bias from its estimate."""
        al, nav = self._gravity, self.fs.nav
        t_last, self._last_update_t = self._last_update_t, nav.t_s
        if al is None or al.done or t_last is None or self._camera is not None:
            return  # with a camera, its updates also correct v between scans: not accounted for
        al.add(nav.t_s, nav.t_s - t_last, prior.v_G, nav.v_G, nav.R_GI, prior.b_a)
        if not al.ready(nav.t_s):
            return
        out = al.solve()
        if out is None:
            return
        self.prop.g_G = out.g_M
        self.fs.set_nav(nav.with_(b_a=out.accel_bias))
        self.gravity_alignment = out
        health.update(gravity_aligned=True, gravity_tilt_rad=out.tilt_rad)
        log.info("gravity aligned after %d scans (heading span %.0f deg): map frame tilted %.3f deg, b_a %s",
                 out.n_scans, np.degrees(out.yaw_span_rad), np.degrees(out.tilt_rad), np.round(out.accel_bias, 4))

    def _information_health(self, res: UpdateResult, health: dict, model=None) -> None:
        """Information health of the LiDAR block (before any subspace restriction). Degenerate:
        the absolute test (smallest position eigenvalue < filter.degenerate_min_info) or the
        relative one (a position eigenvalue below filter.degenerate_min_eig_ratio of the largest;
        `model` is the esikf.ObservedSubspaceModel that analysed it); degenerate_dirs counts the
        latter's directions, degenerate_axis is the first one (unit vector in G)."""
        A, n_drop = res.last["lidar"].A, 0
        obs = getattr(model, "last_obs", None)
        if obs is not None:
            A, n_drop = model.last_full.A, obs.n_dropped
            health.update(info_eig_ratio=obs.min_ratio, degenerate_dirs=n_drop,
                          degenerate_axis=obs.dropped[:, 0].copy() if n_drop else np.zeros(3),
                          update_restricted=bool(n_drop and model.restrict))
        eig = np.linalg.eigvalsh(0.5 * (A + A.T))
        Ap = A[3:6, 3:6]
        pe = np.linalg.eigvalsh(0.5 * (Ap + Ap.T))
        health.update(info_min_eig=float(eig[0]), info_pos_eig=pe, info_pos_axes=np.diag(Ap).copy(),
                      degenerate=bool(pe[0] < self.cfg.filter.degenerate_min_info or n_drop > 0))
        self.counters.degenerate_frames += int(health["degenerate"])

    def _map_step(self, pts_I, t_end, health, result, tm) -> None:
        """Insert the deskewed scan at the updated pose (not after a skipped update unless the map
        is nearly empty) and evict far voxels every filter.map_evict_every_scans scans.
        Only the cheap `num_voxels` counter of the map is read per frame."""
        t0 = time.perf_counter()
        nav = self.fs.nav
        insert = result is None or result.updated or self.map.num_voxels < 50
        pts_G = transform_points(nav.R_GI, nav.p_GI, pts_I).astype(np.float32)
        n_ins = int(self.map.insert(pts_G, nav.p_GI)) if insert and pts_G.shape[0] else 0
        self._map_built = self._map_built or n_ins > 0
        t1 = time.perf_counter()
        tm["map_insert"] = (t1 - t0) * 1e3
        every = self.cfg.filter.map_evict_every_scans
        if every and (self.counters.scans_processed + 1) % every == 0:
            self.map.evict_far(nav.p_GI)
        tm["evict"] = (time.perf_counter() - t1) * 1e3
        health.update(n_inserted=n_ins, map_voxels=int(self.map.num_voxels))
        if n_ins:
            coloured = self._camera.colour(pts_G) if hasattr(self._camera, "colour") else None
            rgb, mask = coloured if coloured is not None else (None, None)
            self._emit(MapUpdated(t_end, pts_G, rgb, mask, self._map_intensity))

    def _finish_frame(self, scan: LidarScan, t_end: float, tm: dict, health: dict) -> None:
        ch = self.fs.check()
        if not ch.finite or not self.fs.nav.is_finite():
            raise EstimatorError(f"the filter diverged at t = {t_end:.3f} s (non-finite state or covariance); "
                                 "check the IMU noise parameters and the LiDAR extrinsic")
        if not ch.psd:
            self.fs.repair_psd()
            self.counters.psd_repairs += 1
        health.update(cov_finite=ch.finite, cov_psd=ch.psd, cov_min_eig=ch.min_eig,
                      pos_std_m=self.fs.std("p_GI"), diverged=bool(not ch.psd),
                      imu_out_of_order=self.prop.counters.out_of_order)
        self.counters.scans_processed += 1
        nav = self.fs.nav
        self._emit(FrameProcessed(t_end, scan.end_stamp_ns, nav.R_GI, nav.p_GI, nav.v_G, tm, health,
                                  cov_pose=self.fs.marginal(POSE_NAMES)))


__all__ = ["Estimator", "FrameProcessed", "MapUpdated", "Initialized"]
