"""Scan preprocessing: per-point motion compensation (deskew) and voxel downsampling (NumPy).

Deskew (R2LIVE Section IV-B, "compensated by IMU back propagation"): the IMU poses of every
propagation step inside the sweep are kept (`StepBatch`, or a list of `ImuStep`: start pose, held
body rate and world acceleration). A point measured at time t_j inside step k was seen from the pose

    R_j = R_k Exp(w_k tau),   p_j = p_k + v_k tau + 1/2 a_k tau^2,   tau = t_j - t0_k,

(the same ZOH motion the filter integrates), and is moved into the IMU frame at the scan END:

    p_I,end = R_end^T (R_j p_I,j + p_j - p_end).

Points before the first recorded step (or after the last) extrapolate that step's motion. All
operations are vectorised over points; units are metres and seconds.

Voxel downsampling (`voxel_downsample_indices`, `voxel_first_indices`, `downsample_select`) is
the NumPy reference of the Taichi kernel kernels/downsample.py (facade map/downsample.py, handed
to the Estimator as `downsampler=`): both follow one exact integer rule and give the same indices.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .imu import ImuStep, StepBatch

__all__ = ["deskew_points", "deskew_table", "rotate_vectors", "voxel_downsample_indices", "voxel_first_indices", "downsample_select",
           "cap_indices", "transform_points"]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (N,3) float64 arrays (np.cross without its dtype/axis handling)."""
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=1)


