"""LiDAR-inertial-visual odometry (LIVO) vs LiDAR-inertial (LIO) on seeded simulations (issue 5).

    python benchmarks/bench_livo.py                          # all cases, recordings cached in --cache
    python benchmarks/bench_livo.py --only tunnel demo       # a subset
    python benchmarks/bench_livo.py --cache /tmp/v3cache --json out.json
    python benchmarks/bench_livo.py --extrinsic              # online extrinsic from 2 deg / 5 cm off
    python benchmarks/bench_livo.py --only tunnel demo --seeds 1 2 3 --livo-only --threads 1 \
        --set camera.detector=fast                           # a front-end variant on three seeds

Cases (name: scenario, seed, seconds, faults):
    tunnel          tunnel 1 35 s            (LiDAR-degenerate along the corridor axis)
    tunnel20        tunnel 1 20 s            (the recording of tests/test_livo_scenario.py)
    demo            demo   3 14 s
    demo_camblock   demo   3 14 s  camera_block:6-11   (camera covered for 5 s)
    demo_lidarblock demo   3 14 s  lidar_block:6-9     (LiDAR blocked for 3 s)

--extrinsic: the `aggressive` recording of tests/test_extrinsic_calibration.py (seed 5, 9 s) with
T_IC perturbed by 2 deg and 5 cm, run with and without camera.anchor_landmarks (window off); prints
the extrinsic error against time (the convergence curve) and the final error.

--seeds replaces each case's seed (one recording per seed, cached as <file>_seed<k>.mcap unless
it is the case's own seed); --set SECTION.KEY=VALUE (repeatable, VALUE parsed as YAML) overrides
the configuration of every run; --livo-only skips the LIO runs; --threads caps Taichi's CPU threads
(accuracy is thread-independent; 1 disturbs other work on a shared machine least).

Each recording runs twice through `r2live_ti.pipeline.run` (use_camera False / True). Prints a
markdown accuracy table (ATE after SE(3) alignment, max error, frames, divergence flags) and the
per-image camera-update stage times (ms, median / p95 / max after `--warmup` images) with the
median number of tracked features and of landmarks used. Stages (estimator.vio / estimator.py):
propagate (IMU propagation to the image time), track (KLT, RANSAC, detection), visible, models,
update (ESIKF iterations), depth (LiDAR z-buffer at keyframes; ~0 with a lazy LidarDepthLookup,
whose cells are computed at the lookups, i.e. inside landmarks), landmarks (triangulation /
depth priors), other (total minus the named stages), total (the whole camera step). Recordings
are simulated once (JPEG images) into the cache folder; delete it to re-simulate.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CASES = {
    "tunnel": dict(scenario="tunnel", seed=1, duration_s=35.0, faults=""),
    "tunnel20": dict(scenario="tunnel", seed=1, duration_s=20.0, faults=""),
    "demo": dict(scenario="demo", seed=3, duration_s=14.0, faults=""),
    "demo_camblock": dict(scenario="demo", seed=3, duration_s=14.0, faults="camera_block:6-11"),
    "demo_lidarblock": dict(scenario="demo", seed=3, duration_s=14.0, faults="lidar_block:6-9"),
    "aggressive9": dict(scenario="aggressive", seed=5, duration_s=9.0, faults=""),
}
# file names shared with tests/test_livo_scenario.py's optional cache (R2LIVE_LIVO_CACHE)
FILES = {"tunnel": "tunnel_s1_35.mcap", "tunnel20": "tunnel_s1_20.mcap", "demo": "demo_s3_14.mcap",
         "demo_camblock": "demo_s3_14_camblock.mcap", "demo_lidarblock": "demo_s3_14_lidarblock.mcap",
         "aggressive9": "aggressive_s5_9.mcap"}
STAGES = ("propagate", "track", "visible", "models", "update", "depth", "landmarks", "window", "other", "total")


def recording(name: str, cache: Path, seed: int | None = None) -> Path:
    """The cached recording of case `name` (simulated on first use), optionally with another seed."""
    from r2live_ti.sim import simulate

    path = cache / FILES[name]
    if seed is not None and seed != CASES[name]["seed"]:
        path = path.with_name(f"{path.stem}_seed{seed}.mcap")
    if not path.exists():
        kw = dict(CASES[name])
        kw["seed"] = kw["seed"] if seed is None else int(seed)
        sc = kw.pop("scenario")
        cache.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        simulate(sc, path, compressed_images=True, **kw)
        print(f"simulated {name} in {time.perf_counter() - t0:.0f} s -> {path}", file=sys.stderr)
    return path


def run_case(path: Path, use_camera: bool, config=None) -> dict:
    """One pipeline run: accuracy, counts, divergence and the camera-frame timing rows."""
    import csv

    from r2live_ti.pipeline import run

    out = Path(tempfile.mkdtemp(prefix="livo_"))
    t0 = time.perf_counter()
    res = run(path, out, config, use_camera=use_camera)
    wall = time.perf_counter() - t0
    acc = res.report.get("accuracy", {})
    with open(out / "health.csv") as fh:
        health = list(csv.DictReader(fh))
    with open(out / "timings.csv") as fh:
        timings = [r for r in csv.DictReader(fh) if r.get("kind") == "camera"]
    diverged = sum(1 for h in health if h.get("diverged") not in (None, "", "0"))
    shutil.rmtree(out, ignore_errors=True)
    return {"ate_rmse_m": acc.get("ate_rmse_m"), "ate_max_m": acc.get("ate_max_m"),
            "rot_rmse_deg": acc.get("ate_rot_rmse_deg"), "frames": res.report["counts"]["frames"],
            "diverged": diverged, "wall_s": wall, "camera_timings": timings,
            "n_used": [float(h["n_used"]) for h in health if h.get("kind") == "camera" and h.get("n_used")],
            "n_tracked": [float(h["n_tracked"]) for h in health if h.get("kind") == "camera" and h.get("n_tracked")]}


def _stage_values(r: dict, s: str) -> float | None:
    if s == "other":                                  # total minus the named stages
        if r.get("total") in (None, ""):
            return None
        return float(r["total"]) - sum(float(r[k]) for k in STAGES if k not in ("other", "total")
                                       and r.get(k) not in (None, ""))
    return None if r.get(s) in (None, "") else float(r[s])


def stage_rows(timings: list[dict], warmup: int) -> list[list]:
    rows = []
    t = timings[warmup:]
    for s in STAGES:
        v = np.array([x for r in t if (x := _stage_values(r, s)) is not None])
        if v.size:
            rows.append([s, f"{np.median(v):.2f}", f"{np.percentile(v, 95):.2f}", f"{v.max():.2f}", v.size])
    return rows


def table(headers: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _f(x, d=3):
    return "-" if x is None else f"{x:.{d}f}"


def extrinsic_curve(path: Path, anchor: bool, rot_deg: float = 2.0, pos_m: float = 0.05) -> list:
    """(t_s, rot err deg, pos err m, rot std deg, pos std m) of the extrinsic at every image, T_IC
    perturbed by rot_deg about a skew axis and pos_m (the perturbation of the extrinsic test)."""
    from r2live_ti.config import Config, replace
    from r2live_ti.estimator import Estimator
    from r2live_ti.geometry import exp_so3, log_so3
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration

    cfg = replace(Config(), window={"enabled": False}, camera={"anchor_landmarks": bool(anchor)})
    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar", "camera"))
    calib = resolve_calibration(src.calibration(), cfg)
    T = np.array(calib["T_IC"], float)
    Tp = T.copy()
    Tp[:3, :3] = T[:3, :3] @ exp_so3(np.deg2rad(rot_deg) * np.array([1.0, -1.0, 0.5]) / 1.5)
    Tp[:3, 3] = T[:3, 3] + pos_m * np.array([1.0, 1.0, -1.0]) / np.sqrt(3.0)
    calib["T_IC"] = Tp.tolist()
    est = Estimator(cfg, calib, VoxelMap(cfg.map, cfg.lidar), camera=True)
    rows = []

    def on_event(ev):
        if getattr(ev, "kind", None) == "camera":
            n, P = est.state, est.covariance
            rows.append((ev.stamp_s, float(np.degrees(np.linalg.norm(log_so3(T[:3, :3].T @ n.R_IC)))),
                         float(np.linalg.norm(n.p_IC - T[:3, 3])), float(np.degrees(np.sqrt(np.trace(P[6:9, 6:9])))),
                         float(np.sqrt(np.trace(P[9:12, 9:12])))))
    est.subscribe(on_event)
    for rec in src:
        est.feed(rec)
    est.finish()
    src.close()
    return rows


def extrinsic_main(cache: Path) -> None:
    path = recording("aggressive9", cache)
    for anchor in (True, False):
        rows = extrinsic_curve(path, anchor)
        print(f"\n## Extrinsic from 2 deg / 5 cm off, aggressive seed 5 9 s, anchor_landmarks={anchor}\n")
        step = max(1, len(rows) // 12)
        print(table(["t s", "rot err deg", "pos err m", "rot std deg", "pos std m"],
                    [[f"{r[0]:.2f}", f"{r[1]:.3f}", f"{r[2]:.4f}", f"{r[3]:.3f}", f"{r[4]:.4f}"]
                     for r in rows[::step] + rows[-1:]]))


def overrides_config(overrides: list[str]):
    """Config with SECTION.KEY=VALUE overrides (VALUE parsed as YAML), or None without any."""
    if not overrides:
        return None
    import yaml

    from r2live_ti.config import Config, replace

    sections: dict = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise SystemExit(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        sections.setdefault(section, {})[name] = yaml.safe_load(value)
    return replace(Config(), **sections)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "r2live_livo_cache")
    ap.add_argument("--only", nargs="*", default=[c for c in CASES if c != "aggressive9"], choices=list(CASES))
    ap.add_argument("--warmup", type=int, default=10, help="images skipped in the timing table")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", type=Path, help="also write the numbers as JSON")
    ap.add_argument("--extrinsic", action="store_true", help="run the extrinsic convergence experiment only")
    ap.add_argument("--seeds", type=int, nargs="*", help="seeds replacing each case's own seed")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="configuration override for every run (VALUE parsed as YAML), repeatable")
    ap.add_argument("--livo-only", action="store_true", help="skip the LIO runs")
    ap.add_argument("--threads", type=int, default=0, help="Taichi CPU threads (0 = Taichi's default)")
    args = ap.parse_args()

    from r2live_ti import runtime
    runtime.init(args.arch, cpu_max_num_threads=args.threads or None)
    if args.extrinsic:
        extrinsic_main(args.cache)
        return
    config = overrides_config(args.overrides)
    rows, timing_tables, dump = [], [], {}
    for name in args.only:
        c = CASES[name]
        for seed in (args.seeds or [c["seed"]]):
            path = recording(name, args.cache, seed)
            for cam in ((True,) if args.livo_only else (False, True)):
                r = run_case(path, cam, config)
                mode = "LIVO" if cam else "LIO"
                key = f"{name}/s{seed}/{mode}"
                dump[key] = {k: v for k, v in r.items() if k != "camera_timings"}
                rows.append([name, seed, f"{c['duration_s']:g}", c["faults"] or "-", mode, _f(r["ate_rmse_m"], 4),
                             _f(r["ate_max_m"]), _f(r["rot_rmse_deg"], 2), r["frames"], r["diverged"],
                             f"{r['wall_s']:.0f}"])
                if cam and r["camera_timings"]:
                    med = (lambda v: float(np.median(v)) if v else float("nan"))
                    timing_tables.append((f"{name} seed {seed}", stage_rows(r["camera_timings"], args.warmup),
                                          med(r["n_used"]), med(r["n_tracked"])))
                    dump[key]["stages"] = stage_rows(r["camera_timings"], args.warmup)
                print(f"{name} seed {seed} {mode}: ATE {_f(r['ate_rmse_m'], 4)} m ({r['wall_s']:.0f} s)", file=sys.stderr,
                      flush=True)
    print(f"\n## Accuracy (ATE after SE(3) alignment){' with ' + ', '.join(args.overrides) if args.overrides else ''}\n")
    print(table(["case", "seed", "s", "faults", "mode", "ATE rmse m", "ATE max m", "rot rmse deg", "frames",
                 "diverged", "wall s"], rows))
    for name, trows, used, tracked in timing_tables:
        print(f"\n## Per-image camera update, {name} (ms; median tracked features {tracked:.0f}, "
              f"landmarks used {used:.0f})\n")
        print(table(["stage", "median", "p95", "max", "images"], trows))
    if args.json:
        args.json.write_text(json.dumps(dump, indent=2, default=float))


if __name__ == "__main__":
    main()
