"""Camera reprojection measurement model (R2LIVE Section IV-H/IV-I, eqs. 16-22, Appendix D).

For a landmark P_G (world, m) observed at the distorted pixel z (px):

    p_I = R_GI^T (P_G - p_GI),   p_C = R_IC^T (p_I - p_IC)                 # camera-frame point
    e   = pi(p_C) - z                                                      # eq. (16), px

With right perturbations R_GI Exp(dr_GI), p_GI + dp_GI, R_IC Exp(dr_IC), p_IC + dp_IC
(our derivation; the paper's transcribed Appendix D has typos, the tests check it numerically):

    d p_C / d dr_GI = R_IC^T [p_I]x        d p_C / d dp_GI = -R_IC^T R_GI^T
    d p_C / d dr_IC = [p_C]x               d p_C / d dp_IC = -R_IC^T
    d p_C / d P_G   = R_IC^T R_GI^T

    H_s^c = J_pi [ R_IC^T [p_I]x, -R_IC^T R_GI^T, [p_C]x, -R_IC^T ]   (2x12)  # eq. (17)
    F_Ps  = J_pi R_IC^T R_GI^T                                          (2x3)   # eq. (18)

with J_pi = d pi / d p_C (2x3, lens included, CameraModel.project_jacobian). The landmark error
enters the noise (eq. 20): Sigma = sigma_px^2 I + F_Ps Sigma_Ps F_Ps^T (2x2 per feature).

Anchored landmarks (online extrinsic): a landmark positioned at an anchor image from the filter's
camera pose there inherits that pose's extrinsic error, so a fixed P_G would "confirm" a wrong
R_IC/p_IC (at rest the residual is zero whatever the extrinsic). With `anchors` (the landmark in its
anchor camera frame p_Ca and the anchor IMU pose R_GIa, p_GIa, held fixed) the landmark follows
the current extrinsic:

    P_G(x) = R_GIa (R_IC p_Ca + p_IC) + p_GIa
    d P_G / d dr_IC = -R_GIa R_IC [p_Ca]x      d P_G / d dp_IC = R_GIa

and the extrinsic columns of H gain F_Ps d P_G / d(dr_IC, dp_IC). At the anchor pose they cancel
(no extrinsic information without motion); rotation about other axes makes it observable (the
hand-eye AX = XB constraint). The anchor IMU pose's own uncertainty can be added to Sigma_Ps
by the caller (`VisibleLandmarks.cov_G`).

Robustness: features behind the camera (z_C below min_depth_m) or projecting outside the image are
dropped at every iterate. Outliers are rejected by a chi-square gate (chi2_gate: 95 %, 2 dof = 5.991 by
default; the front end passes camera.gate_chi2, 10 sigma), decided once at the first linearisation
(the prior) and then frozen. gate="fit" (the default when the
prior covariance P is given): the gate tests the residual left after a robust fit of the pose to
all valid features, e' = e + H dx with dx the Huber-IRLS MAP step from the prior,
dx = -(P^-1 + A_w)^-1 b_w (a few reweightings of the linearisation at the prior), on
e'^T Sigma^-1 e'. gate="prior" (or no P given): the innovation e^T S^-1 e at the prior, S = Sigma +
H P H^T (Sigma without P). The innovation gate trusts P: where P is over-confident (after a LiDAR
blackout the filter believed its position to 1 mm with 4 cm of drift) it rejects the landmarks
that disagree with the drifted pose, which are the ones that could correct it; a feature that
disagrees with the robust fit of the others is an outlier whatever P says. The survivors get a
Huber weight on the Mahalanobis norm r = sqrt(e^T Sigma^-1 e) (w = 1 for r <= k, else k / r),
recomputed at every iterate (IRLS).

Reduction (NumPy, vectorised): A = sum w H^T Sigma^-1 H, b = sum w H^T Sigma^-1 e,
sq_sum = sum w e^T Sigma^-1 e, on columns [r_GI, p_GI(, r_IC, p_IC)] of state.LAYOUT.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ...errors import EstimatorError
from ...geometry.so3 import skew
from ..esikf import NormalEquations
from ..state import NavState, indices
from ..vision.camera_model import CameraModel
from ..vision.landmarks import VisibleLandmarks

log = logging.getLogger(__name__)

POSE_COLS = indices(("r_GI", "p_GI"))
FULL_COLS = indices(("r_GI", "p_GI", "r_IC", "p_IC"))
CHI2_95_2DOF = 5.991464547107979


def _inv2(S: np.ndarray) -> np.ndarray:
    """Closed-form inverse of (N, 2, 2) symmetric matrices."""
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = a * c - b * b
    out = np.empty_like(S)
    out[:, 0, 0], out[:, 1, 1] = c / det, a / det
    out[:, 0, 1] = out[:, 1, 0] = -b / det
    return out


def reprojection_jacobians(camera: CameraModel, P_G: np.ndarray, R_GI: np.ndarray, p_GI: np.ndarray,
                           R_IC: np.ndarray, p_IC: np.ndarray):
    """Predicted pixels and Jacobians for landmarks P_G (N, 3) at one state.

    Returns (px (N, 2), p_C (N, 3), H (N, 2, 12) on [dr_GI, dp_GI, dr_IC, dp_IC], F (N, 2, 3) =
    d e / d P_G), px/rad and px/m. Rows with p_C behind the camera are NaN (CameraModel).
    """
    P_G = np.asarray(P_G, np.float64).reshape(-1, 3)
    p_I = (P_G - p_GI) @ R_GI                      # R_GI^T (P_G - p_GI), row-wise
    p_C = (p_I - p_IC) @ R_IC                      # R_IC^T (p_I - p_IC)
    px, J = camera.project_jacobian(p_C)           # J: d pi / d p_C (N, 2, 3)
    R_CI = R_IC.T
    R_CG = R_CI @ R_GI.T
    H = np.empty((P_G.shape[0], 2, 12))
    H[:, :, 0:3] = J @ (R_CI @ skew(p_I))   # eq. (17), dr_GI
    H[:, :, 3:6] = -(J @ R_CG)                     # dp_GI
    H[:, :, 6:9] = J @ skew(p_C)            # dr_IC
    H[:, :, 9:12] = -(J @ R_CI)                    # dp_IC
    F = J @ R_CG                                   # eq. (18), d e / d P_G
    return px, p_C, H, F


@dataclass(frozen=True, eq=False)
class LandmarkAnchors:
    """Anchor frames of N landmarks (rows aligned with VisibleLandmarks): the anchor IMU pose
    R_GI (N, 3, 3), p_GI (N, 3) m (fixed), the landmark in the anchor camera frame p_C (N, 3) m,
    and `valid` (N,) (False rows keep their fixed P_G)."""

    R_GI: np.ndarray
    p_GI: np.ndarray
    p_C: np.ndarray
    valid: np.ndarray


def anchored_points(anchors: LandmarkAnchors, R_IC: np.ndarray, p_IC: np.ndarray):
    """(P_G (N, 3), dP_G / d[dr_IC, dp_IC] (N, 3, 6)) of anchored landmarks at extrinsic (R_IC, p_IC)."""
    q_I = anchors.p_C @ R_IC.T + p_IC                                     # R_IC p_Ca + p_IC
    P_G = np.einsum("nij,nj->ni", anchors.R_GI, q_I) + anchors.p_GI
    J = np.empty((P_G.shape[0], 3, 6))
    J[:, :, 0:3] = -(anchors.R_GI @ (R_IC @ skew(anchors.p_C)))   # right perturbation of R_IC
    J[:, :, 3:6] = anchors.R_GI
    return P_G, J


class CameraReprojModel:
    """Reprojection model of one image's visible landmarks; plug into esikf.iterated_update.

    camera: CameraModel; visible: VisibleLandmarks (px observed, P_G, cov_G in m^2);
    pixel_noise_px: sigma of a pixel measurement (px); huber_px: Huber threshold on the
    Mahalanobis norm (in sigmas; None/0 = plain least squares); chi2_gate: gate on e^T S^-1 e
    (None/0 = off); estimate_extrinsic: include the [r_IC, p_IC] columns; prior_cov: the 21x21
    prior P (FilterState.P) for the gate; min_features: fewer usable features -> None; gate: "fit"
    (gate the residuals left by a robust fit from the prior; needs prior_cov, else as "prior") or
    "prior" (the innovation at the prior), see the module doc.
    """

    name = "camera"

    def __init__(self, camera: CameraModel, visible: VisibleLandmarks, pixel_noise_px: float = 1.0,
                 huber_px: float | None = 1.5, chi2_gate: float | None = CHI2_95_2DOF,
                 estimate_extrinsic: bool = True, *, prior_cov: np.ndarray | None = None,
                 min_features: int = 5, min_depth_m: float = 0.05, border_px: float = 0.0,
                 anchors: LandmarkAnchors | None = None, gate: str = "fit"):
        if not np.isfinite(pixel_noise_px) or pixel_noise_px <= 0.0:
            raise EstimatorError(f"camera pixel noise must be positive, got {pixel_noise_px} px "
                                 "(set camera.pixel_noise_px > 0)")
        self.camera = camera
        self.visible = visible
        self.z = np.asarray(visible.px, np.float64).reshape(-1, 2)
        self.P_G = np.asarray(visible.P_G, np.float64).reshape(-1, 3)
        cov = np.asarray(visible.cov_G, np.float64).reshape(-1, 3, 3)
        self.cov_G = np.where(np.isfinite(cov), cov, 0.0)
        self.sigma2 = float(pixel_noise_px) ** 2
        self.huber = float(huber_px) if huber_px else None
        self.chi2_gate = float(chi2_gate) if chi2_gate else None
        self.estimate_extrinsic = bool(estimate_extrinsic)
        self.cols = FULL_COLS if self.estimate_extrinsic else POSE_COLS
        self.prior_cov = None if prior_cov is None else np.asarray(prior_cov, np.float64)
        self.min_features = int(min_features)
        self.min_depth_m = float(min_depth_m)
        self.border_px = float(border_px)
        self.anchors = anchors if anchors is not None and np.any(anchors.valid) else None
        if gate not in ("fit", "prior"):
            raise EstimatorError(f"camera gate must be 'fit' or 'prior', got {gate!r} (camera.gate)")
        self.gate = gate
        self.gate_mask: np.ndarray | None = None      # frozen at the first call
        self.calls = 0
        self.n_used = 0
        self.n_gated = 0
        self.n_invalid = 0
        self.last_mask: np.ndarray | None = None
        self.last_weights: np.ndarray | None = None
        self.too_few = False

    def __len__(self) -> int:
        return int(self.z.shape[0])

    # 1. per-feature terms -----------------------------------------------------------------------
    def linearize(self, state: NavState):
        """(e (N, 2) px, H (N, 2, m), Sigma (N, 2, 2) px^2, valid (N,)) at `state` (eq. 16-20)."""
        P_G, dP = self.P_G, None
        if self.anchors is not None and self.estimate_extrinsic:            # landmarks follow R_IC, p_IC
            Pa, dP = anchored_points(self.anchors, state.R_IC, state.p_IC)
            P_G = np.where(self.anchors.valid[:, None], Pa, self.P_G)
        px, p_C, H, F = reprojection_jacobians(self.camera, P_G, state.R_GI, state.p_GI,
                                               state.R_IC, state.p_IC)
        if dP is not None:
            H[:, :, 6:12] += np.where(self.anchors.valid[:, None, None], F @ dP, 0.0)
        e = px - self.z                                                    # eq. (16)
        Sigma = self.sigma2 * np.eye(2) + F @ self.cov_G @ np.transpose(F, (0, 2, 1))   # eq. (20)
        valid = ((p_C[:, 2] > self.min_depth_m) & self.camera.in_image(px, self.border_px)
                 & np.isfinite(e).all(axis=1) & np.isfinite(H).all(axis=(1, 2)))
        if not self.estimate_extrinsic:
            H = H[:, :, :6]
        return e, H, Sigma, valid

    def _gate(self, e, H, Sigma, valid) -> np.ndarray:
        """Chi-square gate at the prior: on the residuals after the robust fit (gate "fit" with the
        prior P known) or on the innovation (gate "prior"; S = Sigma without P)."""
        if self.chi2_gate is None:
            return np.ones(e.shape[0], bool)
        if self.gate == "fit" and self.prior_cov is not None:
            return self._gate_after_fit(e, H, Sigma, valid)
        S = Sigma.copy()
        if self.prior_cov is not None:
            Pc = self.prior_cov[np.ix_(self.cols, self.cols)]
            Hv = np.where(valid[:, None, None], H, 0.0)
            S = S + Hv @ Pc @ np.transpose(Hv, (0, 2, 1))
        ev = np.where(valid[:, None], e, 0.0)
        d2 = np.einsum("ni,nij,nj->n", ev, _inv2(S), ev)
        return d2 <= self.chi2_gate

    def _gate_after_fit(self, e, H, Sigma, valid, reweights: int = 2) -> np.ndarray:
        """Gate "fit": e'^T Sigma^-1 e' <= chi2 with e' = e + H dx, dx the MAP step from the prior
        over all valid features, Huber-weighted (IRLS, `reweights` passes, weights from e').
        Works on whitened rows L^T e, L^T H (Sigma^-1 = L L^T, closed-form 2x2 Cholesky)."""
        ok = np.flatnonzero(valid)
        d2 = np.full(e.shape[0], np.inf)
        if ok.size == 0:
            return d2 <= self.chi2_gate
        W = _inv2(Sigma[ok])
        a, b, c = W[:, 0, 0], W[:, 0, 1], W[:, 1, 1]
        l11 = np.sqrt(a)
        l21, l22 = b / l11, np.sqrt(np.maximum(c - b * b / a, 0.0))
        Hv, ev = H[ok], e[ok]
        Hw = np.empty_like(Hv)                                               # L^T H, L^T e
        Hw[:, 0] = l11[:, None] * Hv[:, 0] + l21[:, None] * Hv[:, 1]
        Hw[:, 1] = l22[:, None] * Hv[:, 1]
        ew = np.column_stack([l11 * ev[:, 0] + l21 * ev[:, 1], l22 * ev[:, 1]])
        Hf, m = Hw.reshape(-1, Hw.shape[2]), Hw.shape[2]
        Pc = self.prior_cov[np.ix_(self.cols, self.cols)]
        r = ew
        for _ in range(max(1, reweights)):
            w = np.ones(ok.size)
            if self.huber is not None:                                       # Huber weights at e'
                rn = np.sqrt(np.sum(r * r, axis=1))
                big = rn > self.huber
                w[big] = self.huber / rn[big]
            ww = np.repeat(w, 2)
            A = (Hf * ww[:, None]).T @ Hf
            bb = Hf.T @ (ww * ew.reshape(-1))
            dx = -Pc @ np.linalg.solve(np.eye(m) + A @ Pc, bb)                # -(P^-1 + A)^-1 b, no P^-1
            r = ew + (Hf @ dx).reshape(-1, 2)
        d2[ok] = np.sum(r * r, axis=1)
        return d2 <= self.chi2_gate

    # 2. the MeasurementModel protocol -----------------------------------------------------------
    def normal_equations(self, state: NavState) -> NormalEquations | None:
        """A = sum w H^T Sigma^-1 H, b = sum w H^T Sigma^-1 e on `cols`; None when too few features."""
        self.calls += 1
        if self.z.shape[0] == 0:
            self.too_few = True
            return None
        e, H, Sigma, valid = self.linearize(state)
        if self.gate_mask is None:                                         # first call = prior
            self.gate_mask = self._gate(e, H, Sigma, valid)
            self.n_gated = int(np.count_nonzero(valid & ~self.gate_mask))
        mask = valid & self.gate_mask
        self.n_invalid = int(np.count_nonzero(~valid))
        self.last_mask = mask
        self.n_used = int(np.count_nonzero(mask))
        if self.n_used < self.min_features:
            self.too_few = True
            return None
        self.too_few = False
        e, H, W = e[mask], H[mask], _inv2(Sigma[mask])                     # W = Sigma^-1
        r2 = np.einsum("ni,nij,nj->n", e, W, e)
        w = np.ones_like(r2)
        if self.huber is not None:                                         # Huber on the Mahalanobis norm
            r = np.sqrt(r2)
            big = r > self.huber
            w[big] = self.huber / r[big]
        self.last_weights = w
        Ww = W * w[:, None, None]
        HtW = np.einsum("nki,nkl->nil", H, Ww)                              # H^T (w Sigma^-1), (N, m, 2)
        A = np.einsum("nil,nlj->ij", HtW, H)
        b = np.einsum("nil,nl->i", HtW, e)
        return NormalEquations(A=0.5 * (A + A.T), b=b, cols=self.cols, n=2 * self.n_used,
                               sq_sum=float(np.dot(w, r2)), name=self.name,
                               info={"n_features": int(self.z.shape[0]), "n_used": self.n_used,
                                     "n_gated": self.n_gated, "n_invalid": self.n_invalid,
                                     "rms_px": float(np.sqrt(np.mean(np.sum(e * e, axis=1))))})


__all__ = ["CameraReprojModel", "LandmarkAnchors", "anchored_points", "reprojection_jacobians", "CHI2_95_2DOF", "POSE_COLS", "FULL_COLS"]
