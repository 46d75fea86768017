"""The interactive stepper: one model's state advanced in substeps, watched, and recovered.

A :class:`Stepper` owns what moves the particles of one built model: the integrator (and so
the compiled kernel), the step setting the loop uses (:class:`tissue.records.StepSetting`:
the user's, a provisional one, or the automatic choice's), the frame budget, the two state
buffers, the last good state and the step-choice pilot.

- **Substeps and watchdog** (:meth:`Stepper.substeps`): up to ``count`` integrator steps; in
  the interactive loop a frame still running after :data:`WATCHDOG_MS` stops between steps.
- **Recovery**: a step that raises, or a state that is not finite or deviates from rest by
  more than ``RUNAWAY_FACTOR`` lattice diagonals, restores the last good state (kept as a
  deviation from rest, so it is put back on the current rest lattice) with velocities zeroed.
- **Step choice**: with ``physics.accuracy`` other than manual (or a tolerance) the pilot
  (:class:`tissue.stepping.pilot.PilotRunner`) measures on a worker thread while a
  provisional setting (symplectic Euler at half the damped critical step) runs.
- **Model changes in place** (:meth:`Stepper.model_changed`): after coefficients of the live
  model changed (spring k / c / h, mass, damping, virtual springs), the ONE place that tells
  the integrator and kernel (version counters; :meth:`Integrator.notify_model_changed`), resets
  the frame budget's stability guard, and decides whether the step choice reruns: only when
  the damped critical step ``dt_crit`` (:func:`tissue.stepping.autostep.damped_critical_dt`)
  moved by more than :data:`PILOT_RERUN_MARGIN` (10 %) from the one the pilot measured
  (estimated in a few power iterations continued from the last estimate's stiffest mode).

Arrays: positions / velocities (N, 3) float64. Times in seconds.
"""

from __future__ import annotations

import time

import numpy as np

from tissue.errors import SceneError
from tissue.names import MAX_SUBSTEPS
from tissue.physics.integrators import make_integrator
from tissue.physics.measures import deviation
from tissue.physics.stability import SimulationDiverged
from tissue.records import StepSetting
from tissue.stepping.budget import WATCHDOG_MS, check_step_work, step_ms
from tissue.stepping.frame_budget import FrameBudget
from tissue.stepping.pilot import PilotRunner

__all__ = ["MARGIN_CHECK_ITERATIONS", "PILOT_RERUN_MARGIN", "RUNAWAY_FACTOR", "STEP_FAILURES",
           "Stepper"]

#: a state whose deviation from rest exceeds this many lattice diagonals has blown up
RUNAWAY_FACTOR = 50.0
#: a recovery's message (the last good state restored) is not replaced by the watchdog's
#: lesser warning for this long (s, wall time), so the user reads what happened
KEEP_RECOVERY_S = 5.0
#: the live view shows an event (a restored state, a refused value) this long (s, wall time)
SHOW_EVENT_S = 30.0
#: the watchdog's warning holds while frames run over; it clears this long (s) after the last
SHOW_CONDITION_S = 3.0
#: What an integrator step may raise on a hopeless state, handled like a divergence: the
#: implicit solver's SuperLU ``RuntimeError`` (singular factor), a CG breakdown, overflow.
STEP_FAILURES = (SimulationDiverged, RuntimeError, ArithmeticError, np.linalg.LinAlgError)
#: the automatic step choice reruns after a coefficient change only when the damped critical
#: step moved by more than this fraction (the chosen dt keeps the 0.9 dt_crit safety factor's
#: room: a 10 % smaller dt_crit still leaves the chosen leapfrog step at <= 1.0 dt_crit)
PILOT_RERUN_MARGIN = 0.10
#: power iterations of that check, continued from the last estimate's stiffest-mode vector
#: (as close to the converged lambda_K as the cold start's 60 after a small change)
MARGIN_CHECK_ITERATIONS = 10


def _automatic(physics) -> bool:
    """Whether the simulation chooses its own step (an accuracy other than manual, or a tolerance)."""
    return physics.accuracy != "manual" or physics.tolerance is not None


