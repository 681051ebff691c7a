"""Navigation state, error-state layout and the filter covariance (R2LIVE Section IV-A, IV-D).

The state lives on the compound manifold SO(3) x R^3 x SO(3) x R^3 x R^3 x R^3 x R^3 (eq. 4):

    x = [R_GI, p_GI, R_IC, p_IC, v_G, b_g, b_a]

and its 21-dim error state, exactly in the paper's order, is

    dx = [dr_GI (0:3), dp_GI (3:6), dr_IC (6:9), dp_IC (9:12), dv_G (12:15), db_g (15:18), db_a (18:21)]

with the right perturbation of Section IV-A: R (+) dr = R Exp(dr), R1 (-) R2 = Log(R2^T R1).
Units: rad, m, m/s, rad/s, m/s^2; the covariance P is in the same units squared.

`FilterState` is the ONLY writer of P: other modules read named blocks (`block`, `marginal`) and
change P only through `propagate_cov` (eq. 7) and `update` (Section IV-I). Nobody indexes P by
hand with magic numbers.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Iterable, Sequence

import numpy as np

from ..errors import EstimatorError
from ..geometry.so3 import exp_so3_single, log_so3_single, normalize_rotation_near

log = logging.getLogger(__name__)

DIM = 21
# name -> slice of the error state (paper order, eq. 4)
LAYOUT: dict[str, slice] = {
    "r_GI": slice(0, 3),
    "p_GI": slice(3, 6),
    "r_IC": slice(6, 9),
    "p_IC": slice(9, 12),
    "v_G": slice(12, 15),
    "b_g": slice(15, 18),
    "b_a": slice(18, 21),
}
SO3_BLOCKS = ("r_GI", "r_IC")
_RG, _PG, _RC, _PC, _VG, _BG, _BA = LAYOUT.values()  # the slices above, for the hot paths
POSE_NAMES = ("r_GI", "p_GI")  # the 6x6 pose covariance used for NEES: [dr_GI, dp_GI]


def indices(names: str | Iterable[str]) -> np.ndarray:
    """Integer indices into the 21-dim error state of the named blocks, in the order given."""
    if isinstance(names, str):
        names = (names,)
    out = []
    for n in names:
        if n not in LAYOUT:
            raise KeyError(f"unknown error-state block {n!r}; known: {', '.join(LAYOUT)}")
        s = LAYOUT[n]
        out.extend(range(s.start, s.stop))
    return np.asarray(out, dtype=np.intp)


def _vec(v, name: str) -> np.ndarray:
    a = np.array(v, dtype=np.float64).reshape(3)
    a.setflags(write=False)
    return a


def _rot(R, name: str) -> np.ndarray:
    a = np.array(R, dtype=np.float64).reshape(3, 3)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class NavState:
    """One point on the state manifold at time `t_s` (float64 seconds from the dataset start).

    x_G = R_GI x_I + p_GI (IMU in world); x_I = R_IC x_C + p_IC (camera in IMU); v_G is the IMU
    velocity in G (m/s); b_g (rad/s) and b_a (m/s^2) are the gyro and accelerometer biases.
    """

    R_GI: np.ndarray
    p_GI: np.ndarray
    R_IC: np.ndarray
    p_IC: np.ndarray
    v_G: np.ndarray
    b_g: np.ndarray
    b_a: np.ndarray
    t_s: float = 0.0

    def __post_init__(self):
        for n in ("R_GI", "R_IC"):
            object.__setattr__(self, n, _rot(getattr(self, n), n))
        for n in ("p_GI", "p_IC", "v_G", "b_g", "b_a"):
            object.__setattr__(self, n, _vec(getattr(self, n), n))
        object.__setattr__(self, "t_s", float(self.t_s))

    @classmethod
    def _fresh(cls, R_GI, p_GI, R_IC, p_IC, v_G, b_g, b_a, t_s) -> "NavState":
        """Internal fast constructor for arrays the caller just computed (float64, right shapes,
        not shared): marks them read-only instead of copying. Hot path of IMU propagation."""
        self = object.__new__(cls)
        for n, a in (("R_GI", R_GI), ("p_GI", p_GI), ("R_IC", R_IC), ("p_IC", p_IC), ("v_G", v_G),
                     ("b_g", b_g), ("b_a", b_a)):
            if a.flags.writeable:
                a.setflags(write=False)
            object.__setattr__(self, n, a)
        object.__setattr__(self, "t_s", float(t_s))
        return self

    @classmethod
    def identity(cls, t_s: float = 0.0) -> "NavState":
        z = np.zeros(3)
        return cls(np.eye(3), z, np.eye(3), z, z, z, z, t_s)

    def boxplus(self, dx: np.ndarray) -> "NavState":
        """x (+) dx (Section IV-A): rotations R Exp(dr), vectors a + da. dx is (21,)."""
        dx = np.asarray(dx, dtype=np.float64).reshape(DIM)
        # single-rotation fast paths (= exp_so3 / normalize_rotation to float rounding); every
        # array below is freshly computed, so the constructor need not copy it
        return NavState._fresh(
            normalize_rotation_near(self.R_GI @ exp_so3_single(dx[_RG])),
            self.p_GI + dx[_PG],
            normalize_rotation_near(self.R_IC @ exp_so3_single(dx[_RC])),
            self.p_IC + dx[_PC],
            self.v_G + dx[_VG],
            self.b_g + dx[_BG],
            self.b_a + dx[_BA],
            self.t_s)

    def boxminus(self, other: "NavState") -> np.ndarray:
        """self (-) other (Section IV-A): [Log(R_o^T R_s), a_s - a_o, ...], a (21,) vector."""
        out = np.empty(DIM)
        out[_RG] = log_so3_single(other.R_GI.T @ self.R_GI)
        out[_PG] = self.p_GI - other.p_GI
        out[_RC] = log_so3_single(other.R_IC.T @ self.R_IC)
        out[_PC] = self.p_IC - other.p_IC
        out[_VG] = self.v_G - other.v_G
        out[_BG] = self.b_g - other.b_g
        out[_BA] = self.b_a - other.b_a
        return out

    def at_time(self, t_s: float) -> "NavState":
        """The same state re-stamped at t_s (no copies; arrays are read-only)."""
        return NavState._fresh(self.R_GI, self.p_GI, self.R_IC, self.p_IC, self.v_G, self.b_g, self.b_a, t_s)

    def with_(self, **changes) -> "NavState":
        """A copy with some fields replaced (e.g. `with_(t_s=1.0)`)."""
        return replace(self, **changes)

    def is_finite(self) -> bool:
        return all(bool(np.all(np.isfinite(getattr(self, n))))
                   for n in ("R_GI", "p_GI", "R_IC", "p_IC", "v_G", "b_g", "b_a")) and np.isfinite(self.t_s)


@dataclass
class CovarianceHealth:
    """Result of `FilterState.check()`: finite and PSD flags and the extreme eigenvalues of P."""

    finite: bool
    psd: bool
    min_eig: float
    max_eig: float

    @property
    def ok(self) -> bool:
        return self.finite and self.psd


@dataclass
class FilterState:
    """The filter's mean (`nav`) and error-state covariance `P` (21x21, f64).

    `P` is exposed read-only; write it only through `propagate_cov`, `update`, `set_block`.
    """

    nav: NavState
    _P: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((DIM, DIM)))
    psd_tol: float = 1e-9

    def __post_init__(self):
        P = np.array(self._P, dtype=np.float64)
        if P.shape != (DIM, DIM):
            raise EstimatorError(f"covariance must be {DIM}x{DIM}, got {P.shape}")
        self._P = 0.5 * (P + P.T)

    # ---- read access ---------------------------------------------------------------------
    @property
    def P(self) -> np.ndarray:
        """A read-only view of the 21x21 covariance."""
        v = self._P.view()
        v.setflags(write=False)
        return v

    def block(self, row: str, col: str | None = None) -> np.ndarray:
        """Copy of the (row, col) block of P by name, e.g. block("p_GI") or block("r_GI", "v_G")."""
        return self._P[LAYOUT[row], LAYOUT[col or row]].copy()

    def marginal(self, names: Sequence[str]) -> np.ndarray:
        """Marginal covariance of the named blocks, in that order (e.g. ("r_GI", "p_GI") -> 6x6)."""
        idx = indices(names)
        return self._P[np.ix_(idx, idx)].copy()

    def std(self, name: str) -> np.ndarray:
        """Standard deviations of a named block (sqrt of the diagonal)."""
        return np.sqrt(np.maximum(np.diag(self.block(name)), 0.0))

    # ---- write access (the only writers of P) -----------------------------------------------
    def propagate_cov(self, F: np.ndarray, Q: np.ndarray) -> None:
        """eq. (7): P <- F P F^T + Q, with Q = F_w Q_w F_w^T already in error-state coordinates."""
        P = F @ self._P @ F.T
        P += Q
        S = P.T + P          # = 0.5 (P + P^T) bit for bit, with two temporaries fewer
        S *= 0.5
        self._P = S

    def propagate_cov_composed(self, Phi: np.ndarray, W: np.ndarray, q: np.ndarray) -> None:
        """eq. (7) for several steps composed into one: P <- Phi P Phi^T + W diag(q) W^T, with Phi
        the product of the steps' F_dx (21x21), W (21, n) the noise columns carried to the end and
        q (n,) their variances (imu.ImuPropagator.propagate_steps)."""
        P = Phi @ self._P @ Phi.T
        P += (W * q) @ W.T
        S = P.T + P
        S *= 0.5
        self._P = S

    def set_nav(self, nav: NavState) -> None:
        """Replace the mean without touching P (IMU mean propagation, eq. 5)."""
        self.nav = nav

    def update(self, nav: NavState, P_post: np.ndarray) -> None:
        """Section IV-I: take the converged estimate and its posterior covariance."""
        P = np.asarray(P_post, dtype=np.float64)
        if P.shape != (DIM, DIM):
            raise EstimatorError(f"posterior covariance must be {DIM}x{DIM}, got {P.shape}")
        self.nav = nav
        self._P = 0.5 * (P + P.T)

    def set_block(self, name: str, cov: np.ndarray, decorrelate: bool = True) -> None:
        """Overwrite a diagonal block (e.g. to fix the extrinsic: cov = 0); by default also zero
        its cross-covariances so P stays PSD."""
        s = LAYOUT[name]
        if decorrelate:
            self._P[s, :] = 0.0
            self._P[:, s] = 0.0
        self._P[s, s] = np.asarray(cov, dtype=np.float64).reshape(3, 3)
        self._P = 0.5 * (self._P + self._P.T)

    def repair_psd(self, floor: float = 0.0) -> None:
        """Project P onto the PSD cone (clip eigenvalues below `floor`); used after a failed check."""
        w, V = np.linalg.eigh(0.5 * (self._P + self._P.T))
        P = (V * np.maximum(w, floor)) @ V.T
        self._P = 0.5 * (P + P.T)

    # ---- checks --------------------------------------------------------------------------------
    def check(self) -> CovarianceHealth:
        """Finite and positive-semidefinite checks of P (PSD within psd_tol * max(1, |P|))."""
        finite = bool(np.all(np.isfinite(self._P)))
        if not finite:
            return CovarianceHealth(False, False, float("nan"), float("nan"))
        eig = np.linalg.eigvalsh(self._P)
        scale = max(1.0, float(np.abs(eig).max()))
        return CovarianceHealth(True, bool(eig[0] >= -self.psd_tol * scale), float(eig[0]), float(eig[-1]))


def initial_covariance(pos_std_m: float, rot_std_rad: float, vel_std_m_s: float, gyro_bias_std: float,
                       accel_bias_std: float, ext_rot_std_rad: float, ext_pos_std_m: float) -> np.ndarray:
    """Diagonal initial covariance in the layout of eq. (4) from standard deviations (SI units)."""
    d = np.empty(DIM)
    for name, s in (("r_GI", rot_std_rad), ("p_GI", pos_std_m), ("r_IC", ext_rot_std_rad),
                    ("p_IC", ext_pos_std_m), ("v_G", vel_std_m_s), ("b_g", gyro_bias_std),
                    ("b_a", accel_bias_std)):
        d[LAYOUT[name]] = float(s) ** 2
    return np.diag(d)


__all__ = ["DIM", "LAYOUT", "SO3_BLOCKS", "POSE_NAMES", "indices", "NavState", "FilterState",
           "CovarianceHealth", "initial_covariance"]
