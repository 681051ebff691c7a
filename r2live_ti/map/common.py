"""Host-side pieces shared by the Taichi and NumPy voxel-map backends (NumPy only, no Taichi).

Both backends store the same content for the same calls, because every decision that is not a
per-point kernel computation is taken here, in NumPy, identically for both:

- voxel keys: k = floor(p / voxel_size_m) in float64 (points are float32), int32 per axis, packed
  into one int64 (21 bits per axis, offset 2^20) for sorting; points whose key does not fit
  (|k| >= 2^20 voxels) or that are not finite are dropped and counted;
- insertion order: points are grouped by voxel with a stable sort on the packed key, so voxels are
  processed in ascending packed-key order and points inside a voxel in their input order;
- capacity policy (`plan_room`): before a batch touching U voxels is inserted, when
  live + U > LOAD_EVICT * capacity the voxels farthest from the sensor are evicted until
  live + U <= LOAD_TARGET * capacity (farthest first, ties by ascending packed key); new voxels are
  refused once live reaches LOAD_HARD * capacity (their points are counted as dropped).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..config import LidarConfig, MapConfig
from ..errors import ConfigError

KEY_BITS = 21
KEY_OFFSET = 1 << (KEY_BITS - 1)
KEY_LIMIT = KEY_OFFSET - 1  # |key| must stay below this on every axis

LOAD_EVICT = 0.7   # live + U above this fraction of capacity -> evict farthest first
LOAD_TARGET = 0.6  # ... down to this fraction
LOAD_HARD = 0.8    # never more live voxels than this; the Taichi table rebuilds above it

# Search order of the neighbour voxels: own voxel first, then the face neighbours; the 27-set
# continues with the remaining 20 in lexicographic order. Ties in kNN keep the earlier candidate.
NEIGHBOURS_7 = np.array([[0, 0, 0], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]],
                        dtype=np.int32)
_REST = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
         if (i, j, k) not in {tuple(r) for r in NEIGHBOURS_7.tolist()}]
NEIGHBOURS_27 = np.concatenate([NEIGHBOURS_7, np.array(_REST, dtype=np.int32)])

SIGMA2_FLOOR_FRAC = 0.01  # sigma_j^2 >= this * range_noise_m^2 (weights capped at 100 / s_r^2)

# Why a point did not contribute: fewer than k neighbours within max_knn_dist_m in the searched
# voxels; a collinear (or point-like) patch; a patch that is not a plane; residual over the gate.
REJECT_REASONS = ("few_neighbours", "degenerate", "not_planar", "gated")


@dataclass(frozen=True)
class UpdateParams:
    """Everything the fused LiDAR pass needs besides the points and the pose (units in names)."""
    voxel_size_m: float
    neighbours: int
    k: int
    max_knn_dist_m: float
    plane_max_dist_m: float
    min_eig_ratio: float
    max_eig_ratio: float
    range_noise_m: float
    bearing_noise_rad: float
    max_residual_m: float
    robust_c: float = 0.0   # Cauchy scale in sigmas of eq. (15); 0 = plain least squares
    robust_from_iteration: int = 1   # ESIKF iteration (1-based) from which LidarPlaneModel applies it

    @classmethod
    def from_config(cls, map_cfg: MapConfig, lidar_cfg: LidarConfig) -> "UpdateParams":
        if lidar_cfg.range_noise_m <= 0.0:
            raise ConfigError("lidar.range_noise_m must be > 0: it sets the point weights 1/sigma^2 of "
                              "eq. (15); use e.g. 0.02")
        return cls(voxel_size_m=float(map_cfg.voxel_size_m), neighbours=int(map_cfg.knn_neighbours),
                   k=int(lidar_cfg.knn), max_knn_dist_m=float(lidar_cfg.max_knn_dist_m),
                   plane_max_dist_m=float(lidar_cfg.plane_max_dist_m),
                   min_eig_ratio=float(map_cfg.plane_min_eig_ratio),
                   max_eig_ratio=float(map_cfg.plane_max_eig_ratio),
                   range_noise_m=float(lidar_cfg.range_noise_m),
                   bearing_noise_rad=float(lidar_cfg.bearing_noise_rad),
                   max_residual_m=float(lidar_cfg.max_residual_m),
                   robust_c=float(lidar_cfg.robust_cauchy_c),
                   robust_from_iteration=int(lidar_cfg.robust_from_iteration))

    def replace(self, **kw) -> "UpdateParams":
        return dataclasses.replace(self, **kw)


@dataclass
class LidarNormalEquations:
    """Point-to-plane normal equations of one fused pass (common.md convention).

    A = sum w H^T H (6x6, columns [dr_GI, dp_GI]), b = sum w H^T e (6,), with e = n.p_G + d (m),
    H = [-n^T R_GI [p_I]x, n^T] and w = 1/sigma_j^2 (1/m^2, eq. 15). A Gauss-Newton step is
    dx = -A^-1 b, applied as R_GI Exp(dx[:3]), p_GI + dx[3:].
    """
    A: np.ndarray
    b: np.ndarray
    n_inliers: int
    sq_sum: float              # sum w e^2 (dimensionless, chi-square-like)
    n_queried: int
    rejected: dict = field(default_factory=dict)   # reason -> count (REJECT_REASONS)
    # Per-point debug arrays (only with debug=True; None otherwise), length n_queried:
    valid: np.ndarray | None = None        # bool, the point contributed
    residual_m: np.ndarray | None = None   # e (m), nan where no plane was fitted
    normal_G: np.ndarray | None = None     # (M, 3) plane normal, oriented towards p_GI
    plane_d_m: np.ndarray | None = None    # plane offset d (n.x + d = 0)
    weight: np.ndarray | None = None       # w = 1/sigma^2 (1/m^2)


def empty_normal_equations(n_queried: int) -> LidarNormalEquations:
    return LidarNormalEquations(A=np.zeros((6, 6)), b=np.zeros(6), n_inliers=0, sq_sum=0.0,
                                n_queried=n_queried, rejected={r: 0 for r in REJECT_REASONS})


def as_points(points, name: str = "points") -> np.ndarray:
    """(N, 3) float32 C-contiguous copy/view; raises ValueError on a wrong shape."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def as_pose(R_GI, p_GI) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R_GI, dtype=np.float64).reshape(3, 3)
    p = np.asarray(p_GI, dtype=np.float64).reshape(3)
    return np.ascontiguousarray(R), np.ascontiguousarray(p)


