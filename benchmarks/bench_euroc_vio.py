"""Camera + IMU only on the real EuRoC excerpt (../shared/data/euroc_v1_01_micro, 4.7 s, 752x480).

    python benchmarks/bench_euroc_vio.py                    # IMU only, mono cam0, stereo cam0+cam1
    python benchmarks/bench_euroc_vio.py --modes stereo --json out.json

The filter starts from the ground-truth state (state_groundtruth_estimate0: pose, velocity, gyro
and accelerometer biases) through `Estimator.initialize`, at the first ground-truth sample; no
LiDAR, no static initialisation. Modes:
    imu     IMU propagation only (the drift the camera has to bound)
    mono    + cam0 reprojection updates (landmarks only from triangulation: the micro sequence moves
            ~2 mm in 4.7 s, so there is no parallax and no landmark is ever positioned)
    stereo  + cam1 depth for new cam0 landmarks (vio.StereoDepthLookup: KLT cam0 -> cam1,
            epipolar check, triangulation over the 11 cm baseline)
Prints the pose error against the ground truth at the end and over the run (RMSE, no alignment:
the run starts at the truth), the camera updates that used landmarks, and the per-image time.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
EUROC = REPO.parent / "shared" / "data" / "euroc_v1_01_micro"


def _gt_interp(gt_ns: np.ndarray, gt_p: np.ndarray, gt_R: np.ndarray, stamps_ns: np.ndarray):
    from r2live_ti.geometry import exp_so3, log_so3  # noqa: PLC0415

    k = np.clip(np.searchsorted(gt_ns, stamps_ns) - 1, 0, len(gt_ns) - 2)
    s = (stamps_ns - gt_ns[k]) / (gt_ns[k + 1] - gt_ns[k])
    p = (1 - s)[:, None] * gt_p[k] + s[:, None] * gt_p[k + 1]
    R = np.stack([gt_R[i] @ exp_so3(si * log_so3(gt_R[i].T @ gt_R[i + 1])) for i, si in zip(k, s)])
    return p, R


def run_mode(mode: str, root: Path = EUROC, config=None) -> dict:
    """One run over the excerpt: est poses at every camera image vs the interpolated truth."""
    from r2live_ti.config import Config  # noqa: PLC0415
    from r2live_ti.estimator import Estimator  # noqa: PLC0415
    from r2live_ti.estimator.state import NavState  # noqa: PLC0415
    from r2live_ti.estimator.vio import CameraUpdateHandler, StereoDepthLookup, VisualFrontEnd  # noqa: PLC0415
    from r2live_ti.estimator.vision.camera_model import CameraModel  # noqa: PLC0415
    from r2live_ti.geometry import log_so3, quat_xyzw_to_rot  # noqa: PLC0415
    from r2live_ti.io.sources.euroc_source import EurocSource  # noqa: PLC0415
    from r2live_ti.types import CameraFrame, ImuSample, PoseStamped  # noqa: PLC0415

    cfg = config or Config()
    src = EurocSource(root, cameras=["cam0", "cam1"])
    cal = src.calibration()
    est = Estimator(cfg, cal, None, camera=False)
    handler = stereo = None
    if mode in ("mono", "stereo"):
        if mode == "stereo":
            stereo = StereoDepthLookup(CameraModel.from_calibration(cal, camera="cam0"),
                                       CameraModel.from_calibration(cal, camera="cam1"),
                                       cal["cameras"]["cam0"]["T_IC"], cal["cameras"]["cam1"]["T_IC"],
                                       pixel_noise_px=cfg.camera.pixel_noise_px)
        handler = CameraUpdateHandler(VisualFrontEnd(cfg, cal, depth_lookup=stereo), cfg)
        if stereo is None:
            handler.depth = None            # no LiDAR: no map depth either
        est.set_camera_handler(handler, handler.max_delay_s)
    T_IC = np.asarray(cal["T_IC"])
    gt_ns, gt_p, gt_R = [], [], []
    img_ns, est_p, est_R, used, img_ms = [], [], [], [], []

    def on_event(ev):
        if getattr(ev, "kind", None) == "camera":
            img_ns.append(ev.stamp_ns)
            est_p.append(np.array(ev.p_GI))
            est_R.append(np.array(ev.R_GI))
            used.append(int(ev.health.get("n_used", 0) or 0))
            img_ms.append(float(ev.timings.get("total", np.nan)))
    est.subscribe(on_event)
    imu_probe: list = []        # (stamp_ns, p, R) after each IMU sample (imu mode has no image events)
    cam0 = next(t for t in src.topics() if t.topic == "cam0")
    end_ns = int(cam0.last_ns) + 20_000_000   # the camera span (IMU and ground truth run on for 140 s)
    for rec in src:
        if rec.stamp_ns > end_ns:
            break
        if isinstance(rec, PoseStamped):
            gt_ns.append(rec.stamp_ns)
            gt_p.append(np.asarray(rec.p_GI))
            gt_R.append(quat_xyzw_to_rot(rec.quat_GI_xyzw))
            if not est.initialized:              # 1. start at the first ground-truth sample
                nav = NavState(gt_R[-1], rec.p_GI, T_IC[:3, :3], T_IC[:3, 3], rec.v_GI, rec.gyro_bias,
                               rec.accel_bias)
                est.initialize(nav, stamp_ns=rec.stamp_ns)
            continue
        if not est.initialized:
            continue
        if isinstance(rec, CameraFrame) and rec.topic == "cam1":
            if stereo is not None:               # 2. the right image goes to the stereo lookup
                stereo.add_image(rec.image, handler.vio.image_time_s(rec, est.t0_ns), rec.encoding)
            continue
        if isinstance(rec, CameraFrame) and handler is None:
            continue
        est.feed(rec)
        if isinstance(rec, ImuSample) and est.state is not None:
            imu_probe.append((int(round(est.t0_ns + est.state.t_s * 1e9)), est.state.p_GI.copy(),
                              est.state.R_GI.copy()))
    est.finish()
    src.close()
    gt_ns, gt_p, gt_R = np.array(gt_ns), np.array(gt_p), np.array(gt_R)
    if img_ns:
        ns, P, R = np.array(img_ns), np.array(est_p), np.array(est_R)
    else:
        ns = np.array([x[0] for x in imu_probe])
        P, R = np.array([x[1] for x in imu_probe]), np.array([x[2] for x in imu_probe])
    ok = (ns >= gt_ns[0]) & (ns <= gt_ns[-1])
    ns, P, R = ns[ok], P[ok], R[ok]
    p_gt, R_gt = _gt_interp(gt_ns, gt_p, gt_R, ns)
    e_p = np.linalg.norm(P - p_gt, axis=1)
    e_r = np.degrees([np.linalg.norm(log_so3(a.T @ b)) for a, b in zip(R_gt, R)])
    dur = (ns[-1] - gt_ns[0]) * 1e-9
    return {"mode": mode, "duration_s": float(dur), "gt_path_m": float(np.sum(np.linalg.norm(np.diff(gt_p, axis=0), axis=1))),
            "final_pos_err_m": float(e_p[-1]), "final_rot_err_deg": float(e_r[-1]),
            "ate_rmse_m": float(np.sqrt(np.mean(e_p ** 2))), "rot_rmse_deg": float(np.sqrt(np.mean(e_r ** 2))),
            "max_pos_err_m": float(e_p.max()), "images": len(img_ns),
            "images_with_update": int(sum(u >= 8 for u in used)), "median_used": float(np.median(used)) if used else 0.0,
            "image_ms_median": float(np.nanmedian(img_ms)) if img_ms else None,
            "image_ms_p95": float(np.nanpercentile(img_ms, 95)) if img_ms else None,
            "err_curve": [(float((n - gt_ns[0]) * 1e-9), float(a), float(b)) for n, a, b in
                          zip(ns[:: max(1, len(ns) // 10)], e_p[:: max(1, len(ns) // 10)], e_r[:: max(1, len(ns) // 10)])]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=EUROC)
    ap.add_argument("--modes", nargs="*", default=["imu", "mono", "stereo"], choices=["imu", "mono", "stereo"])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--window", action="store_true", help="also run the sliding-window solve (default: the filter only)")
    args = ap.parse_args()
    from r2live_ti.config import Config, replace  # noqa: PLC0415
    cfg = replace(Config(), window={"enabled": bool(args.window)})
    if not (args.root / "mav0").is_dir():
        sys.exit(f"EuRoC excerpt not found at {args.root}")
    rows, dump = [], {}
    for m in args.modes:
        t0 = time.perf_counter()
        r = run_mode(m, args.root, cfg)
        r["wall_s"] = time.perf_counter() - t0
        dump[m] = r
        ms = "-" if r["image_ms_median"] is None else f"{r['image_ms_median']:.1f} / {r['image_ms_p95']:.1f}"
        rows.append(f"| {m} | {r['duration_s']:.2f} | {r['final_pos_err_m']:.4f} | {r['final_rot_err_deg']:.3f} | "
                    f"{r['ate_rmse_m']:.4f} | {r['max_pos_err_m']:.4f} | {r['rot_rmse_deg']:.3f} | "
                    f"{r['images_with_update']}/{r['images']} | {r['median_used']:.0f} | {ms} |")
        print(f"{m}: final {r['final_pos_err_m']:.4f} m ({r['wall_s']:.0f} s); curve {r['err_curve']}",
              file=sys.stderr, flush=True)
    print(f"\n## EuRoC V1_01 micro, camera + IMU from the ground-truth state (ground-truth path "
          f"{dump[args.modes[0]]['gt_path_m'] * 1e3:.1f} mm)\n")
    print("| mode | s | final pos err m | final rot err deg | pos RMSE m | max pos err m | rot RMSE deg | "
          "images updated | median features used | ms per image (median / p95) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if args.json:
        args.json.write_text(json.dumps(dump, indent=2))


if __name__ == "__main__":
    main()
