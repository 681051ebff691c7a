"""Landmarks: triangulation exactness, Gauss-Newton Jacobian, covariance consistency (Monte Carlo),
the manager's checks (parallax, depth, reprojection), the LiDAR depth prior, bounded memory, and
triangulation of real EuRoC tracks with ground-truth poses."""
from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest

from r2live_ti.config import CameraConfig
from r2live_ti.estimator.vision import landmarks as lmod
from r2live_ti.estimator.vision.camera_model import CameraModel
from r2live_ti.estimator.vision.landmarks import LandmarkManager, triangulate_batch, whitening
from r2live_ti.estimator.vision.tracker import FeatureTracker, TrackFrame, klt_match
from r2live_ti.geometry import exp_so3, numerical_jacobian, quat_xyzw_to_rot

EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro"
CAM = CameraModel(640, 512, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.12, 0.02, 1e-4, -2e-4))


def _look(yaw_rad: float) -> np.ndarray:
    """R_GC of a camera looking along +x_G (z_C forward), turned by yaw about z_G."""
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # columns: x_C, y_C, z_C in G
    return exp_so3(np.array([0.0, 0.0, yaw_rad])) @ R0


def _poses(n, step_m=0.1, yaw_step=0.01):
    """A camera sliding along y_G (sideways) while turning slowly."""
    return [(_look(k * yaw_step), np.array([0.0, k * step_m, 0.0])) for k in range(n)]


def _scene(rng, n, x=(3.0, 10.0)):
    return np.column_stack([rng.uniform(*x, n), rng.uniform(-3, 4, n), rng.uniform(-2, 2, n)])


def _frame(k, ids, px, is_kf, prev_ids=()):
    ids = np.asarray(ids, np.int64)
    px = np.asarray(px, np.float64).reshape(-1, 2)
    return TrackFrame(0.05 * k, k, ids, px, CAM.pixel_to_normalized(px), np.zeros((len(ids), 2)),
                      np.ones(len(ids), np.int32), ~np.isin(ids, list(prev_ids)), is_kf, 0.0)


def _observe(P_G, R_GC, p_GC, noise_px=0.0, rng=None):
    px = CAM.project((P_G - p_GC) @ R_GC)
    if noise_px:
        px = px + rng.normal(0, noise_px, px.shape)
    return px


# ---- triangulate_batch -------------------------------------------------------------------------

def test_triangulation_is_exact_without_noise():
    rng = np.random.default_rng(0)
    P = _scene(rng, 50)
    poses = _poses(5, step_m=0.3)
    R = np.stack([r for r, _ in poses])
    p = np.stack([t for _, t in poses]) + 1000.0              # far from the origin: conditioning
    P = P + [0.0, 0.0, 0.0] + 1000.0
    px = np.stack([_observe(P, r, t) for r, t in zip(R, p)], axis=1)       # (L, M, 2)
    xy = CAM.pixel_to_normalized(px.reshape(-1, 2)).reshape(px.shape)
    valid = np.isfinite(px).all(axis=2) & CAM.in_image(px.reshape(-1, 2)).reshape(px.shape[:2])
    valid[::3, 0] = False                                     # some landmarks miss a view
    S = whitening(CAM, xy.reshape(-1, 2), 1.0).reshape(px.shape[:2] + (2, 2))
    res = triangulate_batch(xy, valid, R, p, S)
    use = valid.sum(axis=1) >= 2
    assert use.sum() >= 40 and res.solved[use].all()
    np.testing.assert_allclose(res.P_G[use], P[use], atol=1e-7)
    assert np.abs(res.whitened[use]).max() < 1e-6
    # starting Gauss-Newton from a perturbed point converges to the same answer
    res2 = triangulate_batch(xy, valid, R, p, S, P_init=P + rng.normal(0, 0.2, P.shape))
    np.testing.assert_allclose(res2.P_G[use], P[use], atol=1e-7)
    # depth range and parallax are geometric facts of the set-up
    cam_z = np.einsum("mji,lmj->lmi", R, P[:, None, :] - p[None])[..., 2]
    np.testing.assert_allclose(res.depth_min_m[use], np.where(valid, cam_z, np.inf).min(axis=1)[use], rtol=1e-9)


