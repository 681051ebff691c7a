"""One call from two trajectories to a report dict: association, alignment, ATE, RPE, NEES.

    result = evaluate(est, gt, align="se3")
    result["ate_rmse_m"], result["rpe"]["segments"]["trans_pct_mean"], ...
    plot_errors(result, "errors.png")
    json.dump(to_json_dict(result), fh)

`result["series"]` holds NumPy arrays (per matched pose) for plotting; `to_json_dict` drops them.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from .align import ALIGN_METHODS, align_trajectory
from .metrics import KITTI_LENGTHS_M, associate_trajectories, ate, nees, rpe_delta, rpe_segments
from .trajectory import Trajectory, read_trajectory

log = logging.getLogger(__name__)

__all__ = ["evaluate", "evaluate_files", "plot_errors", "to_json_dict"]


def _align_and_match(est: Trajectory, gt: Trajectory, align: str, max_diff_s: float,
                     offset_s: float, n_align: int | None):
    """Steps 1-2: associate by time, then align the matched estimate onto the ground truth."""
    if align not in ALIGN_METHODS:
        raise ValueError(f"unknown alignment {align!r}; use one of {', '.join(ALIGN_METHODS)}")
    e, g = associate_trajectories(est, gt, max_diff_s=max_diff_s, offset_s=offset_s)
    if len(e) == 0:
        raise ValueError(f"no poses of the estimate ({len(est)}) and ground truth ({len(gt)}) are within "
                         f"{max_diff_s} s of each other; check both use the same clock (or pass offset_s)")
    R, t, s = align_trajectory(e.p, g.p, align, n_first=n_align)
    return e.transformed(R, t, s), g, (R, t, s)


def evaluate(est: Trajectory, gt: Trajectory, align: str = "se3", max_diff_s: float = 0.01,
             offset_s: float = 0.0, rpe_lengths_m: Sequence[float] = KITTI_LENGTHS_M,
             rpe_deltas_s: Sequence[float] = (1.0,), n_align: int | None = None) -> dict:
    """Evaluate an estimate against ground truth.

    align: "se3" | "sim3" | "posyaw" | "none"; max_diff_s: association tolerance (s);
    offset_s: added to the estimate's stamps; n_align: align on the first n matched poses only.
    Returns {"ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_std_m", "ate_max_m",
    "ate_rot_rmse_deg", "rpe": {"segments": {...}, "deltas": [...]}, "matched", "est_poses",
    "gt_poses", "align", "alignment": {"R", "t", "scale"}, "gt_length_m", "duration_s",
    ["nees"], "series": {...}}. "nees" (mean NEES of rot/pos/pose) appears when the estimate
    carries covariances; use align="none" for it when both share the world frame (simulation),
    since an alignment fitted on the same errors makes the NEES optimistic.
    """
    e, g, (R, t, s) = _align_and_match(est, gt, align, max_diff_s, offset_s, n_align)
    a = ate(e, g)                                                    # 3. absolute errors
    rpe = {"segments": rpe_segments(e, g, rpe_lengths_m),            # 4. relative errors
           "deltas": [rpe_delta(e, g, d, "s") for d in rpe_deltas_s]}
    length = float(g.path_lengths()[-1]) if len(g) else 0.0
    out = {
        "ate_rmse_m": a["trans"]["rmse"], "ate_mean_m": a["trans"]["mean"],
        "ate_median_m": a["trans"]["median"], "ate_std_m": a["trans"]["std"],
        "ate_max_m": a["trans"]["max"], "ate_rot_rmse_deg": a["rot_deg"]["rmse"],
        "ate_rot_mean_deg": a["rot_deg"]["mean"], "ate_rot_max_deg": a["rot_deg"]["max"],
        "rpe": rpe, "matched": int(len(e)), "est_poses": int(len(est)), "gt_poses": int(len(gt)),
        "align": align, "alignment": {"R": R.tolist(), "t": t.tolist(), "scale": float(s)},
        "max_diff_s": float(max_diff_s), "gt_length_m": length,
        "duration_s": float(g.stamps_s[-1] - g.stamps_s[0]),
    }
    if e.cov is not None:                                            # 5. consistency
        n = nees(e, g)
        out["nees"] = {k: n[f"{k}_mean"] for k in ("rot", "pos", "pose")}
        out["nees"].update({"skipped": n["pose_skipped"]})
    out["series"] = {"t_s": g.stamps_s - g.stamps_s[0], "ate_m": a["trans_err_m"], "rot_err_deg": a["rot_err_deg"],
                     "est_p": e.p, "gt_p": g.p, "gt_full_p": gt.p}
    if "nees" in out:
        out["series"].update({"nees_pos": n["pos"], "nees_rot": n["rot"]})
    return out


def evaluate_files(est_path, gt_path, est_fmt: str | None = None, gt_fmt: str | None = None,
                   est_times_path=None, gt_times_path=None, **kwargs) -> dict:
    """Read both trajectories (formats guessed unless given; KITTI times files optional) and
    `evaluate` them; kwargs go to `evaluate`."""
    est = read_trajectory(est_path, est_fmt, times_path=est_times_path)
    gt = read_trajectory(gt_path, gt_fmt, times_path=gt_times_path)
    out = evaluate(est, gt, **kwargs)
    out["est_path"], out["gt_path"] = str(est_path), str(gt_path)
    return out


def to_json_dict(result: dict, include_series: bool = False) -> dict:
    """A JSON-serialisable copy of a result (float keys become strings, arrays lists)."""
    def conv(v):
        if isinstance(v, dict):
            return {str(k): conv(x) for k, x in v.items() if include_series or k != "series"}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, float) and not np.isfinite(v):
            return None
        return v
    return conv(result)


def plot_errors(result: dict, path) -> Path:
    """PNG with the translation error over time and a top view (x-y) of ground truth and the
    aligned estimate. Uses matplotlib when importable, OpenCV drawing otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib  # noqa: PLC0415
        matplotlib.use("Agg")
        from matplotlib import pyplot as plt  # noqa: PLC0415
    except ImportError:
        from ._plot_cv import plot_errors_cv  # noqa: PLC0415
        return plot_errors_cv(result, path)
    ser = result["series"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    ax1.plot(ser["t_s"], ser["ate_m"], "b-", lw=1)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("translation error [m]")
    ax1.set_title(f"ATE ({result['align']}) rmse {result['ate_rmse_m']:.3f} m")
    ax2.plot(ser["gt_full_p"][:, 0], ser["gt_full_p"][:, 1], "g-", lw=1, label="ground truth")
    ax2.plot(ser["est_p"][:, 0], ser["est_p"][:, 1], "r-", lw=1, label="estimate (aligned)")
    ax2.set_aspect("equal", "datalim")
    ax2.set_xlabel("x [m]")
    ax2.set_ylabel("y [m]")
    ax2.legend()
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path
