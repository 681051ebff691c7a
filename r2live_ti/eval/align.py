"""Trajectory alignment: Umeyama SE(3)/Sim(3), 4-DoF position + yaw, or none.

Every function returns (R, t, s) such that dst ~= s R src + t (src: estimate, dst: ground truth).
"""
from __future__ import annotations

import numpy as np

from ..errors import R2liveError

__all__ = ["AlignmentError", "align_umeyama", "align_posyaw", "align_none", "align_trajectory", "ALIGN_METHODS"]

ALIGN_METHODS = ("se3", "sim3", "posyaw", "none")


class AlignmentError(R2liveError):
    """The point sets cannot be aligned (too few points, or all on a line/point)."""


def _check(src, dst, min_n: int) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise AlignmentError(f"alignment needs matched point sets, got {src.shape} and {dst.shape}")
    if src.shape[0] < min_n:
        raise AlignmentError(f"alignment needs at least {min_n} matched poses, got {src.shape[0]}; "
                             "check the time association (max_diff_s, clock offsets)")
    return src, dst


def align_umeyama(src, dst, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (Umeyama 1991): minimise sum |dst_i - (s R src_i + t)|^2.

    src, dst: (N, 3). with_scale=False fixes s = 1 (SE(3)). Raises AlignmentError when the
    cross-covariance has rank < 2 (all points collinear or coincident).
    """
    src, dst = _check(src, dst, 3)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    n = src.shape[0]
    var_s = float(np.sum(xs * xs)) / n
    cov = xd.T @ xs / n                                 # (3, 3) cross-covariance dst x src
    U, D, Vt = np.linalg.svd(cov)
    if np.count_nonzero(D > np.finfo(float).eps * max(1.0, D[0])) < 2:
        raise AlignmentError("degenerate alignment: the positions are (nearly) collinear or coincident")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0                                  # proper rotation, not a reflection
    R = U @ S @ Vt
    s = float(np.sum(D * np.diag(S)) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align_posyaw(src, dst) -> tuple[np.ndarray, np.ndarray, float]:
    """4-DoF alignment (translation + rotation about the gravity axis z), for visual-inertial
    estimates whose roll and pitch are observable. Closed form on the centred xy coordinates."""
    src, dst = _check(src, dst, 2)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    a = float(np.sum(xs[:, 0] * xd[:, 0] + xs[:, 1] * xd[:, 1]))
    b = float(np.sum(xs[:, 0] * xd[:, 1] - xs[:, 1] * xd[:, 0]))
    if abs(a) + abs(b) < 1e-12:
        yaw = 0.0
    else:
        yaw = float(np.arctan2(b, a))
    c, s_ = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    return R, mu_d - R @ mu_s, 1.0


def align_none(src=None, dst=None) -> tuple[np.ndarray, np.ndarray, float]:
    """Identity alignment (estimate and ground truth already share the world frame)."""
    return np.eye(3), np.zeros(3), 1.0


def align_trajectory(src, dst, method: str = "se3", n_first: int | None = None):
    """(R, t, s) aligning positions `src` to `dst` with `method` in ALIGN_METHODS, using only the
    first `n_first` matched poses when given (all otherwise)."""
    if method not in ALIGN_METHODS:
        raise ValueError(f"unknown alignment {method!r}; use one of {', '.join(ALIGN_METHODS)}")
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if n_first is not None:
        src, dst = src[:n_first], dst[:n_first]
    if method == "none":
        return align_none()
    if method == "posyaw":
        return align_posyaw(src, dst)
    return align_umeyama(src, dst, with_scale=(method == "sim3"))
