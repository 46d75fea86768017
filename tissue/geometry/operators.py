"""Re-parameterization operators: surface samples as one product ``S = W D`` (SPEC 1.2).

For data ``D`` (an m x n lattice of measured points at uniform parameters
``u_k = k/(m-1)``, ``v_l = l/(n-1)``) and an ``ru x rv`` evaluation grid
``u_a = a/(ru-1)``, ``v_b = b/(rv-1)``, every interpolating surface built here
is a tensor product of two 1-D interpolation operators::

    S(u_a, v_b) = sum_k sum_l L_u[a, k] L_v[b, l] D_kl
    W = kron(L_u, L_v)                         (ru*rv, m*n)
    S = W @ D.reshape(m*n, 3)                  (ru*rv, 3), row-major: u index slow

and the tangents use the derivative operators ``W_u = kron(L_u', L_v)``,
``W_v = kron(L_u, L_v')`` (d/du and d/dv, data units per unit parameter).

Two families of 1-D operators:

``"bezier"`` (single polynomial patch, the article's method)
    ``L = B A^-1`` with ``B[a, i] = B_{i,m-1}(u_a)`` and the Bernstein
    collocation matrix ``A`` (:mod:`tissue.geometry.bernstein`). Substituting
    the control net ``P = A_m^-1 D A_n^-T`` into the Bezier surface gives the
    Lagrange interpolant through the data; for 3 x 3 (nodes 0, 1/2, 1)
    ``L_0 = (1-t)(1-2t)``, ``L_1 = 4t(1-t)``, ``L_2 = t(2t-1)``.

``"piecewise"`` (C1 Catmull-Rom bicubic patches)
    On segment ``[t_k, t_{k+1}]`` (spacing ``h = 1/(c-1)``, local
    ``s = (t - t_k)/h``) the cubic Hermite form
    ``p = h00(s) p_k + h10(s) h m_k + h01(s) p_{k+1} + h11(s) h m_{k+1}``
    with Catmull-Rom tangents ``m_k = (p_{k+1} - p_{k-1}) / (2h)`` inside and
    the second-order one-sided tangents
    ``m_0 = (-3 p_0 + 4 p_1 - p_2) / (2h)``,
    ``m_{c-1} = (3 p_{c-1} - 4 p_{c-2} + p_{c-3}) / (2h)`` at the ends
    (``m = (p_1 - p_0)/h`` when there are only 2 nodes). Every tangent is exact
    for quadratics, so the operator reproduces quadratic data exactly (for a
    3-node axis it equals the Lagrange quadratic) and is C1 across segment
    borders. Each output point depends on at most 4 x 4 data points:
    ``W`` is a ``scipy.sparse`` CSR matrix.

Conditioning (decides ``MAX_SINGLE_PATCH_DEGREE``)
---------------------------------------------------
``MAX_SINGLE_PATCH_DEGREE = 3``: up to degree 3 a single patch has no overshoot on
the Runge and bump test functions, its Lebesgue constant is at most 1.63 and the
collocation matrix's condition number at most 5.05; from degree 4 on it overshoots
by 30-40 % of the data range and its noise amplification grows geometrically,
while the piecewise operator's Lebesgue constant stays 1.25 at every size. The
measurement (table and reasoning) is in docs/conditioning.md, measured with
``tissue_tools.conditioning.measure_conditioning``.

``method="auto"`` uses ``"bezier"`` while both degrees ``m-1`` and ``n-1`` are at
most ``MAX_SINGLE_PATCH_DEGREE`` and ``"piecewise"`` otherwise.

Operators are cached by ``(m, n, ru, rv, method)`` (``functools.lru_cache``);
all their arrays are read-only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from tissue.errors import ParameterError
from tissue.geometry.bernstein import (
    bernstein_derivative_matrix,
    bernstein_matrix,
    collocation_matrix,
    uniform_nodes,
)

__all__ = [
    "MAX_SINGLE_PATCH_DEGREE",
    "MAX_RESOLUTION",
    "METHODS",
    "SurfaceOperator",
    "surface_operator",
    "resolve_method",
    "lagrange_matrix",
    "lagrange_derivative_matrix",
    "catmull_rom_matrix",
    "catmull_rom_derivative_matrix",
    "axis_operator",
    "clear_operator_cache",
]

#: Highest polynomial degree a single interpolating patch is trusted with
#: (see the measurement in the module docstring).
MAX_SINGLE_PATCH_DEGREE = 3

#: Largest evaluation resolution per axis accepted by :func:`surface_operator`.
MAX_RESOLUTION = 1024

#: Byte budget for one dense operator matrix (W, Wu or Wv), float64.
_DENSE_BUDGET_BYTES = 256 * 1024 * 1024

METHODS = ("auto", "bezier", "piecewise")


def _check_count(name: str, value, minimum: int, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ParameterError(f"{name}: got {value!r}, expected an integer >= {minimum}")
    value = int(value)
    if value < minimum or (maximum is not None and value > maximum):
        bound = f"in [{minimum}, {maximum}]" if maximum is not None else f">= {minimum}"
        raise ParameterError(f"{name}: got {value}, expected an integer {bound}")
    return value


# ----------------------------------------------------------------------------- 1-D operators


def lagrange_matrix(count: int, t) -> np.ndarray:
    """Single-patch (Bezier re-parameterized) 1-D operator ``L = B(t) A^-1``.

    ``L[a, k]`` = weight of datum k (at node k/(count-1)) in the interpolant at
    ``t_a``; equals the Lagrange basis ``L_k(t_a)`` on uniform nodes.

    count : int >= 2 ; t : (K,) float64 -> (K, count) float64.
    """
    count = _check_count("node count", count, 2)
    a = collocation_matrix(count)
    b = bernstein_matrix(count - 1, t)
    # L = B A^-1  <=>  A^T L^T = B^T
    return np.linalg.solve(a.T, b.T).T


def lagrange_derivative_matrix(count: int, t) -> np.ndarray:
    """Derivative ``dL/dt = B'(t) A^-1`` of :func:`lagrange_matrix`: (K, count) float64."""
    count = _check_count("node count", count, 2)
    a = collocation_matrix(count)
    db = bernstein_derivative_matrix(count - 1, t)
    return np.linalg.solve(a.T, db.T).T


