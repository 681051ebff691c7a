"""inspect(): the description dict; convert(): output readable by plain mcap + mcap_ros2."""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import fixtures_io as F
from r2live_ti.errors import DatasetError
from r2live_ti.io.convert import convert
from r2live_ti.io.inspect import inspect
from r2live_ti.io.sources import base, open_source
from r2live_ti.types import ImuSample, LidarScan, TopicInfo


@pytest.fixture(autouse=True)
def _quiet_logs(caplog):
    caplog.set_level(logging.CRITICAL, logger="r2live_ti")


@pytest.fixture(scope="module")
def livox_bag(tmp_path_factory) -> F.Manifest:
    return F.build_ros1_livox_bag(tmp_path_factory.mktemp("bag") / "livox.bag")


@pytest.fixture(scope="module")
def ros2_mcap(tmp_path_factory) -> F.Manifest:
    return F.build_ros2_mcap(tmp_path_factory.mktemp("mcap") / "rec.mcap")


def _topics(d: dict) -> dict[str, dict]:
    return {t["topic"]: t for t in d["topics"]}


# ------------------------------------------------------------------------------------------
# inspect
# ------------------------------------------------------------------------------------------

def test_inspect_ros1_livox_bag(livox_bag):
    d = inspect(livox_bag.path)
    assert d["format"] == "rosbag1" and d["truncated"] is False and d["errors"] == []
    assert d["start_ns"] == F.T0_NS + F.IMU_LATENCY_NS  # first log time
    t = _topics(d)
    assert {k: (v["type"], v["count"], v["role"]) for k, v in t.items()} == {
        "/livox/imu": ("sensor_msgs/msg/Imu", 200, "imu"),
        "/livox/lidar": ("livox_ros_driver/msg/CustomMsg", 10, "lidar"),
        "/camera/image/compressed": ("sensor_msgs/msg/CompressedImage", 20, "camera")}
    imu, lid, cam = t["/livox/imu"], t["/livox/lidar"], t["/camera/image/compressed"]
    assert imu["rate_hz"] == pytest.approx(200.0) and lid["rate_hz"] == pytest.approx(10.0)
    assert cam["rate_hz"] == pytest.approx(20.0)
    assert imu["first_s"] == 0.0 and imu["last_s"] == pytest.approx(0.995) and imu["span_s"] == pytest.approx(0.995)
    assert lid["first_s"] == pytest.approx(0.1)  # stamp T0 + 1 ms, logged 0.1 s later, vs the first IMU log
    assert imu["accel_units"] == "g" and imu["accel_norm_median_m_s2"] == pytest.approx(9.91, abs=0.05)
    assert lid["time_field"] == "offset_time" and lid["points_per_msg_median"] == 50.0
    assert lid["point_fields"][0] == "offset_time:uint32" and lid["time_synthesised"] is False
    assert (cam["width"], cam["height"], cam["encoding"]) == (32, 24, "bgr8")
    assert any("accelerometer reports g units" in w for w in d["warnings"])
    assert d["calibration"]["topics"] == {"imu": "/livox/imu", "lidar": "/livox/lidar",
                                          "camera": "/camera/image/compressed"}


def test_inspect_ros2_mcap_fields_and_candidates(ros2_mcap):
    d = inspect(ros2_mcap.path)
    t = _topics(d)
    assert t["/ouster/points"]["time_field"] == "t" and "t:uint32" in t["/ouster/points"]["point_fields"]
    assert t["/ouster/points"]["ring_field"] == "ring" and t["/ouster/points"]["points_per_msg_median"] == 40.0
    vel = t["/velodyne_points"]
    assert vel["role"] is None and vel["candidate_role"] == "lidar"
    assert vel["time_field"] == "time" and vel["points_per_msg_median"] == 30.0
    assert t["/diagnostics"]["role"] is None and t["/diagnostics"]["count"] == 5
    assert t["/imu"]["accel_units"] == "m_s2"
    assert (t["/camera/image"]["width"], t["/camera/image"]["encoding"]) == (32, "mono8")
    assert t["/ground_truth"]["has_velocity"] is False
    assert {k: d["calibration"][k] for k in F.CALIBRATION} == F.CALIBRATION
    assert not any("accelerometer reports g units" in w for w in d["warnings"])


def test_inspect_cloud_without_time(tmp_path):
    b = F.Ros2McapBuilder(tmp_path / "notime.mcap")
    for k in range(3):
        s = F.T0_NS + k * F.LIDAR_DT_NS
        cloud = F.velodyne_cloud(k, s)
        cloud["fields"] = [f for f in cloud["fields"] if f["name"] != "time"]
        b.write("/points", "sensor_msgs/msg/PointCloud2", cloud, s)
    b.close()
    d = inspect(tmp_path / "notime.mcap")
    t = _topics(d)["/points"]
    assert t["time_field"] is None and t["time_synthesised"] is True and t["count"] == 3
    assert any("no per-point time" in w for w in d["warnings"])


