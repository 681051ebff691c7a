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
- A 3-D-consistent reference for all 20 frames (`corrected_poses`, see its section): computed with
  Open3D and NumPy only, never with our map or kernels (so not circular). "zrp" corrects z, roll and
  pitch and keeps nuScenes' x, y, yaw; "6dof" is Open3D multiway registration. Validated by what
  neither uses: the road-height mismatch on the clean steps falls from 3.3 cm (median) to 0.2 cm,
  the road normal stays as consistent as with nuScenes, and the point-to-plane residual between
  scans 4-6 apart (held out) falls from 7.6 cm to 2.4 (zrp) / 1.5 cm (6dof). The 6dof result also
  moves nuScenes x / y by up to 5 / 9 cm and yaw by up to 0.27 deg: the reference is off
  horizontally by a few cm too. Against it the perturbed-start registration is within 5 cm /
  0.2 deg on 19/19 frames (zrp: 13/19, its remaining error is horizontal).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import open3d as o3d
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


# ---- a 3-D-consistent reference from Open3D (independent of our kernels) ----------------------
#
# Two corrections of the nuScenes poses, both computed with Open3D (voxel downsampling, normals,
# nearest-neighbour correspondences, ICP, pose graph) and NumPy least squares: nothing of r2live_ti's
# map or kernels is involved, so evaluating our registration against them is not circular.
# - "zrp": only what a 2-D localisation does not measure is corrected. The nuScenes LiDAR positions
#   lie in one plane to ~1 cm rms (ego z = 0 in the map), tilted 2.2 deg from scan 0's axes; that
#   plane defines a level frame. In it, z, roll and pitch of scans 1..19 are solved jointly by
#   Gauss-Newton on the point-to-plane distances between every pair of scans up to 3 apart (Open3D
#   correspondences, Huber weights), with x, y and yaw kept at nuScenes' values.
# - "6dof": Open3D multiway registration: point-to-plane ICP (Tukey) for the edges i -> i+1, i+2,
#   i+3 from the nuScenes relative poses, information matrices from the correspondences, and
#   Open3D's Levenberg-Marquardt pose-graph optimisation; scan 0 fixed.
# Both use only target points whose neighbourhood is planar (not the ring lines of the sparse
# 32-beam scans, whose normals are undefined). Scan 0 keeps its nuScenes pose in both.

O3D_VOXEL_M = 0.25            # Open3D downsampling
O3D_NORMAL_RADIUS_M = 1.0     # neighbourhood for normals / planarity (max 30 points)
O3D_MAX_SKIP = 3              # pairs / edges between scans up to 3 apart
CORRECTED_VARIANTS = ("zrp", "6dof")


@functools.lru_cache(maxsize=1)
def o3d_clouds() -> tuple:
    """Open3D clouds of the cleaned scans (own frame) with normals, and per point whether its
    neighbourhood is planar (smallest covariance eigenvalue < 5 % of the middle one, middle > 5 %
    of the largest), and a nearest-neighbour index (Open3D core NNS) per cloud."""
    clouds, planar, index = [], [], []
    for i in range(N_SCANS):
        P = clean(read_pcd(DATA / "clouds" / f"{i}.pcd")).astype(np.float64)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)).voxel_down_sample(O3D_VOXEL_M)
        pc.estimate_covariances(o3d.geometry.KDTreeSearchParamHybrid(radius=O3D_NORMAL_RADIUS_M, max_nn=30))
        w, U = np.linalg.eigh(np.asarray(pc.covariances))
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(U[:, :, 0]))
        clouds.append(pc)
        planar.append((w[:, 0] < 0.05 * w[:, 1]) & (w[:, 1] > 0.05 * w[:, 2]))
        index.append(o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(pc.points))))
        index[-1].knn_index()
    return tuple(clouds), tuple(planar), tuple(index)


def level_rotation(poses) -> np.ndarray:
    """R_L0: scan-0 vectors -> a level frame whose z is the normal of the plane through the reference
    LiDAR positions (the nuScenes map's vertical, as its ego z is always 0)."""
    P = np.array([p for _, p in poses])
    n = np.linalg.svd(P - P.mean(axis=0))[2][2]
    n = n if n[2] > 0 else -n
    v = np.cross(n, [0.0, 0.0, 1.0])
    return exp_so3(v / np.linalg.norm(v) * np.arcsin(np.linalg.norm(v)))