def _tangent_weights(count: int) -> np.ndarray:
    """Matrix ``T`` (count, count): node tangents ``m = T p`` (per unit parameter)."""
    h = 1.0 / (count - 1)
    tw = np.zeros((count, count), dtype=np.float64)
    if count == 2:
        tw[0, :] = [-1.0 / h, 1.0 / h]
        tw[1, :] = [-1.0 / h, 1.0 / h]
        return tw
    for k in range(1, count - 1):
        tw[k, k - 1] = -0.5 / h
        tw[k, k + 1] = 0.5 / h
    tw[0, :3] = np.array([-3.0, 4.0, -1.0]) * (0.5 / h)
    tw[-1, -3:] = np.array([1.0, -4.0, 3.0]) * (0.5 / h)
    return tw


def _segments(count: int, t: np.ndarray) -> np.ndarray:
    """Segment index of each parameter: floor(t (count-1)) clipped to [0, count-2]."""
    seg = np.floor(t * (count - 1)).astype(np.int64)
    return np.clip(seg, 0, count - 2)


def _catmull_rom_rows(count: int, t, order: int, segments=None) -> np.ndarray:
    """Dense rows of the Catmull-Rom operator (order 0: value, 1: d/dt, 2: d2/dt2).

    ``segments`` (K,) int overrides the segment of each parameter (used to
    evaluate both one-sided limits exactly at a border).
    """
    count = _check_count("node count", count, 2)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ParameterError(f"parameter array: got shape {t.shape}, expected (K,)")
    h = 1.0 / (count - 1)
    seg = _segments(count, t) if segments is None else np.asarray(segments, dtype=np.int64)
    s = (t - seg * h) / h
    if order == 0:
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        scale = 1.0
    elif order == 1:
        h00 = 6 * s**2 - 6 * s
        h10 = 3 * s**2 - 4 * s + 1
        h01 = -6 * s**2 + 6 * s
        h11 = 3 * s**2 - 2 * s
        scale = 1.0 / h
    elif order == 2:
        h00 = 12 * s - 6
        h10 = 6 * s - 4
        h01 = -12 * s + 6
        h11 = 6 * s - 2
        scale = 1.0 / h**2
    else:  # pragma: no cover - internal
        raise ValueError(order)
    tw = _tangent_weights(count)
    rows = np.zeros((t.shape[0], count), dtype=np.float64)
    k = np.arange(t.shape[0])
    rows[k, seg] += h00
    rows[k, seg + 1] += h01
    rows += (h10 * h)[:, None] * tw[seg] + (h11 * h)[:, None] * tw[seg + 1]
    return rows * scale


def catmull_rom_matrix(count: int, t) -> np.ndarray:
    """Piecewise C1 (Catmull-Rom, quadratic-exact ends) 1-D interpolation operator.

    ``L[a, k]`` = weight of datum k in the interpolant at ``t_a``; each row has
    at most 4 non-zeros (data k-1..k+2 for segment k). count >= 2; t (K,)
    float64 -> (K, count) float64 (dense; :func:`axis_operator` gives CSR).
    """
    return _catmull_rom_rows(count, t, 0)


def catmull_rom_derivative_matrix(count: int, t) -> np.ndarray:
    """d/dt of :func:`catmull_rom_matrix`: (K, count) float64 (per unit parameter)."""
    return _catmull_rom_rows(count, t, 1)


