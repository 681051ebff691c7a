"""ROS message objects -> our records (decoders) and records -> ROS2 message dicts (encoders).

Decoders read attributes only, so any attribute-access message works: rosbags-deserialised
dataclasses (ROS1 or ROS2), mcap_ros2 dynamic messages, mcap_ros1 (genpy-style) messages, or
`types.SimpleNamespace` objects in tests. Stamps may be spelled (sec, nanosec) (ROS2, rosbags) or
(secs, nsecs) (ROS1 genpy).

Decoded types (normalised ROS2 names):

| type                                     | record      | notes                                   |
|------------------------------------------|-------------|-----------------------------------------|
| sensor_msgs/msg/Imu                      | ImuSample   | g units detected, scaled to m/s^2        |
| sensor_msgs/msg/PointCloud2              | LidarScan   | see `pointcloud.py`                      |
| livox_ros_driver(2)/msg/CustomMsg        | LidarScan   | time = timebase + offset_time            |
| sensor_msgs/msg/Image, CompressedImage   | CameraFrame | mono8 / bgr8 / rgb8 out                  |
| geometry_msgs/msg/PoseStamped            | PoseStamped |                                          |
| geometry_msgs/msg/PoseWithCovarianceStamped | PoseStamped |                                       |
| geometry_msgs/msg/TransformStamped       | PoseStamped | transform = pose of child in parent      |
| nav_msgs/msg/Odometry                    | PoseStamped | twist (child frame) rotated into G       |
| geometry_msgs/msg/TwistStamped on `<gt>/bias` | (absorbed) | true biases, attached to the `<gt>` pose of the same stamp |

Ground-truth biases (simulator): the pose is written as nav_msgs/msg/Odometry on the truth topic
`<gt>` and the true IMU biases as geometry_msgs/msg/TwistStamped on `<gt>/bias` with the same
stamp, `twist.linear` = accelerometer bias (m/s^2), `twist.angular` = gyro bias (rad/s); the bias
message is written first. Decoding a bias message stores it in the `DecodeContext` and returns None;
the next `<gt>` pose with the same stamp gets `gyro_bias`/`accel_bias` attached. `decode_bias`
returns the bias as a `BiasSample`, and `merge_biases` attaches biases to poses after the fact.

Accelerometer units (io.accel_in_g = "auto"): per IMU topic, the first sample with a non-zero
accelerometer decides: |a| < `G_UNITS_THRESHOLD` (3.0) means g units (a resting IMU reads |a| ~ 1 g
vs 9.81 m/s^2); the topic is then scaled by `ctx.gravity_m_s2` and the report warns "accelerometer
reports g units". The median of the first `ACCEL_PROBE_SAMPLES` samples is checked against the
decision and a disagreement is warned about (set io.accel_in_g explicitly then).
"""
from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from ..config import IoConfig
from ..errors import DecodeError
from ..types import CameraFrame, ImuSample, LidarScan, PoseStamped, Record
from .pointcloud import DEFAULT_SWEEP_S, decode_pointcloud2, finish_scan
from .sources.base import DamageReport

log = logging.getLogger(__name__)

IMU_TYPE = "sensor_msgs/msg/Imu"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
LIVOX_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
POSE_COV_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM_TYPE = "geometry_msgs/msg/TransformStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
BIAS_TYPE = "geometry_msgs/msg/TwistStamped"
BIAS_TOPIC_SUFFIX = "/bias"

ROLE_BY_TYPE: dict[str, str] = {
    IMU_TYPE: "imu",
    POINTCLOUD2_TYPE: "lidar",
    LIVOX_TYPES[0]: "lidar",
    LIVOX_TYPES[1]: "lidar",
    IMAGE_TYPE: "camera",
    COMPRESSED_IMAGE_TYPE: "camera",
    POSE_TYPE: "ground_truth",
    POSE_COV_TYPE: "ground_truth",
    TRANSFORM_TYPE: "ground_truth",
    ODOMETRY_TYPE: "ground_truth",
}

G_UNITS_THRESHOLD = 3.0  # |a| below this (g or m/s^2) at the first sample = g units
ACCEL_PROBE_SAMPLES = 200
_MAX_PENDING_BIAS = 64


def normalize_type(msgtype: str) -> str:
    """"sensor_msgs/Imu" (ROS1) or "sensor_msgs::msg::Imu" -> "sensor_msgs/msg/Imu"."""
    name = str(msgtype).strip().replace("::", "/").strip("/")
    parts = [p for p in name.split("/") if p]
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


