"""`run` and `demo`: the pipeline with a progress bar, clean Ctrl-C/SIGTERM and a summary table."""
from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from .formatting import format_run_summary


@contextmanager
def _stop_on_signals():
    """SIGINT/SIGTERM set an event instead of killing the run; the pipeline then writes its files."""
    stop = threading.Event()

    def handler(signum, _frame):
        if stop.is_set():  # a second Ctrl-C: give up at once
            raise KeyboardInterrupt
        stop.set()
        print(f"\nr2live-mapper: {signal.Signals(signum).name} received, finishing the outputs...", file=sys.stderr)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _progress_bar(enabled: bool, total_s: float | None):
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=round(total_s, 1) if total_s else None, unit="s", desc="mapping", file=sys.stderr,
               bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}{postfix}]")

    def update(p):
        bar.n = round(p.processed_s, 1)
        h = p.health or {}
        post = {"rtf": f"{p.realtime_factor:.2f}x", "frames": p.frames}
        if "inliers" in h:
            post["inliers"] = h["inliers"]
        bar.set_postfix(post, refresh=True)

    return bar, update


def _recording_span_s(path) -> float | None:
    try:
        from r2live_ti.io.sources import open_source

        src = open_source(path)
        try:
            spans = [t for t in src.topics() if t.first_ns is not None and t.last_ns is not None]
            return max((t.last_ns - min(s.first_ns for s in spans)) * 1e-9 for t in spans) if spans else None
        finally:
            src.close()
    except Exception:  # noqa: BLE001 - only for the progress bar's total
        return None


def execute_run(dataset, out, config, *, arch: str, use_camera: bool, start_s=None, end_s=None,
                progress: bool = True, viewer=None):
    from r2live_ti import pipeline, runtime
    from r2live_ti.config import load_config

    cfg = load_config(config) if not hasattr(config, "runtime") else config
    runtime.init(arch or cfg.runtime.arch, cpu_max_num_threads=cfg.runtime.cpu_threads or None)
    total = _recording_span_s(dataset) if progress else None
    bar, update = _progress_bar(progress and sys.stderr.isatty(), total)
    with _stop_on_signals() as stop:
        kw = dict(use_camera=use_camera, start_s=start_s, end_s=end_s, on_progress=update, stop=stop)
        if viewer is not None:
            kw = viewer.pipeline_kwargs(kw)  # subscribes the viewer, chains on_progress, binds stop
        try:
            result = pipeline.run(dataset, out, cfg, **kw)
        finally:
            if bar is not None:
                bar.close()
    return result


def run_command(args) -> int:
    from .view import finish_live_view, live_viewer_for

    viewer = live_viewer_for(args)  # None without --view; fails fast without a display
    try:
        result = execute_run(args.dataset, args.out, args.config, arch=args.arch, use_camera=not args.no_camera,
                             start_s=args.start, end_s=args.end, progress=not args.no_progress, viewer=viewer)
        print(format_run_summary(result))
        finish_live_view(viewer, result)
    finally:
        if viewer is not None:
            viewer.close()
    return 130 if result.interrupted else 0


def demo_command(args) -> int:
    from r2live_ti import runtime
    from r2live_ti.sim import simulate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runtime.init(args.arch)
    rec = out / "demo.mcap"
    print(f"simulating the demo world -> {rec}", file=sys.stderr)
    simulate("demo", rec, seed=args.seed, duration_s=args.duration, compressed_images=True)
    result = execute_run(rec, out / "results", None, arch=args.arch, use_camera=not args.no_camera,
                         progress=not args.no_progress)
    print(format_run_summary(result))
    print(f"\nrecording: {rec}\nresults:   {result.out_dir}/ (trajectory.tum, report.json, timings.csv, ...)")
    return 130 if result.interrupted else 0
