"""Sliding-window solve time (issue 8): K=10 keyframes, ~150 landmarks, ~1500 observations,
window.max_iterations = 8 (R2LIVE Table I, FG-OPM: 26.10-30.20 ms on an i7-9700K).

Each sample is one `SlidingWindow.solve()` on a fresh synthetic window (tests/window_synth.py:
noisy observations, perturbed poses/landmarks, IMU preintegration, t_d = 20 ms to estimate).
Prints wall-clock and process-CPU median / p95 (and the minimum: on a shared, oversubscribed
machine the minimum is the closest to an unloaded run), plus the per-stage split of one solve.

    python3 benchmarks/bench_window.py [--solves 20] [--keyframes 10] [--landmarks 150] [--ref f018da4]
    (OPENBLAS_NUM_THREADS=1 is set by default: the matrices are small, BLAS threads only add
    synchronisation on a shared machine; pass --blas-threads 0 to leave it alone)

Old vs new in the same run: with --ref COMMIT (default f018da4, the solver before the speed work of
session 3) the window modules of that commit are loaded from git (window_factors, window_solver,
window) and every synthetic window is solved by both, alternating which goes first; the table
gives both and the largest relative difference of the results (landmarks, covariances, keyframes,
globals, final cost). --ref none skips the reference.

Real windows: `--capture REC --inputs FILE` runs the LIVO estimator on a recording (synchronous
window, t_d started at the truth) and pickles every keyframe handed to the window (KeyframeInput +
landmark priors); `--replay FILE` feeds them to old and new windows side by side (same inputs,
same order, marginalisation included) and reports the per-solve times of both, e.g.

    nice -n 10 python3 benchmarks/bench_window.py --capture /tmp/w3cache/building_s0_90_td20.mcap \
        --inputs /tmp/building_window_inputs.pkl
    python3 benchmarks/bench_window.py --replay /tmp/building_window_inputs.pkl

--ref-window worktree takes window.py from the working tree for the reference too (only the solver
modules from --ref): the A/B then isolates window_solver/window_factors changes while window.py is
being edited. --limit N replays only the first N keyframes (quick checks).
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
    ap.add_argument("--ref", default="f018da4", help="git commit of the reference solver, or none")
    ap.add_argument("--ref-window", choices=("commit", "worktree"), default="commit",
                    help="window.py of the reference: the commit's, or the working tree's (only the solver "
                         "modules window_factors/window_solver from --ref: isolates solver changes)")
    ap.add_argument("--capture", type=Path, help="recording to run the estimator on (writes --inputs)")
    ap.add_argument("--inputs", type=Path, help="pickle of captured window inputs (--capture)")
    ap.add_argument("--replay", type=Path, help="pickle of captured window inputs to solve old vs new")
    ap.add_argument("--threads", type=int, default=1, help="Taichi CPU threads for --capture")
    ap.add_argument("--limit", type=int, default=0, help="--replay: only the first LIMIT keyframes (0: all)")
    return ap.parse_args()


def load_reference(commit: str, window_from_worktree: bool = False) -> dict:
    """The window modules of `commit` (git show), importable side by side with the current ones:
    {"window_factors", "window_solver", "window"} as r2live_ti.estimator._ref_* modules. With
    `window_from_worktree`, window.py is the working tree's (on the commit's solver modules)."""
    import importlib.util
    import subprocess

    mods = {}
    for name in ("window_factors", "window_solver", "window"):
        if name == "window" and window_from_worktree:
            src = (REPO / "r2live_ti" / "estimator" / "window.py").read_text()
        else:
            src = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:r2live_ti/estimator/{name}.py"],
                                 capture_output=True, text=True, check=True).stdout
        for dep in ("window_factors", "window_solver"):
            src = src.replace(f"from .{dep} import", f"from ._ref_{dep} import")
        full = f"r2live_ti.estimator._ref_{name}"
        mod = importlib.util.module_from_spec(importlib.util.spec_from_loader(full, loader=None))
        mod.__package__ = "r2live_ti.estimator"
        sys.modules[full] = mod
        exec(compile(src, f"<{commit}:{name}.py>", "exec"), mod.__dict__)  # noqa: S102 - our own history
        mods[name] = mod
    return mods


def result_difference(a, b) -> float:
    """Largest relative difference between two WindowResults (max |a - b| / max |a| per quantity)."""
    import numpy as np

    def rel(u, v):
        u, v = np.asarray(u, float), np.asarray(v, float)
        return float(np.max(np.abs(u - v)) / max(float(np.max(np.abs(u))), 1e-300)) if u.size else 0.0

    d = [rel(a.P_G, b.P_G), rel(a.cov_G, b.cov_G), rel([a.td_s], [b.td_s]), rel(a.R_IC, b.R_IC),
         rel(a.p_IC, b.p_IC), rel(a.cov_globals, b.cov_globals), rel([a.cost_final], [b.cost_final])]
    if a.cov_keyframes is not None:
        d.append(rel(a.cov_keyframes, b.cov_keyframes))
    for x, y in zip(a.keyframes, b.keyframes):
        d += [rel(x.R_GI, y.R_GI), rel(x.p_GI, y.p_GI), rel(x.v_G, y.v_G), rel(x.b_g, y.b_g), rel(x.b_a, y.b_a)]
    return max(d)


def _timed_solve(w):
    t0, c0 = time.perf_counter(), time.process_time()
    res = w.solve()
    return res, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def _table(title: str, cols: dict) -> None:
    import numpy as np

    print(title)
    print("| quantity | median | p95 | min |")
    print("|---|---|---|---|")
    for name, v in cols.items():
        if len(v):
            print(f"| {name} | {np.median(v):.1f} | {np.percentile(v, 95):.1f} | {np.min(v):.1f} |")


def main() -> None:
    a = _args()
    if a.blas_threads > 0:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", str(a.blas_threads))
    sys.path[:0] = [str(REPO), str(REPO / "tests")]
    import numpy as np

    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    if a.capture is not None:
        _capture(a)
        return
    ref = load_reference(a.ref, a.ref_window == "worktree") if a.ref != "none" else None
    if a.replay is not None:
        _replay(a, ref)
        return
    cfg = window_config(pixel_noise_px=0.5, keyframes=a.keyframes, max_iterations=a.iterations)
    t = {k: [] for k in ("new wall", "new CPU", "old wall", "old CPU")}
    iters, n_obs, td_err, diff = [], [], [], 0.0
    load0 = os.getloadavg()[0]
    for seed in range(a.solves + 1):
        sw = make_window(seed=seed, K=a.keyframes, n_landmarks=a.landmarks, config=cfg, td_true=0.02,
                         pose_std=(0.002, 0.01), lm_std_m=0.3)
        classes = [("new", SlidingWindow)] + ([("old", ref["window"].SlidingWindow)] if ref else [])
        if seed % 2:
            classes = classes[::-1]                   # alternate which goes first
        out = {}
        for tag, cls in classes:
            w = cls(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
            for kf in sw.inputs:
                w.add_keyframe(kf, sw.landmarks)
            out[tag] = _timed_solve(w)
        if seed == 0:
            continue                                  # warm-up
        for tag, (res, wall, cpu) in out.items():
            t[f"{tag} wall"].append(wall)
            t[f"{tag} CPU"].append(cpu)
        res = out["new"][0]
        iters.append(res.iterations)
        n_obs.append(res.n_obs)
        td_err.append(abs(res.td_s - 0.02) * 1e3)
        if ref:
            diff = max(diff, result_difference(out["old"][0], res))
            assert out["old"][0].iterations == res.iterations
    print(f"sliding-window solve: K={a.keyframes}, landmarks={a.landmarks}, observations "
          f"{int(np.median(n_obs))} (median), max_iterations={a.iterations}, {a.solves} windows, "
          f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    _table("", {f"solve {k} time (ms)": v for k, v in t.items()}
           | {"LM iterations": iters, "abs t_d error (ms, truth 20 ms)": td_err})
    if ref:
        print(f"old = {a.ref}; largest relative difference new vs old over the windows: {diff:.2e} "
              "(same LM iterations)")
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


def _capture(a) -> None:
    """Run the LIVO estimator (synchronous window) on a.capture; pickle every window input."""
    import dataclasses
    import pickle

    import numpy as np

    from r2live_ti import runtime
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.estimator.window_worker import WindowRunner
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration
    from r2live_ti.types import PoseStamped

    runtime.init("cpu", cpu_max_num_threads=a.threads or None)
    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=True, threaded=False))
    captured, submit = [], WindowRunner.submit

    def capture(self, kf, landmarks):
        captured.append((kf, landmarks))
        return submit(self, kf, landmarks)

    WindowRunner.submit = capture
    src = open_source(a.capture)
    est = Estimator(cfg, resolve_calibration(src.calibration(), cfg), VoxelMap(cfg.map, cfg.lidar))
    t0 = time.perf_counter()
    for rec in src:
        if not isinstance(rec, PoseStamped):
            est.feed(rec)
    est.finish()
    src.close()
    WindowRunner.submit = submit
    win = est._camera.window
    with open(a.inputs, "wb") as f:
        pickle.dump({"recording": str(a.capture), "config": cfg, "camera": win.runner.window.camera,
                     "R_IC": est._camera.window.runner.window.R_IC, "td0_s": win.td0_s,
                     "g_G": win.runner.window.g_G, "inputs": captured}, f)
    cpu = np.asarray(win.runner.solve_cpu_ms)
    print(f"captured {len(captured)} keyframes from {a.capture.name} in {time.perf_counter() - t0:.0f} s -> {a.inputs}; "
          f"solve CPU ms in the run: median {np.median(cpu):.1f}, p95 {np.percentile(cpu, 95):.1f} "
          f"(load {os.getloadavg()[0]:.1f})")


def _replay(a, ref) -> None:
    """Old and new windows fed the captured inputs side by side; per-solve times of both."""
    import pickle

    import numpy as np

    from r2live_ti.estimator.window import SlidingWindow

    with open(a.replay, "rb") as f:
        d = pickle.load(f)
    cfg, inputs = d["config"], d["inputs"]
    if a.limit > 0:
        inputs = inputs[:a.limit]
    kf0 = inputs[0][0]
    R_IC, p_IC = np.asarray(kf0.R_IC), np.asarray(kf0.p_IC)
    classes = [("new", SlidingWindow)] + ([("old", ref["window"].SlidingWindow)] if ref else [])
    wins = {tag: cls(cfg, d["camera"], R_IC, p_IC, d["td0_s"], d["g_G"]) for tag, cls in classes}
    t = {f"{tag} {k}": [] for tag, _ in classes for k in ("wall", "CPU")}
    iters, diff, n_same = [], 0.0, 0
    load0 = os.getloadavg()[0]
    for i, (kf, lms) in enumerate(inputs):
        order = list(wins) if i % 2 == 0 else list(wins)[::-1]
        out = {}
        for tag in order:
            wins[tag].add_keyframe(kf, lms)
            out[tag] = _timed_solve(wins[tag])
        for tag, (_, wall, cpu) in out.items():
            t[f"{tag} wall"].append(wall)
            t[f"{tag} CPU"].append(cpu)
        iters.append(out["new"][0].iterations)
        if ref:
            diff = max(diff, result_difference(out["old"][0], out["new"][0]))
            n_same += out["old"][0].iterations == out["new"][0].iterations
    print(f"replay of {len(inputs)} captured keyframes ({Path(d['recording']).name}), window K={cfg.window.keyframes}, "
          f"max_iterations={cfg.window.max_iterations}; load average {load0:.1f} -> {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    _table("", {f"solve {k} time (ms)": v for k, v in t.items()} | {"LM iterations (new)": iters})
    if ref:
        print(f"old = {a.ref}: same LM iterations in {n_same}/{len(inputs)} solves; largest relative "
              f"difference of the results new vs old: {diff:.2e} (the windows evolve independently: "
              "differences propagate through the marginalisation priors)")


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