def role_of(msgtype: str) -> str | None:
    """The role ("imu", "lidar", "camera", "ground_truth") of a message type, None if ignored."""
    return ROLE_BY_TYPE.get(normalize_type(msgtype))


def bias_topic_for(ground_truth_topic: str) -> str:
    """The topic carrying the true biases of a ground-truth topic ("/ground_truth/bias")."""
    return ground_truth_topic.rstrip("/") + BIAS_TOPIC_SUFFIX


def is_bias_topic(topic: str, msgtype: str) -> bool:
    return normalize_type(msgtype) == BIAS_TYPE and topic.endswith(BIAS_TOPIC_SUFFIX)


@dataclass(frozen=True, eq=False)
class BiasSample:
    """True IMU biases at one instant (simulator ground truth). rad/s and m/s^2."""

    stamp_ns: int
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    topic: str = ""


@dataclass
class DecodeContext:
    """Per-source decoding state and configuration (one per open source).

    `accel_scale`: when set by the caller before decoding, every IMU topic's accelerometer is
    multiplied by it (overrides detection); otherwise it is set to the first topic's detected
    scale (9.81 for g units, 1.0 for m/s^2). Per-topic decisions are in `accel_scales`.
    `gravity_m_s2` (m/s^2 per g) and `lidar_sweep_s` (s, for azimuth time synthesis) can be set
    from ImuConfig / the sensor's rate.
    """

    io_config: IoConfig = field(default_factory=IoConfig)
    report: DamageReport = field(default_factory=DamageReport)
    accel_scale: float | None = None
    gravity_m_s2: float = 9.81
    lidar_sweep_s: float = DEFAULT_SWEEP_S
    accel_scales: dict = field(default_factory=dict)  # topic -> scale applied
    cloud_layouts: dict = field(default_factory=dict)  # (topic, fields, step, endian) -> CloudLayout
    time_rules: dict = field(default_factory=dict)  # topic -> pointcloud.TimeRule in use
    _accel_preset: float | None = field(default=None, repr=False)
    _accel_probe: dict = field(default_factory=dict, repr=False)  # topic -> list of |a| (raw units)
    _pending_bias: dict = field(default_factory=dict, repr=False)  # gt topic -> {stamp_ns: BiasSample}

    def __post_init__(self):
        self._accel_preset = self.accel_scale
        sweep = getattr(self.io_config, "lidar_sweep_s", None)
        if sweep and self.lidar_sweep_s == DEFAULT_SWEEP_S:
            self.lidar_sweep_s = float(sweep)

    @classmethod
    def from_config(cls, cfg, report: DamageReport | None = None) -> "DecodeContext":
        """Context from a full `config.Config` (io section, gravity from the imu section)."""
        return cls(io_config=cfg.io, report=report if report is not None else DamageReport(),
                   gravity_m_s2=float(cfg.imu.gravity_m_s2))


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------

