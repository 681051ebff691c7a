"""Automatic odometry-map resolution (`map.resolution: auto`), chosen once from the first scans.

A fine map (0.25 m voxels, 0.5 m neighbour radius) fits dense solid-state scans better (simulated
building, 350 m: ATE 0.068 vs 0.163 m at 0.5 m), but a sparse spinning LiDAR loses a third of its
plane fits with it (nuScenes HDL-32E: 705 vs > 1000 inliers), because its rings lie farther apart
than the fine neighbour radius can bridge. The choice therefore follows the measured point spacing:

- planar-patch radius of one scan: for a seeded sample of its points, the distance to the nearest
  neighbour (in the same scan) from which the neighbourhood spans a plane, i.e. with at least
  `lidar.knn` neighbours and lambda_mid >= PLANE_SPREAD * lambda_max of their scatter (m). Along a
  ring of a spinning LiDAR the first neighbours are collinear, so the radius is about the ring gap
  at the point's range; on a dense solid-state pattern it is about the point spacing.
- median over the sampled points of each of the first `map.auto_probe_scans` scans, then the
  median over the scans.
- fine when that radius is at most `map.auto_max_patch_m`, else the configured (coarse) values.
  Measured (raw scans, benchmarks/bench_resolution.py measure): simulated Avia building 0.062-0.066 m,
  tunnel 0.062-0.069, demo 0.036-0.037; simulated 1800-column 32-ring LiDAR indoors 0.038-0.073 m;
  nuScenes HDL-32E keyframes 0.26-0.43 m (median of 5 consecutive 0.32-0.40); the 3000-point
  synthetic scans of tests/test_estimator.py 0.41-0.43 m. The default threshold 0.15 m sits a
  factor 2 from both sides.
- when no scan can be measured (too few points), the LiDAR model name of the calibration or of
  `lidar.model` decides (solid-state Livox names fine, anything else coarse).

The fine values keep the neighbour radius at twice the voxel edge, as the coarse defaults do
(1.0 m at 0.5 m). NumPy + SciPy only (no Taichi): cheap, runs once before the map is allocated.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from ..config import Config, MapConfig, replace

log = logging.getLogger(__name__)

PLANE_SPREAD = 0.1        # lambda_mid / lambda_max of a neighbourhood that spans a plane (-)
MAX_NEIGHBOURS = 32       # neighbours examined per sampled point (beyond: radius = inf)
SAMPLE_POINTS = 1500      # points sampled per scan (seeded)
MIN_SCAN_POINTS = 100     # scans with fewer valid points are not measured
MIN_RANGE_M = 0.5         # points closer than this to the sensor are not measured (m)
DENSE_MODELS = ("avia", "mid40", "mid70", "mid360", "horizon", "tele", "hap", "livox")


@dataclass(frozen=True)
class MapResolution:
    """The resolved odometry-map resolution and why (recorded in report.json)."""

    mode: str                    # "auto" or "fixed" (map.resolution, or fixed by an explicit voxel_size_m)
    choice: str                  # "fine", "coarse" or "fixed"
    voxel_size_m: float          # resolved map.voxel_size_m (m)
    max_knn_dist_m: float        # resolved lidar.max_knn_dist_m (m)
    capacity_voxels: int         # resolved map.capacity_voxels (voxels)
    basis: str                   # "measured", "lidar_model", "default" or "config"
    patch_radius_m: float | None = None          # median planar-patch radius over the probed scans (m)
    patch_radius_per_scan_m: tuple = ()          # per probed scan (m)
    threshold_m: float | None = None             # map.auto_max_patch_m (m)
    lidar_model: str = ""
    reason: str = ""

    def as_dict(self) -> dict:
        """Plain JSON-safe dict (a radius of inf, no planar neighbourhood at all, becomes None)."""
        d = dataclasses.asdict(self)
        fin = lambda x: float(x) if x is not None and np.isfinite(x) else None  # noqa: E731
        d["patch_radius_m"] = fin(self.patch_radius_m)
        d["patch_radius_per_scan_m"] = [fin(x) for x in self.patch_radius_per_scan_m]
        return d


def planar_patch_radius(points_xyz: np.ndarray, knn: int = 5, seed: int = 0,
                        sample: int = SAMPLE_POINTS) -> float | None:
    """Median planar-patch radius (m) of one scan (sensor frame), or None with too few points.

    For each sampled point: the distance to its j-th nearest neighbour for the smallest j >= knn
    whose neighbourhood (the point and its j nearest) has lambda_mid >= PLANE_SPREAD * lambda_max;
    inf when none of the first MAX_NEIGHBOURS does.
    """
    from scipy.spatial import cKDTree  # noqa: PLC0415

    P = np.asarray(points_xyz, np.float64).reshape(-1, 3)
    P = P[np.isfinite(P).all(axis=1)]
    P = P[np.linalg.norm(P, axis=1) > MIN_RANGE_M]
    if len(P) < max(MIN_SCAN_POINTS, knn + 2):
        return None
    m = min(MAX_NEIGHBOURS, len(P) - 1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(P), min(sample, len(P)), replace=False)
    dist, nb = cKDTree(P).query(P[idx], k=m + 1)       # column 0 is the point itself
    X = P[nb]                                          # (S, m+1, 3)
    # running sums give the scatter of every prefix 0..j in one pass (1. sums, 2. eigenvalues)
    s1 = np.cumsum(X, axis=1)
    s2 = np.cumsum(X[:, :, :, None] * X[:, :, None, :], axis=1)
    radius = np.full(len(idx), np.inf)
    for j in range(knn, m + 1):
        n = j + 1
        C = s2[:, j] - s1[:, j, :, None] * s1[:, j, None, :] / n
        lam = np.linalg.eigvalsh(C)
        hit = (lam[:, 1] >= PLANE_SPREAD * lam[:, 2]) & np.isinf(radius)
        radius[hit] = dist[hit, j]
    return float(np.median(radius))


def model_class(model: str) -> str | None:
    """"fine" for dense solid-state (Livox) model names, "coarse" for other named models, None when empty."""
    name = (model or "").strip().lower()
    if not name:
        return None
    return "fine" if any(name.startswith(d) for d in DENSE_MODELS) else "coarse"


def is_auto(map_cfg: MapConfig) -> bool:
    """Whether the resolution is chosen from the data: map.resolution auto and map.voxel_size_m left
    at its default (an explicit voxel size is used as given)."""
    return map_cfg.resolution == "auto" and map_cfg.voxel_size_m == MapConfig().voxel_size_m


def resolve_map_resolution(cfg: Config, scans=(), calibration: dict | None = None) -> MapResolution:
    """Choose the odometry-map resolution for `cfg` from the first scans (sensor-frame (N,3) arrays
    or LidarScan records) and the calibration's "lidar" "model". See the module docstring."""
    mc, lc = cfg.map, cfg.lidar
    model = str(lc.model or ((calibration or {}).get("lidar") or {}).get("model", "") or "")
    fixed = dict(voxel_size_m=float(mc.voxel_size_m), max_knn_dist_m=float(lc.max_knn_dist_m),
                 capacity_voxels=int(mc.capacity_voxels), lidar_model=model)
    if not is_auto(mc):
        reason = ("map.resolution: fixed" if mc.resolution == "fixed" else
                  f"map.voxel_size_m set to {mc.voxel_size_m:g} m (not the default): used as given")
        return MapResolution("fixed", "fixed", basis="config", reason=reason, **fixed)
    radii = []
    for k, s in enumerate(list(scans)[: mc.auto_probe_scans]):
        r = planar_patch_radius(getattr(s, "points_xyz", s), knn=lc.knn, seed=k)
        if r is not None:
            radii.append(r)
    if radii:
        rad = float(np.median(radii))
        choice, basis = ("fine" if rad <= mc.auto_max_patch_m else "coarse"), "measured"
        reason = (f"planar-patch radius {rad:.3f} m over {len(radii)} scans "
                  f"{'<=' if choice == 'fine' else '>'} map.auto_max_patch_m {mc.auto_max_patch_m:g} m")
    else:
        rad, cls = None, model_class(model)
        choice, basis = (cls, "lidar_model") if cls else ("coarse", "default")
        reason = (f"no scan to measure; LiDAR model {model!r}" if cls else "no scan to measure and no LiDAR model: the coarse values")
    vals = fixed if choice == "coarse" else dict(fixed, voxel_size_m=float(mc.fine_voxel_size_m),
                                                 max_knn_dist_m=float(mc.fine_knn_dist_m),
                                                 capacity_voxels=int(mc.fine_capacity_voxels))
    return MapResolution("auto", choice, basis=basis, patch_radius_m=rad, patch_radius_per_scan_m=tuple(radii),
                         threshold_m=float(mc.auto_max_patch_m), reason=reason, **vals)


def apply_resolution(cfg: Config, res: MapResolution) -> Config:
    """`cfg` with the resolved voxel size, capacity and neighbour radius, and map.resolution fixed
    (so the written config reproduces the run)."""
    return replace(cfg, map={"resolution": "fixed", "voxel_size_m": res.voxel_size_m,
                             "capacity_voxels": res.capacity_voxels},
                   lidar={"max_knn_dist_m": res.max_knn_dist_m})


__all__ = ["MapResolution", "is_auto", "planar_patch_radius", "model_class", "resolve_map_resolution", "apply_resolution"]
