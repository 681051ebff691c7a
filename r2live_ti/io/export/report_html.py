"""`report.html`: a static, self-contained report of a results folder (pictures embedded as PNG).

Reads `report.json` (required), `trajectory.tum`, `timings.csv`, `health.csv`, a subsample of
`map.ply` (or of `dense_tiles/`), and an optional `gt_trajectory.tum`, and writes `report.html`
with: summary, accuracy (the numbers of report.json), per-stage timing table and percentile boxes,
the trajectory seen from above over the map, position error over time (when ground truth is
present), health over time, and the source's damage report. Pictures are drawn with OpenCV
(`plotting.py`); nothing is fetched from the network when the page is opened.

The error-over-time picture aligns the estimate to `gt_trajectory.tum` with a least-squares rigid
transform (rotation + translation, no scale) on positions interpolated at the estimate's stamps; it
is a picture of where the error arises; the authoritative ATE/RPE figures are those of report.json.
"""
from __future__ import annotations

import csv
import html
import json
import logging
import os
from pathlib import Path

import numpy as np

from ...errors import DatasetError
from . import plotting as plt
from .ply import read_ply_header

log = logging.getLogger(__name__)

MAX_MAP_POINTS = 150_000
_MAX_HEALTH_PANELS = 10
_WIDTH = 960


# ----------------------------------------------------------------------------------------------
# readers (tolerant: a malformed line is skipped)
# ----------------------------------------------------------------------------------------------

