"""`simulate()`: a deterministic LiDAR + IMU + camera recording with ground truth, as ROS2 MCAP.

Output (ROS2 CDR, readable by plain `mcap` + `mcap_ros2` and by r2live_ti's MCAP source):

| topic                        | type                          | rate   | content                          |
|------------------------------|-------------------------------|--------|----------------------------------|
| /imu                         | sensor_msgs/msg/Imu           | 200 Hz | gyro rad/s, accel m/s^2 (frame I) |
| /lidar                       | sensor_msgs/msg/PointCloud2   | 10 Hz  | x y z intensity f32, t u32 ns after the header stamp (= sweep start), ring u16 (laser line; Avia: channel 0-5); LiDAR frame L |
| /camera/image                | sensor_msgs/msg/Image         | 20 Hz  | bgr8/mono8 640x512               |
| /camera/image/compressed     | sensor_msgs/msg/CompressedImage | 20 Hz | instead of the above with compressed_images=True (JPEG q95) |
| /ground_truth                | nav_msgs/msg/Odometry         | 200 Hz | pose of I in G; twist in the body frame I (ROS child-frame convention): linear = R_GI^T v_G, angular = omega_I |
| /ground_truth/bias           | geometry_msgs/msg/TwistStamped | 200 Hz | true biases: linear = accel bias, angular = gyro bias (written just before the pose of the same stamp) |

Metadata records (each {"json": <JSON text>}, see io.mcap_writer.add_json_metadata):
- "calibration": the canonical calibration dict (common conventions): T_IL, T_IC, camera
  (pinhole/radtan, width, height, intrinsics, distortion), camera_time_offset_s, imu noise, gravity_m_s2,
  lidar (model, range_noise_m, rate_hz), topics; extra "stamp_epoch_ns".
- "faults": FaultSpec.to_dict() (windows in recording seconds, time offset, jitter, spec string).
- "simulation": scenario, world, seed, duration, sensor choices, motion profile, true initial
  biases, message counts, path length, peak angular rate (no wall-clock values: the file is
  byte-identical for identical arguments).

Time: recording time t (s) starts at 0; stamps are `STAMP_EPOCH_NS + t` in ns (a realistic
Unix-epoch-sized clock, so readers must not keep absolute stamps in float32). Sensor stamps are the
true measurement times except for the faults (time_offset, jitter). Messages are written in stamp
order (ties: imu, bias, ground truth, lidar, camera) with a bounded reorder buffer, generated in
0.1 s chunks so memory stays flat for any duration.

Random streams are independent per sensor and per message (numpy SeedSequence([seed, stream, i])),
so enabling a fault or the camera does not change the other sensors' data.

Speed: MCAP chunks are lz4 when raw images are written ("auto": noisy raw images barely
compress, zstd saved ~20 % of the file for ~2x the writing CPU), zstd otherwise. Optionally
(`writer_thread=True`) messages are encoded, compressed and written by a worker thread while the
main thread generates the next chunk (same bytes). It is off by default: Taichi kernel launches
hold the GIL, so only the GIL-free parts (compression, file I/O, JPEG) can overlap, and on the
2-core machine the thread cost ~8-10 % more CPU than it saved (benchmarks/bench_sim.py). The
summary reports wall and process-CPU time per stage.
"""
from __future__ import annotations

import contextlib
import dataclasses
import heapq
import logging
import math
import queue
import threading
import time
from pathlib import Path

import numpy as np

from .. import runtime
from ..errors import ConfigError
from ..geometry import rot_to_quat_xyzw
from ..io.messages import encode_odometry
from ..io.mcap_writer import Ros2McapWriter
from ..types import CameraFrame, ImuSample, LidarScan, PoseStamped
from .faults import JITTER_CLIP_SIGMAS, FaultSpec, parse_faults
from .imu import ImuSimulator
from .scenarios import LIDAR_MODELS, Scenario, SensorRig, get_scenario, transform
from .trajectory import Trajectory, build_trajectory

log = logging.getLogger(__name__)