def test_residual_jacobian_vs_central_differences():
    rng = np.random.default_rng(1)
    poses = _poses(4, step_m=0.2)
    R = np.stack([r for r, _ in poses])
    p = np.stack([t for _, t in poses])
    R_CG = np.transpose(R, (0, 2, 1))
    t_C = -np.einsum("mij,mj->mi", R_CG, p)
    P = _scene(rng, 1)
    xy = rng.normal(0, 0.2, (1, 4, 2))
    valid = np.ones((1, 4), bool)
    S = whitening(CAM, xy.reshape(-1, 2), 0.7).reshape(1, 4, 2, 2)
    _, J, _ = lmod._residuals(P, xy, valid, R_CG, t_C, S)
    num = numerical_jacobian(lambda q: lmod._residuals(q[None], xy, valid, R_CG, t_C, S)[0], P[0], eps=1e-6)
    np.testing.assert_allclose(J[0].reshape(-1, 3), num, rtol=1e-6, atol=1e-6)


def test_covariance_is_consistent_by_monte_carlo():
    """2000 noisy triangulations of one point (sigma = 1 px in the distorted image): the mean NEES
    against the predicted Sigma_Ps is ~3 and the sample covariance matches the prediction."""
    rng = np.random.default_rng(2)
    P_true = np.array([6.0, 1.0, 0.5])
    poses = _poses(4, step_m=0.25)
    R = np.stack([r for r, _ in poses])
    p = np.stack([t for _, t in poses])
    px_true = np.stack([_observe(P_true[None], r, t)[0] for r, t in poses])          # (M, 2)
    trials = 2000
    px = px_true[None] + rng.normal(0, 1.0, (trials, 4, 2))
    xy = CAM.pixel_to_normalized(px.reshape(-1, 2)).reshape(trials, 4, 2)
    S = whitening(CAM, xy.reshape(-1, 2), 1.0).reshape(trials, 4, 2, 2)
    res = triangulate_batch(xy, np.ones((trials, 4), bool), R, p, S)
    assert res.solved.all()
    err = res.P_G - P_true
    nees = np.einsum("li,lij,lj->l", err, np.linalg.inv(res.cov_G), err)
    assert 2.8 < nees.mean() < 3.2                                   # chi2(3) mean, 2000 samples: +-0.11 (2 sigma)
    sample = np.cov(err.T)
    predicted = np.median(res.cov_G, axis=0)
    assert np.linalg.norm(sample - predicted) < 0.15 * np.linalg.norm(predicted)
    assert np.linalg.norm(err.mean(axis=0)) < 0.1 * np.sqrt(np.trace(predicted))     # ~unbiased


# ---- manager ---------------------------------------------------------------------------------

def _run_manager(rng, P, poses, noise_px=0.0, kf_every=3, cfg=None, depth_lookup=None, mgr=None):
    mgr = mgr if mgr is not None else LandmarkManager(CAM, cfg or CameraConfig(), window_keyframes=6)
    ids_all = np.arange(len(P))
    prev, out = (), []
    for k, (R, t) in enumerate(poses):
        px = _observe(P, R, t, noise_px, rng)
        vis = CAM.in_image(px, 2.0)
        f = _frame(k, ids_all[vis], px[vis], k % kf_every == 0, prev)
        prev = f.ids
        out.append((f, mgr.visible(f), mgr.add_frame(f, R, t, depth_lookup)))
    return mgr, out