def read_tum_positions(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(stamps_s (N,), p (N,3)) from a TUM file, or None when absent/empty; bad lines skipped."""
    if not path.is_file():
        return None
    rows = []
    with open(path, errors="replace") as f:
        for line in f:
            tok = line.split()
            if not tok or tok[0].startswith("#") or len(tok) < 8:
                continue
            try:
                rows.append([float(t) for t in tok[:4]])
            except ValueError:
                continue
    a = np.array(rows, float).reshape(-1, 4)
    a = a[np.all(np.isfinite(a), axis=1)]
    return (a[:, 0], a[:, 1:4]) if len(a) else None


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV (empty or non-numeric cells -> NaN); {} when absent."""
    if not path.is_file():
        return {}
    with open(path, newline="", errors="replace") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        names = reader.fieldnames or []
    out = {}
    for n in names:
        vals = np.full(len(rows), np.nan)
        for i, r in enumerate(rows):
            try:
                vals[i] = float(r.get(n) or "nan")
            except ValueError:
                pass
        if np.isfinite(vals).any():
            out[n] = vals
    return out


def map_sample(results_dir: Path, max_points: int = MAX_MAP_POINTS) -> tuple[np.ndarray, np.ndarray] | None:
    """A strided subsample (xyz f32, rgb uint8) of map.ply (memory-mapped), or of dense_tiles/."""
    ply = results_dir / "map.ply"
    if ply.is_file():
        try:
            h = read_ply_header(ply)
            if h.fmt == "ascii" or h.count == 0:
                return None
            mm = np.memmap(ply, dtype=h.dtype, mode="r", offset=h.data_offset, shape=(h.count,))
            rec = np.array(mm[::max(1, h.count // max_points)])
            del mm
        except (DatasetError, ValueError, OSError) as exc:
            log.warning("report: cannot read %s for the map picture (%s)", ply, exc)
            return None
        xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
        names = rec.dtype.names
        rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1).astype(np.uint8) \
            if {"red", "green", "blue"} <= set(names) else np.full((len(rec), 3), 128, np.uint8)
        return xyz, rgb
    if (results_dir / "dense_tiles" / "meta.json").is_file():
        from ...map.dense_map import DenseMap  # noqa: PLC0415

        dm = DenseMap.open(results_dir / "dense_tiles")
        chunks = [(c.xyz[::8], c.rgb[::8]) for c in dm.iter_points()]
        if chunks:
            xyz, rgb = np.concatenate([c[0] for c in chunks]), np.concatenate([c[1] for c in chunks])
            s = max(1, len(xyz) // max_points)
            return xyz[::s], rgb[::s]
    return None


# ----------------------------------------------------------------------------------------------
# ground-truth comparison for the picture
# ----------------------------------------------------------------------------------------------

def interpolate_positions(t_gt: np.ndarray, p_gt: np.ndarray, t: np.ndarray, max_gap_s: float = 0.2) -> np.ndarray:
    """Ground-truth positions linearly interpolated at stamps t; NaN outside the span or across gaps."""
    out = np.full((len(t), 3), np.nan)
    order = np.argsort(t_gt, kind="stable")
    tg, pg = t_gt[order], p_gt[order]
    if len(tg) < 2:
        return out
    j = np.clip(np.searchsorted(tg, t), 1, len(tg) - 1)
    ok = (t >= tg[0]) & (t <= tg[-1]) & (tg[j] - tg[j - 1] <= max_gap_s)
    for k in range(3):
        out[ok, k] = np.interp(t[ok], tg, pg[:, k])
    return out


def rigid_align(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum |R src_i + t - dst_i|^2 (Kabsch/Umeyama without scale)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    return R, md - R @ ms


# ----------------------------------------------------------------------------------------------
# pictures
# ----------------------------------------------------------------------------------------------

def _lighten(rgb: np.ndarray, amount: float = 0.45) -> np.ndarray:
    return (rgb.astype(np.float32) * (1 - amount) + 255 * amount).astype(np.uint8)


def trajectory_picture(p_est: np.ndarray | None, gt_in_est: np.ndarray | None, mapped) -> np.ndarray:
    ax = plt.Axes(_WIDTH, 640, "Trajectory and map, seen from above", "x [m]", "y [m]", equal_aspect=True)
    if mapped is not None:
        xyz, rgb = mapped
        lo, hi = np.percentile(xyz[:, :2], [0.5, 99.5], axis=0) if len(xyz) > 100 else (xyz[:, :2].min(0), xyz[:, :2].max(0))
        keep = np.all((xyz[:, :2] >= lo) & (xyz[:, :2] <= hi), axis=1)
        order = np.argsort(xyz[keep, 2], kind="stable")  # higher points drawn last
        ax.scatter(xyz[keep, 0][order], xyz[keep, 1][order], _lighten(rgb[keep][order]), radius=1, label="map (subsampled)")
    if gt_in_est is not None:
        ax.line(gt_in_est[:, 0], gt_in_est[:, 1], (44, 160, 44), 2, "ground truth (aligned)", dashed=True)
    if p_est is not None and len(p_est):
        ax.line(p_est[:, 0], p_est[:, 1], (214, 39, 40), 2, "estimate")
        ax.scatter(p_est[:1, 0], p_est[:1, 1], (20, 20, 20), radius=5, label="start")
    return ax.render()


def error_picture(t_s: np.ndarray, err: np.ndarray, rmse: float) -> np.ndarray:
    ax = plt.Axes(_WIDTH, 380, f"Position error after rigid alignment (RMSE {rmse:.3f} m)", "time [s]", "error [m]")
    ax.line(t_s, np.linalg.norm(err, axis=1), (214, 39, 40), 2, "|error|")
    for k, (name, c) in enumerate((("x", (31, 119, 180)), ("y", (44, 160, 44)), ("z", (148, 103, 189)))):
        ax.line(t_s, np.abs(err[:, k]), c, 1, f"|{name}|")
    ax.hline(rmse, (90, 90, 90), "RMSE")
    return ax.render()


def timing_picture(timings: dict[str, np.ndarray]) -> np.ndarray | None:
    stages = [k for k in timings if k != "stamp_s"]
    if not stages:
        return None
    return plt.box_plot(stages, [timings[k] for k in stages], _WIDTH,
                        "Per-frame time by stage (box 25-75 %, whiskers 5-95 %, bar median, dot max)", "milliseconds")


# LiDAR-frame readouts first (inliers, information, NIS per dof), then the camera's (tracked/used features)
_HEALTH_FIRST = ("n_inliers", "info_min_eig", "nis_per_dof", "degenerate", "iterations", "n_used", "n_tracked",
                 "n_landmarks")


def health_picture(health: dict[str, np.ndarray]) -> np.ndarray | None:
    t = health.get("stamp_s")
    present = [k for k in health if k not in ("stamp_s", "kind")]
    cols = ([k for k in _HEALTH_FIRST if k in present] + [k for k in present if k not in _HEALTH_FIRST])
    cols = cols[:_MAX_HEALTH_PANELS]
    if t is None or not cols:
        return None
    panels = []
    for i, k in enumerate(cols):
        last = i == len(cols) - 1
        ax = plt.Axes(_WIDTH, 176 if last else 160, k, "time [s]" if last else "", "", margins=(72, 22, 30, 50 if last else 34))
        ax.line(t, health[k], plt.PALETTE[i % len(plt.PALETTE)], 2)
        panels.append(ax.render())
    return plt.stack(panels)


# ----------------------------------------------------------------------------------------------
# HTML
# ----------------------------------------------------------------------------------------------

def fmt_value(v) -> str:
    """Report number formatting: ints as is, floats with 4 significant digits (scientific when
    < 1e-3 or >= 1e5), booleans yes/no."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        if v == 0:
            return "0"
        return f"{v:.3e}" if abs(v) < 1e-3 or abs(v) >= 1e5 else f"{v:.4g}"
    if v is None:
        return "-"
    return str(v)


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    """(dotted key, value) rows of the scalars of a nested dict; None values, and sub-dicts that
    report zero samples ({"n": 0, ...}), are left out; short numeric lists are joined."""
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if v is None or (isinstance(v, dict) and v.get("n") == 0):
            continue
        if isinstance(v, dict):
            out += _flatten(v, key + ".")
        elif isinstance(v, (list, tuple)) and len(v) <= 6 and all(isinstance(x, (int, float)) for x in v):
            out.append((key, ", ".join(fmt_value(x) for x in v)))
        elif isinstance(v, (int, float, str, bool)):
            out.append((key, v))
    return out


def _kv_table(rows: list[tuple[str, object]]) -> str:
    body = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(v if isinstance(v, str) else fmt_value(v))}</td></tr>"
                   for k, v in rows)
    return f"<table class='kv'>{body}</table>"


def _timing_table(timing: dict) -> str:
    cols = ("median_ms", "p95_ms", "mean_ms", "max_ms", "count")
    head = "".join(f"<th>{c}</th>" for c in ("stage",) + cols)
    body = ""
    for stage, st in timing.items():
        if isinstance(st, dict):
            body += f"<tr><th>{html.escape(str(stage))}</th>" + "".join(
                f"<td>{html.escape(fmt_value(st.get(c)))}</td>" for c in cols) + "</tr>"
    return f"<table class='grid'><tr>{head}</tr>{body}</table>"


def _img(title: str, img: np.ndarray | None, note: str = "") -> str:
    if img is None:
        return ""
    cap = f"<p class='note'>{html.escape(note)}</p>" if note else ""
    return (f"<figure><img alt='{html.escape(title)}' src='data:image/png;base64,{plt.png_base64(img)}'/>"
            f"<figcaption>{html.escape(title)}</figcaption>{cap}</figure>")


_CSS = """body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1000px;margin:24px auto;
padding:0 12px;color:#222}h1{font-size:1.6em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:28px}
table{border-collapse:collapse;margin:8px 0}th,td{padding:3px 10px;text-align:left;font-size:.92em}
table.kv th{font-weight:600;color:#444}table.grid td,table.grid th{border:1px solid #ddd}table.grid td{text-align:right}
figure{margin:12px 0}img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#555}
.note{font-size:.85em;color:#666}.warn{color:#a40}pre{background:#f6f6f6;padding:8px;overflow:auto;font-size:.8em}"""


_SUMMARY_KEYS = ("dataset", "interrupted", "processed_s", "wall_s", "realtime_factor", "error_state")
_OWN_SECTIONS = ("counts", "timing", "source_damage", "warnings", "accuracy")


def _summary_rows(rep: dict) -> list[tuple[str, object]]:
    rows = [(k, rep[k]) for k in _SUMMARY_KEYS if k in rep]
    rows += [(k, v) for k, v in rep.items() if k not in _SUMMARY_KEYS and isinstance(v, (int, float, str, bool))]
    rows += [(f"counts.{k}", v) for k, v in (rep.get("counts") or {}).items()]
    return rows


def _other_sections(rep: dict) -> list[str]:
    """A table for every other nested object of report.json (e.g. "estimator", "map")."""
    out = []
    for k, v in rep.items():
        if isinstance(v, dict) and k not in _OWN_SECTIONS and v:
            rows = _flatten(v)
            if rows:
                out += [f"<h2>{html.escape(str(k).replace('_', ' ').capitalize())}</h2>", _kv_table(rows)]
    return out


def _damage_section(rep: dict) -> str:
    dmg = rep.get("source_damage") or {}
    parts = []
    rows = [(f"skipped.{k}", v) for k, v in (dmg.get("skipped") or {}).items()]
    rows += [(f"repaired.{k}", v) for k, v in (dmg.get("repaired") or {}).items()]
    if "truncated" in dmg:
        rows.append(("truncated", bool(dmg["truncated"])))
    if rows:
        parts.append(_kv_table(rows))
    msgs = list(dict.fromkeys(list(rep.get("warnings") or []) + list(dmg.get("warnings") or []) + list(dmg.get("errors") or [])))
    if msgs:
        parts.append("<ul>" + "".join(f"<li class='warn'>{html.escape(str(m))}</li>" for m in msgs) + "</ul>")
    return "".join(parts) or "<p>No damage reported.</p>"


def _gt_comparison(traj, gt) -> tuple[np.ndarray | None, tuple | None]:
    """(gt positions in the estimate's frame, or None; (t_s, error (M,3), rmse) or None)."""
    if traj is None or gt is None:
        return None, None
    t, p = traj
    g = interpolate_positions(gt[0], gt[1], t)
    ok = np.all(np.isfinite(g), axis=1)
    if ok.sum() < 3:
        log.warning("report: ground truth overlaps the estimate at %d stamps only; no error picture", int(ok.sum()))
        return None, None
    R, tr = rigid_align(p[ok], g[ok])  # est -> gt
    err = (p[ok] @ R.T + tr) - g[ok]
    rmse = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    gt_in_est = (gt[1] - tr) @ R  # R^T (g - t)
    return gt_in_est, (t[ok] - t[0], err, rmse)


def write_report_html(results_dir: str | Path, out_path: str | Path | None = None,
                      max_map_points: int = MAX_MAP_POINTS) -> Path:
    """Write `report.html` (or `out_path`) for a results folder; returns its path.

    Raises DatasetError when report.json is missing or not valid JSON; every other input is
    optional and its section is left out when absent.
    """
    rd = Path(results_dir)
    try:
        rep = json.loads((rd / "report.json").read_text())
    except OSError as exc:
        raise DatasetError(f"{rd}: cannot read report.json ({exc.strerror or exc}); is this a results folder?") from exc
    except ValueError as exc:
        raise DatasetError(f"{rd}/report.json is not valid JSON ({exc})") from exc
    if not isinstance(rep, dict):
        raise DatasetError(f"{rd}/report.json must hold a JSON object")
    # 1. inputs
    traj = read_tum_positions(rd / "trajectory.tum")
    gt = read_tum_positions(rd / "gt_trajectory.tum")
    timings, health = read_csv_columns(rd / "timings.csv"), read_csv_columns(rd / "health.csv")
    mapped = map_sample(rd, max_map_points)
    gt_in_est, err = _gt_comparison(traj, gt)
    # 2. pictures and sections
    sec = [f"<h1>r2live_ti run report</h1><p class='note'>{html.escape(str(rd.resolve()))}</p>",
           "<h2>Summary</h2>", _kv_table(_summary_rows(rep))]
    acc = rep.get("accuracy")
    if isinstance(acc, dict) and acc:
        sec += ["<h2>Accuracy</h2>", _kv_table(_flatten(acc))]
    sec.append("<h2>Trajectory</h2>")
    if traj is None and mapped is None:
        sec.append("<p>No trajectory.tum poses and no map in this folder.</p>")
    else:
        sec.append(_img("Trajectory from above over the map",
                        trajectory_picture(None if traj is None else traj[1], gt_in_est, mapped),
                        f"{0 if traj is None else len(traj[0])} poses; {0 if mapped is None else len(mapped[0])} map points shown"))
    if err is not None:
        sec.append(_img("Position error over time", error_picture(*err)))
    sec += ["<h2>Timing</h2>"]
    if isinstance(rep.get("timing"), dict) and rep["timing"]:
        sec.append(_timing_table(rep["timing"]))
    sec.append(_img("Per-stage timing", timing_picture(timings)))
    hp = health_picture(health)
    if hp is not None:
        sec += ["<h2>Health</h2>", _img("Health over time", hp)]
    sec += _other_sections(rep)
    sec += ["<h2>Input damage and warnings</h2>", _damage_section(rep),
            "<details><summary>report.json</summary><pre>" + html.escape(json.dumps(rep, indent=2)) + "</pre></details>"]
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>r2live_ti report</title>"
            f"<style>{_CSS}</style></head><body>" + "\n".join(s for s in sec if s) + "</body></html>\n")
    # 3. atomic write
    out = Path(out_path) if out_path is not None else rd / "report.html"
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return out
