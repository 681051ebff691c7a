"""Message decoders/encoders: IMU (g units), Livox CustomMsg, images, poses, biases, type names."""
from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from r2live_ti.config import IoConfig
from r2live_ti.errors import DecodeError
from r2live_ti.io import messages as M
from r2live_ti.io.messages import DecodeContext, decode_message, encode_record, normalize_type, role_of
from r2live_ti.io.schemas import livox_msg_texts, msgdef, register_livox_types
from r2live_ti.types import CameraFrame, ImuSample, LidarScan, PoseStamped

STAMP = 1_650_000_000_250_000_000


def ns(stamp_ns=STAMP, ros1=False):
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return SimpleNamespace(secs=sec, nsecs=nsec) if ros1 else SimpleNamespace(sec=sec, nanosec=nsec)


def hdr(stamp_ns=STAMP, ros1=False):
    return SimpleNamespace(stamp=ns(stamp_ns, ros1), frame_id="f")


def v3(x, y, z):
    return SimpleNamespace(x=x, y=y, z=z)


def imu_msg(accel, gyro=(0.01, -0.02, 0.03), stamp_ns=STAMP, ros1=False):
    return SimpleNamespace(header=hdr(stamp_ns, ros1), angular_velocity=v3(*gyro), linear_acceleration=v3(*accel))


# --- type names and roles ------------------------------------------------------------------------

def test_normalize_type_and_roles():
    assert normalize_type("sensor_msgs/Imu") == "sensor_msgs/msg/Imu"
    assert normalize_type("sensor_msgs/msg/Imu") == "sensor_msgs/msg/Imu"
    assert normalize_type("livox_ros_driver::msg::CustomMsg") == "livox_ros_driver/msg/CustomMsg"
    assert role_of("sensor_msgs/Imu") == "imu"
    assert role_of("sensor_msgs/PointCloud2") == "lidar"
    assert role_of("livox_ros_driver/CustomMsg") == "lidar"
    assert role_of("livox_ros_driver2/msg/CustomMsg") == "lidar"
    assert role_of("sensor_msgs/msg/CompressedImage") == "camera"
    assert role_of("nav_msgs/Odometry") == "ground_truth"
    assert role_of("geometry_msgs/msg/TransformStamped") == "ground_truth"
    assert role_of("geometry_msgs/msg/TwistStamped") is None
    assert role_of("std_msgs/msg/String") is None


def test_ignored_type_returns_none_and_malformed_raises():
    ctx = DecodeContext(IoConfig())
    assert decode_message("std_msgs/String", SimpleNamespace(data="x"), "/s", ctx=ctx) is None
    with pytest.raises(DecodeError, match=r"/imu \(sensor_msgs/msg/Imu\): malformed"):
        decode_message("sensor_msgs/Imu", SimpleNamespace(header=hdr()), "/imu", ctx=ctx)


# --- IMU -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("ros1", [False, True])
def test_imu_m_s2_decoded_unscaled(ros1):
    ctx = DecodeContext(IoConfig())
    s = decode_message("sensor_msgs/Imu", imu_msg((0.1, 0.2, 9.8), ros1=ros1), "/imu", ctx=ctx)
    assert isinstance(s, ImuSample) and s.stamp_ns == STAMP and s.topic == "/imu"
    np.testing.assert_array_equal(s.accel_m_s2, [0.1, 0.2, 9.8])
    np.testing.assert_array_equal(s.gyro_rad_s, [0.01, -0.02, 0.03])
    assert ctx.accel_scales == {"/imu": 1.0} and ctx.accel_scale == 1.0
    assert ctx.report.warnings == []