def test_manager_triangulates_window_tracks_at_the_true_positions():
    rng = np.random.default_rng(3)
    P = _scene(rng, 150)
    mgr, out = _run_manager(rng, P, _poses(15, step_m=0.08))
    ids, pos, cov = mgr.positions()
    assert len(ids) >= 100
    np.testing.assert_allclose(pos, P[ids], atol=1e-6)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert sum(u.triangulated for _, _, u in out) == len(ids) and sum(u.refined for _, _, u in out) > 0
    # visible() returns the landmarks among the frame's features, rows aligned with the frame
    f, _, _ = out[-1]
    v = mgr.visible(f)
    assert len(v) >= 100
    np.testing.assert_array_equal(f.ids[v.index], v.ids)
    np.testing.assert_allclose(v.P_G, P[v.ids], atol=1e-6)
    np.testing.assert_allclose(v.px, f.px[v.index])
    assert all(mgr.landmarks[int(i)].rms_px < 1e-6 for i in ids)


def test_manager_with_pixel_noise_is_accurate_to_its_covariance():
    rng = np.random.default_rng(4)
    P = _scene(rng, 200)
    mgr, _ = _run_manager(rng, P, _poses(16, step_m=0.1), noise_px=0.5,
                          cfg=CameraConfig(pixel_noise_px=0.5))
    ids, pos, cov = mgr.positions()
    err = pos - P[ids]
    nees = np.einsum("li,lij,lj->l", err, np.linalg.inv(cov), err)
    assert len(ids) >= 120 and 2.4 < nees.mean() < 3.6          # chi2(3) mean; +-3.5 sigma for ~200 samples
    # rms_px is the RMS of the 2-D pixel error: ~ sigma sqrt(2) sqrt(1 - 3 / 2M) = 0.61 px for M = 6
    rms = np.array([mgr.landmarks[int(i)].rms_px for i in ids])
    assert 0.45 < np.median(rms) < 0.75


def test_parallax_check_and_lidar_depth_prior_on_a_plane():
    """Forward motion of 1 mm per frame: no triangulation (parallax << 1 deg). With a depth lookup
    against the plane x_G = 8 m the landmarks are placed on it, with the configured depth std."""
    rng = np.random.default_rng(5)
    P = np.column_stack([np.full(100, 8.0), rng.uniform(-4, 4, 100), rng.uniform(-3, 3, 100)])
    poses = [(_look(0.0), np.array([0.001 * k, 0.0, 0.0])) for k in range(7)]
    mgr, out = _run_manager(rng, P, poses)
    assert len(mgr.positions()[0]) == 0
    assert sum(u.rejected.get("parallax", 0) for _, _, u in out) > 0
    calls = []

    def plane_depth(o, u):
        calls.append(1)
        s = (8.0 - o[0]) / u[0]
        return s if s > 0 else None

    # re-placed at every keyframe (depth_prior_over_triangulation=False), so the covariance is
    # along the ray of the last keyframe; the keep-once default is tested in test_livo_scenario.py
    cfg = CameraConfig(depth_prior_std_m=0.05, pixel_noise_px=1.0, depth_prior_over_triangulation=False)
    mgr, out = _run_manager(rng, P, poses, cfg=cfg, depth_lookup=plane_depth)
    ids, pos, cov = mgr.positions()
    assert len(ids) >= 80 and calls
    assert all(mgr.landmarks[int(i)].status == "depth_prior" for i in ids)
    np.testing.assert_allclose(pos, P[ids], atol=1e-6)
    o = poses[-1][1]
    u = (pos - o) / np.linalg.norm(pos - o, axis=1, keepdims=True)
    along = np.einsum("li,lij,lj->l", u, cov, u)
    np.testing.assert_allclose(along, 0.05 ** 2, rtol=1e-9)
    depth = np.linalg.norm(pos - o, axis=1)
    across = np.linalg.eigvalsh(cov)[:, :2]
    np.testing.assert_allclose(across, np.repeat((depth / CAM.focal_px)[:, None] ** 2, 2, axis=1), rtol=1e-6)


