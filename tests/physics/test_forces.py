"""The force sum: forces = -grad energy, Jacobians = finite differences, internal balance."""

import numpy as np
import pytest

from tissue.physics.forces import (
    compute_forces,
    force_jacobians,
    potential_energy,
    residual,
    spring_forces,
)
from tissue.physics.model import build_model
from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
from tissue.physics.state import Control, DragForce, State

from .conftest import e2_virtual, lattice, random_state


def _control(model, clamped):
    rng = np.random.default_rng(5)
    f = rng.standard_normal((model.n, 3))
    drag = DragForce.grab(model.rest, model.rest[6] + 0.1, radius=1.5, target=model.rest[6] + [0.5, 0.2, 1.0],
                          stiffness=4.0, damping=0.0, max_force=0.5 if clamped else 1e9, free=model.free)  # fmt: skip
    return Control(forces=f, drag=drag)


@pytest.mark.parametrize("clamped", [False, True])
def test_forces_are_minus_the_energy_gradient(make_model, clamped):
    """All conservative terms: every law, virtual springs (both branches, scaled), loads, gravity, drag."""
    model = make_model(damping=False, gravity=(0.0, -1.0, -9.81), mass=1.3)
    s = random_state(model, dv=0.0)
    ctrl = _control(model, clamped)
    F = compute_forces(model, s, ctrl)
    e = 1e-6
    grad = np.zeros_like(s.x)
    t = s.copy()
    for i in range(model.n):
        for c in range(3):
            t.x[:] = s.x
            t.x[i, c] += e
            up = potential_energy(model, t, ctrl)
            t.x[i, c] -= 2 * e
            grad[i, c] = (up - potential_energy(model, t, ctrl)) / (2 * e)
    np.testing.assert_allclose(F, -grad, rtol=1e-6, atol=1e-6 * np.abs(F).max())


def test_jacobians_equal_finite_differences(make_model):
    """dF/dx (with the damping's geometric term) and dF/dv of the full force, v != 0."""
    model = make_model(damping=True)
    s = random_state(model)
    rng = np.random.default_rng(3)
    drag = DragForce.grab(model.rest, model.rest[7], radius=1.2, target=model.rest[7] + 1.0, stiffness=3.0,
                          damping=0.7, max_force=1.0)  # fmt: skip
    ctrl = Control(forces=rng.standard_normal((model.n, 3)), drag=drag)
    Kx, Cv = force_jacobians(model, s, ctrl, geometric_damping=True)
    Kx, Cv = Kx.toarray(), Cv.toarray()
    e = 1e-6
    fdx = np.zeros_like(Kx)
    fdv = np.zeros_like(Cv)
    t = s.copy()
    for j in range(3 * model.n):
        i, c = divmod(j, 3)
        for arr, out in (("x", fdx), ("v", fdv)):
            t.copy_from(s)
            getattr(t, arr)[i, c] += e
            fp = compute_forces(model, t, ctrl).reshape(-1)
            getattr(t, arr)[i, c] -= 2 * e
            out[:, j] = (fp - compute_forces(model, t, ctrl).reshape(-1)) / (2 * e)
    scale = np.abs(fdx).max()
    np.testing.assert_allclose(Kx, fdx, atol=2e-6 * scale)
    np.testing.assert_allclose(Cv, fdv, atol=2e-6 * np.abs(fdv).max())
    # Kx alone (a grab's stiffness): the same Kx, no Cv assembled
    Kx_only, none = force_jacobians(model, s, ctrl, geometric_damping=True, velocity=False)
    assert none is None
    np.testing.assert_array_equal(Kx_only.toarray(), Kx)
    # Baraff-Witkin form (no geometric damping term) is exact at zero velocity and symmetric
    s0 = s.copy()
    s0.v[:] = 0.0
    K0, _ = force_jacobians(model, s0, ctrl)
    K0 = K0.toarray()
    np.testing.assert_allclose(K0, K0.T, atol=1e-12 * np.abs(K0).max())
    # the definite variant: -K is positive semi-definite
    Kd, _ = force_jacobians(model, s, None, definite=True)
    assert np.linalg.eigvalsh(-Kd.toarray()).min() > -1e-9


