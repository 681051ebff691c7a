"""NumPy reference backend of the voxel map: the same API and the same results as the Taichi one.

It is the oracle of the parity tests and the `backend="numpy"` fallback. Storage: one row per
live voxel (key, point count, up to N points), a dict from packed key to row, and a sorted index
of packed keys rebuilt lazily for vectorised lookups. Semantics that both backends share
(grouping, insertion order, capacity policy) live in `common.py`; what is computed per point here
(downsampling, kNN, plane fit, residual, Jacobian, weights) is what the kernels compute.
"""
from __future__ import annotations

import logging

import numpy as np

from ..config import LidarConfig, MapConfig
from .common import (NEIGHBOURS_7, NEIGHBOURS_27, REJECT_REASONS, SIGMA2_FLOOR_FRAC, LidarNormalEquations,
                     UpdateParams, as_pose, as_points, empty_normal_equations, group_by_voxel,
                     hard_limit, pack_keys, plan_room, unpack_keys, voxel_centre_dist, voxel_keys)

log = logging.getLogger(__name__)

_QUERY_CHUNK = 4096


class NumpyVoxelMap:
    """Voxel map on NumPy arrays. See `VoxelMap` for the API contract."""

    backend = "numpy"

    def __init__(self, map_cfg: MapConfig, lidar_cfg: LidarConfig):
        self.map_cfg, self.lidar_cfg = map_cfg, lidar_cfg
        self.params = UpdateParams.from_config(map_cfg, lidar_cfg)
        self.capacity = int(map_cfg.capacity_voxels)
        self.n_slots = int(map_cfg.points_per_voxel)
        self.stats = {"syncs": 0, "evictions": 0, "evicted_voxels": 0, "rebuilds": 0, "inserted": 0,
                      "dropped_full": 0, "dropped_invalid": 0, "load_factor": 0.0}
        self.clear()

    # ---------------------------------------------------------------- storage
    def clear(self) -> None:
        """Remove every voxel (capacity is kept)."""
        rows = 1024
        self._keys = np.zeros((rows, 3), np.int32)
        self._cnt = np.zeros(rows, np.int32)
        self._pts = np.zeros((rows, self.n_slots, 3), np.float32)
        self._row_of: dict[int, int] = {}
        self._free: list[int] = []
        self._n_rows = 0
        self._index_dirty = True
        self._update_load()

    def _new_row(self, key: np.ndarray, packed: int) -> int:
        if self._free:
            row = self._free.pop()
        else:
            if self._n_rows == len(self._cnt):  # geometric growth
                grow = len(self._cnt)
                self._keys = np.concatenate([self._keys, np.zeros((grow, 3), np.int32)])
                self._cnt = np.concatenate([self._cnt, np.zeros(grow, np.int32)])
                self._pts = np.concatenate([self._pts, np.zeros((grow, self.n_slots, 3), np.float32)])
            row = self._n_rows
            self._n_rows += 1
        self._keys[row], self._cnt[row] = key, 0
        self._row_of[packed] = row
        return row

    def _remove(self, packed_list) -> int:
        n = 0
        for pk in np.asarray(packed_list, dtype=np.int64).tolist():
            row = self._row_of.pop(pk, None)
            if row is not None:
                self._cnt[row] = 0
                self._free.append(row)
                n += 1
        if n:
            self._index_dirty = True
        return n

    def _live_packed(self) -> np.ndarray:
        return np.fromiter(self._row_of.keys(), dtype=np.int64, count=len(self._row_of))

    def _index(self) -> tuple[np.ndarray, np.ndarray]:
        if self._index_dirty:
            packed = self._live_packed()
            rows = np.fromiter(self._row_of.values(), dtype=np.int64, count=len(self._row_of))
            order = np.argsort(packed)
            self._idx_packed, self._idx_rows = packed[order], rows[order]
            self._index_dirty = False
        return self._idx_packed, self._idx_rows

    def _lookup(self, keys: np.ndarray) -> np.ndarray:
        """Rows of voxel keys (..., 3); -1 where the voxel is absent."""
        packed_idx, rows = self._index()
        pk = pack_keys(keys)
        if len(packed_idx) == 0:
            return np.full(pk.shape, -1, np.int64)
        pos = np.clip(np.searchsorted(packed_idx, pk), 0, len(packed_idx) - 1)
        return np.where(packed_idx[pos] == pk, rows[pos], -1)

    def _update_load(self) -> None:
        self.stats["load_factor"] = len(self._row_of) / self.capacity

    # ---------------------------------------------------------------- properties
    @property
    def num_voxels(self) -> int:
        return len(self._row_of)

    @property
    def num_points(self) -> int:
        return int(self._cnt[:self._n_rows].sum())

    def points(self) -> np.ndarray:
        """(N, 3) f32: all stored points, voxels in ascending packed-key order, slots in order."""
        packed, rows = self._index()
        if len(rows) == 0:
            return np.zeros((0, 3), np.float32)
        cnt = self._cnt[rows]
        mask = np.arange(self.n_slots)[None, :] < cnt[:, None]
        return np.ascontiguousarray(self._pts[rows][mask])

    def voxel_contents(self) -> dict[int, np.ndarray]:
        """{packed key: (count, 3) f32} (tests and debugging)."""
        return {pk: self._pts[row, :self._cnt[row]].copy() for pk, row in self._row_of.items()}

    # ---------------------------------------------------------------- insert / evict
    def insert(self, points_G: np.ndarray, sensor_p_G: np.ndarray) -> int:
        """Insert points (world frame, m) with downsampling; returns the number stored."""
        batch = group_by_voxel(points_G, self.params.voxel_size_m)
        self.stats["dropped_invalid"] += batch.n_invalid
        evict = plan_room(self._live_packed(), len(batch.packed), self.capacity,
                          self.params.voxel_size_m, sensor_p_G)
        if len(evict):
            self.stats["evicted_voxels"] += self._remove(evict)
            self.stats["evictions"] += 1
        inserted, dropped = self._insert_sorted(batch)
        self.stats["inserted"] += inserted
        self.stats["dropped_full"] += dropped
        self._update_load()
        return inserted

    def _insert_sorted(self, batch) -> tuple[int, int]:
        # Voxels in ascending packed order; inside a voxel, points in input order. A point is
        # stored unless the voxel is full or it lies within insert_min_dist_m of a stored point.
        # Vectorised over voxels in rounds: round r offers every voxel its r-th batch point, which
        # is exactly the sequential rule because voxels do not interact.
        rows, dropped = self._claim_rows(batch)
        ok = rows >= 0
        rows, offs = rows[ok], batch.offsets[:-1][ok]
        seg = (batch.offsets[1:] - batch.offsets[:-1])[ok]
        cnt = self._cnt[rows].copy()
        min_d2 = float(self.map_cfg.insert_min_dist_m) ** 2
        pts64 = batch.points.astype(np.float64)
        inserted = 0
        slots = np.arange(self.n_slots)
        for r in range(int(seg.max()) if len(seg) else 0):
            act = np.flatnonzero((seg > r) & (cnt < self.n_slots))
            if len(act) == 0:
                continue
            p = pts64[offs[act] + r]
            stored = self._pts[rows[act]].astype(np.float64) - p[:, None, :]
            d2 = np.where(slots[None, :] < cnt[act, None], np.einsum("anj,anj->an", stored, stored), np.inf)
            keep = act[d2.min(axis=1) >= min_d2] if min_d2 > 0.0 else act
            self._pts[rows[keep], cnt[keep]] = batch.points[offs[keep] + r]
            cnt[keep] += 1
            inserted += len(keep)
        self._cnt[rows] = cnt
        return inserted, dropped

    def _claim_rows(self, batch) -> tuple[np.ndarray, int]:
        """Row of every batch voxel (-1 where refused: no new voxel beyond the hard limit)."""
        limit = hard_limit(self.capacity)
        rows = np.full(len(batch.packed), -1, np.int64)
        dropped = 0
        seg = batch.offsets[1:] - batch.offsets[:-1]
        for u, pk in enumerate(batch.packed.tolist()):
            row = self._row_of.get(pk)
            if row is None:
                if len(self._row_of) >= limit:
                    dropped += int(seg[u])
                    continue
                row = self._new_row(batch.keys[u], pk)
                self._index_dirty = True
            rows[u] = row
        return rows, dropped

    def evict_far(self, sensor_p_G: np.ndarray) -> int:
        """Evict voxels whose centre is farther than evict_radius_m from the sensor; returns #evicted."""
        packed = self._live_packed()
        if len(packed) == 0:
            return 0
        dist = voxel_centre_dist(unpack_keys(packed), self.params.voxel_size_m, sensor_p_G)
        n = self._remove(packed[dist > float(self.map_cfg.evict_radius_m)])
        if n:
            self.stats["evictions"] += 1
            self.stats["evicted_voxels"] += n
        self._update_load()
        return n

    # ---------------------------------------------------------------- queries
    def _candidates(self, q: np.ndarray, neighbours: int):
        """Candidate points (M, V*N, 3) f32 and validity (M, V*N) for queries q (M, 3) f64."""
        offs = NEIGHBOURS_7 if neighbours == 7 else NEIGHBOURS_27
        qk, ok = voxel_keys(q, self.params.voxel_size_m)
        nk = qk[:, None, :] + offs[None, :, :]
        rows = self._lookup(nk)
        rows[~ok] = -1
        safe = np.maximum(rows, 0)
        cand = self._pts[safe]                                    # (M, V, N, 3)
        slot_ok = np.arange(self.n_slots)[None, None, :] < self._cnt[safe][..., None]
        valid = slot_ok & (rows >= 0)[..., None]
        m = len(q)
        return cand.reshape(m, -1, 3), valid.reshape(m, -1)

    def _knn64(self, q: np.ndarray, k: int, neighbours: int):
        """Squared distances (M, k) (inf padded) and neighbours (M, k, 3) f32 (nan padded).

        Candidates are ranked by the f32 squared distance between the f32 query and the stored
        point, as the kernel does (returned as f64)."""
        cand, valid = self._candidates(q, neighbours)
        diff = cand - q.astype(np.float32)[:, None, :]
        d2 = np.where(valid, (diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
                              + diff[..., 2] * diff[..., 2]).astype(np.float64), np.inf)
        order = np.argsort(d2, axis=1, kind="stable")[:, :k]
        d2k = np.take_along_axis(d2, order, axis=1)
        pts = np.take_along_axis(cand, order[..., None], axis=1)
        if d2k.shape[1] < k:  # fewer candidate slots than k
            pad = k - d2k.shape[1]
            d2k = np.pad(d2k, ((0, 0), (0, pad)), constant_values=np.inf)
            pts = np.pad(pts, ((0, 0), (0, pad), (0, 0)))
        pts = np.where(np.isfinite(d2k)[..., None], pts, np.nan).astype(np.float32)
        return d2k, pts

    def knn(self, queries_G: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest stored points over the query voxel and its neighbours (exact in that set).

        Returns (dist_m (M, k) f64, inf-padded; points (M, k, 3) f32, nan-padded), nearest first.
        """
        q = as_points(queries_G, "queries_G").astype(np.float64)
        dist, pts = np.empty((len(q), k)), np.empty((len(q), k, 3), np.float32)
        for s in range(0, len(q), _QUERY_CHUNK):
            d2, nb = self._knn64(q[s:s + _QUERY_CHUNK], k, self.params.neighbours)
            dist[s:s + _QUERY_CHUNK], pts[s:s + _QUERY_CHUNK] = np.sqrt(d2), nb
        return dist, pts

    def lidar_normal_equations(self, points_I: np.ndarray, R_GI: np.ndarray, p_GI: np.ndarray, *,
                               origin_I: np.ndarray | None = None, debug: bool = False,
                               params: UpdateParams | None = None) -> LidarNormalEquations:
        """Point-to-plane normal equations at pose (R_GI, p_GI); see `VoxelMap`."""
        pts_I = as_points(points_I, "points_I").astype(np.float64)
        R, t = as_pose(R_GI, p_GI)
        prm = params or self.params
        o_I = np.zeros(3) if origin_I is None else np.asarray(origin_I, np.float64).reshape(3)
        m = len(pts_I)
        out = empty_normal_equations(m)
        if m == 0:
            return out
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # non-finite points are rejected
            rows = [point_to_plane_rows(self, pts_I[s:s + _QUERY_CHUNK], R, t, o_I, prm)
                    for s in range(0, m, _QUERY_CHUNK)]
        cat = {key: np.concatenate([r[key] for r in rows]) for key in rows[0]}
        v = cat["valid"]
        H, e, w = cat["H"][v], cat["e"][v], cat["w"][v]
        out.A = (H * w[:, None]).T @ H
        out.b = H.T @ (w * e)
        out.n_inliers = int(v.sum())
        out.sq_sum = float(np.sum(w * e * e))
        out.rejected = {r: int(np.sum(cat["reason"] == i + 1)) for i, r in enumerate(REJECT_REASONS)}
        if debug:
            out.valid, out.residual_m, out.normal_G = v, cat["e"], cat["n"]
            out.plane_d_m, out.weight = cat["d"], np.where(v, cat["w"], 0.0)
        return out


def plane_fit(nbrs: np.ndarray):
    """Closed-form-equivalent plane fit of (M, k, 3) patches: centroid, eigenvalues (ascending) and
    the unit eigenvector of the smallest eigenvalue of the covariance (1/k) sum (q-c)(q-c)^T, f64."""
    q = nbrs.astype(np.float64)
    c = q.mean(axis=1)
    d = q - c[:, None, :]
    cov = np.einsum("mki,mkj->mij", d, d) / q.shape[1]
    lam, vec = np.linalg.eigh(cov)
    return c, lam, vec[:, :, 0]


def point_to_plane_rows(vmap: NumpyVoxelMap, p_I: np.ndarray, R: np.ndarray, t: np.ndarray,
                        o_I: np.ndarray, prm: UpdateParams) -> dict:
    """Per-point association, plane, residual, Jacobian row and weight (reference of the kernel)."""
    m = len(p_I)
    # 1. transform to the world frame
    p_G = p_I @ R.T + t
    # 2. kNN over the searched voxels
    d2, nb = vmap._knn64(p_G, prm.k, prm.neighbours)
    reason = np.zeros(m, np.int32)
    reason[~(d2[:, -1] <= prm.max_knn_dist_m ** 2)] = 1      # also catches inf (fewer than k)
    # 3. plane fit (centroid + covariance, smallest eigenvector) with degeneracy rejection
    nb_safe = np.where(np.isfinite(nb), nb, 0.0)
    c, lam, n = plane_fit(nb_safe)
    degenerate = (lam[:, 2] <= 1e-12) | (lam[:, 1] < prm.min_eig_ratio * lam[:, 2])
    reason[(reason == 0) & degenerate] = 2
    dist_pl = np.abs(np.einsum("mkj,mj->mk", nb_safe.astype(np.float64) - c[:, None, :], n))
    flat_bad = (lam[:, 0] > prm.max_eig_ratio * lam[:, 1]) | (dist_pl.max(axis=1) > prm.plane_max_dist_m)
    reason[(reason == 0) & flat_bad] = 3
    # orient the normal towards the sensor position p_GI (deterministic sign)
    n = np.where((np.einsum("mj,mj->m", t[None, :] - c, n) < 0.0)[:, None], -n, n)
    d = -np.einsum("mj,mj->m", n, c)
    # 4. residual, eq. (12): e = u^T (p_G - q) with u = n, q = c
    e = np.einsum("mj,mj->m", n, p_G) + d
    reason[(reason == 0) & (np.abs(e) > prm.max_residual_m)] = 4
    # 5. noise, eq. (15): sigma^2 = F_p Sigma_n F_p^T, F_p = n^T R_GI, Sigma_n = range + bearing
    w = point_weights(p_I, o_I, R, n, prm)
    if prm.robust_c > 0.0:  # Cauchy IRLS weight at the current iterate (same formula as the kernel)
        w = w / (1.0 + e * e * w / (prm.robust_c * prm.robust_c))
    # 6. Jacobian row (Appendix D, right perturbation): [-n^T R [p_I]x, n^T] = [p_I x (R^T n), n]
    H = np.concatenate([np.cross(p_I, n @ R), n], axis=1)
    valid = reason == 0
    e = np.where((reason == 1) | (reason == 2) | (reason == 3), np.nan, e)
    return {"valid": valid, "reason": reason, "H": H, "e": e, "w": w, "n": n, "d": d}


def point_weights(p_I: np.ndarray, o_I: np.ndarray, R: np.ndarray, n: np.ndarray, prm: UpdateParams):
    """w = 1/sigma_j^2 (1/m^2), eq. (15) with Sigma_n = s_r^2 b b^T + (rho s_b)^2 (I - b b^T).

    b is the unit beam direction from the LiDAR origin o_I, rho the range; with c = n . (R b):
    sigma_j^2 = s_r^2 c^2 + (rho s_b)^2 (1 - c^2). Near-normal incidence is dominated by range
    noise, grazing incidence by the beam footprint (bearing noise times range). sigma_j^2 is
    floored at SIGMA2_FLOOR_FRAC * s_r^2 so a zero bearing noise cannot give infinite weights.
    """
    ray = p_I - o_I[None, :]
    rho = np.linalg.norm(ray, axis=1)
    b = ray / np.maximum(rho, 1e-9)[:, None]
    cos = np.einsum("mj,mj->m", n, b @ R.T)
    cos2 = np.where(rho > 1e-9, np.minimum(cos * cos, 1.0), 1.0)
    sig2 = prm.range_noise_m ** 2 * cos2 + (rho * prm.bearing_noise_rad) ** 2 * (1.0 - cos2)
    return 1.0 / np.maximum(sig2, SIGMA2_FLOOR_FRAC * prm.range_noise_m ** 2)