def test_batched_depth_lookup_places_the_same_landmarks_as_per_ray_calls():
    """A lookup with lookup_rays gets each keyframe's rays in one call; the landmarks it places
    (positions, covariances, statuses) equal, to the bit, those of the same lookup called ray by ray."""
    rng = np.random.default_rng(8)
    P = np.column_stack([np.full(120, 8.0), rng.uniform(-4, 4, 120), rng.uniform(-3, 3, 120)])
    poses = [(_look(0.0), np.array([0.001 * k, 0.0, 0.0])) for k in range(7)]

    def plane(o, u):                                    # the plane x_G = 8 m, no depth where y_G < -2
        s = (8.0 - o[0]) / u[0]
        return s if s > 0 and (o + s * u)[1] >= -2.0 else None

    class Batched:
        calls = 0

        def __call__(self, o, u):
            raise AssertionError("the batched lookup should not be called ray by ray")

        def lookup_rays(self, o, U):
            Batched.calls += 1
            s = (8.0 - o[0]) / U[:, 0]
            return np.where((s > 0) & (o[1] + s * U[:, 1] >= -2.0), s, np.nan)

    for keep_once in (True, False):
        cfg = CameraConfig(depth_prior_std_m=0.05, depth_prior_over_triangulation=keep_once)
        m1, _ = _run_manager(np.random.default_rng(1), P, poses, cfg=cfg, depth_lookup=plane)
        Batched.calls = 0
        m2, _ = _run_manager(np.random.default_rng(1), P, poses, cfg=cfg, depth_lookup=Batched())
        assert Batched.calls == 3                         # one call per keyframe (frames 0, 3, 6)
        ids = sorted(m1.landmarks)
        assert ids == sorted(m2.landmarks)
        placed = [i for i in ids if m1.landmarks[i].status == "depth_prior"]
        assert 40 <= len(placed) < len(ids)               # some rays have no depth
        for i in ids:
            a, b = m1.landmarks[i], m2.landmarks[i]
            assert a.status == b.status and (a.P_G is None) == (b.P_G is None)
            if a.P_G is not None:
                assert np.array_equal(a.P_G, b.P_G) and np.array_equal(a.cov_G, b.cov_G)


def test_lidar_placed_landmarks_are_kept_and_not_solved_again(monkeypatch):
    """depth_prior_over_triangulation (default): a landmark placed on the LiDAR map keeps that
    position through later keyframes with parallax, and triangulate_batch is not asked to solve it;
    visible() reads landmarks[id].P_G as it is now (the sliding window writes refined positions)."""
    rng = np.random.default_rng(6)
    P = np.column_stack([np.full(60, 8.0), rng.uniform(-3, 3, 60), rng.uniform(-2, 2, 60)])
    biased = lambda o, u: (8.4 - o[0]) / u[0]                # a LiDAR depth 0.4 m too far
    solved = []
    real = lmod.triangulate_batch

    def spy(xy, *a, **k):
        solved.append(xy.shape[0])
        return real(xy, *a, **k)

    monkeypatch.setattr(lmod, "triangulate_batch", spy)
    mgr = LandmarkManager(CAM, CameraConfig(), window_keyframes=6)
    poses = _poses(12, step_m=0.15, yaw_step=0.0)            # sideways: several degrees of parallax
    _run_manager(rng, P, poses[:1], depth_lookup=biased, mgr=mgr)
    ids0, pos0, _ = mgr.positions()
    assert len(ids0) >= 50 and all(mgr.landmarks[int(i)].status == "depth_prior" for i in ids0)
    _run_manager(rng, P, poses[1:], depth_lookup=biased, mgr=mgr)
    ids1, pos1, _ = mgr.positions()
    kept = np.isin(ids1, ids0)
    assert kept.sum() >= 40
    np.testing.assert_array_equal(pos1[kept], pos0[np.searchsorted(ids0, ids1[kept])])
    assert sum(solved) == 0                                   # nothing else to triangulate here
    f = _frame(99, ids1[kept], _observe(P[ids1[kept]], *poses[-1]), False, ids1)
    i = int(ids1[kept][0])
    mgr.landmarks[i].P_G = P[i].copy()                         # what the window solver does
    v = mgr.visible(f)
    np.testing.assert_array_equal(v.ids, ids1[kept])
    np.testing.assert_array_equal(v.P_G[0], P[i])


