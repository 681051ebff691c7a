"""World builders: path length, clearance, closure, tunnel geometry, determinism, distance helpers."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from r2live_ti.errors import ConfigError
from r2live_ti.sim import textures as tx
from r2live_ti.sim.world import WORLD_NAMES, Material, WorldBuilder, build_world


def _dense_polyline(wp: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    si = np.arange(0.0, s[-1], step_m)
    return np.stack([np.interp(si, s, wp[:, k]) for k in range(3)], axis=1)


def _spline_through(wp: np.ndarray, step_m: float = 0.1) -> np.ndarray:
    """A C2 interpolating spline through the waypoints (chord-length parameter), densely sampled:
    a stand-in for the trajectory spline D2 fits, to check the clearance between waypoints."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wp, axis=0), axis=1))])
    return CubicSpline(s, wp, bc_type="natural")(np.arange(0.0, s[-1], step_m))


@pytest.fixture(scope="module")
def worlds():
    return {name: build_world(name, seed=3) for name in WORLD_NAMES}


def test_building_path_is_long_clear_and_closed(worlds):
    w = worlds["building"]
    wp = w.waypoints
    assert w.path_length() >= 300.0
    assert np.linalg.norm(wp[-1, :2] - wp[0, :2]) < 2.0  # ends near its start
    assert np.all((wp[:, 2] >= 1.2) & (wp[:, 2] <= 1.6))  # walking height
    assert np.max(np.linalg.norm(np.diff(wp, axis=0), axis=1)) <= 1.0 + 1e-9
    for curve in (_dense_polyline(wp), _spline_through(wp)):
        clear = w.signed_clearance(curve)
        assert clear.min() >= 0.5, f"path comes {clear.min():.3f} m from a surface at {curve[np.argmin(clear)]}"


def test_building_path_goes_indoors_and_outdoors(worlds):
    w = worlds["building"]
    xy = w.waypoints[:, :2]
    inside = (xy[:, 0] > 0.3) & (xy[:, 0] < 43.7) & (xy[:, 1] > 0.3) & (xy[:, 1] < 25.7)
    assert 0.3 < inside.mean() < 0.8
    # it passes through every room of the plan (centres of the south rooms, north rooms, hall)
    for x0, y0, x1, y1 in [(0, 0, 11, 10), (11, 0, 22, 10), (22, 0, 33, 10), (33, 0, 44, 10),
                           (0, 13, 22, 26), (22, 13, 33, 26), (33, 13, 44, 26)]:
        assert np.any((xy[:, 0] > x0) & (xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1))
    assert w.box_min.shape[0] > 60  # walls, pillars, clutter, neighbour buildings


@pytest.mark.parametrize("name", ["tunnel", "aggressive", "demo"])
def test_small_world_paths_are_clear(worlds, name):
    w = worlds[name]
    for curve in (_dense_polyline(w.waypoints), _spline_through(w.waypoints)):
        assert w.signed_clearance(curve).min() >= 0.5


def test_tunnel_is_long_narrow_and_degenerate_along_x(worlds):
    w = worlds["tunnel"]
    lo, hi = w.bounds
    length = hi[0] - lo[0]
    assert 150.0 <= length <= 200.0
    assert hi[1] - lo[1] == pytest.approx(3.0) and hi[2] - lo[2] == pytest.approx(3.0)
    corners = w.quad_corners()
    middle = (corners[:, :, 0].min(axis=1) > lo[0] + 5.0) & (corners[:, :, 0].max(axis=1) < hi[0] - 5.0)
    assert middle.sum() >= 40
    # no surface in the middle part constrains x: every normal there is perpendicular to x
    assert np.allclose(w.normal[middle, 0], 0.0)
    wp = w.waypoints
    assert np.ptp(wp[:, 0]) > 150.0 and np.allclose(wp[:, 1], 0.0)


def test_aggressive_and_demo_sizes(worlds):
    agg, demo = worlds["aggressive"], worlds["demo"]
    assert np.ptp(agg.waypoints[:, 0]) < 5.0 and np.ptp(agg.waypoints[:, 1]) < 5.0
    assert 18.0 <= demo.path_length() <= 30.0  # ~20 s at walking speed
    assert np.linalg.norm(demo.waypoints[-1] - demo.waypoints[0]) < 1.0


