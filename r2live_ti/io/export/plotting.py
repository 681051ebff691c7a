"""A tiny plotting helper drawn with OpenCV (matplotlib is not a dependency).

`Axes` is one panel: line and scatter series in data units, automatic limits with "nice" ticks
(1, 2, 2.5, 5 x 10^k), grid, tick labels, axis labels, a title and a legend; `equal_aspect=True`
keeps one metre the same length on both axes (top views). `box_plot` draws horizontal
percentile boxes per category (timings). `stack` joins panels vertically and `png_base64` encodes
an image for embedding in HTML. Colours are RGB tuples in the API; images are returned in OpenCV's
BGR order, ready for `cv2.imencode`.
"""
from __future__ import annotations

import base64
import math
from dataclasses import dataclass

import cv2
import numpy as np

RGB = tuple[int, int, int]
PALETTE: tuple[RGB, ...] = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189),
                            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT = (30, 30, 30)
_GRID = (225, 225, 225)
_AXIS = (90, 90, 90)


def _bgr(c: RGB) -> tuple[int, int, int]:
    return int(c[2]), int(c[1]), int(c[0])


def nice_ticks(lo: float, hi: float, max_ticks: int = 7) -> np.ndarray:
    """Tick positions covering [lo, hi] with a step of 1, 2, 2.5 or 5 times a power of ten."""
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if np.isfinite(lo) else np.zeros(0)
    raw = (hi - lo) / max(max_ticks - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw - 1e-12 * mag)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-9, step)
    return np.round(ticks / step) * step


def format_tick(v: float, step: float) -> str:
    """Label for tick `v` with as many decimals as the tick step needs."""
    if step <= 0 or not np.isfinite(step):
        return f"{v:g}"
    if abs(v) >= 1e5 or (step < 1e-4):
        return f"{v:.3g}"
    dec = max(0, -math.floor(math.log10(step) + 1e-9))
    if abs(step * 10 ** dec - round(step * 10 ** dec)) > 1e-6:  # e.g. 2.5 steps
        dec += 1
    s = f"{v:.{dec}f}"
    return "0" if s in ("-0", "-0.0", "-0.00") else s


def text_size(text: str, scale: float = 0.45) -> tuple[int, int]:
    (w, h), base = cv2.getTextSize(text, FONT, scale, 1)
    return w, h + base


