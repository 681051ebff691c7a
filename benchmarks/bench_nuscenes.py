"""nuScenes HDL-32E keyframes (issue 4): scan-to-map registration accuracy against the reference
poses, with and without in-sweep motion compensation, and a check of the reference itself.

    python3 benchmarks/bench_nuscenes.py [--reference nuscenes|road-corrected|corrected-zrp|corrected-6dof]
        [--ground-check] [--reference-check] [--deskew none|end|start|mid]
        [--velocity reference|estimated] [--twist-scale 1] [--knn 5] [--plane-max-dist 0.1] [--per-frame]

Data: ../shared/data/nuscenes_lidar_keyframes_0_19 (20 keyframes at 2 Hz, reference poses of the
LiDAR relative to scan 0, no per-point time, no IMU).

Procedure (as tests/test_map_nuscenes.py): scan i is registered to the map of scans 0..i-1, inserted
at their reference poses, by Gauss-Newton on the fused pass (dx = -A^-1 b), from the reference pose
perturbed by 0.5 m and 2 deg (seeded random directions) and from the reference itself (the
"optimum"). Points are in firing order (one clockwise revolution per file), so per-point times come
from the azimuth (r2live_ti.io.pointcloud.synthesize_time_from_azimuth, 50 ms sweep, 20 Hz).
`--deskew end` moves every point to the sweep end with a constant body twist (`--velocity
reference`: from the neighbouring reference poses; `estimated`: from this registration's own
estimate, three passes, no reference motion used); `--twist-scale -1` flips its sign.

`--ground-check` fits the road plane directly around the car in each scan's own frame and compares
what the reference relative pose says about the sensor height above that plane with what the next
scan measures (the LiDAR stays ~1.83 m above the road). `--reference road-corrected` evaluates
against the reference with road-consistent heights (frames reached by clean road fits only).
The road-plane helpers live in tests/test_map_nuscenes.py (one definition for test and benchmark).

`--reference corrected-zrp | corrected-6dof` evaluates against a 3-D-consistent reference for all
20 frames computed with Open3D, independent of our kernels (tests/test_map_nuscenes.py
`corrected_poses`, ~20-50 s each): zrp corrects only z, roll and pitch in the level frame of the
nuScenes trajectory (x, y, yaw kept), 6dof is Open3D multiway registration (ICP edges i -> i+1..i+3,
pose graph). `--reference-check` compares nuScenes, zrp and 6dof without any r2live_ti
registration: how far each frame moves (level frame: x, y, yaw vs z, roll, pitch), the road-height
mismatch and road-normal change on the clean steps, and the point-to-plane residual (Open3D nearest
neighbours, planar targets, 0.3 m gate) between scans 1-3 apart (the pairs both corrections use)
and 4-6 apart (held out: used by neither).

Findings (2-core machine, Dec 2026; details in the test module's docstring): the 2-11 cm height
offset is the reference's (nuScenes ego z is always 0; the reference climbs 1.4-6 cm per keyframe
away from the road); not deskew (the clouds are already motion-compensated: any deskew raises the
residual), not the plane fit (knn, plane_max_dist leave the offset at -7 cm). With the Open3D
reference (`--reference-check`): the data also moves nuScenes x / y by up to 5 / 9 cm and yaw by up
to 0.27 deg (6dof), and the held-out residual drops from 7.6 cm (nuScenes) to 2.4 (zrp) and 1.5 cm
(6dof), so the horizontal offsets are in the reference too, not only its height.

Prints markdown tables (median / p95 / max, fraction within 5 cm and 0.2 deg). Benchmarks only.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r2live_ti import runtime  # noqa: E402
from r2live_ti.config import Config, replace  # noqa: E402
from r2live_ti.geometry import exp_so3, log_so3  # noqa: E402
from r2live_ti.io.pointcloud import synthesize_time_from_azimuth  # noqa: E402
from r2live_ti.map import VoxelMap  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
# one definition of the road-plane check, shared with the test that asserts it
from test_map_nuscenes import (CORRECTED_VARIANTS, clean_step, corrected_poses, height_mismatch,  # noqa: E402
                               level_frame_moves, level_rotation, o3d_clouds, register, road_corrected_poses,
                               road_plane)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes_lidar_keyframes_0_19"
N_SCANS = 20
KEYFRAME_DT_S = 0.5
SWEEP_S = 0.05


# ---- data --------------------------------------------------------------------------------------

def read_pcd(path: Path) -> np.ndarray:
    """Binary PCD v0.7 with FIELDS x y z (float32), in stored (firing) order."""
    raw = path.read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = raw[:end].decode("ascii")
    n = int(next(line for line in header.splitlines() if line.startswith("POINTS")).split()[1])
    return np.frombuffer(raw[end:end + 12 * n], dtype="<f4").reshape(n, 3)


def read_pose(i: int) -> tuple[np.ndarray, np.ndarray]:
    T = np.loadtxt(DATA / "poses" / f"{i}.txt").reshape(3, 4)
    return T[:, :3], T[:, 3]


def load_scan(i: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) f32 beyond 3 m, per-point time (N,) s in [0, SWEEP_S)) in firing order."""
    P = read_pcd(DATA / "clouds" / f"{i}.pcd")
    keep = np.isfinite(P).all(axis=1) & (np.linalg.norm(P, axis=1) > 1.0)
    P = P[keep]
    t = synthesize_time_from_azimuth(P, None, SWEEP_S)
    far = np.linalg.norm(P, axis=1) > 3.0            # the ego vehicle
    return np.ascontiguousarray(P[far]), t[far]


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


