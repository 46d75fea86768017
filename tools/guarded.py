"""The instruments' guarded stepper: requested steps of dt run safely whatever the model.

:class:`GuardedStepper` is what the stability matrix (``tissue bench --stability``,
:mod:`tissue_tools.bench.stability`) runs each case through: :func:`tissue.stepping.autostep.guard_step`
first, then re-guards on a divergence. The interactive loop does not use it (its stepper is
:class:`tissue.stepping.stepper.Stepper`: substeps, watchdog, last-good recovery).
"""

from __future__ import annotations

import numpy as np

from tissue.names import MAX_SUBSTEPS
from tissue.physics.integrators import make_integrator
from tissue.physics.stability import SimulationDiverged
from tissue.stepping.autostep import STABILITY_SAFETY, GuardDecision, guard_step

__all__ = ["GuardedStepper"]


class GuardedStepper:
    """Run requested steps of ``dt`` safely: guard_step first, and on a divergence re-guard
    at the last good state (its stiffness: stiffening laws under load) with half the safety
    factor, up to ``retries`` times, then implicit Euler. Never returns a non-finite state;
    raises SimulationDiverged with a clear message only when implicit Euler fails too.

    A result farther than ``runaway`` x the lattice diagonal from rest counts as a
    divergence too (as in tissue.simulation). model, integrator (name), dt (s, one
    requested step), backend. ``decision`` is the
    GuardDecision in force; ``regards`` counts the re-guards (see ``messages``).
    """

    def __init__(self, model, integrator: str, dt: float, backend: str = "auto", retries: int = 3,
                 runaway: float = 50.0):  # fmt: skip
        self.model = model
        size = float(np.linalg.norm(np.ptp(model.rest, axis=0))) if model.n else 1.0
        #: a result farther than this from rest (length) counts as diverged (runaway)
        self.bound = runaway * (size if size > 0 else 1.0)
        self.requested = (integrator, float(dt))
        self.backend = backend
        self.retries = int(retries)
        self.regards = 0
        self.messages: list[str] = []
        self._set(guard_step(model, integrator, dt))

    def _set(self, decision: GuardDecision) -> None:
        self.decision = decision
        self.integrator = make_integrator(decision.integrator, self.model, backend=self.backend)
        self._buf = None

    def advance(self, state, control=None):
        """One requested step from ``state`` (not modified); returns a new State.

        On a divergence: re-guard at ``state`` with half the safety factor (``retries``
        times, at least doubling the substeps), then implicit Euler with the substeps
        doubled on each further failure (3 times); then SimulationDiverged (clear message).
        """
        safety = STABILITY_SAFETY
        name, dt = self.requested
        implicit_tries = 0
        while True:
            d = self.decision
            a = state.copy()
            b = state.copy()
            try:
                with np.errstate(all="ignore"):
                    _done, a, b = self.integrator.steps(a, b, control, d.dt, d.substeps)
                dev = float(np.abs(a.x - self.model.rest).max()) if self.model.n else 0.0
                if not dev <= self.bound:
                    raise SimulationDiverged(f"runaway: deviation {dev:.3g} > {self.bound:.3g}", t=state.t, dt=d.dt)
                return a
            except SimulationDiverged as exc:
                self.regards += 1
                if d.integrator == "implicit":
                    implicit_tries += 1
                    if implicit_tries > 3 or 2 * d.substeps > 64 * MAX_SUBSTEPS:
                        raise SimulationDiverged(
                            f"{name} dt={dt:g}: diverged even with implicit Euler at {d.substeps} "
                            f"substeps after {self.regards} re-guards ({exc}); the model is too stiff "
                            "for this load: lower the load, the stiffness law's growth (h) or dt",
                            t=state.t, dt=dt) from None  # fmt: skip
                    n = 2 * d.substeps
                    new = GuardDecision("implicit", dt / n, n, "implicit", f"implicit Euler, {n} substeps")
                elif self.regards > self.retries:
                    n = max(1, d.substeps)
                    new = GuardDecision("implicit", dt / n, n, "implicit",
                                        f"diverged {self.regards} times: implicit Euler, {n} substeps")
                else:
                    safety *= 0.5
                    new = guard_step(self.model, name, dt, state=state, control=control, safety=safety)
                    if new.integrator == d.integrator and new.substeps < 2 * d.substeps:
                        n = 2 * d.substeps
                        if n <= MAX_SUBSTEPS:
                            new = GuardDecision(d.integrator, dt / n, n, "substepped",
                                                f"diverged: {n} substeps")
                        else:
                            new = GuardDecision("implicit", dt / d.substeps, d.substeps, "implicit",
                                                f"diverged at {d.substeps} substeps: implicit Euler")
                self.messages.append(f"step at t={state.t:.4g} diverged; re-guarded: {new.message}")
                self._set(new)
