"""map.resolution auto (r2live_ti/map/resolution.py): the planar-patch radius, the dense/sparse rule,
the fixed/explicit/model fallbacks, and the value the pipeline records and uses."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from r2live_ti.config import Config, load_config, replace
from r2live_ti.map.resolution import (MapResolution, apply_resolution, model_class, planar_patch_radius,
                                      resolve_map_resolution)

NUSCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes_lidar_keyframes_0_19"
ROOM_LO = np.array([-8.0, -5.0, -1.2])
ROOM_HI = np.array([9.0, 6.0, 2.3])


def _ray_box(d: np.ndarray) -> np.ndarray:
    """Distance from the origin (inside the room) along unit rows d to the walls."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, ROOM_HI / d, ROOM_LO / d)
    return np.where(np.abs(d) < 1e-12, np.inf, t).min(axis=1)


def _scan(az: np.ndarray, el: np.ndarray, rng, noise_m=0.01) -> np.ndarray:
    d = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    r = _ray_box(d) + rng.normal(size=len(d)) * noise_m
    return (r[:, None] * d).astype(np.float32)


def dense_scan(rng, n=24_000):
    """Avia-like: n points in a 70 x 77 deg field of view."""
    return _scan(rng.uniform(-0.61, 0.61, n), rng.uniform(-0.67, 0.67, n), rng)


def sparse_scan(rng, n=3000):
    """The synthetic spinning scans of tests/test_estimator.py: n points over 360 x 50 deg."""
    return _scan(rng.uniform(0, 2 * np.pi, n), np.deg2rad(rng.uniform(-25.0, 25.0, n)), rng)


def test_patch_radius_of_a_grid_is_its_diagonal():
    # square grid of spacing s on a plane 6 m away: the 5th neighbour sits at s*sqrt(2) and the
    # point with its 4 edge neighbours and that one spans the plane
    s = 0.05
    u, v = np.meshgrid(np.arange(-60, 61) * s, np.arange(-60, 61) * s)
    P = np.c_[u.ravel(), v.ravel(), np.full(u.size, 6.0)]
    assert planar_patch_radius(P, knn=5) == pytest.approx(s * np.sqrt(2), rel=1e-6)


@pytest.mark.parametrize("gap", [0.2, 0.3])
def test_patch_radius_of_rings_is_the_ring_gap(gap):
    # scan lines 'gap' apart, points every 5 cm along each: the first neighbours are collinear, the
    # neighbourhood spans a plane once the adjacent line enters, at about the gap
    x = np.arange(-200, 201) * 0.05
    rows = [np.c_[x, np.full(x.size, i * gap), np.full(x.size, 8.0)] for i in range(-10, 11)]
    r = planar_patch_radius(np.vstack(rows), knn=5)
    assert gap * (1 - 1e-9) <= r <= 1.15 * gap
    assert r > 2 * 0.05 * np.sqrt(2)          # much more than the along-line spacing


def test_same_room_dense_picks_fine_sparse_picks_coarse():
    rng = np.random.default_rng(0)
    cfg = Config()
    dense = [dense_scan(rng) for _ in range(3)]
    sparse = [sparse_scan(rng) for _ in range(3)]
    fine = resolve_map_resolution(cfg, dense, {})
    coarse = resolve_map_resolution(cfg, sparse, {})
    assert (fine.choice, fine.basis) == ("fine", "measured")
    assert fine.voxel_size_m == cfg.map.fine_voxel_size_m < cfg.map.voxel_size_m
    assert fine.max_knn_dist_m == cfg.map.fine_knn_dist_m
    assert fine.capacity_voxels == cfg.map.fine_capacity_voxels
    assert fine.patch_radius_m <= cfg.map.auto_max_patch_m < coarse.patch_radius_m
    assert (coarse.choice, coarse.voxel_size_m, coarse.max_knn_dist_m, coarse.capacity_voxels) == \
        ("coarse", cfg.map.voxel_size_m, cfg.lidar.max_knn_dist_m, cfg.map.capacity_voxels)
    assert len(fine.patch_radius_per_scan_m) == 3
    # deterministic: the sample is seeded
    assert resolve_map_resolution(cfg, dense, {}).patch_radius_per_scan_m == fine.patch_radius_per_scan_m
    # a model name does not override a measurement
    assert resolve_map_resolution(cfg, sparse, {"lidar": {"model": "avia"}}).choice == "coarse"


def test_only_the_first_probe_scans_count():
    rng = np.random.default_rng(1)
    cfg = replace(Config(), map={"auto_probe_scans": 2})
    scans = [dense_scan(rng), dense_scan(rng)] + [sparse_scan(rng) for _ in range(5)]
    res = resolve_map_resolution(cfg, scans, {})
    assert res.choice == "fine" and len(res.patch_radius_per_scan_m) == 2


def test_fixed_and_explicit_voxel_size_are_kept():
    rng = np.random.default_rng(2)
    dense = [dense_scan(rng)]
    fixed = resolve_map_resolution(replace(Config(), map={"resolution": "fixed"}), dense, {})
    assert (fixed.choice, fixed.voxel_size_m, fixed.max_knn_dist_m) == ("fixed", 0.5, 1.0)
    explicit = resolve_map_resolution(replace(Config(), map={"voxel_size_m": 0.3}), dense, {})
    assert (explicit.mode, explicit.voxel_size_m, explicit.patch_radius_m) == ("fixed", 0.3, None)
    preset = load_config(Path(__file__).resolve().parents[1] / "configs" / "solid_state_indoor.yaml")
    sparse = resolve_map_resolution(preset, [sparse_scan(rng)], {})
    assert (sparse.choice, sparse.voxel_size_m, sparse.max_knn_dist_m) == ("fixed", 0.25, 0.5)


