"""Offline runner: source -> estimator -> results folder.

`run(dataset, out_dir, config)` opens a recording, feeds its records in time order to the
estimator, collects the trajectory, per-frame timings and health from the estimator's events,
and writes the results folder (DESIGN.md section 6). It works from Python as well as from the CLI;
Taichi must have been initialised by the caller (`r2live_ti.runtime.init`).

Interrupt safety: `stop` (a threading.Event) is checked between records; whatever was processed
is written out in the `finally` block, every file atomically.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import threading
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import yaml

from .config import Config, load_config, replace, to_dict
from .errors import R2liveError
from .types import CameraFrame, ImuSample, LidarScan, PoseStamped

log = logging.getLogger(__name__)


@dataclass
class Progress:
    """What a progress callback receives (at most a few times a second)."""

    processed_s: float  # recording time processed so far
    total_s: float | None  # recording length when known
    wall_s: float
    frames: int
    health: dict

    @property
    def realtime_factor(self) -> float:
        return self.processed_s / self.wall_s if self.wall_s > 0 else 0.0


@dataclass
class RunResult:
    out_dir: Path
    report: dict
    interrupted: bool = False
    files: dict = field(default_factory=dict)


class _RowSpool:
    """Per-frame rows (dicts of numbers) spooled to a JSON-lines file, so a long run's timings and
    health cost no memory; read back once when the results are written."""

    def __init__(self, path: Path | None):
        self.path = path
        self._f = open(path, "w") if path is not None else None  # noqa: SIM115 - closed in rows()
        self._mem: list[dict] = []
        self.count = 0
        self.last: dict = {}

    def append(self, row: dict) -> None:
        self.count += 1
        self.last = row
        if self._f is None:
            self._mem.append(row)
        else:
            self._f.write(json.dumps(row) + "\n")

    def rows(self) -> list[dict]:
        if self._f is None:
            return list(self._mem)
        self._f.close()
        with open(self.path) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        self.path.unlink(missing_ok=True)
        return rows


class _Collector:
    """Subscribes to estimator events and keeps what the results folder needs: poses compactly,
    per-frame timings and health spooled to disk, map points handed to the dense map."""

    def __init__(self, t0_ns: int, dense=None, spool_dir: Path | None = None):
        self.t0_ns = t0_ns
        self.dense = dense  # DenseMap or None
        self.stamps_ns = array("q")
        self._poses = array("d")  # p_GI (3) + R_GI row-major (9) per frame
        self.timings = _RowSpool(spool_dir / ".timings.jsonl" if spool_dir else None)
        self.health = _RowSpool(spool_dir / ".health.jsonl" if spool_dir else None)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def p_GI(self) -> np.ndarray:
        return np.frombuffer(self._poses, np.float64).reshape(-1, 12)[:, :3]

    @property
    def R_GI(self) -> np.ndarray:
        return np.frombuffer(self._poses, np.float64).reshape(-1, 12)[:, 3:].reshape(-1, 3, 3)

    def __call__(self, event) -> None:
        name = type(event).__name__
        if name == "MapUpdated" and self.dense is not None and len(self):
            self.dense.add(np.asarray(event.points_G, np.float32), getattr(event, "rgb", None),
                           getattr(event, "intensity", None), sensor_p_G=np.array(self._poses[-12:-9]),
                           rgb_mask=getattr(event, "rgb_mask", None))
            return
        if name != "FrameProcessed":
            return
        self.stamps_ns.append(int(event.stamp_ns))
        self._poses.extend(np.asarray(event.p_GI, float).tolist())
        self._poses.extend(np.asarray(event.R_GI, float).ravel().tolist())
        kind = getattr(event, "kind", "lidar")
        self.timings.append({"stamp_s": float(event.stamp_s), "kind": kind,
                             **{k: float(v) for k, v in (event.timings or {}).items()}})
        self.health.append({"stamp_s": float(event.stamp_s), "kind": kind, **_flat_health(event.health or {})})


def _flat_health(h: dict) -> dict:
    out = {}
    for k, v in h.items():
        if isinstance(v, (bool, np.bool_)):
            out[k] = int(bool(v))
        elif isinstance(v, (int, float, np.integer, np.floating)):
            out[k] = float(v) if isinstance(v, (float, np.floating)) else int(v)
        elif isinstance(v, (list, tuple, np.ndarray)) and np.size(v) <= 6:
            for i, x in enumerate(np.ravel(v)):
                out[f"{k}_{i}"] = float(x)
    return out


def resolve_calibration(source_calibration: dict, cfg: Config) -> dict:
    """Calibration from the recording, falling back to the config's LiDAR extrinsic."""
    calib = dict(source_calibration or {})
    if "T_IL" not in calib:
        T = np.eye(4)
        T[:3, :3] = np.asarray(cfg.lidar.extrinsic_R_IL, float)
        T[:3, 3] = np.asarray(cfg.lidar.extrinsic_p_IL, float)
        calib["T_IL"] = T.tolist()
    return calib


