"""Sliding-window solve time (issue 8): K=10 keyframes, ~150 landmarks, ~1500 observations,
window.max_iterations = 8 (R2LIVE Table I, FG-OPM: 26.10-30.20 ms on an i7-9700K).

Each sample is one `SlidingWindow.solve()` on a fresh synthetic window (tests/window_synth.py:
noisy observations, perturbed poses/landmarks, IMU preintegration, t_d = 20 ms to estimate).
Prints wall-clock and process-CPU median / p95 (and the minimum: on a shared, oversubscribed
machine the minimum is the closest to an unloaded run), plus the per-stage split of one solve.

    python3 benchmarks/bench_window.py [--solves 20] [--keyframes 10] [--landmarks 150]
    (OPENBLAS_NUM_THREADS=1 is set by default: the matrices are small, BLAS threads only add
    synchronisation on a shared machine; pass --blas-threads 0 to leave it alone)
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--solves", type=int, default=20)
    ap.add_argument("--keyframes", type=int, default=10)
    ap.add_argument("--landmarks", type=int, default=150)
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--blas-threads", type=int, default=1)
    return ap.parse_args()


def main() -> None:
    a = _args()
    if a.blas_threads > 0:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", str(a.blas_threads))
    sys.path[:0] = [str(REPO), str(REPO / "tests")]
    import numpy as np

    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    cfg = window_config(pixel_noise_px=0.5, keyframes=a.keyframes, max_iterations=a.iterations)
    wall, cpu, iters, n_obs, td_err = [], [], [], [], []
    for seed in range(a.solves + 1):
        sw = make_window(seed=seed, K=a.keyframes, n_landmarks=a.landmarks, config=cfg, td_true=0.02,
                         pose_std=(0.002, 0.01), lm_std_m=0.3)
        w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
        for kf in sw.inputs:
            w.add_keyframe(kf, sw.landmarks)
        t0, c0 = time.perf_counter(), time.process_time()
        res = w.solve()
        t1, c1 = time.perf_counter(), time.process_time()
        if seed == 0:
            continue                                  # warm-up
        wall.append((t1 - t0) * 1e3)
        cpu.append((c1 - c0) * 1e3)
        iters.append(res.iterations)
        n_obs.append(res.n_obs)
        td_err.append(abs(res.td_s - 0.02) * 1e3)
    pct = lambda v, q: float(np.percentile(v, q))  # noqa: E731
    print(f"sliding-window solve: K={a.keyframes}, landmarks={a.landmarks}, observations "
          f"{int(np.median(n_obs))} (median), max_iterations={a.iterations}, {len(wall)} solves, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("| quantity | median | p95 | min |")
    print("|---|---|---|---|")
    print(f"| solve wall time (ms) | {np.median(wall):.1f} | {pct(wall, 95):.1f} | {np.min(wall):.1f} |")
    print(f"| solve CPU time (ms) | {np.median(cpu):.1f} | {pct(cpu, 95):.1f} | {np.min(cpu):.1f} |")
    print(f"| LM iterations | {np.median(iters):.0f} | {pct(iters, 95):.0f} | {np.min(iters):.0f} |")
    print(f"| abs t_d error (ms, truth 20 ms) | {np.median(td_err):.1f} | {pct(td_err, 95):.1f} | - |")
    _stream(cfg, a)
    _stages(cfg, a)


def _stream(cfg, a) -> None:
    """Streaming use: keyframes arrive one by one into a full window (marginalising the oldest),
    one solve after each; the old keyframes start from the previous solution."""
    import numpy as np

    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window

    n = 2 * a.keyframes + 10
    sw = make_window(seed=100, K=n, n_landmarks=a.landmarks, config=cfg, td_true=0.02,
                     pose_std=(0.002, 0.01), lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    add, solve, iters = [], [], []
    for k, kf in enumerate(sw.inputs):
        t0 = time.perf_counter()
        w.add_keyframe(kf, sw.landmarks)
        t1 = time.perf_counter()
        res = w.solve()
        t2 = time.perf_counter()
        if k >= a.keyframes:                          # window full: marginalisation every time
            add.append((t1 - t0) * 1e3)
            solve.append((t2 - t1) * 1e3)
            iters.append(res.iterations)
    pct = lambda v, q: float(np.percentile(v, q))  # noqa: E731
    print(f"| streaming: add_keyframe + marginalisation (ms) | {np.median(add):.1f} | {pct(add, 95):.1f} | {np.min(add):.1f} |")
    print(f"| streaming: solve wall time (ms) | {np.median(solve):.1f} | {pct(solve, 95):.1f} | {np.min(solve):.1f} |")
    print(f"| streaming: LM iterations | {np.median(iters):.0f} | {pct(iters, 95):.0f} | {np.min(iters):.0f} |")
    print(f"| streaming: final abs t_d error (ms) | {abs(res.td_s - 0.02) * 1e3:.2f} | - | - |")


def _stages(cfg, a) -> None:
    """Per-stage CPU split of one solve's building blocks (median of 20 calls each)."""
    import numpy as np

    from r2live_ti.estimator import window_solver as ws
    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window

    sw = make_window(seed=1, K=a.keyframes, n_landmarks=a.landmarks, config=cfg, td_true=0.02,
                     pose_std=(0.002, 0.01), lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    for kf in sw.inputs:
        w.add_keyframe(kf, sw.landmarks)
    _, x, obs, fac, act = w.problem()
    sysm = ws.assemble(x, obs, fac)

    def med(f):
        ts = []
        for _ in range(20):
            c0 = time.process_time()
            f()
            ts.append((time.process_time() - c0) * 1e3)
        return np.median(ts)

    print("| stage (one LM iteration) | CPU ms (median) |")
    print("|---|---|")
    print(f"| assemble (all factors) | {med(lambda: ws.assemble(x, obs, fac)):.2f} |")
    print(f"| Schur + Cholesky step | {med(lambda: ws.solve_step(sysm, act, 1e-4)):.2f} |")
    print(f"| covariances (once per solve) | {med(lambda: ws.covariances(sysm, act)):.2f} |")


if __name__ == "__main__":
    main()
