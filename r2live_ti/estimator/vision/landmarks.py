"""Visual landmarks over a sliding window of keyframes: triangulation, covariance, depth prior.

R2LIVE Section IV-H / IV-I: features tracked into the keyframes of the window are triangulated
with the filter's optimal camera poses ("untracked visual landmarks in the newly added keyframe
are triangulated"); the landmark position G_P_s and its covariance Sigma_Ps enter the camera
measurement noise Sigma_beta = Sigma_n + F_Ps Sigma_Ps F_Ps^T (eq. 20).

Triangulation (`triangulate_batch`, vectorised over landmarks):
1. linear multi-view DLT on undistorted normalised coordinates (homogeneous SVD, camera centres
   re-centred for conditioning);
2. Gauss-Newton on the whitened reprojection error e_k = S_k (xy_k - pi(R_CG_k (P - p_GC_k))),
   where S_k = diag(fx, fy) J_lens(xy_k) / sigma_px maps a normalised-plane error to pixels and
   whitens it with the pixel noise;
3. Sigma_Ps = (sum_k J_k^T J_k)^-1, the inverse of the Gauss-Newton normal matrix at the solution
   (pixel noise only; the given poses are treated as exact).
`LandmarkManager` then accepts a landmark when the largest angle between its rays reaches
triangulation_min_parallax_deg, it lies in front of every camera (landmark_min_depth_m ..
landmark_max_depth_m) and each reprojection error is <= triangulation_max_reproj_px.

Depth prior: when the baseline is too short for triangulation and a `depth_lookup(ray_origin_G,
ray_dir_G) -> depth | None` is given (the lead wires it to the LiDAR voxel map), the landmark is
placed at depth `depth` (m along the unit ray) with covariance depth_prior_std_m^2 along the ray
and (depth * sigma_px / f)^2 across it; a later triangulation replaces it unless
camera.depth_prior_over_triangulation is set (then the landmark is placed once, at the first
keyframe whose LiDAR depth covers it, and stays there: a fixed anchor in G like the LiDAR map,
where re-placing it at every keyframe's pose would let the pose drift through it). A lookup with
`along_ray_std` (LidarDepthLookup) gives, with camera.depth_prior_std_from_map, the along-ray std
from the map around each landmark at placement; above depth_prior_max_std_m (a depth edge) the
placement is refused and the landmark stays pending (triangulated at the same keyframe when it has
the parallax).

Memory is bounded: the window holds at most `window_keyframes` keyframes, landmarks not observed
for landmark_max_unseen_frames frames are dropped, and at most max_landmarks are kept.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ...config import CameraConfig
from .camera_model import CameraModel
from .tracker import TrackFrame

log = logging.getLogger(__name__)

__all__ = ["LandmarkManager", "Landmark", "LandmarkUpdate", "VisibleLandmarks", "TriangulationBatch",
           "triangulate_batch", "whitening", "DepthLookup"]

DepthLookup = Callable[[np.ndarray, np.ndarray], Optional[float]]
_GN_ITERATIONS = 6
_MIN_W = 1e-9                      # |X_w| of the DLT solution below this (relative): point at infinity


@dataclass(frozen=True)
class TriangulationBatch:
    """Results for L landmarks: P_G (L, 3) m, cov_G (L, 3, 3) m^2, solved (L,) bool (finite, well
    conditioned), depth_min_m / depth_max_m (L,) over the observing views, parallax_deg (L,) the
    largest angle between two rays, whitened (L, M, 2) residuals (~pixels / sigma_px)."""

    P_G: np.ndarray
    cov_G: np.ndarray
    solved: np.ndarray
    depth_min_m: np.ndarray
    depth_max_m: np.ndarray
    parallax_deg: np.ndarray
    whitened: np.ndarray


def whitening(camera: CameraModel, xy: np.ndarray, pixel_noise_px: float) -> np.ndarray:
    """S (N, 2, 2) = diag(fx, fy) J_lens(xy) / sigma_px: normalised-plane error -> whitened pixels."""
    _, Jd = camera.distort_jacobian(xy)
    return np.array([camera.fx, camera.fy])[None, :, None] * Jd / max(pixel_noise_px, 1e-12)


def triangulate_batch(xy: np.ndarray, valid: np.ndarray, R_GC: np.ndarray, p_GC: np.ndarray,
                      sqrt_info: np.ndarray, P_init: np.ndarray | None = None,
                      iterations: int = _GN_ITERATIONS) -> TriangulationBatch:
    """Triangulate L landmarks seen in up to M views.

    xy (L, M, 2) undistorted normalised coordinates, valid (L, M) which observations exist,
    R_GC (M, 3, 3) / p_GC (M, 3) camera poses (x_G = R_GC x_C + p_GC), sqrt_info (L, M, 2, 2)
    whitening of each observation (see `whitening`), P_init (L, 3) optional starting points
    (NaN rows -> DLT)."""
    xy, valid = np.asarray(xy, np.float64), np.asarray(valid, bool)
    L = xy.shape[0]
    o = p_GC.mean(axis=0)                                   # re-centre for conditioning
    R_CG = np.transpose(R_GC, (0, 2, 1))
    t_C = -np.einsum("mij,mj->mi", R_CG, p_GC - o)          # x_C = R_CG (x_G - o) + t_C
    P = _dlt(xy, valid, R_CG, t_C)
    if P_init is not None:
        init = np.asarray(P_init, np.float64) - o
        use = np.isfinite(init).all(axis=1)
        P[use] = init[use]
    started = np.isfinite(P).all(axis=1)
    P, H, e = _gauss_newton(P, xy, valid, R_CG, t_C, sqrt_info, iterations)
    solved, cov = _invert_normal(H, P)
    solved &= started
    depth = np.einsum("mij,lj->lmi", R_CG, P)[..., 2] + t_C[None, :, 2]
    depth_min = np.where(valid, depth, np.inf).min(axis=1)
    depth_max = np.where(valid, depth, -np.inf).max(axis=1)
    par = _parallax_deg(P, valid, R_GC, p_GC - o)
    return TriangulationBatch(P + o, cov, solved & np.isfinite(P).all(axis=1), depth_min, depth_max, par, e)


def _dlt(xy, valid, R_CG, t_C) -> np.ndarray:
    """Linear triangulation: rows x P3 - P1, y P3 - P2 per view (zero rows when missing)."""
    Pm = np.concatenate([R_CG, t_C[:, :, None]], axis=2)    # (M, 3, 4)
    rx = xy[..., 0:1] * Pm[None, :, 2] - Pm[None, :, 0]      # (L, M, 4)
    ry = xy[..., 1:2] * Pm[None, :, 2] - Pm[None, :, 1]
    A = np.concatenate([rx, ry], axis=1) * np.concatenate([valid, valid], axis=1)[..., None]
    _, V = np.linalg.eigh(np.transpose(A, (0, 2, 1)) @ A)   # right singular vectors of A (4x4, cheap)
    X = V[:, :, 0]                                           # smallest singular value
    w = X[:, 3]
    bad = np.abs(w) < _MIN_W * np.linalg.norm(X[:, :3], axis=1)
    P = X[:, :3] / np.where(bad, 1.0, w)[:, None]
    P[bad] = np.nan
    return P


def _residuals(P, xy, valid, R_CG, t_C, S):
    """Whitened residuals e (L, M, 2), Jacobians de/dP (L, M, 2, 3), depths (L, M)."""
    pc = P @ np.transpose(R_CG, (0, 2, 1)) + t_C[:, None]                  # (M, L, 3)
    pc = np.transpose(pc, (1, 0, 2))                                       # (L, M, 3)
    z = pc[..., 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    proj = pc[..., :2] / zs[..., None]
    r = (xy - proj) * valid[..., None]
    # d pi / d P = d pi / d p_C R_CG (eq. S10, f = 1): rows (R_CG[0] - x R_CG[2]) / z, (R_CG[1] - y R_CG[2]) / z
    w = (valid / zs)[..., None]
    a0 = (R_CG[None, :, 0] - proj[..., 0:1] * R_CG[None, :, 2]) * w        # (L, M, 3)
    a1 = (R_CG[None, :, 1] - proj[..., 1:2] * R_CG[None, :, 2]) * w
    J = -(S[..., :, 0:1] * a0[..., None, :] + S[..., :, 1:2] * a1[..., None, :])   # (L, M, 2, 3)
    e = S[..., :, 0] * r[..., 0:1] + S[..., :, 1] * r[..., 1:2]
    return e, J, z


def _gauss_newton(P, xy, valid, R_CG, t_C, S, iterations):
    P = np.where(np.isfinite(P), P, 0.0)
    for _ in range(max(1, iterations)):
        e, J, _ = _residuals(P, xy, valid, R_CG, t_C, S)
        Jf = J.reshape(len(P), -1, 3)
        H = np.transpose(Jf, (0, 2, 1)) @ Jf
        g = (np.transpose(Jf, (0, 2, 1)) @ e.reshape(len(P), -1, 1))[..., 0]
        ok = np.linalg.det(H) > 1e-30
        H_safe = np.where(ok[:, None, None], H, np.eye(3))
        step = -np.linalg.solve(H_safe, g[..., None])[..., 0]
        P = P + np.where(ok[:, None], step, 0.0)
        if np.all(np.abs(step) < 1e-10 * (1.0 + np.abs(P))):
            break
    e, J, _ = _residuals(P, xy, valid, R_CG, t_C, S)
    Jf = J.reshape(len(P), -1, 3)
    return P, np.transpose(Jf, (0, 2, 1)) @ Jf, e


def _invert_normal(H, P) -> tuple[np.ndarray, np.ndarray]:
    """Covariance = H^-1 where H is well conditioned; NaN elsewhere."""
    eig = np.linalg.eigvalsh(H)
    solved = (eig[:, 0] > 1e-12 * np.maximum(eig[:, 2], 1e-300)) & np.isfinite(eig).all(axis=1)
    cov = np.full_like(H, np.nan)
    if solved.any():
        cov[solved] = np.linalg.inv(H[solved])
        cov[solved] = 0.5 * (cov[solved] + np.transpose(cov[solved], (0, 2, 1)))
    return solved, cov


def _parallax_deg(P, valid, R_GC, centres) -> np.ndarray:
    """Largest angle between two observing rays (from the camera centres to P), degrees."""
    d = P[:, None, :] - centres[None]
    d = d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-300)
    c = np.einsum("lmi,lni->lmn", d, d)
    pair = valid[:, :, None] & valid[:, None, :]
    c = np.where(pair, c, 1.0)
    return np.degrees(np.arccos(np.clip(c.min(axis=(1, 2)), -1.0, 1.0)))


# --------------------------------------------------------------------------------------------
# Manager
# --------------------------------------------------------------------------------------------

@dataclass
class Landmark:
    """One track's landmark. status: pending | triangulated | depth_prior | rejected."""

    id: int
    first_frame: int
    last_seen_frame: int
    status: str = "pending"
    P_G: Optional[np.ndarray] = None
    cov_G: Optional[np.ndarray] = None
    rms_px: float = float("nan")
    parallax_deg: float = 0.0
    n_keyframe_obs: int = 0


