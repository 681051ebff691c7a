"""Sensor-agnostic error-state iterated Kalman filter update (R2LIVE Section IV-E..I, App. B).

Measurement models plug in through `MeasurementModel`: at the current iterate x_check each returns
its normal-equation contribution (sign convention of common.md)

    A = sum H^T R^-1 H  (m x m),   b = sum H^T R^-1 e  (m,),   on error-state entries `cols`,

for residuals e(x_check (+) dx) ~= e + H dx. This module knows no sensor.

One update, with x_hat / P_hat the propagated prior (eq. 8) and x_check the iterate (eq. 9):

 1. d = x_check (-) x_hat; script-H (App. B) = blockdiag(J_r^-1(d_rGI), I, J_r^-1(d_rIC), I, I_9),
    so the prior on dx is N(-H^-1 d, P) with P = H^-1 P_hat H^-T (eqs. 10-11, 21).
 2. MAP step (Section IV-I): dx = -K e - (I - K H) H^-1 d with K from eq. (22),
    K = (H^T R^-1 H + P^-1)^-1 H^T R^-1. In normal-equation form,
        dx = -(P^-1 + A)^-1 (b + P^-1 H^-1 d).
    (P^-1 + A)^-1 is evaluated without inverting P (P may be singular, e.g. a fixed extrinsic),
    by the Woodbury identity on the measured columns S:
        M = (P^-1 + A)^-1 = P - P[:,S] (I + A P[S,S])^-1 A P[S,:],   M P^-1 = I - P[:,S] (I + A P[S,S])^-1 A E^T.
    This equals the information form (H^T P_hat^-1 H + sum H^T R^-1 H)^-1 of the brief exactly.
 3. x_check <- x_check (+) dx; repeat until max |dx| < eps or max_iterations.
 4. Posterior (Section IV-I): x = x_check, P_post = (I - K H) P = M of the last iteration.

NIS at the prior (iteration 1, d = 0): e^T (H P H^T + R)^-1 e = sum e^T R^-1 e - b^T M[S,S] b,
also exact from the normal equations (Woodbury on S^-1).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

from ..errors import EstimatorError
from ..geometry.so3 import jr_inv_single, jr_single
from .state import DIM, LAYOUT, FilterState, NavState

log = logging.getLogger(__name__)

_RG, _PG, _RC = LAYOUT["r_GI"], LAYOUT["p_GI"], LAYOUT["r_IC"]


def _strictly_increasing(cols: np.ndarray) -> bool:
    return cols.size <= 1 or bool(np.all(cols[1:] > cols[:-1]))


@dataclass(frozen=True)
class NormalEquations:
    """One model's contribution at a linearisation point.

    A: (m, m) information block sum H^T R^-1 H; b: (m,) sum H^T R^-1 e; cols: (m,) indices of the
    error-state entries (state.LAYOUT order) they refer to; n: number of scalar measurements;
    sq_sum: sum e^T R^-1 e; info: model-specific extras (inlier counts, ...).
    """

    A: np.ndarray
    b: np.ndarray
    cols: np.ndarray
    n: int
    sq_sum: float
    name: str = ""
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        cols = np.asarray(self.cols if not isinstance(self.cols, slice) else
                          range(*self.cols.indices(DIM)), dtype=np.intp).reshape(-1)
        A = np.asarray(self.A, np.float64)
        b = np.asarray(self.b, np.float64).reshape(-1)
        m = cols.size
        if A.shape != (m, m) or b.shape != (m,):
            raise EstimatorError(f"normal equations of {self.name!r}: A {A.shape} and b {b.shape} do not "
                                 f"match {m} columns")
        object.__setattr__(self, "cols", cols)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "b", b)


@runtime_checkable
class MeasurementModel(Protocol):
    """A measurement that linearises itself at the current iterate (None = nothing usable)."""

    name: str

    def normal_equations(self, state: NavState) -> NormalEquations | None: ...


@dataclass
class UpdateResult:
    """What one iterated update did (the state and P are committed to the FilterState)."""

    iterations: int
    converged: bool
    dx_max: float                       # max |dx| of the last iteration
    updated: bool                       # False when no model produced measurements
    nis: float = float("nan")           # at the prior linearisation
    nis_dof: int = 0
    last: dict = field(default_factory=dict)   # model name -> NormalEquations of the last iteration
    first: dict = field(default_factory=dict)  # model name -> NormalEquations of the first iteration
    correction: np.ndarray | None = None       # x_post (-) x_prior (21,)


def prior_jacobian(x_check: NavState, x_hat: NavState) -> np.ndarray:
    """Appendix B: d((x_check (+) dx) (-) x_hat)/d dx at dx = 0 (21x21)."""
    d = x_check.boxminus(x_hat)
    Hs = np.eye(DIM)
    Hs[_RG, _RG] = jr_inv_single(d[_RG])
    Hs[_RC, _RC] = jr_inv_single(d[_RC])
    return Hs


def _prior_in_iterate(P_hat: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, h) = (H^-1 P_hat H^-T, H^-1 d) of step 1 with H^-1 = blockdiag(J_r(d_rGI), I, J_r(d_rIC),
    I, I_9): only the two rotation row/column blocks change, so they are transformed alone
    (equal to the dense products to float rounding; exactly P_hat, 0 at d = 0, the first iteration)."""
    if not d.any():
        return P_hat, d.copy()
    J1, J2 = jr_single(d[_RG]), jr_single(d[_RC])
    P = P_hat.copy()
    P[_RG, :] = J1 @ P[_RG, :]
    P[_RC, :] = J2 @ P[_RC, :]
    P[:, _RG] = P[:, _RG] @ J1.T
    P[:, _RC] = P[:, _RC] @ J2.T
    h = d.copy()
    h[_RG] = J1 @ d[_RG]
    h[_RC] = J2 @ d[_RC]
    return P, h


