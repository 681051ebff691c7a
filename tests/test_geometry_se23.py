"""SE_2(3) (DRI supplementary eqs. (1)-(7)): exp/log vs the matrix exponential, adjoint identities."""
import numpy as np
from scipy.linalg import expm, logm

from r2live_ti.geometry import (DRI_PAPER_PERM, exp_so3, se23_adjoint, se23_compose, se23_exp,
                                se23_hat, se23_inverse, se23_log, se23_make, se23_split, se23_vee)


def _rand_xi(rng, scale=1.0):
    xi = rng.normal(size=9) * scale
    ang = np.linalg.norm(xi[:3])
    if ang > 3.0:
        xi[:3] *= 3.0 / ang
    return xi


def test_layout_columns_are_v_then_p():
    R = exp_so3([0.1, 0.2, 0.3])
    X = se23_make(R, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(X[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(X[:3, 4], [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(X[3:, :], [[0, 0, 0, 1, 0], [0, 0, 0, 0, 1]])
    R2, v2, p2 = se23_split(X)
    np.testing.assert_array_equal(R2, R)
    np.testing.assert_array_equal(v2, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(p2, [4.0, 5.0, 6.0])


def test_exp_equals_matrix_exponential_of_hat():
    rng = np.random.default_rng(20)
    for _ in range(20):
        xi = _rand_xi(rng)
        np.testing.assert_allclose(se23_exp(xi), expm(se23_hat(xi)), atol=1e-11)
        np.testing.assert_allclose(se23_vee(se23_hat(xi)), xi, atol=0)


def test_exp_log_round_trip_including_small_and_large_angles():
    rng = np.random.default_rng(21)
    for scale in [1e-9, 1e-4, 0.1, 1.0]:
        for _ in range(10):
            xi = _rand_xi(rng, scale)
            np.testing.assert_allclose(se23_log(se23_exp(xi)), xi, atol=1e-11 * max(1, np.abs(xi).max()))
    xi = np.concatenate([(np.pi - 1e-6) * np.array([0.0, 0.6, 0.8]), rng.normal(size=6)])
    np.testing.assert_allclose(se23_log(se23_exp(xi)), xi, atol=1e-6)
    for _ in range(5):
        X = se23_exp(_rand_xi(rng))
        np.testing.assert_allclose(se23_exp(se23_log(X)), X, atol=1e-12)
        np.testing.assert_allclose(se23_hat(se23_log(X)), np.real(logm(X)), atol=1e-8)


def test_adjoint_identities():
    rng = np.random.default_rng(22)
    for _ in range(10):
        X = se23_exp(_rand_xi(rng, 2.0))
        Y = se23_exp(_rand_xi(rng, 2.0))
        xi = _rand_xi(rng)
        Ad = se23_adjoint(X)
        # Ad_X xi^ = X xi^ X^-1 (eq. 4 at the algebra level)
        np.testing.assert_allclose(se23_hat(Ad @ xi), X @ se23_hat(xi) @ np.linalg.inv(X), atol=1e-11)
        # X exp(y) X^-1 = exp(Ad_X y), eq. (4)
        np.testing.assert_allclose(se23_exp(Ad @ xi), X @ se23_exp(xi) @ se23_inverse(X), atol=1e-10)
        np.testing.assert_allclose(se23_adjoint(se23_compose(X, Y)), Ad @ se23_adjoint(Y), atol=1e-11)
        np.testing.assert_allclose(se23_adjoint(se23_inverse(X)), np.linalg.inv(Ad), atol=1e-10)


def test_inverse_and_compose():
    rng = np.random.default_rng(23)
    X = se23_exp(_rand_xi(rng, 2.0))
    np.testing.assert_allclose(se23_compose(X, se23_inverse(X)), np.eye(5), atol=1e-12)
    np.testing.assert_allclose(se23_inverse(X), np.linalg.inv(X), atol=1e-12)
    Xs = se23_exp(rng.normal(size=(4, 9)) * 0.5)
    assert Xs.shape == (4, 5, 5)
    np.testing.assert_allclose(se23_log(Xs), np.stack([se23_log(x) for x in Xs]), atol=1e-14)


def test_paper_permutation_maps_adjoint_of_paper_layout():
    # The paper's Ad (eq. 7, order [theta, p, v]) equals P Ad_ours P.
    rng = np.random.default_rng(24)
    X = se23_exp(_rand_xi(rng))
    R, v, p = se23_split(X)
    from r2live_ti.geometry import skew
    Ad_paper = np.zeros((9, 9))
    Ad_paper[:3, :3] = R
    Ad_paper[3:6, :3] = skew(p) @ R
    Ad_paper[3:6, 3:6] = R
    Ad_paper[6:9, :3] = skew(v) @ R
    Ad_paper[6:9, 6:9] = R
    P = np.eye(9)[DRI_PAPER_PERM]
    np.testing.assert_allclose(P @ Ad_paper @ P.T, se23_adjoint(X), atol=0)
    np.testing.assert_array_equal(DRI_PAPER_PERM[DRI_PAPER_PERM], np.arange(9))
