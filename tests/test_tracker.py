"""FeatureTracker: true flow on synthetic images, RANSAC, ids, budget/spacing, keyframes,
determinism, and tracking on the real EuRoC V1_01 cam0 images."""
from __future__ import annotations

import collections
from pathlib import Path

import cv2
import numpy as np
import pytest

from r2live_ti.config import CameraConfig
from r2live_ti.errors import CalibrationError, DatasetError
from r2live_ti.estimator.vision.camera_model import CameraModel
from r2live_ti.estimator.vision.tracker import FeatureTracker, klt_match, ransac_inliers, to_gray
from r2live_ti.geometry import exp_so3

EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro"
W, H = 640, 512
PINHOLE = CameraModel(W, H, 430.0, 430.0, 319.5, 255.5)


def band_limited(seed: int, dx: float = 0.0, dy: float = 0.0, w: int = W, h: int = H, n: int = 120) -> np.ndarray:
    """A sum of random sinusoids (wavelengths 8..60 px) sampled at pixel centres shifted by (dx, dy):
    an exact sub-pixel translation (no interpolation), the content moving by +(dx, dy)."""
    rng = np.random.default_rng(seed)
    lam, th = rng.uniform(8, 60, n), rng.uniform(0, np.pi, n)
    ph, amp = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.0, n)
    kx, ky = 2 * np.pi / lam * np.cos(th), 2 * np.pi / lam * np.sin(th)
    ex = np.exp(1j * np.outer(kx, np.arange(w) - dx))
    ey = np.exp(1j * np.outer(ky, np.arange(h) - dy))
    img = np.einsum("n,ny,nx->yx", amp * np.exp(1j * ph), ey, ex).real
    return np.clip(np.round(img / img.std() * 40 + 128), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def big_texture():
    return band_limited(7, w=W + 400, h=H + 300)


def _flow(f0, f1):
    """Matched positions of the ids present in both frames: (px0, px1)."""
    common, i0, i1 = np.intersect1d(f0.ids, f1.ids, return_indices=True)
    return f0.px[i0], f1.px[i1]


def test_translated_pair_has_the_true_subpixel_flow():
    a, b = band_limited(0), band_limited(0, 3.3, -2.1)
    tr = FeatureTracker(PINHOLE)
    f0, f1 = tr.track(0.0, a), tr.track(0.05, b)
    assert len(f0) == 150 and f0.is_new.all() and f0.is_keyframe
    p0, p1 = _flow(f0, f1)
    assert len(p0) >= 140                               # only a few near the border are lost
    err = np.linalg.norm(p1 - p0 - [3.3, -2.1], axis=1)
    inner = PINHOLE.in_image(p0, 15.0)                  # KLT window fully inside the image
    assert np.median(err) < 0.03 and np.percentile(err[inner], 95) < 0.08
    # normalised coordinates and velocity agree with the pixels (no distortion: xy = (px - c) / f)
    np.testing.assert_allclose(f1.xy, (f1.px - [319.5, 255.5]) / 430.0, atol=1e-12)
    kept = ~f1.is_new
    np.testing.assert_allclose(np.median(f1.velocity[kept], axis=0), np.array([3.3, -2.1]) / 430.0 / 0.05,
                               rtol=0.02)


def test_ids_stable_unique_and_budget_and_spacing_respected(big_texture):
    cfg = CameraConfig(max_features=120, min_feature_dist_px=25.0)
    tr = FeatureTracker(PINHOLE, cfg)
    seen_ids, prev, frames = set(), None, []
    for k in range(25):                                  # content moves (-4, -3) px per frame, exactly
        x0, y0 = 4 * k, 3 * k
        f = tr.track(0.05 * k, np.ascontiguousarray(big_texture[y0:y0 + H, x0:x0 + W]))
        frames.append(f)
        assert len(f) <= 120 and np.all(np.diff(f.ids) > 0)       # unique and ascending
        d = np.linalg.norm(f.px[:, None] - f.px[None], axis=2) + np.eye(len(f)) * 1e9
        assert d.min() >= 25.0 - 1.0                     # spacing (1 px slack for rounding of the mask)
        new = set(f.new_ids.tolist())
        assert not (new & seen_ids)                      # ids are never reused
        if prev is not None:
            assert min(new, default=max(seen_ids) + 1) > max(seen_ids)   # new ids increase
            p0, p1 = _flow(prev, f)
            err = np.linalg.norm(p1 - p0 - [-4.0, -3.0], axis=1)
            assert np.median(err) < 0.05 and len(p0) >= 0.8 * len(prev)
        seen_ids |= new
        prev = f
    assert sum(len(f.new_ids) for f in frames[1:]) > 0   # features leaving the view were replaced
    assert all(np.array_equal(f.track_len[~f.is_new] - 1,
                              frames[k - 1].track_len[np.searchsorted(frames[k - 1].ids, f.ids[~f.is_new])])
               for k, f in enumerate(frames) if k > 0)


def test_keyframes_follow_the_parallax_rule(big_texture):
    cfg = CameraConfig(keyframe_parallax_px=10.0)
    tr = FeatureTracker(PINHOLE, cfg)
    kfs = []
    for k in range(13):                                  # 3 px per frame: a keyframe every 4 frames
        f = tr.track(0.05 * k, np.ascontiguousarray(big_texture[0:H, 3 * k:3 * k + W]))
        if f.is_keyframe:
            kfs.append(k)
            assert k == 0 or f.parallax_px >= 10.0
        else:
            assert f.parallax_px < 10.0
    assert kfs == [0, 4, 8, 12]
    static = FeatureTracker(PINHOLE, cfg)
    img = np.ascontiguousarray(big_texture[0:H, 0:W])
    assert [static.track(0.05 * k, img).is_keyframe for k in range(5)] == [True, False, False, False, False]


def test_ransac_rejects_correspondences_off_their_epipolar_lines():
    """A rigid scene seen from two poses (general depths, rotation + translation, 0.3 px noise) with
    20 % of the matches displaced by 5..20 px: outliers whose true epipolar distance exceeds 3 px
    are rejected and the inliers kept (threshold 1 px)."""
    rng = np.random.default_rng(11)
    n = 300
    P = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(3, 15, n)])
    R = exp_so3(np.array([0.02, -0.05, 0.01]))
    t = np.array([0.3, 0.05, 0.1])
    P1 = (P - t) @ R                                    # x_1 = R^T (x_0 - t)
    px0, px1 = PINHOLE.project(P), PINHOLE.project(P1)
    px0 += rng.normal(0, 0.3, px0.shape)
    px1 += rng.normal(0, 0.3, px1.shape)
    out = rng.random(n) < 0.2
    ang = rng.uniform(0, 2 * np.pi, n)
    px1[out] += (rng.uniform(5, 20, n) * np.stack([np.cos(ang), np.sin(ang)]))[:, out].T
    xy0, xy1 = PINHOLE.pixel_to_normalized(px0), PINHOLE.pixel_to_normalized(px1)
    E = np.cross(np.eye(3), t) @ R                      # x_0^T E x_1 = 0
    h0, h1 = np.column_stack([xy0, np.ones(n)]), np.column_stack([xy1, np.ones(n)])
    line = h0 @ E                                       # epipolar line of x_0 in image 1
    dist = np.abs(np.sum(line * h1, axis=1)) / np.linalg.norm(line[:, :2], axis=1) * 430.0
    inl = ransac_inliers(xy0, xy1, 1.0 / 430.0)
    far = out & (dist > 3.0)
    assert far.sum() >= 30
    assert inl[far].mean() <= 0.05 and inl[~out].mean() >= 0.95
    assert np.array_equal(ransac_inliers(xy0, xy1, 1.0 / 430.0), inl)      # deterministic
    assert ransac_inliers(xy0, xy0 + 1e-5, 1.0 / 430.0).all()          # no motion: nothing to test


