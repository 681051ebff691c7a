"""Gravity in the map frame from LiDAR velocity innovations (estimator/gravity.py): recovery of a
known tilt and bias on synthetic innovations, and refusal without a heading change."""
from __future__ import annotations

import math

import numpy as np

from r2live_ti.estimator.gravity import GravityAligner
from r2live_ti.geometry import exp_so3


def _feed(al, rng, dg, b_true, yaw_rate, n=200, dt=0.1, sigma_v=0.001):
    b_used = np.zeros(3)
    for k in range(n):
        R = exp_so3(np.array([0.02 * math.sin(0.3 * k), 0.01, yaw_rate * k * dt]))
        dv = (dg - R @ (b_true - b_used)) * dt + rng.normal(0.0, sigma_v, 3)
        v_prior = rng.normal(size=3)
        al.add(k * dt, dt, v_prior, v_prior + dv, R, b_used)
        b_used = b_used + 0.1 * (b_true - b_used)   # the filter's bias moves toward the truth
    return al


def test_recovers_tilt_and_bias_after_a_turn():
    rng = np.random.default_rng(7)
    g = np.array([0.0, 0.0, -9.81])
    theta = np.radians([0.10, -0.07])                       # map-frame tilt of the static init
    dg = 9.81 * np.array([theta[1], -theta[0], 0.0])        # horizontal gravity in the tilted frame
    b_true = np.array([0.02, -0.012, 0.04])
    al = _feed(GravityAligner(g, window_s=10.0, min_yaw_span_rad=1.0), rng, dg, b_true, yaw_rate=0.3)
    assert al.ready(19.9) and al.yaw_span_rad > 1.0
    out = al.solve()
    assert out is not None and al.done
    np.testing.assert_allclose(out.g_M[:2], dg[:2], atol=2e-3)
    assert abs(np.linalg.norm(out.g_M) - 9.81) < 1e-9       # |g| is kept
    np.testing.assert_allclose(out.accel_bias[:2], b_true[:2], atol=2e-3)
    assert abs(out.tilt_rad - np.linalg.norm(theta)) < 2e-4


def test_needs_a_heading_change():
    rng = np.random.default_rng(8)
    al = _feed(GravityAligner(np.array([0.0, 0.0, -9.81]), window_s=5.0, min_yaw_span_rad=1.0), rng,
               np.array([0.01, 0.0, 0.0]), np.array([0.02, 0.0, 0.0]), yaw_rate=0.0)
    assert not al.ready(19.9)   # straight line: the bias and the tilt cannot be told apart
    assert al.yaw_span_rad < 0.05
