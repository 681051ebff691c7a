"""OpenCV fallback for `plot_errors` when matplotlib is absent: two simple panels, drawn by hand."""
from __future__ import annotations

from pathlib import Path

import numpy as np

W, H, M = 640, 480, 60      # panel size and margin, pixels


def _ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    span = max(hi - lo, 1e-9)
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(np.ceil(lo / step) * step, hi + 0.5 * step, step)


def _panel(title: str, xlabel: str, ylabel: str, lines, equal: bool = False) -> np.ndarray:
    """A white panel with axes, ticks and the polylines [(xy (N, 2), bgr, label)]."""
    import cv2  # noqa: PLC0415

    img = np.full((H, W, 3), 255, np.uint8)
    allxy = np.concatenate([xy for xy, _, _ in lines if len(xy)]) if any(len(xy) for xy, _, _ in lines) else np.zeros((1, 2))
    lo, hi = allxy.min(0), allxy.max(0)
    span = np.maximum(hi - lo, 1e-9)
    lo, hi = lo - 0.05 * span, hi + 0.05 * span
    sx, sy = (W - 2 * M) / (hi[0] - lo[0]), (H - 2 * M) / (hi[1] - lo[1])
    if equal:
        sx = sy = min(sx, sy)

    def px(xy):
        return np.stack([M + (xy[:, 0] - lo[0]) * sx, H - M - (xy[:, 1] - lo[1]) * sy], 1).round().astype(np.int32)

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (M, M), (W - M, H - M), (0, 0, 0), 1)
    for tx in _ticks(lo[0], lo[0] + (W - 2 * M) / sx):
        x = int(round(M + (tx - lo[0]) * sx))
        cv2.line(img, (x, H - M), (x, H - M + 5), (0, 0, 0), 1)
        cv2.putText(img, f"{tx:g}", (x - 15, H - M + 20), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for ty in _ticks(lo[1], lo[1] + (H - 2 * M) / sy):
        y = int(round(H - M - (ty - lo[1]) * sy))
        cv2.line(img, (M - 5, y), (M, y), (0, 0, 0), 1)
        cv2.putText(img, f"{ty:g}", (2, y + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (xy, color, label) in enumerate(lines):
        if len(xy) > 1:
            cv2.polylines(img, [px(np.asarray(xy, float))], False, color, 1, cv2.LINE_AA)
        cv2.putText(img, label, (W - M - 200, M + 18 + 16 * k), font, 0.45, color, 1, cv2.LINE_AA)
    cv2.putText(img, title, (M, M - 20), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (W // 2 - 30, H - 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (M, M - 5), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_errors_cv(result: dict, path: Path) -> Path:
    import cv2  # noqa: PLC0415

    ser = result["series"]
    left = _panel(f"ATE ({result['align']}) rmse {result['ate_rmse_m']:.3f} m", "time [s]", "error [m]",
                  [(np.stack([ser["t_s"], ser["ate_m"]], 1), (200, 0, 0), "translation error")])
    right = _panel("top view", "x [m]", "y [m]",
                   [(ser["gt_full_p"][:, :2], (0, 160, 0), "ground truth"),
                    (ser["est_p"][:, :2], (0, 0, 220), "estimate (aligned)")], equal=True)
    img = np.concatenate([left, right], axis=1)
    tmp = path.with_name(f".{path.name}.tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"could not write {path}")
    tmp.replace(path)
    return path
