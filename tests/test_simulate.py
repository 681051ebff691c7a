"""simulate(): the MCAP file read back with the plain mcap reader: topics, rates, stamp order,
calibration and fault metadata, faults where requested, ground truth vs the trajectory, determinism."""
from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from r2live_ti.errors import ConfigError
from r2live_ti.sim import SCENARIOS, SensorRig, simulate
from r2live_ti.sim import recording as sim_mod

EPOCH = sim_mod.STAMP_EPOCH_NS
RIG = SensorRig()
# a 160 x 128 camera (same field of view) keeps the rendering cost of these tests small
SMALL_CAM = {"model": "pinhole", "distortion_model": "radtan", "width": 160, "height": 128,
             "intrinsics": [107.5, 107.5, 79.5, 63.5], "distortion": [-0.12, 0.02, 1e-4, -2e-4]}
SMALL_RIG = SensorRig(camera_calibration=SMALL_CAM)
FAULTS = "imu_gap:0.50-0.70,lidar_block:1.0-1.6,camera_block:2.0-2.4,time_offset:0.013"


def read(path):
    """(messages by topic: list of (log_time, decoded), metadata by name, channel types)."""
    by_topic: dict[str, list] = {}
    order = []
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: json.loads(m.metadata["json"]) for m in r.iter_metadata()}
        summary = r.get_summary()
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for _, ch, msg, dec in r.iter_decoded_messages(log_time_order=False):
            by_topic.setdefault(ch.topic, []).append((msg.log_time, dec))
            order.append(msg.log_time)
    return by_topic, meta, types, np.array(order, np.int64)


def stamp(dec) -> int:
    return dec.header.stamp.sec * 1_000_000_000 + dec.header.stamp.nanosec