class Stepper:
    """Advances one model's state (see the module doc). Not thread-safe: the simulation
    thread drives it.

    model: the built Model; shape: its (P, Q) lattice; physics / interaction: the scene's
    ``[physics]`` / ``[interaction]`` tables; frame_dt: model time per display frame (s);
    state: the State to continue from (None: at rest)."""

    def __init__(self, model, shape: tuple[int, int], physics, interaction, frame_dt: float,
                 state=None) -> None:
        self.model = model
        self.shape = shape
        self.watchdog_cuts = 0  # frames / step calls the watchdog cut between substeps
        self._message, self._message_at = "", -float("inf")  # the text, when (time.monotonic)
        self._cut_at = None  # wall time of the watchdog's last cut while its warning is shown
        self._recovered_at = -float("inf")  # wall time of the last restore (time.monotonic)
        self.step_choice = None
        self._pilot = PilotRunner()
        self._pilot_dtc: float | None = None  # dt_crit of the model the pilot measures
        self._mode = None  # the stiffest-mode vector of the last dt_crit estimate
        self.state = state if state is not None and state.n == model.n else model.initial_state()
        self._scratch = self.state.copy()
        size = np.ptp(model.rest, axis=0)
        self._length_scale = float(np.linalg.norm(size)) or 1.0
        self._physics, self._interaction, self._frame_dt = physics, interaction, frame_dt
        self._auto = _automatic(physics)
        if self._auto:
            self.step_setting, self._pilot_dtc = self._provisional(physics, frame_dt)
        else:
            self.step_setting = self._manual_setting(physics)
        self.integrator = make_integrator(self.step_setting.integrator, model,
                                          precision=self.step_setting.precision)
        self.frame_budget = self._new_frame_budget()  # large lattices: never a frozen loop
        self.remember_good()

    # ------------------------------------------------------------------ the step setting
    @staticmethod
    def _manual_setting(ph) -> StepSetting:
        return StepSetting(ph.integrator, ph.dt, ph.substeps, "manual",
                           "physics.accuracy = manual: dt and substeps as set", ph.precision)

    def _provisional(self, physics, frame_dt: float) -> tuple[StepSetting, float]:
        """Symplectic Euler at half the damped critical step, checked against the work budget
        (SceneError when one step is over it), and that dt_crit (s; the rerun margin's
        reference). Changes nothing but the cached stiffest-mode vector."""
        from tissue.stepping.autostep import stiffest_mode

        dtc, _, _, self._mode = stiffest_mode(self.model)
        dtc = float(dtc)
        sub = 1 if not np.isfinite(dtc) else int(np.ceil(frame_dt / (0.5 * dtc)))
        sub = min(max(sub, 1), MAX_SUBSTEPS)
        check_step_work(self.shape, "symplectic",
                        f"physics.accuracy = {physics.accuracy}: the provisional step")
        return StepSetting("symplectic", min(frame_dt / sub, 1.0), sub, "provisional",
                           "symplectic Euler at half the damped critical step while the choice "
                           "measures"), dtc

    def _new_frame_budget(self, enabled: bool = True) -> FrameBudget:
        """A frame budget for the step in use, its first frame planned on the estimate."""
        return FrameBudget(enabled=enabled,
                           prior_s=step_ms(self.model.n, self.step_setting.integrator) * 1e-3)

    def start(self) -> None:
        """Start the pilot when the step is chosen automatically (after the stepper is in use)."""
        if self._auto and self.step_setting.source == "provisional" and not self._pilot.pending:
            self._start_pilot()

    def _start_pilot(self) -> None:
        """The pilot runs 0.3-5 s on a worker thread on its own copy of the model
        (:class:`tissue.stepping.pilot.PilotRunner`: one at a time, a new one cancels the old);
        its answer is applied between frames (:meth:`apply_step_choice`). It pulls with the
        drag the simulation would use: the scene's numbers, or with ``interaction.auto`` the
        ones derived from the model at the probe point."""
        ph, it = self._physics, self._interaction
        accuracy = ph.tolerance if ph.tolerance is not None else ph.accuracy
        drag = ("auto", it.drag_damping) if it.auto else (it.drag_stiffness, it.drag_damping,
                                                         it.max_force)
        self._pilot.start(self.model.lattice(self.model.rest).copy(), self.model.params, accuracy,
                          self._frame_dt, drag)

    def apply_step_choice(self) -> bool:
        """Apply a finished automatic step choice (between frames); True when one was applied."""
        future = self._pilot.take()
        if future is None:
            return False
        try:
            choice = future.result()
        except Exception as exc:  # noqa: BLE001 - the safe provisional setting stays
            self.message = f"automatic step choice failed, keeping the safe setting: {exc}"
            return False
        try:  # a choice whose one step no frame budget can bound is not applied
            check_step_work(self.shape, choice.integrator, "automatic step choice")
        except SceneError as exc:
            self.message = f"{exc}; keeping the safe provisional setting"
            return False
        self.step_choice = choice
        # the simulation's own setting: the user's physics.* stay as they set them
        self.step_setting = StepSetting(choice.integrator, choice.dt, choice.substeps, "chosen",
                                        choice.reason, choice.precision)
        self.integrator = make_integrator(choice.integrator, self.model, precision=choice.precision)
        self.frame_budget = self._new_frame_budget(self.frame_budget.enabled)  # another step: re-measure
        return True

    def wait_for_step_choice(self, timeout: float = 60.0) -> bool:
        """Block until a pending automatic step choice is applied (batch runs, tests)."""
        if self._pilot.pending:
            self._pilot.wait(timeout)
            return self.apply_step_choice()
        return False

    def close(self) -> None:
        """Stop background work (the pilot)."""
        self._pilot.cancel()

    # ------------------------------------------------------------------ changes
    def set_step(self, physics, frame_dt: float) -> None:
        """The ``[physics]`` step fields or the frame rate changed (integrator, dt, substeps,
        accuracy, tolerance, precision; playback fps): a new setting, a new integrator only
        when the scheme or its precision changes, the pilot restarted when the step is
        automatic. Everything that can fail (SceneError: one step over the work budget) runs
        before anything changes."""
        auto = _automatic(physics)
        dtc = None
        if auto:
            setting, dtc = self._provisional(physics, frame_dt)
        else:
            check_step_work(self.shape, physics.integrator, "params")
            setting = self._manual_setting(physics)
        old = self.step_setting
        swap = (setting.integrator, setting.precision) != (old.integrator, old.precision)
        integrator = (make_integrator(setting.integrator, self.model, precision=setting.precision)
                      if swap else None)
        self._pilot.cancel()
        self._physics, self._frame_dt, self._auto = physics, frame_dt, auto
        self.step_choice, self.step_setting, self._pilot_dtc = None, setting, dtc
        if integrator is not None:
            self.integrator = integrator
            self.frame_budget = self._new_frame_budget(self.frame_budget.enabled)
        else:
            self.frame_budget.model_changed()
        self.start()

    def set_interaction(self, interaction) -> None:
        """The ``[interaction]`` table changed: the next pilot pulls with its drag."""
        self._interaction = interaction

    def model_changed(self, physics) -> bool:
        """Coefficients of the live model changed in place (the caller wrote them with
        :meth:`tissue.physics.model.Model.set_family_values` and friends): tell the
        integrator and its kernel, reset the frame budget's stability guard, and rerun the
        step choice only when dt_crit moved by more than :data:`PILOT_RERUN_MARGIN`.
        Returns True when the pilot was restarted."""
        self._physics = physics
        self.integrator.notify_model_changed()
        self.frame_budget.model_changed()
        self._length_scale = float(np.linalg.norm(np.ptp(self.model.rest, axis=0))) or 1.0
        if not self._auto:
            return False
        from tissue.stepping.autostep import stiffest_mode

        try:
            dtc, _, _, self._mode = stiffest_mode(self.model, iterations=MARGIN_CHECK_ITERATIONS,
                                                  start=self._mode)
            dtc = float(dtc)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            dtc = float("nan")  # no estimate: choose again
        ref = self._pilot_dtc
        if ref is not None and (dtc == ref or (np.isfinite(dtc) and np.isfinite(ref)
                                               and abs(dtc / ref - 1.0) <= PILOT_RERUN_MARGIN)):
            return False
        self.set_step(physics, self._frame_dt)
        return True

    # ------------------------------------------------------------------ stepping
    @property
    def message(self) -> str:
        """The last problem worth reporting (a refused value, a restored state, a frame cut
        by the watchdog), or "": kept until replaced (batch results report it)."""
        return self._message

    @message.setter
    def message(self, value: str) -> None:
        self._message, self._message_at, self._cut_at = value, time.monotonic(), None

    def inherit_message(self, old: Stepper) -> None:
        """Keep ``old``'s message, and when it happened, in this (replacing) stepper."""
        self._message, self._message_at, self._cut_at = old._message, old._message_at, old._cut_at

    def live_message(self, now: float | None = None) -> str:
        """:attr:`message` as the live view shows it: said with how long ago it happened,
        and "" once it no longer holds: an event after :data:`SHOW_EVENT_S`, the
        watchdog's warning :data:`SHOW_CONDITION_S` after the last frame it cut.
        ``now``: time.monotonic() (default: the current one)."""
        if not self._message:
            return ""
        now = time.monotonic() if now is None else now
        if self._cut_at is not None:
            if now - self._cut_at > SHOW_CONDITION_S:
                return ""
            age = now - self._cut_at
            return f"{self._message} ({'now' if age < 1.0 else f'last {age:.0f} s ago'})"
        age = now - self._message_at
        return "" if age > SHOW_EVENT_S else f"{self._message} ({age:.0f} s ago)"

    def needs_physics(self, enabled: bool, pulled: bool) -> bool:
        """Whether this frame steps: physics on, and a load / drag acting (``pulled``) or the
        particles away from rest (beyond 1e-6 lattice diagonals; else they are put at rest)."""
        if not enabled:
            return False
        if pulled:
            return True
        dev = deviation(self.model, self.state)  # NaN when not finite: then it steps
        vel = np.abs(self.state.v).max(initial=0.0)
        tol = 1e-6 * self._length_scale
        if dev < tol and vel < tol:
            self.state.x[:] = self.model.rest
            self.state.v[:] = 0.0
            return False
        return True

    def substeps(self, count: int, control, dt: float | None = None, watchdog: bool = True) -> int:
        """Up to ``count`` integrator steps of ``dt`` (default: the step setting's) with
        ``control``; returns the number done, -1 when one failed (the last good state is
        restored). The watchdog (``watchdog=True``, the interactive loop): once
        ``WATCHDOG_MS`` have passed, the remaining steps are skipped (checked between steps;
        ``watchdog_cuts`` counts it). Batch runs pass ``watchdog=False``."""
        dt = self.step_setting.dt if dt is None else dt
        state, scratch = self.state, self._scratch
        deadline = time.perf_counter() + WATCHDOG_MS * 1e-3 if watchdog else float("inf")
        done = 0
        try:
            with np.errstate(all="ignore"):  # a non-finite result is caught by check_good
                if count > 0:
                    done, state, scratch = self.integrator.steps(state, scratch, control, dt,
                                                                 count, deadline)
            if done < count:  # the watchdog cut it
                self.watchdog_cuts += 1
                now = time.monotonic()
                if now - self._recovered_at >= KEEP_RECOVERY_S:
                    self.message = (f"the frame ran over {WATCHDOG_MS:.0f} ms: {done} "
                                    f"of {count} steps done (lower substeps or the lattice)")
                    self._cut_at = now  # a condition: it holds while frames run over
        except STEP_FAILURES as exc:
            # The integrator raised mid-loop: ``self.state`` may be the half-written buffer.
            self.restore_last_good(f"the step failed ({type(exc).__name__}: {exc}): restored "
                                   "the last good state; lower dt, loads or stiffness")
            return -1
        self.state, self._scratch = state, scratch
        return done

    def check_good(self) -> bool:
        """Keep the state as the last good one when it is finite and bounded; else restore."""
        # NaN when not finite: the comparison is False then
        if deviation(self.model, self.state) < RUNAWAY_FACTOR * self._length_scale:
            self.remember_good()
            return True
        self.restore_last_good(
            f"the step diverged (dt = {self.step_setting.dt:g} s with "
            f"{self.step_setting.integrator}): restored the last good state; lower dt, raise "
            "substeps or damping, or choose the implicit integrator")
        return False

    def remember_good(self) -> None:
        """Keep the current state as the last good one, as a deviation from its rest lattice."""
        self._good = self.state.copy()
        self._good.x -= self.model.rest

    def forget_good(self) -> None:
        """The last good state becomes the rest state (when even it is unusable)."""
        self._good = self.model.initial_state()
        self._good.x -= self.model.rest

    def restore_last_good(self, message: str) -> None:
        """Put back the last finite, bounded state (velocities zeroed) and keep a message.

        The deviation from rest is restored on the current rest lattice (playback
        may have moved it since)."""
        if self._good.n != self.model.n:
            self.forget_good()
        self.state.copy_from(self._good)
        self.state.x += self.model.rest
        self.state.v[:] = 0.0
        self.message = message
        self._recovered_at = time.monotonic()

    def reset_state(self) -> None:
        """Particles at rest, that state the last good one."""
        self.state = self.model.initial_state()
        self._scratch = self.state.copy()
        self.remember_good()
