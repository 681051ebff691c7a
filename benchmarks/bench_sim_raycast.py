"""Benchmark the simulator's ray caster: camera frames and LiDAR scans along a world's path.

Prints a markdown table (median / p95 ms per call) and the real-time factor of the default sensor
set (20 Hz 640x512 camera + 10 Hz LiDAR) on the chosen backend:

    python3 benchmarks/bench_sim_raycast.py                      # CPU, all cores, building world
    python3 benchmarks/bench_sim_raycast.py --threads 2 --world tunnel
    python3 benchmarks/bench_sim_raycast.py --arch cuda

Camera rows: the tiled pass (default) and, for comparison, the grid walk for every pixel (same
image). Poses are spread along the world's waypoints (camera looking along the path); the LiDAR pose
moves along the path at 1.3 m/s with per-point pose evaluation, as in the simulator.
Besides wall-clock time the table gives the process CPU time per call (all threads together),
which is less disturbed by other processes on a shared machine: on an idle machine with T
threads the wall time is about CPU time / T for the kernels.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _frame(wp: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose at waypoint k looking along the path (z_C forward, y_C down)."""
    fwd = wp[min(k + 1, len(wp) - 1)] - wp[max(k - 1, 0)]
    z = fwd / np.linalg.norm(fwd)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1), wp[k]


def _lidar_pose_fn(wp: np.ndarray, speed_m_s: float = 1.3):
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])

    def pose_fn(times_s: np.ndarray):
        si = np.clip(np.asarray(times_s) * speed_m_s, 0.0, s[-1] - 1e-6)
        p = np.stack([np.interp(si, s, wp[:, k]) for k in range(3)], axis=1)
        j = np.clip(np.searchsorted(s, si) - 1, 0, len(seg) - 1)
        d = wp[j + 1] - wp[j]
        yaw = np.arctan2(d[:, 1], d[:, 0])
        c, sn = np.cos(yaw), np.sin(yaw)
        R = np.zeros((len(si), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -sn, sn, c, 1.0
        return R, p

    return pose_fn, s[-1] / speed_m_s


class _Timer:
    """Wall and process-CPU milliseconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall_ms = (time.perf_counter() - self.w) * 1e3
        self.cpu_ms = (time.process_time() - self.c) * 1e3


def _stats(samples: list) -> str:
    w = np.asarray([s[0] for s in samples])
    c = np.asarray([s[1] for s in samples])
    return f"{np.median(w):8.2f} | {np.percentile(w, 95):8.2f} | {np.median(c):8.2f} | {np.percentile(c, 95):8.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="CPU threads (0 = all)")
    ap.add_argument("--world", default="building")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--lidar", default="avia", help="avia | velodyne32 | ouster64 | all")
    ap.add_argument("--cell", type=float, default=0.0, help="grid cell size in metres (0 = default)")
    args = ap.parse_args()

    from r2live_ti import runtime
    from r2live_ti.sim.camera import CameraModel
    from r2live_ti.sim.lidar import LIDAR_MODELS, lidar_spec, simulate_scan
    from r2live_ti.sim.raycast import RayCaster, cast_reference
    from r2live_ti.sim.world import build_world

    used = runtime.init(args.arch, cpu_max_num_threads=args.threads or None)
    world = build_world(args.world, 0)
    t = time.perf_counter()
    rc = RayCaster(world, cell_m=args.cell) if args.cell > 0 else RayCaster(world)
    build_ms = (time.perf_counter() - t) * 1e3
    cam = CameraModel()
    rng = np.random.default_rng(0)
    wp = world.waypoints
    ks = np.linspace(0, len(wp) - 2, args.frames).astype(int)
    rows = []

    # 1. camera: first call (compile + ray table), then timed frames
    t = time.perf_counter()
    cam.render(rc, *_frame(wp, 0), rng)
    first_ms = (time.perf_counter() - t) * 1e3
    for enc, method in (("mono8", "tiles"), ("bgr8", "tiles"), ("bgr8", "grid")):
        cam.render(rc, *_frame(wp, 0), rng, encoding=enc, method=method)
        ms = []
        for k in ks:
            R, p = _frame(wp, int(k))
            with _Timer() as tm:
                cam.render(rc, R, p, rng, encoding=enc, method=method)
            ms.append((tm.wall_ms, tm.cpu_ms))
        rows.append((f"camera {cam.width}x{cam.height} {enc}" + (" (grid walk per pixel)" if method == "grid"
                                                                  else " (tiled)"), ms))

    # 2. LiDAR scans with per-point poses along the path
    pose_fn, duration_s = _lidar_pose_fn(wp)
    models = LIDAR_MODELS if args.lidar == "all" else (args.lidar,)
    for model in models:
        spec = lidar_spec(model)
        simulate_scan(rc, pose_fn, 0.0, rng, spec)
        ms, npts, pose_ms = [], [], []
        for t0 in np.linspace(0.0, duration_s - 0.2, args.scans):
            with _Timer() as tm:
                scan = simulate_scan(rc, pose_fn, float(t0), rng, spec)
            ms.append((tm.wall_ms, tm.cpu_ms))
            npts.append(scan.points_L.shape[0])
            with _Timer() as tp:
                pose_fn(float(t0) + np.linspace(0.0, 0.1, spec.points_per_scan))
            pose_ms.append((tp.wall_ms, tp.cpu_ms))
        rows.append((f"lidar {model} ({spec.points_per_scan} beams, ~{int(np.median(npts))} returns)", ms))
        rows.append((f"  of which this benchmark's pose_fn ({spec.points_per_scan} poses)", pose_ms))

    # 3. parity spot check on a few hundred rays
    o = wp[rng.integers(len(wp), size=400)]
    d = rng.normal(size=(400, 3))
    h, r = rc.cast(o, d), cast_reference(world, o, d)
    parity = np.mean((h.surface_id == r.surface_id) & np.isclose(np.nan_to_num(h.t_m, posinf=0),
                                                                 np.nan_to_num(r.t_m, posinf=0), atol=1e-9))

    print(f"\n### Ray caster: world `{args.world}` ({world.num_surfaces} quads, grid {rc.grid.dims} x "
          f"{rc.grid.cell_m.tolist()} m, built in {build_ms:.0f} ms), backend {used}, "
          f"threads {args.threads or 'all'}\n")
    print("| stage | wall median ms | wall p95 ms | CPU median ms | CPU p95 ms |\n|---|---:|---:|---:|---:|")
    print(f"| camera first call (compile + ray table) | {first_ms:8.0f} | - | - | - |")
    for name, ms in rows:
        print(f"| {name} | {_stats(ms)} |")
    cam_ms = np.median([s[0] for s in rows[1][1]])  # bgr8, the simulator's default encoding
    lid_ms = np.median([s[0] for s in rows[3][1]])
    per_s = 20 * cam_ms + 10 * lid_ms
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nDefault sensor set (20 Hz bgr8 camera + 10 Hz {models[0]}): {per_s:.0f} ms wall per simulated "
          f"second -> real-time factor {1000.0 / per_s:.2f}x (medians; load average {load:.1f} on "
          f"{os.cpu_count()} cores). Parity spot check: {parity * 100:.1f} % of 400 rays identical to the "
          "NumPy reference.")


if __name__ == "__main__":
    main()