@pytest.fixture(scope="module")
def faulty(ti_cpu, tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "demo_faults.mcap"
    summary = simulate("demo", path, seed=0, duration_s=3.0, faults=FAULTS, rig=SMALL_RIG)
    return path, summary, read(path)


def test_topics_types_and_rates(faulty):
    path, summary, (msgs, meta, types, order) = faulty
    assert types == {"/imu": "sensor_msgs/msg/Imu", "/lidar": "sensor_msgs/msg/PointCloud2",
                     "/camera/image": "sensor_msgs/msg/Image", "/ground_truth": "nav_msgs/msg/Odometry",
                     "/ground_truth/bias": "geometry_msgs/msg/TwistStamped"}
    assert np.all(np.diff(order) >= 0)  # written in stamp order
    assert len(msgs["/ground_truth"]) == 600 == len(msgs["/ground_truth/bias"])  # 200 Hz x 3 s, no gaps
    assert len(msgs["/imu"]) == 600 - 40  # 0.2 s gap at 200 Hz
    # scans start at 0.0123 + 0.1 j and must end by 3 s: j = 0..28; 1.0-1.6 blocks j = 9..15
    assert len(msgs["/lidar"]) == 29 - 7
    assert len(msgs["/camera/image"]) == 60  # 20 Hz x 3 s (blocked frames are still published)
    assert summary["imu_messages"] == len(msgs["/imu"]) and summary["duration_s"] == 3.0
    for _, m in msgs["/imu"] + msgs["/ground_truth"] + msgs["/lidar"] + msgs["/camera/image"]:
        assert m.header.frame_id
    cloud = msgs["/lidar"][0][1]
    assert [f.name for f in cloud.fields][:5] == ["x", "y", "z", "intensity", "t"]
    assert cloud.width > 5000  # an Avia-like sweep indoors


def test_calibration_round_trips_through_metadata(faulty):
    _, _, (_, meta, _, _) = faulty
    cal = meta["calibration"]
    np.testing.assert_allclose(np.array(cal["T_IL"])[:3, :3], RIG.R_IL, atol=1e-15)
    np.testing.assert_allclose(np.array(cal["T_IL"])[:3, 3], [0.04, 0.02, -0.03], atol=1e-15)
    np.testing.assert_allclose(np.array(cal["T_IC"])[:3, :3], RIG.R_IC, atol=1e-15)
    np.testing.assert_allclose(np.array(cal["T_IC"])[:3, 3], RIG.p_IC, atol=1e-15)
    # camera looks forward: z_C along x_I (to within the small mounting rotation)
    assert np.array(cal["T_IC"])[0, 2] > 0.99
    assert cal["camera_time_offset_s"] == 0.013
    for k, v in SMALL_CAM.items():
        assert cal["camera"][k] == v
    assert cal["imu"]["gyro_noise_density"] == pytest.approx(math.radians(0.014))
    assert cal["imu"]["rate_hz"] == 200.0 and cal["gravity_m_s2"] == 9.81
    assert cal["topics"] == {"imu": "/imu", "lidar": "/lidar", "camera": "/camera/image",
                             "ground_truth": "/ground_truth"}
    f = meta["faults"]
    assert f["lidar_block"] == [[1.0, 1.6]] and f["camera_block"] == [[2.0, 2.4]]
    assert f["imu_gap"] == [[0.5, 0.7]] and f["time_offset_s"] == 0.013
    sim = meta["simulation"]
    assert sim["scenario"] == "demo" and sim["seed"] == 0 and sim["counts"]["/imu"] == 560


def test_faults_appear_where_requested(faulty):
    _, _, (msgs, _, _, _) = faulty
    imu_t = (np.array([stamp(m) for _, m in msgs["/imu"]]) - EPOCH) * 1e-9
    assert not np.any((imu_t >= 0.5 - 1e-9) & (imu_t < 0.7 - 1e-9))
    assert np.any(np.abs(imu_t - 0.495) < 1e-6) and np.any(np.abs(imu_t - 0.7) < 1e-6)
    gt_t = (np.array([stamp(m) for _, m in msgs["/ground_truth"]]) - EPOCH) * 1e-9
    assert np.sum((gt_t >= 0.5) & (gt_t < 0.7 - 1e-9)) == 40  # truth continues through the gap
    for _, m in msgs["/lidar"]:
        t0 = (stamp(m) - EPOCH) * 1e-9
        assert t0 + 0.1 < 1.0 or t0 > 1.6  # no sweep touches the blocked window
    # camera stamps are late by exactly 13 ms: stamp = 7.1 ms + 50 ms j + 13 ms
    cam = msgs["/camera/image"]
    rel = np.array([stamp(m) for _, m in cam]) - EPOCH - 7_100_000 - 13_000_000
    assert np.all(rel % 50_000_000 == 0)
    mean = np.array([np.frombuffer(bytes(m.data), np.uint8).mean() for _, m in cam])
    true_t = (rel + 7_100_000) / 1e9
    blocked = (true_t >= 2.0) & (true_t < 2.4)
    assert blocked.sum() == 8
    assert mean[blocked].max() < 5.0 and mean[~blocked].min() > 20.0


def test_ground_truth_matches_the_trajectory_and_imu_reads_gravity_at_rest(faulty):
    from r2live_ti.geometry import quat_xyzw_to_rot
    from r2live_ti.sim.trajectory import build_trajectory
    from r2live_ti.sim.world import build_world

    _, _, (msgs, _, _, _) = faulty
    traj = build_trajectory(build_world("demo", 0).waypoints, SCENARIOS["demo"].motion, seed=0,
                            clearance_fn=build_world("demo", 0).min_distance)
    odo = msgs["/ground_truth"][::37]
    t = (np.array([stamp(m) for _, m in odo]) - EPOCH) * 1e-9
    st = traj.evaluate(t)
    for k, (_, m) in enumerate(odo):
        p = m.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], st.p_GI[k], atol=1e-12)
        q = m.pose.pose.orientation
        np.testing.assert_allclose(quat_xyzw_to_rot([q.x, q.y, q.z, q.w]), st.R_GI[k], atol=1e-12)
        w = m.twist.twist.angular
        np.testing.assert_allclose([w.x, w.y, w.z], st.omega_I[k], atol=1e-12)
        v = m.twist.twist.linear  # body frame
        np.testing.assert_allclose(st.R_GI[k] @ [v.x, v.y, v.z], st.v_G[k], atol=1e-12)
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                    for _, m in msgs["/imu"][:100]])  # first 0.5 s: at rest
    assert np.linalg.norm(acc.mean(0)) == pytest.approx(9.81, abs=0.1)
    assert acc.mean(0)[2] > 9.7


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(ti_cpu, tmp_path):
    kw = dict(duration_s=0.6, faults="jitter:0.001", rig=SMALL_RIG)
    digests = []
    for i, seed in enumerate((3, 3, 4)):
        p = tmp_path / f"run{i}.mcap"
        simulate("demo", p, seed=seed, **kw)
        digests.append(hashlib.sha256(p.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    assert digests[0] != digests[2]


def test_writer_thread_gives_the_same_bytes_and_codec_choice(ti_cpu, tmp_path):
    kw = dict(seed=1, duration_s=0.5, rig=SMALL_RIG)
    a, b = tmp_path / "threaded.mcap", tmp_path / "inline.mcap"
    sa = simulate("demo", a, writer_thread=True, **kw)
    sb = simulate("demo", b, writer_thread=False, **kw)
    assert a.read_bytes() == b.read_bytes()
    assert sa["compression"] == sb["compression"] == "lz4"  # "auto" with raw images
    with open(a, "rb") as f:
        chunks = {c.compression for c in make_reader(f).get_summary().chunk_indexes}
    assert chunks == {"lz4"}
    assert simulate("demo", tmp_path / "z.mcap", camera=False, duration_s=0.3)["compression"] == "zstd"
    st = sa["timings"]
    assert set(st) == {"imu+truth", "lidar", "camera", "write"}
    assert all(v["cpu_total_s"] >= 0 and v["count"] > 0 for v in st.values())
    assert sa["cpu_s"] > 0 and sa["realtime_factor"] > 0


@pytest.mark.parametrize("threaded", [True, False])
def test_an_error_while_writing_reaches_the_caller_and_leaves_no_file(ti_cpu, tmp_path, monkeypatch, threaded):
    from r2live_ti.io.mcap_writer import Ros2McapWriter

    calls = {"n": 0}
    original = Ros2McapWriter.write

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 50:
            raise OSError("disk full (simulated)")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Ros2McapWriter, "write", failing)
    p = tmp_path / "broken.mcap"
    with pytest.raises(OSError, match="disk full"):
        simulate("demo", p, duration_s=1.0, rig=SMALL_RIG, writer_thread=threaded)
    assert not p.exists() and not (tmp_path / "broken.mcap.tmp").exists()


def test_jitter_spinning_lidar_and_no_camera(ti_cpu, tmp_path):
    p = tmp_path / "velo.mcap"
    summary = simulate("demo", p, duration_s=1.0, lidar="velodyne32", camera=False, faults="jitter:0.0005")
    msgs, meta, types, order = read(p)
    assert "/camera/image" not in types and "camera" not in meta["calibration"]["topics"]
    assert meta["calibration"]["lidar"]["model"] == "velodyne32"
    assert np.all(np.diff(order) >= 0)
    imu = np.array([stamp(m) for _, m in msgs["/imu"]]) - EPOCH
    dev = (imu - np.rint(imu / 5e6) * 5e6) * 1e-9
    assert 0.0004 < dev.std() < 0.0006 and np.abs(dev).max() <= 4 * 0.0005 + 1e-9
    gt = np.array([stamp(m) for _, m in msgs["/ground_truth"]]) - EPOCH
    assert np.all(gt % 5_000_000 == 0)  # truth is not jittered
    cloud = msgs["/lidar"][0][1]
    assert "ring" in [f.name for f in cloud.fields]
    assert summary["camera_messages"] == 0 and summary["lidar_messages"] == len(msgs["/lidar"])


def test_compressed_images_and_start_moving(ti_cpu, tmp_path):
    import cv2

    p = tmp_path / "moving.mcap"
    simulate("demo", p, duration_s=0.5, compressed_images=True, start_moving=True)
    msgs, meta, types, _ = read(p)
    assert types["/camera/image/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert meta["calibration"]["topics"]["camera"] == "/camera/image/compressed"
    img = cv2.imdecode(np.frombuffer(bytes(msgs["/camera/image/compressed"][0][1].data), np.uint8),
                       cv2.IMREAD_UNCHANGED)
    assert img.shape == (512, 640, 3) and img.std() > 5.0  # the default camera
    cam = meta["calibration"]["camera"]
    assert (cam["width"], cam["height"]) == (640, 512) and cam["distortion_model"] == "radtan"
    v = msgs["/ground_truth"][0][1].twist.twist.linear
    assert math.hypot(v.x, v.y) > 0.9  # already walking at t = 0


@pytest.mark.slow
def test_aggressive_gyro_exceeds_250_deg_s_in_the_file(ti_cpu, tmp_path):
    p = tmp_path / "shake.mcap"
    summary = simulate("aggressive", p, duration_s=5.0, camera=False)
    msgs, _, _, _ = read(p)
    gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in msgs["/imu"]])
    assert np.degrees(np.linalg.norm(gyro, axis=1)).max() > 250.0
    assert summary["peak_rate_deg_s"] > 250.0