def yaw_rad(R: np.ndarray) -> float:
    """Heading of R (z-y-x Euler yaw)."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pair_normal_equations(i, j, Rs, ps, max_dist_m, huber_m, H, g):
    """Point-to-plane terms of source scan i against target scan j (nearest neighbours by Open3D), with
    world-frame left perturbations (dr, dp) of both poses, added to H, g. Returns (sum w r^2, count)."""
    clouds, planar, index = o3d_clouds()
    x = np.asarray(clouds[i].points) @ Rs[i].T + ps[i]               # source in the world
    nearest, d2 = index[j].knn_search(o3d.core.Tensor((x - ps[j]) @ Rs[j]), 1)
    nearest, d2 = nearest.numpy()[:, 0], d2.numpy()[:, 0]
    keep = (d2 < max_dist_m ** 2) & planar[j][nearest]
    x, nearest = x[keep], nearest[keep]
    q = np.asarray(clouds[j].points)[nearest] @ Rs[j].T + ps[j]
    n = np.asarray(clouds[j].normals)[nearest] @ Rs[j].T
    r = np.einsum("ij,ij->i", n, x - q)                        # signed distance to j's plane (m)
    w = np.minimum(1.0, huber_m / np.maximum(np.abs(r), 1e-12))
    nx = np.cross(n, x)
    J = np.hstack([-nx, n, nx, -n])                           # d r / d (dr_i, dp_i, dr_j, dp_j)
    idx = np.r_[6 * i:6 * i + 6, 6 * j:6 * j + 6]
    H[np.ix_(idx, idx)] += (J * w[:, None]).T @ J
    g[idx] += (J * w[:, None]).T @ r
    return float(np.sum(w * r * r)), len(r)


def refine_zrp(poses, schedule=((0.5, 3), (0.3, 3), (0.2, 40)), huber_m=0.05):
    """Variant "zrp": joint Gauss-Newton over z, roll, pitch of scans 1..n-1 in the level frame
    (x, y, yaw held at the input's), on the point-to-plane distances of all pairs up to O3D_MAX_SKIP
    apart. schedule: (correspondence distance m, max iterations) stages; a stage ends early once the
    step is below 0.5 mm and 1e-3 deg. Returns poses in scan 0's frame."""
    R_L0 = level_rotation(poses)
    Rs, ps = [R_L0 @ R for R, _ in poses], [R_L0 @ p for _, p in poses]
    yaw0 = [yaw_rad(R) for R in Rs]
    n = len(poses)
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= O3D_MAX_SKIP]
    free = np.array([6 * k + f for k in range(1, n) for f in (0, 1, 5)])      # dr_x, dr_y, dp_z
    for max_dist_m, iters in schedule:
        for _ in range(iters):
            H, g = np.zeros((6 * n, 6 * n)), np.zeros(6 * n)
            for i, j in pairs:
                _pair_normal_equations(i, j, Rs, ps, max_dist_m, huber_m, H, g)
            dx = np.zeros(6 * n)
            dx[free] = -np.linalg.solve(H[np.ix_(free, free)], g[free])
            for k in range(1, n):
                d = dx[6 * k:6 * k + 6]
                R = exp_so3(d[:3]) @ Rs[k]
                Rs[k], ps[k] = _rot_z(yaw0[k] - yaw_rad(R)) @ R, ps[k] + d[3:]   # keep the yaw exactly
            D = dx.reshape(n, 6)
            if np.abs(D[:, 3:]).max() < 5e-4 and np.rad2deg(np.abs(D[:, :3]).max()) < 1e-3:
                break
    return [(R_L0.T @ R, R_L0.T @ p) for R, p in zip(Rs, ps)]


def pose_graph_6dof(poses):
    """Variant "6dof": Open3D multiway registration (point-to-plane ICP edges i -> i+1..i+3 from the
    input relative poses, planar target points only; LM pose-graph optimisation, scan 0 fixed)."""
    reg = o3d.pipelines.registration
    clouds, planar, _ = o3d_clouds()
    targets = [pc.select_by_index(np.flatnonzero(m)) for pc, m in zip(clouds, planar)]
    T = [np.vstack([np.c_[R, p], [0.0, 0.0, 0.0, 1.0]]) for R, p in poses]
    graph = reg.PoseGraph()
    for Ti in T:
        graph.nodes.append(reg.PoseGraphNode(Ti.copy()))
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=0.1))
    crit = reg.ICPConvergenceCriteria(1e-9, 1e-9, 50)
    for i in range(len(T)):
        for j in range(i + 1, min(i + 1 + O3D_MAX_SKIP, len(T))):
            r = reg.registration_icp(clouds[j], targets[i], 0.5, np.linalg.inv(T[i]) @ T[j], est, crit)
            r = reg.registration_icp(clouds[j], targets[i], 0.2, r.transformation, est, crit)
            info = reg.get_information_matrix_from_point_clouds(clouds[j], targets[i], 0.2, r.transformation)
            graph.edges.append(reg.PoseGraphEdge(j, i, r.transformation, info, uncertain=j - i > 1))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=0.2, edge_prune_threshold=0.25,
                                          preference_loop_closure=1.0, reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    T0_inv = np.linalg.inv(graph.nodes[0].pose)
    return [((T0_inv @ nd.pose)[:3, :3], (T0_inv @ nd.pose)[:3, 3]) for nd in graph.nodes]


