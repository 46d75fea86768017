import numpy as np
import pytest
import scipy.sparse as sp

from tissue.errors import ParameterError
from tissue.geometry import operators as ops
from tissue.geometry.operators import (
    MAX_SINGLE_PATCH_DEGREE,
    _catmull_rom_rows,
    catmull_rom_matrix,
    lagrange_matrix,
    resolve_method,
    surface_operator,
)

RNG = np.random.default_rng(11)


def _lagrange3(t):
    return np.stack([(1 - t) * (1 - 2 * t), 4 * t * (1 - t), t * (2 * t - 1)], axis=1)


def _dlagrange3(t):
    return np.stack([4 * t - 3, 4 - 8 * t, 4 * t - 1], axis=1)


def _dense(mat):
    return mat.toarray() if sp.issparse(mat) else np.asarray(mat)


def test_3x3_operator_equals_lagrange_closed_form():
    ru, rv = 9, 5
    op = surface_operator(3, 3, ru, rv)
    assert op.method == "bezier"
    lu, lv = _lagrange3(np.linspace(0, 1, ru)), _lagrange3(np.linspace(0, 1, rv))
    closed = np.einsum("ak,bl->abkl", lu, lv).reshape(ru * rv, 9)
    np.testing.assert_allclose(op.W, closed, atol=1e-14)
    dclosed_u = np.einsum("ak,bl->abkl", _dlagrange3(np.linspace(0, 1, ru)), lv).reshape(ru * rv, 9)
    np.testing.assert_allclose(op.Wu, dclosed_u, atol=1e-13)
    # and therefore the surface through any 3 x 3 lattice is sum L_k(u) L_l(v) D_kl
    D = RNG.normal(size=(3, 3, 3))
    np.testing.assert_allclose(op.apply(D), closed @ D.reshape(9, 3), atol=1e-13)


@pytest.mark.parametrize("method", ["bezier", "piecewise"])
@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (4, 6), (7, 5), (10, 10)])
def test_surface_interpolates_data_at_nodes(method, shape):
    m, n = shape
    k = 3
    ru, rv = (m - 1) * k + 1, (n - 1) * k + 1  # the grid contains the nodes
    D = RNG.normal(size=(m, n, 3)) + 10
    S = surface_operator(m, n, ru, rv, method).apply(D).reshape(ru, rv, 3)
    np.testing.assert_allclose(S[::k, ::k], D, rtol=0, atol=1e-12 * np.abs(D).max())


def test_auto_method_follows_the_measured_limit():
    d = MAX_SINGLE_PATCH_DEGREE
    assert resolve_method(d + 1, d + 1) == "bezier"
    assert resolve_method(d + 2, 3) == "piecewise"
    assert resolve_method(3, d + 2) == "piecewise"
    op = surface_operator(10, 10, 32, 32)
    assert op.method == "piecewise"
    assert sp.issparse(op.W) and sp.issparse(op.Wu) and sp.issparse(op.Wv)
    assert op.W.shape == (32 * 32, 100)
    assert op.W.nnz <= 16 * 32 * 32  # at most 4 x 4 data per output point


def test_operators_are_cached_and_read_only():
    a = surface_operator(3, 4, 12, 10)
    assert surface_operator(3, 4, 12, 10) is a
    assert surface_operator(3, 4, 12, 10, "auto") is surface_operator(3, 4, 12, 10, "bezier")
    for arr in (a.W, a.Wu, a.Wv, a.u, a.v):
        with pytest.raises(ValueError):
            arr[0, 0] = 1.0 if arr.ndim == 2 else None
    p = surface_operator(8, 8, 12, 12)
    assert p.method == "piecewise"
    with pytest.raises(ValueError):
        p.W.data[0] = 5.0


def test_ten_by_ten_lattice_does_not_oscillate():
    # Runge-like bump sampled on a 10 x 10 lattice
    m = 10
    g = np.linspace(0, 1, m)
    uu, vv = np.meshgrid(g, g, indexing="ij")

    def f(u, v):
        return 1 / (1 + 25 * (2 * u - 1) ** 2) / (1 + 25 * (2 * v - 1) ** 2)

    D = np.stack([vv, uu, f(uu, vv)], axis=-1)
    lo, hi = (1 / 26) ** 2, 1.0  # the function's own range (its peak lies between nodes)
    z_auto = surface_operator(m, m, 91, 91).apply(D)[:, 2]
    z_single = surface_operator(m, m, 91, 91, "bezier").apply(D)[:, 2]
    over_auto = max(z_auto.max() - hi, lo - z_auto.min()) / (hi - lo)
    over_single = max(z_single.max() - hi, lo - z_single.min()) / (hi - lo)
    assert over_auto < 1e-3
    assert over_single > 0.1  # the single patch oscillates below 0 (the reason for the limit)


