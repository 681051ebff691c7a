"""Dense coloured map: voxel means against a brute-force reference, bounded memory, tiles on disk,
export (PLY/PCD, coarser voxel, crop), re-export from a results folder, damage handling."""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
from scipy.spatial import cKDTree

from r2live_ti.config import MapConfig
from r2live_ti.errors import ConfigError, DatasetError
from r2live_ti.io.export.pcd import read_pcd
from r2live_ti.io.export.ply import read_ply
from r2live_ti.io.export.results import export_results
from r2live_ti.map import dense_map
from r2live_ti.map.dense_map import Cells, DenseMap, height_colours, merge_sorted, reduce_cells

VOXEL, TILE = 0.1, 1.0


def _reference(batches, voxel=VOXEL):
    """Per-voxel means by a plain Python dict (independent of the vectorised implementation)."""
    acc = defaultdict(lambda: [np.zeros(3), 0, np.zeros(3), 0, 0.0, 0])
    for pts, rgb, inten, mask in batches:
        for j, p in enumerate(np.asarray(pts, np.float64)):
            if not np.all(np.isfinite(p)):
                continue
            a = acc[tuple(int(math.floor(c / voxel)) for c in p)]
            a[0] += p
            a[1] += 1
            if rgb is not None and (mask is None or mask[j]):
                a[2] += rgb[j]
                a[3] += 1
            if inten is not None:
                a[4] += float(inten[j])
                a[5] += 1
    keys = sorted(acc)
    xyz = np.array([acc[k][0] / acc[k][1] for k in keys])
    n = np.array([acc[k][1] for k in keys])
    rgb = np.array([acc[k][2] / acc[k][3] if acc[k][3] else np.full(3, np.nan) for k in keys])
    inten = np.array([acc[k][4] / acc[k][5] if acc[k][5] else np.nan for k in keys])
    return xyz, n, rgb, inten


def _batches(seed=0, n_batches=6, n=1500, span=2.0):
    rng = np.random.default_rng(seed)
    out = []
    for b in range(n_batches):
        pts = rng.uniform(-span, span, (n, 3)).astype(np.float32)
        pts[: n // 3] = np.round(pts[: n // 3] * 4) / 4 + 0.01  # many hits in few voxels
        rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8) if b % 2 == 0 else None
        mask = (rng.random(n) > 0.3) if b % 4 == 0 else None
        inten = rng.uniform(0, 100, n).astype(np.float32) if b != 1 else None
        out.append((pts, rgb, inten, mask))
    return out


def _collect(dm, **kw):
    ch = list(dm.iter_points(**kw))
    cat = lambda f: np.concatenate([getattr(c, f) for c in ch])  # noqa: E731
    return cat("xyz"), cat("count"), cat("rgb"), cat("has_rgb"), cat("intensity")


def _feed(dm, batches, sensor=None):
    for pts, rgb, inten, mask in batches:
        dm.add(pts, rgb, inten, sensor_p_G=sensor, rgb_mask=mask)


def _match(xyz, ref_xyz):
    d, idx = cKDTree(ref_xyz).query(xyz)
    assert d.max() < 2e-5, f"representative points differ from the reference by {d.max()} m"
    assert len(np.unique(idx)) == len(ref_xyz) == len(xyz)
    return idx


@pytest.mark.parametrize("budget", [dict(max_tiles=1000, max_voxels=10_000_000), dict(max_tiles=3, max_voxels=1500)])
def test_voxel_means_match_reference(tmp_path, budget):
    batches = _batches()
    dm = DenseMap(None, tmp_path / "tiles", voxel_m=VOXEL, tile_m=TILE, **budget)
    _feed(dm, batches, sensor=np.zeros(3))
    if budget["max_tiles"] == 3:
        assert dm.stats["segments_written"] > 10  # the small budget really streamed tiles to disk
    xyz, n, rgb, has, inten = _collect(dm)
    r_xyz, r_n, r_rgb, r_int = _reference(batches)
    idx = _match(xyz, r_xyz)
    np.testing.assert_array_equal(n, r_n[idx])
    np.testing.assert_array_equal(has, np.isfinite(r_rgb[idx, 0]))
    np.testing.assert_array_equal(rgb[has], np.rint(r_rgb[idx][has]).astype(np.uint8))
    assert np.all(rgb[~has] == 0)
    has_i = np.isfinite(r_int[idx])
    assert 0 < has_i.sum() < len(has_i)
    np.testing.assert_allclose(inten[has_i], r_int[idx][has_i], rtol=1e-5)
    assert np.all(inten[~has_i] == 0)  # voxels whose points had no intensity export 0


