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


# ---- restriction of a degenerate measurement to its observed subspace ------------------------------

def _corridor_rows(rng, n=400, axial_noise=0.02, L=5.0):
    """Point-to-plane rows of a corridor along x: wall/floor normals in y/z with a little fitted-
    normal noise along x; rows H = [-n^T R [p]x, n^T] at R = I (common.md convention)."""
    pts = np.c_[rng.uniform(-L, L, n), rng.choice([-1.5, 1.5], n), rng.uniform(-1.5, 1.5, n)]
    nrm = np.zeros((n, 3))
    wall = rng.random(n) < 0.5
    nrm[wall, 1] = 1.0
    nrm[~wall, 2] = 1.0
    nrm[:, 0] += rng.normal(0.0, axial_noise, n)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    H = np.hstack([-np.einsum("ni,nij->nj", nrm, np.array([skew(p) for p in pts])), nrm])
    return H


def test_restrict_to_observed_drops_the_corridor_axis_exactly():
    from r2live_ti.estimator.esikf import observability, restrict_to_observed

    rng = np.random.default_rng(40)
    H = _corridor_rows(rng)
    w = 1.0 / 0.02 ** 2
    e = rng.normal(0.0, 0.02, H.shape[0])
    ne = NormalEquations(w * H.T @ H, w * H.T @ e, indices(["r_GI", "p_GI"]), H.shape[0], float(w * e @ e), "lidar")
    obs = observability(ne, 0.02)
    assert obs.n_dropped == 1 and obs.min_ratio < 0.02
    assert abs(obs.dropped[0, 0]) > 0.99  # the dropped direction is translation along the axis (x)
    out, _ = restrict_to_observed(ne, 0.02)
    # explicit row projection: H' = H Pi, Pi removing the dropped position direction
    U = np.r_[np.zeros(3), obs.dropped[:, 0]]
    Hp = H @ (np.eye(6) - np.outer(U, U))
    np.testing.assert_allclose(out.A, w * Hp.T @ Hp, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(out.b, w * Hp.T @ e, rtol=1e-9, atol=1e-9)
    assert U @ out.A @ U < 1e-9 * np.abs(ne.A).max()  # no information left along the axis
    np.testing.assert_allclose(out.A[:3, :3], ne.A[:3, :3], rtol=1e-6)  # rotation info unchanged
    # a well-conditioned block is passed through untouched
    Hw = rng.normal(size=(300, 6))
    ne_w = NormalEquations(Hw.T @ Hw, Hw.T @ e[:300], ne.cols, 300, 1.0, "lidar")
    out_w, obs_w = restrict_to_observed(ne_w, 0.02)
    assert obs_w.n_dropped == 0 and out_w is ne_w


def test_restricted_update_keeps_the_axis_and_the_bias_to_the_prior():
    from r2live_ti.estimator.esikf import ObservedSubspaceModel

    rng = np.random.default_rng(41)
    x_hat = random_nav(rng)
    x_hat = NavState(np.eye(3), x_hat.p_GI, x_hat.R_IC, x_hat.p_IC, x_hat.v_G, x_hat.b_g, x_hat.b_a, 1.0)
    P = np.eye(DIM) * 1e-4
    ipx, ibx = LAYOUT["p_GI"].start, LAYOUT["b_a"].start
    P[ipx, ipx], P[ibx, ibx] = 4e-2, 1e-2
    P[ipx, ibx] = P[ibx, ipx] = 1.8e-2            # axis position correlated with the x bias
    H = _corridor_rows(rng)
    w = 1.0 / 0.02 ** 2
    e = np.full(H.shape[0], 0.0) + H[:, 3] * 0.5   # a spurious pull along the axis (slip of 0.5 m)

    class Rows:
        name = "lidar"

        def normal_equations(self, x):
            return NormalEquations(w * H.T @ H, w * H.T @ e, indices(["r_GI", "p_GI"]), H.shape[0],
                                   float(w * e @ e), self.name)

    free, held = FilterState(x_hat, P), FilterState(x_hat, P)
    iterated_update(free, [Rows()], max_iterations=1)
    model = ObservedSubspaceModel(Rows(), 0.02)
    iterated_update(held, [model], max_iterations=1)
    assert model.last_obs.n_dropped == 1
    moved_free = abs(free.nav.b_a[0] - x_hat.b_a[0])
    moved_held = abs(held.nav.b_a[0] - x_hat.b_a[0])
    assert moved_free > 0.05                       # unrestricted: the slip drags the bias along
    assert moved_held < 1e-2 * moved_free          # restricted: the bias (nearly) keeps its prior
    assert abs(held.nav.p_GI[0] - x_hat.p_GI[0]) < 1e-2 * abs(free.nav.p_GI[0] - x_hat.p_GI[0])
    assert held.P[ipx, ipx] > 0.99 * P[ipx, ipx]   # the axis keeps its prior variance
    assert held.P[ipx + 1, ipx + 1] < 0.1 * P[ipx + 1, ipx + 1]  # the observed directions do update


def _reference_update(fs, models, max_iterations, eps):
    """The iterated update written with the general vectorised SO(3) functions and dense
    products (the pre-fast-path form of esikf.iterated_update), for the parity test below."""
    from r2live_ti.geometry import jr, normalize_rotation

    def bminus(a, b):
        return np.concatenate([log_so3(b.R_GI.T @ a.R_GI), a.p_GI - b.p_GI, log_so3(b.R_IC.T @ a.R_IC),
                               a.p_IC - b.p_IC, a.v_G - b.v_G, a.b_g - b.b_g, a.b_a - b.b_a])

    def bplus(a, dx):
        return NavState(normalize_rotation(a.R_GI @ exp_so3(dx[0:3])), a.p_GI + dx[3:6],
                        normalize_rotation(a.R_IC @ exp_so3(dx[6:9])), a.p_IC + dx[9:12], a.v_G + dx[12:15],
                        a.b_g + dx[15:18], a.b_a + dx[18:21], a.t_s)

    x_hat, P_hat, x, M = fs.nav, np.array(fs.P), fs.nav, None
    for _ in range(max_iterations):
        d = bminus(x, x_hat)
        Hi = np.eye(DIM)
        Hi[0:3, 0:3], Hi[6:9, 6:9] = jr(d[0:3]), jr(d[6:9])
        P, h = Hi @ P_hat @ Hi.T, Hi @ d
        nes = [m.normal_equations(x) for m in models]
        S = np.unique(np.concatenate([ne.cols for ne in nes]))
        pos = np.full(DIM, -1)
        pos[S] = np.arange(S.size)
        A, b = np.zeros((S.size, S.size)), np.zeros(S.size)
        for ne in nes:
            A[np.ix_(pos[ne.cols], pos[ne.cols])] += ne.A
            b[pos[ne.cols]] += ne.b
        dx, M = map_step(P, h, S, A, b)
        x = bplus(x, dx)
        if np.abs(dx).max() < eps:
            break
    return x, M


class PoseModel:
    """Nonlinear: observes Log(R_GI) and p_GI of the state (6 columns, like the LiDAR model)."""

    name = "pose"

    def __init__(self, r, p, w):
        self.r, self.p, self.w = r, p, w

    def normal_equations(self, x):
        e = np.concatenate([log_so3(x.R_GI) - self.r, x.p_GI - self.p])
        from r2live_ti.geometry import jr_inv
        H = np.zeros((6, 6))
        H[0:3, 0:3], H[3:6, 3:6] = jr_inv(log_so3(x.R_GI)), np.eye(3)
        return NormalEquations(self.w * H.T @ H, self.w * H.T @ e, np.arange(6), 6, float(self.w * e @ e), self.name)


@pytest.mark.parametrize("two_models", [False, True])
def test_iterated_update_equals_the_dense_general_form(two_models):
    # the fast paths (single-rotation SO(3), block prior transform, one-model assembly) change
    # nothing but float rounding: same iterate and posterior as the dense general form
    rng = np.random.default_rng(31)
    for _ in range(5):
        nav = random_nav(rng)
        P0 = random_spd(rng, scale=0.01)
        models = [PoseModel(log_so3(nav.R_GI) + rng.normal(size=3) * 0.2, nav.p_GI + rng.normal(size=3), 50.0)]
        if two_models:
            models.append(LinearModel(rng.normal(size=(4, 9)), rng.normal(size=4), np.eye(4) * 0.1))
        fs = FilterState(nav, P0)
        res = iterated_update(fs, models, 5, 1e-12)
        x_ref, M_ref = _reference_update(FilterState(nav, P0), models, 5, 1e-12)
        assert res.iterations >= 2
        np.testing.assert_allclose(fs.nav.boxminus(x_ref), 0.0, atol=1e-12)
        np.testing.assert_allclose(fs.P, M_ref, rtol=0, atol=1e-12 * np.abs(M_ref).max())


def test_prior_in_iterate_equals_the_dense_product():
    from r2live_ti.estimator.esikf import _prior_in_iterate
    from r2live_ti.geometry import jr

    rng = np.random.default_rng(32)
    P_hat = random_spd(rng)
    for scale in (0.0, 1e-9, 1e-3, 0.3, 2.0):
        d = rng.normal(size=DIM) * scale
        Hi = np.eye(DIM)
        Hi[0:3, 0:3], Hi[6:9, 6:9] = jr(d[0:3]), jr(d[6:9])
        P, h = _prior_in_iterate(P_hat, d)
        np.testing.assert_allclose(P, Hi @ P_hat @ Hi.T, rtol=0, atol=1e-13 * np.abs(P_hat).max())
        np.testing.assert_allclose(h, Hi @ d, rtol=0, atol=1e-15 + 1e-13 * np.abs(d).max())
    P, h = _prior_in_iterate(P_hat, np.zeros(DIM))
    np.testing.assert_array_equal(P, P_hat)
    np.testing.assert_array_equal(h, np.zeros(DIM))
