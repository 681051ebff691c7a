"""MCAP source: ROS2 CDR and ROS1 encodings, roles, damage (truncation, corruption, stamps), and
the shared machinery in sources/common.py (time-order buffer, topic selection, value parsing)."""
from __future__ import annotations

import logging
from collections import Counter

import numpy as np
import pytest

import fixtures_io as F
from r2live_ti.config import IoConfig
from r2live_ti.errors import DatasetError
from r2live_ti.io.sources import open_source
from r2live_ti.io.sources.base import DamageReport
from r2live_ti.io.sources.common import (DamageLog, TimeOrderBuffer, TopicStats, parse_calibration_values,
                                         parse_value, select_topics)
from r2live_ti.io.sources.mcap_source import McapSource
from r2live_ti.types import CameraFrame, ImuSample, LidarScan, PoseStamped

SELECTED = {"/imu", "/ouster/points", "/camera/image", "/ground_truth"}


@pytest.fixture(autouse=True)
def _quiet_logs(caplog):
    caplog.set_level(logging.CRITICAL, logger="r2live_ti")


@pytest.fixture(scope="module")
def ros2_mcap(tmp_path_factory) -> F.Manifest:
    return F.build_ros2_mcap(tmp_path_factory.mktemp("mcap") / "rec.mcap")


def _by_topic(records) -> dict[str, list]:
    out: dict[str, list] = {}
    for r in records:
        out.setdefault(r.topic, []).append(r)
    return out


# ------------------------------------------------------------------------------------------
# Well-formed ROS2 MCAP
# ------------------------------------------------------------------------------------------

def test_topics_roles_and_counts(ros2_mcap):
    src = open_source(ros2_mcap.path)
    assert isinstance(src, McapSource)
    info = {t.topic: t for t in src.topics()}
    assert {t: info[t].count for t in info} == {
        "/imu": 200, "/ouster/points": 10, "/velodyne_points": 5, "/camera/image": 20, "/ground_truth": 20,
        "/diagnostics": 5}
    assert {t: info[t].role for t in info} == {
        "/imu": "imu", "/ouster/points": "lidar", "/velodyne_points": None, "/camera/image": "camera",
        "/ground_truth": "ground_truth", "/diagnostics": None}
    assert info["/velodyne_points"].details["candidate_role"] == "lidar"
    assert "schema-less" in info["/diagnostics"].details["ignored"]
    assert info["/imu"].msgtype == "sensor_msgs/msg/Imu"
    # log times of the first and last IMU messages (stamp + 1 ms latency)
    assert info["/imu"].first_ns == F.T0_NS + F.IMU_LATENCY_NS
    assert info["/imu"].last_ns == F.T0_NS + 199 * F.IMU_DT_NS + F.IMU_LATENCY_NS
    assert info["/imu"].rate_hz == pytest.approx(200.0)
    assert any("several lidar topics: using /ouster/points" in w and "/velodyne_points" in w
               for w in src.report.warnings)


def test_summary_fast_path_agrees_with_full_scan(ros2_mcap):
    fast = {t.topic: (t.count, t.first_ns, t.last_ns) for t in open_source(ros2_mcap.path).topics()}
    src = open_source(ros2_mcap.path)
    src.scan()
    scanned = {t.topic: (t.count, t.first_ns, t.last_ns) for t in src.topics()}
    assert fast == scanned
    assert src.scan_report.as_dict()["errors"] == [] and not src.scan_report.truncated


