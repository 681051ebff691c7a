"""Kernel benchmark: Taichi vs the NumPy / SciPy references on the same inputs (issue 7, item 1).

Stages: voxel-map insert, kNN (k = 5, vs scipy cKDTree over the stored points), closed-form plane
fit (vs batched numpy eigh), the fused LiDAR pass (vs the NumPy reference backend) and the A/b
reduction alone (vs (H*w).T @ H), for 5k / 20k / 100k points. Parity is checked in the same run.
Prints a markdown table of ms per call (median / p95 after warm-up) and the speed ratio.

    python3 benchmarks/bench_kernels.py [--arch cpu|cuda|vulkan] [--sizes 5000 20000 100000]
                                        [--reps 20] [--threads N] [--write docs/benchmarks_kernels.md]
                                        [--real RECORDING.mcap [--real-s 20] [--real-points 20000]]
                                        [--matrix-pool]

The scene is a deterministic synthetic room (tilted walls, 0.3 mm..3 mm noise): a 300k-point map
(0.5 m voxels, 20 points each) and query scans drawn from the same surfaces at a pose 2 cm / 1 deg
off the truth. Timings vary +-30 % on shared machines; the load average is printed with them.

`--real` adds a row for a real scan: the estimator runs `--real-s` seconds of the recording
(defaults, map.resolution resolved as `r2live-mapper run` does), then the next scan is deskewed
without downsampling and, after the estimator's update and before its map insert, the fused pass
over `--real-points` of its points is timed at the updated pose against the estimator's map
(parity: the NumPy reference on a copy of that map).

`--matrix-pool` adds a row for the fused pass against the same map built with its point pool as
(C*N, 3) f32 instead of the map's (C*N,) f32 3-vectors (the layout kernels/voxel_hash.py's kNN
loop is fastest with); the row's reference column is the map's own pool, parity = bitwise
identical sums.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from r2live_ti import runtime
from r2live_ti.config import Config, replace
from r2live_ti.geometry import exp_so3


def room(rng, n, half=15.0, height=5.0, noise=0.003):
    f = rng.integers(0, 6, n)
    u, v = rng.uniform(-1, 1, (2, n))
    x, y, z = u * half, v * half, (v * 0.5 + 0.5) * height
    p = np.zeros((n, 3))
    p[f == 0] = np.c_[x, y, np.zeros(n)][f == 0]
    p[f == 1] = np.c_[x, y, height + 0.1 * x][f == 1]
    p[f == 2] = np.c_[-half + 0.2 * z, x, z][f == 2]
    p[f == 3] = np.c_[np.full(n, half), x, z][f == 3]
    p[f == 4] = np.c_[x, -half - 0.1 * z, z][f == 4]
    p[f == 5] = np.c_[x, np.full(n, half), z][f == 5]
    return (p + rng.normal(0, noise, (n, 3))).astype(np.float32)


class Times(np.ndarray):
    """Wall ms per call, with the process CPU ms per call attached (`.cpu`) and the CPU ms per
    call of the busiest thread (`.busiest`, Linux only, else nan)."""


def thread_cpu_ns() -> dict:
    """{thread id: CPU ns run so far} of this process (Linux /proc schedstat; {} elsewhere)."""
    out = {}
    try:
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/schedstat") as f:
                out[tid] = int(f.read().split()[0])
    except OSError:
        return {}
    return out


def busiest_ms(before: dict, after: dict, calls: int) -> float:
    """CPU ms per call of the thread that ran most between two `thread_cpu_ns` readings: a lower
    bound of a call's wall time when every thread gets a core (wall >> this: waiting for one)."""
    d = [after[k] - before.get(k, 0) for k in after]
    return max(d) / calls * 1e-6 if d else float("nan")


def timeit(fn, reps: int, warmup: int = 2) -> np.ndarray:
    for _ in range(warmup):
        fn()
    runtime.sync()
    wall, cpu = [], []
    th0 = thread_cpu_ns()
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        runtime.sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    busiest = busiest_ms(th0, thread_cpu_ns(), reps)
    out = (np.array(wall) * 1e3).view(Times)
    out.cpu = np.array(cpu) * 1e3
    out.busiest = busiest
    return out


