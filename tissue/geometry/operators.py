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

Conditioning measurement (decides ``MAX_SINGLE_PATCH_DEGREE``)
--------------------------------------------------------------
Measured with :func:`measure_conditioning` (1-D, degree d = count - 1,
uniform nodes, 20001 evaluation points; the 2-D tensor product squares the
Lebesgue constant). ``cond`` = 2-norm condition number of the Bernstein
collocation matrix; ``Leb`` = Lebesgue constant max_t sum_k |L_k(t)| (worst-case
amplification of data errors between nodes; ``Leb^2`` is the 2-D value);
``runge%`` = overshoot of the interpolant of ``f(t) = 1/(1 + 25 (2t-1)^2)``
beyond the function's own range [1/26, 1], in % of that range; ``rungeErr`` =
max |p - f|; ``bump%`` = the same overshoot for ``exp(-((t-0.5)/0.2)^2)``;
``noise`` = max |p(noisy) - p(clean)| / sigma, mean over 200 seeded Gaussian
noise draws; ``smoothErr`` = max |p - f| for the analytic
``f = sin(2 pi t) + 0.5 cos(3t)``. The ``CR:`` columns repeat the measurement
for the piecewise (Catmull-Rom) operator on the same nodes::

    deg      cond    Leb  Leb^2  runge%  rungeErr  bump%  noise  smoothErr | CR: Leb  runge%  rungeErr  bump%  noise  smoothErr
      2      2.32   1.25   1.56     0.0     0.646    0.0   1.35    1.1e+00 |    1.25     0.0     0.646    0.0   1.35    1.1e+00
      3      5.05   1.63   2.66     0.0     0.707    0.0   1.60    2.6e-01 |    1.25     0.0     0.707    0.0   1.54    1.4e-01
      4      11.8   2.21   4.87    43.5     0.438   30.9   1.81    1.8e-01 |    1.25     5.4     0.246    0.6   1.61    9.6e-02
      5      28.6   3.11   9.65     9.8     0.433   15.9   2.19    2.7e-02 |    1.25     1.8     0.450    2.9   1.66    5.3e-02
      6      71.1   4.55   20.7    15.0     0.617    0.0   2.55    1.9e-02 |    1.25     0.2     0.100    2.2   1.82    4.2e-02
      7       179   6.93     48     1.4     0.247    0.0   3.24    1.7e-03 |    1.25     0.0     0.277    1.3   1.81    3.1e-02
      8       458  10.95    120   108.0     1.045   11.5   4.65    1.2e-03 |    1.25     0.0     0.030    0.8   1.85    2.3e-02
      9  1.18e+03  17.85    319    30.6     0.300    6.8   7.26    7.2e-05 |    1.25     0.0     0.173    0.4   1.89    1.7e-02
     10  3.04e+03  29.90    894    99.7     1.916    0.0  11.94    5.2e-05 |    1.25     0.0     0.018    0.3   1.98    1.3e-02
     11   7.9e+03  51.21 2.62e+03     8.1     0.557    0.0  19.97    2.2e-06 |    1.25     0.0     0.111    0.1   1.96    1.0e-02
     12  2.06e+04  89.32 7.98e+03   380.6     3.663    2.4  35.22    1.6e-06 |    1.25     0.0     0.021    0.1   2.03    8.1e-03
     13  5.39e+04 158.10 2.5e+04   110.9     1.070    1.5  53.10    5.1e-08 |    1.25     0.0     0.074    0.0   2.04    6.5e-03
     14  1.42e+05 283.21 8.02e+04   648.6     7.195    0.0  98.93    3.7e-08 |    1.25     0.0     0.020    0.0   2.02    5.3e-03
     15  3.72e+05 512.35 2.63e+05   119.5     2.108    0.0 184.55    9.2e-10 |    1.25     0.0     0.050    0.0   2.10    4.3e-03

