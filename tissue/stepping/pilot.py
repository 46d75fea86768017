"""The automatic step choice's background pilot: at most one per simulation.

:func:`tissue.stepping.autostep.choose_step` measures candidate settings for
0.3-5 s, so it runs on a worker thread on its own copy of the model. A
:class:`PilotRunner` owns that thread: starting a new choice cancels the one
still running (its ``threading.Event`` is checked before every pilot step, so a
cancelled pilot stops within one integrator step), and :meth:`PilotRunner.cancel`
(a scene switch, a closed simulation) stops it for good. No thread outlives
its simulation's interest in the answer.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future

import numpy as np

__all__ = ["PilotRunner"]


class PilotRunner:
    """One simulation's step-choice pilot thread (not thread-safe: the simulation thread
    calls it; only the worker thread touches the future it completes)."""

    def __init__(self) -> None:
        self._future: Future | None = None
        self._cancel: threading.Event | None = None
        self._thread: threading.Thread | None = None

    def start(self, rest: np.ndarray, params, accuracy, frame_dt: float, interaction) -> None:
        """Start choosing for the model built from ``rest`` (P, Q, 3) float64 and ``params``
        (physics model parameters); cancels a pilot still running."""
        self.cancel()
        future: Future = Future()
        cancel = threading.Event()

        def work() -> None:
            from tissue.physics.model import build_model
            from tissue.stepping.autostep import StepChoiceCancelled, choose_step

            try:
                future.set_result(choose_step(build_model(rest, params), accuracy, frame_dt,
                                              interaction=interaction, cancel=cancel))
            except StepChoiceCancelled:
                future.cancel()  # nobody waits for it any more
            except BaseException as exc:  # noqa: BLE001 - reported through the future
                future.set_exception(exc)

        self._future, self._cancel = future, cancel
        self._thread = threading.Thread(target=work, name="step-choice", daemon=True)
        self._thread.start()

    @property
    def pending(self) -> bool:
        return self._future is not None

    def take(self):
        """The finished choice's future (and forget it), or None while it is still running."""
        fut = self._future
        if fut is None or not fut.done():
            return None
        self._future = None
        return fut

    def wait(self, timeout: float) -> None:
        if self._future is not None:
            try:
                self._future.result(timeout)
            except Exception:  # noqa: BLE001 - take() reports it
                pass

    def cancel(self) -> None:
        """Stop the running pilot (if any); its answer is dropped."""
        if self._cancel is not None:
            self._cancel.set()
        self._future = self._cancel = None

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()
