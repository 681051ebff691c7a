"""IMU propagation per scan: the per-sample reference (ImuPropagator.propagate_to, one `step` per
sample, what the Estimator ran before) vs the batch path (push per sample, one flush per scan).

    python benchmarks/bench_imu.py                     # 20 samples per scan (200 Hz IMU, 10 Hz LiDAR)
    python benchmarks/bench_imu.py --samples 10 20 40 --scans 400

Each "scan" propagates a FilterState through K samples (irregular 200 Hz stamps, random motion)
and builds what deskew needs (deskew.deskew_table). The two paths alternate scan by scan in one
process. `--cold` sweeps a 64 MB buffer before every scan so that each one starts with cold
caches, as inside the estimator where the map kernels run between scans (the per-sample path
re-warms within a scan, the batch path runs each NumPy call once). Prints median / p95 µs per
scan (`--clock wall`: perf_counter; `cpu`: process CPU time, robust on a loaded machine) and the
largest relative difference of the two results (covariance, position).
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _scan_inputs(rng, K: int, t0: float):
    t = t0 + np.cumsum(0.005 * (1.0 + 0.1 * rng.uniform(-1, 1, K)))
    return t, rng.normal(size=(K, 3)) * 0.5, rng.normal(size=(K, 3)) + [0.0, 0.0, 9.81]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, nargs="*", default=[20], help="IMU samples per scan")
    ap.add_argument("--scans", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--cold", action="store_true", help="evict the caches before every scan")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = ap.parse_args()

    from r2live_ti.config import ImuConfig
    from r2live_ti.estimator.deskew import deskew_table
    from r2live_ti.estimator.imu import ImuPropagator
    from r2live_ti.estimator.state import DIM, FilterState, NavState
    from r2live_ti.geometry import exp_so3

    sweep = np.ones(8_000_000) if args.cold else None
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    print(f"load average {' / '.join(f'{x:.2f}' for x in os.getloadavg())}; caches "
          f"{'evicted before each scan' if args.cold else 'warm'}; clock {args.clock}\n")
    print("| samples/scan | per-sample median µs | p95 | batch median µs | p95 | speed-up | max rel diff |")
    print("|---|---|---|---|---|---|---|")
    for K in args.samples:
        rng = np.random.default_rng(args.seed)
        M = rng.normal(size=(DIM, DIM))
        nav = NavState(exp_so3(rng.normal(size=3)), rng.normal(size=3), np.eye(3), np.zeros(3),
                       rng.normal(size=3), rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.1, 0.0)
        fs = {k: FilterState(nav, M @ M.T * 1e-3) for k in ("old", "new")}
        prop = {k: ImuPropagator(ImuConfig()) for k in fs}
        for p in prop.values():
            p.reset(np.zeros(3), np.array([0.0, 0.0, 9.81]))
        times = {k: [] for k in fs}
        t_last, diff = 0.0, 0.0
        for scan in range(args.scans + args.warmup):
            t, G, A = _scan_inputs(rng, K, t_last)
            t_last = float(t[-1])
            for k in (("old", "new") if scan % 2 else ("new", "old")):
                if sweep is not None:
                    sweep[::8] += 1.0
                t0 = clock()
                if k == "old":
                    steps = []
                    for i in range(K):
                        steps += prop[k].propagate_to(fs[k], t[i], G[i], A[i])
                else:
                    for i in range(K):
                        prop[k].push(fs[k], t[i], G[i], A[i])
                    steps = prop[k].flush(fs[k])
                deskew_table(steps, fs[k].nav.R_GI, fs[k].nav.p_GI)
                if scan >= args.warmup:
                    times[k].append(clock() - t0)
            P0, P1 = fs["old"].P, fs["new"].P
            diff = max(diff, float(np.abs(P1 - P0).max() / np.abs(P0).max()),
                       float(np.abs(fs["new"].nav.p_GI - fs["old"].nav.p_GI).max()
                             / max(np.abs(fs["old"].nav.p_GI).max(), 1.0)))
        o, n = (np.array(times[k]) * 1e6 for k in ("old", "new"))
        print(f"| {K} | {np.median(o):.0f} | {np.percentile(o, 95):.0f} | {np.median(n):.0f} | "
              f"{np.percentile(n, 95):.0f} | {np.median(o) / np.median(n):.1f}x | {diff:.1e} |")


if __name__ == "__main__":
    main()
