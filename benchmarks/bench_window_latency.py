"""Does the sliding window delay the filter? (issue 8: "it never delays the filter"). The filter's
per-frame latency (FrameProcessed timings "total", ms; camera and LiDAR frames, median / p95) on one
recording with the window off, synchronous, on a worker thread and in a worker process, all in one
run (same process, same Taichi runtime), so the modes see the same machine.

    OPENBLAS_NUM_THREADS=1 python3 benchmarks/bench_window_latency.py [--recording PATH]
        [--modes off sync thread process] [--rounds 1] [--threads 0] [--end-s 20]

Default recording: the tunnel of benchmarks/bench_window_e2e.py (seed 1, 20 s, camera stamps 20 ms
late, /tmp/w3cache/tunnel_s1_20_td20.mcap, simulated there when missing). Modes: off, sync,
thread (window.worker: thread), process (window.worker: process, SCHED_IDLE worker) and
process_normal (the worker process at normal priority: no GIL shared, but equal CPU share). Rounds alternate the mode
order (forward, then reversed) to cancel drift in the machine's load. "sync" runs the solve inside
the IMU hook between filter updates, outside the frame timings (its cost shows in the run's wall
time, not in the latency). For thread/process the solve CPU time is the solving thread's / worker
process's; `merged` counts solves skipped because keyframes arrived during a solve.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
DEFAULT_REC = Path("/tmp/w3cache/tunnel_s1_20_td20.mcap")
MODES = {"off": dict(enabled=False), "sync": dict(enabled=True, threaded=False),
         "thread": dict(enabled=True, threaded=True, worker="thread"),
         "process": dict(enabled=True, threaded=True, worker="process"),
         "process_normal": dict(enabled=True, threaded=True, worker="process")}    # worker at nice 0
PRIORITY = {"process": "idle", "process_normal": "normal"}


def run_mode(path: Path, mode: str, end_s: float | None) -> dict:
    import numpy as np

    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration
    from r2live_ti.types import PoseStamped

    from r2live_ti.estimator.window_worker import WindowRunner

    WindowRunner.default_priority = PRIORITY.get(mode, "idle")
    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, **MODES[mode]))
    src = open_source(path)
    cal = resolve_calibration(src.calibration(), cfg)
    est = Estimator(cfg, cal, VoxelMap(cfg.map, cfg.lidar))
    lat = {"camera": [], "lidar": []}

    def on_event(ev) -> None:
        if type(ev).__name__ == "FrameProcessed":
            lat["camera" if ev.kind == "camera" else "lidar"].append(float((ev.timings or {}).get("total", np.nan)))

    est.subscribe(on_event)
    t_first = None
    w0, c0 = time.perf_counter(), time.process_time()
    for rec in src:
        if isinstance(rec, PoseStamped):
            continue
        t_first = rec.stamp_ns if t_first is None else t_first
        if end_s is not None and (rec.stamp_ns - t_first) * 1e-9 > end_s:
            break
        est.feed(rec)
    est.finish()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    src.close()
    out = {"mode": mode, "wall_s": wall, "cpu_s": cpu, "load": os.getloadavg()[0]}
    for k, v in lat.items():
        v = np.asarray([x for x in v if np.isfinite(x)])
        out[k] = (float(np.median(v)), float(np.percentile(v, 95)), int(v.size)) if v.size else (np.nan, np.nan, 0)
    win = getattr(getattr(est, "_camera", None), "window", None)
    if win is not None:
        sc = np.asarray(win.runner.solve_cpu_ms, float)
        st = win.stats
        out.update(solves=st.solves, merged=st.merged, failed=st.failed, crashed=st.crashed,
                   worker=win.runner.mode, solve_cpu=(float(np.median(sc)), float(np.percentile(sc, 95))) if sc.size else None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recording", type=Path, default=DEFAULT_REC)
    ap.add_argument("--modes", nargs="*", default=["off", "sync", "thread", "process"], choices=list(MODES))
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="Taichi CPU threads (0: Taichi's default, all cores)")
    ap.add_argument("--end-s", type=float, default=None, help="stop after this many seconds of recording")
    a = ap.parse_args()
    sys.path[:0] = [str(REPO / "benchmarks")]
    if not a.recording.exists():
        from bench_window_e2e import recording  # noqa: PLC0415 - simulates the tunnel case once

        a.recording = recording("tunnel", a.recording.parent)
    from r2live_ti import runtime

    runtime.init("cpu", cpu_max_num_threads=a.threads or None)
    rows = []
    for r in range(a.rounds):
        for mode in (a.modes if r % 2 == 0 else a.modes[::-1]):
            res = run_mode(a.recording, mode, a.end_s)
            rows.append(res)
            print(f"round {r} {mode}: {res}", file=sys.stderr, flush=True)
    print(f"filter latency per frame, {a.recording.name}, {os.cpu_count()} cores, Taichi threads "
          f"{a.threads or 'default'}, {a.rounds} round(s)")
    print("| mode | camera total ms (median / p95) | LiDAR total ms (median / p95) | frames cam/LiDAR | "
          "solves (merged) | solve CPU ms (median / p95) | run wall / CPU s | load avg |")
    print("|---|---|---|---|---|---|---|---|")
    for res in rows:
        c, li = res["camera"], res["lidar"]
        sc = res.get("solve_cpu")
        solves = f"{res['solves']} ({res['merged']})" if "solves" in res else "-"
        scs = f"{sc[0]:.1f} / {sc[1]:.1f}" if sc else "-"
        name = res["mode"] + (f" [ran as {res['worker']}]" if res.get("worker") not in (None, "sync", res["mode"])
                              and not res["mode"].startswith(res.get("worker", "-")) else "")
        print(f"| {name} | {c[0]:.1f} / {c[1]:.1f} | {li[0]:.1f} / {li[1]:.1f} | {c[2]}/{li[2]} | {solves} | {scs} | "
              f"{res['wall_s']:.0f} / {res['cpu_s']:.0f} | {res['load']:.1f} |")


if __name__ == "__main__":
    main()