def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (sec, nanosec), ROS1 time (secs, nsecs) or int ns -> int ns."""
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = getattr(stamp, "secs", None)
    nsec = getattr(stamp, "nanosec", None)
    if nsec is None:
        nsec = getattr(stamp, "nsecs", None)
    if sec is None or nsec is None:
        to_nsec = getattr(stamp, "to_nsec", None)
        if callable(to_nsec):
            return int(to_nsec())
        raise DecodeError(f"stamp {stamp!r} has neither (sec, nanosec) nor (secs, nsecs)")
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamp_ns(msg) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        raise DecodeError("message has no header")
    return stamp_to_ns(header.stamp)


def ns_to_stamp(stamp_ns: int) -> dict:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def _vec3(v) -> np.ndarray:
    return np.array([float(v.x), float(v.y), float(v.z)], np.float64)


def _quat_xyzw(q) -> np.ndarray:
    return np.array([float(q.x), float(q.y), float(q.z), float(q.w)], np.float64)


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix (Hamilton convention)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _bytes_of(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, np.uint8)
    return np.asarray(data, np.uint8).reshape(-1)


# --------------------------------------------------------------------------------------------
# decode_message
# --------------------------------------------------------------------------------------------

def decode_message(msgtype: str, msg, topic: str, *, ctx: DecodeContext) -> Record | None:
    """Decode one message object into a record; None for ignored types (and absorbed bias
    messages). Raises DecodeError (naming the topic and type) when the message is damaged."""
    name = normalize_type(msgtype)
    fn = _DECODERS.get(name)
    if fn is None:
        if name == BIAS_TYPE and topic.endswith(BIAS_TOPIC_SUFFIX):
            fn = _absorb_bias
        else:
            return None
    try:
        return fn(msg, topic, ctx)
    except DecodeError as exc:
        raise DecodeError(f"{topic} ({name}): {exc}") from exc
    except _MALFORMED as exc:
        raise DecodeError(f"{topic} ({name}): malformed message ({type(exc).__name__}: {exc})") from exc


def _malformed_errors() -> tuple:
    errs = [AttributeError, TypeError, ValueError, KeyError, IndexError, OverflowError, struct.error]
    try:
        import cv2  # noqa: PLC0415

        errs.append(cv2.error)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass
    return tuple(errs)


_MALFORMED = _malformed_errors()


# No MEMS IMU in use measures beyond these (BMI088: 34.9 rad/s, 24 g); larger values are damage.
MAX_PLAUSIBLE_GYRO_RAD_S = 100.0
MAX_PLAUSIBLE_ACCEL_M_S2 = 2000.0


def _decode_imu(msg, topic: str, ctx: DecodeContext) -> ImuSample:
    stamp = header_stamp_ns(msg)
    gyro, accel = _vec3(msg.angular_velocity), _vec3(msg.linear_acceleration)
    if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
        raise DecodeError(f"non-finite IMU values gyro={gyro} accel={accel}")
    if np.abs(gyro).max() > MAX_PLAUSIBLE_GYRO_RAD_S or np.abs(accel).max() > MAX_PLAUSIBLE_ACCEL_M_S2:
        raise DecodeError(f"implausible IMU values gyro={gyro} rad/s accel={accel} (damaged message?)")
    scale = _accel_scale(ctx, topic, float(np.linalg.norm(accel)))
    return ImuSample(stamp_ns=stamp, gyro_rad_s=gyro, accel_m_s2=accel * scale, topic=topic)


def _accel_scale(ctx: DecodeContext, topic: str, mag: float) -> float:
    """Scale from the accelerometer's unit to m/s^2 for this topic (module docstring)."""
    g = float(ctx.gravity_m_s2)
    mode = ctx.io_config.accel_in_g
    if mode == "g":
        return g
    if mode == "m_s2":
        return 1.0
    if ctx._accel_preset is not None:
        return float(ctx._accel_preset)
    scale = ctx.accel_scales.get(topic)
    if scale is None:
        if mag < 1e-6:  # a zero vector scales to zero either way; decide on a later sample
            return 1.0
        scale = g if mag < G_UNITS_THRESHOLD else 1.0
        ctx.accel_scales[topic] = scale
        if ctx.accel_scale is None:
            ctx.accel_scale = scale
        ctx._accel_probe[topic] = []
        if scale != 1.0:
            ctx.report.warn(f"{topic}: accelerometer reports g units (|a| = {mag:.3f} at the first sample); "
                            f"scaling by {g:g} m/s^2 per g (set io.accel_in_g to 'g' or 'm_s2' to force)")
    probe = ctx._accel_probe.get(topic)
    if probe is not None:
        probe.append(mag)
        if len(probe) >= ACCEL_PROBE_SAMPLES:
            _check_accel_probe(ctx, topic, scale, probe)
            del ctx._accel_probe[topic]
    return scale


def _check_accel_probe(ctx: DecodeContext, topic: str, scale: float, probe: list) -> None:
    med = float(np.median(probe))
    says_g = med < G_UNITS_THRESHOLD
    if says_g != (scale != 1.0):
        ctx.report.warn(f"{topic}: accelerometer unit detection may be wrong: the first sample suggested "
                        f"{'g' if scale != 1.0 else 'm/s^2'} but the median |a| of the first {len(probe)} "
                        f"samples is {med:.3f}; set io.accel_in_g explicitly")


def _decode_cloud(msg, topic: str, ctx: DecodeContext) -> LidarScan:
    return decode_pointcloud2(msg, topic, header_stamp_ns(msg), io_config=ctx.io_config, report=ctx.report,
                              layouts=ctx.cloud_layouts, time_rules=ctx.time_rules, sweep_s=ctx.lidar_sweep_s)


_LIVOX_POINT_DTYPE = np.dtype([("offset_time", np.uint32), ("x", np.float32), ("y", np.float32),
                               ("z", np.float32), ("reflectivity", np.uint8), ("tag", np.uint8),
                               ("line", np.uint8)])