# ---- motion compensation ---------------------------------------------------------------------------

def twist_between(Ra, pa, Rb, pb, dt_s):
    """Constant body twist (omega rad/s, v m/s in frame a) taking pose a to pose b in dt_s."""
    return log_so3(Ra.T @ Rb) / dt_s, Ra.T @ (pb - pa) / dt_s


def deskew(points, t_s, omega, v, target_s):
    """Points at their firing times t_s -> the sensor frame at target_s (first order, constant twist):
    x = Exp(omega (t - target)) p + v (t - target)."""
    dt = (t_s.astype(np.float64) - target_s)[:, None]
    R = exp_so3(omega[None, :] * dt)
    return (np.einsum("nij,nj->ni", R, points.astype(np.float64)) + v[None, :] * dt).astype(np.float32)


# ---- registration ---------------------------------------------------------------------------------

def bootstrap_twist(cfg, poses, scan0, scan1, zero):
    """Twist of scan 0 without the reference motion: register scan 1 to scan 0 (both deskewed with
    the current guess, starting from zero motion and scan 0's pose) three times."""
    tw = zero
    R, p = poses[0]
    for _ in range(3):
        m = VoxelMap(cfg.map, cfg.lidar)
        m.insert(scan0(tw) @ poses[0][0].T + poses[0][1], poses[0][1])
        R, p = register(m, voxel_downsample(scan1(tw), 0.5), R, p)
        tw = twist_between(*poses[0], R, p, KEYFRAME_DT_S)
    return tw


def median_abs_residual(vmap, q, R, p) -> float:
    ne = vmap.lidar_normal_equations(q, R, p, debug=True)
    return float(np.median(np.abs(ne.residual_m[ne.valid])))


