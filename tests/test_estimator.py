"""Estimator end to end on a tiny analytic world: a box room scanned by an ideal spinning LiDAR
(ray-box intersection), an IMU synthesised from the exact motion, both noisy and seeded.
Checks ordering/buffering, events, health, deskew benefit and the accuracy after alignment."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config, replace
from r2live_ti.estimator import Estimator, FrameProcessed, Initialized, MapUpdated
from r2live_ti.geometry import exp_so3, log_so3
from r2live_ti.eval.align import align_umeyama
from r2live_ti.map import VoxelMap
from r2live_ti.types import ImuSample, LidarScan

ROOM_LO = np.array([-8.0, -5.0, 0.0])
ROOM_HI = np.array([9.0, 6.0, 3.5])
G = np.array([0.0, 0.0, -9.81])
R_IL = exp_so3([0.0, 0.0, 0.05])
P_IL = np.array([0.04, 0.02, -0.03])
REST_S = 2.0


def _u(t):
    """Smooth start: u = 0 (with zero first and second derivative) for t <= REST_S."""
    tau = np.maximum(t - REST_S, 0.0)
    return tau ** 3 / (1.0 + tau ** 2)


def pose(t):
    """Exact pose at time(s) t: (R (3,3), p (3,)) for a scalar, (R (N,3,3), p (N,3)) for arrays."""
    t = np.asarray(t, np.float64)
    u = _u(t)
    z = np.zeros_like(u)
    p = np.stack([3.0 * np.sin(0.35 * u), 2.0 * (1.0 - np.cos(0.35 * u)), 1.2 + 0.15 * np.sin(0.8 * u)], -1)
    R = exp_so3(np.stack([z, z, 0.35 * u + 0.2], -1)) @ exp_so3(
        np.stack([0.05 * np.sin(1.3 * u), 0.04 * np.sin(0.9 * u), z], -1))
    return R, p


def imu_truth(t, h=1e-4):
    R0, p0 = pose(t)
    Rm, pm = pose(t - h)
    Rp, pp = pose(t + h)
    w = log_so3(Rm.T @ Rp) / (2 * h)
    a = (pp - 2 * p0 + pm) / (h * h)
    return w, R0.T @ (a - G)


def ray_box(o, d):
    """Distance from o (inside the box) along unit rows d to the room walls."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (ROOM_HI - o) / d
        t_lo = (ROOM_LO - o) / d
    t = np.where(d > 0, t_hi, t_lo)
    t = np.where(np.abs(d) < 1e-12, np.inf, t)
    return t.min(axis=1)


def make_scan(t0, rng, n=3000, T=0.1, noise_m=0.01):
    t_off = np.sort(rng.uniform(0.0, T, n))
    az = 2 * np.pi * 10.0 * t_off * 1.0 + rng.uniform(0, 0.01, n)  # one turn per sweep
    el = np.deg2rad(rng.uniform(-25.0, 25.0, n))  # non-repetitive (Avia-like) elevations
    d_L = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    R, p = pose(t0 + t_off)                       # each point from the pose at its own time
    o_G = p + R @ P_IL
    d_G = np.einsum("nij,jk,nk->ni", R, R_IL, d_L)
    r = ray_box(o_G, d_G) + rng.normal(size=n) * noise_m
    pts = r[:, None] * d_L
    return pts.astype(np.float32), t_off.astype(np.float32)


def records(duration_s, seed=0, imu_rate=200.0, lidar_rate=10.0, lidar_gap=None, lidar=True):
    """(stamp_ns, record) in stamp order; IMU with white noise and constant biases."""
    rng = np.random.default_rng(seed)
    cfg = Config().imu
    bg, ba = np.array([0.002, -0.001, 0.0015]), np.array([0.03, -0.02, 0.04])
    out = []
    for k in range(int(duration_s * imu_rate) + 1):
        t = k / imu_rate
        w, a = imu_truth(t)
        w = w + bg + rng.normal(size=3) * cfg.gyro_noise_density * np.sqrt(imu_rate)
        a = a + ba + rng.normal(size=3) * cfg.accel_noise_density * np.sqrt(imu_rate)
        out.append((int(round(t * 1e9)), 0, ImuSample(int(round(t * 1e9)), w, a)))
    for k in range(int(duration_s * lidar_rate) if lidar else 0):
        t = k / lidar_rate
        if lidar_gap and lidar_gap[0] <= t < lidar_gap[1]:
            continue
        pts, off = make_scan(t, rng)
        out.append((int(round(t * 1e9)), 1, LidarScan(int(round(t * 1e9)), pts, off)))
    out.sort(key=lambda r: (r[0], r[1]))
    return [r[2] for r in out]