def test_rotation_prior_keeps_tracks_through_a_fast_turn(big_texture):
    """Pure rotation: the true map is the homography K R^T K^-1; a 5 deg yaw per frame (~38 px)."""
    base = np.ascontiguousarray(big_texture[100:100 + H, 150:150 + W])
    K = PINHOLE.K
    R_step = exp_so3(np.array([0.0, np.radians(5.0), 0.0]))
    tr = FeatureTracker(PINHOLE, CameraConfig(klt_levels=1))
    f0 = tr.track(0.0, base)
    Hm = K @ R_step.T @ np.linalg.inv(K)
    img1 = cv2.warpPerspective(base, Hm, (W, H), flags=cv2.INTER_CUBIC)
    f1 = tr.track(0.05, img1, R_prev_cur=R_step)
    p0, p1 = _flow(f0, f1)
    q = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), Hm)[:, 0]
    assert len(p0) >= 60
    assert np.median(np.linalg.norm(p1 - q, axis=1)) < 0.15
    no_prior = FeatureTracker(PINHOLE, CameraConfig(klt_levels=1))
    no_prior.track(0.0, base)
    assert len(_flow(f0, no_prior.track(0.05, img1))[0]) < len(p0) // 2   # the prior is what made it work


def _slide(big_texture, k, step=(5, 2)):
    """Frame k of the content moving by -step px per frame (features leave on the left/top)."""
    x0, y0 = step[0] * k, step[1] * k
    return np.ascontiguousarray(big_texture[y0:y0 + H, x0:x0 + W])