def _random_cells(rng, n, key_range):
    keys = rng.integers(0, key_range, n)
    nrgb = rng.integers(0, 3, n).astype(np.uint32)
    return Cells(keys, rng.normal(size=(n, 3)).astype(np.float32), rng.integers(1, 5, n).astype(np.uint32),
                 (rng.random((n, 3)) * 255).astype(np.float32) * (nrgb[:, None] > 0), nrgb,
                 rng.random(n).astype(np.float32), rng.integers(0, 2, n).astype(np.uint32))


def test_merge_sorted_equals_reduce_of_the_union():
    rng = np.random.default_rng(11)
    a, b = reduce_cells(_random_cells(rng, 3000, 5000)), reduce_cells(_random_cells(rng, 1000, 8000))
    want = reduce_cells(Cells.concat([a.copy(), b.copy()]))
    got = merge_sorted(a, b)
    np.testing.assert_array_equal(got.keys, want.keys)
    assert np.all(np.diff(got.keys) > 0)
    for f in ("n", "nrgb", "ni"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
    for f in ("xyz", "rgb", "inten"):
        np.testing.assert_allclose(getattr(got, f), getattr(want, f), rtol=1e-5, atol=1e-5)


def test_frequent_in_memory_compaction_matches_reference(tmp_path, monkeypatch):
    monkeypatch.setattr(dense_map, "_COMPACT_MIN", 16)  # merge pending cells into the tiles on every batch
    calls = []
    monkeypatch.setattr(dense_map, "merge_sorted", lambda a, b: calls.append(1) or merge_sorted(a, b))
    batches = _batches(seed=8, n_batches=8, n=800, span=1.0)
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE)
    _feed(dm, batches)
    assert dm.stats["segments_written"] == 0 and len(calls) >= 10
    xyz, n, rgb, has, inten = _collect(dm)
    r_xyz, r_n, r_rgb, _ = _reference(batches)
    idx = _match(xyz, r_xyz)
    np.testing.assert_array_equal(n, r_n[idx])
    np.testing.assert_array_equal(rgb[has], np.rint(r_rgb[idx][has]).astype(np.uint8))


def test_memory_stays_bounded_on_a_long_stream(tmp_path):
    rng = np.random.default_rng(1)
    dm = DenseMap(None, tmp_path / "t", voxel_m=0.05, tile_m=2.0, max_tiles=8, max_voxels=20_000)
    total = set()
    for k in range(60):  # a sensor driving along x, seeing two walls of a 4 m wide corridor
        x = k * 0.5 + rng.uniform(-3, 3, 4000)
        y = np.where(rng.random(4000) < 0.5, -2.0, 2.0) + rng.normal(0, 0.01, 4000)
        z = rng.uniform(0, 2.5, 4000)
        p = np.stack([x, y, z], axis=1).astype(np.float32)
        dm.add(p, sensor_p_G=np.array([k * 0.5, 0, 1.0]))
        total |= set(map(tuple, np.floor(p.astype(np.float64) / 0.05).astype(np.int64)))
        assert dm.voxels_in_memory <= 20_000 and dm.tiles_in_memory <= 8
    assert dm.stats["tiles_flushed"] > 10
    out = dm.finalize(tmp_path / "map.ply")
    assert out["points"] == len(total)  # nothing lost or duplicated across flushes and segments


def test_eviction_least_recent_first_then_farthest(tmp_path):
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE, max_tiles=2)
    c = lambda i, j: np.array([[i + 0.5, j + 0.5, 0.5]], np.float32)  # noqa: E731 - a point in tile (i, j, 0)
    dm.add(c(0, 0))
    dm.add(c(1, 0))
    dm.add(c(2, 0))  # three tiles, budget two: the least recently touched (0,0) goes to disk
    assert sorted(dm._segments) == [(0, 0, 0)]
    dm2 = DenseMap(None, tmp_path / "u", voxel_m=VOXEL, tile_m=TILE, max_tiles=1)
    dm2.add(np.concatenate([c(5, 0), c(-9, 0)]), sensor_p_G=np.array([5.0, 0.0, 0.0]))  # same touch: farther first
    assert sorted(dm2._segments) == [(-9, 0, 0)] and list(dm2._tiles) == [(5, 0, 0)]


