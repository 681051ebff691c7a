"""Visual front end: grid corners, pyramidal KLT with a forward-backward check, RANSAC, keyframes.

R2LIVE Section IV-H: corners are tracked by KLT optical flow across frames; tracks seen by the
keyframes of the sliding window feed the camera update and new tracks get triangulated
(landmarks.py). One call of `FeatureTracker.track(stamp_s, gray)` per image:

1. KLT: the previous frame's features are tracked into this image (cv2.calcOpticalFlowPyrLK,
   optionally started from a rotation-compensated prediction) and back again; a track survives
   when both passes converge, the forward-backward error is <= fb_max_err_px and it stays inside
   the image. The backward pass starts at the previous positions, so it runs on
   camera.klt_backward_levels pyramid levels, and a forward pass started from the rotation
   prediction on camera.klt_levels_predicted (both -1 = klt_levels; OpenCV's Python binding
   rebuilds both images' pyramids at every call, it cannot take prebuilt ones).
2. RANSAC: an essential matrix is fitted to the surviving pairs in undistorted normalised
   coordinates (threshold ransac_threshold_px / focal); outliers are dropped.
3. Spacing: tracks closer than min_feature_dist_px to a longer track are dropped.
4. Keyframe: the frame is a keyframe when it is the first, when the mean parallax of the tracks
   shared with the last keyframe reaches keyframe_parallax_px, or when fewer than
   keyframe_min_tracked_ratio of the last keyframe's features are still tracked.
5. Detection (on keyframes, on any frame where fewer than `redetect_ratio` x max_features
   tracks are left, and at least every `redetect_every` frames while the budget is not full):
   corners (Shi-Tomasi with a quality relative to the image's strongest corner, or FAST) are
   detected away from the existing features and spread over a grid_cols x grid_rows grid: every
   cell is first filled up to its share of the budget, the rest of the budget goes to the
   strongest remaining corners anywhere (so textured cells take over from flat ones). New tracks
   get the next integer ids (never reused). camera.detect_level 1 runs Shi-Tomasi on the
   half-resolution image (cv2.pyrDown; the corner response over the whole image is most of the
   detection time) and moves each corner to the strongest full-resolution response within +- 1 px;
   where that falls short of the budget (low texture), the detection is redone at full resolution.
   Why keyframes: only keyframe observations position landmarks (landmarks.py), so a corner
   found on an ordinary frame is of no use before the next keyframe; detecting there instead
   gives the landmarks the same first observation and skips the full-image corner response
   (about a third of the per-image tracking time) on most frames. camera.redetect_ratio 1.0 with
   camera.redetect_every 1 detects on every frame that misses a feature (as before); see
   _REDETECT_RATIO.

Everything is deterministic (OpenCV's RANSAC uses a fixed seed; ties are broken by position).
Stage times in ms are returned with every frame.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ...config import CameraConfig
from ...errors import CalibrationError, DatasetError
from .camera_model import CameraModel

log = logging.getLogger(__name__)

__all__ = ["FeatureTracker", "TrackFrame", "to_gray", "klt_match", "ransac_inliers"]

_BORDER_PX = 1.0
_RANSAC_CONFIDENCE = 0.999
_MIN_RANSAC_POINTS = 8
# Default (camera.redetect_ratio / redetect_every): ordinary frames detect below 0.7 x max_features
# or every 4th frame; keyframes always do. On the tunnel run detection drops from 95 % to 40 % of the
# frames (tracking 0.64-0.73x the time, same process). 1.0 / 1 = the former behaviour.
_REDETECT_RATIO = 0.7              # ordinary frames detect when fewer tracks than this x max_features
_REDETECT_EVERY = 4                # ... or when this many frames passed since the last detection
_BACKWARD_LEVELS = 0               # camera.klt_backward_levels: pyramid levels of the backward pass (-1 = klt_levels)
_PREDICTED_LEVELS = -1             # camera.klt_levels_predicted: forward levels from a rotation prediction (-1 = all)


def to_gray(image: np.ndarray, encoding: str = "mono8") -> np.ndarray:
    """uint8 (H, W) grey image from a mono8 / bgr8 / rgb8 array (as in types.CameraFrame)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise DatasetError(f"image must be uint8, got {img.dtype}; convert or rescale it before tracking")
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if encoding == "rgb8" else cv2.COLOR_BGR2GRAY)
    raise DatasetError(f"image must be (H, W) or (H, W, 3), got shape {img.shape}")


