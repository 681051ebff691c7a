"""LiDAR point-to-plane measurement model (R2LIVE Section IV-G, eqs. 12-15, Appendix C).

For a deskewed point p_I (IMU frame at the scan end, after the fixed T_IL), p_G = R_GI p_I + p_GI,
a plane (n, d) fitted to its k nearest map points gives e = n . p_G + d (eq. 12) and

    H = [ -n^T R_GI [p_I]x , n^T ]   on [dr_GI, dp_GI]   (Appendix C),

weighted by w = 1/sigma^2 (eq. 15), optionally times the Cauchy IRLS factor
1 / (1 + e^2 / (c sigma)^2) (lidar.robust_cauchy_c; recomputed at every ESIKF iterate, so the
iterated update is an M-estimate that down-weights wrong associations; lidar.robust_from_iteration
keeps the first iterations plain). The association, plane fit and reduction to A = sum w H^T H,
b = sum w H^T e run inside the injected map object (r2live_ti.map.VoxelMap, Taichi or its NumPy
reference); this module only adapts its answer to `NormalEquations` and never imports Taichi.
"""
from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from ..esikf import NormalEquations
from ..state import NavState, indices

log = logging.getLogger(__name__)

POSE_COLS = indices(("r_GI", "p_GI"))


class LidarMap(Protocol):
    """The part of r2live_ti.map.VoxelMap this model needs (duck-typed)."""

    def lidar_normal_equations(self, points_I: np.ndarray, R_GI: np.ndarray, p_GI: np.ndarray): ...


class LidarPlaneModel:
    """Point-to-plane model of one scan; plug into esikf.iterated_update.

    points_I: (N, 3) float32 deskewed points in the IMU frame at the scan time.
    min_inliers: fewer valid correspondences than this -> no measurement (None), flagged.
    origin_I: the LiDAR origin in the IMU frame (p_IL, m), for the range/incidence noise of eq. (15).
    """

    name = "lidar"

    def __init__(self, lidar_map: LidarMap, points_I: np.ndarray, min_inliers: int = 20,
                 origin_I: np.ndarray | None = None, noise_scale: float = 1.0,
                 gate_m: float | None = None):
        self.map = lidar_map
        self.points_I = np.ascontiguousarray(points_I, dtype=np.float32)
        self.min_inliers = int(min_inliers)
        self.noise_scale = float(noise_scale)
        self._kw = {} if origin_I is None else {"origin_I": np.asarray(origin_I, np.float64)}
        if gate_m is not None and hasattr(lidar_map, "params"):
            # a tighter outlier gate for this scan (the map's params keep their other values)
            self._kw["params"] = lidar_map.params.replace(max_residual_m=float(gate_m))
        self.gate_m = gate_m
        self.calls = 0
        self.last_raw = None
        self.too_few = False

    def _pass_kw(self) -> dict:
        """Pass options of this iteration: before the map's `robust_from_iteration` (1-based) the
        Cauchy weight is off, so the first iterate from the IMU prior is plain least squares (a
        prior a few sigma off would otherwise down-weight the correct correspondences too)."""
        prm = self._kw.get("params", getattr(self.map, "params", None))
        if prm is None or getattr(prm, "robust_c", 0.0) <= 0.0 or self.calls >= prm.robust_from_iteration:
            return self._kw
        return {**self._kw, "params": prm.replace(robust_c=0.0)}

    def normal_equations(self, state: NavState) -> NormalEquations | None:
        """One fused map pass at `state`'s pose (eq. 12-15); None when too few inliers.

        The map's weights are 1/sigma^2 of eq. (15); `noise_scale` multiplies every variance
        (A, b and the squared sum are divided by it) to account for the map-plane uncertainty
        that eq. (15) leaves out.
        """
        self.calls += 1
        raw = self.map.lidar_normal_equations(self.points_I, state.R_GI, state.p_GI, **self._pass_kw())
        self.last_raw = raw
        n = int(raw.n_inliers)
        if n < self.min_inliers:
            self.too_few = True
            return None
        self.too_few = False
        s = 1.0 / self.noise_scale
        return NormalEquations(A=s * np.asarray(raw.A, np.float64), b=s * np.asarray(raw.b, np.float64),
                               cols=POSE_COLS, n=n, sq_sum=s * float(raw.sq_sum), name=self.name,
                               info={"n_queried": int(getattr(raw, "n_queried", self.points_I.shape[0]))})


__all__ = ["LidarPlaneModel", "LidarMap", "POSE_COLS"]
