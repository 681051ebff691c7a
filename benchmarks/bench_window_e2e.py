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
    win2_td0    window.two_pass from t_d = 0: win_td0 as a first pass, then nowin on its final t_d
                (the run reported; "pass1" holds the first pass's t_d, ATE and wall time)

Landmark error decomposition (landmarks.decomposition, printed as a second table; see
error_decomposition): each landmark's error = the filter's pose error at its reference frame + the
structure (depth) error along its ray with the true pose of that frame, at placement (anchor frame)
and in the snapshots (last-seen frame), split into LiDAR-placed and triangulated, with depth
discontinuities flagged (true range changes > 10 cm within 1 px) and the LiDAR depth error binned by
the surface's range slope per pixel; "shadow" compares every window estimate of a landmark with
the front end's position at the same moment (binned by posterior/prior variance ratio, window
observations, outlying observations and largest reprojection error). --depth-truth places each
LiDAR landmark at the TRUE range of its feature's surface point (the simulator's world ray cast from
the true camera pose at the image time along the true ray of the observed pixel; the estimated pose
and ray are kept): what perfect LiDAR depth would give (diagnostic). --seeds S.. runs other
simulation seeds (simulated into --cache once).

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
    "win2_td0": dict(window=False, threaded=False, td0=None, two_pass=True),
}
FAULTS = "time_offset:0.02"


def recording(name: str, cache: Path, seed: int | None = None) -> Path:
    """The case's cached recording; another seed than the case's: <scenario>_s<seed>_<s>_td20.mcap."""
    from r2live_ti.sim import simulate

    c = dict(CASES[name])
    if seed is not None and seed != c["seed"]:
        c["seed"] = seed
        c["file"] = f"{c['scenario']}_s{seed}_{c['duration_s']:g}_td20.mcap"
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
        self.cam_R: list[np.ndarray] = []       # frame index -> the filter's camera pose after the update
        self.cam_p: list[np.ndarray] = []
        self.anchor: dict[int, tuple] = {}      # landmark id -> (frame placed, triangulated?, P_G then)
        self.shadow: list[tuple] = []           # (landmark id, solve) pairs of every window result
        self.frame_mismatch = 0

    def _on_image(self) -> None:
        """Camera pose of this frame; landmarks positioned for the first time (their anchor frame)."""
        from r2live_ti.estimator.vio import camera_pose

        fi = len(self.image_t) - 1
        R, p = camera_pose(self.est.state)
        self.cam_R.append(np.array(R))
        self.cam_p.append(np.array(p))
        cam = getattr(self.est, "_camera", None)
        if cam is None:
            return
        lmm = cam.vio.landmarks
        self.frame_mismatch += int(getattr(lmm, "_frame_index", fi) != fi)
        for i, lm in lmm.landmarks.items():
            if lm.P_G is not None and i not in self.anchor and lm.status in ("triangulated", "depth_prior"):
                self.anchor[i] = (fi, lm.status == "triangulated", np.array(lm.P_G, np.float64))

    def on_window(self, res, manager) -> None:
        """Shadow record of a window result (before it is applied): per landmark its window estimate,
        the front end's position, posterior/prior variance ratio, window observations, newest keyframe."""
        if res.lm_var_ratio is None:
            return
        ref = int(res.frame_indices[-1]) if res.frame_indices else -1
        x = res.keyframes[-1]
        wR = np.asarray(x.R_GI) @ np.asarray(res.R_IC)              # the window's own camera pose at ref
        wp = np.asarray(x.R_GI) @ np.asarray(res.p_IC) + np.asarray(x.p_GI)
        for k, i in enumerate(np.asarray(res.ids, np.int64).tolist()):
            lm = manager.landmarks.get(i)
            if lm is None or lm.P_G is None or lm.status not in ("triangulated", "depth_prior"):
                continue
            self.shadow.append((np.array(res.P_G[k], np.float64), np.array(lm.P_G, np.float64),
                                float(res.lm_var_ratio[k]), int(res.lm_n_obs[k]), lm.status == "triangulated", ref,
                                wR, wp, int(res.lm_n_outliers[k]), float(res.lm_max_px[k])))

    def __call__(self, ev) -> None:
        name = type(ev).__name__
        if name == "ImageProcessed":
            self.image_t.append(float(ev.stamp_s))
            self._on_image()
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