@dataclass(frozen=True)
class TrackFrame:
    """Features of one image. Arrays are aligned (N rows); `ids` are stable across frames and
    ascending (surviving tracks first, in their old order, then the new ones).

    px: distorted pixel coordinates (N, 2); xy: undistorted normalised coordinates (N, 2);
    velocity: d xy / dt (N, 2) in 1/s against the previous frame (0 for new tracks);
    track_len: frames in which the track was seen, this one included; is_new: detected here.
    parallax_px: mean parallax of the tracks shared with the last keyframe (px, before this
    frame's keyframe decision). timings_ms: klt (forward + backward), ransac, detect (spacing +
    detection), total (the whole call), in ms.
    """

    stamp_s: float
    frame_index: int
    ids: np.ndarray
    px: np.ndarray
    xy: np.ndarray
    velocity: np.ndarray
    track_len: np.ndarray
    is_new: np.ndarray
    is_keyframe: bool
    parallax_px: float
    counts: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)

    @property
    def new_ids(self) -> np.ndarray:
        return self.ids[self.is_new]

    def __len__(self) -> int:
        return int(self.ids.size)


class FeatureTracker:
    """KLT feature tracker for one camera (see the module docstring for the steps).

    `config` is config.CameraConfig; `mask` (uint8, image size, 0 = never detect there) excludes
    parts of the image; `clahe` equalises contrast before tracking (helps dark scenes);
    `redetect_ratio` (0..1): ordinary frames detect new corners only when fewer than this
    fraction of max_features tracks are left, or when `redetect_every` frames have passed since
    the last detection (keyframes always fill the budget; redetect_every=1 = detect whenever a
    feature is missing); both default to camera.redetect_ratio / camera.redetect_every."""

    def __init__(self, camera: CameraModel, config: CameraConfig | None = None, *,
                 mask: np.ndarray | None = None, clahe: bool = False, redetect_ratio: float | None = None,
                 redetect_every: int | None = None):
        self.camera = camera
        self.cfg = config or CameraConfig()
        if redetect_ratio is None:
            redetect_ratio = getattr(self.cfg, "redetect_ratio", _REDETECT_RATIO)
        if redetect_every is None:
            redetect_every = getattr(self.cfg, "redetect_every", _REDETECT_EVERY)
        if not 0.0 <= float(redetect_ratio) <= 1.0:
            raise CalibrationError(f"redetect_ratio must be within [0, 1], got {redetect_ratio}")
        self.redetect_ratio = float(redetect_ratio)
        self.redetect_every = max(1, int(redetect_every))
        if mask is not None and np.asarray(mask).shape != (camera.height, camera.width):
            raise CalibrationError(f"tracker mask shape {np.asarray(mask).shape} != image size "
                                   f"{(camera.height, camera.width)}")
        self._static_mask = None if mask is None else np.where(np.asarray(mask) > 0, 255, 0).astype(np.uint8)
        self._clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)) if clahe else None
        self._fast = cv2.FastFeatureDetector_create(int(self.cfg.fast_threshold), True)
        self._lk = _lk_params(self.cfg)
        # backward (forward-backward check) pass: started at the previous positions, so it needs no
        # coarse pyramid levels to find them again (see _BACKWARD_LEVELS)
        self._lk_back = dict(self._lk, maxLevel=_levels(self.cfg, "klt_backward_levels", _BACKWARD_LEVELS))
        # forward pass started from the rotation prediction (R_prev_cur given): its error is the
        # translation's parallax only, so fewer levels reach it (see _PREDICTED_LEVELS)
        self._lk_pred = dict(self._lk, maxLevel=_levels(self.cfg, "klt_levels_predicted", _PREDICTED_LEVELS))
        self.reset()

    def reset(self) -> None:
        """Forget all tracks (ids keep increasing so they are never reused)."""
        self._prev_img: np.ndarray | None = None
        self._prev_stamp = 0.0
        self._ids = np.zeros(0, np.int64)
        self._px = np.zeros((0, 2))
        self._xy = np.zeros((0, 2))
        self._len = np.zeros(0, np.int32)
        self._kf_ids = np.zeros(0, np.int64)          # last keyframe's track ids (sorted) and xy
        self._kf_xy = np.zeros((0, 2))
        self._kf_count = 0
        self._frame_index = -1
        self._last_detect = -(10 ** 9)
        if not hasattr(self, "_next_id"):
            self._next_id = 0

    # ------------------------------------------------------------------------------------
    def track(self, stamp_s: float, gray: np.ndarray, R_prev_cur: np.ndarray | None = None) -> TrackFrame:
        """Track features into `gray` (uint8 (H, W) at the camera's size) taken at `stamp_s` (s).

        R_prev_cur (optional, 3x3): rotation of this camera frame in the previous camera frame
        (e.g. from gyro integration); KLT then starts from the rotation-compensated positions."""
        t0 = time.perf_counter()
        img = self._check_image(gray)
        self._frame_index += 1
        counts = {"previous": int(self._ids.size)}
        # 1. KLT forward-backward
        t_klt = time.perf_counter()
        keep, px = self._klt(img, R_prev_cur, counts)
        ids, length = self._ids[keep], self._len[keep] + 1
        prev_xy = self._xy[keep]
        xy = self.camera.pixel_to_normalized(px) if len(px) else np.zeros((0, 2))
        t_ransac = time.perf_counter()
        # 2. RANSAC on the essential matrix
        inl = self._ransac(prev_xy, xy)
        counts["lost_ransac"] = int((~inl).sum())
        ids, length, px, xy, prev_xy = ids[inl], length[inl], px[inl], xy[inl], prev_xy[inl]
        # 3. spacing (longer tracks win)
        t_det = time.perf_counter()
        sp = self._spacing(px, length, ids)
        counts["lost_spacing"] = int(len(ids) - sp.size)
        ids, length, px, xy, prev_xy = ids[sp], length[sp], px[sp], xy[sp], prev_xy[sp]
        counts["tracked"] = int(ids.size)
        dt = stamp_s - self._prev_stamp
        vel = (xy - prev_xy) / dt if dt > 0 else np.zeros_like(xy)
        # 4. keyframe decision (on the tracks kept from the previous frame)
        is_kf, parallax = self._keyframe(ids, xy)
        # 5. detection: keyframes fill the budget, other frames only when many tracks were lost
        n_max = int(self.cfg.max_features)
        detect = is_kf or len(ids) < self.redetect_ratio * n_max or \
            (len(ids) < n_max and self._frame_index - self._last_detect >= self.redetect_every)
        new_px = np.zeros((0, 2))
        if detect:
            self._last_detect = self._frame_index
            new_px = self._detect(img, px)
        t_end = time.perf_counter()
        frame = self._assemble(stamp_s, ids, px, xy, vel, length, new_px, counts, is_kf, parallax)
        # keep our own copy: the caller may reuse its image buffer
        self._prev_img = img if img is not gray else img.copy()
        self._prev_stamp = float(stamp_s)
        timings = {"klt": (t_ransac - t_klt) * 1e3, "ransac": (t_det - t_ransac) * 1e3,
                   "detect": (t_end - t_det) * 1e3, "total": (time.perf_counter() - t0) * 1e3}
        object.__setattr__(frame, "timings_ms", timings)
        return frame

    def _check_image(self, gray: np.ndarray) -> np.ndarray:
        img = to_gray(gray)
        if img.shape != (self.camera.height, self.camera.width):
            raise CalibrationError(f"image size {img.shape[1]}x{img.shape[0]} differs from the camera calibration "
                                   f"{self.camera.width}x{self.camera.height}; use CameraModel.scaled/cropped to match")
        img = np.ascontiguousarray(img)
        return self._clahe.apply(img) if self._clahe is not None else img

    # 1. ---------------------------------------------------------------------------------------
    def _klt(self, img: np.ndarray, R_prev_cur, counts: dict) -> tuple[np.ndarray, np.ndarray]:
        n = self._ids.size
        if self._prev_img is None or n == 0:
            counts.update(lost_klt=0, lost_fb=0)
            return np.zeros(n, bool), np.zeros((0, 2))
        p0 = self._px.astype(np.float32).reshape(-1, 1, 2)
        flags, init, lk = 0, None, self._lk
        if R_prev_cur is not None:
            init = self._predict(np.asarray(R_prev_cur, np.float64)).astype(np.float32).reshape(-1, 1, 2)
            flags, lk = cv2.OPTFLOW_USE_INITIAL_FLOW, self._lk_pred
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev_img, img, p0, init, flags=flags, **lk)
        p1 = p1.reshape(-1, 2).astype(np.float64)
        ok_klt = (st1.ravel() == 1) & np.isfinite(p1).all(axis=1)
        inside = np.zeros(n, bool)
        inside[ok_klt] = self.camera.in_image(p1[ok_klt], _BORDER_PX)
        # backward pass only for forward survivors inside the image (KLT tracks each point on its own)
        ok_fb = np.zeros(n, bool)
        sel = np.flatnonzero(inside)
        if sel.size:
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, self._prev_img, p1[sel].astype(np.float32).reshape(-1, 1, 2),
                                                   p0[sel].copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self._lk_back)
            fb = np.linalg.norm(p0b.reshape(-1, 2).astype(np.float64) - self._px[sel], axis=1)
            ok_fb[sel] = (st2.ravel() == 1) & (fb <= self.cfg.fb_max_err_px)
        keep = ok_fb
        counts.update(lost_klt=int((~ok_klt).sum()), lost_fb=int((inside & ~ok_fb).sum()),
                      lost_border=int((ok_klt & ~inside).sum()))
        return keep, p1[keep]

    def _predict(self, R_prev_cur: np.ndarray) -> np.ndarray:
        """Pixels of the previous features after the rotation only (infinite-depth prediction)."""
        rays = np.concatenate([self._xy, np.ones((len(self._xy), 1))], axis=1) @ R_prev_cur   # R^T r
        px = self.camera.project(rays)
        bad = ~np.isfinite(px).all(axis=1)
        px[bad] = self._px[bad]
        return px

    # 2. ---------------------------------------------------------------------------------------
    def _ransac(self, xy0: np.ndarray, xy1: np.ndarray) -> np.ndarray:
        if self.cfg.ransac_threshold_px <= 0:
            return np.ones(len(xy0), bool)
        return ransac_inliers(xy0, xy1, self.cfg.ransac_threshold_px / self.camera.focal_px)

    # 3. ---------------------------------------------------------------------------------------
    def _spacing(self, px: np.ndarray, length: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Indices of tracks kept so no two are closer than min_feature_dist_px (longest first;
        distances on the pixel grid, i.e. to about 1 px)."""
        n = len(px)
        if n < 2:
            return np.arange(n)
        r = max(1, int(round(self.cfg.min_feature_dist_px)))
        uv = np.round(px)
        du, dv = uv[:, 0, None] - uv[None, :, 0], uv[:, 1, None] - uv[None, :, 1]
        close = du * du + dv * dv <= (r - 1) ** 2            # inside the disk of radius r - 1 px
        np.fill_diagonal(close, False)
        if not close.any():
            return np.arange(n)
        rank = np.empty(n, np.int64)
        rank[np.lexsort((ids, -length))] = np.arange(n)      # longest first, older id on ties
        kept = np.ones(n, bool)
        for i in sorted(np.flatnonzero(close.any(axis=1)), key=lambda k: rank[k]):   # conflicts only
            if kept[i]:
                kept[close[i] & (rank > rank[i])] = False
        return np.flatnonzero(kept)

    # 5. ---------------------------------------------------------------------------------------
    def _detect(self, img: np.ndarray, px: np.ndarray) -> np.ndarray:
        """New corners (M, 2) away from `px`, spread over the grid (module docstring, step 4)."""
        budget = int(self.cfg.max_features) - len(px)
        if budget <= 0:
            return np.zeros((0, 2))
        mask = self._static_mask.copy() if self._static_mask is not None else np.full(img.shape, 255, np.uint8)
        r = max(1, int(round(self.cfg.min_feature_dist_px)))
        for u, v in np.round(px).astype(int):
            cv2.circle(mask, (int(u), int(v)), r, 0, -1)
        b = int(self.cfg.klt_window_px) // 2 + 1               # KLT window inside the image
        mask[:b], mask[-b:], mask[:, :b], mask[:, -b:] = 0, 0, 0, 0
        cols, rows = int(self.cfg.grid_cols), int(self.cfg.grid_rows)
        quota = math.ceil(self.cfg.max_features / (cols * rows))
        have = np.bincount(self._cell(px), minlength=cols * rows) if len(px) else np.zeros(cols * rows, int)
        level = int(self.cfg.detect_level) if self.cfg.detector != "fast" else 0
        while True:
            cand = self._candidates(img, mask, level)        # strongest first
            chosen = _select(cand, self._cell(cand), mask, have, quota, budget, r) if len(cand) else []
            if len(chosen) >= budget or level == 0:
                return cand[chosen] if len(cand) else np.zeros((0, 2))
            level = 0      # a coarse level fell short of the budget (low texture): full resolution

    def _cell(self, px: np.ndarray) -> np.ndarray:
        cols, rows = int(self.cfg.grid_cols), int(self.cfg.grid_rows)
        cx = np.clip((px[:, 0] * cols / self.camera.width).astype(int), 0, cols - 1)
        cy = np.clip((px[:, 1] * rows / self.camera.height).astype(int), 0, rows - 1)
        return cy * cols + cx

    def _candidates(self, img: np.ndarray, mask: np.ndarray, level: int = 0) -> np.ndarray:
        """Corner candidates (K, 2), strongest first: Shi-Tomasi (quality relative to the image's
        strongest corner, min distance applied) or FAST (absolute threshold, non-max suppressed)."""
        cap = 4 * int(self.cfg.max_features)
        if self.cfg.detector == "fast":
            kps = self._fast.detect(img, mask)
            if not kps:
                return np.zeros((0, 2))
            pts = np.array([k.pt for k in kps], np.float64)
            resp = np.array([k.response for k in kps])
            order = np.lexsort((pts[:, 0], pts[:, 1], -resp))      # ties broken by position
            return pts[order][: 4 * cap]
        scale, full = 2 ** level, img
        for _ in range(level):                             # camera.detect_level: a coarser image
            img = cv2.pyrDown(img)
        if level:                                          # a pixel is free when its full-res pixel is
            mask = np.ascontiguousarray(mask[::scale, ::scale][:img.shape[0], :img.shape[1]])
        c = cv2.goodFeaturesToTrack(img, maxCorners=cap, qualityLevel=float(self.cfg.gftt_quality),
                                    minDistance=float(self.cfg.min_feature_dist_px) / scale, mask=mask, blockSize=3)
        if c is None:
            return np.zeros((0, 2))
        c = c.reshape(-1, 2).astype(np.float64) * scale
        return _refine_to_full_resolution(full, c, scale - 1) if level else c

    # 4. and bookkeeping --------------------------------------------------------------------
    def _assemble(self, stamp_s, ids, px, xy, vel, length, new_px, counts, is_kf, parallax) -> TrackFrame:
        n_new = len(new_px)
        new_ids = np.arange(self._next_id, self._next_id + n_new, dtype=np.int64)
        self._next_id += n_new
        new_xy = self.camera.pixel_to_normalized(new_px) if n_new else np.zeros((0, 2))
        self._ids = np.concatenate([ids, new_ids])
        self._px = np.concatenate([px, new_px])
        self._xy = np.concatenate([xy, new_xy])
        self._len = np.concatenate([length, np.ones(n_new, np.int32)]).astype(np.int32)
        is_new = np.concatenate([np.zeros(len(ids), bool), np.ones(n_new, bool)])
        velocity = np.concatenate([vel, np.zeros((n_new, 2))])
        counts["new"] = n_new
        if is_kf:                                            # ids are ascending: searchable
            self._kf_ids, self._kf_xy = self._ids.copy(), self._xy.copy()
            self._kf_count = len(self._ids)
        return TrackFrame(float(stamp_s), self._frame_index, self._ids.copy(), self._px.copy(), self._xy.copy(),
                          velocity, self._len.copy(), is_new, is_kf, parallax, counts)

    def _keyframe(self, ids: np.ndarray, xy: np.ndarray) -> tuple[bool, float]:
        """Keyframe rules (module docstring, step 4) on the tracks kept from the previous frame."""
        if self._kf_count == 0:
            return True, 0.0
        pos = np.minimum(np.searchsorted(self._kf_ids, ids), len(self._kf_ids) - 1)
        shared = np.flatnonzero(self._kf_ids[pos] == ids) if len(ids) else np.zeros(0, np.int64)
        if not shared.size:
            return True, float("inf")
        kf = self._kf_xy[pos[shared]]
        parallax = float(np.mean(np.linalg.norm(xy[shared] - kf, axis=1)) * self.camera.focal_px)
        few = shared.size < self.cfg.keyframe_min_tracked_ratio * self._kf_count
        return bool(parallax >= self.cfg.keyframe_parallax_px or few), parallax


def _min_eig(img: np.ndarray, u: np.ndarray, v: np.ndarray, reach: int) -> np.ndarray:
    """Shi-Tomasi response (the smaller eigenvalue of the 3 x 3 structure tensor of 3 x 3 Sobel
    gradients, unnormalised) at the pixels (u + du, v + dv), |du|, |dv| <= reach: (K, 2 reach + 1,
    2 reach + 1). Pixels at least reach + 2 from the border."""
    n = 2 * reach + 5                                        # patch: 3x3 block x 3x3 Sobel, +- reach
    o = np.arange(n) - (reach + 2)
    P = img[(v[:, None] + o)[:, :, None], (u[:, None] + o)[:, None, :]].astype(np.float64)   # (K, n, n)
    sx = P[:, :, 2:] - P[:, :, :-2]                          # Sobel x: [-1 0 1] then [1 2 1] down the rows
    sy = P[:, 2:, :] - P[:, :-2, :]
    gx = sx[:, :-2] + 2.0 * sx[:, 1:-1] + sx[:, 2:]          # (K, n - 2, n - 2)
    gy = sy[:, :, :-2] + 2.0 * sy[:, :, 1:-1] + sy[:, :, 2:]

    def box(a):                                              # 3 x 3 sums -> (K, n - 4, n - 4)
        r = a[:, :-2] + a[:, 1:-1] + a[:, 2:]
        return r[:, :, :-2] + r[:, :, 1:-1] + r[:, :, 2:]
    a, b, c = box(gx * gx), box(gx * gy), box(gy * gy)
    return 0.5 * (a + c) - np.sqrt((0.5 * (a - c)) ** 2 + b * b)


def _refine_to_full_resolution(img: np.ndarray, px: np.ndarray, reach: int) -> np.ndarray:
    """Corners found on a coarser pyramid level (full-resolution pixels px (K, 2)) moved to the
    strongest Shi-Tomasi response within +- reach px at full resolution (ties: the first in row order)."""
    if not len(px) or reach <= 0:
        return px
    h, w = img.shape
    m = reach + 2
    u = np.clip(np.round(px[:, 0]).astype(np.int64), m, w - 1 - m)
    v = np.clip(np.round(px[:, 1]).astype(np.int64), m, h - 1 - m)
    r = _min_eig(img, u, v, reach).reshape(len(px), -1)
    k = np.argmax(r, axis=1)
    side = 2 * reach + 1
    return np.column_stack([u + k % side - reach, v + k // side - reach]).astype(np.float64)


def _select(cand: np.ndarray, cells: np.ndarray, mask: np.ndarray, have: np.ndarray, quota: int,
            budget: int, radius: int) -> np.ndarray:
    """Indices of the chosen candidates (strongest first): pass 1 fills every grid cell up to
    `quota` (counting the tracked features already there), pass 2 spends what is left of the
    budget on the strongest remaining candidates anywhere; no two closer than `radius`."""
    free = mask.copy()
    count = have.astype(int).copy()
    taken = np.zeros(len(cand), bool)
    uv = np.clip(np.round(cand).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])
    chosen: list[int] = []
    for capped in (True, False):
        for k in range(len(cand)):
            if len(chosen) >= budget:
                return np.asarray(chosen, np.int64)
            u, v = int(uv[k, 0]), int(uv[k, 1])
            if taken[k] or not free[v, u] or (capped and count[cells[k]] >= quota):
                continue
            taken[k] = True
            chosen.append(k)
            count[cells[k]] += 1
            cv2.circle(free, (u, v), radius, 0, -1)
    return np.asarray(chosen, np.int64)


def _lk_params(cfg: CameraConfig) -> dict:
    """cv2.calcOpticalFlowPyrLK keyword arguments of a CameraConfig."""
    win = int(cfg.klt_window_px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(getattr(cfg, "klt_max_iterations", 30)),
            float(getattr(cfg, "klt_epsilon_px", 0.01)))
    return dict(winSize=(win, win), maxLevel=int(cfg.klt_levels), criteria=crit)


def _levels(cfg: CameraConfig, name: str, default: int) -> int:
    """Pyramid levels of a KLT pass from the option `name` (-1 = klt_levels; at most klt_levels)."""
    levels, n = int(cfg.klt_levels), int(getattr(cfg, name, default))
    return levels if n < 0 else min(n, levels)


def klt_match(img_a: np.ndarray, img_b: np.ndarray, px_a: np.ndarray, config: CameraConfig | None = None,
              px_b_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal KLT of pixels `px_a` (N, 2) from grey image a into b (e.g. a stereo pair) with the
    forward-backward check of `config` (the backward pass with camera.klt_backward_levels levels, as
    in FeatureTracker). Returns (px_b (N, 2), ok (N,) bool)."""
    cfg = config or CameraConfig()
    lk = _lk_params(cfg)
    px_a = np.asarray(px_a, np.float64).reshape(-1, 2)
    if len(px_a) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    p0 = px_a.astype(np.float32).reshape(-1, 1, 2)
    init = None if px_b_init is None else np.asarray(px_b_init, np.float32).reshape(-1, 1, 2)
    flags = 0 if init is None else cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(to_gray(img_a), to_gray(img_b), p0, init, flags=flags, **lk)
    lk_back = dict(lk, maxLevel=_levels(cfg, "klt_backward_levels", _BACKWARD_LEVELS))
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(to_gray(img_b), to_gray(img_a), p1, p0.copy(),
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk_back)
    p1 = p1.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(p0b.reshape(-1, 2) - px_a, axis=1)
    h, w = to_gray(img_b).shape
    inside = (p1[:, 0] >= _BORDER_PX) & (p1[:, 0] <= w - 1 - _BORDER_PX) & (p1[:, 1] >= _BORDER_PX) \
        & (p1[:, 1] <= h - 1 - _BORDER_PX)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= cfg.fb_max_err_px) & inside
    return p1, ok


