"""Voxel map (Taichi kernels vs the NumPy reference): insertion, downsampling, determinism, kNN,
eviction, tombstones/rebuild and bounded memory."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from r2live_ti.config import Config, replace
from r2live_ti.errors import ConfigError, RuntimeBackendError
from r2live_ti.map import VoxelMap
from r2live_ti.map.common import NEIGHBOURS_7, NEIGHBOURS_27, pack_keys


def make_cfg(**map_kw):
    return replace(Config(), map=map_kw) if map_kw else Config()


def clustered_cloud(rng, n, centre=(0.0, 0.0, 0.0), spread=4.0):
    """Points on a few random planes plus a blob: realistic density variation."""
    parts = []
    for _ in range(4):
        nrm = rng.normal(size=3)
        nrm /= np.linalg.norm(nrm)
        u = np.cross(nrm, [1.0, 0.0, 0.0])
        if np.linalg.norm(u) < 1e-3:
            u = np.cross(nrm, [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(nrm, u)
        a, b = rng.uniform(-spread, spread, (2, n // 5))
        parts.append(a[:, None] * u + b[:, None] * v + rng.normal(0, 0.01, (n // 5, 1)) * nrm)
    parts.append(rng.normal(0, spread / 3, (n - 4 * (n // 5), 3)))
    return (np.concatenate(parts) + np.asarray(centre)).astype(np.float32)


@pytest.fixture()
def maps(ti_cpu):
    cfg = make_cfg(capacity_voxels=20_000)
    return VoxelMap(cfg.map, cfg.lidar, backend="taichi"), VoxelMap(cfg.map, cfg.lidar, backend="numpy")


def assert_same_content(a: VoxelMap, b: VoxelMap):
    ca, cb = a.voxel_contents(), b.voxel_contents()
    assert ca.keys() == cb.keys()
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k])
    assert a.num_voxels == b.num_voxels and a.num_points == b.num_points


def test_insert_matches_reference(maps):
    tmap, nmap = maps
    rng = np.random.default_rng(1)
    for step in range(3):
        cloud = clustered_cloud(rng, 6000, centre=(step * 1.5, 0.0, 0.0))
        assert tmap.insert(cloud, np.zeros(3)) == nmap.insert(cloud, np.zeros(3))
    assert_same_content(tmap, nmap)
    np.testing.assert_array_equal(tmap.points(), nmap.points())
    assert tmap.num_points == len(tmap.points()) > 0


def test_downsampling_rule_by_hand(ti_cpu):
    # One voxel (0.5 m), min distance 0.1 m, first come first kept:
    # x = 0.01 keep; 0.06 (0.05 from 0.01) skip; 0.12 keep; 0.15 (0.03 from 0.12) skip; 0.30 keep.
    cfg = make_cfg(voxel_size_m=0.5, insert_min_dist_m=0.1, points_per_voxel=20, capacity_voxels=1024)
    pts = np.array([[x, 0.2, 0.2] for x in (0.01, 0.06, 0.12, 0.15, 0.30)], np.float32)
    for backend in ("taichi", "numpy"):
        m = VoxelMap(cfg.map, cfg.lidar, backend=backend)
        assert m.insert(pts, np.zeros(3)) == 3
        np.testing.assert_array_equal(m.points()[:, 0], np.float32([0.01, 0.12, 0.30]))
        # a second batch is checked against what is stored: 0.205 is 0.085 from 0.12 -> skipped
        assert m.insert(np.array([[0.205, 0.2, 0.2], [0.45, 0.2, 0.2]], np.float32), np.zeros(3)) == 1
        assert m.num_points == 4 and m.num_voxels == 1


def test_voxel_point_cap(ti_cpu):
    cfg = make_cfg(voxel_size_m=1.0, insert_min_dist_m=0.0, points_per_voxel=5, capacity_voxels=1024)
    pts = np.random.default_rng(2).uniform(0.0, 0.99, (50, 3)).astype(np.float32)
    for backend in ("taichi", "numpy"):
        m = VoxelMap(cfg.map, cfg.lidar, backend=backend)
        assert m.insert(pts, np.zeros(3)) == 5
        np.testing.assert_array_equal(m.points(), pts[:5])  # first come, first kept


def test_invalid_points_are_dropped_and_counted(maps):
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [np.inf, 1, 1], [1e9, 0, 0], [2.0, 2.0, 3.0]], np.float32)
    for m in maps:
        assert m.insert(pts, np.zeros(3)) == 2
        assert m.stats["dropped_invalid"] == 3
        assert np.all(np.isfinite(m.points()))


def test_taichi_map_is_deterministic(ti_cpu):
    cfg = make_cfg(capacity_voxels=8192)
    rng = np.random.default_rng(3)
    clouds = [clustered_cloud(rng, 5000, centre=(i, 0.5 * i, 0.0)) for i in range(3)]
    runs = []
    for _ in range(2):
        m = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
        for c in clouds:
            m.insert(c, np.zeros(3))
        q = clustered_cloud(np.random.default_rng(4), 3000)
        ne = m.lidar_normal_equations(q, np.eye(3), np.zeros(3))
        runs.append((m.points(), m.knn(q, 5), ne))
    (p0, (d0, k0), n0), (p1, (d1, k1), n1) = runs
    np.testing.assert_array_equal(p0, p1)
    np.testing.assert_array_equal(d0, d1)
    np.testing.assert_array_equal(k0, k1)
    assert n0.A.tobytes() == n1.A.tobytes() and n0.b.tobytes() == n1.b.tobytes()


def _search_covers_ball(q, r, vs, neighbours):
    """True where the ball (q, r) lies inside the searched voxel set (own + 6 faces, or 27)."""
    lo = q - np.floor(q / vs) * vs          # distance to the lower faces of the own voxel
    hi = vs - lo
    if neighbours == 27:
        return r <= vs
    ok = r <= vs
    for a in range(3):
        for b in range(a + 1, 3):
            for ga in (lo[:, a], hi[:, a]):
                for gb in (lo[:, b], hi[:, b]):
                    ok &= ga ** 2 + gb ** 2 >= r ** 2   # ball misses the edge neighbour
    return ok


@pytest.mark.parametrize("neighbours", [7, 27])
def test_knn_exact_vs_brute_force_and_ckdtree(ti_cpu, neighbours):
    cfg = make_cfg(capacity_voxels=20_000, knn_neighbours=neighbours, voxel_size_m=1.0)
    rng = np.random.default_rng(5)
    cloud = clustered_cloud(rng, 10_000)
    tmap = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
    nmap = VoxelMap(cfg.map, cfg.lidar, backend="numpy")
    tmap.insert(cloud, np.zeros(3))
    nmap.insert(cloud, np.zeros(3))
    stored = tmap.points().astype(np.float64)
    queries = clustered_cloud(rng, 3000) + rng.normal(0, 0.05, (3000, 3)).astype(np.float32)
    k = 5
    d_t, p_t = tmap.knn(queries, k)
    d_n, p_n = nmap.knn(queries, k)
    # same candidate set semantics in both backends (over all queries)
    np.testing.assert_allclose(d_t, d_n, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(p_t, p_n)
    # brute force over every stored point, and cKDTree, where the true neighbours are searched
    d_bf = np.empty((len(queries), k))
    for s in range(0, len(queries), 200):  # brute force over every stored point (chunked)
        diff = queries[s:s + 200].astype(np.float64)[:, None, :] - stored[None, :, :]
        d_bf[s:s + 200] = np.sort(np.sqrt(np.einsum("mnj,mnj->mn", diff, diff)), axis=1)[:, :k]
    d_kd, _ = cKDTree(stored).query(queries.astype(np.float64), k=k)
    covered = _search_covers_ball(queries.astype(np.float64), d_bf[:, -1], 1.0, neighbours)
    assert covered.sum() > 300
    np.testing.assert_allclose(d_t[covered], d_bf[covered], rtol=1e-6, atol=1e-6)  # f32 ranking
    np.testing.assert_allclose(d_t[covered], d_kd[covered], rtol=1e-6, atol=1e-6)
    # elsewhere the search set is a subset: never closer than the true neighbours
    assert np.all(d_t >= d_bf - 1e-6)


def test_knn_padding_far_from_map(maps):
    for m in maps:
        m.insert(np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]], np.float32), np.zeros(3))
        d, p = m.knn(np.array([[0.2, 0.2, 0.2], [50.0, 50.0, 50.0]], np.float32), 3)
        assert np.isfinite(d[0, :2]).all() and np.isinf(d[0, 2]) and np.isnan(p[0, 2]).all()
        assert np.isinf(d[1]).all() and np.isnan(p[1]).all()


def test_evict_far_matches_reference(maps):
    tmap, nmap = maps
    rng = np.random.default_rng(6)
    near, far = clustered_cloud(rng, 4000), clustered_cloud(rng, 4000, centre=(300.0, 0.0, 0.0))
    for m in maps:
        m.insert(near, np.zeros(3))
        m.insert(far, np.zeros(3))
    n_far_voxels = len({tuple(k) for k in np.floor(far / 0.5).astype(int)})
    for m in maps:
        assert m.evict_far(np.zeros(3)) == n_far_voxels  # evict_radius_m = 150
        assert np.all(np.linalg.norm(m.points(), axis=1) < 160.0)
    assert_same_content(tmap, nmap)


def test_capacity_bounded_long_run_with_tombstones_and_rebuilds(ti_cpu):
    """A long drive through fresh space with a small table: memory (voxels) stays bounded,
    farthest voxels go first, tombstones are reused or rebuilt away, and both backends agree."""
    cfg = make_cfg(capacity_voxels=1024, voxel_size_m=1.0, evict_radius_m=40.0)
    tmap = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
    nmap = VoxelMap(cfg.map, cfg.lidar, backend="numpy")
    rng = np.random.default_rng(7)
    for step in range(120):
        sensor = np.array([2.0 * step, 0.0, 0.0])
        cloud = (sensor + rng.uniform(-6, 6, (600, 3))).astype(np.float32)
        for m in (tmap, nmap):
            m.insert(cloud, sensor)
            m.evict_far(sensor)
            assert m.num_voxels <= 0.8 * 1024
        if step % 30 == 29:
            assert_same_content(tmap, nmap)
    assert tmap.stats["evicted_voxels"] > 1024 and tmap.stats["rebuilds"] + tmap.stats["tombstones"] > 0
    assert tmap.stats["rebuilds"] >= 1
    assert_same_content(tmap, nmap)
    # lookups stay exact after many evictions / rebuilds
    q = (np.array([238.0, 0.0, 0.0]) + rng.uniform(-5, 5, (500, 3))).astype(np.float32)
    np.testing.assert_array_equal(tmap.knn(q, 5)[1], nmap.knn(q, 5)[1])
    # the remaining voxels are the ones nearest to the last sensor position
    assert np.max(np.abs(tmap.points()[:, 0] - 238.0)) < 41.0


def test_farthest_first_when_full(ti_cpu):
    # 700 voxels along x, then 200 more: 700 + 200 > 0.7 * 1024, so the farthest are evicted until
    # live + 200 <= 0.6 * 1024 = 614, i.e. 414 of the first 700 stay (x = 0.5 .. 413.5).
    cfg = make_cfg(capacity_voxels=1024, voxel_size_m=1.0, evict_radius_m=1e4)
    a = np.c_[np.arange(700) + 0.5, np.full(700, 0.5), np.full(700, 0.5)].astype(np.float32)
    b = np.c_[np.arange(200) + 0.5, np.full(200, 5.5), np.full(200, 0.5)].astype(np.float32)
    for backend in ("taichi", "numpy"):
        m = VoxelMap(cfg.map, cfg.lidar, backend=backend)
        assert m.insert(a, np.zeros(3)) == 700
        assert m.insert(b, np.zeros(3)) == 200
        assert m.num_voxels == 614
        pts = m.points()
        np.testing.assert_array_equal(np.sort(pts[pts[:, 1] < 1.0, 0]), np.arange(414) + 0.5)


def test_clear_and_reuse(maps):
    for m in maps:
        m.insert(clustered_cloud(np.random.default_rng(9), 2000), np.zeros(3))
        m.clear()
        assert m.num_voxels == 0 and m.num_points == 0 and len(m.points()) == 0
        assert m.insert(np.array([[1.0, 1.0, 1.0]], np.float32), np.zeros(3)) == 1


def test_unknown_backend_and_uninitialised_taichi(monkeypatch):
    cfg = Config()
    with pytest.raises(ConfigError, match="backend"):
        VoxelMap(cfg.map, cfg.lidar, backend="cuda-magic")
    from r2live_ti import runtime
    monkeypatch.setattr(runtime, "current_arch", lambda: None)
    with pytest.raises(RuntimeBackendError, match="runtime.init"):
        VoxelMap(cfg.map, cfg.lidar, backend="taichi")


def test_neighbour_orders_are_consistent():
    assert len({tuple(r) for r in NEIGHBOURS_27.tolist()}) == 27
    assert np.array_equal(NEIGHBOURS_27[:7], NEIGHBOURS_7)
    from r2live_ti.kernels.voxel_hash import OFFSETS_7, OFFSETS_27
    assert np.array_equal(np.array(OFFSETS_7), NEIGHBOURS_7)
    assert np.array_equal(np.array(OFFSETS_27), NEIGHBOURS_27)
    # packed keys sort like (x, y, z) tuples
    keys = np.array([[-1, 5, 2], [-1, -5, 9], [3, 0, 0], [-2, 100, 100]], np.int32)
    order = np.argsort(pack_keys(keys))
    assert [tuple(k) for k in keys[order]] == sorted(tuple(k) for k in keys.tolist())


def _awkward_clouds(rng):
    """Random clouds with duplicates, non-finite points, out-of-key-range points and far spreads."""
    for trial in range(120):
        n = int(rng.integers(0, 2000))
        pts = rng.normal(0, rng.uniform(0.1, 50), (n, 3)).astype(np.float32)
        if n and trial % 3 == 0:
            pts[rng.integers(0, n, 5)] = np.nan
        if n and trial % 5 == 0:
            pts[rng.integers(0, n, 3)] = 1e9                  # beyond the 2^20-voxel key range
        if n and trial % 11 == 0:
            pts[rng.integers(0, n, 3), 1] = np.inf
        if n and trial % 7 == 0:
            pts = np.round(pts)                               # many points per voxel, exact ties
        if n and trial % 17 == 0:                             # keys too far apart for the composite
            pts[rng.integers(0, n, 3)] = rng.choice([-1.0, 1.0], (3, 3)) * 500000.2
        yield pts
    yield np.full((7, 3), np.nan, np.float32)


def _reference_voxel_keys(pts, voxel_size_m):
    """The defining computation of map.common.voxel_keys: floor in float64, (N, 3) reductions."""
    from r2live_ti.map.common import KEY_LIMIT

    with np.errstate(invalid="ignore"):
        k = np.floor(pts.astype(np.float64) / float(voxel_size_m))
    ok = np.all(np.isfinite(k), axis=1) & np.all(np.abs(k) < KEY_LIMIT, axis=1)
    k[~ok] = 0
    return k.astype(np.int32), ok


def _reference_group_by_voxel(pts, voxel_size_m):
    """(points, keys, packed, offsets, n_invalid) by a stable argsort of the packed keys."""
    keys, ok = _reference_voxel_keys(pts, voxel_size_m)
    pts, keys = pts[ok], keys[ok]
    packed = pack_keys(keys)
    order = np.argsort(packed, kind="stable")
    ps = packed[order]
    starts = np.flatnonzero(np.r_[True, ps[1:] != ps[:-1]]) if len(ps) else np.zeros(0, np.int64)
    return {"points": np.ascontiguousarray(pts[order]), "keys": np.ascontiguousarray(keys[order][starts]),
            "packed": ps[starts], "offsets": np.r_[starts, len(ps)].astype(np.int32),
            "n_invalid": int((~ok).sum())}


def test_insert_grouping_equals_its_definition():
    """map.common's insert-path grouping (column-wise voxel_keys, composite-key stable_key_order,
    group_by_voxel) gives exactly the keys, stable order and InsertBatch of the straightforward
    definition (axis reductions, stable argsort of the packed keys)."""
    from r2live_ti.map.common import group_by_voxel, stable_key_order, voxel_keys

    rng = np.random.default_rng(11)
    for pts in _awkward_clouds(rng):
        k_ref, ok_ref = _reference_voxel_keys(pts, 0.5)
        k, ok = voxel_keys(pts, 0.5)
        np.testing.assert_array_equal(k, k_ref)
        np.testing.assert_array_equal(ok, ok_ref)
        np.testing.assert_array_equal(stable_key_order(k), np.argsort(pack_keys(k), kind="stable"))
        a, b = _reference_group_by_voxel(pts, 0.5), group_by_voxel(pts, 0.5)
        assert a["n_invalid"] == b.n_invalid
        for name in ("points", "keys", "packed", "offsets"):
            x, y = a[name], getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_hash_blocks_lattice_worst_case(ti_cpu):
    """Every 4th voxel on each axis (negative keys included): all keys share one offset in their
    hash block, so only 1 slot in 64 is anyone's home slot. Filling the map to its hard limit
    must still store every voxel (the probe stride visits every slot) and find each again."""
    cfg = make_cfg(capacity_voxels=1024, voxel_size_m=1.0, insert_min_dist_m=0.0)
    g = np.arange(-5, 5) * 4
    keys = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)[:800]
    pts = (keys + 0.5).astype(np.float32)
    tmap = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
    nmap = VoxelMap(cfg.map, cfg.lidar, backend="numpy")
    assert tmap.insert(pts, np.zeros(3)) == nmap.insert(pts, np.zeros(3)) == len(pts)
    assert_same_content(tmap, nmap)
    d, p = tmap.knn(pts, 1)
    np.testing.assert_array_equal(d[:, 0], 0.0)
    np.testing.assert_array_equal(p[:, 0], pts)
    d, p = tmap.knn(pts + np.array([1.0, 0.0, 0.0], np.float32), 1)   # from the empty +x voxels
    np.testing.assert_array_equal(d[:, 0], 1.0)
    np.testing.assert_array_equal(p[:, 0], pts)


def test_vector_pool_layout_gives_identical_results(ti_cpu):
    """The kernels take the point pool as (C * N,) f32 3-vectors (the map's layout: faster kNN loop)
    or as (C * N, 3) f32: insert, points, kNN and the fused pass agree bit for bit between them."""
    import taichi as ti

    from r2live_ti.geometry import exp_so3
    cfg = make_cfg(capacity_voxels=20_000)
    maps = [VoxelMap(cfg.map, cfg.lidar, backend="taichi") for _ in range(2)]
    impl = maps[1]._impl
    assert len(impl._ppts.shape) == 1                    # the map's own layout: 3-vectors
    impl._ppts = ti.ndarray(ti.f32, (impl._ppts.shape[0], 3))
    rng = np.random.default_rng(9)
    for step in range(2):
        cloud = clustered_cloud(rng, 8000, centre=(step * 1.0, 0.0, 0.0))
        assert maps[0].insert(cloud, np.zeros(3)) == maps[1].insert(cloud, np.zeros(3))
    np.testing.assert_array_equal(maps[0].points(), maps[1].points())
    q = clustered_cloud(rng, 3000)
    for a, b in zip(maps[0].knn(q, 5), maps[1].knn(q, 5)):
        np.testing.assert_array_equal(a, b)
    R, t = exp_so3(np.array([0.01, -0.02, 0.03])), np.array([0.05, 0.0, -0.02])
    a, b = (m.lidar_normal_equations(q, R, t, debug=True) for m in maps)
    assert a.n_inliers == b.n_inliers > 1000 and a.rejected == b.rejected
    np.testing.assert_array_equal(a.A, b.A)
    np.testing.assert_array_equal(a.b, b.b)
    np.testing.assert_array_equal(a.residual_m, b.residual_m)
