"""SE_2(3), the extended pose group of the DRI supplementary (Section 2, eqs. (1)-(7)). NumPy, float64.

Layout used here (fixed for the whole package):

    X = [[R, v, p],        column 3 (index 3) is the velocity v, column 4 (index 4) the position p
         [0, 1, 0],
         [0, 0, 1]]        (5, 5)

    xi = [phi, nu_v, nu_p]  (9,): rotation, velocity and position parts, in that order.

NOTE: the DRI supplementary writes X = [[R, p, v], ...] and dx = [dtheta, dp, dv] (its eqs. (1)-(3),
(7)). We keep [R, v, p] / [phi, nu_v, nu_p]; the maths is identical up to the permutation
`DRI_PAPER_PERM` (xi_ours = xi_paper[DRI_PAPER_PERM], and since it is an involution also
xi_paper = xi_ours[DRI_PAPER_PERM]). Adjoints transform as Ad_ours = P Ad_paper P with P the
permutation matrix.

    exp(xi) = [[Exp(phi), J_l(phi) nu_v, J_l(phi) nu_p], ...]   eq. (2)
    log(X)  = [Log(R), J_l^-1(phi) v, J_l^-1(phi) p]            eq. (3)
    X exp(y) X^-1 = exp(Ad_X y)                                 eq. (4)
    Ad_X = [[R, 0, 0], [[v]x R, R, 0], [[p]x R, 0, R]]          eq. (7), in our order
"""
from __future__ import annotations

import numpy as np

from .so3 import exp_so3, jl, jl_inv, log_so3, skew, vee

__all__ = ["se23_make", "se23_split", "se23_hat", "se23_vee", "se23_exp", "se23_log",
           "se23_inverse", "se23_compose", "se23_adjoint", "se23_identity", "DRI_PAPER_PERM"]

DRI_PAPER_PERM = np.array([0, 1, 2, 6, 7, 8, 3, 4, 5])


def _xi(xi) -> np.ndarray:
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape[-1:] != (9,):
        raise ValueError(f"SE_2(3) tangent vector must be (..., 9), got {xi.shape}")
    return xi


def _X(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.shape[-2:] != (5, 5):
        raise ValueError(f"SE_2(3) element must be (..., 5, 5), got {X.shape}")
    return X


def se23_identity() -> np.ndarray:
    return np.eye(5)


def se23_make(R, v, p) -> np.ndarray:
    """Build X = [[R, v, p], [0, 1, 0], [0, 0, 1]] from R (..., 3, 3), v (..., 3), p (..., 3)."""
    R = np.asarray(R, np.float64)
    v = np.asarray(v, np.float64)
    p = np.asarray(p, np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], v.shape[:-1], p.shape[:-1])
    X = np.zeros(shape + (5, 5))
    X[..., :3, :3] = R
    X[..., :3, 3] = v
    X[..., :3, 4] = p
    X[..., 3, 3] = 1.0
    X[..., 4, 4] = 1.0
    return X


def se23_split(X) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, v, p) of X; copies, so callers cannot alias X."""
    X = _X(X)
    return X[..., :3, :3].copy(), X[..., :3, 3].copy(), X[..., :3, 4].copy()


def se23_hat(xi) -> np.ndarray:
    """xi (..., 9) -> Lie algebra element [[phi]x, nu_v, nu_p; 0] (..., 5, 5)."""
    xi = _xi(xi)
    M = np.zeros(xi.shape[:-1] + (5, 5))
    M[..., :3, :3] = skew(xi[..., 0:3])
    M[..., :3, 3] = xi[..., 3:6]
    M[..., :3, 4] = xi[..., 6:9]
    return M


def se23_vee(M) -> np.ndarray:
    """Inverse of `se23_hat`."""
    M = _X(M)
    return np.concatenate([vee(M[..., :3, :3]), M[..., :3, 3], M[..., :3, 4]], -1)


def se23_exp(xi) -> np.ndarray:
    """exp: (..., 9) -> (..., 5, 5), eq. (2)."""
    xi = _xi(xi)
    phi = xi[..., 0:3]
    J = jl(phi)
    return se23_make(exp_so3(phi), (J @ xi[..., 3:6, None])[..., 0], (J @ xi[..., 6:9, None])[..., 0])


def se23_log(X) -> np.ndarray:
    """log: (..., 5, 5) -> (..., 9), eq. (3); the rotation part has angle <= pi."""
    X = _X(X)
    phi = log_so3(X[..., :3, :3])
    Ji = jl_inv(phi)
    return np.concatenate([phi, (Ji @ X[..., :3, 3:4])[..., 0], (Ji @ X[..., :3, 4:5])[..., 0]], -1)


def se23_inverse(X) -> np.ndarray:
    """X^-1 = [[R^T, -R^T v, -R^T p], ...]."""
    R, v, p = se23_split(X)
    Rt = np.swapaxes(R, -1, -2)
    return se23_make(Rt, -(Rt @ v[..., None])[..., 0], -(Rt @ p[..., None])[..., 0])


def se23_compose(X, Y) -> np.ndarray:
    """X Y (matrix product; broadcasts over leading axes)."""
    return _X(X) @ _X(Y)


def se23_adjoint(X) -> np.ndarray:
    """Ad_X (..., 9, 9) with X exp(y) X^-1 = exp(Ad_X y), eqs. (4) and (7) (our [phi, v, p] order)."""
    R, v, p = se23_split(X)
    Ad = np.zeros(R.shape[:-2] + (9, 9))
    Ad[..., 0:3, 0:3] = R
    Ad[..., 3:6, 0:3] = skew(v) @ R
    Ad[..., 3:6, 3:6] = R
    Ad[..., 6:9, 0:3] = skew(p) @ R
    Ad[..., 6:9, 6:9] = R
    return Ad
