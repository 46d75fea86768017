"""Stiffness laws and the virtual-spring law: derivatives, energies, signs, regularisation."""

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics.laws import (
    LAWS,
    DynamicLaw,
    ExponentialLaw,
    LinearLaw,
    get_law,
    ramp,
    virtual_energy,
    virtual_magnitude,
)

DL = np.linspace(-1.5, 1.5, 31)
K = np.full_like(DL, 2.5)
PARAMS = {"linear": 0.0, "dynamic": 3.0, "exponential": 0.9}


@pytest.mark.parametrize("name", sorted(LAWS))
def test_derivative_and_energy_match_finite_differences(name):
    law = LAWS[name]
    h = np.full_like(DL, PARAMS[name])
    e = 1e-6
    fd_force = (law.force(DL + e, K, h) - law.force(DL - e, K, h)) / (2 * e)
    # atol covers the dynamic law at dl = 0, where the FD picks up h * e
    np.testing.assert_allclose(law.derivative(DL, K, h), fd_force, rtol=1e-6, atol=1e-5)
    fd_energy = (law.energy(DL + e, K, h) - law.energy(DL - e, K, h)) / (2 * e)
    np.testing.assert_allclose(law.force(DL, K, h), fd_energy, rtol=1e-6, atol=1e-8)
    assert np.all(law.energy(DL, K, h) >= 0)


@pytest.mark.parametrize("name", sorted(LAWS))
def test_laws_keep_the_sign_and_are_odd(name):
    law = LAWS[name]
    h = np.full_like(DL, PARAMS[name])
    f = law.force(DL, K, h)
    assert np.all(np.sign(f) == np.sign(DL))
    np.testing.assert_allclose(law.force(-DL, K, h), -f, rtol=1e-14)


def test_dynamic_law_formula_and_stiffening():
    law = DynamicLaw()
    f = law.force(np.array([2.0, -2.0]), 3.0, 0.5)
    np.testing.assert_allclose(f, [(3 + 0.5 * 2) * 2, -(3 + 0.5 * 2) * 2])
    # displacement grows less than linearly with the force: secant stiffness increases
    dl = np.linspace(0.1, 3, 10)
    assert np.all(np.diff(law.force(dl, 3.0, 0.5) / dl) > 0)


def test_exponential_law_tends_to_linear():
    dl = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(ExponentialLaw().force(dl, 2.0, 0.0), LinearLaw().force(dl, 2.0, 0.0))
    np.testing.assert_allclose(ExponentialLaw().force(dl, 2.0, 1e-9), 2.0 * dl, rtol=1e-8)
    np.testing.assert_allclose(ExponentialLaw().energy(dl, 2.0, 1e-9), dl**2, rtol=1e-8)


def test_get_law_names_and_errors():
    assert get_law("dynamic") is LAWS["dynamic"]
    law = DynamicLaw()
    assert get_law(law) is law
    with pytest.raises(ParameterError, match="families.shear.law.*quadratic"):
        get_law("quadratic", "families.shear.law")


def test_ramp_is_smooth_zero_to_one():
    s = np.array([-1.0, 0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(ramp(s), [0, 0, 0.5, 1, 1])
    e = 1e-7
    # C1: zero slope at both ends of the ramp
    assert abs((ramp(np.array([e])) - ramp(np.array([0.0])))[0] / e) < 1e-5
    assert abs((ramp(np.array([1.0])) - ramp(np.array([1 - e])))[0] / e) < 1e-5


def test_virtual_magnitude_derivatives_and_regularisation():
    h1, h2, h3, eps = 1.5, 0.7, 0.4, 0.2
    ln = np.concatenate([[0.0, 1e-12], np.linspace(0.01, 1.0, 40)])
    phi, dphi, phi_l = virtual_magnitude(ln, h1, h2, h3, eps)
    assert phi[0] == 0.0 and np.isfinite(phi_l).all()
    np.testing.assert_allclose(phi_l[2:], phi[2:] / ln[2:], rtol=1e-12)
    assert phi_l[0] == pytest.approx(h2)  # limit at l = 0
    e = 1e-7
    fd = (virtual_magnitude(ln[2:] + e, h1, h2, h3, eps)[0] - virtual_magnitude(ln[2:] - e, h1, h2, h3, eps)[0]) / (2 * e)
    np.testing.assert_allclose(dphi[2:], fd, rtol=1e-5, atol=1e-7)
    # beyond eps the constant h3 is reached exactly (the article's f = h1 l^2 + h2 l + h3)
    big = np.array([0.3, 0.9])
    np.testing.assert_allclose(virtual_magnitude(big, h1, h2, h3, eps)[0], h1 * big**2 + h2 * big + h3)
    fdE = (virtual_energy(ln[2:] + e, h1, h2, h3, eps) - virtual_energy(ln[2:] - e, h1, h2, h3, eps)) / (2 * e)
    np.testing.assert_allclose(fdE, phi[2:], rtol=1e-5, atol=1e-7)
