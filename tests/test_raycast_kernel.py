"""Ray-casting kernel vs the NumPy reference (hit t, surface id, texture colour) and analytic hits."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.errors import ConfigError
from r2live_ti.sim import textures as tx
from r2live_ti.sim.raycast import RayCaster, Shading, cast_reference, render_reference
from r2live_ti.sim.world import Material, WorldBuilder, build_world


@pytest.fixture(scope="module")
def building(ti_cpu):
    w = build_world("building", 1)
    return w, RayCaster(w)


def _random_rays(w, n, seed):
    rng = np.random.default_rng(seed)
    wp = w.waypoints
    o = wp[rng.integers(len(wp), size=n)] + rng.normal(0.0, 0.3, (n, 3))
    return o, rng.normal(size=(n, 3))


def _assert_parity(h, r, max_bad_frac=1e-3):
    assert np.array_equal(h.hit, r.hit)
    same = h.surface_id == r.surface_id
    assert same.mean() >= 1.0 - max_bad_frac  # exact ties at shared box edges may differ
    hit = h.hit & same
    assert np.allclose(h.t_m[hit], r.t_m[hit], rtol=0, atol=1e-9)
    bad = np.abs(h.rgb[hit] - r.rgb[hit]).max(axis=1) > 1e-4  # texture edges straddled by f32 ulps
    assert bad.mean() <= max_bad_frac
    assert np.allclose(h.cos_incidence[hit], r.cos_incidence[hit], atol=1e-6)
    assert np.all(np.isinf(h.t_m[~h.hit])) and np.all(h.surface_id[~h.hit] == -1)


@pytest.mark.parametrize("footprint_rad", [0.0, 1.0 / 430.0])
def test_kernel_matches_numpy_reference_on_building(building, footprint_rad):
    w, rc = building
    o, d = _random_rays(w, 3000, seed=11)
    h = rc.cast(o, d, 100.0, footprint_rad=footprint_rad)
    r = cast_reference(w, o, d, 100.0, footprint_rad=footprint_rad)
    assert 0.5 < h.hit.mean() < 1.0  # indoors everything is hit, outdoors the sky is not
    _assert_parity(h, r)


def test_kernel_matches_reference_with_grid_edge_cases(building):
    """Axis-parallel rays, origins on cell boundaries, origins outside the grid, short ranges."""
    w, rc = building
    rng = np.random.default_rng(5)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    o1 = np.repeat(np.round(w.waypoints[::40]), 6, axis=0)  # integer coordinates: cell boundaries
    o1[:, 2] = 1.5  # cell boundary at 1.5 m cells
    d1 = np.tile(axes, (o1.shape[0] // 6, 1))
    o2 = np.column_stack([rng.uniform(-40, 90, 300), rng.uniform(-40, 70, 300), rng.uniform(20, 40, 300)])
    d2 = np.column_stack([rng.normal(size=(300, 2)), -np.abs(rng.normal(size=300)) - 0.3])
    o = np.concatenate([o1, o2])
    d = np.concatenate([d1, d2])
    for max_range in (100.0, 2.5):
        _assert_parity(rc.cast(o, d, max_range), cast_reference(w, o, d, max_range))


def _texture_board():
    """One 4 x 4 m panel per texture kind in the plane x = 5 (facing -x), side by side along y."""
    bld = WorldBuilder("textures", 4)
    kinds = [(tx.UNIFORM, 0.3, (0.4, 0, 0, 0)), (tx.CHECKER, 0.3, (0, 0, 0, 0)), (tx.BRICK, 0.25, (2, 0.08, 0, 0)),
             (tx.BLOBS, 0.5, (0.8, 0, 0, 0)), (tx.RECTS, 0.5, (0.85, 0, 0, 0)), (tx.NOISE, 0.6, (3, 0, 0, 0)),
             (tx.TILES, 0.4, (0.06, 0, 0, 0)), (tx.DOT, 1.0, (2.0, 2.0, 1.2, 0))]
    for i, (kind, scale, prm) in enumerate(kinds):
        y0 = -16.0 + 4.0 * i
        bld.quad((5.0, y0 + 4.0, -2.0), (0, -4.0, 0), (0, 0, 4.0),
                 Material(kind, (0.9, 0.8, 0.7), (0.1, 0.15, 0.3), scale, prm))
    return bld.build(np.zeros((2, 3))), len(kinds)


@pytest.mark.parametrize("footprint_rad", [0.0, 0.01])
def test_every_texture_kind_matches_reference(ti_cpu, footprint_rad):
    w, n_kinds = _texture_board()
    rc = RayCaster(w)
    rng = np.random.default_rng(2)
    targets = np.column_stack([np.full(4000, 5.0), rng.uniform(-16, -16 + 4 * n_kinds, 4000),
                               rng.uniform(-1.99, 1.99, 4000)])
    o = np.zeros((4000, 3))
    h = rc.cast(o, targets - o, 50.0, footprint_rad=footprint_rad)
    r = cast_reference(w, o, targets - o, 50.0, footprint_rad=footprint_rad)
    assert h.hit.all()
    _assert_parity(h, r)
    # each kind shows variation (except the uniform panel) and stays inside its two colours
    kinds = w.tex_kind[h.surface_id]
    for k in range(n_kinds):
        lum = h.intensity[kinds == k]
        assert (np.ptp(lum) < 1e-6) if k == tx.UNIFORM else (np.ptp(lum) > 0.1)
    lo_c, hi_c = np.minimum(w.colour_a[0], w.colour_b[0]), np.maximum(w.colour_a[0], w.colour_b[0])
    assert np.all(h.rgb >= lo_c - 1e-6) and np.all(h.rgb <= hi_c + 1e-6)


def test_analytic_hit_on_a_box(ti_cpu):
    bld = WorldBuilder("box", 0)
    bld.box((2.0, -1.0, -1.0), (3.0, 1.0, 1.0), Material(tx.UNIFORM, (0.5, 0.5, 0.5), (0, 0, 0), 1.0, (0, 0, 0, 0)))
    w = bld.build(np.zeros((2, 3)))
    rc = RayCaster(w)
    ang = np.deg2rad(np.array([0.0, 10.0, 20.0]))
    d = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(3)])
    h = rc.cast(np.zeros((3, 3)), d, 10.0)
    assert np.allclose(h.t_m, 2.0 / np.cos(ang), atol=1e-12)
    assert np.allclose(h.cos_incidence, np.cos(ang), atol=1e-6)
    assert np.all(w.normal[h.surface_id] == [-1.0, 0.0, 0.0])  # the -x face
    assert np.allclose(h.intensity, 0.5, atol=1e-6)
    # away from the box, and a range shorter than the box: misses
    miss = rc.cast(np.zeros((2, 3)), np.array([[-1.0, 0, 0], [1.0, 0, 0]]), np.array(10.0))
    assert miss.surface_id[0] == -1 and np.isinf(miss.t_m[0]) and miss.hit[1]
    assert not rc.cast(np.zeros((1, 3)), np.array([[1.0, 0, 0]]), 1.9).hit[0]


def test_cast_is_deterministic(building):
    w, rc = building
    o, d = _random_rays(w, 500, seed=3)
    a, b = rc.cast(o, d), rc.cast(o, d)
    assert np.array_equal(a.t_m, b.t_m) and np.array_equal(a.rgb, b.rgb)


@pytest.mark.parametrize("colour", [False, True])
def test_render_kernel_matches_reference(ti_cpu, colour):
    w = build_world("demo", 2)
    rc = RayCaster(w)
    rng = np.random.default_rng(9)
    rays = rng.normal(size=(4000, 3))
    rays[:, 2] = np.abs(rays[:, 2]) + 0.5
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    R_GC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking along +x
    p_GC = w.waypoints[0]
    sh = Shading(pixel_angle_rad=1.0 / 430.0, exposure=0.9)
    table = rc.ray_table("test-rays", rays)
    got = rc.render(table, R_GC, p_GC, sh, seed=1234, colour=colour)
    ref = render_reference(w, rays, R_GC, p_GC, sh, seed=1234, colour=colour)
    assert got.shape == ref.shape == (4000 * (3 if colour else 1),)
    diff = np.abs(got.astype(int) - ref.astype(int))
    assert diff.max() <= 2 and (diff > 0).mean() < 0.01  # f32 rounding at .5 boundaries only
    assert got.std() > 10  # a textured view, not a flat image


def test_bad_rays_are_misses_not_hangs(building):
    w, rc = building
    o = np.array([[5.0, 5.0, 1.4], [np.nan, 5.0, 1.4], [5.0, 5.0, 1.4], [5.0, 5.0, 1.4]])
    d = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.inf, 0.0, 0.0], [0.0, 0.0, 0.0]])
    h = rc.cast(o, d)
    assert h.hit.tolist() == [True, False, False, False]
    assert np.all(np.isinf(h.t_m[1:])) and np.all(h.rgb[1:] == 0)
    with pytest.raises(ConfigError, match="finite"):
        rc.render(rc.ray_table("one-ray", np.array([[0.0, 0.0, 1.0]])), np.full((3, 3), np.nan),
                  np.zeros(3), Shading(), seed=0)
