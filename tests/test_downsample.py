"""Per-scan voxel downsampling: the Taichi kernel (map/downsample.py, kernels/downsample.py) against
the NumPy reference (estimator/deskew.py), and the reference against a brute-force loop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from r2live_ti.estimator.deskew import (FRAC_SCALE, downsample_select, voxel_downsample_indices,
                                        voxel_first_indices)


def _cloud(seed: int, n: int = 6000) -> np.ndarray:
    """Structured cloud: planes (walls, floor) with noise, a dense blob, exact duplicates, points
    on voxel boundaries and negative coordinates."""
    rng = np.random.default_rng(seed)
    k = n // 4
    wall = np.c_[rng.uniform(-5, 5, k), np.full(k, 3.0) + rng.normal(0, 0.01, k), rng.uniform(-1, 2, k)]
    floor = np.c_[rng.uniform(-5, 5, k), rng.uniform(-3, 3, k), np.full(k, -1.2) + rng.normal(0, 0.01, k)]
    blob = rng.normal([1.0, -1.0, 0.5], 0.05, (k, 3))
    grid = np.round(rng.uniform(-2, 2, (n - 3 * k, 3)) / 0.1) * 0.1   # on the 0.1 m voxel faces
    pts = np.vstack([wall, floor, blob, grid]).astype(np.float32)
    dup = rng.integers(0, pts.shape[0], 200)
    pts = np.vstack([pts, pts[dup]])                                 # exact duplicates -> ties
    return pts[rng.permutation(pts.shape[0])]


def _brute_force(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The documented rule with Python dicts and loops (independent of the vectorised code)."""
    inv = 1.0 / voxel_m
    groups: dict = {}
    for i, p in enumerate(np.asarray(points, np.float64)):
        u = p * inv
        fl = [math.floor(x) for x in u]
        key = tuple(min(max(f, -(1 << 20)), (1 << 20) - 1) for f in fl)
        frac = [math.floor((x - f) * FRAC_SCALE) for x, f in zip(u, fl)]
        groups.setdefault(key, []).append((i, frac))
    out = []
    for members in groups.values():
        n = len(members)
        S = [sum(f[a] for _, f in members) for a in range(3)]
        best = min(members, key=lambda m: (sum((n * m[1][a] - S[a]) ** 2 for a in range(3)), m[0]))
        out.append(best[0])
    return np.sort(np.array(out))


def test_reference_matches_brute_force():
    pts = _cloud(0, 1500)
    for voxel in (0.1, 0.3, 0.5):
        np.testing.assert_array_equal(voxel_downsample_indices(pts, voxel), _brute_force(pts, voxel))


def test_reference_picks_a_point_near_the_float_centroid():
    """The integer test (1/1024 voxel resolution) picks a point whose distance to the float
    centroid is within a quantisation step of the best one."""
    pts = _cloud(1, 3000).astype(np.float64)
    voxel = 0.3
    idx = voxel_downsample_indices(pts, voxel)
    keys = np.floor(pts / voxel).astype(np.int64)
    _, grp = np.unique(keys, axis=0, return_inverse=True)
    grp = grp.reshape(-1)
    assert idx.size == grp.max() + 1                   # one point per voxel
    assert len(set(grp[idx].tolist())) == idx.size
    tol = 2.0 * math.sqrt(3) * voxel / FRAC_SCALE
    for g in grp[idx][:300]:
        members = np.flatnonzero(grp == g)
        c = pts[members].mean(0)
        d = np.linalg.norm(pts[members] - c, axis=1)
        chosen = idx[grp[idx] == g][0]
        assert np.linalg.norm(pts[chosen] - c) <= d.min() + tol


def test_first_indices_and_select_reference():
    pts = _cloud(2, 2000)
    first = voxel_first_indices(pts, 0.5)
    keys = [tuple(k) for k in np.floor(pts.astype(np.float64) * (1 / 0.5)).astype(np.int64)]
    seen, expect = set(), []
    for i, k in enumerate(keys):
        if k not in seen:
            seen.add(k)
            expect.append(i)
    np.testing.assert_array_equal(first, expect)
    keep, sub = downsample_select(pts, 0.1, 0.5)
    np.testing.assert_array_equal(keep, voxel_downsample_indices(pts, 0.1))
    np.testing.assert_array_equal(sub, voxel_first_indices(pts[keep], 0.5))
    keep0, sub0 = downsample_select(pts, 0.0, 0.0)
    np.testing.assert_array_equal(keep0, np.arange(pts.shape[0]))
    np.testing.assert_array_equal(sub0, np.arange(pts.shape[0]))


@pytest.fixture(scope="module")
def ds(ti_cpu):
    from r2live_ti.map.downsample import VoxelDownsampler

    return VoxelDownsampler()


@pytest.mark.parametrize("fine,coarse", [(0.1, 0.3), (0.1, 0.5), (0.3, 0.0), (0.0, 0.3), (0.05, 0.3)])
def test_kernel_matches_reference(ds, fine, coarse):
    for seed in (3, 4):
        pts = _cloud(seed)
        keep, sub = ds.select(pts, fine, coarse)
        rk, rs = downsample_select(pts, fine, coarse)
        np.testing.assert_array_equal(keep, rk)
        np.testing.assert_array_equal(sub, rs)