def livox_points_array(points) -> np.ndarray:
    """Livox CustomPoint objects (or a structured array) -> structured array of _LIVOX_POINT_DTYPE."""
    if isinstance(points, np.ndarray) and points.dtype.names:
        return points.astype(_LIVOX_POINT_DTYPE)
    names = _LIVOX_POINT_DTYPE.names
    rows = [tuple(getattr(p, n) for n in names) for p in points]
    return np.array(rows, dtype=_LIVOX_POINT_DTYPE) if rows else np.zeros(0, _LIVOX_POINT_DTYPE)


def parse_livox_custom_msg(raw, encoding: str = "cdr") -> SimpleNamespace:
    """Vectorised parse of a serialised Livox CustomMsg (either driver) straight from its bytes.

    `encoding` is "cdr" (ROS2 / MCAP, 4-byte encapsulation header, XCDR1 alignment, either byte
    order) or "ros1" (ROS1 bag / ROS1 MCAP). Returns an attribute object that `decode_message`
    accepts (`points` is a structured array), ~100x faster than building one Python object per
    point as generic deserialisers do. Raises DecodeError on a truncated or inconsistent buffer.
    """
    buf = bytes(raw) if not isinstance(raw, (bytes, bytearray)) else raw
    try:
        if encoding == "cdr":
            return _parse_livox_cdr(buf)
        if encoding == "ros1":
            return _parse_livox_ros1(buf)
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise DecodeError(f"serialised Livox CustomMsg of {len(buf)} bytes is malformed ({exc})") from exc
    raise ValueError(f"encoding must be 'cdr' or 'ros1', got {encoding!r}")


