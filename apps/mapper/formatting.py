"""Human-readable text for the CLI (tables). No logic beyond layout."""
from __future__ import annotations


def table(headers: list[str], rows: list[list], align: str | None = None) -> str:
    """A plain monospace table; `align` is one char per column ('l' or 'r'), default: text left, numbers right."""
    cells = [[_cell(v) for v in r] for r in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    if align is None:
        align = "".join("r" if rows and all(isinstance(r[i], (int, float)) for r in rows if r[i] is not None) else "l"
                        for i in range(len(headers)))

    def fmt(r):
        return "  ".join(c.rjust(w) if a == "r" else c.ljust(w) for c, w, a in zip(r, widths, align)).rstrip()

    lines = [fmt(headers), "  ".join("-" * w for w in widths)]
    lines += [fmt(r) for r in cells]
    return "\n".join(lines)


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.0f}"
    return str(v)


def format_inspect(info: dict) -> str:
    rows = []
    for t in info.get("topics", []):
        extra = ""
        if t.get("time_field") is not None or t.get("point_fields"):
            extra = f"fields={','.join(t.get('point_fields') or [])} time={t.get('time_field') or 'none'}"
        rows.append([t["topic"], t["type"], t["count"], round(float(t.get("rate_hz") or 0.0), 2),
                     t.get("role") or "-", round(float(t.get("span_s") or 0.0), 2), extra])
    out = [f"{info['path']} ({info.get('format', '?')})",
           table(["topic", "type", "count", "rate_hz", "role", "span_s", "details"], rows, "llrrlrl")]
    for w in info.get("warnings", []):
        out.append(f"warning: {w}")
    for e in info.get("errors", []):
        out.append(f"damage: {e}")
    if info.get("truncated"):
        out.append("damage: the file is truncated; everything before the cut was read")
    return "\n".join(out)


def format_convert(summary: dict, out_path) -> str:
    counts = summary.get("counts", {})
    rows = [[topic, n] for topic, n in sorted(counts.items())]
    lines = [f"wrote {out_path}", table(["topic", "messages"], rows)]
    dmg = summary.get("damage") or {}
    skipped = dmg.get("skipped") or {}
    ignored = {k: v for k, v in skipped.items() if k.startswith("unsupported")}
    damaged = {k: v for k, v in skipped.items() if k not in ignored}
    if damaged:
        lines.append(f"skipped {sum(damaged.values())} damaged messages: {damaged}")
    if ignored:
        lines.append(f"ignored {sum(ignored.values())} messages of unsupported types/encodings")
    return "\n".join(lines)


def format_simulate(summary: dict, out_path) -> str:
    keys = [k for k in summary if isinstance(summary[k], (int, float, str)) and not isinstance(summary[k], bool)]
    rows = [[k, summary[k]] for k in keys]
    return f"wrote {out_path}\n" + table(["what", "value"], rows, "lr")


def format_eval(result: dict) -> str:
    rows = [["ATE RMSE (m)", result.get("ate_rmse_m")], ["ATE mean (m)", result.get("ate_mean_m")],
            ["ATE median (m)", result.get("ate_median_m")], ["ATE max (m)", result.get("ate_max_m")],
            ["matched poses", result.get("matched")], ["alignment", result.get("align")]]
    rpe = result.get("rpe") or {}
    for name, seg in (rpe.get("segments") or {}).items():
        if isinstance(seg, dict):
            rows.append([f"RPE {name} m (%)", seg.get("trans_pct_mean")])
    return table(["metric", "value"], rows, "lr")


def format_run_summary(result) -> str:
    rep = result.report
    by_kind = rep.get("timing_by_kind") or {"all": rep.get("timing", {})}
    rows = [[kind, stage, s["count"], s["median_ms"], s["p95_ms"], s["max_ms"]]
            for kind, stages in by_kind.items() for stage, s in stages.items()]
    c = rep.get("counts", {})
    head = (f"processed {rep.get('processed_s', 0):.1f} s of recording in {rep.get('wall_s', 0):.1f} s "
            f"(real-time factor {rep.get('realtime_factor') or 0:.2f}); {c.get('frames', 0)} frames, "
            f"{c.get('lidar', 0)} scans, {c.get('camera', 0)} images, {c.get('imu', 0)} IMU samples")
    lines = [head + (" [interrupted]" if rep.get("interrupted") else ""),
             table(["frame", "stage", "count", "median_ms", "p95_ms", "max_ms"], rows, "llrrrr")]
    acc = rep.get("accuracy")
    if acc and "ate_rmse_m" in acc:
        lines.append(f"ATE RMSE {acc['ate_rmse_m']:.3f} m (SE3 aligned, {acc.get('matched')} poses)")
    for w in rep.get("warnings", [])[:10]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