def yaw_of(R) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def run(args) -> np.ndarray:
    cfg = replace(Config(), map={"capacity_voxels": 300_000},
                  lidar={"knn": args.knn, "plane_max_dist_m": args.plane_max_dist})
    poses = [read_pose(i) for i in range(N_SCANS)]
    raw = [load_scan(i) for i in range(N_SCANS)]
    n_frames = N_SCANS
    if args.reference == "road-corrected":
        poses, n_frames = road_corrected_poses(poses, [road_plane(r[0]) for r in raw])
    elif args.reference.startswith("corrected-"):
        poses = list(corrected_poses(args.reference.removeprefix("corrected-")))
    target = {"end": SWEEP_S, "start": 0.0, "mid": 0.5 * SWEEP_S}.get(args.deskew)

    def ref_twist(i):
        a, b = max(i - 1, 0), min(i + 1, N_SCANS - 1)
        return twist_between(*poses[a], *poses[b], KEYFRAME_DT_S * (b - a))

    def scan(i, tw):
        P, t = raw[i]
        k = args.twist_scale
        return P if target is None else deskew(P, t, k * tw[0], k * tw[1], target)

    vmap = VoxelMap(cfg.map, cfg.lidar)
    rng = np.random.default_rng(2024)
    zero = (np.zeros(3), np.zeros(3))
    est_twist = {}
    if target is not None and args.velocity == "estimated":
        est_twist[0] = bootstrap_twist(cfg, poses, lambda tw: scan(0, tw), lambda tw: scan(1, tw), zero)
    rows = []
    for i in range(n_frames):
        R, p = poses[i]
        if i > 0:
            axis, shift = rng.normal(size=3), rng.normal(size=3)
            R_start = R @ exp_so3(axis / np.linalg.norm(axis) * np.deg2rad(2.0))
            p_start = p + shift / np.linalg.norm(shift) * 0.5
            if args.velocity == "reference" or target is None:
                tw = ref_twist(i)
                q = voxel_downsample(scan(i, tw), 0.5)
                R_reg, p_reg = register(vmap, q, R_start, p_start)
            else:
                # own estimate: twist from the previous map pose to this scan's estimate, two passes
                R_reg, p_reg, tw = R_start, p_start, est_twist.get(i - 1, zero)
                for _ in range(3):
                    q = voxel_downsample(scan(i, tw), 0.5)
                    R_reg, p_reg = register(vmap, q, R_reg, p_reg)
                    tw = twist_between(*poses[i - 1], R_reg, p_reg, KEYFRAME_DT_S)
                est_twist[i] = tw
            R_opt, p_opt = register(vmap, q, R, p)
            e = p_reg - p
            fwd = R[:, 1] / np.linalg.norm(R[:2, 1])              # LiDAR y = forward (direction of travel)
            along = float(e[:2] @ fwd[:2])
            speed = np.linalg.norm(poses[i][1] - poses[i - 1][1]) / KEYFRAME_DT_S
            if args.per_frame:
                print(f"frame {i:2d}: speed {speed:5.2f} m/s  along-track {along:+.3f} m  "
                      f"cross-track {float(e[0] * -fwd[1] + e[1] * fwd[0]):+.3f} m  z {e[2]:+.3f} m  "
                      f"yaw {np.rad2deg(yaw_of(R_reg) - yaw_of(R)):+.3f} deg")
            rows.append([np.linalg.norm(e), np.rad2deg(np.linalg.norm(log_so3(R.T @ R_reg))),
                         np.linalg.norm(e[:2]), abs(np.rad2deg(yaw_of(R_reg) - yaw_of(R))), e[2],
                         np.linalg.norm(p_reg - p_opt), np.rad2deg(np.linalg.norm(log_so3(R_opt.T @ R_reg))),
                         median_abs_residual(vmap, q, R_reg, p_reg), median_abs_residual(vmap, q, R, p)])
        # map insertion at the reference pose (scan 0 with the twist of scan 1 when estimated)
        if target is None:
            tw_ins = zero
        elif args.velocity == "reference":
            tw_ins = ref_twist(i)
        else:
            tw_ins = est_twist.get(i, zero)
        vmap.insert(scan(i, tw_ins) @ R.T + p, p)
    return np.array(rows)


def print_table(e: np.ndarray, title: str) -> None:
    names = [("t_3d_m", 0), ("rot_3d_deg", 1), ("t_xy_m", 2), ("yaw_deg", 3), ("z_err_m (signed)", 4),
             ("t_vs_opt_m", 5), ("rot_vs_opt_deg", 6), ("median |e| at estimate (m)", 7),
             ("median |e| at reference (m)", 8)]
    n = len(e)
    print(f"\n### {title} ({n} frames)\n")
    print("| quantity | median | p95 | max |")
    print("| --- | ---: | ---: | ---: |")
    for name, j in names:
        col = e[:, j]
        print(f"| {name} | {np.median(col):.4f} | {np.percentile(col, 95):.4f} | {col.max():.4f} |")
    w3 = np.sum((e[:, 0] < 0.05) & (e[:, 1] < 0.2))
    wxy = np.sum((e[:, 2] < 0.05) & (e[:, 3] < 0.2))
    wopt = np.sum((e[:, 5] < 0.05) & (e[:, 6] < 0.2))
    print(f"\nwithin 5 cm / 0.2 deg of the reference: 3-D {w3}/{n}, horizontal + yaw {wxy}/{n}; "
          f"of the optimum from the reference start: {wopt}/{n}")


