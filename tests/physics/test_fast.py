"""The compiled (numba) backend equals the NumPy reference (tissue.physics.fast).

Every law, the virtual springs' creep / relaxation branches (and the h3 ramp
near l = 0), spring / virtual / global damping, gravity, fixed particles with
a moving rest lattice, several simultaneous drags (clamped and not), external
forces, and every integrator. Tolerance: 1e-12 relative to the largest value
(the kernels sum in another order, so bitwise equality is not expected);
implicit Euler 1e-10 (both solve the same system by CG to rtol 1e-13).
"""

import math
import threading
import time

import numpy as np
import pytest

from tissue.errors import ParameterError
from tissue.physics import fast
from tissue.physics.fast.springs import BLOCK_BASE, BLOCK_I0, BLOCK_I1, COEF_H, COEF_K, COEF_UNIFORM
from tissue.physics.forces import compute_forces
from tissue.physics.integrators import make_integrator
from tissue.physics.laws import LinearLaw
from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.stability import SimulationDiverged
from tissue.physics.state import Control, DragForce

pytestmark = pytest.mark.skipif(not fast.NUMBA_AVAILABLE, reason="numba not importable")

LAWS = ("linear", "dynamic", "exponential")
SCHEMES = ("explicit", "symplectic", "verlet", "implicit")


def rel(a, b):
    scale = max(np.abs(a).max(), np.abs(b).max(), 1e-300)
    return float(np.abs(a - b).max() / scale)


def random_model(law, seed=0, shape=(7, 6), fixed="corners", virtual=True, damping=True,
                 gravity=(0.0, 0.0, -2.0), eps=0.3, continuous=True, regions=True):
    rng = np.random.default_rng(seed)
    P, Q = shape
    g = np.stack(np.meshgrid(np.arange(P) * 1.0, np.arange(Q) * 0.8, indexing="ij"), -1)
    lat = np.concatenate([g + 0.05 * rng.standard_normal((P, Q, 2)),
                          0.2 * rng.standard_normal((P, Q, 1))], -1)
    h = {"linear": 0.0, "dynamic": 3.0, "exponential": 0.8}[law]
    c = 0.3 if damping else 0.0
    fams = {name: FamilyParams(k=k, c=c * k / 10, law=law, h=h)
            for name, k in (("structural", 10.0), ("shear", 5.0), ("bending", 2.0),
                            ("reinforcing", 3.0))}
    vp = VirtualParams(enabled=virtual, creep=(1.0, 0.5, 0.3), relax=(2.0, 2.0, 0.05),
                       c=0.7 if damping else 0.0, eps=eps, continuous=continuous)
    params = PhysicsParams(families=fams, virtual=vp, mass=rng.uniform(0.5, 2.0, (P, Q)),
                           fixed=fixed, global_damping=0.3 if damping else 0.0, gravity=gravity)
    model = build_model(lat, params)
    for name, sl in model.families.items() if regions else ():  # per-spring stiffness (regions)
        model.set_family_values(name, k=model.springs.k[sl] * rng.uniform(0.5, 1.5, sl.stop - sl.start))
    # a moving rest lattice: anchors and fixed particles have a velocity
    model.set_rest(lat + 0.01 * rng.standard_normal(lat.shape), dt=0.01)
    return model


def random_state(model, seed=1, scale=0.3):
    rng = np.random.default_rng(seed)
    s = model.initial_state()
    s.x += scale * rng.standard_normal(s.x.shape)
    s.v = rng.standard_normal(s.x.shape)
    s.extending = rng.random(model.n) < 0.5
    s.relax_scale[:] = np.where(s.extending, 1.0, rng.uniform(0.3, 3.0, model.n))
    model.apply_fixed(s)
    return s


