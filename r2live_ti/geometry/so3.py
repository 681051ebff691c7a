"""SO(3): hat/vee, Exp/Log, right/left Jacobians and their inverses, quaternions (NumPy, float64).

Conventions (DESIGN.md section 3):
- Rotations are 3x3 float64 matrices; every function is vectorised over leading axes, so `r` may
  be (3,) or (..., 3) and `R` (3, 3) or (..., 3, 3).
- `exp_so3(r)` is the rotation by angle |r| (rad) about the unit axis r/|r| (Rodrigues formula).
- `jr(r)` is the right Jacobian: Exp(r + d) ~= Exp(r) Exp(jr(r) d) for small d; `jl(r) = jr(-r)`
  with Exp(r + d) ~= Exp(jl(r) d) Exp(r). `jr_inv` is R2LIVE eq. (23).
- `exp_so3_single`, `log_so3_single`, `jr_single`, `jr_inv_single` and `normalize_rotation_near`
  are the same maths for ONE vector / matrix in Python floats (the filter's hot loops: 10-50x
  cheaper than the vectorised forms at that size); they agree with them to float rounding (tested).
- Quaternions appear only at I/O and are always named with their order: `xyzw` (ROS, SciPy) or
  `wxyz` (Eigen constructor, EuRoC CSV). They are Hamilton quaternions; q and -q are the same
  rotation and `rot_to_quat_*` returns the canonical sign w >= 0.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew", "vee", "exp_so3", "log_so3", "jr", "jr_inv", "jl", "jl_inv", "normalize_rotation",
    "is_rotation", "quat_xyzw_to_rot", "rot_to_quat_xyzw", "quat_wxyz_to_rot", "rot_to_quat_wxyz",
    "quat_xyzw_to_wxyz", "quat_wxyz_to_xyzw", "quat_multiply_xyzw", "quat_conjugate_xyzw",
    "rotation_angle", "exp_so3_single", "log_so3_single", "jr_single", "jr_inv_single",
    "normalize_rotation_near", "SKEW9", "exp_so3_batch", "exp_and_jr_batch", "jr_batch", "jr_inv_batch",
    "log_so3_batch",
]

_EYE3 = np.eye(3)
# Below this angle (rad) the Jacobian coefficients use their Taylor series (no cancellation).
SERIES_ANGLE = 0.05


def _vec3(v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a 3-vector (..., 3), got shape {a.shape}")
    return a


def _mat3(M) -> np.ndarray:
    a = np.asarray(M, dtype=np.float64)
    if a.shape[-2:] != (3, 3):
        raise ValueError(f"expected a 3x3 matrix (..., 3, 3), got shape {a.shape}")
    return a


def skew(v) -> np.ndarray:
    """[v]x, the 3x3 cross-product matrix: skew(a) @ b == cross(a, b). (..., 3) -> (..., 3, 3)."""
    v = _vec3(v)
    K = np.zeros(v.shape[:-1] + (3, 3))    # index assignment: cheaper than stacking on batches
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def vee(M) -> np.ndarray:
    """Inverse of `skew` (uses the antisymmetric part of M). (..., 3, 3) -> (..., 3)."""
    M = _mat3(M)
    return 0.5 * np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], -1)


def _coeffs_AB(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = sin(t)/t and B = (1 - cos t)/t^2, evaluated without cancellation for any t >= 0."""
    A = np.sinc(t / np.pi)
    B = 0.5 * np.sinc(t / (2.0 * np.pi)) ** 2
    return A, B


def _coeff_C(t: np.ndarray) -> np.ndarray:
    """C = (t - sin t)/t^3; Taylor series below `SERIES_ANGLE`."""
    t2 = t * t
    small = t < SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    direct = (ts - np.sin(ts)) / (ts * ts * ts)
    series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0
    return np.where(small, series, direct)


def _coeff_D(t: np.ndarray) -> np.ndarray:
    """D = 1/t^2 - (1 + cos t)/(2 t sin t), the [r]x^2 coefficient of eq. (23); series for small t."""
    t2 = t * t
    small = t < SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    # (1 + cos t) / (2 t sin t) == 1 / (2 t tan(t/2)), free of cancellation near t = pi
    direct = 1.0 / (ts * ts) - 1.0 / (2.0 * ts * np.tan(0.5 * ts))
    series = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0
    return np.where(small, series, direct)


