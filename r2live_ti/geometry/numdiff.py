"""Central-difference Jacobians, for checking analytic Jacobians in tests (NumPy, float64).

    numerical_jacobian(f, x)                      f: R^n -> R^m (any output shape, flattened)
    numerical_jacobian_manifold(f, x, plus, ...)  f on manifolds: x [+] d and output [-]

For a manifold output the column i is ((f(x [+] eps e_i) [-] f(x)) - (f(x [+] -eps e_i) [-] f(x))) / 2 eps,
i.e. the Jacobian of the output error at f(x) with respect to the input error at x, accurate to
O(eps^2). With right perturbations on SO(3) that matches analytic Jacobians written for
R [+] dr = R Exp(dr).
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["numerical_jacobian", "numerical_jacobian_manifold"]


def numerical_jacobian(f: Callable[[np.ndarray], Any], x, eps: float = 1e-6) -> np.ndarray:
    """(m, n) central-difference Jacobian of a vector function at x (n,). Output is flattened."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps
        fp = np.asarray(f(x + dx), dtype=np.float64).reshape(-1)
        fm = np.asarray(f(x - dx), dtype=np.float64).reshape(-1)
        cols.append((fp - fm) / (2.0 * eps))
    return np.stack(cols, axis=1)


def numerical_jacobian_manifold(f: Callable[[Any], Any], x: Any,
                                plus: Callable[[Any, np.ndarray], Any],
                                minus: Callable[[Any, Any], np.ndarray] | None = None,
                                dim: int | None = None, eps: float = 1e-6) -> np.ndarray:
    """(m, dim) Jacobian of `f` at `x` on manifolds.

    plus(x, d): input boxplus with d of shape (dim,); minus(y1, y2): output boxminus giving a
    vector (default: y1 - y2 flattened, for vector outputs). `dim` is the input tangent
    dimension (default: size of x when x is a plain array).
    """
    if dim is None:
        dim = int(np.asarray(x).size)
    if minus is None:
        def minus(a, b):
            return (np.asarray(a, np.float64) - np.asarray(b, np.float64)).reshape(-1)
    y0 = f(x)
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = eps
        ep = np.asarray(minus(f(plus(x, d)), y0), np.float64).reshape(-1)
        em = np.asarray(minus(f(plus(x, -d)), y0), np.float64).reshape(-1)
        cols.append((ep - em) / (2.0 * eps))
    return np.stack(cols, axis=1)