STAMP_EPOCH_NS = 1_700_000_000 * 1_000_000_000
CHUNK_NS = 100_000_000
TOPICS = {"imu": "/imu", "lidar": "/lidar", "camera": "/camera/image", "ground_truth": "/ground_truth"}
COMPRESSED_CAMERA_TOPIC = "/camera/image/compressed"
BIAS_TOPIC = "/ground_truth/bias"
FRAME_IDS = {"imu": "imu", "lidar": "lidar", "camera": "camera", "world": "world"}
_PRIO = {"imu": 0, "bias": 1, "ground_truth": 2, "lidar": 3, "camera": 4}
_STREAM = {"imu": 1, "lidar": 2, "camera": 3, "jitter": 4, "exposure": 5}


def _rng(seed: int, stream: str, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM[stream], int(index)]))


class _Timings:
    """Per-stage wall-clock and process-CPU seconds (all threads of the process, so the CPU time
    of a Taichi kernel counts every worker thread; CPU time is what a loaded machine disturbs
    least). Thread-safe: the writer thread adds its own "write" samples."""

    def __init__(self):
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def stage(self, name: str, cpu_clock=time.process_time):
        w0, c0 = time.perf_counter(), cpu_clock()
        try:
            yield
        finally:
            sample = (time.perf_counter() - w0, cpu_clock() - c0)
            with self._lock:
                self.samples.setdefault(name, []).append(sample)

    def table(self) -> dict:
        """{stage: count, median_ms, p95_ms, total_s (wall), cpu_median_ms, cpu_p95_ms, cpu_total_s}."""
        out = {}
        with self._lock:
            items = [(k, np.asarray(v) * 1e3) for k, v in self.samples.items()]
        for k, a in items:
            w, c = a[:, 0], a[:, 1]
            out[k] = {"count": int(a.shape[0]), "median_ms": float(np.median(w)),
                      "p95_ms": float(np.percentile(w, 95)), "total_s": float(w.sum() * 1e-3),
                      "cpu_median_ms": float(np.median(c)), "cpu_p95_ms": float(np.percentile(c, 95)),
                      "cpu_total_s": float(c.sum() * 1e-3)}
        return out


