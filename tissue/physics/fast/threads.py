"""Serial or parallel passes, chosen by measurement: :class:`ThreadChoice`.

A ``prange`` region pays on an idle multi-core machine at large lattices and stalls when
the other cores are busy (a thread of the region waits for a time slice: measured ~10 ms
per step under load on the shared 2-core machines, against 0.04-0.6 ms serial). So the
kernel decides per model from its own steps:

1. calibrating: the first steps alternate serial / parallel (``trials`` of each); a
   parallel step slower than :data:`ABORT_FACTOR` x the slowest serial step so far ends
   the trial at once (one stalled step is the whole price under a CPU hog). Parallel is
   chosen only if its mean step time is below ``margin`` x the serial mean.
2. settled: the chosen mode's step time is followed by an exponential average; when it
   drifts by more than ``drift`` (relative) from its calibrated value in the direction
   that could change the answer (parallel got slower: the cores got busy; serial got
   faster: they may have become idle), or every ``recheck_s`` seconds, calibration runs
   again - but only while the time lost in parallel trials that did not pay stays below
   ``budget`` (2 %) of all the stepping time so far. That bounds what the choice can cost
   against plain serial: one stalled trial step, then at most 2 % of the run.

``TISSUE_THREADS`` forces: ``1`` serial, ``2`` (or any k > 1) parallel with k chunks,
``auto`` (the default) the measurement above. Models below :data:`PARALLEL_MIN_SPRINGS`
springs never go parallel (the region's fixed cost exceeds their whole step) and are not
timed at all. Times are seconds (``time.perf_counter``).
"""

from __future__ import annotations

import os
import time

from tissue.errors import ParameterError

__all__ = ["ABORT_FACTOR", "PARALLEL_MIN_SPRINGS", "ThreadChoice", "threads_setting"]

#: springs below which a model always runs serial (N = 48: ~17 000 springs; a 2-thread
#: region's hand-off is ~5-20 us idle, a step there ~150 us)
PARALLEL_MIN_SPRINGS = 16_000

#: a parallel trial step slower than this x the slowest serial one ends the trial
ABORT_FACTOR = 1.5


def threads_setting(env: str | None = None) -> int | None:
    """``TISSUE_THREADS`` as ``None`` (auto), 1 (serial) or k > 1 (parallel, k chunks).

    Raises ParameterError naming the variable and the value when it is not ``auto`` or a
    positive integer.
    """
    raw = os.environ.get("TISSUE_THREADS", "auto") if env is None else env
    raw = raw.strip().lower()
    if raw in ("", "auto"):
        return None
    try:
        k = int(raw)
    except ValueError:
        k = 0
    if k < 1:
        raise ParameterError(f"TISSUE_THREADS: expected 'auto' or a positive integer, got {raw!r}")
    return k


class ThreadChoice:
    """Which variant (serial / parallel) the next step runs, learnt from timed steps.

    Use: ``par = choice.parallel_next()``, run the step with that variant, then
    ``choice.record(par, seconds)``. ``candidate`` False (small model, one thread, or
    forced): :meth:`parallel_next` returns ``forced`` (False by default) and nothing is
    timed (``timing`` is False). ``mode`` is ``"serial"`` / ``"parallel"`` (the current
    choice), ``phase`` ``"calibrating"`` / ``"settled"`` / ``"fixed"``; ``history`` the
    decisions ``(time, mode, serial mean s, parallel mean s or None)`` (last 20).
    """

    def __init__(self, candidate: bool, forced: bool | None = None, trials: int = 4,
                 margin: float = 0.9, drift: float = 0.25, recheck_s: float = 20.0,
                 budget: float = 0.02, clock=time.perf_counter):  # fmt: skip
        self.trials, self.margin, self.drift, self.recheck_s = int(trials), float(margin), float(drift), recheck_s
        self.budget = float(budget)
        self.clock = clock
        self.spent = 0.0  # seconds of all timed steps
        self.lost = 0.0  # seconds parallel trial steps took beyond the serial mean
        self.history: list[tuple[float, str, float, float | None]] = []
        if forced is not None or not candidate:
            self.phase = "fixed"
            self.mode = "parallel" if forced else "serial"
            self.timing = False
        else:
            self.timing = True
            self._start()

    def _start(self) -> None:
        self.phase = "calibrating"
        self.mode = "serial"
        self._serial: list[float] = []
        self._parallel: list[float] = []

    def parallel_next(self) -> bool:
        """True when the next step should run the parallel variant."""
        if self.phase == "calibrating":
            return len(self._parallel) < len(self._serial)  # serial, parallel, serial, ...
        return self.mode == "parallel"

    def _settle(self, mode: str) -> None:
        ser = sum(self._serial) / len(self._serial)
        par = sum(self._parallel) / len(self._parallel) if self._parallel else None
        if mode == "serial" and par is not None:
            self.lost += max(0.0, par - ser) * len(self._parallel)
        self.mode = mode
        self.phase = "settled"
        self._ref = par if mode == "parallel" else ser
        self._avg = self._ref
        self._since = self.clock()
        self.history = [*self.history[-19:], (self._since, mode, ser, par)]

    def record(self, parallel: bool, seconds: float, compiled: bool = False) -> None:
        """Account one step of ``seconds`` run with the ``parallel`` variant; ``compiled``:
        that call compiled or loaded a kernel (its time is not a measurement, dropped)."""
        if not self.timing or compiled:
            return
        self.spent += seconds
        if self.phase == "calibrating":
            if parallel:
                self._parallel.append(seconds)
                if seconds > ABORT_FACTOR * max(self._serial):
                    self._settle("serial")  # a stalled region: no more trials now
                    return
            else:
                self._serial.append(seconds)
            if len(self._parallel) >= self.trials:
                ser = sum(self._serial) / len(self._serial)
                par = sum(self._parallel) / len(self._parallel)
                self._settle("parallel" if par < self.margin * ser else "serial")
            return
        self._avg += 0.1 * (seconds - self._avg)
        ratio = self._avg / self._ref if self._ref > 0 else 1.0
        drifted = ratio > 1.0 + self.drift if self.mode == "parallel" else ratio < 1.0 - self.drift
        if (drifted or self.clock() - self._since > self.recheck_s) and self.lost <= self.budget * self.spent:
            self._start()

    def describe(self) -> dict:
        """The current choice as a plain dict (for FrameInfo / logs / the bench JSON)."""
        out = {"mode": self.mode, "phase": self.phase}
        if self.history:
            _t, _m, ser, par = self.history[-1]
            out.update(serial_us=ser * 1e6, parallel_us=None if par is None else par * 1e6)
        return out


def default_choice(springs: int, threads: int, parallel: bool | None) -> ThreadChoice:
    """The ThreadChoice of a kernel: ``parallel`` True / False forces; None reads
    ``TISSUE_THREADS`` (auto: measured when the model has >= PARALLEL_MIN_SPRINGS springs
    and numba more than one thread)."""
    if parallel is not None:
        return ThreadChoice(False, forced=bool(parallel) and threads > 1)
    k = threads_setting()
    if k is not None:
        return ThreadChoice(False, forced=k > 1 and threads > 1)
    return ThreadChoice(threads > 1 and springs >= PARALLEL_MIN_SPRINGS)
