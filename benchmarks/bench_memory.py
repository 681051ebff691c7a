"""Resident memory of a long LIO run (issues 4 and 6): RSS sampled against processed data time.

Simulates the `building` loop without a camera (cached outside the repository, see common.py),
runs the whole pipeline in this process (odometry voxel map + dense map streamed to disk) and
samples the process RSS every 10 s of data. Prints RSS per minute of data and the growth between
minute 2 and the end of the run.

    python3 benchmarks/bench_memory.py [--duration S] [--seed N] [--write docs/benchmarks.md]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import cached_recording, machine_line, markdown_table, write_doc_section  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None, help="seconds of the building loop (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dense-budget", type=int, default=None,
                    help="map.dense_max_voxels_in_memory for this run (default: the config default)")
    ap.add_argument("--write", default=None, help="write the table into this markdown file")
    args = ap.parse_args()

    from r2live_ti import pipeline, runtime  # noqa: PLC0415
    from r2live_ti.config import from_dict  # noqa: PLC0415

    cfg = from_dict({"map": {"dense_max_voxels_in_memory": args.dense_budget}} if args.dense_budget else {})

    runtime.init("cpu")
    rec, _ = cached_recording("building", seed=args.seed, duration_s=args.duration, camera=False)
    samples: list[tuple[float, float]] = []

    def on_progress(p):
        if not samples or p.processed_s - samples[-1][0] >= 10.0:
            samples.append((p.processed_s, rss_mb()))

    with tempfile.TemporaryDirectory() as tmp:
        res = pipeline.run(rec, Path(tmp) / "out", cfg, use_camera=False, on_progress=on_progress)
    samples.append((res.report["processed_s"], rss_mb()))
    rows = [[f"{t / 60:.1f}", f"{m:.0f}"] for t, m in samples if int(t) % 60 < 10 or t == samples[-1][0]]
    at2 = next((m for t, m in samples if t >= 120), None)
    peak_after = max((m for t, m in samples[:-1] if t >= 120), default=None)  # during the run, not after export
    growth = (peak_after - at2) / at2 * 100 if at2 and peak_after else float("nan")
    acc = res.report.get("accuracy", {})
    budget = cfg.map.dense_max_voxels_in_memory
    text = (f"Dense-map in-memory budget {budget} voxels. Recording: building loop, {res.report['processed_s']:.0f} s of data, LIO + dense map, "
            f"{res.report['counts']['frames']} frames; map: {res.report.get('map', {}).get('points')} dense points; "
            f"ATE RMSE {acc.get('ate_rmse_m', float('nan')):.3f} m.\n\n"
            + markdown_table(["data minute", "RSS MB"], rows)
            + f"\n\nRSS growth from minute 2 to the highest sample after it (before the final export): {growth:+.1f} %; after the export {samples[-1][1]:.0f} MB  (machine: {machine_line()})\n")
    print(text)
    if args.write:
        write_doc_section(args.write, "memory", "## Memory of a long run\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