def rotation_angle(R) -> np.ndarray:
    """Rotation angle in [0, pi] (rad), accurate near 0 and near pi (atan2 of sin and cos)."""
    R = _mat3(R)
    s = np.linalg.norm(vee(R), axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def exp_so3(r) -> np.ndarray:
    """Exp: rotation vector (rad) -> rotation matrix, R = I + A [r]x + B [r]x^2 (Rodrigues)."""
    r = _vec3(r)
    t = np.linalg.norm(r, axis=-1)
    A, B = _coeffs_AB(t)
    K = skew(r)
    return _EYE3 + A[..., None, None] * K + B[..., None, None] * (K @ K)


def log_so3(R) -> np.ndarray:
    """Log: rotation matrix -> rotation vector r with |r| in [0, pi].

    Small and medium angles use the antisymmetric part (r = t / sin t * vee(R)). For angles above
    pi/2 the axis comes from the symmetric part, (R + R^T)/2 = cos t I + (1 - cos t) a a^T, taking
    the column of the largest diagonal entry, with the sign of the antisymmetric part; this stays
    accurate up to and at t = pi (where either sign of the axis is a valid answer).
    """
    R = _mat3(R)
    w = vee(R)                                   # sin(t) * axis
    s = np.linalg.norm(w, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    t = np.arctan2(s, c)
    # 1. antisymmetric route: r = (t / sin t) w; t = atan2(s, c) ~ s for tiny angles (no cancellation)
    zero = s == 0.0
    f = np.where(zero, 1.0, t / np.where(zero, 1.0, s))
    r_anti = f[..., None] * w
    # 2. symmetric route for t > pi/2: a a^T = (sym(R) - c I) / (1 - c)
    denom = np.where(c < 0.0, 1.0 - c, 1.0)
    M = (0.5 * (R + np.swapaxes(R, -1, -2)) - c[..., None, None] * _EYE3) / denom[..., None, None]
    diag = np.diagonal(M, axis1=-2, axis2=-1)
    k = np.argmax(diag, axis=-1)
    col = np.take_along_axis(M, k[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
    ncol = np.linalg.norm(col, axis=-1, keepdims=True)
    axis = col / np.where(ncol > 0.0, ncol, 1.0)
    sign = np.where(np.sum(axis * w, axis=-1) < 0.0, -1.0, 1.0)
    r_sym = (sign * t)[..., None] * axis
    return np.where((c < 0.0)[..., None], r_sym, r_anti)


def jr(r) -> np.ndarray:
    """Right Jacobian of SO(3): J_r(r) = I - B [r]x + C [r]x^2 (B, C as in `_coeffs_AB`, `_coeff_C`)."""
    r = _vec3(r)
    t = np.linalg.norm(r, axis=-1)
    _, B = _coeffs_AB(t)
    C = _coeff_C(t)
    K = skew(r)
    return _EYE3 - B[..., None, None] * K + C[..., None, None] * (K @ K)


def jr_inv(r) -> np.ndarray:
    """Inverse right Jacobian, R2LIVE eq. (23): I + 1/2 [r]x + (1/|r|^2 - (1+cos|r|)/(2|r| sin|r|)) [r]x^2.

    Singular at |r| = 2 pi; rotation vectors from `log_so3` have |r| <= pi.
    """
    r = _vec3(r)
    t = np.linalg.norm(r, axis=-1)
    K = skew(r)
    return _EYE3 + 0.5 * K + _coeff_D(t)[..., None, None] * (K @ K)  # eq. (23)


def jl(r) -> np.ndarray:
    """Left Jacobian J_l(r) = J_r(-r) = I + B [r]x + C [r]x^2."""
    return jr(-_vec3(r))


def jl_inv(r) -> np.ndarray:
    """Inverse left Jacobian J_l^-1(r) = J_r^-1(-r)."""
    return jr_inv(-_vec3(r))


def normalize_rotation(R) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) by SVD projection, det = +1."""
    R = _mat3(R)
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0.0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def is_rotation(R, tol: float = 1e-6) -> bool:
    """True when every R is orthonormal with det +1 within `tol`."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or not np.all(np.isfinite(R)):
        return False
    err = np.abs(np.swapaxes(R, -1, -2) @ R - _EYE3).max()
    return bool(err < tol and np.all(np.abs(np.linalg.det(R) - 1.0) < tol))


# ---- single-element fast paths (hot loops of the filter) ------------------------------------
# The same formulas as the vectorised functions above, in Python floats for ONE rotation vector
# or matrix: no broadcasting, no temporaries. They agree with the general forms to float rounding
# (tests/test_geometry_so3.py checks <= 1e-12 over small, medium, near-pi and random inputs).

def _single_AB(t2: float) -> tuple[float, float]:
    """(sin t / t, (1 - cos t) / t^2) for t^2 = |r|^2, free of cancellation (as `_coeffs_AB`)."""
    if t2 == 0.0:
        return 1.0, 0.5
    t = math.sqrt(t2)
    h = math.sin(0.5 * t) / (0.5 * t)
    return math.sin(t) / t, 0.5 * h * h


def _single_C(t2: float) -> float:
    """(t - sin t)/t^3 as `_coeff_C` (same series below `SERIES_ANGLE`)."""
    t = math.sqrt(t2)
    if t < SERIES_ANGLE:
        return 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0
    return (t - math.sin(t)) / (t2 * t)


def _single_D(t2: float) -> float:
    """1/t^2 - (1 + cos t)/(2 t sin t) as `_coeff_D` (same series below `SERIES_ANGLE`)."""
    t = math.sqrt(t2)
    if t < SERIES_ANGLE:
        return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0
    return 1.0 / t2 - 1.0 / (2.0 * t * math.tan(0.5 * t))


def _single_poly(r, a: float, b: float) -> np.ndarray:
    """I + a [r]x + b [r]x^2 for one 3-vector, with [r]x^2 = r r^T - |r|^2 I."""
    x, y, z = float(r[0]), float(r[1]), float(r[2])
    t2 = x * x + y * y + z * z
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    return np.array([[1.0 + b * (x * x - t2), bxy - a * z, bxz + a * y],
                     [bxy + a * z, 1.0 + b * (y * y - t2), byz - a * x],
                     [bxz - a * y, byz + a * x, 1.0 + b * (z * z - t2)]])


def _t2(r) -> float:
    x, y, z = float(r[0]), float(r[1]), float(r[2])
    return x * x + y * y + z * z


def exp_so3_single(r) -> np.ndarray:
    """`exp_so3` for one rotation vector (3,) (rad) -> (3, 3)."""
    A, B = _single_AB(_t2(r))
    return _single_poly(r, A, B)


def jr_single(r) -> np.ndarray:
    """`jr` for one rotation vector (3,) -> (3, 3): I - B [r]x + C [r]x^2."""
    t2 = _t2(r)
    return _single_poly(r, -_single_AB(t2)[1], _single_C(t2))


def jr_inv_single(r) -> np.ndarray:
    """`jr_inv` (R2LIVE eq. 23) for one rotation vector (3,) -> (3, 3)."""
    return _single_poly(r, 0.5, _single_D(_t2(r)))


def log_so3_single(R) -> np.ndarray:
    """`log_so3` for one rotation matrix (3, 3) -> (3,), the same two routes (antisymmetric part
    up to pi/2, symmetric part above)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=np.float64).tolist()
    wx, wy, wz = 0.5 * (r21 - r12), 0.5 * (r02 - r20), 0.5 * (r10 - r01)
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    t = math.atan2(s, c)
    if not c < 0.0:                                   # 1. antisymmetric route
        f = 1.0 if s == 0.0 else t / s
        return np.array([f * wx, f * wy, f * wz])
    den = 1.0 - c                                     # 2. symmetric route: a a^T = (sym(R) - c I) / (1 - c)
    M = ((r00 - c, 0.5 * (r01 + r10), 0.5 * (r02 + r20)),
         (0.5 * (r10 + r01), r11 - c, 0.5 * (r12 + r21)),
         (0.5 * (r20 + r02), 0.5 * (r21 + r12), r22 - c))
    k = 0
    if M[1][1] > M[0][0]:
        k = 1
    if M[2][2] > M[k][k]:
        k = 2
    ax, ay, az = M[k][0] / den, M[k][1] / den, M[k][2] / den
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n > 0.0:
        ax, ay, az = ax / n, ay / n, az / n
    st = -t if ax * wx + ay * wy + az * wz < 0.0 else t
    return np.array([st * ax, st * ay, st * az])


def normalize_rotation_near(R, tol: float = 1e-8) -> np.ndarray:
    """`normalize_rotation` for one (3, 3) matrix that is already orthonormal to within `tol`
    (max |R^T R - I|): one Newton step of the polar decomposition, R (I - E / 2) with E = R^T R - I,
    whose distance to the SVD projection is O(|E|^2) (< 1e-16 at tol = 1e-8). Falls back to the
    SVD projection otherwise (far from orthonormal, or det < 0)."""
    R = np.asarray(R, dtype=np.float64)
    E = R.T @ R
    E[0, 0] -= 1.0
    E[1, 1] -= 1.0
    E[2, 2] -= 1.0
    if float(np.abs(E).max()) < tol:
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0.0:   # det > 0
            return R - 0.5 * (R @ E)
    return normalize_rotation(R)


# ---- quaternions (I/O only) -----------------------------------------------------------------

# --------------------------------------------------------------------------------------------
# Lean batched forms for (n, 3) / (n, 3, 3) arrays (the sliding window's K keyframes and E edges,
# the preintegration's samples): the formulas above with fewer temporaries (NumPy call overhead
# dominates at these sizes; the general forms cost ~70 us on 10 rotations). I + a [r]x + b [r]x^2 with [r]x^2 = r r^T - |r|^2 I
# (as the single-element forms); the coefficients' Taylor series below SERIES_ANGLE.
# --------------------------------------------------------------------------------------------

SKEW9 = np.zeros((3, 9))                     # r @ SKEW9 = [r]x flattened (row-major)
SKEW9[2, 1], SKEW9[1, 2], SKEW9[0, 5] = -1.0, 1.0, -1.0
SKEW9[2, 3], SKEW9[1, 6], SKEW9[0, 7] = 1.0, -1.0, 1.0
_EYE9 = np.eye(3).reshape(9)


def _poly_batch(r: np.ndarray, t2: np.ndarray, a, b: np.ndarray) -> np.ndarray:
    """I + a [r]x + b [r]x^2 for r (n, 3) with t2 = |r|^2; a scalar or (n,), b (n,) -> (n, 3, 3)."""
    n = r.shape[0]
    outer = (r[:, :, None] * r[:, None, :]).reshape(n, 9) - t2[:, None] * _EYE9
    a = a[:, None] if np.ndim(a) else a
    return (_EYE9 + a * (r @ SKEW9) + b[:, None] * outer).reshape(n, 3, 3)


def _series_AB(t2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin t / t and (1 - cos t) / t^2 by their Taylor series (t < SERIES_ANGLE: the first omitted
    terms, t^8/9! and t^8/10!, are below 1.1e-16)."""
    A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
    B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0 - t2 * t2 * t2 / 40320.0
    return A, B


def _exact_AB(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.sinc(t / (2.0 * np.pi))
    return np.sinc(t / np.pi), 0.5 * h * h


def _series_C(t2: np.ndarray) -> np.ndarray:
    return 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0


def _series_D(t2: np.ndarray) -> np.ndarray:
    return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0


_SERIES_T2 = SERIES_ANGLE * SERIES_ANGLE


def exp_so3_batch(r: np.ndarray) -> np.ndarray:
    """exp_so3 for r (n, 3) (rad): I + A [r]x + B [r]x^2, A = sin t/t, B = (1 - cos t)/t^2."""
    t2 = np.einsum("ni,ni->n", r, r)
    A, B = _series_AB(t2) if np.all(t2 < _SERIES_T2) else _exact_AB(np.sqrt(t2))
    return _poly_batch(r, t2, A, B)


def exp_and_jr_batch(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(exp_so3_batch(r), jr_batch(r)) sharing |r|^2, [r]x and [r]x^2 (the IMU bias-correction
    rotation: Exp(J_R_bg dbg) and its right Jacobian)."""
    n = r.shape[0]
    t2 = np.einsum("ni,ni->n", r, r)
    if not np.all(t2 < _SERIES_T2):
        return exp_so3_batch(r), jr_batch(r)
    A, B = _series_AB(t2)
    K = r @ SKEW9
    K2 = (r[:, :, None] * r[:, None, :]).reshape(n, 9) - t2[:, None] * _EYE9
    return ((_EYE9 + A[:, None] * K + B[:, None] * K2).reshape(n, 3, 3),
            (_EYE9 - B[:, None] * K + _series_C(t2)[:, None] * K2).reshape(n, 3, 3))


def jr_batch(r: np.ndarray) -> np.ndarray:
    """jr for r (n, 3): I - B [r]x + C [r]x^2, C = (t - sin t)/t^3."""
    t2 = np.einsum("ni,ni->n", r, r)
    if np.all(t2 < _SERIES_T2):
        return _poly_batch(r, t2, -_series_AB(t2)[1], _series_C(t2))
    t = np.sqrt(t2)
    small = t < SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    C = np.where(small, _series_C(t2), (ts - np.sin(ts)) / (ts * ts * ts))
    return _poly_batch(r, t2, -_exact_AB(t)[1], C)


def jr_inv_batch(r: np.ndarray) -> np.ndarray:
    """jr_inv (R2LIVE eq. 23) for r (n, 3): I + 1/2 [r]x + D [r]x^2,
    D = 1/t^2 - (1 + cos t)/(2 t sin t)."""
    t2 = np.einsum("ni,ni->n", r, r)
    if np.all(t2 < _SERIES_T2):
        return _poly_batch(r, t2, 0.5, _series_D(t2))
    t = np.sqrt(t2)
    small = t < SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    D = np.where(small, _series_D(t2), 1.0 / (ts * ts) - 1.0 / (2.0 * ts * np.tan(0.5 * ts)))
    return _poly_batch(r, t2, 0.5, D)


def log_so3_batch(R: np.ndarray) -> np.ndarray:
    """log_so3 for R (n, 3, 3): its antisymmetric route r = t / sin t vee(R) when every
    angle is at most pi/2 (the window's residual rotations), log_so3 otherwise."""
    n = R.shape[0]
    Rf = R.reshape(n, 9)
    c = 0.5 * (Rf[:, 0] + Rf[:, 4] + Rf[:, 8] - 1.0)
    if np.any(c < 0.0) or not np.all(np.isfinite(c)):
        return log_so3(R)
    w = 0.5 * (Rf[:, [7, 2, 3]] - Rf[:, [5, 6, 1]])               # vee(R) = sin(t) axis
    s = np.sqrt(np.einsum("ni,ni->n", w, w))
    t = np.arctan2(s, c)
    zero = s == 0.0
    return (np.where(zero, 1.0, t / np.where(zero, 1.0, s)))[:, None] * w


def _quat(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"expected a quaternion (..., 4), got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("quaternion has zero or non-finite norm")
    return q / n


def quat_xyzw_to_wxyz(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], -1)


def quat_wxyz_to_xyzw(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], -1)


def quat_xyzw_to_rot(q) -> np.ndarray:
    """Unit quaternion (x, y, z, w), normalised first -> rotation matrix. (..., 4) -> (..., 3, 3)."""
    q = _quat(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def quat_wxyz_to_rot(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix."""
    return quat_xyzw_to_rot(quat_wxyz_to_xyzw(q))


def rot_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method, stable)."""
    R = _mat3(R)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d0, d1, d2 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # four candidate |component| * 4 values; pick the largest for numerical stability
    cand = np.stack([1 + tr, 1 + 2 * d0 - tr, 1 + 2 * d1 - tr, 1 + 2 * d2 - tr], -1)  # 4w^2, 4x^2, ...
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.take_along_axis(cand, k[..., None], -1)[..., 0])  # 2 |q_k| >= 1
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    h = 0.5 * s       # |q_k|
    f = 0.5 / s       # 1 / (4 |q_k|)
    qw = np.stack([(r21 - r12) * f, (r02 - r20) * f, (r10 - r01) * f, h], -1)
    qx = np.stack([h, (r01 + r10) * f, (r02 + r20) * f, (r21 - r12) * f], -1)
    qy = np.stack([(r01 + r10) * f, h, (r12 + r21) * f, (r02 - r20) * f], -1)
    qz = np.stack([(r02 + r20) * f, (r12 + r21) * f, h, (r10 - r01) * f], -1)
    q = np.select([(k == 0)[..., None], (k == 1)[..., None], (k == 2)[..., None]], [qw, qx, qy], qz)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where((q[..., 3] < 0.0)[..., None], -q, q)


def rot_to_quat_wxyz(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    return quat_xyzw_to_wxyz(rot_to_quat_xyzw(R))


def quat_multiply_xyzw(q1, q2) -> np.ndarray:
    """Hamilton product q1 * q2 in (x, y, z, w) order: rot(q1 * q2) = rot(q1) @ rot(q2)."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    x1, y1, z1, w1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    x2, y2, z2, w2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                     w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], -1)


def quat_conjugate_xyzw(q) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion) in (x, y, z, w) order."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., 0:3], q[..., 3:4]], -1)
