"""ROS1 bags (rosbags index path and our linear scan) and ROS2 bags (sqlite3, mcap storage)."""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import fixtures_io as F
from r2live_ti.errors import DatasetError
from r2live_ti.io.sources import open_source
from r2live_ti.io.sources.base import DamageReport
from r2live_ti.io.sources.rosbag_source import Ros1BagSource, Ros1Scanner, Ros2BagSource, parse_header
from r2live_ti.types import CameraFrame, ImuSample, LidarScan, PoseStamped

LIVOX = {"/livox/imu": 200, "/livox/lidar": 10, "/camera/image/compressed": 20}
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXAMPLE_BAG = SHARED / "trajectory_eval_refs" / "evo_test_data" / "ROS_example.bag"


@pytest.fixture(autouse=True)
def _quiet_logs(caplog):
    caplog.set_level(logging.CRITICAL, logger="r2live_ti")


@pytest.fixture(scope="module")
def livox_bag(tmp_path_factory) -> F.Manifest:
    return F.build_ros1_livox_bag(tmp_path_factory.mktemp("bag") / "livox.bag")


def _check_livox_records(recs, expect_counts=LIVOX):
    by: dict[str, list] = {}
    for r in recs:
        by.setdefault(r.topic, []).append(r)
    assert {t: len(v) for t, v in by.items()} == expect_counts
    for r in by["/livox/imu"]:
        i = (r.stamp_ns - F.T0_NS) // F.IMU_DT_NS
        gyro, accel = F.imu_values(i)
        assert isinstance(r, ImuSample)
        np.testing.assert_allclose(r.gyro_rad_s, gyro, atol=1e-12)
        np.testing.assert_allclose(r.accel_m_s2, accel, atol=1e-9)  # stored in g, scaled back by 9.81
    for s in by["/livox/lidar"]:
        k = (s.stamp_ns - F.T0_NS) // F.LIDAR_DT_NS
        pts = F.livox_points(k)
        assert isinstance(s, LidarScan) and s.num_points == 50 and not s.time_synthesised
        np.testing.assert_array_equal(s.time_offset_s, (np.arange(50) * 1e-3).astype(np.float32))
        np.testing.assert_array_equal(s.points_xyz, np.stack([pts["x"], pts["y"], pts["z"]], 1))
        np.testing.assert_array_equal(s.intensity, pts["reflectivity"].astype(np.float32))
        np.testing.assert_array_equal(s.ring, pts["line"])
    for fr in by["/camera/image/compressed"]:
        c = (fr.stamp_ns - F.T0_NS) // F.CAMERA_DT_NS
        assert isinstance(fr, CameraFrame) and fr.encoding == "bgr8" and fr.image.shape == (24, 32, 3)
        assert np.abs(fr.image.astype(int) - F.bgr_image(c).astype(int)).mean() < 4.0  # JPEG q95
    stamps = [r.stamp_ns for r in recs]
    assert stamps == sorted(stamps)
    return by


# ------------------------------------------------------------------------------------------
# Healthy ROS1 bags
# ------------------------------------------------------------------------------------------

def test_ros1_livox_bag_through_the_index(livox_bag):
    src = open_source(livox_bag.path)
    assert isinstance(src, Ros1BagSource) and src.index_error is None
    info = {t.topic: (t.msgtype, t.count, t.role) for t in src.topics()}
    assert info == {"/livox/imu": ("sensor_msgs/msg/Imu", 200, "imu"),
                    "/livox/lidar": ("livox_ros_driver/msg/CustomMsg", 10, "lidar"),
                    "/camera/image/compressed": ("sensor_msgs/msg/CompressedImage", 20, "camera")}
    recs = list(src)
    _check_livox_records(recs)
    assert sum("accelerometer reports g units" in w for w in src.report.warnings) == 1
    assert src.report.errors == [] and not src.report.skipped
    # the bag is in log order (scans 0.1 s late); records come out in stamp order
    assert [m.stamp_ns for m in livox_bag.messages] != sorted(m.stamp_ns for m in livox_bag.messages)


def test_linear_scan_equals_index_read(livox_bag):
    src = open_source(livox_bag.path)
    indexed = [(r.topic, r.stamp_ns) for r in src]
    lin = Ros1BagSource(livox_bag.path)
    lin._index = None  # force the linear scan on a healthy file
    assert [(r.topic, r.stamp_ns) for r in lin] == indexed
    assert {t.topic: t.count for t in lin.topics()} == LIVOX


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_compressed_ros1_bags(tmp_path, compression):
    man = F.build_ros1_livox_bag(tmp_path / f"{compression}.bag", compression=compression)
    for src in (open_source(man.path), _linear(man.path)):
        _check_livox_records(list(src))
        assert src.report.errors == []


