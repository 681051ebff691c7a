"""PointCloud2 decoding: layouts of real drivers, time-field detection, azimuth synthesis, filters."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from r2live_ti.config import IoConfig
from r2live_ti.errors import DecodeError
from r2live_ti.io.messages import DecodeContext, decode_message
from r2live_ti.io.pointcloud import (TimeRule, describe_cloud, parse_fields, select_time_rule,
                                     synthesize_time_from_azimuth, time_rule_candidates)

PC2 = "sensor_msgs/msg/PointCloud2"
STAMP = 1_700_000_123_456_789_000  # ns
_CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def cloud_msg(arr: np.ndarray, stamp_ns: int = STAMP, height: int = 1, row_pad: int = 0, bigendian: bool = False):
    """A PointCloud2-like object whose fields/offsets/point_step come from a structured array."""
    dt = arr.dtype
    fields = [SimpleNamespace(name=n, offset=dt.fields[n][1], datatype=_CODES[dt.fields[n][0].str[1:]], count=1)
              for n in dt.names]
    if bigendian:
        arr = arr.astype(dt.newbyteorder(">"))
    width = arr.size // height
    rows = arr.reshape(height, width).view(np.uint8).reshape(height, width * dt.itemsize)
    data = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], axis=1).tobytes()
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    header = SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nsec), frame_id="lidar")
    return SimpleNamespace(header=header, height=height, width=width, fields=fields, is_bigendian=bigendian,
                           point_step=dt.itemsize, row_step=width * dt.itemsize + row_pad, data=data, is_dense=False)


def ring_sweep(n_rings: int, per_ring: int, clockwise: bool = True, start_rad: float = 0.3, radius: float = 10.0):
    """Points of a spinning LiDAR stored ring-interleaved by firing order; returns (xyz, ring, k)."""
    k = np.tile(np.arange(per_ring), n_rings).reshape(n_rings, per_ring).T.reshape(-1)  # column index
    ring = np.tile(np.arange(n_rings), per_ring)
    step = 2 * np.pi / per_ring
    yaw = start_rad + (-1.0 if clockwise else 1.0) * k * step
    z = (ring - n_rings / 2) * 0.2
    xyz = np.stack([radius * np.cos(yaw), radius * np.sin(yaw), z], axis=1).astype(np.float32)
    return xyz, ring, k


def decode(msg, ctx=None, topic="/lidar"):
    ctx = ctx or DecodeContext(IoConfig())
    return decode_message(PC2, msg, topic, ctx=ctx), ctx


# --- Ouster ------------------------------------------------------------------------------------

OUSTER = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                   "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})


def test_ouster_t_u32_ns_relative_organised_with_zero_points():
    rings, cols = 4, 32
    xyz, ring, k = ring_sweep(rings, cols)
    arr = np.zeros(rings * cols, OUSTER)
    # Ouster organises rows by ring: row r holds ring r in column order
    order = np.lexsort((k, ring))
    arr["x"], arr["y"], arr["z"] = xyz[order].T
    arr["ring"] = ring[order]
    arr["t"] = (k[order] * 3_125_000).astype(np.uint32)  # 100 ms / 32 columns
    arr["intensity"] = np.arange(arr.size, dtype=np.float32)
    arr["reflectivity"] = 7
    zero_idx = np.array([5, 40, 77])
    arr["x"][zero_idx] = arr["y"][zero_idx] = arr["z"][zero_idx] = 0.0  # no return
    scan, ctx = decode(cloud_msg(arr, height=rings))
    keep = np.setdiff1d(np.arange(arr.size), zero_idx)
    assert scan.num_points == arr.size - 3
    assert ctx.report.repaired["zero_range_points_dropped"] == 3
    assert scan.stamp_ns == STAMP and not scan.time_synthesised
    np.testing.assert_array_equal(scan.time_offset_s, (arr["t"][keep] * 1e-9).astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, arr["intensity"][keep])  # 'intensity' preferred
    np.testing.assert_array_equal(scan.ring, arr["ring"][keep])
    np.testing.assert_array_equal(scan.points_xyz[:, 0], arr["x"][keep])
    assert ctx.time_rules["/lidar"] == TimeRule("t", absolute=False, scale_s=1e-9)
    assert ctx.report.warnings == []


def test_reflectivity_used_when_no_intensity_and_ring_from_u8_line():
    dt = np.dtype({"names": ["x", "y", "z", "reflectivity", "line", "t"],
                   "formats": ["<f4", "<f4", "<f4", "u1", "u1", "<u4"], "offsets": [0, 4, 8, 12, 13, 16],
                   "itemsize": 20})
    arr = np.zeros(3, dt)
    arr["x"] = [1.0, 2.0, 3.0]
    arr["reflectivity"] = [10, 20, 250]
    arr["line"] = [0, 5, 2]
    arr["t"] = [0, 1000, 2000]
    scan, _ = decode(cloud_msg(arr))
    np.testing.assert_array_equal(scan.intensity, [10.0, 20.0, 250.0])
    np.testing.assert_array_equal(scan.ring, [0, 5, 2])
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 1e-6, 2e-6], rtol=1e-6)


# --- Velodyne ----------------------------------------------------------------------------------

VELODYNE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                     "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                     "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})


def _velodyne(times):
    arr = np.zeros(len(times), VELODYNE)
    arr["x"] = np.linspace(1, 5, len(times))
    arr["y"] = 2.0
    arr["ring"] = np.arange(len(times)) % 16
    arr["time"] = times
    return arr


def test_velodyne_time_f32_relative_positive_keeps_header_stamp():
    arr = _velodyne([0.0, 0.01, 0.05, 0.0999])
    scan, ctx = decode(cloud_msg(arr))
    assert scan.stamp_ns == STAMP
    np.testing.assert_array_equal(scan.time_offset_s, arr["time"])
    assert ctx.report.repaired["lidar_stamp_moved_to_first_point"] == 0
    np.testing.assert_array_equal(scan.ring, [0, 1, 2, 3])


def test_velodyne_negative_times_move_stamp_to_first_point():
    # driver stamped the end of the sweep: point times run from -0.1 s to 0
    times = np.array([-0.1, -0.075, -0.05, -0.0125, 0.0], np.float32)
    scan, ctx = decode(cloud_msg(_velodyne(times)))
    t_min_ns = int(np.rint(float(times[0]) * 1e9))
    assert scan.stamp_ns == STAMP + t_min_ns
    assert ctx.report.repaired["lidar_stamp_moved_to_first_point"] == 1
    assert scan.time_offset_s[0] == 0.0
    # absolute point times are preserved to the ns
    rel_ns = (scan.stamp_ns - STAMP) + scan.time_offset_s.astype(np.float64) * 1e9
    np.testing.assert_allclose(rel_ns, times.astype(np.float64) * 1e9, atol=10)
    assert scan.end_stamp_ns == pytest.approx(STAMP, abs=20)


# --- Hesai / RoboSense / Livox driver2 ----------------------------------------------------------

HESAI = np.dtype({"names": ["x", "y", "z", "intensity", "timestamp", "ring"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<f8", "<u2"],
                  "offsets": [0, 4, 8, 12, 16, 24], "itemsize": 32})
ROBOSENSE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "timestamp"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f8"],
                      "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 26})


@pytest.mark.parametrize("dt", [HESAI, ROBOSENSE], ids=["hesai", "robosense"])
def test_absolute_f64_seconds_timestamp(dt):
    rel = np.array([0.0, 0.02, 0.04, 0.0999])
    arr = np.zeros(rel.size, dt)
    arr["x"] = [3.0, 4.0, 5.0, 6.0]
    arr["ring"] = [1, 2, 3, 4]
    arr["timestamp"] = STAMP * 1e-9 + rel
    scan, ctx = decode(cloud_msg(arr))
    assert ctx.time_rules["/lidar"] == TimeRule("timestamp", absolute=True, scale_s=1.0)
    assert scan.stamp_ns == STAMP
    np.testing.assert_allclose(scan.time_offset_s, rel, atol=1e-6)  # f64 absolute s resolves ~0.24 us


def test_timestamp_relative_seconds_when_values_are_small():
    arr = np.zeros(3, HESAI)
    arr["x"] = 1.0
    arr["timestamp"] = [0.0, 0.05, 0.1]
    scan, ctx = decode(cloud_msg(arr))
    assert ctx.time_rules["/lidar"] == TimeRule("timestamp", absolute=False, scale_s=1.0)
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 0.05, 0.1], atol=1e-7)


def test_livox_driver2_pointcloud_timestamp_absolute_ns():
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"],
                   "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 26})
    rel_ns = np.array([0, 1_000_000, 50_000_000, 99_000_000])
    arr = np.zeros(rel_ns.size, dt)
    arr["x"] = 5.0
    arr["line"] = [0, 1, 2, 3]
    arr["timestamp"] = (STAMP + rel_ns).astype(np.float64)
    scan, ctx = decode(cloud_msg(arr))
    assert ctx.time_rules["/lidar"] == TimeRule("timestamp", absolute=True, scale_s=1e-9)
    np.testing.assert_allclose(scan.time_offset_s, rel_ns * 1e-9, atol=1e-6)
    np.testing.assert_array_equal(scan.ring, [0, 1, 2, 3])


def test_offset_time_u32_ns_livox_pointcloud():
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("offset_time", "<u4")])
    arr = np.zeros(3, dt)
    arr["x"] = 2.0
    arr["offset_time"] = [0, 500, 99_999_999]
    scan, _ = decode(cloud_msg(arr))
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 5e-7, 0.099999999], rtol=1e-6)


def test_time_candidates_order():
    f32 = parse_fields([SimpleNamespace(name="time", offset=0, datatype=7, count=1)])[0]
    u32 = parse_fields([SimpleNamespace(name="t", offset=0, datatype=6, count=1)])[0]
    f64 = parse_fields([SimpleNamespace(name="timestamp", offset=0, datatype=8, count=1)])[0]
    assert time_rule_candidates(f32)[0] == TimeRule("time", False, 1.0)
    assert time_rule_candidates(u32)[0] == TimeRule("t", False, 1e-9)
    assert time_rule_candidates(f64)[0] == TimeRule("timestamp", True, 1.0)
    # an f32 'time' in ns (0..1e8) is recognised as ns after seconds fail
    rule, off = select_time_rule(f32, np.array([0.0, 5e7, 1e8], np.float32), STAMP)
    assert rule == TimeRule("time", False, 1e-9)
    np.testing.assert_allclose(off, [0.0, 0.05, 0.1])


def test_implausible_time_values_fall_back_to_synthesis():
    arr = np.zeros(4, VELODYNE)
    arr["x"] = [1, 0, -1, 0]
    arr["y"] = [0, 1, 0, -1]
    arr["time"] = [0.0, 5e9, 1e10, 1.5e10]  # neither s nor ns, relative or absolute, gives one sweep
    scan, ctx = decode(cloud_msg(arr))
    assert scan.time_synthesised
    assert any("fit no reading" in w for w in ctx.report.warnings)


# --- no time field: azimuth synthesis ------------------------------------------------------------

@pytest.mark.parametrize("clockwise", [True, False])
def test_synthesis_per_ring_both_directions(clockwise):
    xyz, ring, k = ring_sweep(n_rings=8, per_ring=36, clockwise=clockwise)
    t = synthesize_time_from_azimuth(xyz, ring, sweep_s=0.1)
    np.testing.assert_allclose(t, k * 0.1 / 36, atol=1e-7)


def test_no_time_field_synthesised_with_warning():
    xyz, ring, k = ring_sweep(n_rings=4, per_ring=40, start_rad=-2.0)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
    arr = np.zeros(xyz.shape[0], dt)
    arr["x"], arr["y"], arr["z"] = xyz.T
    arr["ring"] = ring
    scan, ctx = decode(cloud_msg(arr))
    assert scan.time_synthesised
    assert scan.stamp_ns == STAMP
    np.testing.assert_allclose(scan.time_offset_s, k * 0.1 / 40, atol=1e-6)
    assert len(ctx.report.warnings) == 1 and "no per-point time" in ctx.report.warnings[0]


def test_synthesis_without_ring_uses_whole_cloud():
    xyz, _, k = ring_sweep(n_rings=1, per_ring=50)
    t = synthesize_time_from_azimuth(xyz, None, sweep_s=0.2)
    np.testing.assert_allclose(t, k * 0.2 / 50, atol=1e-7)
    assert t.min() >= 0.0 and t.max() < 0.2


# --- byte order, sizes, damage -------------------------------------------------------------------

def test_big_endian_cloud_matches_little_endian():
    arr = np.zeros(5, OUSTER)
    arr["x"] = [1.5, -2.25, 3.0, 4.0, -5.5]
    arr["y"] = [0.5, 1.0, -1.0, 2.0, 3.0]
    arr["z"] = [0.1, 0.2, 0.3, 0.4, 0.5]
    arr["t"] = [0, 10_000, 20_000, 65_536_000, 99_000_000]
    arr["ring"] = [0, 1, 2, 257, 3]
    arr["intensity"] = [1, 2, 3, 4, 5]
    little, _ = decode(cloud_msg(arr))
    big, _ = decode(cloud_msg(arr, bigendian=True))
    np.testing.assert_array_equal(big.points_xyz, little.points_xyz)
    np.testing.assert_array_equal(big.time_offset_s, little.time_offset_s)
    np.testing.assert_array_equal(big.ring, [0, 1, 2, 257, 3])
    np.testing.assert_array_equal(big.points_xyz[:, 0], arr["x"])


def test_row_padding_honoured():
    arr = np.zeros(6, OUSTER)
    arr["x"] = np.arange(1, 7)
    arr["t"] = np.arange(6) * 1000
    scan, _ = decode(cloud_msg(arr, height=2, row_pad=7))
    np.testing.assert_array_equal(scan.points_xyz[:, 0], np.arange(1, 7))


def test_truncated_data_raises_with_both_sizes():
    arr = np.zeros(10, OUSTER)
    arr["x"] = 1.0
    msg = cloud_msg(arr)
    msg.data = msg.data[:-5]
    with pytest.raises(DecodeError) as ei:
        decode(msg)
    assert "480" in str(ei.value) and "475" in str(ei.value) and "/lidar" in str(ei.value)


def test_oversized_declaration_rejected():
    arr = np.zeros(10, OUSTER)
    ctx = DecodeContext(IoConfig(max_message_bytes=100))
    with pytest.raises(DecodeError, match="max_message_bytes"):
        decode(cloud_msg(arr), ctx)


def test_field_past_point_step_and_missing_xyz_rejected():
    arr = np.zeros(2, OUSTER)
    msg = cloud_msg(arr)
    msg.point_step = 20  # 't' at offset 20 no longer fits
    msg.row_step = 40
    with pytest.raises(DecodeError, match="runs past point_step"):
        decode(msg)
    msg = cloud_msg(arr)
    msg.fields = [f for f in msg.fields if f.name != "z"]
    with pytest.raises(DecodeError, match="no 'z' field"):
        decode(msg)


def test_nan_zero_and_range_points_dropped_and_counted():
    arr = np.zeros(10, OUSTER)
    arr["x"] = [1, np.nan, 2, 0, 0.05, 300, np.inf, 3, 4, 0]
    arr["y"] = [0, 0, 0, 0, 0, 0, 0, 0, np.nan, 0]
    arr["t"] = np.arange(10) * 1000
    scan, ctx = decode(cloud_msg(arr))
    assert scan.num_points == 3
    np.testing.assert_array_equal(scan.points_xyz[:, 0], [1, 2, 3])
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 2e-6, 7e-6], rtol=1e-6)
    rep = ctx.report.repaired
    assert rep["nan_points_dropped"] == 3
    assert rep["zero_range_points_dropped"] == 2
    assert rep["out_of_range_points_dropped"] == 2  # 0.05 m < 0.1 m, 300 m > 200 m


def test_empty_cloud_gives_empty_scan():
    arr = np.zeros(0, OUSTER)
    scan, _ = decode(cloud_msg(arr))
    assert scan.num_points == 0 and scan.stamp_ns == STAMP


def test_rosbags_ros1_and_ros2_pointcloud_objects():
    from rosbags.typesys import Stores, get_typestore

    arr = np.zeros(3, OUSTER)
    arr["x"] = [1.0, 2.0, 3.0]
    arr["t"] = [0, 1_000_000, 2_000_000]
    sec, nsec = divmod(STAMP, 1_000_000_000)
    for store_name in (Stores.ROS1_NOETIC, Stores.ROS2_HUMBLE):
        ts = get_typestore(store_name)
        T = ts.types
        Time = T["builtin_interfaces/msg/Time"]
        hdr_kw = {"seq": 0} if store_name == Stores.ROS1_NOETIC else {}
        header = T["std_msgs/msg/Header"](stamp=Time(sec=sec, nanosec=nsec), frame_id="l", **hdr_kw)
        fields = [T["sensor_msgs/msg/PointField"](name=n, offset=OUSTER.fields[n][1],
                                                   datatype=_CODES[OUSTER.fields[n][0].str[1:]], count=1)
                  for n in OUSTER.names]
        msg = T["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=3, fields=fields, is_bigendian=False,
                                               point_step=48, row_step=144,
                                               data=np.frombuffer(arr.tobytes(), np.uint8), is_dense=True)
        # through a real serialise/deserialise cycle
        raw = ts.serialize_ros1(msg, PC2) if store_name == Stores.ROS1_NOETIC else ts.serialize_cdr(msg, PC2)
        back = ts.deserialize_ros1(raw, PC2) if store_name == Stores.ROS1_NOETIC else ts.deserialize_cdr(raw, PC2)
        scan, _ = decode(back)
        np.testing.assert_array_equal(scan.points_xyz[:, 0], [1.0, 2.0, 3.0])
        np.testing.assert_allclose(scan.time_offset_s, [0.0, 1e-3, 2e-3], rtol=1e-6)
        assert scan.stamp_ns == STAMP


def test_describe_cloud():
    d = describe_cloud(cloud_msg(np.zeros(4, OUSTER)))
    assert d["time_field"] == "t" and d["ring_field"] == "ring" and d["intensity_field"] == "intensity"
    assert d["point_fields"][4] == "t:uint32" and d["points"] == 4 and d["point_step"] == 48
    bad = cloud_msg(np.zeros(4, OUSTER))
    bad.fields = bad.fields[1:]
    assert "error" in describe_cloud(bad)


def test_constant_time_field_synthesised_with_warning():
    xyz, ring, k = ring_sweep(n_rings=2, per_ring=60)
    arr = np.zeros(xyz.shape[0], VELODYNE)
    arr["x"], arr["y"], arr["z"] = xyz.T
    arr["ring"] = ring
    arr["time"] = 0.0  # driver fills the field with zeros
    scan, ctx = decode(cloud_msg(arr))
    assert scan.time_synthesised
    np.testing.assert_allclose(scan.time_offset_s, k * 0.1 / 60, atol=1e-6)
    assert any("constant over the scan" in w for w in ctx.report.warnings)


def test_mcap_ros1_decoded_objects():
    """ROS1 messages as mcap_ros1 decodes them (genpy-style Time with secs/nsecs, bytes data)."""
    from mcap.records import Schema
    from mcap_ros1.decoder import DecoderFactory
    from r2live_ti.io.schemas import msgdef, typestore

    ts = typestore(1)
    T = ts.types
    sec, nsec = divmod(STAMP, 1_000_000_000)
    header = T["std_msgs/msg/Header"](seq=1, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="l")
    arr = np.zeros(4, OUSTER)
    arr["x"] = [1.0, 2.0, 3.0, 4.0]
    arr["t"] = [0, 10, 20, 30_000_000]
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=OUSTER.fields[n][1],
                                               datatype=_CODES[OUSTER.fields[n][0].str[1:]], count=1) for n in OUSTER.names]
    msg = T["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=4, fields=fields, is_bigendian=False,
                                           point_step=48, row_step=192, data=np.frombuffer(arr.tobytes(), np.uint8),
                                           is_dense=True)
    raw = bytes(ts.serialize_ros1(msg, PC2))
    schema = Schema(id=1, name="sensor_msgs/PointCloud2", encoding="ros1msg", data=msgdef(PC2, ros_version=1).encode())
    obj = DecoderFactory().decoder_for("ros1", schema)(raw)
    assert hasattr(obj.header.stamp, "secs")
    scan = decode_message("sensor_msgs/PointCloud2", obj, "/lidar", ctx=DecodeContext(IoConfig()))
    assert scan.stamp_ns == STAMP
    np.testing.assert_array_equal(scan.points_xyz[:, 0], [1, 2, 3, 4])
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 1e-8, 2e-8, 0.03], rtol=1e-6)