def test_detection_runs_on_keyframes_and_when_tracks_run_low(big_texture):
    """Ordinary frames detect only below redetect_ratio x max_features (or every redetect_every
    frames); keyframes always refill; redetect_every=1 detects whenever a feature is missing."""
    cfg = CameraConfig(max_features=100, keyframe_parallax_px=1e6, keyframe_min_tracked_ratio=0.0)
    lazy = FeatureTracker(PINHOLE, cfg, redetect_ratio=0.9, redetect_every=10 ** 6)
    eager = FeatureTracker(PINHOLE, cfg, redetect_ratio=1.0, redetect_every=1)
    periodic = FeatureTracker(PINHOLE, cfg, redetect_ratio=0.0, redetect_every=3)
    lazy_new, eager_new, periodic_new = [], [], []
    for k in range(30):
        img = _slide(big_texture, k)
        fl, fe, fp = lazy.track(0.05 * k, img), eager.track(0.05 * k, img), periodic.track(0.05 * k, img)
        assert fl.is_keyframe == fe.is_keyframe == (k == 0)          # only the first frame is a keyframe
        if k == 0:
            assert len(fl) == len(fe) == len(fp) == 100
            continue
        lazy_new.append(fl.counts["new"] > 0)
        if fl.counts["new"] > 0:
            assert fl.counts["tracked"] < 90 and len(fl) > fl.counts["tracked"]
        else:
            assert len(fl) == fl.counts["tracked"]
        eager_new.append(fe.counts["new"] > 0)
        assert (fe.counts["new"] > 0) == (fe.counts["tracked"] < 100)   # refilled whenever short
        periodic_new.append(fp.counts["new"] > 0)
    assert 0 < sum(lazy_new) < sum(eager_new)                       # lazy refills, but rarely
    assert len(lazy.track(1.6, _slide(big_texture, 30))) >= 80        # never far below the budget
    det = np.flatnonzero(periodic_new) + 1
    assert det.size >= 5 and np.all(np.diff(det) >= 3)                # at most every third frame


def test_tracker_klt_agrees_with_klt_match(big_texture):
    """Tracking runs the backward pass on the forward survivors only: same positions and the same
    survivors as the two full passes of klt_match (KLT tracks each point on its own)."""
    cfg = CameraConfig(ransac_threshold_px=0.0, max_features=150)
    tr = FeatureTracker(PINHOLE, cfg)
    img0, img1 = _slide(big_texture, 0), _slide(big_texture, 3)      # 15 px: some leave the view
    f0 = tr.track(0.0, img0)
    f1 = tr.track(0.05, img1)
    px_b, ok = klt_match(img0, img1, f0.px, cfg)
    kept = np.isin(f0.ids, f1.ids)
    assert ok.sum() < len(f0) and np.array_equal(kept, ok)            # nothing else dropped them here
    np.testing.assert_array_equal(f1.px[~f1.is_new], px_b[ok])
    c = f1.counts
    assert c["lost_klt"] + c["lost_fb"] + c["lost_border"] == len(f0) - ok.sum()


def test_fast_detector_budget_and_spacing():
    cfg = CameraConfig(detector="fast", fast_threshold=10, max_features=150, min_feature_dist_px=20.0)
    f = FeatureTracker(PINHOLE, cfg).track(0.0, band_limited(5))
    assert 100 <= len(f) <= 150
    d = np.linalg.norm(f.px[:, None] - f.px[None], axis=2) + np.eye(len(f)) * 1e9
    assert d.min() >= 19.0
    cells = np.minimum((f.px[:, 1] * 6 / H).astype(int), 5) * 8 + np.minimum((f.px[:, 0] * 8 / W).astype(int), 7)
    per_cell = np.bincount(cells, minlength=48)
    # uniform texture: pass 1 (every cell up to its share ceil(150 / 48) = 4) fills the budget
    assert per_cell.max() <= 4 and (per_cell > 0).sum() >= 40


