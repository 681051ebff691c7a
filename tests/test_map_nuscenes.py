"""Real geometry: nuScenes HDL-32E keyframes (../shared/data/nuscenes_lidar_keyframes_0_19).

Each scan i is registered to the map of scans 0..i-1 (inserted at their reference poses) by
Gauss-Newton on the fused pass (dx = -A^-1 b, right perturbation), starting from the reference
pose perturbed by 0.5 m and 2 deg (random directions, seeded).

What the data allows us to assert (measured, see the printed table):
- the poses are the LiDAR frame: at the reference pose a scan already overlays the map to a few cm;
- convergence: from the perturbed start, the registration reaches the optimum it reaches from the
  reference pose itself (within 1 cm and 0.05 deg) on at least 90 % of the frames;
- accuracy vs the reference: horizontal position and yaw agree to a few cm / tenths of a degree.
  The height does not: the optimum sits 2-11 cm (median ~7 cm) below the reference on most
  frames, and the data prefers it (median |e| 2-4 cm there vs 5-7 cm at the reference). nuScenes
  ego poses come from a 2-D localisation (ego z = 0), and these keyframes cannot be deskewed (no
  point times), so a 3-D 5 cm bound against this reference is not a property of the registration.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from r2live_ti.config import Config, replace
from r2live_ti.geometry import exp_so3, log_so3
from r2live_ti.map import VoxelMap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes_lidar_keyframes_0_19"
N_SCANS = 20

pytestmark = pytest.mark.skipif(not (DATA / "clouds" / "0.pcd").is_file(),
                                reason=f"nuScenes keyframes not found at {DATA} (shared data beside the repo)")


def read_pcd(path: Path) -> np.ndarray:
    """Binary PCD v0.7 with FIELDS x y z (float32)."""
    raw = path.read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = raw[:end].decode("ascii")
    assert "FIELDS x y z" in header and "TYPE F F F" in header
    n = int(next(line for line in header.splitlines() if line.startswith("POINTS")).split()[1])
    return np.frombuffer(raw[end:end + 12 * n], dtype="<f4").reshape(n, 3)


def read_pose(i: int) -> tuple[np.ndarray, np.ndarray]:
    T = np.loadtxt(DATA / "poses" / f"{i}.txt").reshape(3, 4)
    return T[:, :3], T[:, 3]


def clean(points: np.ndarray) -> np.ndarray:
    """Drop the ego vehicle (< 3 m) and non-finite points."""
    r = np.linalg.norm(points, axis=1)
    return np.ascontiguousarray(points[(r > 3.0) & np.isfinite(points).all(axis=1)])


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """First point of each voxel, in input order (deterministic)."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


@pytest.fixture(scope="module")
def scans():
    return [clean(read_pcd(DATA / "clouds" / f"{i}.pcd")) for i in range(N_SCANS)]


def config():
    return replace(Config(), map={"capacity_voxels": 300_000})


def register(vmap, q, R, p, iters=20):
    for _ in range(iters):
        ne = vmap.lidar_normal_equations(q, R, p)
        dx = -np.linalg.solve(ne.A, ne.b)
        R, p = R @ exp_so3(dx[:3]), p + dx[3:]
        if np.abs(dx).max() < 1e-4:
            break
    return R, p


def test_parity_on_real_scans(ti_cpu, scans):
    cfg = config()
    maps = [VoxelMap(cfg.map, cfg.lidar, backend=b) for b in ("taichi", "numpy")]
    for i in range(3):
        R, p = read_pose(i)
        for m in maps:
            m.insert(scans[i] @ R.T + p, p)
    R, p = read_pose(3)
    R = R @ exp_so3(np.array([0.003, -0.002, 0.01]))
    q = voxel_downsample(scans[3], 0.5)
    a, b = (m.lidar_normal_equations(q, R, p + np.array([0.1, -0.05, 0.02])) for m in maps)
    assert a.n_inliers == b.n_inliers > 1000 and a.rejected == b.rejected
    np.testing.assert_allclose(a.A, b.A, rtol=1e-6, atol=1e-6 * np.abs(b.A).max())
    np.testing.assert_allclose(a.b, b.b, rtol=1e-6, atol=1e-6 * np.abs(b.b).max())
    np.testing.assert_array_equal(maps[0].points(), maps[1].points())


def test_scan_to_map_registration(ti_cpu, scans):
    cfg = config()
    vmap = VoxelMap(cfg.map, cfg.lidar)
    rng = np.random.default_rng(2024)
    R0, p0 = read_pose(0)
    vmap.insert(scans[0] @ R0.T + p0, p0)
    rows = []
    for i in range(1, N_SCANS):
        R, p = read_pose(i)
        q = voxel_downsample(scans[i], 0.5)
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        R_start = R @ exp_so3(axis / np.linalg.norm(axis) * np.deg2rad(2.0))
        p_start = p + shift / np.linalg.norm(shift) * 0.5
        R_opt, p_opt = register(vmap, q, R, p)            # the optimum near the reference
        R_reg, p_reg = register(vmap, q, R_start, p_start)
        yaw = np.arctan2(R_reg[1, 0], R_reg[0, 0]) - np.arctan2(R[1, 0], R[0, 0])
        rows.append([np.linalg.norm(p_reg - p), np.rad2deg(np.linalg.norm(log_so3(R.T @ R_reg))),
                     np.linalg.norm((p_reg - p)[:2]), abs(np.rad2deg(yaw)),
                     np.linalg.norm(p_reg - p_opt), np.rad2deg(np.linalg.norm(log_so3(R_opt.T @ R_reg)))])
        vmap.insert(scans[i] @ R.T + p, p)
    e = np.array(rows)
    names = ["t_3d_m", "rot_3d_deg", "t_xy_m", "yaw_deg", "t_vs_opt_m", "rot_vs_opt_deg"]
    print("\nnuScenes registration from 0.5 m / 2 deg (19 frames):")
    for j, name in enumerate(names):
        print(f"  {name:>15}: median {np.median(e[:, j]):.4f}  p95 {np.percentile(e[:, j], 95):.4f}  max {e[:, j].max():.4f}")
    print(f"  within 5 cm / 0.2 deg of the reference (3-D): {np.sum((e[:, 0] < 0.05) & (e[:, 1] < 0.2))}/19;"
          f" horizontal + yaw: {np.sum((e[:, 2] < 0.05) & (e[:, 3] < 0.2))}/19;"
          f" of the optimum: {np.sum((e[:, 4] < 0.05) & (e[:, 5] < 0.2))}/19")
    n = len(e)
    # convergence: the perturbed start reaches the registration optimum
    assert np.sum((e[:, 4] < 0.01) & (e[:, 5] < 0.05)) >= 0.9 * n
    # accuracy vs the reference in what the reference pins down (see the module docstring)
    assert np.sum((e[:, 2] < 0.10) & (e[:, 3] < 0.3)) >= 0.9 * n
    assert np.median(e[:, 2]) < 0.06 and np.median(e[:, 3]) < 0.1
    # and nothing diverges in 3-D
    assert e[:, 0].max() < 0.15 and e[:, 1].max() < 0.5