def test_piecewise_is_c1_but_not_c2_across_segment_borders():
    count = 6
    for k in range(1, count - 1):
        t = np.array([k / (count - 1)])
        left = {o: _catmull_rom_rows(count, t, o, segments=[k - 1]) for o in (0, 1, 2)}
        right = {o: _catmull_rom_rows(count, t, o, segments=[k]) for o in (0, 1, 2)}
        np.testing.assert_allclose(left[0], right[0], atol=1e-12)  # C0
        np.testing.assert_allclose(left[1], right[1], atol=1e-11)  # C1 (tangent)
        assert np.abs(left[2] - right[2]).max() > 1.0  # curvature jumps: the check can fail


def test_piecewise_surface_tangents_continuous_across_patch_borders():
    m, n = 6, 7
    D = RNG.normal(size=(m, n, 3))
    eps = 1e-7
    borders = np.arange(1, m - 1) / (m - 1)
    u = np.sort(np.concatenate([borders - eps, borders + eps]))
    v = np.linspace(0, 1, 11)
    Lu = catmull_rom_matrix(m, u)
    dLu = ops.catmull_rom_derivative_matrix(m, u)
    Lv = catmull_rom_matrix(n, v)
    dLv = ops.catmull_rom_derivative_matrix(n, v)
    S = np.einsum("ak,bl,klc->abc", Lu, Lv, D)
    Su = np.einsum("ak,bl,klc->abc", dLu, Lv, D)
    Sv = np.einsum("ak,bl,klc->abc", Lu, dLv, D)
    scale = np.abs(D).max()
    for arr, tol in ((S, 1e-5), (Su, 1e-4), (Sv, 1e-5)):
        jump = np.abs(arr[1::2] - arr[0::2]).max()
        assert jump < tol * scale


def test_piecewise_reproduces_quadratics_and_equals_lagrange_on_three_nodes():
    t = np.linspace(0, 1, 41)
    q = lambda x: 3 * x**2 - 2 * x + 0.5  # noqa: E731
    for count in (3, 4, 7, 12):
        nodes = np.linspace(0, 1, count)
        np.testing.assert_allclose(catmull_rom_matrix(count, t) @ q(nodes), q(t), atol=1e-12)
    np.testing.assert_allclose(catmull_rom_matrix(3, t), lagrange_matrix(3, t), atol=1e-13)


@pytest.mark.parametrize("method", ["bezier", "piecewise"])
def test_derivative_operators_match_finite_differences(method):
    m, n = (4, 5) if method == "bezier" else (8, 6)
    D = RNG.normal(size=(m, n, 3))
    op = surface_operator(m, n, 41, 41, method)
    su, sv = op.partials(D)
    S = op.apply(D).reshape(41, 41, 3)
    h = 1 / 40
    fd_u = (S[2:, 1:-1] - S[:-2, 1:-1]) / (2 * h)
    fd_v = (S[1:-1, 2:] - S[1:-1, :-2]) / (2 * h)
    scale = max(np.abs(fd_u).max(), np.abs(fd_v).max())
    np.testing.assert_allclose(su.reshape(41, 41, 3)[1:-1, 1:-1], fd_u, atol=0.05 * scale)
    np.testing.assert_allclose(sv.reshape(41, 41, 3)[1:-1, 1:-1], fd_v, atol=0.05 * scale)


@pytest.mark.parametrize("method", ["bezier", "piecewise"])
def test_operator_normals_orthogonal_to_tangents(method):
    m = 3 if method == "bezier" else 9
    g = np.linspace(0, 1, m)
    uu, vv = np.meshgrid(g, g, indexing="ij")
    D = np.stack([6 * vv, 5 * uu, np.sin(3 * uu) + vv**2], axis=-1)
    op = surface_operator(m, m, 20, 20, method)
    nrm = op.normals(D)
    su, sv = op.partials(D)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-14)
    assert np.abs((nrm * su).sum(1)).max() < 1e-12 * np.abs(su).max()
    assert np.abs((nrm * sv).sum(1)).max() < 1e-12 * np.abs(sv).max()


def test_bad_arguments():
    with pytest.raises(ParameterError, match="resolution ru"):
        surface_operator(3, 3, 1, 10)
    with pytest.raises(ParameterError, match="resolution rv"):
        surface_operator(3, 3, 10, ops.MAX_RESOLUTION + 1)
    with pytest.raises(ParameterError, match="lattice rows m"):
        surface_operator(1, 3, 10, 10)
    with pytest.raises(ParameterError, match="method"):
        surface_operator(3, 3, 10, 10, method="spline")
    with pytest.raises(ParameterError, match=r"expected \(3, 3, 3\)"):
        surface_operator(3, 3, 10, 10).apply(np.zeros((4, 4, 3)))
    with pytest.raises(ParameterError, match="MiB"):
        surface_operator(7, 7, 1024, 1024, method="bezier")