def test_bad_arguments_raise_before_writing(tmp_path):
    p = tmp_path / "bad.mcap"
    with pytest.raises(ConfigError, match="unknown scenario"):
        simulate("mars", p)
    with pytest.raises(ConfigError, match="unknown fault kind"):
        simulate("demo", p, faults="camera_explode:1-2")
    with pytest.raises(ConfigError, match="T0 < T1"):
        simulate("demo", p, faults="lidar_block:5-3")
    with pytest.raises(ConfigError, match="unknown lidar"):
        simulate("demo", p, lidar="hdl64")
    assert not p.exists()


def test_fault_spec_parsing():
    from r2live_ti.sim.faults import parse_faults

    f = parse_faults(" camera_block:5-8, lidar_block:12-15,lidar_block:2-3, time_offset:-0.01,jitter:0.0005")
    assert [(w.start_s, w.end_s) for w in f.lidar_block] == [(2.0, 3.0), (12.0, 15.0)]
    assert f.time_offset_s == -0.01 and f.jitter_s == 0.0005
    assert parse_faults(f.to_spec()) == f
    assert f.camera_blocked(5.0) and not f.camera_blocked(8.0)
    assert f.lidar_blocked(11.95, 12.05) and not f.lidar_blocked(11.8, 11.9)
    assert parse_faults("").empty and parse_faults(None).empty
    for bad, msg in [("jitter:1", "jitter"), ("time_offset:0.1,time_offset:0.2", "twice"),
                     ("imu_gap:abc-2", "not a number"), ("imu_gap:3", "window"), ("lidar_block", "argument")]:
        with pytest.raises(ConfigError, match=msg):
            parse_faults(bad)