def test_budget_of_flat_cells_goes_to_textured_ones():
    img = band_limited(6)
    img[:, : W // 2] = 100                               # left half flat: no corners there
    f = FeatureTracker(PINHOLE, CameraConfig(max_features=120, min_feature_dist_px=15.0)).track(0.0, img)
    assert len(f) == 120 and (f.px[:, 0] > W // 2 - 5).all()


def test_flat_image_gives_no_features_and_bad_input_is_typed():
    tr = FeatureTracker(PINHOLE)
    assert len(tr.track(0.0, np.full((H, W), 90, np.uint8))) == 0
    with pytest.raises(CalibrationError, match="differs from the camera calibration"):
        tr.track(0.1, np.zeros((480, 752), np.uint8))
    with pytest.raises(DatasetError, match="uint8"):
        tr.track(0.1, np.zeros((H, W), np.float32))
    bgr = np.dstack([band_limited(1)] * 3)
    assert np.array_equal(to_gray(bgr, "bgr8"), band_limited(1))
    assert len(tr.track(0.2, bgr)) > 0


def test_spacing_equals_the_greedy_definition():
    """Spacing keeps, longest track first (older id on ties), every track not within r - 1 px (on
    the rounded pixel grid) of an already kept one: brute-force reference on clustered tracks."""
    rng = np.random.default_rng(3)
    cfg = CameraConfig(min_feature_dist_px=12.0)
    tr = FeatureTracker(PINHOLE, cfg)
    for trial in range(5):
        px = np.concatenate([rng.uniform([0, 0], [W, H], (60, 2)), rng.uniform(200, 260, (40, 2))])
        length = rng.integers(1, 6, len(px))
        ids = rng.permutation(len(px)).astype(np.int64)
        kept_ref: list[int] = []
        for i in np.lexsort((ids, -length)):
            if all(((np.round(px[i]) - np.round(px[j])) ** 2).sum() > 11 ** 2 for j in kept_ref):
                kept_ref.append(int(i))
        assert np.array_equal(tr._spacing(px, length, ids), np.sort(kept_ref))


def test_redetect_settings_come_from_the_config(big_texture):
    """camera.redetect_ratio / redetect_every reach the tracker (explicit arguments still win)."""
    cfg = CameraConfig(max_features=100, keyframe_parallax_px=1e6, keyframe_min_tracked_ratio=0.0,
                       redetect_ratio=0.5, redetect_every=10 ** 6)
    lazy, eager = FeatureTracker(PINHOLE, cfg), FeatureTracker(PINHOLE, cfg, redetect_ratio=1.0, redetect_every=1)
    assert (lazy.redetect_ratio, lazy.redetect_every, eager.redetect_ratio) == (0.5, 10 ** 6, 1.0)
    new_lazy = new_eager = 0
    for k in range(12):
        img = _slide(big_texture, k)
        fl, fe = lazy.track(0.05 * k, img), eager.track(0.05 * k, img)
        assert fl.counts["tracked"] >= 50 or k == 0
        new_lazy += fl.counts["new"] > 0
        new_eager += fe.counts["new"] > 0
        assert (fe.counts["new"] > 0) == (k == 0 or fe.counts["tracked"] < 100)
    assert new_lazy == 1 and new_eager >= 4             # lazy: only the first frame (above half the budget)


def test_radtan_fast_paths_equal_the_generic_lens_functions():
    """project / project_uv / project_xyz (1-D columns) and the radtan Newton undistortion agree
    with the generic (N, 2) lens code: distort() of the normalised point and a Newton loop on
    distort_jacobian()."""
    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.28, 0.07, 2e-4, -1e-4, 0.01))
    rng = np.random.default_rng(4)
    P = np.column_stack([rng.normal(size=(500, 2)), rng.uniform(-0.5, 4.0, 500)])
    P[:3, 2] = 0.0
    front = P[:, 2] > 1e-9
    ref = cam.distort(P[front, :2] / P[front, 2:3]) * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    u, v = cam.project_uv(P)
    assert np.array_equal(np.isnan(u), ~front) and np.array_equal(np.isnan(v), ~front)
    np.testing.assert_array_equal(np.column_stack([u, v])[front], ref)
    np.testing.assert_array_equal(cam.project(P), np.column_stack([u, v]))
    np.testing.assert_array_equal(np.column_stack(cam.project_xyz(P[:, 0], P[:, 1], P[:, 2])), cam.project(P))
    xy_d = rng.uniform(-0.6, 0.6, (300, 2))
    x = xy_d.copy()
    for _ in range(30):                                  # generic Newton on the (N, 2, 2) Jacobians
        f, J = cam.distort_jacobian(x)
        x = x - np.linalg.solve(J, (f - xy_d)[:, :, None])[:, :, 0]
    got, ok = cam.undistort(xy_d, return_converged=True)
    assert ok.all()
    np.testing.assert_allclose(got, x, atol=1e-13)
    np.testing.assert_allclose(cam.distort(got), xy_d, atol=1e-13)


