"""Tensor-product Bezier surfaces: evaluation, tangents, normals, naive inversion (SPEC 1.1-1.2).

Surface of an m x n control net ``P`` (float64, shape (m, n, 3))::

    p(u, v) = sum_i sum_j B_{i,m-1}(u) B_{j,n-1}(v) P_ij
    p_u = sum_i sum_j B'_{i,m-1}(u) B_{j,n-1}(v) P_ij     (d/du, units per unit u)
    p_v = sum_i sum_j B_{i,m-1}(u) B'_{j,n-1}(v) P_ij
    normal = (p_u x p_v) / |p_u x p_v|

The *naive* method (the article's baseline) treats the measured lattice ``D``
as points ON the surface at the uniform parameters ``u_k = k/(m-1)``,
``v_l = l/(n-1)`` and recovers the control net every frame by solving
``A_m P A_n^T = D`` (``A`` = Bernstein collocation matrix), then evaluates the
surface. :mod:`tissue.geometry.operators` folds that solve into a precomputed
operator instead (the re-parameterization).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from tissue.errors import ParameterError
from tissue.geometry.bernstein import (
    bernstein_derivative_matrix,
    bernstein_matrix,
    collocation_matrix,
    uniform_nodes,
)

__all__ = [
    "evaluate",
    "partials",
    "normals",
    "control_net_from_data",
    "naive_surface",
    "grid_bernstein_matrices",
]


def _net(P) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3 or P.shape[0] < 1 or P.shape[1] < 1:
        raise ParameterError(f"control net: got shape {P.shape}, expected (m, n, 3)")
    return P


def evaluate(P, u, v) -> np.ndarray:
    """Surface points ``p(u_a, v_b)`` of the control net P.

    P : (m, n, 3) float64 control points; u : (Ru,) float64; v : (Rv,) float64.
    Returns (Ru, Rv, 3) float64.
    """
    P = _net(P)
    bu = bernstein_matrix(P.shape[0] - 1, u)
    bv = bernstein_matrix(P.shape[1] - 1, v)
    return np.einsum("ai,bj,ijc->abc", bu, bv, P, optimize=True)


def partials(P, u, v) -> tuple[np.ndarray, np.ndarray]:
    """First derivatives ``(p_u, p_v)`` at the grid u x v.

    P : (m, n, 3) float64; u : (Ru,), v : (Rv,) float64.
    Returns two (Ru, Rv, 3) float64 arrays (data units per unit parameter).
    """
    P = _net(P)
    bu = bernstein_matrix(P.shape[0] - 1, u)
    bv = bernstein_matrix(P.shape[1] - 1, v)
    dbu = bernstein_derivative_matrix(P.shape[0] - 1, u)
    dbv = bernstein_derivative_matrix(P.shape[1] - 1, v)
    su = np.einsum("ai,bj,ijc->abc", dbu, bv, P, optimize=True)
    sv = np.einsum("ai,bj,ijc->abc", bu, dbv, P, optimize=True)
    return su, sv


def normals(P, u, v) -> np.ndarray:
    """Unit normals ``(p_u x p_v) / |p_u x p_v|``: (Ru, Rv, 3) float64.

    Where the tangents are parallel (a degenerate net) the normal is 0.
    """
    su, sv = partials(P, u, v)
    n = np.cross(su, sv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    out = np.zeros_like(n)
    np.divide(n, norm, out=out, where=norm > 0)
    return out


def control_net_from_data(D) -> np.ndarray:
    """Control net whose surface passes through ``D`` at the uniform parameters.

    Solves ``A_m P A_n^T = D`` for each coordinate with two ``np.linalg.solve``
    calls (first ``A_m X = D``, then ``A_n P^T = X^T``).

    D : (m, n, 3) float64, m, n >= 2 -> P : (m, n, 3) float64.
    """
    D = _net(D)
    m, n, _ = D.shape
    if m < 2 or n < 2:
        raise ParameterError(f"data lattice: got {m} x {n}, expected at least 2 x 2")
    am = collocation_matrix(m)
    an = collocation_matrix(n)
    x = np.linalg.solve(am, D.reshape(m, n * 3)).reshape(m, n, 3)
    # A_n applied along axis 1: solve A_n Y = X^T with X^T (n, m*3).
    y = np.linalg.solve(an, x.transpose(1, 0, 2).reshape(n, m * 3))
    return y.reshape(n, m, 3).transpose(1, 0, 2)


@lru_cache(maxsize=32)
def grid_bernstein_matrices(m: int, n: int, ru: int, rv: int) -> tuple[np.ndarray, np.ndarray]:
    """Precomputed Bernstein evaluation matrices of the uniform ru x rv grid.

    Returns ``(Bu, Bv)``: (ru, m) and (rv, n) float64, read-only, with
    ``Bu[a, i] = B_{i,m-1}(a/(ru-1))``. Shared by :func:`naive_surface` and the
    E6 benchmark so that both methods use the same precomputed matrices.
    """
    bu = bernstein_matrix(m - 1, uniform_nodes(ru))
    bv = bernstein_matrix(n - 1, uniform_nodes(rv))
    bu.setflags(write=False)
    bv.setflags(write=False)
    return bu, bv


def naive_surface(D, ru: int, rv: int) -> np.ndarray:
    """The naive method: solve for the control net, then evaluate (per call).

    ``P = A_m^-1 D A_n^-T`` (:func:`control_net_from_data`), then
    ``S = Bu P Bv^T`` on the uniform ru x rv grid (cached Bernstein matrices).

    D : (m, n, 3) float64 data lattice; ru, rv >= 2.
    Returns (ru*rv, 3) float64, row-major (u index slow), the same layout as
    ``SurfaceOperator.apply``.
    """
    P = control_net_from_data(D)
    m, n, _ = P.shape
    for name, r in (("ru", ru), ("rv", rv)):
        if isinstance(r, bool) or not isinstance(r, int | np.integer) or r < 2:
            raise ParameterError(f"resolution {name}: got {r!r}, expected an integer >= 2")
    bu, bv = grid_bernstein_matrices(m, n, int(ru), int(rv))
    return np.einsum("ai,bj,ijc->abc", bu, bv, P, optimize=True).reshape(ru * rv, 3)
