"""Sliding-window factor graph over image keyframes (R2LIVE Section V, "FG-OPM", Fig. 5).

Variables: the last K keyframes' states [R_GI, p_GI, v_G, b_g, b_a] (15 each), the globals
[R_IC, p_IC, t_d] (7) and the landmarks P_G they observe (3 each). Factors:

- reprojection of every (keyframe, landmark) observation on the normalised plane, whitened by the
  pixel noise through the lens (window_factors), Huber loss (window.huber_px, in pixels), with the
  camera time offset t_d entering through the feature velocity (VINS-Mono's model: the feature at
  the keyframe-state time is xy + vel (t_d - t_d_used));
- IMU preintegration between consecutive keyframes (estimator.preintegration, W1);
- the LiDAR-inertial filter's pose at each keyframe: a prior with its 6x6 covariance (soft; times
  window.lidar_pose_cov_scale, since the filter is over-confident), or the pose held fixed as in
  the paper ("the LiDAR poses in the pose graph are fixed"; window.fix_lidar_poses);
- priors on the globals (extrinsic: the given covariance or filter.init_ext_*_std; t_d:
  window.time_offset_prior_std_s), on velocity/biases of a keyframe that has no incoming IMU
  factor, and the front end's landmark prior (P_G, cov_G): full weight for landmarks with fewer
  than window.landmark_prior_min_obs observations, scaled by window.landmark_prior_weight otherwise;
- the marginalisation prior (below).

Solver: Levenberg-Marquardt with the Schur complement over landmarks (window_solver).

Marginalisation, when a keyframe beyond K arrives (structure-preserving, consistent): the oldest
keyframe's state is marginalised together with the landmarks that only it observes, using its
pose prior, its velocity/bias prior, the previous marginalisation prior, its IMU factor to the
next keyframe and its observations of those landmarks (with their landmark priors). Its
observations of landmarks that stay in the window are DROPPED (not marginalised: that would
couple every keyframe observing them densely; VINS-Mono keeps them, at that cost). The Schur
complement gives a dense Gaussian prior on (next keyframe 15, globals 7), stored in square-root
form with its linearisation point (first-estimate Jacobians for the prior).

SlidingWindow has no threads and no global state; solve() is deterministic (same inputs -> the
same outputs bit for bit, except the measured time_ms).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..errors import EstimatorError
from .preintegration import KeyframeState, Preintegration
from .vision.camera_model import CameraModel
from .vision.landmarks import whitening
from .window_factors import LinearPrior, PosePrior, reprojection_factor, sqrt_information
from .window_solver import (G_DIM, KF_DIM, Factors, Observations, Selection, System, Variables, assemble,
                            covariances, levenberg_marquardt, solve_step)

log = logging.getLogger(__name__)

__all__ = ["KeyframeInput", "WindowResult", "SlidingWindow"]


@dataclass
class KeyframeInput:
    """One image keyframe for the window.

    frame_index: LandmarkManager frame index; state: the filter's estimate at the keyframe's
    exposure time (stamp - td_used_s); cov_pose (6, 6): the filter's marginal covariance of
    [dr_GI, dp_GI] (rad, m); ids (M,) int64 ascending; xy (M, 2) undistorted normalised coords;
    vel_xy (M, 2) image-plane velocity (1/s); td_used_s: the t_d (s) the filter used for this
    image; preint: IMU preintegration from the previous keyframe to this one (None for the first).
    """

    frame_index: int
    state: KeyframeState
    cov_pose: np.ndarray
    ids: np.ndarray
    xy: np.ndarray
    vel_xy: np.ndarray
    td_used_s: float
    preint: Preintegration | None = None
    R_IC: np.ndarray | None = None           # the filter's extrinsic at the keyframe (used when the
    p_IC: np.ndarray | None = None           # window does not estimate it: window.estimate_extrinsic off)


@dataclass
class WindowResult:
    """Outcome of one solve. ids (N,), P_G (N, 3) m, cov_G (N, 3, 3) m^2: refined landmarks;
    R_IC, p_IC, td_s and cov_globals (7, 7) on [dr_IC, dp_IC, dt_d] (zero rows for fixed ones);
    keyframes: refined window states (oldest first) with their frame_indices; costs are the
    robust sums of squared whitened residuals; time_ms wall time of the solve; n_obs active
    observations, n_outliers gated ones."""

    ids: np.ndarray
    P_G: np.ndarray
    cov_G: np.ndarray
    R_IC: np.ndarray
    p_IC: np.ndarray
    td_s: float
    cov_globals: np.ndarray
    keyframes: list
    iterations: int
    cost_initial: float
    cost_final: float
    time_ms: float
    n_obs: int
    n_outliers: int
    frame_indices: list = field(default_factory=list)
    converged: bool = False
    cov_keyframes: np.ndarray | None = None      # (K, 15, 15) marginal covariances of the states
    lm_n_obs: np.ndarray | None = None           # (N,) active observations of each landmark
    lm_var_ratio: np.ndarray | None = None       # (N,) posterior / front-end prior variance along the
                                                 # prior's weakest direction (the ray of a LiDAR-depth landmark)
    lm_n_outliers: np.ndarray | None = None      # (N,) observations beyond window.outlier_gate_px (or behind
                                                 # the camera) at the final estimate
    lm_max_px: np.ndarray | None = None          # (N,) largest reprojection error (px) at the final estimate
    lm_n_views: np.ndarray | None = None         # (N,) all window observations (active or gated)


@dataclass
class _Keyframe:
    frame_index: int
    state: KeyframeState
    pose_prior: PosePrior
    vb_prior: LinearPrior | None
    imu: tuple | None                 # (Preintegration, L) of the edge from the previous keyframe
    ids: np.ndarray
    xy: np.ndarray
    vel: np.ndarray
    S: np.ndarray
    td_used_s: float


@dataclass
class _Landmark:
    P: np.ndarray
    P0: np.ndarray
    info: np.ndarray                  # full front-end information (cov_G^-1)
    full_prior: bool = False          # always weight 1 (e.g. a LiDAR-depth anchor)


class SlidingWindow:
    """Window of image keyframes, landmarks, extrinsic and time offset (module docstring).

    config: Config (sections window, camera, filter); camera: CameraModel (whitening of the
    normalised-plane residuals); R_IC (3, 3), p_IC (3,) m, td_s (s): initial globals, also the
    centre of their prior; g_G (3,) gravity in G (m/s^2); cov_globals (7, 7) optional prior
    covariance of [dr_IC, dp_IC, dt_d] (default: filter.init_ext_*_std and
    window.time_offset_prior_std_s)."""

    landmark_diagnostics: bool = False       # always fill WindowResult.lm_var_ratio ... (bench_window_e2e)

    def __init__(self, config: Config, camera: CameraModel, R_IC, p_IC, td_s: float, g_G,
                 cov_globals: np.ndarray | None = None):
        self.cfg = config.window
        self.camera = camera
        self.pixel_noise_px = float(config.camera.pixel_noise_px)
        if not self.pixel_noise_px > 0.0:
            raise EstimatorError("sliding window: camera.pixel_noise_px must be > 0")
        self.g_G = np.asarray(g_G, np.float64).reshape(3)
        self.R_IC = np.asarray(R_IC, np.float64).reshape(3, 3).copy()
        self.p_IC = np.asarray(p_IC, np.float64).reshape(3).copy()
        self.td_s = float(td_s)
        if cov_globals is None:
            f = config.filter
            cov_globals = np.diag([f.init_ext_rot_std_rad ** 2] * 3 + [f.init_ext_pos_std_m ** 2] * 3
                                  + [self.cfg.time_offset_prior_std_s ** 2])
        self.set_globals_prior(self.R_IC, self.p_IC, self.td_s, cov_globals)
        self._kfs: list[_Keyframe] = []
        self._lms: dict[int, _Landmark] = {}
        self._marginal: LinearPrior | None = None
        self.n_marginalised = 0

    # 1. inputs ------------------------------------------------------------------------------------
    def set_globals_prior(self, R_IC, p_IC, td_s: float, cov: np.ndarray) -> None:
        """Replace the prior on [R_IC, p_IC, t_d] (centre and (7, 7) covariance). Not for feeding
        the window's own estimate back (that would count its information twice)."""
        cov = np.asarray(cov, np.float64).reshape(G_DIM, G_DIM)
        L = sqrt_information(cov + 1e-18 * np.eye(G_DIM), "window globals prior")
        self._globals_prior = LinearPrior(L, np.zeros(G_DIM), [np.asarray(R_IC, np.float64), np.asarray(p_IC, np.float64),
                                                               np.array([float(td_s)])], (0,))

    def __len__(self) -> int:
        return len(self._kfs)

    @property
    def frame_indices(self) -> list[int]:
        return [k.frame_index for k in self._kfs]

    @property
    def landmark_ids(self) -> np.ndarray:
        return np.array(sorted(self._lms), np.int64)

    def add_keyframe(self, kf: KeyframeInput, landmarks: dict) -> None:
        """Append a keyframe; `landmarks` {id: (P_G (3,), cov_G (3, 3)[, full_prior])} from the
        front end: initial values and priors of new landmarks, refreshed priors of known ones.
        Marginalises the oldest keyframe when the window exceeds window.keyframes. With
        window.estimate_extrinsic off, the window holds the keyframe's R_IC/p_IC (the filter's
        current extrinsic, the one its poses and landmarks are consistent with) when given, not
        the initial one: a stale extrinsic biases t_d (building 90 s: +4.2 ms)."""
        if not self.cfg.estimate_extrinsic and kf.R_IC is not None and kf.p_IC is not None:
            R_IC, p_IC = np.asarray(kf.R_IC, np.float64).reshape(3, 3), np.asarray(kf.p_IC, np.float64).reshape(3)
            if np.all(np.isfinite(R_IC)) and np.all(np.isfinite(p_IC)):
                self.R_IC, self.p_IC = R_IC.copy(), p_IC.copy()
        self._kfs.append(self._make_keyframe(kf))
        self._merge_landmarks(landmarks)
        while len(self._kfs) > int(self.cfg.keyframes):
            self._marginalise_oldest()
        self._drop_unobserved()

    def _make_keyframe(self, kf: KeyframeInput) -> _Keyframe:
        ids = np.asarray(kf.ids, np.int64).reshape(-1)
        xy = np.asarray(kf.xy, np.float64).reshape(-1, 2)
        vel = np.asarray(kf.vel_xy, np.float64).reshape(-1, 2)
        if not (ids.size == xy.shape[0] == vel.shape[0]):
            raise EstimatorError(f"keyframe {kf.frame_index}: ids ({ids.size}), xy ({xy.shape[0]}) and "
                                 f"vel_xy ({vel.shape[0]}) must have the same length")
        if ids.size > 1 and np.any(np.diff(ids) <= 0):
            raise EstimatorError(f"keyframe {kf.frame_index}: ids must be strictly ascending (sort them "
                                 "with their xy/vel rows)")
        ok = np.isfinite(xy).all(axis=1) & np.isfinite(vel).all(axis=1)
        ids, xy, vel = ids[ok], xy[ok], vel[ok]
        st = kf.state
        cov_pose = np.asarray(kf.cov_pose, np.float64).reshape(6, 6) * float(self.cfg.lidar_pose_cov_scale)
        L_pose = sqrt_information(cov_pose, f"keyframe {kf.frame_index} cov_pose")
        pose_prior = PosePrior(np.asarray(st.R_GI, np.float64), np.asarray(st.p_GI, np.float64), L_pose)
        imu = vb = None
        usable = kf.preint is not None and float(kf.preint.dt_s) > 0.0 and int(getattr(kf.preint, "n_samples", 1)) > 0
        if usable and self._kfs:                       # an empty preintegration is no IMU factor
            cov = np.asarray(kf.preint.cov, np.float64)
            cov = cov + 1e-15 * np.eye(KF_DIM) * max(float(np.trace(cov)), 1e-12)
            imu = (kf.preint, sqrt_information(cov, f"keyframe {kf.frame_index} preintegration"))
        else:
            c = self.cfg
            std = np.repeat([c.velocity_prior_std_m_s, c.gyro_bias_prior_std, c.accel_bias_prior_std], 3)
            vb = LinearPrior(np.diag(1.0 / std), np.zeros(9), [st.v_G, st.b_g, st.b_a], ())
        state = KeyframeState(st.t_s, st.R_GI, st.p_GI, st.v_G, st.b_g, st.b_a)
        return _Keyframe(int(kf.frame_index), state, pose_prior, vb, imu, ids, xy, vel,
                         whitening(self.camera, xy, self.pixel_noise_px), float(kf.td_used_s))

    def _observed_ids(self) -> np.ndarray:
        return np.unique(np.concatenate([k.ids for k in self._kfs])) if self._kfs else np.zeros(0, np.int64)

    def _merge_landmarks(self, landmarks: dict) -> None:
        """New landmarks observed in the window get (P_G, cov_G) as initial value and prior;
        known ones get their prior refreshed (the window's own estimate stays the linearisation
        point), except, with window.keep_entry_landmark_prior, when the front end's position is the
        window's current estimate itself (written back by WindowIntegration): then the prior the
        landmark entered with stays, so the window's observations are not counted again (exact
        equality: in the threaded mode an older echoed estimate still refreshes the prior).
        Entries of landmarks not observed by any window keyframe are ignored."""
        ids = [int(i) for i in self._observed_ids() if int(i) in landmarks]
        if not ids:
            return
        entries = [landmarks[i] for i in ids]
        P = np.array([np.asarray(e[0], np.float64).reshape(3) for e in entries])
        info = _information_batch(np.array([np.asarray(e[1], np.float64).reshape(3, 3) for e in entries]))
        for i, e, Pi, Ii in zip(ids, entries, P, info):
            if not np.all(np.isfinite(Pi)):
                continue
            full = bool(e[2]) if len(e) > 2 else False
            lm = self._lms.get(i)
            if lm is not None and self.cfg.keep_entry_landmark_prior and np.array_equal(Pi, lm.P):
                continue                  # the window's own estimate echoed back: keep the entry prior
            if lm is not None:
                lm.P0, lm.info, lm.full_prior = Pi.copy(), Ii, full
            else:
                self._lms[i] = _Landmark(Pi.copy(), Pi.copy(), Ii, full)

    def _drop_unobserved(self) -> None:
        observed = set(int(i) for i in self._observed_ids())
        for i in [i for i in self._lms if i not in observed]:
            del self._lms[i]

    # 2. problem snapshot ------------------------------------------------------------------------
    def _variables(self, lm_ids: np.ndarray) -> Variables:
        st = [k.state for k in self._kfs]
        P = np.array([self._lms[int(i)].P for i in lm_ids]).reshape(-1, 3)
        return Variables(np.stack([s.R_GI for s in st]), np.stack([s.p_GI for s in st]),
                         np.stack([s.v_G for s in st]), np.stack([s.b_g for s in st]),
                         np.stack([s.b_a for s in st]), self.R_IC.copy(), self.p_IC.copy(), self.td_s, P)

    def _observations(self, lm_ids: np.ndarray) -> Observations:
        parts = []
        for k, kf in enumerate(self._kfs):
            pos = np.searchsorted(lm_ids, kf.ids)
            pos_c = np.minimum(pos, max(lm_ids.size - 1, 0))
            hit = (pos < lm_ids.size) & (lm_ids[pos_c] == kf.ids) if lm_ids.size else np.zeros(kf.ids.size, bool)
            h = np.flatnonzero(hit)
            parts.append((np.full(h.size, k), pos_c[h], kf.xy[h], kf.vel[h], kf.S[h],
                          np.full(h.size, kf.td_used_s)))
        cat = [np.concatenate([p[j] for p in parts]) if parts else np.zeros(0) for j in range(6)]
        n = cat[0].size
        return Observations(cat[0].astype(np.int64), cat[1].astype(np.int64), cat[2].reshape(n, 2),
                            cat[3].reshape(n, 2), cat[4].reshape(n, 2, 2), cat[5].astype(np.float64),
                            np.ones(n, bool))

    def _factors(self, lm_ids: np.ndarray, obs: Observations) -> Factors:
        counts = np.bincount(obs.lm[obs.active], minlength=lm_ids.size) if lm_ids.size else np.zeros(0, int)
        lms = [self._lms[int(i)] for i in lm_ids]
        P0 = np.array([lm.P0 for lm in lms]).reshape(-1, 3)
        info = np.array([lm.info for lm in lms]).reshape(-1, 3, 3)
        full = np.array([lm.full_prior for lm in lms], bool) | (counts < self.cfg.landmark_prior_min_obs)
        scale = np.where(full, 1.0, float(self.cfg.landmark_prior_weight))
        L_P = np.zeros((lm_ids.size, 3, 3))
        if lm_ids.size and np.any(scale > 0.0):
            L_P = np.transpose(np.linalg.cholesky(info * np.maximum(scale, 1e-300)[:, None, None]), (0, 2, 1))
            L_P[scale <= 0.0] = 0.0
        huber = self.cfg.huber_px / self.pixel_noise_px if self.cfg.huber_px > 0 else None
        return Factors([None if self.cfg.fix_lidar_poses else k.pose_prior for k in self._kfs],
                       [k.vb_prior for k in self._kfs], [k.imu for k in self._kfs],
                       [k.state.t_s for k in self._kfs], P0, L_P, self._globals_prior, self._marginal,
                       self.g_G, huber, float(self.cfg.min_depth_m))

    def _active(self, K: int) -> np.ndarray:
        act = np.ones(KF_DIM * K + G_DIM, bool)
        if self.cfg.fix_lidar_poses:
            for k in range(K):
                act[KF_DIM * k:KF_DIM * k + 6] = False
        o = KF_DIM * K
        if not self.cfg.estimate_extrinsic:
            act[o:o + 6] = False
        if not self.cfg.estimate_time_offset:
            act[o + 6] = False
        return act

    def _gate(self, x: Variables, obs: Observations) -> None:
        """Active observations: in front of the camera and (optionally) within the outlier gate."""
        if len(obs) == 0:
            return
        t = reprojection_factor(x.P[obs.lm], x.R[obs.kf], x.p[obs.kf], x.R_IC, x.p_IC, obs.xy, obs.vel,
                                x.td_s - obs.td_used, obs.S, jacobians=False)
        ok = (t.depth > self.cfg.min_depth_m) & np.isfinite(t.r).all(axis=1)
        if self.cfg.outlier_gate_px > 0:
            ok &= np.linalg.norm(t.r, axis=1) * self.pixel_noise_px <= self.cfg.outlier_gate_px
        obs.active = ok

    def problem(self):
        """(lm_ids, Variables, Observations (gated), Factors, active) at the current estimate.
        A landmark none of whose observations passes the gate restarts from the front end's
        latest position (its window estimate may have been initialised badly)."""
        lm_ids = self.landmark_ids
        x = self._variables(lm_ids)
        obs = self._observations(lm_ids)
        self._gate(x, obs)
        if lm_ids.size and len(obs):
            dead = np.bincount(obs.lm[obs.active], minlength=lm_ids.size) == 0
            if dead.any():
                P0 = np.array([self._lms[int(i)].P0 for i in lm_ids[dead]])
                if np.any(P0 != x.P[dead]):
                    x.P[dead] = P0
                    self._gate(x, obs)
        return lm_ids, x, obs, self._factors(lm_ids, obs), self._active(x.K)

    # 3. solve -------------------------------------------------------------------------------------
    def linear_step(self, damping: float = 0.0):
        """One (damped) Gauss-Newton step from the current estimate, not applied:
        (lm_ids, dx_states (15 K + 7,), dP (N, 3), System). For tests and diagnostics."""
        lm_ids, x, obs, fac, act = self.problem()
        sysm = assemble(x, obs, fac)
        step = solve_step(sysm, act, damping)
        if step is None:
            raise EstimatorError("sliding window: the normal equations are not positive definite")
        return lm_ids, step[0], step[1], sysm

    def solve(self) -> WindowResult:
        """Levenberg-Marquardt over the window (window.max_iterations); keeps the refined
        estimate as the window's state and returns it with marginal covariances."""
        t0 = time.perf_counter()
        if not self._kfs:
            raise EstimatorError("sliding window: solve() before any add_keyframe()")
        lm_ids, x, obs, fac, act = self.problem()
        x, info = levenberg_marquardt(x, obs, fac, act, int(self.cfg.max_iterations),
                                      abs_tol=float(self.cfg.convergence_chi2))
        self._store(lm_ids, x)
        diag = self._diagnostics_wanted()
        n_out, max_px, n_views = self._landmark_residuals(lm_ids, x, obs) if diag else (None, None, None)
        cov_s, cov_P = covariances(info.system, act)
        K = x.K
        o = KF_DIM * K
        cov_kf = np.stack([cov_s[KF_DIM * k:KF_DIM * (k + 1), KF_DIM * k:KF_DIM * (k + 1)] for k in range(K)])
        return WindowResult(lm_ids.copy(), x.P.copy(), cov_P, x.R_IC.copy(), x.p_IC.copy(), float(x.td_s),
                            cov_s[o:, o:].copy(), [self._copy_state(k.state) for k in self._kfs],
                            info.iterations, info.cost_initial, info.cost_final,
                            (time.perf_counter() - t0) * 1e3, int(np.count_nonzero(obs.active)),
                            int(np.count_nonzero(~obs.active)), self.frame_indices, info.converged, cov_kf,
                            np.bincount(obs.lm[obs.active], minlength=lm_ids.size) if lm_ids.size else np.zeros(0, int),
                            self._var_ratio(lm_ids, cov_P) if diag else None, n_out, max_px, n_views)

    def _diagnostics_wanted(self) -> bool:
        """The per-landmark lm_var_ratio / lm_n_outliers / lm_max_px / lm_n_views (about 0.5 ms per
        solve of 1500 observations) only when `landmark_diagnostics` is set (bench_window_e2e)."""
        return bool(self.landmark_diagnostics)

    def _landmark_residuals(self, lm_ids: np.ndarray, x: Variables, obs: Observations):
        """Per landmark, at estimate x over all its window observations (gated or not): the count
        beyond window.outlier_gate_px or behind window.min_depth_m, the largest error (px) and the
        number of observations."""
        N = lm_ids.size
        if not N or not len(obs):
            return np.zeros(N, np.int64), np.zeros(N), np.zeros(N, np.int64)
        t = reprojection_factor(x.P[obs.lm], x.R[obs.kf], x.p[obs.kf], x.R_IC, x.p_IC, obs.xy, obs.vel,
                                x.td_s - obs.td_used, obs.S, jacobians=False)
        e_px = np.linalg.norm(t.r, axis=1) * self.pixel_noise_px
        gate = float(self.cfg.outlier_gate_px) if self.cfg.outlier_gate_px > 0 else np.inf
        bad = ~(t.depth > self.cfg.min_depth_m) | ~np.isfinite(e_px) | (e_px > gate)
        max_px = np.zeros(N)
        np.maximum.at(max_px, obs.lm, np.where(np.isfinite(e_px), e_px, np.inf))
        return (np.bincount(obs.lm[bad], minlength=N).astype(np.int64), max_px,
                np.bincount(obs.lm, minlength=N).astype(np.int64))

    def _var_ratio(self, lm_ids: np.ndarray, cov_P: np.ndarray) -> np.ndarray:
        """Posterior / prior variance along each landmark's weakest prior direction (the eigenvector
        of the front end's information with the smallest eigenvalue): < 1 where the window's views
        add information along it (for a LiDAR-depth landmark: along the ray, its depth)."""
        if not lm_ids.size:
            return np.zeros(0)
        info = np.array([self._lms[int(i)].info for i in lm_ids]).reshape(-1, 3, 3)
        lam, V = np.linalg.eigh(info)
        u = V[:, :, 0]
        post = np.einsum("ni,nij,nj->n", u, np.asarray(cov_P, np.float64).reshape(-1, 3, 3), u)
        return post * np.maximum(lam[:, 0], 1e-300)

    @staticmethod
    def _copy_state(s: KeyframeState) -> KeyframeState:
        return KeyframeState(s.t_s, s.R_GI, s.p_GI, s.v_G, s.b_g, s.b_a)

    def _store(self, lm_ids: np.ndarray, x: Variables) -> None:
        for k, kf in enumerate(self._kfs):
            kf.state = KeyframeState(kf.state.t_s, x.R[k], x.p[k], x.v[k], x.bg[k], x.ba[k])
        self.R_IC, self.p_IC, self.td_s = x.R_IC.copy(), x.p_IC.copy(), float(x.td_s)
        for n, i in enumerate(lm_ids):
            self._lms[int(i)].P = x.P[n].copy()

    # 4. marginalisation ---------------------------------------------------------------------------
    def _marginalise_oldest(self) -> None:
        """Schur-complement the oldest keyframe (and the landmarks only it observes) into a prior
        on (next keyframe, globals); drop its observations of landmarks that stay (module doc)."""
        lm_ids, x, obs, fac, act = self.problem()
        others = set()
        for kf in self._kfs[1:]:
            others.update(int(i) for i in kf.ids)
        leaving = np.array([n for n, i in enumerate(lm_ids) if int(i) not in others], np.int64)
        sel_obs = np.flatnonzero(obs.active & (obs.kf == 0) & np.isin(obs.lm, leaving))
        sel = Selection(obs=sel_obs, kf_priors=(0,), imu_edges=(1,), lm_priors=leaving,
                        globals_prior=False, marginal=True)
        sysm = assemble(x, obs, fac, sel)
        H_p, g_p = _schur_marginal(sysm, act, leaving)
        x_lin = x.keyframe_blocks(1) + x.globals_blocks()
        self._marginal = LinearPrior.from_information(H_p, g_p, x_lin, (0, 5))
        drop = self._kfs.pop(0)
        for n in leaving:
            self._lms.pop(int(lm_ids[n]), None)
        self.n_marginalised += 1
        log.debug("window: marginalised keyframe %d with %d landmarks (%d observations)",
                  drop.frame_index, leaving.size, sel_obs.size)

    def reset(self) -> None:
        """Forget keyframes, landmarks and the marginalisation prior (the globals are kept)."""
        self._kfs.clear()
        self._lms.clear()
        self._marginal = None


