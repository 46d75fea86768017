from math import comb

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.geometry.bernstein import uniform_nodes
from tissue.geometry.bezier import (
    control_net_from_data,
    evaluate,
    naive_surface,
    normals,
    partials,
)
from tissue.geometry.operators import surface_operator

RNG = np.random.default_rng(7)


def _direct(P, u, v):
    m, n, _ = P.shape
    out = np.zeros((len(u), len(v), 3))
    for a, uu in enumerate(u):
        for b, vv in enumerate(v):
            for i in range(m):
                for j in range(n):
                    w = (comb(m - 1, i) * uu**i * (1 - uu) ** (m - 1 - i)
                         * comb(n - 1, j) * vv**j * (1 - vv) ** (n - 1 - j))
                    out[a, b] += w * P[i, j]
    return out


def _wavy_net(m, n):
    u, v = np.meshgrid(np.linspace(0, 1, m), np.linspace(0, 1, n), indexing="ij")
    return np.stack([6 * v, 5 * u, 40 + np.sin(2 * u) + 0.5 * np.cos(3 * v)], axis=-1)


def test_evaluate_matches_direct_sum():
    P = RNG.normal(size=(4, 5, 3))
    u = np.linspace(0, 1, 6)
    v = np.linspace(0, 1, 7)
    S = evaluate(P, u, v)
    assert S.shape == (6, 7, 3)
    np.testing.assert_allclose(S, _direct(P, u, v), atol=1e-13)
    # corners are the corner control points
    np.testing.assert_allclose(S[0, 0], P[0, 0], atol=1e-15)
    np.testing.assert_allclose(S[-1, -1], P[-1, -1], atol=1e-15)


def test_partials_match_finite_differences():
    P = RNG.normal(size=(3, 4, 3))
    u = np.array([0.2, 0.5, 0.8])
    v = np.array([0.1, 0.6])
    su, sv = partials(P, u, v)
    h = 1e-6
    fu = (evaluate(P, u + h, v) - evaluate(P, u - h, v)) / (2 * h)
    fv = (evaluate(P, u, v + h) - evaluate(P, u, v - h)) / (2 * h)
    np.testing.assert_allclose(su, fu, atol=1e-7)
    np.testing.assert_allclose(sv, fv, atol=1e-7)


def test_normals_unit_and_orthogonal_to_tangents():
    P = _wavy_net(4, 4) + RNG.normal(scale=0.3, size=(4, 4, 3))
    u = np.linspace(0, 1, 9)
    nrm = normals(P, u, u)
    su, sv = partials(P, u, u)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0, atol=1e-14)
    assert np.abs((nrm * su).sum(-1)).max() < 1e-12 * np.abs(su).max()
    assert np.abs((nrm * sv).sum(-1)).max() < 1e-12 * np.abs(sv).max()


@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (4, 5), (6, 6)])
def test_control_net_interpolates_data_at_nodes(shape):
    m, n = shape
    D = _wavy_net(m, n) + RNG.normal(scale=0.2, size=(m, n, 3))
    P = control_net_from_data(D)
    S = evaluate(P, uniform_nodes(m), uniform_nodes(n))
    np.testing.assert_allclose(S, D, rtol=0, atol=1e-12 * np.abs(D).max())


@pytest.mark.parametrize("shape", [(2, 3), (3, 3), (4, 4), (5, 7)])
def test_naive_equals_reparameterized(shape):
    m, n = shape
    D = _wavy_net(m, n) + RNG.normal(scale=0.2, size=(m, n, 3))
    naive = naive_surface(D, 17, 13)
    reparam = surface_operator(m, n, 17, 13, method="bezier").apply(D)
    assert naive.shape == reparam.shape == (17 * 13, 3)
    assert np.abs(naive - reparam).max() <= 1e-12 * np.abs(reparam).max()


def test_bad_shapes():
    with pytest.raises(ParameterError, match=r"\(m, n, 3\)"):
        evaluate(np.zeros((3, 3)), [0.5], [0.5])
    with pytest.raises(ParameterError, match="at least 2 x 2"):
        control_net_from_data(np.zeros((1, 3, 3)))
    with pytest.raises(ParameterError, match="resolution ru"):
        naive_surface(np.zeros((3, 3, 3)), 1, 4)