def ransac_inliers(xy0: np.ndarray, xy1: np.ndarray, threshold: float) -> np.ndarray:
    """Inlier mask (N,) of an essential-matrix RANSAC on undistorted normalised correspondences
    (N, 2) -> (N, 2); `threshold` is the epipolar distance in the normalised plane (px / focal).
    Fewer than 8 pairs, or no displacement above the threshold, keeps everything."""
    xy0, xy1 = np.asarray(xy0, np.float64).reshape(-1, 2), np.asarray(xy1, np.float64).reshape(-1, 2)
    n = len(xy0)
    if n < _MIN_RANSAC_POINTS or np.max(np.linalg.norm(xy1 - xy0, axis=1)) <= threshold:
        return np.ones(n, bool)              # every epipolar distance <= displacement <= threshold
    try:
        E, mask = cv2.findEssentialMat(xy0, xy1, np.eye(3), method=cv2.RANSAC,
                                       prob=_RANSAC_CONFIDENCE, threshold=float(threshold))
    except cv2.error as exc:                 # degenerate motion (e.g. nearly static): keep all
        log.debug("essential-matrix RANSAC failed (%s); keeping all %d tracks", str(exc).splitlines()[-1], n)
        return np.ones(n, bool)
    if E is None or mask is None:
        return np.ones(n, bool)
    return mask.ravel().astype(bool)
