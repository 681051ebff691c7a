"""IMU propagation: F_dx and F_w (eq. 7, Appendix A) vs central differences of the discrete
model, covariance growth, gaps / out-of-order handling, and noise-free propagation against an
analytic motion."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import ImuConfig
from r2live_ti.estimator.imu import (ImuPropagator, error_jacobians, gravity_vector, noise_covariance,
                                     propagate_mean)
from r2live_ti.estimator.state import DIM, LAYOUT, FilterState, NavState
from r2live_ti.geometry import exp_so3, log_so3, numerical_jacobian, numerical_jacobian_manifold

G = gravity_vector(9.81)


def random_nav(rng) -> NavState:
    return NavState(exp_so3(rng.normal(size=3)), rng.normal(size=3), exp_so3(rng.normal(size=3) * 0.2),
                    rng.normal(size=3) * 0.1, rng.normal(size=3) * 2, rng.normal(size=3) * 0.05,
                    rng.normal(size=3) * 0.2, 3.0)


def noisy_step(x: NavState, gyro, accel, dt, w) -> NavState:
    """The discrete model of imu.py written out with the noise w = [n_g, n_a, n_bg, n_ba] (eq. 3)."""
    om = gyro - x.b_g - w[0:3]
    a = accel - x.b_a - w[3:6]
    a_G = x.R_GI @ exp_so3(0.5 * dt * om) @ a + G
    return NavState(x.R_GI @ exp_so3(om * dt), x.p_GI + x.v_G * dt + 0.5 * a_G * dt * dt, x.R_IC, x.p_IC,
                    x.v_G + a_G * dt, x.b_g + w[6:9] * dt, x.b_a + w[9:12] * dt, x.t_s + dt)


@pytest.mark.parametrize("dt", [0.005, 0.05, 0.3])
def test_F_dx_matches_central_differences(dt):
    rng = np.random.default_rng(10)
    for _ in range(3):
        x = random_nav(rng)
        gyro = rng.normal(size=3) * 2.0  # up to a few rad/s: large rotation per step at dt = 0.3
        accel = rng.normal(size=3) * 5 + np.array([0, 0, 9.81])
        F, _ = error_jacobians(x, gyro, accel, dt)
        y0 = propagate_mean(x, gyro, accel, dt, G)
        Fn = numerical_jacobian_manifold(lambda s: propagate_mean(s, gyro, accel, dt, G), x,
                                         lambda s, d: s.boxplus(d), lambda a, b: a.boxminus(b), dim=DIM,
                                         eps=1e-6)
        np.testing.assert_allclose(F, Fn, atol=2e-7, rtol=1e-6)
        assert y0.t_s == pytest.approx(x.t_s + dt)


@pytest.mark.parametrize("dt", [0.005, 0.05])
def test_F_w_matches_central_differences(dt):
    rng = np.random.default_rng(11)
    x = random_nav(rng)
    gyro = rng.normal(size=3)
    accel = rng.normal(size=3) * 3 + np.array([0, 0, 9.81])
    _, Fw = error_jacobians(x, gyro, accel, dt)
    y0 = noisy_step(x, gyro, accel, dt, np.zeros(12))
    np.testing.assert_allclose(y0.boxminus(propagate_mean(x, gyro, accel, dt, G)), 0.0, atol=1e-12)
    Fwn = numerical_jacobian(lambda w: noisy_step(x, gyro, accel, dt, w).boxminus(y0), np.zeros(12), eps=1e-6)
    np.testing.assert_allclose(Fw, Fwn, atol=2e-8, rtol=1e-6)


def test_noise_covariance_scales_with_dt():
    cfg = ImuConfig()
    rng = np.random.default_rng(12)
    x = random_nav(rng)
    gyro, accel = rng.normal(size=3) * 0.1, np.array([0, 0, 9.81])
    # bias random walk: after T seconds of steps the variance added is rw^2 * T whatever the step
    for dt in (0.005, 0.02):
        fs = FilterState(x, np.zeros((DIM, DIM)))
        prop = ImuPropagator(cfg)
        prop.reset(gyro, accel)
        n = int(round(1.0 / dt))
        for k in range(n):
            prop.propagate_to(fs, fs.nav.t_s + dt, gyro, accel)
        np.testing.assert_allclose(np.diag(fs.block("b_g")), cfg.gyro_random_walk ** 2 * 1.0, rtol=1e-6)
        np.testing.assert_allclose(np.diag(fs.block("b_a")), cfg.accel_random_walk ** 2 * 1.0, rtol=1e-6)
    Q = noise_covariance(cfg, 0.01)
    assert Q[0, 0] == pytest.approx(cfg.gyro_noise_density ** 2 / 0.01)


def _analytic_motion(t):
    """Exact R_GI(t) (constant body rate), p(t), v(t), a(t) of a smooth 3-D motion."""
    w_I = np.array([0.3, -0.5, 0.8])
    R0 = exp_so3([0.1, -0.2, 0.3])
    R = R0 @ exp_so3(w_I * t)
    p = np.array([2 * np.sin(0.5 * t), 1.5 * (1 - np.cos(0.7 * t)), 0.3 * t * t])
    v = np.array([np.cos(0.5 * t), 1.05 * np.sin(0.7 * t), 0.6 * t])
    a = np.array([-0.5 * np.sin(0.5 * t), 0.735 * np.cos(0.7 * t), 0.6])
    return R, p, v, a, w_I


def _integrate(rate_hz, T):
    R, p, v, _, _ = _analytic_motion(0.0)
    fs = FilterState(NavState(R, p, np.eye(3), np.zeros(3), v, np.zeros(3), np.zeros(3), 0.0))
    prop = ImuPropagator(ImuConfig(rate_hz=rate_hz))

    def meas(t):
        R, _, _, a, w = _analytic_motion(t)
        return w, R.T @ (a - G)  # gyro, specific force in I

    prop.reset(*meas(0.0))
    n = int(round(T * rate_hz))
    for k in range(1, n + 1):
        prop.propagate_to(fs, k / rate_hz, *meas(k / rate_hz))
    Rt, pt, vt, _, _ = _analytic_motion(n / rate_hz)
    return (np.linalg.norm(fs.nav.p_GI - pt), np.linalg.norm(fs.nav.v_G - vt),
            np.linalg.norm(log_so3(Rt.T @ fs.nav.R_GI)))


def test_noise_free_propagation_follows_analytic_motion():
    T = 10.0
    ep200, ev200, er200 = _integrate(200.0, T)
    ep100, ev100, _ = _integrate(100.0, T)
    # constant body rate: the rotation is integrated exactly
    assert er200 < 1e-9
    # second-order scheme: 10 s at 200 Hz stays at the mm level, halving the rate ~quadruples it
    assert ep200 < 5e-3 and ev200 < 2e-3
    assert ep100 / ep200 > 3.0


def test_out_of_order_samples_and_gaps():
    cfg = ImuConfig(rate_hz=200.0, max_gap_s=0.1)
    x = NavState.identity(0.0)
    fs = FilterState(x, np.eye(DIM) * 1e-6)
    prop = ImuPropagator(cfg)
    still = (np.zeros(3), np.array([0.0, 0.0, 9.81]))
    prop.reset(*still)
    assert prop.propagate_to(fs, 0.0, *still) == []  # no time elapsed
    steps = prop.propagate_to(fs, 0.5, *still)        # 0.5 s gap: bridged in 100 sub-steps
    assert len(steps) == 100 and prop.counters.gaps == 1 and prop.take_gap_flag()
    assert not prop.take_gap_flag()
    assert fs.nav.t_s == 0.5
    # at rest with the exact gravity reading nothing moves, but the covariance grows
    np.testing.assert_allclose(fs.nav.p_GI, 0.0, atol=1e-12)
    assert fs.block("p_GI")[0, 0] > 1e-6
    # a regular step does not flag a gap
    prop.propagate_to(fs, 0.505, *still)
    assert not prop.take_gap_flag()


def test_fast_scalar_helpers_match_geometry():
    from r2live_ti.estimator.imu import _exp_jr3, _skew3
    from r2live_ti.geometry import jr, skew

    rng = np.random.default_rng(13)
    for scale in (1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0):
        r = rng.normal(size=3) * scale
        E, J = _exp_jr3(r)
        np.testing.assert_allclose(E, exp_so3(r), atol=1e-14)
        np.testing.assert_allclose(J, jr(r), atol=1e-13)
        np.testing.assert_array_equal(_skew3(r), skew(r))


def test_half_full_helper_matches_exp_jr3():
    from r2live_ti.estimator.imu import _exp_jr3, _exp_jr_half_full

    rng = np.random.default_rng(14)
    for scale in (1e-9, 1e-5, 1.5e-4, 1e-3, 0.1, 1.0, 3.0):
        r = rng.normal(size=3) * scale
        E, Jh, Ew, Jw = _exp_jr_half_full(r)
        for got, want in zip((E, Jh, Ew, Jw), _exp_jr3(0.5 * r) + _exp_jr3(r)):
            np.testing.assert_allclose(got, want, atol=1e-14)


def test_step_equals_the_dense_reference_form():
    """ImuPropagator.step (terms computed once) equals propagate_mean + error_jacobians +
    noise_covariance applied with the dense 21x21 products, over many steps."""
    rng = np.random.default_rng(15)
    cfg = ImuConfig()
    M = rng.normal(size=(DIM, DIM))
    nav0 = random_nav(rng)
    fast = FilterState(nav0, M @ M.T * 1e-3)
    ref_nav, ref_P = nav0, M @ M.T * 1e-3
    prop = ImuPropagator(cfg)
    for k in range(400):
        gyro, accel = rng.normal(size=3) * 1.5, rng.normal(size=3) * 3 + [0, 0, 9.81]
        dt = 0.005 * (1.0 + 0.2 * rng.uniform(-1, 1))
        rec = prop.step(fast, gyro, accel, dt)
        F, Fw = error_jacobians(ref_nav, gyro, accel, dt)
        ref_P = F @ ref_P @ F.T + Fw @ noise_covariance(cfg, dt) @ Fw.T
        ref_P = 0.5 * (ref_P + ref_P.T)
        assert rec.t0_s == ref_nav.t_s and rec.dt_s == dt
        np.testing.assert_allclose(rec.w_I, gyro - ref_nav.b_g, atol=1e-14)
        ref_nav = propagate_mean(ref_nav, gyro, accel, dt, prop.g_G)
    scale = np.abs(ref_P).max()
    assert np.abs(fast.P - ref_P).max() <= 1e-12 * scale
    np.testing.assert_allclose(fast.nav.R_GI, ref_nav.R_GI, atol=1e-12)
    np.testing.assert_allclose(fast.nav.v_G, ref_nav.v_G, atol=1e-11)
    np.testing.assert_allclose(fast.nav.p_GI, ref_nav.p_GI, atol=1e-11)
    assert fast.nav.t_s == pytest.approx(ref_nav.t_s, abs=1e-12)