def test_finalize_ply_read_by_open3d_with_height_colours(tmp_path):
    o3d = pytest.importorskip("open3d")
    batches = _batches(seed=2, n_batches=3)
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE, max_tiles=4)
    _feed(dm, batches)
    xyz_i, _, rgb_i, has_i, _ = _collect(dm)
    out = dm.finalize(tmp_path / "map.ply")
    assert out["points"] == len(xyz_i) and out["coloured_points"] == int(has_i.sum())
    pc = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    assert len(pc.points) == len(xyz_i)
    ply = read_ply(tmp_path / "map.ply")
    np.testing.assert_allclose(np.asarray(pc.points), ply.xyz, atol=1e-6)
    np.testing.assert_array_equal(np.rint(np.asarray(pc.colors) * 255).astype(np.uint8), ply.rgb)
    idx = _match(ply.xyz, xyz_i)
    has = has_i[idx]
    np.testing.assert_array_equal(ply.rgb[has], rgb_i[idx][has])  # camera colours kept
    lo, hi = out["height_range_m"]
    z = ply.xyz[~has, 2]
    assert -2.0 <= lo < -1.8 and 1.8 < hi <= 2.01  # 1st/99th percentile of z in [-2, 2.01]
    np.testing.assert_array_equal(ply.rgb[~has], height_colours(z, lo, hi))
    low, high = ply.rgb[~has][z <= lo], ply.rgb[~has][z >= hi]
    assert np.all(low == [48, 18, 59]) and np.all(high == [122, 4, 3])  # the ramp's two ends (turbo)


def test_height_colours_ramp():
    z = np.linspace(-1, 11, 121)
    c = height_colours(z, 0.0, 10.0).astype(int)
    assert c.dtype != object and c.shape == (121, 3)
    assert np.all(c[z <= 0] == c[0]) and np.all(c[z >= 10] == c[-1])  # clipped
    mid = c[(z > 0) & (z < 10)]
    assert len({tuple(x) for x in mid}) > 50  # a real gradient, not a few flat bands
    assert c[-1, 0] > c[0, 0] and c[0, 2] > c[-1, 2]  # red at the top, blue at the bottom


def test_coarse_voxel_and_crop(tmp_path):
    batches = _batches(seed=3, n_batches=4)
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE, max_tiles=4)
    _feed(dm, batches)
    r_xyz, r_n, _, _ = _reference(batches)
    # coarse voxel 0.3 m is snapped to 1/3 m so that it divides the 1 m tile
    assert dm.effective_voxel_m(0.3) == pytest.approx(1.0 / 3.0)
    xyz, n, *_ = _collect(dm, voxel_m=0.3)
    edge = 1.0 / 3.0
    groups = defaultdict(lambda: [np.zeros(3), 0])
    for p, k in zip(r_xyz, r_n):
        g = groups[tuple(np.floor(p / edge + 1e-9).astype(int))]
        g[0] += p * k
        g[1] += k
    ref = np.array([v[0] / v[1] for v in groups.values()])
    idx = _match(xyz, ref)
    np.testing.assert_array_equal(n, np.array([v[1] for v in groups.values()])[idx])
    assert n.sum() == r_n.sum()
    # crop
    box = (-1.0, -0.5, -2.0, 1.5, 2.0, 0.0)
    xyz_c, *_ = _collect(dm, crop=box)
    inside = np.all((r_xyz >= box[:3]) & (r_xyz <= box[3:]), axis=1)
    _match(xyz_c, r_xyz[inside])
    with pytest.raises(ConfigError, match="refined"):
        list(dm.iter_points(voxel_m=0.01))
    with pytest.raises(ConfigError, match="crop"):
        list(dm.iter_points(crop=(1, 1, 1, 0, 0, 0)))


def test_nonfinite_points_dropped_and_counted(tmp_path):
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE)
    p = np.array([[0.05, 0.05, 0.05], [np.nan, 0, 0], [0, np.inf, 0], [1e12, 0, 0], [0.06, 0.04, 0.05]], np.float64)
    assert dm.add(p, intensity=np.array([1, 2, 3, 4, np.nan])) == 1
    assert dm.stats["dropped_nonfinite"] == 3 and dm.stats["dropped_out_of_range"] == 1
    xyz, n, *_ = _collect(dm)
    assert len(xyz) == 1 and n[0] == 1
    with pytest.raises(ValueError, match="rgb"):
        dm.add(p, rgb=np.zeros((2, 3), np.uint8))