def test_records_in_stamp_order_with_exact_values(ros2_mcap):
    src = open_source(ros2_mcap.path)
    recs = list(src)
    stamps = [r.stamp_ns for r in recs]
    assert stamps == sorted(stamps)
    # the file is in log order, where each scan comes 0.1 s after its stamp: order really changed
    log_order = [m.stamp_ns for m in ros2_mcap.messages if m.topic in SELECTED]
    assert log_order != sorted(log_order) and sorted(log_order) == stamps
    by = _by_topic(recs)
    assert {t: len(v) for t, v in by.items()} == {"/imu": 200, "/ouster/points": 10, "/camera/image": 20,
                                                  "/ground_truth": 20}
    for i, r in enumerate(by["/imu"]):
        gyro, accel = F.imu_values(i)
        assert isinstance(r, ImuSample) and r.stamp_ns == F.T0_NS + i * F.IMU_DT_NS
        np.testing.assert_allclose(r.gyro_rad_s, gyro, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.accel_m_s2, accel, rtol=0, atol=1e-12)
    for k, scan in enumerate(by["/ouster/points"]):
        assert isinstance(scan, LidarScan) and not scan.time_synthesised
        np.testing.assert_array_equal(scan.points_xyz, F.cloud_xyz(k, 40))
        np.testing.assert_allclose(scan.time_offset_s, np.arange(40) * 0.5e-3, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(scan.ring, np.arange(40) % 16)
    for c, fr in enumerate(by["/camera/image"]):
        assert isinstance(fr, CameraFrame) and fr.encoding == "mono8"
        np.testing.assert_array_equal(fr.image, F.mono_image(c))
    for c, p in enumerate(by["/ground_truth"]):
        assert isinstance(p, PoseStamped)
        np.testing.assert_allclose(p.p_GI, [0.1 * c, 0.0, 1.0])
    assert src.report.skipped == Counter({"unsupported_encoding": 5})
    assert src.report.errors == [] and not src.report.truncated


def test_calibration_and_metadata(ros2_mcap):
    src = open_source(ros2_mcap.path)
    cal = src.calibration()
    assert {k: cal[k] for k in F.CALIBRATION} == F.CALIBRATION
    assert cal["topics"] == {"imu": "/imu", "lidar": "/ouster/points", "camera": "/camera/image",
                             "ground_truth": "/ground_truth"}
    assert src.metadata()["calibration"] == F.CALIBRATION


def test_topic_override_by_option_and_config(ros2_mcap):
    for src in (open_source(ros2_mcap.path, topics={"lidar": "/velodyne_points"}, roles=("lidar",)),
                open_source(ros2_mcap.path, io_config=IoConfig(lidar_topic="/velodyne_points"), roles=("lidar",))):
        scans = list(src)
        assert [s.topic for s in scans] == ["/velodyne_points"] * 5
        for s, k in zip(scans, range(0, 10, 2)):
            np.testing.assert_array_equal(s.points_xyz, F.cloud_xyz(k, 30))
            np.testing.assert_allclose(s.time_offset_s, np.arange(30) * 1e-3, rtol=0, atol=1e-7)
        assert not any("several lidar topics" in w for w in src.report.warnings)


def test_bad_overrides_raise(ros2_mcap):
    with pytest.raises(DatasetError, match="not in the recording"):
        open_source(ros2_mcap.path, topics={"lidar": "/nope"}).topics()
    with pytest.raises(DatasetError, match="cannot be the lidar"):
        open_source(ros2_mcap.path, topics={"lidar": "/imu"}).topics()
    with pytest.raises(DatasetError, match="unknown role"):
        open_source(ros2_mcap.path, roles=("sonar",)).topics()


def test_role_subset_and_time_window(ros2_mcap):
    imu = list(open_source(ros2_mcap.path, roles=("imu",)))
    assert len(imu) == 200 and all(isinstance(r, ImuSample) for r in imu)
    win = list(open_source(ros2_mcap.path, roles=("imu",), start_s=0.25, end_s=0.5))
    rel = [(r.stamp_ns - F.T0_NS) * 1e-9 for r in win]
    assert len(win) == 51 and rel[0] == pytest.approx(0.25) and rel[-1] == pytest.approx(0.5)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_compressed_chunks(tmp_path, compression):
    man = F.build_ros2_mcap(tmp_path / "c.mcap", compression=compression)
    src = open_source(man.path)
    counts = Counter(r.topic for r in src)
    assert counts == Counter({"/imu": 200, "/ouster/points": 10, "/camera/image": 20, "/ground_truth": 20})
    assert src.report.errors == []


def test_ros1_encoded_mcap(tmp_path):
    man = F.build_ros1_mcap(tmp_path / "r1.mcap")
    src = open_source(man.path)
    info = {t.topic: (t.msgtype, t.count, t.role) for t in src.topics()}
    assert info == {"/imu": ("sensor_msgs/msg/Imu", 100, "imu"),
                    "/velodyne_points": ("sensor_msgs/msg/PointCloud2", 5, "lidar")}
    by = _by_topic(src)
    for i, r in enumerate(by["/imu"]):
        gyro, accel = F.imu_values(i)
        assert r.stamp_ns == F.T0_NS + i * F.IMU_DT_NS
        np.testing.assert_allclose(r.gyro_rad_s, gyro, atol=1e-12)
        np.testing.assert_allclose(r.accel_m_s2, accel, atol=1e-12)
    assert len(by["/velodyne_points"]) == 5
    np.testing.assert_allclose(by["/velodyne_points"][2].time_offset_s, np.arange(30) * 1e-3, atol=1e-7)
    cal = src.calibration()
    assert cal["T_IL"] == F.CALIBRATION["T_IL"]
    assert cal["camera"] == {"model": "pinhole", "width": 32, "height": 24}  # YAML value parsed
    assert cal["gravity_m_s2"] == 9.81


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not an mcap")
    with pytest.raises(DatasetError, match="not an MCAP file"):
        open_source(p)
    with pytest.raises(DatasetError, match="no such file"):
        open_source(tmp_path / "missing.mcap")


# ------------------------------------------------------------------------------------------
# Damage: truncation, corruption
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("frac", [0.5, 0.9])
def test_truncated_copy_recovers_every_complete_message(tmp_path, frac):
    man = F.build_ros2_mcap(tmp_path / "full.mcap", chunk_size=8192)
    data = man.path.read_bytes()
    cut = int(F.mcap_data_end(man.path) * frac)
    expected = Counter(t for t, end in F.mcap_message_ends(man.path) if end <= cut and t in SELECTED)
    assert 0 < sum(expected.values()) < 250
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:cut])
    src = open_source(bad)
    got = Counter(r.topic for r in src)
    assert got == expected
    assert src.report.truncated
    assert any("cut short (truncated)" in e and "at byte" in e for e in src.report.errors)
    # topics() of a cut file comes from a scan: counts include the unselected topics too
    scanned = {t.topic: t.count for t in open_source(bad).topics()}
    all_before = Counter(t for t, end in F.mcap_message_ends(man.path) if end <= cut)
    assert {t: n for t, n in scanned.items() if n} == dict(all_before)