def voxel_keys(points: np.ndarray, voxel_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """int32 voxel keys (N, 3) and a mask of points that are finite and inside the key range.
    Column-wise (NumPy's (N, 3) axis reductions are ~30x slower): |k| < KEY_LIMIT is False for nan
    and inf, so one comparison covers both tests."""
    with np.errstate(invalid="ignore"):
        k = np.floor(np.asarray(points).astype(np.float64) / float(voxel_size_m))
    inside = np.abs(k) < KEY_LIMIT
    ok = inside[:, 0] & inside[:, 1] & inside[:, 2]
    if not ok.all():
        k[~ok] = 0
    return k.astype(np.int32), ok


def _key_order(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(stable order, sorted linear keys) of int32 keys (N >= 1, 3) in ascending packed-key order:
    the keys re-packed relative to their minimum in mixed radix (the same lexicographic order),
    the index in the low bits, so the composite values are unique and a plain sort gives the
    stable order. None when the composite does not fit in 62 bits."""
    n = keys.shape[0]
    cols = [keys[:, a].astype(np.int64) for a in range(3)]
    lo = [int(c.min()) for c in cols]
    ext = [int(c.max()) - m + 1 for c, m in zip(cols, lo)]
    ibits = max(1, int(n - 1).bit_length())
    if ext[0] * ext[1] * ext[2] >= (1 << (62 - ibits)):
        return None
    comp = ((cols[0] - lo[0]) * ext[1] + (cols[1] - lo[1])) * ext[2] + (cols[2] - lo[2])
    comp <<= ibits
    comp |= np.arange(n, dtype=np.int64)
    comp.sort()
    return comp & ((1 << ibits) - 1), comp >> ibits


def _sorted_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(stable order by packed key, the sorted keys as int64 values that differ exactly where the
    voxel changes): `_key_order`, or the stable argsort of the packed keys when the keys are
    spread too far apart for it."""
    out = _key_order(keys) if keys.shape[0] else None
    if out is not None:
        return out
    packed = pack_keys(keys)
    order = np.argsort(packed, kind="stable")
    return order, packed[order]


def stable_key_order(keys: np.ndarray) -> np.ndarray:
    """np.argsort(pack_keys(keys), kind="stable") for int32 keys (N, 3), several times faster."""
    return _sorted_keys(keys)[0]


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """Pack int32 keys (..., 3) into sortable int64 (21 bits per axis)."""
    k = keys.astype(np.int64) + KEY_OFFSET
    return (k[..., 0] << (2 * KEY_BITS)) | (k[..., 1] << KEY_BITS) | k[..., 2]


def unpack_keys(packed: np.ndarray) -> np.ndarray:
    mask = (1 << KEY_BITS) - 1
    packed = np.asarray(packed, dtype=np.int64)
    out = np.stack([(packed >> (2 * KEY_BITS)) & mask, (packed >> KEY_BITS) & mask, packed & mask], axis=-1)
    return (out - KEY_OFFSET).astype(np.int32)


@dataclass
class InsertBatch:
    """Points grouped by voxel: voxel u owns points[offsets[u]:offsets[u+1]] (input order)."""
    points: np.ndarray    # (P, 3) f32, sorted by voxel
    keys: np.ndarray      # (U, 3) int32, ascending packed order
    packed: np.ndarray    # (U,) int64
    offsets: np.ndarray   # (U + 1,) int32
    n_invalid: int        # points dropped as non-finite / out of key range


def group_by_voxel(points_G: np.ndarray, voxel_size_m: float) -> InsertBatch:
    """Points grouped by voxel in ascending packed-key order, input order inside a voxel (module
    docstring); non-finite / out-of-range points dropped and counted. The insert path of every
    frame in both backends."""
    pts = as_points(points_G, "points_G")
    keys, ok = voxel_keys(pts, voxel_size_m)
    n_invalid = 0
    if not ok.all():
        n_invalid = int(len(ok) - np.count_nonzero(ok))
        pts, keys = pts[ok], keys[ok]
    order, lin = _sorted_keys(keys)
    new = np.empty(len(lin), bool)
    if len(lin):
        new[0] = True
        np.not_equal(lin[1:], lin[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    ukeys = keys.take(order[starts], axis=0)      # take: ~10x faster than fancy indexing of (N, 3)
    offsets = np.empty(len(starts) + 1, np.int32)
    offsets[:-1], offsets[-1] = starts, len(lin)
    return InsertBatch(points=pts.take(order, axis=0), keys=ukeys, packed=pack_keys(ukeys),
                       offsets=offsets, n_invalid=n_invalid)


def voxel_centre_dist(keys: np.ndarray, voxel_size_m: float, sensor_p_G: np.ndarray) -> np.ndarray:
    """Distance (m, f64) from each voxel centre to the sensor."""
    centres = (keys.astype(np.float64) + 0.5) * float(voxel_size_m)
    return np.linalg.norm(centres - np.asarray(sensor_p_G, dtype=np.float64).reshape(1, 3), axis=1)


def plan_room(live_packed: np.ndarray, n_batch_voxels: int, capacity: int, voxel_size_m: float,
              sensor_p_G: np.ndarray) -> np.ndarray:
    """Packed keys of the live voxels to evict (farthest first) before inserting a batch."""
    live = len(live_packed)
    if live + n_batch_voxels <= LOAD_EVICT * capacity or live == 0:
        return np.zeros(0, dtype=np.int64)
    keep = max(0, int(LOAD_TARGET * capacity) - n_batch_voxels)
    n_evict = live - min(keep, live)
    if n_evict <= 0:
        return np.zeros(0, dtype=np.int64)
    dist = voxel_centre_dist(unpack_keys(live_packed), voxel_size_m, sensor_p_G)
    order = np.lexsort((live_packed, -dist))  # farthest first, ties by ascending key
    return live_packed[order[:n_evict]]


def hard_limit(capacity: int) -> int:
    return int(LOAD_HARD * capacity)
