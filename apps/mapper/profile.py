"""`profile`: a run with Taichi's kernel profiler on the CPU backend; per-kernel and per-stage tables."""
from __future__ import annotations

import re
from collections import defaultdict

import numpy as np

from .formatting import table


def kernel_table(records: list[tuple[str, float]]) -> list[list]:
    """Rows [kernel, count, total_ms, mean_ms, p95_ms] sorted by total time."""
    by_name: dict[str, list[float]] = defaultdict(list)
    for name, ms in records:
        by_name[_clean_kernel_name(name)].append(ms)
    rows = []
    for name, v in by_name.items():
        a = np.asarray(v)
        rows.append([name, int(a.size), float(a.sum()), float(a.mean()), float(np.percentile(a, 95))])
    return sorted(rows, key=lambda r: -r[2])


def _clean_kernel_name(name: str) -> str:
    # Taichi names launches like "voxel_insert_c80_0_kernel_2_range_for": keep the Python name
    m = re.match(r"(.+?)_c\d+_\d+", name)
    return m.group(1) if m else name


def stage_table(report: dict) -> list[list]:
    return [[stage, s["count"], s["mean_ms"] * s["count"], s["mean_ms"], s["p95_ms"]]
            for stage, s in report.get("timing", {}).items()]


def profile_command(args) -> int:
    from r2live_ti import pipeline, runtime
    from r2live_ti.config import load_config

    cfg = load_config(args.config)
    runtime.init("cpu", kernel_profiler=True, cpu_max_num_threads=cfg.runtime.cpu_threads or None)
    result = pipeline.run(args.dataset, args.out, cfg, use_camera=not args.no_camera, start_s=args.start,
                          end_s=args.end)
    kernels = kernel_table(runtime.kernel_profile_records())
    headers = ["count", "total_ms", "mean_ms", "p95_ms"]
    print("per kernel (Taichi kernel profiler, CPU backend):")
    print(table(["kernel"] + headers, kernels, "lrrrr"))
    print("\nper stage (wall clock after ti.sync()):")
    print(table(["stage"] + headers, stage_table(result.report), "lrrrr"))
    return 0