@functools.lru_cache(maxsize=None)
def corrected_poses(variant: str) -> tuple:
    """The 3-D-consistent reference for all N_SCANS frames (see the section comment): "zrp" or
    "6dof". Computed once per process (~15-25 s each on 2 cores)."""
    poses = [read_pose(i) for i in range(N_SCANS)]
    if variant == "zrp":
        return tuple(refine_zrp(poses))
    if variant == "6dof":
        return tuple(pose_graph_6dof(poses))
    raise ValueError(f"unknown corrected reference {variant!r}; use one of {CORRECTED_VARIANTS}")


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


def register_from_perturbed_start(scans, poses, n_frames, with_optimum=True):
    """Scan i registered to the map of scans 0..i-1 inserted at `poses`, from poses[i] perturbed by
    0.5 m / 2 deg (seeded) and, with_optimum, from poses[i] itself. Rows: |dp| m, rotation deg and
    height error m (vs poses[i]), then |dp| m, rotation deg between the two optima (NaN without)."""
    cfg = config()
    vmap = VoxelMap(cfg.map, cfg.lidar)
    rng = np.random.default_rng(2024)
    vmap.insert(scans[0] @ poses[0][0].T + poses[0][1], poses[0][1])
    rows = []
    for i in range(1, n_frames):
        R, p = poses[i]
        q = voxel_downsample(scans[i], 0.5)
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        R_reg, p_reg = register(vmap, q, R @ exp_so3(axis / np.linalg.norm(axis) * np.deg2rad(2.0)),
                                p + shift / np.linalg.norm(shift) * 0.5)
        R_opt, p_opt = register(vmap, q, R, p) if with_optimum else (np.full((3, 3), np.nan), np.full(3, np.nan))
        rows.append([np.linalg.norm(p_reg - p), np.rad2deg(np.linalg.norm(log_so3(R.T @ R_reg))), p_reg[2] - p[2],
                     np.linalg.norm(p_reg - p_opt),
                     np.rad2deg(np.linalg.norm(log_so3(R_opt.T @ R_reg))) if with_optimum else np.nan])
        vmap.insert(scans[i] @ R.T + p, p)
    return np.array(rows)


def test_3d_accuracy_against_the_road_corrected_reference(ti_cpu, scans, planes):
    """Scan-to-map as above against the reference with road-consistent heights, on the frames reached
    by clean road fits: within 5 cm and 0.2 deg in 3-D on most frames, heights to ~1 cm."""
    poses, n_ok = road_corrected_poses([read_pose(i) for i in range(N_SCANS)], planes)
    assert n_ok >= 8
    e = register_from_perturbed_start(scans, poses, n_ok, with_optimum=False)
    within = (e[:, 0] < 0.05) & (e[:, 1] < 0.2)
    print(f"\nvs road-corrected reference ({len(e)} frames): 3-D median {np.median(e[:, 0]) * 100:.1f} cm, "
          f"p95 {np.percentile(e[:, 0], 95) * 100:.1f} cm; rot median {np.median(e[:, 1]):.3f} deg; "
          f"|z| max {np.abs(e[:, 2]).max() * 100:.2f} cm; within 5 cm / 0.2 deg {within.sum()}/{len(e)}")
    assert np.mean(within) >= 0.7
    assert np.abs(e[:, 2]).max() < 0.015 and np.median(e[:, 0]) < 0.04


# ---- against the 3-D-consistent (Open3D) reference -------------------------------------------

def level_frame_moves(poses, ref):
    """Per frame, how far `poses` moved from `ref` in the level frame of `ref`:
    columns (x, y, z) m and rotation-vector (x, y, z) deg of R R_ref^T (z = yaw)."""
    R_L0 = level_rotation(ref)
    return np.array([np.r_[R_L0 @ (p - p0), np.rad2deg(log_so3(R_L0 @ R @ R0.T @ R_L0.T))]
                     for (R, p), (R0, p0) in zip(poses, ref)])


