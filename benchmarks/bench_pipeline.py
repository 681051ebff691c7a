"""Pipeline benchmark (issue 7, item 1): per-stage latency, real-time factor and peak memory.

For each simulated recording (Avia-like and spinning velodyne32 by default) it runs
`r2live_ti.pipeline.run` with the default configuration in a fresh process and reports
- per-stage medians / p95 / p99 in ms per frame, by frame kind (lidar scans; camera images once the
  camera update runs), from the run's timings.csv; stage names are the estimator's (preprocess,
  deskew, propagate, update, map_insert, evict, total; track, landmarks, ... for images),
- the real-time factor of the processing loop (decoding included: records are decoded while the
  loop iterates the source) and of the whole `run()` call (results folder, map.ply, report included),
- peak RSS of the process (resource.getrusage ru_maxrss) and, with --tracemalloc, the peak of
  Python-heap allocations,
- ATE RMSE (SE(3)-aligned) as a sanity check that the timed run tracked.
LIVO rows (use_camera=True on a recording with images) are printed as
"n/a (camera update not yet implemented)" while the estimator processes no camera frames.

    python3 benchmarks/bench_pipeline.py [--duration 10] [--scenario demo] [--lidars avia velodyne32]
                                         [--no-livo] [--seed 0] [--tracemalloc] [--write docs/benchmarks.md]

Recordings are cached under ~/.cache/r2live_ti/bench (see common.py). Timings vary +-30 % on
shared machines; the load average is printed with them.
"""
from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (cached_recording, fmt, machine, machine_line, markdown_table, peak_rss_mb,  # noqa: E402
                    run_child, stats_ms, write_child, write_doc_section)

STAGE_ORDER = ["preprocess", "deskew", "propagate", "update", "map_insert", "evict", "camera", "total"]
NA_CAMERA = "n/a (camera update not yet implemented)"


# ---------------------------------------------------------------------------------------------
# child: one pipeline run in a fresh process
# ---------------------------------------------------------------------------------------------

def _stage_table(timings_csv: Path) -> tuple[dict, dict]:
    """Per-stage stats keyed "kind/stage" (kind = lidar | camera | ...), and the frames of each kind."""
    with open(timings_csv) as f:
        rows = list(csv.DictReader(f))
    kinds: dict[str, int] = {}
    for r in rows:
        kinds[r.get("kind") or "lidar"] = kinds.get(r.get("kind") or "lidar", 0) + 1
    stages = [k for k in (rows[0].keys() if rows else []) if k not in ("stamp_s", "kind")]
    out = {}
    for kind in kinds:
        for s in stages:
            v = [float(r[s]) for r in rows if (r.get("kind") or "lidar") == kind and r.get(s) not in (None, "")]
            if v:
                out[f"{kind}/{s}"] = stats_ms(v)
    return out, kinds