def rotate_vectors(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exp(r_j) v_j for each row (Rodrigues on vectors, no per-point matrices). (N,3),(N,3)->(N,3).
    Taylor series of sin t / t and (1 - cos t) / t^2 below t = 1e-2 rad (error < 1e-16)."""
    r = np.asarray(r, np.float64)
    v = np.asarray(v, np.float64)
    t2 = np.einsum("ij,ij->i", r, r)
    A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0          # sin t / t
    B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0         # (1 - cos t) / t^2
    if t2.size and t2.max() >= 1e-4:
        big = t2 >= 1e-4
        t = np.sqrt(t2[big])
        A[big] = np.sin(t) / t
        B[big] = (1.0 - np.cos(t)) / t2[big]
    c1 = _cross(r, v)
    c2 = _cross(r, c1)
    return v + A[:, None] * c1 + B[:, None] * c2


def transform_points(R: np.ndarray, p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """x' = R x + p for (N,3) points, float64 result."""
    return np.asarray(pts, np.float64) @ np.asarray(R, np.float64).T + np.asarray(p, np.float64)


def deskew_points(points_I: np.ndarray, t_points_s: np.ndarray, steps: StepBatch | Sequence[ImuStep],
                  R_end: np.ndarray, p_end: np.ndarray) -> np.ndarray:
    """Move points (IMU frame at their own times, metres) into the IMU frame at the scan end.

    `t_points_s` are absolute times (s, same clock as the steps); `steps` cover the sweep in time
    order; (R_end, p_end) is the propagated pose at the scan end. Returns (N,3) float64. With no
    steps (no motion information) the points are returned unchanged.
    """
    pts = np.asarray(points_I, np.float64)
    if len(steps) == 0 or pts.shape[0] == 0:
        return pts.copy()
    t0, per = deskew_table(steps, R_end, p_end)
    k = np.searchsorted(t0, t_points_s, side="right") - 1
    np.clip(k, 0, t0.size - 1, out=k)
    tau = np.asarray(t_points_s, np.float64) - t0[k]
    g = per[k]
    # 1. rotate by the in-step rotation Exp(w tau), then by M_k = R_end^T R_k
    q = rotate_vectors(g[:, 9:12] * tau[:, None], pts)
    out = np.einsum("nij,nj->ni", g[:, 0:9].reshape(-1, 3, 3), q)
    # 2. translation of the pose at t_j relative to the end pose, in the end frame
    out += g[:, 12:15] + g[:, 15:18] * tau[:, None] + g[:, 18:21] * (tau * tau)[:, None]
    return out


def deskew_table(steps: StepBatch | Sequence[ImuStep], R_end: np.ndarray,
                 p_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step k, in the scan-end frame: (t0 (K,) s, table (K, 21) f64) with the columns
    [M_k = R_end^T R_k row-major (9), w_k (3), R_end^T (p_k - p_end) (3), R_end^T v_k (3),
    R_end^T a_k / 2 (3)]. The deskew of a point at time t in step k, tau = t - t0_k, is then
    M_k Exp(w_k tau) x + c_p + c_v tau + c_a tau^2 (used by the NumPy path and the kernel)."""
    b = StepBatch.from_steps(steps)
    K = len(b)
    R_endT = np.asarray(R_end, np.float64).T
    per = np.empty((K, 21))
    per[:, 0:9] = np.matmul(R_endT, b.R_GI).reshape(K, 9)
    per[:, 9:12] = b.w_I
    per[:, 12:15] = (b.p_GI - np.asarray(p_end, np.float64)) @ R_endT.T
    per[:, 15:18] = b.v_G @ R_endT.T
    per[:, 18:21] = (0.5 * b.a_G) @ R_endT.T
    return np.array(b.t0_s, np.float64), per


FRAC_SCALE = 1024  # sub-voxel integer resolution of the centroid test (1/1024 voxel)


def voxel_downsample_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of one representative point per voxel of edge `voxel_m` (m): the point nearest to
    its voxel's centroid, ties -> the lowest index; sorted ascending, deterministic. Points must be
    finite. voxel_m <= 0 keeps every point.

    Exact integer rule shared with the Taichi kernel (kernels/downsample.py): u = x * (1/voxel_m)
    in f64, voxel = floor(u), sub-voxel position f = floor((u - floor(u)) * 1024); with n points
    and sum S of f in a voxel the representative minimises |n f - S|^2 (int64, no division).
    """
    n = points.shape[0]
    if voxel_m <= 0.0 or n == 0:
        return np.arange(n)
    u = np.asarray(points, np.float64) * (1.0 / float(voxel_m))
    fl = np.floor(u)
    frac = np.floor((u - fl) * FRAC_SCALE).astype(np.int64)
    # 1. one stable sort groups the points by voxel (ties keep the input order)
    order = np.argsort(_pack(fl), kind="stable")
    ks = _pack(fl[order])
    new_group = np.empty(n, bool)
    new_group[0] = True
    np.not_equal(ks[1:], ks[:-1], out=new_group[1:])
    starts = np.flatnonzero(new_group)
    grp = np.cumsum(new_group) - 1
    # 2. integer sums per voxel and n^2 |f - centroid|^2 per point (sorted order)
    fs = frac[order]
    S = np.add.reduceat(fs, starts, axis=0)
    cnt = np.diff(np.r_[starts, n])
    d = cnt[grp, None] * fs - S[grp]
    d2 = np.einsum("ij,ij->i", d, d)
    # 3. the first point (in sorted = input order) reaching its voxel's minimum
    cand = np.flatnonzero(d2 == np.minimum.reduceat(d2, starts)[grp])
    first = np.empty(cand.size, bool)
    first[0] = True
    np.not_equal(grp[cand][1:], grp[cand][:-1], out=first[1:])
    return np.sort(order[cand[first]])


def _pack(fl: np.ndarray) -> np.ndarray:
    """Packed int64 keys (21 bits per axis, biased by 2^20) of floored voxel coordinates."""
    ijk = np.clip(fl, -(1 << 20), (1 << 20) - 1).astype(np.int64) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def _packed_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    return _pack(np.floor(np.asarray(points, np.float64) * (1.0 / float(voxel_m))))


def voxel_first_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of the first point (lowest index) of every voxel of edge `voxel_m`, ascending.
    Cheaper than `voxel_downsample_indices` (one unique, no centroids); voxel_m <= 0 keeps all.
    Voxel = floor(x * (1/voxel_m)) as in `voxel_downsample_indices`."""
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


def downsample_select(points: np.ndarray, fine_m: float, coarse_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference of map.downsample.VoxelDownsampler.select: (keep, sub) with `keep` the ascending
    indices of the fine-voxel representatives (`voxel_downsample_indices`, every point when
    fine_m <= 0) and `sub` the ascending positions into `keep` of the first kept point of every
    coarse voxel (`voxel_first_indices`; every kept point when coarse_m <= 0). Metres."""
    keep = voxel_downsample_indices(points, fine_m)
    if coarse_m <= 0.0:
        return keep, np.arange(keep.size)
    return keep, voxel_first_indices(points[keep], coarse_m)
