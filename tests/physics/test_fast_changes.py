"""Model edits reach the compiled kernel's pack; the kinematics input never repacks it.

Each edit (a coefficient change, a rest-length change, particle and virtual-spring values,
a topology change, a direct write plus ``notify_changed``) is checked three ways: the
kernel that has been stepping equals a kernel built fresh on the edited model bit for
bit, it equals the NumPy reference, and a kernel that ignores the model's change records (``_sync`` switched off: a stale pack)
does NOT equal it, so every scenario really changes what the kernel packs.
"""

import inspect

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics import fast
from tissue.physics.forces import compute_forces
from tissue.physics.integrators import make_integrator
from tissue.physics.model import ModelChange, build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.state import Control, Kinematics

pytestmark = pytest.mark.skipif(not fast.NUMBA_AVAILABLE, reason="numba not importable")

PRECISIONS = ("float64", "float32")


def rel(a, b):
    scale = max(np.abs(a).max(), np.abs(b).max(), 1e-300)
    return float(np.abs(a - b).max() / scale)


def _params(shear=True, structural_law="dynamic", fixed="corners", gravity=(0.0, 0.0, -1.0)):
    fams = {"structural": FamilyParams(k=10.0, c=0.5, law=structural_law, h=2.0 if structural_law != "linear" else 0.0),
            "shear": FamilyParams(enabled=shear, k=5.0, c=0.25),
            "bending": FamilyParams(k=2.0, c=0.1), "reinforcing": FamilyParams(k=2.0, c=0.1)}  # fmt: skip
    vp = VirtualParams(creep=(1.0, 0.5, 0.1), relax=(3.0, 0.2, 0.02), c=0.3, eps=0.1)
    return PhysicsParams(families=fams, virtual=vp, fixed=fixed, global_damping=0.2, gravity=gravity)


def _model(P=9, Q=7, seed=0, **kw):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(P) * 1.0, np.arange(Q) * 0.9, indexing="ij"), -1)
    lat = np.concatenate([g + 0.03 * rng.standard_normal((P, Q, 2)), 0.1 * rng.standard_normal((P, Q, 1))], -1)
    return build_model(lat, _params(**kw))


def _state(model, seed=1):
    rng = np.random.default_rng(seed)
    s = model.initial_state()
    s.x += 0.1 * rng.standard_normal(s.x.shape)
    s.v = 0.3 * rng.standard_normal(s.x.shape)
    s.extending[:] = rng.random(model.n) < 0.5
    model.apply_fixed(s)
    return s


def _kernels(model, precision, parallel):
    """A kernel stepped before the edit, and one that ignores the model's change records."""
    live = fast.FastKernel(model, parallel=parallel, precision=precision)
    stale = fast.FastKernel(model, parallel=parallel, precision=precision)
    stale._sync = lambda: None  # a pack never brought up to date
    state = _state(model)
    for kern in (live, stale):
        kern.step("symplectic", state, state.copy(), None, 1e-3)
    return live, stale


def _check(model, live, stale, precision, parallel):
    """live == a fresh kernel bit for bit, == the reference, != the stale pack."""
    state = _state(model, 5)
    fresh = fast.FastKernel(model, parallel=parallel, precision=precision)
    f_live, f_fresh, f_stale = live.forces(state), fresh.forces(state), stale.forces(state)
    assert np.array_equal(f_live, f_fresh)
    tol = 1e-12 if precision == "float64" else 1e-5
    assert rel(f_live, compute_forces(model, state)) < tol
    assert not np.array_equal(f_stale, f_fresh)  # the edit changed what is packed
    a, b = state.copy(), state.copy()
    assert live.step("verlet", state, a, None, 1e-3).status == "ok"
    assert fresh.step("verlet", state, b, None, 1e-3).status == "ok"
    assert np.array_equal(a.x, b.x) and np.array_equal(a.v, b.v)


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_a_coefficient_change_reaches_the_kernel(precision, parallel):
    model = _model()
    live, stale = _kernels(model, precision, parallel)
    pack = live._pack
    model.set_family_values("shear", k=7.5, c=0.4)  # uniform: the block constants change
    _check(model, live, stale, precision, parallel)
    assert live._pack is pack  # refreshed in place, not rebuilt
    sl = model.families["structural"]
    model.set_family_values("structural", h=np.linspace(1.0, 3.0, sl.stop - sl.start))  # per spring
    _check(model, live, stale, precision, parallel)
    assert live.block_coefficients()[:2, 3].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_a_rest_length_change_reaches_the_kernel(precision, parallel):
    model = _model()
    live, stale = _kernels(model, precision, parallel)
    pack, before = live._pack, model.springs.rest.copy()
    model.set_rest(model.lattice(model.rest) * 1.05, dt=0.1)
    assert not np.array_equal(model.springs.rest, before)
    if precision == "float64":  # the pack holds the model's own rest lengths: none can be stale
        assert live.spring_params()[0] is model.springs.rest
        state = _state(model, 5)
        fresh = fast.FastKernel(model, parallel=parallel)
        assert np.array_equal(live.forces(state), fresh.forces(state))
        assert rel(live.forces(state), compute_forces(model, state)) < 1e-12
    else:
        _check(model, live, stale, precision, parallel)
    assert live._pack is pack  # a new rest state repacks nothing but the rest lengths


