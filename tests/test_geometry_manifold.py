"""SO(3) x R^n boxplus/boxminus, the layout helper, and the numerical-Jacobian helpers."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from r2live_ti.geometry import (R2LIVE_LAYOUT, ManifoldLayout, boxminus, boxplus, exp_so3, jr_inv,
                                log_so3, numerical_jacobian, numerical_jacobian_manifold)


def test_boxplus_boxminus_inverse_identities():
    rng = np.random.default_rng(30)
    for _ in range(50):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        a = rng.normal(size=5)
        dr, da = rng.uniform(-1, 1, size=3), rng.normal(size=5)
        R2, a2 = boxplus(R, a, dr, da)
        np.testing.assert_allclose(R2, R @ exp_so3(dr), atol=1e-14)       # right perturbation
        e_r, e_a = boxminus(R2, a2, R, a)
        np.testing.assert_allclose(e_r, dr, atol=1e-12)
        np.testing.assert_allclose(e_a, da, atol=1e-14)
        # x2 [+] (x1 [-] x2) == x1
        R1 = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        a1 = rng.normal(size=5)
        d_r, d_a = boxminus(R1, a1, R, a)
        R3, a3 = boxplus(R, a, d_r, d_a)
        np.testing.assert_allclose(R3, R1, atol=1e-12)
        np.testing.assert_allclose(a3, a1, atol=1e-14)


def _random_state(layout, rng):
    x = {}
    for c in layout.components:
        x[c.name] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix() if c.kind == "so3" else rng.normal(size=c.dim)
    return x


def test_r2live_layout_slices_and_round_trip():
    L = R2LIVE_LAYOUT
    assert L.dim == 21
    assert [L.index(n) for n in ("R_GI", "p_GI", "R_IC", "p_IC", "v_G", "b_g", "b_a")] == [
        slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18), slice(18, 21)]
    assert L.so3_names == ["R_GI", "R_IC"]
    rng = np.random.default_rng(31)
    x = _random_state(L, rng)
    d = rng.uniform(-0.5, 0.5, size=21)
    y = L.boxplus(x, d)
    np.testing.assert_allclose(L.boxminus(y, x), d, atol=1e-12)
    np.testing.assert_allclose(y["R_IC"], x["R_IC"] @ exp_so3(d[6:9]), atol=1e-14)
    np.testing.assert_allclose(y["v_G"], x["v_G"] + d[12:15], atol=0)
    x0 = L.identity()
    np.testing.assert_allclose(L.boxminus(x0, x0), np.zeros(21), atol=0)
    with pytest.raises(ValueError):
        L.boxplus(x, np.zeros(20))
    with pytest.raises(KeyError):
        L.index("nope")


def test_layout_spec_forms_and_validation():
    L = ManifoldLayout([("a", "rot"), ("b", 2), ("c", "vec", 4), ("d", "so3", 3)])
    assert L.dim == 12 and L.so3_names == ["a", "d"]
    with pytest.raises(ValueError):
        ManifoldLayout([("a", 3), ("a", 3)])
    with pytest.raises(ValueError):
        ManifoldLayout([("a", "so3", 4)])


def test_boxminus_jacobian_is_the_paper_script_H_and_matches_numdiff():
    rng = np.random.default_rng(32)
    L = R2LIVE_LAYOUT
    x = _random_state(L, rng)
    x_ref = L.boxplus(x, rng.uniform(-0.4, 0.4, size=21))
    H = L.boxminus_jacobian(x, x_ref)
    num = numerical_jacobian(lambda d: L.boxminus(L.boxplus(x, d), x_ref), np.zeros(21), 1e-6)
    np.testing.assert_allclose(H, num, atol=1e-8)
    np.testing.assert_allclose(H[:3, :3], jr_inv(log_so3(x_ref["R_GI"].T @ x["R_GI"])), atol=1e-14)
    np.testing.assert_allclose(H[12:, 12:], np.eye(9), atol=0)


def test_numerical_jacobian_on_a_known_function():
    A = np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 3.0]])

    def f(x):
        return A @ x + np.array([x[0] ** 2, np.sin(x[2])])

    x = np.array([0.3, -0.2, 0.7])
    J_true = A + np.array([[2 * x[0], 0, 0], [0, 0, np.cos(x[2])]])
    np.testing.assert_allclose(numerical_jacobian(f, x), J_true, atol=1e-9)


def test_numerical_jacobian_manifold_rotation_action_and_composition():
    rng = np.random.default_rng(33)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    p = rng.normal(size=3)
    from r2live_ti.geometry import skew

    def plus(Rm, d):
        return Rm @ exp_so3(d)
    # d(R p)/d dr with R Exp(dr): -R [p]x   (vector output)
    J = numerical_jacobian_manifold(lambda Rm: Rm @ p, R, plus, dim=3)
    np.testing.assert_allclose(J, -R @ skew(p), atol=1e-8)
    # d(R^T)/d dr on the manifold output: (R Exp(d))^T = R^T Exp(-R d R^T ...) -> Jacobian -R
    J2 = numerical_jacobian_manifold(lambda Rm: Rm.T, R, plus,
                                     minus=lambda A, B: log_so3(B.T @ A), dim=3)
    np.testing.assert_allclose(J2, -R, atol=1e-8)