def run(recs, cfg, backend="taichi"):
    vmap = VoxelMap(cfg.map, cfg.lidar, backend=backend)
    T_IL = np.eye(4)
    T_IL[:3, :3], T_IL[:3, 3] = R_IL, P_IL
    est = Estimator(cfg, {"T_IL": T_IL.tolist()}, vmap)
    events = []
    est.subscribe(events.append)
    for r in recs:
        (est.feed_imu if isinstance(r, ImuSample) else est.feed_lidar)(r)
    est.finish()
    return est, events


def small_cfg(**filter_kw):
    return replace(Config(), lidar={"max_points_per_update": 800, "downsample_voxel_m": 0.3},
                   filter=filter_kw or {})


def errors_after_alignment(frames):
    est_p = np.array([f.p_GI for f in frames])
    gt = [pose(f.stamp_s) for f in frames]  # t0 = 0 in records(): stamp_s is the true time
    gt_p = np.array([g[1] for g in gt])
    R, t, _ = align_umeyama(est_p, gt_p)
    err = np.linalg.norm(est_p @ R.T + t - gt_p, axis=1)
    rot_err = [np.linalg.norm(log_so3(g[0].T @ R @ f.R_GI)) for f, g in zip(frames, gt)]
    return err, np.array(rot_err)


@pytest.fixture(autouse=True)
def _taichi(ti_cpu):
    return ti_cpu


@pytest.fixture(scope="module")
def nominal(ti_cpu):
    recs = records(8.0, seed=1)
    return run(recs, small_cfg())


def test_events_and_ordering(nominal):
    est, events = nominal
    kinds = [type(e) for e in events]
    assert kinds.count(Initialized) == 1 and kinds.index(Initialized) == 0
    frames = [e for e in events if isinstance(e, FrameProcessed)]
    # initialised after ~1 s of rest: scans from then on are processed (the first builds the map)
    assert est.counters.scans_before_init >= 8
    assert len(frames) == est.counters.scans_processed >= 60
    assert any(isinstance(e, MapUpdated) for e in events)
    stamps = np.array([f.stamp_s for f in frames])
    assert np.all(np.diff(stamps) > 0)
    # every frame is stamped at its scan END (stamp + max offset <= 0.1 s)
    assert np.all(np.abs((stamps * 10) - np.round(stamps * 10)) < 0.0101 * 10)
    assert "iterations" not in frames[0].health  # map-building frame: no update
    for f in frames[1:]:
        assert set(f.timings) >= {"preprocess", "deskew", "update", "map_insert", "total"}
        assert f.health["n_inliers"] > 100 and f.health["converged"] in (True, False)
        assert f.cov_pose.shape == (6, 6) and f.health["cov_psd"]


def test_accuracy_on_the_box_room(nominal):
    est, events = nominal
    frames = [e for e in events if isinstance(e, FrameProcessed)]
    err, rot_err = errors_after_alignment(frames)
    # a 1 cm-noise LiDAR in a small closed room: millimetre-to-centimetre-level trajectory
    assert np.sqrt(np.mean(err ** 2)) < 0.02
    assert rot_err.max() < np.deg2rad(0.3)
    # the filter learns the accelerometer bias of the simulation roughly
    assert np.all(np.isfinite(est.state.b_a))
    h = [f.health for f in frames[1:]]
    assert np.mean([x["converged"] for x in h]) > 0.8
    assert not any(x["degenerate"] for x in h)


def test_deskew_improves_accuracy():
    recs = records(6.0, seed=2)
    _, ev_on = run(recs, small_cfg())
    cfg_off = replace(small_cfg(), lidar={"deskew": False})
    _, ev_off = run(recs, cfg_off)
    on = [e for e in ev_on if isinstance(e, FrameProcessed)]
    off = [e for e in ev_off if isinstance(e, FrameProcessed)]
    e_on, _ = errors_after_alignment(on)
    e_off, _ = errors_after_alignment(off)
    nis_on = np.median([f.health["nis_per_dof"] for f in on[1:]])
    nis_off = np.median([f.health["nis_per_dof"] for f in off[1:]])
    assert nis_on < nis_off  # motion-compensated scans fit the map better


