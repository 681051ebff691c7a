"""Visual front end (estimator/vio.py) on a short simulated recording with ground-truth poses:
landmarks triangulate onto the true surfaces (checked by casting rays into the simulator's world),
reprojection residuals at the truth are at the pixel-noise level, one camera-only update pulls a
perturbed pose back, colour_points samples the right pixels and rejects hidden points, and the
camera time offset is applied."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config
from r2live_ti.estimator.esikf import iterated_update
from r2live_ti.estimator.state import DIM, FilterState, NavState, initial_covariance
from r2live_ti.estimator.vio import ImageProcessed, VisualFrontEnd, camera_pose, to_rgb
from r2live_ti.geometry import exp_so3, log_so3, quat_xyzw_to_rot
from r2live_ti.types import CameraFrame, PoseStamped

SEED = 11


def _interp_pose(gt: list[PoseStamped], stamp_ns: int):
    """Ground-truth (R_GI, p_GI, v_G) at stamp_ns, interpolated on SO(3) x R^3."""
    stamps = np.array([g.stamp_ns for g in gt])
    k = int(np.clip(np.searchsorted(stamps, stamp_ns) - 1, 0, len(gt) - 2))
    a, b = gt[k], gt[k + 1]
    s = (stamp_ns - a.stamp_ns) / (b.stamp_ns - a.stamp_ns)
    Ra, Rb = quat_xyzw_to_rot(a.quat_GI_xyzw), quat_xyzw_to_rot(b.quat_GI_xyzw)
    R = Ra @ exp_so3(s * log_so3(Ra.T @ Rb))
    return R, (1 - s) * a.p_GI + s * b.p_GI, (1 - s) * a.v_GI + s * b.v_GI


@pytest.fixture(scope="module")
def recording(tmp_path_factory, ti_cpu):
    from r2live_ti.io.sources import open_source
    from r2live_ti.sim import simulate

    path = tmp_path_factory.mktemp("vio") / "demo4.mcap"
    simulate("demo", path, seed=SEED, duration_s=4.0, compressed_images=True)
    src = open_source(path)
    cal = src.calibration()
    frames, gt = [], []
    for rec in src:
        if isinstance(rec, CameraFrame):
            frames.append(rec)
        elif isinstance(rec, PoseStamped):
            gt.append(rec)
    T_IC = np.asarray(cal["T_IC"], np.float64)
    t0_ns = gt[0].stamp_ns
    navs = []
    for f in frames:
        R, p, v = _interp_pose(gt, f.stamp_ns)
        navs.append(NavState(R, p, T_IC[:3, :3], T_IC[:3, 3], v, np.zeros(3), np.zeros(3),
                             (f.stamp_ns - t0_ns) * 1e-9))
    return {"cal": cal, "frames": frames, "navs": navs, "t0_ns": t0_ns}


@pytest.fixture(scope="module")
def run(recording):
    """The front end fed with ground-truth poses (no filter update)."""
    vfe = VisualFrontEnd(Config(), recording["cal"])
    rms, used, poses, tfs = [], [], {}, []
    for f, nav in zip(recording["frames"], recording["navs"]):
        tf = vfe.prepare(f, vfe.image_time_s(f, recording["t0_ns"]))
        models = vfe.models(tf, nav)
        if models:
            ne = models[0].normal_equations(nav)
            if ne is not None:
                rms.append(ne.info["rms_px"])
                used.append(models[0].n_used)
        upd = vfe.after_update(tf, nav)
        poses[upd.frame_index] = camera_pose(nav)
        tfs.append(tf)
    return {"vfe": vfe, "rms": np.array(rms), "used": np.array(used), "poses": poses, "tfs": tfs}


def test_landmarks_lie_on_the_true_surfaces(recording, run):
    from r2live_ti.sim.raycast import cast_reference
    from r2live_ti.sim.world import build_world

    vfe = run["vfe"]
    lms = [lm for lm in vfe.landmarks.landmarks.values() if lm.status == "triangulated"]
    assert len(lms) >= 50, f"only {len(lms)} landmarks triangulated in 4 s"
    # cast a ray from the camera that last saw each landmark through it: the true surface depth
    centres = np.array([run["poses"][lm.last_seen_frame][1] for lm in lms])
    P = np.array([lm.P_G for lm in lms])
    d = P - centres
    rng_m = np.linalg.norm(d, axis=1)
    hits = cast_reference(build_world("demo", SEED), centres, d, 200.0)
    err = np.abs(hits.t_m - rng_m)
    assert np.median(err) < 0.04 and np.mean(err < 0.10) > 0.85, (np.median(err), np.percentile(err, 90))


def test_reprojection_at_the_truth_is_at_the_pixel_noise_level(run):
    assert run["rms"].size >= 20 and run["used"].min() >= 8
    assert np.median(run["rms"]) <= 1.0
    vfe = run["vfe"]
    assert {"track", "visible", "models", "landmarks"} <= set(vfe.timings_ms)
    assert vfe.health["n_tracked"] > 50 and vfe.health["n_landmarks"] > 0


def test_camera_update_pulls_a_perturbed_pose_back(recording, run):
    vfe = run["vfe"]
    truth = recording["navs"][-1]
    tf = run["tfs"][-1]
    err = np.zeros(DIM)
    err[0:6] = [0.004, -0.003, 0.005, 0.05, -0.04, 0.03]
    x0 = truth.boxplus(err)
    P = initial_covariance(0.1, 0.01, 0.1, 1e-3, 0.05, 1e-4, 1e-4)
    fs = FilterState(x0, P)
    models = vfe.models(tf, x0, fs.P)
    assert models and len(models[0]) >= 20
    res = iterated_update(fs, models, max_iterations=5, eps=1e-5)
    assert res.updated and "camera" in res.first
    d0, d1 = x0.boxminus(truth)[:6], fs.nav.boxminus(truth)[:6]
    assert np.linalg.norm(d1[:3]) < 0.3 * np.linalg.norm(d0[:3])
    assert np.linalg.norm(d1[3:]) < 0.3 * np.linalg.norm(d0[3:])
    vfe.after_update(tf, fs.nav, res)
    assert vfe.health["nis_dof"] == res.nis_dof > 0 and np.isfinite(vfe.health["nis"])


def test_camera_update_holds_the_extrinsic_unless_landmarks_are_anchored(recording, run):
    """Landmarks fixed in G were positioned with the current extrinsic, so by default the camera
    update leaves R_IC / p_IC alone (camera.extrinsic_from_fixed_landmarks opts back in); with
    camera.anchor_landmarks (the calibration mode) the extrinsic is estimated."""
    from r2live_ti.config import replace
    from r2live_ti.estimator.models.camera_reproj import FULL_COLS, POSE_COLS

    vfe = run["vfe"]
    truth, tf = recording["navs"][-1], run["tfs"][-1]
    err = np.zeros(DIM)
    err[0:6] = [0.004, -0.003, 0.005, 0.05, -0.04, 0.03]
    x0 = truth.boxplus(err)
    P = initial_covariance(0.1, 0.01, 0.1, 1e-3, 0.05, 0.01, 0.01)
    cfg0, out = vfe.cfg, {}
    try:
        for name, cam in (("default", {}), ("opt_in", {"extrinsic_from_fixed_landmarks": True}),
                          ("anchored", {"anchor_landmarks": True})):
            vfe.cfg = replace(cfg0, camera=cam)
            models = vfe.models(tf, x0, P)
            fs = FilterState(x0, P)
            res = iterated_update(fs, models, max_iterations=5, eps=1e-5)
            assert res.updated, name
            ext = fs.nav.boxminus(x0)[6:12]
            out[name] = (models[0].cols.tolist(), float(np.abs(ext).max()), vfe.updates_extrinsic)
    finally:
        vfe.cfg = cfg0
    assert out["default"][0] == POSE_COLS.tolist() and out["default"][1] < 1e-12 and not out["default"][2]
    assert out["opt_in"][0] == FULL_COLS.tolist() and out["opt_in"][1] > 1e-5 and out["opt_in"][2]
    assert out["anchored"][0] == FULL_COLS.tolist() and out["anchored"][2]
    vfe.cfg = replace(cfg0, filter={"estimate_extrinsic": False}, camera={"anchor_landmarks": True})
    try:
        assert not vfe.updates_extrinsic                     # filter.estimate_extrinsic off wins
    finally:
        vfe.cfg = cfg0


def test_colour_points_samples_visible_points_and_rejects_hidden_ones(recording, run):
    vfe = run["vfe"]
    frame, nav = recording["frames"][-1], recording["navs"][-1]
    ids, P_G, _ = vfe.landmarks.positions(("triangulated",))
    R_GC, p_GC = camera_pose(nav)
    px = vfe.camera.project((P_G - p_GC) @ R_GC)
    inside = vfe.camera.in_image(px, 2.0)
    assert inside.sum() >= 10
    P_in = P_G[inside]
    behind = 2.0 * p_GC - P_in                            # mirrored through the camera centre
    hidden = p_GC + 1.5 * (P_in - p_GC)                   # farther along the same rays
    rgb, mask = vfe.colour_points(np.vstack([P_in, behind, hidden]), nav, frame.image, frame.encoding)
    n = P_in.shape[0]
    assert mask[:n].mean() > 0.9 and not mask[n:2 * n].any() and mask[2 * n:].mean() < 0.1
    uv = np.rint(px[inside]).astype(int)
    expect = to_rgb(frame.image, frame.encoding)[uv[:, 1], uv[:, 0]]
    np.testing.assert_array_equal(rgb[:n][mask[:n]], expect[mask[:n]])
    assert not rgb[n:2 * n].any()
    ev = vfe.event(run["tfs"][-1], frame)
    assert isinstance(ev, ImageProcessed) and ev.features_px.shape == (len(run["tfs"][-1]), 2)


def test_image_time_applies_the_camera_time_offset(recording):
    cal = dict(recording["cal"], camera_time_offset_s=0.012)
    vfe = VisualFrontEnd(Config(), cal)
    f = recording["frames"][3]
    t0 = recording["t0_ns"]
    assert vfe.image_time_s(f, t0) == pytest.approx((f.stamp_ns - t0) * 1e-9 - 0.012, abs=1e-12)
    assert VisualFrontEnd(Config(), recording["cal"]).image_time_s(f, t0) == pytest.approx((f.stamp_ns - t0) * 1e-9)


def test_stereo_depth_lookup_on_a_fronto_parallel_plane():
    """Fast: a textured plane 2 m ahead seen by two cameras 10 cm apart (the right image is the
    left one shifted by the 20 px disparity): stereo depths along the rays; None for other poses."""
    import cv2

    from r2live_ti.estimator.vio import StereoDepthLookup
    from r2live_ti.estimator.vision.camera_model import CameraModel
    from r2live_ti.estimator.vision.tracker import FeatureTracker

    cam = CameraModel(640, 480, 400.0, 400.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    left = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    left = cv2.normalize(left, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    right = np.roll(left, -20, axis=1)                  # u_r = u_l - f b / Z = u_l - 20
    T_r = np.eye(4)
    T_r[0, 3] = 0.1
    look = StereoDepthLookup(cam, cam, np.eye(4), T_r)
    tf = FeatureTracker(cam, Config().camera).track(0.0, left)
    keep = (tf.px[:, 0] > 50) & (tf.px[:, 0] < 600)
    assert keep.sum() > 50
    look.add_image(right, 0.0)
    look.add_image(np.zeros_like(right), 1.0)           # another time: not used for the frame at 0 s
    R_GC, p_GC = exp_so3(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0])
    n = look.prepare_frame(tf, left, R_GC, p_GC)
    assert n >= 0.9 * keep.sum()
    got, expect = [], []
    for k in np.flatnonzero(keep):
        ray = np.array([tf.xy[k, 0], tf.xy[k, 1], 1.0])
        d = look(p_GC, R_GC @ (ray / np.linalg.norm(ray)))
        if d is not None:
            got.append(d)
            expect.append(2.0 * np.linalg.norm(ray))
    assert len(got) >= 0.9 * keep.sum()
    np.testing.assert_allclose(got, expect, rtol=0.03)
    ray = np.array([tf.xy[0, 0], tf.xy[0, 1], 1.0])
    assert look(p_GC + 0.5, R_GC @ (ray / np.linalg.norm(ray))) is None       # prepared for another pose
    assert look(p_GC, R_GC @ np.array([0.3, 0.3, 1.0]) / np.linalg.norm([0.3, 0.3, 1.0])) is None  # no feature
    assert StereoDepthLookup(cam, cam, np.eye(4), T_r).prepare_frame(tf, left, R_GC, p_GC) == 0  # no right image


def test_estimator_initialize_starts_from_the_given_state():
    """Fast: initialize() starts the filter at a given state (no static initialisation): at rest,
    fed the IMU readings of that state, it stays there; misuse raises InitializationError."""
    from r2live_ti.errors import InitializationError
    from r2live_ti.estimator import Estimator
    from r2live_ti.estimator.estimator import Initialized
    from r2live_ti.types import ImuSample

    R = exp_so3(np.array([0.2, -0.1, 1.0]))
    p = np.array([3.0, -2.0, 1.5])
    nav0 = NavState(R, p, np.eye(3), np.zeros(3), np.zeros(3), np.array([0.01, 0.0, -0.02]), np.zeros(3))
    est = Estimator(Config(), {}, None, camera=False)
    events = []
    est.subscribe(events.append)
    with pytest.raises(InitializationError):
        est.initialize(nav0)                           # no time reference yet
    with pytest.raises(InitializationError):
        est.initialize(nav0, np.ones((3, 3)), stamp_ns=10**9)
    est.initialize(nav0, stamp_ns=10**9)
    assert est.initialized and isinstance(events[-1], Initialized) and est.state.t_s == 0.0
    assert est.covariance.shape == (21, 21) and np.all(np.diag(est.covariance) >= 0.0)
    with pytest.raises(InitializationError):
        est.initialize(nav0, stamp_ns=10**9)
    f = R.T @ np.array([0.0, 0.0, Config().imu.gravity_m_s2])     # specific force at rest
    for k in range(0, 201):                                         # 1 s at 200 Hz from 5 ms before the start
        est.feed(ImuSample(10**9 - 5_000_000 + k * 5_000_000, nav0.b_g.copy(), f))
    s = est.state
    assert s.t_s == pytest.approx(0.995, abs=1e-9)
    np.testing.assert_allclose(s.p_GI, p, atol=1e-6)
    np.testing.assert_allclose(s.v_G, 0.0, atol=1e-6)
    assert np.linalg.norm(log_so3(R.T @ s.R_GI)) < 1e-6
    assert est.prop.counters.out_of_order == 0


def test_camera_gate_settings_reach_the_model(recording):
    """camera.gate / gate_chi2 decide the reprojection model's gate: the default gates on the
    residuals after the robust fit at gate_chi2, "none" turns the gate off, an explicit chi2_gate wins."""
    from r2live_ti.config import replace

    cal = recording["cal"]
    default = VisualFrontEnd(Config(), cal)
    assert default.chi2_gate == Config().camera.gate_chi2 and Config().camera.gate == "fit"
    assert VisualFrontEnd(replace(Config(), camera={"gate": "none"}), cal).chi2_gate is None
    assert VisualFrontEnd(Config(), cal, chi2_gate=5.991).chi2_gate == 5.991
    assert VisualFrontEnd(replace(Config(), camera={"gate": "prior", "gate_chi2": 9.21}), cal).chi2_gate == 9.21