def truth_depth_patch(est, path: Path, T_IC: np.ndarray, world):
    """Diagnostic (--depth-truth): LidarDepthLookup.lookup_rays returns, for every ray it has a
    LiDAR depth for, the true range of the surface the ray's pixel sees (the world ray cast from the
    true camera pose at the image's exposure time, interpolated from the recording's ground truth).
    Returns (install, restore)."""
    from r2live_ti.estimator import vio
    from r2live_ti.geometry import quat_xyzw_to_rot
    from r2live_ti.io.sources import open_source
    from r2live_ti.sim.raycast import RayCaster
    from r2live_ti.types import PoseStamped

    with open_source(path) as src:
        gt = [(r.stamp_ns, np.array(r.p_GI), quat_xyzw_to_rot(r.quat_GI_xyzw)) for r in src if isinstance(r, PoseStamped)]
    gt_ns, gt_p, gt_R = np.array([g[0] for g in gt], np.int64), np.array([g[1] for g in gt]), np.array([g[2] for g in gt])
    caster, now = RayCaster(world), {}
    orig_update, orig_rays = vio.CameraUpdateHandler.update, vio.LidarDepthLookup.lookup_rays

    def update(self, fs, frame, t_s):
        now["t_ns"] = np.array([est.t0_ns + int(round(t_s * 1e9))])
        return orig_update(self, fs, frame, t_s)

    def rays(self, ray_origin_G, ray_dirs_G, plane=None):
        d = np.array(orig_rays(self, ray_origin_G, ray_dirs_G, plane), np.float64)
        R_GI, p_GI = _gt_interp(gt_ns, gt_p, gt_R, now["t_ns"])
        R_true, c_true = R_GI[0] @ T_IC[:3, :3], R_GI[0] @ T_IC[:3, 3] + p_GI[0]
        D = (np.asarray(ray_dirs_G, np.float64).reshape(-1, 3) @ self._pose[0]) @ R_true.T   # pixel ray, true pose
        hit = caster.cast(np.repeat(c_true[None], len(D), axis=0), D, 200.0).t_m
        ok = np.isfinite(d) & np.isfinite(hit)
        d[ok] = hit[ok]
        return d

    def install():
        vio.CameraUpdateHandler.update, vio.LidarDepthLookup.lookup_rays = update, rays

    def restore():
        vio.CameraUpdateHandler.update, vio.LidarDepthLookup.lookup_rays = orig_update, orig_rays
    return install, restore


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


def _true_cameras(rec: _Recorder, t0_ns: int, gt, T_IC, fi: np.ndarray):
    """True camera rotations (N, 3, 3) and centres (N, 3) at image frames fi (N,)."""
    img_ns = t0_ns + np.round(np.array(rec.image_t) * 1e9).astype(np.int64)
    R_GI, p_GI = _gt_interp(gt[0], gt[1], gt[2], img_ns[fi])
    return R_GI @ T_IC[:3, :3], np.einsum("nij,j->ni", R_GI, T_IC[:3, 3]) + p_GI


def _placement_errors(rec, nimg: int, decomp, split) -> dict:
    """Section "placement" of error_decomposition: each landmark at its anchor keyframe, and the
    LiDAR-placed ones' depth error by the surface's range slope."""
    out = {}
    ids = [i for i, a in rec.anchor.items() if a[0] < nimg]
    if ids:
        fi = np.array([rec.anchor[i][0] for i in ids])
        tri = np.array([rec.anchor[i][1] for i in ids])
        P = np.array([rec.anchor[i][2] for i in ids])
        dec = decomp(P, fi, 1.0)
        out["placement"] = split(dec, tri)
        # depth error of LiDAR-placed landmarks by the surface's range slope (m per px of the ray):
        # the z-buffer returns one depth per 8 px cell, so a quantisation error grows with the slope
        sens = dec.pixel_sens_m
        by = {}
        for lo, hi in ((0, 0.002), (0.002, 0.005), (0.005, 0.01), (0.01, 0.02), (0.02, 0.05), (0.05, 0.1), (0.1, np.inf)):
            m = ~tri & dec.valid & (sens >= lo) & (sens < hi)
            if m.any():
                e = dec.depth_err_m[m]
                by[f"{lo:g}-{hi:g}"] = {"n": int(m.sum()), "abs_median_m": float(np.median(np.abs(e))),
                                        "abs_p90_m": float(np.percentile(np.abs(e), 90)), "mean_m": float(np.mean(e)),
                                        "range_median_m": float(np.median(dec.range_m[m]))}
        out["placement_lidar_by_slope_m_per_px"] = by
    return out


