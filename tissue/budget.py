"""Per-frame work budget of a scene (issue 11: bounded work per request).

One display frame runs ``substeps`` integrator steps on ``particles`` particles; its
simulation-thread time is estimated as::

    work_ms = particles * substeps * COST_NS[integrator] * 1e-6

with ``COST_NS`` the measured cost of one particle-step (ns) of each integrator
(numba backend, heart scene at 32 x 32 and 96 x 96 particles, on the project's shared
2-core machine: symplectic 65-290, explicit 410-720, verlet 640-690, implicit (a
sparse solve per step) 6500; the table rounds the larger figures).
``tests/reliability/test_work_budget.py`` re-measures one and checks the table is
not optimistic. A scene, a parameter patch or a
data file whose estimate exceeds ``FRAME_BUDGET_MS`` is refused with a
:class:`~tissue.errors.SceneError` naming the field, before it is applied.

The estimate is a guard, not a promise: the simulation thread's watchdog
(:attr:`WATCHDOG_MS`) still cuts a frame that runs longer, between substeps.
"""

from __future__ import annotations

from types import MappingProxyType

from tissue.errors import SceneError

__all__ = ["COST_NS", "FRAME_BUDGET_MS", "WATCHDOG_MS", "check_frame_work", "frame_work_ms"]

#: simulation-thread time one display frame may cost (ms): ~3 frames of 60 Hz
FRAME_BUDGET_MS = 50.0
#: a frame running longer than this is cut between substeps (ms)
WATCHDOG_MS = 2.0 * FRAME_BUDGET_MS
#: measured cost of one particle-step by integrator (ns), see the module docstring
COST_NS = MappingProxyType({"explicit": 600.0, "symplectic": 250.0, "verlet": 650.0,
                            "implicit": 6500.0})


def frame_work_ms(particles: int, substeps: int, integrator: str) -> float:
    """Estimated simulation-thread time (ms) of one frame (see the module docstring)."""
    return particles * substeps * COST_NS.get(integrator, max(COST_NS.values())) * 1e-6


def check_frame_work(particles: int, substeps: int, integrator: str, where: str) -> None:
    """Raise SceneError when one frame of this setting would exceed ``FRAME_BUDGET_MS``.

    where: what to name in the message (e.g. ``"params: physics.substeps"``)."""
    ms = frame_work_ms(particles, substeps, integrator)
    if ms > FRAME_BUDGET_MS:
        most = max(1, int(FRAME_BUDGET_MS / frame_work_ms(particles, 1, integrator)))
        hint = (f"at most {most} substeps for this lattice" if most > 1 or
                frame_work_ms(particles, 1, integrator) <= FRAME_BUDGET_MS
                else "a smaller physics lattice")
        raise SceneError(
            f"{where}: {particles} particles x {substeps} substeps with {integrator} is about "
            f"{ms:.0f} ms of simulation per frame, over the {FRAME_BUDGET_MS:.0f} ms budget: "
            f"use {hint}, or a cheaper integrator")