def test_lidar_depth_lookup_chunked_prepare_equals_one_pass():
    """LidarDepthLookup.prepare works in chunks, on columns: the z-buffer equals the direct (N, 3)
    computation (R_GC^T (P - p_GC), exact projection, floor, per-cell min / max) over several chunks."""
    from r2live_ti.estimator import vio

    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.12, 0.02, 1e-4, -2e-4))
    rng = np.random.default_rng(5)
    R_GC, p_GC = exp_so3(np.array([0.3, -0.2, 0.9])), np.array([3.0, -1.0, 0.5])
    look = vio.LidarDepthLookup(cam, keep_scans=3)
    scans = []
    for _ in range(3):                                   # mostly in view (some behind, some outside)
        z = rng.uniform(-2.0, 20.0, 4 * vio._CHUNK // 3 + 17)
        q = np.column_stack([rng.uniform(-1.3, 1.3, z.size) * np.abs(z), rng.uniform(-1.1, 1.1, z.size) * np.abs(z), z])
        scans.append(q @ R_GC.T + p_GC)
    for s in scans:
        look.add_points(s)

    def reference(points):
        p_C = (points - p_GC) @ R_GC
        p_C = p_C[p_C[:, 2] > 0.05]
        px = cam.project(p_C)
        ok = cam.in_image(px)
        uv, z = np.floor(px[ok]).astype(np.int64), p_C[ok, 2]
        cell = (uv[:, 1] // look.cell_px) * look._ncols + uv[:, 0] // look.cell_px
        zmin, zmax = np.full(look._zmin.size, np.inf), np.full(look._zmax.size, -np.inf)
        np.minimum.at(zmin, cell, z)
        np.maximum.at(zmax, cell, z)
        return z.size, zmin, zmax

    for points in (np.concatenate(scans), np.concatenate(scans[1:] + [scans[0][:500]])):
        n, zmin, zmax = reference(points)
        assert look.prepare(R_GC, p_GC) == n > 0.8 * vio._CHUNK          # over more than one chunk
        np.testing.assert_array_equal(look._zmin, zmin)    # the same arithmetic: equal to the bit
        np.testing.assert_array_equal(look._zmax, zmax)
        look.add_points(scans[0][:500])                  # a 4th scan drops the first: rebuilt


def _noisy_boxes_scene(rng, R_GC, p_GC, n=12000):
    """World points (N, 3) of a noisy slanted plane at 2-12 m and a near box in front (depth edges),
    in and just around the view of camera (R_GC, p_GC)."""
    x, y = rng.uniform(-0.9, 0.9, n), rng.uniform(-0.75, 0.75, n)
    z = 6.0 + 3.0 * x + 1.5 * y + rng.normal(0, 0.02, n)             # slanted plane
    box = (np.abs(x) < 0.3) & (np.abs(y) < 0.4)
    z = np.where(box, 2.5 + rng.normal(0, 0.01, n), np.clip(z, 2.0, 12.0))
    q = np.column_stack([x * z, y * z, z])
    return q @ R_GC.T + p_GC


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("lens", ["radtan", "equidistant", "none"])
def test_lidar_depth_lookup_rays_and_lazy_mode_equal_the_full_z_buffer(lens):
    """lookup_rays equals __call__ ray by ray; the lazy lookup (prepare keeps the pose, a lookup
    computes the cells its rays need) returns the same depths and fills those cells of the z-buffer
    with the full prepare's values, to the bit (points at and behind the camera plane included,
    without numerical warnings)."""
    from r2live_ti.estimator import vio

    dist = {"radtan": (-0.12, 0.02, 1e-4, -2e-4), "equidistant": (0.01, -0.005, 0.001, 0.0), "none": ()}[lens]
    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, lens, dist)
    rng = np.random.default_rng(11)
    eager, lazy = vio.LidarDepthLookup(cam, keep_scans=2), vio.LidarDepthLookup(cam, keep_scans=2, lazy=True)
    assert lazy.lazy and not eager.lazy
    found = 0
    for k in range(3):
        R_GC, p_GC = exp_so3(np.array([0.1 * k, -0.2, 0.3 + 0.1 * k])), np.array([1.0, -2.0 + k, 0.5])
        z = np.concatenate([rng.uniform(-0.5, 0.2, 200), [0.05, 1e-9, -1e-9, 1e-300, 0.0]])  # at the camera
        near = np.column_stack([rng.uniform(-1, 1, z.size), rng.uniform(-1, 1, z.size), z]) @ R_GC.T + p_GC
        for look in (eager, lazy):                                     # two scans; the third drops the first
            look.add_points(np.vstack([_noisy_boxes_scene(np.random.default_rng(k), R_GC, p_GC), near]))
        n_view = eager.prepare(R_GC, p_GC)
        assert n_view > 1500 and lazy.prepare(R_GC, p_GC) == -1
        extra = _noisy_boxes_scene(rng, R_GC, p_GC)[:300] * 0.5 + 0.5 * p_GC   # nearer, after prepare:
        for look in (eager, lazy):                                     # in neither z-buffer
            look.add_points(extra)
        px = np.column_stack([rng.uniform(0, W - 1, 60), rng.uniform(0, H - 1, 60)])
        U = cam.unproject(px) @ R_GC.T
        U[:3] = -U[:3]                                                 # behind the camera: no depth
        one = np.array([np.nan if (d := eager(p_GC, u)) is None else d for u in U])
        one_lazy = np.array([np.nan if (d := lazy(p_GC, u)) is None else d for u in U])
        for got in (eager.lookup_rays(p_GC, U), lazy.lookup_rays(p_GC, U), one_lazy):
            np.testing.assert_array_equal(got, one)                    # NaN where one is NaN, else equal
        done = lazy._done
        assert 20 <= done.sum() < 0.1 * done.size                       # only the cells of the rays
        for a, b in ((eager._zmin, lazy._zmin), (eager._zmax, lazy._zmax), (eager._zdepth, lazy._zdepth)):
            np.testing.assert_array_equal(a[done], b[done])
        assert np.isnan(lazy.lookup_rays(p_GC + 0.01, U[:5])).all()      # another origin: no depth
        found += int(np.isfinite(one).sum())
    assert found > 90                                                  # most rays hit a surface


def test_lidar_depth_lookup_lazy_mode_needs_a_lens_without_fold_back():
    """A strong barrel lens folds rays far off axis back into the image: lazy mode is refused
    (the lookup then prepares the full z-buffer)."""
    from r2live_ti.estimator import vio

    folding = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.6, 0.05, 0.0, 0.0))
    assert not vio._lens_is_injective(folding)
    look = vio.LidarDepthLookup(folding, lazy=True)
    assert not look.lazy
    look.add_points(_noisy_boxes_scene(np.random.default_rng(2), np.eye(3), np.zeros(3)))
    assert look.prepare(np.eye(3), np.zeros(3)) > 1000


