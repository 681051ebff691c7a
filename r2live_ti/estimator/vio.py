"""Visual front end of the estimator (R2LIVE Section IV-H/IV-I): tracking, camera models, landmarks.

    vfe = VisualFrontEnd(config, calibration, depth_lookup=None)
    t_img = vfe.image_time_s(frame, t0_ns)        # true exposure time (s): stamp - camera_time_offset_s
    tf = vfe.prepare(frame, t_img)                # KLT tracking (independent of the state)
    models = vfe.models(tf, fs.nav, fs.P)         # [CameraReprojModel] or [] (too few landmarks)
    res = iterated_update(fs, models, ...)        # m_l = 0: camera only (Section IV-I)
    vfe.after_update(tf, fs.nav, res)             # triangulate at the updated pose
    rgb, mask = vfe.colour_points(points_G, fs.nav, frame.image, frame.encoding)

The camera pose in G is R_GC = R_GI R_IC, p_GC = R_GI p_IC + p_GI. Colouring projects world points
into the image with an occlusion check by a coarse z-buffer (cells of `cell_px` pixels keep the
nearest depth; a point is visible when within max(abs, rel * depth) of it).

Stage timings (ms) of the last image are in `timings_ms` (track, visible, models, landmarks,
colour) and the health of the last image in `health` (n_tracked, n_landmarks, n_visible, n_used,
n_gated, nis, nis_dof, ...). NumPy/OpenCV only (the estimator never imports Taichi).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..errors import CalibrationError
from ..types import CameraFrame
from .esikf import MeasurementModel, UpdateResult
from .models.camera_reproj import CHI2_95_2DOF, CameraReprojModel
from .state import NavState
from .vision.camera_model import CameraModel
from .vision.landmarks import DepthLookup, LandmarkManager, LandmarkUpdate
from .vision.tracker import FeatureTracker, TrackFrame, to_gray

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class ImageProcessed:
    """One image after the camera update (the viewer matches this class by name).

    stamp_s: true image time (s from the run start); image: uint8 (H, W) or (H, W, 3) in
    `encoding`; features_px: (K, 2) tracked features (u, v) in px; feature_ids: (K,) track ids."""

    stamp_s: float
    image: np.ndarray
    features_px: np.ndarray
    feature_ids: np.ndarray | None = None
    encoding: str = "mono8"


def camera_pose(nav: NavState) -> tuple[np.ndarray, np.ndarray]:
    """(R_GC, p_GC) of the camera in G from the IMU pose and the extrinsic."""
    return nav.R_GI @ nav.R_IC, nav.R_GI @ nav.p_IC + nav.p_GI


def to_rgb(image: np.ndarray, encoding: str = "mono8") -> np.ndarray:
    """uint8 (H, W, 3) RGB view of a mono8 / bgr8 / rgb8 image."""
    img = np.asarray(image)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, ::-1] if encoding == "bgr8" else img


class VisualFrontEnd:
    """Owns the CameraModel, FeatureTracker and LandmarkManager of one camera.

    config: Config (camera, window, filter sections); calibration: the source's calibration dict
    ("camera", "camera_time_offset_s"); depth_lookup(ray_origin_G, ray_dir_G) -> depth m | None
    (LiDAR-map depth prior for landmarks without parallax). min_features: fewer visible landmarks
    -> no camera update. chi2_gate: 95 % 2-dof gate on the innovation (None = off).
    """

    def __init__(self, config: Config, calibration: dict | None = None, depth_lookup: DepthLookup | None = None,
                 *, min_features: int = 8, chi2_gate: float | None = CHI2_95_2DOF):
        calibration = calibration or {}
        self.cfg = config
        cc = config.camera
        self.camera = CameraModel.from_config(cc, calibration)
        self.tracker = FeatureTracker(self.camera, cc)
        self.landmarks = LandmarkManager(self.camera, cc, window_keyframes=config.window.keyframes)
        self.depth_lookup = depth_lookup
        off = calibration.get("camera_time_offset_s", cc.time_offset_s)
        try:
            self.time_offset_s = float(off)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"camera_time_offset_s must be a number of seconds, got {off!r}") from exc
        if not np.isfinite(self.time_offset_s):
            raise CalibrationError(f"camera_time_offset_s must be finite, got {off!r}")
        self.min_features = int(min_features)
        self.chi2_gate = chi2_gate
        self.timings_ms: dict = {}
        self.health: dict = {}
        self.last_model: CameraReprojModel | None = None
        self.last_landmark_update: LandmarkUpdate | None = None

    # 1. time and tracking ---------------------------------------------------------------------
    def image_time_s(self, frame: CameraFrame, t0_ns: int = 0) -> float:
        """True exposure time (s since t0_ns) = stamp - camera_time_offset_s."""
        return (int(frame.stamp_ns) - int(t0_ns)) * 1e-9 - self.time_offset_s

    def prepare(self, frame: CameraFrame, stamp_s: float, R_prev_cur: np.ndarray | None = None) -> TrackFrame:
        """KLT-track `frame` taken at stamp_s (s); R_prev_cur optionally predicts the rotation."""
        t0 = time.perf_counter()
        tf = self.tracker.track(float(stamp_s), to_gray(frame.image, frame.encoding), R_prev_cur)
        self.timings_ms = {"track": (time.perf_counter() - t0) * 1e3}
        self.health = {"n_tracked": int(len(tf)), "n_landmarks": len(self.landmarks), "n_visible": 0,
                       "n_used": 0, "n_gated": 0, "nis": float("nan"), "nis_dof": 0,
                       "is_keyframe": bool(tf.is_keyframe)}
        self.last_model = None
        return tf

    # 2. measurement models --------------------------------------------------------------------
    def models(self, tf: TrackFrame, nav: NavState, prior_cov: np.ndarray | None = None) -> list[MeasurementModel]:
        """The camera model over the landmarks visible in `tf` ([] when fewer than min_features).

        prior_cov: the 21x21 prior P (FilterState.P) for the innovation chi-square gate."""
        t0 = time.perf_counter()
        vis = self.landmarks.visible(tf)
        t1 = time.perf_counter()
        self.timings_ms["visible"] = (t1 - t0) * 1e3
        self.health["n_visible"] = len(vis)
        if len(vis) < self.min_features:
            self.timings_ms["models"] = 0.0
            return []
        cc = self.cfg
        model = CameraReprojModel(self.camera, vis, cc.camera.pixel_noise_px, huber_px=cc.window.huber_px,
                                  chi2_gate=self.chi2_gate, estimate_extrinsic=cc.filter.estimate_extrinsic,
                                  prior_cov=prior_cov, min_features=self.min_features)
        self.last_model = model
        self.timings_ms["models"] = (time.perf_counter() - t1) * 1e3
        return [model]

    # 3. after the update ----------------------------------------------------------------------
    def after_update(self, tf: TrackFrame, nav: NavState, result: UpdateResult | None = None) -> LandmarkUpdate:
        """Register `tf` at the (updated) camera pose: keyframes triangulate landmarks (Section IV-H)."""
        if result is not None and result.updated and "camera" in result.first:
            self.health.update(nis=float(result.nis), nis_dof=int(result.nis_dof))
        if self.last_model is not None:
            self.health.update(n_used=self.last_model.n_used, n_gated=self.last_model.n_gated)
        t0 = time.perf_counter()
        R_GC, p_GC = camera_pose(nav)
        upd = self.landmarks.add_frame(tf, R_GC, p_GC, self.depth_lookup)
        self.timings_ms["landmarks"] = (time.perf_counter() - t0) * 1e3
        self.health.update(n_landmarks=int(upd.landmarks), triangulated=int(upd.triangulated),
                           depth_prior=int(upd.depth_prior))
        self.last_landmark_update = upd
        return upd

    def event(self, tf: TrackFrame, frame: CameraFrame) -> ImageProcessed:
        """The ImageProcessed event of this image."""
        return ImageProcessed(float(tf.stamp_s), frame.image, tf.px.astype(np.float32), tf.ids.copy(),
                              frame.encoding)

    # 4. dense-map colours ---------------------------------------------------------------------
    def colour_points(self, points_G: np.ndarray, nav: NavState, image: np.ndarray, encoding: str | None = None,
                      *, cell_px: int = 8, depth_tol_m: float = 0.15, depth_tol_rel: float = 0.05,
                      max_depth_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Colours of world points (N, 3) seen in `image` from `nav`: (rgb uint8 (N, 3), mask (N,)).

        Points behind the camera, outside the image or occluded in the coarse z-buffer get mask False
        (and rgb 0). encoding defaults to mono8 for (H, W) and bgr8 for (H, W, 3) images."""
        t0 = time.perf_counter()
        P = np.asarray(points_G, np.float64).reshape(-1, 3)
        n = P.shape[0]
        rgb_out = np.zeros((n, 3), np.uint8)
        mask = np.zeros(n, bool)
        img = np.asarray(image)
        if img.shape[:2] != (self.camera.height, self.camera.width):
            raise CalibrationError(f"image size {img.shape[1]}x{img.shape[0]} differs from the camera calibration "
                                   f"{self.camera.width}x{self.camera.height}")
        if n:
            # 1. project (camera frame z forward)
            R_GC, p_GC = camera_pose(nav)
            d = P - p_GC
            z_all = d[:, 0] * R_GC[0, 2] + d[:, 1] * R_GC[1, 2] + d[:, 2] * R_GC[2, 2]
            far = max_depth_m if max_depth_m is not None else self.cfg.camera.landmark_max_depth_m
            idx = np.flatnonzero((z_all > self.cfg.camera.landmark_min_depth_m) & (z_all < far))
            d = d[idx]
            p_C = d[:, 0:1] * R_GC[0] + d[:, 1:2] * R_GC[1] + d[:, 2:3] * R_GC[2]   # R_GC^T d, row-wise
            px = self.camera.project(p_C)
            inside = self.camera.in_image(px)
            idx, px, z = idx[inside], px[inside], p_C[inside, 2]
            # 2. coarse z-buffer: nearest depth per cell
            uv = np.rint(px).astype(np.int64)
            ncols = (self.camera.width + cell_px - 1) // cell_px
            cell = (uv[:, 1] // cell_px) * ncols + uv[:, 0] // cell_px
            zmin = np.full(ncols * ((self.camera.height + cell_px - 1) // cell_px), np.inf)
            np.minimum.at(zmin, cell, z)
            seen = z <= zmin[cell] + np.maximum(depth_tol_m, depth_tol_rel * zmin[cell])
            idx, uv = idx[seen], uv[seen]
            # 3. sample (nearest pixel)
            enc = encoding or ("mono8" if img.ndim == 2 else "bgr8")
            rgb_out[idx] = to_rgb(img, enc)[uv[:, 1], uv[:, 0]]
            mask[idx] = True
        self.timings_ms["colour"] = (time.perf_counter() - t0) * 1e3
        return rgb_out, mask


class LidarDepthLookup:
    """LiDAR-map depth prior for new landmarks (Section IV-H: visual landmarks on the LiDAR map).

    Keeps the world points (G, m) of the last `keep_scans` inserted scans. `prepare(R_GC, p_GC)`
    projects them into the camera at a keyframe pose and keeps the nearest depth per cell of
    `cell_px` pixels (a coarse z-buffer); calling the lookup with (ray_origin_G, unit ray_dir_G)
    then returns the distance (m) along the ray to that cell's nearest point, or None when the cell
    saw no point, the ray is behind the camera, or the cell's depths disagree by more than
    `max_spread_rel` of the depth (a depth edge). Matches `vision.landmarks.DepthLookup`.
    """

    def __init__(self, camera: CameraModel, *, keep_scans: int = 10, cell_px: int = 8,
                 max_spread_rel: float = 0.2, max_points: int = 400_000):
        self.camera = camera
        self.keep_scans = int(keep_scans)
        self.cell_px = int(cell_px)
        self.max_spread_rel = float(max_spread_rel)
        self.max_points = int(max_points)
        self._scans: list[np.ndarray] = []
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._ncols = (camera.width + self.cell_px - 1) // self.cell_px
        ncells = self._ncols * ((camera.height + self.cell_px - 1) // self.cell_px)
        self._zmin = np.full(ncells, np.inf)
        self._zmax = np.full(ncells, -np.inf)

    def __len__(self) -> int:
        return int(sum(s.shape[0] for s in self._scans))

    def add_points(self, points_G: np.ndarray) -> None:
        """Remember one inserted scan's world points (N, 3) m."""
        pts = np.asarray(points_G, np.float64).reshape(-1, 3)
        if pts.shape[0]:
            self._scans.append(pts)
        while len(self._scans) > self.keep_scans or (len(self._scans) > 1 and len(self) > self.max_points):
            self._scans.pop(0)

    def prepare(self, R_GC: np.ndarray, p_GC: np.ndarray) -> int:
        """Build the z-buffer at camera pose (R_GC, p_GC); returns the number of points in view."""
        self._pose = (np.asarray(R_GC, np.float64), np.asarray(p_GC, np.float64))
        self._zmin.fill(np.inf)
        self._zmax.fill(-np.inf)
        if not self._scans:
            return 0
        p_C = (np.concatenate(self._scans) - self._pose[1]) @ self._pose[0]       # R_GC^T (P - p_GC)
        p_C = p_C[p_C[:, 2] > 0.05]
        px = self.camera.project(p_C)
        ok = self.camera.in_image(px)
        uv, z = np.floor(px[ok]).astype(np.int64), p_C[ok, 2]
        cell = (uv[:, 1] // self.cell_px) * self._ncols + uv[:, 0] // self.cell_px
        np.minimum.at(self._zmin, cell, z)
        np.maximum.at(self._zmax, cell, z)
        return int(z.size)

    def __call__(self, ray_origin_G: np.ndarray, ray_dir_G: np.ndarray) -> float | None:
        if self._pose is None:
            return None
        R_GC, p_GC = self._pose
        if np.linalg.norm(np.asarray(ray_origin_G) - p_GC) > 1e-6:    # prepared for another pose
            return None
        u_C = R_GC.T @ np.asarray(ray_dir_G, np.float64)
        if u_C[2] <= 1e-6:
            return None
        px = self.camera.project(u_C[None] / u_C[2])
        if not bool(self.camera.in_image(px)[0]):
            return None
        u, v = int(px[0, 0]), int(px[0, 1])
        c = (v // self.cell_px) * self._ncols + u // self.cell_px
        z0, z1 = self._zmin[c], self._zmax[c]
        if not np.isfinite(z0) or z1 - z0 > self.max_spread_rel * z0:
            return None
        return float(z0 / u_C[2])


__all__ = ["VisualFrontEnd", "ImageProcessed", "LidarDepthLookup", "camera_pose", "to_rgb"]


class CameraUpdateHandler:
    """Adapter between the estimator's camera seam (`Estimator.set_camera_handler`) and the front end.

    Each image, at its true exposure time (stamp - camera_time_offset_s), runs one camera-only
    propagate-and-update step (m_l = 0, R2LIVE Section IV-I): KLT tracking, the reprojection model
    of the visible landmarks through `esikf.iterated_update`, then triangulation of new landmarks
    at the updated pose. It keeps the last image and camera pose so the LiDAR map points inserted
    next can be coloured (`colour`).
    """

    def __init__(self, frontend: VisualFrontEnd, config: Config, emit=None):
        self.vio = frontend
        self.cfg = config
        self.emit = emit
        self._last_R_GC: np.ndarray | None = None
        self._last_image: tuple[np.ndarray, str, NavState] | None = None
        # LiDAR depth prior for new landmarks, fed by the map points passed to `colour` (unless the
        # front end was given its own depth lookup)
        self.depth = LidarDepthLookup(frontend.camera) if frontend.depth_lookup is None else None

    @property
    def max_delay_s(self) -> float:
        """How late an image may arrive after its exposure time: the camera time offset plus two IMU
        periods (an image stamped with the same time as an IMU sample may come after it)."""
        return max(0.0, float(self.vio.time_offset_s)) + 2.0 / float(self.cfg.imu.rate_hz)

    def image_stamp_ns(self, frame: CameraFrame) -> int:
        return int(frame.stamp_ns - round(float(self.vio.time_offset_s) * 1e9))

    def update(self, fs, frame: CameraFrame, t_s: float) -> tuple[dict, dict]:
        from .esikf import iterated_update  # noqa: PLC0415 - avoids an import cycle at module load

        nav = fs.nav
        R_GC = nav.R_GI @ nav.R_IC
        R_prev_cur = None if self._last_R_GC is None else self._last_R_GC.T @ R_GC
        tf = self.vio.prepare(frame, t_s, R_prev_cur=R_prev_cur)
        models = self.vio.models(tf, fs.nav, fs.P)
        f = self.cfg.filter
        res = iterated_update(fs, models, f.max_iterations, f.convergence_eps) if models else None
        if self.depth is not None:
            if not tf.is_keyframe and len(self.depth) and self.vio.health.get("n_visible", 0) < self.vio.min_features:
                # too few positioned landmarks (start, at rest, or after a camera blackout): register
                # this frame as a keyframe so its features get the LiDAR depth now instead of waiting
                # for parallax (triangulating later from poses the LiDAR cannot hold along its
                # degenerate axis)
                tf = dataclasses.replace(tf, is_keyframe=True)
            if tf.is_keyframe and len(self.depth):
                self.depth.prepare(*camera_pose(fs.nav))   # the pose after_update registers the keyframe at
                self.vio.depth_lookup = self.depth
            else:
                self.vio.depth_lookup = None
        self.vio.after_update(tf, fs.nav, res)
        self._last_R_GC = fs.nav.R_GI @ fs.nav.R_IC
        self._last_image = (np.asarray(frame.image), frame.encoding, fs.nav)
        if self.emit is not None:
            self.emit(self.vio.event(tf, frame))
        health = dict(self.vio.health)
        if res is not None:
            health.update(iterations=res.iterations, converged=res.converged, updated=res.updated)
        return dict(self.vio.timings_ms), health

    def colour(self, points_G: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(rgb (N,3) uint8, mask) for map points seen in the last image, or None before any image.
        The points (G, m; the estimator passes each scan's inserted points) also feed the LiDAR
        depth prior of new landmarks."""
        if self.depth is not None:
            self.depth.add_points(points_G)
        if self._last_image is None:
            return None
        image, encoding, nav = self._last_image
        return self.vio.colour_points(points_G, nav, image, encoding)