def test_imu_rosbags_ros2_object():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    sec, nsec = divmod(STAMP, 1_000_000_000)
    V = T["geometry_msgs/msg/Vector3"]
    msg = T["sensor_msgs/msg/Imu"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="i"),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=V(x=1.0, y=2.0, z=3.0),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=4.0, y=5.0, z=6.0),
        linear_acceleration_covariance=np.zeros(9))
    back = ts.deserialize_cdr(ts.serialize_cdr(msg, "sensor_msgs/msg/Imu"), "sensor_msgs/msg/Imu")
    s = decode_message("sensor_msgs/msg/Imu", back, "/imu", ctx=DecodeContext(IoConfig()))
    assert s.stamp_ns == STAMP
    np.testing.assert_array_equal(s.gyro_rad_s, [1, 2, 3])
    np.testing.assert_array_equal(s.accel_m_s2, [4, 5, 6])


def test_imu_g_units_detected_warned_and_scaled():
    ctx = DecodeContext(IoConfig(), gravity_m_s2=9.81)
    first = decode_message("sensor_msgs/Imu", imu_msg((0.01, -0.02, 1.0)), "/livox/imu", ctx=ctx)
    np.testing.assert_allclose(first.accel_m_s2, [0.0981, -0.1962, 9.81])
    later = decode_message("sensor_msgs/Imu", imu_msg((0.5, 0.0, 0.9), stamp_ns=STAMP + 5_000_000),
                           "/livox/imu", ctx=ctx)
    np.testing.assert_allclose(later.accel_m_s2, [4.905, 0.0, 8.829])
    np.testing.assert_array_equal(later.gyro_rad_s, [0.01, -0.02, 0.03])  # gyro never scaled
    assert ctx.accel_scales["/livox/imu"] == 9.81 and ctx.accel_scale == 9.81
    assert len(ctx.report.warnings) == 1
    assert "accelerometer reports g units" in ctx.report.warnings[0] and "/livox/imu" in ctx.report.warnings[0]
    # a second IMU topic in m/s^2 keeps its own decision
    other = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 9.79)), "/imu", ctx=ctx)
    np.testing.assert_array_equal(other.accel_m_s2, [0.0, 0.0, 9.79])
    assert ctx.accel_scales["/imu"] == 1.0


def test_imu_zero_first_sample_defers_decision():
    ctx = DecodeContext(IoConfig())
    z = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 0.0)), "/imu", ctx=ctx)
    np.testing.assert_array_equal(z.accel_m_s2, [0, 0, 0])
    assert "/imu" not in ctx.accel_scales
    s = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 1.0)), "/imu", ctx=ctx)
    np.testing.assert_allclose(s.accel_m_s2, [0, 0, 9.81])


@pytest.mark.parametrize("mode,expected", [("g", 9.81), ("m_s2", 1.0)])
def test_imu_units_forced_by_config(mode, expected):
    ctx = DecodeContext(IoConfig(accel_in_g=mode))
    s = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 1.0)), "/imu", ctx=ctx)
    np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, expected])
    assert ctx.report.warnings == []


def test_imu_preset_accel_scale_overrides_detection():
    ctx = DecodeContext(IoConfig(), accel_scale=2.0)
    s = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 9.81)), "/imu", ctx=ctx)
    np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, 19.62])


def test_imu_probe_disagreement_warned():
    ctx = DecodeContext(IoConfig())
    decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 2.5)), "/imu", ctx=ctx)  # looks like g
    for i in range(M.ACCEL_PROBE_SAMPLES):
        decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 9.8), stamp_ns=STAMP + i + 1), "/imu", ctx=ctx)
    assert any("unit detection may be wrong" in w for w in ctx.report.warnings)


def test_imu_non_finite_raises():
    with pytest.raises(DecodeError, match="non-finite"):
        decode_message("sensor_msgs/Imu", imu_msg((np.nan, 0.0, 9.8)), "/imu", ctx=DecodeContext(IoConfig()))


# --- Livox CustomMsg -----------------------------------------------------------------------------