def _shadow_errors(rec, nimg: int, decomp) -> dict:
    """Section "shadow": every window estimate vs the front end's position at the same moment,
    binned by variance ratio, observations, outlying observations and largest error."""
    out = {}
    sh = [(None, v) for v in rec.shadow if 0 <= v[5] < nimg]
    if sh:
        Pw = np.array([v[0] for _, v in sh])
        Pf = np.array([v[1] for _, v in sh])
        ratio = np.array([v[2] for _, v in sh])
        nobs = np.array([v[3] for _, v in sh])
        tri = np.array([v[4] for _, v in sh])
        ref = np.array([v[5] for _, v in sh])
        dw, df = decomp(Pw, ref, 0.0), decomp(Pf, ref, 0.0)
        do = decomp(Pw, ref, 0.0, (np.array([v[6] for _, v in sh]), np.array([v[7] for _, v in sh])))
        shadow = {}
        for name, m in (("lidar", ~tri), ("tri", tri)):
            m = m & dw.valid & df.valid & do.valid
            ew, ef, eo = np.abs(dw.depth_err_m), np.abs(df.depth_err_m), np.abs(do.depth_err_m)
            tw, tf = np.linalg.norm(dw.total, axis=1), np.linalg.norm(df.total, axis=1)

            def cmp(sel):
                sel = sel & m
                if not sel.any():
                    return {"n": 0}
                return {"n": int(sel.sum()), "fe_depth_median_m": float(np.median(ef[sel])),
                        "win_depth_median_m": float(np.median(ew[sel])),
                        "win_ownpose_depth_median_m": float(np.median(eo[sel])),
                        "win_ownpose_depth_p90_m": float(np.percentile(eo[sel], 90)),
                        "frac_win_ownpose_better": float(np.mean(eo[sel] < ef[sel])),
                        "fe_depth_p90_m": float(np.percentile(ef[sel], 90)),
                        "win_depth_p90_m": float(np.percentile(ew[sel], 90)),
                        "fe_aligned_median_m": float(np.median(tf[sel])), "win_aligned_median_m": float(np.median(tw[sel])),
                        "frac_win_better": float(np.mean(ew[sel] < ef[sel]))}
            d = {"all": cmp(np.ones(len(sh), bool))}
            edges = [0, 0.1, 0.25, 0.5, 0.75, 0.9, np.inf]
            for lo, hi in zip(edges, edges[1:]):
                d[f"ratio_{lo:g}-{hi:g}"] = cmp((ratio >= lo) & (ratio < hi))
            for lo, hi in ((0, 2), (2, 4), (4, 7), (7, np.inf)):
                d[f"nobs_{lo:g}-{hi:g}"] = cmp((nobs >= lo) & (nobs < hi))
            nout = np.array([v[8] for _, v in sh])
            mpx = np.array([v[9] for _, v in sh])
            for lo, hi in ((0, 1), (1, 2), (2, 3), (3, np.inf)):
                d[f"nout_{lo:g}-{hi:g}"] = cmp((nout >= lo) & (nout < hi))
            for lo, hi in ((0, 2), (2, 5), (5, 10), (10, 20), (20, np.inf)):
                d[f"maxpx_{lo:g}-{hi:g}"] = cmp((mpx >= lo) & (mpx < hi))
            shadow[name] = d
        out["shadow"] = shadow
    return out