def test_fewer_klt_levels_for_the_backward_check_and_the_predicted_flow(big_texture):
    """camera.klt_backward_levels / klt_levels_predicted set the pyramid levels of the backward pass
    (started at the previous positions) and of a forward pass started from the rotation prediction.
    With one level each: the true sub-pixel flow, a fast turn tracked with the prediction, and the
    forward-backward check (with RANSAC) still drops the tracks whose patch changed."""
    cfg = CameraConfig(klt_levels=3, klt_backward_levels=0, klt_levels_predicted=1)
    tr = FeatureTracker(PINHOLE, cfg)
    assert (tr._lk["maxLevel"], tr._lk_back["maxLevel"], tr._lk_pred["maxLevel"]) == (3, 0, 1)
    full = FeatureTracker(PINHOLE, CameraConfig(klt_levels=3, klt_backward_levels=-1, klt_levels_predicted=-1))
    assert full._lk_back["maxLevel"] == full._lk_pred["maxLevel"] == 3              # -1: klt_levels
    # 1. exact translation, no prediction (full forward pyramid, one-level backward pass)
    a, b = band_limited(0), band_limited(0, 3.3, -2.1)
    f0, f1 = tr.track(0.0, a), tr.track(0.05, b)
    p0, p1 = _flow(f0, f1)
    assert len(p0) >= 140
    assert np.median(np.linalg.norm(p1 - p0 - [3.3, -2.1], axis=1)) < 0.03
    # 2. a changed patch: a region of b replaced by other texture loses its tracks
    c = b.copy()
    c[150:350, 200:450] = band_limited(9)[150:350, 200:450]
    tr2 = FeatureTracker(PINHOLE, cfg)
    g0 = tr2.track(0.0, a)
    g1 = tr2.track(0.05, c)
    inside = (g0.px[:, 0] > 215) & (g0.px[:, 0] < 435) & (g0.px[:, 1] > 165) & (g0.px[:, 1] < 335)
    # (the one-level check alone passes a few more of them than the full pyramid, 4 vs 2 of 18
    # without RANSAC; RANSAC then leaves 1 in both)
    assert inside.sum() >= 15 and np.isin(g0.ids[inside], g1.ids).sum() <= 1
    clear = ~((g0.px[:, 0] > 185) & (g0.px[:, 0] < 465) & (g0.px[:, 1] > 135) & (g0.px[:, 1] < 365))
    assert np.isin(g0.ids[clear & PINHOLE.in_image(g0.px, 40.0)], g1.ids).mean() > 0.9   # windows clear of it
    # 3. a 5 deg yaw (~38 px) with the rotation prediction and two forward levels
    base = np.ascontiguousarray(big_texture[100:100 + H, 150:150 + W])
    R_step = exp_so3(np.array([0.0, np.radians(5.0), 0.0]))
    Hm = PINHOLE.K @ R_step.T @ np.linalg.inv(PINHOLE.K)
    img1 = cv2.warpPerspective(base, Hm, (W, H), flags=cv2.INTER_CUBIC)
    tr3 = FeatureTracker(PINHOLE, cfg)
    h0 = tr3.track(0.0, base)
    q0, q1 = _flow(h0, tr3.track(0.05, img1, R_prev_cur=R_step))
    q = cv2.perspectiveTransform(q0.reshape(-1, 1, 2), Hm)[:, 0]
    assert len(q0) >= 60 and np.median(np.linalg.norm(q1 - q, axis=1)) < 0.15


