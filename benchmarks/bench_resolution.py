"""map.resolution auto: what it picks per recording, and the default pipeline run it leads to.

    python benchmarks/bench_resolution.py measure [RECORDING ...]   # cached sims + nuScenes + synthetic
    python benchmarks/bench_resolution.py run RECORDING [--threads 1] [--lio] [--set map.resolution=fixed]

`measure` prints, per recording, the planar-patch radius of each of the first scans (m), the choice
and the time the resolution took. `run` runs `r2live_ti.pipeline.run` with the default config
(map.resolution auto), except that map.ply and report.html are not written (they do not change the
trajectory), and prints the resolved map, ATE (SE(3)), RPE and the per-scan stage times (median / p95).
A RECORDING is a path or the name of a cached simulation (benchmarks/common.py cache), e.g.
building_avia_full_s0_nocam.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE  # noqa: E402

NUSCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes_lidar_keyframes_0_19"
DEFAULT_SET = ("building_avia_full_s0_nocam", "tunnel_avia_40s_s0_nocam", "demo_avia_10s_s0_nocam",
               "building_velodyne32_90s_s0_nocam", "demo_velodyne32_10s_s0_nocam")


def _find(name: str) -> Path:
    p = Path(name)
    if p.exists():
        return p
    hits = sorted(CACHE.glob(f"*/{name}.mcap"), key=lambda q: q.stat().st_mtime, reverse=True)
    if not hits:
        raise SystemExit(f"{name}: not a path and not in the cache {CACHE}")
    return hits[0]


def _nuscenes_scans(n: int) -> list:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_map_nuscenes import read_pcd  # noqa: PLC0415

    out = []
    for i in range(n):
        P = read_pcd(NUSCENES / "clouds" / f"{i}.pcd")
        out.append(P[np.isfinite(P).all(axis=1)])
    return out


def _synthetic_scans(n: int) -> list:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_estimator import make_scan  # noqa: PLC0415

    rng = np.random.default_rng(0)
    return [make_scan(0.1 * k, rng)[0] for k in range(n)]


def measure(names: list[str]) -> None:
    from r2live_ti.config import Config
    from r2live_ti.map.resolution import resolve_map_resolution
    from r2live_ti.pipeline import first_scans

    cfg = Config()
    rows = []
    for name in names or list(DEFAULT_SET) + ["nuscenes", "test_estimator_synthetic"]:
        t0 = time.perf_counter()
        if name == "nuscenes":
            if not (NUSCENES / "clouds" / "0.pcd").is_file():
                print(f"nuScenes keyframes not found at {NUSCENES}: skipped")
                continue
            scans, calib = _nuscenes_scans(cfg.map.auto_probe_scans), {}
        elif name == "test_estimator_synthetic":
            scans, calib = _synthetic_scans(cfg.map.auto_probe_scans), {}
        else:
            from r2live_ti.io.sources import open_source  # noqa: PLC0415

            path = _find(name)
            src = open_source(path, io_config=cfg.io, roles=("lidar",))
            calib = src.calibration()
            src.close()
            scans = first_scans(path, cfg, cfg.map.auto_probe_scans)
        t1 = time.perf_counter()
        res = resolve_map_resolution(cfg, scans, calib)
        t2 = time.perf_counter()
        per = ", ".join(f"{r:.3f}" for r in res.patch_radius_per_scan_m)
        rows.append(f"| {name} | {len(getattr(scans[0], 'points_xyz', scans[0])) if scans else 0} | {per} | {res.choice} ({res.voxel_size_m:g} m) "
                    f"| {(t1 - t0) * 1e3:.0f} | {(t2 - t1) * 1e3:.0f} |")
    print("| recording | points in scan 1 | planar-patch radius per scan (m) | choice | read ms | measure ms |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))


def run(name: str, threads: int, lio: bool, sets: list[str]) -> None:
    from r2live_ti import runtime

    runtime.init("cpu", cpu_max_num_threads=threads or None)
    from r2live_ti.config import Config, replace
    from r2live_ti.pipeline import run as pipeline_run

    over: dict = {"output": {"write_map": False, "report_html": False}}
    for it in sets:
        key, _, val = it.partition("=")
        sec, _, k = key.partition(".")
        try:
            v = float(val) if "." in val or "e" in val.lower() else int(val)
        except ValueError:
            v = val
        over.setdefault(sec, {})[k] = v
    cfg = replace(Config(), **over)
    path = _find(name)
    out = Path(tempfile.mkdtemp(prefix="bench_resolution_"))
    t0 = time.perf_counter()
    res = pipeline_run(path, out, cfg, use_camera=not lio)
    wall = time.perf_counter() - t0
    rep = res.report
    mr = rep["map_resolution"]
    print(f"{path.name}: {rep['counts']['frames']} frames, wall {wall:.0f} s, out {out}")
    print(f"map: {mr['choice']} voxel {mr['voxel_size_m']} m, radius {mr['max_knn_dist_m']} m, "
          f"capacity {mr['capacity_voxels']} ({mr['reason']})")
    acc = rep.get("accuracy", {})
    print(f"ATE (SE3) rmse {acc.get('ate_rmse_m', float('nan')):.4f} m, max {acc.get('ate_max_m', float('nan')):.4f} m, "
          f"matched {acc.get('matched')}")
    for length, s in acc.get("rpe", {}).get("segments", {}).get("lengths", {}).items():
        if s.get("n"):
            print(f"RPE {length} m: {s['trans_pct_mean']:.3f} %  {s['rot_deg_per_100m_mean']:.3f} deg/100m (n={s['n']})")
    tk = rep.get("timing_by_kind", {}).get("lidar", rep.get("timing", {}))
    for st in ("total", "update", "map_insert"):
        if st in tk:
            print(f"{st}: median {tk[st]['median_ms']:.2f} ms, p95 {tk[st]['p95_ms']:.2f} ms")
    print(f"load average {os.getloadavg()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("measure")
    m.add_argument("names", nargs="*")
    r = sub.add_parser("run")
    r.add_argument("name")
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--lio", action="store_true", help="no camera (LIO only)")
    r.add_argument("--set", action="append", default=[], help="config override section.key=value")
    args = ap.parse_args()
    if args.cmd == "measure":
        measure(args.names)
    else:
        run(args.name, args.threads, args.lio, args.set)


if __name__ == "__main__":
    main()
