"""Visual front-end speed per image: tracker stages (median / p95, ms) and landmark upkeep.

    python3 benchmarks/bench_frontend.py                       # EuRoC cam0 at 640x512, camera turning
    python3 benchmarks/bench_frontend.py --motion none         # the recording as it is (nearly static)
    python3 benchmarks/bench_frontend.py --detector fast --features 200 --repeat 3

Images: the 95 EuRoC V1_01 cam0 frames (../shared/data/euroc_v1_01_micro), resized to 640x512
(the camera model is scaled to match). The first 4.7 s of V1_01 hardly move, so by default each
frame is warped by a synthetic rotation (yaw/pitch oscillating, up to ~1.5 deg per frame) so that
KLT has real motion and features leave and enter the view (detection runs every frame).
Stages: detect (spacing + grid detection), klt (forward + backward), ransac (essential matrix),
total (the whole `track` call). Landmarks: `LandmarkManager.add_frame` on a synthetic scene with
150 tracks and a 10-keyframe window (keyframe and non-keyframe frames separately).
"""
from __future__ import annotations

import argparse
import sys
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


def bench_tracker(cam, imgs, cfg, repeat):
    stages = {k: [] for k in ("detect", "klt", "ransac", "total")}
    counts, life = [], {}
    for rep in range(repeat + 1):                 # pass 0 warms up OpenCV
        tr = FeatureTracker(cam, cfg)
        for k, img in enumerate(imgs):
            f = tr.track(0.05 * k, img)
            if rep == 0:
                for i in f.ids:
                    life[int(i)] = life.get(int(i), 0) + 1
            if rep == 0 or k == 0:
                continue
            for s in stages:
                stages[s].append(f.timings_ms[s])
            counts.append((len(f), f.counts.get("tracked", 0), f.counts.get("new", 0), f.is_keyframe))
    c = np.array(counts, np.float64)
    return stages, c, np.array(list(life.values()))


def bench_landmarks(cfg, frames=200, n=150, seed=0):
    rng = np.random.default_rng(seed)
    cam = CameraModel(W, H, 430.0, 431.0, 319.5, 255.5, "radtan", (-0.12, 0.02, 1e-4, -2e-4))
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    mgr = LandmarkManager(cam, cfg, window_keyframes=10)
    live: dict[int, np.ndarray] = {}
    next_id, kf_ms, other_ms = 0, [], []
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
        mgr.add_frame(f, R, t)
        (kf_ms if f.is_keyframe else other_ms).append((time.perf_counter() - t0) * 1e3)
    return kf_ms[2:], other_ms[2:], mgr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motion", choices=("rotate", "none"), default="rotate")
    ap.add_argument("--detector", choices=("gftt", "fast"), default="gftt")
    ap.add_argument("--features", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=2, help="timed passes over the 95 frames")
    ap.add_argument("--threads", type=int, default=-1, help="cv2.setNumThreads (-1 = OpenCV default)")
    args = ap.parse_args()
    if not (EUROC / "mav0" / "cam0" / "data.csv").is_file():
        print(f"EuRoC micro recording not found at {EUROC}", file=sys.stderr)
        return 1
    if args.threads >= 0:
        cv2.setNumThreads(args.threads)
    cfg = CameraConfig(max_features=args.features, detector=args.detector)
    cam, imgs = load_frames(args.motion)
    stages, c, lengths = bench_tracker(cam, imgs, cfg, args.repeat)
    print(f"front end: {len(imgs)} EuRoC cam0 frames at {W}x{H}, motion={args.motion}, detector={args.detector}, "
          f"max_features={args.features}, OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads)")
    print(f"features/frame {c[:, 0].mean():.0f}, tracked {c[:, 1].mean():.0f}, new {c[:, 2].mean():.1f}, "
          f"keyframes {100 * c[:, 3].mean():.0f} %")
    q = np.percentile(lengths, [10, 25, 50, 75, 90])
    print(f"track lengths (frames, {len(lengths)} tracks): p10 {q[0]:.0f}, p25 {q[1]:.0f}, median {q[2]:.0f}, "
          f"p75 {q[3]:.0f}, p90 {q[4]:.0f}, max {lengths.max()}")
    _table("tracker stages per image", [(k, v) for k, v in stages.items()])
    kf, other, mgr = bench_landmarks(cfg)
    _table(f"landmarks (synthetic, 150 tracks, window 10; {len(mgr)} stored at the end)",
           [("add_frame keyframe", kf), ("add_frame other frame", other)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