def test_truncated_zstd_keeps_complete_chunks(tmp_path):
    man = F.build_ros2_mcap(tmp_path / "z.mcap", compression="zstd", chunk_size=8192)
    cut = int(F.mcap_data_end(man.path) * 0.6)
    whole_chunks = Counter()
    for start, end, counts in F.mcap_chunks(man.path):
        if end <= cut:
            whole_chunks.update({t: n for t, n in counts.items() if t in SELECTED})
    bad = tmp_path / "zcut.mcap"
    bad.write_bytes(man.path.read_bytes()[:cut])
    src = open_source(bad)
    got = Counter(r.topic for r in src)
    assert src.report.truncated
    for t in SELECTED:  # all messages of complete chunks, maybe a few more from the cut chunk's blocks
        assert whole_chunks[t] <= got[t] <= man.count(t)


def test_truncated_unchunked_file(tmp_path):
    b = F.Ros2McapBuilder(tmp_path / "u.mcap", use_chunking=False)
    for i in range(50):
        b.write("/imu", "sensor_msgs/msg/Imu", F.imu_dict(i, F.T0_NS + i * F.IMU_DT_NS), F.T0_NS + i * F.IMU_DT_NS)
    ends = list(b.ends)
    b.close()
    cut = (ends[20][1] + ends[21][1]) // 2  # in the middle of message 21
    bad = tmp_path / "ucut.mcap"
    bad.write_bytes((tmp_path / "u.mcap").read_bytes()[:cut])
    src = open_source(bad)
    recs = list(src)
    assert len(recs) == 21 and recs[-1].stamp_ns == F.T0_NS + 20 * F.IMU_DT_NS
    assert src.report.truncated


