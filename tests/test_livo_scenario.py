"""LiDAR-inertial-visual odometry end to end on seeded simulations (slow, issue 5).

simulate -> MCAP (JPEG images) -> r2live_ti.pipeline.run with use_camera False (LIO) / True (LIVO)
-> ATE after SE(3) alignment against the simulator's ground truth.

- tunnel: a 3 m corridor whose LiDAR geometry does not constrain the motion along its axis; LIO
  drifts along it, the camera (landmarks on the LiDAR depth) must hold it.
- demo: camera covered for 5 s, and LiDAR blocked for 3 s: no divergence, ATE at most 2x the clean
  run of the same seed.

Recordings are simulated once per module (set R2LIVE_LIVO_CACHE=/some/folder to keep them between
sessions; the names match benchmarks/bench_livo.py's cache when the durations agree).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

slow = pytest.mark.slow

TUNNEL = dict(scenario="tunnel", seed=1, duration_s=20.0)
DEMO = dict(scenario="demo", seed=3, duration_s=14.0)


def _recording(tmp_path_factory, name: str, faults: str = "", **kw) -> Path:
    from r2live_ti.sim import simulate

    cache = os.environ.get("R2LIVE_LIVO_CACHE")
    folder = Path(cache) if cache else tmp_path_factory.mktemp("livo")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.mcap"
    if not path.exists():
        kw = dict(kw)
        simulate(kw.pop("scenario"), path, compressed_images=True, faults=faults, **kw)
    return path


def _run(path: Path, out: Path, use_camera: bool) -> dict:
    import csv

    from r2live_ti.pipeline import run

    res = run(path, out, use_camera=use_camera)
    with open(out / "health.csv") as fh:
        health = list(csv.DictReader(fh))
    return {"acc": res.report["accuracy"], "counts": res.report["counts"], "health": health,
            "traj": np.loadtxt(out / "trajectory.tum", ndmin=2)}


def _diverged(run: dict) -> int:
    return sum(1 for h in run["health"] if h.get("diverged") not in (None, "", "0"))


@pytest.fixture(scope="module")
def tunnel(tmp_path_factory, ti_cpu):
    path = _recording(tmp_path_factory, "tunnel_s1_20", **TUNNEL)
    return {"lio": _run(path, tmp_path_factory.mktemp("tunnel_lio"), False),
            "livo": _run(path, tmp_path_factory.mktemp("tunnel_livo"), True)}


def _demo(tmp_path_factory, name: str, faults: str) -> dict:
    path = _recording(tmp_path_factory, f"demo_s3_14_{name}" if faults else "demo_s3_14", faults, **DEMO)
    return _run(path, tmp_path_factory.mktemp(f"demo_{name}"), True)


@pytest.fixture(scope="module")
def demo_clean(tmp_path_factory, ti_cpu):
    return _demo(tmp_path_factory, "clean", "")


@pytest.fixture(scope="module")
def demo_camblock(tmp_path_factory, ti_cpu):
    return _demo(tmp_path_factory, "camblock", "camera_block:6-11")


@pytest.fixture(scope="module")
def demo_lidarblock(tmp_path_factory, ti_cpu):
    return _demo(tmp_path_factory, "lidarblock", "lidar_block:6-9")


@slow
def test_tunnel_lio_is_degenerate_along_the_axis(tunnel):
    # the corridor gives the LiDAR (almost) nothing along x. On the 0.5 m map LIO drifts by metres
    # over 20 s (1.2 m ATE); on the 0.25 m map that map.resolution auto picks for these dense scans it
    # drifts far less (0.16 m), so the premise is checked where it lives: the LiDAR information
    # has one unobserved direction, along the corridor axis, on (almost) every scan
    lio = tunnel["lio"]
    assert lio["acc"]["matched"] >= 100
    scans = [h for h in lio["health"] if h["kind"] == "lidar"]
    flagged = [h for h in scans if h["degenerate_dirs"] == "1"]
    assert len(flagged) >= 0.9 * len(scans) > 100
    axis_x = np.array([abs(float(h["degenerate_axis_0"])) for h in flagged])
    assert np.median(axis_x) > 0.99          # the unobserved direction is the corridor's x axis
    assert not _diverged(lio)  # drift, not a numerical failure


@slow
def test_tunnel_livo_holds_the_axis(tunnel):
    lio, livo = tunnel["lio"], tunnel["livo"]
    assert livo["counts"]["frames"] > 2 * lio["counts"]["frames"]  # camera frames were processed
    cam = [h for h in livo["health"] if h["kind"] == "camera"]
    assert sum(float(h["depth_prior"] or 0) for h in cam) > 100  # landmarks on the LiDAR depth
    assert livo["acc"]["ate_rmse_m"] < 0.30  # measured 0.015 m (LIO 0.165 m) on seed 1, 20 s
    assert livo["acc"]["ate_rmse_m"] < 0.2 * lio["acc"]["ate_rmse_m"]
    assert not _diverged(livo)


@slow
def test_camera_blockage_no_divergence(demo_clean, demo_camblock):
    # the covered camera still publishes (black frames): the camera update must drop out, the LIO
    # carry the 5 s, and the camera come back afterwards
    clean, blocked = demo_clean, demo_camblock
    assert not _diverged(blocked)
    cam = [h for h in blocked["health"] if h["kind"] == "camera"]
    t = np.array([float(h["stamp_s"]) for h in cam])
    used = np.array([float(h["n_used"] or 0) for h in cam])
    assert np.median(used[(t > 6.5) & (t < 10.5)]) < 8      # no visual update while covered
    assert np.median(used[t > 11.5]) > 50                   # the landmarks are rebuilt after it
    assert blocked["acc"]["ate_rmse_m"] <= 2.0 * clean["acc"]["ate_rmse_m"]


@slow
def test_lidar_blockage_no_divergence(demo_clean, demo_lidarblock):
    clean, blocked = demo_clean, demo_lidarblock
    assert not _diverged(blocked)
    lid_t = np.array([float(h["stamp_s"]) for h in blocked["health"] if h["kind"] != "camera"])
    assert 2.8 < np.diff(lid_t).max() < 3.4  # the 3 s LiDAR gap, bridged by IMU + camera
    cam_t = np.array([float(h["stamp_s"]) for h in blocked["health"] if h["kind"] == "camera"])
    assert np.sum((cam_t > 6.2) & (cam_t < 8.8)) > 40       # camera frames keep coming through the gap
    assert clean["acc"]["ate_rmse_m"] < 0.02                # measured 0.0086 m (seed 3, 14 s; LIO 0.023)
    assert blocked["acc"]["ate_rmse_m"] < 0.04              # measured 0.012 m (0.018 m before camera.gate_chi2)


@slow
def test_lidar_blockage_within_twice_clean(demo_clean, demo_lidarblock):
    # issue 5 target. Measured (seed 3): 0.012 vs 0.007 m; before the camera gate stopped rejecting the
    # old landmarks that disagree with the drifting pose (camera.gate / gate_chi2) and LiDAR-placed
    # landmarks got their depth std from the map (camera.depth_prior_std_from_map): 0.018 m, 2.6x
    assert demo_lidarblock["acc"]["ate_rmse_m"] <= 2.0 * demo_clean["acc"]["ate_rmse_m"]


def _camera():
    from r2live_ti.estimator.vision.camera_model import CameraModel

    return CameraModel.from_calibration({"camera": {"model": "pinhole", "distortion_model": "radtan",
                                                    "width": 640, "height": 480,
                                                    "intrinsics": [400.0, 400.0, 320.0, 240.0],
                                                    "distortion": [0.0, 0.0, 0.0, 0.0]}})


def test_lidar_depth_lookup_on_a_plane_and_at_an_edge():
    """Fast: ray distances to a fronto-parallel LiDAR plane; None where no point or at a depth edge."""
    from r2live_ti.estimator.vio import LidarDepthLookup

    rng = np.random.default_rng(0)
    look = LidarDepthLookup(_camera(), keep_scans=2, cell_px=8)
    R_GC = np.eye(3)  # camera axes = world axes, z forward
    p_GC = np.array([1.0, -2.0, 0.5])
    xy = rng.uniform(-1.5, 1.5, (20000, 2))
    plane = np.column_stack([xy, np.full(len(xy), 4.0)]) + p_GC          # z_C = 4 m everywhere
    look.add_points(plane[xy[:, 0] < 0.5])
    near = np.column_stack([rng.uniform(0.5, 1.5, 20000), rng.uniform(-1.5, 1.5, 20000), np.full(20000, 2.0)])
    look.add_points(near + p_GC)                   # a 2 m box face in the right half
    assert look.prepare(R_GC, p_GC) > 10000
    u = np.array([-0.2, 0.1, 1.0])
    u /= np.linalg.norm(u)
    assert look(p_GC, u) == pytest.approx(4.0 / u[2], rel=0.02)        # distance along the ray
    v = np.array([0.5, 0.0, 1.0])
    v /= np.linalg.norm(v)
    assert look(p_GC, v) == pytest.approx(2.0 / v[2], rel=0.02)        # the nearer surface
    assert look(p_GC, np.array([0.0, 0.0, -1.0])) is None              # behind the camera
    assert look(p_GC + 1.0, u) is None                                 # prepared for another pose
    up = np.array([-0.2, -0.58, 1.0])                                  # beyond the points (|y/z| > 1.5/4)
    assert look(p_GC, up / np.linalg.norm(up)) is None
    # a cell straddling the 2 m / 4 m edge (x/z = 0.5/4 on the far plane vs 0.5/2 near) is refused
    look2 = LidarDepthLookup(_camera(), cell_px=16)
    look2.add_points(np.vstack([plane, near + p_GC]))
    look2.prepare(R_GC, p_GC)
    edge = np.array([0.25, 0.0, 1.0])
    assert look2(p_GC, edge / np.linalg.norm(edge)) is None


def test_lidar_depth_lookup_is_unbiased_on_a_noisy_slanted_plane():
    """Fast: with 2 cm range noise on a plane slanted 60 deg to the view, each cell's depth is the mean
    of its front-surface points, not their minimum (which sits in front of the surface)."""
    from r2live_ti.estimator.vio import LidarDepthLookup

    rng = np.random.default_rng(3)
    look = LidarDepthLookup(_camera(), keep_scans=1, cell_px=8)
    n = np.array([np.sin(np.radians(60.0)), 0.0, -np.cos(np.radians(60.0))])   # plane normal (camera frame)
    d0 = 5.0                                                                   # n . x = -d0 * n_z ... at z = 5 m on axis
    dirs = np.column_stack([rng.uniform(-0.6, 0.6, 200000), rng.uniform(-0.5, 0.5, 200000), np.ones(200000)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = (n @ np.array([0.0, 0.0, d0])) / (dirs @ n)                          # ray-plane range
    keep = (t > 0.5) & (t < 30.0)
    ranges = t[keep] + rng.normal(0.0, 0.02, keep.sum())                      # 2 cm range noise
    look.add_points(dirs[keep] * ranges[:, None])
    look.prepare(np.eye(3), np.zeros(3))
    errs, errs_min = [], []
    for u in dirs[:2000][keep[:2000]]:
        got = look(np.zeros(3), u)
        if got is None:
            continue
        true = (n @ np.array([0.0, 0.0, d0])) / (u @ n)
        errs.append(got - true)
        px = look.camera.project(u[None] / u[2])
        c = (int(px[0, 1]) // look.cell_px) * look._ncols + int(px[0, 0]) // look.cell_px
        errs_min.append(look._zmin[c] / u[2] - true)
    assert len(errs) > 1000
    assert abs(np.median(errs)) < 0.01                 # the near-band mean sits on the surface
    assert np.median(errs_min) < -0.02                 # the nearest point alone is in front of it


def test_lidar_depth_lookup_frustum_cull_keeps_every_visible_point():
    """The pinhole-frustum cull before the distorted projection drops no point that lands in the
    image (EuRoC-like barrel distortion, points all around the camera) and gives the same z-buffer."""
    from r2live_ti.estimator.vio import LidarDepthLookup
    from r2live_ti.estimator.vision.camera_model import CameraModel

    cam = CameraModel.from_calibration({"camera": {"model": "pinhole", "distortion_model": "radtan",
                                                   "width": 752, "height": 480,
                                                   "intrinsics": [458.7, 457.3, 367.2, 248.4],
                                                   "distortion": [-0.283, 0.074, 1.9e-4, 1.8e-5]}})
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(60000, 3)) * 6.0
    look = LidarDepthLookup(cam, keep_scans=1)
    look.add_points(pts)
    n_view = look.prepare(np.eye(3), np.zeros(3))
    zmin, zmax = look._zmin.copy(), look._zmax.copy()
    # reference: the exact projection of every point in front of the camera
    front = pts[pts[:, 2] > 0.05]
    px = cam.project(front)
    inside = cam.in_image(px)
    uv = np.floor(px[inside]).astype(np.int64)
    cell = (uv[:, 1] // look.cell_px) * look._ncols + uv[:, 0] // look.cell_px
    ref = np.full_like(zmin, np.inf)
    np.minimum.at(ref, cell, front[inside, 2])
    hit = np.isfinite(ref)
    assert n_view > 1000
    # the wide pinhole frustum only removes the spurious far-off-axis projections of the polynomial
    # model (it folds back into the image beyond its valid radius); every point within 1.5x the
    # image's pinhole extent is kept, so the cells agree wherever a nearest point lies inside it
    lim_x = 1.5 * max(cam.cx, cam.width - cam.cx) / cam.fx
    lim_y = 1.5 * max(cam.cy, cam.height - cam.cy) / cam.fy
    f_in = front[inside]
    ok_ref = (np.abs(f_in[:, 0]) <= lim_x * f_in[:, 2]) & (np.abs(f_in[:, 1]) <= lim_y * f_in[:, 2])
    assert ok_ref.mean() > 0.99               # the cull removes (almost) no point that lands in the image
    strict = np.full_like(zmin, np.inf)
    np.minimum.at(strict, cell[ok_ref], f_in[ok_ref, 2])
    assert np.array_equal(zmin, strict)       # and is otherwise the exact projection
    assert np.all(zmin[hit] >= ref[hit])


def _track_frame(TrackFrame, stamp_s, ids, px, xy):
    n = len(ids)
    return TrackFrame(stamp_s, int(stamp_s), ids.astype(np.int64), np.asarray(px, np.float64), xy,
                      np.zeros((n, 2)), np.ones(n, np.int64), np.zeros(n, bool), True, 20.0)


def test_landmarks_keep_lidar_depth_over_triangulation():
    """Fast: with depth_prior_over_triangulation a LiDAR-placed landmark is not re-triangulated from
    poses whose baseline (scale) is wrong; without it the triangulation replaces it."""
    from r2live_ti.config import Config, replace
    from r2live_ti.estimator.vision.landmarks import LandmarkManager
    from r2live_ti.estimator.vision.tracker import TrackFrame

    cam = _camera()
    P_true = np.array([[0.3, -0.2, 5.0], [-0.4, 0.3, 6.0], [0.1, 0.4, 4.0]])
    results = {}
    for keep in (True, False):
        cc = replace(Config(), camera={"depth_prior_over_triangulation": keep}).camera
        lm = LandmarkManager(cam, cc, window_keyframes=5)
        ids = np.arange(len(P_true))
        for k, x_true in enumerate((0.0, 0.5)):
            p_true = np.array([x_true, 0.0, 0.0])
            xy = (P_true - p_true)[:, :2] / (P_true - p_true)[:, 2:3]
            tf = _track_frame(TrackFrame, float(k), ids, cam.normalized_to_pixel(xy), xy)
            p_est = 2.0 * p_true  # the filter believes twice the true baseline (drifted scale)

            def depth(o, u, p_true=p_true, p_est=p_est):   # exact LiDAR ray distance at the true pose
                d = P_true - p_true
                hit = np.argmin(np.linalg.norm(d / np.linalg.norm(d, axis=1)[:, None] - u, axis=1))
                return float(np.linalg.norm(d[hit]))
            lm.add_frame(tf, np.eye(3), p_est, depth)
        pos = {int(i): l.P_G for i, l in lm.landmarks.items()}
        results[keep] = np.array([lm.landmarks[int(i)].status for i in ids]), np.array([pos[int(i)] for i in ids])
    status_keep, P_keep = results[True]
    status_tri, P_tri = results[False]
    assert all(s == "depth_prior" for s in status_keep)
    assert all(s == "triangulated" for s in status_tri)
    # depth along z of the LiDAR-placed landmarks is right (relative to the camera), the triangulated
    # ones carry the doubled baseline: twice the depth
    assert np.allclose(P_keep[:, 2], P_true[:, 2], atol=0.05)
    assert np.all(P_tri[:, 2] > 1.5 * P_true[:, 2])


def _plane_depth(n: np.ndarray, d0: float, rays: np.ndarray) -> np.ndarray:
    """Distance along unit rays (N, 3) from the origin to the plane n . x = d0 (camera frame)."""
    return d0 / (rays @ n)


def test_lidar_depth_std_follows_the_surface_slope_and_edges():
    """Fast: the along-ray std of a LiDAR-placed landmark is the floor on a fronto-parallel plane,
    floor^2 + (per-cell depth change)^2 / 12 on a slanted one (the change from the plane's geometry,
    not from the lookup), large beside a depth edge, and the fallback where the map has no depth."""
    from r2live_ti.estimator.vio import LidarDepthLookup, lidar_depth_std

    cam = _camera()
    rng = np.random.default_rng(7)
    dirs = np.column_stack([rng.uniform(-0.9, 0.9, 300000), rng.uniform(-0.7, 0.7, 300000), np.ones(300000)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    px = np.array([[200.0, 240.0], [320.0, 200.0], [420.0, 300.0]])       # features well inside the image
    u = cam.unproject(px)
    floor, fallback = 0.02, 0.1
    stds = {}
    for name, n in (("flat", np.array([0.0, 0.0, 1.0])),
                    ("slanted", np.array([np.sin(np.radians(50.0)), 0.0, np.cos(np.radians(50.0))]))):
        look = LidarDepthLookup(cam, keep_scans=1, cell_px=8)
        look.add_points(dirs * _plane_depth(n, 4.0, dirs)[:, None])
        look.prepare(np.eye(3), np.zeros(3))
        P = u * _plane_depth(n, 4.0, u)[:, None]
        stds[name] = lidar_depth_std(look, cam, np.eye(3), np.zeros(3), P, floor, fallback)
        # expected: the plane's own depth change over one cell (8 px) in u and v
        g = []
        for off in (np.array([8.0, 0.0]), np.array([0.0, 8.0])):
            up, um = cam.unproject(px + off), cam.unproject(px - off)
            g.append((_plane_depth(n, 4.0, up) - _plane_depth(n, 4.0, um)) / 2.0)
        expect = np.sqrt(floor ** 2 + (g[0] ** 2 + g[1] ** 2) / 12.0)
        assert np.allclose(stds[name], expect, rtol=0.25), (name, stds[name], expect)
    assert np.allclose(stds["flat"], floor, rtol=0.1)
    assert np.all(stds["slanted"] > 1.3 * stds["flat"])
    # a depth edge: a box face 2 m away covering the left half of the 4 m plane, a feature on the
    # face half a cell from its border; and a feature where the map has no point at all
    look = LidarDepthLookup(cam, keep_scans=1, cell_px=8)
    far = dirs * _plane_depth(np.array([0.0, 0.0, 1.0]), 4.0, dirs)[:, None]
    near = dirs * _plane_depth(np.array([0.0, 0.0, 1.0]), 2.0, dirs)[:, None]
    look.add_points(np.vstack([far[far[:, 0] > 0.0], near[near[:, 0] <= 0.0]]))
    look.prepare(np.eye(3), np.zeros(3))
    ue = cam.unproject(np.array([[cam.cx - 4.0, 240.0]]))         # cells of 8 px: the edge at u = cx is a cell border
    s_edge = lidar_depth_std(look, cam, np.eye(3), np.zeros(3), ue * 2.0 / ue[:, 2:3], floor, fallback)
    assert s_edge[0] > 0.2                         # the 2 m step one cell away
    empty = LidarDepthLookup(cam, keep_scans=1, cell_px=8)
    empty.add_points(far[far[:, 0] > 0.3])         # nothing left of x/z = 0.075
    empty.prepare(np.eye(3), np.zeros(3))
    ul = cam.unproject(np.array([[100.0, 240.0]]))
    assert lidar_depth_std(empty, cam, np.eye(3), np.zeros(3), ul * 4.0 / ul[:, 2:3], floor, fallback)[0] == fallback


def test_depth_edge_placements_are_refused_and_smooth_ones_kept():
    """Fast: camera.depth_prior_max_std_m refuses a LiDAR placement whose map-based along-ray std is
    above it (a feature beside a 2 m depth step stays "pending", without a position) and keeps one
    on a smooth plane (its covariance along the ray becomes the map-based std); 0 keeps both. Real
    LidarDepthLookup, real LandmarkManager placement."""
    from r2live_ti.config import Config, replace
    from r2live_ti.estimator.vio import LidarDepthLookup, lidar_depth_std
    from r2live_ti.estimator.vision.landmarks import LandmarkManager
    from r2live_ti.estimator.vision.tracker import TrackFrame

    cam = _camera()
    rng = np.random.default_rng(11)
    dirs = np.column_stack([rng.uniform(-0.9, 0.9, 300000), rng.uniform(-0.7, 0.7, 300000), np.ones(300000)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    far = dirs * _plane_depth(np.array([0.0, 0.0, 1.0]), 4.0, dirs)[:, None]
    near = dirs * _plane_depth(np.array([0.0, 0.0, 1.0]), 2.0, dirs)[:, None]
    look = LidarDepthLookup(cam, keep_scans=1, cell_px=8)
    look.add_points(np.vstack([far[far[:, 0] > 0.0], near[near[:, 0] <= 0.0]]))   # a step at u = cx
    look.prepare(np.eye(3), np.zeros(3))
    u_edge = cam.unproject(np.array([[cam.cx - 4.0, 240.0]]))[0]                  # on the near face, half a cell from the step
    u_flat = cam.unproject(np.array([[500.0, 240.0]]))[0]                         # on the far plane, far from it
    P = {0: u_edge * 2.0 / u_edge[2], 1: u_flat * 4.0 / u_flat[2]}
    c = Config().camera
    std = lidar_depth_std(look, cam, np.eye(3), np.zeros(3), np.array([P[0], P[1]]), c.depth_prior_std_min_m,
                          c.depth_prior_std_m)
    assert std[0] > 0.2 > std[1]                                                   # the edge above the cap, the plane below
    np.testing.assert_array_equal(look.along_ray_std(np.eye(3), np.zeros(3), np.array([P[0], P[1]]),
                                                     c.depth_prior_std_min_m, c.depth_prior_std_m), std)
    px = cam.project(np.array([P[0], P[1]]) / np.array([P[0][2], P[1][2]])[:, None])
    ids = np.array([0, 1])
    frame = TrackFrame(0.0, 0, ids, px, cam.pixel_to_normalized(px), np.zeros((2, 2)), np.ones(2, np.int32),
                       np.ones(2, bool), True, 0.0)
    for cap, undone in ((0.2, True), (0.0, False)):
        mgr = LandmarkManager(cam, replace(Config(), camera={"depth_prior_max_std_m": cap}).camera)
        mgr.visible(frame)
        assert mgr.add_frame(frame, np.eye(3), np.zeros(3), look).depth_prior == (1 if undone else 2)
        edge, flat = mgr.landmarks[0], mgr.landmarks[1]
        assert (edge.status == "pending" and edge.P_G is None) == undone
        assert flat.status == "depth_prior" and flat.P_G is not None
        np.testing.assert_allclose(flat.P_G, P[1], atol=0.02)                    # on the far plane
        ray = u_flat / np.linalg.norm(u_flat)
        assert ray @ flat.cov_G @ ray == pytest.approx(std[1] ** 2, rel=1e-9)   # the map-based std, along the ray
