"""Builders of small recordings for the container tests (written into tmp_path by each test).

Every builder returns a `Manifest`: what was written, message by message, so tests can assert
exact counts and values. The recordings mimic what recorders produce: messages are written in
log-time order, and log time = header stamp + a sensor-specific latency (a LiDAR scan is logged
after its sweep ends, 0.1 s after its stamp), so header stamps arrive slightly out of order.

Oracles for truncation tests (`*_message_ends`) compute where each message record ends in the
file from the *library* indexes of the intact file (rosbags' bag index, mcap's summary and
message indexes) plus the record's length field, independently of the code under test.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

T0_NS = 1_600_000_000_000_000_000  # recording start (ns since the epoch)
IMU_DT_NS = 5_000_000  # 200 Hz
LIDAR_DT_NS = 100_000_000  # 10 Hz
CAMERA_DT_NS = 50_000_000  # 20 Hz
LIDAR_LATENCY_NS = 100_000_000  # scans are logged when the sweep is over
CAMERA_LATENCY_NS = 20_000_000
IMU_LATENCY_NS = 1_000_000
G = 9.81

CALIBRATION = {
    "T_IL": [[1.0, 0.0, 0.0, 0.05], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]],
    "camera": {"model": "pinhole", "distortion_model": "radtan", "width": 32, "height": 24,
               "intrinsics": [20.0, 20.0, 16.0, 12.0], "distortion": [0.0, 0.0, 0.0, 0.0]},
    "gravity_m_s2": 9.81,
}


@dataclass
class Written:
    topic: str
    msgtype: str  # ROS2 name
    stamp_ns: int
    log_ns: int
    index: int  # per-topic index


@dataclass
class Manifest:
    path: Path
    messages: list[Written] = field(default_factory=list)

    def count(self, topic: str) -> int:
        return sum(1 for m in self.messages if m.topic == topic)

    def topics(self) -> set[str]:
        return {m.topic for m in self.messages}


# ------------------------------------------------------------------------------------------
# Deterministic sensor values
# ------------------------------------------------------------------------------------------

def imu_values(i: int) -> tuple[np.ndarray, np.ndarray]:
    """(gyro rad/s, accel m/s^2) of IMU sample i."""
    gyro = np.array([0.001 * i, -0.002 * i, 0.003])
    accel = np.array([0.1, -0.2, G + 0.001 * i])
    return gyro, accel


def livox_points(k: int, n: int = 50) -> np.ndarray:
    """Structured points of Livox scan k: offset_time j ms, x = 5 + 0.1 j, y = k, z = 1."""
    j = np.arange(n)
    arr = np.zeros(n, dtype=[("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                             ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")])
    arr["offset_time"] = j * 1_000_000
    arr["x"], arr["y"], arr["z"] = 5.0 + 0.1 * j, float(k), 1.0
    arr["reflectivity"], arr["line"] = j % 200, j % 6
    return arr


def cloud_xyz(k: int, n: int) -> np.ndarray:
    j = np.arange(n)
    return np.stack([4.0 + 0.05 * j, np.full(n, float(k) + 1.0), np.full(n, 0.5)], axis=1).astype(np.float32)


def ouster_cloud(k: int, stamp_ns: int, n: int = 40) -> dict:
    """Ouster-style PointCloud2 dict: x,y,z,intensity f32, t u32 ns, reflectivity u16, ring u16;
    point j at t = j * 0.5 ms."""
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2"],
                   "offsets": [0, 4, 8, 16, 20, 24, 26], "itemsize": 32})
    arr = np.zeros(n, dt)
    xyz = cloud_xyz(k, n)
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    arr["intensity"] = np.arange(n, dtype=np.float32)
    arr["t"] = np.arange(n) * 500_000
    arr["reflectivity"], arr["ring"] = 7, np.arange(n) % 16
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
              ("reflectivity", 24, 4), ("ring", 26, 4)]
    return _cloud_dict(stamp_ns, "os_sensor", fields, arr, 32)


def velodyne_cloud(k: int, stamp_ns: int, n: int = 30) -> dict:
    """Velodyne-style PointCloud2 dict: x,y,z,intensity f32, ring u16, time f32 s; point j at
    time = j * 1 ms."""
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    arr = np.zeros(n, dt)
    xyz = cloud_xyz(k, n)
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    arr["intensity"], arr["ring"] = 3.0, np.arange(n) % 32
    arr["time"] = np.arange(n, dtype=np.float32) * np.float32(1e-3)
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]
    return _cloud_dict(stamp_ns, "velodyne", fields, arr, 22)


def _cloud_dict(stamp_ns, frame, fields, arr, step) -> dict:
    return {"header": _hdr2(stamp_ns, frame), "height": 1, "width": int(arr.size),
            "fields": [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in fields],
            "is_bigendian": False, "point_step": step, "row_step": step * int(arr.size),
            "data": arr.tobytes(), "is_dense": True}


def mono_image(i: int, w: int = 32, h: int = 24) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((xx * 5 + yy * 3 + i) % 256).astype(np.uint8)


def bgr_image(i: int, w: int = 32, h: int = 24) -> np.ndarray:
    m = mono_image(i, w, h)
    return np.stack([m, 255 - m, np.full_like(m, 128)], axis=2)


def _hdr2(stamp_ns: int, frame: str = "") -> dict:
    return {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": frame}


def imu_dict(i: int, stamp_ns: int, accel_scale: float = 1.0) -> dict:
    gyro, accel = imu_values(i)
    v = lambda a: {"x": float(a[0]), "y": float(a[1]), "z": float(a[2])}  # noqa: E731
    return {"header": _hdr2(stamp_ns, "imu"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8, "angular_velocity": v(gyro),
            "angular_velocity_covariance": [0.0] * 9, "linear_acceleration": v(accel * accel_scale),
            "linear_acceleration_covariance": [0.0] * 9}


def pose_dict(i: int, stamp_ns: int) -> dict:
    return {"header": _hdr2(stamp_ns, "world"),
            "pose": {"position": {"x": 0.1 * i, "y": 0.0, "z": 1.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


# ------------------------------------------------------------------------------------------
# Event schedules (what a 1 s recording holds)
# ------------------------------------------------------------------------------------------

def schedule(duration_s: float = 1.0, *, lidar_topics=("/lidar",), camera=True, gt=False,
             lidar_every=(1,)) -> list[tuple[int, str, str, int, int]]:
    """[(log_ns, kind, topic, index, stamp_ns)] sorted by log time. kinds: imu, lidar, camera, gt."""
    ev = []
    n_imu = int(round(duration_s * 1e9 / IMU_DT_NS))
    for i in range(n_imu):
        s = T0_NS + i * IMU_DT_NS
        ev.append((s + IMU_LATENCY_NS, "imu", "/imu", i, s))
    n_lid = int(round(duration_s * 1e9 / LIDAR_DT_NS))
    for topic, every in zip(lidar_topics, lidar_every):
        for k in range(0, n_lid, every):
            s = T0_NS + k * LIDAR_DT_NS + 1_000_000
            ev.append((s + LIDAR_LATENCY_NS, "lidar", topic, k, s))
    if camera:
        for c in range(int(round(duration_s * 1e9 / CAMERA_DT_NS))):
            s = T0_NS + c * CAMERA_DT_NS + 2_000_000
            ev.append((s + CAMERA_LATENCY_NS, "camera", "/camera/image", c, s))
    if gt:
        for c in range(int(round(duration_s * 1e9 / CAMERA_DT_NS))):
            s = T0_NS + c * CAMERA_DT_NS + 3_000_000
            ev.append((s, "gt", "/ground_truth", c, s))
    ev.sort(key=lambda e: (e[0], e[2]))
    return ev


# ------------------------------------------------------------------------------------------
# ROS1 bag (rosbags writer): Livox CustomMsg + Imu in g units + CompressedImage
# ------------------------------------------------------------------------------------------

def build_ros1_livox_bag(path: Path, *, compression: str | None = None, chunk_threshold: int = 8192,
                         duration_s: float = 1.0) -> Manifest:
    """ROS1 bag: /livox/lidar (livox_ros_driver/CustomMsg, 50 points), /livox/imu (sensor_msgs/Imu,
    accelerometer in g), /camera/image/compressed (sensor_msgs/CompressedImage, JPEG 32x24 bgr)."""
    import cv2
    from rosbags.rosbag1 import Writer

    from r2live_ti.io.schemas import typestore

    ts = typestore(1)
    T = ts.types
    topics = {"imu": ("/livox/imu", "sensor_msgs/msg/Imu"), "lidar": ("/livox/lidar", "livox_ros_driver/msg/CustomMsg"),
              "camera": ("/camera/image/compressed", "sensor_msgs/msg/CompressedImage")}
    man = Manifest(Path(path))
    w = Writer(path)
    w.chunk_threshold = chunk_threshold
    if compression:
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    with w:
        conns = {k: w.add_connection(t, ty, typestore=ts) for k, (t, ty) in topics.items()}
        for log_ns, kind, _topic, i, stamp in schedule(duration_s, lidar_topics=("/livox/lidar",)):
            hdr = T["std_msgs/msg/Header"](seq=i, stamp=_time1(T, stamp), frame_id=kind)
            if kind == "imu":
                gyro, accel = imu_values(i)
                V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
                msg = T["sensor_msgs/msg/Imu"](hdr, Q(0.0, 0.0, 0.0, 1.0), np.zeros(9), V(*gyro), np.zeros(9),
                                               V(*(accel / G)), np.zeros(9))
            elif kind == "lidar":
                pts = livox_points(i)
                P = T["livox_ros_driver/msg/CustomPoint"]
                msg = T["livox_ros_driver/msg/CustomMsg"](
                    hdr, stamp, len(pts), 0, np.zeros(3, np.uint8),
                    [P(int(p["offset_time"]), float(p["x"]), float(p["y"]), float(p["z"]), int(p["reflectivity"]),
                       int(p["tag"]), int(p["line"])) for p in pts])
            else:
                ok, jpg = cv2.imencode(".jpg", bgr_image(i), [cv2.IMWRITE_JPEG_QUALITY, 95])
                assert ok
                msg = T["sensor_msgs/msg/CompressedImage"](hdr, "jpeg", np.frombuffer(jpg.tobytes(), np.uint8))
            topic, ty = topics[kind]
            w.write(conns[kind], log_ns, ts.serialize_ros1(msg, ty))
            man.messages.append(Written(topic, ty, stamp, log_ns, i))
    return man


def _time1(T, stamp_ns: int):
    return T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def ros1_message_ends(path: Path) -> list[tuple[str, int, int, int]]:
    """[(topic, start, end, log_ns)]: where each message record lies in an *uncompressed* ROS1 bag,
    from rosbags' index (chunk position + offset in the chunk) and the record's two length fields."""
    from rosbags.rosbag1 import Reader

    raw = Path(path).read_bytes()
    out = []
    with Reader(path) as r:
        for conn in r.connections:
            for entry in r.indexes[conn.id]:
                (chunk_hlen,) = struct.unpack_from("<I", raw, entry.chunk_pos)
                data_start = entry.chunk_pos + 4 + chunk_hlen + 4
                rec = data_start + entry.offset
                (hlen,) = struct.unpack_from("<I", raw, rec)
                (dlen,) = struct.unpack_from("<I", raw, rec + 4 + hlen)
                out.append((conn.topic, rec, rec + 8 + hlen + dlen, entry.time))
    return out


def ros1_chunks(path: Path) -> list[tuple[int, int]]:
    """[(chunk record start, end)] of a ROS1 bag, from rosbags' index."""
    from rosbags.rosbag1 import Reader

    with Reader(path) as r:
        return sorted((ci.pos, r.chunks[ci.pos].datapos + r.chunks[ci.pos].datasize) for ci in r.chunk_infos)


