"""Sliding-window factors: analytic Jacobians vs central differences, the t_d sign, IMU batch parity."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.estimator.window_factors import (ImuEdges, LinearPrior, PosePrior, huber_cost, huber_weights,
                                                imu_edges_linearize, inv3_batch, reprojection_factor,
                                                reprojection_sorted)
from r2live_ti.geometry.numdiff import numerical_jacobian
from r2live_ti.geometry.so3 import exp_so3

from window_synth import G_G, R_IC_TRUE, make_window, project, true_state


def _random_obs(rng, n=6):
    R_GI = exp_so3(rng.normal(0, 0.5, (n, 3)))
    p_GI = rng.normal(0, 1.0, (n, 3))
    R_IC = exp_so3(rng.normal(0, 0.3, 3)) @ R_IC_TRUE
    p_IC = rng.normal(0, 0.05, 3)
    # landmarks 3-8 m in front of each camera
    p_C = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(3, 8, n)]
    P_G = np.einsum("nij,nj->ni", R_GI, (p_C @ R_IC.T) + p_IC) + p_GI
    xy = rng.normal(0, 0.3, (n, 2))
    vel = rng.normal(0, 0.5, (n, 2))
    dtd = rng.normal(0, 0.02, n)
    S = rng.normal(0, 50.0, (n, 2, 2)) + 400.0 * np.eye(2)
    return P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd, S


def test_reprojection_jacobians_match_central_differences():
    rng = np.random.default_rng(0)
    P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd, S = _random_obs(rng)
    t = reprojection_factor(P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd, S)
    assert np.all(t.depth > 1.0)
    for i in range(len(P_G)):
        def f(d, i=i):
            # d = [dr_GI, dp_GI, dr_IC, dp_IC, dt_d, dP] (16): the factor's perturbations
            R = R_GI[i] @ exp_so3(d[0:3])
            Rc = R_IC @ exp_so3(d[6:9])
            return reprojection_factor(P_G[i:i + 1] + d[13:16], R[None], (p_GI[i] + d[3:6])[None], Rc,
                                       p_IC + d[9:12], xy[i:i + 1], vel[i:i + 1], dtd[i:i + 1] + d[12],
                                       S[i:i + 1], jacobians=False).r[0]
        J = numerical_jacobian(f, np.zeros(16), eps=1e-6)
        np.testing.assert_allclose(t.J_pose[i], J[:, 0:6], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(t.J_glob[i, :, 0:6], J[:, 6:12], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(t.J_glob[i, :, 6], J[:, 12], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(t.J_P[i], J[:, 13:16], rtol=1e-6, atol=1e-6)


def test_sorted_reprojection_matches_the_per_observation_factor():
    """The solver's fast path (observations grouped by keyframe, one GEMM per keyframe) gives the
    per-observation factor's residuals and Jacobians (an empty keyframe included)."""
    rng = np.random.default_rng(7)
    counts = np.array([3, 0, 5, 1, 4])
    kf = np.repeat(np.arange(counts.size), counts)
    P_G, R_all, p_all, R_IC, p_IC, xy, vel, dtd, S = _random_obs(rng, kf.size)
    R_GI = exp_so3(rng.normal(0, 0.5, (counts.size, 3)))
    p_GI = rng.normal(0, 1.0, (counts.size, 3))
    P_G = np.einsum("nij,nj->ni", R_GI[kf], np.einsum("nji,nj->ni", R_all, P_G - p_all)) + p_GI[kf]
    t = reprojection_factor(P_G, R_GI[kf], p_GI[kf], R_IC, p_IC, xy, vel, dtd, S)
    bounds = np.r_[0, np.cumsum(counts)]
    out = np.full((kf.size, 2, 17), np.nan)
    r, depth, J = reprojection_sorted(P_G, R_GI, p_GI, bounds, R_IC, p_IC, xy, vel, dtd, S, out=out)
    assert J is out and np.all(np.isnan(out[:, :, 16]))          # only the first 16 columns written
    np.testing.assert_allclose(r, t.r, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(depth, t.depth, rtol=1e-12)
    scale = np.abs(J[:, :, :16]).max()
    for cols, ref in ((slice(0, 6), t.J_pose), (slice(6, 13), t.J_glob), (slice(13, 16), t.J_P)):
        np.testing.assert_allclose(J[:, :, cols], ref, rtol=1e-12, atol=1e-13 * scale)
    r2, d2, none = reprojection_sorted(P_G, R_GI, p_GI, bounds, R_IC, p_IC, xy, vel, dtd, S, jacobians=False)
    assert none is None and np.array_equal(r2, r) and np.array_equal(d2, depth)


def test_reprojection_residual_is_whitened_normalised_error():
    rng = np.random.default_rng(1)
    P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd, S = _random_obs(rng, 4)
    t = reprojection_factor(P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd, S, jacobians=False)
    for i in range(4):
        p_C = R_IC.T @ (R_GI[i].T @ (P_G[i] - p_GI[i]) - p_IC)
        e = p_C[:2] / p_C[2] - (xy[i] + vel[i] * dtd[i])
        np.testing.assert_allclose(t.r[i], S[i] @ e, rtol=1e-12, atol=1e-12)


def test_time_offset_sign_numerically():
    """The image is exposed at stamp - td; the keyframe state sits at stamp - td_used. The feature
    corrected with xy + vel (td - td_used) matches the projection at the keyframe-state time to
    second order; the opposite sign does not."""
    P = np.array([[1.0, 6.0, 0.5], [-0.5, 8.0, -0.3], [2.0, 5.0, 0.1]])
    stamp, td_true, td_used = 2.0, 0.015, -0.005
    t_exp, t_kf = stamp - td_true, stamp - td_used
    xy, _ = project(true_state(t_exp), P)
    h = 1e-5
    vel = (project(true_state(t_exp + h), P)[0] - project(true_state(t_exp - h), P)[0]) / (2 * h)
    at_kf, _ = project(true_state(t_kf), P)
    good = np.abs(xy + vel * (td_true - td_used) - at_kf).max()
    bad = np.abs(xy - vel * (td_true - td_used) - at_kf).max()
    moved = np.abs(xy - at_kf).max()
    assert moved > 1e-3                                   # the feature really moves in 20 ms
    assert good < 0.02 * moved                            # first-order model: residual O(dt^2)
    assert bad > 1.5 * moved


def test_imu_batch_matches_preintegration_linearize():
    sw = make_window(seed=2, K=4, n_landmarks=10)
    rng = np.random.default_rng(3)
    st = [k.state for k in sw.inputs]
    # move the states and biases off the linearisation point so every term is exercised
    st = [s.boxplus(np.r_[rng.normal(0, 0.02, 9), rng.normal(0, 1e-3, 3), rng.normal(0, 0.02, 3)]) for s in st]
    items = [(sw.inputs[j].preint, np.eye(15)) for j in (1, 2, 3)]
    E = ImuEdges.stack(items)
    f = lambda a, idx: np.stack([getattr(st[i], a) for i in idx])  # noqa: E731
    I, J = [0, 1, 2], [1, 2, 3]
    r, Ji, Jj = imu_edges_linearize(E, f("R_GI", I), f("p_GI", I), f("v_G", I), f("b_g", I), f("b_a", I),
                                    f("R_GI", J), f("p_GI", J), f("v_G", J), f("b_g", J), f("b_a", J), G_G)
    assert np.abs(r).max() > 1e-3
    for m, (i, j) in enumerate(zip(I, J)):
        pre = items[m][0]
        r0 = pre.residual(st[i], st[j], G_G)
        Ji0, Jj0 = pre.jacobians(st[i], st[j], G_G)
        np.testing.assert_allclose(r[m], r0, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(Ji[m], Ji0, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(Jj[m], Jj0, rtol=1e-10, atol=1e-12)


def test_pose_prior_jacobian():
    rng = np.random.default_rng(4)
    R0, p0 = exp_so3(rng.normal(0, 1, 3)), rng.normal(0, 1, 3)
    L = np.linalg.cholesky(np.linalg.inv(np.diag(rng.uniform(1e-4, 1e-2, 6)))).T
    pr = PosePrior(R0, p0, L)
    R, p = R0 @ exp_so3(rng.normal(0, 0.3, 3)), p0 + rng.normal(0, 0.1, 3)
    r, J = pr.evaluate(R, p)
    Jn = numerical_jacobian(lambda d: pr.evaluate(R @ exp_so3(d[:3]), p + d[3:], False)[0], np.zeros(6))
    np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-6)
    assert np.linalg.norm(r) > 1.0


def test_linear_prior_jacobian_and_quadratic():
    rng = np.random.default_rng(5)
    M = rng.normal(size=(7, 7))
    H, g = M @ M.T + np.eye(7), rng.normal(size=7)
    R0, p0, t0 = exp_so3(rng.normal(0, 1, 3)), rng.normal(0, 1, 3), np.array([0.01])
    pr = LinearPrior.from_information(H, g, [R0, p0, t0], (0,))
    # 1. at the linearisation point: |r0 + J0 dx|^2 = const + 2 g^T dx + dx^T H dx
    dx = rng.normal(0, 0.1, 7)
    r0 = pr.r0
    q = lambda d: float(np.sum((r0 + pr.J0 @ d) ** 2))  # noqa: E731
    np.testing.assert_allclose(q(dx) - q(np.zeros(7)), 2 * g @ dx + dx @ H @ dx, rtol=1e-9)
    # 2. Jacobian at a moved point (rotation block through Jr^-1)
    x = [R0 @ exp_so3(rng.normal(0, 0.2, 3)), p0 + 0.1, t0 + 0.02]
    _, J = pr.evaluate(x)
    Jn = numerical_jacobian(lambda d: pr.evaluate([x[0] @ exp_so3(d[:3]), x[1] + d[3:6], x[2] + d[6:]], False)[0],
                            np.zeros(7))
    np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-6)


def test_huber_weight_is_derivative_of_cost():
    s = np.array([0.1, 0.9, 1.4, 1.6, 3.0, 10.0])
    k = 1.5
    h = 1e-6
    d = (huber_cost(np.sqrt(s * s + h), k) - huber_cost(np.sqrt(s * s - h), k)) / (2 * h)   # d rho / d s^2
    np.testing.assert_allclose(huber_weights(s, k), d, rtol=1e-5)
    np.testing.assert_array_equal(huber_weights(s, None), np.ones(6))
    assert huber_cost(np.array([k]), k)[0] == pytest.approx(k * k)


def test_inv3_batch():
    rng = np.random.default_rng(6)
    M = rng.normal(size=(20, 3, 3)) + 3 * np.eye(3)
    np.testing.assert_allclose(inv3_batch(M) @ M, np.broadcast_to(np.eye(3), M.shape), atol=1e-12)
