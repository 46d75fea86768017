from math import comb

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.geometry.bernstein import (
    bernstein_derivative_matrix,
    bernstein_matrix,
    collocation_condition_number,
    collocation_matrix,
    uniform_nodes,
)

T = np.linspace(0.0, 1.0, 37)


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 7, 15])
def test_partition_of_unity_and_formula(degree):
    b = bernstein_matrix(degree, T)
    assert b.shape == (T.size, degree + 1) and b.dtype == np.float64
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-14)
    ref = np.array([[comb(degree, i) * t**i * (1 - t) ** (degree - i) for i in range(degree + 1)]
                    for t in T])
    np.testing.assert_allclose(b, ref, atol=1e-15)
    assert (b >= 0).all()


@pytest.mark.parametrize("degree", [1, 2, 4, 9])
def test_derivative_matches_finite_difference(degree):
    h = 1e-6
    t = np.linspace(0.05, 0.95, 11)
    fd = (bernstein_matrix(degree, t + h) - bernstein_matrix(degree, t - h)) / (2 * h)
    d = bernstein_derivative_matrix(degree, t)
    np.testing.assert_allclose(d, fd, atol=1e-6)
    np.testing.assert_allclose(d.sum(axis=1), 0.0, atol=1e-12)


def test_degree_zero_derivative_is_zero():
    assert (bernstein_derivative_matrix(0, T) == 0).all()


def test_end_values():
    b = bernstein_matrix(3, np.array([0.0, 1.0]))
    np.testing.assert_array_equal(b, [[1, 0, 0, 0], [0, 0, 0, 1]])


def test_uniform_nodes_and_collocation():
    np.testing.assert_array_equal(uniform_nodes(3), [0.0, 0.5, 1.0])
    a = collocation_matrix(3)
    np.testing.assert_allclose(a, [[1, 0, 0], [0.25, 0.5, 0.25], [0, 0, 1]], atol=1e-15)
    assert collocation_matrix(3) is a
    with pytest.raises(ValueError):
        a[0, 0] = 2.0
    assert 2.0 < collocation_condition_number(3) < 2.5


def test_bad_arguments():
    with pytest.raises(ParameterError, match="degree"):
        bernstein_matrix(-1, T)
    with pytest.raises(ParameterError, match="degree"):
        bernstein_matrix(2.5, T)
    with pytest.raises(ParameterError, match=r"shape \(2, 2\)"):
        bernstein_matrix(2, np.zeros((2, 2)))
    with pytest.raises(ParameterError, match="node count"):
        uniform_nodes(1)
