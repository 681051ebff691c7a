"""Tiled camera ray casting: tile order and cones (NumPy), per-frame quad bounds, and the tiled
kernel against the grid walk and the brute-force NumPy reference (culling must be conservative)."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.sim import raycast as rcm
from r2live_ti.sim import textures as tx
from r2live_ti.sim import tiles
from r2live_ti.sim.camera import CameraModel
from r2live_ti.sim.raycast import RayCaster, Shading, render_reference
from r2live_ti.sim.scenarios import SCENARIOS, SensorRig
from r2live_ti.sim.trajectory import build_trajectory
from r2live_ti.sim.world import Material, WorldBuilder, build_world

SMALL_CAM = CameraModel(150, 100, 101.0, 101.0, 74.5, 49.5, -0.12, 0.02, 1e-4, -2e-4)  # partial tiles


def _unit(r):
    r = np.asarray(r, np.float32).astype(np.float64)
    return r / np.linalg.norm(r, axis=1, keepdims=True)


@pytest.mark.parametrize("size", [(640, 512), (150, 100), (16, 16), (1, 1)])
def test_tile_order_visits_every_pixel_once_in_compact_blocks(size):
    w, h = size
    order = tiles.tile_order(w * h, size)
    assert order.size % (tiles.TILE_RAYS * tiles.SUPER_TILES) == 0
    real = order[order >= 0]
    assert np.array_equal(np.sort(real), np.arange(w * h))
    # each tile's pixels lie in one 16 x 16 block; each super-tile's in one 64 x 64 block
    for group, side in ((tiles.TILE_RAYS, 16), (tiles.TILE_RAYS * tiles.SUPER_TILES, 64)):
        for g in order.reshape(-1, group):
            g = g[g >= 0]
            if g.size:
                u, v = g % w, g // w
                assert u.max() // side == u.min() // side and v.max() // side == v.min() // side


def test_generic_tables_are_cut_into_consecutive_chunks():
    order = tiles.tile_order(1000)
    assert np.array_equal(order[:1000], np.arange(1000)) and np.all(order[1000:] == -1)


@pytest.mark.parametrize("cam", [CameraModel(), SMALL_CAM])
def test_cones_contain_every_ray_of_their_tile(cam):
    rays = cam.pixel_rays().astype(np.float32)
    tl = tiles.build_tiling(rays, (cam.width, cam.height))
    r = _unit(rays)
    for cones, group in ((tl.cones, tiles.TILE_RAYS), (tl.super_cones, tiles.TILE_RAYS * tiles.SUPER_TILES)):
        groups = tl.order.reshape(-1, group)
        assert cones.shape == (groups.shape[0], tiles.CONE_COLS)
        for cone, g in zip(cones, groups):
            g = g[g >= 0]
            if g.size == 0:
                assert cone[6] == -1.0  # empty padding tile
                continue
            assert cone[6] == 0.0 and abs(np.linalg.norm(cone[:3]) - 1.0) < 1e-12
            cos_ray = r[g] @ cone[:3]
            assert np.all(cos_ray >= cone[3])  # every ray within the half-angle (margin included)
            assert np.isclose(cone[3] ** 2 + cone[4] ** 2, 1.0) and np.isclose(cone[4] * cone[5], 1.0)
    # the image's tiles are narrow: about half a 16-pixel diagonal over the focal length
    half = np.arccos(tl.cones[tl.cones[:, 6] == 0, 3])
    assert half.max() < 1.3 * 8.0 * np.sqrt(2.0) / min(cam.fx, cam.fy)


def test_random_ray_tables_get_wide_cones():
    rng = np.random.default_rng(1)
    tl = tiles.build_tiling(rng.normal(size=(3000, 3)))
    real = tl.cones[:, 6] >= 0
    assert np.all(tl.cones[real, 6] == 1.0)  # random directions: every tile is "wide" (grid walk)


def test_frame_quads_bound_the_distance_to_every_point_of_each_quad():
    w = build_world("demo", 0)
    table = tiles.quad_table(w)
    rng = np.random.default_rng(3)
    o = w.waypoints[5] + np.array([0.1, -0.2, 0.3])
    qs = tiles.frame_quads(table, o)
    assert np.all(np.diff(qs[:, 14]) >= 0)  # sorted by the bound
    ids = qs[:, 15].astype(int)
    assert np.array_equal(np.sort(ids), np.arange(w.num_surfaces))
    uv = rng.uniform(0, 1, (w.num_surfaces, 200, 2)) * w.size[:, None, :]
    pts = w.corner[:, None] + uv[..., :1] * w.axis_u[:, None] + uv[..., 1:] * w.axis_v[:, None]
    dist = np.linalg.norm(pts - o, axis=2).min(axis=1)
    assert np.all(qs[:, 14] <= dist[ids])  # a lower bound ...
    assert np.all(qs[:, 14] >= dist[ids] - 0.5 * np.linalg.norm(w.size[ids], axis=1))  # ... not a vacuous one
    corners = w.quad_corners()[ids]
    assert np.all(np.linalg.norm(corners - qs[:, None, 16:19], axis=2) <= qs[:, 19:20])  # spheres hold the quads
    # per-frame columns: plane term and edge coordinates of o
    assert np.allclose(qs[:, 11], np.einsum("qk,qk->q", w.normal[ids], w.corner[ids] - o))
    assert np.allclose(qs[:, 12], np.einsum("qk,qk->q", o - w.corner[ids], w.axis_u[ids]))


def _poses(world_name, n, seed=0):
    w = build_world(world_name, seed)
    traj = build_trajectory(w.waypoints, SCENARIOS[world_name].motion, seed=seed, clearance_fn=w.min_distance)
    rig = SensorRig()
    out = []
    for t in np.linspace(1.0, traj.duration_s - 1.0, n):
        R_GI, p_GI = traj.pose([t])
        out.append((R_GI[0] @ rig.R_IC, p_GI[0] + R_GI[0] @ rig.p_IC))
    return w, out


@pytest.fixture(scope="module")
def building(ti_cpu):
    w, poses = _poses("building", 8)
    return w, RayCaster(w), poses


@pytest.mark.parametrize("cam,colour", [(CameraModel(), True), (SMALL_CAM, False)])
def test_tiled_render_equals_the_grid_walk(building, cam, colour):
    """Indoors and on the outdoor loop (sky pixels): same nearest quad for every pixel."""
    w, rc, poses = building
    table = rc.ray_table(("test", cam), lambda: cam.pixel_rays(), image_size=(cam.width, cam.height))
    sh = Shading(pixel_angle_rad=1.0 / cam.fx)
    sky = 0
    for i, (R_GC, p_GC) in enumerate(poses):
        a = rc.render(table, R_GC, p_GC, sh, seed=i, colour=colour)
        b = rc.render(table, R_GC, p_GC, sh, seed=i, colour=colour, method="grid")
        assert (a != b).mean() < 1e-4  # only f64 rounding at a shared quad edge may differ
        counts = table.counts.to_numpy()
        assert counts.max() <= rcm.TILE_LIST_CAP  # lists did the work (no silent grid fallback)
        assert counts.mean() < 0.1 * w.num_surfaces  # and culling removed most quads per tile
        if not colour:
            sky += int((~rc.cast(p_GC, cam.pixel_rays() @ R_GC.T, cam.max_range_m).hit).sum())
    if not colour:
        assert sky > 100  # the outdoor loop sees open sky (misses) as well


def test_tiled_render_matches_the_numpy_reference_on_a_full_view(ti_cpu):
    w, poses = _poses("demo", 3, seed=2)
    rc = RayCaster(w)
    cam = CameraModel(80, 64, 54.0, 54.0, 39.5, 31.5, -0.12, 0.02, 1e-4, -2e-4)
    rays = cam.pixel_rays()
    table = rc.ray_table("small", rays, image_size=(cam.width, cam.height))
    sh = Shading(pixel_angle_rad=1.0 / cam.fx, exposure=0.9)
    for i, (R_GC, p_GC) in enumerate(poses):
        got = rc.render(table, R_GC, p_GC, sh, seed=40 + i, colour=True)
        ref = render_reference(w, rays, R_GC, p_GC, sh, seed=40 + i, colour=True)
        diff = np.abs(got.astype(int) - ref.astype(int))
        assert diff.max() <= 2 and (diff > 0).mean() < 0.01
        assert got.std() > 10


@pytest.mark.parametrize("world_name", ["demo", "building"])
def test_cull_kernels_match_the_numpy_reference(ti_cpu, world_name):
    w, poses = _poses(world_name, 4, seed=1)
    rc = RayCaster(w)
    table = rc.ray_table("small", SMALL_CAM.pixel_rays(), image_size=(SMALL_CAM.width, SMALL_CAM.height))
    tl = tiles.build_tiling(SMALL_CAM.pixel_rays().astype(np.float32), (SMALL_CAM.width, SMALL_CAM.height))
    for R_GC, p_GC in poses:
        rc.render(table, R_GC, p_GC, Shading(), seed=0)
        qs = rc._qs.to_numpy()
        assert np.array_equal(qs, tiles.frame_quads(rc._quads, p_GC))
        pose = np.concatenate([R_GC.reshape(9), p_GC])
        ref_lists, ref_counts = tiles.cull_reference(qs, tl, pose, SMALL_CAM.max_range_m, rcm.TILE_LIST_CAP,
                                                     table.super_lists.shape[1])
        counts, lists, keys = table.counts.to_numpy(), table.lists.to_numpy(), table.keys.to_numpy()
        assert np.array_equal(counts, ref_counts)
        assert ref_counts.sum() > 0
        for t, ref in enumerate(ref_lists):
            if ref is not None:
                n = counts[t]
                # order may differ only where two keys are equal to rounding
                assert np.array_equal(np.sort(lists[t, :n]), np.sort(ref[0]))
                np.testing.assert_allclose(keys[t, :n], ref[1], rtol=1e-12, atol=1e-12)


def _blinds_world(n=40):
    """n small parallel panels one behind the other, all in front of a camera at the origin
    looking along +x: every one is a candidate for the central tiles."""
    bld = WorldBuilder("blinds", 0)
    for i in range(n):
        x = 2.0 + 0.1 * i
        dz = 0.3 * np.sin(i)  # staggered so each panel is the first hit somewhere
        mat = Material(tx.CHECKER, (0.1 * (i % 9), 0.5, 0.9), (0.9, 0.2, 0.1 * (i % 7)), 0.05)
        bld.quad((x, 1.0 - 0.02 * i, -0.5 + dz), (0, -0.4, 0), (0, 0, 0.6), mat)
    bld.quad((20.0, 30.0, -30.0), (0, -60.0, 0), (0, 0, 60.0),
             Material(tx.NOISE, (0.8, 0.8, 0.8), (0.1, 0.1, 0.1), 0.5, (3.0, 0, 0, 0)))
    return bld.build(np.zeros((2, 3)))


@pytest.mark.parametrize("tile_cap,super_cap", [(4, 4096), (192, 8)])
def test_overflowing_lists_fall_back_to_the_grid_walk(ti_cpu, monkeypatch, tile_cap, super_cap):
    monkeypatch.setattr(rcm, "TILE_LIST_CAP", tile_cap)
    monkeypatch.setattr(rcm, "SUPER_LIST_CAP", super_cap)
    w = _blinds_world()
    rc = RayCaster(w)
    cam = CameraModel(128, 96, 90.0, 90.0, 63.5, 47.5, 0.0, 0.0, 0.0, 0.0)
    table = rc.ray_table("cam", cam.pixel_rays, image_size=(cam.width, cam.height))
    R_GC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    sh = Shading(pixel_angle_rad=1.0 / cam.fx)
    a = rc.render(table, R_GC, np.zeros(3), sh, seed=5, colour=True)
    b = rc.render(table, R_GC, np.zeros(3), sh, seed=5, colour=True, method="grid")
    overflow = table.counts.to_numpy() > tile_cap
    assert overflow.any() and not overflow.all()
    assert (a != b).mean() < 1e-4
    ref = render_reference(w, cam.pixel_rays(), R_GC, np.zeros(3), sh, seed=5, colour=True)
    assert (np.abs(a.astype(int) - ref.astype(int)) > 2).mean() < 1e-3


def test_render_method_is_validated(building):
    w, rc, poses = building
    table = rc.ray_table("one", np.array([[0.0, 0.0, 1.0]]))
    with pytest.raises(Exception, match="tiles"):
        rc.render(table, *poses[0], Shading(), seed=0, method="bvh")