Decision: ``MAX_SINGLE_PATCH_DEGREE = 3``.
Up to degree 3 a single patch has no overshoot on either test function,
its Lebesgue constant is at most 1.63 (2-D: 2.7) and the collocation matrix is
well conditioned (cond <= 5.05). From degree 4 on it overshoots the Runge data
by 43 % and the bump by 31 % of their range (piecewise: 5.4 % and 0.6 %), its
noise amplification grows geometrically (Lebesgue 2.2, 3.1, 4.6, 6.9, 11, ...;
2-D squared: 4.9, 9.6, 21, 48, 120, ...; cond x ~2.6 per degree, 3.7e5 at 15)
while the piecewise operator stays at 1.25 (2-D 1.56) for every size. The
single patch is more accurate only for well-resolved analytic data (the
``smoothErr`` column, ``sin(2 pi t) + 0.5 cos(3t)``) and only from degree 5,
and there the piecewise error is already small (5.3e-2 at degree 5, 1.7e-2
at 9, for an amplitude ~1.5). So the article's 3 x 3 (biquadratic) and
SPEC's 4 x 4 (bicubic) lattices stay single Bezier patches; 5 x 5 and larger
go piecewise under ``method="auto"``. ``method="bezier"`` still forces a
single patch at any size (e.g. to reproduce the oscillation).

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
    "measure_conditioning",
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


def _separable(A, B, D) -> np.ndarray:
    """``kron(A, B) @ D.reshape(m*n, 3)`` without forming the Kronecker product.

    A : (ru, m), B : (rv, n) float64; D : (m, n, 3) -> (ru*rv, 3) float64, row-major
    (u slow): ``S[a*rv + b] = sum_ij A[a, i] B[b, j] D[i, j]``. First the small
    ``V[i, b] = sum_j B[b, j] D[i, j]`` (m, rv, 3), then ONE product
    ``A @ V.reshape(m, rv*3)`` whose (ru, rv*3) result already is the output layout:
    the (ru*rv, m*n) W is never read and nothing of size R^2 is copied.
    """
    D = np.asarray(D, dtype=np.float64)
    m, n = D.shape[:2]
    ru, rv = A.shape[0], B.shape[0]
    V = np.asarray(B @ D.transpose(1, 0, 2).reshape(n, m * 3))  # (rv, m*3)
    V = V.reshape(rv, m, 3).transpose(1, 0, 2).reshape(m, rv * 3)
    return np.asarray(A @ V).reshape(ru * rv, 3)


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


# ----------------------------------------------------------------------------- measurement


def measure_conditioning(degrees=range(2, 16), samples: int = 20001, noise_draws: int = 200):
    """Measure single-patch conditioning against degree (see the module docstring).

    Returns a list of dicts (JSON-serialisable), one per degree, with keys
    ``degree, cond, lebesgue, runge_overshoot_pct, runge_max_err,
    bump_overshoot_pct, noise_gain, smooth_max_err`` and the same with the prefix
    ``cr_`` for the piecewise (Catmull-Rom) operator on the same nodes. Deterministic (seeded noise).
    """
    t = np.linspace(0.0, 1.0, samples)

    def runge(x):
        return 1.0 / (1.0 + 25.0 * (2.0 * x - 1.0) ** 2)

    def bump(x):
        return np.exp(-(((x - 0.5) / 0.2) ** 2))

    def smooth(x):
        return np.sin(2.0 * np.pi * x) + 0.5 * np.cos(3.0 * x)

    def overshoot(p, lo, hi):
        return 100.0 * max(0.0, float(p.max()) - hi, lo - float(p.min())) / (hi - lo)

    rng = np.random.default_rng(12345)
    rows = []
    for d in degrees:
        count = d + 1
        nodes = uniform_nodes(count)
        noise = rng.standard_normal((noise_draws, count))
        entry = {"degree": int(d), "cond": float(np.linalg.cond(collocation_matrix(count)))}
        for prefix, op in (("", lagrange_matrix(count, t)), ("cr_", catmull_rom_matrix(count, t))):
            pr = op @ runge(nodes)
            pb = op @ bump(nodes)
            pn = noise @ op.T
            entry[prefix + "lebesgue"] = float(np.abs(op).sum(axis=1).max())
            entry[prefix + "runge_overshoot_pct"] = overshoot(pr, 1.0 / 26.0, 1.0)
            entry[prefix + "runge_max_err"] = float(np.abs(pr - runge(t)).max())
            entry[prefix + "bump_overshoot_pct"] = overshoot(pb, float(bump(0.0)), 1.0)
            entry[prefix + "noise_gain"] = float(np.abs(pn).max(axis=1).mean())
            entry[prefix + "smooth_max_err"] = float(np.abs(op @ smooth(nodes) - smooth(t)).max())
        rows.append(entry)
    return rows
