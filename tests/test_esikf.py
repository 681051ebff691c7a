"""The sensor-agnostic iterated update (esikf.py): script-H of Appendix B vs numerical, equality
with the Kalman filter on a linear-Gaussian model, Woodbury vs information form, NIS, and an
iterated nonlinear toy problem that converges from a poor prior."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.estimator.esikf import NormalEquations, iterated_update, map_step, prior_jacobian
from r2live_ti.estimator.state import DIM, LAYOUT, FilterState, NavState, indices
from r2live_ti.geometry import exp_so3, log_so3, numerical_jacobian, skew


def random_nav(rng) -> NavState:
    return NavState(exp_so3(rng.normal(size=3)), rng.normal(size=3), exp_so3(rng.normal(size=3) * 0.2),
                    rng.normal(size=3) * 0.1, rng.normal(size=3), rng.normal(size=3) * 0.05,
                    rng.normal(size=3) * 0.2, 1.0)


def random_spd(rng, n=DIM, scale=1.0):
    B = rng.normal(size=(n, n))
    return scale * (B @ B.T / n + 0.05 * np.eye(n))


def vec_of(x: NavState, names):
    return np.concatenate([getattr(x, n) if n != "v_G" else x.v_G for n in names])


class LinearModel:
    """e(x) = C [p_GI; v_G; b_g] - z: linear in vector blocks, with Gaussian noise R."""

    name = "linear"
    names = ("p_GI", "v_G", "b_g")

    def __init__(self, C, z, R):
        self.C, self.z, self.Rinv = C, z, np.linalg.inv(R)
        self.cols = indices(self.names)

    def normal_equations(self, x):
        e = self.C @ vec_of(x, self.names) - self.z
        return NormalEquations(self.C.T @ self.Rinv @ self.C, self.C.T @ self.Rinv @ e, self.cols,
                               len(self.z), float(e @ self.Rinv @ e), self.name)


def test_prior_jacobian_matches_numerical():
    rng = np.random.default_rng(20)
    for _ in range(5):
        x_hat = random_nav(rng)
        x_chk = x_hat.boxplus(rng.normal(size=DIM) * 0.6)
        Hs = prior_jacobian(x_chk, x_hat)
        Hn = numerical_jacobian(lambda d: x_chk.boxplus(d).boxminus(x_hat), np.zeros(DIM), eps=1e-6)
        np.testing.assert_allclose(Hs, Hn, atol=1e-7)
        assert not np.allclose(Hs[0:3, 0:3], np.eye(3), atol=1e-3)  # the J_r^-1 block matters here


def _linear_problem(seed):
    rng = np.random.default_rng(seed)
    x_hat = random_nav(rng)
    P = random_spd(rng)
    m = 5
    C = rng.normal(size=(m, 9))
    Rm = np.diag(rng.uniform(0.05, 0.2, m))
    z = rng.normal(size=m)
    return x_hat, P, C, Rm, z


def _kalman(x_hat, P, C, Rm, z):
    """Textbook KF on the error state (H = C on the measured columns)."""
    H = np.zeros((len(z), DIM))
    H[:, indices(LinearModel.names)] = C
    e = C @ vec_of(x_hat, LinearModel.names) - z
    S = H @ P @ H.T + Rm
    K = P @ H.T @ np.linalg.inv(S)
    return x_hat.boxplus(-K @ e), (np.eye(DIM) - K @ H) @ P, float(e @ np.linalg.solve(S, e))


def test_single_iteration_equals_kalman_filter():
    x_hat, P, C, Rm, z = _linear_problem(21)
    x_kf, P_kf, nis_kf = _kalman(x_hat, P, C, Rm, z)
    fs = FilterState(x_hat, P)
    res = iterated_update(fs, [LinearModel(C, z, Rm)], max_iterations=1)
    assert res.updated and res.iterations == 1
    np.testing.assert_allclose(fs.nav.boxminus(x_kf), 0.0, atol=1e-10)
    np.testing.assert_allclose(fs.P, P_kf, atol=1e-10)
    assert res.nis == pytest.approx(nis_kf, rel=1e-9)
    assert res.nis_dof == 5


def test_iterated_update_on_linear_model_converges_to_kalman_answer():
    x_hat, P, C, Rm, z = _linear_problem(22)
    x_kf, P_kf, _ = _kalman(x_hat, P, C, Rm, z)
    fs = FilterState(x_hat, P)
    res = iterated_update(fs, [LinearModel(C, z, Rm)], max_iterations=10, eps=1e-9)
    assert res.converged and res.iterations == 2  # the second step is zero: the problem is linear
    np.testing.assert_allclose(fs.nav.boxminus(x_kf), 0.0, atol=1e-9)
    # posterior expressed in the tangent at the new estimate: H^-1 P_kf H^-T (App. B)
    Hs_inv = np.linalg.inv(prior_jacobian(fs.nav, x_hat))
    np.testing.assert_allclose(fs.P, Hs_inv @ P_kf @ Hs_inv.T, atol=1e-9)


def test_woodbury_step_equals_information_form_and_handles_singular_prior():
    rng = np.random.default_rng(23)
    P = random_spd(rng)
    S = indices(["r_GI", "p_GI"])
    B = rng.normal(size=(6, 6))
    A = B @ B.T * 100.0
    b = rng.normal(size=6)
    h = rng.normal(size=DIM) * 0.1
    dx, M = map_step(P, h, S, A, b)
    E = np.zeros((DIM, 6))
    E[S, np.arange(6)] = 1.0
    Pinv = np.linalg.inv(P)
    M_info = np.linalg.inv(Pinv + E @ A @ E.T)                       # eq. (22), information form
    np.testing.assert_allclose(M, M_info, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(dx, -M_info @ (E @ b + Pinv @ h), rtol=1e-8, atol=1e-12)
    # a fixed (zero-variance) block stays exactly where it is and keeps zero variance
    P0 = P.copy()
    s = LAYOUT["r_IC"]
    P0[s, :] = 0.0
    P0[:, s] = 0.0
    dx0, M0 = map_step(P0, np.zeros(DIM), S, A, b)
    assert np.all(dx0[s] == 0.0) and np.all(M0[s, :] == 0.0)
    # degenerate information (rank 3) is fine
    A3 = np.zeros((6, 6))
    A3[3:, 3:] = np.eye(3) * 1e4
    dx3, M3 = map_step(P, np.zeros(DIM), S, A3, b)
    assert np.all(np.isfinite(dx3)) and np.all(np.linalg.eigvalsh(M3) > 0)


class LandmarkModel:
    """Body-frame landmark positions z_k = R_GI^T (l_k - p_GI) + n (nonlinear in the rotation)."""

    name = "landmarks"

    def __init__(self, L, Z, sigma):
        self.L, self.Z, self.w = L, Z, 1.0 / sigma ** 2
        self.cols = indices(["r_GI", "p_GI"])

    def residuals(self, x):
        return ((self.L - x.p_GI) @ x.R_GI - self.Z).reshape(-1)

    def jacobian(self, x):
        rows = []
        for l in self.L:
            q = x.R_GI.T @ (l - x.p_GI)
            rows.append(np.hstack([skew(q), -x.R_GI.T]))
        return np.vstack(rows)

    def normal_equations(self, x):
        e, H = self.residuals(x), self.jacobian(x)
        return NormalEquations(self.w * H.T @ H, self.w * H.T @ e, self.cols, e.size, float(self.w * e @ e), self.name)


def test_landmark_model_jacobian_is_right():
    rng = np.random.default_rng(24)
    x = random_nav(rng)
    m = LandmarkModel(rng.normal(size=(4, 3)) * 5, np.zeros((4, 3)), 0.01)
    Hn = numerical_jacobian(lambda d: m.residuals(x.boxplus(np.r_[d, np.zeros(15)])), np.zeros(6))
    np.testing.assert_allclose(m.jacobian(x), Hn, atol=1e-7)


def test_iterated_update_converges_on_nonlinear_toy():
    rng = np.random.default_rng(25)
    truth = random_nav(rng)
    L = rng.normal(size=(8, 3)) * 5
    sigma = 0.01
    Z = (L - truth.p_GI) @ truth.R_GI + rng.normal(size=(8, 3)) * sigma
    d0 = np.zeros(DIM)
    d0[0:3] = [0.25, -0.2, 0.3]     # ~25 deg attitude error
    d0[3:6] = [0.8, -0.5, 0.6]      # ~1.1 m position error
    x_hat = truth.boxplus(d0)
    P = np.eye(DIM) * 0.5
    one = FilterState(x_hat, P)
    iterated_update(one, [LandmarkModel(L, Z, sigma)], max_iterations=1)
    it = FilterState(x_hat, P)
    res = iterated_update(it, [LandmarkModel(L, Z, sigma)], max_iterations=15, eps=1e-8)
    err_one = np.linalg.norm(one.nav.boxminus(truth)[0:6])
    err_it = np.linalg.norm(it.nav.boxminus(truth)[0:6])
    assert res.converged and 2 < res.iterations <= 15
    assert err_it < 0.01 and err_it < 0.2 * err_one
    # the posterior pose standard deviations are close to the measurement-limited ones
    assert np.all(np.sqrt(np.diag(it.P)[:6]) < 0.02)


def test_no_measurements_leaves_the_state_untouched():
    rng = np.random.default_rng(26)
    x, P = random_nav(rng), random_spd(rng)

    class Empty:
        name = "empty"

        def normal_equations(self, x):
            return None

    fs = FilterState(x, P)
    res = iterated_update(fs, [Empty()])
    assert not res.updated and fs.nav is x
    np.testing.assert_array_equal(fs.P, 0.5 * (P + P.T))