# ---- real images ------------------------------------------------------------------------------

def _euroc_frames(n=None, camera="cam0"):
    if not (EUROC / "mav0" / camera / "data.csv").is_file():
        pytest.skip(f"EuRoC micro recording not found at {EUROC} (../shared/data beside the repository)")
    from r2live_ti.io.sources.euroc_source import EurocSource

    src = EurocSource(EUROC, roles=("camera",), cameras=[camera])
    cam = CameraModel.from_calibration(src.calibration())
    frames = []
    for rec in src:
        frames.append(rec)
        if n is not None and len(frames) >= n:
            break
    return cam, frames


@pytest.fixture(scope="module")
def euroc_tracks():
    cam, recs = _euroc_frames()
    tr = FeatureTracker(cam, CameraConfig())
    t0 = recs[0].stamp_ns
    return cam, recs, [tr.track((r.stamp_ns - t0) * 1e-9, r.image) for r in recs]


def test_euroc_cam0_tracks_are_long_and_consistent(euroc_tracks):
    """The first 4.7 s of V1_01 are nearly static (2 mm, 0.15 deg of ground-truth motion), so a
    working tracker keeps almost every corner for the whole sequence and finds the full budget."""
    cam, recs, frames = euroc_tracks
    assert len(frames) == 95
    life = collections.Counter(int(i) for f in frames for i in f.ids)
    lengths = np.array(list(life.values()))
    assert np.median(lengths) >= 0.9 * len(frames)
    assert np.mean([len(f) for f in frames]) >= 140
    # the motion is (almost) a pure rotation: the best-fit rotation between the first and last
    # frames' bearings explains the tracks to a fraction of a pixel (no drift, no outliers)
    p0, p1 = _flow(frames[0], frames[-1])
    a, b = cam.unproject(p0), cam.unproject(p1)
    U, _, Vt = np.linalg.svd(b.T @ a)
    R_fit = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    resid = np.linalg.norm(cam.project(a @ R_fit.T) - p1, axis=1)
    assert len(p0) >= 120 and np.median(resid) < 0.3 and np.percentile(resid, 90) < 0.6
    assert sum(f.is_keyframe for f in frames) <= 3
    for f in frames:
        assert {"detect", "klt", "ransac", "total"} <= set(f.timings_ms)
        assert np.all(np.isfinite(f.xy)) and cam.in_image(f.px).all()


def test_euroc_tracking_is_deterministic(euroc_tracks):
    cam, recs, frames = euroc_tracks
    tr = FeatureTracker(cam, CameraConfig())
    t0 = recs[0].stamp_ns
    for r, ref in zip(recs[:15], frames[:15]):
        f = tr.track((r.stamp_ns - t0) * 1e-9, r.image)
        assert np.array_equal(f.ids, ref.ids) and np.array_equal(f.px, ref.px)
        assert f.is_keyframe == ref.is_keyframe


def test_euroc_stereo_klt_matches_satisfy_the_calibrated_epipolar_geometry(euroc_tracks):
    """cam0 -> cam1 KLT matches at one stamp, checked against the EuRoC extrinsics (T_C0C1)."""
    cam0, recs, frames = euroc_tracks
    from r2live_ti.io.sources.euroc_source import EurocSource

    src = EurocSource(EUROC, roles=("camera",), cameras=["cam0", "cam1"])
    cal = src.calibration()
    cam1 = CameraModel.from_calibration(cal, camera="cam1")
    T01 = np.linalg.inv(np.array(cal["cameras"]["cam0"]["T_IC"])) @ np.array(cal["cameras"]["cam1"]["T_IC"])
    img1 = next(r.image for r in src if r.topic == "cam1" and r.stamp_ns == recs[20].stamp_ns)
    f = frames[20]
    px1, ok = klt_match(recs[20].image, img1, f.px)
    assert ok.sum() >= 30
    xy1 = cam1.pixel_to_normalized(px1[ok])
    R, t = T01[:3, :3], T01[:3, 3]
    E = np.cross(np.eye(3), t) @ R                      # x0^T [t]x R x1 = 0
    h0 = np.column_stack([f.xy[ok], np.ones(ok.sum())])
    h1 = np.column_stack([xy1, np.ones(ok.sum())])
    line = h1 @ E.T
    dist_px = np.abs(np.sum(h0 * line, axis=1)) / np.linalg.norm(line[:, :2], axis=1) * cam0.focal_px
    assert np.median(dist_px) < 0.7


