"""VoxelMap: the odometry map facade (Taichi kernels, or the NumPy reference with backend="numpy").

The facade is the only owner of the map's device storage. It keeps points in voxels of edge
`map.voxel_size_m` (up to `map.points_per_voxel` each, iVox-style fixed slots), answers kNN over the
query's voxel and its 7 (or 27) neighbours, and runs the fused LiDAR pass that returns the
point-to-plane normal equations of common.md (A = sum w H^T H, b = sum w H^T e, w = 1/sigma^2 of
eq. 15, times the Cauchy IRLS factor 1 / (1 + e^2 / (c sigma)^2) when lidar.robust_cauchy_c = c > 0)
with one device round trip per call.

Policies (identical in both backends, see map/common.py and kernels/voxel_hash.py):
- Insertion downsamples: a point is skipped when it lies within `map.insert_min_dist_m` of a point
  already stored in its voxel, or when the voxel is full (first come, first kept; points of one
  batch are taken voxel by voxel in ascending key order and in input order inside a voxel, so the
  stored content is a deterministic function of the inputs).
- Capacity is bounded by `map.capacity_voxels`: `evict_far` drops voxels farther than
  `map.evict_radius_m`; before an insert that would pass load factor 0.7 the farthest voxels are
  evicted first (down to 0.6); past 0.8 new voxels are refused and counted. Device memory is
  allocated once: a voxel pool of `capacity_voxels` x `points_per_voxel` f32 points (48 MB at the
  defaults) and a hash table of 2^ceil(log2(2 capacity)) 16-byte slots (8 MB). The table marks
  evicted slots as tombstones (reused by later claims) and is rebuilt (the live voxels re-hashed
  in pool order, no host round trip) when live + tombstones + batch would pass half its slots.
- kNN ranks candidates by f32 squared distance (the points are f32), ties keep the earlier
  candidate (own voxel first, then the face neighbours -x, +x, -y, +y, -z, +z, then the rest).
- The fused pass visits the points sorted by their map voxel at the first call's pose (cached
  while the same scan is passed again, as the ESIKF does on every iteration) and resolves a
  voxel's 7-neighbourhood once per run of points in it (the sort saved 15-30 % of the pass on
  the CPU, the cached neighbourhood ~12-15 % more: 13.8 -> 11.7 ms CPU for 20k points of a
  yawed scan, one thread, loaded machine). Sums are f64 partials over fixed chunks, added in
  chunk order: repeatable bit for bit.
- Backends: Taichi cpu and cuda; vulkan needs a device with shaderFloat64; metal has no f64 and
  is not supported (use backend="numpy" there).
"""
from __future__ import annotations

import logging

import numpy as np

from ..config import LidarConfig, MapConfig
from ..errors import ConfigError, RuntimeBackendError
from .common import (LOAD_EVICT, REJECT_REASONS, SIGMA2_FLOOR_FRAC, LidarNormalEquations, UpdateParams,
                     as_points, as_pose, empty_normal_equations, group_by_voxel, hard_limit, pack_keys,
                     plan_room, stable_key_order, unpack_keys, voxel_keys)
from .reference import NumpyVoxelMap

log = logging.getLogger(__name__)

BACKENDS = ("taichi", "numpy")