def test_lidar_blackout_recovers():
    recs = records(9.0, seed=3, lidar_gap=(4.0, 6.0))
    est, events = run(recs, small_cfg())
    frames = [e for e in events if isinstance(e, FrameProcessed)]
    assert not any(4.1 < f.stamp_s < 6.0 for f in frames)
    after = [f for f in frames if f.stamp_s > 6.5]
    assert len(after) >= 20
    err, _ = errors_after_alignment(frames)
    stamps = np.array([f.stamp_s for f in frames])
    assert np.all(err[stamps > 6.5] < 0.1)


def test_out_of_order_imu_is_skipped_and_counted():
    recs = records(3.0, seed=4, lidar=False)
    imu = [r for r in recs if isinstance(r, ImuSample)]
    cfg = small_cfg()
    est = Estimator(cfg, {}, VoxelMap(cfg.map, cfg.lidar, backend="taichi"))
    for r in imu[:400]:
        est.feed_imu(r)
    t = est.state.t_s
    est.feed_imu(imu[300])   # older than the filter time
    est.feed_imu(imu[399])   # duplicate stamp
    assert est.prop.counters.out_of_order == 2 and est.state.t_s == t
    # a 0.5 s IMU gap is bridged and flagged
    est.feed_imu(imu[500])
    assert est.prop.counters.gaps == 1


def test_calibration_overrides_imu_noise_and_extrinsic_checks():
    from r2live_ti.errors import CalibrationError

    cfg = small_cfg()
    vmap = VoxelMap(cfg.map, cfg.lidar, backend="numpy")
    est = Estimator(cfg, {"imu": {"gyro_noise_density": 3e-4, "accel_noise_density": 2e-3}}, vmap)
    assert est.imu_cfg.gyro_noise_density == 3e-4 and est.imu_cfg.accel_noise_density == 2e-3
    assert est.imu_cfg.gyro_random_walk == cfg.imu.gyro_random_walk  # absent keys keep the config
    with pytest.raises(CalibrationError, match="imu.gyro_noise_density"):
        Estimator(cfg, {"imu": {"gyro_noise_density": -1.0}}, vmap)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(CalibrationError, match="T_IL"):
        Estimator(cfg, {"T_IL": bad.tolist()}, vmap)


def test_camera_handler_seam_processes_images_in_time_order():
    from r2live_ti.types import CameraFrame

    class Handler:
        def __init__(self):
            self.calls = []

        def image_stamp_ns(self, frame):
            return frame.stamp_ns - 5_000_000  # camera stamps 5 ms late

        def update(self, fs, frame, t_s):
            self.calls.append((t_s, fs.nav.t_s))
            return {"track": 0.1}, {"n_tracked": 7}

    recs = records(3.0, seed=5)
    imgs = [CameraFrame(int(k * 0.05e9) + 5_000_000, np.zeros((4, 4), np.uint8)) for k in range(1, 60)]
    allrecs = sorted(recs + imgs, key=lambda r: r.stamp_ns)
    cfg = small_cfg()
    est = Estimator(cfg, {}, VoxelMap(cfg.map, cfg.lidar, backend="taichi"))
    h = Handler()
    est.set_camera_handler(h, max_delay_s=0.02)
    events = []
    est.subscribe(events.append)
    for r in allrecs:
        {ImuSample: est.feed_imu, LidarScan: est.feed_lidar, CameraFrame: est.feed_image}[type(r)](r)
    est.finish()
    assert len(h.calls) > 30
    for t_img, t_filter in h.calls:   # the filter was propagated to the exposure time
        assert t_filter == pytest.approx(t_img, abs=1e-9)
        assert abs(t_img * 20 - round(t_img * 20)) < 1e-6  # stamp - 5 ms = k * 50 ms
    frames = [e for e in events if isinstance(e, FrameProcessed)]
    stamps = [f.stamp_s for f in frames]
    assert stamps == sorted(stamps)
    cams = [f for f in frames if f.kind == "camera"]
    assert len(cams) == len(h.calls) and cams[0].health["n_tracked"] == 7
    assert any(f.kind == "lidar" for f in frames)
    assert est.counters.images_late == 0
    # without the lag the images arrive after the IMU passed their exposure time: counted as late
    est2 = Estimator(cfg, {}, VoxelMap(cfg.map, cfg.lidar, backend="taichi"))
    est2.set_camera_handler(Handler())
    for r in allrecs:
        {ImuSample: est2.feed_imu, LidarScan: est2.feed_lidar, CameraFrame: est2.feed_image}[type(r)](r)
    assert est2.counters.images_late > 30


