"""A frame's read-outs of the state in one pass over the particles.

Every interactive frame reads the same few numbers off the state: the equilibrium residual
``max_free |F_i|`` (force units), the kinetic energy ``sum_free m_i |v_i|^2 / 2``
(force*length) and the largest deviation from the rest lattice ``max_i,c |x_ic - rest_ic|``
(length), with whether every position and velocity is finite; and for each drag its total
force and where its grabbed point is (:func:`drag_reading`). As NumPy expressions these are
~10 array calls and their temporaries; compiled, one loop of ~2 us that holds the GIL
(:data:`tissue.jit.JIT_HELD`). The heart's interactive frame went 617 -> 466 us of CPU with
them (docs/bench_read_outs.json). The NumPy reference of each is :func:`tissue.physics.forces.residual`,
:func:`tissue.physics.forces.kinetic_energy` and ``np.abs(x - rest).max()``
(tests/physics/test_measures.py compares them); without numba that reference runs here.
A drag's reading is :func:`tissue.physics.forces.drag_total` and its grab's anchor.
"""

from __future__ import annotations

import math

import numpy as np

from tissue.jit import JIT_HELD, NUMBA_AVAILABLE, njit
from tissue.physics.fast.particles import drag_term

__all__ = ["deviation", "drag_reading", "frame_measures"]

_NO_FORCES = np.zeros((0, 3))


def frame_measures(model, state, forces: np.ndarray | None) -> tuple[float, float, float]:
    """``(residual, kinetic_energy, deviation)`` of ``state`` (a State) for ``model``.

    forces: (N, 3) float64, the total force on the state (the residual is then
    ``max_free |F_i|``, force units, NaN when a free particle's force is NaN), or None
    (residual 0.0). kinetic_energy: ``sum_free m_i |v_i|^2 / 2`` (force*length).
    deviation: :func:`deviation` (length; NaN when a position or velocity is not finite).
    """
    x, v, rest = state.x, state.v, model.rest
    if NUMBA_AVAILABLE:
        f = _NO_FORCES if forces is None else np.ascontiguousarray(forces, dtype=np.float64)
        return _measures(x, v, rest, f, model.mass, model.free)
    from tissue.physics import forces as F

    residual = 0.0 if forces is None else F.residual(model, state, forces=forces)
    return residual, F.kinetic_energy(model, state), deviation(model, state)


def deviation(model, state) -> float:
    """``max_i,c |x_ic - rest_ic|`` (length) over every particle; NaN when any position or
    velocity of ``state`` is not finite (so ``deviation < bound`` is False for a state that
    diverged)."""
    if NUMBA_AVAILABLE:
        return _measures(state.x, state.v, model.rest, _NO_FORCES, model.mass, model.free)[2]
    if not (np.isfinite(state.x).all() and np.isfinite(state.v).all()):
        return math.nan
    return float(np.abs(state.x - model.rest).max(initial=0.0))


def drag_reading(x: np.ndarray, v: np.ndarray, drag) -> tuple[np.ndarray, np.ndarray]:
    """``(force, anchor)`` of one drag (a :class:`tissue.physics.state.DragForce`) at
    positions x and velocities v, (N, 3) float64: force (3,) float64, the drag's total
    ``sum_q f_q`` (force units; :func:`tissue.physics.forces.drag_total`); anchor (3,)
    float64, the grabbed material point ``sum_q w_q (x_q - offset_q)`` (length)."""
    target = np.asarray(drag.target, dtype=np.float64)
    if NUMBA_AVAILABLE:
        force, anchor = np.empty(3), np.empty(3)
        _drag_reading(x, v, drag.indices, drag.weights, drag.offsets, target, float(drag.stiffness),
                      float(drag.damping), float(drag.max_force), force, anchor)
        return force, anchor
    from tissue.physics import forces as F

    force = F.drag_total(x, v, drag.indices, drag.weights, drag.offsets, target, drag.stiffness,
                         drag.damping, drag.max_force)
    return force, drag.weights @ (x[drag.indices] - drag.offsets)


@njit(**JIT_HELD)
def _drag_reading(x, v, indices, weights, offsets, target, stiffness, damping, max_force, force,
                  anchor):  # pragma: no cover - compiled
    """Writes :func:`drag_reading`'s force and anchor (3,) float64: the sum of the drag pass's
    terms (:func:`tissue.physics.fast.particles.drag_term`) and ``sum_q w_q (x_q - off_q)``."""
    force[:] = 0.0
    anchor[:] = 0.0
    for q in range(indices.shape[0]):
        i, w = indices[q], weights[q]
        f0, f1, f2 = drag_term(x, v, i, target, offsets[q], stiffness, damping, max_force, w)
        force[0] += f0
        force[1] += f1
        force[2] += f2
        for c in range(3):
            anchor[c] += w * (x[i, c] - offsets[q, c])


@njit(**JIT_HELD)
def _measures(x, v, rest, forces, mass, free):  # pragma: no cover - compiled
    """x, v, rest (N, 3) float64; forces (N, 3) or (0, 3) float64; mass (N,) float64; free
    (N,) bool -> (residual, kinetic energy, deviation), as in :func:`frame_measures`."""
    res2, ke, dev, finite = 0.0, 0.0, 0.0, True
    with_forces = forces.shape[0] == x.shape[0]
    for i in range(x.shape[0]):
        vv = 0.0
        for c in range(3):
            xi, vi = x[i, c], v[i, c]
            if not (math.isfinite(xi) and math.isfinite(vi)):
                finite = False
            d = abs(xi - rest[i, c])
            if d > dev:
                dev = d
            vv += vi * vi
        if free[i]:
            ke += mass[i] * vv
            if with_forces:
                q = forces[i, 0] * forces[i, 0] + forces[i, 1] * forces[i, 1] + forces[i, 2] * forces[i, 2]
                if q > res2 or q != q:  # NaN sticks, as in NumPy's max
                    res2 = q
    return math.sqrt(res2), 0.5 * ke, dev if finite else math.nan