def _swap_topology(model, params):
    """Give ``model`` the spring set and fixed set ``params`` build on its rest lattice, as
    code that replaces the model's arrays itself does (and so records the change)."""
    fresh = build_model(model.lattice(model.rest), params)
    for name in ("springs", "families", "incidence", "fixed", "free", "free_index", "mass", "inv_mass", "params"):
        setattr(model, name, getattr(fresh, name))
    model.notify_changed(ModelChange.TOPOLOGY)


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_a_topology_change_reaches_the_kernel(precision, parallel):
    model = _model()
    live, stale = _kernels(model, precision, parallel)
    blocks = len(live.layout()[0])
    _swap_topology(model, _params(shear=False))  # a family switched off
    assert len(live.layout()[0]) == blocks - 2 and model.springs.count < len(stale._arr["pairs"])
    _check(model, live, stale, precision, parallel)
    # another law: the structural family leaves the lattice kernel for the index pairs
    _swap_topology(model, _params(shear=False, structural_law="exponential"))
    assert len(live.layout()[1][0]) == 1
    _check(model, live, stale, precision, parallel)
    # other fixed particles: the springs between them are skipped, the particle pass holds others
    _swap_topology(model, _params(fixed="border"))
    _check(model, live, stale, precision, parallel)


@pytest.mark.parametrize("parallel", [False, True])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_particle_and_virtual_values_are_refreshed_in_place(precision, parallel):
    model = _model()
    live, stale = _kernels(model, precision, parallel)
    pack = live._pack
    model.mass[:] = np.linspace(0.5, 2.0, model.n)  # in place: the pack holds these arrays
    model.inv_mass[:] = np.where(model.fixed, 0.0, 1.0 / model.mass)
    model.global_damping = 0.7
    model.gravity = np.array([0.0, -2.0, 0.5])
    model.notify_changed(ModelChange.PARTICLES)
    _check(model, live, stale, precision, parallel)
    model.virtual = VirtualParams(creep=(2.0, 0.4, 0.05), relax=(1.0, 0.3, 0.01), c=0.6, eps=0.2, continuous=False)
    model.creep, model.relax = np.array([2.0, 0.4, 0.05]), np.array([1.0, 0.3, 0.01])
    model.notify_changed(ModelChange.VIRTUAL)
    _check(model, live, stale, precision, parallel)
    model.virtual = None  # switched off
    model.notify_changed(ModelChange.VIRTUAL)
    _check(model, live, stale, precision, parallel)
    assert live._pack is pack  # refreshed in place, not rebuilt


def test_the_model_records_what_changed():
    model = _model()
    kern = fast.FastKernel(model, parallel=False)
    pack, rev = kern._pack, model.revision
    model.notify_changed(ModelChange.NONE)  # nothing: no new revision, nothing repacked
    assert model.revision == rev
    kern.forces(_state(model))
    assert kern._pack is pack
    model.set_family_values("bending", k=3.0)
    model.notify_changed(ModelChange.VIRTUAL | ModelChange.PARTICLES)
    assert model.changes_since(rev) == ModelChange.COEFFICIENTS | ModelChange.VIRTUAL | ModelChange.PARTICLES
    mid = model.revision
    model.set_rest(model.lattice(model.rest) * 1.01)
    assert model.changes_since(mid) == ModelChange.REST_LENGTHS
    assert model.changes_since(model.revision) == ModelChange.NONE
    with pytest.raises(ParameterError, match="not built"):
        model.set_family_values("nonexistent", k=1.0)
    assert model.changes_since(mid) == ModelChange.REST_LENGTHS  # a refused edit records nothing


@pytest.mark.parametrize("precision", PRECISIONS)
def test_a_direct_write_reaches_the_kernel_through_notify_changed(precision):
    model = _model()
    live, stale = _kernels(model, precision, False)
    model.springs.c[:] *= 3.0  # not through a method: the writer records it
    model.notify_changed(ModelChange.COEFFICIENTS)
    _check(model, live, stale, precision, False)