def _linear(path) -> Ros1BagSource:
    src = Ros1BagSource(path)
    src._index = None
    return src


def test_parse_header_rejects_garbage():
    good = b"\x04\x00\x00\x00op=\x02\x09\x00\x00\x00conn=\x01\x00\x00\x00"
    assert parse_header(good) == {"op": b"\x02", "conn": b"\x01\x00\x00\x00"}
    for bad in (b"\x40\x00\x00\x00op=\x02", b"\x03\x00\x00\x00abc", b"\x05\x00\x00\x00x=abc"):
        with pytest.raises(ValueError):
            parse_header(bad)


def test_not_a_bag(tmp_path):
    p = tmp_path / "x.bag"
    p.write_bytes(b"#ROSBAG V1.2\nold")
    with pytest.raises(DatasetError):
        open_source(p)


# ------------------------------------------------------------------------------------------
# Damaged ROS1 bags
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("frac", [0.5, 0.9])
def test_truncated_bag_recovers_every_complete_message(tmp_path, livox_bag, frac):
    data = livox_bag.path.read_bytes()
    cut = int(len(data) * frac)
    expected = Counter(t for t, _s, end, _t in F.ros1_message_ends(livox_bag.path) if end <= cut)
    assert 0 < sum(expected.values()) < 230
    bad = tmp_path / "cut.bag"
    bad.write_bytes(data[:cut])
    src = open_source(bad)
    assert src.index_error is not None
    recs = list(src)
    _check_livox_records(recs, dict(expected))
    assert src.report.truncated
    assert any("cut short (truncated)" in e and "at byte" in e for e in src.report.errors)
    assert {t.topic: t.count for t in open_source(bad).topics()} == dict(expected)


def test_truncated_lz4_bag_keeps_complete_chunks(tmp_path):
    man = F.build_ros1_livox_bag(tmp_path / "lz4.bag", compression="lz4")
    data = man.path.read_bytes()
    cut = len(data) // 2
    chunk_end_before = max(end for start, end in F.ros1_chunks(man.path) if end <= cut)
    # the messages of the complete chunks: everything logged before the first message of the cut chunk
    from rosbags.rosbag1 import Reader
    with Reader(man.path) as r:
        n_complete = sum(ci.connection_counts.get(c, 0) for ci in r.chunk_infos if ci.pos < chunk_end_before
                         for c in ci.connection_counts)
    bad = tmp_path / "lz4cut.bag"
    bad.write_bytes(data[:cut])
    src = open_source(bad)
    n = len(list(src))
    assert src.report.truncated and n_complete <= n < 230