def test_kernel_matches_reference_on_far_points(ds):
    """Keys are clipped at +-2^20 voxels per axis in both implementations."""
    rng = np.random.default_rng(8)
    pts = np.vstack([_cloud(8, 2000), rng.uniform(-3e5, 3e5, (500, 3))]).astype(np.float32)
    for fine, coarse in ((0.1, 0.3), (0.5, 0.0)):
        for x, y in zip(ds.select(pts, fine, coarse), downsample_select(pts, fine, coarse)):
            np.testing.assert_array_equal(x, y)


def test_kernel_grows_and_is_deterministic(ds):
    small, big = _cloud(5, 500), _cloud(6, 30000)
    a = ds.select(small, 0.1, 0.3)
    b = ds.select(big, 0.1, 0.3)                      # storage grows geometrically
    c = ds.select(small, 0.1, 0.3)                    # and is reused for a smaller scan
    for x, y in zip(a, c):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(b, downsample_select(big, 0.1, 0.3)):
        np.testing.assert_array_equal(x, y)
    e = ds.select(np.zeros((0, 3), np.float32), 0.1, 0.3)
    assert e[0].size == 0 and e[1].size == 0
    with pytest.raises(ValueError):
        ds.select(np.zeros((4, 2), np.float32), 0.1, 0.3)


def test_estimator_preprocess_same_with_kernel(ds):
    """The Estimator gives the same preprocessed scan with the kernel as with the reference."""
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.types import LidarScan

    pts = _cloud(7, 8000)
    pts[::97] = np.nan                                # non-finite points are dropped first
    rng = np.random.default_rng(7)
    scan = LidarScan(10**9, pts, np.sort(rng.uniform(0, 0.1, pts.shape[0])).astype(np.float32),
                     intensity=rng.uniform(0, 1, pts.shape[0]).astype(np.float32))
    cfg = Config()
    outs = []
    for d in (None, ds):
        est = Estimator(cfg, {}, None, t0_ns=0, camera=False, downsampler=d)
        outs.append(est._preprocess(scan) + (est._map_intensity,))
    for x, y in zip(*outs):
        np.testing.assert_array_equal(x, y)
    assert 0 < outs[0][2].size < outs[0][0].shape[0] < pts.shape[0]


def _steps(seed: int, K: int = 21, rate_scale: float = 0.5):
    from r2live_ti.estimator.imu import ImuStep
    from r2live_ti.geometry import exp_so3

    rng = np.random.default_rng(seed)
    R, p, v = exp_so3(rng.normal(size=3)), rng.normal(size=3), np.array([1.0, 0.2, 0.0])
    steps = []
    for k in range(K):
        w, a = rng.normal(size=3) * rate_scale, rng.normal(size=3)
        steps.append(ImuStep(k * 0.005, 0.005, R, p, v, w, a))
        R, p, v = R @ exp_so3(w * 0.005), p + v * 0.005 + 0.5 * a * 0.005 ** 2, v + a * 0.005
    return steps, R, p


@pytest.mark.parametrize("rate_scale", [0.5, 40.0])   # small-angle series and the exact branch
def test_deskew_kernel_matches_numpy(ds, rate_scale):
    from r2live_ti.estimator.deskew import deskew_points, deskew_table

    steps, R_end, p_end = _steps(9, rate_scale=rate_scale)
    rng = np.random.default_rng(9)
    pts = rng.normal(size=(3000, 3)) * 20
    t = rng.uniform(-0.01, 0.12, 3000)                 # includes points before / after the steps
    ref = deskew_points(pts, t, steps, R_end, p_end)
    got = ds.deskew(pts, t, *deskew_table(steps, R_end, p_end))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-11)
    assert np.abs(ref - pts).max() > 0.01               # the motion moved the points
    assert ds.deskew(pts[:0], t[:0], *deskew_table(steps, R_end, p_end)).shape == (0, 3)


@pytest.mark.slow
def test_lio_same_trajectory_with_kernels(demo_recording, ds):
    """End to end (LIO on the simulated demo): handing the kernels to the Estimator gives the
    same trajectory as the NumPy preprocessing (same points; deskew equal to ~1e-14 m)."""
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator, FrameProcessed
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap

    cfg = Config()
    poses = []
    for d in (None, ds):
        src = open_source(demo_recording, io_config=cfg.io, roles=("imu", "lidar"))
        est = Estimator(cfg, src.calibration(), VoxelMap(cfg.map, cfg.lidar), camera=False, downsampler=d)
        out = []
        est.subscribe(lambda e, out=out: out.append(e) if isinstance(e, FrameProcessed) else None)
        for rec in src:
            est.feed(rec)
        est.finish()
        src.close()
        poses.append(np.array([np.r_[f.p_GI, f.R_GI.ravel()] for f in out]))
        assert [f.health["n_points_map"] for f in out] and len(out) > 30
    assert poses[0].shape == poses[1].shape
    np.testing.assert_allclose(poses[1], poses[0], rtol=0, atol=1e-6)


def test_serial_and_parallel_kernels_agree(ti_cpu):
    from r2live_ti.estimator.deskew import deskew_table
    from r2live_ti.map.downsample import VoxelDownsampler

    a, b = VoxelDownsampler(serial=True), VoxelDownsampler(serial=False)
    pts = _cloud(10)
    for x, y in zip(a.select(pts, 0.1, 0.3), b.select(pts, 0.1, 0.3)):
        np.testing.assert_array_equal(x, y)
    steps, R_end, p_end = _steps(11)
    t = np.random.default_rng(11).uniform(0, 0.1, pts.shape[0])
    tab = deskew_table(steps, R_end, p_end)
    np.testing.assert_array_equal(a.deskew(pts, t, *tab), b.deskew(pts, t, *tab))