def test_corrupted_chunk_is_skipped_and_counted(tmp_path):
    man = F.build_ros2_mcap(tmp_path / "full.mcap", chunk_size=8192)
    chunks = F.mcap_chunks(man.path)
    start, end, lost = chunks[len(chunks) // 2]
    data = bytearray(man.path.read_bytes())
    rng = np.random.default_rng(7)
    mid = (start + end) // 2
    data[mid:mid + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    src = open_source(bad)
    got = Counter(r.topic for r in src)
    expected = Counter({t: man.count(t) - lost.get(t, 0) for t in SELECTED})
    assert got == expected
    assert src.report.skipped["damaged_chunk"] == 1
    assert any(f"chunk at byte {start}" in e for e in src.report.errors)
    assert not src.report.truncated


def test_destroyed_chunk_header_resyncs_on_inner_records(tmp_path):
    man = F.build_ros2_mcap(tmp_path / "full.mcap", chunk_size=8192)
    chunks = F.mcap_chunks(man.path)
    start, _end, _lost = chunks[len(chunks) // 2]
    data = bytearray(man.path.read_bytes())
    data[start:start + 49] = b"\xff" * 49  # opcode, length and the whole chunk header
    bad = tmp_path / "hdr.mcap"
    bad.write_bytes(bytes(data))
    src = open_source(bad)
    got = Counter(r.topic for r in src)
    # the uncompressed chunk's inner records are intact and found again: nothing is lost
    assert got == Counter({t: man.count(t) for t in SELECTED})
    assert any(f"damaged record at byte {start}" in e for e in src.report.errors)


def test_random_bytes_in_compressed_file(tmp_path):
    man = F.build_ros2_mcap(tmp_path / "z.mcap", compression="zstd", chunk_size=8192)
    data = bytearray(man.path.read_bytes())
    rng = np.random.default_rng(11)
    at = F.mcap_data_end(man.path) // 2
    data[at:at + 2048] = rng.integers(0, 256, 2048, dtype=np.uint8).tobytes()
    bad = tmp_path / "zbad.mcap"
    bad.write_bytes(bytes(data))
    before = Counter()
    for start, end, counts in F.mcap_chunks(man.path):
        if end <= at:
            before.update({t: n for t, n in counts.items() if t in SELECTED})
    src = open_source(bad)
    got = Counter(r.topic for r in src)
    assert src.report.errors
    for t in SELECTED:
        assert before[t] <= got[t] <= man.count(t)


# ------------------------------------------------------------------------------------------
# Per-message damage: duplicates, out of order, time jump, undecodable
# ------------------------------------------------------------------------------------------

def test_stamp_damage_is_skipped_and_counted(tmp_path):
    b = F.Ros2McapBuilder(tmp_path / "stamps.mcap")
    stamps = []
    for i in range(200):
        s = F.T0_NS + i * F.IMU_DT_NS + (2_000_000_000 if i >= 150 else 0)  # 2 s jump before sample 150
        stamps.append(s)
        b.write("/imu", "sensor_msgs/msg/Imu", F.imu_dict(i, s), s)
        if i == 10:  # the same stamp again
            b.write("/imu", "sensor_msgs/msg/Imu", F.imu_dict(999, s), s)
        if i == 140:  # stamped 0.8 s in the past: older than what the 0.5 s window has released
            b.write("/imu", "sensor_msgs/msg/Imu", F.imu_dict(998, s - 800_000_000), s)
        if i in (20, 40, 60):  # scans logged 0.1 s after their stamp; the second one is cut short
            k = i // 20 - 1
            cloud = dict(F.ouster_cloud(k, s - 99_000_000))
            if k == 1:
                cloud["data"] = cloud["data"][: len(cloud["data"]) // 2]  # declares 40 points, holds 20
            b.write("/lidar", "sensor_msgs/msg/PointCloud2", cloud, s)
    b.close()
    src = open_source(tmp_path / "stamps.mcap")
    recs = list(src)
    imu = [r for r in recs if isinstance(r, ImuSample)]
    assert [r.stamp_ns for r in imu] == stamps
    np.testing.assert_allclose(imu[10].gyro_rad_s, F.imu_values(10)[0])  # the first of the duplicates kept
    assert len([r for r in recs if isinstance(r, LidarScan)]) == 2
    sk = src.report.skipped
    assert sk["duplicate_stamp"] == 1 and sk["out_of_order"] == 1 and sk["undecodable"] == 1
    assert src.report.repaired["time_jump"] == 1
    assert any("time jump of 2.005 s on /imu" in w for w in src.report.warnings)
    assert sum(e.startswith("/lidar:") for e in src.report.errors) == 1


# ------------------------------------------------------------------------------------------
# Shared machinery
# ------------------------------------------------------------------------------------------

def _imu(t: int, topic: str = "/imu") -> ImuSample:
    return ImuSample(t, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81], topic)


def test_time_order_buffer_window_and_bound():
    rep = DamageReport()
    buf = TimeOrderBuffer(DamageLog(rep), window_ns=100, max_records=3)
    out = []
    for t in (50, 10, 30, 200, 20):  # 20 arrives after 200-100=100 was released past: dropped
        out += buf.push(_imu(t))
    out += buf.flush()
    assert [r.stamp_ns for r in out] == [10, 30, 50, 200]
    assert rep.skipped == Counter({"out_of_order": 1})
    rep2 = DamageReport()
    buf2 = TimeOrderBuffer(DamageLog(rep2), window_ns=10**12, max_records=3)
    released = [len(buf2.push(_imu(t))) for t in range(10)]
    assert released == [0, 0, 0, 1, 1, 1, 1, 1, 1, 1]  # never more than 3 held


def test_duplicates_are_per_topic():
    rep = DamageReport()
    buf = TimeOrderBuffer(DamageLog(rep), window_ns=100)
    out = buf.push(_imu(5, "/a")) + buf.push(_imu(5, "/b")) + buf.push(_imu(5, "/a")) + buf.flush()
    assert [(r.topic, r.stamp_ns) for r in out] == [("/a", 5), ("/b", 5)]
    assert rep.skipped == Counter({"duplicate_stamp": 1})


def test_select_topics_prefers_most_messages_then_name():
    stats = [TopicStats("/cam1", "sensor_msgs/msg/Image", 20), TopicStats("/cam0", "sensor_msgs/msg/Image", 20),
             TopicStats("/imu_slow", "sensor_msgs/msg/Imu", 10), TopicStats("/imu", "sensor_msgs/msg/Imu", 200)]
    rep = DamageReport()
    assert select_topics(stats, report=rep) == {"camera": "/cam0", "imu": "/imu"}
    assert len(rep.warnings) == 2
    assert select_topics(stats, roles=("lidar",), report=rep) == {}
    assert any("no lidar topic found" in w for w in rep.warnings)


def test_parse_values():
    assert parse_value("[1, 2]") == [1, 2]
    assert parse_value("9.81") == 9.81
    assert parse_value("a: 1\nb: [2, 3]") == {"a": 1, "b": [2, 3]}
    assert parse_value("plain words") == "plain words"
    assert parse_value("{broken") == "{broken"
    assert parse_calibration_values({"json": '{"T_IL": [[1]]}'}) == {"T_IL": [[1]]}
    assert parse_calibration_values({"x": "1", "y": "name"}) == {"x": 1, "y": "name"}
