"""Trajectory metrics: association by time, ATE, RPE (KITTI segments and fixed time deltas), NEES.

Error conventions
- ATE: per matched pose, |p_gt - p_est| (m) after alignment, and the rotation angle of
  R_gt^T R_est (deg).
- RPE: for a pose pair (i, j), E = (T_est,i^-1 T_est,j)^-1 (T_gt,i^-1 T_gt,j); translational error
  |t(E)|, rotational error angle(R(E)).
- NEES: e = [dr, dp] with dr = Log(R_est^T R_gt) and dp = p_gt - p_est (the estimator's right
  perturbation, true = est [+] e); per-pose e^T P^-1 e with P the estimate's [dr, dp] covariance.
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from ..geometry.so3 import log_so3, rotation_angle
from .trajectory import Trajectory

log = logging.getLogger(__name__)

__all__ = ["associate", "associate_trajectories", "ate", "rpe_segments", "rpe_delta", "nees",
           "nees_band", "nees_monte_carlo", "error_stats", "KITTI_LENGTHS_M"]

KITTI_LENGTHS_M = (50.0, 100.0, 150.0, 200.0, 250.0, 300.0)


def associate(stamps_a, stamps_b, max_diff_s: float = 0.01, offset_b_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """For every stamp of `a`, the nearest stamp of `b` (+ offset) if within `max_diff_s`.

    Both must be sorted. A stamp of `a` halfway between two of `b` takes the earlier one (the same
    rule as evo's `matching_time_indices`).
    Returns index arrays (ia, ib) of equal length. Several `a` may match one `b`.
    """
    a = np.asarray(stamps_a, np.float64)
    b = np.asarray(stamps_b, np.float64) + offset_b_s
    if a.size == 0 or b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    hi = np.minimum(np.searchsorted(b, a, side="right"), b.size - 1)
    d_hi = b[hi] - a                                   # negative only past the last b (then hi is nearest)
    d_lo = np.where(hi > 0, a - b[np.maximum(hi - 1, 0)], np.inf)
    in_range = (a >= b[0] - max_diff_s) & (a <= b[-1] + max_diff_s)
    use_hi = in_range & (d_hi <= max_diff_s) & (d_hi < d_lo)
    use_lo = in_range & ~use_hi & (d_lo <= max_diff_s) & (d_lo <= d_hi)
    ok = use_hi | use_lo
    ia = np.nonzero(ok)[0]
    ib = np.where(use_hi, hi, hi - 1)[ok]
    return ia.astype(np.int64), ib.astype(np.int64)


def associate_trajectories(est: Trajectory, gt: Trajectory, max_diff_s: float = 0.01,
                           offset_s: float = 0.0) -> tuple[Trajectory, Trajectory]:
    """Matched copies (est', gt') of equal length, like evo's nearest-time association: the
    shorter trajectory's poses each look for their nearest partner. `offset_s` is added to the
    estimate's stamps. A trajectory with frame-index stamps (KITTI without a times file) and one
    of the same length are matched by index."""
    if est.meta.get("stamps") == "index" or gt.meta.get("stamps") == "index":
        if len(est) != len(gt):
            raise ValueError(f"poses without stamps can only be matched by index with equal lengths "
                             f"({len(est)} vs {len(gt)}); pass a times file")
        idx = np.arange(len(est))
        return est.subset(idx), gt.subset(idx)
    if len(est) <= len(gt):
        ie, ig = associate(est.stamps_s + offset_s, gt.stamps_s, max_diff_s)
    else:
        ig, ie = associate(gt.stamps_s, est.stamps_s + offset_s, max_diff_s)
    return est.subset(ie), gt.subset(ig)


def error_stats(err) -> dict:
    """rmse, mean, median, std, min, max of a 1-D error array (None entries when empty)."""
    e = np.asarray(err, np.float64).reshape(-1)
    if e.size == 0:
        return {k: None for k in ("rmse", "mean", "median", "std", "min", "max")} | {"n": 0}
    return {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(e.mean()), "median": float(np.median(e)),
            "std": float(e.std()), "min": float(e.min()), "max": float(e.max()), "n": int(e.size)}


def ate(est: Trajectory, gt: Trajectory) -> dict:
    """Absolute errors of matched, already aligned trajectories: translation (m) and rotation
    (deg) statistics plus the per-pose arrays `trans_err_m`, `rot_err_deg`."""
    if len(est) != len(gt):
        raise ValueError(f"ate needs matched trajectories, got {len(est)} and {len(gt)} poses")
    et = np.linalg.norm(gt.p - est.p, axis=1)
    er = np.degrees(rotation_angle(np.swapaxes(gt.rotations, 1, 2) @ est.rotations)) if len(est) else np.zeros(0)
    return {"trans": error_stats(et), "rot_deg": error_stats(er), "trans_err_m": et, "rot_err_deg": er}


def _relative_errors(est: Trajectory, gt: Trajectory, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(|t(E)|, angle(R(E)) rad) of E = (Te_i^-1 Te_j)^-1 (Tg_i^-1 Tg_j) for index pairs (i, j)."""
    Re, Rg = est.rotations, gt.rotations
    dRe = np.swapaxes(Re[i], 1, 2) @ Re[j]
    dte = (np.swapaxes(Re[i], 1, 2) @ (est.p[j] - est.p[i])[..., None])[..., 0]
    dRg = np.swapaxes(Rg[i], 1, 2) @ Rg[j]
    dtg = (np.swapaxes(Rg[i], 1, 2) @ (gt.p[j] - gt.p[i])[..., None])[..., 0]
    dRe_t = np.swapaxes(dRe, 1, 2)
    E_R = dRe_t @ dRg
    E_t = (dRe_t @ (dtg - dte)[..., None])[..., 0]
    return np.linalg.norm(E_t, axis=1), rotation_angle(E_R)


def rpe_segments(est: Trajectory, gt: Trajectory, lengths_m: Sequence[float] = KITTI_LENGTHS_M,
                 step: int = 1) -> dict:
    """KITTI-style relative error over path lengths (matched trajectories).

    For each start index i (every `step`-th) and length L, j is the first index whose ground-truth
    path distance exceeds dist[i] + L. Translational error in % of L, rotational in deg per 100 m.
    Returns {"lengths": {L: {"n", "trans_pct_mean", "trans_pct_median", "rot_deg_per_100m_mean",
    "rot_deg_per_100m_median"}}, "trans_pct_mean", "rot_deg_per_100m_mean", ... over all segments}.
    """
    dist = gt.path_lengths()
    starts = np.arange(0, len(gt), max(1, int(step)))
    per_len, all_t, all_r = {}, [], []
    for L in lengths_m:
        j = np.searchsorted(dist, dist[starts] + L, side="right") if len(gt) else np.zeros(0, int)
        ok = j < len(gt)
        i_ok, j_ok = starts[ok], j[ok]
        if i_ok.size:
            et, er = _relative_errors(est, gt, i_ok, j_ok)
            tp = 100.0 * et / L
            rd = np.degrees(er) * 100.0 / L
        else:
            tp = rd = np.zeros(0)
        all_t.append(tp)
        all_r.append(rd)
        per_len[float(L)] = _seg_stats(tp, rd)
    out = {"lengths": per_len}
    out.update(_seg_stats(np.concatenate(all_t) if all_t else np.zeros(0),
                          np.concatenate(all_r) if all_r else np.zeros(0)))
    return out


def _seg_stats(tp: np.ndarray, rd: np.ndarray) -> dict:
    if tp.size == 0:
        return {"n": 0, "trans_pct_mean": None, "trans_pct_median": None,
                "rot_deg_per_100m_mean": None, "rot_deg_per_100m_median": None}
    return {"n": int(tp.size), "trans_pct_mean": float(tp.mean()), "trans_pct_median": float(np.median(tp)),
            "rot_deg_per_100m_mean": float(rd.mean()), "rot_deg_per_100m_median": float(np.median(rd))}


def rpe_delta(est: Trajectory, gt: Trajectory, delta: float = 1.0, unit: str = "s",
              tol_s: float | None = None, step: int = 1) -> dict:
    """Relative error between poses `delta` apart (matched trajectories).

    unit "s": pairs (i, j) with j the first pose at or after t_i + delta, kept if within `tol_s`
    of it (default: half the median sampling interval). unit "frames": j = i + delta (evo's
    delta_unit=frames, all_pairs=False). unit "m": j the first pose whose path distance exceeds
    dist_i + delta. Pairs start at every `step`-th pose (evo's all_pairs=False with frames is
    step = delta). Returns translation (m) and rotation (deg) statistics.
    """
    n = len(gt)
    i = np.arange(0, n, max(1, int(step)))
    if unit == "frames":
        k = int(delta)
        if k < 1:
            raise ValueError("delta in frames must be >= 1")
        j = i + k
        ok = j < n
    elif unit == "s":
        t = gt.stamps_s
        j = np.searchsorted(t, t[i] + delta - 1e-9, side="left")
        tol = tol_s if tol_s is not None else (0.5 * float(np.median(np.diff(t))) if n > 1 else 0.0)
        jc = np.clip(j, 0, max(n - 1, 0))
        ok = (j < n) & (np.abs(t[jc] - (t[i] + delta)) <= tol + 1e-9) if n else np.zeros(0, bool)
    elif unit == "m":
        dist = gt.path_lengths()
        j = np.searchsorted(dist, dist[i] + delta, side="right")
        ok = j < n
    else:
        raise ValueError(f"unknown RPE unit {unit!r}; use 's', 'frames' or 'm'")
    i_ok, j_ok = i[ok], np.asarray(j)[ok]
    if i_ok.size:
        et, er = _relative_errors(est, gt, i_ok, j_ok)
    else:
        et = er = np.zeros(0)
    return {"delta": float(delta), "unit": unit, "trans_m": error_stats(et),
            "rot_deg": error_stats(np.degrees(er))}


def nees(est: Trajectory, gt: Trajectory) -> dict:
    """Per-pose NEES of orientation (3 dof), position (3 dof) and pose (6 dof), and their means.

    `est.cov` (N, 6, 6) over [dr, dp] is required; poses whose covariance block is singular
    are skipped and counted.
    """
    if est.cov is None:
        raise ValueError("NEES needs an estimate with per-pose covariances (Trajectory.cov)")
    if len(est) != len(gt):
        raise ValueError(f"nees needs matched trajectories, got {len(est)} and {len(gt)} poses")
    dr = log_so3(np.swapaxes(est.rotations, 1, 2) @ gt.rotations)
    dp = gt.p - est.p
    e = np.concatenate([dr, dp], axis=1)
    out = {}
    for name, sl in (("rot", slice(0, 3)), ("pos", slice(3, 6)), ("pose", slice(0, 6))):
        P = est.cov[:, sl, sl]
        ev = e[:, sl]
        vals = np.full(len(est), np.nan)
        good = np.all(np.isfinite(P), axis=(1, 2)) & (np.linalg.cond(P) < 1e14) if len(est) else np.zeros(0, bool)
        if np.any(good):
            sol = np.linalg.solve(P[good], ev[good][..., None])[..., 0]
            vals[good] = np.sum(ev[good] * sol, axis=1)
        out[name] = vals
        out[f"{name}_mean"] = float(np.nanmean(vals)) if np.any(good) else None
        out[f"{name}_skipped"] = int((~good).sum())
    return out


def nees_band(dof: int, n_runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided chi^2 acceptance band for the NEES averaged over `n_runs` Monte-Carlo runs:
    [chi2.ppf((1-prob)/2, n*dof)/n, chi2.ppf((1+prob)/2, n*dof)/n]."""
    from scipy.stats import chi2  # noqa: PLC0415

    n = max(1, int(n_runs))
    lo = chi2.ppf(0.5 * (1.0 - prob), n * dof) / n
    hi = chi2.ppf(0.5 * (1.0 + prob), n * dof) / n
    return float(lo), float(hi)


def nees_monte_carlo(per_run: Sequence[np.ndarray], dof: int, prob: float = 0.95) -> dict:
    """Average per-pose NEES arrays of N runs (same length, same stamps) and compare with the
    chi^2 band: {"anees": (T,), "mean", "band": (lo, hi), "fraction_inside"}."""
    arr = np.stack([np.asarray(r, np.float64) for r in per_run])
    anees = np.nanmean(arr, axis=0)
    lo, hi = nees_band(dof, arr.shape[0], prob)
    inside = (anees >= lo) & (anees <= hi)
    return {"anees": anees, "mean": float(np.nanmean(anees)), "band": (lo, hi),
            "fraction_inside": float(np.mean(inside[np.isfinite(anees)])) if np.any(np.isfinite(anees)) else None,
            "n_runs": int(arr.shape[0])}