# ---- reference check --------------------------------------------------------------------------------

def ground_check() -> None:
    poses = [read_pose(i) for i in range(N_SCANS)]
    planes = [road_plane(load_scan(i)[0]) for i in range(N_SCANS)]
    h_med = float(np.median([pl[1] for pl in planes]))
    print("\n### Reference vs the road plane (each scan's own frame)\n")
    print("| i | sensor height h_i (m) | plane std (m) | clean step i->i+1 | ref. chord elevation over road (deg) |"
          " height of i+1 over plane i by the reference minus h_i+1 (m) |")
    print("| ---: | ---: | ---: | :---: | ---: | ---: |")
    mism = []
    for i in range(N_SCANS - 1):
        (Ra, pa), pb = poses[i], poses[i + 1][1]
        d = Ra.T @ (pb - pa)
        n, c, s = planes[i]
        elev = np.rad2deg(np.arcsin(n @ d / np.linalg.norm(d)))
        m = height_mismatch(poses[i], poses[i + 1], planes[i], planes[i + 1])
        ok = clean_step(planes[i], planes[i + 1], h_med)
        if ok:
            mism.append(m)
        print(f"| {i} | {c:.3f} | {s:.3f} | {'yes' if ok else 'no'} | {elev:.2f} | {m:+.3f} |")
    mism = np.array(mism)
    print(f"\nclean steps: {len(mism)}; height mismatch median {np.median(mism):+.3f} m, range "
          f"{mism.min():+.3f}..{mism.max():+.3f} m, {np.sum(mism > 0)}/{len(mism)} positive "
          "(the reference climbs away from the road)")


def pair_residuals_m(poses, min_gap: int, max_gap: int, gate_m: float = 0.3) -> np.ndarray:
    """|point-to-plane distance| (m) of every scan's Open3D points to the planar points of the scans
    min_gap..max_gap away (nearest neighbour within gate_m), at `poses`."""
    import open3d as o3d
    clouds, planar, index = o3d_clouds()
    out = []
    for i in range(N_SCANS):
        for j in range(N_SCANS):
            if not min_gap <= abs(i - j) <= max_gap:
                continue
            (Ri, pi), (Rj, pj) = poses[i], poses[j]
            x = np.asarray(clouds[i].points) @ Ri.T + pi
            nearest, d2 = index[j].knn_search(o3d.core.Tensor((x - pj) @ Rj), 1)
            nearest, d2 = nearest.numpy()[:, 0], d2.numpy()[:, 0]
            keep = (d2 < gate_m ** 2) & planar[j][nearest]
            q = np.asarray(clouds[j].points)[nearest[keep]] @ Rj.T + pj
            n = np.asarray(clouds[j].normals)[nearest[keep]] @ Rj.T
            out.append(np.abs(np.einsum("ij,ij->i", n, x[keep] - q)))
    return np.concatenate(out)


