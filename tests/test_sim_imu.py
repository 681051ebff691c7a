"""Simulated IMU: gravity at rest, exact kinematics (integration back to the truth), noise levels."""
from __future__ import annotations

import math

import numpy as np
import pytest

from r2live_ti.errors import ConfigError
from r2live_ti.geometry import normalize_rotation, skew
from r2live_ti.sim.imu import ImuNoise, ImuSimulator, ideal_imu
from r2live_ti.sim.scenarios import SCENARIOS
from r2live_ti.sim.trajectory import MotionProfile, build_trajectory

RATE = 200.0
G = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def demo_traj():
    from r2live_ti.sim.world import build_world

    world = build_world("demo", 0)
    return build_trajectory(world.waypoints, SCENARIOS["demo"].motion, seed=0)


@pytest.fixture(scope="module")
def shake_traj():
    from r2live_ti.sim.world import build_world

    world = build_world("aggressive", 0)
    return build_trajectory(world.waypoints, SCENARIOS["aggressive"].motion, seed=1)


def test_at_rest_the_imu_reads_gravity(demo_traj):
    t = np.arange(0.0, 1.5, 1 / RATE)
    sim = ImuSimulator(demo_traj, ImuNoise(), np.random.default_rng(0))
    b = sim.generate(t)
    st = demo_traj.evaluate(t)
    f_expected = np.einsum("mji,j->mi", st.R_GI, -G)  # R_GI^T (0 - g)
    # the rig is tilted by at most 1.5 deg, so the reading is close to [0, 0, +9.81]
    assert np.linalg.norm(f_expected.mean(0) - [0, 0, 9.81]) < 9.81 * math.radians(2.2)
    np.testing.assert_allclose(np.linalg.norm(f_expected, axis=1), 9.81, rtol=1e-12)
    # the measurement = that + bias + white noise; the mean over 1.5 s removes the noise
    noise_sd = ImuNoise().accel_noise_density * math.sqrt(RATE) / math.sqrt(t.size)
    np.testing.assert_allclose((b.accel_m_s2 - b.accel_bias).mean(0), f_expected.mean(0), atol=5 * noise_sd)
    gyro_sd = ImuNoise().gyro_noise_density * math.sqrt(RATE) / math.sqrt(t.size)
    np.testing.assert_allclose((b.gyro_rad_s - b.gyro_bias).mean(0), 0.0, atol=5 * gyro_sd)


def test_noiseless_imu_at_rest_is_exact(demo_traj):
    t = np.arange(0.0, 1.0, 1 / RATE)
    b = ImuSimulator(demo_traj, ImuNoise.noiseless(), np.random.default_rng(0)).generate(t)
    assert np.abs(b.gyro_rad_s).max() < 1e-14
    R0 = demo_traj.evaluate([0.0]).R_GI[0]
    np.testing.assert_allclose(b.accel_m_s2, np.tile(R0.T @ -G, (t.size, 1)), atol=1e-12)


def _rk4(R, v, p, h, w0, f0, w1, f1, w2, f2):
    """One RK4 step of R' = R [w]x, v' = R f + g, p' = v with (w, f) at t, t + h/2, t + h."""
    def deriv(R_, v_, w, f):
        return R_ @ skew(w), R_ @ f + G, v_

    k1 = deriv(R, v, w0, f0)
    k2 = deriv(R + 0.5 * h * k1[0], v + 0.5 * h * k1[1], w1, f1)
    k3 = deriv(R + 0.5 * h * k2[0], v + 0.5 * h * k2[1], w1, f1)
    k4 = deriv(R + h * k3[0], v + h * k3[1], w2, f2)
    R = R + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    v_new = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    p = p + h / 6 * (v + 2 * (v + 0.5 * h * k1[1]) + 2 * (v + 0.5 * h * k2[1]) + (v + h * k3[1]))
    return normalize_rotation(R), v_new, p


def _integrate(traj, t0, t1, h, samples):
    """Integrate from the true state at t0; samples(t) -> (omega, f) at the RK4 nodes."""
    st = traj.evaluate([t0])
    R, v, p = st.R_GI[0], st.v_G[0], st.p_GI[0]
    n = int(round((t1 - t0) / h))
    nodes = t0 + np.arange(2 * n + 1) * (h / 2)
    w, f = samples(nodes)
    for k in range(n):
        i = 2 * k
        R, v, p = _rk4(R, v, p, h, w[i], f[i], w[i + 1], f[i + 1], w[i + 2], f[i + 2])
    return R, v, p, traj.evaluate([t0 + n * h])