def test_half_resolution_detection_keeps_budget_spacing_and_corner_strength():
    """camera.detect_level 1: Shi-Tomasi on the cv2.pyrDown image, corners mapped back to full
    resolution. The budget, the spacing, the border and the flat-cell rule hold as at level 0; the
    corners pass level 0's quality threshold at full resolution (min-eigenvalue at their pixels;
    median at least half of level 0's corners') and track a sub-pixel translation as exactly."""
    img = band_limited(5)
    cfg = CameraConfig(detect_level=1)
    f0 = FeatureTracker(PINHOLE, CameraConfig(detect_level=0)).track(0.0, img)
    f1 = FeatureTracker(PINHOLE, cfg).track(0.0, img)
    assert len(f1) == 150 and np.all(f1.px == np.round(f1.px))            # full-resolution pixels
    d = np.linalg.norm(f1.px[:, None] - f1.px[None], axis=2) + np.eye(len(f1)) * 1e9
    assert d.min() >= 19.0
    b = cfg.klt_window_px // 2 + 1
    assert PINHOLE.in_image(f1.px, b - 1.0).all()
    eig = cv2.cornerMinEigenVal(img, 3)
    s0 = eig[f0.px[:, 1].round().astype(int), f0.px[:, 0].round().astype(int)]
    s1 = eig[f1.px[:, 1].astype(int), f1.px[:, 0].astype(int)]
    assert np.median(s1) > 0.5 * np.median(s0) and s1.min() >= cfg.gftt_quality * eig.max()   # level 0's threshold
    tr = FeatureTracker(PINHOLE, cfg)
    a, moved = tr.track(0.0, band_limited(0)), tr.track(0.05, band_limited(0, 3.3, -2.1))
    p0, p1 = _flow(a, moved)
    assert len(p0) >= 140 and np.median(np.linalg.norm(p1 - p0 - [3.3, -2.1], axis=1)) < 0.03
    half = band_limited(6)
    half[:, : W // 2] = 100                              # flat left half: its budget goes right
    f = FeatureTracker(PINHOLE, CameraConfig(detect_level=1, max_features=120, min_feature_dist_px=15.0)).track(0.0, half)
    assert len(f) == 120 and (f.px[:, 0] > W // 2 - 5).all()


def test_half_resolution_detection_short_of_the_budget_is_redone_at_full_resolution():
    """Low texture (a flat image with 40 patches of a 1-px checkerboard, which cv2.pyrDown blurs
    away: fewer corners than the budget): the half-resolution pass finds fewer corners than full
    resolution does, so level 1 redoes the detection at level 0 and gets exactly its corners."""
    img = np.full((H, W), 90, np.uint8)
    rng = np.random.default_rng(4)
    checker = np.where((np.arange(8)[:, None] + np.arange(8)[None]) % 2 == 0, 40, 200).astype(np.uint8)
    for u, v in zip(rng.integers(40, W - 40, 40), rng.integers(40, H - 40, 40)):
        img[v:v + 8, u:u + 8] = checker
    f0 = FeatureTracker(PINHOLE, CameraConfig(detect_level=0)).track(0.0, img)
    tr = FeatureTracker(PINHOLE, CameraConfig(detect_level=1))
    mask = np.full(img.shape, 255, np.uint8)
    assert len(tr._candidates(img, mask, 1)) < len(f0) < 150       # the coarse pass falls short
    f1 = tr.track(0.0, img)
    np.testing.assert_array_equal(f1.px, f0.px)


def test_full_resolution_refinement_response_equals_opencv_min_eigenvalue():
    """The Shi-Tomasi response the level-1 corners are refined with (tracker._min_eig) is OpenCV's
    cornerMinEigenVal (blockSize 3, Sobel 3) up to its normalisation (4 * 3 * 255)^-2, and the
    refinement moves each corner onto the strongest response within +- 1 px."""
    from r2live_ti.estimator.vision import tracker as trk

    img = band_limited(9)
    eig = cv2.cornerMinEigenVal(img, 3, ksize=3).astype(np.float64) * (4 * 3 * 255) ** 2
    rng = np.random.default_rng(2)
    u, v = rng.integers(3, W - 3, 400), rng.integers(3, H - 3, 400)
    r = trk._min_eig(img, u, v, 1)
    ref = np.stack([eig[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1).reshape(-1, 3, 3)
    np.testing.assert_allclose(r, ref, rtol=0, atol=1e-5 * eig.max())
    px = np.column_stack([u, v]).astype(np.float64)
    moved = trk._refine_to_full_resolution(img, px, 1)
    assert np.abs(moved - px).max() <= 1.0
    best = ref.reshape(len(u), -1).max(axis=1)
    np.testing.assert_allclose(eig[moved[:, 1].astype(int), moved[:, 0].astype(int)], best, rtol=1e-6)
