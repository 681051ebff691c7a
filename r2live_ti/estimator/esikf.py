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
from ..geometry.so3 import jr, jr_inv
from .state import DIM, LAYOUT, FilterState, NavState

log = logging.getLogger(__name__)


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
    Hs[LAYOUT["r_GI"], LAYOUT["r_GI"]] = jr_inv(d[LAYOUT["r_GI"]])
    Hs[LAYOUT["r_IC"], LAYOUT["r_IC"]] = jr_inv(d[LAYOUT["r_IC"]])
    return Hs


def _prior_jacobian_inverse(d: np.ndarray) -> np.ndarray:
    Hi = np.eye(DIM)
    Hi[LAYOUT["r_GI"], LAYOUT["r_GI"]] = jr(d[LAYOUT["r_GI"]])
    Hi[LAYOUT["r_IC"], LAYOUT["r_IC"]] = jr(d[LAYOUT["r_IC"]])
    return Hi


def _assemble(nes: Sequence[NormalEquations]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """Sum the models' blocks over the union S of their columns: (S, A_S, b_S, n, sq_sum)."""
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
        Hi = _prior_jacobian_inverse(d)
        P = Hi @ P_hat @ Hi.T
        h = Hi @ d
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
           "iterated_update"]