@pytest.mark.parametrize("which", ["walk", "shake"])
def test_noise_free_imu_integrates_back_to_the_ground_truth(which, demo_traj, shake_traj):
    """RK4 with exact-spline IMU samples at the half steps (h = 5 ms, nodes at 400 Hz), over 10 s
    of motion starting from the true state: position error < 1 mm."""
    traj = demo_traj if which == "walk" else shake_traj
    R, v, p, truth = _integrate(traj, 2.0, 12.0, 1 / RATE, lambda t: ideal_imu(traj, t))
    assert np.linalg.norm(p - truth.p_GI[0]) < 1e-3
    assert np.linalg.norm(v - truth.v_G[0]) < 1e-3
    dR = R.T @ truth.R_GI[0]
    assert math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)) < 1e-5


def test_200hz_samples_from_the_simulator_integrate_within_a_millimetre(demo_traj):
    """The actual 200 Hz stream (noise-free), RK4 over pairs of samples (h = 10 ms)."""
    sim = ImuSimulator(demo_traj, ImuNoise.noiseless(), np.random.default_rng(0))

    def samples(t):
        b = sim.generate(t)
        return b.gyro_rad_s, b.accel_m_s2

    R, v, p, truth = _integrate(demo_traj, 2.0, 12.0, 2 / RATE, samples)
    assert np.linalg.norm(p - truth.p_GI[0]) < 1e-3


def test_white_noise_and_random_walk_have_the_configured_size(demo_traj):
    noise = ImuNoise(gyro_noise_density=1e-3, accel_noise_density=1e-2, gyro_random_walk=0.0,
                     accel_random_walk=0.0, initial_gyro_bias_std=0.0, initial_accel_bias_std=0.0)
    t = np.arange(0.0, 1.7, 1 / RATE)  # at rest: the truth is constant
    n = 40
    gyro = np.concatenate([ImuSimulator(demo_traj, noise, np.random.default_rng(i)).generate(t).gyro_rad_s
                           for i in range(n)])
    np.testing.assert_allclose(gyro.std(0), 1e-3 * math.sqrt(RATE), rtol=0.05)
    rw = ImuNoise(gyro_random_walk=1e-3, accel_random_walk=1e-2, initial_gyro_bias_std=0.0,
                  initial_accel_bias_std=0.0)
    ends = np.array([ImuSimulator(demo_traj, rw, np.random.default_rng(100 + i)).generate(t).accel_bias[-1]
                     for i in range(400)])
    # after N steps of sigma rw sqrt(dt): std = rw sqrt(N dt)
    np.testing.assert_allclose(ends.std(0), 1e-2 * math.sqrt(t.size / RATE), rtol=0.15)


def test_output_does_not_depend_on_chunking(demo_traj):
    t = np.arange(0.0, 4.0, 1 / RATE)
    one = ImuSimulator(demo_traj, ImuNoise(), np.random.default_rng(9)).generate(t)
    sim = ImuSimulator(demo_traj, ImuNoise(), np.random.default_rng(9))
    parts = [sim.generate(c) for c in np.array_split(t, 7)]
    # same random stream; only the rounding of the running bias sum differs
    np.testing.assert_allclose(one.gyro_rad_s, np.concatenate([b.gyro_rad_s for b in parts]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(one.accel_bias, np.concatenate([b.accel_bias for b in parts]), rtol=0, atol=1e-13)


def test_gyro_reads_the_body_rate_when_rotating():
    """A pure yaw turn at a known rate: omega_I = [0, 0, yaw rate] for a level rig."""
    wp = np.array([[0, 0, 1.4], [20, 0, 1.4], [20, 20, 1.4]], float)
    prof = MotionProfile(tilt_max_rad=0.0, look_yaw_rad=0.0, look_pitch_rad=0.0, roll_osc_rad=0.0,
                         pitch_osc_rad=0.0, corner_radius_m=3.0)
    tr = build_trajectory(wp, prof, seed=0)
    t = np.arange(0.0, tr.duration_s, 0.01)
    w, _ = ideal_imu(tr, t)
    yaw = np.unwrap(np.arctan2(tr.evaluate(t).R_GI[:, 1, 0], tr.evaluate(t).R_GI[:, 0, 0]))
    np.testing.assert_allclose(w[:, 2], np.gradient(yaw, t), atol=2e-3)
    assert np.abs(w[:, :2]).max() < 1e-12
    np.testing.assert_allclose(np.trapezoid(w[:, 2], t), math.pi / 2, atol=1e-3)


def test_noise_parameters_are_validated():
    with pytest.raises(ConfigError, match="gyro_noise_density"):
        ImuNoise(gyro_noise_density=-1.0)
    with pytest.raises(ConfigError, match="rate_hz"):
        ImuNoise(rate_hz=0.0)
    assert ImuNoise().gyro_noise_density == pytest.approx(math.radians(0.014))
    assert ImuNoise().accel_noise_density == pytest.approx(175e-6 * 9.81)
