"""The interactive work policy: what one display frame may cost, in one place.

A frame asks for ``substeps`` integrator steps on ``particles`` particles. Three mechanisms
bound what it costs the simulation thread, and together they decide what is accepted:

1. **Scheduled** (:class:`tissue.stepping.frame_budget.FrameBudget`): a frame whose steps do not fit
   the physics budget (25 ms) runs fewer steps, each as long as the stability guard
   allows, and slower than real time when the guard caps dt; the frame record's message
   says so (substeps run, dt, model speed). Any ``substeps`` count is therefore accepted
   for interactive use: it sets the model time per frame, not the frame's cost.
2. **Cut** (the simulation's watchdog, :data:`WATCHDOG_MS`): a frame still running after
   ``WATCHDOG_MS`` (a load spike, a first frame planned on the estimate) stops between
   steps, with a message.
3. **Refused**: what neither can bound, i.e. ONE step estimated over ``WATCHDOG_MS`` (the
   watchdog cuts only between steps), e.g. implicit Euler on a 256 x 256 lattice. A scene,
   a parameter patch, a data file or an automatic step choice like that gets a
   :class:`~tissue.errors.SceneError` naming ``physics.lattice`` / ``physics.integrator``
   before anything is applied.

The estimate of one step (ms)::

    step_ms = particles * cost_ns(integrator, particles) * 1e-6
    cost_ns = COST_NS[integrator]                       (explicit schemes)
    cost_ns = COST_NS["implicit"] * max(1, side / 64)   (implicit: CG iterations grow with
                                                         the lattice side = sqrt(particles))

``COST_NS``: ns per particle-step measured on an IDLE machine (the project's 2-core Xeon,
heart scene at 32..256 squared, numba kernel, the fastest of ~200 steps: symplectic and
explicit 38-52, Verlet 73-101, implicit 640 / 820 / 920 / 2410 at N = 32 / 96 / 128 / 256).
They are lower bounds on purpose: the refusal must never refuse a scene that an idle
machine runs; on a loaded machine a step costs more, which the frame budget measures and
schedules (it plans on measured step times; the table is only its first frame's guess).
``python -m tissue_tools.bench.step_cost`` re-measures them (``tissue bench`` part
``step_cost`` prints measured beside table).
"""

from __future__ import annotations

import math
from types import MappingProxyType

from tissue.errors import SceneError

__all__ = ["COST_NS", "WATCHDOG_MS", "check_step_work", "cost_ns", "frame_work_ms", "step_ms"]

#: a frame running longer than this is cut between steps (ms); one step over it is refused
WATCHDOG_MS = 100.0
#: measured ns per particle-step by integrator on an idle machine (lower bounds, module doc)
COST_NS = MappingProxyType({"explicit": 38.0, "symplectic": 38.0, "verlet": 73.0,
                            "implicit": 600.0})
#: lattice side from which the implicit cost per particle grows with the side
IMPLICIT_SIDE = 64.0


def cost_ns(integrator: str, particles: int) -> float:
    """Estimated ns per particle-step (see the module docstring); an unknown integrator
    gets the dearest explicit one's figure."""
    if integrator == "implicit":
        return COST_NS["implicit"] * max(1.0, math.sqrt(max(particles, 1)) / IMPLICIT_SIDE)
    return COST_NS.get(integrator, COST_NS["verlet"])


def step_ms(particles: int, integrator: str) -> float:
    """Estimated simulation-thread time (ms) of ONE step (an idle machine's; module doc)."""
    return particles * cost_ns(integrator, particles) * 1e-6


def frame_work_ms(particles: int, substeps: int, integrator: str) -> float:
    """Estimated time (ms) of a frame that runs all ``substeps`` (before the frame budget)."""
    return substeps * step_ms(particles, integrator)


def _largest_side(integrator: str) -> int:
    """The largest square lattice side whose one step fits ``WATCHDOG_MS``."""
    side = 2
    while step_ms((side + 1) ** 2, integrator) <= WATCHDOG_MS and side < 4096:
        side += 1
    return side


def check_step_work(shape: tuple[int, int], integrator: str, where: str) -> None:
    """Raise SceneError when ONE step of ``integrator`` on a ``shape`` (P, Q) lattice is
    estimated over :data:`WATCHDOG_MS`: no frame budget or watchdog can bound it.

    where: what to name first in the message (e.g. ``"params"``, ``"scene"``)."""
    particles = int(shape[0]) * int(shape[1])
    ms = step_ms(particles, integrator)
    if ms <= WATCHDOG_MS:
        return
    others = [n for n in COST_NS if step_ms(particles, n) <= WATCHDOG_MS]
    raise SceneError(
        f"{where}: physics.lattice = {shape[0]} x {shape[1]} with physics.integrator = "
        f"{integrator}: one step is about {ms:.0f} ms, over the {WATCHDOG_MS:.0f} ms work "
        f"budget of a frame (the watchdog can cut a frame only between steps): use a lattice "
        f"of at most {_largest_side(integrator)} x {_largest_side(integrator)}"
        + (f", or the integrator {' / '.join(others)}" if others else ""))