def child(args) -> dict:
    import tracemalloc  # noqa: PLC0415

    if args.tracemalloc:
        tracemalloc.start()
    from r2live_ti import runtime  # noqa: PLC0415

    t0 = time.perf_counter()
    runtime.init("cpu")
    from r2live_ti.pipeline import run  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        res = run(args.recording, Path(tmp) / "out", None, use_camera=args.use_camera)
        t_run = time.perf_counter() - t1
        stages, kinds = _stage_table(Path(tmp) / "out" / "timings.csv")
    rep = res.report
    est = rep.get("estimator", {})
    cam_frames = sum(n for k, n in kinds.items() if k != "lidar") + int(est.get("images_processed", 0) or 0)
    acc = rep.get("accuracy", {}) or {}
    out = {"stages": stages, "kinds": kinds, "camera_frames_processed": cam_frames,
           "counts": rep.get("counts"), "processed_s": rep.get("processed_s"), "loop_wall_s": rep.get("wall_s"),
           "rtf_loop": rep.get("realtime_factor"), "run_wall_s": t_run,
           "rtf_run": (rep.get("processed_s") or 0.0) / t_run if t_run > 0 else None,
           "process_wall_s": time.perf_counter() - t0, "process_cpu_s": time.process_time(),
           "peak_rss_mb": peak_rss_mb(),
           "ate_rmse_m": acc.get("ate_rmse_m"), "images_ignored": est.get("images_ignored")}
    if args.tracemalloc:
        out["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
    return out


# ---------------------------------------------------------------------------------------------
# parent: recordings, runs, tables
# ---------------------------------------------------------------------------------------------

def _cases(args) -> list[dict]:
    cases = []
    for lidar in args.lidars:
        cases.append({"name": f"LIO, {args.scenario} {lidar}", "lidar": lidar, "camera": False, "use_camera": False})
    if not args.no_livo:
        cases.append({"name": f"LIVO, {args.scenario} avia + camera", "lidar": "avia", "camera": True,
                      "use_camera": True})
    return cases


def _run_case(args, case) -> dict:
    path, summary = cached_recording(args.scenario, seed=args.seed, duration_s=args.duration, lidar=case["lidar"],
                                     camera=case["camera"])
    extra = ["--recording", str(path)] + (["--use-camera"] if case["use_camera"] else []) + \
        (["--tracemalloc"] if args.tracemalloc else [])
    print(f"[bench] running {case['name']} on {path.name}", file=sys.stderr, flush=True)
    res = run_child(Path(__file__), extra)
    res.update(case=case["name"], use_camera=case["use_camera"], recording=path.name,
               path_length_m=summary.get("path_length_m"), file_mb=summary.get("file_mb"))
    return res


def _stage_rows(results: list[dict]) -> list[list]:
    rows = []
    for r in results:
        if r["use_camera"] and r["camera_frames_processed"] == 0:
            rows.append([r["case"], NA_CAMERA, "", "", "", "", ""])
            continue
        for kind in r["kinds"]:
            names = [k.split("/", 1)[1] for k in r["stages"] if k.startswith(kind + "/")]
            names = [s for s in STAGE_ORDER if s in names] + sorted(set(names) - set(STAGE_ORDER))
            for s in names:
                st = r["stages"][f"{kind}/{s}"]
                rows.append([r["case"], kind, s, st["median"], st["p95"], st["p99"], st["n"]])
    return rows


def _run_rows(results: list[dict]) -> list[list]:
    rows = []
    for r in results:
        if r["use_camera"] and r["camera_frames_processed"] == 0:
            rows.append([r["case"], NA_CAMERA] + [""] * 7)
            continue
        rows.append([r["case"], fmt(r["processed_s"], 1), fmt(r["loop_wall_s"], 1), fmt(r["rtf_loop"]),
                     fmt(r["run_wall_s"], 1), fmt(r["rtf_run"]), fmt(r["process_cpu_s"], 1),
                     fmt(r["peak_rss_mb"], 0), fmt(r["ate_rmse_m"], 3)])
    return rows


def report(results: list[dict], args, m: dict) -> str:
    cmd = (f"python3 benchmarks/bench_pipeline.py --scenario {args.scenario} --duration {args.duration:g} "
           f"--lidars {' '.join(args.lidars)}{' --no-livo' if args.no_livo else ''} --write docs/benchmarks.md")
    lines = [f"Machine: {machine_line(m)}.", "", f"Regenerate: `{cmd}`", "",
             "Per-stage latency per frame (ms), by frame kind (lidar = one scan, camera = one image); `total` is "
             "the whole frame, the other stages are its parts:",
             "", markdown_table(["run", "frame", "stage", "median ms", "p95 ms", "p99 ms", "frames"], _stage_rows(results)),
             "", "Whole run (loop = decoding + estimator, real-time factor = recording seconds / wall seconds; "
             "run = the whole `pipeline.run()` call incl. results folder, map.ply and report; process CPU = user+system "
             "CPU seconds of the run's process (Taichi init and compile included; less sensitive to other load than "
             "wall time); peak RSS = ru_maxrss of that process):", "",
             markdown_table(["run", "recording s", "loop wall s", "RTF loop", "run wall s", "RTF run",
                             "process CPU s", "peak RSS MB", "ATE RMSE m"], _run_rows(results))]
    if any("tracemalloc_peak_mb" in r for r in results):
        lines += ["", "Python-heap peak (tracemalloc): " + ", ".join(
            f"{r['case']}: {r.get('tracemalloc_peak_mb', 0):.0f} MB" for r in results)]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="recording length, s (default 10)")
    ap.add_argument("--scenario", default="demo", help="demo | building | tunnel | aggressive")
    ap.add_argument("--lidars", nargs="+", default=["avia", "velodyne32"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-livo", action="store_true", help="skip the LIVO (camera) row")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace the Python-heap peak (slower)")
    ap.add_argument("--write", type=Path, help="write the tables into this markdown file's 'pipeline' section")
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    ap.add_argument("--recording", help=argparse.SUPPRESS)
    ap.add_argument("--use-camera", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_out:
        write_child(args.child_out, child(args))
        return 0
    m = machine()
    results = [_run_case(args, c) for c in _cases(args)]
    text = report(results, args, m)
    print(text)
    if args.write:
        write_doc_section(args.write, "pipeline", "## Pipeline: per-stage latency, real-time factor, memory\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
