"""Real geometry: nuScenes HDL-32E keyframes (../shared/data/nuscenes_lidar_keyframes_0_19).

Each scan i is registered to the map of scans 0..i-1 (inserted at their reference poses) by
Gauss-Newton on the fused pass (dx = -A^-1 b, right perturbation), starting from the reference pose
perturbed by 0.5 m and 2 deg (random directions, seeded).

What the data allows us to assert (investigated in benchmarks/bench_nuscenes.py, which prints the
tables):
- the poses are the LiDAR frame: at the reference pose a scan already overlays the map to a few cm;
- convergence: from the perturbed start, the registration reaches the optimum it reaches from the
  reference pose itself (within 1 cm and 0.05 deg) on at least 90 % of the frames;
- accuracy vs the reference horizontally: position and yaw agree to a few cm / tenths of a degree.
- The reference height is not usable as is: nuScenes localisation is 2-D (ego z is always 0,
  nuscenes-devkit issues #721, #963) while this road has a grade of ~0.5 deg. Measured without any
  registration: the road plane right around the car, fitted in each scan's own frame, lies
  1.83 m +- 1 cm below the sensor in every clean scan, yet the reference relative pose puts the
  next sensor position 1.4-6 cm (median 3.2) higher above that plane than the next scan measures.
  Through the map of earlier scans this adds up to the 2-11 cm height offset of the scan-to-map
  optimum. Checked: the scan-to-scan registration's height offset equals this road-plane
  prediction to a few mm, and against the reference with its height made road-consistent
  (`road_corrected_poses`) the scan-to-map height error is a few mm and the 3-D error meets 5 cm /
  0.2 deg on most frames.
- Not the cause (bench_nuscenes.py): the plane fit (knn 5/8/10, plane_max_dist 0.05/0.1/0.2 all
  give a -7 cm median offset), deskew (points are in firing order, so times follow from the azimuth,
  but the clouds are evidently motion-compensated already: deskewing them with the reference twist
  raises the median residual at the optimum from 3.5 to 3.9 cm, the opposite sign to 3.6 cm), a
  lever arm between pose frame and LiDAR (a fitted offset explains nothing: 3.1 -> 3.0 cm rms).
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


# ---- road plane and the road-consistent reference ---------------------------------------------

# A road fit is clean when its inliers spread less than 1 cm and the sensor height above it is within
# 2 cm of the median over the scans; others (turns, crown or curb in the band) are not used.
CLEAN_PLANE_STD_M = 0.010
CLEAN_HEIGHT_TOL_M = 0.02


def road_plane(P: np.ndarray, half_width_m: float = 2.0):
    """Road plane right around the car in the scan's own frame (|x| < half_width, 4 < |y| < 15 m,
    LiDAR y forward): (unit normal pointing up, sensor height above the plane m, inlier std m).
    Trimmed least squares started at the height histogram's mode."""
    P = P.astype(np.float64)
    sel = P[(np.abs(P[:, 0]) < half_width_m) & (np.abs(P[:, 1]) > 4.0) & (np.abs(P[:, 1]) < 15.0)
            & (P[:, 2] < -1.0) & (P[:, 2] > -2.6)]
    h, edges = np.histogram(sel[:, 2], bins=np.arange(-2.6, -1.0, 0.02))
    n, c = np.array([0.0, 0.0, 1.0]), -(edges[np.argmax(h)] + 0.01)
    for thr in (0.15, 0.1, 0.06, 0.04, 0.04):
        inl = sel[np.abs(sel @ n + c) < thr]
        m = inl.mean(0)
        n = np.linalg.svd(inl - m, full_matrices=False)[2][2]
        n = -n if n[2] < 0 else n
        c = -n @ m
    return n, c, float(np.std(inl @ n + c))


def height_mismatch(pose_a, pose_b, plane_a, plane_b) -> float:
    """Height of sensor b above road plane a according to the poses, minus b's own measured height (m)."""
    (Ra, pa), (_, pb) = pose_a, pose_b
    n, c, _ = plane_a
    return float(n @ (Ra.T @ (pb - pa)) + c - plane_b[1])


def clean_step(plane_a, plane_b, h_median: float) -> bool:
    return all(pl[2] < CLEAN_PLANE_STD_M and abs(pl[1] - h_median) < CLEAN_HEIGHT_TOL_M for pl in (plane_a, plane_b))


def road_corrected_poses(poses, planes):
    """The reference with its height made road-consistent: each clean step k -> k+1 is moved along
    road k's normal by minus its height mismatch (later poses follow). Returns (poses', number of
    leading frames reached by clean steps only)."""
    out, shift, n_ok, clean_so_far = [poses[0]], np.zeros(3), 1, True
    h_med = float(np.median([pl[1] for pl in planes]))
    for k in range(len(poses) - 1):
        clean = clean_step(planes[k], planes[k + 1], h_med)
        if clean:
            mism = height_mismatch(poses[k], poses[k + 1], planes[k], planes[k + 1])
            shift = shift - mism * (poses[k][0] @ planes[k][0])
        clean_so_far = clean_so_far and clean
        n_ok += int(clean_so_far)
        out.append((poses[k + 1][0], poses[k + 1][1] + shift))
    return out, n_ok