# ------------------------------------------------------------------------------------------
# ROS2 MCAP (CDR): Ouster + Velodyne PointCloud2, Imu, Image, PoseStamped, a JSON channel
# ------------------------------------------------------------------------------------------

class Ros2McapBuilder:
    """Thin helper over `mcap.writer.Writer` + mcap_ros2's CDR serialiser (dicts in)."""

    def __init__(self, path: Path, *, compression: str | None = None, chunk_size: int = 16384,
                 use_chunking: bool = True):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._f = open(path, "wb")
        comp = {None: CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
        self.w = Writer(self._f, chunk_size=chunk_size, compression=comp, use_chunking=use_chunking)
        self.w.start(profile="ros2", library="fixtures_io")
        self._schemas: dict[str, tuple[int, object]] = {}
        self._channels: dict[str, int] = {}
        self.ends: list[tuple[str, int]] = []  # (topic, file offset after the message), unchunked only

    def _schema(self, ros2_type: str):
        if ros2_type not in self._schemas:
            from mcap_ros2._dynamic import serialize_dynamic

            from r2live_ti.io.schemas import msgdef

            text = msgdef(ros2_type, 2)
            sid = self.w.register_schema(ros2_type, "ros2msg", text.encode())
            self._schemas[ros2_type] = (sid, serialize_dynamic(ros2_type, text)[ros2_type])
        return self._schemas[ros2_type]

    def write(self, topic: str, ros2_type: str, msg: dict, log_ns: int, *, raw: bytes | None = None) -> None:
        sid, enc = self._schema(ros2_type)
        if topic not in self._channels:
            self._channels[topic] = self.w.register_channel(topic, "cdr", sid)
        data = raw if raw is not None else enc(msg)
        self.w.add_message(self._channels[topic], log_time=log_ns, data=data, publish_time=log_ns)
        self.ends.append((topic, self._f.tell()))

    def write_json(self, topic: str, obj: dict, log_ns: int) -> None:
        if topic not in self._channels:
            self._channels[topic] = self.w.register_channel(topic, "json", 0)
        self.w.add_message(self._channels[topic], log_time=log_ns, data=json.dumps(obj).encode(), publish_time=log_ns)

    def encode(self, ros2_type: str, msg: dict) -> bytes:
        return self._schema(ros2_type)[1](msg)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.w.add_metadata(name, data)

    def close(self) -> None:
        self.w.finish()
        self._f.close()


def build_ros2_mcap(path: Path, *, compression: str | None = None, chunk_size: int = 16384,
                    duration_s: float = 1.0, n_json: int = 5) -> Manifest:
    """ROS2 MCAP: /imu (m/s^2), /ouster/points (10 Hz, Ouster layout), /velodyne_points (5 Hz,
    Velodyne layout), /camera/image (mono8 Image), /ground_truth (PoseStamped 20 Hz), /diagnostics
    (schema-less JSON, `n_json` messages), metadata "calibration" = {"json": CALIBRATION}."""
    b = Ros2McapBuilder(path, compression=compression, chunk_size=chunk_size)
    b.metadata("calibration", {"json": json.dumps(CALIBRATION)})
    man = Manifest(Path(path))
    for log_ns, kind, topic, i, stamp in schedule(duration_s, lidar_topics=("/ouster/points", "/velodyne_points"),
                                                  lidar_every=(1, 2), gt=True):
        if kind == "imu":
            ty, msg = "sensor_msgs/msg/Imu", imu_dict(i, stamp)
        elif kind == "lidar":
            ty = "sensor_msgs/msg/PointCloud2"
            msg = ouster_cloud(i, stamp) if topic == "/ouster/points" else velodyne_cloud(i, stamp)
        elif kind == "camera":
            img = mono_image(i)
            ty, msg = "sensor_msgs/msg/Image", {"header": _hdr2(stamp, "cam"), "height": img.shape[0],
                                                 "width": img.shape[1], "encoding": "mono8", "is_bigendian": 0,
                                                 "step": img.shape[1], "data": img.tobytes()}
        else:
            ty, msg = "geometry_msgs/msg/PoseStamped", pose_dict(i, stamp)
        b.write(topic, ty, msg, log_ns)
        man.messages.append(Written(topic, ty, stamp, log_ns, i))
        if kind == "imu" and i % 40 == 0 and i // 40 < n_json:
            b.write_json("/diagnostics", {"i": i}, log_ns)
    b.close()
    return man


def mcap_chunks(path: Path) -> list[tuple[int, int, dict[str, int]]]:
    """[(chunk record start, end, {topic: messages in it})] from mcap's summary and message indexes."""
    from mcap.reader import make_reader
    from mcap.records import MessageIndex
    from mcap.data_stream import ReadDataStream
    import io

    raw = Path(path).read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for ci in summary.chunk_indexes:
        counts: dict[str, int] = {}
        for cid, off in ci.message_index_offsets.items():
            (length,) = struct.unpack_from("<Q", raw, off + 1)
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(raw[off + 9:off + 9 + length])))
            topic = summary.channels[cid].topic
            counts[topic] = counts.get(topic, 0) + len(mi.records)
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, counts))
    return out


