"""SO(3) Exp/Log, Jacobians and quaternions against independent definitions (SciPy, expm, finite differences)."""
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from r2live_ti.geometry import (exp_so3, is_rotation, jl, jl_inv, jr, jr_inv, log_so3,
                                normalize_rotation, numerical_jacobian, quat_conjugate_xyzw,
                                quat_multiply_xyzw, quat_wxyz_to_rot, quat_xyzw_to_rot,
                                rot_to_quat_wxyz, rot_to_quat_xyzw, rotation_angle, skew, vee)


def _unit(rng, n=None):
    a = rng.normal(size=(3,) if n is None else (n, 3))
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def test_skew_is_cross_product_and_vee_inverts():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(vee(skew(a)), a, atol=1e-15)
    batch = rng.normal(size=(4, 5, 3))
    assert skew(batch).shape == (4, 5, 3, 3)
    np.testing.assert_allclose(vee(skew(batch)), batch, atol=1e-15)


def test_exp_matches_matrix_exponential_and_scipy():
    rng = np.random.default_rng(2)
    r = rng.normal(size=(50, 3)) * 1.5
    R = exp_so3(r)
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-13)
    for i in range(5):
        np.testing.assert_allclose(R[i], expm(skew(r[i])), atol=1e-12)
    assert is_rotation(R)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.049, 0.051, 0.5, 1.0, 2.0, 3.0,
                                   np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9])
def test_log_exp_round_trip_at_angle(angle):
    rng = np.random.default_rng(3)
    axes = _unit(rng, 30)
    r = angle * axes
    back = log_so3(exp_so3(r))
    np.testing.assert_allclose(back, r, atol=1e-9 if angle > 3 else 1e-13, rtol=1e-12)
    # the reference rotation vector from SciPy (different algorithm)
    np.testing.assert_allclose(back, Rotation.from_matrix(exp_so3(r)).as_rotvec(), atol=1e-8)


def test_log_random_rotations_round_trip():
    rng = np.random.default_rng(4)
    R = Rotation.random(200, random_state=5).as_matrix()
    r = log_so3(R)
    assert np.all(np.linalg.norm(r, axis=-1) <= np.pi + 1e-12)
    np.testing.assert_allclose(exp_so3(r), R, atol=1e-12)
    r2 = rng.uniform(-1, 1, size=(100, 3))
    np.testing.assert_allclose(log_so3(exp_so3(r2)), r2, atol=1e-13)


def test_log_of_rotation_by_exactly_pi():
    rng = np.random.default_rng(6)
    mats = [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for a in _unit(rng, 20):
        mats.append(2.0 * np.outer(a, a) - np.eye(3))   # rotation by pi about a
    for R in mats:
        r = log_so3(R)
        assert abs(np.linalg.norm(r) - np.pi) < 1e-12
        np.testing.assert_allclose(exp_so3(r), R, atol=1e-12)
    np.testing.assert_allclose(rotation_angle(np.stack(mats)), np.pi, atol=1e-12)


def test_right_jacobian_against_central_differences():
    rng = np.random.default_rng(7)
    for angle in [1e-8, 1e-3, 0.03, 0.3, 1.0, 2.5, 3.1]:
        r = angle * _unit(rng)
        R0 = exp_so3(r)
        # Exp(r + d) = Exp(r) Exp(J_r d)  ->  J_r = d Log(Exp(r)^T Exp(r + d)) / dd
        num = numerical_jacobian(lambda d: log_so3(R0.T @ exp_so3(r + d)), np.zeros(3), 1e-6)
        np.testing.assert_allclose(jr(r), num, atol=1e-8)
        numl = numerical_jacobian(lambda d: log_so3(exp_so3(r + d) @ R0.T), np.zeros(3), 1e-6)
        np.testing.assert_allclose(jl(r), numl, atol=1e-8)
        # J_r^-1 is the derivative of Log: Log(Exp(r) Exp(d)) = r + J_r^-1 d
        numi = numerical_jacobian(lambda d: log_so3(R0 @ exp_so3(d)), np.zeros(3), 1e-6)
        np.testing.assert_allclose(jr_inv(r), numi, atol=1e-7)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-4, 0.0499, 0.0501, 0.7, 2.0, np.pi - 1e-6, np.pi])
def test_jacobian_inverses(angle):
    rng = np.random.default_rng(8)
    r = angle * _unit(rng, 10)
    np.testing.assert_allclose(jr(r) @ jr_inv(r), np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(jl(r) @ jl_inv(r), np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-12)
    # identity J_l(r) = Exp(r) J_r(r)
    np.testing.assert_allclose(jl(r), exp_so3(r) @ jr(r), atol=1e-12)


def test_jr_inv_is_eq23_closed_form():
    rng = np.random.default_rng(9)
    for _ in range(10):
        r = rng.uniform(0.2, 2.8) * _unit(rng)
        t = np.linalg.norm(r)
        K = skew(r)
        ref = np.eye(3) + 0.5 * K + (1 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t))) * K @ K
        np.testing.assert_allclose(jr_inv(r), ref, atol=1e-13)
        np.testing.assert_allclose(jr_inv(r), np.linalg.inv(jr(r)), atol=1e-12)


