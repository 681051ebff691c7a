"""Sliding-window factor graph end to end (issue 8): t_d calibration, landmark accuracy, LIVO ATE and
filter latency with and without the window, on seeded simulations with a true camera time offset.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_window_e2e.py --cases demo tunnel --modes nowin win win_td0
    python benchmarks/bench_window_e2e.py --cases building --json /tmp/w.json

Recordings (simulated once into --cache with JPEG images and the fault "time_offset:0.02": camera
stamps 20 ms late, the calibration says camera_time_offset_s = 0.02):
    demo      demo      seed 3, 14 s        tunnel    tunnel  seed 1, 20 s
    tunnel35  tunnel    seed 1, 35 s        building  building seed 0, 90 s

Modes (all LIVO; the estimator driven directly, records in stamp order):
    nowin     window disabled, t_d = the calibration's truth (the filter alone)
    win       synchronous window, t_d starts at the truth
    win_td0   synchronous window, t_d starts at 0 (pipeline's calibration_overrides equivalent): t_d
              must converge to 20 ms
    thr       threaded window, t_d starts at the truth (latency comparison against nowin)
    nowin_td0 window disabled, t_d = 0 (what a wrong offset costs the filter)
    win_lmall   as win, but the window also moves the LiDAR-placed landmarks (ablation)
    win_fixpose as win with window.fix_lidar_poses (R2LIVE: keyframe poses held fixed)
    win_noext   as win, but the filter keeps its own extrinsic (ablation)
    win_nokfpose as win, but the front end triangulates from the filter's keyframe poses, not the
                window's (ablation)
    win_nolm    as win, but the window's landmarks are not written back (ablation)

Options: --set section.key=value overrides any config parameter (repeatable, e.g.
--set window.lidar_pose_cov_scale=10 --set filter.estimate_extrinsic=false); --threads sets the
Taichi CPU threads (default 1: accuracy does not depend on it, and the machine is shared).

Per run: ATE (SE(3)-aligned, all FrameProcessed poses), final t_d and its mean over the second half
of the run, the filter's velocity-correlated pose error ("pose_lag": least-squares lag in ms of the
position and attitude errors on the true velocity / body rate, per frame kind), the filter's and
the window's extrinsic errors, landmark error against the
simulator's world (eval.landmarks: snapshots of the positioned landmarks every --snap-s seconds,
aligned with the trajectory's SE(3) alignment, ray cast from the TRUE camera centre at the frame
that last saw each landmark; error = distance to the true surface along that ray; split into
triangulated "tri_" and LiDAR-placed "lidar_", and binned by range, keyframe observations and
parallax under "breakdown"; "surf_*": the distance to the nearest true surface, a lower bound that
does not jump at depth discontinuities as the along-ray error does for corner features), the window's
per-solve time / iterations / merged solves, and per-frame filter latency (FrameProcessed
timings "total", ms) of camera and LiDAR frames; "solve CPU ms" is the solving thread's CPU time
(time.thread_time) per solve, less sensitive to a loaded machine than the wall time. Set OPENBLAS_NUM_THREADS=1 on a shared machine:
with more runnable threads than cores, OpenBLAS's threaded small factorisations were measured
20x slower (1.7 s vs 85 ms per solve at a load of 15 on 2 cores).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

CASES = {
    "demo": dict(scenario="demo", seed=3, duration_s=14.0, file="demo_s3_14_td20.mcap"),
    "tunnel": dict(scenario="tunnel", seed=1, duration_s=20.0, file="tunnel_s1_20_td20.mcap"),
    "tunnel35": dict(scenario="tunnel", seed=1, duration_s=35.0, file="tunnel_s1_35_td20.mcap"),
    "building": dict(scenario="building", seed=0, duration_s=90.0, file="building_s0_90_td20.mcap"),
}
MODES = {
    "nowin": dict(window=False, threaded=False, td0=None),
    "win": dict(window=True, threaded=False, td0=None),
    "win_td0": dict(window=True, threaded=False, td0=0.0),
    "thr": dict(window=True, threaded=True, td0=None),
    "nowin_td0": dict(window=False, threaded=False, td0=0.0),
    "win_lmall": dict(window=True, threaded=False, td0=None, keep_lidar=False),
    "win_fixpose": dict(window=True, threaded=False, td0=None, fix_lidar_poses=True),
    "win_noext": dict(window=True, threaded=False, td0=None, apply_extrinsic=False),
    "win_nokfpose": dict(window=True, threaded=False, td0=None, kf_poses=False),
    "win_nolm": dict(window=True, threaded=False, td0=None, apply_lm=False),
}
FAULTS = "time_offset:0.02"


def recording(name: str, cache: Path) -> Path:
    from r2live_ti.sim import simulate

    c = CASES[name]
    path = cache / c["file"]
    if not path.exists():
        cache.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        simulate(c["scenario"], path, seed=c["seed"], duration_s=c["duration_s"], faults=FAULTS,
                 compressed_images=True)
        print(f"simulated {name} in {time.perf_counter() - t0:.0f} s -> {path}", file=sys.stderr)
    return path


class _Recorder:
    """Estimator events: poses of every frame, timings, image times, landmark snapshots."""

    def __init__(self, est, snap_s: float):
        self.est, self.snap_s = est, snap_s
        self.ns, self.p, self.R, self.kind, self.td = [], [], [], [], []
        self.cam_total, self.lid_total, self.solve_ms, self.iters = [], [], [], []
        self.image_t: list[float] = []          # frame index -> exposure time (s from t0)
        self.snaps: list[tuple] = []            # (P_G (N, 3), last_seen_frame (N,))
        self._next_snap = snap_s

    def __call__(self, ev) -> None:
        name = type(ev).__name__
        if name == "ImageProcessed":
            self.image_t.append(float(ev.stamp_s))
            return
        if name != "FrameProcessed":
            return
        self.ns.append(int(ev.stamp_ns))
        self.p.append(np.array(ev.p_GI))
        self.R.append(np.array(ev.R_GI))
        self.kind.append(ev.kind)
        tm = ev.timings or {}
        if ev.kind == "camera":
            self.td.append((float(ev.stamp_s), float((ev.health or {}).get("window_td_s", np.nan))))
            self.cam_total.append(float(tm.get("total", np.nan)))
            if "window_solve" in tm:
                self.solve_ms.append(float(tm["window_solve"]))
                self.iters.append(int(ev.health.get("window_iterations", 0)))
        else:
            self.lid_total.append(float(tm.get("total", np.nan)))
        if ev.stamp_s >= self._next_snap and getattr(self.est, "_camera", None) is not None:
            self._next_snap += self.snap_s
            lmm = self.est._camera.vio.landmarks
            lms = [lm for lm in lmm.landmarks.values() if lm.P_G is not None
                   and lm.status in ("triangulated", "depth_prior")]
            if lms:
                self.snaps.append((np.array([lm.P_G for lm in lms]), np.array([lm.last_seen_frame for lm in lms]),
                                   np.array([lm.status == "triangulated" for lm in lms]),
                                   np.array([lm.n_keyframe_obs for lm in lms]),
                                   np.array([lm.parallax_deg for lm in lms], float)))


def _stats(v) -> dict:
    v = np.asarray([x for x in v if np.isfinite(x)], float)
    if v.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": int(v.size)}


def _gt_interp(gt_ns, gt_p, gt_R, t_ns):
    from r2live_ti.geometry import exp_so3, log_so3

    k = np.clip(np.searchsorted(gt_ns, t_ns) - 1, 0, len(gt_ns) - 2)
    s = (t_ns - gt_ns[k]) / (gt_ns[k + 1] - gt_ns[k])
    R = np.array([gt_R[i] @ exp_so3(si * log_so3(gt_R[i].T @ gt_R[i + 1])) for i, si in zip(k, s)])
    p = (1 - s)[:, None] * gt_p[k] + s[:, None] * gt_p[k + 1]
    return R, p


def landmark_errors(rec: _Recorder, align: dict, t0_ns: int, gt, T_IC, world) -> dict:
    """Pooled surface errors of all snapshots (eval.landmarks), in the world frame: all positioned
    landmarks, the triangulated ones ("tri_"), the LiDAR-placed ones ("lidar_"), and (under
    "breakdown") both kinds binned by range from the true camera centre (m), keyframe observation
    count and parallax (deg)."""
    from r2live_ti.eval.landmarks import landmark_surface_errors, transform_points
    from r2live_ti.sim.raycast import RayCaster

    if not rec.snaps:
        return {"n": 0}
    caster = RayCaster(world)
    R_a, t_a, s_a = np.array(align["R"]), np.array(align["t"]), float(align["scale"])
    img_ns = t0_ns + np.round(np.array(rec.image_t) * 1e9).astype(np.int64)
    P_all, c_all, tri, nobs, par = [], [], [], [], []
    for P, fi, is_tri, n_obs, parallax in rec.snaps:
        ok = fi < len(img_ns)
        tri.append(is_tri[ok])
        nobs.append(n_obs[ok])
        par.append(parallax[ok])
        R_GI, p_GI = _gt_interp(gt[0], gt[1], gt[2], img_ns[fi[ok]])
        c_all.append(np.einsum("nij,j->ni", R_GI, T_IC[:3, 3]) + p_GI)        # true camera centres
        P_all.append(transform_points(R_a, t_a, P[ok], s_a))
    P_w, c_w = np.concatenate(P_all), np.concatenate(c_all)
    err = landmark_surface_errors(P_w, c_w, lambda o, d: caster.cast(o, d, 200.0).t_m)
    tri, nobs, par = np.concatenate(tri), np.concatenate(nobs), np.concatenate(par)
    rng = np.linalg.norm(P_w - c_w, axis=1)
    out = err.summary()
    out.update({f"tri_{k}": v for k, v in err.subset(tri).summary().items()})
    out.update({f"lidar_{k}": v for k, v in err.subset(~tri).summary().items()})
    bd = {}
    for name, m in (("tri", tri), ("lidar", ~tri)):
        e = err.subset(m)
        bd[name] = {"range_m": e.binned(rng[m], [0, 2, 4, 8, 16]), "n_kf_obs": e.binned(nobs[m], [0, 2, 3, 5, 10]),
                    "parallax_deg": e.binned(par[m], [0, 1, 2, 5, 10])}
    out["breakdown"] = bd
    # nearest-surface distance (m): a lower bound of the 3-D error that, unlike the along-ray error,
    # does not jump at depth discontinuities (a corner feature a few mm beside a box edge)
    from r2live_ti.eval.landmarks import LandmarkErrors
    d = np.asarray(world.min_distance(P_w), np.float64)
    surf = LandmarkErrors(d, np.isfinite(d))
    for pre, m in (("surf_", np.ones(d.size, bool)), ("surf_tri_", tri), ("surf_lidar_", ~tri)):
        out.update({f"{pre}{k}": v for k, v in surf.subset(m).summary().items()})
    return out


def pose_lag(rec: _Recorder, align: dict, gt) -> dict:
    """Velocity-correlated error of the filter poses (lead 2 of issue 8): per frame kind, the least
    squares lag tau (ms) in p_est(t) - p_true(t) = -v_true(t) tau + c (c a constant offset; tau > 0:
    the estimate lags the truth) and the same for rotation, log(R_true^T R_est) = -omega_I tau + c;
    plus the RMS of the position error along and across the velocity (m)."""
    from r2live_ti.geometry import log_so3

    ns = np.array(rec.ns, np.int64)
    kinds = np.array(rec.kind)
    R_a, t_a, s_a = np.array(align["R"]), np.array(align["t"]), float(align["scale"])
    p_e = s_a * np.array(rec.p) @ R_a.T + t_a
    R_e = np.einsum("ij,njk->nik", R_a, np.array(rec.R))
    gt_ns, gt_p, gt_R = gt
    R_t, p_t = _gt_interp(gt_ns, gt_p, gt_R, ns)
    h = 5_000_000                                                       # +-5 ms central differences
    R_m, p_m = _gt_interp(gt_ns, gt_p, gt_R, ns - h)
    R_p, p_p = _gt_interp(gt_ns, gt_p, gt_R, ns + h)
    v = (p_p - p_m) / (2 * h * 1e-9)
    w = np.array([log_so3(a.T @ b) for a, b in zip(R_m, R_p)]) / (2 * h * 1e-9)      # body rate (rad/s)
    e_p = p_e - p_t
    e_r = np.array([log_so3(a.T @ b) for a, b in zip(R_t, R_e)])
    out = {}
    for kind in sorted(set(kinds.tolist())):
        m = kinds == kind
        m &= (ns > gt_ns[0] + h) & (ns < gt_ns[-1] - h)
        if m.sum() < 10:
            continue
        res = {}
        for name, e, d in (("pos", e_p[m], v[m]), ("rot", e_r[m], w[m])):
            A = np.zeros((3 * e.shape[0], 4))
            A[:, 0] = -d.reshape(-1)
            A[:, 1:] = np.tile(np.eye(3), (e.shape[0], 1))
            sol, *_ = np.linalg.lstsq(A, e.reshape(-1), rcond=None)
            r = e.reshape(-1) - A @ sol
            res[f"{name}_lag_ms"] = float(sol[0] * 1e3)
            res[f"{name}_rms_before"] = float(np.sqrt(np.mean((e - e.mean(0)) ** 2)))
            res[f"{name}_rms_after"] = float(np.sqrt(np.mean(r ** 2)))
        u = v[m] / np.maximum(np.linalg.norm(v[m], axis=1, keepdims=True), 1e-9)
        along = np.einsum("ni,ni->n", e_p[m], u)
        res["pos_err_along_v_rms_m"] = float(np.sqrt(np.mean(along ** 2)))
        res["pos_err_along_v_mean_m"] = float(np.mean(along))
        res["speed_rms_m_s"] = float(np.sqrt(np.mean(np.sum(v[m] ** 2, axis=1))))
        res["n"] = int(m.sum())
        out[kind] = res
    return out


def _overrides(cfg, sets: list[str]):
    """Config with "section.key=value" overrides (value parsed as YAML: 10, 1e-3, true)."""
    import yaml

    for item in sets or []:
        key, _, val = item.partition("=")
        sec, _, field = key.partition(".")
        cfg = dataclasses.replace(cfg, **{sec: dataclasses.replace(getattr(cfg, sec), **{field: yaml.safe_load(val)})})
    return cfg


def run_case(name: str, mode: str, path: Path, snap_s: float, sets: list[str] | None = None) -> dict:
    from r2live_ti.config import Config
    from r2live_ti.estimator import Estimator
    from r2live_ti.eval import evaluate
    from r2live_ti.eval.trajectory import Trajectory
    from r2live_ti.geometry import quat_xyzw_to_rot, rot_to_quat_xyzw
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration
    from r2live_ti.sim.world import build_world
    from r2live_ti.types import PoseStamped

    m = MODES[mode]
    cfg = Config()
    wk = dict(enabled=m["window"], threaded=m["threaded"])
    for key in ("fix_lidar_poses", "apply_extrinsic"):
        if key in m:
            wk[key] = m[key]
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, **wk))
    cfg = _overrides(cfg, sets)
    from r2live_ti.estimator.window_worker import WindowIntegration
    WindowIntegration.keep_lidar_landmarks = m.get("keep_lidar")
    WindowIntegration.apply_keyframe_poses = m.get("kf_poses", True)
    WindowIntegration.apply_landmarks = m.get("apply_lm", True)
    src = open_source(path)
    cal = resolve_calibration(src.calibration(), cfg)
    td_true = float(cal.get("camera_time_offset_s", 0.0))
    T_IC = np.asarray(cal["T_IC"], float)
    if m["td0"] is not None:
        cal["camera_time_offset_s"] = m["td0"]
    est = Estimator(cfg, cal, VoxelMap(cfg.map, cfg.lidar))
    rec = _Recorder(est, snap_s)
    est.subscribe(rec)
    gt_ns, gt_p, gt_R = [], [], []
    t0 = time.perf_counter()
    for r in src:
        if isinstance(r, PoseStamped):
            gt_ns.append(r.stamp_ns)
            gt_p.append(np.array(r.p_GI))
            gt_R.append(quat_xyzw_to_rot(r.quat_GI_xyzw))
            continue
        est.feed(r)
    est.finish()
    wall = time.perf_counter() - t0
    src.close()
    ns = np.array(rec.ns, np.int64)
    order = np.argsort(ns, kind="stable")
    traj = Trajectory(stamps_s=ns[order] * 1e-9, p=np.array(rec.p)[order],
                      quat_xyzw=rot_to_quat_xyzw(np.array(rec.R)[order]).reshape(-1, 4), stamps_ns=ns[order])
    gt_ns = np.array(gt_ns, np.int64)
    gt_q = rot_to_quat_xyzw(np.array(gt_R)).reshape(-1, 4)
    gt = Trajectory(stamps_s=gt_ns * 1e-9, p=np.array(gt_p), quat_xyzw=gt_q, stamps_ns=gt_ns)
    acc = evaluate(traj, gt, align="se3")
    handler = est._camera
    win = getattr(handler, "window", None)
    gt3 = (gt_ns, np.array(gt_p), np.array(gt_R))
    lm = landmark_errors(rec, acc["alignment"], est.t0_ns, gt3, T_IC,
                         build_world(CASES[name]["scenario"], CASES[name]["seed"]))
    lag = pose_lag(rec, acc["alignment"], gt3)
    tdt = np.array(rec.td).reshape(-1, 2)
    tdt = tdt[np.isfinite(tdt[:, 1])]
    td_half = float(np.mean(tdt[tdt[:, 0] >= 0.5 * tdt[-1, 0], 1])) if len(tdt) else float("nan")
    td = float(handler.time_offset_s) if handler is not None else float("nan")
    from r2live_ti.geometry import log_so3
    ext_rot_deg = float(np.rad2deg(np.linalg.norm(log_so3(T_IC[:3, :3].T @ est.state.R_IC))))
    ext_pos_cm = float(np.linalg.norm(est.state.p_IC - T_IC[:3, 3]) * 100)
    w_ext = (float("nan"), float("nan"))
    sw = getattr(getattr(win, "runner", None), "window", None)
    if sw is not None and hasattr(sw, "R_IC"):            # the window's own extrinsic estimate (in-process runner)
        w_ext = (float(np.rad2deg(np.linalg.norm(log_so3(T_IC[:3, :3].T @ sw.R_IC)))),
                 float(np.linalg.norm(sw.p_IC - T_IC[:3, 3]) * 100))
    return {"case": name, "mode": mode, "sets": list(sets or []), "pose_lag": lag,
            "td_mean_second_half_err_ms": (td_half - td_true) * 1e3, "ate_rmse_m": acc["ate_rmse_m"], "ate_max_m": acc["ate_max_m"],
            "td_true_s": td_true, "td_final_s": td, "td_err_ms": (td - td_true) * 1e3,
            "landmarks": lm, "solve_ms": _stats(rec.solve_ms), "iterations": _stats(rec.iters),
            "solve_cpu_ms": _stats(win.runner.solve_cpu_ms) if win is not None else _stats([]),
            "window": dataclasses.asdict(win.stats) if win is not None else None,
            "cam_total_ms": _stats(rec.cam_total), "lidar_total_ms": _stats(rec.lid_total),
            "wall_s": wall, "frames": len(rec.ns), "images_late": est.counters.images_late,
            "ext_rot_err_deg": ext_rot_deg, "ext_pos_err_cm": ext_pos_cm,
            "window_ext_rot_err_deg": w_ext[0], "window_ext_pos_err_cm": w_ext[1]}


def _f(x, d=3):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{d}f}"


def tables(results: list[dict]) -> str:
    h = ["case", "mode", "overrides", "ATE m", "ATE max m", "t_d final ms", "t_d err ms", "t_d err 2nd half ms",
         "lm median/p90 cm (n)", "tri median/p90 cm (n)", "LiDAR-placed median/p90 cm (n)",
         "cam pose lag pos/rot ms", "solve CPU ms med/p95", "iters", "cam total ms med/p95", "wall s"]
    lines = ["| " + " | ".join(h) + " |", "|" + "---|" * len(h)]
    for r in results:
        lm, c = r["landmarks"], r["cam_total_ms"]
        cpu = r.get("solve_cpu_ms", {})
        lag = r.get("pose_lag", {}).get("camera", {})

        def lmc(pre):
            return (f"{_f(lm.get(pre + 'median_m', float('nan')) * 100, 2)} / "
                    f"{_f(lm.get(pre + 'p90_m', float('nan')) * 100, 2)} ({lm.get(pre + 'n', 0)})")
        lines.append("| " + " | ".join([
            r["case"], r["mode"], " ".join(r.get("sets", [])) or "-", _f(r["ate_rmse_m"]), _f(r["ate_max_m"]),
            _f(r["td_final_s"] * 1e3, 2), _f(r["td_err_ms"], 2), _f(r.get("td_mean_second_half_err_ms"), 2),
            lmc(""), lmc("tri_"), lmc("lidar_"),
            f"{_f(lag.get('pos_lag_ms'), 2)} / {_f(lag.get('rot_lag_ms'), 2)}",
            f"{_f(cpu.get('median'), 1)} / {_f(cpu.get('p95'), 1)}", _f(r["iterations"]["median"], 0),
            f"{_f(c['median'], 1)} / {_f(c['p95'], 1)}", _f(r["wall_s"], 0)]) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/w3cache"))
    ap.add_argument("--cases", nargs="*", default=["demo", "tunnel"], choices=list(CASES))
    ap.add_argument("--modes", nargs="*", default=["nowin", "win", "win_td0"], choices=list(MODES))
    ap.add_argument("--snap-s", type=float, default=2.0, help="landmark snapshot period (s of recording)")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", type=Path, help="append the results as JSON lines")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="config override section.key=value (YAML value), e.g. window.lidar_pose_cov_scale=10; repeatable")
    ap.add_argument("--threads", type=int, default=1, help="Taichi CPU threads (accuracy does not depend on it)")
    args = ap.parse_args()

    from r2live_ti import runtime
    runtime.init(args.arch, cpu_max_num_threads=args.threads)
    results = []
    for name in args.cases:
        path = recording(name, args.cache)
        for mode in args.modes:
            r = run_case(name, mode, path, args.snap_s, args.sets)
            results.append(r)
            print(f"{name}/{mode} {' '.join(args.sets)}: ATE {_f(r['ate_rmse_m'])} m, t_d {_f(r['td_final_s'] * 1e3, 2)} ms, "
                  f"lag {r['pose_lag']}, solve {r['solve_ms']}, wall {r['wall_s']:.0f} s", file=sys.stderr)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(r, default=float) + "\n")
    print(tables(results))


if __name__ == "__main__":
    main()
