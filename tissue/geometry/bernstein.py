"""Bernstein basis, its derivative, and the uniform collocation matrix (SPEC 1.1, 1.2).

Equations
---------
Bernstein polynomial of degree ``d``::

    B_{i,d}(t) = C(d, i) t^i (1 - t)^(d - i),        i = 0..d,  t in [0, 1]

Its derivative::

    B'_{i,d}(t) = d (B_{i-1,d-1}(t) - B_{i,d-1}(t))  (B_{-1,.} = B_{d,d-1} = 0)

Collocation matrix of ``count`` uniform nodes ``t_k = k / (count - 1)``::

    A[k, i] = B_{i,count-1}(t_k),   shape (count, count)

so that data ``D`` at the nodes and control points ``P`` satisfy
``A_m P A_n^T = D`` (per coordinate).

All matrices are float64. Cached matrices are returned read-only (they are
shared between callers); copy them before modifying.
"""

from __future__ import annotations

from functools import lru_cache
from math import comb

import numpy as np

from tissue.errors import ParameterError

__all__ = [
    "bernstein_matrix",
    "bernstein_derivative_matrix",
    "uniform_nodes",
    "collocation_matrix",
    "collocation_condition_number",
]


def _check_degree(degree: int) -> int:
    if isinstance(degree, bool) or not isinstance(degree, int | np.integer):
        raise ParameterError(f"Bernstein degree: got {degree!r}, expected an integer >= 0")
    if degree < 0:
        raise ParameterError(f"Bernstein degree: got {degree}, expected an integer >= 0")
    return int(degree)


def _as_params(t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ParameterError(f"parameter array: got shape {t.shape}, expected (K,)")
    return t


def bernstein_matrix(degree: int, t) -> np.ndarray:
    """Bernstein basis values ``M[k, i] = B_{i,degree}(t_k)``.

    Parameters
    ----------
    degree : int >= 0
    t : (K,) float64 parameters, normally in [0, 1] (not clipped)

    Returns
    -------
    (K, degree + 1) float64. Rows sum to 1 (partition of unity).
    """
    d = _check_degree(degree)
    t = _as_params(t)
    i = np.arange(d + 1)
    coeff = np.array([comb(d, k) for k in range(d + 1)], dtype=np.float64)
    # t**0 == 1 and (1-t)**0 == 1 also at t == 0 / t == 1 (numpy: 0.0**0 == 1.0).
    return coeff * t[:, None] ** i * (1.0 - t[:, None]) ** (d - i)


def bernstein_derivative_matrix(degree: int, t) -> np.ndarray:
    """Derivative of the Bernstein basis ``M[k, i] = dB_{i,degree}/dt (t_k)``.

    ``B'_{i,d} = d (B_{i-1,d-1} - B_{i,d-1})``; for degree 0 the derivative is 0.

    Parameters
    ----------
    degree : int >= 0
    t : (K,) float64

    Returns
    -------
    (K, degree + 1) float64. Rows sum to 0.
    """
    d = _check_degree(degree)
    t = _as_params(t)
    out = np.zeros((t.shape[0], d + 1), dtype=np.float64)
    if d == 0:
        return out
    low = bernstein_matrix(d - 1, t)
    out[:, 1:] += d * low
    out[:, :-1] -= d * low
    return out


def uniform_nodes(count: int) -> np.ndarray:
    """Uniform parameters ``t_k = k / (count - 1)``, k = 0..count-1: (count,) float64.

    ``count`` >= 2. The ends are exactly 0.0 and 1.0.
    """
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 2:
        raise ParameterError(f"node count: got {count!r}, expected an integer >= 2")
    return np.linspace(0.0, 1.0, int(count))


@lru_cache(maxsize=64)
def collocation_matrix(count: int) -> np.ndarray:
    """Bernstein collocation matrix ``A[k, i] = B_{i,count-1}(k / (count - 1))``.

    (count, count) float64, read-only (cached by ``count``).
    """
    a = bernstein_matrix(count - 1, uniform_nodes(count))
    a.setflags(write=False)
    return a


def collocation_condition_number(count: int) -> float:
    """2-norm condition number ``||A|| ||A^-1||`` of :func:`collocation_matrix` (count)."""
    return float(np.linalg.cond(collocation_matrix(count), 2))