def test_model_name_decides_only_without_measurable_scans():
    cfg = Config()
    few = [np.zeros((10, 3), np.float32) + 1.0]      # too few points to measure
    assert model_class("Avia") == "fine" and model_class("livox_mid360") == "fine"
    # a scan where no point has a planar neighbourhood (one straight line): radius inf, JSON-safe None
    line = np.c_[np.arange(500) * 0.01, np.zeros(500), np.full(500, 3.0)]
    inf = resolve_map_resolution(cfg, [line], {})
    assert inf.choice == "coarse" and np.isinf(inf.patch_radius_m)
    assert json.loads(json.dumps(inf.as_dict(), allow_nan=False))["patch_radius_m"] is None
    assert model_class("velodyne32") == "coarse" and model_class("") is None
    r = resolve_map_resolution(cfg, few, {"lidar": {"model": "avia"}})
    assert (r.choice, r.basis, r.voxel_size_m) == ("fine", "lidar_model", cfg.map.fine_voxel_size_m)
    assert resolve_map_resolution(cfg, [], {"lidar": {"model": "velodyne32"}}).choice == "coarse"
    hint = resolve_map_resolution(replace(Config(), lidar={"model": "mid70"}), [], {})
    assert (hint.choice, hint.lidar_model) == ("fine", "mid70")
    none = resolve_map_resolution(cfg, [], {})
    assert (none.choice, none.basis, none.voxel_size_m) == ("coarse", "default", cfg.map.voxel_size_m)


def test_apply_resolution_gives_a_valid_fixed_config():
    cfg = Config()
    res = MapResolution("auto", "fine", 0.25, 0.5, 400_000, "measured")
    out = apply_resolution(cfg, res)
    assert (out.map.resolution, out.map.voxel_size_m, out.map.capacity_voxels, out.lidar.max_knn_dist_m) == \
        ("fixed", 0.25, 400_000, 0.5)
    assert out.map.points_per_voxel == cfg.map.points_per_voxel and out.lidar.knn == cfg.lidar.knn
    # the fixed result resolves to itself (the written config reproduces the run)
    again = resolve_map_resolution(out, [dense_scan(np.random.default_rng(3))], {})
    assert (again.mode, again.voxel_size_m, again.max_knn_dist_m) == ("fixed", 0.25, 0.5)


def test_the_suites_sparse_scans_resolve_coarse():
    # the query scans of the tests built for the 0.5 m map (they fail with 0.25 m as the default)
    from test_estimator import make_scan
    from test_lidar_model import room_points
    from test_lidar_update_kernel import room_scene

    cfg = Config()
    scans = {"test_estimator": [make_scan(0.0, np.random.default_rng(k))[0] for k in range(3)],
             "test_lidar_model": [room_points(np.random.default_rng(31 + k), 300) - np.float32([0.5, -0.3, 1.4])
                                  for k in range(3)],
             "test_lidar_update_kernel": [room_scene(np.random.default_rng(11 + k), 8000) - np.float32([0.5, -0.7, 1.2])
                                          for k in range(3)]}
    for name, s in scans.items():
        res = resolve_map_resolution(cfg, s, {})
        assert (res.choice, res.voxel_size_m) == ("coarse", cfg.map.voxel_size_m), name


@pytest.mark.skipif(not (NUSCENES / "clouds" / "0.pcd").is_file(),
                    reason=f"nuScenes keyframes not found at {NUSCENES} (shared data beside the repo)")
@pytest.mark.parametrize("first", [0, 5, 10, 15])
def test_nuscenes_32_beam_scans_resolve_coarse(first):
    from test_map_nuscenes import read_pcd

    scans = []
    for i in range(first, first + Config().map.auto_probe_scans):
        P = read_pcd(NUSCENES / "clouds" / f"{i}.pcd")
        scans.append(P[np.isfinite(P).all(axis=1)])            # as recorded, ego points included
    res = resolve_map_resolution(Config(), scans, {})
    assert res.choice == "coarse" and res.voxel_size_m == 0.5
    assert res.patch_radius_m > Config().map.auto_max_patch_m


@pytest.mark.slow
def test_pipeline_uses_records_and_writes_the_resolved_map(demo_recording, tmp_path):
    from r2live_ti.pipeline import run

    cfg = replace(Config(), output={"write_map": False, "report_html": False})
    res = run(demo_recording, tmp_path / "auto", cfg, use_camera=False)
    mr = res.report["map_resolution"]
    assert (mr["mode"], mr["choice"], mr["basis"]) == ("auto", "fine", "measured")   # simulated Avia
    assert mr["voxel_size_m"] == cfg.map.fine_voxel_size_m and mr["max_knn_dist_m"] == cfg.map.fine_knn_dist_m
    assert len(mr["patch_radius_per_scan_m"]) == cfg.map.auto_probe_scans
    assert json.loads((tmp_path / "auto" / "report.json").read_text())["map_resolution"] == mr
    written = load_config(tmp_path / "auto" / "config.yaml")
    assert (written.map.resolution, written.map.voxel_size_m, written.lidar.max_knn_dist_m,
            written.map.capacity_voxels) == ("fixed", 0.25, 0.5, cfg.map.fine_capacity_voxels)
    assert "map.resolution auto: fine" in (tmp_path / "auto" / "config.yaml").read_text().splitlines()[-1]
    assert res.report["accuracy"]["ate_rmse_m"] < 0.1                     # it still tracks
    fixed = run(demo_recording, tmp_path / "fixed", replace(cfg, map={"resolution": "fixed"}), use_camera=False)
    assert fixed.report["map_resolution"]["voxel_size_m"] == 0.5
    assert yaml.safe_load((tmp_path / "fixed" / "config.yaml").read_text())["map"]["voxel_size_m"] == 0.5