@dataclass(frozen=True)
class VisibleLandmarks:
    """Landmarks with a position among the features of a frame (rows aligned): index into the
    TrackFrame, ids, px (N, 2), xy (N, 2), P_G (N, 3), cov_G (N, 3, 3)."""

    index: np.ndarray
    ids: np.ndarray
    px: np.ndarray
    xy: np.ndarray
    P_G: np.ndarray
    cov_G: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class LandmarkUpdate:
    """What one `add_frame` did (counts) and how long it took (ms)."""

    frame_index: int
    is_keyframe: bool
    triangulated: int = 0
    refined: int = 0
    depth_prior: int = 0
    rejected: dict = field(default_factory=dict)
    dropped: int = 0
    landmarks: int = 0
    time_ms: float = 0.0


@dataclass
class _Keyframe:
    frame_index: int
    R_GC: np.ndarray
    p_GC: np.ndarray
    ids: np.ndarray          # sorted
    xy: np.ndarray
    S: np.ndarray


class LandmarkManager:
    """Landmarks of one camera's tracks, kept against a sliding window of keyframes.

    Call `visible(frame)` before the camera update (landmarks with positions among the frame's
    features), then `add_frame(frame, R_GC, p_GC, depth_lookup)` with the updated camera pose."""

    def __init__(self, camera: CameraModel, config: CameraConfig | None = None, *, window_keyframes: int = 10):
        self.camera = camera
        self.cfg = config or CameraConfig()
        self.window_keyframes = max(2, int(window_keyframes))
        self.landmarks: dict[int, Landmark] = {}
        self.window: list[_Keyframe] = []
        self._frame_index = -1

    def __len__(self) -> int:
        return len(self.landmarks)

    # 1. queries -------------------------------------------------------------------------------
    def visible(self, frame: TrackFrame) -> VisibleLandmarks:
        """Landmarks with a position (triangulated or depth prior) among `frame`'s features."""
        get = self.landmarks.get
        found = [(k, lm) for k, i in enumerate(frame.ids.tolist()) if (lm := get(i)) is not None
                 and lm.P_G is not None]
        idx = np.fromiter((k for k, _ in found), np.int64, len(found))
        P = np.array([lm.P_G for _, lm in found], np.float64).reshape(-1, 3)
        C = np.array([lm.cov_G for _, lm in found], np.float64).reshape(-1, 3, 3)
        return VisibleLandmarks(idx, frame.ids[idx].copy(), frame.px[idx].copy(), frame.xy[idx].copy(), P, C)

    def positions(self, statuses=("triangulated", "depth_prior")) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids (N,), P_G (N, 3), cov_G (N, 3, 3)) of the landmarks with the given statuses."""
        lms = [lm for lm in self.landmarks.values() if lm.status in statuses and lm.P_G is not None]
        return (np.array([lm.id for lm in lms], np.int64), np.array([lm.P_G for lm in lms]).reshape(-1, 3),
                np.array([lm.cov_G for lm in lms]).reshape(-1, 3, 3))

    def set_keyframe_pose(self, frame_index: int, R_GC: np.ndarray, p_GC: np.ndarray) -> bool:
        """Replace a window keyframe's pose (e.g. after the sliding-window solve); False if absent."""
        for kf in self.window:
            if kf.frame_index == frame_index:
                kf.R_GC, kf.p_GC = np.asarray(R_GC, np.float64), np.asarray(p_GC, np.float64)
                return True
        return False

    # 2. per frame -----------------------------------------------------------------------------
    def add_frame(self, frame: TrackFrame, R_GC: np.ndarray, p_GC: np.ndarray,
                  depth_lookup: DepthLookup | None = None) -> LandmarkUpdate:
        """Register `frame` observed from camera pose (R_GC, p_GC). On a keyframe: add it to the
        window, triangulate/refine its landmarks, place depth priors; then drop stale landmarks."""
        t0 = time.perf_counter()
        self._frame_index += 1
        fi = self._frame_index
        lms = self.landmarks
        for i in frame.ids.tolist():                          # 1. bookkeeping
            lm = lms.get(i)
            if lm is None:
                lms[i] = Landmark(i, fi, fi)
            else:
                lm.last_seen_frame = fi
        stats = {"triangulated": 0, "refined": 0, "depth_prior": 0, "rejected": {}}
        if frame.is_keyframe and len(frame):
            self._push_keyframe(frame, fi, np.asarray(R_GC, np.float64), np.asarray(p_GC, np.float64))
            lidar_first = bool(getattr(self.cfg, "depth_prior_over_triangulation", False))
            if depth_lookup is not None and lidar_first:       # LiDAR depth first, triangulate the rest
                stats["depth_prior"] = self._depth_priors(frame, depth_lookup)
            self._triangulate_keyframe(stats)
            if depth_lookup is not None and not lidar_first:
                stats["depth_prior"] = self._depth_priors(frame, depth_lookup)
        dropped = self._prune(fi)
        return LandmarkUpdate(fi, bool(frame.is_keyframe), stats["triangulated"], stats["refined"],
                              stats["depth_prior"], stats["rejected"], dropped, len(self.landmarks),
                              (time.perf_counter() - t0) * 1e3)

    def _push_keyframe(self, frame: TrackFrame, fi: int, R_GC: np.ndarray, p_GC: np.ndarray) -> None:
        order = np.argsort(frame.ids, kind="stable")
        xy = frame.xy[order]
        S = whitening(self.camera, xy, self.cfg.pixel_noise_px)
        self.window.append(_Keyframe(fi, R_GC, p_GC, frame.ids[order].copy(), xy, S))
        for i in frame.ids.tolist():
            self.landmarks[i].n_keyframe_obs += 1
        while len(self.window) > self.window_keyframes:
            old = self.window.pop(0)
            for i in old.ids.tolist():
                lm = self.landmarks.get(i)
                if lm is not None:
                    lm.n_keyframe_obs -= 1

    def _gather(self, ids: np.ndarray):
        """Window observations of `ids` as (xy (L, M, 2), valid (L, M), S (L, M, 2, 2))."""
        L, M = len(ids), len(self.window)
        xy, valid, S = np.zeros((L, M, 2)), np.zeros((L, M), bool), np.zeros((L, M, 2, 2))
        for m, kf in enumerate(self.window):
            pos = np.searchsorted(kf.ids, ids)
            pos_c = np.minimum(pos, max(len(kf.ids) - 1, 0))
            hit = (pos < len(kf.ids)) & (kf.ids[pos_c] == ids) if len(kf.ids) else np.zeros(L, bool)
            xy[hit, m], S[hit, m], valid[hit, m] = kf.xy[pos_c[hit]], kf.S[pos_c[hit]], True
        return xy, valid, S

    def _triangulate_keyframe(self, stats: dict) -> None:
        kf = self.window[-1]
        # LiDAR-placed landmarks stay where they are (_accept), so they are not solved for
        skip = ("rejected", "depth_prior") if getattr(self.cfg, "depth_prior_over_triangulation", False) \
            else ("rejected",)
        lms = [lm for i in kf.ids.tolist() if (lm := self.landmarks[i]).status not in skip
               and lm.n_keyframe_obs >= 2]
        if not lms:
            return
        cand = np.array([lm.id for lm in lms], np.int64)
        xy, valid, S = self._gather(cand)
        R = np.stack([k.R_GC for k in self.window])
        p = np.stack([k.p_GC for k in self.window])
        nan3 = np.full(3, np.nan)
        init = np.array([lm.P_G if lm.status == "triangulated" else nan3 for lm in lms])
        res = triangulate_batch(xy, valid, R, p, S, P_init=init)
        err_px = self._pixel_errors(res.P_G, xy, valid, R, p)
        self._accept(cand, res, err_px, valid, stats)

    def _pixel_errors(self, P_G, xy, valid, R_GC, p_GC) -> np.ndarray:
        """Exact reprojection errors (L, M) in pixels through the camera model."""
        pc = np.einsum("mji,lmj->lmi", R_GC, P_G[:, None, :] - p_GC[None])
        L, M = valid.shape
        proj = self.camera.project(pc.reshape(-1, 3)).reshape(L, M, 2)
        meas = self.camera.normalized_to_pixel(xy.reshape(-1, 2)).reshape(L, M, 2)
        err = np.linalg.norm(proj - meas, axis=2)
        return np.where(valid, err, 0.0)

    def _accept(self, cand, res: TriangulationBatch, err_px, valid, stats: dict) -> None:
        c = self.cfg
        with np.errstate(invalid="ignore"):
            ok_depth = (res.depth_min_m >= c.landmark_min_depth_m) & (res.depth_max_m <= c.landmark_max_depth_m)
            ok_reproj = np.where(valid, err_px, 0.0).max(axis=1) <= c.triangulation_max_reproj_px
        ok_par = res.parallax_deg >= c.triangulation_min_parallax_deg
        rej = stats["rejected"]
        keep_lidar = bool(getattr(c, "depth_prior_over_triangulation", False))
        for k, i in enumerate(cand):
            lm = self.landmarks[int(i)]
            if keep_lidar and lm.status == "depth_prior":
                # the LiDAR depth fixes the scale; triangulating from the filter's poses would inherit
                # their scale drift (monocular scale is unobservable at constant velocity)
                continue
            reason = ("solve" if not res.solved[k] else "parallax" if not ok_par[k] else
                      "depth" if not ok_depth[k] else "reprojection" if not ok_reproj[k] else None)
            if reason is None:
                stats["refined" if lm.status == "triangulated" else "triangulated"] += 1
                n = max(int(valid[k].sum()), 1)
                lm.status, lm.P_G, lm.cov_G = "triangulated", res.P_G[k].copy(), res.cov_G[k].copy()
                lm.rms_px = float(np.sqrt(np.sum(err_px[k] ** 2) / n))
                lm.parallax_deg = float(res.parallax_deg[k])
                continue
            rej[reason] = rej.get(reason, 0) + 1
            if reason in ("depth", "reprojection"):                    # an outlier track
                lm.status, lm.P_G, lm.cov_G = "rejected", None, None
            # parallax / solve: a pending landmark waits for more views, a positioned one keeps its estimate

    def _depth_priors(self, frame: TrackFrame, depth_lookup: DepthLookup) -> int:
        """Place still-unpositioned landmarks of this keyframe on the LiDAR map along their ray.

        All rays of the keyframe go to the lookup at once when it has `lookup_rays(ray_origin_G,
        ray_dirs_G) -> depths (N,) m, NaN = none` (LidarDepthLookup), else one call per ray; the
        same numbers either way."""
        kf = self.window[-1]
        movable = ("pending",) if getattr(self.cfg, "depth_prior_over_triangulation", False) else ("pending", "depth_prior")
        lms = self.landmarks
        rows = [k for k, i in enumerate(frame.ids.tolist()) if lms[i].status in movable]
        if not rows:
            return 0
        # 1. unit rays in G (batched matmuls: the arithmetic of R_GC @ (r / |r|) row by row)
        ray_C = np.column_stack([frame.xy[rows], np.ones(len(rows))])
        norm = np.sqrt(np.matmul(ray_C[:, None, :], ray_C[:, :, None])[:, 0, 0])
        U = np.matmul(kf.R_GC[None], (ray_C / norm[:, None])[:, :, None])[:, :, 0]
        # 2. depths along them
        batch = getattr(depth_lookup, "lookup_rays", None)
        if batch is not None:
            depth = np.asarray(batch(kf.p_GC.copy(), U.copy()), np.float64)
        else:
            got = [depth_lookup(kf.p_GC.copy(), u.copy()) for u in U]
            depth = np.array([np.nan if d is None else float(d) for d in got], np.float64)
        with np.errstate(invalid="ignore"):
            c = self.cfg
            ok = np.isfinite(depth) & (c.landmark_min_depth_m <= depth) & (depth <= c.landmark_max_depth_m)
        sel = np.flatnonzero(ok)
        if not sel.size:
            return 0
        # 3. positions and covariances: depth_prior_std^2 along the ray, (depth sigma_n)^2 across it
        sigma_n = self.cfg.pixel_noise_px / self.camera.focal_px
        u, d = U[sel], depth[sel]
        uu = u[:, :, None] * u[:, None, :]
        P = kf.p_GC + d[:, None] * u
        across = np.array([(float(x) * sigma_n) ** 2 for x in d])       # Python float pow, as before
        ids = frame.ids[np.asarray(rows)[sel]]
        std = self._placement_std(depth_lookup, kf, P)
        if std is None:
            C = self.cfg.depth_prior_std_m ** 2 * uu + across[:, None, None] * (np.eye(3) - uu)
        else:                                             # the map-based std; depth edges refused
            cap = float(self.cfg.depth_prior_max_std_m)
            keep = np.flatnonzero(~(std > cap)) if cap > 0.0 else np.arange(len(std))
            P, uu, across, ids, std = P[keep], uu[keep], across[keep], ids[keep], std[keep]
            C = (std ** 2)[:, None, None] * uu + across[:, None, None] * (np.eye(3) - uu)
        for j, i in enumerate(ids.tolist()):
            lm = lms[i]
            lm.P_G, lm.cov_G, lm.status = P[j].copy(), C[j].copy(), "depth_prior"
        return int(len(ids))

    def _placement_std(self, depth_lookup, kf: _Keyframe, P: np.ndarray) -> np.ndarray | None:
        """Along-ray std (N,) m of landmarks about to be placed at P (N, 3) from the map around them
        (`depth_lookup.along_ray_std`, e.g. LidarDepthLookup) with camera.depth_prior_std_from_map;
        None otherwise (the fixed depth_prior_std_m)."""
        c = self.cfg
        fn = getattr(depth_lookup, "along_ray_std", None)
        if fn is None or not c.depth_prior_std_from_map:
            return None
        return np.asarray(fn(kf.R_GC, kf.p_GC, P, c.depth_prior_std_min_m, c.depth_prior_std_m), np.float64)

    def _prune(self, fi: int) -> int:
        """Drop landmarks unseen for too long, pending ones without window observations, and the
        least recently seen beyond max_landmarks."""
        stale = fi - int(self.cfg.landmark_max_unseen_frames)
        dead = [i for i, lm in self.landmarks.items() if lm.last_seen_frame < fi and (lm.last_seen_frame <= stale
                or (lm.n_keyframe_obs <= 0 and lm.status == "pending"))]
        for i in dead:
            del self.landmarks[i]
        extra = len(self.landmarks) - int(self.cfg.max_landmarks)
        if extra > 0:
            oldest = sorted(self.landmarks.values(), key=lambda lm: (lm.last_seen_frame, lm.id))[:extra]
            for lm in oldest:
                del self.landmarks[lm.id]
            return len(dead) + extra
        return len(dead)