def axis_operator(count: int, t, method: str, derivative: bool = False):
    """1-D operator for one axis: dense (K, count) for "bezier", CSR for "piecewise"."""
    if method == "bezier":
        return lagrange_derivative_matrix(count, t) if derivative else lagrange_matrix(count, t)
    if method == "piecewise":
        rows = _catmull_rom_rows(count, t, 1 if derivative else 0)
        rows[np.abs(rows) < 1e-300] = 0.0
        return sp.csr_matrix(rows)
    raise ParameterError(f"method: got {method!r}, expected one of {', '.join(METHODS)}")


# ----------------------------------------------------------------------------- 2-D operator


def resolve_method(m: int, n: int, method: str = "auto") -> str:
    """Concrete method for an m x n lattice: "bezier" or "piecewise".

    "auto" -> "bezier" if max(m, n) - 1 <= MAX_SINGLE_PATCH_DEGREE, else "piecewise".
    """
    if method not in METHODS:
        raise ParameterError(f"method: got {method!r}, expected one of {', '.join(METHODS)}")
    if method != "auto":
        return method
    return "bezier" if max(m, n) - 1 <= MAX_SINGLE_PATCH_DEGREE else "piecewise"


def _readonly(mat):
    if sp.issparse(mat):
        for arr in (mat.data, mat.indices, mat.indptr):
            arr.setflags(write=False)
    else:
        mat.setflags(write=False)
    return mat


def _inner(B, D) -> np.ndarray:
    """The first factor of :func:`_separable`: ``V[i, b] = sum_j B[b, j] D[i, j]`` laid out
    (m, rv*3) for the second product. B (rv, n), D (m, n, 3) float64."""
    m, n = D.shape[:2]
    rv = B.shape[0]
    V = np.asarray(B @ D.transpose(1, 0, 2).reshape(n, m * 3))  # (rv, m*3)
    return V.reshape(rv, m, 3).transpose(1, 0, 2).reshape(m, rv * 3)


def _separable(A, B, D) -> np.ndarray:
    """``kron(A, B) @ D.reshape(m*n, 3)`` without forming the Kronecker product.

    A : (ru, m), B : (rv, n) float64; D : (m, n, 3) -> (ru*rv, 3) float64, row-major
    (u slow): ``S[a*rv + b] = sum_ij A[a, i] B[b, j] D[i, j]``. First the small
    ``V[i, b] = sum_j B[b, j] D[i, j]`` (m, rv, 3), then ONE product
    ``A @ V.reshape(m, rv*3)`` whose (ru, rv*3) result already is the output layout:
    the (ru*rv, m*n) W is never read and nothing of size R^2 is copied.
    """
    D = np.asarray(D, dtype=np.float64)
    return np.asarray(A @ _inner(B, D)).reshape(A.shape[0] * B.shape[0], 3)