def test_same_seed_same_world_other_seed_other_textures():
    a, b = build_world("building", 7), build_world("building", 7)
    for x, y in zip(a.arrays_for_hash(), b.arrays_for_hash()):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    c = build_world("building", 8)
    assert np.array_equal(a.waypoints, c.waypoints)  # the layout and path do not depend on the seed
    assert a.tex_seed.shape != c.tex_seed.shape or not np.array_equal(a.tex_seed, c.tex_seed)


def test_quads_are_orthonormal_rectangles(worlds):
    for w in worlds.values():
        assert np.allclose(np.linalg.norm(w.axis_u, axis=1), 1.0)
        assert np.allclose(np.linalg.norm(w.axis_v, axis=1), 1.0)
        assert np.allclose(np.einsum("qk,qk->q", w.axis_u, w.axis_v), 0.0)
        assert np.allclose(np.cross(w.axis_u, w.axis_v), w.normal)
        assert np.all(w.size > 0)
        assert np.all((w.tex_kind >= 0) & (w.tex_kind <= tx.DOT))


def _one_box_world():
    bld = WorldBuilder("unit", 0)
    bld.box((0, 0, 0), (2, 1, 3), Material(tx.UNIFORM, (1, 1, 1), (0, 0, 0)))
    return bld.build(np.zeros((2, 3)))


def test_distance_and_signed_clearance_on_a_box():
    w = _one_box_world()
    pts = np.array([[3.0, 0.5, 1.0],    # 1 m beyond the +x face
                    [-1.0, -1.0, 1.5],  # sqrt(2) from the vertical edge x=0, y=0
                    [3.0, 2.0, 4.0],    # sqrt(3) from the corner (2, 1, 3)
                    [1.0, 0.5, 1.0]])   # inside: 0.5 m from the y faces
    d = w.min_distance(pts)
    assert np.allclose(d, [1.0, np.sqrt(2.0), np.sqrt(3.0), 0.5])
    assert np.allclose(w.signed_clearance(pts), [1.0, np.sqrt(2.0), np.sqrt(3.0), -0.5])


def test_box_normals_point_outwards_and_surface_point():
    w = _one_box_world()
    assert w.num_surfaces == 6
    centres = w.surface_point(np.arange(6), w.size[:, 0] / 2, w.size[:, 1] / 2)
    n = w.surface_normal_at(np.arange(6))
    assert not np.any(w.inside_solid(centres + 0.01 * n))
    assert np.all(w.inside_solid(centres - 0.01 * n))
    dist, sid = w.closest_surface(centres + 0.2 * n)
    assert np.allclose(dist, 0.2) and np.array_equal(sid, np.arange(6))


def test_doorways_leave_openings_in_walls():
    bld = WorldBuilder("door", 0)
    bld.wall((0, 0), (6, 0), thickness=0.2, height=3.0, mat=Material(tx.UNIFORM, (1, 1, 1), (0, 0, 0)),
             doors=((3.0, 1.0),), door_height=2.0)
    w = bld.build(np.zeros((2, 3)))
    probe = np.array([[3.0, 0.0, 1.0], [3.0, 0.0, 2.5], [1.0, 0.0, 1.0]])
    assert list(w.inside_solid(probe)) == [False, True, True]  # gap, lintel, wall
    assert w.min_distance(probe[:1])[0] == pytest.approx(0.5)  # half the door width to each jamb


def test_bad_inputs_raise_config_errors():
    with pytest.raises(ConfigError, match="unknown world"):
        build_world("castle", 0)
    bld = WorldBuilder("bad", 0)
    with pytest.raises(ConfigError, match="orthogonal"):
        bld.quad((0, 0, 0), (1, 0, 0), (1, 1, 0), Material(tx.UNIFORM, (1, 1, 1), (0, 0, 0)))
    with pytest.raises(ConfigError, match="positive size"):
        bld.box((0, 0, 0), (1, -1, 1), Material(tx.UNIFORM, (1, 1, 1), (0, 0, 0)))