def _livox_msg(ts, pkg, stamp_ns, timebase, offsets, ros1):
    T = ts.types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="livox",
                                      **({"seq": 3} if ros1 else {}))
    P = T[f"{pkg}/msg/CustomPoint"]
    pts = [P(offset_time=int(o), x=float(1 + i), y=float(-i), z=0.5, reflectivity=(10 * i) % 256, tag=16, line=i % 6)
           for i, o in enumerate(offsets)]
    return T[f"{pkg}/msg/CustomMsg"](header=header, timebase=timebase, point_num=len(pts), lidar_id=0,
                                     rsvd=np.zeros(3, np.uint8), points=pts)


@pytest.mark.parametrize("pkg,store", [("livox_ros_driver", Stores.ROS1_NOETIC),
                                       ("livox_ros_driver2", Stores.ROS2_HUMBLE)])
def test_livox_custom_msg_both_drivers(pkg, store):
    ts = get_typestore(store)
    register_livox_types(ts)
    ros1 = store == Stores.ROS1_NOETIC
    offsets = [0, 10_000, 2_500_000, 99_999_000]
    timebase = STAMP + 1_500  # first point 1.5 us after the header stamp
    msg = _livox_msg(ts, pkg, STAMP, timebase, offsets, ros1)
    name = f"{pkg}/msg/CustomMsg"
    raw = ts.serialize_ros1(msg, name) if ros1 else ts.serialize_cdr(msg, name)
    back = ts.deserialize_ros1(raw, name) if ros1 else ts.deserialize_cdr(raw, name)
    ctx = DecodeContext(IoConfig())
    scan = decode_message(f"{pkg}/CustomMsg" if ros1 else name, back, "/livox/lidar", ctx=ctx)
    assert isinstance(scan, LidarScan) and scan.stamp_ns == STAMP and not scan.time_synthesised
    np.testing.assert_allclose(scan.time_offset_s, (np.array(offsets) + 1_500) * 1e-9, rtol=1e-6)
    np.testing.assert_array_equal(scan.points_xyz[:, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(scan.points_xyz[:, 1], [0, -1, -2, -3])
    np.testing.assert_array_equal(scan.intensity, [0, 10, 20, 30])
    np.testing.assert_array_equal(scan.ring, [0, 1, 2, 3])


def test_livox_point_num_mismatch_and_far_timebase():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    register_livox_types(ts)
    msg = _livox_msg(ts, "livox_ros_driver2", STAMP, STAMP, [0, 1000], ros1=False)
    msg.point_num = 3
    with pytest.raises(DecodeError, match="point_num 3 but 2 points"):
        decode_message("livox_ros_driver2/msg/CustomMsg", msg, "/l", ctx=DecodeContext(IoConfig()))
    far = _livox_msg(ts, "livox_ros_driver2", STAMP, 0, [0, 1000, 2000], ros1=False)  # timebase never set
    ctx = DecodeContext(IoConfig())
    scan = decode_message("livox_ros_driver2/msg/CustomMsg", far, "/l", ctx=ctx)
    np.testing.assert_allclose(scan.time_offset_s, [0.0, 1e-6, 2e-6], rtol=1e-6)
    assert scan.stamp_ns == STAMP and ctx.report.repaired["livox_timebase_ignored"] == 1
    assert any("timebase" in w for w in ctx.report.warnings)


def test_livox_schema_texts_and_ros1_md5():
    texts = livox_msg_texts()
    assert set(texts) == {"livox_ros_driver/msg/CustomMsg", "livox_ros_driver/msg/CustomPoint",
                          "livox_ros_driver2/msg/CustomMsg", "livox_ros_driver2/msg/CustomPoint"}
    ts = get_typestore(Stores.ROS1_NOETIC)
    register_livox_types(ts)
    # md5 of the public livox_ros_driver/CustomMsg (as stored in real ROS1 bags)
    assert ts.generate_msgdef("livox_ros_driver/msg/CustomMsg", ros_version=1)[1] == "e4d6829bdfe657cb6c21a746c86b21a6"
    assert "uint64 timebase" in msgdef("livox_ros_driver2/msg/CustomMsg")
    with pytest.raises(KeyError, match="no message definition"):
        msgdef("nope_msgs/msg/Nothing")


# --- images --------------------------------------------------------------------------------------

def image_msg(data: np.ndarray, encoding: str, step: int | None = None, bigendian: bool = False, width=None):
    h = data.shape[0]
    raw = np.ascontiguousarray(data).view(np.uint8).reshape(h, -1)
    row = raw.shape[1]
    step = row if step is None else step
    buf = np.zeros((h, step), np.uint8)
    buf[:, :row] = raw
    w = width if width is not None else data.shape[1]
    return SimpleNamespace(header=hdr(), height=h, width=w, encoding=encoding, is_bigendian=int(bigendian),
                           step=step, data=buf.tobytes())


def dec_img(msg, ctx=None):
    return decode_message("sensor_msgs/msg/Image", msg, "/cam", ctx=ctx or DecodeContext(IoConfig()))


@pytest.mark.parametrize("enc", ["mono8", "8UC1"])
def test_image_mono8_with_step_padding(enc):
    img = np.arange(4 * 5, dtype=np.uint8).reshape(4, 5)
    f = dec_img(image_msg(img, enc, step=8))
    assert isinstance(f, CameraFrame) and f.encoding == "mono8" and f.stamp_ns == STAMP
    np.testing.assert_array_equal(f.image, img)


@pytest.mark.parametrize("bigendian", [False, True])
def test_image_mono16_scaled_to_mono8(bigendian):
    vals = np.array([[0, 255, 256, 32767], [32768, 65000, 65534, 65535]], np.uint16)
    data = vals.astype(">u2" if bigendian else "<u2")
    f = dec_img(image_msg(data, "mono16", bigendian=bigendian))
    expected = np.array([[0, 1, 1, 127], [128, 253, 255, 255]], np.uint8)  # round(v * 255 / 65535)
    np.testing.assert_array_equal(f.image, expected)
    assert f.encoding == "mono8"


def test_image_colour_encodings():
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10, 20, 30
    f = dec_img(image_msg(rgb, "rgb8"))
    assert f.encoding == "rgb8" and f.image[0, 0].tolist() == [10, 20, 30]
    f = dec_img(image_msg(rgb, "bgr8", step=11))
    assert f.encoding == "bgr8" and f.image[1, 2].tolist() == [10, 20, 30]
    f = dec_img(image_msg(rgb, "8UC3"))
    assert f.encoding == "bgr8"
    rgba = np.concatenate([rgb, np.full((2, 3, 1), 99, np.uint8)], axis=2)
    f = dec_img(image_msg(rgba, "rgba8"))
    assert f.encoding == "rgb8" and f.image.shape == (2, 3, 3) and f.image[0, 1].tolist() == [10, 20, 30]
    f = dec_img(image_msg(rgba, "bgra8"))
    assert f.encoding == "bgr8" and f.image[0, 1].tolist() == [10, 20, 30]


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_image_bayer_demosaic(pattern):
    # a flat colour R=200, G=100, B=50 mosaicked with the named 2x2 pattern
    colour = {"r": 200, "g": 100, "b": 50}
    mosaic = np.zeros((16, 16), np.uint8)
    for (dy, dx), c in zip([(0, 0), (0, 1), (1, 0), (1, 1)], pattern):
        mosaic[dy::2, dx::2] = colour[c]
    f = dec_img(image_msg(mosaic, f"bayer_{pattern}8"))
    assert f.encoding == "bgr8"
    np.testing.assert_array_equal(f.image[4:12, 4:12].reshape(-1, 3), np.tile([50, 100, 200], (64, 1)))


def test_image_truncated_unsupported_and_bad_step():
    img = np.zeros((4, 6), np.uint8)
    msg = image_msg(img, "mono8")
    msg.data = msg.data[:-1]
    with pytest.raises(DecodeError) as ei:
        dec_img(msg)
    assert "24" in str(ei.value) and "23" in str(ei.value)
    with pytest.raises(DecodeError, match="unsupported image encoding"):
        dec_img(image_msg(img, "yuv422"))
    with pytest.raises(DecodeError, match="step"):
        dec_img(image_msg(img, "mono8", width=7))


def test_compressed_png_exact_and_rgb_format_honoured():
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    ok, png = cv2.imencode(".png", bgr)
    ctx = DecodeContext(IoConfig())
    msg = SimpleNamespace(header=hdr(), format="bgr8; png compressed bgr8", data=png.tobytes())
    f = decode_message("sensor_msgs/CompressedImage", msg, "/c", ctx=ctx)
    assert f.encoding == "bgr8"
    np.testing.assert_array_equal(f.image, bgr)
    msg.format = "rgb8; png compressed bgr8"
    f = decode_message("sensor_msgs/CompressedImage", msg, "/c", ctx=ctx)
    assert f.encoding == "rgb8"
    np.testing.assert_array_equal(f.image, bgr[:, :, ::-1])
    gray = rng.integers(0, 255, (10, 12), dtype=np.uint8)
    msg = SimpleNamespace(header=hdr(), format="png", data=cv2.imencode(".png", gray)[1].tobytes())
    f = decode_message("sensor_msgs/CompressedImage", msg, "/c", ctx=ctx)
    assert f.encoding == "mono8"
    np.testing.assert_array_equal(f.image, gray)


def test_compressed_jpeg_close_and_garbage_rejected():
    yy, xx = np.mgrid[0:48, 0:64]
    bgr = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=2).astype(np.uint8)  # smooth gradient
    data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    f = decode_message("sensor_msgs/msg/CompressedImage", SimpleNamespace(header=hdr(), format="jpeg", data=data),
                       "/c", ctx=DecodeContext(IoConfig()))
    assert f.encoding == "bgr8" and f.image.shape == (48, 64, 3)
    assert np.abs(f.image.astype(int) - bgr).mean() < 2.0
    with pytest.raises(DecodeError, match="not a decodable"):
        decode_message("sensor_msgs/msg/CompressedImage", SimpleNamespace(header=hdr(), format="jpeg",
                       data=b"\xff\xd8garbage"), "/c", ctx=DecodeContext(IoConfig()))


# --- poses ---------------------------------------------------------------------------------------

YAW90 = (0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))  # x y z w


