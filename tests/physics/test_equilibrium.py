"""Run to equilibrium (dynamic) and the static Newton solver."""

import numpy as np
import pytest
from tolerances import SOLVER, SYMMETRY, assert_close

from tissue.errors import ParameterError
from tissue.physics.equilibrium import max_speed, run_to_equilibrium, static_solve
from tissue.physics.forces import residual
from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.state import Control

from .conftest import e2_params, e2_virtual, lattice, mixed_params


@pytest.fixture
def loaded(article_lattice):
    model = build_model(article_lattice, e2_params())
    return model, Control.point_force(model.n, 4, (0.0, 10.0, 20.0))


@pytest.mark.parametrize("scheme", ["explicit", "implicit"])
def test_dynamic_equilibrium_meets_both_criteria_and_matches_newton(loaded, scheme):
    model, ctrl = loaded
    start = model.initial_state()
    dt = 0.02 if scheme == "explicit" else 0.1
    eq = run_to_equilibrium(model, start, ctrl, integrator=scheme, dt=dt, tol=1e-6, vtol=1e-7, backend="numpy")
    assert eq.converged and eq.residual <= 1e-6 and eq.max_speed <= 1e-7
    assert eq.residual == pytest.approx(residual(model, eq.state, ctrl))
    assert eq.max_speed == pytest.approx(max_speed(model, eq.state))
    assert eq.steps > 0 and eq.wall_time > 0 and eq.sim_time == pytest.approx(eq.steps * dt)
    assert np.array_equal(start.x, model.rest)  # input untouched
    st = static_solve(model, start, ctrl, branch="creep", tol=1e-10)
    assert st.converged and st.steps < 20 and st.residual <= 1e-10
    assert_close(eq.state.x, st.state.x, "dynamic vs Newton equilibrium", 10 * SOLVER)
    assert np.linalg.norm(st.state.x[4] - model.rest[4]) > 1.0  # the loaded point moved


def test_static_solve_branches_give_the_creep_and_relaxation_equilibria(article_lattice):
    vp = e2_virtual(creep=(1.0, 0.5, 0.0), relax=(3.0, 1.0, 0.0), continuous=False)
    model = build_model(article_lattice, e2_params(virtual=vp))
    ctrl = Control.point_force(model.n, 4, (0.0, 10.0, 20.0))
    c = static_solve(model, model.initial_state(), ctrl, branch="creep")
    r = static_solve(model, model.initial_state(), ctrl, branch="relax")
    assert c.converged and r.converged
    assert c.state.extending.all() and not r.state.extending.any()
    d = [np.linalg.norm(s.state.x[4] - model.rest[4]) for s in (c, r)]
    assert d[0] > d[1] + 0.1  # the stiffer relaxation law holds the point closer to rest
    # with the continuous switch, "relax" from a loaded creep state is continuous: same equilibrium
    model2 = build_model(article_lattice, e2_params(virtual=e2_virtual(creep=vp.creep, relax=vp.relax)))
    c2 = static_solve(model2, model2.initial_state(), ctrl, branch="creep")
    r2 = static_solve(model2, c2.state, ctrl, branch="relax")
    assert r2.converged and r2.steps <= 1
    assert_close(r2.state.x, c2.state.x, "continuous switch: relax vs creep equilibrium", SYMMETRY)


def test_static_solve_handles_a_singular_start():
    """Flat membrane, normal load, no virtual springs: zero normal stiffness at the start."""
    xs, zs = [-3.0, -1.0, 1.0, 3.0], [45.0, 43.0, 41.0, 39.0]
    lat = np.array([[[x, 0.0, z] for x in xs] for z in zs])
    fams = {n: FamilyParams(k=k) for n, k in (("structural", 1.0), ("shear", 1.0), ("bending", 2.0),
                                              ("reinforcing", 10.0))}  # fmt: skip
    model = build_model(lat, PhysicsParams(families=fams, virtual=VirtualParams(enabled=False)))
    st = static_solve(model, model.initial_state(), Control.point_force(16, 5, (0, 75, 0)), tol=1e-9, max_iter=400)
    assert st.converged and st.state.x[5, 1] > 1.0


def test_equilibrium_argument_errors(make_model):
    model = make_model()
    with pytest.raises(ParameterError, match="tol"):
        run_to_equilibrium(model, model.initial_state(), tol=0.0)
    with pytest.raises(ParameterError, match="branch"):
        static_solve(model, model.initial_state(), branch="up")


def test_default_dt_from_the_stability_estimate(make_model):
    model = build_model(lattice(3, 3), mixed_params(continuous=True))
    eq = run_to_equilibrium(model, model.initial_state(), Control.point_force(9, 4, (0, 0, 1.0)), tol=1e-5,
                            integrator="symplectic", backend="numpy")  # fmt: skip
    assert eq.converged and 0 < eq.dt < 0.2
