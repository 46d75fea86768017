"""The explicit stability estimate dt_crit = 2 / sqrt(lambda_max(M^-1 K))."""

import numpy as np
import pytest

from tissue.physics.forces import force_jacobians
from tissue.physics.integrators import make_integrator
from tissue.physics.model import build_model
from tissue.physics.stability import SimulationDiverged, critical_dt, lambda_max

from .conftest import lattice, mixed_params


def linear_model():
    params = mixed_params(damping=False, creep=(0.0, 1.5, 0.0), relax=(0.0, 1.5, 0.0), mass=0.7)
    for fam in params.families.values():
        fam.law, fam.h = "linear", 0.0
    return build_model(lattice(4, 4, seed=3), params)


def exact_lambda(model):
    Kx, _ = force_jacobians(model, model.initial_state(), definite=True)
    dofs = (3 * model.free_index[:, None] + np.arange(3)).ravel()
    K = -Kx.toarray()[np.ix_(dofs, dofs)]
    m = np.repeat(model.mass[model.free_index], 3)
    return np.linalg.eigvalsh(K / np.sqrt(np.outer(m, m))).max()


def test_gershgorin_bounds_and_power_iteration_estimates_lambda_max():
    model = linear_model()
    lam = exact_lambda(model)
    g = lambda_max(model, method="gershgorin")
    p = lambda_max(model, method="power", iterations=200)
    assert g >= lam * (1 - 1e-12)
    assert p == pytest.approx(lam, rel=0.01)
    assert critical_dt(model) <= critical_dt(model, method="power")


def test_predicted_limit_separates_stable_from_unstable_steps():
    """Undamped symplectic Euler on a linear model: bounded just below dt_crit, blows up just above."""
    model = linear_model()
    dtc = 2.0 / np.sqrt(exact_lambda(model))
    assert critical_dt(model, method="power", iterations=300) == pytest.approx(dtc, rel=0.01)
    rng = np.random.default_rng(0)
    s0 = model.initial_state()
    s0.x[model.free] += 1e-3 * rng.standard_normal((model.free.sum(), 3))
    growth = {}
    for f in (0.97, 1.03):
        integ = make_integrator("symplectic", model, backend="numpy")
        a, b = s0.copy(), s0.copy()
        try:
            for _ in range(1500):
                integ.step(a, b, None, f * dtc)
                a, b = b, a
            growth[f] = np.abs(a.x - model.rest).max() / 1e-3
        except SimulationDiverged:
            growth[f] = np.inf
    assert growth[0.97] < 20
    assert growth[1.03] > 1e3