def quat(q):
    return SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3])


def test_odometry_twist_rotated_into_world():
    msg = SimpleNamespace(header=hdr(), child_frame_id="body",
                          pose=SimpleNamespace(pose=SimpleNamespace(position=v3(1.0, 2.0, 3.0), orientation=quat(YAW90))),
                          twist=SimpleNamespace(twist=SimpleNamespace(linear=v3(1.0, 0.5, 0.2), angular=v3(0, 0, 0))))
    p = decode_message("nav_msgs/Odometry", msg, "/gt", ctx=DecodeContext(IoConfig()))
    assert isinstance(p, PoseStamped) and p.stamp_ns == STAMP
    np.testing.assert_allclose(p.v_GI, [-0.5, 1.0, 0.2], atol=1e-12)  # body x -> world y
    np.testing.assert_allclose(p.p_GI, [1, 2, 3])
    np.testing.assert_allclose(p.quat_GI_xyzw, YAW90)
    assert p.gyro_bias is None


def test_pose_transform_and_covariance_pose():
    ctx = DecodeContext(IoConfig())
    ps = SimpleNamespace(header=hdr(ros1=True), pose=SimpleNamespace(position=v3(1, 1, 1), orientation=quat((0, 0, 0, 2))))
    p = decode_message("geometry_msgs/PoseStamped", ps, "/p", ctx=ctx)
    np.testing.assert_allclose(p.quat_GI_xyzw, [0, 0, 0, 1])  # normalised
    assert p.v_GI is None and p.stamp_ns == STAMP
    tf = SimpleNamespace(header=hdr(), child_frame_id="b",
                         transform=SimpleNamespace(translation=v3(4, 5, 6), rotation=quat(YAW90)))
    p = decode_message("geometry_msgs/msg/TransformStamped", tf, "/tf_gt", ctx=ctx)
    np.testing.assert_allclose(p.p_GI, [4, 5, 6])
    pc = SimpleNamespace(header=hdr(), pose=SimpleNamespace(pose=SimpleNamespace(position=v3(7, 8, 9),
                                                                                 orientation=quat(YAW90)),
                                                              covariance=[0.0] * 36))
    p = decode_message("geometry_msgs/msg/PoseWithCovarianceStamped", pc, "/amcl", ctx=ctx)
    np.testing.assert_allclose(p.p_GI, [7, 8, 9])
    bad = SimpleNamespace(header=hdr(), pose=SimpleNamespace(position=v3(1, 1, 1), orientation=quat((0, 0, 0, 0))))
    with pytest.raises(DecodeError):
        decode_message("geometry_msgs/PoseStamped", bad, "/p", ctx=ctx)