def test_inspect_truncated_file(tmp_path, livox_bag):
    data = livox_bag.path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    d = inspect(cut)
    assert d["truncated"] is True and d["damage"]["truncated"] is True
    assert any("cut short" in e for e in d["errors"])
    expected = Counter(t for t, _s, end, _lt in F.ros1_message_ends(livox_bag.path) if end <= len(data) // 2)
    assert {k: v["count"] for k, v in _topics(d).items()} == dict(expected)


class _FakeSource:
    """A Source with no container fast path (like a folder source)."""

    kind = "fake"

    def __init__(self, path, **_options):
        self.path = Path(path)
        self.report = base.DamageReport()

    def topics(self):
        return [TopicInfo("/imu", "sensor_msgs/msg/Imu", 50, "imu", F.T0_NS, F.T0_NS + 49 * F.IMU_DT_NS),
                TopicInfo("/scan", "sensor_msgs/msg/PointCloud2", 2, "lidar", F.T0_NS, F.T0_NS + F.LIDAR_DT_NS)]

    def calibration(self):
        return {"gravity_m_s2": 9.81}

    def __iter__(self):
        for i in range(50):
            yield ImuSample(F.T0_NS + i * F.IMU_DT_NS, [0, 0, 0], [0, 0, 9.81], "/imu")
            if i in (0, 20):
                yield LidarScan(F.T0_NS + i * F.IMU_DT_NS, np.ones((7, 3), np.float32), np.zeros(7, np.float32),
                                topic="/scan")

    def close(self):
        pass


def test_inspect_generic_source(tmp_path):
    base.register("fake_for_tests", lambda p: Path(p).suffix == ".fakesrc", _FakeSource)
    p = tmp_path / "x.fakesrc"
    p.write_text("")
    d = inspect(p)
    t = _topics(d)
    assert d["format"] == "fake" and t["/imu"]["count"] == 50 and t["/imu"]["accel_units"] == "m_s2"
    assert t["/imu"]["rate_hz"] == pytest.approx(200.0) and t["/imu"]["samples_decoded"] == 50
    assert t["/scan"]["points_per_msg_median"] == 7.0 and t["/scan"]["time_field"] == "time_offset_s"
    assert d["calibration"] == {"gravity_m_s2": 9.81}


# ------------------------------------------------------------------------------------------
# convert
# ------------------------------------------------------------------------------------------

def _plain_read(path: Path) -> dict[str, list]:
    """Decode with the standard tools only: mcap's reader + mcap_ros2's decoder factory."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    return out


def test_convert_ros1_bag_to_mcap_read_by_plain_tools(tmp_path, livox_bag):
    out = tmp_path / "out.mcap"
    summary = convert(livox_bag.path, out)
    assert summary["counts"] == {"/livox/imu": 200, "/livox/lidar": 10, "/camera/image/compressed": 20}
    assert summary["messages"] == 230 and summary["format"] == "rosbag1"
    assert summary["damage"]["truncated"] is False
    plain = _plain_read(out)
    assert {t: len(v) for t, v in plain.items()} == summary["counts"]
    assert {v[0][0] for v in plain.values()} == {"sensor_msgs/msg/Imu", "sensor_msgs/msg/PointCloud2",
                                                 "sensor_msgs/msg/Image"}
    name, log_ns, imu = plain["/livox/imu"][7]
    gyro, accel = F.imu_values(7)
    assert log_ns == F.T0_NS + 7 * F.IMU_DT_NS  # log time = record stamp
    np.testing.assert_allclose([imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z],
                               accel, atol=1e-9)  # now in m/s^2
    _n, _l, cloud = plain["/livox/lidar"][3]
    assert [f.name for f in cloud.fields][:3] == ["x", "y", "z"] and cloud.width == 50
    _n, _l, img = plain["/camera/image/compressed"][0]
    assert (img.height, img.width, img.encoding) == (24, 32, "bgr8")
    # and our own reader gives back the same records
    again = [(r.topic, r.stamp_ns) for r in open_source(out)]
    assert again == [(r.topic, r.stamp_ns) for r in open_source(livox_bag.path)]
    scans = [r for r in open_source(out, roles=("lidar",))]
    np.testing.assert_allclose(scans[3].time_offset_s, np.arange(50) * 1e-3, atol=1e-9)


def test_convert_keeps_calibration_and_options(tmp_path, ros2_mcap):
    out = tmp_path / "o.mcap"
    s = convert(ros2_mcap.path, out, roles=("imu", "camera"), compressed_images=True)
    assert s["counts"] == {"/imu": 200, "/camera/image": 20}
    plain = _plain_read(out)
    assert plain["/camera/image"][0][0] == "sensor_msgs/msg/CompressedImage"
    from mcap.reader import make_reader
    from r2live_ti.io.mcap_writer import read_json_metadata
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    cal = read_json_metadata(meta["calibration"])
    assert {k: cal[k] for k in F.CALIBRATION} == F.CALIBRATION
    assert cal["topics"] == {"imu": "/imu", "camera": "/camera/image"}
    frames = [r for r in open_source(out)]
    assert len(frames) == 220


def test_convert_truncated_input(tmp_path, livox_bag):
    data = livox_bag.path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    expected = Counter(t for t, _s, end, _lt in F.ros1_message_ends(livox_bag.path) if end <= len(data) // 2)
    s = convert(cut, tmp_path / "c.mcap")
    assert s["damage"]["truncated"] is True and s["counts"] == dict(expected)
    assert {t: len(v) for t, v in _plain_read(tmp_path / "c.mcap").items()} == dict(expected)


def test_convert_refuses_to_overwrite_its_input(ros2_mcap):
    with pytest.raises(DatasetError, match="overwrite the input"):
        convert(ros2_mcap.path, ros2_mcap.path)