@pytest.mark.slow
@pytest.mark.parametrize("variant", CORRECTED_VARIANTS)
def test_corrected_reference_agrees_with_the_road(planes, variant):
    """No r2live_ti registration involved. Measured (Dec 2026): on the 10 clean steps the height
    mismatch is 0.21 / 0.63 cm (median / max) for zrp and 0.22 / 0.56 cm for 6dof, against
    3.25 / 6.19 cm for the nuScenes poses; the road normal carried into scan 0's frame changes by a
    median 0.06 deg per clean step with all three (roll and pitch stay road-consistent). Both move
    scan 19 down ~0.5 m in the level frame; 6dof also moves x / y by up to 5 / 9 cm and yaw by up
    to 0.27 deg. The height they build up over frames 0-10 stays within 2.3 cm (zrp) / 2.1 cm (6dof)
    of `road_corrected_poses` (a chain of road-plane fits, 33 cm of correction by frame 10)."""
    ref = [read_pose(i) for i in range(N_SCANS)]
    poses = corrected_poses(variant)
    h_med = float(np.median([pl[1] for pl in planes]))
    clean = [k for k in range(N_SCANS - 1) if clean_step(planes[k], planes[k + 1], h_med)]
    assert len(clean) >= 8
    mism = np.abs([height_mismatch(poses[k], poses[k + 1], planes[k], planes[k + 1]) for k in clean])
    assert mism.max() < 0.01 and np.median(mism) < 0.005
    step_deg = [np.rad2deg(np.arccos(np.clip((poses[k][0] @ planes[k][0]) @ (poses[k + 1][0] @ planes[k + 1][0]),
                                             -1.0, 1.0))) for k in clean]
    assert np.median(step_deg) < 0.1 and max(step_deg) < 0.3
    moves = level_frame_moves(poses, ref)
    assert np.abs(moves[0]).max() < 1e-9                            # scan 0 is the gauge
    if variant == "zrp":                                            # x, y, yaw kept by construction
        assert np.abs(moves[:, :2]).max() < 1e-9
        assert max(abs(yaw_rad(level_rotation(ref) @ R) - yaw_rad(level_rotation(ref) @ R0))
                   for (R, _), (R0, _) in zip(poses, ref)) < 1e-9
    assert moves[-1, 2] < -0.3                                      # the road descends; nuScenes is flat
    # the height built up over the clean steps matches the road-plane chain (measured max 2.3 / 2.1 cm)
    road, n_ok = road_corrected_poses(ref, planes)
    assert max(abs(p[2] - q[2]) for (_, p), (_, q) in zip(poses[:n_ok], road[:n_ok])) < 0.03


# measured within 5 cm / 0.2 deg in 3-D, of 19 (Dec 2026); the asserts allow two frames less
MEASURED_WITHIN = {"zrp": 13, "6dof": 19}


@pytest.mark.slow
@pytest.mark.parametrize("variant", CORRECTED_VARIANTS)
def test_3d_accuracy_against_the_corrected_reference(ti_cpu, scans, variant):
    """Scan-to-map from the perturbed start against the Open3D reference, all 19 frames. Measured
    (Dec 2026): zrp 13/19 within 5 cm / 0.2 deg (median 2.9 cm, p95 8.4 cm; what is left is
    horizontal: x, y, yaw are nuScenes'), 6dof 19/19 (median 0.8 cm / 0.04 deg, max 3.1 cm /
    0.13 deg); the perturbed start reaches the reference-start optimum on 19/19 with both."""
    e = register_from_perturbed_start(scans, corrected_poses(variant), N_SCANS)
    within = (e[:, 0] < 0.05) & (e[:, 1] < 0.2)
    print(f"\nvs corrected-{variant} reference ({len(e)} frames): 3-D median {np.median(e[:, 0]) * 100:.1f} cm, "
          f"p95 {np.percentile(e[:, 0], 95) * 100:.1f} cm; rot median {np.median(e[:, 1]):.3f} deg; "
          f"within 5 cm / 0.2 deg {within.sum()}/{len(e)}")
    assert within.sum() >= MEASURED_WITHIN[variant] - 2
    assert np.sum((e[:, 3] < 0.01) & (e[:, 4] < 0.05)) >= 0.9 * len(e)
    assert e[:, 0].max() < 0.15 and e[:, 1].max() < 0.5