def test_bias_absorbed_and_attached_to_same_stamp_pose():
    ctx = DecodeContext(IoConfig())
    bias = SimpleNamespace(header=hdr(), twist=SimpleNamespace(linear=v3(0.1, 0.2, 0.3), angular=v3(0.01, 0.02, 0.03)))
    assert decode_message("geometry_msgs/msg/TwistStamped", bias, "/ground_truth/bias", ctx=ctx) is None
    # a TwistStamped elsewhere is just ignored
    assert decode_message("geometry_msgs/msg/TwistStamped", bias, "/cmd_vel", ctx=ctx) is None
    pose = SimpleNamespace(header=hdr(), pose=SimpleNamespace(position=v3(0, 0, 0), orientation=quat((0, 0, 0, 1))))
    p = decode_message("geometry_msgs/msg/PoseStamped", pose, "/ground_truth", ctx=ctx)
    np.testing.assert_array_equal(p.accel_bias, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(p.gyro_bias, [0.01, 0.02, 0.03])
    p2 = decode_message("geometry_msgs/msg/PoseStamped", pose, "/ground_truth", ctx=ctx)
    assert p2.gyro_bias is None  # consumed once
    merged = M.merge_biases([p2], [M.decode_bias(bias, "/ground_truth/bias")])
    np.testing.assert_array_equal(merged[0].gyro_bias, [0.01, 0.02, 0.03])


# --- encoders ------------------------------------------------------------------------------------

def test_encode_imu_and_pose_types():
    t, d = encode_record(ImuSample(STAMP, [1, 2, 3], [4, 5, 6]), "imu")
    assert t == "sensor_msgs/msg/Imu"
    assert d["orientation_covariance"][0] == -1.0 and d["header"]["frame_id"] == "imu"
    assert d["header"]["stamp"] == {"sec": STAMP // 10**9, "nanosec": STAMP % 10**9}
    assert d["linear_acceleration"] == {"x": 4.0, "y": 5.0, "z": 6.0}
    t, _ = encode_record(PoseStamped(STAMP, [0, 0, 0], [0, 0, 0, 1]))
    assert t == "geometry_msgs/msg/PoseStamped"
    t, d = encode_record(PoseStamped(STAMP, [0, 0, 0], YAW90, v_GI=[0.0, 2.0, 0.0]), "world")
    assert t == "nav_msgs/msg/Odometry" and d["child_frame_id"] == "body"
    lin = d["twist"]["twist"]["linear"]
    np.testing.assert_allclose([lin["x"], lin["y"], lin["z"]], [2.0, 0.0, 0.0], atol=1e-12)  # child frame
    with pytest.raises(TypeError):
        encode_record("not a record")


def test_encode_cloud_layout_and_negative_offsets_restamped():
    scan = LidarScan(STAMP, [[1, 2, 3], [4, 5, 6]], [-0.01, 0.02], intensity=[7, 8], ring=[1, 2])
    t, d = encode_record(scan, "lidar")
    assert t == "sensor_msgs/msg/PointCloud2"
    assert [f["name"] for f in d["fields"]] == ["x", "y", "z", "intensity", "t", "ring"]
    assert d["point_step"] == 24 and d["row_step"] == 48 and len(d["data"]) == 48
    stamp = d["header"]["stamp"]["sec"] * 10**9 + d["header"]["stamp"]["nanosec"]
    assert stamp == STAMP - 10_000_000
    t_ns = np.frombuffer(d["data"], np.dtype({"names": ["t"], "formats": ["<u4"], "offsets": [16], "itemsize": 24}))["t"]
    np.testing.assert_array_equal(t_ns, [0, 30_000_000])
    _, d = encode_record(LidarScan(STAMP, np.zeros((3, 3)), np.zeros(3)))
    assert d["point_step"] == 20 and [f["name"] for f in d["fields"]][-1] == "t"


@pytest.mark.parametrize("encoding,little", [("cdr", True), ("cdr", False), ("ros1", True)])
def test_parse_livox_raw_bytes_matches_object_decoding(encoding, little):
    ros1 = encoding == "ros1"
    pkg = "livox_ros_driver" if ros1 else "livox_ros_driver2"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    register_livox_types(ts)
    rng = np.random.default_rng(3)
    offsets = np.sort(rng.integers(0, 100_000_000, 37))
    msg = _livox_msg(ts, pkg, STAMP, STAMP + 777, offsets, ros1)
    msg.header.frame_id = "livox_frame_odd"  # 15 chars: exercises CDR alignment after the string
    name = f"{pkg}/msg/CustomMsg"
    raw = bytes(ts.serialize_ros1(msg, name) if ros1 else ts.serialize_cdr(msg, name, little_endian=little))
    parsed = M.parse_livox_custom_msg(raw, encoding)
    assert parsed.header.frame_id == "livox_frame_odd" and parsed.point_num == 37 and parsed.timebase == STAMP + 777
    a = decode_message(name, parsed, "/l", ctx=DecodeContext(IoConfig()))
    b = decode_message(name, msg, "/l", ctx=DecodeContext(IoConfig()))
    assert a.stamp_ns == b.stamp_ns == STAMP
    np.testing.assert_array_equal(a.points_xyz, b.points_xyz)
    np.testing.assert_array_equal(a.time_offset_s, b.time_offset_s)
    np.testing.assert_array_equal(a.intensity, b.intensity)
    np.testing.assert_array_equal(a.ring, b.ring)
    with pytest.raises(DecodeError, match="37 points"):
        M.parse_livox_custom_msg(raw[:-3], encoding)
    with pytest.raises(DecodeError):
        M.parse_livox_custom_msg(raw[:10], encoding)


def test_context_from_config_uses_imu_gravity():
    from r2live_ti.config import from_dict

    ctx = DecodeContext.from_config(from_dict({"imu": {"gravity_m_s2": 9.8}, "io": {"accel_in_g": "g"}}))
    s = decode_message("sensor_msgs/Imu", imu_msg((0.0, 0.0, 1.0)), "/imu", ctx=ctx)
    np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, 9.8])


def test_compressed_png16_and_grey_alpha_to_mono8():
    v16 = np.array([[0, 65535], [32768, 257]], np.uint16)
    msg = SimpleNamespace(header=hdr(), format="png", data=cv2.imencode(".png", v16)[1].tobytes())
    f = decode_message("sensor_msgs/CompressedImage", msg, "/c", ctx=DecodeContext(IoConfig()))
    assert f.encoding == "mono8"
    np.testing.assert_array_equal(f.image, [[0, 255], [128, 1]])
