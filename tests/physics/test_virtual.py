"""Virtual body springs: the creep / relaxation laws switch with the direction of motion."""

import numpy as np
import pytest
from tolerances import SOLVER, assert_close

from tissue.physics.equilibrium import run_to_equilibrium
from tissue.physics.forces import compute_forces, virtual_directions
from tissue.physics.integrators import make_integrator
from tissue.physics.laws import virtual_magnitude
from tissue.physics.model import build_model
from tissue.physics.params import PhysicsParams, VirtualParams
from tissue.physics.state import Control

from .conftest import e2_params

CREEP = (1.0, 0.5, 0.0)
RELAX = (4.0, 1.0, 0.05)
EPS = 0.05


def single_particle(continuous, c=0.0):
    """One free particle at the origin with only its virtual spring (a 1 x 1 lattice)."""
    vp = VirtualParams(creep=CREEP, relax=RELAX, c=c, eps=EPS, continuous=continuous)
    return build_model(np.zeros((1, 1, 3)), PhysicsParams(families={}, virtual=vp, fixed="none"))


def phi(law, ln):
    return float(virtual_magnitude(np.array([ln]), *law, EPS)[0][0])


def test_sign_test_of_the_direction():
    x = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
    v = np.array([[0.5, 0, 0], [-0.5, 0, 0], [0.0, 1.0, 0], [1.0, 0, 0]])
    anchors = np.zeros((4, 3))
    prev = np.array([False, True, True, False])
    # outward -> extending; inward -> shortening; tangential or on the anchor -> keep previous
    np.testing.assert_array_equal(virtual_directions(x, v, anchors, np.zeros((4, 3)), prev), [True, False, True, False])
    # relative to a moving anchor: a particle at rest with the anchor moving towards it is shortening
    np.testing.assert_array_equal(
        virtual_directions(x[:1], np.zeros((1, 3)), anchors[:1], np.array([[1.0, 0, 0]]), np.array([True])), [False]
    )


def test_plain_switch_uses_the_creep_law_while_extending_and_the_relax_law_while_shortening():
    model = single_particle(continuous=False)
    integ = make_integrator("symplectic", model, backend="numpy")
    s = model.initial_state()
    s.x[0] = [0.4, 0.0, 0.0]
    s.v[0] = [1.0, 0.0, 0.0]  # moving outwards
    out = s.copy()
    integ.step(s, out, None, 1e-4)
    assert out.extending[0]
    ln = np.linalg.norm(out.x[0])
    assert compute_forces(model, out)[0, 0] == pytest.approx(-phi(CREEP, ln))
    s.v[0] = [-1.0, 0.0, 0.0]  # moving inwards
    integ.step(s, out, None, 1e-4)
    assert not out.extending[0]
    ln = np.linalg.norm(out.x[0])
    assert compute_forces(model, out)[0, 0] == pytest.approx(-phi(RELAX, ln))


def test_continuous_switch_scales_the_relax_law_from_the_turning_point():
    model = single_particle(continuous=True)
    integ = make_integrator("symplectic", model, backend="numpy")
    s = model.initial_state()
    s.x[0] = [0.6, 0.0, 0.0]
    s.v[0] = [-1e-3, 0.0, 0.0]  # starts shortening at l ~ 0.6 (was extending)
    out = s.copy()
    integ.step(s, out, None, 1e-6)
    assert not out.extending[0]
    ln = np.linalg.norm(out.x[0])
    scale = phi(CREEP, ln) / phi(RELAX, ln)
    assert out.relax_scale[0] == pytest.approx(scale)
    # continuous at the switch: same force as the creep law there
    assert compute_forces(model, out)[0, 0] == pytest.approx(-phi(CREEP, ln), rel=1e-12)
    # further in, the relaxation law's shape: phi_relax(l) * scale
    out.x[0] = [0.3, 0.0, 0.0]
    assert compute_forces(model, out)[0, 0] == pytest.approx(-scale * phi(RELAX, 0.3), rel=1e-12)
    # extending again: back to the creep law, factor reset
    out.v[0] = [1.0, 0.0, 0.0]
    nxt = out.copy()
    integ.step(out, nxt, None, 1e-6)
    assert nxt.extending[0] and nxt.relax_scale[0] == 1.0


def test_release_returns_exactly_to_rest_through_the_relaxation_law():
    model = single_particle(continuous=True, c=1.0)
    start = model.initial_state()
    load = run_to_equilibrium(model, start, Control(forces=np.array([[0.0, 0.0, 3.0]])), integrator="symplectic",
                              dt=0.02, tol=1e-9, backend="numpy")  # fmt: skip
    assert load.converged and load.state.extending[0]
    lc = np.linalg.norm(load.state.x[0])
    assert phi(CREEP, lc) == pytest.approx(3.0, rel=1e-8)  # loaded along the creep law
    back = run_to_equilibrium(model, load.state, None, integrator="symplectic", dt=0.02, tol=1e-7, backend="numpy")
    assert back.converged and not back.state.extending[0]
    # h3 is ramped: the rest state is an exact equilibrium
    assert_close(back.state.x, 0.0, "position after release", SOLVER)


def test_plain_switch_relay_does_not_settle_in_the_coupled_lattice(article_lattice):
    """The article's plain switch (force jumps at each reversal) keeps cycling on E2's setup;
    the continuous variant reaches equilibrium. (Documents why continuous is the default.)"""
    results = {}
    for cont in (False, True):
        vp = VirtualParams(creep=(1.0, 0.5, 0.0), relax=(3.0, 1.0, 0.0), c=1.0, eps=0.05, continuous=cont)
        model = build_model(article_lattice, e2_params(virtual=vp))
        ctrl = Control.point_force(model.n, 4, (0.0, 10.0, 20.0))
        results[cont] = run_to_equilibrium(model, model.initial_state(), ctrl, dt=0.02, tol=1e-6,
                                           max_steps=4000, backend="numpy")  # fmt: skip
    assert results[True].converged
    assert not results[False].converged and results[False].residual > 1e-2


def test_switch_is_detected_against_the_input_state_with_swapped_buffers():
    """Two buffers swapped each step: the output's stale flags must not hide a switch."""
    model = single_particle(continuous=True)
    integ = make_integrator("symplectic", model, backend="numpy")
    a, b = model.initial_state(), model.initial_state()
    a.x[0] = b.x[0] = [0.5, 0.0, 0.0]
    a.extending[:] = False  # the input says "shortening"...
    b.extending[:] = False
    a.v[0] = [1.0, 0.0, 0.0]  # ...but it moves outwards
    integ.step(a, b, None, 1e-5)
    assert b.extending[0]
    b.v[0] = [-1.0, 0.0, 0.0]  # reverses: extend -> shorten, relative to b (a still says False)
    integ.step(b, a, None, 1e-5)
    assert not a.extending[0]
    ln = np.linalg.norm(a.x[0])
    assert a.relax_scale[0] == pytest.approx(phi(CREEP, ln) / phi(RELAX, ln), rel=1e-9)