def error_decomposition(rec: _Recorder, align: dict, t0_ns: int, gt, T_IC, world, f_px: float,
                        pixel_noise_px: float) -> dict:
    """Landmark error = pose part + structure part (eval.landmarks.decompose_errors), split into
    LiDAR-placed and triangulated:
    placement  each landmark when first positioned, referenced to its anchor frame (the keyframe it
               was placed at): total = SE(3)-aligned position vs the true surface on its ray,
               pose = what the filter's pose error at the anchor contributes, structure = the depth
               error along the ray with the true anchor pose (LiDAR depth, or triangulation);
               discontinuity = the true range changes > 10 cm within 1 px of the ray;
               lateral_px_noise = pixel_noise_px / f x range, the across-ray error the metric does not see
    current    the snapshots (as landmark_errors), referenced to the frame that last saw each landmark
    shadow     every window estimate of a landmark (pooled over solves) vs the front end's position at
               the same moment, structure error with the pose of the solve's newest keyframe (the frame the filter
               uses it from next), binned by posterior/prior variance ratio along the prior's weakest
               direction and by window observations."""
    from r2live_ti.eval.landmarks import decompose_errors, reexpress_in_true_frame, transform_points
    from r2live_ti.sim.raycast import RayCaster

    caster = RayCaster(world)
    cast = lambda o, d: caster.cast(o, d, 200.0).t_m          # noqa: E731
    R_a, t_a, s_a = np.array(align["R"]), np.array(align["t"]), float(align["scale"])
    nimg = len(rec.image_t)
    cR, cp = np.array(rec.cam_R), np.array(rec.cam_p)
    out = {"frame_mismatch": rec.frame_mismatch}

    def decomp(P, fi, probe, est_pose=None):
        Rt, ct = _true_cameras(rec, t0_ns, gt, T_IC, fi)
        eR, ep = (cR[fi], cp[fi]) if est_pose is None else est_pose
        S = reexpress_in_true_frame(P, eR, ep, Rt, ct)
        return decompose_errors(transform_points(R_a, t_a, P, s_a), S, ct, cast,
                                probe_rad=probe / f_px if probe else 0.0)

    def split(dec, tri, extra=None):
        res = {}
        for name, m in (("lidar", ~tri), ("tri", tri)):
            sm = dec.summary(m)
            if sm.get("n", 0):
                sm["lateral_px_noise_median_m"] = float(np.median(pixel_noise_px / f_px * dec.range_m[m & dec.valid]))
            res[name] = sm
        return res

    # 1. placement (anchor frame)
    out.update(_placement_errors(rec, nimg, decomp, split))
    # 2. current (snapshots, last-seen frame)
    if rec.snaps:
        P = np.concatenate([s[0] for s in rec.snaps])
        fi = np.concatenate([s[1] for s in rec.snaps])
        tri = np.concatenate([s[2] for s in rec.snaps])
        ok = fi < nimg
        out["current"] = split(decomp(P[ok], fi[ok], 0.0), tri[ok])
    # 3. shadow (window estimate vs front end)
    out.update(_shadow_errors(rec, nimg, decomp))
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


def run_case(name: str, mode: str, path: Path, snap_s: float, sets: list[str] | None = None,
             seed: int | None = None, depth_truth: bool = False, td0_s: float | None = None) -> dict:
    """One run of `mode` (MODES); td0_s replaces the mode's starting t_d (the two-pass second run)."""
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
    seed = CASES[name]["seed"] if seed is None else int(seed)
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
    from r2live_ti.estimator.window import SlidingWindow
    SlidingWindow.landmark_diagnostics = True          # lm_var_ratio etc. for the shadow comparison
    src = open_source(path)
    cal = resolve_calibration(src.calibration(), cfg)
    td_true = float(cal.get("camera_time_offset_s", 0.0))
    T_IC = np.asarray(cal["T_IC"], float)
    td0 = m["td0"] if td0_s is None else td0_s
    if td0 is not None:
        cal["camera_time_offset_s"] = td0
    est = Estimator(cfg, cal, VoxelMap(cfg.map, cfg.lidar))
    rec = _Recorder(est, snap_s)
    est.subscribe(rec)
    orig_apply = WindowIntegration._apply_landmarks

    def _apply_shadowed(self_, res, manager):
        rec.on_window(res, manager)
        return orig_apply(self_, res, manager)
    WindowIntegration._apply_landmarks = _apply_shadowed
    patch = truth_depth_patch(est, path, T_IC, build_world(CASES[name]["scenario"], seed)) if depth_truth else None
    if patch is not None:
        patch[0]()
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
    WindowIntegration._apply_landmarks = orig_apply
    if patch is not None:
        patch[1]()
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
                         build_world(CASES[name]["scenario"], seed))
    lag = pose_lag(rec, acc["alignment"], gt3)
    intr = (cal.get("camera") or {}).get("intrinsics") or [np.nan]
    lm["decomposition"] = error_decomposition(rec, acc["alignment"], est.t0_ns, gt3, T_IC,
                                              build_world(CASES[name]["scenario"], seed),
                                              float(intr[0]), float(cfg.camera.pixel_noise_px))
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
    return {"case": name, "seed": seed, "mode": mode, "sets": list(sets or []), "pose_lag": lag,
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
            f"{r['case']}/s{r.get('seed', '-')}", r["mode"], " ".join(r.get("sets", [])) or "-", _f(r["ate_rmse_m"]), _f(r["ate_max_m"]),
            _f(r["td_final_s"] * 1e3, 2), _f(r["td_err_ms"], 2), _f(r.get("td_mean_second_half_err_ms"), 2),
            lmc(""), lmc("tri_"), lmc("lidar_"),
            f"{_f(lag.get('pos_lag_ms'), 2)} / {_f(lag.get('rot_lag_ms'), 2)}",
            f"{_f(cpu.get('median'), 1)} / {_f(cpu.get('p95'), 1)}", _f(r["iterations"]["median"], 0),
            f"{_f(c['median'], 1)} / {_f(c['p95'], 1)}", _f(r["wall_s"], 0)]) + " |")
    return "\n".join(lines)


