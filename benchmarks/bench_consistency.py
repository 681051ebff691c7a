"""Filter consistency (issue 7, item 3): Monte-Carlo average NEES against the 95 % chi^2 band.

N seeded simulations of a short run (default: demo, 8 s, Avia-like LiDAR, no camera). For each,
the LIO estimator is driven directly (Estimator(cfg, calib, VoxelMap) fed from open_source, as
r2live_ti.pipeline does) and every FrameProcessed event's pose and 6x6 pose covariance
(cov_pose over [dr_GI, dp_GI], right perturbation) is kept. The estimate is anchored to the
ground truth at its first pose by position and yaw only (the unobservable gauge of the
gravity-aligned world frame; roll/pitch errors from the static initialisation stay in), then
r2live_ti.eval.metrics.nees gives per-frame NEES of orientation (3 dof), position (3 dof) and
pose (6 dof); frames are matched across runs by their time since the first processed frame and
nees_monte_carlo averages them over the runs and compares them with the two-sided 95 % band of
chi^2(N*dof)/N.

A consistent filter has its average NEES inside the band most of the time (~95 %); above the
band means the filter is over-confident (covariance too small), below it under-confident.

    python3 benchmarks/bench_consistency.py [--runs 20] [--duration 8] [--scenario demo]
                                            [--lidar avia] [--write docs/benchmarks.md]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cached_recording, fmt, machine, machine_line, markdown_table, write_doc_section  # noqa: E402

DOF = {"rot": 3, "pos": 3, "pose": 6}


def run_estimator(path: Path, cfg, lidar_map) -> tuple[list, list]:
    """Feed one recording to a fresh Estimator; return its FrameProcessed events and GT poses."""
    from r2live_ti.estimator import Estimator  # noqa: PLC0415
    from r2live_ti.io.sources import open_source  # noqa: PLC0415
    from r2live_ti.pipeline import resolve_calibration  # noqa: PLC0415
    from r2live_ti.types import PoseStamped  # noqa: PLC0415

    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar", "ground_truth"))
    lidar_map.clear()
    est = Estimator(cfg, resolve_calibration(src.calibration(), cfg), lidar_map)
    frames, gt = [], []
    est.subscribe(lambda ev: frames.append(ev) if type(ev).__name__ == "FrameProcessed" else None)
    try:
        for rec in src:
            if not est.feed(rec) and isinstance(rec, PoseStamped):
                gt.append(rec)
        est.finish()
    finally:
        src.close()
    return frames, gt


def anchored(est, gt):
    """Estimate moved so its first pose has the ground truth's position and yaw (gauge fix)."""
    def yaw(R):
        return np.arctan2(R[1, 0], R[0, 0])

    R0e, R0g = est.rotations[0], gt.rotations[0]
    a = yaw(R0g) - yaw(R0e)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return est.transformed(Rz, gt.p[0] - Rz @ est.p[0])


def nees_of_run(frames, gt_poses) -> dict:
    """Per-frame NEES arrays keyed by 'rot'/'pos'/'pose', plus the frame time bins (0.1 s)."""
    from r2live_ti.eval.metrics import associate, nees  # noqa: PLC0415
    from r2live_ti.eval.trajectory import Trajectory, trajectory_from_poses  # noqa: PLC0415
    from r2live_ti.geometry import log_so3  # noqa: PLC0415

    frames = [f for f in frames if f.cov_pose is not None]
    ns = np.array([f.stamp_ns for f in frames], np.int64)
    est = Trajectory.from_rotations(ns * 1e-9, np.array([f.p_GI for f in frames]), np.array([f.R_GI for f in frames]),
                                    cov=np.array([f.cov_pose for f in frames]), stamps_ns=ns)
    gt = trajectory_from_poses(gt_poses)
    i, j = associate(est.stamps_s, gt.stamps_s, max_diff_s=0.003)
    e, g = est.subset(i), gt.subset(j)
    e = anchored(e, g)
    n = nees(e, g)
    bins = np.round((e.stamps_s - e.stamps_s[0]) / 0.1).astype(int)
    dr = log_so3(np.swapaxes(e.rotations, 1, 2) @ g.rotations)      # same error as metrics.nees
    err2 = {"rot": np.sum(dr ** 2, axis=1), "pos": np.sum((g.p - e.p) ** 2, axis=1)}
    var = {"rot": np.trace(e.cov[:, :3, :3], axis1=1, axis2=2), "pos": np.trace(e.cov[:, 3:, 3:], axis1=1, axis2=2)}
    return {"bins": bins, "err2": err2, "var": var, **{k: n[k] for k in DOF}}


def monte_carlo(per_run: list[dict]) -> dict:
    """Average over runs on the frame bins common to all runs."""
    from r2live_ti.eval.metrics import nees_monte_carlo  # noqa: PLC0415

    common_bins = set(per_run[0]["bins"].tolist())
    for r in per_run[1:]:
        common_bins &= set(r["bins"].tolist())
    keep = np.array(sorted(common_bins))
    out = {"frames": int(keep.size)}
    for k, dof in DOF.items():
        arrs = [r[k][np.searchsorted(r["bins"], keep)] for r in per_run]
        mc = nees_monte_carlo(arrs, dof)
        an = mc["anees"]
        out[k] = {"mean": mc["mean"], "median": float(np.nanmedian(an)), "band": mc["band"],
                  "inside": mc["fraction_inside"], "above": float(np.mean(an > mc["band"][1])),
                  "below": float(np.mean(an < mc["band"][0])), "first": float(an[0]), "last": float(an[-1]),
                  "max": float(np.nanmax(an))}
        if k in ("rot", "pos"):
            e2 = np.concatenate([r["err2"][k][np.searchsorted(r["bins"], keep)] for r in per_run])
            v = np.concatenate([r["var"][k][np.searchsorted(r["bins"], keep)] for r in per_run])
            scale = np.degrees(1.0) if k == "rot" else 1.0
            out[k].update(err_rms=float(np.sqrt(np.mean(e2))) * scale, sigma_rms=float(np.sqrt(np.mean(v))) * scale)
    return out


