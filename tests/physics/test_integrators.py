"""Integrators: convergence order, momentum, energy, fixed particles, divergence handling."""

import numpy as np
import pytest
from tolerances import ROUNDOFF, SYMMETRY, assert_close

from tissue.errors import ParameterError
from tissue.physics.forces import kinetic_energy, potential_energy, total_momentum
from tissue.physics.integrators import INTEGRATORS, make_integrator
from tissue.physics.model import build_model
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control, DragForce

from .conftest import lattice, mixed_params, random_state

SCHEMES = ("explicit", "symplectic", "verlet", "implicit")


def integrate(model, state, scheme, dt, steps, control=None, **opts):
    integ = make_integrator(scheme, model, backend="numpy", **opts)
    a, b = state.copy(), state.copy()
    for _ in range(steps):
        integ.step(a, b, control, dt)
        a, b = b, a
    return a


def _order_model():
    # smooth forces: same law both ways for the virtual springs (no branch switch), h3 = 0
    params = mixed_params(creep=(0.5, 1.0, 0.0), relax=(0.5, 1.0, 0.0), continuous=False)
    return build_model(lattice(3, 4, seed=2), params)


@pytest.fixture(scope="module")
def order_setup():
    model = _order_model()
    s0 = random_state(model, seed=4, dx=0.15, dv=0.4)
    s0.extending[:] = True
    s0.relax_scale[:] = 1.0  # creep == relax: the direction switch changes nothing
    ctrl = Control.point_force(model.n, 5, [0.3, -0.2, 1.0])
    T = 1.0
    ref = integrate(model, s0, "verlet", T / 1600, 1600, ctrl)
    return model, s0, ctrl, T, ref


@pytest.mark.parametrize("scheme", SCHEMES)
def test_each_integrator_converges_at_its_order(order_setup, scheme):
    model, s0, ctrl, T, ref = order_setup
    order = INTEGRATORS[scheme].order
    errs = []
    for n in (50, 100, 200):
        x = integrate(model, s0, scheme, T / n, n, ctrl).x
        errs.append(np.abs(x - ref.x).max())
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # observed order within 0.2 of the nominal one on both halvings
    assert np.all(np.abs(rates - order) < 0.2), (scheme, errs, rates)
    # and the error itself is of the expected size: C dt^p with a moderate C
    assert errs[-1] < 5.0 * (T / 200) ** order


@pytest.mark.parametrize("scheme", SCHEMES)
def test_momentum_is_conserved_without_fixed_points_or_virtual_springs(make_model, scheme):
    model = make_model(fixed="none", virtual=False, global_damping=0.0)  # spring damping stays on
    s = random_state(model, dv=0.8)
    p0 = total_momentum(model, s)
    opts = {"solver": "direct"} if scheme == "implicit" else {}
    s1 = integrate(model, s, scheme, 0.01, 200, **opts)
    scale = np.abs(model.mass[:, None] * s.v).sum()
    assert_close(total_momentum(model, s1), p0, f"{scheme} total momentum", 10 * ROUNDOFF * scale)
    assert np.abs(s1.v - s.v).max() > 1e-3  # something happened


def test_implicit_cg_matches_direct_and_conserves_momentum(make_model):
    model = make_model(fixed="none", virtual=False, global_damping=0.0)
    s = random_state(model, dv=0.8)
    a = integrate(model, s, "implicit", 0.05, 20, solver="cg", cg_rtol=1e-12)
    b = integrate(model, s, "implicit", 0.05, 20, solver="direct")
    assert_close(a.x, b.x, "implicit CG vs direct positions", SYMMETRY)
    scale = np.abs(model.mass[:, None] * s.v).sum()
    assert_close(total_momentum(model, a), total_momentum(model, s), "implicit CG total momentum",
                 SYMMETRY * scale)


def test_undamped_symplectic_euler_keeps_energy_bounded():
    params = mixed_params(damping=False, creep=(0.0, 1.0, 0.0), relax=(0.0, 1.0, 0.0))
    model = build_model(lattice(3, 4, seed=1), params)
    s = random_state(model, seed=2, dx=0.2, dv=0.5)
    integ = make_integrator("symplectic", model, backend="numpy")
    dt = 0.02  # about a tenth of the stability limit
    a, b = s.copy(), s.copy()
    energies = []
    for k in range(4000):
        integ.step(a, b, None, dt)
        a, b = b, a
        if k % 10 == 0:
            energies.append(kinetic_energy(model, a) + potential_energy(model, a))
    E = np.array(energies)
    E0 = kinetic_energy(model, s) + potential_energy(model, s)
    assert np.abs(E - E0).max() < 0.1 * E0  # bounded oscillation, O(dt) (w_max dt ~ 0.2)
    q = len(E) // 4
    assert abs(E[-q:].mean() - E[:q].mean()) < 0.01 * E0  # no drift over 80 s (~130 periods)
    # the article's explicit scheme gains energy without damping (for contrast)
    ex = make_integrator("explicit", model, backend="numpy")
    a, b = s.copy(), s.copy()
    for _ in range(500):
        ex.step(a, b, None, dt)
        a, b = b, a
    assert kinetic_energy(model, a) + potential_energy(model, a) > 1.2 * E0


@pytest.mark.parametrize("scheme", SCHEMES)
def test_fixed_particles_never_move(make_model, scheme):
    model = make_model(fixed="border")
    s = random_state(model)
    rest_fixed = model.rest[model.fixed].copy()
    drag = DragForce.grab(s.x, s.x[6], radius=2.0, target=s.x[6] + 3.0, stiffness=5.0, free=model.free)
    ctrl = Control(forces=np.full((model.n, 3), 2.0), drag=drag)
    integ = make_integrator(scheme, model, backend="numpy")
    a, b = s.copy(), s.copy()
    for _ in range(100):
        integ.step(a, b, ctrl, 0.01)
        a, b = b, a
        assert np.array_equal(a.x[model.fixed], rest_fixed)
        assert np.array_equal(a.v[model.fixed], np.zeros_like(rest_fixed))
    assert np.abs(a.x[model.free] - s.x[model.free]).max() > 1e-2


@pytest.mark.parametrize("scheme", ("explicit", "symplectic", "verlet"))
def test_divergence_raises_and_keeps_the_input_state(make_model, scheme):
    model = make_model(damping=False)
    s = random_state(model)
    before = s.copy()
    integ = make_integrator(scheme, model, backend="numpy")
    a, b = s, s.copy()
    with pytest.raises(SimulationDiverged, match="non-finite.*last good"):
        for _ in range(2000):
            integ.step(a, b, None, 5.0)  # far beyond the stability limit
            a, b = b, a
    assert np.isfinite(a.x).all() and np.isfinite(a.v).all()  # the input of the failing step
    assert np.array_equal(before.x[model.fixed], a.x[model.fixed])


def test_step_argument_errors(make_model):
    model = make_model()
    s = model.initial_state()
    with pytest.raises(ParameterError, match="dt"):
        make_integrator("symplectic", model, backend="numpy").step(s, s.copy(), None, 0.0)
    with pytest.raises(ParameterError, match="unknown name 'rk4'"):
        make_integrator("rk4", model)
    with pytest.raises(ParameterError, match="solver"):
        make_integrator("implicit", model, backend="numpy", solver="lu")