def test_outlier_track_and_point_behind_are_rejected():
    rng = np.random.default_rng(6)
    P = _scene(rng, 60)
    poses = _poses(7, step_m=0.15)
    mgr = LandmarkManager(CAM, CameraConfig(), window_keyframes=6)
    rejected = collections.Counter()
    for k, (R, t) in enumerate(poses):
        px = _observe(P, R, t)
        if k == 3:
            px[5] += [12.0, -9.0]                     # one track jumps (a KLT mismatch)
        # landmark 7 is seen as from the mirrored pose sequence: its rays meet behind the cameras
        px[7] = _observe(P[7:8], *poses[6 - k])[0]
        vis = CAM.in_image(px, 2.0)
        rejected.update(mgr.add_frame(_frame(k, np.arange(60)[vis], px[vis], True), R, t).rejected)
    assert mgr.landmarks[5].status == "rejected" and mgr.landmarks[5].P_G is None
    assert mgr.landmarks[7].status == "rejected"
    assert rejected["depth"] == 1 and rejected["reprojection"] == 1
    good = [i for i in range(60) if i not in (5, 7) and i in mgr.landmarks]
    assert sum(mgr.landmarks[i].status == "triangulated" for i in good) >= 0.9 * len(good)


def _long_run(cfg, frames=400, seed=7):
    """Tracks that live 7 frames (80 at a time), a keyframe every 2nd frame; returns the manager,
    the largest store size seen and the number of tracks created."""
    rng = np.random.default_rng(seed)
    mgr = LandmarkManager(CAM, cfg, window_keyframes=5)
    next_id, live, biggest = 0, {}, 0
    for k in range(frames):
        R, t = _look(0.002 * k), np.array([0.0, 0.05 * k, 0.0])
        for i in [i for i, (_, born) in live.items() if k - born > 6]:
            del live[i]
        while len(live) < 80:
            live[next_id] = (np.array([rng.uniform(4, 9), t[1] + rng.uniform(-2, 2), rng.uniform(-1.5, 1.5)]), k)
            next_id += 1
        ids = np.array(sorted(live), np.int64)
        px = _observe(np.array([live[i][0] for i in ids]), R, t)
        ok = CAM.in_image(px, 2.0)
        mgr.add_frame(_frame(k, ids[ok], px[ok], k % 2 == 0), R, t)
        assert len(mgr.window) <= 5
        biggest = max(biggest, len(mgr))
    return mgr, biggest, next_id


def test_memory_is_bounded_on_a_long_run():
    mgr, biggest, created = _long_run(CameraConfig(landmark_max_unseen_frames=10, max_landmarks=400))
    # a landmark is dropped at most 7 (alive) + 10 (unseen) frames after its birth, and the 80
    # tracks are born in generations every 7 frames: at most 3 generations are ever stored
    assert created > 3000 and biggest <= 3 * 80
    assert sum(lm.status == "triangulated" for lm in mgr.landmarks.values()) > 20
    # with a long unseen limit the capacity bound takes over
    _, biggest, _ = _long_run(CameraConfig(landmark_max_unseen_frames=1000, max_landmarks=100), frames=100)
    assert biggest <= 100


# ---- real images: EuRoC V1_01 with ground-truth poses ----------------------------------------------