def decomposition_table(results: list[dict]) -> str:
    """Landmark error decomposition (cm; shares of the mean-square 3-D error)."""
    h = ["case", "mode", "part", "kind", "n", "total med/p90", "pose med/p90", "depth |e| med/p90", "depth mean",
         "share pose/struct/cross", "disc frac", "smooth depth med/p90/mean", "disc depth med/p90/mean", "lateral px-noise med"]
    lines = ["| " + " | ".join(h) + " |", "|" + "---|" * len(h)]
    c = lambda x: _f(100 * x if isinstance(x, float) else float("nan"), 2)      # noqa: E731
    for r in results:
        dec = r["landmarks"].get("decomposition", {})
        for part in ("placement", "current"):
            for kind, d in dec.get(part, {}).items():
                if not d.get("n"):
                    continue
                lines.append("| " + " | ".join([
                    f"{r['case']}/s{r.get('seed', '-')}", r["mode"], part, kind, str(d["n"]),
                    f"{c(d['total_median_m'])} / {c(d['total_p90_m'])}", f"{c(d['pose_median_m'])} / {c(d['pose_p90_m'])}",
                    f"{c(d['depth_abs_median_m'])} / {c(d['depth_abs_p90_m'])}", c(d["depth_mean_m"]),
                    f"{_f(d['share_pose'], 2)} / {_f(d['share_structure'], 2)} / {_f(d['share_cross'], 2)}",
                    _f(d["frac_discontinuity"], 2),
                    f"{c(d.get('smooth_depth_abs_median_m'))} / {c(d.get('smooth_depth_abs_p90_m'))} / {c(d.get('smooth_depth_mean_m'))}",
                    f"{c(d.get('disc_depth_abs_median_m'))} / {c(d.get('disc_depth_abs_p90_m'))} / {c(d.get('disc_depth_mean_m'))}",
                    c(d.get("lateral_px_noise_median_m"))]) + " |")
    return "\n".join(lines)


def run_mode(name: str, mode: str, path: Path, args, seed: int) -> dict:
    """run_case, or for a two-pass mode (win2_td0) win_td0 then nowin on its final t_d."""
    if not MODES[mode].get("two_pass"):
        return run_case(name, mode, path, args.snap_s, args.sets, seed, args.depth_truth)
    r1 = run_case(name, "win_td0", path, args.snap_s, args.sets, seed, args.depth_truth)
    r = run_case(name, "nowin", path, args.snap_s, args.sets, seed, args.depth_truth, td0_s=float(r1["td_final_s"]))
    r["mode"] = mode
    r["pass1"] = {"td_final_s": r1["td_final_s"], "ate_rmse_m": r1["ate_rmse_m"], "wall_s": r1["wall_s"]}
    return r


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
    ap.add_argument("--depth-truth", action="store_true",
                    help="diagnostic: LiDAR landmarks at the true range of their feature's surface point (see above)")
    ap.add_argument("--seeds", type=int, nargs="*", default=None,
                    help="simulation seeds (default: each case's own); others are simulated into --cache once")
    args = ap.parse_args()

    from r2live_ti import runtime
    runtime.init(args.arch, cpu_max_num_threads=args.threads)
    results = []
    for name, seed in [(n, s) for n in args.cases for s in (args.seeds or [CASES[n]["seed"]])]:
        path = recording(name, args.cache, seed)
        for mode in args.modes:
            r = run_mode(name, mode, path, args, seed)
            r["depth_truth"] = bool(args.depth_truth)
            results.append(r)
            print(f"{name}/s{seed}/{mode} {' '.join(args.sets)}: ATE {_f(r['ate_rmse_m'])} m, t_d {_f(r['td_final_s'] * 1e3, 2)} ms, "
                  f"lag {r['pose_lag']}, solve {r['solve_ms']}, wall {r['wall_s']:.0f} s", file=sys.stderr)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(r, default=float) + "\n")
    print(tables(results))
    print(decomposition_table(results))


if __name__ == "__main__":
    main()
