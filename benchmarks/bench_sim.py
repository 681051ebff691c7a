"""Simulator generation speed vs real time, per stage (median / p95 per call, wall and CPU).

    python3 benchmarks/bench_sim.py                      # demo, 10 s, default sensors (avia + bgr8 camera)
    python3 benchmarks/bench_sim.py --modes all          # default, JPEG images, no camera (one process)
    python3 benchmarks/bench_sim.py --scenario building --duration 30 --lidar velodyne32
    python3 benchmarks/bench_sim.py --no-camera --compressed --writer-thread --compression zstd

Stages: "imu+truth" (per 0.1 s chunk: trajectory, IMU, ground truth records), "lidar" (per scan:
poses + ray casting + noise), "camera" (per frame: cull + render), "write" (per chunk: CDR
encoding, JPEG, compression, file; with --writer-thread in a worker thread overlapping the rest).
The first run warms the Taichi kernel cache; timings are from the second.

CPU columns are process CPU time (all threads: a Taichi kernel counts both worker threads), which
a loaded shared machine disturbs much less than wall time. With --writer-thread the generation
stages' CPU also includes writer work that overlapped them (the "write" row then counts that
thread's own CPU only). "CPU s per sim s" below 1 / cores is what an idle machine needs to run
faster than real time (if the work parallelised perfectly); the wall real-time factor is the
honest figure for this machine at its current load (printed with the load average).
Also the trajectory alone: per-point LiDAR poses for one 24k-point sweep.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MODES = {"default": dict(camera=True, compressed_images=False), "jpeg": dict(camera=True, compressed_images=True),
         "no-camera": dict(camera=False, compressed_images=False)}


def _row(name, st):
    return (f"| {name:<10} | {st['count']:>5} | {st['median_ms']:>8.2f} | {st['p95_ms']:>8.2f} | "
            f"{st.get('cpu_median_ms', float('nan')):>8.2f} | {st.get('cpu_p95_ms', float('nan')):>8.2f} | "
            f"{st.get('cpu_total_s', float('nan')):>8.2f} |")


def _run(simulate, args, mode_kw: dict) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.mcap")
        kw = dict(seed=args.seed, lidar=args.lidar, writer_thread=args.writer_thread, **mode_kw)
        if args.compression != "auto":
            kw["compression"] = None if args.compression == "none" else args.compression
        simulate(args.scenario, out, duration_s=min(1.0, args.duration), **kw)  # warm-up (kernel compile)
        load0 = os.getloadavg()[0]
        w0, c0 = time.perf_counter(), time.process_time()
        s = simulate(args.scenario, out, duration_s=args.duration, **kw)
        s["bench_wall_s"], s["bench_cpu_s"] = time.perf_counter() - w0, time.process_time() - c0
        s["load"] = (load0 + os.getloadavg()[0]) / 2
    return s


def _report(name: str, s: dict) -> None:
    dur, wall, cpu = s["duration_s"], s["bench_wall_s"], s["bench_cpu_s"]
    print(f"\n### {name}: scenario {s['scenario']}, lidar {s['lidar']}, camera messages {s['camera_messages']}, "
          f"{dur:.1f} s simulated, {s['messages']} messages, {s['file_mb']:.1f} MB ({s['compression']})")
    print(f"wall {wall:.2f} s -> {dur / wall:.2f}x real time ({'faster' if wall < dur else 'SLOWER'} than real "
          f"time at load average {s['load']:.1f} on {os.cpu_count()} cores); CPU {cpu:.2f} s = "
          f"{cpu / dur:.3f} s per simulated s\n")
    print("| stage      | calls | wall med | wall p95 | CPU med  | CPU p95  | CPU tot s |")
    print("|------------|-------|----------|----------|----------|----------|-----------|")
    for stage, st in s["timings"].items():
        print(_row(stage, st))


def _trajectory_bench(args) -> None:
    from r2live_ti.sim.scenarios import SCENARIOS
    from r2live_ti.sim.trajectory import build_trajectory
    from r2live_ti.sim.world import build_world

    world = build_world(args.scenario, args.seed)
    traj = build_trajectory(world.waypoints, SCENARIOS[args.scenario].motion, seed=args.seed)
    t = np.linspace(5.0, 5.1, 24000)
    times = []
    for _ in range(30):
        tic = time.process_time()
        traj.pose(t)
        times.append(time.process_time() - tic)
    times = np.asarray(times[3:]) * 1e3
    print(f"\ntrajectory.pose for 24k per-point times: CPU median {np.median(times):.2f} ms, "
          f"p95 {np.percentile(times, 95):.2f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--lidar", default="avia")
    ap.add_argument("--modes", default="", help="comma list of default,jpeg,no-camera or 'all' (overrides "
                                                "--no-camera/--compressed)")
    ap.add_argument("--no-camera", action="store_true")
    ap.add_argument("--compressed", action="store_true")
    ap.add_argument("--compression", default="auto", choices=["auto", "zstd", "lz4", "none"])
    ap.add_argument("--writer-thread", action="store_true", help="write in a worker thread (simulate's "
                                                                 "writer_thread=True)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="Taichi CPU threads (0 = all)")
    args = ap.parse_args()

    from r2live_ti import runtime
    from r2live_ti.sim import simulate

    runtime.init("cpu", cpu_max_num_threads=args.threads or None)
    if args.modes:
        names = list(MODES) if args.modes == "all" else [m.strip() for m in args.modes.split(",")]
        unknown = [n for n in names if n not in MODES]
        if unknown:
            ap.error(f"unknown mode(s) {unknown}; choose from {', '.join(MODES)}")
    else:
        names = ["no-camera" if args.no_camera else ("jpeg" if args.compressed else "default")]
        MODES[names[0]] = dict(camera=not args.no_camera, compressed_images=args.compressed)
    results = {n: _run(simulate, args, MODES[n]) for n in names}
    for n, s in results.items():
        _report(n, s)
    if len(results) > 1:
        print("\n| mode      | real-time factor (wall) | CPU s per sim s | MB per sim s | load |")
        print("|-----------|------------------------:|----------------:|-------------:|-----:|")
        for n, s in results.items():
            d = s["duration_s"]
            print(f"| {n:<9} | {d / s['bench_wall_s']:>23.2f} | {s['bench_cpu_s'] / d:>15.3f} | "
                  f"{s['file_mb'] / d:>12.2f} | {s['load']:>4.1f} |")
    _trajectory_bench(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