def report(mc: dict, args, m: dict, n_ok: int, wall_s: float, rmse: list[float]) -> str:
    rows = []
    for k, dof in DOF.items():
        r = mc[k]
        rows.append([f"{k} ({dof} dof)", fmt(r["mean"]), fmt(r["median"]),
                     f"[{r['band'][0]:.2f}, {r['band'][1]:.2f}]", f"{100 * r['inside']:.0f} %",
                     f"{100 * r['above']:.0f} %", f"{100 * r['below']:.0f} %", fmt(r["first"]), fmt(r["last"]),
                     fmt(r.get("err_rms"), 3), fmt(r.get("sigma_rms"), 4)])
    cmd = (f"python3 benchmarks/bench_consistency.py --runs {args.runs} --duration {args.duration:g} "
           f"--scenario {args.scenario} --lidar {args.lidar}" + (f" --set {' '.join(args.set)}" if args.set else "")
           + " --write docs/benchmarks.md")
    return "\n".join([
        f"Machine: {machine_line(m)}.", "", f"Regenerate: `{cmd}`", "",
        f"{n_ok} Monte-Carlo runs ({args.scenario}, {args.duration:g} s, {args.lidar}, LIO, seeds "
        f"{args.seed0}..{args.seed0 + args.runs - 1}), {mc['frames']} frames common to all runs; "
        f"estimator wall time {wall_s:.0f} s in total; per-run ATE (anchored, no fit) median "
        f"{np.median(rmse):.3f} m, max {np.max(rmse):.3f} m.", "",
        markdown_table(["NEES", "mean ANEES", "median ANEES", "95 % band", "inside", "above", "below",
                        "first frame", "last frame", "RMS error", "RMS predicted σ"], rows),
        "", "RMS error / predicted σ: orientation in degrees, position in metres (3-D, over all runs and "
        "common frames; σ = sqrt(trace of the 3x3 block))."])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--lidar", default="avia")
    ap.add_argument("--seed0", type=int, default=100, help="first seed (seeds seed0 .. seed0+runs-1)")
    ap.add_argument("--write", type=Path, help="write the table into this markdown file's 'consistency' section")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                    help="config overrides (YAML values), e.g. filter.lidar_noise_scale=30")
    args = ap.parse_args(argv)
    m = machine()
    paths = [cached_recording(args.scenario, seed=args.seed0 + i, duration_s=args.duration, lidar=args.lidar)[0]
             for i in range(args.runs)]
    from r2live_ti import runtime  # noqa: PLC0415

    runtime.init("cpu")
    from r2live_ti.config import load_config  # noqa: PLC0415
    from r2live_ti.map import VoxelMap  # noqa: PLC0415

    cfg = _with_overrides(load_config(None), args.set)
    lidar_map = VoxelMap(cfg.map, cfg.lidar)
    per_run, rmse, t0 = [], [], time.perf_counter()
    for i, p in enumerate(paths):
        frames, gt = run_estimator(p, cfg, lidar_map)
        r = nees_of_run(frames, gt)
        per_run.append(r)
        rmse.append(float(np.sqrt(np.mean(_pos_err2(frames, gt)))))
        print(f"[bench] run {i + 1}/{len(paths)}: {len(frames)} frames, mean NEES pos {np.nanmean(r['pos']):.2f} "
              f"rot {np.nanmean(r['rot']):.2f}", file=sys.stderr, flush=True)
    mc = monte_carlo(per_run)
    text = report(mc, args, m, len(per_run), time.perf_counter() - t0, rmse)
    print(text)
    if args.write:
        write_doc_section(args.write, "consistency", "## Consistency: Monte-Carlo NEES\n\n" + text)
    return 0


def _with_overrides(cfg, items: list[str]):
    """cfg with SECTION.KEY=VALUE overrides applied (values parsed as YAML)."""
    import dataclasses  # noqa: PLC0415

    import yaml  # noqa: PLC0415

    for item in items:
        key, _, val = item.partition("=")
        sec, _, name = key.partition(".")
        cfg = dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **{name: yaml.safe_load(val)})})
    return cfg


def _pos_err2(frames, gt_poses) -> np.ndarray:
    """Squared position error per matched frame after the same anchoring (for the ATE line)."""
    from r2live_ti.eval.metrics import associate  # noqa: PLC0415
    from r2live_ti.eval.trajectory import Trajectory, trajectory_from_poses  # noqa: PLC0415

    ns = np.array([f.stamp_ns for f in frames if f.cov_pose is not None], np.int64)
    fr = [f for f in frames if f.cov_pose is not None]
    est = Trajectory.from_rotations(ns * 1e-9, np.array([f.p_GI for f in fr]), np.array([f.R_GI for f in fr]),
                                    stamps_ns=ns)
    gt = trajectory_from_poses(gt_poses)
    i, j = associate(est.stamps_s, gt.stamps_s, max_diff_s=0.003)
    e = anchored(est.subset(i), gt.subset(j))
    return np.sum((e.p - gt.subset(j).p) ** 2, axis=1)


if __name__ == "__main__":
    sys.exit(main())
