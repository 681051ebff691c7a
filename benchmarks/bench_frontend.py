"""Visual front-end speed per image: tracker stages (median / p95, ms) and landmark upkeep.

    python3 benchmarks/bench_frontend.py                       # EuRoC cam0 at 640x512, camera turning
    python3 benchmarks/bench_frontend.py --motion none         # the recording as it is (nearly static)
    python3 benchmarks/bench_frontend.py --detector fast --features 200 --repeat 3
    python3 benchmarks/bench_frontend.py --baseline-rev HEAD   # before/after columns, same process
    python3 benchmarks/bench_frontend.py --baseline-rev HEAD --set redetect_ratio=0.7 --set redetect_every=4

With --baseline-rev, tracker.py, camera_model.py and landmarks.py of that git revision are loaded
beside the working tree's and every timed pass alternates between the two, frame by frame, so the
ratio column compares them under the same load (the machine is shared and noisy; absolute numbers
move, the ratios much less). --set KEY=VALUE (repeatable, YAML value) changes a CameraConfig field
of the working tree's tracker only (the baseline keeps the defaults).

Images: the 95 EuRoC V1_01 cam0 frames (../shared/data/euroc_v1_01_micro), resized to 640x512
(the camera model is scaled to match). The first 4.7 s of V1_01 hardly move, so by default each
frame is warped by a synthetic rotation (yaw/pitch oscillating, up to ~1.5 deg per frame) so that
KLT has real motion and features leave and enter the view.
Stages: detect (spacing + grid detection), klt (forward + backward), ransac (essential matrix),
total (the whole `track` call). Landmarks: `LandmarkManager.visible` and `add_frame` on a synthetic
scene with 150 tracks and a 10-keyframe window (keyframe and non-keyframe frames separately).
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r2live_ti.config import CameraConfig  # noqa: E402
from r2live_ti.estimator.vision.camera_model import CameraModel  # noqa: E402
from r2live_ti.estimator.vision.landmarks import LandmarkManager  # noqa: E402
from r2live_ti.estimator.vision.tracker import FeatureTracker, TrackFrame  # noqa: E402
from r2live_ti.geometry import exp_so3  # noqa: E402

EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro"
W, H = 640, 512


def _row(name, values):
    v = np.asarray(values, np.float64)
    return f"| {name:<22} | {len(v):>5} | {np.median(v):>9.2f} | {np.percentile(v, 95):>9.2f} | {v.mean():>9.2f} |"


def _table(title, rows):
    print(f"\n{title}\n| {'stage':<22} | {'n':>5} | {'median ms':>9} | {'p95 ms':>9} | {'mean ms':>9} |")
    print(f"|{'-' * 24}|{'-' * 7}|{'-' * 11}|{'-' * 11}|{'-' * 11}|")
    for name, vals in rows:
        if len(vals):
            print(_row(name, vals))


def load_frames(motion: str, zoom: float = 1.35):
    """(camera, 640x512 grey frames). motion="rotate": a virtual pinhole camera with `zoom` times the
    focal length looks into each frame through an oscillating rotation (no black borders)."""
    from r2live_ti.io.sources.euroc_source import EurocSource

    src = EurocSource(EUROC, roles=("camera",), cameras=["cam0"])
    cam = CameraModel.from_calibration(src.calibration()).scaled(W / 752, H / 480)
    imgs = [cv2.resize(r.image, (W, H), interpolation=cv2.INTER_AREA) for r in src]
    if motion != "rotate":
        return cam, imgs
    # pinhole homography of a rotation (the lens distortion is ignored: a 2-D test pattern)
    K_src = cam.K
    virt = CameraModel(W, H, cam.fx * zoom, cam.fy * zoom, cam.cx, cam.cy)
    out = []
    for k, img in enumerate(imgs):
        r = np.radians([4.0 * np.sin(0.31 * k), 6.0 * np.sin(0.23 * k), 0.0])
        Hm = K_src @ exp_so3(r) @ np.linalg.inv(virt.K)          # virtual pixel -> source pixel
        warped = cv2.warpPerspective(img, Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderValue=0)
        valid = cv2.warpPerspective(np.full_like(img, 255), Hm, (W, H),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0)
        if valid.min() == 0:
            raise RuntimeError(f"zoom {zoom} too small: frame {k} shows outside the source image")
        out.append(warped)
    return virt, out


def load_baseline(rev: str):
    """(FeatureTracker, LandmarkManager, CameraModel) classes of git revision `rev`, loaded as sibling
    modules (the baseline tracker is handed a camera of the baseline CameraModel class)."""
    repo = Path(__file__).resolve().parents[1]
    out = {}
    for name in ("camera_model", "tracker", "landmarks"):
        src = subprocess.run(["git", "show", f"{rev}:r2live_ti/estimator/vision/{name}.py"], cwd=repo,
                             capture_output=True, text=True, check=True).stdout
        path = Path(tempfile.mkdtemp(prefix="bench_frontend_")) / f"_{name}_baseline.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location(f"r2live_ti.estimator.vision._{name}_baseline", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        out[name] = mod
    return out["tracker"].FeatureTracker, out["landmarks"].LandmarkManager, out["camera_model"].CameraModel


def bench_tracker(cam, imgs, cfg, repeat, variants):
    """variants: {name: (FeatureTracker class, camera, config)}; the variants' trackers run side by
    side, alternating frame by frame (order flipped every frame), so they see the same load."""
    stages = {v: {k: [] for k in ("detect", "klt", "ransac", "total")} for v in variants}
    counts, life = {v: [] for v in variants}, {}
    for rep in range(repeat + 1):                 # pass 0 warms up OpenCV
        trackers = {v: cls(c, vcfg) for v, (cls, c, vcfg) in variants.items()}
        for k, img in enumerate(imgs):
            for v in (list(variants) if k % 2 == 0 else list(variants)[::-1]):
                f = trackers[v].track(0.05 * k, img)
                if rep == 0 and v == "now":
                    for i in f.ids:
                        life[int(i)] = life.get(int(i), 0) + 1
                if rep == 0 or k == 0:
                    continue
                for s in stages[v]:
                    stages[v][s].append(f.timings_ms[s])
                counts[v].append((len(f), f.counts.get("tracked", 0), f.counts.get("new", 0), f.is_keyframe))
    return stages, {v: np.array(c, np.float64) for v, c in counts.items()}, np.array(list(life.values()))


def bench_landmarks(cfg, frames=200, n=150, seed=0, manager=LandmarkManager):
    rng = np.random.default_rng(seed)
    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.12, 0.02, 1e-4, -2e-4))
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    mgr = manager(cam, cfg, window_keyframes=10)
    live: dict[int, np.ndarray] = {}
    next_id, kf_ms, other_ms, vis_ms = 0, [], [], []
    prev = np.zeros(0, np.int64)
    for k in range(frames):
        R, t = exp_so3(np.array([0.0, 0.0, 0.002 * k])) @ R0, np.array([0.0, 0.03 * k, 0.0])
        for i in [i for i in live if rng.random() < 0.03]:
            del live[i]
        while len(live) < n:
            live[next_id] = np.array([rng.uniform(3, 12), t[1] + rng.uniform(-4, 4), rng.uniform(-2, 2)])
            next_id += 1
        ids = np.array(sorted(live), np.int64)
        px = cam.project((np.array([live[i] for i in ids]) - t) @ R) + rng.normal(0, 0.5, (len(ids), 2))
        ok = cam.in_image(px, 2.0)
        ids, px = ids[ok], px[ok]
        for i in np.setdiff1d(np.array(sorted(live)), ids):
            del live[int(i)]
        f = TrackFrame(0.05 * k, k, ids, px, cam.pixel_to_normalized(px), np.zeros((len(ids), 2)),
                       np.ones(len(ids), np.int32), ~np.isin(ids, prev), k % 4 == 0, 0.0)
        prev = ids
        t0 = time.perf_counter()
        mgr.visible(f)
        t1 = time.perf_counter()
        mgr.add_frame(f, R, t)
        vis_ms.append((t1 - t0) * 1e3)
        (kf_ms if f.is_keyframe else other_ms).append((time.perf_counter() - t1) * 1e3)
    return vis_ms[8:], kf_ms[2:], other_ms[2:], mgr


def bench_depth(poses=60, scans=10, points=5000, rays=22, seed=0):
    """LiDAR depth prior per keyframe: LidarDepthLookup.prepare + one lookup_rays of `rays` feature
    rays, the full z-buffer vs the lazy lookup (only the cells the rays need), alternating pose by
    pose, process CPU ms. Scene: a noisy box room around a camera moving through it (~50k points
    kept, as the demo run). Returns (full ms, lazy ms, identical depths?)."""
    from r2live_ti.estimator.vio import LidarDepthLookup

    rng = np.random.default_rng(seed)
    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.12, 0.02, 1e-4, -2e-4))
    full, lazy = LidarDepthLookup(cam, keep_scans=scans), LidarDepthLookup(cam, keep_scans=scans, lazy=True)
    t_full, t_lazy, same = [], [], True
    for k in range(poses + scans):
        R_GC, p_GC = exp_so3(np.array([0.05 * np.sin(0.2 * k), 0.3 * np.sin(0.05 * k), 0.02 * k])), \
            np.array([0.05 * k, 0.5 * np.sin(0.1 * k), 0.0])
        d = rng.normal(size=(points, 3))                                  # a scan: rays hitting the
        d /= np.abs(d).max(axis=1, keepdims=True)                         # walls of a 12 x 8 x 6 m box
        pts = p_GC + d * np.array([6.0, 4.0, 3.0]) + rng.normal(0, 0.02, (points, 3))
        for look in (full, lazy):
            look.add_points(pts)
        if k < scans:
            continue
        U = cam.unproject(np.column_stack([rng.uniform(0, W - 1, rays), rng.uniform(0, H - 1, rays)])) @ R_GC.T
        out = {}
        for name in (("full", "lazy") if k % 2 else ("lazy", "full")):
            look = full if name == "full" else lazy
            t0 = time.process_time()
            look.prepare(R_GC, p_GC)
            out[name] = look.lookup_rays(p_GC, U)
            (t_full if name == "full" else t_lazy).append((time.process_time() - t0) * 1e3)
        same &= bool(np.array_equal(out["full"], out["lazy"], equal_nan=True))
    return t_full, t_lazy, same


def _compare(title, rows):
    """rows: (stage, baseline values, current values) -> table with the median ratio now / baseline."""
    print(f"\n{title}\n| {'stage':<22} | {'base med':>8} | {'base p95':>8} | {'now med':>8} | {'now p95':>8} "
          f"| {'ratio med':>9} |")
    print(f"|{'-' * 24}|{'-' * 10}|{'-' * 10}|{'-' * 10}|{'-' * 10}|{'-' * 11}|")
    for name, b, n in rows:
        b, n = np.asarray(b, np.float64), np.asarray(n, np.float64)
        if b.size and n.size:
            print(f"| {name:<22} | {np.median(b):>8.2f} | {np.percentile(b, 95):>8.2f} | {np.median(n):>8.2f} "
                  f"| {np.percentile(n, 95):>8.2f} | {np.median(n) / max(np.median(b), 1e-9):>9.2f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motion", choices=("rotate", "none"), default="rotate")
    ap.add_argument("--detector", choices=("gftt", "fast"), default="gftt")
    ap.add_argument("--features", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=2, help="timed passes over the 95 frames")
    ap.add_argument("--threads", type=int, default=-1, help="cv2.setNumThreads (-1 = OpenCV default)")
    ap.add_argument("--baseline-rev", default="", help="git revision to compare with (e.g. HEAD)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="CameraConfig override for the working tree's tracker (YAML value), repeatable")
    args = ap.parse_args()
    if not (EUROC / "mav0" / "cam0" / "data.csv").is_file():
        print(f"EuRoC micro recording not found at {EUROC}", file=sys.stderr)
        return 1
    if args.threads >= 0:
        cv2.setNumThreads(args.threads)
    import dataclasses

    import yaml

    cfg = CameraConfig(max_features=args.features, detector=args.detector)
    extra = {k: yaml.safe_load(v) for k, _, v in (o.partition("=") for o in args.overrides)}
    cam, imgs = load_frames(args.motion)
    variants = {"now": (FeatureTracker, cam, dataclasses.replace(cfg, **extra))}
    managers = {"now": LandmarkManager}
    if args.baseline_rev:
        tracker_cls, managers["base"], cam_cls = load_baseline(args.baseline_rev)
        base_cam = cam_cls(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion_model,
                           cam.distortion)
        variants["base"] = (tracker_cls, base_cam, cfg)
    stages, counts, lengths = bench_tracker(cam, imgs, cfg, args.repeat, variants)
    print(f"front end: {len(imgs)} EuRoC cam0 frames at {W}x{H}, motion={args.motion}, detector={args.detector}, "
          f"max_features={args.features}, OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), "
          f"overrides {extra or '-'}, load average {os.getloadavg()[0]:.1f}")
    for v, c in counts.items():
        print(f"[{v}] features/frame {c[:, 0].mean():.0f}, tracked {c[:, 1].mean():.0f}, new {c[:, 2].mean():.1f}, "
              f"frames detecting {100 * (c[:, 2] > 0).mean():.0f} %, keyframes {100 * c[:, 3].mean():.0f} %")
    q = np.percentile(lengths, [10, 25, 50, 75, 90])
    print(f"track lengths (frames, {len(lengths)} tracks): p10 {q[0]:.0f}, p25 {q[1]:.0f}, median {q[2]:.0f}, "
          f"p75 {q[3]:.0f}, p90 {q[4]:.0f}, max {lengths.max()}")
    lm = {v: bench_landmarks(cfg, manager=m) for v, m in managers.items()}
    t_full, t_lazy, same = bench_depth()
    _compare(f"LiDAR depth prior per keyframe (prepare + 22-ray lookup, ~50k points, process CPU; "
             f"base = full z-buffer, now = lazy; identical depths: {same})", [("depth", t_full, t_lazy)])
    lm_rows = [("visible", 0), ("add_frame keyframe", 1), ("add_frame other frame", 2)]
    if "base" in variants:
        _compare("tracker stages per image (ms; base = " + args.baseline_rev + ")",
                 [(k, stages["base"][k], stages["now"][k]) for k in stages["now"]])
        _compare("landmarks (synthetic, 150 tracks, window 10)",
                 [(name, lm["base"][j], lm["now"][j]) for name, j in lm_rows])
        return 0
    _table("tracker stages per image", [(k, v) for k, v in stages["now"].items()])
    _table(f"landmarks (synthetic, 150 tracks, window 10; {len(lm['now'][3])} stored at the end)",
           [(name, lm["now"][j]) for name, j in lm_rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