def _assemble(nes: Sequence[NormalEquations]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """Sum the models' blocks over the union S of their columns: (S, A_S, b_S, n, sq_sum)."""
    if len(nes) == 1 and _strictly_increasing(nes[0].cols):   # one model: its blocks as they are
        ne = nes[0]
        return ne.cols, ne.A.copy(), ne.b.copy(), ne.n, float(ne.sq_sum)
    S = np.unique(np.concatenate([ne.cols for ne in nes]))
    pos = np.full(DIM, -1)
    pos[S] = np.arange(S.size)
    A = np.zeros((S.size, S.size))
    b = np.zeros(S.size)
    for ne in nes:
        j = pos[ne.cols]
        A[np.ix_(j, j)] += ne.A
        b[j] += ne.b
    return S, A, b, sum(ne.n for ne in nes), float(sum(ne.sq_sum for ne in nes))


def map_step(P: np.ndarray, h: np.ndarray, S: np.ndarray, A: np.ndarray, b: np.ndarray):
    """Step 2 of the module doc: (dx, M) with M = (P^-1 + E A E^T)^-1 (Woodbury, no P^-1)."""
    PS = P[:, S]                                           # P E
    X = np.linalg.solve(np.eye(S.size) + A @ PS[S, :], A)  # (I + A P_SS)^-1 A
    M = P - PS @ X @ PS.T                                  # eq. (22) covariance form of (P^-1 + A)^-1
    M = 0.5 * (M + M.T)
    dx = -M[:, S] @ b - h + PS @ (X @ h[S])                # -K e - (I - K H) H^-1 d
    return dx, M


@dataclass(frozen=True)
class Observability:
    """Eigen-analysis of the position block of a measurement's information (see
    `restrict_to_observed`): eigenvalues ascending (1/m^2), their ratio to the largest, and the
    unit eigenvectors (columns, in the position subspace) that were dropped as unobserved."""

    eigvals: np.ndarray        # (3,)
    ratio: np.ndarray          # (3,)
    dropped: np.ndarray        # (3, k) position directions dropped (k = 0: none)

    @property
    def n_dropped(self) -> int:
        return int(self.dropped.shape[1])

    @property
    def min_ratio(self) -> float:
        return float(self.ratio[0])


def _position_slots(ne: NormalEquations) -> np.ndarray:
    """Positions within ne.cols of the dp_GI entries (empty when the model does not see them)."""
    pos = np.flatnonzero((ne.cols >= _PG.start) & (ne.cols < _PG.stop))   # = np.isin (cols unique)
    return pos if pos.size == 3 else np.zeros(0, np.intp)


def observability(ne: NormalEquations, min_ratio: float) -> Observability:
    """Eigenvalues of the position information A_pp and the directions below min_ratio * the
    largest (relative degeneracy: scale-free, unlike an absolute eigenvalue threshold)."""
    pos = _position_slots(ne)
    if pos.size == 0:
        return Observability(np.zeros(3), np.ones(3), np.zeros((3, 0)))
    App = ne.A[np.ix_(pos, pos)]
    lam, V = np.linalg.eigh(0.5 * (App + App.T))
    ratio = np.clip(lam, 0.0, None) / max(float(lam[-1]), 1e-300)
    return Observability(lam, ratio, V[:, ratio < min_ratio])


def restrict_to_observed(ne: NormalEquations, min_ratio: float) -> tuple[NormalEquations, Observability]:
    """Keep a measurement's information only in the position directions it observes well.

    Our formulation (not in R2LIVE). With A_pp = U diag(lambda) U^T the position block of
    A = sum H^T R^-1 H, a direction u_i with lambda_i < min_ratio * lambda_max (a corridor's axis)
    is unobserved: what information there is along it comes from plane-fit noise and association
    slip, not geometry, and frame after frame it pulls the state (through the cross-covariances,
    velocity and the accelerometer bias) the same wrong way. Every Jacobian row is projected,
    H' = H Pi with Pi = I - sum_i E_p u_i u_i^T E_p^T (E_p: the dp_GI columns), so

        A' = Pi^T A Pi,     b' = Pi^T b                                  (restricted eq. 22)

    and the update leaves the dropped directions to the prior, whose covariance keeps growing
    there honestly; rotation and the other position directions are updated as before. Returns the
    restricted normal equations (the same object when nothing is dropped) and the analysis.
    """
    obs = observability(ne, min_ratio)
    if obs.n_dropped == 0:
        return ne, obs
    pos = _position_slots(ne)
    U = np.zeros((ne.cols.size, obs.n_dropped))
    U[pos, :] = obs.dropped
    Pi = np.eye(ne.cols.size) - U @ U.T
    A = Pi.T @ ne.A @ Pi
    info = dict(ne.info, n_dropped=obs.n_dropped)
    return NormalEquations(0.5 * (A + A.T), Pi.T @ ne.b, ne.cols, ne.n, ne.sq_sum, ne.name, info), obs


class ObservedSubspaceModel:
    """Wraps a MeasurementModel and restricts each of its normal equations to the position
    directions it observes (`restrict_to_observed`); `last_obs` / `last_full` keep the analysis
    and the unrestricted equations of the last call. restrict=False only analyses."""

    def __init__(self, inner: MeasurementModel, min_ratio: float, restrict: bool = True):
        self.inner = inner
        self.name = inner.name
        self.min_ratio = float(min_ratio)
        self.restrict = bool(restrict)
        self.last_obs: Observability | None = None
        self.last_full: NormalEquations | None = None

    def normal_equations(self, state: NavState) -> NormalEquations | None:
        ne = self.inner.normal_equations(state)
        if ne is None or ne.n == 0:
            return ne
        self.last_full = ne
        out, self.last_obs = restrict_to_observed(ne, self.min_ratio)
        return out if self.restrict else ne


def iterated_update(fs: FilterState, models: Sequence[MeasurementModel], max_iterations: int = 4,
                    eps: float = 1e-3) -> UpdateResult:
    """Run the iterated update of Section IV-I on `fs` (mean and P are replaced on success)."""
    x_hat, P_hat = fs.nav, np.array(fs.P)
    x = x_hat
    res = UpdateResult(0, False, float("inf"), False)
    M = None
    for it in range(max_iterations):
        # 1. prior in the tangent space of the iterate (eqs. 10-11)
        d = x.boxminus(x_hat)
        P, h = _prior_in_iterate(P_hat, d)        # eqs. (10)-(11): H^-1 P_hat H^-T, H^-1 d
        # 2. measurements at the iterate
        nes = [ne for ne in (m.normal_equations(x) for m in models) if ne is not None and ne.n > 0]
        if not nes:
            break
        S, A, b, n, sq = _assemble(nes)
        dx, M = map_step(P, h, S, A, b)
        if it == 0:
            res.first = {ne.name: ne for ne in nes}
            res.nis = float(sq - b @ M[np.ix_(S, S)] @ b)
            res.nis_dof = int(n)
        res.last = {ne.name: ne for ne in nes}
        if not np.all(np.isfinite(dx)):
            raise EstimatorError(f"ESIKF step is not finite at iteration {it + 1} (models: "
                                 f"{', '.join(ne.name for ne in nes)}); the covariance or the measurements are corrupt")
        # 3. state update
        x = x.boxplus(dx)
        res.iterations = it + 1
        res.dx_max = float(np.abs(dx).max())
        if res.dx_max < eps:
            res.converged = True
            break
    if M is None:
        return res
    # 4. posterior (Section IV-I)
    res.updated = True
    res.correction = x.boxminus(x_hat)
    fs.update(x, M)
    return res


__all__ = ["NormalEquations", "MeasurementModel", "UpdateResult", "prior_jacobian", "map_step",
           "iterated_update", "Observability", "observability", "restrict_to_observed",
           "ObservedSubspaceModel"]