@pytest.fixture(scope="module")
def euroc():
    if not (EUROC / "mav0" / "cam1" / "data.csv").is_file():
        pytest.skip(f"EuRoC micro recording not found at {EUROC} (../shared/data beside the repository)")
    from r2live_ti.io.sources.euroc_source import EurocSource

    src = EurocSource(EUROC, roles=("camera", "ground_truth"), cameras=["cam0", "cam1"])
    cal = src.calibration()
    images, gt = collections.defaultdict(dict), {}
    for r in src:
        if r.topic in ("cam0", "cam1"):
            images[r.stamp_ns][r.topic] = r.image
        elif r.topic == "ground_truth":
            gt[r.stamp_ns] = r
    gt_stamps = np.array(sorted(gt))

    def T_GI(stamp_ns):                               # GT is at camera rate, within 3 us
        k = int(np.argmin(np.abs(gt_stamps - stamp_ns)))
        assert abs(int(gt_stamps[k]) - stamp_ns) < 100_000
        g = gt[int(gt_stamps[k])]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_xyzw_to_rot(g.quat_GI_xyzw), g.p_GI
        return T

    cams = {c: CameraModel.from_calibration(cal, camera=c) for c in ("cam0", "cam1")}
    T_IC = {c: np.array(cal["cameras"][c]["T_IC"]) for c in ("cam0", "cam1")}
    return images, T_GI, cams, T_IC


def test_euroc_mono_window_refuses_the_2mm_baseline(euroc):
    """The first 4.7 s barely move (2 mm): with ground-truth poses the manager finds every cam0
    track below the parallax threshold and triangulates none of them."""
    images, T_GI, cams, T_IC = euroc
    cfg = CameraConfig(keyframe_parallax_px=0.5)                 # many keyframes despite the small motion
    tr = FeatureTracker(cams["cam0"], cfg)
    mgr = LandmarkManager(cams["cam0"], cfg, window_keyframes=10)
    rejected = collections.Counter()
    stamps = sorted(images)
    for s in stamps:
        f = tr.track((s - stamps[0]) * 1e-9, images[s]["cam0"])
        T = T_GI(s) @ T_IC["cam0"]
        rejected.update(mgr.add_frame(f, T[:3, :3], T[:3, 3]).rejected)
    assert rejected["parallax"] > 100
    assert len(mgr.positions()[0]) == 0


def test_euroc_tracks_triangulated_with_ground_truth_poses_reproject_within_1px(euroc):
    """cam0 tracks over the 95 frames plus their cam1 stereo matches (KLT, epipolar-checked with the
    calibrated T_C0C1), camera poses T_GI(gt) T_IC: multi-view triangulation of every track with
    >= 3 stereo views and >= 1 deg parallax reprojects with RMS <= 1 px over all its views."""
    images, T_GI, cams, T_IC = euroc
    tr = FeatureTracker(cams["cam0"])
    T01 = np.linalg.inv(T_IC["cam0"]) @ T_IC["cam1"]
    E = np.cross(np.eye(3), T01[:3, 3]) @ T01[:3, :3]
    obs = collections.defaultdict(list)
    stamps = sorted(images)
    for s in stamps:
        f = tr.track((s - stamps[0]) * 1e-9, images[s]["cam0"])
        px1, ok = klt_match(images[s]["cam0"], images[s]["cam1"], f.px)
        xy1 = cams["cam1"].pixel_to_normalized(px1)
        h0, h1 = np.column_stack([f.xy, np.ones(len(f))]), np.column_stack([xy1, np.ones(len(f))])
        line = h1 @ E.T
        ok &= np.abs(np.sum(h0 * line, axis=1)) / np.linalg.norm(line[:, :2], axis=1) * cams["cam0"].focal_px < 2.0
        T0, T1 = T_GI(s) @ T_IC["cam0"], T_GI(s) @ T_IC["cam1"]
        for k, i in enumerate(f.ids):
            obs[int(i)].append((T0, f.xy[k], f.px[k], "cam0"))
            if ok[k]:
                obs[int(i)].append((T1, xy1[k], px1[k], "cam1"))
    sq, n_lm, depths = [], 0, []
    for i, o in obs.items():
        if sum(v[3] == "cam1" for v in o) < 3:
            continue
        R = np.stack([v[0][:3, :3] for v in o])
        p = np.stack([v[0][:3, 3] for v in o])
        xy = np.stack([v[1] for v in o])[None]
        S = np.stack([whitening(cams[v[3]], v[1][None], 1.0)[0] for v in o])[None]
        res = triangulate_batch(xy, np.ones((1, len(o)), bool), R, p, S)
        if not res.solved[0] or res.parallax_deg[0] < 1.0 or res.depth_min_m[0] < 0.1:
            continue
        n_lm += 1
        depths.append(res.depth_min_m[0])
        for T, _, px, c in o:
            e = cams[c].project(((res.P_G[0] - T[:3, 3]) @ T[:3, :3])[None])[0] - px
            sq.append(e @ e)
    rms = float(np.sqrt(np.mean(sq)))
    assert n_lm >= 30 and len(sq) >= 3000
    assert rms <= 1.0
    assert 0.5 < np.median(depths) < 10.0                     # inside the Vicon room


