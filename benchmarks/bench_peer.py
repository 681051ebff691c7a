"""Side by side with KISS-ICP (issue 7, item 2): ATE, RPE and time per scan on the same recordings.

For each simulated recording (building, tunnel, aggressive with the Avia-like LiDAR, and building
with a spinning velodyne32) it runs, in one invocation and on the same machine:
- r2live_ti LIO: `r2live_ti.pipeline.run` with the default configuration (LIVO too, with
  --livo, once the camera update lands; until then its rows read "n/a");
- KISS-ICP (pip package `kiss-icp`, benchmark-only, not a project dependency) as a user would run
  it: the recording's /lidar topic is copied message by message (the CDR bytes unchanged) into a
  ROS2 sqlite3 bag with rosbags.rosbag2.Writer, then KISS-ICP's own `RosbagDataset` loader and
  `OdometryPipeline` run with its default configuration (what `kiss_icp_pipeline` does on a bag:
  max_range 100 m, voxel 1 m = max_range/100, deskew on, adaptive threshold), and optionally with
  YAML configurations in its own format (--kiss-configs default benchmarks/kiss_icp_indoor.yaml).
  KISS-ICP 1.3.0's MCAP loader cannot read these clouds ("Unknown datatype code 7" with
  mcap-ros2-support), hence the bag.

Evaluation (r2live_ti.eval.evaluate, SE(3) alignment, ground truth from the recording):
- ours: IMU poses against the ground truth of I;
- KISS-ICP: its poses are of the LiDAR frame L, so the ground truth is moved to L with the
  recording's T_IL (T_GL = T_GI T_IL) before evaluating. KISS-ICP stamps a pose with the scan's
  message stamp (= sweep start here); the pose it estimates belongs to some instant of the sweep,
  so the evaluation tries offsets 0 / 0.05 / 0.1 s and keeps the best one (in the peer's favour),
  printed in the table.
- RPE: translational drift in % over 10 m and 100 m segments (KITTI style); 100 m needs a path of
  more than 100 m (the default building Avia run is 150 s ~ 147 m; --full runs the whole >= 300 m walk).
- time per scan: ours = the estimator's `total` stage per frame; KISS-ICP = its pipeline's own
  per-scan timer (register_frame). Both exclude decoding; the "wall" column includes it.

    python3 benchmarks/bench_peer.py [--cases building:avia:150 tunnel:avia:40 ...] [--full]
                                     [--kiss-configs default benchmarks/kiss_icp_indoor.yaml]
                                     [--livo] [--write docs/benchmarks.md]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (cached_recording, fmt, machine, machine_line, markdown_table, peak_rss_mb,  # noqa: E402
                    recording_calibration, run_child, stats_ms, write_child, write_doc_section)

DEFAULT_CASES = ["building:avia:150", "tunnel:avia:40", "aggressive:avia:30", "building:velodyne32:90"]
FULL_CASES = ["building:avia:full", "tunnel:avia:full", "aggressive:avia:full", "building:velodyne32:full"]
KISS_OFFSETS_S = (0.0, 0.05, 0.1)
RPE_LENGTHS_M = (10.0, 100.0)
NA_CAMERA = "n/a (camera update not yet implemented)"


# ---------------------------------------------------------------------------------------------
# recording -> ROS2 bag for KISS-ICP
# ---------------------------------------------------------------------------------------------

def mcap_to_ros2_bag(mcap_path: Path, topic: str = "/lidar") -> Path:
    """Copy `topic` of a ROS2 MCAP into a sqlite3 ROS2 bag beside it (cached); CDR bytes unchanged."""
    from mcap.reader import make_reader  # noqa: PLC0415
    from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: PLC0415
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    bag = mcap_path.with_suffix(".ros2bag")
    if (bag / "metadata.yaml").exists():
        return bag
    tmp = mcap_path.with_suffix(".ros2bag.tmp")
    if tmp.exists():
        import shutil  # noqa: PLC0415

        shutil.rmtree(tmp)
    store = get_typestore(Stores.ROS2_HUMBLE)
    with open(mcap_path, "rb") as f, Writer(tmp, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = None
        for schema, _chan, msg in make_reader(f).iter_messages(topics=[topic]):
            if conn is None:
                conn = w.add_connection(topic, schema.name, typestore=store)
            w.write(conn, int(msg.log_time), bytes(msg.data))
    os.replace(tmp, bag)
    return bag


# ---------------------------------------------------------------------------------------------
# children (fresh processes: peak RSS and timers per method)
# ---------------------------------------------------------------------------------------------

def child_kiss(args) -> dict:
    from kiss_icp.datasets.rosbag import RosbagDataset  # noqa: PLC0415
    from kiss_icp.pipeline import OdometryPipeline  # noqa: PLC0415

    t0 = time.perf_counter()
    args.kiss_config = getattr(args, "kiss_config", None)
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # its results/ folder goes here
        try:
            ds = RosbagDataset(Path(args.bag), topic="/lidar")
            cfg_path = Path(args.kiss_config).resolve() if args.kiss_config else None
            pipe = OdometryPipeline(ds, config=cfg_path, visualize=False)
            pipe.run()
        finally:
            os.chdir(cwd)
    wall = time.perf_counter() - t0
    cfg = pipe.config
    return {"poses": pipe.poses.tolist(), "stamps_s": list(ds.get_frames_timestamps()),
            "scan_ms": (pipe.times * 1e-6).tolist(), "wall_s": wall, "peak_rss_mb": peak_rss_mb(),
            "config": {"max_range": cfg.data.max_range, "min_range": cfg.data.min_range,
                       "deskew": cfg.data.deskew, "voxel_size": cfg.mapping.voxel_size,
                       "max_points_per_voxel": cfg.mapping.max_points_per_voxel}}


def child_ours(args) -> dict:
    import csv  # noqa: PLC0415

    from r2live_ti import runtime  # noqa: PLC0415

    t0 = time.perf_counter()
    runtime.init("cpu")
    from r2live_ti.pipeline import run  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        res = run(args.recording, Path(tmp) / "out", None, use_camera=args.use_camera)
        rows = list(csv.DictReader(open(Path(tmp) / "out" / "timings.csv")))
        tum = (Path(tmp) / "out" / "trajectory.tum").read_text()
    est = res.report.get("estimator", {})
    cam = sum(1 for r in rows if r.get("kind", "lidar") != "lidar") + int(est.get("images_processed", 0) or 0)
    return {"tum": tum, "scan_ms": [float(r["total"]) for r in rows if r.get("total")],
            "wall_s": time.perf_counter() - t0, "peak_rss_mb": peak_rss_mb(), "camera_frames_processed": cam,
            "frames": len(rows), "scans_in": est.get("scans_in")}


# ---------------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------------

def _eval(est, gt, offset_s: float = 0.0) -> dict:
    from r2live_ti.eval import evaluate  # noqa: PLC0415

    r = evaluate(est, gt, align="se3", max_diff_s=0.006, offset_s=offset_s, rpe_lengths_m=RPE_LENGTHS_M)
    seg = r["rpe"]["segments"]["lengths"]
    pct = {L: seg.get(float(L), seg.get(str(float(L)), {})).get("trans_pct_mean") for L in RPE_LENGTHS_M}
    return {"ate_rmse_m": r["ate_rmse_m"], "ate_rot_rmse_deg": r["ate_rot_rmse_deg"], "rpe_pct": pct,
            "matched": r["matched"], "gt_length_m": r["gt_length_m"], "offset_s": offset_s}


def gt_in_lidar_frame(gt, T_IL):
    from r2live_ti.eval.trajectory import Trajectory  # noqa: PLC0415

    T = gt.matrices() @ np.asarray(T_IL, float)                   # T_GL = T_GI T_IL
    return Trajectory.from_matrices(gt.stamps_s, T, stamps_ns=gt.stamps_ns)


def evaluate_ours(path: Path, ours: dict) -> dict:
    from r2live_ti.eval.trajectory import read_trajectory, read_tum  # noqa: PLC0415

    with tempfile.NamedTemporaryFile("w", suffix=".tum", delete=False) as f:
        f.write(ours["tum"])
    try:
        return _eval(read_tum(f.name), read_trajectory(path))
    finally:
        os.unlink(f.name)


def evaluate_kiss(path: Path, kiss: dict) -> tuple[dict, dict]:
    """Best of the stamp offsets (and the ATE of each) against the ground truth moved to L."""
    from r2live_ti.eval.trajectory import Trajectory, read_trajectory  # noqa: PLC0415

    gl = gt_in_lidar_frame(read_trajectory(path), recording_calibration(path)["T_IL"])
    kt = Trajectory.from_matrices(np.asarray(kiss["stamps_s"]), np.asarray(kiss["poses"]))
    tries = [_eval(kt, gl, off) for off in KISS_OFFSETS_S]
    best = min(tries, key=lambda r: r["ate_rmse_m"] if r["ate_rmse_m"] is not None else np.inf)
    return best, {t["offset_s"]: t["ate_rmse_m"] for t in tries}


# ---------------------------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------------------------

def _parse_case(s: str) -> tuple[str, str, float | None]:
    parts = s.split(":")
    scen, lidar = parts[0], parts[1] if len(parts) > 1 else "avia"
    dur = None if len(parts) < 3 or parts[2] == "full" else float(parts[2])
    return scen, lidar, dur


def _kiss_label(cfg: str) -> str:
    return "KISS-ICP" if cfg == "default" else f"KISS-ICP ({Path(cfg).name})"


def run_case(spec: str, args) -> list[dict]:
    scen, lidar, dur = _parse_case(spec)
    path, summary = cached_recording(scen, seed=args.seed, duration_s=dur, lidar=lidar, camera=False)
    bag = mcap_to_ros2_bag(path)
    here = Path(__file__)
    name = f"{scen} {lidar} {summary['duration_s']:.0f} s ({summary['path_length_m']:.0f} m)"
    print(f"[bench] {spec}: r2live_ti LIO", file=sys.stderr, flush=True)
    ours = run_child(here, ["--mode", "ours", "--recording", str(path)])
    rows = [_row(name, "r2live_ti LIO", evaluate_ours(path, ours), ours)]
    if args.livo:
        cpath, _ = cached_recording(scen, seed=args.seed, duration_s=dur, lidar=lidar, camera=True)
        livo = run_child(here, ["--mode", "ours", "--recording", str(cpath), "--use-camera"])
        rows.append(_row(name, "r2live_ti LIVO", evaluate_ours(cpath, livo), livo))
        rows[-1]["na"] = livo["camera_frames_processed"] == 0
    for cfg in args.kiss_configs:
        print(f"[bench] {spec}: {_kiss_label(cfg)}", file=sys.stderr, flush=True)
        extra = [] if cfg == "default" else ["--kiss-config", str(Path(cfg).resolve())]
        kiss = run_child(here, ["--mode", "kiss", "--bag", str(bag)] + extra)
        best, tries = evaluate_kiss(path, kiss)
        rows.append(_row(name, _kiss_label(cfg), best, kiss))
        rows[-1].update(kiss_tries=tries, config=kiss["config"])
    return rows


def _row(case: str, method: str, ev: dict, run: dict) -> dict:
    return {"case": case, "method": method, **ev, "scan": stats_ms(run["scan_ms"]), "wall_s": run["wall_s"],
            "peak_rss_mb": run["peak_rss_mb"], "scans": len(run["scan_ms"])}


def report(rows: list[dict], args, m: dict) -> str:
    table = []
    for r in rows:
        if r.get("na"):
            table.append([r["case"], r["method"], NA_CAMERA] + [""] * 7)
            continue
        off = f" (+{r['offset_s']:.2f} s)" if r["method"].startswith("KISS-ICP") else ""
        table.append([r["case"], r["method"], fmt(r["ate_rmse_m"], 3) + off, fmt(r["ate_rot_rmse_deg"], 2),
                      fmt(r["rpe_pct"][10.0], 2), fmt(r["rpe_pct"][100.0], 2), fmt(r["scan"]["median"], 1),
                      fmt(r["scan"]["p95"], 1), fmt(r["wall_s"], 1), fmt(r["peak_rss_mb"], 0)])
    cmd = "python3 benchmarks/bench_peer.py " + ("--full " if args.full else "") + \
        ("" if args.cases is None else "--cases " + " ".join(args.cases) + " ") + \
        ("" if args.kiss_configs == ["default"] else "--kiss-configs " + " ".join(args.kiss_configs) + " ") + \
        ("--livo " if args.livo else "") + ("" if args.section == "peer" else f"--section {args.section} ") + \
        "--write docs/benchmarks.md"
    lines = [f"Machine: {machine_line(m)}.", "", f"Regenerate: `{cmd}`", "",
             markdown_table(["recording", "method", "ATE RMSE m", "ATE rot deg", "RPE 10 m %", "RPE 100 m %",
                             "ms/scan median", "ms/scan p95", "wall s", "peak RSS MB"], table), ""]
    for cfg in args.kiss_configs:
        label = _kiss_label(cfg)
        kr = [r for r in rows if r["method"] == label]
        if not kr:
            continue
        tries = "; ".join(f"{r['case']}: " + ", ".join(f"+{k:g} s {fmt(v, 3)}" for k, v in r["kiss_tries"].items())
                          for r in kr)
        src = "its defaults" if cfg == "default" else f"from {cfg}"
        lines += [f"- {label}: configuration {src}: {kr[0]['config']}; ATE by stamp offset tried: {tries}."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", help="scenario:lidar:duration_s|full (default: %s)" % " ".join(DEFAULT_CASES))
    ap.add_argument("--full", action="store_true", help="whole scenario paths (building >= 300 m)")
    ap.add_argument("--livo", action="store_true", help="also run LIVO on camera recordings of the same cases")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kiss-configs", nargs="+", default=["default"],
                    help="KISS-ICP configurations to run: 'default' (its defaults) and/or YAML files in its format, "
                         "e.g. benchmarks/kiss_icp_indoor.yaml")
    ap.add_argument("--write", type=Path, help="write the table into this markdown file's section (--section)")
    ap.add_argument("--section", default="peer", help="docs section name (default 'peer'; the LIVO table uses peer_livo)")
    ap.add_argument("--kiss-config", help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=["ours", "kiss"], help=argparse.SUPPRESS)
    ap.add_argument("--recording", help=argparse.SUPPRESS)
    ap.add_argument("--bag", help=argparse.SUPPRESS)
    ap.add_argument("--use-camera", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_out:
        write_child(args.child_out, child_ours(args) if args.mode == "ours" else child_kiss(args))
        return 0
    m = machine()
    cases = args.cases or (FULL_CASES if args.full else DEFAULT_CASES)
    rows = [r for spec in cases for r in run_case(spec, args)]
    text = report(rows, args, m)
    print(text)
    if args.write:
        title = "## Side by side with LIVO (camera update on)" if args.livo else "## Side by side with KISS-ICP"
        write_doc_section(args.write, args.section, title + "\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
