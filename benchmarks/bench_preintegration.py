"""IMU preintegration cost (issue 8): microseconds per sample of `Preintegration.integrate_many`
for typical keyframe intervals, and of one `residual` + `jacobians` evaluation.

    python3 benchmarks/bench_preintegration.py [--repeats 200]

Prints a markdown table (median / p95 over repeats). Benchmarks only; no asserts.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r2live_ti.config import ImuConfig  # noqa: E402
from r2live_ti.estimator.imu import gravity_vector  # noqa: E402
from r2live_ti.estimator.preintegration import ImuNoise, KeyframeState, Preintegration  # noqa: E402
from r2live_ti.geometry import exp_so3  # noqa: E402


def _inputs(rng, n):
    return (np.full(n, 0.005), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0.0, 0.0, 9.81])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    noise = ImuNoise.from_config(ImuConfig())
    g = gravity_vector(9.81)
    rows = []
    for n in (1, 10, 20, 50, 100, 200, 400):
        dt, gyro, accel = _inputs(rng, n)
        ts = []
        for _ in range(args.repeats):
            pre = Preintegration(np.zeros(3), np.zeros(3), noise)
            t0 = time.perf_counter()
            pre.integrate_many(dt, gyro, accel)
            ts.append((time.perf_counter() - t0) * 1e6 / n)
        rows.append((f"integrate_many n={n}", np.median(ts), np.percentile(ts, 95)))
    dt, gyro, accel = _inputs(rng, 40)
    ts = []
    for _ in range(args.repeats):
        pre = Preintegration(np.zeros(3), np.zeros(3), noise)
        t0 = time.perf_counter()
        for k in range(40):
            pre.integrate(dt[k], gyro[k], accel[k])
        pre.cov
        ts.append((time.perf_counter() - t0) * 1e6 / 40)
    rows.append(("integrate x40 (buffered) + read", np.median(ts), np.percentile(ts, 95)))
    xi = KeyframeState(0.0, exp_so3(rng.normal(size=3)), np.zeros(3), np.ones(3), np.zeros(3), np.zeros(3))
    xj = pre.predict(xi, g)
    ts = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        pre.linearize(xi, xj, g)
        ts.append((time.perf_counter() - t0) * 1e6)
    rows.append(("linearize: residual + both Jacobians (per call)", np.median(ts), np.percentile(ts, 95)))
    print("| operation | median us (per sample) | p95 us |")
    print("| --- | ---: | ---: |")
    for name, med, p95 in rows:
        print(f"| {name} | {med:.1f} | {p95:.1f} |")


if __name__ == "__main__":
    main()