def test_lidar_points_lie_on_the_world_at_their_own_ground_truth_pose(faulty):
    """End-to-end frame check: PointCloud2 points (L) -> T_IL from the metadata -> per-point pose
    from the ground truth at stamp + t -> on a world surface (within the 2 cm range noise)."""
    from r2live_ti.sim.trajectory import build_trajectory
    from r2live_ti.sim.world import build_world

    _, _, (msgs, meta, _, _) = faulty
    world = build_world("demo", 0)
    traj = build_trajectory(world.waypoints, SCENARIOS["demo"].motion, seed=0, clearance_fn=world.min_distance)
    T_IL = np.array(meta["calibration"]["T_IL"])
    for _, cloud in msgs["/lidar"][-3:]:  # the platform is walking by now
        arr = np.frombuffer(bytes(cloud.data), np.dtype({"names": ["x", "y", "z", "t"],
                                                         "formats": ["<f4", "<f4", "<f4", "<u4"],
                                                         "offsets": [0, 4, 8, 16], "itemsize": cloud.point_step}))
        p_L = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)[::20]
        t = (stamp(cloud) - EPOCH + arr["t"][::20].astype(np.int64)) / 1e9
        R_GI, p_GI = traj.pose(t)
        p_I = p_L @ T_IL[:3, :3].T + T_IL[:3, 3]
        p_G = np.einsum("mij,mj->mi", R_GI, p_I) + p_GI
        d = world.min_distance(p_G)
        assert np.median(d) < 0.02 and np.percentile(d, 90) < 0.04
        # a wrong extrinsic (e.g. dropping p_IL) is visible at this level
        d_bad = world.min_distance(np.einsum("mij,mj->mi", R_GI, p_L) + p_GI)
        assert np.median(d_bad) > np.median(d) + 0.005