class VoxelMap:
    """Odometry voxel map. Units: metres; points float32 (N, 3); poses float64.

    - `insert(points_G, sensor_p_G) -> int`: store world-frame points (downsampled); returns how
      many were stored. `sensor_p_G` (3,) drives farthest-first eviction when the table is full.
    - `lidar_normal_equations(points_I, R_GI, p_GI, *, origin_I=None, debug=False)`: the fused pass
      (transform, kNN, plane fit, residual eq. 12, Jacobian row, weight eq. 15, reduction).
      `origin_I` is the LiDAR origin in the IMU frame (p_IL; default 0) used for the beam
      direction and range of the noise model.
    - `knn(queries_G, k) -> (dist_m (M, k) f64 inf-padded, points (M, k, 3) f32 nan-padded)`.
    - `evict_far(sensor_p_G) -> int`, `clear()`, `points() -> (N, 3) f32`, `num_voxels`,
      `num_points`, `stats` (syncs, evictions, evicted_voxels, rebuilds, load_factor, inserted,
      dropped_full, dropped_invalid).
    """

    def __init__(self, map_cfg: MapConfig, lidar_cfg: LidarConfig, backend: str = "taichi"):
        if backend not in BACKENDS:
            raise ConfigError(f"unknown voxel-map backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        self.backend = backend
        if backend == "numpy":
            self._impl = NumpyVoxelMap(map_cfg, lidar_cfg)
        else:
            self._impl = TaichiVoxelMap(map_cfg, lidar_cfg)

    @property
    def params(self) -> UpdateParams:
        return self._impl.params

    @property
    def stats(self) -> dict:
        return self._impl.stats

    @property
    def num_voxels(self) -> int:
        return self._impl.num_voxels

    @property
    def num_points(self) -> int:
        return self._impl.num_points

    def insert(self, points_G: np.ndarray, sensor_p_G: np.ndarray) -> int:
        return self._impl.insert(points_G, sensor_p_G)

    def lidar_normal_equations(self, points_I: np.ndarray, R_GI: np.ndarray, p_GI: np.ndarray, *,
                               origin_I: np.ndarray | None = None, debug: bool = False,
                               params: UpdateParams | None = None) -> LidarNormalEquations:
        return self._impl.lidar_normal_equations(points_I, R_GI, p_GI, origin_I=origin_I,
                                                 debug=debug, params=params)

    def knn(self, queries_G: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if not 1 <= int(k) <= 16:
            raise ValueError(f"k must be in 1..16, got {k}")
        return self._impl.knn(queries_G, int(k))

    def points(self) -> np.ndarray:
        return self._impl.points()

    def evict_far(self, sensor_p_G: np.ndarray) -> int:
        return self._impl.evict_far(sensor_p_G)

    def clear(self) -> None:
        self._impl.clear()

    def voxel_contents(self) -> dict[int, np.ndarray]:
        """{packed voxel key: (count, 3) f32 points in slot order} (tests and debugging)."""
        return self._impl.voxel_contents()


def _require_taichi():
    from .. import runtime  # noqa: PLC0415

    if runtime.current_arch() is None:
        raise RuntimeBackendError("VoxelMap(backend='taichi') needs Taichi initialised: call "
                                  "r2live_ti.runtime.init('cpu') first (or use backend='numpy')")


REBUILD_TABLE_FRAC = 0.5  # rebuild the hash table when live + tombstones + batch > this * slots
CPU_CHUNKS = 1024         # reduction chunks of the fused pass on the CPU (one task each, block_dim=1,
                          # handed out dynamically by Taichi's thread pool). Per-thread CPU time
                          # (/proc schedstat, 2 threads, 20k points) shows both workers doing about half
                          # the work (4-4.5 ms each) for 64, 254, 500, 1000 or 2000 chunks alike; the
                          # one-thread-like wall times (wall = CPU sum) came from the two workers taking
                          # turns on one core while other processes held the other
GPU_POINTS_PER_CHUNK = 4  # ... and points per chunk (thread) on GPUs


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


class TaichiVoxelMap:
    """Voxel map on Taichi ndarrays (kernels/voxel_hash.py, kernels/lidar_update.py).

    Owns every device array of the map; they are allocated once here (the chunk partials grow
    geometrically) and passed to the kernels, so no call allocates device memory. Per-call inputs
    and the small results travel as NumPy arrays (zero-copy on the CPU backend).
    """

    backend = "taichi"

    def __init__(self, map_cfg: MapConfig, lidar_cfg: LidarConfig):
        _require_taichi()
        import taichi as ti  # noqa: PLC0415 - only the Taichi backend needs it

        from .. import kernels  # noqa: PLC0415
        from .. import runtime  # noqa: PLC0415

        self._ti, self._vh, self._lu = ti, kernels.voxel_hash, kernels.lidar_update
        self.map_cfg, self.lidar_cfg = map_cfg, lidar_cfg
        self.params = UpdateParams.from_config(map_cfg, lidar_cfg)
        self.capacity = C = int(map_cfg.capacity_voxels)
        self.n_slots = N = int(map_cfg.points_per_voxel)
        self.table_size = T = _next_pow2(2 * C)
        self._tmask = T - 1
        self._gpu = runtime.current_arch() != "cpu"
        i32, f32, f64 = ti.i32, ti.f32, ti.f64
        self._tab = ti.ndarray(i32, (T, 4))
        # the point pool as (C * N,) 3-vectors: the kNN loop reads two rows per step (kernels/voxel_hash.py)
        self._pcount, self._ppts, self._pkey = (ti.ndarray(i32, (C,)), ti.Vector.ndarray(3, f32, (C * N,)),
                                                ti.ndarray(i32, (C, 3)))
        self._palive, self._pmark, self._pfree = (ti.ndarray(i32, (C,)), ti.ndarray(i32, (C,)),
                                                  ti.ndarray(i32, (C,)))
        self._partial = ti.ndarray(f64, (64, self._lu.NSLOT))
        self._ctr = np.zeros(self._vh.CTR_LEN, np.int32)
        self._io = np.zeros(self._lu.IO_DBG)  # parameters in, result out (kernels/lidar_update.py IO_*)
        self._order_cache = None
        self.stats = {"syncs": 0, "evictions": 0, "evicted_voxels": 0, "rebuilds": 0, "inserted": 0,
                      "dropped_full": 0, "dropped_invalid": 0, "load_factor": 0.0, "tombstones": 0,
                      "table_slots": T}
        self.clear()

    # ---------------------------------------------------------------- storage
    def _table(self):
        return (self._tab,)

    def _sync(self, n: int = 1) -> None:
        self.stats["syncs"] += n

    def _update_stats(self) -> None:
        self.stats["load_factor"] = int(self._ctr[self._vh.C_LIVE]) / self.capacity
        self.stats["tombstones"] = int(self._ctr[self._vh.C_TOMB])

    def clear(self) -> None:
        """Remove every voxel (storage is kept)."""
        self._vh.reset_pool(self._pcount, self._palive, self._pmark, self._pfree, self._tab, self._ctr)
        self._sync()
        self._update_stats()

    @property
    def num_voxels(self) -> int:
        return int(self._ctr[self._vh.C_LIVE])

    @property
    def num_points(self) -> int:
        self._sync()
        cnt, alive = self._pcount.to_numpy(), self._palive.to_numpy()
        return int(cnt[alive == 1].sum())

    def _download(self, with_points: bool):
        self._sync()
        alive = self._palive.to_numpy() == 1
        keys = self._pkey.to_numpy()[alive]
        packed = pack_keys(keys)
        order = np.argsort(packed)
        if not with_points:
            return packed[order], None, None
        cnt = self._pcount.to_numpy()[alive][order]
        pts = self._ppts.to_numpy().reshape(self.capacity, self.n_slots, 3)[alive][order]
        return packed[order], cnt, pts

    def points(self) -> np.ndarray:
        """(N, 3) f32: all stored points, voxels in ascending packed-key order, slots in order."""
        _, cnt, pts = self._download(True)
        mask = np.arange(self.n_slots)[None, :] < cnt[:, None]
        return np.ascontiguousarray(pts[mask])

    def voxel_contents(self) -> dict[int, np.ndarray]:
        packed, cnt, pts = self._download(True)
        return {int(pk): pts[i, :cnt[i]].copy() for i, pk in enumerate(packed.tolist())}

    # ---------------------------------------------------------------- insert / evict
    def insert(self, points_G: np.ndarray, sensor_p_G: np.ndarray) -> int:
        """Insert points (world frame, m) with downsampling; returns the number stored."""
        vh = self._vh
        batch = group_by_voxel(points_G, self.params.voxel_size_m)
        self.stats["dropped_invalid"] += batch.n_invalid
        n_batch = len(batch.packed)
        if n_batch == 0:
            return 0
        # 1. capacity: farthest-first eviction, the same plan as the reference backend
        if self.num_voxels + n_batch > LOAD_EVICT * self.capacity:
            evict = plan_room(self._download(False)[0], n_batch, self.capacity,
                              self.params.voxel_size_m, sensor_p_G)
            if len(evict):
                self._evict_keys(unpack_keys(evict))
        # 2. tombstones: re-hash the live voxels when the table gets crowded
        used = self.num_voxels + int(self._ctr[vh.C_TOMB])
        if used + n_batch > REBUILD_TABLE_FRAC * self.table_size:
            self._rebuild()
        # 3. claim voxels (serial, ascending keys) and fill points (parallel over voxels)
        slot_of = np.empty(n_batch, np.int32)
        vh.insert_batch(*self._table(), self._pcount, self._ppts, self._pkey, self._palive, self._pfree,
                        batch.points, batch.keys, batch.offsets, slot_of, self._ctr, self._tmask,
                        self.n_slots, hard_limit(self.capacity), float(self.map_cfg.insert_min_dist_m) ** 2)
        self._sync()
        inserted = int(self._ctr[vh.C_INSERTED])
        self.stats["inserted"] += inserted
        self.stats["dropped_full"] += int(self._ctr[vh.C_DROPPED])
        self._update_stats()
        return inserted

    def _rebuild(self) -> None:
        self._vh.rebuild_table(*self._table(), self._pkey, self._palive, self._ctr, self._tmask)
        self._sync()
        self.stats["rebuilds"] += 1
        log.debug("voxel hash table rebuilt: %d live voxels", self.num_voxels)

    def _evict_marked(self) -> int:
        vh = self._vh
        n = int(self._ctr[vh.C_EVICTED])
        if n:
            vh.evict_marked(*self._table(), self._pcount, self._pkey, self._palive, self._pmark,
                            self._pfree, self._ctr, self._tmask)
            self._sync()
            self.stats["evictions"] += 1
            self.stats["evicted_voxels"] += n
        self._update_stats()
        return n

    def _evict_keys(self, keys: np.ndarray) -> int:
        self._vh.mark_keys(*self._table(), self._pmark, self._ctr,
                           np.ascontiguousarray(keys, dtype=np.int32), self._tmask)
        self._sync()
        return self._evict_marked()

    def evict_far(self, sensor_p_G: np.ndarray) -> int:
        """Evict voxels whose centre is farther than evict_radius_m from the sensor; returns #evicted."""
        s = np.asarray(sensor_p_G, dtype=np.float64).reshape(3)
        self._vh.mark_far(self._pkey, self._palive, self._pmark, self._ctr, self.params.voxel_size_m,
                          float(s[0]), float(s[1]), float(s[2]), float(self.map_cfg.evict_radius_m))
        self._sync()
        return self._evict_marked()

    # ---------------------------------------------------------------- queries
    def knn(self, queries_G: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest stored points over the query voxel and its neighbours (exact in that set)."""
        q = as_points(queries_G, "queries_G")
        dist, pts = np.empty((len(q), k)), np.empty((len(q), k, 3), np.float32)
        if len(q):
            self._vh.knn_query(*self._table(), self._pcount, self._ppts, q, dist, pts, self._tmask,
                               self.n_slots, self.params.voxel_size_m, k, self.params.neighbours)
            self._sync()
        return dist, pts

    def _chunks(self, m: int) -> tuple[int, int]:
        n_chunks = -(-m // GPU_POINTS_PER_CHUNK) if self._gpu else min(CPU_CHUNKS, max(1, -(-m // 16)))
        chunk = -(-m // n_chunks)
        n_chunks = -(-m // chunk)
        if n_chunks > self._partial.shape[0]:  # geometric growth of the partial sums
            self._partial = self._ti.ndarray(self._ti.f64, (_next_pow2(n_chunks), self._lu.NSLOT))
        return n_chunks, chunk

    def _fill_prm(self, a: np.ndarray, R: np.ndarray, t: np.ndarray, o: np.ndarray, prm: UpdateParams) -> np.ndarray:
        """The pass parameters (kernels/lidar_update.py P_*) written into a[:PRM_LEN]; returns a."""
        lu = self._lu
        a[lu.P_R:lu.P_R + 9], a[lu.P_T:lu.P_T + 3], a[lu.P_O:lu.P_O + 3] = R.ravel(), t, o
        a[lu.P_VOXEL], a[lu.P_MAXD2], a[lu.P_PLANE] = prm.voxel_size_m, prm.max_knn_dist_m ** 2, prm.plane_max_dist_m
        a[lu.P_MINRATIO], a[lu.P_MAXRATIO] = prm.min_eig_ratio, prm.max_eig_ratio
        a[lu.P_SR2], a[lu.P_SB2] = prm.range_noise_m ** 2, prm.bearing_noise_rad ** 2
        a[lu.P_MAXRES], a[lu.P_SIGFLOOR] = prm.max_residual_m, SIGMA2_FLOOR_FRAC * prm.range_noise_m ** 2
        a[lu.P_ROBUST] = prm.robust_c
        return a

    def lidar_normal_equations(self, points_I: np.ndarray, R_GI: np.ndarray, p_GI: np.ndarray, *,
                               origin_I: np.ndarray | None = None, debug: bool = False,
                               params: UpdateParams | None = None) -> LidarNormalEquations:
        """The fused pass (one kernel launch, one round trip); see `VoxelMap`."""
        lu = self._lu
        pts = as_points(points_I, "points_I")
        R, t = as_pose(R_GI, p_GI)
        prm = params or self.params
        if prm.voxel_size_m != self.params.voxel_size_m:
            raise ConfigError("params.voxel_size_m must equal the map's voxel size")
        o = np.zeros(3) if origin_I is None else np.asarray(origin_I, np.float64).reshape(3)
        m = len(pts)
        if m == 0:
            return empty_normal_equations(0)
        n_chunks, chunk = self._chunks(m)
        sorted_pts, perm = self._voxel_order(pts, R, t)
        io = self._io if not debug else np.full(lu.IO_DBG + m * lu.DBG_LEN, np.nan)
        lu.lidar_pass(*self._table(), self._pcount, self._ppts, sorted_pts, self._fill_prm(io, R, t, o, prm),
                      self._partial, self._tmask, self.n_slots, n_chunks, chunk, prm.k, prm.neighbours, bool(debug))
        self._sync()
        out = unpack_result(io[lu.IO_RES:lu.IO_DBG], m)
        if debug:
            dbg = io[lu.IO_DBG:].reshape(m, lu.DBG_LEN)
            back = np.empty_like(dbg)
            back[perm] = dbg                      # rows back in the caller's point order
            reason = back[:, 0].astype(np.int32)
            out.valid, out.residual_m, out.normal_G = reason == 0, back[:, 1], back[:, 2:5]
            out.plane_d_m, out.weight = back[:, 5], back[:, 6]
        return out

    def _voxel_order(self, pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The points sorted by the map voxel they fall in at the pose (R, t) of the first call
        (memory locality: neighbouring queries share voxels, and the pass resolves a voxel's
        7-neighbourhood once per run of points in it) and the permutation. The ESIKF passes the
        same scan on every iteration at poses a few cm apart, so the order is cached while the
        points are unchanged (checked bit for bit against a private copy, ~10 us for 20k points).
        The order only affects speed: the per-point results do not depend on it, and the sums
        are over fixed chunks of the sorted points (repeatable for the same input)."""
        last = self._order_cache
        if (last is not None and last[0].shape == pts.shape
                and np.array_equal(last[0].view(np.int32), pts.view(np.int32))):  # bitwise: 10x faster
            return last[1], last[2]                                                # than equal_nan
        with np.errstate(invalid="ignore", over="ignore"):
            keys, _ = voxel_keys(pts.astype(np.float64) @ R.T + t, self.params.voxel_size_m)
        perm = stable_key_order(keys)
        self._order_cache = (pts.copy(), pts.take(perm, axis=0), perm)
        return self._order_cache[1], perm


_IU6 = np.triu_indices(6)
_IL6 = (_IU6[1], _IU6[0])


def unpack_result(res: np.ndarray, n_queried: int) -> LidarNormalEquations:
    """LidarNormalEquations from the kernel's result layout (kernels/lidar_update.py R_*)."""
    from ..kernels import lidar_update as lu  # noqa: PLC0415

    A = np.empty((6, 6))
    A[_IU6] = A[_IL6] = res[lu.R_A:lu.R_A + 21]
    rej = {r: int(res[lu.R_REJ + i]) for i, r in enumerate(REJECT_REASONS)}
    return LidarNormalEquations(A=A, b=res[lu.R_B:lu.R_B + 6].copy(), n_inliers=int(res[lu.R_COUNT]),
                                sq_sum=float(res[lu.R_SQ]), n_queried=n_queried, rejected=rej)