@dataclass(frozen=True, eq=False)
class SurfaceOperator:
    """Precomputed linear map from an m x n data lattice to an ru x rv surface grid.

    Attributes
    ----------
    m, n : lattice size (data points per u / v direction)
    ru, rv : evaluation resolution (u index slow in the flattened output)
    method : "bezier" | "piecewise"
    u, v : (ru,), (rv,) float64 evaluation parameters (uniform in [0, 1])
    W : (ru*rv, m*n) float64, ndarray ("bezier") or scipy.sparse CSR ("piecewise")
    Wu, Wv : same shape and type: d/du and d/dv of the surface
        (data units per unit parameter).
    Lu, Lv, dLu, dLv : the 1-D factors, (ru, m) / (rv, n) float64 ndarrays (dense:
        they are small, and a dense product is the faster one):
        ``W = kron(Lu, Lv)``, ``Wu = kron(dLu, Lv)``, ``Wv = kron(Lu, dLv)``.

    All arrays are read-only (the operator is shared through the cache).
    """

    m: int
    n: int
    ru: int
    rv: int
    method: str
    u: np.ndarray
    v: np.ndarray
    W: object
    Wu: object
    Wv: object
    Lu: object
    Lv: object
    dLu: object
    dLv: object

    def _flat(self, D) -> np.ndarray:
        D = np.asarray(D, dtype=np.float64)
        if D.shape[-3:] != (self.m, self.n, 3) or D.ndim != 3:
            raise ParameterError(
                f"lattice: got shape {D.shape}, expected ({self.m}, {self.n}, 3) "
                f"for this {self.m} x {self.n} operator"
            )
        return D.reshape(self.m * self.n, 3)

    def apply(self, D) -> np.ndarray:
        """Surface samples ``S = W @ D.reshape(m*n, 3)``.

        D : (m, n, 3) float64 lattice -> (ru*rv, 3) float64, row-major (u slow).
        Evaluated through the precomputed factors, ``S = Lu D Lv^T`` per coordinate
        (:func:`_separable`: two small matrix products, no solve; the same numbers as
        ``W @ D`` up to rounding). Measured (``tissue bench``, geometry): 3-7x faster
        than the single product ``W @ D`` at R = 256, within ~2 us of it at R = 16.
        """
        self._flat(D)
        return _separable(self.Lu, self.Lv, D)

    def apply_with_partials(self, D) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(S, S_u, S_v)`` of :meth:`apply` and :meth:`partials` at once, each (ru*rv, 3)
        float64: S and S_u share their first factor ``D Lv^T``, so three products of the
        second kind and two of the first instead of three of each."""
        self._flat(D)
        D = np.asarray(D, dtype=np.float64)
        r = self.ru * self.rv
        V, Vd = _inner(self.Lv, D), _inner(self.dLv, D)
        return ((self.Lu @ V).reshape(r, 3), (self.dLu @ V).reshape(r, 3),
                (self.Lu @ Vd).reshape(r, 3))

    def partials(self, D) -> tuple[np.ndarray, np.ndarray]:
        """Tangents ``(S_u, S_v) = (W_u D, W_v D)``, each (ru*rv, 3) float64."""
        self._flat(D)
        return _separable(self.dLu, self.Lv, D), _separable(self.Lu, self.dLv, D)

    def normals(self, D) -> np.ndarray:
        """Unit normals ``normalize(S_u x S_v)``, (ru*rv, 3) float64.

        Where the tangents are parallel (degenerate lattice) the normal is 0.
        """
        from tissue.geometry.mesh import unit_cross

        su, sv = self.partials(D)
        return unit_cross(su, sv)

    @property
    def shape(self) -> tuple[int, int]:
        """(ru*rv, m*n): the shape of W."""
        return (self.ru * self.rv, self.m * self.n)


def surface_operator(m: int, n: int, ru: int, rv: int, method: str = "auto") -> SurfaceOperator:
    """The cached re-parameterization operator for an m x n lattice on an ru x rv grid.

    m, n >= 2 (lattice size), 2 <= ru, rv <= MAX_RESOLUTION (evaluation grid),
    method in {"auto", "bezier", "piecewise"} ("auto": see :func:`resolve_method`).
    Returns a :class:`SurfaceOperator` (shared, read-only); ``op.apply(D)`` is
    ``W @ D.reshape(m*n, 3)`` -> (ru*rv, 3).
    """
    m = _check_count("lattice rows m", m, 2)
    n = _check_count("lattice columns n", n, 2)
    ru = _check_count("resolution ru", ru, 2, MAX_RESOLUTION)
    rv = _check_count("resolution rv", rv, 2, MAX_RESOLUTION)
    concrete = resolve_method(m, n, method)
    if concrete == "bezier":
        nbytes = ru * rv * m * n * 8
        if nbytes > _DENSE_BUDGET_BYTES:
            raise ParameterError(
                f"resolution {ru} x {rv} with a {m} x {n} single patch needs a dense "
                f"{ru * rv} x {m * n} operator ({nbytes / 2**20:.0f} MiB each for W, Wu, Wv): "
                f"expected at most {_DENSE_BUDGET_BYTES / 2**20:.0f} MiB; lower the resolution "
                f"or use method='piecewise'"
            )
    return _surface_operator_cached(m, n, ru, rv, concrete)


def clear_operator_cache() -> None:
    """Drop every cached operator (large resolutions hold tens of MiB each)."""
    _surface_operator_cached.cache_clear()


@lru_cache(maxsize=16)
def _surface_operator_cached(m: int, n: int, ru: int, rv: int, method: str) -> SurfaceOperator:
    u = uniform_nodes(ru)
    v = uniform_nodes(rv)
    lu = axis_operator(m, u, method)
    lv = axis_operator(n, v, method)
    dlu = axis_operator(m, u, method, derivative=True)
    dlv = axis_operator(n, v, method, derivative=True)
    if method == "bezier":
        w, wu, wv = np.kron(lu, lv), np.kron(dlu, lv), np.kron(lu, dlv)
    else:
        w = sp.kron(lu, lv, format="csr")
        wu = sp.kron(dlu, lv, format="csr")
        wv = sp.kron(lu, dlv, format="csr")
        for mat in (w, wu, wv):
            mat.eliminate_zeros()
    lu, lv, dlu, dlv = (f.toarray() if sp.issparse(f) else np.asarray(f) for f in (lu, lv, dlu, dlv))
    for arr in (u, v, w, wu, wv, lu, lv, dlu, dlv):
        _readonly(arr)
    return SurfaceOperator(m, n, ru, rv, method, u, v, w, wu, wv, lu, lv, dlu, dlv)