def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45, colour: RGB = _TEXT,
             anchor: str = "left") -> None:
    """Draw text with its baseline at org; anchor left | centre | right."""
    w, _ = text_size(text, scale)
    x = org[0] - (w // 2 if anchor == "centre" else w if anchor == "right" else 0)
    cv2.putText(img, text, (int(x), int(org[1])), FONT, scale, _bgr(colour), 1, cv2.LINE_AA)


@dataclass
class _Series:
    kind: str  # "line" | "scatter" | "hline"
    x: np.ndarray
    y: np.ndarray
    colour: RGB | np.ndarray
    size: int
    label: str | None
    dashed: bool = False


class Axes:
    """One plot panel of `width` x `height` pixels (margins included)."""

    def __init__(self, width: int = 900, height: int = 420, title: str = "", xlabel: str = "", ylabel: str = "",
                 equal_aspect: bool = False, margins: tuple[int, int, int, int] = (72, 22, 34, 46)):
        self.width, self.height = int(width), int(height)
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.equal_aspect = equal_aspect
        self.left, self.right, self.top, self.bottom = margins
        self.series: list[_Series] = []
        self.xlim: tuple[float, float] | None = None
        self.ylim: tuple[float, float] | None = None
        self.limit_series: list[int] | None = None  # series indices that define the automatic limits

    def _next_colour(self) -> RGB:
        return PALETTE[sum(s.kind != "scatter" or s.label is not None for s in self.series) % len(PALETTE)]

    def line(self, x, y, colour: RGB | None = None, thickness: int = 2, label: str | None = None,
             dashed: bool = False) -> "Axes":
        """Polyline through (x, y); NaN values break the line."""
        self.series.append(_Series("line", np.asarray(x, float).ravel(), np.asarray(y, float).ravel(),
                                   colour or self._next_colour(), int(thickness), label, dashed))
        return self

    def scatter(self, x, y, colour: RGB | np.ndarray | None = None, radius: int = 1, label: str | None = None) -> "Axes":
        """Points; colour is one RGB tuple or a uint8 (N,3) RGB array (per point)."""
        c = colour if colour is not None else self._next_colour()
        self.series.append(_Series("scatter", np.asarray(x, float).ravel(), np.asarray(y, float).ravel(),
                                   c, int(radius), label))
        return self

    def hline(self, y: float, colour: RGB = (120, 120, 120), label: str | None = None) -> "Axes":
        self.series.append(_Series("hline", np.zeros(0), np.array([float(y)]), colour, 1, label, True))
        return self

    # ------------------------------------------------------------------------------------------

    def _limits(self) -> tuple[float, float, float, float]:
        idx = self.limit_series if self.limit_series is not None else range(len(self.series))
        xs = [self.series[i].x for i in idx if self.series[i].kind != "hline"]
        ys = [self.series[i].y for i in idx]
        x = np.concatenate(xs) if xs else np.zeros(0)
        y = np.concatenate(ys) if ys else np.zeros(0)
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        x0, x1 = (float(x.min()), float(x.max())) if x.size else (0.0, 1.0)
        y0, y1 = (float(y.min()), float(y.max())) if y.size else (0.0, 1.0)
        x0, x1 = self.xlim or _pad(x0, x1)
        y0, y1 = self.ylim or _pad(y0, y1)
        if self.equal_aspect:
            pw, ph = self._plot_size()
            scale = max((x1 - x0) / pw, (y1 - y0) / ph)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            x0, x1 = cx - scale * pw / 2, cx + scale * pw / 2
            y0, y1 = cy - scale * ph / 2, cy + scale * ph / 2
        return x0, x1, y0, y1

    def _plot_size(self) -> tuple[int, int]:
        return self.width - self.left - self.right, self.height - self.top - self.bottom

    def to_pixels(self, x, y, lims) -> tuple[np.ndarray, np.ndarray]:
        """Data -> pixel coordinates inside the plot area (float)."""
        x0, x1, y0, y1 = lims
        pw, ph = self._plot_size()
        px = (np.asarray(x, float) - x0) / (x1 - x0) * (pw - 1)
        py = (1.0 - (np.asarray(y, float) - y0) / (y1 - y0)) * (ph - 1)
        return px, py

    def render(self) -> np.ndarray:
        """The panel as a BGR uint8 image."""
        img = np.full((self.height, self.width, 3), 255, np.uint8)
        lims = self._limits()
        pw, ph = self._plot_size()
        area = np.full((ph, pw, 3), 255, np.uint8)
        self._draw_grid(img, area, lims)
        for s in self.series:
            self._draw_series(area, s, lims)
        img[self.top:self.top + ph, self.left:self.left + pw] = area
        cv2.rectangle(img, (self.left - 1, self.top - 1), (self.left + pw, self.top + ph), _bgr(_AXIS), 1)
        self._draw_labels(img)
        self._draw_legend(img)
        return img

    def _draw_grid(self, img, area, lims, y_ticks: bool = True) -> None:
        x0, x1, y0, y1 = lims
        pw, ph = self._plot_size()
        xt, yt = nice_ticks(x0, x1, max(3, pw // 110)), nice_ticks(y0, y1, max(3, ph // 55))
        xstep = xt[1] - xt[0] if len(xt) > 1 else 1.0
        ystep = yt[1] - yt[0] if len(yt) > 1 else 1.0
        px, _ = self.to_pixels(xt, np.zeros_like(xt), lims)
        _, py = self.to_pixels(np.zeros_like(yt), yt, lims)
        for v, p in zip(xt, px):
            cv2.line(area, (int(round(p)), 0), (int(round(p)), ph - 1), _bgr(_GRID), 1)
            put_text(img, format_tick(v, xstep), (self.left + int(round(p)), self.top + ph + 16), 0.4, anchor="centre")
        for v, p in zip(yt if y_ticks else [], py):
            cv2.line(area, (0, int(round(p))), (pw - 1, int(round(p))), _bgr(_GRID), 1)
            put_text(img, format_tick(v, ystep), (self.left - 6, self.top + int(round(p)) + 4), 0.4, anchor="right")

    def _draw_series(self, area, s: _Series, lims) -> None:
        if s.kind == "hline":
            _, py = self.to_pixels([0.0], s.y, lims)
            y = int(round(py[0]))
            for x in range(0, area.shape[1], 12):
                cv2.line(area, (x, y), (min(x + 6, area.shape[1] - 1), y), _bgr(s.colour), 1, cv2.LINE_AA)
            return
        px, py = self.to_pixels(s.x, s.y, lims)
        if s.kind == "scatter":
            _scatter(area, px, py, s.colour, s.size)
            return
        ok = np.isfinite(px) & np.isfinite(py)
        breaks = np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1
        for seg in np.split(np.arange(px.size), breaks):
            seg = seg[ok[seg]]
            if seg.size == 0:
                continue
            pts = np.stack([px[seg], py[seg]], axis=1)
            pts = np.clip(pts, -1e4, 1e4)
            if s.dashed:
                _dashed(area, pts, s.colour, s.size)
            elif seg.size == 1:
                cv2.circle(area, tuple(int(round(v)) for v in pts[0]), max(1, s.size), _bgr(s.colour), -1, cv2.LINE_AA)
            else:
                cv2.polylines(area, [np.rint(pts * 16).astype(np.int32)], False, _bgr(s.colour), s.size, cv2.LINE_AA, shift=4)

    def _draw_labels(self, img) -> None:
        pw, ph = self._plot_size()
        if self.title:
            put_text(img, self.title, (self.left + pw // 2, 22), 0.55, anchor="centre")
        if self.xlabel:
            put_text(img, self.xlabel, (self.left + pw // 2, self.height - 10), 0.45, anchor="centre")
        if self.ylabel:
            w, h = text_size(self.ylabel, 0.45)
            tmp = np.full((h + 6, w + 6, 3), 255, np.uint8)
            put_text(tmp, self.ylabel, (3, h), 0.45)
            rot = cv2.rotate(tmp, cv2.ROTATE_90_COUNTERCLOCKWISE)
            y0 = max(0, self.top + ph // 2 - rot.shape[0] // 2)
            y1 = min(img.shape[0], y0 + rot.shape[0])
            img[y0:y1, 2:2 + rot.shape[1]] = rot[:y1 - y0]

    def _draw_legend(self, img) -> None:
        items = [s for s in self.series if s.label]
        if not items:
            return
        w = max(text_size(s.label, 0.42)[0] for s in items) + 40
        h = 20 * len(items) + 8
        x0 = self.width - self.right - w - 8
        y0 = self.top + 8
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), (255, 255, 255), -1)
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), _bgr(_AXIS), 1)
        for i, s in enumerate(items):
            yy = y0 + 16 + 20 * i
            c = s.colour if isinstance(s.colour, tuple) else (128, 128, 128)
            if s.kind == "scatter":
                cv2.circle(img, (x0 + 16, yy - 4), 4, _bgr(c), -1, cv2.LINE_AA)
            else:
                cv2.line(img, (x0 + 6, yy - 4), (x0 + 26, yy - 4), _bgr(c), 2, cv2.LINE_AA)
            put_text(img, s.label, (x0 + 32, yy), 0.42)


def _pad(lo: float, hi: float, frac: float = 0.04) -> tuple[float, float]:
    if hi - lo < 1e-12:
        d = max(abs(lo) * 0.05, 0.5)
        return lo - d, hi + d
    d = (hi - lo) * frac
    return lo - d, hi + d


def _scatter(area: np.ndarray, px, py, colour, radius: int) -> None:
    """Vectorised point splats (no per-point Python loop), clipped to the area."""
    h, w = area.shape[:2]
    ix, iy = np.rint(px).astype(np.int64), np.rint(py).astype(np.int64)
    cols = np.asarray(colour, np.uint8)
    per_point = cols.ndim == 2
    bgr = cols[..., ::-1]
    r = max(0, int(radius) - 1)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dx * dx + dy * dy > r * r + r:
                continue
            x, y = ix + dx, iy + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            area[y[ok], x[ok]] = bgr[ok] if per_point else bgr


def _dashed(area, pts: np.ndarray, colour: RGB, thickness: int, dash: float = 8.0) -> None:
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.concatenate([[0.0], np.cumsum(length)])
    if s[-1] <= 0:
        return
    marks = np.arange(0.0, s[-1], dash)
    xs, ys = np.interp(marks, s, pts[:, 0]), np.interp(marks, s, pts[:, 1])
    for i in range(0, len(marks) - 1, 2):
        cv2.line(area, (int(round(xs[i])), int(round(ys[i]))), (int(round(xs[i + 1])), int(round(ys[i + 1]))),
                 _bgr(colour), thickness, cv2.LINE_AA)


def box_plot(labels: list[str], samples: list[np.ndarray], width: int = 900, title: str = "",
             xlabel: str = "", row_px: int = 30) -> np.ndarray:
    """Horizontal box per category: whiskers p5-p95, box p25-p75, median bar, max as a dot."""
    name_w = max([text_size(str(s), 0.42)[0] for s in labels] + [40]) + 16
    ax = Axes(width, 34 + 46 + row_px * max(len(labels), 1), title, xlabel, "", margins=(name_w, 22, 34, 46))
    stats = []
    for v in samples:
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        stats.append(np.percentile(v, [5, 25, 50, 75, 95]).tolist() + [float(v.max())] if v.size else None)
    vals = [x for st in stats if st for x in (st[0], st[5])]
    x0, x1 = (min(vals), max(vals)) if vals else (0.0, 1.0)
    ax.xlim = _pad(min(0.0, x0), x1)
    ax.ylim = (0.0, float(max(len(labels), 1)))
    img = np.full((ax.height, ax.width, 3), 255, np.uint8)
    lims = ax._limits()
    pw, ph = ax._plot_size()
    area = np.full((ph, pw, 3), 255, np.uint8)
    ax._draw_grid(img, area, lims, y_ticks=False)
    for i, (lab, st) in enumerate(zip(labels, stats)):
        yc = ax.top + int((i + 0.5) * ph / max(len(labels), 1))
        put_text(img, str(lab), (ax.left - 8, yc + 4), 0.42, anchor="right")
        if st is None:
            continue
        px, _ = ax.to_pixels(np.array(st), np.zeros(6), lims)
        yy = yc - ax.top
        c = _bgr(PALETTE[i % len(PALETTE)])
        hh = max(4, row_px // 3)
        cv2.line(area, (int(px[0]), yy), (int(px[4]), yy), _bgr(_AXIS), 1, cv2.LINE_AA)
        cv2.rectangle(area, (int(px[1]), yy - hh), (max(int(px[3]), int(px[1]) + 1), yy + hh), c, -1)
        cv2.line(area, (int(px[2]), yy - hh - 2), (int(px[2]), yy + hh + 2), (20, 20, 20), 2)
        cv2.circle(area, (int(px[5]), yy), 3, _bgr(_AXIS), -1, cv2.LINE_AA)
    img[ax.top:ax.top + ph, ax.left:ax.left + pw] = area
    cv2.rectangle(img, (ax.left - 1, ax.top - 1), (ax.left + pw, ax.top + ph), _bgr(_AXIS), 1)
    ax._draw_labels(img)
    return img


def stack(images: list[np.ndarray], gap: int = 6) -> np.ndarray:
    """Join BGR images vertically (padded to the widest, white gaps)."""
    if not images:
        return np.full((10, 10, 3), 255, np.uint8)
    w = max(i.shape[1] for i in images)
    rows = []
    for k, im in enumerate(images):
        if im.shape[1] < w:
            im = np.concatenate([im, np.full((im.shape[0], w - im.shape[1], 3), 255, np.uint8)], axis=1)
        rows.append(im)
        if k + 1 < len(images):
            rows.append(np.full((gap, w, 3), 255, np.uint8))
    return np.concatenate(rows, axis=0)


def png_base64(img: np.ndarray) -> str:
    """PNG-encode a BGR image and return the base64 text for a data: URI."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return base64.b64encode(buf.tobytes()).decode("ascii")