def mcap_message_ends(path: Path) -> list[tuple[str, int]]:
    """[(topic, byte offset where the message record ends)] of an MCAP with *uncompressed*
    chunks, from mcap's summary (chunk indexes) and message indexes."""
    from mcap.reader import make_reader
    from mcap.records import MessageIndex
    from mcap.data_stream import ReadDataStream
    import io

    raw = Path(path).read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = []
    for ci in summary.chunk_indexes:
        assert ci.compression == "", "oracle needs uncompressed chunks"
        records_start = ci.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(ci.compression) + 8
        for cid, off in ci.message_index_offsets.items():
            (length,) = struct.unpack_from("<Q", raw, off + 1)
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(raw[off + 9:off + 9 + length])))
            for _t, rel in mi.records:
                (mlen,) = struct.unpack_from("<Q", raw, records_start + rel + 1)
                out.append((summary.channels[cid].topic, records_start + rel + 9 + mlen))
    return out


def mcap_data_end(path: Path) -> int:
    """Byte offset of the DataEnd record (the end of the data section) from the footer."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        r.get_summary()
        f.seek(-8 - 29, 2)
        tail = f.read(29)
    (summary_start,) = struct.unpack_from("<Q", tail, 9)
    return summary_start - (9 + 4)


# ------------------------------------------------------------------------------------------
# ROS1-encoded MCAP (mcap_ros1 writer with genpy classes)
# ------------------------------------------------------------------------------------------

def build_ros1_mcap(path: Path, *, duration_s: float = 0.5) -> Manifest:
    """ROS1-encoded MCAP: /imu (sensor_msgs/Imu, m/s^2) and /velodyne_points (PointCloud2,
    Velodyne layout); metadata "calibration" with one YAML/JSON string per key."""
    from mcap_ros1._vendor.genpy import dynamic
    from mcap_ros1.writer import Writer

    from r2live_ti.io.schemas import msgdef

    classes = {}
    for ty in ("sensor_msgs/Imu", "sensor_msgs/PointCloud2"):
        classes.update(dynamic.generate_dynamic(ty, msgdef(ty, 1)))
    man = Manifest(Path(path))
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=8192)
        w._Writer__writer.add_metadata("calibration", {
            "T_IL": json.dumps(CALIBRATION["T_IL"]), "camera": "model: pinhole\nwidth: 32\nheight: 24\n",
            "gravity_m_s2": "9.81"})
        for log_ns, kind, topic, i, stamp in schedule(duration_s, lidar_topics=("/velodyne_points",), camera=False):
            if kind == "imu":
                m = classes["sensor_msgs/Imu"]()
                gyro, accel = imu_values(i)
                m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = map(float, gyro)
                m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = map(float, accel)
                m.orientation.w = 1.0
                ty = "sensor_msgs/msg/Imu"
            else:
                d = velodyne_cloud(i, stamp)
                m = classes["sensor_msgs/PointCloud2"]()
                m.height, m.width, m.point_step, m.row_step = d["height"], d["width"], d["point_step"], d["row_step"]
                m.is_bigendian, m.is_dense, m.data = False, True, d["data"]
                PF = classes["sensor_msgs/PointField"]
                m.fields = [PF(name=x["name"], offset=x["offset"], datatype=x["datatype"], count=1) for x in d["fields"]]
                ty = "sensor_msgs/msg/PointCloud2"
            m.header.stamp.secs, m.header.stamp.nsecs = stamp // 1_000_000_000, stamp % 1_000_000_000
            w.write_message(topic, m, log_time=log_ns, publish_time=log_ns)
            man.messages.append(Written(topic, ty, stamp, log_ns, i))
        w.finish()
    return man


# ------------------------------------------------------------------------------------------
# ROS2 bags (rosbags writer): sqlite3 or mcap storage
# ------------------------------------------------------------------------------------------

def build_ros2_bag(path: Path, *, storage: str = "sqlite3", duration_s: float = 0.5) -> Manifest:
    """ROS2 bag folder: /imu (Imu), /livox/lidar (livox_ros_driver2/CustomMsg), /ground_truth
    (PoseStamped), custom_data calibration (JSON)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from r2live_ti.io.schemas import typestore

    ts = typestore(2)
    T = ts.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    man = Manifest(Path(path))
    types = {"imu": "sensor_msgs/msg/Imu", "lidar": "livox_ros_driver2/msg/CustomMsg", "gt": "geometry_msgs/msg/PoseStamped"}
    names = {"imu": "/imu", "lidar": "/livox/lidar", "gt": "/ground_truth"}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        w.set_custom_data("calibration", json.dumps(CALIBRATION))
        conns = {k: w.add_connection(names[k], types[k], typestore=ts) for k in types}
        for log_ns, kind, _topic, i, stamp in schedule(duration_s, lidar_topics=("/livox/lidar",), camera=False, gt=True):
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                                           frame_id=kind)
            V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
            if kind == "imu":
                gyro, accel = imu_values(i)
                msg = T["sensor_msgs/msg/Imu"](hdr, Q(0.0, 0.0, 0.0, 1.0), np.zeros(9), V(*gyro), np.zeros(9), V(*accel),
                                               np.zeros(9))
            elif kind == "lidar":
                pts = livox_points(i)
                P = T["livox_ros_driver2/msg/CustomPoint"]
                msg = T["livox_ros_driver2/msg/CustomMsg"](
                    hdr, stamp, len(pts), 0, np.zeros(3, np.uint8),
                    [P(int(p["offset_time"]), float(p["x"]), float(p["y"]), float(p["z"]), int(p["reflectivity"]),
                       int(p["tag"]), int(p["line"])) for p in pts])
            else:
                P3 = T["geometry_msgs/msg/Point"]
                pose = T["geometry_msgs/msg/Pose"](P3(0.1 * i, 0.0, 1.0), Q(0.0, 0.0, 0.0, 1.0))
                msg = T["geometry_msgs/msg/PoseStamped"](hdr, pose)
            w.write(conns[kind], log_ns, ts.serialize_cdr(msg, types[kind]))
            man.messages.append(Written(names[kind], types[kind], stamp, log_ns, i))
    return man