def test_internal_forces_balance(make_model):
    """No fixed particles, no virtual springs, no global damping: sum of forces = 0 (momentum)."""
    model = make_model(fixed="none", virtual=False, global_damping=0.0)
    s = random_state(model)
    F = compute_forces(model, s)
    assert np.abs(F.sum(axis=0)).max() < 1e-12 * np.abs(F).max()
    # and torque (central forces, radial damping)
    torque = np.cross(s.x, F).sum(axis=0)
    assert np.abs(torque).max() < 1e-11 * np.abs(np.cross(s.x, F)).max()


def test_bincount_scatter_equals_incidence_scatter(make_model):
    model = make_model()
    s = random_state(model)
    sp_ = model.springs
    a = spring_forces(s.x, s.v, sp_.pairs, sp_.rest, sp_.k, sp_.c, sp_.h, sp_.segments, np.zeros((model.n, 3)),
                      model.incidence)  # fmt: skip
    b = spring_forces(s.x, s.v, sp_.pairs, sp_.rest, sp_.k, sp_.c, sp_.h, sp_.segments, np.zeros((model.n, 3)))
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(a).max())


def test_coincident_particles_and_zero_length_springs_give_no_nan():
    lat = lattice(3, 3, noise=0.0)
    lat[1, 1] = lat[1, 2]  # a zero rest-length spring
    fams = {n: FamilyParams(k=1.0, c=0.5, law=law, h=1.0) for n, law in
            (("structural", "linear"), ("shear", "dynamic"), ("bending", "exponential"))}  # fmt: skip
    model = build_model(lat, PhysicsParams(families=fams, virtual=e2_virtual(), fixed="none"))
    s = model.initial_state()
    s.v[:] = 1.0
    F = compute_forces(model, s)
    assert np.isfinite(F).all()
    Kx, Cv = force_jacobians(model, s, geometric_damping=True)
    assert np.isfinite(Kx.data).all() and np.isfinite(Cv.data).all()
    # virtual spring exactly on its anchor: zero force
    assert np.allclose(compute_forces(model, State.at_rest(model.rest)), 0.0)


def test_drag_force_clamp_and_weights():
    model = build_model(lattice(4, 4), PhysicsParams(fixed="none", virtual=VirtualParams(enabled=False),
                                                    families={}))  # fmt: skip
    s = model.initial_state()
    target = model.rest[5] + [0.0, 0.0, 100.0]
    drag = DragForce.grab(model.rest, model.rest[5], radius=1.5, target=target, stiffness=10.0, damping=0.0,
                          max_force=3.0)  # fmt: skip
    assert drag.indices[np.argmax(drag.weights)] == 5
    assert drag.weights.sum() == pytest.approx(1.0)
    F = compute_forces(model, s, Control(drag=drag))
    assert np.linalg.norm(F.sum(axis=0)) == pytest.approx(3.0)  # total = max_force (all clamped, same direction)
    soft = DragForce.grab(model.rest, model.rest[5], radius=0.0, target=model.rest[5] + [0, 0, 0.1],
                          stiffness=10.0, max_force=3.0)  # fmt: skip
    F = compute_forces(model, s, Control(drag=soft))
    np.testing.assert_allclose(F[5], [0, 0, 1.0])  # unclamped: k * offset on the one particle


def test_residual_is_over_free_particles_only(make_model):
    model = make_model()
    s = random_state(model)
    F = compute_forces(model, s)
    assert residual(model, s) == pytest.approx(np.linalg.norm(F[model.free], axis=1).max())
    F[model.free] = 0.0  # only fixed particles loaded -> zero residual
    assert residual(model, s, forces=F) == 0.0


def test_virtual_branch_and_scale_in_force(make_model):
    model = make_model(P=3, Q=3, continuous=False)
    s = model.initial_state()
    s.x[4] += [0.0, 0.0, 0.5]  # offset 0.5 > eps
    s.extending[:] = True
    fc = compute_forces(model, s)[4]
    s.extending[4] = False
    fr = compute_forces(model, s)[4]
    s.relax_scale[4] = 0.5
    fr2 = compute_forces(model, s)[4]
    vc = np.polyval([1.0, 0.5, 0.3], 0.5)  # creep (h1, h2, h3) at l = 0.5
    vr = np.polyval([2.0, 0.8, 0.1], 0.5)
    assert fr[2] - fc[2] == pytest.approx(-(vr - vc))
    assert fr2[2] - fc[2] == pytest.approx(-(0.5 * vr - vc))