def row(stage, n, t_ti, t_ref, ref_name, parity):
    med_t, med_r = np.median(t_ti), np.median(t_ref)
    cpu = f"{np.median(t_ti.cpu):.2f}" if hasattr(t_ti, "cpu") else "-"
    busy = f"{t_ti.busiest:.2f}" if np.isfinite(getattr(t_ti, "busiest", np.nan)) else "-"
    return (f"| {stage} | {n} | {med_t:.2f} | {np.percentile(t_ti, 95):.2f} | {cpu} | {busy} | {ref_name} | "
            f"{med_r:.2f} | {np.percentile(t_ref, 95):.2f} | {med_r / med_t:.1f}x | {parity} |")


def bench_size(n, maps, cfg, rng, reps, lu, ti):
    from r2live_ti.map import VoxelMap
    from r2live_ti.map.reference import plane_fit
    from r2live_ti.map.voxel_map import unpack_result

    tmap, nmap = maps[:2]
    lines = []
    ref_reps = max(3, reps // 4)
    # 1. insert n points into a fresh map
    cloud = room(rng, n)
    fresh = {b: VoxelMap(cfg.map, cfg.lidar, backend=b) for b in ("taichi", "numpy")}

    def ins(backend, k):  # insert into an emptied map (clearing is not timed)
        wall, cpu, busy = [], [], []
        for _ in range(k + 1):
            fresh[backend].clear()
            runtime.sync()
            th0, c0, t0 = thread_cpu_ns(), time.process_time(), time.perf_counter()
            fresh[backend].insert(cloud, np.zeros(3))
            runtime.sync()
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            busy.append(busiest_ms(th0, thread_cpu_ns(), 1))
        out = (np.array(wall[1:]) * 1e3).view(Times)
        out.cpu = np.array(cpu[1:]) * 1e3
        out.busiest = float(np.median(busy[1:]))
        return out
    t_ti, t_np = ins("taichi", reps), ins("numpy", ref_reps)
    same = np.array_equal(fresh["taichi"].points(), fresh["numpy"].points())
    lines.append(row("insert (+downsample)", n, t_ti, t_np, "NumPy ref", "identical" if same else "DIFFERENT"))
    # 2. kNN over the big map
    q = room(rng, n) + rng.normal(0, 0.02, (n, 3)).astype(np.float32)
    tree = cKDTree(tmap.points().astype(np.float64))
    t_ti = timeit(lambda: tmap.knn(q, 5), reps)
    t_kd = timeit(lambda: tree.query(q, k=5, workers=-1), reps)
    d_t, _ = tmap.knn(q, 5)
    d_n, _ = nmap.knn(q, 5)
    d_kd, _ = tree.query(q, k=5, workers=-1)
    agree = np.mean(np.all(np.abs(d_t - d_kd) < 1e-6, axis=1))
    par = f"ref {'identical' if np.allclose(d_t, d_n, rtol=1e-12) else 'DIFFERENT'}; = kd-tree on {100 * agree:.0f}%"
    lines.append(row("kNN k=5 (7 voxels)", n, t_ti, t_kd, "cKDTree", par))
    # 3. plane fit of n 5-point patches
    patches = tmap.knn(q, 5)[1]
    ok = np.all(np.isfinite(patches), axis=(1, 2))
    patches = np.ascontiguousarray(patches[ok])
    out = np.zeros((len(patches), 10))
    t_ti = timeit(lambda: lu.plane_fit_batch(patches, out), reps)
    t_np = timeit(lambda: plane_fit(patches), ref_reps)
    _, lam, nrm = plane_fit(patches)
    sep = (lam[:, 1] - lam[:, 0]) > 1e-6 * lam[:, 2]
    cos = np.abs(np.einsum("ij,ij->i", out[sep, 6:9], nrm[sep]))
    lines.append(row("plane fit (closed form)", len(patches), t_ti, t_np, "np.linalg.eigh",
                     f"min |cos| {cos.min():.9f}"))
    # 4. the fused pass
    R = exp_so3(np.array([0.01, -0.01, 0.012]))
    p = np.array([0.02, -0.01, 0.01])
    scan = room(rng, n)
    t_ti = timeit(lambda: tmap.lidar_normal_equations(scan, R, p), reps)
    t_np = timeit(lambda: nmap.lidar_normal_equations(scan, R, p), ref_reps, warmup=1)
    a, b = tmap.lidar_normal_equations(scan, R, p), nmap.lidar_normal_equations(scan, R, p)
    err = max(np.abs(a.A - b.A).max() / np.abs(b.A).max(), np.abs(a.b - b.b).max() / np.abs(b.b).max())
    par = f"count {'=' if a.n_inliers == b.n_inliers else '!='}, A/b rel {err:.1e}"
    lines.append(row("fused pass", n, t_ti, t_np, "NumPy ref", par))
    if len(maps) > 2:  # --matrix-pool: the same map with its pool as (C*N, 3) f32
        t_v = timeit(lambda: maps[2].lidar_normal_equations(scan, R, p), reps)
        c = maps[2].lidar_normal_equations(scan, R, p)
        same = c.n_inliers == a.n_inliers and np.array_equal(c.A, a.A) and np.array_equal(c.b, a.b)
        lines.append(row("fused pass, (C*N,3) pool", n, t_v, t_ti, "3-vector pool",
                         "identical" if same else "DIFFERENT"))
    # 5. the reduction alone
    H, e, w = rng.normal(size=(n, 6)), rng.normal(size=n) * 0.05, rng.uniform(100, 2500, n)
    n_chunks = min(256, max(1, -(-n // 32)))
    chunk = -(-n // n_chunks)
    n_chunks = -(-n // chunk)
    partial = ti.ndarray(ti.f64, (n_chunks, lu.NSLOT))
    res = np.zeros(lu.NSLOT)
    t_ti = timeit(lambda: lu.reduce_rows(H, e, w, partial, res, n_chunks, chunk), reps)
    t_np = timeit(lambda: ((H * w[:, None]).T @ H, H.T @ (w * e)), reps)
    r = unpack_result(res, n)
    err = np.abs(r.A - (H * w[:, None]).T @ H).max() / np.abs(r.A).max()
    lines.append(row("A/b reduction (6x6)", n, t_ti, t_np, "(H*w).T@H", f"rel {err:.1e}"))
    return lines


def real_scan_case(path: Path, data_s: float, n_points: int):
    """(estimator's VoxelMap, scan points in I (n, 3) f32, R_GI, p_GI, origin_I, map description):
    the estimator is fed `data_s` seconds of the recording; the next LiDAR scan is preprocessed
    without downsampling (every finite point deskewed) and captured, with the pose, right after
    the estimator's update, before that scan enters the map."""
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.map.downsample import VoxelDownsampler
    from r2live_ti.pipeline import resolve_map_config
    from r2live_ti.types import LidarScan

    cfg = Config()
    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar"))
    cfg, res = resolve_map_config(path, cfg, src.calibration())
    vmap = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
    est = Estimator(cfg, src.calibration(), vmap, downsampler=VoxelDownsampler())
    captured = {}
    orig_update, orig_ds = est._update, est._downsample

    def capture(pts_I, health):  # the full deskewed scan reaches _update through the patched downsampler
        orig_update(pts_I, health)                  # the estimator's update of this scan
        nav = est.fs.nav
        captured.update(pts=pts_I, R=nav.R_GI.copy(), p=nav.p_GI.copy())
        raise StopIteration
    t_first = None
    for rec in src:  # (the estimator may hold a scan until the IMU covers it: patched until captured)
        t_first = rec.stamp_ns if t_first is None else t_first
        if isinstance(rec, LidarScan) and (rec.stamp_ns - t_first) * 1e-9 > data_s:
            est._update = capture
            est._downsample = lambda pts, fine, coarse: (np.arange(len(pts)), np.arange(len(pts)))
        try:
            est.feed(rec)
        except StopIteration:
            break
    est._update, est._downsample = orig_update, orig_ds
    if not captured:
        raise SystemExit(f"--real: {path} has no LiDAR scan after {data_s} s")
    pts = captured["pts"]
    sel = np.sort(np.random.default_rng(0).choice(len(pts), min(n_points, len(pts)), replace=False))
    desc = (f"{path.name} after {data_s:g} s: map {vmap.num_points} points in {vmap.num_voxels} voxels "
            f"({vmap.params.voxel_size_m:g} m voxels, kNN radius {vmap.params.max_knn_dist_m:g} m; "
            f"map.resolution {res.mode} -> {res.choice}), scan of {len(pts)} deskewed points")
    return vmap, np.ascontiguousarray(pts[sel], np.float32), captured["R"], captured["p"], est.p_IL, desc


def bench_real(case, reps):
    from r2live_ti.map import VoxelMap

    vmap, scan, R, p, o, desc = case
    t_ti = timeit(lambda: vmap.lidar_normal_equations(scan, R, p, origin_I=o), reps)
    ref = VoxelMap(vmap._impl.map_cfg, vmap._impl.lidar_cfg, backend="numpy")
    pts = vmap.points()                      # ascending voxels, slots in order: re-inserting keeps
    ref.insert(pts, p)                       # every point (they are >= insert_min_dist apart)
    t_np = timeit(lambda: ref.lidar_normal_equations(scan, R, p, origin_I=o), max(3, reps // 8), warmup=1)
    a, b = vmap.lidar_normal_equations(scan, R, p, origin_I=o), ref.lidar_normal_equations(scan, R, p, origin_I=o)
    err = max(np.abs(a.A - b.A).max() / np.abs(b.A).max(), np.abs(a.b - b.b).max() / np.abs(b.b).max())
    same_map = ref.num_points == len(pts)
    par = (f"count {'=' if a.n_inliers == b.n_inliers else '!='} ({a.n_inliers} inliers), A/b rel {err:.1e}"
           + ("" if same_map else " (reference map lost points)"))
    return row("fused pass, real scan", len(scan), t_ti, t_np, "NumPy ref", par), desc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=runtime.ARCHES)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 100000])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--map-points", type=int, default=300_000)
    ap.add_argument("--threads", type=int, default=0, help="Taichi CPU threads (0 = all cores)")
    ap.add_argument("--write", type=Path, default=None, help="also write the table to this markdown file")
    ap.add_argument("--real", type=Path, default=None,
                    help="also time the fused pass on a real scan of this recording against the estimator's map")
    ap.add_argument("--real-s", type=float, default=20.0, help="seconds of the recording the estimator runs first")
    ap.add_argument("--real-points", type=int, default=20000, help="points of the real scan passed")
    ap.add_argument("--matrix-pool", action="store_true",
                    help="also time the fused pass with the map's point pool as (C*N, 3) f32 "
                         "instead of its (C*N,) 3-vectors (kernels/voxel_hash.py nd_pool)")
    args = ap.parse_args(argv)
    used = runtime.init(args.arch, cpu_max_num_threads=args.threads or None)
    import taichi as ti

    from r2live_ti.kernels import lidar_update as lu
    from r2live_ti.map import VoxelMap

    rng = np.random.default_rng(7)
    cfg = replace(Config(), map={"capacity_voxels": 200_000})
    cloud = room(rng, args.map_points)
    maps = (VoxelMap(cfg.map, cfg.lidar, backend="taichi"), VoxelMap(cfg.map, cfg.lidar, backend="numpy"))
    if args.matrix_pool:
        vmap = VoxelMap(cfg.map, cfg.lidar, backend="taichi")
        vmap._impl._ppts = ti.ndarray(ti.f32, (vmap._impl._ppts.shape[0], 3))  # before any insert
        maps += (vmap,)
    for m in maps:
        m.insert(cloud, np.zeros(3))
    threads = f"{args.threads} threads" if args.threads else f"{os.cpu_count()} CPUs"
    head = [f"# Kernel benchmark ({used}, {threads}, {platform.processor() or platform.machine()}, "
            f"load average {os.getloadavg()[0]:.1f})", "",
            f"Map: {maps[0].num_points} points in {maps[0].num_voxels} voxels (0.5 m, <= 20 per voxel). "
            "Wall ms per call, median / p95 after warm-up; 'cpu' = median process CPU ms per call "
            "(all threads; on a loaded machine wall >> cpu / threads); 'busiest' = CPU ms per call of "
            "the busiest thread (Linux), a lower bound of the wall time when every thread has a core "
            "of its own (wall >> busiest: the threads waited for a core); ratio = reference median / "
            "Taichi median (wall).", "",
            "| stage | N | Taichi ms | p95 | cpu | busiest | reference | ref ms | p95 | ratio | parity |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines, notes = [], []
    if args.real is not None:
        real_line, real_desc = bench_real(real_scan_case(args.real, args.real_s, args.real_points), args.reps)
        notes.append(f"Real scan: {real_desc}.")
    for n in args.sizes:
        lines += bench_size(n, maps, cfg, rng, args.reps, lu, ti)
        if n == args.sizes[-1]:
            if args.real is not None:
                lines += [real_line]
            lines += [""] + notes if notes else []
            lines += ["", f"Load average at the end: {' / '.join(f'{x:.1f}' for x in os.getloadavg())} (1 / 5 / 15 min)."]
        print("\n".join(head + lines) if n == args.sizes[-1] else f"... {n} done", flush=True)
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text("\n".join(head + lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