def first_scans(dataset: str | Path, cfg: Config, n: int, max_records: int = 20_000) -> list:
    """The first `n` LiDAR scans of a recording (a second, LiDAR-only pass over its start), [] when
    the recording cannot be read that way."""
    from .io.sources import open_source  # noqa: PLC0415

    scans: list = []
    try:
        probe = open_source(dataset, io_config=cfg.io, roles=("lidar",))
    except (R2liveError, OSError) as exc:
        log.warning("map resolution: cannot re-open %s for the first scans (%s)", dataset, exc)
        return scans
    try:
        for i, rec in enumerate(probe):
            if isinstance(rec, LidarScan) and len(rec.points_xyz):
                scans.append(rec)
            if len(scans) >= n or i >= max_records:
                break
    except (R2liveError, OSError) as exc:
        log.warning("map resolution: reading the first scans of %s failed (%s)", dataset, exc)
    finally:
        probe.close()
    return scans


def resolve_map_config(dataset: str | Path, cfg: Config, calibration: dict | None = None):
    """(config with the odometry-map resolution resolved, `MapResolution`) for a recording:
    map.resolution auto measures the first map.auto_probe_scans scans of the recording (from its
    start, whatever `run`'s start_s), see r2live_ti/map/resolution.py."""
    from .map.resolution import apply_resolution, is_auto, resolve_map_resolution  # noqa: PLC0415

    scans = first_scans(dataset, cfg, cfg.map.auto_probe_scans) if is_auto(cfg.map) else []
    res = resolve_map_resolution(cfg, scans, calibration)
    log.info("odometry map: voxel %.3g m, neighbour radius %.3g m, capacity %d voxels (map.resolution %s -> %s: %s)",
             res.voxel_size_m, res.max_knn_dist_m, res.capacity_voxels, res.mode, res.choice, res.reason)
    return apply_resolution(cfg, res), res


def run(dataset: str | Path, out_dir: str | Path, config: Config | str | Path | None = None, *,
        use_camera: bool = True, start_s: float | None = None, end_s: float | None = None,
        on_progress: Callable[[Progress], None] | None = None, stop: threading.Event | None = None,
        backend: str = "taichi", subscribers: Sequence[Callable] = (),
        calibration_overrides: dict | None = None) -> RunResult:
    """Run the estimator over a recording and write the results folder. Returns the report.

    `subscribers` receive every estimator event (e.g. a live viewer); they must be quick.
    `calibration_overrides`: canonical calibration keys replacing the recording's (e.g.
    {"camera_time_offset_s": 0.0} to start the sliding window's t_d estimate from zero when the
    recording carries the true offset). report.json's "calibration" holds the final camera-IMU
    extrinsic and camera time offset of the estimator; "map_resolution" the odometry-map voxel size,
    neighbour radius and capacity used and why (map.resolution auto measures the recording's first
    scans, `resolve_map_config`); config.yaml holds the resolved values. With window.enabled and
    window.two_pass (and the camera on), `calibration_pass` first estimates t_d with the window, then
    the results come from a window-off run on it (report.json "calibration_pass": the first pass).
    """
    cfg = config if isinstance(config, Config) else load_config(config)
    kw = dict(use_camera=use_camera, start_s=start_s, end_s=end_s, on_progress=on_progress, stop=stop or threading.Event(),
              backend=backend, subscribers=subscribers, calibration_overrides=calibration_overrides)
    if cfg.window.enabled and cfg.window.two_pass and use_camera and cfg.camera.enabled:
        return _run_two_pass(dataset, out_dir, cfg, **kw)
    return _run_once(dataset, out_dir, cfg, **kw)