def test_depth_edges_are_refused_at_placement_and_triangulated_at_the_same_keyframe():
    """camera.depth_prior_std_from_map: the map-based along-ray std comes from the lookup's
    along_ray_std while the landmarks are placed; above depth_prior_max_std_m (a depth edge) the
    placement is refused, so the landmark stays pending and is triangulated at the same keyframe once
    it has parallax; below, its along-ray variance is that std squared. Without the map-based std
    along_ray_std is not asked, every placement is kept with depth_prior_std_m."""
    rng = np.random.default_rng(12)
    P = np.column_stack([np.full(80, 8.0), rng.uniform(-3, 3, 80), rng.uniform(-2, 2, 80)])
    poses = _poses(7, step_m=0.15, yaw_step=0.0)                 # sideways: ~3 deg between keyframes

    class Edgy:                                                 # the plane x_G = 8 m; "edges" at y_G < 0
        asked = 0

        def lookup_rays(self, o, U):
            return (8.0 - o[0]) / U[:, 0]

        def along_ray_std(self, R_GC, p_GC, P_G, floor_m, fallback_m):
            Edgy.asked += 1
            return np.where(P_G[:, 1] < 0.0, 0.5, 0.03)

    for on in (True, False):
        Edgy.asked = 0
        cfg = CameraConfig(depth_prior_std_from_map=on, depth_prior_std_m=0.1)
        mgr, out = _run_manager(rng, P, poses[:1], cfg=cfg, depth_lookup=Edgy())
        lms = mgr.landmarks
        edge = [i for i in lms if P[i, 1] < 0.0]
        flat = [i for i in lms if P[i, 1] >= 0.0]
        assert len(edge) >= 20 and len(flat) >= 20 and (Edgy.asked == 1) == on
        assert all(lms[i].status == "depth_prior" for i in flat)
        o = poses[0][1]
        u = (P[flat] - o) / np.linalg.norm(P[flat] - o, axis=1, keepdims=True)
        along = np.einsum("li,lij,lj->l", u, np.array([lms[i].cov_G for i in flat]), u)
        np.testing.assert_allclose(along, (0.03 if on else 0.1) ** 2, rtol=1e-9)
        assert all((lms[i].status == "pending" and lms[i].P_G is None) == on for i in edge)
        mgr, out = _run_manager(rng, P, poses[3:4], cfg=cfg, depth_lookup=Edgy(), mgr=mgr)
        assert out[0][2].is_keyframe                           # the second keyframe, 0.45 m aside
        if on:                                                  # refused again there, and triangulated
            tri = [i for i in edge if lms[i].status == "triangulated"]
            assert len(tri) >= 0.9 * len(edge) and out[0][2].triangulated == len(tri)
            np.testing.assert_allclose(np.array([lms[i].P_G for i in tri]), P[tri], atol=1e-6)
        else:
            assert all(lms[i].status == "depth_prior" for i in edge)
