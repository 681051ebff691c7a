"""Resident memory of a long LIO run (issues 4 and 6): RSS sampled against processed data time.

Default (`--mode loop`, the issue-4 criterion): a CLOSED-LOOP recording replayed many times.
The demo world's walk is re-routed so that it ends exactly at its start state (same position,
heading, tilt, at rest; checked below to 1e-6), simulated once (cached outside the repository,
see common.py), and replayed `--laps` times by `LoopSource` with stamps shifted by one lap per
replay, so the estimator sees one continuous, physically consistent recording of laps x ~31 s.
The whole pipeline runs in this process (`pipeline.run`: odometry voxel map + dense map streamed
to disk, as `r2live-mapper run` does); RSS is sampled every 10 s of data. Prints RSS per minute
of data and the growth between minute 2 and minute 10 (the issue wants < 10 %).

`--mode straight`: the previous benchmark, one pass of the whole building loop (317 s).

    python3 benchmarks/bench_memory.py [--laps 21] [--seed N] [--write docs/benchmarks.md]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (CACHE, _sim_hash, cached_recording, machine_line, markdown_table,  # noqa: E402
                    write_doc_section)

# The demo walk of r2live_ti/sim/world.py with its last two key points replaced so that the path
# returns to (2.0, 1.5) heading +y, as it left: start state == end state (both at rest).
CLOSED_DEMO_KEY = [(2.0, 1.5), (2.0, 3.5), (4.4, 3.5), (4.4, 2.5), (7.6, 2.5), (10.4, 1.4), (10.4, 3.6),
                   (8.2, 3.6), (7.6, 2.5), (4.4, 2.5), (3.4, 0.7), (2.0, 0.7), (2.0, 1.5)]


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def install_closed_demo() -> None:
    """Replace the demo world builder by the closed-loop variant (same rooms, walls, clutter rule)."""
    import r2live_ti.sim.world as W  # noqa: PLC0415

    def build_demo_closed(seed: int):
        bld = W.WorldBuilder("demo", seed)
        H = 2.8
        W._room_shell(bld, [(0, 0, 6, 5), (6, 0, 12, 5)], H)
        for a, b in [((0, 0), (12, 0)), ((12, 0), (12, 5)), ((0, 5), (12, 5)), ((0, 0), (0, 5))]:
            bld.wall(a, b, thickness=0.2, height=H, mat=W._wall_materials(bld.rng))
        bld.wall((6, 0), (6, 5), thickness=0.15, height=H, mat=W._wall_materials(bld.rng), doors=((2.5, 1.6),))
        wp = W.rounded_path(CLOSED_DEMO_KEY, z=1.4, radius_m=0.7, spacing_m=0.4)
        W._add_clutter(bld, (0.15, 0.15, 11.85, 4.85), 8, W._dense_xy(wp), min_path_m=1.0,
                       size_range=((0.3, 1.0), (0.3, 1.0), (0.4, 1.8)))
        return bld.build(wp, {"kind": "demo-closed-loop"})

    W._build_demo = build_demo_closed


def check_closed(seed: int) -> float:
    """Largest difference between the start and end state (position m, rotation entries, velocity)."""
    import numpy as np  # noqa: PLC0415

    from r2live_ti.sim.scenarios import get_scenario  # noqa: PLC0415
    from r2live_ti.sim.trajectory import build_trajectory  # noqa: PLC0415
    from r2live_ti.sim.world import build_world  # noqa: PLC0415

    w = build_world("demo", seed)
    tr = build_trajectory(w.waypoints, get_scenario("demo").motion, seed=seed, clearance_fn=w.min_distance)
    a, b = tr.evaluate(np.array([0.0])), tr.evaluate(np.array([tr.duration_s]))
    return float(max(np.abs(a.p_GI - b.p_GI).max(), np.abs(a.R_GI - b.R_GI).max(), np.abs(a.v_G - b.v_G).max(),
                     np.abs(a.omega_I - b.omega_I).max()))


def closed_loop_recording(seed: int) -> Path:
    """Simulate the closed demo loop once (child process) and cache it beside the other recordings."""
    folder = CACHE / _sim_hash()
    path = folder / f"demo_closedloop_avia_full_s{seed}_nocam.mcap"
    if path.exists():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    code = ("import sys\nsys.path.insert(0, %r)\nimport bench_memory as bm\nbm.install_closed_demo()\n"
            "from r2live_ti import runtime\nruntime.init('cpu')\nfrom r2live_ti.sim import simulate\n"
            "simulate('demo', %r, seed=%d, duration_s=1e4, camera=False)\n"
            % (str(Path(__file__).resolve().parent), str(path) + ".tmp", seed))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    Path(str(path) + ".tmp").replace(path)
    print(f"[bench] simulated the closed demo loop in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return path


class LoopSource:
    """Replays one recording `laps` times; lap k's stamps are shifted by k * period_ns, the period
    being the recording's span plus one IMU period (so lap k+1's first IMU sample follows lap k's
    last one by one sample interval). Records keep their types; only `stamp_ns` changes."""

    def __init__(self, path: Path, laps: int, **options):
        from r2live_ti.io.sources import open_source  # noqa: PLC0415

        self.path, self.laps, self._options = Path(path), int(laps), options
        self._open = lambda: open_source(self.path, **self._options)
        first = self._open()
        self.report = first.report
        self._calib = first.calibration()
        self._topics = first.topics()
        spans = [(t.first_ns, t.last_ns) for t in self._topics if t.role and t.first_ns is not None]
        t_min, t_max = min(a for a, _ in spans), max(b for _, b in spans)
        rate = float((self._calib.get("imu") or {}).get("rate_hz") or 200.0)
        self.period_ns = int(t_max - t_min) + int(round(1e9 / rate))
        first.close()

    def topics(self):
        return self._topics

    def calibration(self) -> dict:
        return dict(self._calib)

    def __iter__(self):
        for k in range(self.laps):
            src = self._open()
            shift = k * self.period_ns
            try:
                for rec in src:
                    yield rec if shift == 0 else dataclasses.replace(rec, stamp_ns=rec.stamp_ns + shift)
            finally:
                src.close()

    def close(self) -> None:
        pass


def register_loop_source() -> None:
    """Make `open_source("x.loop.json")` return a LoopSource ({"path": ..., "laps": N})."""
    from r2live_ti.io.sources import base  # noqa: PLC0415

    def probe(p: Path) -> bool:
        return p.name.endswith(".loop.json")

    def opener(p: Path, **options):
        spec = json.loads(p.read_text())
        return LoopSource(Path(spec["path"]), int(spec["laps"]), **options)

    base.register("loop", probe, opener)


def growth_table(samples: list[tuple[float, float]], final_s: float) -> tuple[list, float, float | None]:
    rows = [[f"{t / 60:.1f}", f"{m:.0f}"] for t, m in samples if int(t) % 60 < 10 or t == final_s]
    at2 = next((m for t, m in samples if t >= 120), None)
    at10 = next((m for t, m in samples if t >= 600), None)
    peak = max((m for t, m in samples[:-1] if 120 <= t <= 600), default=None)
    growth = (peak - at2) / at2 * 100 if at2 and peak else float("nan")
    return rows, growth, at10


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("loop", "straight"), default="loop")
    ap.add_argument("--laps", type=int, default=21, help="replays of the closed loop (~31 s each; 21 = 10.7 min)")
    ap.add_argument("--duration", type=float, default=None, help="straight mode: seconds of the building loop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dense-budget", type=int, default=None,
                    help="map.dense_max_voxels_in_memory for this run (default: the config default)")
    ap.add_argument("--write", default=None, help="write the table into this markdown file")
    args = ap.parse_args()

    from r2live_ti import pipeline, runtime  # noqa: PLC0415
    from r2live_ti.config import from_dict  # noqa: PLC0415

    cfg = from_dict({"map": {"dense_max_voxels_in_memory": args.dense_budget}} if args.dense_budget else {})
    runtime.init("cpu")
    tmp = tempfile.TemporaryDirectory()
    if args.mode == "loop":
        install_closed_demo()
        mismatch = check_closed(args.seed)
        base_rec = closed_loop_recording(args.seed)
        register_loop_source()
        rec = Path(tmp.name) / "demo_closed.loop.json"
        rec.write_text(json.dumps({"path": str(base_rec), "laps": args.laps}))
        what = (f"closed demo loop (start/end state mismatch {mismatch:.1e}) replayed {args.laps} times")
    else:
        rec, _ = cached_recording("building", seed=args.seed, duration_s=args.duration, camera=False)
        what = "building loop, one pass"
    samples: list[tuple[float, float]] = []

    def on_progress(p):
        if not samples or p.processed_s - samples[-1][0] >= 10.0:
            samples.append((p.processed_s, rss_mb()))

    t0 = time.perf_counter()
    res = pipeline.run(rec, Path(tmp.name) / "out", cfg, use_camera=False, on_progress=on_progress)
    wall = time.perf_counter() - t0
    samples.append((res.report["processed_s"], rss_mb()))
    tmp.cleanup()
    rows, growth, at10 = growth_table(samples, samples[-1][0])
    acc = res.report.get("accuracy", {})
    budget = cfg.map.dense_max_voxels_in_memory
    text = (f"Recording: {what}; {res.report['processed_s']:.0f} s of data in {wall:.0f} s wall, LIO + dense map "
            f"(in-memory budget {budget} voxels), {res.report['counts']['frames']} frames; dense map "
            f"{res.report.get('map', {}).get('points')} points; ATE RMSE {acc.get('ate_rmse_m', float('nan')):.3f} m.\n\n"
            + markdown_table(["data minute", "RSS MB"], rows)
            + f"\n\nRSS growth from minute 2 to the highest sample up to minute 10: {growth:+.1f} % "
              f"(minute 10: {at10 if at10 is None else round(at10)} MB; target < 10 %); after the export "
              f"{samples[-1][1]:.0f} MB  (machine: {machine_line()})\n")
    print(text)
    if args.write:
        write_doc_section(args.write, "memory", "## Memory of a long run\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