def test_deterministic_output(tmp_path):
    batches = _batches(seed=4, n_batches=4)
    for name in ("a", "b"):
        dm = DenseMap(None, tmp_path / name, voxel_m=VOXEL, tile_m=TILE, max_tiles=2, max_voxels=2000)
        _feed(dm, batches, sensor=np.array([1.0, 0, 0]))
        dm.finalize(tmp_path / f"{name}.ply")
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_finalize_consolidates_and_reopens(tmp_path):
    batches = _batches(seed=5, n_batches=3)
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE, max_tiles=2, max_voxels=1000)
    _feed(dm, batches)
    before = _collect(dm)
    dm.finalize(tmp_path / "m.ply")
    assert dm.num_segments == len(dm._segments)  # exactly one segment per tile after finalize
    ro = DenseMap.open(tmp_path / "t")
    after = _collect(ro)
    idx = _match(after[0], before[0])
    np.testing.assert_array_equal(after[1], before[1][idx])
    with pytest.raises(DatasetError, match="read-only"):
        ro.add(np.zeros((1, 3)))
    dm.finalize(tmp_path / "m2.ply")
    assert (tmp_path / "m.ply").read_bytes() == (tmp_path / "m2.ply").read_bytes()


def test_damaged_segment_is_skipped_and_counted(tmp_path):
    dm = DenseMap(None, tmp_path / "t", voxel_m=VOXEL, tile_m=TILE, max_tiles=1)
    _feed(dm, _batches(seed=6, n_batches=2))
    dm.flush()
    segs = sorted((tmp_path / "t").glob("tile_*.npy"))
    segs[0].write_bytes(segs[0].read_bytes()[:100])
    ro = DenseMap.open(tmp_path / "t")
    out = ro.export(tmp_path / "m.ply")
    assert out["damaged_segments"] >= 1 and out["points"] > 0


def test_mapconfig_budget_params_are_used(tmp_path):
    cfg = MapConfig(dense_voxel_m=0.2, dense_tile_m=2.0, dense_max_tiles_in_memory=3, dense_max_voxels_in_memory=5000)
    dm = DenseMap(cfg, tmp_path / "t")
    assert (dm.voxel_m, dm.tile_vox, dm.max_tiles, dm.max_voxels) == (0.2, 10, 3, 5000)
    with pytest.raises(ConfigError):
        DenseMap(None, tmp_path / "u", voxel_m=1e-7, tile_m=1000.0)


# ----------------------------------------------------------------------------------------------
# export_results
# ----------------------------------------------------------------------------------------------

def _results_folder(tmp_path):
    res = tmp_path / "res"
    dm = DenseMap(None, res / "dense_tiles", voxel_m=VOXEL, tile_m=TILE, max_tiles=3)
    _feed(dm, _batches(seed=7, n_batches=3))
    dm.finalize(res / "map.ply")
    return res


def test_export_results_from_tiles_and_from_ply(tmp_path):
    res = _results_folder(tmp_path)
    ref = read_ply(res / "map.ply")
    out = export_results(res, fmt="pcd")
    assert out["source"].endswith("dense_tiles") and out["points"] == len(ref)
    pcd = read_pcd(res / "map_export.pcd")
    idx = _match(pcd.xyz, ref.xyz)
    np.testing.assert_array_equal(pcd.rgb, ref.rgb[idx])
    coarse = export_results(res, tmp_path / "c.ply", voxel_m=0.5)
    assert coarse["voxel_m"] == pytest.approx(0.5) and 0 < coarse["points"] < len(ref)
    box = (-1, -1, -1, 1, 1, 1)
    crop_t = export_results(res, tmp_path / "crop_t.ply", crop=box)
    # without the tile folder the same export comes from map.ply
    for f in (res / "dense_tiles").iterdir():
        f.unlink()
    (res / "dense_tiles").rmdir()
    crop_p = export_results(res, tmp_path / "crop_p.ply", crop=box)
    assert crop_p["source"].endswith("map.ply")
    a, b = read_ply(tmp_path / "crop_t.ply"), read_ply(tmp_path / "crop_p.ply")
    assert crop_t["points"] == crop_p["points"] == int(np.all((ref.xyz >= -1) & (ref.xyz <= 1), axis=1).sum())
    _match(a.xyz, b.xyz)
    vox = export_results(res, tmp_path / "v.pcd", fmt="pcd", voxel_m=0.5)
    assert 0 < vox["points"] < len(ref)


def test_export_results_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no dense map"):
        export_results(tmp_path / "empty")
    with pytest.raises(DatasetError, match="does not exist"):
        export_results(tmp_path / "missing")
    with pytest.raises(ConfigError, match="format"):
        export_results(tmp_path / "empty", fmt="las")
    with pytest.raises(ConfigError, match="voxel_m"):
        export_results(tmp_path / "empty", voxel_m=-1)