def _information_batch(cov: np.ndarray) -> np.ndarray:
    """cov_G^-1 (L, 3, 3) of front-end landmark covariances; a 1 m isotropic prior where a
    covariance is non-finite or not positive definite."""
    c = np.where(np.isfinite(cov), cov, 0.0)
    c = 0.5 * (c + np.transpose(c, (0, 2, 1)))
    ok = np.isfinite(cov).all(axis=(1, 2))
    ev = np.linalg.eigvalsh(c)
    ok &= ev[:, 0] > 1e-12 * np.maximum(ev[:, 2], 1e-300)
    out = np.broadcast_to(np.eye(3), c.shape).copy()
    if ok.any():
        inv = np.linalg.inv(c[ok])
        out[ok] = 0.5 * (inv + np.transpose(inv, (0, 2, 1)))
    return out


def _schur_marginal(sysm: System, active: np.ndarray, leaving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prior (H_p (22, 22), g_p (22,)) on [keyframe 1, globals] from marginalising keyframe 0's
    active variables and the `leaving` landmarks out of the selected factors' normal equations."""
    K = (sysm.S - G_DIM) // KF_DIM
    o = KF_DIM * K
    m_state = np.flatnonzero(active[:KF_DIM])                     # keyframe 0, active entries
    keep = np.r_[np.arange(KF_DIM, 2 * KF_DIM), np.arange(o, o + G_DIM)]
    nL = leaving.size
    # 1. dense system over [m_state, leaving landmarks | keep]
    Bm = sysm.B[:, leaving, :].reshape(sysm.S, 3 * nL)
    Hmm = np.zeros((m_state.size + 3 * nL,) * 2)
    Hmm[:m_state.size, :m_state.size] = sysm.A[np.ix_(m_state, m_state)]
    Hmm[:m_state.size, m_state.size:] = Bm[m_state]
    Hmm[m_state.size:, :m_state.size] = Bm[m_state].T
    for j, n in enumerate(leaving):
        s = m_state.size + 3 * j
        Hmm[s:s + 3, s:s + 3] = sysm.C[n]
    Hkm = np.hstack([sysm.A[np.ix_(keep, m_state)], Bm[keep]])
    gm = np.r_[sysm.g_s[m_state], sysm.g_l[leaving].reshape(-1)]
    # 2. Schur complement (pseudo-inverse on the marginalised block: it may be rank deficient)
    Hmm = 0.5 * (Hmm + Hmm.T)
    d = 1.0 / np.sqrt(np.maximum(np.diag(Hmm), 1e-300))               # Jacobi scaling (mixed units)
    lam, V = np.linalg.eigh(Hmm * d[:, None] * d[None, :])
    ok = lam > 1e-12 * max(float(lam.max(initial=0.0)), 1e-300)
    Hinv = d[:, None] * ((V[:, ok] / lam[ok]) @ V[:, ok].T) * d[None, :]
    H_p = sysm.A[np.ix_(keep, keep)] - Hkm @ Hinv @ Hkm.T
    g_p = sysm.g_s[keep] - Hkm @ Hinv @ gm
    return 0.5 * (H_p + H_p.T), g_p
