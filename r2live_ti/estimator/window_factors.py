"""Factors of the sliding-window graph (R2LIVE Section V, "FG-OPM"): residuals and analytic Jacobians.

Every factor returns a *whitened* residual (unit covariance) and its Jacobians, so a factor's cost
is |r|^2 and its normal-equation contribution J^T J, J^T r. Error states (issue 8 interface):

    keyframe (15): [dr_GI, dp_GI, dv_G, db_g, db_a]   R_GI Exp(dr), additive elsewhere
    globals  (7):  [dr_IC, dp_IC, dt_d]                R_IC Exp(dr_IC), p_IC + dp_IC, t_d + dt_d
    landmark (3):  P_G + dP                            world frame, m

Reprojection factor (vectorised over observations). A feature observed at the undistorted
normalised coordinates xy, with image-plane velocity vel (1/s), in a keyframe whose state the
filter placed at t = stamp - t_d_used. The image was really exposed at stamp - t_d, so the feature
at the keyframe-state time is (VINS-Mono's time-offset model, first order in the velocity)

    xy(stamp - t_d_used) = xy + vel ((stamp - t_d_used) - (stamp - t_d)) = xy + vel (t_d - t_d_used)

and the residual on the normalised plane is

    p_I = R_GI^T (P_G - p_GI),  p_C = R_IC^T (p_I - p_IC)
    e   = p_C[:2] / p_C[2] - (xy + vel (t_d - t_d_used))                       (cf. eq. 16)

whitened by S = diag(fx, fy) J_lens(xy) / sigma_px (vision.landmarks.whitening: the normalised-plane
error mapped to pixels through the lens Jacobian, divided by the pixel noise). With J_n = d(p_C[:2]
/ p_C[2]) / d p_C the Jacobians are those of eq. (17)-(18) on the normalised plane:

    d e / d dr_GI = J_n R_IC^T [p_I]x      d e / d dp_GI = -J_n R_IC^T R_GI^T
    d e / d dr_IC = J_n [p_C]x             d e / d dp_IC = -J_n R_IC^T
    d e / d dt_d  = -vel                   d e / d P_G   =  J_n R_IC^T R_GI^T

Robust loss: Huber on the whitened norm s = |S e| with threshold k (sigmas),
rho(s^2) = s^2 for s <= k, 2 k s - k^2 beyond; IRLS weight w = rho' = min(1, k / s).

Priors: `PosePrior` (the filter's keyframe pose with its 6x6 covariance, R2LIVE's "LiDAR pose
constraint" in soft form), `LinearPrior` (a Gaussian on a tangent vector of some variables; the
globals prior and the marginalisation prior), landmark priors (front-end P_G, cov_G).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import EstimatorError
from ..geometry.so3 import SKEW9, exp_and_jr_batch, exp_so3, jr_inv_batch, jr_inv_single, log_so3_batch, log_so3_single

__all__ = ["reprojection_factor", "huber_weights", "huber_cost", "sqrt_information",
           "PosePrior", "LinearPrior", "inv3_batch", "ReprojectionTerms", "ImuEdges",
           "imu_edges_linearize", "imu_edges_jacobian", "reprojection_sorted"]

_MIN_Z = 1e-9


def inv3_batch(M: np.ndarray) -> np.ndarray:
    """Inverses of (N, 3, 3) matrices by the adjugate (closed form, vectorised)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
    g, h, i = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty_like(M)
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = A, B, C
    out[:, 0, 1], out[:, 1, 1], out[:, 2, 1] = -(b * i - c * h), a * i - c * g, -(a * h - b * g)
    out[:, 0, 2], out[:, 1, 2], out[:, 2, 2] = b * f - c * e, -(a * f - c * d), a * e - b * d
    return out / det[:, None, None]


@dataclass
class ReprojectionTerms:
    """Whitened residuals r (n, 2) and Jacobians for n observations; depth (n,) = p_C z (m).

    J_pose (n, 2, 6) on [dr_GI, dp_GI] of the observing keyframe, J_glob (n, 2, 7) on
    [dr_IC, dp_IC, dt_d], J_P (n, 2, 3) on the landmark. None when not requested."""

    r: np.ndarray
    depth: np.ndarray
    J_pose: np.ndarray | None = None
    J_glob: np.ndarray | None = None
    J_P: np.ndarray | None = None


