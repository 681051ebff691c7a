"""Simulated LiDAR: points on surfaces at their own pose, patterns, noise, limits, determinism."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from r2live_ti.errors import ConfigError
from r2live_ti.sim import textures as tx
from r2live_ti.sim.lidar import LIDAR_MODELS, lidar_spec, scan_pattern, simulate_scan
from r2live_ti.sim.raycast import RayCaster
from r2live_ti.sim.world import Material, WorldBuilder, build_world


@pytest.fixture(scope="module")
def demo(ti_cpu):
    w = build_world("demo", 0)
    return w, RayCaster(w)


def moving_pose(t):
    """Walking at 1.5 m/s along x while yawing at 3 rad/s and wobbling (fast, to show distortion)."""
    t = np.asarray(t, np.float64) - 1.0
    p = np.stack([3.0 + 1.5 * t, 2.5 + 0.2 * np.sin(4.0 * t), 1.4 + 0.05 * np.sin(9.0 * t)], axis=1)
    rv = np.stack([0.1 * np.sin(6.0 * t), 0.15 * np.sin(5.0 * t), 3.0 * t], axis=1)
    return Rotation.from_rotvec(rv).as_matrix(), p


def _to_world(points_L, times_s):
    R, p = moving_pose(times_s)
    return np.einsum("nij,nj->ni", R, points_L.astype(np.float64)) + p


@pytest.mark.parametrize("model", LIDAR_MODELS)
def test_noise_free_points_lie_on_surfaces_at_their_own_pose(demo, model):
    w, rc = demo
    spec = lidar_spec(model).noiseless()
    rng = np.random.default_rng(0)
    scan, truth = simulate_scan(rc, moving_pose, 1.0, rng, spec, with_truth=True)
    assert scan.points_L.dtype == np.float32 and scan.points_L.shape[0] > 0.8 * spec.points_per_scan
    times = 1.0 + scan.time_offset_s.astype(np.float64)
    pts_G = _to_world(scan.points_L, times)
    dist, _ = w.closest_surface(pts_G)
    assert dist.max() < 1e-4
    # and on the very surface the beam hit (not just near some other surface)
    sid = truth.surface_id
    rel = pts_G - w.corner[sid]
    assert np.abs(np.einsum("nk,nk->n", rel, w.normal[sid])).max() < 1e-4
    # the motion distortion is real: one pose for the whole sweep leaves points off the walls
    R0, p0 = moving_pose(np.array([1.0]))
    rigid = scan.points_L.astype(np.float64) @ R0[0].T + p0[0]
    assert np.percentile(w.min_distance(rigid[::7]), 90) > 0.02


def test_avia_pattern_fov_timing_and_growing_coverage():
    spec = lidar_spec("avia")
    d, offs, ring = scan_pattern(spec, 0.0)
    assert d.shape == (24000, 3) and spec.points_per_scan == 24000
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    az, el = np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(d[:, 2]))
    assert np.abs(az).max() <= 35.2 + 1e-6 and np.abs(el).max() <= 38.6 + 1e-6
    assert np.abs(az).max() > 34.0 and np.abs(el).max() > 37.5  # fills the field of view
    assert offs.min() >= 0.0 and offs.max() < 0.1 and np.all(np.diff(offs) > 0)
    assert set(np.unique(ring)) == set(range(6))

    def coverage(n_scans):
        bins = np.zeros((142, 155), bool)  # 0.5 deg cells
        for i in range(n_scans):
            di, _, _ = scan_pattern(spec, 0.1 * i)
            a = np.degrees(np.arctan2(di[:, 1], di[:, 0]))
            e = np.degrees(np.arcsin(di[:, 2]))
            inside = (a / 35.2) ** 2 + (e / 38.6) ** 2 < 0.9
            bins[((a[inside] + 35.2) / 0.5).astype(int), ((e[inside] + 38.6) / 0.5).astype(int)] = True
        return bins.sum()

    c1, c5 = coverage(1), coverage(5)
    assert c5 > 1.5 * c1  # non-repetitive: new directions every scan
    d2, _, _ = scan_pattern(spec, 0.1)
    assert not np.allclose(d2, d)


@pytest.mark.parametrize("model,n_rings,lo_deg,hi_deg", [("velodyne32", 32, -30.67, 10.67),
                                                        ("ouster64", 64, -16.6, 16.6)])
def test_spinning_patterns(model, n_rings, lo_deg, hi_deg):
    spec = lidar_spec(model)
    d, offs, ring = scan_pattern(spec, 0.0)
    el = np.degrees(np.arcsin(d[:, 2]))
    assert len(np.unique(ring)) == n_rings
    assert el.min() == pytest.approx(lo_deg, abs=1e-3) and el.max() == pytest.approx(hi_deg, abs=1e-3)
    az = np.unwrap(np.arctan2(d[ring == 0, 1], d[ring == 0, 0]))
    assert np.all(np.diff(az) < 0) and np.ptp(az) > np.radians(359.0)  # one clockwise revolution
    assert np.all(np.diff(offs) >= 0) and offs.max() < spec.scan_period_s
    # per-point time follows the azimuth: equal columns -> equal (ring-0) times
    assert np.allclose(np.diff(offs[ring == 0]), spec.scan_period_s / spec.columns, atol=1e-6)


def test_range_noise_intensity_and_dropouts(demo):
    w, rc = demo
    spec = lidar_spec("avia", dropout_prob=0.05)
    static = lambda t: (np.repeat(np.eye(3)[None], len(t), 0), np.tile([3.0, 2.5, 1.4], (len(t), 1)))  # noqa: E731
    scan, truth = simulate_scan(rc, static, 0.0, np.random.default_rng(1), spec, with_truth=True)
    err = np.linalg.norm(scan.points_L.astype(np.float64), axis=1) - truth.range_true_m
    assert abs(err.std() - 0.02) < 0.002 and abs(err.mean()) < 0.002
    clean = simulate_scan(rc, static, 0.0, np.random.default_rng(1), spec.noiseless())
    kept = scan.points_L.shape[0] / clean.points_L.shape[0]
    assert 0.93 < kept < 0.97  # ~5 % dropped at random
    assert scan.intensity.min() >= 0.0 and scan.intensity.max() <= 255.0 and scan.intensity.std() > 5.0


def test_range_limits(ti_cpu):
    bld = WorldBuilder("near", 0)
    mat = Material(tx.UNIFORM, (0.8, 0.8, 0.8), (0, 0, 0), 1.0, (0, 0, 0, 0))
    bld.quad((0.05, 1.0, -1.0), (0, -2.0, 0), (0, 0, 2.0), mat)   # 5 cm in front: blocks and is too near
    bld.quad((-150.0, -100.0, -100.0), (0, 200.0, 0), (0, 0, 200.0), mat)  # 150 m behind: too far
    w = bld.build(np.zeros((2, 3)))
    rc = RayCaster(w)
    ident = lambda t: (np.repeat(np.eye(3)[None], len(t), 0), np.zeros((len(t), 3)))  # noqa: E731
    for model in LIDAR_MODELS:
        scan = simulate_scan(rc, ident, 0.0, np.random.default_rng(0), lidar_spec(model).noiseless())
        r = np.linalg.norm(scan.points_L, axis=1)
        assert np.all((r >= 0.1) & (r <= 100.0))
    far = simulate_scan(rc, ident, 0.0, np.random.default_rng(0),
                        lidar_spec("velodyne32", max_range_m=200.0, min_signal=0.0).noiseless())
    assert np.linalg.norm(far.points_L, axis=1).max() > 149.0  # the far wall appears once in range


def test_same_rng_same_scan_and_bad_pose_fn(demo):
    w, rc = demo
    a = simulate_scan(rc, moving_pose, 1.0, np.random.default_rng(4), "avia")
    b = simulate_scan(rc, moving_pose, 1.0, np.random.default_rng(4), "avia")
    c = simulate_scan(rc, moving_pose, 1.0, np.random.default_rng(5), "avia")
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert not np.array_equal(a.points_L[:100], c.points_L[:100])
    with pytest.raises(ConfigError, match="pose_fn"):
        simulate_scan(rc, lambda t: (np.eye(3), np.zeros(3)), 0.0, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="unknown LiDAR"):
        lidar_spec("hdl64")