def _livox_tail(buf: bytes, pos: int, order: str, align, stride: int, stamp, frame_id: str) -> SimpleNamespace:
    pos = align(pos, 8)
    timebase, = struct.unpack_from(order + "Q", buf, pos)
    pos = align(pos + 8, 4)
    point_num, lidar_id = struct.unpack_from(order + "IB", buf, pos)
    rsvd = list(buf[pos + 5: pos + 8])
    pos = align(pos + 8, 4)
    n, = struct.unpack_from(order + "I", buf, pos)
    pos += 4
    need = pos + (stride * (n - 1) + 19 if n else 0)
    if need > len(buf):
        raise DecodeError(f"CustomMsg declares {n} points ({need} bytes) but the buffer has {len(buf)} bytes")
    dt = np.dtype({"names": list(_LIVOX_POINT_DTYPE.names),
                   "formats": [order + "u4", order + "f4", order + "f4", order + "f4", "u1", "u1", "u1"],
                   "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 19})
    pts = np.ndarray(shape=(n,), dtype=dt, buffer=buf, offset=pos, strides=(stride,)) if n else np.zeros(0, dt)
    header = SimpleNamespace(stamp=stamp, frame_id=frame_id)
    return SimpleNamespace(header=header, timebase=timebase, point_num=point_num, lidar_id=lidar_id, rsvd=rsvd,
                           points=pts.astype(_LIVOX_POINT_DTYPE))


def _parse_livox_cdr(buf: bytes) -> SimpleNamespace:
    if len(buf) < 4 or buf[1] not in (0, 1):
        raise DecodeError("not a CDR buffer (bad encapsulation header)")
    order = "<" if buf[1] == 1 else ">"

    def align(pos: int, n: int) -> int:  # alignment counts from the end of the 4-byte header
        return 4 + (-(-(pos - 4) // n)) * n

    sec, nanosec, slen = struct.unpack_from(order + "iII", buf, 4)
    frame_id = buf[16:16 + max(slen - 1, 0)].decode("utf-8")
    return _livox_tail(buf, 16 + slen, order, align, 20, SimpleNamespace(sec=sec, nanosec=nanosec), frame_id)


def _parse_livox_ros1(buf: bytes) -> SimpleNamespace:
    _seq, secs, nsecs, slen = struct.unpack_from("<IIII", buf, 0)
    frame_id = buf[16:16 + slen].decode("utf-8")
    return _livox_tail(buf, 16 + slen, "<", lambda pos, n: pos, 19, SimpleNamespace(sec=secs, nanosec=nsecs), frame_id)


def _decode_livox(msg, topic: str, ctx: DecodeContext) -> LidarScan:
    """livox_ros_driver(2)/CustomMsg: point time = timebase + offset_time (ns), relative to the
    header stamp. A timebase more than 1 s from the header stamp is not trusted (warned) and the
    offsets are taken relative to the header stamp."""
    stamp = header_stamp_ns(msg)
    points = msg.points
    n_decl, n = int(msg.point_num), len(points)
    if n_decl != n:
        raise DecodeError(f"CustomMsg point_num {n_decl} but {n} points present")
    if n * _LIVOX_POINT_DTYPE.itemsize > ctx.io_config.max_message_bytes:
        raise DecodeError(f"CustomMsg with {n} points exceeds io.max_message_bytes")
    arr = livox_points_array(points)
    base_rel_ns = int(msg.timebase) - stamp
    if abs(base_rel_ns) > 1_000_000_000:
        ctx.report.warn(f"{topic}: CustomMsg timebase differs from the header stamp by {base_rel_ns * 1e-9:.3f} s; "
                        "point times taken relative to the header stamp")
        ctx.report.repair("livox_timebase_ignored")
        base_rel_ns = 0
    offsets = (arr["offset_time"].astype(np.int64) + base_rel_ns).astype(np.float64) * 1e-9
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
    return finish_scan(xyz, offsets, stamp, intensity=arr["reflectivity"], ring=arr["line"], topic=topic,
                       io_config=ctx.io_config, report=ctx.report)


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------

# encoding -> (channels, bytes per channel, output encoding, demosaic code name or None)
_IMAGE_ENCODINGS = {
    "mono8": (1, 1, "mono8", None), "8uc1": (1, 1, "mono8", None),
    "mono16": (1, 2, "mono8", None), "16uc1": (1, 2, "mono8", None),
    "rgb8": (3, 1, "rgb8", None), "bgr8": (3, 1, "bgr8", None), "8uc3": (3, 1, "bgr8", None),
    "rgba8": (4, 1, "rgb8", None), "bgra8": (4, 1, "bgr8", None), "8uc4": (4, 1, "bgr8", None),
    "rgb16": (3, 2, "rgb8", None), "bgr16": (3, 2, "bgr8", None),
    "rgba16": (4, 2, "rgb8", None), "bgra16": (4, 2, "bgr8", None),
}
for _pat in ("rggb", "bggr", "gbrg", "grbg"):
    _IMAGE_ENCODINGS[f"bayer_{_pat}8"] = (1, 1, "bgr8", f"COLOR_Bayer{_pat.upper()}2BGR")
    _IMAGE_ENCODINGS[f"bayer_{_pat}16"] = (1, 2, "bgr8", f"COLOR_Bayer{_pat.upper()}2BGR")


def scale16_to_8(img16: np.ndarray) -> np.ndarray:
    """16-bit -> 8-bit by round(v * 255 / 65535) (full-range scaling, 65535 -> 255)."""
    v = img16.astype(np.uint32)
    return ((v * 255 + 32767) // 65535).astype(np.uint8)


def _decode_image(msg, topic: str, ctx: DecodeContext) -> CameraFrame:
    stamp = header_stamp_ns(msg)
    enc = str(msg.encoding).strip()
    spec = _IMAGE_ENCODINGS.get(enc.lower())
    if spec is None:
        raise DecodeError(f"unsupported image encoding {enc!r} (supported: {', '.join(sorted(_IMAGE_ENCODINGS))})")
    ch, bpc, out_enc, bayer = spec
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * ch * bpc
    if h <= 0 or w <= 0:
        raise DecodeError(f"image size {w}x{h} is empty")
    if step < row_bytes:
        raise DecodeError(f"image step {step} is smaller than width*channels*bytes {row_bytes}")
    declared = h * step
    if declared > ctx.io_config.max_message_bytes:
        raise DecodeError(f"image declares {declared} bytes, more than io.max_message_bytes")
    buf = _bytes_of(msg.data)
    if buf.size < declared:
        raise DecodeError(f"image declares {declared} bytes (height {h} x step {step}) but its data has "
                          f"only {buf.size} bytes (truncated message)")
    rows = buf[:declared].reshape(h, step)[:, :row_bytes]
    if bpc == 2:
        order = ">" if int(getattr(msg, "is_bigendian", 0)) else "<"
        img = scale16_to_8(np.ascontiguousarray(rows).view(order + "u2").reshape(h, w, ch))
    else:
        img = np.ascontiguousarray(rows).reshape(h, w, ch)
    return CameraFrame(stamp_ns=stamp, image=_to_record_layout(img, out_enc, bayer), encoding=out_enc, topic=topic)


def _to_record_layout(img: np.ndarray, out_enc: str, bayer: str | None) -> np.ndarray:
    if bayer is not None:
        import cv2  # noqa: PLC0415

        return cv2.cvtColor(np.ascontiguousarray(img[:, :, 0]), getattr(cv2, bayer))
    if img.shape[2] == 1:
        return img[:, :, 0]
    return np.ascontiguousarray(img[:, :, :3])


def _decode_compressed(msg, topic: str, ctx: DecodeContext) -> CameraFrame:
    """CompressedImage (jpeg/png via cv2.imdecode). Colour comes out bgr8, or rgb8 when the
    format string says the source encoding was rgb8 ("rgb8; jpeg compressed bgr8")."""
    import cv2  # noqa: PLC0415

    stamp = header_stamp_ns(msg)
    fmt = str(getattr(msg, "format", "")).strip().lower()
    if "compresseddepth" in fmt:
        raise DecodeError(f"compressedDepth images ({fmt!r}) are not supported")
    buf = _bytes_of(msg.data)
    if buf.size == 0:
        raise DecodeError("CompressedImage has no data")
    if buf.size > ctx.io_config.max_message_bytes:
        raise DecodeError(f"CompressedImage of {buf.size} bytes exceeds io.max_message_bytes")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DecodeError(f"CompressedImage ({fmt or 'no format'}, {buf.size} bytes) is not a decodable jpeg/png")
    if img.dtype == np.uint16:
        img = scale16_to_8(img)
    elif img.dtype != np.uint8:
        raise DecodeError(f"CompressedImage decoded to unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return CameraFrame(stamp_ns=stamp, image=img, encoding="mono8", topic=topic)
    if img.shape[2] <= 2:  # grey (+ alpha)
        return CameraFrame(stamp_ns=stamp, image=np.ascontiguousarray(img[:, :, 0]), encoding="mono8", topic=topic)
    img = np.ascontiguousarray(img[:, :, :3])
    if fmt.startswith("rgb"):
        return CameraFrame(stamp_ns=stamp, image=img[:, :, ::-1].copy(), encoding="rgb8", topic=topic)
    return CameraFrame(stamp_ns=stamp, image=img, encoding="bgr8", topic=topic)


# --------------------------------------------------------------------------------------------
# Poses and ground truth
# --------------------------------------------------------------------------------------------

def _pose_record(msg, topic: str, ctx: DecodeContext, p, q, v_G=None) -> PoseStamped:
    stamp = header_stamp_ns(msg)
    p, q = _vec3(p), _quat_xyzw(q)
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise DecodeError(f"non-finite pose p={p} q={q}")
    bias = ctx._pending_bias.get(topic, {}).pop(stamp, None)
    return PoseStamped(stamp_ns=stamp, p_GI=p, quat_GI_xyzw=q, v_GI=v_G, topic=topic,
                       gyro_bias=None if bias is None else bias.gyro_bias,
                       accel_bias=None if bias is None else bias.accel_bias)


def _decode_pose(msg, topic, ctx):
    return _pose_record(msg, topic, ctx, msg.pose.position, msg.pose.orientation)


def _decode_pose_cov(msg, topic, ctx):
    return _pose_record(msg, topic, ctx, msg.pose.pose.position, msg.pose.pose.orientation)


def _decode_transform(msg, topic, ctx):
    return _pose_record(msg, topic, ctx, msg.transform.translation, msg.transform.rotation)


def _decode_odometry(msg, topic, ctx):
    """nav_msgs/Odometry: twist is in the child (body) frame -> v_G = R_GI v_child."""
    q = _quat_xyzw(msg.pose.pose.orientation)
    v_child = _vec3(msg.twist.twist.linear)
    if not np.isfinite(v_child).all():
        raise DecodeError(f"non-finite twist {v_child}")
    v_G = quat_xyzw_to_R(q) @ v_child if np.linalg.norm(q) > 1e-9 else None
    return _pose_record(msg, topic, ctx, msg.pose.pose.position, msg.pose.pose.orientation, v_G)


def decode_bias(msg, topic: str = "") -> BiasSample:
    """A `<gt>/bias` TwistStamped as a BiasSample (linear = accel bias, angular = gyro bias)."""
    return BiasSample(stamp_ns=header_stamp_ns(msg), gyro_bias=_vec3(msg.twist.angular),
                      accel_bias=_vec3(msg.twist.linear), topic=topic)


def _absorb_bias(msg, topic: str, ctx: DecodeContext) -> None:
    sample = decode_bias(msg, topic)
    pending = ctx._pending_bias.setdefault(topic[: -len(BIAS_TOPIC_SUFFIX)], {})
    pending[sample.stamp_ns] = sample
    while len(pending) > _MAX_PENDING_BIAS:
        pending.pop(next(iter(pending)))
    return None


def merge_biases(poses, biases) -> list[PoseStamped]:
    """Attach BiasSamples to the PoseStamped records of exactly the same stamp."""
    by_stamp = {b.stamp_ns: b for b in biases}
    out = []
    for p in poses:
        b = by_stamp.get(p.stamp_ns)
        if b is None:
            out.append(p)
        else:
            out.append(PoseStamped(p.stamp_ns, p.p_GI, p.quat_GI_xyzw, p.v_GI, b.gyro_bias, b.accel_bias, p.topic))
    return out


_DECODERS = {
    IMU_TYPE: _decode_imu,
    POINTCLOUD2_TYPE: _decode_cloud,
    LIVOX_TYPES[0]: _decode_livox,
    LIVOX_TYPES[1]: _decode_livox,
    IMAGE_TYPE: _decode_image,
    COMPRESSED_IMAGE_TYPE: _decode_compressed,
    POSE_TYPE: _decode_pose,
    POSE_COV_TYPE: _decode_pose_cov,
    TRANSFORM_TYPE: _decode_transform,
    ODOMETRY_TYPE: _decode_odometry,
}


# --------------------------------------------------------------------------------------------
# Encoders (record -> ROS2 message dict for mcap_ros2 / Ros2McapWriter)
# --------------------------------------------------------------------------------------------

def _header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": ns_to_stamp(stamp_ns), "frame_id": frame_id}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def encode_record(record, frame_id: str = "", *, image_format: str | None = None,
                  child_frame_id: str = "body", jpeg_quality: int = 95) -> tuple[str, dict]:
    """(ROS2 type name, message dict) for a record.

    ImuSample -> sensor_msgs/msg/Imu (orientation unknown: orientation_covariance[0] = -1);
    LidarScan -> sensor_msgs/msg/PointCloud2 (`encode_cloud`); CameraFrame -> sensor_msgs/msg/Image
    (encoding kept) or, with image_format "jpeg"/"png", sensor_msgs/msg/CompressedImage;
    PoseStamped -> nav_msgs/msg/Odometry when v_GI is set (twist in `child_frame_id`), else
    geometry_msgs/msg/PoseStamped; BiasSample -> geometry_msgs/msg/TwistStamped.
    """
    if isinstance(record, ImuSample):
        return IMU_TYPE, encode_imu(record, frame_id)
    if isinstance(record, LidarScan):
        return POINTCLOUD2_TYPE, encode_cloud(record, frame_id)
    if isinstance(record, CameraFrame):
        if image_format is None:
            return IMAGE_TYPE, encode_image(record, frame_id)
        return COMPRESSED_IMAGE_TYPE, encode_compressed(record, frame_id, image_format, jpeg_quality)
    if isinstance(record, PoseStamped):
        if record.v_GI is not None:
            return ODOMETRY_TYPE, encode_odometry(record, frame_id, child_frame_id)
        return POSE_TYPE, {"header": _header(record.stamp_ns, frame_id), "pose": _pose_dict(record)}
    if isinstance(record, BiasSample):
        return BIAS_TYPE, encode_bias(record.stamp_ns, record.gyro_bias, record.accel_bias, frame_id)
    raise TypeError(f"cannot encode {type(record).__name__}; expected ImuSample, LidarScan, CameraFrame, "
                    "PoseStamped or BiasSample")


def encode_imu(rec: ImuSample, frame_id: str = "") -> dict:
    return {"header": _header(rec.stamp_ns, frame_id),
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": _xyz(rec.gyro_rad_s), "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": _xyz(rec.accel_m_s2), "linear_acceleration_covariance": [0.0] * 9}


def cloud_fields(with_ring: bool) -> tuple[list[dict], int]:
    """PointCloud2 fields we write: x,y,z f32, intensity f32, t u32 (ns after the header stamp,
    Ouster convention), ring u16 when present; returns (fields, point_step)."""
    fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate(("x", "y", "z", "intensity"))]
    fields.append({"name": "t", "offset": 16, "datatype": 6, "count": 1})
    if with_ring:
        fields.append({"name": "ring", "offset": 20, "datatype": 4, "count": 1})
        return fields, 24
    return fields, 20


def encode_cloud(scan: LidarScan, frame_id: str = "") -> dict:
    """LidarScan -> PointCloud2 dict (height 1, little-endian, dense). Offsets are rounded to ns;
    a scan with negative offsets is re-stamped at its earliest point (as the decoder does)."""
    n = scan.num_points
    t_ns = np.rint(scan.time_offset_s.astype(np.float64) * 1e9).astype(np.int64)
    stamp = scan.stamp_ns
    if n and t_ns.min() < 0:
        stamp += int(t_ns.min())
        t_ns = t_ns - t_ns.min()
    if n and t_ns.max() > np.iinfo(np.uint32).max:
        raise ValueError(f"scan time offsets up to {t_ns.max() * 1e-9:.2f} s do not fit the u32 ns 't' field")
    fields, step = cloud_fields(scan.ring is not None)
    dt = np.dtype({"names": [f["name"] for f in fields],
                   "formats": ["<f4"] * 4 + ["<u4"] + (["<u2"] if scan.ring is not None else []),
                   "offsets": [f["offset"] for f in fields], "itemsize": step})
    arr = np.zeros(n, dt)
    arr["x"], arr["y"], arr["z"] = scan.points_xyz[:, 0], scan.points_xyz[:, 1], scan.points_xyz[:, 2]
    arr["intensity"] = scan.intensity
    arr["t"] = t_ns.astype(np.uint32)
    if scan.ring is not None:
        arr["ring"] = scan.ring
    return {"header": _header(stamp, frame_id), "height": 1, "width": n, "fields": fields,
            "is_bigendian": False, "point_step": step, "row_step": step * n, "data": arr.tobytes(),
            "is_dense": True}


def encode_image(frame: CameraFrame, frame_id: str = "") -> dict:
    img = np.ascontiguousarray(frame.image)
    ch = 1 if img.ndim == 2 else img.shape[2]
    return {"header": _header(frame.stamp_ns, frame_id), "height": frame.height, "width": frame.width,
            "encoding": frame.encoding, "is_bigendian": 0, "step": frame.width * ch, "data": img.tobytes()}


def encode_compressed(frame: CameraFrame, frame_id: str = "", image_format: str = "jpeg",
                      jpeg_quality: int = 95) -> dict:
    """CameraFrame -> CompressedImage, format string as image_transport writes it
    ("bgr8; jpeg compressed bgr8", "mono8; png compressed mono8")."""
    import cv2  # noqa: PLC0415

    kind = image_format.lower()
    if kind not in ("jpeg", "png"):
        raise ValueError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")
    img = frame.image if frame.encoding != "rgb8" else frame.image[:, :, ::-1]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if kind == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, data = cv2.imencode(".jpg" if kind == "jpeg" else ".png", np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {frame.width}x{frame.height} image as {kind}")
    target = "mono8" if frame.encoding == "mono8" else "bgr8"
    return {"header": _header(frame.stamp_ns, frame_id), "format": f"{frame.encoding}; {kind} compressed {target}",
            "data": data.tobytes()}


def _pose_dict(rec: PoseStamped) -> dict:
    q = rec.quat_GI_xyzw
    return {"position": _xyz(rec.p_GI),
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}


def encode_odometry(rec: PoseStamped, frame_id: str = "", child_frame_id: str = "body") -> dict:
    """Odometry: pose of I in G; twist.linear = R_GI^T v_GI (child frame, ROS convention)."""
    v_child = quat_xyzw_to_R(rec.quat_GI_xyzw).T @ rec.v_GI
    return {"header": _header(rec.stamp_ns, frame_id), "child_frame_id": child_frame_id,
            "pose": {"pose": _pose_dict(rec), "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": _xyz(v_child), "angular": _xyz((0.0, 0.0, 0.0))},
                      "covariance": [0.0] * 36}}


def encode_bias(stamp_ns: int, gyro_bias, accel_bias, frame_id: str = "") -> dict:
    """True biases as TwistStamped: linear = accel bias (m/s^2), angular = gyro bias (rad/s)."""
    return {"header": _header(stamp_ns, frame_id),
            "twist": {"linear": _xyz(accel_bias), "angular": _xyz(gyro_bias)}}


__all__ = ["ROLE_BY_TYPE", "normalize_type", "role_of", "decode_message", "DecodeContext", "encode_record",
           "BiasSample", "decode_bias", "merge_biases", "bias_topic_for", "is_bias_topic", "stamp_to_ns",
           "header_stamp_ns", "ns_to_stamp", "encode_imu", "encode_cloud", "encode_image", "encode_compressed",
           "encode_odometry", "encode_bias", "cloud_fields", "scale16_to_8", "quat_xyzw_to_R",
           "livox_points_array", "parse_livox_custom_msg", "BIAS_TOPIC_SUFFIX", "G_UNITS_THRESHOLD"]
