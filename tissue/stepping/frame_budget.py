"""Large lattices stay interactive: a frame's physics kept within a time budget.

A frame asks for ``substeps`` steps of ``dt`` (model time ``T = substeps * dt`` per frame,
real time at the scene's rate). When the measured cost of a step times ``substeps``
exceeds :data:`PHYSICS_BUDGET_S` (the physics' share of a 30 frames/s frame), the frame
runs fewer steps, ``n = floor(budget / step cost)`` (at least 1), each as long as the
stability guard allows: ``dt' = min(T / n, max(dt, dt_guard))`` with ``dt_guard = 0.9
dt_crit`` (:func:`tissue.stepping.autostep.damped_critical_dt`; implicit Euler: no limit).
When ``n dt' < T`` the model runs slower than real time (``speed = n dt' / T`` < 1, said
in :attr:`FrameBudget.note`) instead of the frame rate collapsing: the loop never freezes.
The step cost is the median over the last :data:`COST_FRAMES` frames of each frame's wall time
per step (one load spike does not cut the substeps), so the plan follows the machine and grows
back to the full substeps when steps get cheaper; before the first frame is measured it is
``prior_s`` (the simulation passes :func:`tissue.stepping.budget.step_ms`, an idle machine's estimate,
so a first frame of a huge setting is planned too; the watchdog cuts it if the machine is
slower). What is accepted, scheduled or refused: :mod:`tissue.stepping.budget`. Times in seconds.
"""

from __future__ import annotations

import math
import statistics

__all__ = ["COST_FRAMES", "PHYSICS_BUDGET_S", "FrameBudget"]

#: frames whose per-step cost the plan takes the median of
COST_FRAMES = 9

#: physics time per frame that keeps a frame at >= 30 frames/s (33 ms) with room for the
#: surface, the payload and the viewer
PHYSICS_BUDGET_S = 0.025


class FrameBudget:
    """Plans the substeps of each frame within ``budget_s`` of physics (see the module doc).

    ``plan(integrator, substeps, dt, model) -> (n, dt')``; ``record(n, seconds)`` after the
    steps ran. ``prior_s``: the step cost assumed until a frame is measured (0: full
    substeps). ``note`` is "" at full substeps, else one sentence (substeps, dt, speed);
    ``speed`` the model-time / real-time ratio of the last plan (1.0 at full substeps).
    """

    def __init__(self, budget_s: float = PHYSICS_BUDGET_S, enabled: bool = True, prior_s: float = 0.0):
        self.budget_s = float(budget_s)
        self.enabled = bool(enabled)
        self.step_s = float(prior_s)  # median s per step over the last frames (until then: the prior)
        self._costs: list[float] = []
        self.speed = 1.0
        self.note = ""
        self._dt_guard: float | None = None

    def _guard(self, integrator: str, model) -> float:
        if self._dt_guard is None:
            if integrator == "implicit":
                self._dt_guard = math.inf
            else:
                from tissue.stepping.autostep import STABILITY_SAFETY, damped_critical_dt

                self._dt_guard = STABILITY_SAFETY * float(damped_critical_dt(model)[0])
        return self._dt_guard

    def plan(self, integrator: str, substeps: int, dt: float, model) -> tuple[int, float]:
        """``(steps, dt)`` for this frame (the setting itself while it fits the budget)."""
        if not self.enabled or self.step_s * substeps <= self.budget_s:
            self.speed, self.note = 1.0, ""
            return substeps, dt
        n = max(1, min(substeps, int(self.budget_s / self.step_s)))
        frame_t = substeps * dt
        dt_new = min(frame_t / n, max(dt, self._guard(integrator, model)))
        self.speed = n * dt_new / frame_t
        self.note = (f"large lattice: {n} of {substeps} substeps per frame (dt {dt_new:.3g} s, stability "
                     f"guard {self._dt_guard:.3g} s) to keep the frame rate; model time at "
                     f"{self.speed:.2f} x real time")  # fmt: skip
        return n, dt_new

    def model_changed(self) -> None:
        """The model's coefficients or the step changed in place: the stability guard is
        recomputed at the next plan that needs it (the measured step cost stays: it depends on
        the lattice and the scheme, not on the coefficients)."""
        self._dt_guard = None

    def record(self, steps: int, seconds: float) -> None:
        """Account ``steps`` steps that took ``seconds`` of wall time."""
        if steps <= 0 or not seconds >= 0:
            return
        self._costs = [*self._costs[-(COST_FRAMES - 1):], seconds / steps]
        self.step_s = float(statistics.median(self._costs))  # 9 numbers: ~1 us, numpy's ~40

    def describe(self) -> dict:
        return {"step_ms": self.step_s * 1e3, "speed": self.speed, "note": self.note,
                "budget_ms": self.budget_s * 1e3, "enabled": self.enabled}
