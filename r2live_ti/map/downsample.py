"""Per-scan voxel downsampler (Taichi) handed to the Estimator, which never imports Taichi itself.

    ds = VoxelDownsampler()                       # after r2live_ti.runtime.init(...)
    est = Estimator(cfg, calib, VoxelMap(...), downsampler=ds)

Without a downsampler the Estimator uses the NumPy reference (estimator/deskew.py
`downsample_select`), which gives the same indices.

`deskew(points_I, t_s, t0_s, table)`: the deskew kernel (same kernels file) from the per-step
table of estimator.deskew.deskew_table; the Estimator uses it when the object it is handed has it.

`select(points, fine_m, coarse_m) -> (keep, sub)`: `keep` are the ascending indices of one
representative per fine voxel (the point nearest to the voxel centroid, lowest index on ties), `sub`
the ascending positions *into keep* of the first kept point of every coarse voxel. Both backends
give the same indices (the NumPy reference: r2live_ti.estimator.deskew.voxel_downsample_indices /
voxel_first_indices; the Taichi kernel: kernels/downsample.py, one fused launch per scan).
Units: metres; points (N, 3) finite float32 (other dtypes are converted).
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def _next_pow2(n: int) -> int:
    return 1 << max(4, int(n - 1).bit_length())


class VoxelDownsampler:
    """The Taichi downsampler; owns the kernel's scratch arrays (grown geometrically, never shrunk)."""

    def __init__(self, serial: bool | None = None):
        """`serial`: run every stage of the downsampling kernel on one thread (no task hand-offs);
        default: serial on the CPU backend (measured faster there: 24k points in ~2 ms wall
        against ~6 ms for the 2-thread version on a loaded 2-core machine), parallel on GPUs.
        Same for the deskew kernel. Same result either way."""
        from .voxel_map import _require_taichi  # noqa: PLC0415

        _require_taichi()
        import taichi as ti  # noqa: PLC0415

        from .. import kernels  # noqa: PLC0415

        from .. import runtime  # noqa: PLC0415

        self._ti, self._k = ti, kernels.downsample
        self.serial = (runtime.current_arch() == "cpu") if serial is None else bool(serial)
        self._cap = 0
        self._tcap = 0
        self.backend = "taichi"

    def _reserve(self, n: int) -> None:
        ti = self._ti
        cap, t = max(self._cap, max(1024, _next_pow2(n))), max(self._tcap, _next_pow2(2 * n))
        if cap > self._cap or t > self._tcap:
            n64, n32 = self._k.work_sizes(cap, t)
            self._w64, self._w32 = ti.ndarray(ti.i64, (n64,)), ti.ndarray(ti.i32, (n32,))
            self._cap, self._tcap = cap, t

    def select(self, points: np.ndarray, fine_m: float, coarse_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(keep, sub) as described in the module docstring; fine_m / coarse_m <= 0 switch a level off."""
        pts = np.ascontiguousarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {pts.shape}")
        n = pts.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        self._reserve(n)
        fine, coarse = float(fine_m) > 0.0, float(coarse_m) > 0.0
        flags = np.empty((2, n), np.uint8)   # keep, coarse subset (0 / 1)
        self._k.downsample(pts, n, 1.0 / float(fine_m) if fine else 1.0, 1.0 / float(coarse_m) if coarse else 1.0,
                           int(fine), int(coarse), self._w64, self._w32, _next_pow2(2 * n) - 1, self._cap, flags,
                           self.serial)
        keep = np.flatnonzero(flags[0].view(bool))
        return keep, np.flatnonzero(flags[1].view(bool).take(keep))

    def deskew(self, points_I: np.ndarray, t_points_s: np.ndarray, t0_s: np.ndarray, table: np.ndarray) -> np.ndarray:
        """Deskew kernel: points (N,3) m in I at their times t_points_s (s) -> (N,3) f64 in I at
        the scan end, from the per-step (t0_s (K,), table (K,21)) of estimator.deskew.deskew_table
        (same result as deskew_points to ~1e-12 m)."""
        pts = np.ascontiguousarray(points_I, dtype=np.float64)
        n, K = pts.shape[0], int(np.asarray(t0_s).shape[0])
        out = np.empty((n, 3), np.float64)
        if n == 0 or K == 0:
            out[:] = pts
            return out
        self._k.deskew(pts, np.ascontiguousarray(t_points_s, np.float64), n, np.ascontiguousarray(t0_s, np.float64),
                       np.ascontiguousarray(table, np.float64), K, out, self.serial)
        return out


__all__ = ["VoxelDownsampler"]