def reference_check() -> None:
    """nuScenes vs the Open3D references (zrp, 6dof), no r2live_ti registration involved."""
    ref = [read_pose(i) for i in range(N_SCANS)]
    planes = [road_plane(load_scan(i)[0]) for i in range(N_SCANS)]
    h_med = float(np.median([pl[1] for pl in planes]))
    clean = [k for k in range(N_SCANS - 1) if clean_step(planes[k], planes[k + 1], h_med)]
    sets = {"nuscenes": ref}
    for v in CORRECTED_VARIANTS:
        t0 = time.perf_counter()
        sets[v] = list(corrected_poses(v))
        print(f"corrected-{v}: {time.perf_counter() - t0:.1f} s")
    for v in CORRECTED_VARIANTS:
        m = level_frame_moves(sets[v], ref)
        print(f"\n### corrected-{v} minus nuScenes, level frame (x, y, z cm; yaw, roll/pitch deg)\n")
        print("| i | x | y | z | yaw (rot z) | rot x | rot y |")
        print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for i, r in enumerate(m):
            print(f"| {i} | {r[0] * 100:+.1f} | {r[1] * 100:+.1f} | {r[2] * 100:+.1f} | {r[5]:+.3f} | {r[3]:+.3f} | {r[4]:+.3f} |")
        a = np.abs(m)
        print(f"\nmax |x, y| {a[:, :2].max() * 100:.1f} cm, max |yaw| {a[:, 5].max():.3f} deg; "
              f"max |z| {a[:, 2].max() * 100:.1f} cm, max |roll/pitch| {a[:, 3:5].max():.3f} deg")
    dz = level_frame_moves(sets["6dof"], ref)[:, 2] - level_frame_moves(sets["zrp"], ref)[:, 2]
    print(f"\nz of 6dof minus z of zrp: max |.| {np.abs(dz).max() * 100:.1f} cm")
    print("\n### Evidence not used by the corrections\n")
    print("| reference | clean-step height mismatch median / max (cm) | road-normal step median / max (deg) |"
          " road-normal spread, level frame (rms deg) | residual, pairs 1-3 apart: median (cm) |"
          " held out, pairs 4-6 apart: median (cm), count |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    R_L0 = level_rotation(ref)
    flat = [k for k in range(N_SCANS) if any(k in (c, c + 1) for c in clean)]
    for name, poses in sets.items():
        mism = np.abs([height_mismatch(poses[k], poses[k + 1], planes[k], planes[k + 1]) for k in clean])
        step = np.rad2deg([np.arccos(np.clip((poses[k][0] @ planes[k][0]) @ (poses[k + 1][0] @ planes[k + 1][0]),
                                             -1.0, 1.0)) for k in clean])
        normals = np.array([R_L0 @ poses[k][0] @ planes[k][0] for k in flat])
        spread = np.rad2deg(np.sqrt(np.mean(np.sum((normals - normals.mean(axis=0)) ** 2, axis=1))))
        near, far = pair_residuals_m(poses, 1, 3), pair_residuals_m(poses, 4, 6)
        print(f"| {name} | {np.median(mism) * 100:.2f} / {mism.max() * 100:.2f} | {np.median(step):.3f} / "
              f"{step.max():.3f} | {spread:.3f} | {np.median(near) * 100:.2f} | {np.median(far) * 100:.2f}, {len(far)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deskew", choices=("none", "end", "start", "mid"), default="none")
    ap.add_argument("--velocity", choices=("reference", "estimated"), default="estimated")
    ap.add_argument("--knn", type=int, default=5)
    ap.add_argument("--plane-max-dist", type=float, default=0.1)
    ap.add_argument("--twist-scale", type=float, default=1.0,
                    help="multiply the deskew twist (-1 checks the sign, 0 = no motion)")
    ap.add_argument("--ground-check", action="store_true")
    ap.add_argument("--per-frame", action="store_true", help="print each frame's error components")
    ap.add_argument("--reference", choices=("nuscenes", "road-corrected", "corrected-zrp", "corrected-6dof"),
                    default="nuscenes",
                    help="road-corrected: the reference height made consistent with the road planes "
                         "(frames reached by clean road fits only); corrected-zrp / corrected-6dof: the "
                         "Open3D 3-D-consistent reference (all frames)")
    ap.add_argument("--reference-check", action="store_true",
                    help="compare nuScenes and the Open3D references without our registration")
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args()
    if not (DATA / "clouds" / "0.pcd").is_file():
        sys.exit(f"nuScenes keyframes not found at {DATA}")
    if args.ground_check:
        ground_check()
    if args.reference_check:
        reference_check()
    runtime.init(args.arch)
    t0 = time.perf_counter()
    e = run(args)
    print_table(e, f"reference={args.reference} deskew={args.deskew} x{args.twist_scale:g} "
                   f"velocity={args.velocity} knn={args.knn} "
                   f"plane_max_dist={args.plane_max_dist} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
