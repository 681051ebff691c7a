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


__all__ = ["LandmarkErrors", "landmark_surface_errors", "transform_points"]
