"""Scan preprocessing: per-point motion compensation (deskew) and voxel downsampling (NumPy).

Deskew (R2LIVE Section IV-B, "compensated by IMU back propagation"): the IMU poses of every
propagation step inside the sweep are kept (`ImuStep`: start pose, held body rate and world
acceleration). A point measured at time t_j inside step k was seen from the pose

    R_j = R_k Exp(w_k tau),   p_j = p_k + v_k tau + 1/2 a_k tau^2,   tau = t_j - t0_k,

(the same ZOH motion the filter integrates), and is moved into the IMU frame at the scan END:

    p_I,end = R_end^T (R_j p_I,j + p_j - p_end).

Points before the first recorded step (or after the last) extrapolate that step's motion. All
operations are vectorised over points; units are metres and seconds.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .imu import ImuStep

__all__ = ["deskew_points", "rotate_vectors", "voxel_downsample_indices", "voxel_first_indices",
           "cap_indices", "transform_points"]


def rotate_vectors(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exp(r_j) v_j for each row (Rodrigues on vectors, no per-point matrices). (N,3),(N,3)->(N,3)."""
    t = np.linalg.norm(r, axis=1)
    A = np.sinc(t / np.pi)                        # sin t / t
    B = 0.5 * np.sinc(t / (2.0 * np.pi)) ** 2     # (1 - cos t) / t^2
    c1 = np.cross(r, v)
    c2 = np.cross(r, c1)
    return v + A[:, None] * c1 + B[:, None] * c2


def transform_points(R: np.ndarray, p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """x' = R x + p for (N,3) points, float64 result."""
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + np.asarray(p, np.float64)


def deskew_points(points_I: np.ndarray, t_points_s: np.ndarray, steps: Sequence[ImuStep],
                  R_end: np.ndarray, p_end: np.ndarray) -> np.ndarray:
    """Move points (IMU frame at their own times, metres) into the IMU frame at the scan end.

    `t_points_s` are absolute times (s, same clock as the steps); `steps` cover the sweep in time
    order; (R_end, p_end) is the propagated pose at the scan end. Returns (N,3) float64. With no
    steps (no motion information) the points are returned unchanged.
    """
    pts = np.asarray(points_I, np.float64)
    if len(steps) == 0 or pts.shape[0] == 0:
        return pts.copy()
    t0 = np.array([s.t0_s for s in steps])
    k = np.clip(np.searchsorted(t0, t_points_s, side="right") - 1, 0, len(steps) - 1)
    tau = np.asarray(t_points_s, np.float64) - t0[k]
    W = np.stack([s.w_I for s in steps])
    V = np.stack([s.v_G for s in steps])
    Acc = np.stack([s.a_G for s in steps])
    P = np.stack([s.p_GI for s in steps])
    R_endT = np.asarray(R_end, np.float64).T
    M = np.einsum("ij,kjl->kil", R_endT, np.stack([s.R_GI for s in steps]))  # R_end^T R_k
    # 1. rotate by the in-step rotation Exp(w tau), then by R_end^T R_k
    q = rotate_vectors(W[k] * tau[:, None], pts)
    q = np.einsum("nij,nj->ni", M[k], q)
    # 2. translation of the pose at t_j relative to the end pose, in the end frame
    p_j = P[k] + V[k] * tau[:, None] + 0.5 * Acc[k] * (tau * tau)[:, None]
    return q + (p_j - np.asarray(p_end, np.float64)) @ R_endT.T


def voxel_downsample_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of one representative point per voxel of edge `voxel_m` (the point nearest to its
    voxel's centroid), sorted ascending; deterministic. voxel_m <= 0 keeps every point."""
    n = points.shape[0]
    if voxel_m <= 0.0 or n == 0:
        return np.arange(n)
    pts = np.asarray(points, np.float64)
    keys = _packed_keys(pts, voxel_m)
    # 1. one stable sort groups the points by voxel (ties keep the input order)
    order = np.argsort(keys, kind="stable")
    ks, ps = keys[order], pts[order]
    new_group = np.r_[True, ks[1:] != ks[:-1]]
    starts = np.flatnonzero(new_group)
    grp = np.cumsum(new_group) - 1
    # 2. voxel centroids and each point's squared distance to its centroid
    cent = np.add.reduceat(ps, starts, axis=0) / np.diff(np.r_[starts, n])[:, None]
    dev = ps - cent[grp]
    d2 = np.einsum("ij,ij->i", dev, dev)
    # 3. the first point (in sorted = input order) reaching its voxel's minimum distance
    cand = np.flatnonzero(d2 == np.minimum.reduceat(d2, starts)[grp])
    first = np.r_[True, grp[cand][1:] != grp[cand][:-1]]
    return np.sort(order[cand[first]])


def _packed_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    ijk = np.clip(np.floor(np.asarray(points, np.float64) / voxel_m), -(1 << 20), (1 << 20) - 1)
    ijk = ijk.astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]  # 21 bits per axis


def voxel_first_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of the first point (lowest index) of every voxel of edge `voxel_m`, ascending.
    Cheaper than `voxel_downsample_indices` (one unique, no centroids); voxel_m <= 0 keeps all."""
    n = points.shape[0]
    if voxel_m <= 0.0 or n == 0:
        return np.arange(n)
    _, first = np.unique(_packed_keys(points, voxel_m), return_index=True)
    return np.sort(first)


def cap_indices(n: int, cap: int) -> np.ndarray:
    """At most `cap` evenly spread indices out of n (deterministic)."""
    if n <= cap:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, cap).round().astype(np.int64))