def test_damaged_chunk_header_is_resynchronised(tmp_path, livox_bag):
    chunks = F.ros1_chunks(livox_bag.path)
    start, _end = chunks[len(chunks) // 2]
    data = bytearray(livox_bag.path.read_bytes())
    data[start:start + 8] = b"\xee" * 8  # header length and the first field length of the chunk record
    bad = tmp_path / "hdr.bag"
    bad.write_bytes(bytes(data))
    src = open_source(bad)
    recs = list(src)
    # rosbags cannot open it (it reads every chunk header); the scan finds the chunk's inner records
    assert src.index_error is not None
    _check_livox_records(recs)
    assert any(f"damaged record at byte {start}" in e for e in src.report.errors)


def test_damage_inside_a_chunk_behind_a_healthy_index(tmp_path, livox_bag):
    ends = F.ros1_message_ends(livox_bag.path)
    chunks = F.ros1_chunks(livox_bag.path)
    start, end = chunks[len(chunks) // 2]
    # hit the record header of the message nearest the middle of that chunk (payload-only damage
    # cannot be detected in a format without checksums)
    at = min((s for _t, s, _e, _lt in ends if start < s < end), key=lambda s: abs(s - (start + end) // 2))
    rng = np.random.default_rng(5)
    data = bytearray(livox_bag.path.read_bytes())
    data[at:at + 40] = rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
    bad = tmp_path / "mid.bag"
    bad.write_bytes(bytes(data))
    src = open_source(bad)
    assert src.index_error is None  # the index at the end is intact
    recs = list(src)
    got = {(r.topic, r.stamp_ns) for r in recs}
    intact = {(m.topic, m.stamp_ns) for m, (t, s, e, _lt) in zip(_log_sorted(livox_bag), _ends_sorted(ends))
              if e <= at or s >= at + 40}
    assert intact <= got, "every message outside the damaged bytes is recovered"
    assert len(got) == len(recs) and src.report.skipped.get("duplicate_stamp", 0) == 0  # none twice
    assert any("continuing with a linear scan" in e for e in src.report.errors)


def _log_sorted(man):
    return sorted(man.messages, key=lambda m: (m.log_ns, m.topic))


def _ends_sorted(ends):
    return sorted(ends, key=lambda e: (e[3], e[0]))


def test_scanner_on_garbage_after_the_header(tmp_path, livox_bag):
    data = livox_bag.path.read_bytes()
    rng = np.random.default_rng(9)
    bad = tmp_path / "garbage.bag"
    header_end = 13 + 4096  # magic line + the bag header record, padded to 4096 bytes
    bad.write_bytes(data[:header_end] + rng.integers(0, 256, 20000, dtype=np.uint8).tobytes())
    rep = DamageReport()
    recs = list(Ros1Scanner(bad, rep, max_record_bytes=1 << 24).records())
    assert recs == [] and rep.truncated
    assert any(f"damaged record at byte {header_end}" in e for e in rep.errors)


# ------------------------------------------------------------------------------------------
# ROS2 bags
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bags(tmp_path, storage):
    man = F.build_ros2_bag(tmp_path / f"bag_{storage}", storage=storage)
    src = open_source(man.path)
    assert isinstance(src, Ros2BagSource) and src.storage == storage
    info = {t.topic: (t.msgtype, t.count, t.role) for t in src.topics()}
    assert info == {"/imu": ("sensor_msgs/msg/Imu", 100, "imu"),
                    "/livox/lidar": ("livox_ros_driver2/msg/CustomMsg", 5, "lidar"),
                    "/ground_truth": ("geometry_msgs/msg/PoseStamped", 10, "ground_truth")}
    first = {t.topic: t.first_ns for t in src.topics()}
    assert first["/imu"] == F.T0_NS + F.IMU_LATENCY_NS
    recs = list(src)
    by: dict[str, list] = {}
    for r in recs:
        by.setdefault(r.topic, []).append(r)
    assert {t: len(v) for t, v in by.items()} == {"/imu": 100, "/livox/lidar": 5, "/ground_truth": 10}
    for i, r in enumerate(by["/imu"]):
        np.testing.assert_allclose(r.accel_m_s2, F.imu_values(i)[1], atol=1e-12)
    for k, s in enumerate(by["/livox/lidar"]):
        np.testing.assert_array_equal(s.time_offset_s, (np.arange(50) * 1e-3).astype(np.float32))
        assert s.stamp_ns == F.T0_NS + k * F.LIDAR_DT_NS + 1_000_000
    assert all(isinstance(p, PoseStamped) for p in by["/ground_truth"])
    np.testing.assert_allclose(by["/ground_truth"][3].p_GI, [0.3, 0.0, 1.0])
    cal = src.calibration()
    assert {k: cal[k] for k in F.CALIBRATION} == F.CALIBRATION
    assert src.report.errors == []
    if storage == "sqlite3":  # the .db3 file inside the folder opens the bag too
        (db,) = man.path.glob("*.db3")
        assert {t.topic: t.count for t in open_source(db).topics()} == {k: v[1] for k, v in info.items()}


def test_ros2_bag_folder_needs_metadata(tmp_path):
    d = tmp_path / "notabag"
    d.mkdir()
    with pytest.raises(DatasetError):
        open_source(d)


# ------------------------------------------------------------------------------------------
# A real bag (evo's example: three PoseStamped topics)
# ------------------------------------------------------------------------------------------

@pytest.mark.needs_shared_data
def test_real_bag_and_a_cut_copy(tmp_path):
    if not EXAMPLE_BAG.is_file():
        pytest.skip(f"shared recording {EXAMPLE_BAG} not found (it lives in ../shared/data)")
    src = open_source(EXAMPLE_BAG)
    counts = {t.topic: t.count for t in src.topics()}
    assert counts == {"groundtruth": 12765, "ORB-SLAM": 8362, "S-PTAM": 5439}  # as PROVENANCE.md lists
    assert src.selected_topics() == {"ground_truth": "groundtruth"}
    from rosbags.highlevel import AnyReader
    with AnyReader([EXAMPLE_BAG]) as r:
        conn = next(c for c in r.connections if c.topic == "groundtruth")
        _c, _t, raw = next(iter(r.messages(connections=[conn])))
        ref = r.deserialize(raw, conn.msgtype)
    first = next(iter(open_source(EXAMPLE_BAG)))
    p = ref.pose.position
    np.testing.assert_allclose(first.p_GI, [p.x, p.y, p.z])
    cut = int(EXAMPLE_BAG.stat().st_size * 0.6)
    (tmp_path / "cut.bag").write_bytes(EXAMPLE_BAG.read_bytes()[:cut])
    expected = Counter(t for t, _s, end, _lt in F.ros1_message_ends(EXAMPLE_BAG) if end <= cut)
    cut_src = open_source(tmp_path / "cut.bag", topics={"ground_truth": "ORB-SLAM"})
    assert {t.topic: t.count for t in cut_src.topics()} == dict(expected)
    n = sum(1 for _ in cut_src)
    assert n == expected["ORB-SLAM"] and cut_src.report.truncated


# ------------------------------------------------------------------------------------------
# Livox fast path (NumPy view of the points) against rosbags' generic deserialiser
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("encoding,ros_version,msgtype", [("ros1", 1, "livox_ros_driver/msg/CustomMsg"),
                                                          ("cdr", 2, "livox_ros_driver2/msg/CustomMsg")])
def test_livox_fast_path_matches_generic(encoding, ros_version, msgtype):
    from r2live_ti.io.schemas import msgdef, typestore
    from r2live_ti.io.sources.common import fast_deserializer

    ts = typestore(ros_version)
    T = ts.types
    P = T[msgtype.replace("CustomMsg", "CustomPoint")]
    stamp = T["builtin_interfaces/msg/Time"](sec=12, nanosec=345)
    hdr = T["std_msgs/msg/Header"](seq=3, stamp=stamp, frame_id="livox_frame") if ros_version == 1 else \
        T["std_msgs/msg/Header"](stamp=stamp, frame_id="livox_frame")
    pts = F.livox_points(4, 37)
    msg = T[msgtype](hdr, 12_000_000_345, len(pts), 2, np.zeros(3, np.uint8),
                     [P(int(p["offset_time"]), float(p["x"]), float(p["y"]), float(p["z"]), int(p["reflectivity"]),
                        int(p["tag"]), int(p["line"])) for p in pts])
    raw = bytes(ts.serialize_ros1(msg, msgtype) if encoding == "ros1" else ts.serialize_cdr(msg, msgtype))
    fast = fast_deserializer(msgtype, encoding, msgdef(msgtype, ros_version))
    assert fast is not None
    got = fast(raw)
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (12, 345, "livox_frame")
    assert (got.timebase, got.point_num, got.lidar_id) == (12_000_000_345, 37, 2)
    for name in ("offset_time", "x", "y", "z", "reflectivity", "tag", "line"):
        np.testing.assert_array_equal(got.points[name], pts[name])
    with pytest.raises(ValueError):
        fast(raw[:-3])  # fewer bytes than the points need
    other = msgdef(msgtype, ros_version).replace("uint8 line", "uint8 line\nuint8 extra")
    assert fast_deserializer(msgtype, encoding, other) is None  # not the public layout: generic path


def test_livox_bag_uses_the_fast_path(livox_bag):
    (msg,) = open_source(livox_bag.path).raw_of("/livox/lidar", 1)
    assert isinstance(msg.points, np.ndarray) and msg.points.shape == (50,)


def test_bag_cut_between_records_is_truncated(tmp_path, livox_bag):
    ends = F.ros1_message_ends(livox_bag.path)
    chunks = F.ros1_chunks(livox_bag.path)
    cut = chunks[2][0]  # exactly where the third chunk record starts
    (tmp_path / "b.bag").write_bytes(livox_bag.path.read_bytes()[:cut])
    src = open_source(tmp_path / "b.bag")
    assert sum(1 for _ in src) == sum(1 for _t, _s, end, _lt in ends if end <= cut)
    assert src.report.truncated and any(f"at byte {cut} before the index" in e for e in src.report.errors)


def test_ros2_bag_without_stored_definitions(tmp_path):
    import sqlite3

    man = F.build_ros2_bag(tmp_path / "nodefs", storage="sqlite3")
    (db,) = man.path.glob("*.db3")
    con = sqlite3.connect(db)
    con.execute("DELETE FROM message_definitions")  # like bags recorded before ROS2 Iron
    con.commit()
    con.close()
    src = open_source(man.path)
    counts = Counter(r.topic for r in src)
    # the standard types and the Livox CustomMsg come from the default typestore (ROS2 Humble + our schemas)
    assert counts == Counter({"/imu": 100, "/livox/lidar": 5, "/ground_truth": 10})
    assert src.report.errors == []
