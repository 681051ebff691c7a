"""Ros2McapWriter: round trips through plain mcap + mcap_ros2, determinism, atomicity, compression."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from r2live_ti.config import IoConfig
from r2live_ti.io import mcap_writer as W
from r2live_ti.io.mcap_writer import Ros2McapWriter, read_json_metadata
from r2live_ti.io.messages import DecodeContext, decode_message
from r2live_ti.types import CameraFrame, ImuSample, LidarScan, PoseStamped

T0 = 1_700_000_000_000_000_000


def make_records(seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 500
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    xyz[:, 2] = rng.uniform(-2, 2, n)
    imu = [ImuSample(T0 + i * 5_000_000, rng.normal(0, 0.1, 3), rng.normal([0, 0, 9.81], 0.1), "/imu") for i in range(20)]
    scan = LidarScan(T0 + 7_000_000, xyz, np.sort(rng.uniform(0, 0.1, n)).astype(np.float32),
                     intensity=rng.uniform(0, 255, n), ring=rng.integers(0, 32, n), topic="/lidar")
    scan_noring = LidarScan(T0 + 107_000_000, xyz[:10], np.linspace(0, 0.09, 10), topic="/lidar2")
    mono = CameraFrame(T0 + 10_000_000, rng.integers(0, 256, (24, 32), dtype=np.uint8), "mono8", "/cam")
    rgb = CameraFrame(T0 + 60_000_000, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), "rgb8", "/cam_rgb")
    q = np.array([0.1, -0.2, 0.3, 0.9])
    truth = PoseStamped(T0 + 20_000_000, [1.0, -2.0, 0.5], q / np.linalg.norm(q), v_GI=[0.3, -0.1, 0.05],
                        gyro_bias=[1e-3, -2e-3, 3e-3], accel_bias=[0.01, 0.02, -0.03], topic="/ground_truth")
    pose = PoseStamped(T0 + 30_000_000, [3.0, 2.0, 1.0], [0, 0, 0, 1], topic="/pose")
    return imu, scan, scan_noring, mono, rgb, truth, pose


def write_all(path, compression="zstd", seed=0):
    imu, scan, scan_noring, mono, rgb, truth, pose = make_records(seed)
    with Ros2McapWriter(path, compression=compression) as w:
        for s in imu:
            w.write("/imu", s, "imu")
        w.write("/lidar", scan, "lidar")
        w.write("/lidar2", scan_noring)
        w.write("/cam", mono, "cam")
        w.write("/cam_rgb", rgb)
        w.write("/cam/compressed", rgb, image_format="png")
        w.write("/ground_truth", truth, "world")
        w.write("/pose", pose)
        w.add_json_metadata("calibration", {"T_IL": np.eye(4).tolist(), "gravity_m_s2": 9.81})
        w.add_metadata("faults", {"b": "2", "a": "1"})
    return imu, scan, scan_noring, mono, rgb, truth, pose


def read_all(path):
    ctx = DecodeContext(IoConfig())
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, _msg, decoded in reader.iter_decoded_messages(log_time_order=True):
            rec = decode_message(schema.name, decoded, channel.topic, ctx=ctx)
            if rec is not None:
                out.setdefault(channel.topic, []).append(rec)
    return out, meta, header, ctx


def test_round_trip_every_record_type(tmp_path):
    path = tmp_path / "rt.mcap"
    imu, scan, scan_noring, mono, rgb, truth, pose = write_all(path)
    out, meta, header, ctx = read_all(path)
    assert header.profile == "ros2" and header.library == W.LIBRARY
    assert len(out["/imu"]) == 20
    for a, b in zip(imu, out["/imu"]):
        assert a.stamp_ns == b.stamp_ns and b.topic == "/imu"
        np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
        np.testing.assert_array_equal(a.accel_m_s2, b.accel_m_s2)
    (s,) = out["/lidar"]
    assert s.stamp_ns == scan.stamp_ns and not s.time_synthesised
    np.testing.assert_array_equal(s.points_xyz, scan.points_xyz)
    np.testing.assert_array_equal(s.intensity, scan.intensity)
    np.testing.assert_array_equal(s.ring, scan.ring)
    np.testing.assert_allclose(s.time_offset_s, scan.time_offset_s, atol=1e-9)  # u32 ns quantisation
    (s2,) = out["/lidar2"]
    assert s2.ring is None
    np.testing.assert_allclose(s2.time_offset_s, scan_noring.time_offset_s, atol=1e-9)
    (m,) = out["/cam"]
    assert m.encoding == "mono8" and m.stamp_ns == mono.stamp_ns
    np.testing.assert_array_equal(m.image, mono.image)
    for topic in ("/cam_rgb", "/cam/compressed"):  # raw and PNG are lossless
        (c,) = out[topic]
        assert c.encoding == "rgb8"
        np.testing.assert_array_equal(c.image, rgb.image)
    (g,) = out["/ground_truth"]
    assert g.stamp_ns == truth.stamp_ns
    np.testing.assert_allclose(g.p_GI, truth.p_GI)
    np.testing.assert_allclose(g.quat_GI_xyzw, truth.quat_GI_xyzw, atol=1e-15)
    np.testing.assert_allclose(g.v_GI, truth.v_GI, atol=1e-14)
    np.testing.assert_array_equal(g.gyro_bias, truth.gyro_bias)
    np.testing.assert_array_equal(g.accel_bias, truth.accel_bias)
    (p,) = out["/pose"]
    assert p.v_GI is None and p.gyro_bias is None
    assert "/ground_truth/bias" not in out  # absorbed into the truth pose
    assert read_json_metadata(meta["calibration"]) == {"T_IL": np.eye(4).tolist(), "gravity_m_s2": 9.81}
    assert meta["faults"] == {"a": "1", "b": "2"}
    assert ctx.report.skipped == {} and ctx.report.warnings == []


def test_identical_input_gives_identical_bytes(tmp_path):
    digests = []
    for name in ("a.mcap", "b.mcap"):
        write_all(tmp_path / name)
        digests.append(hashlib.sha256((tmp_path / name).read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    write_all(tmp_path / "c.mcap", seed=1)
    assert hashlib.sha256((tmp_path / "c.mcap").read_bytes()).hexdigest() != digests[0]


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_compressions_readable(tmp_path, compression):
    if compression is not None and compression not in W.available_compression():
        pytest.skip(f"{compression} not installed")
    path = tmp_path / "c.mcap"
    _, scan, *_ = write_all(path, compression=compression)
    out, *_ = read_all(path)
    np.testing.assert_array_equal(out["/lidar"][0].points_xyz, scan.points_xyz)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert {c.compression for c in chunks} == {"" if compression is None else compression}


def test_missing_codec_falls_back(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(W._mcap_writer, "zstandard", None)
    w = Ros2McapWriter(tmp_path / "f.mcap", compression="zstd")
    w.write("/imu", ImuSample(T0, [0, 0, 0], [0, 0, 9.81]))
    w.close()
    assert w.compression == ("lz4" if W._mcap_writer.lz4 is not None else None)
    assert "unavailable" in caplog.text
    out, *_ = read_all(tmp_path / "f.mcap")
    assert len(out["/imu"]) == 1
    with pytest.raises(ValueError, match="compression"):
        Ros2McapWriter(tmp_path / "g.mcap", compression="gzip")


def test_atomic_write_and_abort(tmp_path):
    path = tmp_path / "sub" / "x.mcap"
    w = Ros2McapWriter(path)
    w.write("/imu", ImuSample(T0, [0, 0, 0], [0, 0, 9.81]))
    assert not path.exists() and w.tmp_path.exists()
    w.close()
    assert path.exists() and not w.tmp_path.exists()
    w.close()  # idempotent
    size = path.stat().st_size
    with pytest.raises(RuntimeError):
        with Ros2McapWriter(path) as w2:
            w2.write("/imu", ImuSample(T0, [0, 0, 0], [0, 0, 9.81]))
            raise RuntimeError("simulated crash")
    assert path.stat().st_size == size and not w2.tmp_path.exists()  # old file untouched
    with pytest.raises(ValueError, match="closed"):
        w2.write("/imu", ImuSample(T0, [0, 0, 0], [0, 0, 9.81]))


def test_write_raw_livox_and_errors(tmp_path):
    path = tmp_path / "livox.mcap"
    pts = [{"offset_time": 1000 * i, "x": 1.0 + i, "y": 0.5, "z": -0.25, "reflectivity": i, "tag": 0, "line": i % 4}
           for i in range(6)]
    sec, nsec = divmod(T0, 10**9)
    msg = {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "livox"}, "timebase": T0 + 200,
           "point_num": 6, "lidar_id": 1, "rsvd": [0, 0, 0], "points": pts}
    with Ros2McapWriter(path) as w:
        w.write_raw("/livox/lidar", "livox_ros_driver2/msg/CustomMsg", msg, T0)
        with pytest.raises(ValueError, match="already carries"):
            w.write_raw("/livox/lidar", "sensor_msgs/msg/Imu", {}, T0)
        with pytest.raises(ValueError, match="negative"):
            w.write_raw("/x", "sensor_msgs/msg/Imu", {}, -1)
        with pytest.raises(TypeError, match="must be str"):
            w.add_metadata("bad", {"k": 1})
    out, *_ = read_all(path)
    (scan,) = out["/livox/lidar"]
    np.testing.assert_array_equal(scan.points_xyz[:, 0], 1.0 + np.arange(6))
    np.testing.assert_allclose(scan.time_offset_s, (200 + 1000 * np.arange(6)) * 1e-9, rtol=1e-6)
    np.testing.assert_array_equal(scan.ring, np.arange(6) % 4)


def test_cdr_also_readable_by_rosbags(tmp_path):
    """A second, independent CDR decoder (rosbags) reads our messages into the same records."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "r.mcap"
    _, scan, *_ = write_all(path)
    ctx = DecodeContext(IoConfig())
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/lidar", "/ground_truth"]):
            obj = ts.deserialize_cdr(message.data, schema.name)
            rec = decode_message(schema.name, obj, channel.topic, ctx=ctx)
            if channel.topic == "/lidar":
                np.testing.assert_array_equal(rec.points_xyz, scan.points_xyz)
                np.testing.assert_array_equal(rec.ring, scan.ring)
            else:
                assert isinstance(rec, PoseStamped) and rec.v_GI is not None