def test_a_custom_law_after_a_topology_change_falls_back_to_the_reference():
    from tissue.physics.laws import LinearLaw

    class Soft(LinearLaw):
        name = "soft"
        code = -1

    model = _model()
    integ = make_integrator("symplectic", model, backend="numba")
    params = _params()
    params.families["bending"] = FamilyParams(k=2.0, c=0.1, law=Soft())
    _swap_topology(model, params)
    state = _state(model)
    assert integ._fast.step("symplectic", state, state.copy(), None, 1e-3).status == "fallback"
    a, b = state.copy(), state.copy()
    integ.step(state, a, None, 1e-3)
    make_integrator("symplectic", model, backend="numpy").step(state, b, None, 1e-3)
    assert np.array_equal(a.x, b.x)
    assert np.array_equal(integ.forces(state), compute_forces(model, state))


# ------------------------------------------------------------------ the kinematics input


@pytest.mark.parametrize("scheme", ["explicit", "symplectic", "verlet", "implicit"])
def test_a_kinematics_input_moves_anchors_and_fixed_particles_without_a_repack(scheme):
    """Control.kinematics (rest positions + velocities) is what both backends step with;
    the kernel's pack and the model stay as they were."""
    model = _model()
    state = _state(model)
    rng = np.random.default_rng(3)
    moved = Kinematics(model.rest + 0.05 * rng.standard_normal(model.rest.shape),
                       0.2 * rng.standard_normal(model.rest.shape))  # fmt: skip
    control = Control(kinematics=moved)
    opts = {"cg_rtol": 1e-13} if scheme == "implicit" else {}
    got = make_integrator(scheme, model, backend="numba", **opts)
    ref = make_integrator(scheme, model, backend="numpy", **opts)
    pack, rev, rest = got._fast._pack, model.revision, model.rest.copy()
    a, b = state.copy(), state.copy()
    got.step(state, a, control, 2e-3)
    ref.step(state, b, control, 2e-3)
    tol = 1e-10 if scheme == "implicit" else 1e-12
    assert rel(a.x, b.x) < tol and rel(a.v, b.v) < tol and np.array_equal(a.extending, b.extending)
    f = model.fixed
    assert np.array_equal(a.x[f], moved.rest[f]) and np.array_equal(a.v[f], moved.velocity[f])
    assert got._fast._pack is pack and model.revision == rev and np.array_equal(model.rest, rest)
    plain = state.copy()
    got.step(state, plain, None, 2e-3)  # without it: the model's own kinematics
    assert np.array_equal(plain.x[f], model.rest[f]) and not np.array_equal(plain.x, a.x)
    assert rel(got.forces(state, control), compute_forces(model, state, control)) < 1e-12


def test_set_rest_moves_the_model_kinematics():
    model = _model()
    kin = model.kinematics
    new = model.lattice(model.rest) + 0.1
    r0 = model.revision
    model.set_rest(new, dt=0.5)
    assert model.kinematics is not kin and np.array_equal(model.rest, new.reshape(-1, 3))
    np.testing.assert_allclose(model.anchor_velocity, np.full((model.n, 3), 0.2))
    assert model.changes_since(r0) == ModelChange.REST_LENGTHS
    with pytest.raises(AttributeError):
        model.rest = new.reshape(-1, 3)  # read-only: the kinematics is moved by set_rest


def test_kinematics_are_checked():
    model = _model()
    with pytest.raises(ParameterError, match=r"kinematics.rest: expected an array of shape \(N, 3\)"):
        Kinematics(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ParameterError, match="kinematics.velocity: expected shape"):
        Kinematics(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ParameterError, match="kinematics.velocity: non-finite value at particle 2"):
        Kinematics(np.zeros((4, 3)), np.array([[0, 0, 0], [0, 0, 0], [np.nan, 0, 0], [0, 0, 0]]))
    small = Control(kinematics=Kinematics.at_rest(np.zeros((3, 3))))
    state = _state(model)
    for backend in ("numba", "numpy"):
        integ = make_integrator("symplectic", model, backend=backend)
        out = state.copy()
        with pytest.raises(ParameterError, match=f"control.kinematics: expected {model.n} particles, got 3"):
            integ.step(state, out, small, 1e-3)
    moved = model.kinematics.moved(model.rest + 1.0, dt=2.0)
    np.testing.assert_allclose(moved.velocity, np.full((model.n, 3), 0.5), rtol=1e-12)
    assert np.array_equal(model.kinematics.moved(model.rest).velocity, np.zeros((model.n, 3)))


def test_the_pack_factory_takes_the_fields_in_order():
    from tissue.physics.fast.pack import FIELDS, _new_pack

    assert tuple(inspect.signature(_new_pack.py_func).parameters) == FIELDS
    kern = fast.FastKernel(_model(), parallel=False)
    assert set(kern._arr) == set(FIELDS)
