"""Estimator events -> a bounded, coalescing, thread-safe queue -> framed messages for the viewer.

The estimator thread only calls `EventQueue.put_event` (a lock, a few small copies, an append);
it never waits for the GUI. What the queue keeps while the GUI lags:

* poses (stamp, p_GI, R_GI): all of them, up to `max_poses` (the oldest are dropped and counted);
* map chunks (points in G): up to `max_map_points`; beyond that every pending chunk is decimated
  by 2 (deterministic stride) and the decimated points are counted — the map stays complete in
  extent, only sparser;
* health, progress and camera image: only the latest one (older ones are replaced, counted).

`take()` hands everything pending to the sender in one `Batch`; `encode_batch` turns it into
protocol messages (see protocol.py).
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .protocol import encode


@dataclass(frozen=True, eq=False)
class ImageProcessed:
    """A camera frame after the visual front end: what the viewer shows in its image panel.

    stamp_s:     seconds from the dataset's first stamp (as FrameProcessed.stamp_s).
    image:       uint8 (H, W) mono or (H, W, 3) colour, `encoding` "bgr8" (OpenCV order) or "rgb8".
    features_px: float (K, 2) tracked feature positions (u, v) in pixels; may be empty.
    feature_ids: optional int (K,) track ids (colours the markers consistently).
    """

    stamp_s: float
    image: np.ndarray
    features_px: np.ndarray
    feature_ids: np.ndarray | None = None
    encoding: str = "bgr8"


@dataclass
class Batch:
    """Everything pending at one `take()`."""

    pose_t: np.ndarray  # (n,) s
    pose_p: np.ndarray  # (n, 3) m
    pose_R: np.ndarray  # (n, 3, 3)
    map_chunks: list  # [(xyz f32 (m,3), rgb u8 (m,3) | None)]
    health: dict | None = None
    progress: dict | None = None
    image: ImageProcessed | None = None
    finished: dict | None = None
    stats: dict = field(default_factory=dict)

    def empty(self) -> bool:
        return (self.pose_t.size == 0 and not self.map_chunks and self.health is None and self.progress is None
                and self.image is None and self.finished is None)


def json_safe(d: dict) -> dict:
    """Scalars kept; bools -> bool; small arrays -> lists of floats; anything else dropped."""
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, (bool, np.bool_)):
            out[str(k)] = bool(v)
        elif isinstance(v, (int, np.integer)):
            out[str(k)] = int(v)
        elif isinstance(v, (float, np.floating)):
            out[str(k)] = float(v) if np.isfinite(v) else None
        elif isinstance(v, str):
            out[str(k)] = v
        elif isinstance(v, (list, tuple, np.ndarray)) and np.size(v) <= 16:
            a = np.asarray(v, dtype=float).ravel()
            out[str(k)] = [float(x) if np.isfinite(x) else None for x in a]
    return out


class EventQueue:
    """Bounded coalescing queue between the estimator thread and the viewer (see the module docstring)."""

    def __init__(self, *, max_poses: int = 200_000, max_map_points: int = 1_000_000):
        self.max_poses = int(max_poses)
        self.max_map_points = int(max_map_points)
        self._lock = threading.Lock()
        self.wake = threading.Event()
        self._reset()
        self._clock: deque = deque(maxlen=64)  # (stamp_s, wall_s) of recent frames, for a live rtf
        self.stats = {"poses_dropped": 0, "map_points_decimated": 0, "images_replaced": 0, "events": 0}

    def _reset(self) -> None:
        self._poses: deque = deque()
        self._chunks: list = []
        self._map_points = 0
        self._health = self._progress = self._image = self._finished = None

    # ---- producer side (estimator / pipeline threads) ------------------------------------------
    def put_event(self, event) -> None:
        """Accept any estimator event; unknown kinds are ignored. Never blocks on the GUI."""
        name = type(event).__name__
        if name == "FrameProcessed":
            self._put_frame(event)
        elif name == "MapUpdated" or hasattr(event, "points_G"):
            self.put_map(event.points_G, getattr(event, "colors_rgb", None))
        elif name == "ImageProcessed" or (hasattr(event, "image") and hasattr(event, "features_px")):
            self._put_image(event)
        else:
            return
        self.stats["events"] += 1
        self.wake.set()

    def _put_frame(self, ev) -> None:
        item = (float(ev.stamp_s), np.array(ev.p_GI, np.float64).reshape(3), np.array(ev.R_GI, np.float64).reshape(3, 3))
        with self._lock:
            self._clock.append((item[0], time.perf_counter()))
            self._poses.append(item)
            if len(self._poses) > self.max_poses:
                self._poses.popleft()
                self.stats["poses_dropped"] += 1
            self._health = {"stamp_s": item[0], **(ev.health or {})}

    def put_map(self, xyz, rgb=None) -> None:
        xyz = np.array(xyz, dtype=np.float32).reshape(-1, 3)
        rgb = None if rgb is None else np.array(rgb, dtype=np.uint8).reshape(-1, 3)
        if xyz.shape[0] == 0:
            return
        with self._lock:
            self._chunks.append((xyz, rgb))
            self._map_points += xyz.shape[0]
            while self._map_points > self.max_map_points and self._map_points > 1:
                self._decimate_locked()
        self.wake.set()

    def _decimate_locked(self) -> None:
        kept = []
        for xyz, rgb in self._chunks:
            kept.append((xyz[::2], None if rgb is None else rgb[::2]))
        before = self._map_points
        self._chunks = kept
        self._map_points = sum(c[0].shape[0] for c in kept)
        self.stats["map_points_decimated"] += before - self._map_points

    def _put_image(self, ev) -> None:
        img = ImageProcessed(float(ev.stamp_s), np.array(ev.image, np.uint8),
                             np.array(ev.features_px, np.float32).reshape(-1, 2),
                             None if getattr(ev, "feature_ids", None) is None else np.array(ev.feature_ids, np.int64),
                             str(getattr(ev, "encoding", "bgr8")))
        with self._lock:
            if self._image is not None:
                self.stats["images_replaced"] += 1
            self._image = img

    def put_progress(self, progress) -> None:
        """A pipeline `Progress` (or any object with processed_s / realtime_factor / frames)."""
        d = {"processed_s": float(getattr(progress, "processed_s", 0.0)),
             "rtf": float(getattr(progress, "realtime_factor", 0.0)),
             "frames": int(getattr(progress, "frames", 0)),
             "wall_s": float(getattr(progress, "wall_s", 0.0))}
        with self._lock:
            self._progress = d
        self.wake.set()

    def put_finished(self, summary: dict | None = None) -> None:
        with self._lock:
            self._finished = dict(summary or {})
        self.wake.set()

    def _frame_rtf_locked(self) -> dict | None:
        """Recording seconds per wall second over the recent frames (when the pipeline reports none)."""
        if len(self._clock) < 2:
            return None
        (t0, w0), (t1, w1) = self._clock[0], self._clock[-1]
        return {"rtf": (t1 - t0) / (w1 - w0), "source": "frames"} if w1 > w0 else None

    # ---- consumer side (sender thread) ----------------------------------------------------------
    def take(self) -> Batch:
        with self._lock:
            poses, chunks = list(self._poses), self._chunks
            health, progress, image, finished = self._health, self._progress, self._image, self._finished
            self._reset()
            stats = dict(self.stats)
            self.wake.clear()
            if progress is None and poses:
                progress = self._frame_rtf_locked()
        t = np.array([p[0] for p in poses], np.float64)
        P = np.array([p[1] for p in poses], np.float64).reshape(-1, 3)
        R = np.array([p[2] for p in poses], np.float64).reshape(-1, 3, 3)
        return Batch(t, P, R, chunks, health, progress, image, finished, stats)


def _shrink_image(img: ImageProcessed, max_width: int) -> tuple[np.ndarray, np.ndarray]:
    """(image, features) scaled down to at most `max_width` pixels wide."""
    im, feats = img.image, img.features_px
    w = im.shape[1] if im.ndim >= 2 else 0
    if w <= max_width or w == 0:
        return im, feats
    import cv2  # noqa: PLC0415

    s = max_width / float(w)
    im = cv2.resize(im, (max_width, max(1, int(round(im.shape[0] * s)))), interpolation=cv2.INTER_AREA)
    return im, feats * s


def encode_batch(b: Batch, *, max_image_width: int = 640) -> list[bytes]:
    """Protocol messages for one batch (see __main__/window.py for the reader)."""
    out = []
    if b.pose_t.size:
        out.append(encode("poses", {"t": b.pose_t, "p": b.pose_p, "R": b.pose_R}))
    for xyz, rgb in b.map_chunks:
        arrays = {"xyz": xyz} if rgb is None else {"xyz": xyz, "rgb": rgb}
        out.append(encode("map", arrays))
    if b.health is not None:
        out.append(encode("health", health=json_safe(b.health)))
    if b.progress is not None:
        out.append(encode("progress", progress=b.progress))
    if b.image is not None:
        im, feats = _shrink_image(b.image, max_image_width)
        arrays = {"image": im, "features": feats.astype(np.float32)}
        if b.image.feature_ids is not None:
            arrays["ids"] = b.image.feature_ids.astype(np.int64)
        out.append(encode("image", arrays, stamp_s=b.image.stamp_s, encoding=b.image.encoding))
    out.append(encode("stats", stats=b.stats))
    if b.finished is not None:
        out.append(encode("finished", summary=json_safe(b.finished)))
    return out
