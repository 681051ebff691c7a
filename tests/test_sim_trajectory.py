"""Simulator trajectories: spline exactness, analytic derivatives, walking dynamics, rest, shaking."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import BSpline

from r2live_ti.errors import ConfigError
from r2live_ti.sim.scenarios import SCENARIOS
from r2live_ti.sim.trajectory import (MotionProfile, UniformBSpline, build_trajectory,
                                      euler_zyx_rates_to_omega, euler_zyx_to_rot, fillet_path,
                                      fit_path)

SQUARE = np.array([[0, 0, 1.4], [10, 0, 1.4], [10, 8, 1.4], [0, 8, 1.4], [0, 1, 1.4]], float)


@pytest.fixture(scope="module")
def walk():
    return build_trajectory(SQUARE, MotionProfile(), seed=3)


def test_uniform_bspline_matches_scipy_values_and_derivatives():
    rng = np.random.default_rng(0)
    ctrl = rng.normal(size=(30, 4))
    d, t0, dt = 5, 0.7, 0.13
    spl = UniformBSpline(t0, dt, ctrl, degree=d)
    ref = BSpline(t0 + dt * (np.arange(30 + d + 1) - d), ctrl, d)
    x = np.linspace(spl.t_min_s, spl.t_max_s, 777)[1:-1]
    for nu in range(5):
        scale = np.abs(ref(x, nu)).max()
        np.testing.assert_allclose(spl(x, nu), ref(x, nu), atol=1e-10 * scale)


def test_sorted_and_shuffled_queries_agree():
    """Sorted queries take the per-segment fast path; any order must give the same values."""
    rng = np.random.default_rng(2)
    spl = UniformBSpline(0.0, 0.025, rng.normal(size=(60, 6)))
    x = np.sort(rng.uniform(spl.t_min_s, spl.t_max_s, 5000))
    perm = rng.permutation(x.size)
    for nu in range(3):
        np.testing.assert_allclose(spl(x[perm], nu), spl(x, nu)[perm], rtol=0, atol=1e-12 * 40.0 ** nu)


def test_from_function_reproduces_affine_functions_exactly():
    f = lambda t: np.stack([2.0 * t - 1.0, np.full_like(t, 3.5)], -1)  # noqa: E731
    spl = UniformBSpline.from_function(f, 0.0, 4.0, 0.1)
    x = np.linspace(0.0, 4.0, 301)
    np.testing.assert_allclose(spl(x), f(x), atol=1e-12)
    np.testing.assert_allclose(spl(x, 1), np.tile([2.0, 0.0], (x.size, 1)), atol=1e-9)
    assert spl.t_max_s >= 4.0


def test_euler_rate_formula_matches_numerical_rotation_derivative():
    rng = np.random.default_rng(1)
    ang = rng.uniform(-1.2, 1.2, (50, 3))
    rate = rng.normal(size=(50, 3))
    h = 1e-6
    Rp = euler_zyx_to_rot(*(ang + h * rate).T)
    Rm = euler_zyx_to_rot(*(ang - h * rate).T)
    R = euler_zyx_to_rot(*ang.T)
    W = np.einsum("mji,mjk->mik", R, (Rp - Rm) / (2 * h))  # R^T dR/dt = [w]x
    w_num = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)
    w = euler_zyx_rates_to_omega(ang[:, 1], ang[:, 2], rate[:, 0], rate[:, 1], rate[:, 2])
    np.testing.assert_allclose(w, w_num, atol=1e-8)


def test_trajectory_derivatives_match_central_differences(walk):
    t = np.linspace(2.5, walk.duration_s - 1.5, 400)
    h = 1e-5
    s, sp, sm = walk.evaluate(t), walk.evaluate(t + h), walk.evaluate(t - h)
    np.testing.assert_allclose(s.v_G, (sp.p_GI - sm.p_GI) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(s.a_G, (sp.v_G - sm.v_G) / (2 * h), atol=1e-6)
    W = np.einsum("mji,mjk->mik", s.R_GI, (sp.R_GI - sm.R_GI) / (2 * h))
    np.testing.assert_allclose(s.omega_I, np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-7)
    # R_GI is a rotation everywhere
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", s.R_GI, s.R_GI), np.tile(np.eye(3), (t.size, 1, 1)),
                               atol=1e-12)


def test_starts_at_rest_then_walks_with_bounded_dynamics(walk):
    rest = walk.evaluate(np.linspace(0.0, 1.6, 100))
    assert np.abs(rest.v_G).max() < 1e-12 and np.abs(rest.omega_I).max() < 1e-12
    assert np.ptp(rest.p_GI, axis=0).max() < 1e-12
    st = walk.evaluate(np.arange(0.0, walk.duration_s, 0.005))
    speed = np.linalg.norm(st.v_G, axis=1)
    assert 1.15 < speed.max() < 1.5  # walking speed
    assert np.linalg.norm(st.a_G, axis=1).max() < 3.0  # bounded acceleration
    assert np.degrees(np.linalg.norm(st.omega_I, axis=1)).max() < 150.0
    # ends at rest near the last waypoint
    end = walk.evaluate([walk.duration_s])
    assert np.linalg.norm(end.v_G) < 1e-9
    assert np.linalg.norm(end.p_GI[0, :2] - SQUARE[-1, :2]) < 0.05


def test_yaw_follows_the_walking_direction(walk):
    st = walk.evaluate(np.arange(3.0, walk.duration_s - 3.0, 0.05))
    moving = np.linalg.norm(st.v_G[:, :2], axis=1) > 1.0
    fwd = st.R_GI[moving][:, :2, 0]
    vel = st.v_G[moving][:, :2]
    cosang = np.sum(fwd * vel, 1) / np.linalg.norm(fwd, axis=1) / np.linalg.norm(vel, axis=1)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 25.0
    assert np.median(np.degrees(np.arccos(np.clip(cosang, -1, 1)))) < 8.0


def test_head_bob_oscillates_at_step_frequency(walk):
    t = np.arange(5.0, 12.0, 0.005)
    z = walk.evaluate(t).p_GI[:, 2]
    spec = np.abs(np.fft.rfft(z - z.mean()))
    f = np.fft.rfftfreq(t.size, 0.005)
    peak = f[1:][np.argmax(spec[1:])]
    assert 1.3 < peak < 2.3  # ~1.8 Hz steps at 1.25 m/s with 0.7 m steps


def test_start_moving_is_in_motion_at_t0():
    tr = build_trajectory(SQUARE, MotionProfile(start_moving=True), seed=3)
    st = tr.evaluate([0.0, 0.5])
    assert np.linalg.norm(st.v_G[0]) > 1.0
    assert np.linalg.norm(st.p_GI[0, :2] - SQUARE[0, :2]) < 0.1


def test_fillet_path_is_tangent_continuous_and_cuts_corners_by_the_arc():
    path = fillet_path(SQUARE, 1.0, ds_m=0.01)
    d = np.diff(path.p, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    turn = np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], 1), -1, 1)))
    assert turn.max() < 1.5  # no kinks at 1 cm sampling
    # 90 deg corner at (10, 0) with r = 1: the closest path point is r (sqrt 2 - 1) from the vertex
    dist = np.linalg.norm(path.p[:, :2] - [10.0, 0.0], axis=1).min()
    assert dist == pytest.approx(math.sqrt(2) - 1, abs=0.01)
    assert np.allclose(path.curvature_1_m[path.arc_vertex == 1], 1.0)


def test_fit_path_shrinks_fillets_that_pass_too_close_to_a_wall():
    post = np.array([9.45, 0.55, 1.4])  # a thin pillar inside the corner at (10, 0)

    def clearance(p):
        return np.linalg.norm(p - post, axis=1) - 0.05

    assert clearance(SQUARE[1:2])[0] > 0.5  # the polyline itself keeps clear
    before = fillet_path(SQUARE, 1.0)
    assert clearance(before.p[before.arc_vertex == 1]).min() < 0.5  # the r = 1 m fillet does not
    path = fit_path(SQUARE, 1.0, clearance, min_clearance_m=0.5)
    near = path.arc_vertex == 1
    assert clearance(path.p[near]).min() >= 0.5
    assert np.allclose(path.curvature_1_m[near], 2.0)  # halved once
    assert np.allclose(path.curvature_1_m[path.arc_vertex == 2], 1.0)  # untouched corner


def test_determinism_and_seed_dependence():
    t = np.linspace(0, 20, 500)
    a = build_trajectory(SQUARE, seed=5).evaluate(t)
    b = build_trajectory(SQUARE, seed=5).evaluate(t)
    c = build_trajectory(SQUARE, seed=6).evaluate(t)
    assert np.array_equal(a.R_GI, b.R_GI) and np.array_equal(a.p_GI, b.p_GI)
    assert not np.allclose(a.R_GI, c.R_GI)


def test_aggressive_shaking_exceeds_250_deg_per_s():
    from r2live_ti.sim.world import build_world

    world = build_world("aggressive", 0)
    tr = build_trajectory(world.waypoints, SCENARIOS["aggressive"].motion, seed=0)
    st = tr.evaluate(np.arange(0.0, 8.0, 0.005))
    rate = np.degrees(np.linalg.norm(st.omega_I, axis=1))
    assert rate.max() > 250.0
    assert rate[st.t_s < 1.5].max() < 1e-9  # still starts at rest
    pitch = np.degrees(np.arcsin(np.clip(-st.R_GI[:, 2, 0], -1, 1)))
    assert np.abs(pitch).max() < 45.0  # far from the Euler singularity


@pytest.mark.parametrize("name", ["demo", "building"])
def test_scenario_paths_keep_clear_of_walls(name):
    from r2live_ti.sim.world import build_world

    world = build_world(name, 0)
    tr = build_trajectory(world.waypoints, SCENARIOS[name].motion, seed=0, clearance_fn=world.min_distance)
    st = tr.evaluate(np.arange(0.0, tr.duration_s, 0.1))
    assert world.min_distance(st.p_GI).min() > 0.45
    if name == "building":
        assert tr.path_length_m >= 300.0


def test_bad_inputs_raise_config_errors():
    with pytest.raises(ConfigError, match="waypoints"):
        build_trajectory(np.zeros((1, 3)))
    with pytest.raises(ConfigError, match="speed_m_s"):
        MotionProfile(speed_m_s=0.0)
