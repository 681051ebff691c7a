"""Headless batch reconstruction: one results folder per recording, one summary, failures isolated.

Each recording runs in its own process (Taichi state is per process), `workers` at a time. A
recording that fails is reported with its one-line reason; the others go on.
"""
from __future__ import annotations

import multiprocessing as mp
import re
import time
from pathlib import Path


def _folder_name(path: Path, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", path.stem if path.is_file() else path.name) or "recording"
    name, i = base, 1
    while name in used:
        i += 1
        name = f"{base}_{i}"
    used.add(name)
    return name


def _run_one(job: tuple[str, str, str | None, str, bool]) -> dict:
    dataset, out_dir, config, arch, use_camera = job
    t0 = time.perf_counter()
    row = {"dataset": dataset, "out_dir": out_dir, "ok": False, "error": None, "frames": 0,
           "processed_s": 0.0, "wall_s": 0.0, "ate_rmse_m": None}
    try:
        from r2live_ti import pipeline, runtime  # noqa: PLC0415 - imported in the worker process

        runtime.init(arch)
        rep = pipeline.run(dataset, out_dir, config, use_camera=use_camera).report
        row.update(ok=True, frames=rep["counts"]["frames"], processed_s=rep.get("processed_s", 0.0),
                   ate_rmse_m=(rep.get("accuracy") or {}).get("ate_rmse_m"))
    except Exception as exc:  # noqa: BLE001 - a failing recording must not stop the batch
        row["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    row["wall_s"] = time.perf_counter() - t0
    return row


def run_batch(datasets: list[str | Path], out_dir: str | Path, *, config: str | Path | None = None,
              workers: int = 1, arch: str = "cpu", use_camera: bool = True) -> list[dict]:
    """Process every recording into `out_dir/<name>/`; returns one summary row per recording."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    used: set[str] = set()
    jobs = [(str(d), str(out / _folder_name(Path(d), used)), str(config) if config else None, arch, use_camera)
            for d in datasets]
    if workers <= 1:
        # still one process per recording, so a crash or leaked Taichi state stays contained
        ctx = mp.get_context("spawn")
        rows = []
        for job in jobs:
            with ctx.Pool(1) as pool:
                rows.append(pool.apply(_run_one, (job,)))
        return rows
    with mp.get_context("spawn").Pool(workers) as pool:
        return pool.map(_run_one, jobs, chunksize=1)


def format_batch(rows: list[dict]) -> str:
    from r2live_ti.apps.mapper.formatting import table  # noqa: PLC0415

    body = [[Path(r["dataset"]).name, "ok" if r["ok"] else "FAILED", r["frames"], round(r["processed_s"], 1),
             round(r["wall_s"], 1), r["ate_rmse_m"], r["out_dir"] if r["ok"] else r["error"]] for r in rows]
    n_ok = sum(r["ok"] for r in rows)
    return (table(["recording", "status", "frames", "data_s", "wall_s", "ate_rmse_m", "results / reason"], body,
                  "llrrrrl") + f"\n{n_ok}/{len(rows)} recordings processed")
