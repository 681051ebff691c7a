"""IMU preintegration (issue 8): residual Jacobians vs central differences, bias Jacobians vs
re-integration, predict() and the covariance vs the filter's own propagation (ImuPropagator),
Monte Carlo consistency of the covariance, integrate_many vs integrate."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import ImuConfig
from r2live_ti.errors import EstimatorError
from r2live_ti.estimator.imu import ImuPropagator, gravity_vector
from r2live_ti.estimator.preintegration import DIM, ImuNoise, KeyframeState, Preintegration
from r2live_ti.estimator.state import LAYOUT, FilterState, NavState
from r2live_ti.geometry import exp_so3, log_so3, numerical_jacobian, numerical_jacobian_manifold

G = gravity_vector(9.81)
NOISE = ImuNoise.from_config(ImuConfig())


def random_inputs(rng, n, dt=0.005, jitter=0.0, rate=1.5):
    """n held IMU inputs: smooth-ish gyro (rad/s) and accel (m/s^2, gravity included), dt (s)."""
    t = np.arange(n) * dt
    gyro = rate * np.stack([np.sin(2.1 * t + 0.3), np.cos(1.3 * t), 0.5 * np.sin(3.7 * t)], 1)
    gyro += rng.normal(size=(n, 3)) * 0.05
    accel = np.array([0.0, 0.0, 9.81]) + 2.0 * np.stack([np.cos(1.7 * t), np.sin(2.9 * t), 0.3 * t], 1)
    accel += rng.normal(size=(n, 3)) * 0.1
    dts = dt * (1.0 + jitter * rng.uniform(-1.0, 1.0, size=n))
    return dts, gyro, accel


def random_keyframe(rng, t_s=1.0, b_g=None, b_a=None) -> KeyframeState:
    return KeyframeState(t_s, exp_so3(rng.normal(size=3)), rng.normal(size=3) * 3, rng.normal(size=3) * 2,
                         rng.normal(size=3) * 0.02 if b_g is None else b_g,
                         rng.normal(size=3) * 0.2 if b_a is None else b_a)


def make_pre(rng, n=60, b_g=None, b_a=None, noise=NOISE, **kw) -> Preintegration:
    pre = Preintegration(rng.normal(size=3) * 0.02 if b_g is None else b_g,
                         rng.normal(size=3) * 0.2 if b_a is None else b_a, noise)
    pre.integrate_many(*random_inputs(rng, n, **kw))
    return pre


# ---- Jacobians ---------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_residual_jacobians_match_central_differences(seed):
    rng = np.random.default_rng(seed)
    pre = make_pre(rng, n=80, dt=0.005 * (1 + seed))
    # x_i with biases away from the linearisation point (first-order correction active)
    xi = random_keyframe(rng, b_g=pre.b_g_lin + rng.normal(size=3) * 0.02,
                         b_a=pre.b_a_lin + rng.normal(size=3) * 0.2)
    xj = pre.predict(xi, G).boxplus(rng.normal(size=DIM) * 0.1)   # non-zero residual
    Ji, Jj = pre.jacobians(xi, xj, G)
    plus = lambda s, d: s.boxplus(d)  # noqa: E731
    Ni = numerical_jacobian_manifold(lambda s: pre.residual(s, xj, G), xi, plus, dim=DIM, eps=1e-6)
    Nj = numerical_jacobian_manifold(lambda s: pre.residual(xi, s, G), xj, plus, dim=DIM, eps=1e-6)
    np.testing.assert_allclose(Ji, Ni, atol=1e-7, rtol=1e-6)
    np.testing.assert_allclose(Jj, Nj, atol=1e-7, rtol=1e-6)
    assert np.abs(Ji[:, LAYOUT["r_GI"]]).max() > 0.1 and np.abs(Ji[0:9, 9:12]).max() > 1e-4


def test_bias_jacobians_match_reintegration():
    """J_* = d(dR, dv, dp)/d(b_g, b_a) by central differences of a full re-integration."""
    rng = np.random.default_rng(5)
    dts, gyro, accel = random_inputs(rng, 100, dt=0.004)
    bg0, ba0 = rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.1

    def deltas(b):
        p = Preintegration(bg0 + b[0:3], ba0 + b[3:6], NOISE)
        p.integrate_many(dts, gyro, accel)
        return p

    pre = deltas(np.zeros(6))
    NR = numerical_jacobian(lambda b: log_so3(pre.dR.T @ deltas(b).dR), np.zeros(6), eps=1e-6)
    Nv = numerical_jacobian(lambda b: deltas(b).dv, np.zeros(6), eps=1e-6)
    Np = numerical_jacobian(lambda b: deltas(b).dp, np.zeros(6), eps=1e-6)
    np.testing.assert_allclose(pre.J_R_bg, NR[:, 0:3], atol=1e-8)
    np.testing.assert_allclose(NR[:, 3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.hstack([pre.J_v_bg, pre.J_v_ba]), Nv, atol=1e-7)
    np.testing.assert_allclose(np.hstack([pre.J_p_bg, pre.J_p_ba]), Np, atol=1e-7)
    # first-order correction is second-order accurate: error ~ |db|^2
    db = np.r_[rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.1]
    exact = deltas(db)
    dR, dv, dp = pre.corrected(bg0 + db[0:3], ba0 + db[3:6])
    zeroth = np.linalg.norm(exact.dv - pre.dv)
    assert np.linalg.norm(exact.dv - dv) < 0.02 * zeroth
    assert np.linalg.norm(log_so3(dR.T @ exact.dR)) < 0.02 * np.linalg.norm(log_so3(pre.dR.T @ exact.dR))
    assert np.linalg.norm(exact.dp - dp) < 0.02 * np.linalg.norm(exact.dp - pre.dp)


# ---- against the filter --------------------------------------------------------------------------

def _filter_run(nav0: NavState, stamps, gyro, accel):
    """ImuPropagator from nav0 at stamps[0] with P = 0 through the samples (stamps s)."""
    fs = FilterState(nav0, np.zeros((21, 21)))
    prop = ImuPropagator(ImuConfig(), G)
    prop.reset(gyro[0], accel[0])
    for k in range(1, len(stamps)):
        prop.propagate_to(fs, stamps[k], gyro[k], accel[k])
    return fs


def test_predict_and_covariance_match_filter_propagation():
    """Same samples through ImuPropagator (trapezoidal input: mean of the bounding samples, held)
    and through Preintegration fed those held inputs. The discrete schemes are identical (mid-
    interval attitude, 1/2 a dt^2), so the end states agree to round-off (1e-9), not only to the
    integration-scheme error; the filter's covariance started from P = 0 is the preintegration
    covariance expressed in G: blockdiag(I, R_i, R_i, I, I) cov blockdiag(...)^T."""
    rng = np.random.default_rng(7)
    n = 120
    stamps = 2.0 + np.cumsum(np.r_[0.0, 0.005 * (1.0 + 0.3 * rng.uniform(-1, 1, n - 1))])
    _, gyro, accel = random_inputs(rng, n)
    xi = random_keyframe(rng, t_s=stamps[0])
    nav0 = NavState(xi.R_GI, xi.p_GI, np.eye(3), np.zeros(3), xi.v_G, xi.b_g, xi.b_a, xi.t_s)
    fs = _filter_run(nav0, stamps, gyro, accel)
    pre = Preintegration(xi.b_g, xi.b_a, NOISE)
    pre.integrate_many(np.diff(stamps), 0.5 * (gyro[1:] + gyro[:-1]), 0.5 * (accel[1:] + accel[:-1]))
    xj = pre.predict(xi, G)
    nav = fs.nav
    assert xj.t_s == pytest.approx(nav.t_s, abs=1e-12)
    assert np.linalg.norm(log_so3(nav.R_GI.T @ xj.R_GI)) < 1e-9
    np.testing.assert_allclose(xj.p_GI, nav.p_GI, atol=1e-9)
    np.testing.assert_allclose(xj.v_G, nav.v_G, atol=1e-9)
    assert np.linalg.norm(xj.p_GI - xi.p_GI) > 0.1  # it moved
    # covariance: filter error state (global dp, dv) vs preintegration (frame of i)
    idx = np.r_[np.arange(0, 3), np.arange(3, 6), np.arange(12, 15), np.arange(15, 18), np.arange(18, 21)]
    P_f = fs.P[np.ix_(idx, idx)]
    T = np.eye(DIM)
    T[3:6, 3:6] = T[6:9, 6:9] = xi.R_GI
    np.testing.assert_allclose(T @ pre.cov @ T.T, P_f, rtol=1e-7, atol=1e-14 * np.abs(P_f).max())
    assert np.all(np.linalg.eigvalsh(pre.cov) > 0.0)


def test_residual_zero_at_prediction_and_biases():
    rng = np.random.default_rng(8)
    pre = make_pre(rng)
    xi = random_keyframe(rng, b_g=pre.b_g_lin + 0.01, b_a=pre.b_a_lin - 0.05)
    xj = pre.predict(xi, G)
    np.testing.assert_allclose(pre.residual(xi, xj, G), 0.0, atol=1e-12)
    xj2 = KeyframeState(xj.t_s, xj.R_GI, xj.p_GI, xj.v_G, xj.b_g + 0.003, xj.b_a - 0.02)
    r = pre.residual(xi, xj2, G)
    np.testing.assert_allclose(r[9:12], 0.003, atol=1e-15)
    np.testing.assert_allclose(r[12:15], -0.02, atol=1e-15)


# ---- covariance by Monte Carlo -------------------------------------------------------------------

def test_covariance_is_consistent_monte_carlo():
    """Sample white noise and bias random walks per step (discretised as the model: n ~ N(0,
    sigma^2/dt), b+ = b + dt n_b), preintegrate the noisy samples at the true starting biases and
    evaluate the residual at the true states. Mean NEES over N trials must lie in 15 +- 4 sqrt(30/N)
    (the chi^2_15 mean's 4-sigma band); the 9-dof [R, p, v] block likewise."""
    rng = np.random.default_rng(11)
    noise = ImuNoise(5e-3, 5e-2, 1e-2, 1e-1)        # large random walks: coupling terms matter
    n, N = 200, 300
    dts, w_true, a_true = random_inputs(rng, n, dt=0.005, jitter=0.2)
    xi = random_keyframe(rng)
    truth = Preintegration(np.zeros(3), np.zeros(3), noise)
    truth.integrate_many(dts, w_true, a_true)   # noise-free deltas of the true motion
    q = noise.variances()
    nees, nees9 = [], []
    for _ in range(N):
        wn = rng.normal(size=(n, 12)) * np.sqrt(q / dts[:, None])
        bg = xi.b_g + np.vstack([np.zeros(3), np.cumsum(wn[:, 6:9] * dts[:, None], 0)])
        ba = xi.b_a + np.vstack([np.zeros(3), np.cumsum(wn[:, 9:12] * dts[:, None], 0)])
        pre = Preintegration(xi.b_g, xi.b_a, noise)
        pre.integrate_many(dts, w_true + bg[:-1] + wn[:, 0:3], a_true + ba[:-1] + wn[:, 3:6])
        xj = truth.predict(KeyframeState(xi.t_s, xi.R_GI, xi.p_GI, xi.v_G, np.zeros(3), np.zeros(3)), G)
        xj = KeyframeState(xj.t_s, xj.R_GI, xj.p_GI, xj.v_G, bg[-1], ba[-1])
        r = pre.residual(xi, xj, G)
        nees.append(r @ np.linalg.solve(pre.cov, r))
        nees9.append(r[:9] @ np.linalg.solve(pre.cov[:9, :9], r[:9]))
    band = 4.0 * np.sqrt(2 * 15 / N)
    assert abs(np.mean(nees) - 15.0) < band, np.mean(nees)
    assert abs(np.mean(nees9) - 9.0) < 4.0 * np.sqrt(2 * 9 / N), np.mean(nees9)


# ---- integrate_many, API details ---------------------------------------------------------------------

def test_integrate_many_equals_repeated_integrate_and_chunks():
    rng = np.random.default_rng(12)
    dts, gyro, accel = random_inputs(rng, 37, jitter=0.3)
    a = Preintegration(np.full(3, 0.01), np.full(3, -0.1), NOISE)
    a.integrate_many(dts, gyro, accel)
    b = Preintegration(np.full(3, 0.01), np.full(3, -0.1), NOISE)
    for k in range(37):
        b.integrate(float(dts[k]), gyro[k], accel[k])
        assert b.n_samples == k + 1   # reading flushes: one step at a time
    c = Preintegration(np.full(3, 0.01), np.full(3, -0.1), NOISE)
    for s in (slice(0, 5), slice(5, 6), slice(6, 37)):
        c.integrate_many(dts[s], gyro[s], accel[s])
    for other in (b, c):
        assert other.dt_s == pytest.approx(a.dt_s, rel=1e-15) and other.n_samples == 37
        np.testing.assert_allclose(other.dR, a.dR, atol=1e-14)
        np.testing.assert_allclose(other.dv, a.dv, atol=1e-13)
        np.testing.assert_allclose(other.dp, a.dp, atol=1e-13)
        np.testing.assert_allclose(other.cov, a.cov, rtol=1e-10, atol=1e-12 * np.abs(a.cov).max())
        for name in ("J_R_bg", "J_v_bg", "J_v_ba", "J_p_bg", "J_p_ba"):
            np.testing.assert_allclose(getattr(other, name), getattr(a, name), atol=1e-13)


def test_reintegrate_equals_fresh_integration_at_new_biases():
    rng = np.random.default_rng(14)
    dts, gyro, accel = random_inputs(rng, 25)
    pre = Preintegration(np.zeros(3), np.zeros(3), NOISE)
    pre.integrate_many(dts[:10], gyro[:10], accel[:10])
    for k in range(10, 25):
        pre.integrate(float(dts[k]), gyro[k], accel[k])
    bg, ba = np.full(3, 0.02), np.full(3, -0.3)
    fresh = Preintegration(bg, ba, NOISE)
    fresh.integrate_many(dts, gyro, accel)
    re = pre.reintegrate(bg, ba)
    assert re.n_samples == 25 and np.abs(re.dv - pre.dv).max() > 1e-3   # the biases matter
    np.testing.assert_allclose(re.dR, fresh.dR, atol=1e-14)
    np.testing.assert_allclose(re.dp, fresh.dp, atol=1e-13)
    np.testing.assert_allclose(re.cov, fresh.cov, rtol=1e-10, atol=1e-12 * np.abs(fresh.cov).max())


def test_keyframe_state_boxplus_boxminus_roundtrip():
    rng = np.random.default_rng(13)
    x = random_keyframe(rng)
    d = rng.normal(size=DIM) * 0.3
    np.testing.assert_allclose(x.boxplus(d).boxminus(x), d, atol=1e-12)
    np.testing.assert_allclose(x.boxminus(x), 0.0, atol=1e-15)


def test_bad_input_raises_typed_error():
    pre = Preintegration(np.zeros(3), np.zeros(3), NOISE)
    with pytest.raises(EstimatorError, match="dt_s"):
        pre.integrate(0.0, np.zeros(3), np.zeros(3))
    with pytest.raises(EstimatorError):
        pre.integrate_many(np.full(2, 0.005), np.array([[0, 0, np.nan], [0, 0, 0]]), np.zeros((2, 3)))
    assert pre.n_samples == 0 and pre.dt_s == 0.0


def test_noise_from_config_and_zero_noise():
    cfg = ImuConfig()
    n = ImuNoise.from_config(cfg)
    assert n.gyro_noise_density == cfg.gyro_noise_density and n.accel_random_walk == cfg.accel_random_walk
    pre = Preintegration(np.zeros(3), np.zeros(3), ImuNoise(0.0, 0.0, 0.0, 0.0))
    pre.integrate_many(*random_inputs(np.random.default_rng(1), 10))
    np.testing.assert_array_equal(pre.cov, 0.0)


def test_batched_exp_jr_matches_geometry():
    """The batched (Exp, J_r) pair the preintegration uses (geometry.so3.exp_and_jr_batch), on mixed
    and all-small batches."""
    from r2live_ti.geometry import jr
    from r2live_ti.geometry.so3 import exp_and_jr_batch

    rng = np.random.default_rng(15)
    r = np.vstack([rng.normal(size=(20, 3)), rng.normal(size=(20, 3)) * 1e-3, rng.normal(size=(5, 3)) * 1e-9,
                   np.zeros((1, 3)), [[0.0, 0.049, 0.0], [0.0, 0.051, 0.0]]])
    for rr in (r, r[20:-1]):                     # mixed angles; only angles below 0.05 rad (the series path)
        E, J = exp_and_jr_batch(rr)
        np.testing.assert_allclose(E, exp_so3(rr), atol=1e-15)
        np.testing.assert_allclose(J, jr(rr), atol=1e-15)