def test_normalize_rotation_projects_to_nearest_rotation():
    rng = np.random.default_rng(10)
    R = Rotation.random(20, random_state=11).as_matrix()
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    Rn = normalize_rotation(noisy)
    assert is_rotation(Rn, 1e-12)
    assert np.abs(Rn - R).max() < 5e-3
    np.testing.assert_allclose(normalize_rotation(R), R, atol=1e-12)
    reflected = R[0] @ np.diag([1.0, 1.0, -1.0])      # det -1 input -> still a proper rotation
    assert np.linalg.det(normalize_rotation(reflected)) > 0.999
    assert not is_rotation(reflected)


def test_quaternion_round_trips_both_orders_and_against_scipy():
    R = Rotation.random(300, random_state=12)
    mats = R.as_matrix()
    q_xyzw = rot_to_quat_xyzw(mats)
    assert np.all(q_xyzw[:, 3] >= 0.0)
    ref = R.as_quat()
    ref = np.where(ref[:, 3:4] < 0, -ref, ref)
    np.testing.assert_allclose(q_xyzw, ref, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_rot(q_xyzw), mats, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_rot(-q_xyzw), mats, atol=1e-12)
    q_wxyz = rot_to_quat_wxyz(mats)
    np.testing.assert_allclose(q_wxyz[:, 1:], q_xyzw[:, :3], atol=0)
    np.testing.assert_allclose(quat_wxyz_to_rot(q_wxyz), mats, atol=1e-12)
    # edge cases: identity and rotations by pi (w = 0) about each axis
    for Rm in [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]:
        np.testing.assert_allclose(quat_xyzw_to_rot(rot_to_quat_xyzw(Rm)), Rm, atol=1e-15)
    # non-normalised input is normalised
    np.testing.assert_allclose(quat_xyzw_to_rot(3.0 * q_xyzw[0]), mats[0], atol=1e-12)
    with pytest.raises(ValueError):
        quat_xyzw_to_rot([0.0, 0.0, 0.0, 0.0])


def test_quaternion_product_matches_matrix_product():
    R1 = Rotation.random(50, random_state=13).as_matrix()
    R2 = Rotation.random(50, random_state=14).as_matrix()
    q = quat_multiply_xyzw(rot_to_quat_xyzw(R1), rot_to_quat_xyzw(R2))
    np.testing.assert_allclose(quat_xyzw_to_rot(q), R1 @ R2, atol=1e-12)
    qi = quat_conjugate_xyzw(rot_to_quat_xyzw(R1))
    np.testing.assert_allclose(quat_xyzw_to_rot(qi), np.swapaxes(R1, -1, -2), atol=1e-12)


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        exp_so3(np.zeros(4))
    with pytest.raises(ValueError):
        log_so3(np.eye(4))


# ---- single-element fast paths (parity with the vectorised forms) ---------------------------

_FAST_ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.0499, 0.0501, 0.3, 1.0, np.pi / 2 - 1e-6,
                np.pi / 2 + 1e-6, 2.0, 3.0, np.pi - 1e-6]


@pytest.mark.parametrize("angle", _FAST_ANGLES)
def test_single_fast_paths_equal_the_vectorised_forms(angle):
    from r2live_ti.geometry.so3 import exp_so3_single, jr_inv_single, jr_single, log_so3_single

    rng = np.random.default_rng(11)
    for a in _unit(rng, 25):
        r = angle * a
        np.testing.assert_allclose(exp_so3_single(r), exp_so3(r), rtol=0, atol=1e-12)
        np.testing.assert_allclose(jr_single(r), jr(r), rtol=0, atol=1e-12)
        np.testing.assert_allclose(jr_inv_single(r), jr_inv(r), rtol=0, atol=1e-12)
        R = exp_so3(r)
        np.testing.assert_allclose(log_so3_single(R), log_so3(R), rtol=0, atol=1e-12)
    # random, non-orthonormal-by-construction inputs: Log of products of rotations
    R = Rotation.random(100, random_state=12).as_matrix()
    for Ri in R:
        np.testing.assert_allclose(log_so3_single(Ri), log_so3(Ri), rtol=0, atol=1e-12)


def test_log_single_at_exactly_pi_is_a_valid_answer():
    from r2live_ti.geometry.so3 import log_so3_single

    for axis in (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([1.0, 2.0, -2.0]) / 3.0):
        R = exp_so3(np.pi * axis)
        r = log_so3_single(R)
        assert abs(np.linalg.norm(r) - np.pi) < 1e-9
        np.testing.assert_allclose(exp_so3(r), R, atol=1e-12)


def test_normalize_rotation_near_equals_svd_projection():
    from r2live_ti.geometry.so3 import normalize_rotation_near

    rng = np.random.default_rng(13)
    for R in Rotation.random(50, random_state=14).as_matrix():
        noisy = R + rng.normal(size=(3, 3)) * 1e-10        # the Newton-step branch
        np.testing.assert_allclose(normalize_rotation_near(noisy), normalize_rotation(noisy), rtol=0, atol=1e-12)
        far = R + rng.normal(size=(3, 3)) * 1e-2           # the SVD fallback
        np.testing.assert_allclose(normalize_rotation_near(far), normalize_rotation(far), rtol=0, atol=1e-12)
        refl = R * np.array([1.0, 1.0, -1.0])              # det -1: falls back, still a rotation
        assert is_rotation(normalize_rotation_near(refl))