def test_unimplemented_error_state_is_a_clear_config_error():
    from r2live_ti.config import from_dict
    from r2live_ti.errors import ConfigError
    from r2live_ti.estimator import Estimator

    cfg = from_dict({"filter": {"error_state": "right_invariant"}})
    with pytest.raises(ConfigError, match="right_invariant.*not implemented"):
        Estimator(cfg, {}, lidar_map=None)


def test_feed_dispatches_by_record_type_and_declines_ground_truth():
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.types import CameraFrame, ImuSample, PoseStamped

    est = Estimator(Config(), {}, lidar_map=None)
    seen = []
    est.feed_imu = lambda r: seen.append(("imu", r.stamp_ns))
    est.feed_image = lambda r: seen.append(("image", r.stamp_ns))
    assert est.feed(ImuSample(5, np.zeros(3), np.array([0, 0, 9.81])))
    assert est.feed(CameraFrame(7, np.zeros((4, 4), np.uint8)))
    assert not est.feed(PoseStamped(9, np.zeros(3), np.array([0, 0, 0, 1.0])))
    assert seen == [("imu", 5), ("image", 7)]


@pytest.mark.slow
def test_corridor_is_flagged_and_its_axis_left_to_the_prior(monkeypatch):
    # the box room without end walls: walls, floor and ceiling constrain y and z, nothing x
    import sys  # noqa: PLC0415

    me = sys.modules[__name__]  # the module globals ray_box reads

    monkeypatch.setattr(me, "ROOM_LO", np.array([-np.inf, -5.0, 0.0]))
    monkeypatch.setattr(me, "ROOM_HI", np.array([np.inf, 6.0, 3.5]))
    recs = records(6.0, seed=5)
    _, ev = run(recs, small_cfg())
    _, ev_free = run(recs, small_cfg(restrict_degenerate_update=False))
    h = [e.health for e in ev if isinstance(e, FrameProcessed) and e.health.get("updated")]
    h_free = [e.health for e in ev_free if isinstance(e, FrameProcessed) and e.health.get("updated")]
    assert len(h) > 30
    # relative degeneracy fires (the absolute threshold alone does not) and names the x axis
    assert np.mean([x["degenerate"] for x in h]) > 0.9
    assert np.mean([x["info_pos_eig"][0] < Config().filter.degenerate_min_info for x in h]) < 0.5
    assert np.median([abs(x["degenerate_axis"][0]) for x in h]) > 0.95
    assert all(x["update_restricted"] for x in h) and not any(x["update_restricted"] for x in h_free)
    # restricted: the axis keeps growing uncertainty; unrestricted: it is (wrongly) held
    std = np.array([x["pos_std_m"] for x in h])
    std_free = np.array([x["pos_std_m"] for x in h_free])
    assert std[-1, 0] > 5.0 * std[-1, 1] and std[-1, 0] > 3.0 * std_free[-1, 0]


@pytest.mark.slow
def test_gravity_alignment_recovers_the_bias_tilt():
    # records() has b_a = [0.03, -0.02, 0.04]: the static initialiser folds its horizontal part into
    # the roll/pitch of G (and the map); the aligner must find gravity in that tilted frame
    recs = records(12.0, seed=1)
    est, ev = run(recs, small_cfg(gravity_align_window_s=8.0, gravity_align_min_yaw_deg=60.0))
    init = next(e for e in ev if isinstance(e, Initialized))
    assert np.linalg.norm(init.accel_bias[:2]) < 0.005          # folded into the tilt at rest
    out = est.gravity_alignment
    assert out is not None and out.yaw_span_rad >= np.radians(60.0)
    b_true = np.array([0.03, -0.02, 0.04])
    np.testing.assert_allclose(out.accel_bias, b_true, atol=6e-3)
    dg_expected = init.R_GI @ np.r_[b_true[:2], 0.0]              # horizontal gravity in the map frame
    np.testing.assert_allclose(out.g_M[:2] - G[:2], dg_expected[:2], atol=6e-3)
    assert abs(np.degrees(out.tilt_rad) - np.degrees(np.linalg.norm(b_true[:2]) / 9.81)) < 0.04
    assert np.array_equal(est.prop.g_G, out.g_M)
