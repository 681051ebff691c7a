"""LiDAR-inertial odometry speed and accuracy on a simulated recording.

    python benchmarks/bench_lio.py                       # simulate `demo` (20 s) into a temp dir
    python benchmarks/bench_lio.py --mcap run.mcap       # an existing recording
    python benchmarks/bench_lio.py --scenario building --duration 0 --set filter.lidar_noise_scale=2

Prints a markdown table of per-scan stage times (ms, median / p95 / max after `--warmup` scans)
and the accuracy (ATE after SE(3) alignment, RPE at 100 m when the path is long enough).
Stage times are wall-clock after each map call returns (the map facade syncs). `--max-data-s`
limits a long recording; `--numpy-downsample` preprocesses with the NumPy reference (for A/B runs).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml


def _overrides(items: list[str]) -> dict:
    out: dict = {}
    for it in items:
        key, _, val = it.partition("=")
        sec, _, name = key.partition(".")
        out.setdefault(sec, {})[name] = yaml.safe_load(val)   # YAML: numbers, true/false, lists, words
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mcap", type=Path)
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds (0 = whole path)")
    ap.add_argument("--lidar", default="avia")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--faults", default="")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--max-data-s", type=float, default=0.0,
                    help="stop after this many seconds of data of --mcap (0 = all)")
    ap.add_argument("--set", action="append", default=[], help="config override section.key=value")
    ap.add_argument("--json", type=Path, default=None, help="write the per-scan stage times (ms) here")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="stage clock: wall (perf_counter) or process CPU time (all threads; robust on a loaded machine)")
    ap.add_argument("--numpy-downsample", action="store_true",
                    help="preprocess with the NumPy reference instead of the Taichi downsampling kernel")
    args = ap.parse_args()

    from r2live_ti import runtime
    runtime.init(args.arch, cpu_max_num_threads=args.threads or None)
    from r2live_ti.config import Config, replace
    from r2live_ti.estimator import Estimator, FrameProcessed
    from r2live_ti.eval import evaluate
    from r2live_ti.eval.trajectory import Trajectory, trajectory_from_poses
    from r2live_ti.geometry import rot_to_quat_xyzw
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_map_config
    from r2live_ti.types import PoseStamped

    if args.clock == "cpu":  # the estimator's stage timer only (its module-level `time` name)
        import types

        import r2live_ti.estimator.estimator as est_mod
        est_mod.time = types.SimpleNamespace(perf_counter=time.process_time)
    path = args.mcap
    if path is None:
        from r2live_ti.sim import simulate
        path = Path(tempfile.mkdtemp()) / f"{args.scenario}.mcap"
        t0 = time.perf_counter()
        simulate(args.scenario, path, seed=args.seed, duration_s=args.duration or None, lidar=args.lidar,
                 faults=args.faults, camera=False)
        print(f"simulated {args.scenario} in {time.perf_counter() - t0:.1f} s -> {path}")
    cfg = replace(Config(), **_overrides(args.set)) if args.set else Config()
    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar", "ground_truth"))
    cfg, res = resolve_map_config(path, cfg, src.calibration())  # map.resolution auto, as pipeline.run
    print(f"odometry map: voxel {res.voxel_size_m:g} m ({res.mode} -> {res.choice}: {res.reason})")
    kw = {}
    if not args.numpy_downsample:
        try:
            from r2live_ti.map.downsample import VoxelDownsampler
            kw["downsampler"] = VoxelDownsampler()
        except ImportError:  # an older checkout without the kernel
            print("no r2live_ti.map.downsample here: NumPy preprocessing")
    est = Estimator(cfg, src.calibration(), VoxelMap(cfg.map, cfg.lidar, backend="taichi"), **kw)
    print(f"preprocess: {'Taichi kernel' if kw else 'NumPy reference'}")
    frames, gt = [], []
    est.subscribe(lambda e: frames.append(e) if isinstance(e, FrameProcessed) else None)
    t0 = time.perf_counter()
    t_first = None
    for rec in src:
        t_first = rec.stamp_ns if t_first is None else t_first
        if args.max_data_s and (rec.stamp_ns - t_first) * 1e-9 > args.max_data_s:
            break
        if not est.feed(rec) and isinstance(rec, PoseStamped):
            gt.append(rec)
    est.finish()
    wall = time.perf_counter() - t0
    rows = frames[args.warmup:]
    print(f"\n{len(frames)} scans, wall {wall:.1f} s (includes decoding), "
          f"{(frames[-1].stamp_s - frames[0].stamp_s) / wall:.2f}x real time; Taichi threads "
          f"{args.threads or 'all'}, stage clock {args.clock}, load average at the end "
          f"{' / '.join(f'{x:.1f}' for x in os.getloadavg())} (1 / 5 / 15 min)\n")
    print("| stage | median ms | p95 ms | max ms |\n|---|---|---|---|")
    for st in rows[0].timings:
        v = np.array([f.timings[st] for f in rows])
        print(f"| {st} | {np.median(v):.2f} | {np.percentile(v, 95):.2f} | {v.max():.2f} |")
    if args.json:
        args.json.write_text(json.dumps({st: [f.timings[st] for f in rows] for st in rows[0].timings}))
    traj = Trajectory(stamps_s=np.array([f.stamp_ns for f in frames], np.float64) * 1e-9,
                      p=np.array([f.p_GI for f in frames]),
                      quat_xyzw=np.array([rot_to_quat_xyzw(f.R_GI) for f in frames]))
    res = evaluate(traj, trajectory_from_poses(gt), align="se3")
    print(f"\nATE (SE3) rmse {res['ate_rmse_m']:.4f} m, max {res['ate_max_m']:.4f} m, matched {res['matched']}")
    seg = res.get("rpe", {}).get("segments", {}).get("lengths", {})
    for length, s in seg.items():
        if s.get("n"):
            print(f"RPE {length} m: {s['trans_pct_mean']:.3f} %  {s['rot_deg_per_100m_mean']:.3f} deg/100m (n={s['n']})")
    h = [f.health for f in frames[1:]]
    print(f"median inliers {np.median([x.get('n_inliers', 0) for x in h]):.0f}, "
          f"degenerate {sum(bool(x.get('degenerate')) for x in h)}, "
          f"too few {sum(bool(x.get('too_few_correspondences')) for x in h)}, summary {est.summary()}")


if __name__ == "__main__":
    main()