class _Output:
    """Stamp-ordered writing through a reorder heap: push messages, flush those older than a
    horizon; entries are (stamp_ns, priority, sequence, write-callable).

    With `threaded=True` the flushed batches are written (CDR encoding, JPEG, compression, file
    I/O) by one worker thread, in the same order, while the main thread generates the next
    chunk; the file is byte-identical either way. A bounded queue keeps memory flat, and an error
    in the worker is raised in the main thread at the next flush or at `close`.
    """

    def __init__(self, writer: Ros2McapWriter, timings: _Timings, *, threaded: bool = False):
        self.writer, self.timings = writer, timings
        self.heap: list = []
        self.seq = 0
        self.counts: dict[str, int] = {}
        self._queue: queue.Queue | None = queue.Queue(maxsize=4) if threaded else None
        self._error: BaseException | None = None
        self._failed = False  # the worker skips everything after its first error
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._worker, name="r2live-sim-writer", daemon=True)
            self._thread.start()

    def push(self, stamp_ns: int, kind: str, topic: str, fn) -> None:
        heapq.heappush(self.heap, (int(stamp_ns), _PRIO[kind], self.seq, topic, fn))
        self.seq += 1

    def flush(self, before_ns: int | None = None) -> None:
        batch = []
        while self.heap and (before_ns is None or self.heap[0][0] < before_ns):
            _, _, _, topic, fn = heapq.heappop(self.heap)
            batch.append(fn)
            self.counts[topic] = self.counts.get(topic, 0) + 1
        self._raise_worker_error()
        if self._queue is None:
            self._write(batch)
        else:
            self._queue.put(batch)

    def close(self) -> None:
        """Flush everything and wait for the worker (call before writing the final metadata)."""
        self.flush(None)
        self.stop()
        self._raise_worker_error()

    def stop(self) -> None:
        """Let the worker finish what is queued and end it (idempotent; raises nothing)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def _write(self, batch: list) -> None:
        # the worker's own CPU only (process time would also count the generating main thread)
        with self.timings.stage("write", time.thread_time if self._queue is not None else time.process_time):
            for fn in batch:
                fn()

    def _worker(self) -> None:
        while True:
            batch = self._queue.get()
            if batch is None:
                return
            if not self._failed:
                try:
                    self._write(batch)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
                    self._error, self._failed = exc, True

    def _raise_worker_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err


@dataclasses.dataclass
class _Ctx:
    """Everything one simulation run needs (built by `_setup`)."""

    scenario: Scenario
    seed: int
    rig: SensorRig
    faults: FaultSpec
    traj: Trajectory
    duration_ns: int
    sensors: object  # _Sensors
    camera: bool
    compressed: bool
    motion: object  # MotionProfile actually used


# --------------------------------------------------------------------------------------------
# Sensor back end (helper D1's world, ray caster, LiDAR and camera)
# --------------------------------------------------------------------------------------------

class _Sensors:
    """Adapter over r2live_ti.sim.raycast / lidar / camera."""

    def __init__(self, world, rig: SensorRig, with_camera: bool):
        from .camera import CameraModel  # noqa: PLC0415 - ray casting needs Taichi
        from .lidar import lidar_spec  # noqa: PLC0415
        from .raycast import RayCaster  # noqa: PLC0415

        self.caster = RayCaster(world)
        self.rig = rig
        self.lidar_spec = lidar_spec(rig.lidar_model, range_noise_m=rig.lidar_range_noise_m,
                                     scan_period_s=1.0 / rig.lidar_rate_hz)
        cam = rig.camera_calibration
        self.camera_model = None if not with_camera else (
            CameraModel.from_calibration(cam) if cam is not None else CameraModel())

    def scan(self, pose_fn, t0_s: float, rng):
        from .lidar import simulate_scan  # noqa: PLC0415

        r = simulate_scan(self.caster, pose_fn, t0_s, rng, self.lidar_spec)
        return r.points_L, r.time_offset_s, r.intensity, r.ring

    def lidar_calibration(self) -> dict:
        return dict(self.lidar_spec.to_calibration(), rate_hz=self.rig.lidar_rate_hz)

    def image(self, R_GC, p_GC, rng, exposure: float) -> np.ndarray:
        return self.camera_model.render(self.caster, R_GC, p_GC, rng, exposure,
                                        encoding=self.rig.camera_encoding)

    def image_shape(self) -> tuple:
        m = self.camera_model
        return (m.height, m.width) if self.rig.camera_encoding == "mono8" else (m.height, m.width, 3)

    def camera_calibration(self) -> dict:
        return self.camera_model.to_calibration()


# --------------------------------------------------------------------------------------------
# Setup and metadata
# --------------------------------------------------------------------------------------------

def _setup(scenario, seed, duration_s, lidar, faults, camera, compressed, start_moving, rig) -> _Ctx:
    from .world import build_world  # noqa: PLC0415

    sc = get_scenario(scenario)
    if lidar not in LIDAR_MODELS:
        raise ConfigError(f"unknown lidar {lidar!r}; choose one of {', '.join(LIDAR_MODELS)}")
    if rig is None:
        rig = SensorRig(lidar_model=lidar)
    elif rig.lidar_model != lidar:
        raise ConfigError(f"rig.lidar_model is {rig.lidar_model!r} but lidar={lidar!r}; pass the same model "
                          "(SensorRig.with_lidar(model) gives a rig with that model's default mount)")
    spec = parse_faults(faults)
    if duration_s is not None and not (isinstance(duration_s, (int, float)) and duration_s > 0):
        raise ConfigError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    world = build_world(sc.world, int(seed))
    motion = dataclasses.replace(sc.motion, start_moving=bool(start_moving))
    traj = build_trajectory(world.waypoints, motion, seed=int(seed), clearance_fn=world.min_distance)
    dur = duration_s if duration_s is not None else (sc.default_duration_s or traj.duration_s)
    if dur > traj.duration_s + 1e-9:
        log.warning("%s: requested %.1f s but the path ends after %.1f s; simulating %.1f s",
                    sc.name, dur, traj.duration_s, traj.duration_s)
        dur = traj.duration_s
    if runtime.current_arch() is None:
        runtime.init("cpu")  # the simulator's ray caster needs Taichi; apps init it themselves
    sensors = _Sensors(world, rig, bool(camera))
    return _Ctx(sc, int(seed), rig, spec, traj, int(round(dur * 1e9)), sensors, bool(camera), bool(compressed),
                motion)


def _calibration(ctx: _Ctx) -> dict:
    rig = ctx.rig
    topics = {"imu": TOPICS["imu"], "lidar": TOPICS["lidar"], "ground_truth": TOPICS["ground_truth"]}
    cal = {"T_IL": transform(rig.R_IL, rig.p_IL), "imu": rig.imu.calibration(),
           "gravity_m_s2": rig.gravity_m_s2,
           "lidar": ctx.sensors.lidar_calibration(),
           "topics": topics, "stamp_epoch_ns": STAMP_EPOCH_NS}
    if ctx.camera:
        cal["T_IC"] = transform(rig.R_IC, rig.p_IC)
        cal["camera"] = dict(ctx.sensors.camera_calibration(), rate_hz=rig.camera_rate_hz)
        cal["camera_time_offset_s"] = ctx.faults.time_offset_s
        topics["camera"] = COMPRESSED_CAMERA_TOPIC if ctx.compressed else TOPICS["camera"]
    return cal


def _simulation_info(ctx: _Ctx, imu: ImuSimulator, counts: dict, stats: dict) -> dict:
    m = dataclasses.asdict(ctx.motion)
    return {"generator": "r2live_ti.sim", "scenario": ctx.scenario.name, "world": ctx.scenario.world,
            "seed": ctx.seed, "duration_s": ctx.duration_ns / 1e9, "lidar_model": ctx.rig.lidar_model,
            "camera": ctx.camera, "compressed_images": ctx.compressed,
            "start_moving": bool(ctx.motion.start_moving), "motion": m,
            "stamp_epoch_ns": STAMP_EPOCH_NS,
            "initial_gyro_bias": imu.initial_gyro_bias.tolist(),
            "initial_accel_bias": imu.initial_accel_bias.tolist(),
            "counts": dict(sorted(counts.items())), **stats}


# --------------------------------------------------------------------------------------------
# Per-chunk generation
# --------------------------------------------------------------------------------------------

class _Generator:
    def __init__(self, ctx: _Ctx, out: _Output, timings: _Timings):
        self.ctx, self.out, self.t = ctx, out, timings
        rig = ctx.rig
        self.imu = ImuSimulator(ctx.traj, rig.imu, _rng(ctx.seed, "imu"), rig.gravity_m_s2)
        self.imu_period_ns = int(round(1e9 / rig.imu.rate_hz))
        self.lidar_period_ns = int(round(1e9 / rig.lidar_rate_hz))
        self.cam_period_ns = int(round(1e9 / rig.camera_rate_hz))
        self.lidar_phase_ns = int(round(rig.lidar_phase_s * 1e9))
        self.cam_phase_ns = int(round(rig.camera_phase_s * 1e9))
        self.jitter = {k: _rng(ctx.seed, "jitter", i) for i, k in enumerate(("imu", "lidar", "camera"))}
        self.lidar_pose = ctx.traj.sensor_pose_fn(rig.R_IL, rig.p_IL)
        self.exposure_phase = _rng(ctx.seed, "exposure").uniform(0, 2 * math.pi, 2)
        self.peak_rate = 0.0
        self.path_m = 0.0
        self._last_p = None

    def _jitter_ns(self, kind: str, n: int) -> np.ndarray:
        s = self.ctx.faults.jitter_s
        if s <= 0:
            return np.zeros(n, np.int64)
        j = np.clip(self.jitter[kind].normal(0.0, s, n), -JITTER_CLIP_SIGMAS * s, JITTER_CLIP_SIGMAS * s)
        return np.rint(j * 1e9).astype(np.int64)

    @staticmethod
    def _grid(c0: int, c1: int, phase: int, period: int) -> np.ndarray:
        """Indices j with c0 <= phase + j period < c1."""
        j0 = max(0, -(-(c0 - phase) // period))
        j1 = -(-(c1 - phase) // period)
        return np.arange(j0, max(j0, j1), dtype=np.int64)

    def chunk(self, c0: int, c1: int) -> None:
        with self.t.stage("imu+truth"):
            self._imu_and_truth(c0, c1)
        self._lidar(c0, c1)
        if self.ctx.camera:
            self._camera(c0, c1)

    # -- IMU and ground truth ----------------------------------------------------------------
    def _imu_and_truth(self, c0: int, c1: int) -> None:
        idx = self._grid(c0, c1, 0, self.imu_period_ns)
        if idx.size == 0:
            return
        t_ns = idx * self.imu_period_ns
        t_s = t_ns / 1e9  # correctly rounded: 700_000_000 / 1e9 == 0.7 (fault windows)
        batch = self.imu.generate(t_s)
        st = self.ctx.traj.evaluate(t_s)
        q = rot_to_quat_xyzw(st.R_GI)
        v_body = np.einsum("mji,mj->mi", st.R_GI, st.v_G)
        self.peak_rate = max(self.peak_rate, float(np.linalg.norm(st.omega_I, axis=1).max()))
        p_all = st.p_GI if self._last_p is None else np.vstack([self._last_p, st.p_GI])
        self.path_m += float(np.linalg.norm(np.diff(p_all, axis=0), axis=1).sum())
        self._last_p = st.p_GI[-1:]
        jit = self._jitter_ns("imu", idx.size)
        faults = self.ctx.faults
        for k in range(idx.size):
            stamp = STAMP_EPOCH_NS + int(t_ns[k])
            if not faults.imu_dropped(float(t_s[k])):
                rec = ImuSample(stamp + int(jit[k]), batch.gyro_rad_s[k], batch.accel_m_s2[k], TOPICS["imu"])
                self._push_record(rec.stamp_ns, "imu", TOPICS["imu"], rec, FRAME_IDS["imu"])
            pose = PoseStamped(stamp, st.p_GI[k], q[k], st.v_G[k], batch.gyro_bias[k], batch.accel_bias[k],
                               TOPICS["ground_truth"])
            self._push_truth(pose, v_body[k], st.omega_I[k])

    def _push_record(self, stamp, kind, topic, rec, frame_id) -> None:
        w = self.out.writer
        self.out.push(stamp, kind, topic, lambda: w.write(topic, rec, frame_id))

    def _push_truth(self, pose: PoseStamped, v_body, omega) -> None:
        w = self.out.writer
        bias = {"header": {"stamp": {"sec": pose.stamp_ns // 1_000_000_000,
                                     "nanosec": pose.stamp_ns % 1_000_000_000},
                           "frame_id": FRAME_IDS["imu"]},
                "twist": {"linear": dict(zip("xyz", map(float, pose.accel_bias))),
                          "angular": dict(zip("xyz", map(float, pose.gyro_bias)))}}
        self.out.push(pose.stamp_ns, "bias", BIAS_TOPIC,
                      lambda: w.write_raw(BIAS_TOPIC, "geometry_msgs/msg/TwistStamped", bias, pose.stamp_ns))

        def write_odom():
            msg = encode_odometry(pose, FRAME_IDS["world"], FRAME_IDS["imu"])
            msg["twist"]["twist"]["linear"] = dict(zip("xyz", map(float, v_body)))
            msg["twist"]["twist"]["angular"] = dict(zip("xyz", map(float, omega)))
            w.write_raw(TOPICS["ground_truth"], "nav_msgs/msg/Odometry", msg, pose.stamp_ns)

        self.out.push(pose.stamp_ns, "ground_truth", TOPICS["ground_truth"], write_odom)

    # -- LiDAR ------------------------------------------------------------------------------
    def _lidar(self, c0: int, c1: int) -> None:
        for j in self._grid(c0, c1, self.lidar_phase_ns, self.lidar_period_ns):
            t0_ns = self.lidar_phase_ns + int(j) * self.lidar_period_ns
            if t0_ns + self.lidar_period_ns > self.ctx.duration_ns:
                continue  # the sweep would end after the recording
            t_start, t_end = t0_ns / 1e9, (t0_ns + self.lidar_period_ns) / 1e9
            jit = int(self._jitter_ns("lidar", 1)[0])
            if self.ctx.faults.lidar_blocked(t_start, t_end):
                continue
            with self.t.stage("lidar"):
                pts, toff, inten, ring = self.ctx.sensors.scan(self.lidar_pose, t_start,
                                                               _rng(self.ctx.seed, "lidar", j))
            scan = LidarScan(STAMP_EPOCH_NS + t0_ns + jit, pts, toff, inten, ring, TOPICS["lidar"])
            self._push_record(scan.stamp_ns, "lidar", TOPICS["lidar"], scan, FRAME_IDS["lidar"])

    # -- camera -----------------------------------------------------------------------------
    def _camera(self, c0: int, c1: int) -> None:
        ctx, rig = self.ctx, self.ctx.rig
        topic = COMPRESSED_CAMERA_TOPIC if ctx.compressed else TOPICS["camera"]
        offset_ns = int(round(ctx.faults.time_offset_s * 1e9))
        for j in self._grid(c0, c1, self.cam_phase_ns, self.cam_period_ns):
            t_ns = self.cam_phase_ns + int(j) * self.cam_period_ns
            if t_ns >= ctx.duration_ns:
                continue
            t_s = t_ns / 1e9
            jit = int(self._jitter_ns("camera", 1)[0])
            rng = _rng(ctx.seed, "camera", j)
            with self.t.stage("camera"):
                if ctx.faults.camera_blocked(t_s):
                    img = self._black(rng)
                else:
                    R_GI, p_GI = ctx.traj.pose([t_s])
                    R_GC, p_GC = R_GI[0] @ rig.R_IC, p_GI[0] + R_GI[0] @ rig.p_IC
                    img = ctx.sensors.image(R_GC, p_GC, rng, self._exposure(t_s, rng))
            enc = "mono8" if img.ndim == 2 else "bgr8"
            frame = CameraFrame(STAMP_EPOCH_NS + t_ns + offset_ns + jit, img, enc, topic)
            self._push_record(frame.stamp_ns, "camera", topic, frame, FRAME_IDS["camera"])

    def _exposure(self, t_s: float, rng) -> float:
        """Slow auto-exposure drift (+-12 %) and a small per-frame flicker (1 %)."""
        a, b = self.exposure_phase
        return float(1.0 + 0.08 * math.sin(2 * math.pi * t_s / 9.0 + a)
                     + 0.04 * math.sin(2 * math.pi * t_s / 3.7 + b) + 0.01 * rng.standard_normal())

    def _black(self, rng) -> np.ndarray:
        """A covered lens: read noise around 2 DN."""
        shape = self.ctx.sensors.image_shape()
        return np.clip(np.rint(rng.normal(2.0, 1.0, shape)), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------

def simulate(scenario: "str | Scenario", out_path, *, seed: int = 0, duration_s: float | None = None,
             lidar: str = "avia", faults: "str | FaultSpec" = "", camera: bool = True,
             compressed_images: bool = False, start_moving: bool = False,
             rig: SensorRig | None = None, compression: str | None = "auto",
             writer_thread: bool = False) -> dict:
    """Simulate `scenario` (a name in SCENARIOS or a Scenario) into the MCAP file `out_path`.

    duration_s: seconds of recording (default: the scenario's, e.g. 20 s for demo; else the
    whole path). lidar: "avia" | "velodyne32" | "ouster64". faults: spec string (faults.py).
    compression: MCAP chunk codec "zstd" | "lz4" | None, or "auto": lz4 when raw images are
    written (sensor noise makes them nearly incompressible: zstd saves ~20 % of the file for
    ~2x the writing CPU), zstd otherwise. writer_thread: encode, compress and write in a worker
    thread overlapping the generation (same bytes either way; see the module docstring).
    Same arguments -> byte-identical file. Returns a summary dict (counts, duration, path length,
    peak angular rate, file size, wall time, real-time factor, per-stage wall and CPU timings).
    """
    wall0, cpu0 = time.perf_counter(), time.process_time()
    ctx = _setup(scenario, seed, duration_s, lidar, faults, camera, compressed_images, start_moving, rig)
    codec = _codec(compression, ctx)
    timings = _Timings()
    out_path = Path(out_path)
    with Ros2McapWriter(out_path, compression=codec,
                        image_format="jpeg" if compressed_images else None) as writer:
        writer.add_json_metadata("calibration", _calibration(ctx))
        writer.add_json_metadata("faults", ctx.faults.to_dict())
        out = _Output(writer, timings, threaded=writer_thread)
        try:
            gen = _generate(ctx, out, timings)
        finally:
            out.stop()
        stats = {"path_length_m": round(gen.path_m, 6), "peak_rate_deg_s": round(math.degrees(gen.peak_rate), 6)}
        writer.add_json_metadata("simulation", _simulation_info(ctx, gen.imu, out.counts, stats))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    summary = _summary(ctx, gen, out, timings, out_path, wall, cpu, writer.compression)
    log.info("simulated %s: %.1f s in %.1f s wall (%.2fx real time, %.2f s CPU), %d messages, %.1f MB",
             ctx.scenario.name, summary["duration_s"], wall, summary["realtime_factor"], cpu, summary["messages"],
             summary["file_mb"])
    return summary


def _codec(compression, ctx: _Ctx) -> str | None:
    if compression != "auto":
        return compression
    return "lz4" if ctx.camera and not ctx.compressed else "zstd"


def _generate(ctx: _Ctx, out: _Output, timings: _Timings) -> _Generator:
    """Generate the recording chunk by chunk, flushing what can no longer be overtaken."""
    min_shift_ns = min(0, int(round(ctx.faults.time_offset_s * 1e9))) - int(
        math.ceil(JITTER_CLIP_SIGMAS * ctx.faults.jitter_s * 1e9)) - 1
    gen = _Generator(ctx, out, timings)
    for c0 in range(0, ctx.duration_ns, CHUNK_NS):
        c1 = min(c0 + CHUNK_NS, ctx.duration_ns)
        gen.chunk(c0, c1)
        out.flush(STAMP_EPOCH_NS + c1 + min_shift_ns)
    out.close()
    return gen


def _summary(ctx: _Ctx, gen: _Generator, out: _Output, timings: _Timings, out_path: Path, wall: float,
             cpu: float, codec) -> dict:
    dur = ctx.duration_ns / 1e9
    counts = dict(sorted(out.counts.items()))
    return {"path": str(out_path), "scenario": ctx.scenario.name, "seed": ctx.seed, "lidar": ctx.rig.lidar_model,
            "duration_s": dur, "path_length_m": gen.path_m, "peak_rate_deg_s": math.degrees(gen.peak_rate),
            "messages": int(sum(counts.values())),
            "imu_messages": counts.get(TOPICS["imu"], 0), "lidar_messages": counts.get(TOPICS["lidar"], 0),
            "camera_messages": counts.get(TOPICS["camera"], 0) + counts.get(COMPRESSED_CAMERA_TOPIC, 0),
            "ground_truth_messages": counts.get(TOPICS["ground_truth"], 0),
            "file_mb": out_path.stat().st_size / 1e6, "compression": codec or "none",
            "wall_s": wall, "cpu_s": cpu, "realtime_factor": dur / wall if wall > 0 else 0.0,
            "faults": ctx.faults.to_spec(), "counts": counts, "timings": timings.table(),
            "calibration": _calibration(ctx)}


__all__ = ["simulate", "TOPICS", "BIAS_TOPIC", "COMPRESSED_CAMERA_TOPIC", "STAMP_EPOCH_NS", "FRAME_IDS"]