def drags_for(model, state):
    x = state.x
    free = model.free
    d1 = DragForce.grab(x, x[model.n // 3], 1.5, target=x[model.n // 3] + 2.0, stiffness=30.0,
                        damping=0.5, max_force=5.0, free=free)  # clamped
    d2 = DragForce.grab(x, x[2 * model.n // 3], 1.2, target=x[2 * model.n // 3] - 0.01,
                        stiffness=20.0, damping=0.0, max_force=1e3, free=free)  # not clamped
    return d1, d2


def full_control(model, state, seed=2):
    rng = np.random.default_rng(seed)
    d1, d2 = drags_for(model, state)
    return Control(forces=rng.standard_normal((model.n, 3)), drag=d1, drags=(d2,))


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forces_equal_reference(law, seed):
    model = random_model(law, seed)
    state = random_state(model, seed + 10)
    control = full_control(model, state, seed + 20)
    ref = compute_forces(model, state, control)
    got = fast.compute_forces(model, state, control)
    assert np.isfinite(ref).all()
    assert rel(got, ref) < 1e-12


@pytest.mark.parametrize("continuous", [True, False])
@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_step_equal_reference(law, scheme, continuous):
    model = random_model(law, 3, continuous=continuous)
    state = random_state(model, 4)
    control = full_control(model, state)
    opts = {"cg_rtol": 1e-13} if scheme == "implicit" else {}
    ref = make_integrator(scheme, model, backend="numpy", **opts)
    got = make_integrator(scheme, model, backend="numba", **opts)
    assert ref.backend == "numpy" and got.backend == "numba"
    a, b = state.copy(), state.copy()
    ref.step(state, a, control, 5e-3)
    got.step(state, b, control, 5e-3)
    tol = 1e-10 if scheme == "implicit" else 1e-12
    assert rel(b.x, a.x) < tol and rel(b.v, a.v) < tol
    assert np.array_equal(a.extending, b.extending)
    assert rel(a.relax_scale, b.relax_scale) < tol
    assert a.t == b.t == pytest.approx(5e-3)
    assert got.force_evaluations == ref.force_evaluations


@pytest.mark.parametrize("scheme", SCHEMES)
def test_trajectory_equal_reference(scheme):
    """50 steps of a loaded, dragged model: the two backends stay together."""
    model = random_model("dynamic", 5)
    state = random_state(model, 6, scale=0.1)
    control = full_control(model, state)
    opts = {"cg_rtol": 1e-13} if scheme == "implicit" else {}
    outs = []
    for backend in ("numpy", "numba"):
        integ = make_integrator(scheme, model, backend=backend, **opts)
        a = state.copy()
        for _ in range(50):
            b = a.copy()  # a fresh output buffer (buffer swapping: test_step_ignores_stale_output_buffer)
            integ.step(a, b, control, 2e-3)
            a = b
        outs.append(a)
    assert rel(outs[1].x, outs[0].x) < 1e-10
    assert rel(outs[1].v, outs[0].v) < 1e-9
    assert np.array_equal(outs[0].extending, outs[1].extending)
    assert rel(outs[1].relax_scale, outs[0].relax_scale) < 1e-9
    assert (outs[0].relax_scale != 1.0).any()  # the continuous switch was exercised


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("scheme", ["explicit", "symplectic", "verlet"])
def test_step_ignores_stale_output_buffer(backend, scheme):
    """A step is a function of its input state: swapping two buffers (the usual loop) gives
    the same trajectory as a fresh output buffer every step."""
    model = random_model("dynamic", 5)
    state = random_state(model, 6, scale=0.1)
    control = full_control(model, state)
    integ = make_integrator(scheme, model, backend=backend)
    a, b = state.copy(), state.copy()
    c = state.copy()
    for _ in range(50):
        integ.step(a, b, control, 2e-3)
        a, b = b, a
        out = c.copy()
        integ.step(c, out, control, 2e-3)
        c = out
    assert np.array_equal(a.extending, c.extending)
    assert rel(a.x, c.x) < 1e-13 and rel(a.relax_scale, c.relax_scale) < 1e-13


@pytest.mark.parametrize("virtual,damping", [(True, True), (True, False), (False, True), (False, False)])
def test_virtual_and_damping_switches(virtual, damping):
    model = random_model("linear", 7, virtual=virtual, damping=damping, gravity=(0, 0, 0))
    state = random_state(model, 8)
    for control in (None, Control()):
        assert rel(fast.compute_forces(model, state, control), compute_forces(model, state, control)) < 1e-12


def test_creep_relax_branches_and_ramp():
    """Particles inside the h3 ramp (l < eps), on their anchor (l = 0), extending and shortening."""
    model = random_model("linear", 9, eps=0.5)
    state = model.initial_state()
    rng = np.random.default_rng(0)
    free = model.free_index
    offs = rng.standard_normal((len(free), 3))
    offs /= np.linalg.norm(offs, axis=1)[:, None]
    radii = np.linspace(0.0, 1.0, len(free))  # 0 (on the anchor) .. beyond eps
    state.x[free] = model.rest[free] + radii[:, None] * offs
    state.v[free] = np.where(rng.random(len(free))[:, None] < 0.5, 1.0, -1.0) * offs  # out / in
    model.apply_fixed(state)
    for flag in (True, False):
        state.extending[:] = flag
        assert rel(fast.compute_forces(model, state), compute_forces(model, state)) < 1e-12
    for backend in ("numpy", "numba"):
        integ = make_integrator("symplectic", model, backend=backend)
        out = state.copy()
        integ.step(state, out, None, 1e-3)
        if backend == "numpy":
            ref = out
    assert np.array_equal(out.extending, ref.extending)
    sd = np.einsum("ij,ij->i", ref.v[free] - model.anchor_velocity[free], ref.x[free] - model.rest[free])
    assert np.array_equal(ref.extending[free][sd != 0], sd[sd != 0] > 0)
    assert ref.extending[free].any() and not ref.extending[free].all()


@pytest.mark.parametrize("fixed", ["corners", "border", "none", [0, 5, 17]])
def test_fixed_particles(fixed):
    model = random_model("dynamic", 11, fixed=fixed)
    state = random_state(model, 12)
    control = full_control(model, state)
    for scheme in SCHEMES:
        integ = make_integrator(scheme, model, backend="numba")
        out = state.copy()
        integ.step(state, out, control, 1e-3)
        f = model.fixed
        assert np.array_equal(out.x[f], model.rest[f])
        assert np.array_equal(out.v[f], model.anchor_velocity[f])
    assert rel(fast.compute_forces(model, state, control), compute_forces(model, state, control)) < 1e-12


def test_multiple_drags_sum():
    model = random_model("linear", 13)
    state = random_state(model, 14)
    d1, d2 = drags_for(model, state)
    both = compute_forces(model, state, Control(drags=(d1, d2)))
    separate = compute_forces(model, state, Control(drag=d1)) + compute_forces(model, state, Control(drag=d2))
    none = compute_forces(model, state, None)
    np.testing.assert_allclose(both - none, (separate - 2 * none), atol=1e-12 * np.abs(both).max())
    assert rel(fast.compute_forces(model, state, Control(drags=(d1, d2))), both) < 1e-12
    assert rel(fast.compute_forces(model, state, Control(drag=d2, drags=(d1,))), both) < 1e-12


def test_coincident_particles_no_nan():
    """Zero-length springs (two particles on top of each other) give no force and no NaN."""
    model = random_model("exponential", 15)
    state = random_state(model, 16)
    state.x[8] = state.x[9]
    state.x[model.free_index[3]] = model.rest[model.free_index[3]]  # virtual spring at l = 0
    ref = compute_forces(model, state)
    got = fast.compute_forces(model, state)
    assert np.isfinite(got).all()
    assert rel(got, ref) < 1e-12


def test_parallel_kernel_equals_serial():
    model = random_model("dynamic", 17, shape=(12, 12))
    state = random_state(model, 18)
    control = full_control(model, state)
    ser = fast.FastKernel(model, parallel=False)
    par = fast.FastKernel(model, parallel=True)
    assert rel(par.forces(state, control), ser.forces(state, control)) < 1e-12
    a, b = state.copy(), state.copy()
    ser.step("verlet", state, a, control, 1e-3)
    par.step("verlet", state, b, control, 1e-3)
    assert rel(a.x, b.x) < 1e-12 and rel(a.v, b.v) < 1e-12
    # the private buffers are re-zeroed: a second call gives the same forces
    assert rel(par.forces(state, control), ser.forces(state, control)) < 1e-12


def test_divergence_raises_like_reference():
    model = random_model("linear", 19, damping=False)
    state = random_state(model, 20)
    state.x[model.free_index[0]] = np.inf
    for backend in ("numpy", "numba"):
        integ = make_integrator("explicit", model, backend=backend)
        out = state.copy()
        with pytest.raises(SimulationDiverged, match="non-finite"), np.errstate(invalid="ignore"):
            integ.step(state, out, None, 1e-3)


def test_custom_law_falls_back_to_numpy():
    class Soft(LinearLaw):
        name = "soft"
        code = -1

    model = random_model("linear", 21)
    params = model.params
    params.families["bending"] = FamilyParams(k=2.0, law=Soft())
    custom = build_model(model.lattice(model.rest), params)
    assert make_integrator("symplectic", custom, backend="auto").backend == "numpy"
    with pytest.raises(ParameterError, match="custom"):
        make_integrator("symplectic", custom, backend="numba")
    state = random_state(custom, 22)
    assert rel(fast.compute_forces(custom, state), compute_forces(custom, state)) < 1e-12


def test_backend_names():
    model = random_model("linear", 23)
    assert make_integrator("explicit", model).backend == "numba"  # auto
    assert make_integrator("explicit", model, backend="numpy")._fast is None
    with pytest.raises(ParameterError, match="backend"):
        make_integrator("explicit", model, backend="cuda")
    assert fast.resolve_backend("auto") == "numba"


def test_direct_solver_uses_reference():
    model = random_model("linear", 24)
    state = random_state(model, 25)
    a, b = state.copy(), state.copy()
    make_integrator("implicit", model, backend="numpy", solver="direct").step(state, a, None, 1e-2)
    make_integrator("implicit", model, backend="numba", solver="direct").step(state, b, None, 1e-2)
    assert np.array_equal(a.x, b.x)


# ---------------------------------------------------------------- spring layouts (lattice / pairs)


def test_layout_lattice_for_full_families_pairs_otherwise():
    """Families with every spring built run through the lattice kernel; skipped springs
    (both ends fixed) send that family through the index-pair kernel."""
    corners = fast.FastKernel(random_model("linear", 30))
    blocks, (lo, _hi, _code) = corners.layout()
    assert len(blocks) == 8 and len(lo) == 0  # 4 families x 2 offsets
    assert blocks[:, BLOCK_BASE].min() == 0 and (blocks[:, BLOCK_I1] - blocks[:, BLOCK_I0]).min() > 0
    border = fast.FastKernel(random_model("linear", 30, fixed="border"))
    blocks, (lo, _hi, _code) = border.layout()
    assert len(blocks) == 0 and len(lo) == 4
    # particles 0 and 1 fixed: only the structural spring between them is skipped
    mixed = fast.FastKernel(random_model("linear", 30, fixed=[0, 1]))
    blocks, (lo, _hi, _code) = mixed.layout()
    assert len(lo) == 1 and len(blocks) == 6
    forced = fast.FastKernel(random_model("linear", 30), lattice=False)
    assert len(forced.layout()[0]) == 0
    # the exponential law (an expm1 call per spring) always takes the index-pair kernel
    blocks, (lo, _hi, _code) = fast.FastKernel(random_model("exponential", 30)).layout()
    assert len(blocks) == 0 and len(lo) == 4


@pytest.mark.parametrize("fixed", ["corners", "border", [0, 1]])
@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("lattice", [True, False])
def test_both_layouts_equal_reference(law, fixed, lattice):
    model = random_model(law, 31, fixed=fixed)
    state = random_state(model, 32)
    control = full_control(model, state)
    kern = fast.FastKernel(model, lattice=lattice)
    assert rel(kern.forces(state, control), compute_forces(model, state, control)) < 1e-12
    ref = make_integrator("verlet", model, backend="numpy")
    a, b = state.copy(), state.copy()
    ref.step(state, a, control, 2e-3)
    res = kern.step("verlet", state, b, control, 2e-3)
    assert res.status == fast.StepResult.OK and res.evaluations == 2
    assert rel(b.x, a.x) < 1e-12 and rel(b.v, a.v) < 1e-12
    assert np.array_equal(a.extending, b.extending) and rel(a.relax_scale, b.relax_scale) < 1e-12


@pytest.mark.parametrize("parallel", [False, True])
def test_block_constants_follow_the_coefficients(parallel):
    """A block whose springs share k, c, h reads only rest per spring; per-spring values
    (set_family_values with an array) switch that family's blocks to the per-spring arrays,
    a scalar switches them back; a linear family's h (ignored by its law) never matters.
    Forces and steps equal the reference in every state."""
    model = random_model("dynamic", 37, regions=False)
    fams = {name: FamilyParams(k=k, c=0.1 * k, law="dynamic" if name == "structural" else "linear",
                               h=3.0 if name == "structural" else 9.0)  # h of a linear law: unused
            for name, k in (("structural", 10.0), ("shear", 5.0), ("bending", 2.0), ("reinforcing", 3.0))}
    model = build_model(model.lattice(model.rest), PhysicsParams(families=fams, virtual=VirtualParams(c=0.2)))
    state = random_state(model, 38)
    kern = fast.FastKernel(model, parallel=parallel)
    blocks, _generic = kern.layout()
    assert len(blocks) == 8

    def check(uniform):
        bc = kern.block_coefficients()
        assert bc[:, COEF_UNIFORM].tolist() == uniform
        assert rel(kern.forces(state), compute_forces(model, state)) < 1e-12
        a, b = state.copy(), state.copy()
        make_integrator("symplectic", model, backend="numpy").step(state, a, None, 1e-3)
        assert kern.step("symplectic", state, b, None, 1e-3).status == fast.StepResult.OK
        assert rel(b.x, a.x) < 1e-12 and rel(b.v, a.v) < 1e-12
        return bc

    bc = check([1.0] * 8)
    assert bc[:2, COEF_K:COEF_H + 1].tolist() == [[10.0, 1.0, 3.0]] * 2  # structural: dynamic, its h
    assert bc[2:, COEF_H].tolist() == [0.0] * 6  # linear blocks: h 0 whatever the array holds
    sl = model.families["shear"]
    model.set_family_values("shear", k=np.linspace(4.0, 6.0, sl.stop - sl.start))
    check([1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0])
    model.set_family_values("shear", k=5.5)
    assert check([1.0] * 8)[2, COEF_K] == 5.5
    model.set_rest(model.lattice(model.rest) * 1.01)  # a new rest state: constants kept, rest read
    check([1.0] * 8)


@pytest.mark.parametrize("shape", [(1, 6), (6, 1), (2, 2), (3, 3), (2, 9)])
def test_thin_and_tiny_lattices(shape):
    """Lattices with fewer rows / columns than a family's offsets: empty blocks are left out."""
    model = random_model("dynamic", 33, shape=shape, fixed="none")
    state = random_state(model, 34)
    assert rel(fast.compute_forces(model, state), compute_forces(model, state)) < 1e-12
    for scheme in ("explicit", "symplectic"):
        a, b = state.copy(), state.copy()
        make_integrator(scheme, model, backend="numpy").step(state, a, None, 1e-3)
        make_integrator(scheme, model, backend="numba").step(state, b, None, 1e-3)
        assert rel(b.x, a.x) < 1e-12 and rel(b.v, a.v) < 1e-12


def test_parallel_lattice_and_pairs_equal_serial():
    model = random_model("dynamic", 35, shape=(13, 11), fixed=[0, 1])  # mixed layout, odd bands
    state = random_state(model, 36)
    control = full_control(model, state)
    ser = fast.FastKernel(model, parallel=False)
    for lattice in (True, False):
        par = fast.FastKernel(model, parallel=True, lattice=lattice)
        for _ in range(2):  # the private buffers are re-zeroed between calls
            assert rel(par.forces(state, control), ser.forces(state, control)) < 1e-12


@pytest.mark.parametrize("bands", [2, 3])
@pytest.mark.parametrize("scheme", ["explicit", "symplectic", "verlet"])
def test_banded_parallel_step_equals_serial(monkeypatch, scheme, bands):
    """The parallel step in one region (tissue.physics.fast.banded): each band integrates its
    interior rows, the rows around the boundaries after the region. Same result as serial
    with drags in two bands, external forces, fixed corners, also in place (output = input);
    a NaN in a band's interior or on a boundary row is counted as serial counts it."""
    monkeypatch.setenv("TISSUE_THREADS", str(bands))  # k bands (prange over k, whatever the cores)
    model = random_model("dynamic", 41, shape=(6 * bands + 1, 9))
    state = random_state(model, 42)
    control = full_control(model, state)
    ser = fast.FastKernel(model, parallel=False)
    par = fast.FastKernel(model)
    assert par.parallel and par._buf.shape[0] == bands - 1 and par._banded()
    a, b = state.copy(), state.copy()
    for _ in range(2):  # the accumulators are zero again after a step
        assert ser.step(scheme, state, a, control, 1e-3).status == "ok"
        assert par.step(scheme, state, b, control, 1e-3).status == "ok"
        assert rel(a.x, b.x) < 1e-12 and rel(a.v, b.v) < 1e-12
        assert (a.extending == b.extending).all() and rel(a.relax_scale, b.relax_scale) < 1e-12
    inplace = state.copy()
    par.step(scheme, inplace, inplace, control, 1e-3)
    assert rel(a.x, inplace.x) < 1e-12 and rel(a.v, inplace.v) < 1e-12
    Q = model.shape[1]
    for row in (2, 6):  # band 0's interior (rows 0..3); around the first boundary (rows 4..7)
        bad = state.copy()
        bad.v[row * Q + 4] = np.nan
        got = par.step(scheme, bad, bad.copy(), None, 1e-3)
        want = ser.step(scheme, bad, bad.copy(), None, 1e-3)
        assert got.status == "nonfinite" and (got.first_bad, got.bad_count) == (want.first_bad, want.bad_count)


def test_banded_step_in_float32(monkeypatch):
    """The float32 spring path through the banded step: as its serial kernel, to float32
    rounding (the bands sum in another order)."""
    monkeypatch.setenv("TISSUE_THREADS", "2")
    model = random_model("dynamic", 45, shape=(16, 10))
    state = random_state(model, 46)
    control = full_control(model, state)
    ser = fast.FastKernel(model, parallel=False, precision="float32")
    par = fast.FastKernel(model, precision="float32")
    assert par.parallel and par._banded()
    a, b = state.copy(), state.copy()
    ser.step("symplectic", state, a, control, 1e-3)
    par.step("symplectic", state, b, control, 1e-3)
    assert rel(a.x, b.x) < 1e-6 and rel(a.v, b.v) < 1e-5


def test_banded_step_needs_lattice_blocks_and_interior_rows(monkeypatch):
    """Bands thinner than 2 reach + 1 rows, or springs outside the lattice blocks (the
    exponential law's index pairs): the two-region parallel passes, same result."""
    monkeypatch.setenv("TISSUE_THREADS", "2")
    for law, shape in (("dynamic", (9, 8)), ("exponential", (14, 8))):
        model = random_model(law, 43, shape=shape)
        state = random_state(model, 44)
        par = fast.FastKernel(model)
        assert par.parallel and not par._banded()
        a, b = state.copy(), state.copy()
        fast.FastKernel(model, parallel=False).step("symplectic", state, a, None, 1e-3)
        par.step("symplectic", state, b, None, 1e-3)
        assert rel(a.x, b.x) < 1e-12 and rel(a.v, b.v) < 1e-12


def test_state_at_rest_and_other_memory_layouts():
    """Every virtual spring at l = 0 (the initial state) gives no NaN; Fortran-ordered or
    sliced arrays (not C-contiguous) go through the NumPy reference with the same result."""
    model = random_model("linear", 37)
    rest = model.initial_state()
    f = fast.compute_forces(model, rest)
    assert np.isfinite(f).all() and rel(f, compute_forces(model, rest)) < 1e-12
    state = random_state(model, 38)
    odd = state.copy()
    odd.x = np.asfortranarray(state.x)
    odd.v = np.concatenate([state.v, state.v], axis=1)[:, :3]  # a strided view
    assert not odd.x.flags.c_contiguous and not odd.v.flags.c_contiguous
    kern = fast.FastKernel(model)
    assert rel(kern.forces(odd), compute_forces(model, state)) < 1e-12
    res = kern.step("symplectic", odd, odd.copy(), None, 1e-3)
    assert res.status == fast.StepResult.FALLBACK  # not handled: the caller's reference
    a, b = state.copy(), state.copy()
    make_integrator("symplectic", model, backend="numpy").step(state, a, None, 1e-3)
    make_integrator("symplectic", model, backend="numba").step(odd, b, None, 1e-3)
    assert rel(b.x, a.x) < 1e-12


def test_interrupted_call_leaves_no_partial_forces():
    """A bad control (wrong force shape) raises after the spring pass: the next call starts from zero."""
    model = random_model("linear", 39)
    state = random_state(model, 40)
    kern = fast.FastKernel(model)
    with pytest.raises(ParameterError, match="control.forces"):
        kern.forces(state, Control(forces=np.zeros((3, 3))))
    assert rel(kern.forces(state), compute_forces(model, state)) < 1e-12


# ------------------------------------------------- the seam: status from the kernel, handled by the integrator


def _diverging(seed=19):
    model = random_model("linear", seed, damping=False)
    state = random_state(model, seed + 1)
    state.x[model.free_index[3]] = np.inf
    return model, state


@pytest.mark.parametrize("scheme", ["explicit", "symplectic", "verlet"])
def test_one_divergence_message_for_both_backends(scheme):
    model, state = _diverging()
    msgs = {}
    for backend in ("numpy", "numba"):
        integ = make_integrator(scheme, model, backend=backend)
        with pytest.raises(SimulationDiverged) as err, np.errstate(invalid="ignore", over="ignore"):
            integ.step(state, state.copy(), None, 1e-3)
        msgs[backend] = str(err.value)
    assert msgs["numba"] == msgs["numpy"]
    assert "non-finite values (first particle " in msgs["numba"]


def test_kernel_reports_status_and_leaves_time_to_the_caller():
    model, state = _diverging()
    kern = fast.FastKernel(model)
    out = state.copy()
    with np.errstate(invalid="ignore", over="ignore"):
        res = kern.step("symplectic", state, out, None, 1e-3)
    assert res.status == fast.StepResult.NONFINITE
    bad = np.nonzero(~(np.isfinite(out.x).all(1) & np.isfinite(out.v).all(1)))[0]
    assert model.free_index[3] in bad  # (the inf spreads to its spring neighbours)
    assert res.first_bad == bad[0] and res.bad_count == len(bad) and res.evaluations == 1
    res = kern.step("implicit", state, out, None, 1e-3)  # implicit has its own entry point
    assert res.status == fast.StepResult.FALLBACK and "implicit" in res.reason
    good = random_state(model, 20)
    out = good.copy()
    out.t = 7.0
    res = kern.implicit_step(good, out, None, 1e-3, cg_rtol=1e-10, cg_maxiter=None)
    assert res.status == fast.StepResult.OK and res.iterations > 0 and res.evaluations == 1
    assert out.t == 7.0 and np.isfinite(out.x).all()


def test_cg_failure_falls_back_like_the_reference():
    """cg_maxiter=1 cannot converge: the kernel says FALLBACK and the integrator runs the
    reference (whose own CG fails too and solves directly): the reference's state."""
    model = random_model("dynamic", 41)
    state = random_state(model, 42)
    control = full_control(model, state)
    kern = fast.FastKernel(model)
    res = kern.implicit_step(state, state.copy(), control, 5e-3, cg_rtol=1e-13, cg_maxiter=1)
    assert res.status == fast.StepResult.FALLBACK and "CG" in res.reason
    opts = {"cg_rtol": 1e-13, "cg_maxiter": 1}
    a, b = state.copy(), state.copy()
    make_integrator("implicit", model, backend="numpy", **opts).step(state, a, control, 5e-3)
    got = make_integrator("implicit", model, backend="numba", **opts)
    got.step(state, b, control, 5e-3)
    assert got.backend == "numba"
    assert rel(b.x, a.x) < 1e-12 and rel(b.v, a.v) < 1e-12 and b.t == a.t
    assert np.array_equal(a.extending, b.extending)


def test_warmup_compiles_the_banded_step(monkeypatch):
    """fast.warmup() (the bench's and the accuracy front's first call) also runs the banded
    parallel step, in both precisions: the first trial step of a session would otherwise
    compile it (~6 s on a fresh install, measured)."""
    from tissue.jit import num_threads
    from tissue.physics.fast import kernel as kernel_module

    calls = []
    real = kernel_module._banded_step

    def spy(*args):
        calls.append("float32" if "float32" in str(args[0]._type) else "float64")  # the pack's precision
        return real(*args)

    monkeypatch.setattr(kernel_module, "_banded_step", spy)
    fast.warmup()
    if num_threads() > 1:
        assert set(calls) == {"float64", "float32"}


# ------------------------------------------------------------------ a frame's substeps in one call
# Integrator.steps (what the frame loop runs) against as many calls of Integrator.step: bit
# for bit the same states, times and force counts on every scheme and backend; the watchdog's
# deadline stops it between steps; a step that goes non-finite raises what step raises.

BACKENDS = ("numpy", "numba", "numba-fused")
COUNT = 7  # odd: the newest state is the second buffer


def _integrator(scheme, model, backend, a, b):
    """``backend`` "numba-fused": the compiled kernel with its fused serial substeps ready
    (a kernel otherwise steps a stage at a time until they are: tissue.physics.fast.serial)."""
    integ = make_integrator(scheme, model, backend=backend.removesuffix("-fused"))
    if backend.endswith("-fused"):  # the explicit schemes' (implicit Euler has no fused step)
        assert integ._fast.compile_fused(scheme, a, b) == (scheme != "implicit")
    return integ


def _assert_same_state(x, y):
    """Two States equal bit for bit: positions, velocities, direction flags, relax scales, time."""
    for name in ("x", "v", "extending", "relax_scale"):
        np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
    assert x.t == y.t


def _each(integ, a, b, control, dt, count):
    for _ in range(count):
        integ.step(a, b, control, dt)
        a, b = b, a
    return a


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_steps_equal_as_many_steps_bit_for_bit(backend, scheme):
    model = random_model("dynamic", 3)
    start = random_state(model, 4, scale=0.05)
    control = full_control(model, start)
    runs = []
    for batch in (True, False):
        a, b = start.copy(), start.copy()
        integ = _integrator(scheme, model, backend, a, b)
        if batch:
            done, newest, other = integ.steps(a, b, control, 1e-3, COUNT)
            assert done == COUNT and newest is b and other is a
        else:
            newest = _each(integ, a, b, control, 1e-3, COUNT)
        runs.append((newest, integ.force_evaluations))
    (x, ex), (y, ey) = runs
    _assert_same_state(x, y)
    assert ex == ey > 0


@pytest.mark.parametrize("scheme", ("symplectic", "verlet"))
def test_fused_substeps_in_chunks_before_a_deadline_equal_one_call(scheme):
    """Before a deadline the fused substeps go in calls of the steps that fit by the last
    call's time per step: 3 steps, then the 4 left (the states swap after an odd count)."""
    model = random_model("dynamic", 3)
    start = random_state(model, 4, scale=0.05)
    control = full_control(model, start)
    runs = []
    for chunked in (False, True):
        a, b = start.copy(), start.copy()
        integ = _integrator(scheme, model, "numba-fused", a, b)
        assert not integ._fast.parallel
        deadline = math.inf
        if chunked:
            deadline = time.perf_counter() + 600.0
            integ._fast._step_s = 170.0  # as if a step took 170 s: the first call takes 3
        done, newest, _ = integ.steps(a, b, control, 1e-3, COUNT, deadline=deadline)
        assert done == COUNT
        runs.append(newest)
    _assert_same_state(*runs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_passed_deadline_stops_after_one_step(backend):
    model = random_model("linear", 5)
    s = random_state(model, 6, scale=0.05)
    integ = _integrator("symplectic", model, backend, s, s.copy())
    done, newest, _ = integ.steps(s, s.copy(), None, 1e-3, 16, deadline=0.0)
    assert done == 1 and newest.t == pytest.approx(s.t + 1e-3)
    assert integ.steps(s, s.copy(), None, 1e-3, 0)[0] == 0
    with pytest.raises(Exception, match="dt"):
        integ.steps(s, s.copy(), None, math.nan, 3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_step_that_goes_non_finite_raises_what_step_raises(backend):
    model = random_model("linear", 19, damping=False)
    start = random_state(model, 20)
    errors = []
    for batch in (True, False):
        a, b = start.copy(), start.copy()
        integ = _integrator("explicit", model, backend, a, b)
        with pytest.raises(SimulationDiverged) as err, np.errstate(all="ignore"):
            if batch:
                integ.steps(a, b, None, 10.0, 50)  # far past the stable dt: blows up
            else:
                _each(integ, a, b, None, 10.0, 50)
        errors.append((str(err.value), err.value.t))
    assert errors[0] == errors[1] and "non-finite" in errors[0][0]


def test_the_fused_compile_runs_once_per_pack_type_and_a_failure_keeps_the_stages(caplog):
    from tissue.physics.fast.fused import FusedCompile

    record, calls, done = FusedCompile(), [], threading.Event()

    def compile_it(tag):
        calls.append(tag)
        done.set()
        if tag == "bad":
            raise RuntimeError("no code")

    for _ in range(3):
        record.start("type-a", lambda: compile_it("a"))
    assert done.wait(10) and calls == ["a"]
    done.clear()
    record.start("type-b", lambda: compile_it("bad"))
    assert done.wait(10)
    deadline = time.perf_counter() + 10
    while "compiling the fused substeps failed" not in caplog.text and time.perf_counter() < deadline:
        time.sleep(0.01)
    assert "compiling the fused substeps failed" in caplog.text and calls == ["a", "bad"]
    assert not FusedCompile.ready("type-c")


def test_waiting_for_the_fused_compiles_is_bounded_and_says_whether_they_ended():
    from tissue.physics.fast.fused import FusedCompile

    record, release = FusedCompile(), threading.Event()
    assert record.wait(0.0)  # none started
    record.start("slow", lambda: release.wait(30))
    t0 = time.perf_counter()
    assert not record.wait(0.2)  # still compiling: the wait ends at its bound
    assert time.perf_counter() - t0 < 5
    release.set()
    assert record.wait(10)
