"""Simulator generation speed vs real time, per stage (median / p95 per call).

    python3 benchmarks/bench_sim.py                      # demo, 10 s, default sensors (avia + bgr8 camera)
    python3 benchmarks/bench_sim.py --scenario building --duration 30 --lidar velodyne32
    python3 benchmarks/bench_sim.py --no-camera --compressed

Stages: "imu+truth" (per 0.1 s chunk: trajectory, IMU, ground truth records), "lidar" (per scan:
poses + ray casting + noise), "camera" (per frame: render), "write" (per chunk: CDR encoding,
compression, file). The first run warms the Taichi kernel cache; timings are from the second.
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


def _row(name, count, med, p95, total):
    return f"| {name:<12} | {count:>6} | {med:>10.2f} | {p95:>10.2f} | {total:>9.2f} |"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--lidar", default="avia")
    ap.add_argument("--no-camera", action="store_true")
    ap.add_argument("--compressed", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="Taichi CPU threads (0 = all)")
    args = ap.parse_args()

    from r2live_ti import runtime
    from r2live_ti.sim import simulate
    from r2live_ti.sim.scenarios import SCENARIOS
    from r2live_ti.sim.trajectory import build_trajectory
    from r2live_ti.sim.world import build_world

    runtime.init("cpu", cpu_max_num_threads=args.threads or None)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.mcap")
        kw = dict(seed=args.seed, lidar=args.lidar, camera=not args.no_camera, compressed_images=args.compressed)
        simulate(args.scenario, out, duration_s=min(1.0, args.duration), **kw)  # warm-up (kernel compile)
        t0 = time.perf_counter()
        s = simulate(args.scenario, out, duration_s=args.duration, **kw)
        wall = time.perf_counter() - t0

    print(f"scenario {s['scenario']}, lidar {s['lidar']}, camera {'off' if args.no_camera else 'on'}"
          f"{' (jpeg)' if args.compressed else ''}, {s['duration_s']:.1f} s simulated, {s['messages']} messages, "
          f"{s['file_mb']:.1f} MB")
    print(f"wall {wall:.2f} s -> {s['duration_s'] / wall:.2f}x real time "
          f"({'faster' if wall < s['duration_s'] else 'SLOWER'} than real time)\n")
    print("| stage        |  calls | median ms  |   p95 ms   | total s   |")
    print("|--------------|--------|------------|------------|-----------|")
    for name, st in s["timings"].items():
        print(_row(name, st["count"], st["median_ms"], st["p95_ms"], st["total_s"]))
    per_s = {k: v["total_s"] / s["duration_s"] for k, v in s["timings"].items()}
    print("\nseconds of work per simulated second: " + ", ".join(f"{k} {v:.3f}" for k, v in per_s.items()))

    world = build_world(args.scenario, args.seed)
    traj = build_trajectory(world.waypoints, SCENARIOS[args.scenario].motion, seed=args.seed)
    t = np.linspace(5.0, 5.1, 24000)
    times = []
    for _ in range(30):
        tic = time.perf_counter()
        traj.pose(t)
        times.append(time.perf_counter() - tic)
    times = np.asarray(times[3:]) * 1e3
    print(f"\ntrajectory.pose for 24k per-point times: median {np.median(times):.2f} ms, "
          f"p95 {np.percentile(times, 95):.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