@pytest.fixture(scope="module")
def planes(scans):
    return [road_plane(s) for s in scans]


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


def test_reference_height_disagrees_with_the_road(planes):
    """No registration involved: the sensor height above the road, measured in each scan's own frame,
    is constant over the clean fits, while the reference relative poses climb away from the road."""
    poses = [read_pose(i) for i in range(N_SCANS)]
    h_med = float(np.median([pl[1] for pl in planes]))
    clean = [k for k in range(N_SCANS - 1) if clean_step(planes[k], planes[k + 1], h_med)]
    assert len(clean) >= 8                              # most scans see the same road 1.83 m below
    h = np.array([planes[k][1] for k in clean])
    assert np.std(h) < 0.01
    mism = np.array([height_mismatch(poses[k], poses[k + 1], planes[k], planes[k + 1]) for k in clean])
    assert np.mean(mism > 0.01) >= 0.8 and np.median(mism) > 0.02      # the reference does not


def test_registration_height_matches_the_road_geometry(ti_cpu, scans, planes):
    """Scan i registered to scan i-1 alone (at the reference) moves along the road normal by what the
    road planes predict (minus the reference's height mismatch), to within 1.5 cm on every clean step."""
    cfg = config()
    poses = [read_pose(i) for i in range(N_SCANS)]
    diffs, shifts = [], []
    h_med = float(np.median([pl[1] for pl in planes]))
    for k in range(N_SCANS - 1):
        if not clean_step(planes[k], planes[k + 1], h_med):
            continue
        vmap = VoxelMap(cfg.map, cfg.lidar)
        (Ra, pa), (R, p) = poses[k], poses[k + 1]
        vmap.insert(scans[k] @ Ra.T + pa, pa)
        _, p_reg = register(vmap, voxel_downsample(scans[k + 1], 0.5), R, p)
        shift = float((Ra @ planes[k][0]) @ (p_reg - p))
        diffs.append(shift + height_mismatch(poses[k], poses[k + 1], planes[k], planes[k + 1]))
        shifts.append(shift)
    diffs = np.abs(diffs)
    print(f"\nscan-to-scan height vs road prediction ({len(diffs)} clean steps): median |diff| "
          f"{np.median(diffs) * 100:.2f} cm, max {diffs.max() * 100:.2f} cm; "
          f"median shift {np.median(shifts) * 100:.2f} cm")
    assert np.median(np.abs(shifts)) > 0.015          # there is an offset to explain
    assert diffs.max() < 0.015 and np.median(diffs) < 0.006


def test_3d_accuracy_against_the_road_corrected_reference(ti_cpu, scans, planes):
    """Scan-to-map as above against the reference with road-consistent heights, on the frames reached
    by clean road fits: within 5 cm and 0.2 deg in 3-D on most frames, heights to ~1 cm."""
    cfg = config()
    poses, n_ok = road_corrected_poses([read_pose(i) for i in range(N_SCANS)], planes)
    assert n_ok >= 8
    vmap = VoxelMap(cfg.map, cfg.lidar)
    rng = np.random.default_rng(2024)
    vmap.insert(scans[0] @ poses[0][0].T + poses[0][1], poses[0][1])
    rows = []
    for i in range(1, n_ok):
        R, p = poses[i]
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        R_reg, p_reg = register(vmap, voxel_downsample(scans[i], 0.5),
                                R @ exp_so3(axis / np.linalg.norm(axis) * np.deg2rad(2.0)),
                                p + shift / np.linalg.norm(shift) * 0.5)
        rows.append([np.linalg.norm(p_reg - p), np.rad2deg(np.linalg.norm(log_so3(R.T @ R_reg))), p_reg[2] - p[2]])
        vmap.insert(scans[i] @ R.T + p, p)
    e = np.array(rows)
    within = (e[:, 0] < 0.05) & (e[:, 1] < 0.2)
    print(f"\nvs road-corrected reference ({len(e)} frames): 3-D median {np.median(e[:, 0]) * 100:.1f} cm, "
          f"p95 {np.percentile(e[:, 0], 95) * 100:.1f} cm; rot median {np.median(e[:, 1]):.3f} deg; "
          f"|z| max {np.abs(e[:, 2]).max() * 100:.2f} cm; within 5 cm / 0.2 deg {within.sum()}/{len(e)}")
    assert np.mean(within) >= 0.7
    assert np.abs(e[:, 2]).max() < 0.015 and np.median(e[:, 0]) < 0.04
