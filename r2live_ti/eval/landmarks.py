"""Landmark accuracy against a known world (simulator truth), for the sliding-window experiments.

    T = align_umeyama(est_positions, gt_positions)          # estimator frame -> world frame
    err = landmark_surface_errors(P_world, centres_world, cast_range)

A landmark P (world frame, m) seen from a true camera centre c is compared with the true surface
along the same viewing ray: cast_range(c, P - c) is the distance (m) to the first surface hit, and
the error is |cast_range - |P - c||, the landmark's distance to the surface along the ray (m).
The caster is a callable so this module needs no simulator import (the simulator's
`RayCaster(world).cast(o, d, max_range).t_m` or `raycast.cast_reference(world, o, d, r).t_m`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class LandmarkErrors:
    """Per-landmark surface errors (m; NaN where the ray hit nothing) and their summary."""

    errors_m: np.ndarray
    valid: np.ndarray

    @property
    def n(self) -> int:
        return int(self.valid.sum())

    def summary(self) -> dict:
        e = self.errors_m[self.valid]
        if e.size == 0:
            return {"n": 0, "median_m": float("nan"), "p90_m": float("nan"), "mean_m": float("nan"),
                    "frac_below_0_1m": float("nan")}
        return {"n": int(e.size), "median_m": float(np.median(e)), "p90_m": float(np.percentile(e, 90)),
                "mean_m": float(e.mean()), "frac_below_0_1m": float(np.mean(e < 0.1))}

    def subset(self, mask: np.ndarray) -> "LandmarkErrors":
        """The landmarks selected by a boolean mask (N,)."""
        m = np.asarray(mask, bool).reshape(-1)
        if m.size != self.errors_m.size:
            raise ValueError(f"mask of {m.size} entries for {self.errors_m.size} landmarks")
        return LandmarkErrors(self.errors_m[m], self.valid[m])

    def binned(self, values: np.ndarray, edges) -> dict:
        """Summaries of the landmarks grouped by `values` (N,) into [edges[i], edges[i+1]) bins,
        keyed "lo-hi" (the last bin is open: "lo+"); e.g. by range (m) or observation count."""
        v = np.asarray(values, np.float64).reshape(-1)
        if v.size != self.errors_m.size:
            raise ValueError(f"{v.size} values for {self.errors_m.size} landmarks")
        e = list(edges)
        out = {}
        for lo, hi in zip(e, e[1:] + [np.inf]):
            key = f"{lo:g}+" if not np.isfinite(hi) else f"{lo:g}-{hi:g}"
            out[key] = self.subset((v >= lo) & (v < hi)).summary()
        return out


def transform_points(R: np.ndarray, t: np.ndarray, P: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """scale * R P + t row-wise (N, 3)."""
    return scale * (np.asarray(P, np.float64).reshape(-1, 3) @ np.asarray(R, np.float64).T) + np.asarray(t)


def landmark_surface_errors(P_G: np.ndarray, centres_G: np.ndarray,
                            cast_range: Callable[[np.ndarray, np.ndarray], np.ndarray],
                            max_range_m: float = 200.0) -> LandmarkErrors:
    """|hit range - landmark range| along the rays from centres_G (N, 3) through P_G (N, 3), m."""
    P = np.asarray(P_G, np.float64).reshape(-1, 3)
    c = np.asarray(centres_G, np.float64).reshape(-1, 3)
    if P.shape != c.shape:
        raise ValueError(f"{P.shape[0]} landmarks but {c.shape[0]} camera centres")
    if P.shape[0] == 0:
        return LandmarkErrors(np.zeros(0), np.zeros(0, bool))
    d = P - c
    rng = np.linalg.norm(d, axis=1)
    ok = np.isfinite(rng) & (rng > 1e-6)
    hits = np.full(P.shape[0], np.nan)
    if ok.any():
        hits[ok] = np.asarray(cast_range(c[ok], d[ok] / rng[ok, None]), np.float64)
    valid = ok & np.isfinite(hits) & (hits < max_range_m)
    err = np.where(valid, np.abs(hits - rng), np.nan)
    return LandmarkErrors(err, valid)


def reexpress_in_true_frame(P_G: np.ndarray, R_GC_est: np.ndarray, p_GC_est: np.ndarray,
                            R_GC_true: np.ndarray, p_GC_true: np.ndarray) -> np.ndarray:
    """Landmarks (N, 3) m placed relative to an estimated camera pose (R_GC_est (N, 3, 3), p_GC_est
    (N, 3)), re-placed with the true pose of the same camera: R_true R_est^T (P - p_est) + p_true.
    The result is the landmark's structure (its position in that camera's frame) without the pose
    error of that camera (global drift at that frame)."""
    P = np.asarray(P_G, np.float64).reshape(-1, 3)
    p_C = np.einsum("nji,nj->ni", np.asarray(R_GC_est, np.float64).reshape(-1, 3, 3),
                    P - np.asarray(p_GC_est, np.float64).reshape(-1, 3))
    return np.einsum("nij,nj->ni", np.asarray(R_GC_true, np.float64).reshape(-1, 3, 3), p_C) + \
        np.asarray(p_GC_true, np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class ErrorDecomposition:
    """Landmark error split into a pose part and a structure part (all m, (N,) or (N, 3)).

    P_true = c + hit u (u: the unit ray from the true camera centre c through P_struct, hit: the true
    surface range along it). total = P_est - P_true = pose + structure, with pose = P_est - P_struct
    (the camera's pose error carried to the landmark, after any trajectory alignment) and
    structure = P_struct - P_true = depth_err u (depth_err signed, > 0: behind the true surface).
    discontinuity: the true range within +-`probe_rad` of u changes by more than the threshold (a
    corner or edge feature: a small pixel error there moves the depth a lot); pixel_sens_m: the
    largest such range change (m), the depth error one probe step of pixel noise can cause there."""

    total: np.ndarray
    pose: np.ndarray
    depth_err_m: np.ndarray
    valid: np.ndarray
    discontinuity: np.ndarray
    pixel_sens_m: np.ndarray
    range_m: np.ndarray

    def summary(self, mask: np.ndarray | None = None) -> dict:
        """Medians / p90 of |total|, |pose|, |depth error| (m), the signed mean depth error, the
        mean-square shares of pose and structure in |total|^2 (with their cross term), and the
        discontinuity fraction, over the valid landmarks (and `mask`)."""
        m = self.valid.copy() if mask is None else self.valid & np.asarray(mask, bool)
        if not m.any():
            return {"n": 0}
        t, p, d = (np.linalg.norm(self.total[m], axis=1), np.linalg.norm(self.pose[m], axis=1),
                   self.depth_err_m[m])
        s_vec = self.total[m] - self.pose[m]
        ms = float(np.mean(t ** 2))

        def q(v):
            return float(np.median(v)), float(np.percentile(v, 90))

        out = {"n": int(m.sum()), "total_median_m": q(t)[0], "total_p90_m": q(t)[1],
               "pose_median_m": q(p)[0], "pose_p90_m": q(p)[1],
               "depth_abs_median_m": q(np.abs(d))[0], "depth_abs_p90_m": q(np.abs(d))[1],
               "depth_mean_m": float(np.mean(d)),
               "share_pose": float(np.mean(p ** 2)) / ms if ms > 0 else float("nan"),
               "share_structure": float(np.mean(d ** 2)) / ms if ms > 0 else float("nan"),
               "share_cross": float(2 * np.mean(np.einsum("ni,ni->n", self.pose[m], s_vec))) / ms if ms > 0 else float("nan"),
               "frac_discontinuity": float(np.mean(self.discontinuity[m])),
               "pixel_sens_median_m": float(np.median(self.pixel_sens_m[m]))}
        for name, sel in (("smooth", ~self.discontinuity[m]), ("disc", self.discontinuity[m])):
            if sel.any():
                out[f"{name}_depth_abs_median_m"] = float(np.median(np.abs(d[sel])))
                out[f"{name}_depth_abs_p90_m"] = float(np.percentile(np.abs(d[sel]), 90))
                out[f"{name}_depth_mean_m"] = float(np.mean(d[sel]))
        return out


def _perpendicular_pair(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(u[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(u, e1)


def decompose_errors(P_est: np.ndarray, P_struct: np.ndarray, centres: np.ndarray,
                     cast_range: Callable[[np.ndarray, np.ndarray], np.ndarray], probe_rad: float = 0.0,
                     disc_threshold_m: float = 0.1, max_range_m: float = 200.0) -> ErrorDecomposition:
    """ErrorDecomposition of landmarks P_est (N, 3) (world frame, aligned) whose structure-only
    placement is P_struct (N, 3) (reexpress_in_true_frame) seen from the true camera centres (N, 3).
    probe_rad > 0 (e.g. 1 px / f): also cast 4 rays tilted by it to flag depth discontinuities."""
    P = np.asarray(P_est, np.float64).reshape(-1, 3)
    S = np.asarray(P_struct, np.float64).reshape(-1, 3)
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    if not (P.shape == S.shape == c.shape):
        raise ValueError(f"shapes differ: P_est {P.shape}, P_struct {S.shape}, centres {c.shape}")
    n = P.shape[0]
    v = S - c
    rng = np.linalg.norm(v, axis=1)
    ok = np.isfinite(rng) & (rng > 1e-6) & np.isfinite(P).all(axis=1)
    u = np.zeros_like(v)
    u[ok] = v[ok] / rng[ok, None]
    hit = np.full(n, np.nan)
    if ok.any():
        hit[ok] = np.asarray(cast_range(c[ok], u[ok]), np.float64)
    ok &= np.isfinite(hit) & (hit < max_range_m)
    d_err = np.where(ok, rng - hit, np.nan)
    P_true = c + np.where(ok, hit, 0.0)[:, None] * u
    sens = np.zeros(n)
    if probe_rad > 0 and ok.any():
        e1, e2 = _perpendicular_pair(u[ok])
        for e in (e1, -e1, e2, -e2):
            d = u[ok] + probe_rad * e
            h = np.asarray(cast_range(c[ok], d / np.linalg.norm(d, axis=1, keepdims=True)), np.float64)
            dev = np.where(np.isfinite(h) & (h < max_range_m), np.abs(h - hit[ok]), max_range_m)
            sens[ok] = np.maximum(sens[ok], dev)
    return ErrorDecomposition(P - P_true, P - S, d_err, ok, sens > disc_threshold_m, sens, rng)


__all__ = ["ErrorDecomposition", "LandmarkErrors", "decompose_errors", "landmark_surface_errors",
           "reexpress_in_true_frame", "transform_points"]