def _cross_rows(a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Rows of a (n, 2, 3) crossed with p (n, 3): a_k x p = a_k [p]x (explicit, faster than np.cross)."""
    a0, a1, a2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
    p0, p1, p2 = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    return np.stack([a1 * p2 - a2 * p1, a2 * p0 - a0 * p2, a0 * p1 - a1 * p0], axis=2)


def _project(p_I, R_IC, p_IC, xy, vel, dtd_s, S):
    """From IMU-frame landmark positions p_I (n, 3): camera-frame p_C, the clamped 1/z, the
    normalised projection and the whitened residual r (n, 2) of eq. (16) with the t_d shift."""
    p_C = (p_I - p_IC) @ R_IC                                        # R_IC^T (p_I - p_IC)
    z = p_C[:, 2]
    iz = 1.0 / np.where(np.abs(z) > _MIN_Z, z, _MIN_Z)
    proj = p_C[:, :2] * iz[:, None]
    e = proj - (xy + vel * dtd_s[:, None])                           # cf. eq. (16), normalised plane
    return p_C, iz, proj, _apply2(S, e)


def _whitened_projection_jacobian(S, iz, proj, R_IC, out: np.ndarray | None = None):
    """S J_n (n, 2, 3) with J_n = [[1/z, 0, -x/z], [0, 1/z, -y/z]] (x, y = proj), and S J_n R_IC^T.
    `out` (n, 2, 2, 3): S J_n R_IC^T written to out[:, :, 0] and S J_n to out[:, :, 1] (views returned)."""
    n = iz.shape[0]
    if out is None:
        out = np.empty((n, 2, 2, 3))
    SJ, SJ_CI = out[:, :, 1], out[:, :, 0]
    SJ[:, :, 0:2] = S * iz[:, None, None]
    SJ[:, :, 2] = -_apply2(S, proj) * iz[:, None]
    np.matmul(SJ.reshape(2 * n, 3), R_IC.T, out=SJ_CI.reshape(2 * n, 3))   # views: out is C-contiguous
    return SJ, SJ_CI


def _apply2(S: np.ndarray, v: np.ndarray) -> np.ndarray:
    """S (n, 2, 2) times v (n, 2), row by row."""
    return S[:, :, 0] * v[:, 0:1] + S[:, :, 1] * v[:, 1:2]


def reprojection_factor(P_G, R_GI, p_GI, R_IC, p_IC, xy, vel, dtd_s, S, jacobians: bool = True
                        ) -> ReprojectionTerms:
    """Reprojection residuals (module docstring) of n observations, vectorised.

    P_G (n, 3) m; R_GI (n, 3, 3), p_GI (n, 3) the observing keyframe's pose; R_IC (3, 3), p_IC (3,);
    xy (n, 2) undistorted normalised coords; vel (n, 2) 1/s; dtd_s (n,) = t_d - t_d_used (s);
    S (n, 2, 2) whitening. Points behind the camera keep finite (meaningless) values: callers
    mask them with `depth`. Row-vector identity used below: a [p]x = a x p."""
    n = P_G.shape[0]
    p_I = np.matmul((P_G - p_GI)[:, None, :], R_GI)[:, 0, :]        # R_GI^T (P_G - p_GI)
    p_C, iz, proj, r = _project(p_I, R_IC, p_IC, xy, vel, dtd_s, S)
    if not jacobians:
        return ReprojectionTerms(r, p_C[:, 2])
    SJ, SJ_CI = _whitened_projection_jacobian(S, iz, proj, R_IC)    # S J_n, S J_n R_IC^T
    J_P = np.matmul(SJ_CI, np.transpose(R_GI, (0, 2, 1)))            # eq. (18) on the normalised plane
    J_pose = np.empty((n, 2, 6))
    J_pose[:, :, 0:3] = _cross_rows(SJ_CI, p_I)                      # eq. (17), dr_GI: S J_n R_IC^T [p_I]x
    J_pose[:, :, 3:6] = -J_P                                         # dp_GI
    J_glob = np.empty((n, 2, 7))
    J_glob[:, :, 0:3] = _cross_rows(SJ, p_C)                         # dr_IC: S J_n [p_C]x
    J_glob[:, :, 3:6] = -SJ_CI                                       # dp_IC
    J_glob[:, :, 6] = -_apply2(S, vel)                               # dt_d through the feature velocity
    return ReprojectionTerms(r, p_C[:, 2], J_pose, J_glob, J_P)


def _cross_rows_into(out: np.ndarray, a: np.ndarray, p: np.ndarray) -> None:
    """out (..., 3) = a (..., 3) x p (broadcast against a), written in place (as `_cross_rows`,
    no stacking)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    p0, p1, p2 = p[..., 0], p[..., 1], p[..., 2]
    out[..., 0] = a1 * p2 - a2 * p1
    out[..., 1] = a2 * p0 - a0 * p2
    out[..., 2] = a0 * p1 - a1 * p0


def reprojection_sorted(P_G, R_GI, p_GI, bounds, R_IC, p_IC, xy, vel, dtd_s, S, jacobians: bool = True,
                        out: np.ndarray | None = None, J_td: np.ndarray | None = None):
    """`reprojection_factor` for observations sorted by keyframe (the solver's fast path; same
    maths, parity-tested): R_GI (K, 3, 3), p_GI (K, 3) the keyframes, bounds (K + 1,) the
    observation range [bounds[k], bounds[k+1]) of keyframe k; the other arguments per
    observation as in `reprojection_factor`. The per-keyframe rotations are applied by one
    GEMM per keyframe instead of n batched 3x3 products.

    Returns (r (n, 2), depth (n,), J (n, 2, 16) or None) with J's columns [dr_GI, dp_GI (6) |
    dr_IC, dp_IC, dt_d (7) | P_G (3)] (the J_pose | J_glob | J_P of `ReprojectionTerms`).
    `out` (n, 2, >= 16): written in place (its first 16 columns) and returned as J. `J_td` (n, 2):
    the dt_d column -S vel when the caller has it (it is constant during a solve)."""
    n, K = P_G.shape[0], R_GI.shape[0]
    pp = np.empty((n, 2, 3))                                         # [p_I, p_C] side by side
    p_I = pp[:, 0]
    for k in range(K):
        a, b = bounds[k], bounds[k + 1]
        if b > a:
            np.matmul(P_G[a:b] - p_GI[k], R_GI[k], out=p_I[a:b])       # R_GI^T (P_G - p_GI)
    p_C, iz, proj, r = _project(p_I, R_IC, p_IC, xy, vel, dtd_s, S)
    z = p_C[:, 2]
    if not jacobians:
        return r, z, None
    pp[:, 1] = p_C
    aa = np.empty((n, 2, 2, 3))                                      # [S J_n R_IC^T, S J_n] per row
    SJ, SJ_CI = _whitened_projection_jacobian(S, iz, proj, R_IC, out=aa)
    J = np.empty((n, 2, 16)) if out is None else out
    if not J.flags.c_contiguous or J.shape[:2] != (n, 2) or J.shape[2] < 16:
        raise ValueError(f"reprojection_sorted: out must be a C-contiguous ({n}, 2, >= 16) array, got {J.shape}")
    JP = J[:, :, 13:16].reshape(2 * n, 3)                            # views (J is C-contiguous)
    for k in range(K):
        a, b = bounds[k], bounds[k + 1]
        if b > a:                                                    # eq. (18) on the normalised plane
            np.matmul(SJ_CI[a:b].reshape(-1, 3), R_GI[k].T, out=JP[2 * a:2 * b])
    # eq. (17) dr_GI = S J_n R_IC^T [p_I]x and dr_IC = S J_n [p_C]x: columns 0:3 and 6:9 at once
    _cross_rows_into(J[:, :, :9].reshape(n, 2, 3, 3)[:, :, ::2, :], aa, pp[:, None])
    np.negative(J[:, :, 13:16], out=J[:, :, 3:6])                    # dp_GI
    np.negative(SJ_CI, out=J[:, :, 9:12])                            # dp_IC
    J[:, :, 12] = -_apply2(S, vel) if J_td is None else J_td         # dt_d through the feature velocity
    return r, z, J


def imu_edges_linearize(E: "ImuEdges", Ri, pi, vi, bgi, bai, Rj, pj, vj, bgj, baj, g_G):
    """Batched IMU preintegration residuals and Jacobians for E edges (the formulas of
    estimator.preintegration.Preintegration.linearize, vectorised over edges; parity-tested):

        r_R = Log((dR Exp(J_R_bg dbg))^T R_i^T R_j)
        r_p = R_i^T (p_j - p_i - v_i T - g T^2 / 2) - (dp + J_p_bg dbg + J_p_ba dba)
        r_v = R_i^T (v_j - v_i - g T) - (dv + J_v_bg dbg + J_v_ba dba)
        r_bg = b_g_j - b_g_i, r_ba = b_a_j - b_a_i,   dbg = b_g_i - b_g_lin, dba = b_a_i - b_a_lin

    States as arrays (E, 3, 3) / (E, 3). Returns r (E, 15), Ji (E, 15, 15), Jj (E, 15, 15)."""
    r, J = imu_edges_jacobian(E, Ri, pi, vi, bgi, bai, Rj, pj, vj, bgj, baj, g_G)
    return r, J[:, :, :15], J[:, :, 15:]


def imu_edges_jacobian(E: "ImuEdges", Ri, pi, vi, bgi, bai, Rj, pj, vj, bgj, baj, g_G,
                       out: np.ndarray | None = None):
    """`imu_edges_linearize` with the Jacobians side by side: (r (E, 15), J (E, 15, 30) = [Ji | Jj]).
    `out` (E, 15, >= 30): J is written into its first 30 columns. The constant blocks (bias
    Jacobians, identities) come from E's template (`ImuEdges.jacobian_template`)."""
    T = E.dt[:, None]
    n = E.dt.size
    dbg, dba = bgi - E.bg_lin, bai - E.ba_lin
    phi = np.einsum("eij,ej->ei", E.J_R_bg, dbg)
    Rt = np.transpose(Ri, (0, 2, 1))
    E_phi, Jr_phi = exp_and_jr_batch(phi)
    M = np.transpose(E.dR @ E_phi, (0, 2, 1)) @ Rt @ Rj               # Exp(r_R)
    u = np.empty((n, 2, 3))
    u[:, 0] = pj - pi - vi * T - 0.5 * g_G * T * T
    u[:, 1] = vj - vi - g_G * T
    u = np.matmul(u, Ri)                                               # rows R_i^T (.): u_p, u_v
    r = np.empty((n, 15))
    r[:, 0:3] = e = log_so3_batch(M)
    r[:, 3:9] = u.reshape(n, 6) - (E.dpv + np.einsum("eij,ej->ei", E.J_pv_b, np.concatenate([dbg, dba], axis=1)))
    r[:, 9:12] = bgj - bgi
    r[:, 12:15] = baj - bai
    Jinv = jr_inv_batch(e)
    J = out[:, :, :30] if out is not None else np.empty((n, 15, 30))
    J[...] = E.jacobian_template()
    J[:, 0:3, 0:3] = -Jinv @ np.transpose(Rj, (0, 2, 1)) @ Ri
    J[:, 0:3, 9:12] = -Jinv @ np.transpose(M, (0, 2, 1)) @ Jr_phi @ E.J_R_bg
    J[:, 0:3, 15:18] = Jinv
    sk = (u @ SKEW9).reshape(n, 2, 3, 3)                              # [u_p]x, [u_v]x
    J[:, 3:6, 0:3], J[:, 6:9, 0:3] = sk[:, 0], sk[:, 1]
    nRt = -Rt
    J[:, 3:6, 3:6] = J[:, 6:9, 6:9] = nRt
    J[:, 3:6, 6:9] = nRt * T[:, :, None]
    J[:, 3:6, 18:21] = J[:, 6:9, 21:24] = Rt
    return r, J


@dataclass
class ImuEdges:
    """Stacked preintegrated measurements of E edges (snapshots of W1's Preintegration objects):
    dt (E,) s, dR (E, 3, 3), dv, dp (E, 3), linearisation biases, bias Jacobians (E, 3, 3), and the
    sqrt information L (E, 15, 15) of each edge's covariance."""

    dt: np.ndarray
    dR: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    bg_lin: np.ndarray
    ba_lin: np.ndarray
    J_R_bg: np.ndarray
    J_v_bg: np.ndarray
    J_v_ba: np.ndarray
    J_p_bg: np.ndarray
    J_p_ba: np.ndarray
    L: np.ndarray
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def subset(self, mask: np.ndarray) -> "ImuEdges":
        return ImuEdges(*(getattr(self, f.name)[mask] for f in fields(self) if f.init))

    @property
    def dpv(self) -> np.ndarray:
        """[dp, dv] (E, 6)."""
        d = self._derived.get("dpv")
        if d is None:
            d = self._derived["dpv"] = np.concatenate([self.dp, self.dv], axis=1)
        return d

    @property
    def J_pv_b(self) -> np.ndarray:
        """[[J_p_bg, J_p_ba], [J_v_bg, J_v_ba]] (E, 6, 6): d [dp, dv] / d [b_g, b_a]."""
        d = self._derived.get("J_pv_b")
        if d is None:
            d = self._derived["J_pv_b"] = np.concatenate([np.concatenate([self.J_p_bg, self.J_p_ba], axis=2),
                                                          np.concatenate([self.J_v_bg, self.J_v_ba], axis=2)], axis=1)
        return d

    def jacobian_template(self) -> np.ndarray:
        """(E, 15, 30) [Ji | Jj] with the state-independent blocks filled (bias Jacobians of r_p and
        r_v, the bias random-walk identities) and zeros elsewhere."""
        t = self._derived.get("template")
        if t is None:
            t = np.zeros((self.dt.size, 15, 30))
            t[:, 3:9, 9:15] = -self.J_pv_b
            I3 = np.eye(3)
            t[:, 9:12, 9:12] = t[:, 12:15, 12:15] = -I3
            t[:, 9:12, 24:27] = t[:, 12:15, 27:30] = I3
            self._derived["template"] = t
        return t

    @classmethod
    def stack(cls, items: list) -> "ImuEdges":
        """From a list of (Preintegration, L) pairs."""
        pre = [p for p, _ in items]
        f = lambda name: np.stack([np.asarray(getattr(p, name), np.float64) for p in pre])  # noqa: E731
        return cls(np.array([float(p.dt_s) for p in pre]), f("dR"), f("dv"), f("dp"), f("b_g_lin"),
                   f("b_a_lin"), f("J_R_bg"), f("J_v_bg"), f("J_v_ba"), f("J_p_bg"), f("J_p_ba"),
                   np.stack([L for _, L in items]))


def huber_weights(s: np.ndarray, k: float | None) -> np.ndarray:
    """IRLS weights rho'(s^2) = min(1, k / s) for whitened norms s (k None/0: least squares)."""
    if not k:
        return np.ones_like(s)
    return np.where(s > k, k / np.maximum(s, 1e-300), 1.0)


def huber_cost(s: np.ndarray, k: float | None) -> np.ndarray:
    """rho(s^2): s^2 inside the threshold, 2 k s - k^2 beyond (continuous, C1)."""
    if not k:
        return s * s
    return np.where(s > k, 2.0 * k * s - k * k, s * s)


def sqrt_information(cov: np.ndarray, name: str) -> np.ndarray:
    """L with L^T L = cov^-1 (upper Cholesky factor of the information), for whitening."""
    cov = np.asarray(cov, np.float64)
    if not np.all(np.isfinite(cov)):
        raise EstimatorError(f"{name}: covariance has non-finite entries; pass a finite SPD matrix")
    try:
        info = np.linalg.inv(0.5 * (cov + cov.T))
        return np.linalg.cholesky(0.5 * (info + info.T)).T
    except np.linalg.LinAlgError as exc:
        raise EstimatorError(f"{name}: covariance is not positive definite ({exc}); "
                             "pass an SPD covariance (add a small diagonal if it is singular)") from exc


@dataclass
class PosePrior:
    """Gaussian on a keyframe pose: r = L [Log(R_0^T R_GI), p_GI - p_0] with L^T L = cov^-1.

    R2LIVE holds the LiDAR poses fixed; this is the soft form with the filter's covariance."""

    R_0: np.ndarray
    p_0: np.ndarray
    L: np.ndarray                     # (6, 6) sqrt information

    def evaluate(self, R_GI: np.ndarray, p_GI: np.ndarray, jacobians: bool = True):
        """(r (6,), J (6, 6) on [dr_GI, dp_GI] or None)."""
        d = np.concatenate([log_so3_single(self.R_0.T @ R_GI), p_GI - self.p_0])
        r = self.L @ d
        if not jacobians:
            return r, None
        J = self.L.copy()
        J[:, 0:3] = self.L[:, 0:3] @ jr_inv_single(d[0:3])
        return r, J


@dataclass
class LinearPrior:
    """Gaussian on the tangent of some variables, linearised once (first-estimate Jacobians).

    r = r0 + J0 dx, dx = x (-) x_lin with the boxminus of each block; the rotation blocks' exact
    Jacobian d dx / d delta = Jr^-1(dx_rot) is applied on the right. `rot_blocks` lists the start
    indices of the rotation blocks of dx; x is given as a list of blocks (rotation matrices for
    rotation blocks, vectors otherwise), flattened in order."""

    J0: np.ndarray                    # (m, d)
    r0: np.ndarray                    # (m,)
    x_lin: list                       # blocks at the linearisation point
    rot_blocks: tuple                 # indices into x_lin of the rotation blocks

    @classmethod
    def from_information(cls, H: np.ndarray, g: np.ndarray, x_lin: list, rot_blocks: tuple,
                         rel_eps: float = 1e-10) -> "LinearPrior":
        """Sqrt form of the quadratic dx^T H dx + 2 g^T dx (+ const). With the Jacobi scaling
        D = diag(H) (the blocks have very different units: IMU biases vs time offset),
        D^-1/2 H D^-1/2 = V Lambda V^T over the eigenvalues above rel_eps * max, and
        J0 = Lambda^1/2 V^T D^1/2, r0 = Lambda^-1/2 V^T D^-1/2 g (so J0^T J0 = H, J0^T r0 = g)."""
        H = 0.5 * (H + H.T)
        d = np.sqrt(np.maximum(np.diag(H), 1e-300))
        lam, V = np.linalg.eigh(H / d[:, None] / d[None, :])
        keep = lam > rel_eps * max(float(lam.max(initial=0.0)), 1e-300)
        lam, V = lam[keep], V[:, keep]
        sq = np.sqrt(lam)
        J0 = sq[:, None] * V.T * d[None, :]
        r0 = (V.T @ (g / d)) / sq
        return cls(J0, r0, [np.array(b, np.float64) for b in x_lin], tuple(rot_blocks))

    def _layout(self) -> list:
        """Per block (start, end, is_rotation, linearisation value (flattened for vectors)), cached."""
        lay = self.__dict__.get("_lay")
        if lay is None:
            lay, col = [], 0
            for i, b0 in enumerate(self.x_lin):
                rot = i in self.rot_blocks
                n = 3 if rot else b0.size
                lay.append((col, col + n, rot, b0 if rot else b0.reshape(-1)))
                col += n
            self.__dict__["_lay"] = lay
        return lay

    def tangent(self, x: list) -> tuple[np.ndarray, list]:
        """dx = x (-) x_lin (flattened) and the per-block right Jacobians (None for vector blocks)."""
        lay = self._layout()
        dx, jac = np.empty(lay[-1][1] if lay else 0), []
        for (a, b, rot, b0), blk in zip(lay, x):
            if rot:
                d = log_so3_single(b0.T @ blk)
                dx[a:b] = d
                jac.append(jr_inv_single(d))
            else:
                dx[a:b] = np.ravel(blk) - b0
                jac.append(None)
        return dx, jac

    def evaluate(self, x: list, jacobians: bool = True):
        """(r (m,), J (m, d) or None) at the blocks x."""
        dx, jac = self.tangent(x)
        r = self.r0 + self.J0 @ dx
        if not jacobians:
            return r, None
        J = self.J0.copy()
        for (a, _, rot, _), Jb in zip(self._layout(), jac):
            if rot:
                J[:, a:a + 3] = self.J0[:, a:a + 3] @ Jb
        return r, J


def boxplus_rotations(R: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """R Exp(dr), vectorised over (K, 3, 3) / (K, 3)."""
    return R @ exp_so3(dr)