def _estimator_for(dataset, cfg: Config, roles: tuple, use_camera: bool, backend: str, calibration_overrides):
    """(source, calibration, resolved config, map resolution, Estimator) of a run: the recording
    opened with `roles`, its calibration with the overrides, the map resolution (map.resolution auto:
    measured on the first scans), the estimator and its map."""
    from .estimator import Estimator  # noqa: PLC0415 - keeps `import r2live_ti.pipeline` light
    from .io.sources import open_source  # noqa: PLC0415
    from .map import VoxelMap  # noqa: PLC0415
    from .map.downsample import VoxelDownsampler  # noqa: PLC0415

    src = open_source(dataset, io_config=cfg.io, roles=roles)
    calib = resolve_calibration(src.calibration(), cfg)
    calib.update(calibration_overrides or {})
    cfg, map_res = resolve_map_config(dataset, cfg, calib)
    downsampler = VoxelDownsampler() if backend == "taichi" else None   # same indices as the NumPy path
    est = Estimator(cfg, calib, VoxelMap(cfg.map, cfg.lidar, backend=backend), camera=use_camera, downsampler=downsampler)
    return src, calib, cfg, map_res, est


def _run_once(dataset, out_dir, cfg: Config, *, use_camera, start_s, end_s, on_progress, stop, backend,
              subscribers, calibration_overrides, extra_report: dict | None = None) -> RunResult:
    """`run` without the two-pass dispatch; extra_report entries are added to report.json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # 1.-3. the recording, its calibration, the map resolution and the estimator; the resolved config written
    roles = ("imu", "lidar", "camera", "ground_truth") if use_camera and cfg.camera.enabled else ("imu", "lidar", "ground_truth")
    src, calib, cfg, map_res, est = _estimator_for(dataset, cfg, roles, use_camera, backend, calibration_overrides)
    _write_text(out / "config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False)
                + f"# map.resolution {map_res.mode}: {map_res.choice} ({map_res.reason}); the values above are the resolved ones\n")
    state = _RunState(src, est, cfg, use_camera=use_camera and cfg.camera.enabled)
    state.calib = calib
    state.map_resolution = map_res.as_dict()
    state.spool_dir = out
    if cfg.output.write_map:
        from .map.dense_map import DenseMap  # noqa: PLC0415

        state.dense = DenseMap(cfg.map, out / "dense_tiles")
    try:
        state.loop(start_s, end_s, on_progress, stop, subscribers)
    finally:
        src.close()
        result = _write_results(out, state, calib, cfg, dataset, interrupted=stop.is_set(), extra=extra_report)
    return result


def calibration_pass(dataset: str | Path, config: Config, *, start_s: float | None = None,
                     end_s: float | None = None, stop: threading.Event | None = None, backend: str = "taichi",
                     calibration_overrides: dict | None = None,
                     on_progress: Callable[[Progress], None] | None = None) -> dict:
    """Run the estimator with the sliding window over the recording (or its start_s..end_s part) and
    return {"camera_time_offset_s", "R_IC", "p_IC", "wall_s", "images"}: the final calibration
    (final_calibration; t_d is the window's estimate). Writes nothing (per-frame rows spool to a
    temporary folder)."""
    import tempfile  # noqa: PLC0415

    cfg = replace(config, window={"enabled": True, "two_pass": False})
    src, calib, cfg, _, est = _estimator_for(dataset, cfg, ("imu", "lidar", "camera"), True, backend,
                                             calibration_overrides)
    state = _RunState(src, est, cfg, use_camera=True)
    with tempfile.TemporaryDirectory(prefix="r2live_calibration_") as spool:
        state.spool_dir = Path(spool)
        try:
            state.loop(start_s, end_s, on_progress, stop or threading.Event())
        finally:
            src.close()
            if state.collector is not None:
                state.collector.timings.rows(), state.collector.health.rows()   # close the spool files
    return {**final_calibration(est, calib), "wall_s": state.wall_s, "images": state.counts["camera"]}


def _run_two_pass(dataset, out_dir, cfg: Config, **kw) -> RunResult:
    """window.two_pass: 1. calibration_pass estimates t_d with the window; 2. the filter runs again
    with the window off and that t_d (report.json "calibration_pass" holds the first pass)."""
    first = calibration_pass(dataset, cfg, start_s=kw["start_s"], end_s=kw["end_s"], stop=kw["stop"],
                             backend=kw["backend"], calibration_overrides=kw["calibration_overrides"],
                             on_progress=kw["on_progress"])
    log.info("two-pass run: the window's camera time offset %.2f ms (first pass, %.1f s)",
             first["camera_time_offset_s"] * 1e3, first["wall_s"])
    overrides = {**(kw["calibration_overrides"] or {}), "camera_time_offset_s": first["camera_time_offset_s"]}
    extra = {"calibration_pass": {k: first[k] for k in ("camera_time_offset_s", "wall_s", "images")}}
    return _run_once(dataset, out_dir, replace(cfg, window={"enabled": False}),
                     **{**kw, "calibration_overrides": overrides}, extra_report=extra)


_ROLE_OF = {ImuSample: "imu", LidarScan: "lidar", CameraFrame: "camera"}


class _PoseStore:
    """Ground-truth poses kept compactly (int64 stamp + 7 floats) instead of as records."""

    def __init__(self):
        self._ns = array("q")
        self._vals = array("d")

    def __len__(self) -> int:
        return len(self._ns)

    def add(self, rec: PoseStamped) -> None:
        self._ns.append(rec.stamp_ns)
        self._vals.extend(rec.p_GI.tolist())
        self._vals.extend(rec.quat_GI_xyzw.tolist())

    def trajectory(self):
        from .eval.trajectory import Trajectory  # noqa: PLC0415

        ns = np.frombuffer(self._ns, dtype=np.int64).copy()
        v = np.frombuffer(self._vals, dtype=np.float64).reshape(-1, 7)
        traj = Trajectory(ns * 1e-9, v[:, :3], v[:, 3:], None, ns, {"format": "poses"})
        return traj.sorted() if len(traj) and np.any(np.diff(ns) <= 0) else traj


class _RunState:
    def __init__(self, src, est, cfg: Config, use_camera: bool):
        self.src, self.est, self.cfg, self.use_camera = src, est, cfg, use_camera
        self.t0_ns: int | None = None
        self.collector: _Collector | None = None
        self.spool_dir: Path | None = None
        self.dense = None
        self.gt = _PoseStore()  # ground truth, 8 floats a pose (a long run has ~10^5 of them)
        self.counts = {"imu": 0, "lidar": 0, "camera": 0, "ground_truth": 0}
        self.errors: list[str] = []
        self.calib: dict = {}
        self.map_resolution: dict = {}
        self.wall_s = 0.0
        self.last_stamp_s = 0.0

    def loop(self, start_s, end_s, on_progress, stop: threading.Event, subscribers=()) -> None:
        t_wall0 = time.perf_counter()
        last_cb = 0.0
        for rec in self.src:
            if stop.is_set():
                break
            if self.t0_ns is None:
                self.t0_ns = rec.stamp_ns
                self.collector = _Collector(self.t0_ns, self.dense, self.spool_dir)
                for cb in (self.collector, *subscribers):
                    self.est.subscribe(cb)
            t_s = (rec.stamp_ns - self.t0_ns) * 1e-9
            if start_s is not None and t_s < start_s:
                continue
            if end_s is not None and t_s > end_s:
                break
            self._feed(rec)
            self.last_stamp_s = t_s
            now = time.perf_counter()
            if on_progress is not None and now - last_cb > 0.25:
                last_cb = now
                on_progress(Progress(t_s, None, now - t_wall0, len(self.collector), self.collector.health.last))
        if not stop.is_set() and hasattr(self.est, "finish"):
            self.est.finish()  # scans still waiting for IMU at the end of the data
        self.wall_s = time.perf_counter() - t_wall0

    def _feed(self, rec) -> None:
        if isinstance(rec, PoseStamped):
            self.counts["ground_truth"] += 1
            self.gt.add(rec)
            return
        if isinstance(rec, CameraFrame) and not self.use_camera:
            return
        if self.est.feed(rec):
            self.counts[_ROLE_OF[type(rec)]] += 1


# ----------------------------------------------------------------------------------------------
# results folder
# ----------------------------------------------------------------------------------------------

def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys or ["stamp_s"], restval="")
    w.writeheader()
    w.writerows(rows)
    _write_text(path, buf.getvalue())


def _stage_stats(timings: list[dict]) -> dict:
    stats = {}
    stages = sorted({k for row in timings for k in row if k not in ("stamp_s", "kind")})
    for s in stages:
        v = np.array([row[s] for row in timings if s in row], float)
        if v.size:
            stats[s] = {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
                        "mean_ms": float(v.mean()), "max_ms": float(v.max()), "count": int(v.size)}
    return stats


def _write_results(out: Path, st: _RunState, calib: dict, cfg: Config, dataset, interrupted: bool,
                   extra: dict | None = None) -> RunResult:
    from .eval.trajectory import Trajectory, write_euroc_csv, write_kitti, write_tum  # noqa: PLC0415
    from .geometry import rot_to_quat_xyzw  # noqa: PLC0415

    col = st.collector or _Collector(0)
    stamps_ns = np.frombuffer(col.stamps_ns, np.int64).copy()
    quats = rot_to_quat_xyzw(col.R_GI).reshape(-1, 4) if len(col) else np.zeros((0, 4))
    traj = Trajectory(stamps_s=stamps_ns * 1e-9, p=col.p_GI.copy(), quat_xyzw=quats, stamps_ns=stamps_ns)
    timings, health = col.timings.rows(), col.health.rows()
    files = {}
    writers = {"tum": (write_tum, "trajectory.tum"), "kitti": (write_kitti, "trajectory.kitti"),
               "euroc": (write_euroc_csv, "trajectory.euroc.csv")}
    for fmt in ("tum",) + tuple(f for f in cfg.output.trajectory_formats if f != "tum"):
        fn, name = writers[fmt]
        fn(traj, out / name)
        files[fmt] = str(out / name)
    _write_csv(out / "timings.csv", timings)
    _write_csv(out / "health.csv", health)
    if len(st.gt):
        write_tum(st.gt.trajectory(), out / "gt_trajectory.tum")
        files["ground_truth"] = str(out / "gt_trajectory.tum")
    report = {**_report(st, len(col), timings, traj, cfg, dataset, interrupted), **(extra or {})}
    if st.dense is not None:
        report["map"] = st.dense.finalize(out / "map.ply")
        files["map"] = str(out / "map.ply")
    _write_text(out / "report.json", json.dumps(report, indent=2, default=_json_default))
    files.update(timings=str(out / "timings.csv"), health=str(out / "health.csv"), report=str(out / "report.json"))
    if cfg.output.report_html:
        from .io.export.report_html import write_report_html  # noqa: PLC0415

        files["report_html"] = str(write_report_html(out))
    return RunResult(out_dir=out, report=report, interrupted=interrupted, files=files)


def _report(st: _RunState, n_frames: int, timings: list[dict], traj, cfg: Config, dataset, interrupted: bool) -> dict:
    report = {
        "dataset": str(dataset),
        "interrupted": bool(interrupted),
        "counts": {**st.counts, "frames": n_frames},
        "processed_s": st.last_stamp_s,
        "wall_s": st.wall_s,
        "realtime_factor": st.last_stamp_s / st.wall_s if st.wall_s > 0 else None,
        "timing": _stage_stats(timings),
        "timing_by_kind": {kind: _stage_stats([r for r in timings if r.get("kind") == kind])
                           for kind in sorted({r.get("kind", "lidar") for r in timings})},
        "source_damage": st.src.report.as_dict(),
        "warnings": list(st.src.report.warnings),
        "error_state": cfg.filter.error_state,
        "map_resolution": st.map_resolution,
    }
    if hasattr(st.est, "summary"):
        report["estimator"] = st.est.summary()
    report["calibration"] = final_calibration(st.est, st.calib)
    win = getattr(getattr(st.est, "_camera", None), "window", None)   # vio.CameraUpdateHandler.window
    if win is not None:
        cpu = np.asarray(win.runner.solve_cpu_ms, float)
        report["window"] = {**vars(win.stats), "threaded": bool(win.runner.threaded),
                            "worker": win.runner.mode,
                            "solve_cpu_ms_median": float(np.median(cpu)) if cpu.size else None,
                            "solve_cpu_ms_p95": float(np.percentile(cpu, 95)) if cpu.size else None}
    if len(st.gt) and len(traj.stamps_s) >= 3:
        report["accuracy"] = _accuracy(traj, st.gt.trajectory())
    return report


def final_calibration(est, calib: dict | None = None) -> dict:
    """{"camera_time_offset_s", "R_IC" (3x3), "p_IC" (3,)}: the estimator's final camera-IMU extrinsic
    (x_I = R_IC x_C + p_IC; the filter's and sliding window's estimate) and camera time offset (the
    window's estimate, else the fixed one: calibration, else config camera.time_offset_s). Before
    initialisation the extrinsic is the calibration's T_IC (identity when absent)."""
    calib = calib or {}
    handler = getattr(est, "_camera", None)   # the estimator's camera handler (vio.CameraUpdateHandler)
    if handler is not None and hasattr(handler, "time_offset_s"):
        td = float(handler.time_offset_s)
    else:
        cfg = getattr(est, "cfg", None)
        td = float(calib.get("camera_time_offset_s", cfg.camera.time_offset_s if cfg is not None else 0.0))
    nav = getattr(est, "state", None)
    if nav is not None:
        R_IC, p_IC = np.asarray(nav.R_IC, float), np.asarray(nav.p_IC, float)
    elif hasattr(est, "R_IC"):
        R_IC, p_IC = np.asarray(est.R_IC, float), np.asarray(est.p_IC, float)
    else:
        T = np.asarray(calib.get("T_IC", np.eye(4)), float)
        R_IC, p_IC = T[:3, :3], T[:3, 3]
    return {"camera_time_offset_s": td, "R_IC": R_IC.tolist(), "p_IC": p_IC.tolist()}


def _accuracy(traj, gt_traj) -> dict:
    from .eval import evaluate  # noqa: PLC0415

    from .eval.api import to_json_dict  # noqa: PLC0415

    try:
        return to_json_dict(evaluate(traj, gt_traj, align="se3"))
    except (R2liveError, ValueError) as exc:
        return {"error": str(exc)}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)
