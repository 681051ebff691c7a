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
n_gated, nis, nis_dof, ...). CameraUpdateHandler.update adds update (the ESIKF iterations with the
camera model), depth (the LiDAR z-buffer of LidarDepthLookup.prepare, keyframes only) and window;
the estimator adds propagate and total. NumPy/OpenCV only (the estimator never imports Taichi).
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
from .models.camera_reproj import CameraReprojModel, LandmarkAnchors
from .state import NavState, indices
from .vision.camera_model import CameraModel
from .vision.landmarks import DepthLookup, LandmarkManager, LandmarkUpdate, VisibleLandmarks
from .vision.tracker import FeatureTracker, TrackFrame, to_gray

log = logging.getLogger(__name__)

_CHUNK = 4096          # points per pass of LidarDepthLookup.prepare (arrays of 32-96 kB)
_RASTER_PX = 4         # cell (px) of the lazy lookup's candidate raster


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


def _mean_finite(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise mean of the finite ones of a and b (NaN where neither is)."""
    n = np.isfinite(a).astype(np.float64) + np.isfinite(b)
    total = np.where(np.isfinite(a), a, 0.0) + np.where(np.isfinite(b), b, 0.0)
    return np.where(n > 0, total / np.maximum(n, 1.0), np.nan)


def lidar_depth_std(lookup, camera: CameraModel, R_GC: np.ndarray, p_GC: np.ndarray, P_G: np.ndarray,
                    floor_m: float, fallback_m: float) -> np.ndarray:
    """Along-ray std (N,) m of landmarks P_G (N, 3) placed on the depth of a prepared
    LidarDepthLookup (camera pose R_GC, p_GC; the lookup needs `lookup_rays` and `cell_px`).

    The lookup gives a feature the mean depth of its z-buffer cell, so on a slanted surface the
    feature's depth error is the depth change across the cell (it may sit anywhere in it):
    std^2 = floor_m^2 + (g_u^2 + g_v^2) / 12, with g_u, g_v the depth change (m) per cell in u and
    v from the lookup one cell to either side of the feature's pixel (one-sided where a side has no
    depth; at a depth edge the change, and the std, is large). fallback_m where neither side of
    either direction has a depth. The neighbours' depths are the cell means even with plane_fit, so
    the std (and the depth-edge test on it) is the same either way; for a plane-fit depth it is
    pessimistic on slanted surfaces (a std from the fit itself measured no better: tunnel 20 s
    seeds 1-6 LIVO ATE 0.0067-0.0070 vs 0.0066 m)."""
    P = np.asarray(P_G, np.float64).reshape(-1, 3)
    d0 = np.linalg.norm(P - p_GC, axis=1)
    # 1. the landmarks' pixels, and the rays one cell to either side in u and v
    px = camera.project((P - p_GC) @ R_GC)                                 # R_GC^T (P - p_GC), row-wise
    step = float(getattr(lookup, "cell_px", 8))
    offs = np.array([[step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    rays_C = camera.unproject((px[None] + offs[:, None]).reshape(-1, 2))
    # 2. their depths (distance along each ray) and the per-cell change, one-sided where a side is missing
    dn = np.asarray(lookup.lookup_rays(p_GC, rays_C @ R_GC.T, plane=False), np.float64).reshape(4, -1)
    g_u, g_v = _mean_finite(dn[0] - d0, d0 - dn[1]), _mean_finite(dn[2] - d0, d0 - dn[3])
    var = floor_m ** 2 + (np.nan_to_num(g_u) ** 2 + np.nan_to_num(g_v) ** 2) / 12.0
    return np.where(np.isfinite(g_u) | np.isfinite(g_v), np.sqrt(var), float(fallback_m))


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
    -> no camera update. chi2_gate: the camera gate's threshold (2 dof; None = camera.gate_chi2,
    0 = off; camera.gate none = off whatever it is; camera.gate says where it is applied).
    """

    def __init__(self, config: Config, calibration: dict | None = None, depth_lookup: DepthLookup | None = None,
                 *, min_features: int = 8, chi2_gate: float | None = None):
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
        self.chi2_gate = None if cc.gate == "none" else (float(cc.gate_chi2 if chi2_gate is None else chi2_gate) or None)
        self.timings_ms: dict = {}
        self.health: dict = {}
        self.last_model: CameraReprojModel | None = None
        self.last_landmark_update: LandmarkUpdate | None = None
        # landmark id -> (P_G it was anchored at, R_GI, p_GI, p_C in the anchor camera, 3x3 pose cov)
        self._anchors: dict[int, tuple] = {}
        self._prior_cov: np.ndarray | None = None
        self._gray: np.ndarray | None = None
        self._last_kf_index = -10**9

    # 1. time and tracking ---------------------------------------------------------------------
    def image_time_s(self, frame: CameraFrame, t0_ns: int = 0) -> float:
        """True exposure time (s since t0_ns) = stamp - camera_time_offset_s."""
        return (int(frame.stamp_ns) - int(t0_ns)) * 1e-9 - self.time_offset_s

    def prepare(self, frame: CameraFrame, stamp_s: float, R_prev_cur: np.ndarray | None = None) -> TrackFrame:
        """KLT-track `frame` taken at stamp_s (s); R_prev_cur optionally predicts the rotation."""
        t0 = time.perf_counter()
        self._gray = to_gray(frame.image, frame.encoding)
        tf = self.tracker.track(float(stamp_s), self._gray, R_prev_cur)
        self.timings_ms = {"track": (time.perf_counter() - t0) * 1e3}
        self.health = {"n_tracked": int(len(tf)), "n_landmarks": len(self.landmarks), "n_visible": 0,
                       "n_used": 0, "n_gated": 0, "nis": float("nan"), "nis_dof": 0,
                       "is_keyframe": bool(tf.is_keyframe)}
        self.last_model = None
        return tf

    # 2. measurement models --------------------------------------------------------------------
    @property
    def updates_extrinsic(self) -> bool:
        """Whether the camera update corrects the extrinsic (r_IC, p_IC): filter.estimate_extrinsic
        with anchored landmarks (camera.anchor_landmarks, the calibration mode) or, explicitly,
        camera.extrinsic_from_fixed_landmarks. A landmark held fixed in G was positioned with the
        extrinsic it would then "confirm" (no information: the extrinsic only absorbs landmark and
        pose errors and wanders), so by default the extrinsic stays at its calibration."""
        c = self.cfg
        return bool(c.filter.estimate_extrinsic
                    and (c.camera.anchor_landmarks or c.camera.extrinsic_from_fixed_landmarks))

    def models(self, tf: TrackFrame, nav: NavState, prior_cov: np.ndarray | None = None) -> list[MeasurementModel]:
        """The camera model over the landmarks visible in `tf` ([] when fewer than min_features).

        prior_cov: the 21x21 prior P (FilterState.P) for the innovation chi-square gate (and the
        anchor-pose covariance of the landmarks positioned at this image, camera.landmark_pose_cov)."""
        t0 = time.perf_counter()
        self._prior_cov = None if prior_cov is None else np.asarray(prior_cov, np.float64)
        vis = self.landmarks.visible(tf)
        t1 = time.perf_counter()
        self.timings_ms["visible"] = (t1 - t0) * 1e3
        self.health["n_visible"] = len(vis)
        if len(vis) < self.min_features:
            self.timings_ms["models"] = 0.0
            return []
        cc = self.cfg
        vis, anchors = self._anchored(vis)
        model = CameraReprojModel(self.camera, vis, cc.camera.pixel_noise_px, huber_px=cc.window.huber_px,
                                  chi2_gate=self.chi2_gate,
                                  estimate_extrinsic=self.updates_extrinsic,
                                  prior_cov=prior_cov, min_features=self.min_features, anchors=anchors,
                                  gate="prior" if cc.camera.gate == "none" else cc.camera.gate)   # none: no gate at all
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
        if hasattr(self.depth_lookup, "prepare_frame"):       # stereo depth (StereoDepthLookup)
            if (not tf.is_keyframe and self.health.get("n_visible", 0) < max(self.min_features, len(tf) // 2)
                    and self.landmarks._frame_index + 1 - self._last_kf_index >= 3):
                tf = dataclasses.replace(tf, is_keyframe=True)   # place new tracks now, not after parallax
            if tf.is_keyframe and self._gray is not None:
                self.depth_lookup.prepare_frame(tf, self._gray, R_GC, p_GC)
        upd = self.landmarks.add_frame(tf, R_GC, p_GC, self.depth_lookup)
        if upd.is_keyframe:
            self._last_kf_index = upd.frame_index
        self._update_anchors(tf, nav)
        self.timings_ms["landmarks"] = (time.perf_counter() - t0) * 1e3
        self.health.update(n_landmarks=int(upd.landmarks), triangulated=int(upd.triangulated),
                           depth_prior=int(upd.depth_prior))
        self.last_landmark_update = upd
        return upd

    def _update_anchors(self, tf: TrackFrame, nav: NavState) -> None:
        """Anchor the landmarks positioned (or re-positioned) at this image to its camera frame and
        IMU pose (see models.camera_reproj: the landmark then follows the online extrinsic)."""
        lms = self.landmarks.landmarks
        new = [(int(i), lm.P_G) for i in tf.ids if (lm := lms.get(int(i))) is not None and lm.P_G is not None
               and ((a := self._anchors.get(int(i))) is None or a[0] is not lm.P_G)]
        if new:
            P = np.array([q for _, q in new])
            p_I = (P - nav.p_GI) @ nav.R_GI                              # R_GI^T (P_G - p_GI)
            p_C = (p_I - nav.p_IC) @ nav.R_IC                            # R_IC^T (p_I - p_IC)
            cov = self._anchor_pose_cov(nav, p_I)
            for k, (i, q) in enumerate(new):
                self._anchors[i] = (q, nav.R_GI, nav.p_GI, p_C[k], cov[k])
        if len(self._anchors) > 2 * len(lms) + 256:                      # drop anchors of dead landmarks
            self._anchors = {i: a for i, a in self._anchors.items() if i in lms}

    def _anchor_pose_cov(self, nav: NavState, p_I: np.ndarray) -> np.ndarray:
        """(N, 3, 3) covariance of P_G from the anchor IMU pose: J P_pose J^T, J = [-R_GI [p_I]x, I]."""
        n = p_I.shape[0]
        if self._prior_cov is None or not self.cfg.camera.landmark_pose_cov:
            return np.zeros((n, 3, 3))
        cols = indices(("r_GI", "p_GI"))
        P6 = self._prior_cov[np.ix_(cols, cols)]
        S = np.zeros((n, 3, 3))
        S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -p_I[:, 2], p_I[:, 1], -p_I[:, 0]
        S = S - np.transpose(S, (0, 2, 1))
        J = np.concatenate([-(nav.R_GI @ S), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
        return J @ P6 @ np.transpose(J, (0, 2, 1))

    def _anchored(self, vis: VisibleLandmarks) -> tuple[VisibleLandmarks, LandmarkAnchors | None]:
        """The visible landmarks with their anchor-pose covariance added, and their anchors."""
        n = len(vis)
        R, p, pc = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.zeros((n, 3))
        valid, add = np.zeros(n, bool), np.zeros((n, 3, 3))
        for k, i in enumerate(vis.ids):
            a = self._anchors.get(int(i))
            if a is not None and a[0] is self.landmarks.landmarks[int(i)].P_G:
                R[k], p[k], pc[k], add[k], valid[k] = a[1], a[2], a[3], a[4], True
        if self.cfg.camera.landmark_pose_cov and valid.any():
            vis = dataclasses.replace(vis, cov_G=np.where(np.isfinite(vis.cov_G), vis.cov_G, 0.0) + add)
        if not (self.cfg.camera.anchor_landmarks and self.cfg.filter.estimate_extrinsic and valid.any()):
            return vis, None
        return vis, LandmarkAnchors(R, p, pc, valid)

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


def _ray_in_camera(pose, ray_origin_G, ray_dir_G) -> np.ndarray | None:
    """The ray direction in the camera frame of `pose` = (R_GC, p_GC), or None when there is no
    pose, the ray starts elsewhere (the lookup was prepared for another pose) or points backwards."""
    if pose is None:
        return None
    R_GC, p_GC = pose
    if np.linalg.norm(np.asarray(ray_origin_G) - p_GC) > 1e-6:
        return None
    u_C = R_GC.T @ np.asarray(ray_dir_G, np.float64)
    return u_C if u_C[2] > 1e-6 else None


def _lens_is_injective(camera: CameraModel, n: int = 161) -> bool:
    """Whether the lens maps distinct rays to distinct pixels over the region LidarDepthLookup
    projects (radtan: the pinhole frustum widened 1.5x; equidistant: the front hemisphere): the
    distortion Jacobian's determinant stays positive on an n x n grid and, along the radius, the
    distorted radius grows. LidarDepthLookup's lazy mode needs this (no fold-back)."""
    if camera.distortion_model == "radtan":
        lim_x = 1.5 * max(camera.cx, camera.width - camera.cx) / camera.fx
        lim_y = 1.5 * max(camera.cy, camera.height - camera.cy) / camera.fy
    elif camera.distortion_model == "equidistant":
        lim_x = lim_y = 50.0                              # ~89 deg off axis
    else:
        return True
    g = np.linspace(-1.0, 1.0, n)
    xy = np.stack(np.meshgrid(g * lim_x, g * lim_y), axis=-1).reshape(-1, 2)
    d, J = camera.distort_jacobian(xy)
    if not (np.isfinite(J).all() and (np.linalg.det(J) > 0.0).all()):
        return False
    r = np.linspace(0.0, np.hypot(lim_x, lim_y), 4 * n)[:, None] * np.array([[np.sqrt(0.5), np.sqrt(0.5)]])
    rd = np.linalg.norm(camera.distort(r), axis=1)
    return bool(np.all(np.diff(rd) > 0.0))


class LidarDepthLookup:
    """LiDAR-map depth prior for new landmarks (Section IV-H: visual landmarks on the LiDAR map).

    Keeps the world points (G, m) of the last `keep_scans` inserted scans. `prepare(R_GC, p_GC)`
    projects them into the camera at a keyframe pose and keeps one depth per cell of `cell_px`
    pixels (a coarse z-buffer): the mean depth of the cell's points within max(`near_band_m`,
    `near_band_rel` x depth) of its nearest point, i.e. the front surface averaged over its noise.
    (The nearest point alone is the minimum of noisy ranges: on the simulated building it put
    landmarks a median 5.5 cm in front of the surface, 1.2 cm with the mean; building LIVO ATE
    0.045 -> 0.033 m, tunnel 0.234 -> 0.019 m.) Calling the lookup with (ray_origin_G, unit
    ray_dir_G) then returns the distance (m) along the ray to that depth, or None when the cell saw
    no point, the ray is behind the camera, or the cell's farthest point lies more than
    `max_spread_rel` of the depth behind it (a depth edge). Matches `vision.landmarks.DepthLookup`;
    `lookup_rays(ray_origin_G, ray_dirs_G)` answers N rays at once (NaN = None).
    `lazy=True`: prepare() keeps only the pose (returns -1) and each lookup computes the z-buffer
    cells its rays need (and their 3 x 3 neighbours), the same numbers as the full z-buffer
    (replayed tunnel / demo keyframes: every cell equal). Per keyframe (prepare + the landmarks'
    lookups, process CPU, same process, loaded machine): demo 7.4 -> 5.2 ms, tunnel 11.9 -> 6.6 ms.
    Needs a lens without fold-back (_lens_is_injective), else it stays eager.
    `plane_fit=True` (camera.depth_plane_fit): the z-buffer also keeps its points, and a ray's depth
    is where it cuts the plane through the front-surface points of the 2 x 2 cells around its pixel
    (_plane_depths; the cell mean where no well-spread plane fits). The cell mean's error is the
    depth change across the cell on a slanted surface: on the simulated building the plane fit
    brought the LiDAR-placed landmarks' depth error from 2.8 to 0.7 cm median at placement.
    """

    def __init__(self, camera: CameraModel, *, keep_scans: int = 10, cell_px: int = 8,
                 max_spread_rel: float = 0.2, max_points: int = 400_000, near_band_m: float = 0.15,
                 near_band_rel: float = 0.05, lazy: bool = False, plane_fit: bool = False):
        self.camera = camera
        # plane_fit: depths from a plane through the points of the 2 x 2 cells around the ray (_plane_depths)
        self.plane_fit = bool(plane_fit)
        self._pts: list[tuple[np.ndarray, ...]] = []       # plane_fit: (cell, x, y, Z) of the computed cells
        self._csr: tuple[np.ndarray, ...] | None = None   # the same sorted by cell, with the cell starts
        # lazy: prepare() only stores the pose; a lookup computes the cells it needs (_fill_cells).
        # Needs a lens without fold-back (a point outside a cell's footprint never lands in it)
        self.lazy = bool(lazy) and _lens_is_injective(camera)
        self._lazy_scans: list[np.ndarray] | None = None   # the scans of the prepared pose
        self._buf_out = np.empty((0, 1, 3))                # lazy: scratch of _candidate_test
        self._buf_ok = np.empty((0, 1), np.uint8)
        self.near_band_m, self.near_band_rel = float(near_band_m), float(near_band_rel)
        self.keep_scans = int(keep_scans)
        self.cell_px = int(cell_px)
        self.max_spread_rel = float(max_spread_rel)
        self.max_points = int(max_points)
        self._scans: list[np.ndarray] = []
        self._cat: np.ndarray | None = None               # the scans concatenated (rebuilt after add_points)
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._ncols = (camera.width + self.cell_px - 1) // self.cell_px
        ncells = self._ncols * ((camera.height + self.cell_px - 1) // self.cell_px)
        self._zmin = np.full(ncells, np.inf)
        self._zmax = np.full(ncells, -np.inf)
        self._zdepth = self._zmin                         # per-cell depth returned (near-band mean), m
        self._done = np.zeros(ncells, bool)               # lazy: cells computed for the current pose
        self._boxes = self._footprints(np.arange(ncells)) if self.lazy else None

    def __len__(self) -> int:
        return int(sum(s.shape[0] for s in self._scans))

    def add_points(self, points_G: np.ndarray) -> None:
        """Remember one inserted scan's world points (N, 3) m."""
        pts = np.asarray(points_G, np.float64).reshape(-1, 3)
        if pts.shape[0]:
            self._scans.append(pts)
            self._cat = None
        while len(self._scans) > self.keep_scans or (len(self._scans) > 1 and len(self) > self.max_points):
            self._scans.pop(0)

    def prepare(self, R_GC: np.ndarray, p_GC: np.ndarray) -> int:
        """Build the z-buffer at camera pose (R_GC, p_GC); returns the number of points in view.

        Works in chunks of _CHUNK points (arrays of ~100 kB, which the allocator recycles: fresh
        multi-MB temporaries cost page faults, several ms per call on a busy machine) and on
        coordinate columns: camera frame R_GC^T (P - p_GC), depth and frustum culls, the lens
        projection of the survivors (CameraModel.project_xyz), then the per-cell min / max depth.
        Every step is the arithmetic of the one-pass (N, 3) computation, so the z-buffer is the same
        to the bit. With `lazy`, only the pose (and the current points) are kept and -1 is returned:
        each lookup then computes the cells its rays need (_fill_cells, the same numbers)."""
        R, p = np.asarray(R_GC, np.float64), np.asarray(p_GC, np.float64)
        self._pose = (R, p)
        self._zmin.fill(np.inf)
        self._zmax.fill(-np.inf)
        self._zdepth = self._zmin
        self._lazy_scans = None
        self._pts, self._csr = [], None
        if not self._scans:
            self._done.fill(True)
            return 0
        if self.lazy:                                       # the scans of now (add_points after this
            self._zdepth = np.full(self._zmin.size, np.inf)  # prepare does not change them)
            self._done.fill(False)
            self._lazy_scans = list(self._scans)
            return -1
        if self._cat is None or self._cat.shape[0] != len(self):
            self._cat = np.concatenate(self._scans) if len(self._scans) > 1 else self._scans[0]
        self._done.fill(True)
        cells, depths = [], []
        for s in range(0, self._cat.shape[0], _CHUNK):                    # chunks of ~100 kB arrays:
            c, z = self._zbuffer((self._cat[s:s + _CHUNK] - p) @ R)       # the allocator recycles them
            cells.append(c)
            depths.append(z)
        cell, Z = np.concatenate(cells), np.concatenate(depths)
        self._near_mean(cell, Z)
        return int(Z.size)

    def _near_mean(self, cell: np.ndarray, Z: np.ndarray) -> None:
        """self._zdepth: each cell's mean depth over its points within the near band of its nearest
        point self._zmin (the front surface; farther points behind a depth edge are left out)."""
        z0 = self._zmin[cell]
        near = Z <= z0 + np.maximum(self.near_band_m, self.near_band_rel * z0)
        n = self._zmin.size
        total = np.bincount(cell[near], weights=Z[near], minlength=n)
        count = np.bincount(cell[near], minlength=n)
        self._zdepth = np.where(count > 0, total / np.maximum(count, 1), np.inf)

    def _zbuffer(self, p_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Add camera-frame points R_GC^T (P - p_GC) (n, 3) to the nearest/farthest z-buffer; returns
        the (cell index, depth) of those that land in the image."""
        X, Y, Z = p_C[:, 0], p_C[:, 1], p_C[:, 2]                           # 1. columns
        sel = Z > 0.05
        if not sel.all():
            sel = np.flatnonzero(sel)
            X, Y, Z = X[sel], Y[sel], Z[sel]
        keep = self._in_frustum_xyz(X, Y, Z)                              # 2. cull, then the lens
        if keep is not None:
            X, Y, Z = X[keep], Y[keep], Z[keep]
        u, v = self.camera.project_xyz(X, Y, Z)
        with np.errstate(invalid="ignore"):
            ok = (u >= 0.0) & (u <= self.camera.width - 1) & (v >= 0.0) & (v <= self.camera.height - 1)
        if not ok.all():
            u, v, Z = u[ok], v[ok], Z[ok]
            if self.plane_fit:
                X, Y = X[ok], Y[ok]
        # 3. z-buffer (u, v >= 0: truncation = floor)
        cell = (v.astype(np.int64) // self.cell_px) * self._ncols + u.astype(np.int64) // self.cell_px
        if self.plane_fit:
            self._keep_points(cell, X, Y, Z)
        np.minimum.at(self._zmin, cell, Z)
        np.maximum.at(self._zmax, cell, Z)
        return cell, Z

    def _in_frustum_xyz(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> np.ndarray | None:
        """For radtan lenses: the points inside the undistorted pinhole frustum widened 1.5x (a
        cheap cull before the exact distorted projection, where the radial polynomial can fold far
        off-axis points back into the image); None when all are inside. Equidistant lenses can see
        beyond any pinhole frustum, so only the depth test (Z > 0.05 m, done before) applies."""
        cam = self.camera
        if cam.distortion_model != "radtan":
            return None
        lim_x = 1.5 * max(cam.cx, cam.width - cam.cx) / cam.fx
        lim_y = 1.5 * max(cam.cy, cam.height - cam.cy) / cam.fy
        ok = (np.abs(X) <= lim_x * Z) & (np.abs(Y) <= lim_y * Z)
        return None if ok.all() else np.flatnonzero(ok)

    def __call__(self, ray_origin_G: np.ndarray, ray_dir_G: np.ndarray) -> float | None:
        if self.lazy or self.plane_fit:
            d = self.lookup_rays(ray_origin_G, np.asarray(ray_dir_G, np.float64).reshape(1, 3))[0]
            return None if np.isnan(d) else float(d)
        u_C = _ray_in_camera(self._pose, ray_origin_G, ray_dir_G)
        if u_C is None:
            return None
        px = self.camera.project(u_C[None] / u_C[2])
        if not bool(self.camera.in_image(px)[0]):
            return None
        u, v = int(px[0, 0]), int(px[0, 1])
        c = (v // self.cell_px) * self._ncols + u // self.cell_px
        z0, z1 = self._zdepth[c], self._zmax[c]
        if not np.isfinite(z0) or z1 - z0 > self.max_spread_rel * z0:
            return None
        return float(z0 / u_C[2])

    def lookup_rays(self, ray_origin_G: np.ndarray, ray_dirs_G: np.ndarray, plane: bool | None = None) -> np.ndarray:
        """`__call__` for N unit rays (N, 3) from one origin at once: depths (N,) m, NaN where
        `__call__` returns None (the same numbers: each ray is rotated into C as there, the lens
        projection and cell lookup work on all rows together). With `plane_fit` a ray whose 2 x 2
        cells hold a well-spread local plane gets the depth where it cuts that plane (_plane_depths),
        the others the cell mean; plane=False gives the cell mean for every ray (the z-buffer keeps
        points only with plane_fit, so plane=True alone adds nothing)."""
        D = np.asarray(ray_dirs_G, np.float64).reshape(-1, 3)
        out = np.full(len(D), np.nan)
        if self._pose is None or not len(D) or np.linalg.norm(np.asarray(ray_origin_G) - self._pose[1]) > 1e-6:
            return out
        R_GC = self._pose[0]
        U = D @ R_GC                                                     # R_GC^T d row-wise, as _ray_in_camera
        front = U[:, 2] > 1e-6
        if not front.any():
            return out
        rows = np.flatnonzero(front)
        U = U[rows]
        px = self.camera.project(U / U[:, 2:3])
        inside = self.camera.in_image(px)
        rows, U, px = rows[inside], U[inside], px[inside]
        c = (px[:, 1].astype(np.int64) // self.cell_px) * self._ncols + px[:, 0].astype(np.int64) // self.cell_px
        if not self._done[c].all():
            self._fill_cells(c)
        z0, z1 = self._zdepth[c], self._zmax[c]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(z0) & ~(z1 - z0 > self.max_spread_rel * z0)
        out[rows[ok]] = z0[ok] / U[ok, 2]
        if (self.plane_fit if plane is None else plane) and ok.any():
            Zp = self._plane_depths(px[ok], U[ok])
            fit = np.isfinite(Zp)
            out[rows[ok][fit]] = Zp[fit] / U[ok][fit, 2]
        return out

    def _keep_points(self, cell: np.ndarray, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> None:
        """plane_fit: remember the (cell, x = X / Z, y = Y / Z, Z) of points entering the z-buffer."""
        self._pts.append((cell.copy(), X / Z, Y / Z, Z.copy()))
        self._csr = None

    def _cell_points(self) -> tuple[np.ndarray, ...]:
        """The kept points sorted by cell: (starts (ncells + 1,), x, y, Z)."""
        if self._csr is None:
            cell = np.concatenate([q[0] for q in self._pts]) if self._pts else np.zeros(0, np.int64)
            order = np.argsort(cell, kind="stable")
            cols = [np.concatenate([q[j] for q in self._pts])[order] if self._pts else np.zeros(0) for j in (1, 2, 3)]
            starts = np.searchsorted(cell[order], np.arange(self._zmin.size + 1))
            self._csr = (starts, *cols)
        return self._csr

    def _plane_depths(self, px: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Z (N,) m where the camera-frame unit rays U (N, 3) through pixels px (N, 2) cut the local
        LiDAR plane, NaN where there is none. 1. the points of the 2 x 2 cells nearest each pixel
        (a 2 cell_px square holding it at least cell_px / 2 from its border); 2. those within the
        near band (max(near_band_m, near_band_rel Z)) of their nearest point (the front surface);
        3. least squares of the inverse depth w = 1 / Z = a + b x + c y over them (exact for a
        plane: n^T X = d gives 1 / Z = n^T (x, y, 1) / d), needing >= 6 points spread >= 1 px in
        every direction; 4. Z = 1 / w at the ray, kept when it lies within the band of the points'
        depths (no extrapolation across the patch)."""
        cs, nc = self.cell_px, self._ncols
        nr = self._zmin.size // nc
        starts, xs, ys, zs = self._cell_points()
        out = np.full(len(px), np.nan)
        if not zs.size or nc < 2 or nr < 2:
            return out
        c0 = np.clip(np.floor(px[:, 0] / cs - 0.5).astype(np.int64), 0, nc - 2)      # 1. 2 x 2 blocks
        r0 = np.clip(np.floor(px[:, 1] / cs - 0.5).astype(np.int64), 0, nr - 2)
        block = (r0[:, None] + np.array([0, 0, 1, 1])) * nc + c0[:, None] + np.array([0, 1, 0, 1])
        lo, cnt = starts[block].ravel(), (starts[block + 1] - starts[block]).ravel()
        ray = np.repeat(np.repeat(np.arange(len(px)), 4), cnt)
        first = np.repeat(np.cumsum(cnt) - cnt, cnt)
        idx = np.repeat(lo, cnt) + np.arange(int(cnt.sum())) - first
        if not idx.size:
            return out
        x, y, z = xs[idx], ys[idx], zs[idx]
        zmin = self._zmin[block].min(axis=1)              # 2. front surface (the cells' nearest points)
        z0 = zmin[ray]
        near = z <= z0 + np.maximum(self.near_band_m, self.near_band_rel * z0)
        ray, x, y, z = ray[near], x[near], y[near], z[near]
        w = 1.0 / z
        m = [np.bincount(ray, weights=v, minlength=len(px)) for v in
             (np.ones_like(w), x, y, w, x * x, x * y, y * y, x * w, y * w)]
        n = m[0]
        with np.errstate(invalid="ignore", divide="ignore"):                           # 3. the fit, centred
            mx, my, mw = m[1] / n, m[2] / n, m[3] / n
            sxx, sxy, syy = m[4] / n - mx * mx, m[5] / n - mx * my, m[6] / n - my * my
            sxw, syw = m[7] / n - mx * mw, m[8] / n - my * mw
            det = sxx * syy - sxy * sxy
            lam_min = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
            b, c = (syy * sxw - sxy * syw) / det, (sxx * syw - sxy * sxw) / det
            wr = mw + b * (U[:, 0] / U[:, 2] - mx) + c * (U[:, 1] / U[:, 2] - my)    # 4. at the ray
            Zr = 1.0 / wr
        zmax = np.full(len(px), -np.inf)
        np.maximum.at(zmax, ray, z)
        band = np.maximum(self.near_band_m, self.near_band_rel * zmin)
        ok = (n >= 6) & (lam_min * self.camera.focal_px ** 2 >= 1.0) & (wr > 0) \
            & (Zr >= zmin - band) & (Zr <= zmax + band)
        out[ok] = Zr[ok]
        return out

    def along_ray_std(self, R_GC: np.ndarray, p_GC: np.ndarray, P_G: np.ndarray, floor_m: float,
                      fallback_m: float) -> np.ndarray:
        """`lidar_depth_std` of landmarks P_G (N, 3) seen from the prepared pose (R_GC, p_GC): the
        along-ray std (N,) m of their LiDAR depth (LandmarkManager asks at placement)."""
        return lidar_depth_std(self, self.camera, R_GC, p_GC, P_G, floor_m, fallback_m)

    def _fill_cells(self, cells: np.ndarray) -> None:
        """Lazy mode: the z-buffer cells `cells` for the prepared pose, exactly as the full prepare
        computes them. 1. candidates: points whose undistorted (pinhole) pixel lies in the footprint
        of a needed cell, i.e. the bounding box of its undistorted outline, widened by 2 px (tested on
        a raster of _RASTER_PX pixels, rounded outwards: a superset); 2. the full prepare's
        arithmetic on them (cull, lens, cell); 3. min / max / near-band mean of the needed cells
        (each cell's points in the same order: the same sums). The 3 x 3 cells around each needed
        one are filled in the same pass (neighbouring-cell lookups, e.g. lidar_depth_std, then need
        no second scan of the points)."""
        need = self._needed_cells(cells)
        if not need.size:
            return
        self._done[need] = True
        scans, (R, p) = self._lazy_scans, self._pose
        boxes = None if self._boxes is None else self._boxes[need]
        if not scans or boxes is None or not np.isfinite(boxes).all():
            if scans:                                         # cannot bound a footprint: all cells
                self._fill_all(np.concatenate(scans), R, p)
            return
        test = self._candidate_test(R, p, boxes)
        rows = [(P[k] - p) @ R for P in scans if (k := test(P)).size]   # scan by scan, in order
        if rows:                                              # exact, as the full prepare's rows
            self._cells_from(np.concatenate(rows) if len(rows) > 1 else rows[0], need)

    def _needed_cells(self, cells: np.ndarray) -> np.ndarray:
        """The cells not yet computed among `cells` and their 3 x 3 neighbours (ascending)."""
        nrows = self._zmin.size // self._ncols
        mark = np.zeros((nrows + 2, self._ncols + 2), bool)   # one cell of padding on every side
        r, c = np.divmod(np.asarray(cells, np.int64), self._ncols)
        mark[r + 1, c + 1] = True
        grown = np.zeros((nrows, self._ncols), bool)
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                grown |= mark[dr:dr + nrows, dc:dc + self._ncols]
        grown = grown.ravel()
        grown &= ~self._done
        return np.flatnonzero(grown)

    def _candidate_test(self, R: np.ndarray, p: np.ndarray, boxes: np.ndarray):
        """test(P) -> indices (ascending) of the points P (n, 3) whose pinhole pixel at the prepared
        pose lies in one of the footprint boxes (K, 4) (u0, u1, v0, v1) with Z > 0.05 m, or close to
        them (a superset: boxes rounded outwards to a raster of _RASTER_PX px). One pass of
        cv2.perspectiveTransform (raster coordinates and 1 / Z), one cv2.inRange, one raster lookup."""
        import cv2  # noqa: PLC0415

        q, cam = _RASTER_PX, self.camera
        u0, v0 = np.floor(boxes[:, 0].min()), np.floor(boxes[:, 2].min())
        c0 = ((boxes[:, 0] - u0) // q).astype(np.int64)
        c1 = (np.ceil(boxes[:, 1] - u0) // q).astype(np.int64)
        r0 = ((boxes[:, 2] - v0) // q).astype(np.int64)
        r1 = (np.ceil(boxes[:, 3] - v0) // q).astype(np.int64)
        nu, nv = int(c1.max()) + 1, int(r1.max()) + 1
        pad = np.zeros(nv * nu + 1, bool)                     # index 0: outside the raster
        dr, dc = np.arange(int((r1 - r0).max()) + 1), np.arange(int((c1 - c0).max()) + 1)
        rr = r0[:, None, None] + dr[None, :, None] + 0 * dc[None, None, :]
        cc = c0[:, None, None] + 0 * dr[None, :, None] + dc[None, None, :]
        inb = (rr <= r1[:, None, None]) & (cc <= c1[:, None, None])
        pad[rr[inb] * nu + cc[inb] + 1] = True
        # raster coordinates ((pinhole pixel - (u0, v0)) / q) and 1 / Z: rows K R^T (x - p) / q, w = Z
        Rt = R.T
        M = np.zeros((4, 4))
        M[0, :3] = (cam.fx * Rt[0] + (cam.cx - u0) * Rt[2]) / q
        M[1, :3] = (cam.fy * Rt[1] + (cam.cy - v0) * Rt[2]) / q
        M[3, :3] = Rt[2]
        M[:, 3] = -(M[:, :3] @ p)
        M[2] = (0.0, 0.0, 0.0, 1.0)
        lo, hi = (0.0, 0.0, 1e-30), (nu - 1e-4, nv - 1e-4, 20.0)   # in the raster, 0 < 1/Z <= 20

        def test(P: np.ndarray) -> np.ndarray:
            n = P.shape[0]
            if self._buf_out.shape[0] < n:                    # scratch, grown geometrically
                cap = max(n, 2 * self._buf_out.shape[0])
                self._buf_out, self._buf_ok = np.empty((cap, 1, 3)), np.empty((cap, 1), np.uint8)
            out3 = cv2.perspectiveTransform(P.reshape(-1, 1, 3), M, self._buf_out[:n])
            ok = cv2.inRange(out3, lo, hi, self._buf_ok[:n])
            out = out3.reshape(-1, 3)
            with np.errstate(invalid="ignore"):               # rows outside (not ok) may not fit int32
                flat = out[:, 1].astype(np.int32)             # u, v >= 0 where ok: truncation = floor
                flat *= np.int32(nu)
                flat += out[:, 0].astype(np.int32)
            flat += np.int32(1)
            np.copyto(flat, 0, where=ok.ravel() == 0)
            return np.flatnonzero(pad[flat])
        return test

    def _cells_from(self, p_C: np.ndarray, need: np.ndarray) -> None:
        """Steps 2-3 of _fill_cells on camera-frame candidate points (n, 3)."""
        X, Y, Z = p_C[:, 0], p_C[:, 1], p_C[:, 2]
        sel = Z > 0.05                                        # as _zbuffer
        if not sel.all():
            X, Y, Z = X[sel], Y[sel], Z[sel]
        keep = self._in_frustum_xyz(X, Y, Z)
        if keep is not None:
            X, Y, Z = X[keep], Y[keep], Z[keep]
        u, v = self.camera.project_xyz(X, Y, Z)
        with np.errstate(invalid="ignore"):
            ok = (u >= 0.0) & (u <= self.camera.width - 1) & (v >= 0.0) & (v <= self.camera.height - 1)
        u, v, Z = u[ok], v[ok], Z[ok]
        cell = (v.astype(np.int64) // self.cell_px) * self._ncols + u.astype(np.int64) // self.cell_px
        want = np.zeros(self._zmin.size, bool)
        want[need] = True
        sel = want[cell]
        if self.plane_fit:
            self._keep_points(cell[sel], X[ok][sel], Y[ok][sel], Z[sel])
        cell, Z = cell[sel], Z[sel]
        np.minimum.at(self._zmin, cell, Z)
        np.maximum.at(self._zmax, cell, Z)
        z0 = self._zmin[cell]
        near = Z <= z0 + np.maximum(self.near_band_m, self.near_band_rel * z0)
        total = np.bincount(cell[near], weights=Z[near], minlength=self._zmin.size)
        count = np.bincount(cell[near], minlength=self._zmin.size)
        self._zdepth[need] = np.where(count[need] > 0, total[need] / np.maximum(count[need], 1), np.inf)

    def _fill_all(self, P: np.ndarray, R: np.ndarray, p: np.ndarray) -> None:
        """Lazy fallback: every cell (the full prepare's z-buffer)."""
        cells, depths = [], []
        for s in range(0, P.shape[0], _CHUNK):
            c, z = self._zbuffer((P[s:s + _CHUNK] - p) @ R)
            cells.append(c)
            depths.append(z)
        self._near_mean(np.concatenate(cells), np.concatenate(depths))
        self._done.fill(True)

    def _footprints(self, cells: np.ndarray) -> np.ndarray | None:
        """(K, 4) boxes u0, u1, v0, v1 in undistorted (pinhole) pixels holding the undistorted outline
        of each cell (8 outline points, 2 px margin); NaN rows where an outline does not undistort."""
        cam, c = self.camera, self.cell_px
        cu, cv = (cells % self._ncols) * c, (cells // self._ncols) * c
        ou = np.array([0.0, 0.5, 1.0, 1.0, 1.0, 0.5, 0.0, 0.0])[None] * c + cu[:, None]     # outline (K, 8)
        ov = np.array([0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.5])[None] * c + cv[:, None]
        xy, conv = cam.pixel_to_normalized(np.column_stack([ou.ravel(), ov.ravel()]), return_converged=True)
        pu = (cam.fx * xy[:, 0] + cam.cx).reshape(len(cells), -1)
        pv = (cam.fy * xy[:, 1] + cam.cy).reshape(len(cells), -1)
        m = 2.0
        boxes = np.column_stack([pu.min(axis=1) - m, pu.max(axis=1) + m, pv.min(axis=1) - m, pv.max(axis=1) + m])
        boxes[~conv.reshape(len(cells), -1).all(axis=1)] = np.nan
        return boxes


class StereoDepthLookup:
    """Depth of new landmarks from a second calibrated camera (stereo, e.g. EuRoC cam1 beside cam0).

    `add_image(image, stamp_s, encoding)` keeps the second camera's recent images (time base of the
    first camera's `VisualFrontEnd.image_time_s`). At each keyframe the front end calls
    `prepare_frame(tf, gray_left, R_GC, p_GC)`: the keyframe's features are KLT-matched into the
    right image of the same time (forward-backward check), kept when within `max_epipolar_px` of
    their epipolar line, and triangulated from the two rays (midpoint); depths whose stereo
    standard deviation d^2 sigma / (f b) exceeds `max_depth_std_m` are dropped. Calling the lookup
    with (ray_origin_G, unit ray_dir_G) of one of those features returns its distance along the ray
    (m), else None. Matches `vision.landmarks.DepthLookup`.

    camera_left / camera_right: CameraModel; T_IC_left / T_IC_right: 4x4 camera-in-IMU extrinsics.
    """

    def __init__(self, camera_left: CameraModel, camera_right: CameraModel, T_IC_left, T_IC_right, *,
                 keep: int = 4, max_epipolar_px: float = 2.0, fb_max_err_px: float = 1.0,
                 max_depth_std_m: float = 0.3, pixel_noise_px: float = 1.0, window_px: int = 21, levels: int = 3):
        T_lr = np.linalg.inv(np.asarray(T_IC_left, np.float64)) @ np.asarray(T_IC_right, np.float64)
        self.R_lr, self.t_lr = T_lr[:3, :3], T_lr[:3, 3]              # x_left = R_lr x_right + t_lr
        self.baseline_m = float(np.linalg.norm(self.t_lr))
        if self.baseline_m < 1e-3:
            raise CalibrationError("stereo depth needs two cameras at least 1 mm apart (check T_IC of both cameras)")
        self.left, self.right = camera_left, camera_right
        self.keep, self.max_epipolar_px, self.fb_max_err_px = int(keep), float(max_epipolar_px), float(fb_max_err_px)
        self.max_depth_std_m, self.pixel_noise_px = float(max_depth_std_m), float(pixel_noise_px)
        self._lk = dict(winSize=(int(window_px), int(window_px)), maxLevel=int(levels))
        self._images: list[tuple[float, np.ndarray]] = []
        self._pose: tuple[np.ndarray, np.ndarray] | None = None
        self._xy = np.zeros((0, 2))
        self._depth = np.zeros(0)
        self.last_counts: dict = {}

    def add_image(self, image: np.ndarray, stamp_s: float, encoding: str = "mono8") -> None:
        self._images.append((float(stamp_s), to_gray(image, encoding)))
        del self._images[:-self.keep]

    def prepare_frame(self, tf: TrackFrame, gray_left: np.ndarray, R_GC: np.ndarray, p_GC: np.ndarray) -> int:
        """Stereo depths of the features of keyframe `tf` (camera pose R_GC, p_GC); returns how many."""
        import cv2  # noqa: PLC0415

        self._pose, self._xy, self._depth = (np.asarray(R_GC, np.float64), np.asarray(p_GC, np.float64)), \
            np.zeros((0, 2)), np.zeros(0)
        right = [im for t, im in self._images if abs(t - tf.stamp_s) < 1e-3]
        if not right or len(tf) == 0:
            self.last_counts = {"matched": 0}
            return 0
        # 1. KLT left -> right and back
        p0 = tf.px.astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(gray_left, right[-1], p0, None, **self._lk)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(right[-1], gray_left, p1, None, **self._lk)
        ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((pb - p0)[:, 0], axis=1) < self.fb_max_err_px)
        px1 = p1[:, 0].astype(np.float64)
        ok &= self.right.in_image(px1)
        # 2. rays in the left camera frame, epipolar distance, midpoint triangulation
        xy0, xy1 = tf.xy, self.right.pixel_to_normalized(px1)
        r0 = np.column_stack([xy0, np.ones(len(tf))])
        r1 = np.column_stack([xy1, np.ones(len(tf))]) @ self.R_lr.T                    # right rays in left
        n = np.cross(r1, self.t_lr)                                                    # epipolar plane normal
        epi = np.abs(np.sum(r0 * n, axis=1)) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(r0, axis=1), 1e-12)
        ok &= epi * self.left.focal_px < self.max_epipolar_px
        a, b, c = np.sum(r0 * r0, 1), np.sum(r0 * r1, 1), np.sum(r1 * r1, 1)
        d, e = np.sum(r0 * self.t_lr, 1), np.sum(r1 * self.t_lr, 1)
        den = a * c - b * b
        s0 = np.where(den > 1e-12, (d * c - b * e) / np.where(den > 1e-12, den, 1.0), np.nan)   # left ray scale
        z = s0                                                                         # r0 has z = 1: depth
        std = z * z * self.pixel_noise_px / (self.left.focal_px * self.baseline_m)
        ok &= np.isfinite(z) & (z > 0.1) & (std <= self.max_depth_std_m)
        self._xy, self._depth = xy0[ok].copy(), (z * np.linalg.norm(r0, axis=1))[ok]   # distance along the ray
        self.last_counts = {"features": int(len(tf)), "matched": int(ok.sum())}
        return int(ok.sum())

    def __call__(self, ray_origin_G: np.ndarray, ray_dir_G: np.ndarray) -> float | None:
        u_C = _ray_in_camera(self._pose, ray_origin_G, ray_dir_G) if self._depth.size else None
        if u_C is None:
            return None
        k = int(np.argmin(np.sum((self._xy - u_C[:2] / u_C[2]) ** 2, axis=1)))
        if np.sum((self._xy[k] - u_C[:2] / u_C[2]) ** 2) > 1e-12:
            return None
        return float(self._depth[k])


__all__ = ["VisualFrontEnd", "ImageProcessed", "LidarDepthLookup", "StereoDepthLookup", "camera_pose", "to_rgb",
           "lidar_depth_std"]


class CameraUpdateHandler:
    """Adapter between the estimator's camera seam (`Estimator.set_camera_handler`) and the front end.

    Each image, at its true exposure time (stamp - camera_time_offset_s), runs one camera-only
    propagate-and-update step (m_l = 0, R2LIVE Section IV-I): KLT tracking, the reprojection model
    of the visible landmarks through `esikf.iterated_update`, then triangulation of new landmarks
    at the updated pose. It keeps the last image and camera pose so the LiDAR map points inserted
    next can be coloured (`colour`).

    Sliding window (R2LIVE Section V; window_worker.WindowIntegration, when window.enabled and the
    window modules are present): every consumed IMU sample arrives through `on_imu` (the
    estimator's hook); each keyframe is snapshot after its update; the newest finished window
    result (landmarks, extrinsic, t_d) is applied at the START of the next camera update, never
    during one; `finish(fs)` (Estimator.finish) drains the worker. imu_config: the recording's IMU
    noise model (Estimator.imu_cfg) for the preintegration; defaults to config.imu.
    """

    def __init__(self, frontend: VisualFrontEnd, config: Config, emit=None, imu_config=None):
        self.vio = frontend
        self.cfg = config
        self.emit = emit
        self.imu_cfg = imu_config or config.imu
        self.td0_s = float(frontend.time_offset_s)
        self._window_on = bool(config.window.enabled)
        self.window = None                        # WindowIntegration, created at the first image
        self._td_used: dict[int, float] = {}      # frame stamp ns -> t_d its exposure time used
        self._last_imu = None                     # (t_s, ImuSample) before the window exists
        self._last_R_GC: np.ndarray | None = None
        self._last_image: tuple[np.ndarray, str, NavState] | None = None
        # LiDAR depth prior for new landmarks, fed by the map points passed to `colour` (unless the
        # front end was given its own depth lookup)
        self.depth = LidarDepthLookup(frontend.camera, lazy=True, plane_fit=config.camera.depth_plane_fit) \
            if frontend.depth_lookup is None else None

    @property
    def max_delay_s(self) -> float:
        """How late an image may arrive after its exposure time: the camera time offset plus two IMU
        periods (an image stamped with the same time as an IMU sample may come after it)."""
        margin = float(self.cfg.window.time_offset_max_change_s) if (
            self._window_on and self.cfg.window.estimate_time_offset) else 0.0
        return max(0.0, float(self.vio.time_offset_s) + margin) + 2.0 / float(self.cfg.imu.rate_hz)

    @property
    def time_offset_s(self) -> float:
        """The camera time offset in use (s; the window's estimate once it has one)."""
        return float(self.vio.time_offset_s)

    def image_stamp_ns(self, frame: CameraFrame) -> int:
        td = float(self.vio.time_offset_s)
        if self.window is not None:
            self._td_used[int(frame.stamp_ns)] = td
        return int(frame.stamp_ns - round(td * 1e9))

    def on_imu(self, t_s: float, sample) -> None:
        """Every IMU sample the estimator consumes (after the work stamped before it)."""
        if self.window is not None:
            self.window.on_imu(t_s, sample.gyro_rad_s, sample.accel_m_s2)
        else:
            self._last_imu = (t_s, sample)

    def finish(self, fs=None) -> None:
        """End of data: snapshot keyframes still waiting, drain the window worker, apply its result."""
        if self.window is not None:
            self.window.close(fs, self.vio if fs is not None else None)

    def _window_start(self, fs) -> tuple[dict, dict]:
        """Create the window at the first image; apply its newest finished result."""
        if self.window is None and self._window_on:
            from .window_worker import WindowIntegration  # noqa: PLC0415

            self.window = WindowIntegration.create(self.cfg, self.vio.camera, fs.nav.R_IC, fs.nav.p_IC,
                                                   self.td0_s, self.imu_cfg)
            self._window_on = self.window is not None
            if self.window is not None and self._last_imu is not None:
                t, s = self._last_imu
                self.window.seed_imu(t, s.gyro_rad_s, s.accel_m_s2)
        return self.window.apply(fs, self.vio) if self.window is not None else ({}, {})

    def _window_keyframe(self, fs, tf: TrackFrame, td_used_s: float) -> None:
        """Hand a keyframe (registered in the LandmarkManager window) to the sliding window."""
        upd = self.vio.last_landmark_update
        if self.window is None or upd is None or not upd.is_keyframe or not len(tf):
            return
        lmm = self.vio.landmarks
        seen = np.unique(np.concatenate([kf.ids for kf in lmm.window])) if lmm.window else np.zeros(0, np.int64)
        lms = {int(i): (lm.P_G.copy(), lm.cov_G.copy(), lm.status == "depth_prior") for i in seen
               if (lm := lmm.landmarks.get(int(i))) is not None and lm.P_G is not None
               and lm.status in ("triangulated", "depth_prior")}   # LiDAR-depth landmarks: full prior
        self.window.on_keyframe(fs, tf, upd.frame_index, td_used_s, lms)

    def update(self, fs, frame: CameraFrame, t_s: float) -> tuple[dict, dict]:
        from .esikf import iterated_update  # noqa: PLC0415 - avoids an import cycle at module load

        t_w = time.perf_counter()
        w_timings, w_health = self._window_start(fs)          # 0. window result, before this update
        td_used = self._td_used.pop(int(frame.stamp_ns), float(self.vio.time_offset_s))
        if len(self._td_used) > 256:                           # images dropped as late never come back
            self._td_used = {k: v for k, v in self._td_used.items() if k > int(frame.stamp_ns)}
        w_ms = (time.perf_counter() - t_w) * 1e3
        nav = fs.nav
        R_GC = nav.R_GI @ nav.R_IC
        R_prev_cur = None if self._last_R_GC is None else self._last_R_GC.T @ R_GC
        tf = self.vio.prepare(frame, t_s, R_prev_cur=R_prev_cur)
        models = self.vio.models(tf, fs.nav, fs.P)
        f = self.cfg.filter
        t_u = time.perf_counter()
        res = iterated_update(fs, models, f.max_iterations, f.convergence_eps) if models else None
        t_d = time.perf_counter()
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
        t_l = time.perf_counter()
        self.vio.after_update(tf, fs.nav, res)
        t_w = time.perf_counter()
        self._window_keyframe(fs, tf, td_used)
        w_ms += (time.perf_counter() - t_w) * 1e3
        self._last_R_GC = fs.nav.R_GI @ fs.nav.R_IC
        self._last_image = (np.asarray(frame.image), frame.encoding, fs.nav)
        if self.emit is not None:
            self.emit(self.vio.event(tf, frame))
        health = dict(self.vio.health)
        if res is not None:
            health.update(iterations=res.iterations, converged=res.converged, updated=res.updated)
        health.update(w_health)
        timings = dict(self.vio.timings_ms)
        timings.update(update=(t_d - t_u) * 1e3, depth=(t_l - t_d) * 1e3)   # ESIKF iterations; LiDAR z-buffer
        if self.window is not None:
            timings.update(w_timings, window=w_ms)   # window: this update's own window work (ms)
        return timings, health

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
